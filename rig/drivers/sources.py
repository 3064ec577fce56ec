"""Frame sources behind the V4L2 camera: where raw frames (bytes as the device delivered them) come from.

- `LinuxpySource`: a V4L2 device through linuxpy's ioctls (the default for devices): VIDIOC_S_FMT with the pixel
  format and size together, S_PARM for the rate, a few mmap buffers, STREAMON (whose ENOSPC surfaces as an OSError),
  and per buffer the kernel's sequence number and monotonic timestamp.
- `OpenCVSource`: OpenCV's videoio. On a device (`CAP_V4L2`): FOURCC before the size (each size change resets the
  stream), CAP_PROP_BUFFERSIZE 1, CAP_PROP_CONVERT_RGB 0 so `retrieve()` returns the raw MJPEG buffer (1 x N uint8);
  the buffer's timestamp is CAP_PROP_POS_MSEC, and the sequence is estimated from it (OpenCV does not expose it nor
  STREAMON's errno). On a recorded MJPEG video (`CAP_FFMPEG` with CAP_PROP_FORMAT -1): the stored packets, replayed at
  the camera's rate.
- `ReplaySource`: recorded frames from memory, replayed at the camera's rate (tests, the capture-path bench).

Replayed sources stamp each frame with the host's monotonic clock at its scheduled time (plus optional jitter), and
keep only the newest frames when the reader falls behind (like a driver with few buffers): the skipped sequence
numbers are the drops.
"""

from __future__ import annotations

import errno
import os
import select
import stat
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

import numpy as np


@dataclass(frozen=True)
class RawFrame:
    """One frame as delivered: bytes (MJPEG as received, or raw YUYV/GREY), host monotonic ns, sequence number."""

    data: bytes
    timestamp_ns: int
    sequence: int


@dataclass(frozen=True)
class ControlInfo:
    """One V4L2 control: its name as the kernel spells it (`auto_exposure` or `exposure_auto`, by kernel version),
    kind (int, bool, menu), range and menu entries (index -> name)."""

    name: str
    kind: str = "int"
    minimum: int = 0
    maximum: int = 0
    step: int = 1
    default: int = 0
    menu: dict[int, str] = field(default_factory=dict)


class ControlAccess(Protocol):
    """Reads and writes a device's controls by name."""

    def infos(self) -> dict[str, ControlInfo]: ...

    def get(self, name: str) -> int: ...

    def set(self, name: str, value: int) -> None: ...


class FrameSource(Protocol):
    """Where a camera's frames come from. `open()` starts streaming (OSError as the device reports it); `read()`
    returns the next frame or raises TimeoutError (none within `timeout_s`), EOFError (a recording ended) or OSError."""

    path: str

    def open(self) -> None: ...

    def read(self, timeout_s: float) -> RawFrame: ...

    def close(self) -> None: ...

    def negotiated(self) -> dict[str, Any]: ...

    def controls(self) -> ControlAccess | None: ...


def is_device_node(path: str) -> bool:
    """True for a character device (a /dev/video node, or a by-path/by-id link to one)."""
    try:
        return stat.S_ISCHR(os.stat(path).st_mode)
    except OSError:
        return False


class _Pacer:
    """The schedule of a free-running camera: frame k at start + phase + k / fps on the monotonic clock."""

    def __init__(self, fps: float, phase_s: float, jitter_s: float, seed: int, max_late_frames: int = 2):
        self.period_ns = round(1e9 / fps)
        self.phase_ns = round(phase_s * 1e9)
        self.jitter_ns = round(jitter_s * 1e9)
        self.rng = np.random.default_rng(seed)
        self.max_late_frames = max_late_frames
        self.start_ns = 0
        self.next_k = 0

    def start(self) -> None:
        self.start_ns = time.monotonic_ns() + self.phase_ns
        self.next_k = 0

    def wait_next(self, timeout_s: float) -> tuple[int, int]:
        """Sleep until the next frame is due; (sequence, timestamp ns). TimeoutError if it is not due in time."""
        now = time.monotonic_ns()
        k = self.next_k
        if now - (self.start_ns + k * self.period_ns) > self.max_late_frames * self.period_ns:
            k = (now - self.start_ns) // self.period_ns  # the reader fell behind: older frames were overwritten
        due = self.start_ns + k * self.period_ns
        wait_ns = due - now
        if wait_ns > timeout_s * 1e9:
            time.sleep(timeout_s)
            raise TimeoutError("no frame due yet")
        if wait_ns > 0:
            time.sleep(wait_ns / 1e9)
        self.next_k = k + 1
        jitter = int(self.rng.integers(-self.jitter_ns, self.jitter_ns + 1)) if self.jitter_ns else 0
        return int(k), int(due + jitter)


