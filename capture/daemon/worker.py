"""The daemon core: owns the rig (the exclusive rig lock), runs one job at a time from the queue, and carries out
pause, resume, cancel and the e-stop.

Devices come from a `RigProvider` the composition root passes in (rigctl/backends.py), so this module never
imports `sim`. The devices of a job are opened when it starts and closed when it ends (the sim builds its scene per
subject; a hardware provider may keep its ports open between jobs).

States (`status()["state"]`): `estop` (until cleared) over `paused` over `busy` (a job runs) over `idle`. The e-stop
and the pause are kept in `<data>/daemon/state.json`, so a restarted daemon stays stopped until an operator clears it.

E-stop: the turntable's `stop(emergency=True)` (an immediate soft reset on the GRBL controller), then the running
capture is aborted (the runner stops waiting at once and unstages every camera); the job ends `cancelled`, its capture
kept and marked incomplete; no job starts until `clear_estop()`.

Processing jobs (calibration solve, model build, match, morph, lumigraph build) run on a thread of their own with the
functions the composition root injects (`processors`, by job kind), so they never hold up a capture and never touch
the rig or its lock. A processing job starts once every capture job queued before it has ended (it may need their
files); captures queued after it run beside it. Each processor is called as `fn(task, progress, cancelled)`:
`task` a `ProcessingTask` (the request, its inputs resolved inside the data root, the output directory),
`progress(phase, done, total)` to report (it raises CaptureAborted once the job is cancelled or the daemon stops, so
a library that reports progress is stopped at its next report), `cancelled()` to poll; it returns the JSON result.
Pause and e-stop hold the start of processing jobs as of captures; a running processing job is not paused.

Guided calibration jobs (kind `guided`) are capture jobs whose framesets the operator calls for while the job runs:
the provider's `open_guided(request, control)` builds the loop (calibrate.guided, through the composition root)
around a `GuidedControl` (capture.daemon.guided), which `take()` and `stop()` feed (POST /api/jobs/{id}/take,
/stop); the loop's state (suggestion, coverage and sigma progress, framesets) is the job's `progress.guided`.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import rig
from capture.daemon.events import EventHub
from capture.daemon.guided import GuidedControl
from capture.daemon.jobs import FINAL_STATES, Job, JobQueue
from capture.daemon.lock import RigLock, daemon_dir, write_json_atomic
from capture.daemon.specs import (
    CAPTURE_KINDS,
    PROCESSING_KINDS,
    LumigraphRequest,
    MatchRequest,
    MorphRequest,
    SolveRequest,
    describe,
    parse_request,
    plan_for,
    subject_of,
)
from capture.daemon.thumbnails import Thumbnail, ThumbnailSheet
from capture.plans import OperatorPlan
from capture.recovery import recover_capture
from capture.runner import CaptureEvent, CaptureResult, Runner
from capture.store import CaptureStore, now_iso, read_manifest
from rig.errors import CaptureAborted, JobCancelled, JobConflict, RigError, StorageError
from rig.protocols import RigDevices

log = logging.getLogger(__name__)


@dataclass
class OpenedRig:
    """The devices for one job and what its manifest should record about them (scene, sim seed, board, ...).
    A guided job's also carry its `plan` (the operator's loop, run instead of the request's plan), the plan's own
    `on_event` (its messages) and `summary(result)`, what its job's result adds to the capture's summary."""

    devices: RigDevices
    info: dict[str, Any] = field(default_factory=dict)
    plan: OperatorPlan | None = None
    on_event: Callable[[CaptureEvent], None] | None = None
    summary: Callable[[CaptureResult], dict[str, Any]] | None = None


class RigProvider(Protocol):
    """What the composition root gives the daemon: the rig's description and a way to open its devices. A provider
    that also has `open_guided(request, control) -> OpenedRig` (the devices and the guided loop around the
    GuidedControl `control`) runs guided calibration jobs; without it they are refused."""

    rig_info: dict[str, Any]  # name, backend, rows, cols, config, move_timeout_s, sync (the runner's rig_info)

    def open(self, request: Any) -> OpenedRig:
        """The devices for one job request (a capture.daemon.specs request); RigError when they cannot be opened."""
        ...


RESULT_AREAS = ("calibrations", "models", "matches", "morphs", "lumigraphs")  # folders of the data root
UPLOADS = "uploads"  # <data>/daemon/uploads/<upload id>.png|.jpg: photos sent for match jobs


@dataclass(frozen=True)
class ProcessingTask:
    """One processing job as its processor gets it: the validated `request` (capture.daemon.specs), its `inputs`
    resolved by the daemon inside the data root (captures: list of capture directories; model, image, source,
    target, capture: one path each) and `out`, the new output directory (None: the library's default under the data
    root, e.g. DATA/models/<model-id>)."""

    job_id: int
    request: Any
    data_root: Path
    inputs: dict[str, Any]
    out: Path | None

    @property
    def kind(self) -> str:
        return self.request.kind


Progress = Callable[[str, int, int], None]
Processor = Callable[[ProcessingTask, Progress, Callable[[], bool]], dict[str, Any]]


@dataclass
class _Running:
    job: Job
    runner: Runner | None = None
    devices: RigDevices | None = None
    end_state: str | None = None  # set by cancel / e-stop / shutdown before the runner is aborted
    end_reason: str = ""
    last_saved: float = 0.0
    guided: GuidedControl | None = None  # a guided job's commands and live state
    progress_lock: threading.Lock = field(default_factory=threading.Lock)

    def abort(self, reason: str) -> None:
        """Abort the capture (its runner) and end a guided job's wait for the operator's next command."""
        if self.runner is not None:
            self.runner.abort(reason)
        if self.guided is not None:
            self.guided.abandon(reason)


class Daemon:
    """One data root's daemon. `start()` takes the rig lock, recovers the queue and starts the worker thread;
    `shutdown(reason)` interrupts the running job; `stop()` waits for the worker and releases everything."""

    def __init__(
        self,
        store: CaptureStore,
        provider: RigProvider,
        *,
        hub: EventHub | None = None,
        progress_interval_s: float = 0.5,
        on_frame: Callable[[int, Any], None] | None = None,
        processors: dict[str, Processor] | None = None,
    ):
        self.store = store
        self.provider = provider
        self.processors = dict(processors or {})
        unknown = set(self.processors) - set(PROCESSING_KINDS)
        if unknown:
            raise ValueError(f"no processing job kinds {sorted(unknown)} (known: {', '.join(PROCESSING_KINDS)})")
        self.hub = hub or EventHub()
        self.thumbnails = ThumbnailSheet(self._thumbnail_changed)
        self.progress_interval_s = progress_interval_s
        self.extra_on_frame = on_frame
        self.lock = RigLock(store.root, holder="rig daemon")
        self.directory = daemon_dir(store.root)
        self.queue: JobQueue | None = None
        self.started = now_iso()
        self.url: str | None = None
        self._state = threading.Condition(threading.Lock())
        self._paused = False
        self._estop: dict[str, Any] | None = None
        self._running: _Running | None = None  # the capture job
        self._processing: _Running | None = None  # the processing job
        self._stopping = False
        self._thread: threading.Thread | None = None
        self._processing_thread: threading.Thread | None = None
        self.recovered: list[Job] = []

    # --- life -------------------------------------------------------------------------------------------------------
    def start(self) -> None:
        self.lock.acquire()  # RigBusy when another daemon or capture drives this rig
        try:
            self.queue = JobQueue(self.store.catalog)
            self.recovered = self.queue.recover(self.store.root)
            saved = _read_state(self.directory / "state.json")
            self._paused = bool(saved.get("paused", False))
            self._estop = saved.get("estop") or None
        except BaseException:
            self.lock.release()
            raise
        for job in self.recovered:
            log.warning("job %d was interrupted by the daemon's previous end", job.id)
            self._recover_capture(job)
        self._thread = threading.Thread(target=self._work, name="daemon-worker", daemon=True)
        self._thread.start()
        self._processing_thread = threading.Thread(target=self._process_work, name="daemon-processing", daemon=True)
        self._processing_thread.start()
        threading.Thread(target=self._show_latest_capture, name="daemon-thumbnails", daemon=True).start()

    def _show_latest_capture(self) -> None:
        """Fill the contact sheet from the newest capture on disk (its last whole frameset), so the sheet is not empty
        after a restart; frames a job stores meanwhile win (offer_file keeps a newer thumbnail)."""
        try:
            rows = self.store.catalog.captures(limit=1)
            if not rows:
                return
            directory = self.store.find(rows[0]["capture_id"])
            framesets = [f for f in read_manifest(directory).get("framesets") or [] if isinstance(f, dict)]
            for frameset in reversed(framesets):
                views = frameset.get("views") or {}
                if isinstance(views, dict) and views:
                    break
            else:
                return
            index = int(frameset.get("index", 0))
            for view, entry in sorted(views.items()):
                relative = entry.get("path") if isinstance(entry, dict) else None
                if isinstance(relative, str):
                    path = (directory / relative).resolve()
                    if path.is_relative_to(directory.resolve()):
                        self.thumbnails.offer_file(view, index, path)
        except (RigError, OSError, ValueError, TypeError) as exc:
            log.warning("the contact sheet could not show the latest capture: %s", exc)

    def _recover_capture(self, job: Job) -> None:
        """Re-index an interrupted job's capture from what is on disk (capture.store.recover_capture): the manifest
        lists every frameset that is whole, hashed, and says which views are missing; the report becomes the job's
        result["recovery"]. Best effort: a capture that cannot be recovered keeps its incomplete manifest."""
        if not job.capture_dir:
            return
        try:
            report = recover_capture(self.store, Path(job.capture_dir), force=True)  # its writer was our predecessor
        except (RigError, OSError) as exc:
            log.warning("job %d: its capture %s could not be recovered: %s", job.id, job.capture_dir, exc)
            return
        except Exception:  # a bug must not keep the daemon from starting
            log.exception("job %d: recovering its capture %s failed", job.id, job.capture_dir)
            return
        job.result = {**(job.result or {}), "recovery": report}
        self._queue.update(job.id, result=job.result)
        log.warning(
            "job %d: capture %s recovered: %d of %s framesets whole",
            job.id,
            report["capture_id"],
            len(report["framesets_whole"]),
            report["framesets_planned"],
        )

    def announce(self, url: str) -> None:
        """Record where this daemon listens (<data>/daemon/daemon.json), for `rig capture` to find it."""
        self.url = url
        write_json_atomic(
            self.directory / "daemon.json",
            {"url": url, "pid": os.getpid(), "started": self.started, "version": rig.__version__},
        )

    def shutdown(self, reason: str = "the daemon is shutting down") -> None:
        """Stop taking jobs and interrupt the running one (thread-safe, returns at once; `stop()` waits)."""
        with self._state:
            self._stopping = True
            running = self._running
            for active in (running, self._processing):  # a processing job stops at its next progress report
                if active is not None and active.end_state is None:
                    active.end_state, active.end_reason = "interrupted", reason
            self._state.notify_all()
        if running is not None:
            running.abort(reason)
        # The event streams end once the job's last event is out (the server waits for open streams to close).
        threading.Thread(target=self._close_streams, name="daemon-close-streams", daemon=True).start()

    def _close_streams(self) -> None:
        for thread in (self._thread, self._processing_thread):
            if thread is not None and thread is not threading.current_thread():
                thread.join(20.0)
        self.hub.close()

    def stop(self, timeout_s: float = 30.0) -> None:
        self.shutdown()
        for thread in (self._thread, self._processing_thread):
            if thread is not None:
                thread.join(timeout_s)
        self.hub.close()
        if self.queue is not None:
            self.queue.close()
        (self.directory / "daemon.json").unlink(missing_ok=True)
        self.lock.release()

    # --- requests ---------------------------------------------------------------------------------------------------
    def submit(self, request: Any) -> Job:
        if request.kind in PROCESSING_KINDS and request.kind not in self.processors:
            offered = ", ".join(sorted(self.processors)) or "none"
            raise JobConflict(
                f"this daemon runs no {request.kind!r} jobs (processing jobs it runs: {offered}); `rig daemon` wires "
                "them all, an embedded daemon only those it was given"
            )
        if request.kind == "guided" and not hasattr(self.provider, "open_guided"):
            raise JobConflict(
                "this daemon's rig provider runs no guided calibration jobs (it has no open_guided); `rig daemon` "
                "wires them (rigctl.backends.BackendRig)"
            )
        job = self._queue.submit(request.kind, request.model_dump(mode="json"))
        self.hub.publish("job", {"job_id": job.id, "job": job.to_json()})
        with self._state:
            self._state.notify_all()
        return job

    def job(self, job_id: int) -> Job:
        job = self._queue.get(job_id)
        running = self._active(job_id)
        if running is not None and job.state == "running":
            job.progress = dict(running.job.progress)
        return job

    def _active(self, job_id: int) -> _Running | None:
        """The running capture or processing job with this id, if it runs."""
        with self._state:
            for running in (self._running, self._processing):
                if running is not None and running.job.id == job_id:
                    return running
        return None

    def cancel(self, job_id: int) -> Job:
        """Cancel a queued job, or abort the running one; JobConflict for a job that already ended."""
        active = self._active(job_id)
        with self._state:
            running = active
            if running is not None and running.end_state is None:
                running.end_state = "cancelled"
                running.end_reason = f"cancelled by the operator (POST /api/jobs/{job_id}/cancel)"
        if running is not None:
            running.abort(running.end_reason)
            self._wait_for_end(job_id, 10.0)
            return self.job(job_id)
        if self._queue.cancel_queued(job_id):
            job = self._queue.get(job_id)
            self.hub.publish("job", {"job_id": job.id, "job": job.to_json()})
            return job
        job = self._queue.get(job_id)  # JobNotFound when there is none
        if job.state == "running":  # claimed between the two looks: cancel it as the running job
            return self.cancel(job_id)
        raise JobConflict(f"job {job_id} already ended ({job.state}); only queued or running jobs can be cancelled")

    def pause(self) -> dict[str, Any]:
        """Hold the queue (no job starts) and the running capture before its next step."""
        with self._state:
            self._paused = True
            runner = self._running.runner if self._running else None
            self._save_state()
        if runner is not None:
            runner.pause()
        return self._status_changed()

    def resume(self) -> dict[str, Any]:
        with self._state:
            if self._estop is not None:
                raise JobConflict("the rig is e-stopped; clear the e-stop first (POST /api/estop/clear)")
            self._paused = False
            runner = self._running.runner if self._running else None
            self._save_state()
            self._state.notify_all()
        if runner is not None:
            runner.resume()
        return self._status_changed()

    def estop(self, reason: str = "e-stop pressed") -> dict[str, Any]:
        """Emergency stop: the turntable's stop(emergency=True), the capture aborted, cameras unstaged; the state is
        estop until `clear_estop()`."""
        with self._state:
            self._estop = {"since": now_iso(), "reason": reason}
            self._save_state()
            running = self._running
            if running is not None and running.end_state is None:
                running.end_state, running.end_reason = "cancelled", f"stopped by the e-stop ({reason})"
            devices = running.devices if running else None
        if devices is not None and devices.turntable is not None:
            try:
                devices.turntable.stop(emergency=True)
            except Exception:
                log.exception("the turntable's emergency stop failed")
        if running is not None:
            running.abort(running.end_reason)
        if running is not None and not self._wait_for_end(running.job.id, 3.0) and devices is not None:
            for camera in devices.cameras.values():  # the runner did not get there in time: unstage here
                try:
                    camera.unstage()
                except Exception:
                    log.exception("unstaging %s after the e-stop failed", camera.name)
        log.warning("E-STOP: %s", reason)
        return self._status_changed()

    def clear_estop(self) -> dict[str, Any]:
        with self._state:
            if self._estop is None:
                raise JobConflict("the rig is not e-stopped")
            self._estop = None
            self._save_state()
            self._state.notify_all()
        return self._status_changed()

    def status(self) -> dict[str, Any]:
        with self._state:
            running, processing = self._running, self._processing
            paused, estop = self._paused, self._estop
        if estop is not None:
            state = "estop"
        elif paused:
            state = "paused"
        else:
            state = "busy" if running is not None or processing is not None else "idle"
        rig_info = dict(self.provider.rig_info)
        if running is not None and running.devices is not None and running.devices.turntable is not None:
            try:
                rig_info["turntable"] = running.devices.turntable.status()
            except Exception as exc:
                rig_info["turntable"] = {"state": "unknown", "error": str(exc)}
        return {
            "state": state,
            "job": running.job.to_json() if running is not None else None,
            "processing": processing.job.to_json() if processing is not None else None,
            "processors": sorted(self.processors),
            "rig": rig_info,
            "paused": paused,
            "estop": estop,
            "queue": self._queue.counts(),
            "daemon": {
                "version": rig.__version__,
                "pid": os.getpid(),
                "started": self.started,
                "data_root": str(self.store.root),
                "url": self.url,
            },
        }

    # --- the worker -------------------------------------------------------------------------------------------------
    @property
    def _queue(self) -> JobQueue:
        if self.queue is None:
            raise RuntimeError("the daemon has not been started")
        return self.queue

    def _work(self) -> None:
        while True:
            with self._state:
                while not self._stopping and (self._paused or self._estop is not None):
                    self._state.wait(1.0)
                if self._stopping:
                    return
            job = self._queue.next_queued(CAPTURE_KINDS)
            if job is None:
                with self._state:
                    if not self._stopping:
                        self._state.wait(0.5)
                continue
            self._claim_and_run(job, "_running", self._run, "the worker")

    def _claim_and_run(self, job: Job, slot: str, body: Callable[[_Running], None], where: str) -> None:
        """Claim `job` under the state lock (a pause or e-stop never lands between the check and the claim), keep it
        in `slot` (_running or _processing) while `body` runs it, and free the slot whatever happens."""
        with self._state:
            if self._stopping or self._paused or self._estop is not None:
                return
            claimed = self._queue.claim(job.id)
            if claimed is None:
                return  # cancelled meanwhile
            running = _Running(claimed)
            setattr(self, slot, running)
        try:
            body(running)
        except Exception:  # never let one job end the worker
            log.exception("job %d: unexpected error in %s", claimed.id, where)
        finally:
            with self._state:
                setattr(self, slot, None)
                self._state.notify_all()
            self._status_changed()

    def _run(self, running: _Running) -> None:
        job = running.job
        self.hub.publish("job", {"job_id": job.id, "job": job.to_json()})
        self._status_changed()
        opened: OpenedRig | None = None
        try:
            request = parse_request(job.request)
            log.info("job %d: %s", job.id, describe(request))
            if request.kind == "guided":
                control = GuidedControl(lambda state: self._on_guided(running))
                with self._state:
                    running.guided = control
                opened = self.provider.open_guided(request, control)  # type: ignore[attr-defined]
                if opened.plan is None:
                    raise TypeError("the provider's open_guided gave no plan")
                plan: Any = opened.plan
            else:
                plan = plan_for(request)
                opened = self.provider.open(request)
            plan_events = opened.on_event

            def on_event(event: CaptureEvent) -> None:
                if plan_events is not None:
                    plan_events(event)
                self._on_event(running, event)

            runner = Runner(
                opened.devices,
                self.store,
                on_event=on_event,
                rig_info=self.provider.rig_info,
                on_frame=self._on_frame,
            )
            with self._state:
                running.devices, running.runner = opened.devices, runner
                if self._paused:
                    runner.pause()
                abort_reason = running.end_reason if running.end_state else None
            if abort_reason:  # cancelled, e-stopped or shut down while the devices were opening: no capture
                raise CaptureAborted("before the capture started")
            result = runner.run(plan, subject_of(request), opened.info)
            summary = {**result.summary(), "backend": opened.devices.backend}
            if opened.summary is not None:
                summary = {**summary, **opened.summary(result)}
            with running.progress_lock:  # a take or stop over HTTP may be writing the guided progress
                progress = {**job.progress, "frames_done": summary.get("frames", result.frames), "fraction": 1.0}
                if running.guided is not None:
                    progress["guided"] = running.guided.state()
                job.progress = progress
            self._queue.finish(
                job.id,
                "succeeded",
                result=summary,
                progress=job.progress,
                capture_id=result.capture_id,
                capture_dir=str(result.capture_dir),
            )
        except CaptureAborted as exc:
            state, reason = running.end_state or "cancelled", running.end_reason
            message = str(exc) if reason and reason in str(exc) else f"{reason or 'aborted'}: {exc}"
            self._queue.finish(job.id, state, message, "CaptureAborted", progress=job.progress)
        except RigError as exc:
            directory = getattr(exc, "capture_dir", None)
            values = {"capture_dir": str(directory)} if directory is not None else {}
            self._queue.finish(job.id, "failed", str(exc), type(exc).__name__, progress=job.progress, **values)
        except Exception as exc:  # a bug or an unexpected library error: the job fails, the daemon stays up
            log.exception("job %d failed unexpectedly", job.id)
            self._queue.finish(
                job.id, "failed", f"internal error: {type(exc).__name__}: {exc}", "InternalError", progress=job.progress
            )
        finally:
            if opened is not None:
                try:
                    opened.devices.close()
                except Exception:
                    log.exception("closing the devices of job %d failed", job.id)
            ended = self._queue.get(job.id)
            self.hub.publish("job", {"job_id": ended.id, "job": ended.to_json()})

    # --- the processing worker --------------------------------------------------------------------------------------
    def _process_work(self) -> None:
        while True:
            with self._state:
                while not self._stopping and (self._paused or self._estop is not None):
                    self._state.wait(1.0)
                if self._stopping:
                    return
            job = self._queue.next_ready(PROCESSING_KINDS, CAPTURE_KINDS)
            if job is None:
                with self._state:
                    if not self._stopping:
                        self._state.wait(0.5)
                continue
            self._claim_and_run(job, "_processing", self._process, "the processing worker")

    def _process(self, running: _Running) -> None:
        job = running.job
        self.hub.publish("job", {"job_id": job.id, "job": job.to_json()})
        self._status_changed()

        def progress(phase: str, done: int, total: int) -> None:
            if running.end_state is not None:  # cancelled, or the daemon stops: end the library's work here
                raise JobCancelled(running.end_reason or "stopped")
            self._on_progress(running, str(phase), int(done), int(total))

        def cancelled() -> bool:
            return running.end_state is not None

        try:
            request = parse_request(job.request)
            processor = self.processors.get(request.kind)
            if processor is None:
                raise JobConflict(f"this daemon runs no {request.kind!r} jobs (it was started without that processor)")
            log.info("job %d: %s", job.id, describe(request))
            task = self._task(job.id, request)
            result = dict(processor(task, progress, cancelled))
            if cancelled():
                raise JobCancelled(running.end_reason or "stopped")
            result["browse"] = _browse(task, result)
            job.progress = {**job.progress, "fraction": 1.0, "message": "done"}
            self._queue.finish(job.id, "succeeded", result=result, progress=job.progress)
        except CaptureAborted as exc:
            state, reason = running.end_state or "cancelled", running.end_reason
            message = str(exc) if reason and reason in str(exc) else f"{reason or 'aborted'}: {exc}"
            self._queue.finish(job.id, state, message, type(exc).__name__, progress=job.progress)
        except RigError as exc:
            self._queue.finish(job.id, "failed", str(exc), type(exc).__name__, progress=job.progress)
        except Exception as exc:  # a bug or an unexpected library error: the job fails, the daemon stays up
            log.exception("job %d failed unexpectedly", job.id)
            self._queue.finish(
                job.id, "failed", f"internal error: {type(exc).__name__}: {exc}", "InternalError", progress=job.progress
            )
        finally:
            ended = self._queue.get(job.id)
            self.hub.publish("job", {"job_id": ended.id, "job": ended.to_json()})

    def _task(self, job_id: int, request: Any) -> ProcessingTask:
        """The request's inputs found inside the data root (StorageError naming what is missing) and its output."""
        root = self.store.root
        inputs: dict[str, Any] = {}
        out: Path | None = None
        name = f"job-{job_id:06d}"
        if isinstance(request, SolveRequest):
            inputs["captures"] = [self.store.find(capture_id) for capture_id in request.captures]
        elif isinstance(request, MatchRequest):
            model = root / "models" / request.model
            if not (model / "model.json").is_file():
                raise StorageError(
                    f"no model {request.model!r} in {root / 'models'}: build one first (GET /api/results/models)"
                )
            inputs["model"] = model
            inputs["image"] = find_upload(root, request.upload)
            out = root / "matches" / name
        elif isinstance(request, MorphRequest):
            inputs["source"], inputs["target"] = self.store.find(request.source), self.store.find(request.target)
            out = root / "morphs" / name
        elif isinstance(request, LumigraphRequest):
            inputs["capture"] = self.store.find(request.capture)
            out = root / "lumigraphs" / name
        return ProcessingTask(job_id, request, root, inputs, out)

    def _on_progress(self, running: _Running, phase: str, done: int, total: int) -> None:
        job = running.job
        fraction = min(max(done / total, 0.0), 1.0) if total > 0 else 0.0
        progress = {
            "phase": phase,
            "done": done,
            "total": total,
            "fraction": round(fraction, 4),
            "event": "progress",
            "message": f"{phase} ({done}/{total})" if total > 0 else phase,
        }
        job.progress = progress
        now = time.monotonic()
        if done >= total or now - running.last_saved >= self.progress_interval_s:
            self._queue.update(job.id, progress=progress)
            running.last_saved = now
        self.hub.publish("progress", {"job_id": job.id, "capture_id": None, **progress})

    def _on_event(self, running: _Running, event: CaptureEvent) -> None:
        job = running.job
        total = max(event.frames_total, 1)
        progress = {
            "frames_done": event.frames_done,
            "frames_total": event.frames_total,
            "fraction": round(event.frames_done / total, 4),
            "event": event.kind,
            "message": event.message if event.kind != "frame" else job.progress.get("message", ""),
        }
        with running.progress_lock:  # the writer threads' frame events and a guided job's state, in turn
            if running.guided is not None:  # its length is the operator's: the fraction is the targets' progress
                guided = running.guided.state()
                progress.update(fraction=float(guided.get("fraction") or 0.0), guided=guided)
            job.progress = progress
            now = time.monotonic()
            if event.kind == "start":
                job.capture_id = event.capture_id
                job.capture_dir = event.data.get("capture_dir")
                self._queue.update(job.id, capture_id=job.capture_id, capture_dir=job.capture_dir, progress=progress)
                running.last_saved = now
            elif event.kind != "frame" or now - running.last_saved >= self.progress_interval_s:
                self._queue.update(job.id, progress=progress)
                running.last_saved = now
            self.hub.publish("progress", {"job_id": job.id, "capture_id": event.capture_id, **progress, **event.data})

    def _on_guided(self, running: _Running) -> None:
        """A guided job's live state changed (a take asked for, a frameset judged, a suggestion, a message): kept in
        its progress (`guided`; `fraction` the targets' progress) and published as a `progress` event `guided`. The
        state is read under the progress lock, so whichever thread writes last writes the latest."""
        job = running.job
        if running.guided is None:
            return
        with running.progress_lock:
            state = running.guided.state()
            progress = {
                **job.progress,
                "event": "guided",
                "fraction": float(state.get("fraction") or 0.0),
                "message": state["messages"][-1] if state.get("messages") else job.progress.get("message", ""),
                "guided": state,
            }
            job.progress = progress
            self._queue.update(job.id, progress=progress)
            running.last_saved = time.monotonic()
            self.hub.publish("progress", {"job_id": job.id, "capture_id": job.capture_id, **progress})

    # --- a guided job's commands -----------------------------------------------------------------------------------
    def guided_take(self, job_id: int) -> dict[str, Any]:
        """Take the next frameset of the running guided job (the terminal's Enter): {job, takes_pending}."""
        pending = self._guided_control(job_id, "take").take()
        return {"job": self.job(job_id).to_json(), "takes_pending": pending}

    def guided_stop(self, job_id: int, timeout_s: float = 10.0) -> Job:
        """Finish the running guided job after its frameset in progress (the terminal's q); the capture is kept
        complete with what it has. Waits up to `timeout_s` for the job to end and returns it."""
        self._guided_control(job_id, "stop").stop(f"POST /api/jobs/{job_id}/stop")
        self._wait_for_end(job_id, timeout_s)
        return self.job(job_id)

    def _guided_control(self, job_id: int, action: str) -> GuidedControl:
        """The GuidedControl of running guided job `job_id`; JobNotFound, or JobConflict saying why there is none."""
        job = self._queue.get(job_id)
        if job.kind != "guided":
            hint = f"; to end it use POST /api/jobs/{job_id}/cancel" if action == "stop" else ""
            raise JobConflict(
                f"job {job_id} is a {job.kind!r} job: {action} applies to guided calibration jobs "
                f'({{"kind": "guided"}}) only{hint}'
            )
        running = self._active(job_id)
        if running is not None and running.guided is not None and running.end_state is None:
            return running.guided
        if job.state == "queued":
            hint = "" if action == "take" else f"; to drop it use POST /api/jobs/{job_id}/cancel"
            raise JobConflict(f"job {job_id} is queued: it takes framesets once it runs{hint}")
        if job.state in FINAL_STATES or (running is not None and running.end_state is not None):
            raise JobConflict(f"job {job_id} has ended ({job.state}): it takes no {action}")
        raise JobConflict(f"job {job_id} is starting (its devices are opening): {action} again in a moment")

    def _on_frame(self, index: int, frame: Any) -> None:
        self.thumbnails.offer(index, frame)
        if self.extra_on_frame is not None:
            self.extra_on_frame(index, frame)

    def _thumbnail_changed(self, thumbnail: Thumbnail) -> None:
        self.hub.publish(
            "thumbnail", {"view": thumbnail.view, "version": thumbnail.version, "frameset": thumbnail.frameset}
        )

    def _wait_for_end(self, job_id: int, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._state:
            while any(r is not None and r.job.id == job_id for r in (self._running, self._processing)):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._state.wait(left)
        return True

    def _save_state(self) -> None:  # under self._state
        write_json_atomic(self.directory / "state.json", {"paused": self._paused, "estop": self._estop})

    def _status_changed(self) -> dict[str, Any]:
        status = self.status()
        self.hub.publish("status", {"state": status["state"], "paused": status["paused"], "estop": status["estop"]})
        return status


def _read_state(path: Path) -> dict[str, Any]:
    import json

    try:
        value = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return value if isinstance(value, dict) else {}


def find_upload(data_root: Path, upload_id: str) -> Path:
    """The uploaded photo `upload_id` (POST /api/uploads), or StorageError saying to upload it."""
    for suffix in (".png", ".jpg"):
        path = data_root / "daemon" / UPLOADS / f"{upload_id}{suffix}"
        if path.is_file():
            return path
    raise StorageError(f"no uploaded photo {upload_id!r} in this daemon: upload it first (POST /api/uploads)")


def _browse(task: ProcessingTask, result: dict[str, Any]) -> dict[str, str] | None:
    """Where the page finds a job's output: {area, id} under GET /api/results/{area}/{id}."""
    if task.kind == "solve" and "calibration_id" in result:
        return {"area": "calibrations", "id": str(Path(result.get("calibration_dir", result["calibration_id"])).name)}
    if task.kind == "model" and "model_dir" in result:
        return {"area": "models", "id": Path(result["model_dir"]).name}
    if task.out is not None:
        return {"area": task.out.parent.name, "id": task.out.name}
    return None
