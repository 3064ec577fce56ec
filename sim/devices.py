"""Simulated devices implementing the `rig.protocols`: cameras that render the world, and the turntable.

Renders run on a shared thread pool (Embree and most of NumPy release the GIL), so triggering all cameras and then
waiting renders the array in parallel, as a synchronised trigger would expose it.
"""

from __future__ import annotations

import threading
import time
import zlib
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from rig.config import RigConfig
from rig.errors import CameraDisconnected, CaptureAborted, DeviceError, FrameDropped, TurntableAlarm
from rig.geometry.transforms import Transform, rotation_about_axis, rotation_from_rvec
from rig.protocols import Status
from rig.types import CameraId, Frame
from sim.array import TABLE_AXIS_WORLD, SimArray
from sim.render import SceneRenderer
from sim.scene import Scene
from sim.sensor import expose

# A trigger call this long after the one before starts a new pulse (SimWorld.trigger_pulse_ns): longer than a busy
# host holds up a burst of calls (40 ms measured). Consecutive framesets are told apart by the cameras themselves (a
# camera's second call takes a new pulse); this only separates calls for other cameras that come much later.
PULSE_GAP_NS = 100_000_000


class SimWorld:
    """The shared state of the simulated lab: the array, the scene on the table, the table angle, the render pool."""

    def __init__(self, config: RigConfig, array: SimArray, scene: Scene, workers: int | None = None):
        self.config = config
        self.array = array
        self.scene = scene
        self.renderer = SceneRenderer(scene, config.sim.background_bgr, config.sim.antialias)
        self.table_deg = 0.0
        self.scene_pose = Transform.identity()  # T_table_scene: where a holder put the scene on the table
        # Sensor noise is drawn per (seed, camera, trigger, scene): two captures of different scenes (a subject and
        # the empty rig's background plate) must not share one noise pattern, as no two real exposures do.
        self.noise_key = zlib.crc32(scene.name.encode())
        self._lock = threading.Lock()
        self._pulse_ns = 0
        self._pulse_last_call_ns = 0
        self._pulse_views: set[int] = set()
        _single_threaded_blas()
        self.executor = ThreadPoolExecutor(max_workers=workers or _cpu_count(), thread_name_prefix="sim-render")

    def render(
        self,
        view: CameraId,
        table_deg: float,
        scene_pose: Transform | None = None,
        mount_error: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Noiseless colour (H, W, 3) float32, depth (H, W) float32 metres and mask (H, W) bool of one camera, with
        the table at `table_deg`, the scene at `scene_pose` (T_table_scene, identity by default) on it, and the
        camera turned by `mount_error` (3, 3) about its centre (a loose mount; the ground truth does not move)."""
        truth = self.array.cameras[view]
        T_table_scene = scene_pose or Transform.identity()
        T_rig_scene = self.array.T_rig_table(table_deg) @ T_table_scene
        R_scene_world = T_table_scene.R.T @ rotation_about_axis(TABLE_AXIS_WORLD, np.radians(table_deg)).T
        T_cam_scene = truth.camera.T_cam_rig @ T_rig_scene
        if mount_error is not None:
            T_cam_scene = Transform(mount_error, np.zeros(3)) @ T_cam_scene
        rendered = self.renderer.render(truth.camera, T_cam_scene, R_scene_world)
        return rendered.color, rendered.depth, rendered.mask

    def trigger_pulse_ns(self, camera: int) -> int:
        """The time of the trigger pulse camera `camera` (its index) takes: the sim array is hardware-triggered, so
        the cameras of one burst of trigger calls share one pulse (their timestamps then differ by exposure jitter
        only). A camera that already took the current pulse starts the next one (no camera exposes twice on one
        pulse), and so does a call PULSE_GAP_NS after the one before. It was a 10 ms window counted from a burst's
        first call: on a busy host (two test processes on 2 cores) one burst of six calls was measured to take 30-40
        ms, with gaps of up to 40 ms between calls, and split into pulses that no hardware trigger gives."""
        now = time.monotonic_ns()
        with self._lock:
            if now - self._pulse_last_call_ns > PULSE_GAP_NS or camera in self._pulse_views:
                self._pulse_ns = now
                self._pulse_views = set()
            self._pulse_last_call_ns = now
            self._pulse_views.add(camera)
            return self._pulse_ns

    def close(self) -> None:
        self.executor.shutdown(wait=True, cancel_futures=True)


def _single_threaded_blas() -> None:
    """The sim parallelises over views, one render per core. A multi-threaded BLAS under each render (its threads spin
    between calls) oversubscribes the cores: measured here, 48 views took 2.0 s with OpenBLAS threads and 1.5 s
    without. BLAS thread pools are process-wide, so this limits the whole process."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1, user_api="blas")


def _cpu_count() -> int:
    import os

    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))


