"""Device protocols: small capabilities (bluesky/ophyd style) that hardware and simulated devices both implement.

A long operation returns a `Status` the caller can wait on, cancel, or time out.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

from rig.errors import CaptureAborted, DeviceTimeout
from rig.types import CameraId, Frame


class Status:
    """The completion of one long device operation (a move, an exposure).

    Thread-safe: the device finishes it with `set_finished()` or `set_exception()`; callers `wait()`, `cancel()`, or
    register callbacks. `cancel()` asks the device to stop (through the `on_cancel` hook) and completes the status with
    CaptureAborted.
    """

    def __init__(self, description: str = "", on_cancel: Callable[[], None] | None = None):
        self.description = description
        self._done = threading.Event()
        self._lock = threading.Lock()
        self._exception: BaseException | None = None
        self._result: Any = None
        self._callbacks: list[Callable[[Status], None]] = []
        self._on_cancel = on_cancel

    @classmethod
    def finished(cls, result: Any = None, description: str = "") -> Status:
        status = cls(description)
        status.set_finished(result)
        return status

    @property
    def done(self) -> bool:
        return self._done.is_set()

    @property
    def success(self) -> bool:
        return self.done and self._exception is None

    def exception(self) -> BaseException | None:
        return self._exception

    def set_finished(self, result: Any = None) -> None:
        self._complete(result, None)

    def set_exception(self, exception: BaseException) -> None:
        self._complete(None, exception)

    def _complete(self, result: Any, exception: BaseException | None) -> None:
        with self._lock:
            if self._done.is_set():
                return
            self._result, self._exception = result, exception
            self._done.set()
            callbacks, self._callbacks = self._callbacks, []
        for callback in callbacks:
            callback(self)

    def add_callback(self, callback: Callable[[Status], None]) -> None:
        """Call `callback(status)` once it is done (at once if it already is)."""
        with self._lock:
            if not self._done.is_set():
                self._callbacks.append(callback)
                return
        callback(self)

    def wait_done(self, timeout: float | None = None) -> bool:
        """Block until done or `timeout` seconds pass; True when done. Never raises the device's error."""
        return self._done.wait(timeout)

    def wait(self, timeout: float | None = None) -> Any:
        """Block until done; return the result or raise the device's error. DeviceTimeout after `timeout` seconds."""
        if not self._done.wait(timeout):
            raise DeviceTimeout(f"{self.description or 'device operation'} did not finish within {timeout:g} s")
        if self._exception is not None:
            raise self._exception
        return self._result

    def cancel(self) -> None:
        """Ask the device to stop; the status completes with CaptureAborted unless it already finished."""
        if self.done:
            return
        if self._on_cancel is not None:
            self._on_cancel()
        self.set_exception(CaptureAborted(f"{self.description or 'device operation'} was cancelled"))


@runtime_checkable
class Named(Protocol):
    @property
    def name(self) -> str: ...


@runtime_checkable
class Triggerable(Protocol):
    """Starts an acquisition; the status completes when the data can be read."""

    def trigger(self) -> Status: ...


@runtime_checkable
class Readable(Protocol):
    """Returns the data of the last completed acquisition."""

    def read(self) -> Any: ...


@runtime_checkable
class Movable(Protocol):
    """Moves to a set point; the status completes when the device has arrived (not when the command was queued)."""

    def set(self, value: float) -> Status: ...


@runtime_checkable
class Locatable(Protocol):
    """Reports where a movable device is now."""

    def locate(self) -> float: ...


@runtime_checkable
class Stoppable(Protocol):
    """Stops motion or acquisition as soon as possible; `emergency=True` for an e-stop (no controlled ramp)."""

    def stop(self, emergency: bool = False) -> None: ...


@runtime_checkable
class Homable(Protocol):
    def home(self) -> Status: ...


@runtime_checkable
class Configurable(Protocol):
    """Reports its settings as read back from the device (what goes into the manifest)."""

    def read_configuration(self) -> dict[str, Any]: ...


@runtime_checkable
class Stageable(Protocol):
    """Opened before a capture and released after (streams on/off, ports opened)."""

    def stage(self) -> None: ...

    def unstage(self) -> None: ...


@runtime_checkable
class Camera(Named, Triggerable, Readable, Configurable, Stageable, Protocol):
    """One camera of the array: trigger an exposure, then read the Frame."""

    @property
    def camera_id(self) -> CameraId: ...

    def read(self) -> Frame: ...


@runtime_checkable
class Turntable(Named, Movable, Locatable, Stoppable, Homable, Protocol):
    """The rotary stage, in degrees."""

    def status(self) -> dict[str, Any]: ...


@runtime_checkable
class GroundTruthSource(Protocol):
    """What a simulated backend knows exactly, for the capture's `ground_truth/` folder (hardware has none)."""

    def calibration_json(self) -> dict[str, Any]:
        """The true cameras in calibration.json's schema."""
        ...

    def scene_info(self) -> dict[str, Any]:
        """JSON-ready facts about the scene (name, description, e.g. a board's pose)."""
        ...

    def scene_mesh(self) -> Any:
        """The scene as one TriangleMesh in the table frame."""
        ...

    def T_rig_table(self, turntable_deg: float) -> Any:
        """The table frame's pose in the rig frame (a Transform) at a table angle."""
        ...

    def T_table_scene(self, settings: dict[str, float]) -> Any:
        """Where the scene's own frame sits on the table (a Transform) for the given device settings."""
        ...


class RigDevices:
    """The devices of one rig as the runner uses them: cameras by grid position, an optional turntable, and (for the
    sim) a ground-truth source. `close()` releases everything."""

    def __init__(
        self,
        backend: str,
        cameras: dict[CameraId, Camera],
        turntable: Turntable | None = None,
        ground_truth: GroundTruthSource | None = None,
        on_close: Callable[[], None] | None = None,
        extras: dict[str, Movable] | None = None,
    ):
        self.backend = backend
        self.extras = dict(extras or {})  # other movable devices by name (e.g. the sim's "board" holder)
        self.cameras = dict(sorted(cameras.items()))
        self.turntable = turntable
        self.ground_truth = ground_truth
        self._on_close = on_close

    def describe(self) -> dict[str, Any]:
        """Every device with its state, for `rig probe` and the daemon."""
        return {
            "backend": self.backend,
            "cameras": {str(view): camera.read_configuration() for view, camera in self.cameras.items()},
            "turntable": None if self.turntable is None else {"name": self.turntable.name, **self.turntable.status()},
        }

    def close(self) -> None:
        if self._on_close is not None:
            self._on_close()
            self._on_close = None

    def __enter__(self) -> RigDevices:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
