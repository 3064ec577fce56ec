"""Serving the daemon's app: the listening socket (a clear error when the address is taken) and uvicorn's server
with a signal handling that lets the running job end cleanly (its capture kept, marked incomplete)."""

from __future__ import annotations

import signal
import socket
from typing import Any

from rig.errors import ConfigError, DaemonAddressInUse


class GracefulServer:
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


def ignore_signal(sig: int, frame: Any) -> None:
    pass


def bind_listener(host: str, port: int) -> socket.socket:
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


def url_host(host: str) -> str:
    if host in ("0.0.0.0", ""):
        return "127.0.0.1"
    if host == "::":
        return "[::1]"
    return f"[{host}]" if ":" in host else host
