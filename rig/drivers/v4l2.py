"""UVC/V4L2 cameras of the array: identities from rig.toml, locked controls, MJPEG stored as received.

Device-independent logic is in pure functions (tested without hardware): MJPEG validation (`jpeg_info`,
`validate_mjpeg`), control-name resolution across the two generations of V4L2 names (`resolve_controls`), the
ordered control writes (`control_writes`: auto modes off first, then the values) and identity resolution
(`resolve_identities`). `V4L2Camera` streams from a `FrameSource` (sources.py): a device through linuxpy or OpenCV,
or a recorded MJPEG video replayed at the camera's rate (a `device` in rig.toml that is a regular file).
"""

from __future__ import annotations

import os
import re
import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rig.config import RigConfig
from rig.drivers.sources import ControlAccess, ControlInfo, FrameSource, LinuxpySource, OpenCVSource, is_device_node
from rig.drivers.stream import StreamingCamera
from rig.drivers.sync import SoftwareSync
from rig.drivers.usb import Stream, UsbLocation, VideoNode, check_bandwidth, translate_stream_error, usb_location
from rig.errors import CameraErrors, CameraNotFound, ConfigError, DeviceError, FrameDropped, RigError
from rig.types import CameraId, Frame

# --- MJPEG ----------------------------------------------------------------------------------------------------------
_SOF_MARKERS = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


class CorruptFrame(FrameDropped):
    """A frame that arrived unusable (truncated or not JPEG); it is skipped and the gap counts as a drop."""


@dataclass(frozen=True)
class JpegInfo:
    """What the headers of one JPEG say: size, components, whether it carries Huffman tables (many UVC cameras send
    MJPEG without DHT, relying on the standard tables; decoders supply them) and where its EOI marker ends."""

    width: int
    height: int
    components: int
    has_huffman_tables: bool
    end: int


def jpeg_info(data: bytes) -> JpegInfo:
    """Parse the marker segments of a JPEG up to the scan and find its EOI; ValueError saying what is wrong."""
    if len(data) < 4 or data[0] != 0xFF or data[1] != 0xD8:
        raise ValueError("does not start with a JPEG SOI marker (FF D8)")
    offset, size, dht = 2, None, False
    while True:
        while offset < len(data) and data[offset] == 0xFF and offset + 1 < len(data) and data[offset + 1] == 0xFF:
            offset += 1  # fill bytes
        if offset + 4 > len(data) or data[offset] != 0xFF:
            raise ValueError(f"broken marker segment at byte {offset}")
        marker = data[offset + 1]
        (length,) = struct.unpack(">H", data[offset + 2 : offset + 4])
        if marker in _SOF_MARKERS:
            if offset + 10 > len(data):
                raise ValueError("truncated frame header (SOF)")
            height, width = struct.unpack(">HH", data[offset + 5 : offset + 9])
            size = (width, height, data[offset + 9])
        elif marker == 0xC4:
            dht = True
        offset += 2 + length
        if marker == 0xDA:  # start of scan: entropy-coded data follows up to EOI
            break
        if offset >= len(data):
            raise ValueError("ends before the scan (no SOS marker)")
    if size is None:
        raise ValueError("has no frame header (SOF)")
    end = data.rfind(b"\xff\xd9", offset)
    if end < 0:
        raise ValueError(f"is truncated: no EOI marker after the scan ({len(data)} bytes)")
    if any(data[end + 2 :]):  # UVC payloads may be padded with zeros after EOI, never with data
        raise ValueError("has data after its EOI marker")
    return JpegInfo(size[0], size[1], size[2], dht, end + 2)


def validate_mjpeg(data: bytes, width: int, height: int, where: str) -> JpegInfo:
    """`jpeg_info` of a camera frame, checked against the negotiated size; CorruptFrame naming the camera otherwise."""
    try:
        info = jpeg_info(data)
    except ValueError as exc:
        raise CorruptFrame(f"{where} delivered a corrupt MJPEG frame: it {exc}") from None
    if (info.width, info.height) != (width, height):
        raise CorruptFrame(f"{where} delivered a {info.width}x{info.height} JPEG; {width}x{height} was negotiated")
    return info


