"""`rig daemon`: the lab capture daemon (composition root: picks the backend, opens the store, serves the API).

    rig daemon [--host 127.0.0.1] [--port 8470] [--data DIR] [--rig FILE]

Takes the rig lock (<data>/daemon/rig.lock) before it binds the port, so a second daemon (or an in-process capture)
on the same data root is refused with a clear error. The bearer token is created at the first start in
<data>/daemon/token (mode 0600) and printed that once. SIGTERM (and Ctrl-C) shut down gracefully: the running job is
interrupted cleanly (its capture kept, marked incomplete), the queue is kept for the next start, the exit code is 0.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import socket
import sys
from pathlib import Path
from typing import Any

from rig.config import RigConfig, default_data_root, resolve_config
from rig.errors import ConfigError, RigError

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8470
LOOPBACK = ("127.0.0.1", "::1", "localhost")


class BackendRig:
    """The daemon's RigProvider for `config`'s backend: opens the devices of each job (the sim builds the subject's
    scene; a board for calibration jobs, the empty rig for background jobs)."""

    def __init__(self, config: RigConfig):
        self.config = config
        self.rig_info: dict[str, Any] = {
            "name": config.rig.name,
            "backend": config.rig.backend,
            "rows": config.rig.rows,
            "cols": config.rig.cols,
            "config": config.source,
            "views": [str(v) for v in config.views],
            "image_size": [config.cameras.width, config.cameras.height],
            "turntable_enabled": config.turntable.enabled,
            "move_timeout_s": config.turntable.move_timeout_s,
            "sync": "simulated synchronous trigger" if config.rig.backend == "sim" else "software trigger",
        }

    def open(self, request: Any) -> Any:
        from capture.daemon.worker import OpenedRig
        from rig.cli.backends import open_devices

        config = self.config
        sim = config.rig.backend == "sim"
        seed = getattr(request, "seed", None)
        if seed is not None:
            if not sim:
                raise ConfigError(f"seed applies to the sim backend only ({config.source}: {config.rig.backend})")
            config = config.with_updates(sim={"seed": seed})
        info: dict[str, Any] = {}
        subject = getattr(request, "subject", None)
        if request.kind == "calibration":
            if not sim:
                raise ConfigError(
                    "calibration jobs drive the sim's board holder; for a hardware rig capture board images and use "
                    "rig calibrate solve --images"
                )
            from rig.boards import BoardSpec
            from rig.cli.calibrate_cmd import CALIBRATION_BOARD
            from sim.board import make_board_scene  # the composition root may pick the sim's scene

            spec = BoardSpec(**CALIBRATION_BOARD)
            devices = open_devices(config, make_board_scene(spec))
            info["board"] = spec.to_json()
            scene_name = "board"
        else:
            scene_name = "empty" if request.kind == "background" else getattr(request, "scene", "person")
            if not sim and scene_name not in ("person", "empty"):
                raise ConfigError(f"scene {scene_name!r} applies to the sim backend only")
            devices = open_devices(config, scene_name if sim else None, subject)
        if devices.ground_truth is not None:
            info["scene"] = devices.ground_truth.scene_info()
        if sim:
            info["sim"] = {"seed": config.sim.seed, "scene": scene_name}
        return OpenedRig(devices, info)


def run_daemon(host: str, port: int, data: Path | None, rig_file: Path | None) -> int:
    """Serve until SIGTERM / Ctrl-C; returns the exit code."""
    import uvicorn

    from capture.daemon.app import create_app
    from capture.daemon.lock import ensure_token
    from capture.daemon.worker import Daemon
    from rig.cli.backends import open_store

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("capture.runner").setLevel(logging.WARNING)  # one line per frame is for the event stream
    # The sim renders and the runner's Python code share the GIL with the HTTP threads: a 1 ms switch interval
    # (default 5 ms) bounds how long a request waits for the GIL behind them.
    sys.setswitchinterval(0.001)
    config = resolve_config(rig_file)
    store = open_store(config, data or default_data_root())
    daemon = Daemon(store, BackendRig(config))
    try:
        daemon.start()  # the rig lock first: RigBusy when another daemon or capture drives this rig
    except BaseException:
        store.close()
        raise
    try:
        listener = _bind(host, port)
        bound_port = listener.getsockname()[1]
        url = f"http://{_url_host(host)}:{bound_port}"
        token, token_path, created = ensure_token(store.root)
        daemon.announce(url)
        app = create_app(daemon, token)
        print(f"rig daemon {url}  data root {store.root}  rig {config.source} ({config.rig.backend})", flush=True)
        if created:
            print(f"token (printed once; kept in {token_path}, mode 0600): {token}", flush=True)
            print(f"status page: {url}/#token={token}", flush=True)
        else:
            print(f"token: in {token_path}; status page: {url}/", flush=True)
        if host not in LOOPBACK:
            print(
                f"warning: listening on {host}, not only on loopback; anyone who can reach it sees the status "
                "page (the token still guards every action)",
                file=sys.stderr,
                flush=True,
            )
        server = _Server(
            uvicorn.Config(app, log_level="warning", access_log=False, timeout_graceful_shutdown=5, lifespan="off"),
            daemon,
        )
        # uvicorn re-raises the signal it caught once it has shut down; with these handlers that ends in exit 0.
        previous = {sig: signal.signal(sig, _ignore) for sig in (signal.SIGTERM, signal.SIGINT)}
        try:
            server.run(sockets=[listener])
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
    finally:
        daemon.stop()
        store.close()
    print("rig daemon stopped", flush=True)
    return 0


class _Server:
    """uvicorn's Server, telling the daemon to interrupt its job and end its event streams on the first signal.

    A signal handler must not take locks (a second signal would re-enter it while it holds one), so the handler only
    writes a byte to a pipe; a watcher thread does the daemon's shutdown."""

    def __new__(cls, config: Any, daemon: Any) -> Any:
        import os
        import threading

        import uvicorn

        read_end, write_end = os.pipe()
        reason = ["the daemon was stopped"]

        def watch() -> None:
            os.read(read_end, 1)
            daemon.shutdown(reason[0])

        threading.Thread(target=watch, name="daemon-signal-watcher", daemon=True).start()

        class Server(uvicorn.Server):
            notified = False

            def handle_exit(self, sig: int, frame: Any) -> None:
                if not self.notified:
                    self.notified = True
                    reason[0] = f"the daemon was stopped ({signal.Signals(sig).name}) during this job"
                    os.write(write_end, b"x")
                super().handle_exit(sig, frame)

        return Server(config)