class SimCamera:
    """One simulated camera (implements rig.protocols.Camera)."""

    def __init__(self, world: SimWorld, view: CameraId, index: int):
        self.world = world
        self.view = view
        self.index = index
        self.settings = world.config.view_settings(view)
        self.sequence = 0
        self._last: Status | None = None
        faults = world.config.sim.faults
        self._disconnects_after = faults.disconnect_after if str(view) in faults.disconnect else None
        self._staged = False

    @property
    def name(self) -> str:
        return f"sim-camera-{self.view}"

    @property
    def camera_id(self) -> CameraId:
        return self.view

    def stage(self) -> None:
        self._staged = True

    def unstage(self) -> None:
        self._staged = False

    def read_configuration(self) -> dict[str, Any]:
        """The settings as the sim device reports them (what a real driver reads back)."""
        connected = self._disconnects_after is None or self.sequence < self._disconnects_after
        return {
            "device": f"sim://camera/{self.view}",
            "width": self.settings["width"],
            "height": self.settings["height"],
            "fps": self.settings["fps"],
            "pixel_format": "RGB24 (sim, stored as PNG)",
            "exposure_us": self.settings["exposure_us"],
            "gain": self.settings["gain"],
            "white_balance_k": self.settings["white_balance_k"],
            "read_timeout_s": self.settings["read_timeout_s"],
            "state": "streaming" if self._staged else ("idle" if connected else "disconnected"),
        }

    def trigger(self) -> Status:
        """Expose one frame at the table's current angle; the status completes with the Frame."""
        sequence = self.sequence
        self.sequence += 1
        trigger_ns = self.world.trigger_pulse_ns(self.index)  # first: a dropped frame was exposed on its pulse too
        status = Status(f"exposure of camera {self.view}")
        if self._disconnects_after is not None and sequence >= self._disconnects_after:
            status.set_exception(CameraDisconnected(f"camera {self.view} disconnected (sim fault: device vanished)"))
            self._last = status
            return status
        sim = self.world.config.sim
        rng = np.random.default_rng([sim.seed, 0xF4A3E, self.index, sequence])
        if sim.timing.drop_rate and rng.random() < sim.timing.drop_rate:
            status.set_exception(FrameDropped(f"camera {self.view} delivered no frame for trigger {sequence}"))
            self._last = status
            return status
        jitter_ns = int(rng.normal(0.0, sim.timing.jitter_us * 1e3))
        table_deg = self.world.table_deg
        scene_pose = self.world.scene_pose
        mount_error = None
        if str(self.view) in sim.faults.loose:
            mount_error = rotation_from_rvec(rng.normal(0.0, np.radians(sim.faults.loose_deg), 3))
        exposure_scale = sim.exposure * self.settings["exposure_us"] / 10000.0 * self.settings["gain"]

        def work() -> None:
            try:
                color, depth, mask = self.world.render(self.view, table_deg, scene_pose, mount_error)
                truth = self.world.array.cameras[self.view]
                noise_rng = np.random.default_rng([sim.seed, 0x5E5502, self.index, sequence, self.world.noise_key])
                image = expose(color, truth.color_gain, truth.color_offset, exposure_scale, sim.noise_sigma, noise_rng)
                frame = Frame(
                    camera=self.view,
                    image=image,
                    timestamp_ns=trigger_ns + int(self.settings["exposure_us"] * 500) + jitter_ns,
                    sequence=sequence,
                    depth=depth if sim.depth else None,
                    metadata={"turntable_deg": table_deg},
                    truth={"depth": depth, "mask": mask},
                )
                status.set_finished(frame)
            except BaseException as exc:  # reported through the status, never lost in the pool
                status.set_exception(exc if isinstance(exc, Exception) else DeviceError(str(exc)))

        self.world.executor.submit(work)
        self._last = status
        return status

    def read(self) -> Frame:
        """The frame of the last completed trigger."""
        if self._last is None:
            raise DeviceError(f"camera {self.view}: read() before any trigger()")
        return self._last.wait(self.settings["read_timeout_s"])


