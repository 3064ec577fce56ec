"""`rig capture` through a running rig daemon: submit the capture as a job, follow its progress events, and return the
same summary an in-process capture prints (or raise the job's error with its RigError class)."""

from __future__ import annotations

import contextlib
import sys
from pathlib import Path
from typing import Any

from rig.config import RigConfig, default_data_root
from rig.errors import ConfigError


def capture_through_daemon(
    config: RigConfig,
    data: Path | None,
    subject: int | None,
    sweep: tuple[float, float, float] | None,
    sim_scene: str,
    seed: int | None,
    background: bool,
    display_class: Any,
) -> dict[str, Any] | None:
    """When a rig daemon answers at the configured address (capture.daemon.client.find_daemon): submit the capture
    as a job, follow its progress, and return the same summary an in-process capture prints. None: no daemon, capture
    in-process. `display_class(total)`: a context manager with `on_event(CaptureEvent)` that shows the progress."""
    import os

    from capture.daemon.client import find_daemon
    from rig.config import BUILTIN

    explicit_data = data is not None or bool(os.environ.get("RIG_DATA"))
    client, status = find_daemon(Path(data) if data else default_data_root())
    if client is None or status is None:
        return None
    where = f"a rig daemon runs at {client.url} and owns the rig"
    daemon_root = Path(status["daemon"]["data_root"])
    if explicit_data and Path(data or default_data_root()).resolve() != daemon_root.resolve():
        raise ConfigError(
            f"{where}, with data root {daemon_root}; this capture asks for {Path(data or default_data_root())}. "
            "Drop --data / $RIG_DATA to capture through the daemon, or set RIG_DAEMON=off if that daemon does not "
            "drive this rig"
        )
    daemon_rig = str(status.get("rig", {}).get("config", ""))
    if config.source != BUILTIN and _same_file(config.source, daemon_rig) is False:
        raise ConfigError(
            f"{where}, with rig config {daemon_rig}; this capture asks for {config.source}. Drop --rig / "
            "$RIG_CONFIG to capture through the daemon, or set RIG_DAEMON=off if that daemon does not drive this rig"
        )
    request = _job_request(subject, sweep, sim_scene, seed, background, where)
    from capture.daemon.specs import parse_request, plan_for

    total = plan_for(parse_request(request)).frameset_count * len(status.get("rig", {}).get("views", []))
    print(f"submitting to the rig daemon at {client.url}", file=sys.stderr, flush=True)
    waiting = {"paused": "the daemon is paused", "estop": "the daemon is e-stopped"}.get(status.get("state", ""))
    ahead = status.get("queue", {}).get("queued", 0) + (1 if status.get("job") else 0)
    if waiting or ahead:
        why = waiting or f"{ahead} job(s) ahead of it"
        print(f"note: {why}; this capture waits in the queue (Ctrl-C cancels it)", file=sys.stderr, flush=True)
    return follow_job(client, request, total, display_class)


def _same_file(a: str, b: str) -> bool:
    try:
        return Path(a).resolve() == Path(b).resolve()
    except OSError:
        return a == b


def _job_request(
    subject: int | None,
    sweep: tuple[float, float, float] | None,
    sim_scene: str,
    seed: int | None,
    background: bool,
    where: str,
) -> dict[str, Any]:
    from capture.daemon.specs import SCENES

    sweep_fields = {"start_deg": sweep[0], "stop_deg": sweep[1], "step_deg": sweep[2]} if sweep else None
    extra = {"seed": seed} if seed is not None else {}
    if background:
        return {"kind": "background", "sweep": sweep_fields, **extra}
    if subject is None or sim_scene not in SCENES:
        raise ConfigError(
            f"{where}; it takes subject captures of the scenes {', '.join(SCENES)}, sweeps, background and "
            f"calibration jobs, not --sim-scene {sim_scene!r}"
            + ("" if subject is not None else " without --subject")
            + ". Stop the daemon (or use another --data with RIG_DAEMON=off) to capture it in-process"
        )
    if sweep_fields:
        return {"kind": "sweep", "subject": subject, "scene": sim_scene, **sweep_fields, **extra}
    return {"kind": "capture", "subject": subject, "scene": sim_scene, **extra}


def follow_job(client: Any, request: dict[str, Any], total: int, display_class: Any) -> dict[str, Any]:
    """Submit `request`, show its progress (display_class(total): a progress display with on_event), return
    the capture summary; raise the job's error (its RigError class where it has one) when it does not succeed.
    Ctrl-C cancels the job."""
    from rig import errors
    from rig.errors import DaemonError

    answer = client.submit(request)
    job_id, since = int(answer["id"]), int(answer.get("event_id", 0))
    try:
        with display_class(total) as display:
            job = _follow(client, job_id, since, display)
    except KeyboardInterrupt:
        try:
            client.cancel(job_id)
            note = f"job {job_id} was cancelled in the daemon"
        except DaemonError as exc:
            note = f"cancelling job {job_id} failed: {exc}"
        raise errors.CaptureAborted(f"interrupted; {note}") from None
    if job["state"] == "succeeded":
        return {"ok": True, **(job.get("result") or {}), "daemon": client.url, "job": job_id}
    message = job.get("error") or f"job {job_id} ended {job['state']}"
    error_class = getattr(errors, job.get("error_type") or "", None)
    if job["state"] in ("cancelled", "interrupted"):
        error: Exception = errors.CaptureAborted(f"job {job_id} {job['state']}: {message}")
    else:
        error = errors.RigError(message)
        if isinstance(error_class, type) and issubclass(error_class, errors.RigError):
            with contextlib.suppress(TypeError):  # CameraErrors takes other arguments: it stays a RigError
                error = error_class(message)
    if job.get("capture_dir"):
        error.capture_dir = job["capture_dir"]  # type: ignore[attr-defined]
    raise error


_FINAL = ("succeeded", "failed", "interrupted", "cancelled")


def _follow(client: Any, job_id: int, since: int, display: Any) -> dict[str, Any]:
    """Draw the job's progress events until it ends; returns its final record."""
    import time

    from capture.runner import CaptureEvent
    from rig.errors import DaemonError

    failures = 0
    while True:
        try:
            for event in client.events(job=job_id, since=since):
                since = event.id or since
                if event.data.get("job_id") != job_id:
                    continue
                if event.kind == "progress":
                    data = event.data
                    display.on_event(
                        CaptureEvent(
                            str(data.get("event", "frame")),
                            str(data.get("capture_id", "")),
                            int(data.get("frames_done", 0)),
                            int(data.get("frames_total", 0)),
                            str(data.get("message", "")),
                        )
                    )
                elif event.kind == "job" and event.data["job"]["state"] in _FINAL:
                    return client.job(job_id)
        except DaemonError:
            failures += 1
            if failures >= 5:
                raise
            time.sleep(0.5)
        job = client.job(job_id)  # the stream ended (the daemon shut down, or dropped a slow reader)
        if job["state"] in _FINAL:
            return job