# --- controls -------------------------------------------------------------------------------------------------------
# Logical control -> the kernel's names, newest first (Linux 5.x renamed several UVC controls).
CONTROL_NAMES: dict[str, tuple[str, ...]] = {
    "auto_exposure": ("auto_exposure", "exposure_auto"),
    "exposure": ("exposure_time_absolute", "exposure_absolute"),
    "dynamic_framerate": ("exposure_dynamic_framerate", "exposure_auto_priority"),
    "auto_white_balance": ("white_balance_automatic", "white_balance_temperature_auto"),
    "white_balance": ("white_balance_temperature",),
    "gain": ("gain",),
}
# Focus, apart from the controls above (a camera without autofocus is not missing anything): newest name first.
FOCUS_NAMES: dict[str, tuple[str, ...]] = {
    "auto_focus": ("focus_automatic_continuous", "focus_auto"),
    "focus": ("focus_absolute",),
}
EXPOSURE_UNIT_US = 100.0  # V4L2 exposure_time_absolute counts 100 us steps
V4L2_EXPOSURE_MANUAL = 1  # auto_exposure menu: 1 manual, 3 aperture priority (UVC)


def resolve_controls(available: Iterable[str]) -> dict[str, str]:
    """Logical control -> the name this device uses (only the ones it has)."""
    names = set(available)
    return {logical: next(n for n in options if n in names) for logical, options in CONTROL_NAMES.items()
            if any(n in names for n in options)}  # fmt: skip


def control_writes(settings: dict[str, Any], infos: dict[str, ControlInfo], where: str) -> list[tuple[str, int]]:
    """The writes that lock exposure, gain and white balance, in order: every auto mode off first (auto exposure to
    manual, dynamic frame rate off so the rate holds, auto white balance off), then the values. ConfigError naming
    the camera, the control and its range when a value is outside it."""
    names = resolve_controls(infos)
    writes: list[tuple[str, int]] = []
    if "auto_exposure" in names:
        menu = infos[names["auto_exposure"]].menu
        if menu and V4L2_EXPOSURE_MANUAL not in menu:
            raise DeviceError(f"{where} has no manual exposure mode (its {names['auto_exposure']} offers {menu})")
        writes.append((names["auto_exposure"], V4L2_EXPOSURE_MANUAL))
    if "dynamic_framerate" in names:
        writes.append((names["dynamic_framerate"], 0))
    if "auto_white_balance" in names:
        writes.append((names["auto_white_balance"], 0))
    focus = {logical: next(n for n in options if n in infos) for logical, options in FOCUS_NAMES.items()
             if any(n in infos for n in options)}  # fmt: skip
    if "auto_focus" in focus:  # autofocus off, so the intrinsics hold
        writes.append((focus["auto_focus"], 0))
    wanted_focus = settings.get("focus_absolute")
    if wanted_focus is not None and "focus" in focus:
        info = infos[focus["focus"]]
        if not info.minimum <= wanted_focus <= info.maximum:
            raise ConfigError(
                f"{where}: focus_absolute = {wanted_focus} is outside its {info.name} range "
                f"{info.minimum}..{info.maximum}; set cameras.focus_absolute within it"
            )
    values = {
        "exposure": round(settings["exposure_us"] / EXPOSURE_UNIT_US),
        "gain": round(settings["gain"]),
        "white_balance": round(settings["white_balance_k"]),
    }
    keys = {"exposure": "exposure_us", "gain": "gain", "white_balance": "white_balance_k"}
    for logical, value in values.items():
        if logical not in names:
            continue
        info = infos[names[logical]]
        if not info.minimum <= value <= info.maximum:
            scale = EXPOSURE_UNIT_US if logical == "exposure" else 1
            raise ConfigError(
                f"{where}: {keys[logical]} = {settings[keys[logical]]:g} is outside its {info.name} range "
                f"{info.minimum * scale:g}..{info.maximum * scale:g}; set cameras.{keys[logical]} (or the view's) "
                "within it"
            )
        writes.append((names[logical], value))
    if wanted_focus is not None and "focus" in focus:
        writes.append((focus["focus"], int(wanted_focus)))
    return writes