class SimTurntable:
    """The simulated turntable (implements rig.protocols.Turntable), in degrees, with optional alarm fault."""

    def __init__(self, world: SimWorld):
        self.world = world
        self.homed = False
        self.state = "idle"
        self._alarm_deg = world.config.sim.faults.turntable_alarm_deg
        self._speed = world.config.sim.timing.degrees_per_s
        self._moving: Status | None = None
        self._cancel = threading.Event()

    @property
    def name(self) -> str:
        return "sim-turntable"

    def locate(self) -> float:
        return self.world.table_deg

    def status(self) -> dict[str, Any]:
        return {"state": self.state, "homed": self.homed, "position_deg": self.world.table_deg, "port": "sim://"}

    def home(self) -> Status:
        if self.state == "estop":
            return _failed(TurntableAlarm("turntable is e-stopped; clear the e-stop before homing"))
        self.world.table_deg = 0.0
        self.homed = True
        self.state = "idle"
        return Status.finished(0.0, "turntable homing")

    def set(self, value: float) -> Status:
        """Move to `value` degrees (absolute)."""
        if self.state in ("alarm", "estop"):
            return _failed(TurntableAlarm(f"turntable is in {self.state} state; home it (rig turntable home) first"))
        if not self.homed:
            return _failed(
                TurntableAlarm(
                    "turntable is not homed; the simulated table starts unhomed in every command, so home it in the "
                    "same run: rig turntable move DEG --home (a capture homes it by itself)"
                )
            )
        if self._moving is not None and not self._moving.done:
            self._moving.cancel()  # a new set point replaces the move in progress
        start = self.world.table_deg
        target = float(value)
        cancel = threading.Event()  # one per move, so a finished move's thread can never be revived
        status = Status(f"turntable move to {target:g} deg", on_cancel=cancel.set)
        self._cancel = cancel
        if self._alarm_deg is not None and min(start, target) <= self._alarm_deg <= max(start, target):
            self.world.table_deg = self._alarm_deg
            self.state = "alarm"
            self.homed = False
            status.set_exception(TurntableAlarm(f"turntable alarm at {self._alarm_deg:g} deg (sim fault: hard limit)"))
            return status
        if self._speed <= 0:
            self.world.table_deg = target
            status.set_finished(target)
            return status
        self.state = "moving"

        def move() -> None:
            duration = abs(target - start) / self._speed
            began = time.monotonic()
            while not cancel.is_set():
                fraction = min((time.monotonic() - began) / duration, 1.0) if duration else 1.0
                self.world.table_deg = start + (target - start) * fraction
                if fraction >= 1.0:
                    self.state = "idle"
                    status.set_finished(target)
                    return
                time.sleep(0.01)
            if self.state == "moving":
                self.state = "idle"
            status.set_exception(CaptureAborted(f"turntable move to {target:g} deg was stopped"))

        self._moving = status
        threading.Thread(target=move, name="sim-turntable", daemon=True).start()
        return status

    def stop(self, emergency: bool = False) -> None:
        self._cancel.set()
        if emergency:
            self.state = "estop"


def _failed(error: Exception) -> Status:
    status = Status()
    status.set_exception(error)
    return status


class SimBoardHolder:
    """A simulated hand or arm that holds the scene (a board) in one of a fixed list of poses on the table
    (implements rig.protocols.Movable): `set(k)` puts it at pose k."""

    def __init__(self, world: SimWorld, poses: list[Transform]):
        self.world = world
        self.poses = poses
        self.index = 0

    @property
    def name(self) -> str:
        return "board"

    def set(self, value: float) -> Status:
        index = int(value)
        if index != value or not 0 <= index < len(self.poses):
            return _failed(DeviceError(f"board holder: no pose {value!r} (it has poses 0..{len(self.poses) - 1})"))
        self.world.scene_pose = self.poses[index]
        self.index = index
        return Status.finished(index, f"board to pose {index}")

    def locate(self) -> float:
        return float(self.index)
