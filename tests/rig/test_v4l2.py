"""V4L2 cameras without the hardware: MJPEG validation, control names of both kernel generations and the order of the
writes, identities, and V4L2Camera itself streaming recorded MJPEG videos through OpenCV (FFmpeg raw packets) into
the real runner and store: bytes stored as received, software sync recorded, a vanishing camera, timeouts. The
device-only parts run with RIG_HARDWARE=1."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import time
from pathlib import Path
from typing import ClassVar

import cv2
import numpy as np
import pytest

from capture.plans import light_field_plan
from capture.runner import Runner
from capture.store import CaptureStore, verify_capture
from rig.config import RigConfig
from rig.drivers.sources import ControlInfo, LinuxpySource, OpenCVSource, RawFrame
from rig.drivers.sync import SoftwareSync
from rig.drivers.usb import video_nodes
from rig.drivers.v4l2 import (
    CameraIdentity,
    CorruptFrame,
    V4L2Camera,
    check_frame_rate,
    control_writes,
    jpeg_info,
    lock_controls,
    open_v4l2_cameras,
    resolve_controls,
    resolve_identities,
    validate_mjpeg,
)
from rig.errors import (
    CameraDisconnected,
    CameraErrors,
    CameraNotFound,
    ConfigError,
    DeviceError,
    DeviceTimeout,
    FrameDropped,
    USBBandwidthError,
)
from rig.protocols import RigDevices
from rig.types import CameraId
from sim.usb_sysfs import FakeCamera, build_tree

W, H, FPS = 160, 120, 30.0
hardware = pytest.mark.skipif(os.environ.get("RIG_HARDWARE") != "1", reason="needs a V4L2 camera (RIG_HARDWARE=1)")


def jpeg(seed: int, quality: int = 85) -> bytes:
    rng = np.random.default_rng(seed)
    image = cv2.GaussianBlur(rng.integers(0, 255, (H, W, 3), dtype=np.uint8), (5, 5), 0)
    return cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes()


def record(path: Path, frames: list[bytes]) -> Path:
    """An MJPEG .avi whose packets are exactly `frames` (OpenCV's raw-video writer), as a UVC recording would be."""
    writer = cv2.VideoWriter(str(path), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"MJPG"), FPS, (W, H),
                             [cv2.VIDEOWRITER_PROP_RAW_VIDEO, 1])  # fmt: skip
    assert writer.isOpened()
    for data in frames:
        writer.write(np.frombuffer(data, np.uint8).reshape(1, -1))
    writer.release()
    return path


# --- MJPEG ----------------------------------------------------------------------------------------------------------
def test_jpeg_info_reads_the_headers_and_finds_eoi() -> None:
    data = jpeg(1)
    info = jpeg_info(data)
    assert (info.width, info.height, info.components, info.has_huffman_tables, info.end) == (W, H, 3, True, len(data))
    assert jpeg_info(data + b"\x00" * 64).end == len(data)  # UVC zero padding after EOI is allowed
    validate_mjpeg(data, W, H, "camera r0c0")


def _strip_huffman_tables(data: bytes) -> bytes:
    out, offset = bytearray(data[:2]), 2
    while data[offset + 1] != 0xDA:
        length = int.from_bytes(data[offset + 2 : offset + 4], "big")
        if data[offset + 1] != 0xC4:
            out += data[offset : offset + 2 + length]
        offset += 2 + length
    return bytes(out + data[offset:])


def test_mjpeg_without_huffman_tables_is_valid_and_reported() -> None:
    stripped = _strip_huffman_tables(jpeg(2))
    info = jpeg_info(stripped)
    assert not info.has_huffman_tables and (info.width, info.height) == (W, H)


