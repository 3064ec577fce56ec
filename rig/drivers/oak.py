"""Luxonis OAK cameras (depthai 3.x): colour plus depth aligned to it, per frame, with the device's timestamps.

Discovery comes first: `dai.Device.getAllAvailableDevices()` lists the devices, each grid position is matched to one
by its device id (`serial` in rig.toml) or name (`device`: a USB port name or an IP), and only then is a device
opened and a pipeline built on it (`dai.Pipeline(device)`). A pipeline is never created without a device: depthai's
`dai.Pipeline()` would search for one implicitly and stall for about 11 s when there is none.

On the device: Camera CAM_A gives BGR frames at the configured size and rate with manual exposure, ISO (100 x gain)
and white balance; StereoDepth (its own mono cameras) aligned to CAM_A and scaled to the same size gives depth in
millimetres; a host-side Sync node pairs colour and depth by timestamp. `getTimestamp()` is the device time mapped
onto the host's monotonic clock (what the software sync groups by); `getTimestampDevice()` is recorded as well.

A recording (a grid position whose `device` is a directory with `color.mp4` and `depth.npy`, (N, H, W) uint16 mm)
replays through the same host-side half: ReplayVideo for colour, a host node that sends the depth recorded for each
colour frame, the same Sync. This needs no device, so the backend runs in CI.
"""

from __future__ import annotations

import datetime
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from rig.config import RigConfig
from rig.drivers.stream import StreamingCamera
from rig.drivers.sync import SoftwareSync
from rig.errors import CameraDisconnected, CameraErrors, CameraNotFound, ConfigError, DeviceError
from rig.types import CameraId, Frame

DEPTH_UNIT_M = 1e-3  # OAK depth frames are uint16 millimetres


def _dai() -> Any:
    """The depthai module; ConfigError naming the extra to install when it is missing (an optional dependency)."""
    try:
        import depthai
    except ImportError:
        raise ConfigError(
            "the oak backend (Luxonis OAK cameras) needs depthai, which is not installed; install the extra: "
            "pip install 'lightfield-rig[oak]' (or 'lightfield-rig[hardware]' for every hardware backend)"
        ) from None
    return depthai


def available_devices(dai: Any = None) -> list[dict[str, Any]]:
    """Every OAK device depthai can see (USB and network), without connecting to any."""
    dai = dai or _dai()
    out = []
    for info in dai.Device.getAllAvailableDevices():
        out.append(
            {
                "device_id": info.getDeviceId(),
                "name": info.name,
                "state": getattr(info.state, "name", str(info.state)),
                "protocol": getattr(info.protocol, "name", str(info.protocol)),
                "platform": getattr(info.platform, "name", str(info.platform)),
            }
        )
    return out


def is_recording(path: str | None) -> bool:
    return bool(path) and (Path(path) / "color.mp4").is_file() and (Path(path) / "depth.npy").is_file()