class ReplaySource:
    """Recorded frames (bytes) replayed at `fps` from memory, looping unless `loop=False` (then EOFError)."""

    def __init__(
        self,
        frames: Sequence[bytes],
        fps: float,
        *,
        width: int,
        height: int,
        pixel_format: str = "MJPG",
        phase_s: float = 0.0,
        jitter_s: float = 0.0,
        seed: int = 0,
        loop: bool = True,
        path: str = "replay://memory",
    ):
        if not frames:
            raise ValueError("ReplaySource needs at least one frame")
        self.frames = list(frames)
        self.path = path
        self.loop = loop
        self._format = {"width": width, "height": height, "fps": fps, "pixel_format": pixel_format}
        self._pacer = _Pacer(fps, phase_s, jitter_s, seed)

    def open(self) -> None:
        self._pacer.start()

    def read(self, timeout_s: float) -> RawFrame:
        if not self.loop and self._pacer.next_k >= len(self.frames):
            raise EOFError(f"the recording {self.path} ended after {len(self.frames)} frames")
        k, stamp = self._pacer.wait_next(timeout_s)
        if not self.loop and k >= len(self.frames):
            raise EOFError(f"the recording {self.path} ended after {len(self.frames)} frames")
        return RawFrame(self.frames[k % len(self.frames)], stamp, k)

    def close(self) -> None:
        pass

    def negotiated(self) -> dict[str, Any]:
        return dict(self._format)

    def controls(self) -> ControlAccess | None:
        return None