def lock_controls(access: ControlAccess, settings: dict[str, Any], where: str) -> dict[str, Any]:
    """Apply `control_writes` and read every control back; returns the settings as read back (exposure_us, gain,
    white_balance_k, auto modes) plus the raw values by the device's control names."""
    infos = access.infos()
    raw: dict[str, int] = {}
    for name, value in control_writes(settings, infos, where):
        try:
            access.set(name, value)
        except OSError as exc:
            raise DeviceError(f"{where}: setting {name} = {value} failed ({exc.strerror or exc})") from None
    names = resolve_controls(infos)
    for name in names.values():
        try:
            raw[name] = access.get(name)
        except OSError as exc:
            raise DeviceError(f"{where}: reading {name} back failed ({exc.strerror or exc})") from None
    for options in FOCUS_NAMES.values():
        name = next((n for n in options if n in infos), None)
        if name is not None:
            try:
                raw[name] = access.get(name)
            except OSError as exc:
                raise DeviceError(f"{where}: reading {name} back failed ({exc.strerror or exc})") from None
    readback: dict[str, Any] = {"controls": raw, "unsupported": sorted(set(CONTROL_NAMES) - set(names))}
    auto_focus = next((raw[n] for n in FOCUS_NAMES["auto_focus"] if n in raw), None)
    readback["focus"] = {
        "auto": None if auto_focus is None else bool(auto_focus),
        "absolute": next((raw[n] for n in FOCUS_NAMES["focus"] if n in raw), None),
        "locked": auto_focus is None or not auto_focus,
    }
    if auto_focus:
        raise DeviceError(f"{where}: autofocus is still on after turning it off; the intrinsics would drift")
    if "exposure" in names:
        readback["exposure_us"] = raw[names["exposure"]] * EXPOSURE_UNIT_US
    if "gain" in names:
        readback["gain"] = raw[names["gain"]]
    if "white_balance" in names:
        readback["white_balance_k"] = raw[names["white_balance"]]
    if "auto_exposure" in names:
        readback["auto_exposure"] = "manual" if raw[names["auto_exposure"]] == V4L2_EXPOSURE_MANUAL else "auto"
    if "auto_white_balance" in names:
        readback["auto_white_balance"] = bool(raw[names["auto_white_balance"]])
    return readback


# --- identities -----------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CameraIdentity:
    """How one grid position finds its camera: `path` to open, `by` device|serial and the configured text, `exists`
    (False: the camera is missing) and `recording` (the path is a recorded video, replayed)."""

    view: CameraId
    path: str
    by: str
    configured: str
    exists: bool
    recording: bool = False


def resolve_identities(config: RigConfig, nodes: Iterable[VideoNode]) -> dict[CameraId, CameraIdentity]:
    """Every grid position's camera from its `device` (by-path by default; a regular file is a recording) or `serial`.
    ConfigError for views without an identity, two views naming one camera, or a serial shared by several cameras;
    a camera that is not there comes back with exists=False (opening it raises CameraNotFound)."""
    capture_nodes = [n for n in nodes if n.index == 0]
    identities: dict[CameraId, CameraIdentity] = {}
    unnamed = []
    for view in config.views:
        settings = config.view_settings(view)
        device, serial = settings.get("device"), settings.get("serial")
        if device:
            path = str(device)
            recording = is_recording_file(path)
            identities[view] = CameraIdentity(view, path, "device", path, os.path.exists(path), recording)
        elif serial:
            matches = [n for n in capture_nodes if n.usb is not None and n.usb.serial == serial]
            if len(matches) > 1:
                raise ConfigError(
                    f"{config.source}: cameras.views.{view}.serial = {serial!r} matches {len(matches)} cameras "
                    f"({', '.join(m.dev_path for m in matches)}); many cheap cameras share one serial, so identify "
                    'them by device = "/dev/v4l/by-path/..." (rig probe lists the paths)'
                )
            path = matches[0].dev_path if matches else f"serial {serial}"
            identities[view] = CameraIdentity(view, path, "serial", str(serial), bool(matches))
        else:
            unnamed.append(str(view))
    if unnamed:
        shown = ", ".join(unnamed[:8]) + (", ..." if len(unnamed) > 8 else "")
        raise ConfigError(
            f"{config.source}: the {config.rig.backend} backend needs a camera for every position of the "
            f"{config.rig.rows}x{config.rig.cols} grid, and {len(unnamed)} have no device or serial [{shown}]; set "
            'cameras.views.<view>.device = "/dev/v4l/by-path/..." for each (rig probe lists the cameras found)'
        )
    seen: dict[str, CameraId] = {}
    for view, identity in identities.items():
        keys = {f"{identity.by} {identity.configured}"}
        if identity.exists:  # two by-path links, or a link and a serial, may reach one /dev/videoN
            keys.add(f"device {os.path.realpath(identity.path)}")
        for key in keys:
            if key in seen:
                raise ConfigError(
                    f"{config.source}: cameras.views.{seen[key]} and cameras.views.{view} name the same camera "
                    f"({key.split(' ', 1)[1]}); give each grid position its own camera"
                )
            seen[key] = view
    return identities