def _ignore(sig: int, frame: Any) -> None:
    pass


def _bind(host: str, port: int) -> socket.socket:
    """A listening socket (port 0: any free port), or a clear error when the address is taken."""
    if not 0 <= port <= 65535:
        raise ConfigError(f"--port {port}: a port is 0..65535 (0 picks a free one)")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise ConfigError(f"--host {host!r}: cannot resolve it ({exc.strerror})") from None
    family, kind, proto, _, address = infos[0]
    listener = socket.socket(family, kind, proto)
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        listener.bind(address)
    except OSError as exc:
        listener.close()
        raise DaemonAddressInUse(
            f"cannot listen on {host}:{port}: {exc.strerror} (is another rig daemon running? pick another --port)"
        ) from None
    listener.listen(128)
    listener.set_inheritable(True)
    return listener


class DaemonAddressInUse(RigError, OSError):
    """The daemon's address is taken."""


def _url_host(host: str) -> str:
    if host in ("0.0.0.0", ""):
        return "127.0.0.1"
    if host == "::":
        return "[::1]"
    return f"[{host}]" if ":" in host else host


# --- `rig capture` through a running daemon ----------------------------------------------------------------------
def capture_through_daemon(
    config: RigConfig,
    data: Path | None,
    subject: int | None,
    sweep: tuple[float, float, float] | None,
    sim_scene: str,
    seed: int | None,
    background: bool,
    as_json: bool,
) -> dict[str, Any] | None:
    """When a rig daemon answers at the configured address (capture.daemon.client.find_daemon): submit the capture
    as a job, follow its progress, and return the same summary an in-process capture prints. None: no daemon, capture
    in-process."""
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
    from rig.cli.capture_cmd import ProgressDisplay

    total = plan_for(parse_request(request)).frameset_count * len(status.get("rig", {}).get("views", []))
    print(f"submitting to the rig daemon at {client.url}", file=sys.stderr, flush=True)
    waiting = {"paused": "the daemon is paused", "estop": "the daemon is e-stopped"}.get(status.get("state", ""))
    ahead = status.get("queue", {}).get("queued", 0) + (1 if status.get("job") else 0)
    if waiting or ahead:
        why = waiting or f"{ahead} job(s) ahead of it"
        print(f"note: {why}; this capture waits in the queue (Ctrl-C cancels it)", file=sys.stderr, flush=True)
    return follow_job(client, request, total, ProgressDisplay)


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
    """Submit `request`, show its progress (display_class: capture_cmd.ProgressDisplay, for `total` frames), return
    the capture summary; raise the job's error (its RigError class where it has one) when it does not succeed.
    Ctrl-C cancels the job."""
    from capture.daemon.client import DaemonError
    from rig import errors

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

    from capture.daemon.client import DaemonError
    from capture.runner import CaptureEvent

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