@pytest.mark.parametrize(
    ("mangle", "reason"),
    [
        (lambda d: d[: len(d) // 2], "truncated"),
        (lambda d: b"\x00\x00" + d, "SOI"),
        (lambda d: d + b"garbage", "after its EOI"),
        (lambda d: d[:2], "SOI"),
    ],
)
def test_corrupt_frames_are_refused_naming_the_camera(mangle, reason: str) -> None:
    with pytest.raises(CorruptFrame, match=reason) as caught:
        validate_mjpeg(mangle(jpeg(3)), W, H, "camera r1c2 (/dev/video4)")
    assert "camera r1c2 (/dev/video4)" in str(caught.value)
    assert isinstance(caught.value, FrameDropped)  # a retry may succeed


def test_a_frame_of_another_size_is_refused() -> None:
    with pytest.raises(CorruptFrame, match="160x120 JPEG; 640x480 was negotiated"):
        validate_mjpeg(jpeg(4), 640, 480, "camera r0c0")


# --- controls -------------------------------------------------------------------------------------------------------
NEW_NAMES = {
    "auto_exposure": ControlInfo("auto_exposure", "menu", 0, 3, 1, 3, {1: "Manual Mode", 3: "Aperture Priority Mode"}),
    "exposure_time_absolute": ControlInfo("exposure_time_absolute", "int", 1, 5000, 1, 157),
    "exposure_dynamic_framerate": ControlInfo("exposure_dynamic_framerate", "bool", 0, 1, 1, 0),
    "white_balance_automatic": ControlInfo("white_balance_automatic", "bool", 0, 1, 1, 1),
    "white_balance_temperature": ControlInfo("white_balance_temperature", "int", 2800, 6500, 10, 4600),
    "gain": ControlInfo("gain", "int", 0, 100, 1, 0),
    "brightness": ControlInfo("brightness", "int", -64, 64, 1, 0),
}
OLD_NAMES = {
    "exposure_auto": NEW_NAMES["auto_exposure"],
    "exposure_absolute": NEW_NAMES["exposure_time_absolute"],
    "exposure_auto_priority": NEW_NAMES["exposure_dynamic_framerate"],
    "white_balance_temperature_auto": NEW_NAMES["white_balance_automatic"],
    "white_balance_temperature": NEW_NAMES["white_balance_temperature"],
    "gain": NEW_NAMES["gain"],
}


class UvcControls:
    """A UVC camera's controls as the kernel behaves: a value control is inactive (EACCES) while its auto mode is on,
    writes are quantised to the control's step, and every write is logged."""

    AUTO_OF: ClassVar[dict[str, tuple[str, ...]]] = {
        "exposure": ("exposure_time_absolute", "exposure_absolute"),
        "wb": ("white_balance_temperature",),
    }

    def __init__(self, infos: dict[str, ControlInfo]):
        self._infos = {
            n: ControlInfo(n, i.kind, i.minimum, i.maximum, i.step, i.default, i.menu) for n, i in infos.items()
        }
        self.values = {n: i.default for n, i in self._infos.items()}
        self.writes: list[tuple[str, int]] = []

    def infos(self) -> dict[str, ControlInfo]:
        return dict(self._infos)

    def _auto_on(self, name: str) -> bool:
        if name in self.AUTO_OF["exposure"]:
            auto = self.values.get("auto_exposure", self.values.get("exposure_auto", 1))
            return auto != 1
        if name in self.AUTO_OF["wb"]:
            auto = self.values.get("white_balance_automatic", self.values.get("white_balance_temperature_auto", 0))
            return auto != 0
        return False

    def get(self, name: str) -> int:
        return self.values[name]

    def set(self, name: str, value: int) -> None:
        if self._auto_on(name):
            raise OSError(errno.EACCES, "Permission denied")
        info = self._infos[name]
        self.values[name] = info.minimum + round((value - info.minimum) / info.step) * info.step
        self.writes.append((name, value))


SETTINGS = {"exposure_us": 10000.0, "gain": 4.0, "white_balance_k": 5007.0}


@pytest.mark.parametrize("names", [NEW_NAMES, OLD_NAMES], ids=["linux-5.x-names", "older-names"])
def test_controls_are_locked_auto_off_first_then_values_and_read_back(names: dict) -> None:
    resolved = resolve_controls(names)
    assert set(resolved) == {"auto_exposure", "exposure", "dynamic_framerate", "auto_white_balance", "white_balance",
                             "gain"}  # fmt: skip
    device = UvcControls(names)
    readback = lock_controls(device, SETTINGS, "camera r0c0 (/dev/video0)")
    autos = {resolved["auto_exposure"], resolved["auto_white_balance"], resolved["dynamic_framerate"]}
    order = [name for name, _ in device.writes]
    assert set(order[:3]) == autos  # every auto mode is off before any value is written
    assert readback["exposure_us"] == 10000.0  # 100 units of 100 us
    assert readback["gain"] == 4
    assert readback["white_balance_k"] == 5010  # what the device kept (its step is 10 K), not what was asked
    assert readback["auto_exposure"] == "manual" and readback["auto_white_balance"] is False
    assert readback["controls"][resolved["exposure"]] == 100


def test_writing_values_before_the_auto_modes_fails_on_a_real_uvc_device() -> None:
    """The emulated device refuses a value under its auto mode: the order above is what makes locking work."""
    device = UvcControls(NEW_NAMES)
    with pytest.raises(OSError):
        device.set("exposure_time_absolute", 100)


def test_out_of_range_settings_and_missing_manual_mode() -> None:
    with pytest.raises(ConfigError, match=r"camera r0c1: exposure_us = 900000 is outside its exposure_time_absolute "
                                          r"range 100\.\.500000"):  # fmt: skip
        control_writes({**SETTINGS, "exposure_us": 900000.0}, NEW_NAMES, "camera r0c1")
    no_manual = {**NEW_NAMES, "auto_exposure": ControlInfo("auto_exposure", "menu", 3, 3, 1, 3, {3: "Aperture"})}
    with pytest.raises(DeviceError, match="no manual exposure mode"):
        control_writes(SETTINGS, no_manual, "camera r0c1")
    # a camera without white-balance controls still locks what it has
    partial = {k: v for k, v in NEW_NAMES.items() if "white_balance" not in k}
    readback = lock_controls(UvcControls(partial), SETTINGS, "camera r0c1")
    assert readback["unsupported"] == ["auto_white_balance", "white_balance"]


# --- identities -----------------------------------------------------------------------------------------------------
def v4l2_config(tmp_path: Path, views: dict[str, dict], rows: int = 1, cols: int = 2, **cameras) -> RigConfig:
    return RigConfig().with_updates(
        rig={"backend": "v4l2", "rows": rows, "cols": cols},
        cameras={"width": W, "height": H, "fps": FPS, "views": views, **cameras},
        turntable={"enabled": False},
    )


def test_identities_by_path_and_serial(tmp_path: Path) -> None:
    sys_root, dev_root = build_tree(
        tmp_path, [FakeCamera(0, chain="1", serial="A1"), FakeCamera(2, chain="2", serial="B2")]
    )
    by_path = sorted((dev_root / "v4l" / "by-path").glob("*index0"))
    config = v4l2_config(tmp_path, {"r0c0": {"device": str(by_path[0])}, "r0c1": {"serial": "B2"}})
    identities = resolve_identities(config, video_nodes(sys_root, dev_root))
    assert identities[CameraId(0, 0)].path == str(by_path[0]) and identities[CameraId(0, 0)].exists
    assert identities[CameraId(0, 1)].path == str(dev_root / "video2") and identities[CameraId(0, 1)].by == "serial"


def test_bad_identities_are_config_errors(tmp_path: Path) -> None:
    sys_root, dev_root = build_tree(
        tmp_path, [FakeCamera(0, chain="1", serial="SAME"), FakeCamera(2, chain="2", serial="SAME")]
    )
    nodes = video_nodes(sys_root, dev_root)
    (first, _) = sorted((dev_root / "v4l" / "by-path").glob("*index0"))
    with pytest.raises(ConfigError, match=r"every position of the 1x2 grid, and 1 have no device or serial \[r0c1\]"):
        resolve_identities(v4l2_config(tmp_path, {"r0c0": {"device": str(first)}}), nodes)
    with pytest.raises(ConfigError, match=r"r0c0 and cameras\.views\.r0c1 name the same camera"):
        resolve_identities(
            v4l2_config(tmp_path, {"r0c0": {"device": str(first)}, "r0c1": {"device": str(dev_root / "video0")}}), nodes
        )
    with pytest.raises(ConfigError, match=r"matches 2 cameras.*share one serial"):
        resolve_identities(v4l2_config(tmp_path, {"r0c0": {"device": str(first)}, "r0c1": {"serial": "SAME"}}), nodes)


def test_a_missing_camera_is_named_by_grid_position_and_path(tmp_path: Path) -> None:
    sys_root, dev_root = build_tree(tmp_path, [FakeCamera(0, chain="1")])
    gone = "/dev/v4l/by-path/pci-0000:00:14.0-usb-0:9:1.0-video-index0"
    config = v4l2_config(tmp_path, {"r0c0": {"device": str(dev_root / "video0")}, "r0c1": {"device": gone}})
    with pytest.raises(CameraErrors) as caught:
        open_v4l2_cameras(config, video_nodes(sys_root, dev_root), sys_root)
    assert list(caught.value.failures) == ["r0c1"]
    error = caught.value.failures["r0c1"]
    assert isinstance(error, CameraNotFound) and isinstance(error, FileNotFoundError)
    assert "grid row 0, column 1" in str(error) and gone in str(error)


def test_the_bandwidth_plan_is_checked_before_any_stream(tmp_path: Path) -> None:
    cameras = [FakeCamera(2 * i, chain=str(i + 1)) for i in range(3)]
    sys_root, dev_root = build_tree(tmp_path, cameras)
    views = {f"r0c{i}": {"device": str(dev_root / f"video{2 * i}")} for i in range(3)}
    config = v4l2_config(tmp_path, views, cols=3, pixel_format="YUYV").with_updates(
        cameras={"width": 640, "height": 480}
    )
    opened = []
    with pytest.raises(USBBandwidthError, match=r"0000:00:14\.0 bus 1.*\[r0c0, r0c1, r0c2\]"):
        open_v4l2_cameras(config, video_nodes(sys_root, dev_root), sys_root, lambda i, s: opened.append(i))
    assert opened == []  # refused before any source was made


# --- streaming recorded videos through the camera -------------------------------------------------------------------
def recorded_rig(
    tmp_path: Path, rows: int = 2, cols: int = 3, frames: int = 12
) -> tuple[RigConfig, dict[str, list[bytes]]]:
    recordings, views = {}, {}
    for r in range(rows):
        for c in range(cols):
            view = f"r{r}c{c}"
            recordings[view] = [jpeg(1000 * r + 100 * c + k) for k in range(frames)]
            views[view] = {"device": str(record(tmp_path / f"{view}.avi", recordings[view]))}
    return v4l2_config(tmp_path, views, rows=rows, cols=cols), recordings


def devices_of(cameras: dict) -> RigDevices:
    return RigDevices("v4l2", cameras, on_close=lambda: [c.unstage() for c in cameras.values()])


def test_a_camera_streams_a_recording_as_received(tmp_path: Path) -> None:
    config, recordings = recorded_rig(tmp_path, 1, 1, frames=5)
    cameras = open_v4l2_cameras(config, [], tmp_path)
    camera = cameras[CameraId(0, 0)]
    camera.stage()
    try:
        frames = [camera.trigger().wait(2) for _ in range(7)]
    finally:
        camera.unstage()
    assert all(f.image is None and f.encoding == "jpg" for f in frames)
    for frame in frames:
        assert frame.encoded == recordings["r0c0"][frame.sequence % 5]  # the packet, byte for byte; looped at the end
    sequences = [f.sequence for f in frames]
    assert sequences == sorted(sequences) and len(set(sequences)) == 7
    steps = np.diff([f.timestamp_ns for f in frames]) / np.diff(sequences)
    assert np.allclose(steps, 1e9 / FPS, atol=2)  # stamped on the camera's schedule
    settings = camera.read_configuration()
    assert settings["recording"] is True and settings["sync"]["kind"] == "software grouping"
    assert settings["pixel_format"] == "MJPG" and settings["stored_as"] == "JPEG as received"


def test_a_capture_from_recordings_stores_every_jpeg_as_received_with_software_sync(tmp_path: Path) -> None:
    config, recordings = recorded_rig(tmp_path)
    cameras = open_v4l2_cameras(config, [], tmp_path)
    store = CaptureStore(tmp_path / "data")
    with devices_of(cameras) as devices:
        result = Runner(devices, store).run(light_field_plan(), 7)
    manifest = json.loads((result.capture_dir / "manifest.json").read_text())
    assert manifest["complete"] is True and verify_capture(result.capture_dir) == []
    assert manifest["sync"]["kind"] == "software grouping" and manifest["sync"]["tolerance_ns"] == 16_666_666
    (frameset,) = manifest["framesets"]
    assert frameset["sync"] == "software grouping" and frameset["spread_ns"] <= 1e9 / FPS
    assert len(frameset["views"]) == 6
    for view, entry in frameset["views"].items():
        stored = (result.capture_dir / entry["path"]).read_bytes()
        assert entry["path"] == f"frames/000/{view}.jpg"
        assert stored in recordings[view]  # not decoded and re-encoded
        assert entry["sha256"] == hashlib.sha256(stored).hexdigest()
        assert (
            abs(entry["sync_offset_ns"]) <= 16_666_666
            and entry["sync_frameset"] == frameset["views"]["r0c0"]["sync_frameset"]
        )
    store.close()


class Vanishing:
    """A source that loses its device after `after` frames: reads then fail as the kernel fails them (ENODEV)."""

    def __init__(self, inner, after: int):
        self.inner, self.after, self.path, self.count = inner, after, inner.path, 0

    def open(self):
        self.inner.open()

    def read(self, timeout_s: float) -> RawFrame:
        if self.count >= self.after:
            time.sleep(0.01)
            raise OSError(errno.ENODEV, "No such device")
        self.count += 1
        return self.inner.read(timeout_s)

    def close(self):
        self.inner.close()

    def negotiated(self):
        return self.inner.negotiated()

    def controls(self):
        return None


def test_a_camera_that_disappears_mid_capture_is_named_and_the_capture_kept_incomplete(tmp_path: Path) -> None:
    config, _ = recorded_rig(tmp_path, 1, 2)

    def factory(identity: CameraIdentity, settings: dict):
        source = OpenCVSource(identity.path, width=W, height=H, fps=FPS)
        return Vanishing(source, 20) if identity.view == CameraId(0, 1) else source

    cameras = open_v4l2_cameras(config, [], tmp_path, factory)
    store = CaptureStore(tmp_path / "data")
    with devices_of(cameras) as devices, pytest.raises(CameraErrors) as caught:
        Runner(devices, store, retries=1).run(_many_framesets(40), 3)
    assert list(caught.value.failures) == ["r0c1"]
    assert isinstance(caught.value.failures["r0c1"], CameraDisconnected)
    assert "camera r0c1" in str(caught.value) and "USB cables" in str(caught.value)
    manifest = json.loads((caught.value.capture_dir / "manifest.json").read_text())
    assert manifest["complete"] is False and "r0c1" in manifest["error"]
    stored = [fs for fs in manifest["framesets"] if len(fs["views"]) == 2]
    assert stored  # what was captured before the camera vanished is kept, hashes intact
    problems = verify_capture(caught.value.capture_dir)
    assert not any("sha256" in p or "missing" in p for p in problems)
    store.close()


def _many_framesets(count: int):
    from capture.plans import Acquire, CapturePlan

    return CapturePlan("lightfield", tuple(Acquire(i) for i in range(count)), f"{count} framesets")


class Silent:
    """A device that streams nothing (covered lens on some cameras, a hung hub)."""

    path = "/dev/v4l/by-path/silent"

    def open(self):
        pass

    def read(self, timeout_s: float) -> RawFrame:
        time.sleep(timeout_s)
        raise TimeoutError("nothing")

    def close(self):
        pass

    def negotiated(self):
        return {"width": W, "height": H, "fps": FPS, "pixel_format": "MJPG"}

    def controls(self):
        return None


def test_a_silent_camera_times_out_naming_view_and_path() -> None:
    identity = CameraIdentity(CameraId(2, 5), Silent.path, "device", Silent.path, True)
    settings = {"width": W, "height": H, "fps": FPS, "pixel_format": "MJPG", "read_timeout_s": 0.5,
                "exposure_us": 1e4, "gain": 1.0, "white_balance_k": 5000.0}  # fmt: skip
    camera = V4L2Camera(identity, settings, SoftwareSync([CameraId(2, 5)], FPS), Silent())
    camera._open = lambda: None  # the path is not a real node here; the rest of stage() runs
    camera.stage()
    try:
        with pytest.raises(DeviceTimeout, match=r"camera r2c5 \(/dev/v4l/by-path/silent\) delivered no frame"):
            camera.trigger().wait(2)
    finally:
        camera.unstage()


def test_corrupt_frames_in_a_recording_are_skipped_and_counted_as_drops(tmp_path: Path) -> None:
    frames = [jpeg(k) for k in range(6)]
    frames[2] = frames[2][: len(frames[2]) // 3]  # a truncated transfer
    path = record(tmp_path / "bad.avi", frames)
    identity = CameraIdentity(CameraId(0, 0), str(path), "device", str(path), True, recording=True)
    settings = {"width": W, "height": H, "fps": FPS, "pixel_format": "MJPG", "read_timeout_s": 2.0,
                "exposure_us": 1e4, "gain": 1.0, "white_balance_k": 5000.0}  # fmt: skip
    sync = SoftwareSync([CameraId(0, 0)], FPS)
    seen = []
    sync.subscribe(seen.append)
    camera = V4L2Camera(identity, settings, sync, OpenCVSource(str(path), width=W, height=H, fps=FPS, loop=False))
    camera.stage()
    deadline = time.monotonic() + 3
    while camera.read_configuration()["state"] == "streaming" and time.monotonic() < deadline:
        time.sleep(0.05)
    camera.unstage()
    assert camera.frames_unusable == 1 and camera.frames_received == 5
    assert sum(sum(fs.drops.values()) for fs in seen) == 1  # the skipped frame shows as a sequence gap
    assert isinstance(camera._error, DeviceError) and "ended after 6 frames" in str(camera._error)


def test_enospc_at_streamon_is_a_bandwidth_error_naming_the_view(tmp_path: Path) -> None:
    sys_root, dev_root = build_tree(tmp_path, [FakeCamera(0, chain="3")])
    nodes = video_nodes(sys_root, dev_root)

    class NoBandwidth(Silent):
        def open(self):
            raise OSError(errno.ENOSPC, "No space left on device")

    config = v4l2_config(tmp_path, {"r0c0": {"device": str(dev_root / "video0")}}, cols=1)
    camera = open_v4l2_cameras(config, nodes, sys_root, lambda i, s: NoBandwidth())[CameraId(0, 0)]
    with pytest.raises(USBBandwidthError, match=r"camera r0c0 .*USB 1-3 on 0000:00:14\.0 bus 1.*not a full disk"):
        camera.stage()


def test_a_mode_the_camera_does_not_offer_is_refused(tmp_path: Path) -> None:
    class Other(Silent):
        def negotiated(self):
            return {"width": 1280, "height": 720, "fps": FPS, "pixel_format": "MJPG"}

    path = tmp_path / "node"
    path.write_text("")
    identity = CameraIdentity(CameraId(0, 0), str(path), "device", str(path), True)
    settings = {"width": W, "height": H, "fps": FPS, "pixel_format": "MJPG", "read_timeout_s": 1.0,
                "exposure_us": 1e4, "gain": 1.0, "white_balance_k": 5000.0}  # fmt: skip
    camera = V4L2Camera(identity, settings, SoftwareSync([CameraId(0, 0)], FPS), Other())
    with pytest.raises(DeviceError, match="gave MJPG 1280x720 when MJPG 160x120 was asked"):
        camera.stage()


@pytest.mark.parametrize(
    ("auto_name", "focus_default"), [("focus_automatic_continuous", 30), ("focus_auto", 45)], ids=["new", "old"]
)
def test_autofocus_is_turned_off_and_focus_set_from_config_and_read_back(auto_name: str, focus_default: int) -> None:
    names = {
        **NEW_NAMES,
        auto_name: ControlInfo(auto_name, "bool", 0, 1, 1, 1),
        "focus_absolute": ControlInfo("focus_absolute", "int", 0, 250, 5, focus_default),
    }
    kept = lock_controls(UvcControls(names), SETTINGS, "camera r0c0")
    assert kept["focus"] == {"auto": False, "absolute": focus_default, "locked": True}  # unset: the lens stays put
    device = UvcControls(names)
    readback = lock_controls(device, {**SETTINGS, "focus_absolute": 62}, "camera r0c0")
    order = [name for name, _ in device.writes]
    assert order.index(auto_name) < order.index("focus_absolute")  # autofocus off before the focus is written
    assert device.writes[-1] == ("focus_absolute", 62)
    assert readback["focus"] == {"auto": False, "absolute": 60, "locked": True}  # the device's step is 5
    with pytest.raises(ConfigError, match=r"focus_absolute = 900 is outside its focus_absolute range 0\.\.250"):
        control_writes({**SETTINGS, "focus_absolute": 900}, names, "camera r0c0")
    assert lock_controls(UvcControls(NEW_NAMES), SETTINGS, "c")["focus"] == {"auto": None, "absolute": None,
                                                                             "locked": True}  # fmt: skip


def test_a_camera_running_at_another_rate_is_refused_at_open(tmp_path: Path) -> None:
    class Slower(Silent):
        def negotiated(self):
            return {"width": W, "height": H, "fps": 25.0, "pixel_format": "MJPG"}

    path = tmp_path / "node"
    path.write_text("")
    identity = CameraIdentity(CameraId(0, 0), str(path), "device", str(path), True)
    settings = {"width": W, "height": H, "fps": FPS, "pixel_format": "MJPG", "read_timeout_s": 1.0,
                "exposure_us": 1e4, "gain": 1.0, "white_balance_k": 5000.0, "fps_tolerance": 0.001}  # fmt: skip
    camera = V4L2Camera(identity, settings, SoftwareSync([CameraId(0, 0)], FPS), Slower())
    with pytest.raises(DeviceError, match=r"runs at 25 fps, not the 30 fps configured .*set cameras.fps = 25"):
        camera.stage()
    check_frame_rate(30.00003, settings, "camera r0c0")  # UVC's 333333 x 100 ns interval is 30 fps
    check_frame_rate(0.0, settings, "camera r0c0")  # a device that reports no rate is not judged


# --- the real device ------------------------------------------------------------------------------------------------
@pytest.mark.hardware
@hardware
@pytest.mark.parametrize("source_class", [LinuxpySource, OpenCVSource])
def test_a_real_camera_gives_raw_mjpeg(source_class) -> None:
    path = os.environ.get("RIG_TEST_CAMERA", "/dev/video0")
    source = source_class(path, width=640, height=480, fps=30.0)
    source.open()
    try:
        frames = [source.read(2.0) for _ in range(10)]
        controls = source.controls()
        readback = lock_controls(controls, {"exposure_us": 10000.0, "gain": 0.0, "white_balance_k": 5000.0}, path)
    finally:
        source.close()
    for frame in frames:
        info = jpeg_info(frame.data)
        assert (info.width, info.height) == (640, 480)
    assert np.all(np.diff([f.timestamp_ns for f in frames]) > 0)
    assert abs(frames[-1].timestamp_ns - time.monotonic_ns()) < 1e9  # the host's monotonic clock
    assert readback.get("auto_exposure") == "manual"