def is_recording_file(path: str) -> bool:
    """A recorded video to replay: a regular file that is not a video node (a simulated /dev tree holds plain files
    named video<N>)."""
    real = Path(os.path.realpath(path))
    return real.is_file() and not is_device_node(path) and not re.fullmatch(r"video\d+", real.name)


# --- the camera -----------------------------------------------------------------------------------------------------
class V4L2Camera(StreamingCamera):
    """One UVC camera of the array (rig.protocols.Camera), streaming free-running into the rig's SoftwareSync."""

    def __init__(
        self,
        identity: CameraIdentity,
        settings: dict[str, Any],
        sync: SoftwareSync,
        source: FrameSource,
        location: UsbLocation | None = None,
    ):
        where = f"camera {identity.view} ({identity.path})"
        super().__init__(identity.view, sync, settings["read_timeout_s"], where)
        self.identity = identity
        self.settings = settings
        self.source = source
        self.location = location
        self._negotiated: dict[str, Any] = {}
        self._readback: dict[str, Any] = {}

    @property
    def name(self) -> str:
        return f"v4l2-camera-{self.view}"

    def _stream_text(self) -> str:
        s = self.settings
        return f"({s['pixel_format']} {s['width']}x{s['height']} at {s['fps']:g} fps)"

    def _open(self) -> None:
        if not os.path.exists(self.identity.path):
            raise CameraNotFound(_missing_text(self.identity))
        try:
            self.source.open()
        except OSError as exc:
            raise translate_stream_error(
                exc, str(self.view), self.identity.path, self.location, self._stream_text()
            ) from None
        try:
            self._negotiated = self.source.negotiated()
            wanted = (self.settings["pixel_format"], self.settings["width"], self.settings["height"])
            got = (self._negotiated["pixel_format"], self._negotiated["width"], self._negotiated["height"])
            if got != wanted:
                raise DeviceError(
                    f"{self.where} gave {got[0]} {got[1]}x{got[2]} when {wanted[0]} {wanted[1]}x{wanted[2]} was "
                    "asked: it does not offer that mode (rig probe lists its formats)"
                )
            check_frame_rate(self._negotiated.get("fps"), self.settings, self.where)
            controls = self.source.controls()
            self._readback = lock_controls(controls, self.settings, self.where) if controls is not None else {}
        except BaseException:
            self.source.close()
            raise

    def _next_frame(self, timeout_s: float) -> Frame:
        try:
            raw = self.source.read(timeout_s)
        except EOFError as exc:
            raise DeviceError(f"{self.where}: {exc}") from None
        except TimeoutError:  # no frame yet (TimeoutError is an OSError: keep it apart)
            raise
        except OSError as exc:
            raise translate_stream_error(exc, str(self.view), self.identity.path, self.location) from None
        width, height = self.settings["width"], self.settings["height"]
        fmt = self.settings["pixel_format"]
        if fmt == "MJPG":
            validate_mjpeg(raw.data, width, height, self.where)
            return Frame(self.view, None, raw.timestamp_ns, raw.sequence, encoded=raw.data, encoding="jpg")
        return Frame(self.view, _raw_to_bgr(raw.data, fmt, width, height, self.where), raw.timestamp_ns, raw.sequence)

    def _close(self) -> None:
        self.source.close()

    def _configuration(self) -> dict[str, Any]:
        s = self.settings
        out: dict[str, Any] = {
            "device": self.identity.path,
            "identity": {"by": self.identity.by, "configured": self.identity.configured},
            "recording": self.identity.recording,
            "width": self._negotiated.get("width", s["width"]),
            "height": self._negotiated.get("height", s["height"]),
            "fps": self._negotiated.get("fps", s["fps"]),
            "pixel_format": self._negotiated.get("pixel_format", s["pixel_format"]),
            "stored_as": "JPEG as received" if s["pixel_format"] == "MJPG" else "PNG (converted to BGR)",
            "requested": {
                k: s[k] for k in ("exposure_us", "gain", "white_balance_k", "focus_absolute", "fps") if k in s
            },
            "discard_frames_after_move": s.get("discard_frames", 0),
        }
        out.update({k: v for k, v in self._readback.items()})
        if self.location is not None:
            out["usb"] = self.location.to_json()
        return out