class OpenCVSource:
    """OpenCV videoio: a V4L2 device (CAP_V4L2, raw buffers) or a recorded MJPEG video (CAP_FFMPEG, raw packets)."""

    def __init__(
        self,
        path: str,
        *,
        width: int,
        height: int,
        fps: float,
        pixel_format: str = "MJPG",
        phase_s: float = 0.0,
        seed: int = 0,
        loop: bool = True,
    ):
        self.path = path
        self.width, self.height, self.fps, self.pixel_format = width, height, fps, pixel_format
        self.loop = loop
        self.device = is_device_node(path)
        self._pacer = _Pacer(fps, phase_s, 0.0, seed)
        self._capture: Any = None
        self._first_ns: int | None = None
        self._packets = 0

    def _open_capture(self) -> Any:
        import cv2

        if self.device:
            capture = cv2.VideoCapture(self.path, cv2.CAP_V4L2)
            if not capture.isOpened():
                raise OSError(errno.ENODEV, f"OpenCV could not open {self.path} with CAP_V4L2")
            capture.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*self.pixel_format))  # before the size
            capture.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
            capture.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
            capture.set(cv2.CAP_PROP_FPS, self.fps)
            capture.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # fresh frames: at most one waits in the driver
            capture.set(cv2.CAP_PROP_CONVERT_RGB, 0)  # retrieve() gives the buffer as received
            return capture
        if not os.path.isfile(self.path):
            raise OSError(errno.ENOENT, f"no such recording: {self.path}")
        capture = cv2.VideoCapture(self.path, cv2.CAP_FFMPEG)
        if not capture.isOpened():
            raise OSError(errno.EIO, f"OpenCV (FFmpeg) could not read the recording {self.path}")
        capture.set(cv2.CAP_PROP_FORMAT, -1)  # raw mode: the stored packets, not decoded frames
        return capture

    def open(self) -> None:
        self._capture = self._open_capture()
        self._first_ns = None
        self._packets = 0
        self._pacer.start()

    def read(self, timeout_s: float) -> RawFrame:
        if self._capture is None:
            raise OSError(errno.EBADF, f"{self.path} is not open")
        if self.device:
            if not self._capture.grab():
                raise OSError(errno.EIO, f"no frame from {self.path} (grab failed)")
            import cv2

            ok, buffer = self._capture.retrieve()
            if not ok or buffer is None:
                raise OSError(errno.EIO, f"no frame from {self.path} (retrieve failed)")
            milliseconds = self._capture.get(cv2.CAP_PROP_POS_MSEC)
            stamp = round(milliseconds * 1e6) if milliseconds > 0 else time.monotonic_ns()
            if self._first_ns is None:
                self._first_ns = stamp
            sequence = round((stamp - self._first_ns) / self._pacer.period_ns)  # estimated: gaps are drops
            return RawFrame(buffer.tobytes(), stamp, sequence)
        sequence, stamp = self._pacer.wait_next(timeout_s)
        ok, packet = self._capture.read()
        if not ok:
            if not self.loop or self._packets == 0:
                raise EOFError(f"the recording {self.path} ended after {self._packets} frames")
            self._capture.release()
            self._capture = self._open_capture()
            ok, packet = self._capture.read()
            if not ok:
                raise EOFError(f"the recording {self.path} could not be read again")
        self._packets += 1
        return RawFrame(packet.tobytes(), stamp, sequence)

    def close(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None

    def negotiated(self) -> dict[str, Any]:
        if self._capture is None or not self.device:
            return {"width": self.width, "height": self.height, "fps": self.fps, "pixel_format": self.pixel_format}
        import cv2

        fourcc = int(self._capture.get(cv2.CAP_PROP_FOURCC))
        return {
            "width": int(self._capture.get(cv2.CAP_PROP_FRAME_WIDTH)),
            "height": int(self._capture.get(cv2.CAP_PROP_FRAME_HEIGHT)),
            "fps": float(self._capture.get(cv2.CAP_PROP_FPS)),
            "pixel_format": "".join(chr((fourcc >> (8 * i)) & 0xFF) for i in range(4)),
        }

    def controls(self) -> ControlAccess | None:
        return OpenCVControls(self._capture) if self.device and self._capture is not None else None


class OpenCVControls:
    """Controls through OpenCV's properties. OpenCV maps them to V4L2 control ids, which are the same under both
    generations of names; ranges are not available (the device clamps)."""

    _PROPS: ClassVar[dict[str, str]] = {
        "auto_exposure": "CAP_PROP_AUTO_EXPOSURE",
        "exposure_time_absolute": "CAP_PROP_EXPOSURE",
        "gain": "CAP_PROP_GAIN",
        "white_balance_automatic": "CAP_PROP_AUTO_WB",
        "white_balance_temperature": "CAP_PROP_WB_TEMPERATURE",
    }

    def __init__(self, capture: Any):
        self.capture = capture

    def _prop(self, name: str) -> int:
        import cv2

        return getattr(cv2, self._PROPS[name])

    def infos(self) -> dict[str, ControlInfo]:
        wide = 2**31 - 1
        out = {}
        for name in self._PROPS:
            if self.capture.get(self._prop(name)) != -1:  # OpenCV answers -1 for a control the device lacks
                kind = "menu" if name == "auto_exposure" else ("bool" if name.endswith("automatic") else "int")
                out[name] = ControlInfo(name, kind, -wide, wide, 1, 0, {1: "Manual Mode", 3: "Aperture Priority Mode"}
                                        if kind == "menu" else {})  # fmt: skip
        return out

    def get(self, name: str) -> int:
        return round(self.capture.get(self._prop(name)))

    def set(self, name: str, value: int) -> None:
        if not self.capture.set(self._prop(name), value):
            raise OSError(errno.EINVAL, f"OpenCV could not set {name} = {value}")


class LinuxpySource:
    """A V4L2 capture device through linuxpy: format, rate, `buffers` mmap buffers, STREAMON; frames with the kernel's
    sequence number and timestamp (monotonic for uvcvideo; the dequeue time otherwise)."""

    def __init__(self, path: str, *, width: int, height: int, fps: float, pixel_format: str = "MJPG", buffers: int = 2):
        self.path = path
        self.width, self.height, self.fps, self.pixel_format = width, height, fps, pixel_format
        self.buffers = buffers
        self._device: Any = None
        self._capture: Any = None

    def open(self) -> None:
        from linuxpy.video.device import BufferType, Device, VideoCapture

        device = Device(self.path, blocking=False)
        device.open()
        try:
            device.set_format(BufferType.VIDEO_CAPTURE, self.width, self.height, self.pixel_format)
            device.set_fps(BufferType.VIDEO_CAPTURE, self.fps)
            capture = VideoCapture(device, size=self.buffers)
            capture.open()  # REQBUFS, mmap, QBUF, STREAMON: ENOSPC here is USB bandwidth
        except BaseException:
            device.close()
            raise
        self._device, self._capture = device, capture

    def read(self, timeout_s: float) -> RawFrame:
        from linuxpy.video.device import BufferFlag

        if self._capture is None:
            raise OSError(errno.EBADF, f"{self.path} is not open")
        ready, _, _ = select.select((self._device,), (), (), timeout_s)
        if not ready:
            raise TimeoutError(f"no frame from {self.path} within {timeout_s:g} s")
        frame = self._capture.buffer.raw_read()
        buffer = frame.buff
        if (buffer.flags & BufferFlag.TIMESTAMP_MASK) == BufferFlag.TIMESTAMP_MONOTONIC:
            stamp = buffer.timestamp.secs * 1_000_000_000 + buffer.timestamp.usecs * 1000
        else:
            stamp = time.monotonic_ns()
        return RawFrame(bytes(frame.data), int(stamp), int(buffer.sequence))

    def close(self) -> None:
        capture, device = self._capture, self._device
        self._capture = self._device = None
        try:
            if capture is not None:
                capture.close()
        finally:
            if device is not None:
                device.close()

    def negotiated(self) -> dict[str, Any]:
        from linuxpy.video.device import BufferType

        if self._device is None:
            return {"width": self.width, "height": self.height, "fps": self.fps, "pixel_format": self.pixel_format}
        fmt = self._device.get_format(BufferType.VIDEO_CAPTURE)
        return {
            "width": int(fmt.width),
            "height": int(fmt.height),
            "fps": float(self._device.get_fps(BufferType.VIDEO_CAPTURE)),
            "pixel_format": fourcc_text(int(fmt.pixel_format)),
        }

    def controls(self) -> ControlAccess | None:
        return LinuxpyControls(self._device) if self._device is not None else None


def fourcc_text(code: int) -> str:
    return "".join(chr((code >> (8 * i)) & 0xFF) for i in range(4)).strip()


class LinuxpyControls:
    """Controls by the kernel's names (linuxpy's `config_name`) with VIDIOC_QUERY_EXT_CTRL ranges and menus;
    reads and writes go straight to VIDIOC_G_CTRL/S_CTRL (so a control made active by turning its auto mode off is
    writable at once)."""

    def __init__(self, device: Any):
        self.device = device
        self._controls: dict[str, Any] = {}

    def _load(self) -> dict[str, Any]:
        if not self._controls:
            self._controls = {c.config_name: c for c in self.device.controls.values() if hasattr(c, "config_name")}
        return self._controls

    def infos(self) -> dict[str, ControlInfo]:
        out = {}
        for name, control in self._load().items():
            kind = {"BOOLEAN": "bool", "MENU": "menu", "INTEGER_MENU": "menu"}.get(control.type.name, "int")
            menu = {int(k): str(v) for k, v in control.items()} if kind == "menu" else {}
            out[name] = ControlInfo(
                name, kind, int(control.minimum), int(control.maximum), int(control.step or 1), 0, menu
            )
        return out

    def get(self, name: str) -> int:
        from linuxpy.video.device import get_control

        return int(get_control(self.device, self._load()[name].id))

    def set(self, name: str, value: int) -> None:
        from linuxpy.video.device import set_control

        set_control(self.device, self._load()[name].id, int(value))
