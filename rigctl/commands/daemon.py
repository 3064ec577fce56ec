"""`rig daemon`: the lab capture daemon's assembly (the backend by name, the store, the API app, the server).

    rig daemon [--host 127.0.0.1] [--port 8470] [--data DIR] [--rig FILE] [--workers N] [--scheduler URL]

Takes the rig lock (<data>/daemon/rig.lock) before it binds the port, so a second daemon (or an in-process capture)
on the same data root is refused with a clear error. The bearer token is created at the first start in
<data>/daemon/token (mode 0600) and printed that once. SIGTERM (and Ctrl-C) shut down gracefully: the running job is
interrupted cleanly (its capture kept, marked incomplete), the queue is kept for the next start, the exit code is 0.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from rigctl.options import DataOption, RigOption, SchedulerOption, WorkersOption, run

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8470


def daemon(
    host: Annotated[
        str, typer.Option("--host", help="Address to listen on (loopback unless told otherwise).", metavar="ADDRESS")
    ] = DEFAULT_HOST,
    port: Annotated[int, typer.Option("--port", help="Port (0: any free port, printed at start).", metavar="N")] = (
        DEFAULT_PORT
    ),
    data: DataOption = None,
    rig_file: RigOption = None,
    workers: WorkersOption = None,
    scheduler: SchedulerOption = None,
) -> None:
    """The lab capture daemon: owns the rig, runs queued captures one at a time (guided calibrations too: the
    page's Take / Stop) and processing jobs (calibration solve, model build, match, morph, lumigraph build) beside
    them, serves the HTTP API and the status page at http://HOST:PORT/ (see docs/daemon.md). The token is created
    in DATA/daemon/token at the first start.
    --workers / --scheduler: where the per-view work of model builds and morphs runs."""

    def body() -> None:
        raise typer.Exit(run_daemon(host, port, data, rig_file, workers, scheduler))

    run(False, body)


def run_daemon(
    host: str,
    port: int,
    data: Path | None,
    rig_file: Path | None,
    workers: int | None = None,
    scheduler: str | None = None,
) -> int:
    """Serve until SIGTERM / Ctrl-C; returns the exit code."""
    import logging
    import signal
    import sys

    import uvicorn

    from capture.daemon.app import create_app, exposure_warning
    from capture.daemon.lock import ensure_token
    from capture.daemon.server import GracefulServer, bind_listener, ignore_signal, url_host
    from capture.daemon.worker import Daemon
    from rig.config import default_data_root, resolve_config
    from rigctl.backends import BackendRig, open_store, processors

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("capture.runner").setLevel(logging.WARNING)  # one line per frame is for the event stream
    # The sim renders and the runner's Python code share the GIL with the HTTP threads: a 1 ms switch interval
    # (default 5 ms) bounds how long a request waits for the GIL behind them.
    sys.setswitchinterval(0.001)
    config = resolve_config(rig_file)
    store = open_store(config, data or default_data_root())
    daemon = Daemon(store, BackendRig(config, store.root), processors=processors(config, scheduler, workers))
    try:
        daemon.start()  # the rig lock first: RigBusy when another daemon or capture drives this rig
    except BaseException:
        store.close()
        raise
    try:
        listener = bind_listener(host, port)
        bound_port = listener.getsockname()[1]
        url = f"http://{url_host(host)}:{bound_port}"
        token, token_path, created = ensure_token(store.root)
        daemon.announce(url)
        app = create_app(daemon, token)
        print(f"rig daemon {url}  data root {store.root}  rig {config.source} ({config.rig.backend})", flush=True)
        if created:
            print(f"token (printed once; kept in {token_path}, mode 0600): {token}", flush=True)
            print(f"status page: {url}/#token={token}", flush=True)
        else:
            print(f"token: in {token_path}; status page: {url}/", flush=True)
        warning = exposure_warning(host, bound_port)
        if warning is not None:
            print(warning, file=sys.stderr, flush=True)
        server = GracefulServer(
            uvicorn.Config(app, log_level="warning", access_log=False, timeout_graceful_shutdown=5, lifespan="off"),
            daemon,
        )
        # uvicorn re-raises the signal it caught once it has shut down; with these handlers that ends in exit 0.
        previous = {sig: signal.signal(sig, ignore_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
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


def register(app: typer.Typer) -> None:
    app.command("daemon")(daemon)
