"""Core types, errors and the Status object."""

from __future__ import annotations

import threading
import time

import pytest

from rig.errors import CameraErrors, CaptureAborted, ConfigError, DeviceTimeout, DiskFull, RigError
from rig.protocols import Camera, Status, Turntable
from rig.types import CameraId, grid_ids


def test_camera_ids() -> None:
    assert str(CameraId(2, 7)) == "r2c7"
    assert CameraId.parse("r5c0") == CameraId(5, 0)
    ids = grid_ids(6, 8)
    assert len(ids) == 48 and ids == sorted(ids) and str(ids[8]) == "r1c0"  # row-major
    for bad in ["r1", "c1r2", "r-1c0", "", "R1C2"]:
        with pytest.raises(ConfigError, match="camera id"):
            CameraId.parse(bad)


def test_errors_are_also_the_builtin_they_mean() -> None:
    assert issubclass(ConfigError, ValueError) and issubclass(ConfigError, RigError)
    assert issubclass(DeviceTimeout, TimeoutError)
    assert issubclass(DiskFull, OSError)
    error = CameraErrors("frameset 0", {"r1c1": DeviceTimeout("late"), "r0c2": OSError("gone")})
    assert list(error.failures) == ["r0c2", "r1c1"]
    assert "r0c2" in str(error) and "r1c1" in str(error) and "2 camera(s)" in str(error)


def test_status_completion_from_another_thread() -> None:
    status = Status("exposure")
    seen = []
    status.add_callback(lambda s: seen.append(s.success))
    threading.Timer(0.05, status.set_finished, args=(42,)).start()
    assert status.wait(2.0) == 42
    assert seen == [True]


def test_status_timeout_error_and_cancel() -> None:
    with pytest.raises(DeviceTimeout, match="move"):
        Status("move").wait(0.01)
    failing = Status()
    failing.set_exception(OSError("broken"))
    with pytest.raises(OSError, match="broken"):
        failing.wait(0)
    cancelled = []
    status = Status("move", on_cancel=lambda: cancelled.append(time.monotonic()))
    status.cancel()
    assert cancelled and status.done and not status.success
    with pytest.raises(CaptureAborted):
        status.wait(0)


def test_sim_devices_satisfy_the_protocols(config) -> None:
    from sim.rig import build_sim_rig
    from sim.scene import Scene

    with build_sim_rig(config, Scene("empty", ())) as devices:
        assert all(isinstance(c, Camera) for c in devices.cameras.values())
        assert isinstance(devices.turntable, Turntable)