def check_frame_rate(negotiated_fps: float | None, settings: dict[str, Any], where: str) -> None:
    """DeviceError when the rate read back after S_PARM (UVC runs at the nearest interval the camera offers) is
    further from `fps` than `fps_tolerance` allows; a device that reports no rate (0 or None) is not judged."""
    wanted = float(settings["fps"])
    if not negotiated_fps:
        return
    tolerance = float(settings.get("fps_tolerance", 0.001))
    if abs(negotiated_fps - wanted) > tolerance * wanted:
        raise DeviceError(
            f"{where} runs at {negotiated_fps:g} fps, not the {wanted:g} fps configured (UVC picks the nearest frame "
            f"interval the camera offers at {settings['pixel_format']} {settings['width']}x{settings['height']}); "
            f"set cameras.fps = {negotiated_fps:g} or a rate it offers (rig probe lists them)"
        )


def _raw_to_bgr(data: bytes, fmt: str, width: int, height: int, where: str) -> np.ndarray:
    import cv2

    channels = 2 if fmt == "YUYV" else 1
    if len(data) < width * height * channels:
        raise CorruptFrame(f"{where} delivered {len(data)} bytes; a {width}x{height} {fmt} frame has more")
    pixels = np.frombuffer(data, np.uint8, width * height * channels).reshape(height, width, channels)
    code = cv2.COLOR_YUV2BGR_YUYV if fmt == "YUYV" else cv2.COLOR_GRAY2BGR
    return cv2.cvtColor(pixels if channels == 2 else pixels[:, :, 0], code)


def _missing_text(identity: CameraIdentity) -> str:
    view = identity.view
    return (
        f"camera {view} (grid row {view.row}, column {view.col}) is missing: {identity.path} "
        f"({identity.by} {identity.configured!r}) is not there; check its cable and hub, or the path in rig.toml "
        "(rig probe lists the cameras found)"
    )


def default_source(identity: CameraIdentity, settings: dict[str, Any], api: str, seed: int) -> FrameSource:
    """The source for one camera: a recording replays through OpenCV (FFmpeg, raw packets) at a phase of its own; a
    device opens through linuxpy, or OpenCV's CAP_V4L2 when `api` is "opencv"."""
    kwargs = {"width": settings["width"], "height": settings["height"], "fps": settings["fps"],
              "pixel_format": settings["pixel_format"]}  # fmt: skip
    if identity.recording:
        rng = np.random.default_rng([seed, identity.view.row, identity.view.col])
        return OpenCVSource(identity.path, **kwargs, phase_s=float(rng.uniform(0, 1 / settings["fps"])))
    if api == "opencv":
        return OpenCVSource(identity.path, **kwargs)
    _require_linuxpy()
    return LinuxpySource(identity.path, **kwargs)


