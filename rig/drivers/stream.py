"""The shell shared by free-running cameras (V4L2, OAK): a reader thread per camera pushes every frame into the
rig's SoftwareSync, and `trigger()` asks the sync for this view's frame of the next frameset."""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

from rig.drivers.sync import SoftwareSync
from rig.errors import CameraDisconnected, DeviceError, DeviceTimeout, FrameDropped, RigError
from rig.protocols import Status
from rig.types import CameraId, Frame

log = logging.getLogger(__name__)
_POLL_S = 0.2
STALL_SHARE = 0.8  # a stalled stream is reported after this share of read_timeout_s, before the runner's own wait


class StreamingCamera:
    """Base of the free-running cameras (implements rig.protocols.Camera with the subclass's `_open`, `_next_frame`,
    `_close` and `_configuration`).

    `_next_frame(timeout_s)` returns a Frame, raises TimeoutError when none came in time, FrameDropped for a frame
    that arrived unusable (skipped; the sync sees the gap), or another RigError that ends the stream (the view's
    waiting and later triggers fail with it: a vanished camera is CameraDisconnected naming the view).
    """

    def __init__(self, view: CameraId, sync: SoftwareSync, read_timeout_s: float, where: str):
        self.view = view
        self.sync = sync
        self.read_timeout_s = float(read_timeout_s)
        self.where = where  # "camera r0c0 (/dev/v4l/by-path/...)" for messages
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self._last: Frame | None = None
        self._staged = False
        self.frames_received = 0
        self.frames_unusable = 0

    # --- subclass hooks ---------------------------------------------------------------------------------------------
    def _open(self) -> None:
        raise NotImplementedError

    def _next_frame(self, timeout_s: float) -> Frame:
        raise NotImplementedError

    def _close(self) -> None:
        raise NotImplementedError

    def _configuration(self) -> dict[str, Any]:
        raise NotImplementedError

    # --- the Camera protocol ----------------------------------------------------------------------------------------
    @property
    def camera_id(self) -> CameraId:
        return self.view

    def stage(self) -> None:
        """Start streaming (controls locked and read back by the subclass) and the reader thread."""
        if self._staged:
            return
        self._error = None
        self._open()
        self._stop.clear()
        self._staged = True
        self._thread = threading.Thread(target=self._reader, name=f"camera-{self.view}", daemon=True)
        self._thread.start()

    def unstage(self) -> None:
        """Stop the reader and release the device."""
        if not self._staged:
            return
        self._staged = False
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=max(2.0, 2 * _POLL_S))
            self._thread = None
        self._close()

    def trigger(self) -> Status:
        """The view's frame of the next software frameset (free-running cameras cannot be triggered one by one)."""
        if self._error is not None:
            return _failed(self._error)
        if not self._staged:
            return _failed(DeviceError(f"{self.where} is not streaming; stage() it before triggering"))
        status = self.sync.request(self.view)
        status.add_callback(self._remember)
        return status

    def read(self) -> Frame:
        if self._last is None:
            raise DeviceError(f"{self.where}: read() before any frame was delivered")
        return self._last

    def read_configuration(self) -> dict[str, Any]:
        state = "failed" if self._error is not None else ("streaming" if self._staged else "idle")
        if isinstance(self._error, CameraDisconnected):
            state = "disconnected"
        return {
            **self._configuration(),
            "read_timeout_s": self.read_timeout_s,
            "sync": self.sync.describe(),
            "state": state,
        }

    # --- the reader -------------------------------------------------------------------------------------------------
    def _remember(self, status: Status) -> None:
        if status.success:
            self._last = status.wait(0)

    def _reader(self) -> None:
        last_frame = time.monotonic()
        stalled = False
        while not self._stop.is_set():
            try:
                frame = self._next_frame(_POLL_S)
            except TimeoutError:
                if not stalled and time.monotonic() - last_frame > STALL_SHARE * self.read_timeout_s:
                    stalled = True
                    self.sync.fail(
                        self.view,
                        DeviceTimeout(
                            f"{self.where} delivered no frame for {time.monotonic() - last_frame:.1f} s "
                            f"(read_timeout_s {self.read_timeout_s:g}); check its cable, its light and its exposure"
                        ),
                    )
                continue
            except FrameDropped as exc:
                self.frames_unusable += 1
                log.warning("%s", exc)
                continue
            except RigError as exc:
                if self._stop.is_set():
                    break
                self._error = exc
                log.error("%s", exc)
                self.sync.fail(self.view, exc)
                return
            except Exception as exc:  # a library error: end the stream visibly, never die silently
                self._error = DeviceError(f"{self.where}: {type(exc).__name__}: {exc}")
                log.exception("reader of %s failed", self.where)
                self.sync.fail(self.view, self._error)
                return
            last_frame = time.monotonic()
            stalled = False
            self.frames_received += 1
            self.sync.push(self.view, frame)


def _failed(error: BaseException) -> Status:
    status = Status("camera trigger")
    status.set_exception(error)
    return status
