"""The runner: executes a capture plan on any devices implementing the rig protocols.

It owns retries of failed reads, abort (from another thread, or Ctrl-C), and progress events; front ends (the CLI,
the daemon) subscribe to the events and show them. Frames are encoded and written on a small thread pool while the
next ones are exposed.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from capture.ground_truth import write_ground_truth
from capture.plans import Acquire, CapturePlan, Move, OperatorPlan, Set
from capture.store import CaptureStore, CaptureWriter
from rig.errors import (
    CameraDisconnected,
    CameraErrors,
    CaptureAborted,
    ConfigError,
    DeviceError,
    DeviceTimeout,
    RigError,
    StorageError,
)
from rig.protocols import RigDevices, Status
from rig.types import CameraId, Frame

log = logging.getLogger(__name__)
_POLL_S = 0.05


@dataclass(frozen=True)
class CaptureEvent:
    """A progress event. kind: start, move, frameset, frame, retry, skipped (an operator plan's frameset not kept),
    paused, resumed, done, failed, aborted."""

    kind: str
    capture_id: str
    frames_done: int
    frames_total: int
    message: str = ""
    data: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class CaptureResult:
    capture_dir: Path
    capture_id: str
    subject: int | None
    framesets: int
    frames: int
    elapsed_s: float
    manifest: dict[str, Any]

    def summary(self) -> dict[str, Any]:
        """What the CLI and the daemon report of a finished capture (JSON-ready)."""
        return {
            "capture_dir": str(self.capture_dir),
            "capture_id": self.capture_id,
            "subject": self.subject,
            "framesets": self.framesets,
            "frames": self.frames,
            "elapsed_s": round(self.elapsed_s, 3),
            "complete": self.manifest["complete"],
            "kind": self.manifest["kind"],
        }


class Runner:
    """Runs plans on one rig's devices, storing into one capture store."""

    def __init__(
        self,
        devices: RigDevices,
        store: CaptureStore,
        *,
        retries: int = 2,
        on_event: Callable[[CaptureEvent], None] | None = None,
        writer_threads: int = 2,
        rig_info: dict[str, Any] | None = None,
        on_frame: Callable[[int, Frame], None] | None = None,
    ):
        self.devices = devices
        self.store = store
        self.retries = retries
        self.on_event = on_event
        self.writer_threads = writer_threads
        self.rig_info = rig_info or {}
        self._confirmed_deg: float | None = None  # the table's confirmed angle for the framesets being taken
        self._settled: dict[str, Any] | None = None  # the settle after the last move, for the next frameset's entry
        self._abort = threading.Event()
        self._abort_reason = ""
        self.on_frame = on_frame  # called with (frameset index, Frame) once a frame is stored; must not raise
        self._running = threading.Event()  # cleared while paused
        self._running.set()

    def abort(self, reason: str = "abort requested") -> None:
        """Stop the running capture as soon as possible (thread-safe); it ends with CaptureAborted."""
        self._abort_reason = reason
        self._abort.set()
        if self.devices.turntable is not None:
            self.devices.turntable.stop()

    def pause(self) -> None:
        """Hold the capture before its next step (the step in progress finishes first); thread-safe."""
        self._running.clear()

    def resume(self) -> None:
        """Continue a paused capture (thread-safe)."""
        self._running.set()

    @property
    def paused(self) -> bool:
        return not self._running.is_set()

    def _wait_while_paused(self, progress: _Progress) -> None:
        if self._running.is_set():
            return
        progress.emit("paused", "capture paused before its next step")
        while not self._running.wait(_POLL_S):
            self._check_abort()  # abort() still ends a paused capture
        progress.emit("resumed", "capture resumed")

    # --- the run ----------------------------------------------------------------------------------------------------
    def run(
        self, plan: CapturePlan | OperatorPlan, subject: int | None, info: dict[str, Any] | None = None
    ) -> CaptureResult:
        """Execute `plan` for `subject` (None = a calibration capture) and return the stored capture.

        Raises CaptureAborted (Ctrl-C or abort()), CameraErrors (cameras that kept failing, all named), or another
        RigError; in every case the capture directory is kept, marked incomplete, and named in the message.
        """
        if plan.needs_turntable and self.devices.turntable is None:
            raise ConfigError("this plan turns the table, but the rig has no turntable ([turntable] enabled = false)")
        missing = sorted(plan.devices - set(self.devices.extras))
        if missing:
            have = ", ".join(sorted(self.devices.extras)) or "none"
            raise ConfigError(f"this plan moves {', '.join(missing)}, which this rig does not have (it has: {have})")
        started = time.monotonic()
        views = list(self.devices.cameras)
        total = plan.frameset_count * len(views)
        self.store.check_space(self._estimate_bytes(plan.frameset_count * len(views)))
        info = dict(info or {})
        info.setdefault("rig", self.rig_info)
        info["plan"] = plan.to_json()
        info["camera_settings"] = {str(v): c.read_configuration() for v, c in self.devices.cameras.items()}
        info.setdefault("sync", _capture_sync(info["camera_settings"], self.rig_info))
        writer = self.store.begin(subject, plan.kind, self.devices.backend, info)
        progress = _Progress(self, writer.manifest["capture_id"], total)
        progress.emit(
            "start", f"capturing {plan.description} into {writer.directory}", capture_dir=str(writer.directory)
        )
        staged: list[Any] = []
        try:
            for camera in self.devices.cameras.values():
                camera.stage()
                staged.append(camera)
            with ThreadPoolExecutor(self.writer_threads, thread_name_prefix="capture-writer") as pool:
                try:
                    self._execute(plan, writer, pool, progress)
                except BaseException:
                    self._abort.set()  # queued writes are skipped; the pool only finishes the ones in flight
                    raise
            self._check_abort()
            if self.devices.ground_truth is not None:
                write_ground_truth(writer, self.devices.ground_truth, plan.angles(), plan.settings())
            if isinstance(plan, OperatorPlan):  # its length and its own fields are known only now
                writer.update_manifest(plan={**writer.manifest["plan"], **plan.to_json()}, **plan.manifest())
            missing = writer.missing_frames(plan.frameset_count, [str(v) for v in views])
            if missing:  # never mark a capture complete that lacks a frame, whatever the path that got here
                raise StorageError(f"{len(missing)} frame(s) were not stored ({', '.join(missing[:5])}, ...)")
            manifest = writer.finish()
        except KeyboardInterrupt:
            self._end_badly(writer, progress, "aborted", "interrupted (Ctrl-C)")
            raise CaptureAborted(
                f"capture interrupted; the partial capture is kept at {writer.directory} (complete: false)"
            ) from None
        except CaptureAborted as exc:
            self._end_badly(writer, progress, "aborted", str(exc))
            raise CaptureAborted(
                f"{exc}; the partial capture is kept at {writer.directory} (complete: false)"
            ) from None
        except RigError as exc:
            self._end_badly(writer, progress, "failed", str(exc))
            exc.capture_dir = writer.directory  # type: ignore[attr-defined]
            raise
        except Exception as exc:  # a bug or an unexpected library error: still leave the capture visibly failed
            self._end_badly(writer, progress, "failed", f"{type(exc).__name__}: {exc}")
            raise
        finally:
            self._abort.clear()  # an abort() before run() starts is kept; after it ends it is spent
            for camera in staged:
                try:
                    camera.unstage()
                except Exception:  # releasing must not hide the capture's own error
                    log.exception("unstaging %s failed", camera.name)
        elapsed = time.monotonic() - started
        progress.emit("done", f"captured {total} frames in {elapsed:.1f} s", capture_dir=str(writer.directory))
        return CaptureResult(
            writer.directory, manifest["capture_id"], subject, plan.frameset_count, total, elapsed, manifest
        )

    def _execute(
        self, plan: CapturePlan | OperatorPlan, writer: CaptureWriter, pool: ThreadPoolExecutor, progress: _Progress
    ) -> None:
        pending: list[Future] = []
        angle: float | None = None
        self._confirmed_deg = None
        self._settled = None
        for step in plan.steps:
            self._check_abort()
            self._wait_while_paused(progress)
            if isinstance(step, Move):
                self._confirmed_deg = self._move(step.turntable_deg, progress)
                angle = step.turntable_deg
                self._settled = self._settle(progress)
            elif isinstance(step, Set):
                progress.emit("move", f"{step.device} to {step.value:g}", device=step.device, value=step.value)
                timeout = float(self.rig_info.get("move_timeout_s", 60.0))
                self._wait(
                    self.devices.extras[step.device].set(step.value), timeout, f"{step.device} to {step.value:g}"
                )
            elif isinstance(step, Acquire):
                pending += self._acquire(step.index, angle, writer, pool, progress, plan)
                _raise_first_error(pending)
        for future in pending:
            self._wait_future(future)
        self._check_abort()

    def _end_badly(self, writer: CaptureWriter, progress: _Progress, status: str, error: str) -> None:
        writer.fail(status, error)
        progress.emit(status, error, capture_dir=str(writer.directory))

    def _estimate_bytes(self, frames: int) -> int:
        width = max((c.read_configuration().get("width", 640) for c in self.devices.cameras.values()), default=640)
        height = max((c.read_configuration().get("height", 480) for c in self.devices.cameras.values()), default=480)
        per_frame = width * height * (3 if self.devices.ground_truth is None else 5)  # PNG rarely beats 1:1 on noise
        return frames * per_frame + 20_000_000

    def _check_abort(self) -> None:
        if self._abort.is_set():
            raise CaptureAborted(f"capture aborted ({self._abort_reason})")

    def _wait(self, status: Status, timeout_s: float, what: str) -> Any:
        deadline = time.monotonic() + timeout_s
        while not status.wait_done(_POLL_S):
            self._check_abort()
            if time.monotonic() > deadline:
                status.cancel()
                raise DeviceTimeout(f"{what} did not finish within {timeout_s:g} s")
        if not status.success:
            self._check_abort()  # a device stopped by abort() reports the abort, not its own side of it
        return status.wait(0)

    def _wait_future(self, future: Future) -> Any:
        while True:
            try:
                return future.result(timeout=_POLL_S)
            except TimeoutError:
                self._check_abort()

    def _move(self, degrees: float, progress: _Progress) -> float | None:
        """Turn the table to `degrees`; the angle the device confirmed it reached (None when it reports none)."""
        turntable = self.devices.turntable
        assert turntable is not None
        timeout = float(self.rig_info.get("move_timeout_s", 60.0))
        if not turntable.status().get("homed", True):
            progress.emit("move", "homing the turntable")
            self._wait(turntable.home(), timeout, "turntable homing")
        progress.emit("move", f"turntable to {degrees:g} deg", turntable_deg=degrees)
        confirmed = self._wait(turntable.set(degrees), timeout, f"turntable move to {degrees:g} deg")
        return float(confirmed) if isinstance(confirmed, int | float) else None

    def _settle(self, progress: _Progress) -> dict[str, Any] | None:
        """After a table move: wait `settle_s` (rig_info; the table and the subject stop swinging), then trigger
        every camera `discard_frames` times and drop what it delivers (a free-running camera's queued frames, and
        the first ones after it, may have been exposed while the table still moved). Returns what was done for the
        next frameset's manifest entry (`settled_s` measured, `discarded` frames per view); None when neither is
        configured."""
        settle_s = float(self.rig_info.get("settle_s") or 0.0)
        discard = int(self.rig_info.get("discard_frames") or 0)
        if settle_s <= 0 and discard <= 0:
            return None
        progress.emit("move", f"settling {settle_s:g} s, then discarding {discard} frame(s) per camera",
                      settle_s=settle_s, discard_frames=discard)  # fmt: skip
        started = time.monotonic()
        while (left := started + settle_s - time.monotonic()) > 0:
            self._abort.wait(min(left, _POLL_S))
            self._check_abort()
        settled_s = time.monotonic() - started
        return {"settled_s": round(settled_s, 3), "discarded": self._discard(discard)}

    def _discard(self, count: int) -> dict[str, int]:
        """Trigger every camera at once `count` times and drop the frames; the frames each view dropped. A camera
        that delivers none is left to the frameset's own retries (and its aggregated error)."""
        cameras = self.devices.cameras
        dropped = {str(view): 0 for view in cameras}
        for _ in range(count):
            statuses = {view: camera.trigger() for view, camera in cameras.items()}
            for view, status in statuses.items():
                timeout = float(cameras[view].read_configuration().get("read_timeout_s", 5.0))
                try:
                    self._wait(status, timeout, f"camera {view} frame to discard")
                except (DeviceError, DeviceTimeout) as exc:
                    log.warning("camera %s: no frame to discard after the move: %s", view, exc)
                    continue
                dropped[str(view)] += 1
        return dropped

    def acquire_frameset(
        self,
        index: int,
        emit: Callable[..., None] | None = None,
        on_frame: Callable[[Frame], None] | None = None,
    ) -> tuple[dict[CameraId, Frame], dict[CameraId, int]]:
        """Trigger every camera at once and collect frameset `index`'s frames, triggering a camera that fails again
        up to `retries` times; CameraErrors names every camera that never delivered. Returns (frames, retries by
        view). `on_frame(frame)` is called as each frame arrives; `emit(kind, message, **data)` reports retries."""
        cameras = self.devices.cameras
        statuses = {view: camera.trigger() for view, camera in cameras.items()}
        attempts = dict.fromkeys(cameras, 0)
        frames: dict[CameraId, Frame] = {}
        failures: dict[str, BaseException] = {}
        queue = list(cameras)
        while queue:
            view = queue.pop(0)
            timeout = float(cameras[view].read_configuration().get("read_timeout_s", 5.0))
            try:
                frame = self._wait(statuses[view], timeout, f"camera {view} frame {index}")
            except (DeviceError, DeviceTimeout) as exc:
                if attempts[view] < self.retries and not isinstance(exc, CameraErrors):
                    attempts[view] += 1
                    if emit is not None:
                        emit("retry", f"camera {view}: {exc}; retry {attempts[view]}/{self.retries}", view=str(view))
                    statuses[view] = cameras[view].trigger()
                    queue.append(view)
                else:
                    failures[str(view)] = exc
                continue
            frames[view] = frame
            if on_frame is not None:
                on_frame(frame)
        if failures:
            kinds = {type(e) for e in failures.values()}
            hint = " (check the USB cables and hubs)" if CameraDisconnected in kinds else ""
            raise CameraErrors(f"frameset {index}{hint}", failures)
        return frames, attempts

    def _acquire(
        self,
        index: int,
        angle: float | None,
        writer: CaptureWriter,
        pool: ThreadPoolExecutor,
        progress: _Progress,
        plan: CapturePlan | OperatorPlan,
    ) -> list[Future]:
        """Trigger all cameras, retry the ones that fail, queue every frame for writing; CameraErrors if some never
        deliver. An operator plan judges the frames before any is stored, and a frameset it drops (or that a camera
        fails) is skipped."""
        futures: list[Future] = []
        settled, self._settled = self._settled, None  # only the first frameset after a move follows its settle

        def store(frame: Frame) -> None:
            futures.append(pool.submit(self._store_frame, writer, index, angle, frame, progress))

        kept_info: dict[str, Any] = {}
        if not isinstance(plan, OperatorPlan):
            frames, attempts = self.acquire_frameset(index, progress.emit, store)
        else:
            try:
                frames, attempts = self.acquire_frameset(index, progress.emit)
            except (CameraErrors, DeviceTimeout) as exc:
                progress.emit("skipped", f"frameset not taken: {exc}", index=index)
                return []
            verdict = plan.judge(index, {str(view): frame for view, frame in frames.items()})
            if verdict is None:
                progress.emit("skipped", f"frameset {index} not kept", index=index)
                return []
            plan.kept.append(verdict)
            kept_info = dict(verdict.info)
            for frame in frames.values():
                store(frame)
        stamps = [f.timestamp_ns for f in frames.values()]
        kinds = sorted({str(f.metadata["sync"]) for f in frames.values() if "sync" in f.metadata})
        extra = {"drops": sum(int(f.metadata.get("drops", 0)) for f in frames.values())} if kinds else {}
        if angle is not None and self._confirmed_deg is not None:
            extra["turntable_confirmed_deg"] = self._confirmed_deg  # where the table said it arrived
        if settled is not None:
            extra.update(settled)
        tagged = [f for f in frames.values() if "trigger_pulse_id" in f.metadata or "trigger_unmatched" in f.metadata]
        if tagged:  # the views on the trigger board (rig.drivers.triggered) whose frame matched no pulse
            extra["trigger_unmatched"] = sorted(str(f.camera) for f in tagged if f.metadata.get("trigger_unmatched"))
        writer.set_frameset_info(
            index,
            angle,
            spread_ns=int(max(stamps) - min(stamps)) if stamps else 0,
            retries=sum(attempts.values()),
            sync=", ".join(kinds) if kinds else self.rig_info.get("sync", "software trigger"),
            **extra,
            **kept_info,
        )
        if isinstance(plan, OperatorPlan):
            writer.update_manifest(**plan.manifest())
        progress.emit("frameset", f"frameset {index} exposed", index=index, turntable_deg=angle)
        return futures

    def _store_frame(
        self, writer: CaptureWriter, index: int, angle: float | None, frame: Frame, progress: _Progress
    ) -> None:
        self._check_abort()  # a skipped write must fail its future, never look like a stored frame
        writer.add_frame(index, angle, frame)
        progress.frame_done(str(frame.camera), index)
        if self.on_frame is not None:
            try:
                self.on_frame(index, frame)
            except Exception:
                log.exception("a frame subscriber failed")


class _Progress:
    """Counts stored frames and forwards events to the runner's subscriber (which must not raise)."""

    def __init__(self, runner: Runner, capture_id: str, total: int):
        self.runner = runner
        self.capture_id = capture_id
        self.total = total
        self.done = 0
        self._lock = threading.Lock()

    def emit(self, kind: str, message: str = "", done: int | None = None, **data: Any) -> None:
        log.info("%s: %s", kind, message)
        if self.runner.on_event is not None:
            count = self.done if done is None else done
            try:
                self.runner.on_event(CaptureEvent(kind, self.capture_id, count, self.total, message, data))
            except Exception:
                log.exception("a progress subscriber failed")

    def frame_done(self, view: str, index: int) -> None:
        with self._lock:  # events are emitted under the lock so their counts never go backwards
            self.done += 1
            self.emit("frame", f"{view} frameset {index}", done=self.done, view=view, index=index)


def _capture_sync(camera_settings: dict[str, dict[str, Any]], rig_info: dict[str, Any]) -> Any:
    """Which synchronisation the capture had, for the manifest: what the cameras report (a free-running camera's
    software grouping, +-1/2 frame; a hardware trigger, < 10 us), else the rig's description."""
    reported = [s["sync"] for s in camera_settings.values() if isinstance(s, dict) and s.get("sync")]
    if not reported:
        return rig_info.get("sync", "software trigger")
    distinct = {repr(r): r for r in reported}
    return next(iter(distinct.values())) if len(distinct) == 1 else list(distinct.values())


def _raise_first_error(futures: list[Future]) -> None:
    """Surface a failed write (e.g. a full disk) as soon as it happens instead of after the whole plan."""
    for future in futures:
        if future.done() and future.exception() is not None:
            raise future.exception()  # type: ignore[misc]