def _require_linuxpy() -> None:
    """ConfigError naming the extra to install when linuxpy (the V4L2 ioctl layer, optional) is missing."""
    try:
        import linuxpy.video.device  # noqa: F401
    except ImportError:
        raise ConfigError(
            "the v4l2 backend (USB/V4L2 cameras) needs linuxpy, which is not installed; install the extra: "
            "pip install 'lightfield-rig[v4l2]' (or 'lightfield-rig[hardware]' for every hardware backend)"
        ) from None


def open_v4l2_cameras(
    config: RigConfig,
    nodes: list[VideoNode],
    sysfs_root: str | os.PathLike[str] = "/sys",
    source_factory: Callable[[CameraIdentity, dict[str, Any]], FrameSource] | None = None,
) -> dict[CameraId, V4L2Camera]:
    """The cameras of `config`'s grid, checked before any streams: identities resolved (ConfigError), every camera
    present (CameraErrors listing each missing grid position and path), the USB bandwidth plan within budget
    (USBBandwidthError naming the controller and its cameras). They share one SoftwareSync."""
    identities = resolve_identities(config, nodes)
    missing = {str(v): CameraNotFound(_missing_text(i)) for v, i in identities.items() if not i.exists}
    if missing:
        raise CameraErrors("opening the V4L2 cameras", missing)
    by_path = {os.path.realpath(n.dev_path): n for n in nodes}
    streams, locations = [], {}
    for view, identity in identities.items():
        settings = config.view_settings(view)
        node = by_path.get(os.path.realpath(identity.path))
        location = node.usb if node is not None else _location_of(identity.path, sysfs_root)
        locations[view] = location
        streams.append(
            Stream(str(view), identity.path, settings["width"], settings["height"], settings["fps"],
                   settings["pixel_format"], location, settings.get("usb_payload_bytes"))
        )  # fmt: skip
    check_bandwidth(streams)
    rates = {config.view_settings(v)["fps"] for v in identities}
    if len(rates) > 1:
        raise ConfigError(f"{config.source}: software sync needs one frame rate for every camera (got {sorted(rates)})")
    sync = SoftwareSync(list(identities), rates.pop())
    factory = source_factory or (
        lambda identity, settings: default_source(identity, settings, config.cameras.v4l2_api, config.sim.seed)
    )
    return {
        view: V4L2Camera(
            identity, config.view_settings(view), sync, factory(identity, config.view_settings(view)), locations[view]
        )
        for view, identity in identities.items()
    }


def _location_of(path: str, sysfs_root: str | os.PathLike[str]) -> UsbLocation | None:
    """The USB location of a device path (a by-path link resolves to /dev/videoN)."""
    target = Path(os.path.realpath(path))
    return usb_location(target.name, sysfs_root) if target.name.startswith("video") else None


def describe_device(path: str) -> dict[str, Any]:
    """Formats (pixel format, size, frame rates) and controls (name, range, value) of one V4L2 device, by ioctl
    through linuxpy; {"error": ...} when the node cannot be queried."""
    try:
        _require_linuxpy()
        from linuxpy.video.device import Device

        from rig.drivers.sources import LinuxpyControls, fourcc_text

        with Device(path) as device:
            formats: dict[str, list[str]] = {}
            for frame_type in device.info.frame_types:
                key = fourcc_text(int(frame_type.pixel_format))
                fps = float(frame_type.max_fps) if frame_type.max_fps else 0.0
                formats.setdefault(key, []).append(f"{frame_type.width}x{frame_type.height}@{fps:g}")
            access = LinuxpyControls(device)
            controls = {}
            for name, info in access.infos().items():
                try:
                    value: Any = access.get(name)
                except OSError:
                    value = None
                controls[name] = {"value": value, "min": info.minimum, "max": info.maximum, "kind": info.kind}
            return {"driver": device.info.driver, "card": device.info.card, "formats": formats, "controls": controls}
    except (OSError, RigError, ValueError, TypeError, AttributeError) as exc:
        return {"error": f"cannot query {path}: {getattr(exc, 'strerror', None) or exc}"}