def resolve_oak_views(config: RigConfig, available: list[dict[str, Any]]) -> dict[CameraId, dict[str, Any]]:
    """Each grid position's OAK device (or recording). ConfigError for a view without an identity or two views on one
    device; CameraErrors naming every grid position whose device is not among `available`."""
    chosen: dict[CameraId, dict[str, Any]] = {}
    missing: dict[str, BaseException] = {}
    unnamed: list[str] = []
    seen: dict[str, CameraId] = {}
    for view in config.views:
        settings = config.view_settings(view)
        device, serial = settings.get("device"), settings.get("serial")
        if is_recording(device):
            chosen[view] = {"recording": str(device)}
            key = f"recording {Path(device).resolve()}"
        elif serial or device:
            wanted = str(serial or device)
            match = [d for d in available if wanted in (d["device_id"], d["name"])]
            if not match:
                found = ", ".join(f"{d['device_id']} ({d['name']})" for d in available) or "none"
                missing[str(view)] = CameraNotFound(
                    f"OAK camera {view} (grid row {view.row}, column {view.col}) is missing: no device {wanted!r} "
                    f"among those found [{found}]; check its cable (or network) and the id in rig.toml"
                )
                continue
            chosen[view] = dict(match[0])
            key = f"device {match[0]['device_id']}"
        elif len(config.views) == 1 and len(available) == 1:
            chosen[view] = dict(available[0])  # one camera, one device: no need to name it
            key = f"device {available[0]['device_id']}"
        else:
            unnamed.append(str(view))
            continue
        if key in seen:
            raise ConfigError(
                f"{config.source}: cameras.views.{seen[key]} and cameras.views.{view} name the same OAK camera "
                f"({key.split(' ', 1)[1]}); give each grid position its own device"
            )
        seen[key] = view
    if unnamed:
        raise ConfigError(
            f"{config.source}: {len(unnamed)} OAK camera(s) have no serial (device id) [{', '.join(unnamed[:8])}]; "
            "set cameras.views.<view>.serial to the device id `rig probe` lists"
        )
    if missing:
        raise CameraErrors("opening the OAK cameras", missing)
    return chosen


class OakPipeline:
    """A started depthai pipeline whose host-side Sync gives {"color", "depth"} message groups."""

    def __init__(self, pipeline: Any, queue: Any, device: Any = None, describe: dict[str, Any] | None = None):
        self.pipeline, self.queue, self.device = pipeline, queue, device
        self.description = describe or {}

    def start(self) -> None:
        self.pipeline.start()

    def get(self, timeout_s: float) -> Any:
        """The next message group, or None after `timeout_s`. Polled with tryGet() so the reader thread never waits
        inside depthai (with a blocking get() here, two replayed cameras froze the interpreter in a test run)."""
        deadline = time.monotonic() + timeout_s
        while True:
            group = self.queue.tryGet()
            if group is not None or time.monotonic() >= deadline:
                return group
            time.sleep(0.002)

    def stop(self) -> None:
        try:
            self.pipeline.stop()
        finally:
            if self.device is not None:
                self.device.close()


def _sync_node(dai: Any, pipeline: Any, fps: float) -> Any:
    sync = pipeline.create(dai.node.Sync)
    sync.setRunOnHost(True)
    sync.setSyncThreshold(datetime.timedelta(seconds=0.5 / fps))
    return sync


def device_pipeline(info: dict[str, Any], settings: dict[str, Any], dai: Any = None) -> OakPipeline:
    """Open the discovered device `info` and build colour + aligned depth on it (not started)."""
    dai = dai or _dai()
    device = dai.Device(dai.DeviceInfo(info["device_id"]))
    try:
        pipeline = dai.Pipeline(device)
        width, height, fps = settings["width"], settings["height"], settings["fps"]
        camera = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_A)
        camera.initialControl.setManualExposure(int(settings["exposure_us"]), round(100 * settings["gain"]))
        camera.initialControl.setManualWhiteBalance(int(settings["white_balance_k"]))
        color = camera.requestOutput((width, height), dai.ImgFrame.Type.BGR888i, fps=fps)
        stereo = pipeline.create(dai.node.StereoDepth).build(autoCreateCameras=True, fps=fps)
        stereo.setDepthAlign(dai.CameraBoardSocket.CAM_A)
        stereo.setOutputSize(width, height)
        sync = _sync_node(dai, pipeline, fps)
        color.link(sync.inputs["color"])
        stereo.depth.link(sync.inputs["depth"])
        queue = sync.out.createOutputQueue(maxSize=4, blocking=False)
        facts = {"device_id": info["device_id"], "name": info.get("name"), "usb_speed": str(device.getUsbSpeed())}
        return OakPipeline(pipeline, queue, device, facts)
    except BaseException:
        device.close()
        raise


def replay_pipeline(recording: str, settings: dict[str, Any], dai: Any = None) -> OakPipeline:
    """The host-side half on a recording: ReplayVideo (colour) and the recorded depth of each colour frame, paired by
    the same host Sync (no device needed)."""
    dai = dai or _dai()
    folder = Path(recording)
    depth = np.load(folder / "depth.npy")
    if depth.ndim != 3 or depth.dtype != np.uint16:
        raise ConfigError(
            f"{folder / 'depth.npy'}: expected (N, H, W) uint16 millimetres, got {depth.shape} {depth.dtype}"
        )
    pipeline = dai.Pipeline(False)  # host only: no device is searched for
    replay = pipeline.create(dai.node.ReplayVideo)
    replay.setReplayVideoFile(str(folder / "color.mp4"))
    replay.setOutFrameType(dai.ImgFrame.Type.BGR888i)
    replay.setFps(settings["fps"])
    replay.setLoop(True)
    depth_node = pipeline.create(_depth_replay_class(dai)).build(replay.out, depth)
    sync = _sync_node(dai, pipeline, settings["fps"])
    replay.out.link(sync.inputs["color"])
    depth_node.out.link(sync.inputs["depth"])
    queue = sync.out.createOutputQueue(maxSize=4, blocking=False)
    return OakPipeline(pipeline, queue, None, {"recording": str(folder), "frames": int(depth.shape[0])})


_DEPTH_REPLAY: Any = None


def _depth_replay_class(dai: Any) -> Any:
    """A host node that answers each colour frame with the recorded depth frame of its sequence number, with the
    colour frame's stamps. A HostNode (depthai calls `process` with the GIL taken only for the call): a
    ThreadedHostNode blocking in get() held the GIL while it waited, and froze the interpreter when frames stopped."""
    global _DEPTH_REPLAY
    if _DEPTH_REPLAY is not None:
        return _DEPTH_REPLAY

    class DepthReplay(dai.node.HostNode):
        # No annotations on these methods: depthai reads process()'s annotations as message types, and this module's
        # `from __future__ import annotations` would make them strings.
        frames = None

        def build(self, color, frames):  # type: ignore[no-untyped-def]
            self.frames = frames
            self.link_args(color)
            return self

        def process(self, color):  # type: ignore[no-untyped-def]
            assert self.frames is not None
            depth = self.frames[color.getSequenceNum() % len(self.frames)]
            frame = dai.ImgFrame()
            frame.setFrame(depth)
            frame.setWidth(depth.shape[1])
            frame.setHeight(depth.shape[0])
            frame.setType(dai.ImgFrame.Type.RAW16)
            frame.setTimestamp(color.getTimestamp())
            frame.setTimestampDevice(color.getTimestampDevice())
            frame.setSequenceNum(color.getSequenceNum())
            return frame

    _DEPTH_REPLAY = DepthReplay
    return DepthReplay


def _ns(delta: datetime.timedelta) -> int:
    return (delta.days * 86_400 + delta.seconds) * 1_000_000_000 + delta.microseconds * 1000


class OakCamera(StreamingCamera):
    """One OAK camera of the array (rig.protocols.Camera): colour (BGR, stored as PNG) + aligned depth (metres)."""

    def __init__(
        self, view: CameraId, settings: dict[str, Any], sync: SoftwareSync, make_pipeline: Callable[[], OakPipeline],
        identity: dict[str, Any],
    ):  # fmt: skip
        where = f"OAK camera {view} ({identity.get('device_id') or identity.get('recording')})"
        super().__init__(view, sync, settings["read_timeout_s"], where)
        self.settings = settings
        self.identity = identity
        self._make_pipeline = make_pipeline
        self._pipeline: OakPipeline | None = None
        self._readback: dict[str, Any] = {}

    @property
    def name(self) -> str:
        return f"oak-camera-{self.view}"

    def _open(self) -> None:
        try:
            self._pipeline = self._make_pipeline()
            self._pipeline.start()
        except RuntimeError as exc:  # depthai reports connection failures as RuntimeError
            raise CameraDisconnected(f"{self.where} could not be started: {exc}") from None

    def _next_frame(self, timeout_s: float) -> Frame:
        assert self._pipeline is not None
        dai = _dai()
        try:
            group = self._pipeline.get(timeout_s)
        except dai.MessageQueue.QueueException:
            raise CameraDisconnected(f"{self.where}: its pipeline stopped (device lost?)") from None
        except RuntimeError as exc:
            raise CameraDisconnected(f"{self.where} disconnected: {exc}") from None
        if group is None:
            raise TimeoutError(f"no frame from {self.where}")
        color, depth = group["color"], group["depth"]
        if color is None or depth is None:
            raise DeviceError(f"{self.where}: the sync gave a group without colour or depth")
        image = color.getCvFrame()
        depth_m = depth.getFrame().astype(np.float32) * np.float32(DEPTH_UNIT_M)
        self._readback = {
            "exposure_us": color.getExposureTime().total_seconds() * 1e6,
            "iso": int(color.getSensitivity()),
            "white_balance_k": int(color.getColorTemperature()),
        }
        metadata = {
            "device_timestamp_ns": _ns(color.getTimestampDevice()),
            "depth_offset_ns": _ns(depth.getTimestamp()) - _ns(color.getTimestamp()),
            **{f"read_{k}": v for k, v in self._readback.items()},
        }
        return Frame(self.view, image, _ns(color.getTimestamp()), int(color.getSequenceNum()), depth_m,
                     metadata=metadata)  # fmt: skip

    def _close(self) -> None:
        if self._pipeline is not None:
            pipeline, self._pipeline = self._pipeline, None
            pipeline.stop()

    def _configuration(self) -> dict[str, Any]:
        s = self.settings
        out = {
            "device": self.identity.get("recording") or self.identity.get("device_id"),
            "oak": {k: v for k, v in self.identity.items()},
            "width": s["width"],
            "height": s["height"],
            "fps": s["fps"],
            "pixel_format": "BGR888 (stored as PNG) + depth uint16 mm",
            "requested": {
                "exposure_us": s["exposure_us"],
                "iso": round(100 * s["gain"]),
                "white_balance_k": s["white_balance_k"],
            },
            "depth": "StereoDepth aligned to CAM_A",
        }
        out.update(self._readback)
        if self._pipeline is not None:
            out["pipeline"] = self._pipeline.description
        return out


def open_oak_cameras(config: RigConfig, dai: Any = None) -> dict[CameraId, OakCamera]:
    """The OAK cameras of `config`'s grid: discovery first (no device, no pipeline), every view matched, one
    SoftwareSync across them (OAK devices without a sync cable are free-running)."""
    needs_devices = any(not is_recording(config.view_settings(v).get("device")) for v in config.views)
    available = available_devices(dai) if needs_devices else []
    if needs_devices and not available:
        raise CameraErrors(
            "opening the OAK cameras",
            {
                str(v): CameraNotFound(
                    f"OAK camera {v} (grid row {v.row}, column {v.col}): depthai found no OAK device; check the USB "
                    "cable (or the network) and power; no pipeline was started"
                )
                for v in config.views
                if not is_recording(config.view_settings(v).get("device"))
            },
        )
    chosen = resolve_oak_views(config, available)
    rates = {config.view_settings(v)["fps"] for v in chosen}
    if len(rates) > 1:
        raise ConfigError(f"{config.source}: software sync needs one frame rate for every camera (got {sorted(rates)})")
    sync = SoftwareSync(list(chosen), rates.pop())
    cameras = {}
    for view, identity in chosen.items():
        settings = config.view_settings(view)

        def make(identity: dict[str, Any] = identity, settings: dict[str, Any] = settings) -> OakPipeline:
            if "recording" in identity:
                return replay_pipeline(identity["recording"], settings, dai)
            return device_pipeline(identity, settings, dai)

        cameras[view] = OakCamera(view, settings, sync, make, identity)
    return cameras
