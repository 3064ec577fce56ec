"""A small client of the rig daemon's HTTP API, on the standard library only (it loads in milliseconds, so `rig
capture` can look for a daemon before every capture).

Where the daemon is (`find_daemon`):
1. `$RIG_DAEMON`: its URL (e.g. `http://127.0.0.1:8470`); `off` (or `none`, `0`) never uses a daemon;
2. else the URL the daemon of this data root wrote to `<data>/daemon/daemon.json` (mode 0600, in the 0700 daemon
   directory); with no daemon.json there is no daemon of this data root, and nothing is asked.
The token: `$RIG_DAEMON_TOKEN`, else `<this data root>/daemon/token`. Nothing a server answers ever names where the
token is or where a capture goes.

Before a client sends its token, the server must prove it holds the same token, on the same TCP connection: the
client sends a random nonce (`GET /api/hello?nonce=N`), the server answers a nonce of its own and
HMAC-SHA256(token, context | N | its nonce | its socket address) (`capture.daemon.lock.token_proof`); the client
checks it against the address it is connected to (so a squatter cannot relay the challenge to the real daemon on
another port), and only then sends `Authorization: Bearer <token>` on that connection, which never reconnects
silently. A server that fails the proof gets nothing (`DaemonNotProven`).
"""

from __future__ import annotations

import hmac
import http.client
import json
import os
import secrets
import urllib.parse
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from capture.daemon.lock import token_proof
from rig.errors import ConfigError, DaemonError, DaemonNotProven

DEFAULT_URL = "http://127.0.0.1:8470"  # what `rig daemon` listens on by default (never asked without daemon.json)
OFF = ("off", "none", "0", "no", "false")


@dataclass(frozen=True)
class StreamEvent:
    id: int | None
    kind: str
    data: dict[str, Any]


class DaemonClient:
    """Calls one daemon. With `token`, every connection first makes the server prove it holds the token (see the
    module's docstring), then sends it; without, only the public calls work (`hello`, the public `status`)."""

    def __init__(self, url: str, token: str | None = None, timeout_s: float = 15.0):
        parsed = urllib.parse.urlsplit(url)
        if parsed.scheme != "http" or not parsed.hostname:
            raise ConfigError(f"daemon address {url!r}: expected http://HOST:PORT (e.g. {DEFAULT_URL})")
        self.url = url.rstrip("/")
        self.host = parsed.hostname
        self.port = parsed.port or 80
        self.token = token
        self.timeout_s = timeout_s

    def _connection(self, timeout_s: float | None = None) -> http.client.HTTPConnection:
        """A connection to the daemon; with a token, one whose server has proven it holds the token."""
        connection = http.client.HTTPConnection(self.host, self.port, timeout=timeout_s or self.timeout_s)
        if self.token:
            try:
                self._prove(connection)
            except BaseException:
                connection.close()
                raise
        return connection

    def _prove(self, connection: http.client.HTTPConnection) -> None:
        """The challenge on `connection`: DaemonNotProven unless the server answers it with the token's proof for
        the address this connection reached. The connection then never reconnects on its own (a new connection
        would be to a server that proved nothing)."""
        assert self.token
        try:
            connection.connect()
            peer = connection.sock.getpeername()
            nonce = secrets.token_hex(16)
            connection.request("GET", f"/api/hello?nonce={nonce}", headers={"Accept": "application/json"})
            response = connection.getresponse()
            raw = response.read()
        except (OSError, http.client.HTTPException) as exc:
            raise DaemonError(f"cannot reach the rig daemon at {self.url} ({exc})") from None
        try:
            answer = json.loads(raw) if response.status == 200 else {}
        except ValueError:
            answer = {}
        if not isinstance(answer, dict):
            answer = {}
        server_nonce, proof = answer.get("server_nonce"), answer.get("proof")
        if not (isinstance(server_nonce, str) and isinstance(proof, str)):
            raise DaemonNotProven(
                f"the server at {self.url} is not a rig daemon that can prove it holds the token (GET /api/hello: "
                f"{response.status}); the token was not sent",
                response.status,
            )
        expected = token_proof(self.token, nonce, server_nonce, (peer[0], peer[1]))
        if not hmac.compare_digest(proof.encode(), expected.encode()):
            raise DaemonNotProven(
                f"the server at {self.url} could not prove that it holds the token (a program squatting the port, a "
                "stale daemon.json, or the daemon of another data root); the token was not sent",
                response.status,
            )
        if response.will_close or connection.sock is None:
            raise DaemonError(f"the rig daemon at {self.url} closed the connection after the challenge")
        connection.auto_open = 0  # a silent reconnect would reach a server that proved nothing

    def request(self, method: str, path: str, body: Any = None, timeout_s: float | None = None) -> dict[str, Any]:
        """One call; the decoded JSON answer. DaemonError for a refused connection or an HTTP error (with the
        daemon's own message)."""
        headers = {"Accept": "application/json"}
        data = None
        if body is not None:
            data = json.dumps(body).encode()
            headers["Content-Type"] = "application/json"
        connection = self._connection(timeout_s)  # with a token: the server has proven it holds it
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        try:
            connection.request(method, path, body=data, headers=headers)
            response = connection.getresponse()
            raw = response.read()
        except (OSError, http.client.HTTPException) as exc:
            raise DaemonError(f"cannot reach the rig daemon at {self.url} ({exc})") from None
        finally:
            connection.close()
        try:
            answer = json.loads(raw) if raw else {}
        except ValueError:
            answer = {"error": raw[:200].decode(errors="replace")}
        if response.status >= 400:
            message = answer.get("error") or answer.get("detail") or response.reason
            raise DaemonError(
                f"rig daemon {self.url}: {method} {path}: {response.status} {message}", response.status, answer
            )
        return answer

    # --- the API ----------------------------------------------------------------------------------------------------
    def hello(self, timeout_s: float | None = None) -> dict[str, Any]:
        """The public greeting (a challenge nobody checks): tells whether a rig daemon answers at all."""
        answer = self.request("GET", f"/api/hello?nonce={secrets.token_hex(16)}", timeout_s=timeout_s)
        if answer.get("service") != "rig daemon":
            raise DaemonError(f"the server at {self.url} is not a rig daemon", 200, answer)
        return answer

    def status(self, timeout_s: float | None = None) -> dict[str, Any]:
        return self.request("GET", "/api/status", timeout_s=timeout_s)

    def submit(self, request: dict[str, Any]) -> dict[str, Any]:
        return self.request("POST", "/api/jobs", request)

    def job(self, job_id: int) -> dict[str, Any]:
        return self.request("GET", f"/api/jobs/{int(job_id)}")

    def cancel(self, job_id: int) -> dict[str, Any]:
        return self.request("POST", f"/api/jobs/{int(job_id)}/cancel")

    def take(self, job_id: int) -> dict[str, Any]:
        """A guided calibration job's next frameset: {job, takes_pending}."""
        return self.request("POST", f"/api/jobs/{int(job_id)}/take")

    def stop(self, job_id: int) -> dict[str, Any]:
        """Finish a guided calibration job (its capture complete); the job, ended unless it took over 10 s."""
        return self.request("POST", f"/api/jobs/{int(job_id)}/stop")

    def events(
        self, job: int | None = None, since: int | None = None, idle_timeout_s: float = 60.0
    ) -> Iterator[StreamEvent]:
        """The Server-Sent Events stream (of one job, and the daemon-wide events); ends when the daemon ends it.
        The daemon sends a keepalive every 10 s, so `idle_timeout_s` of silence means it is gone (DaemonError)."""
        query = urllib.parse.urlencode({k: v for k, v in (("job", job), ("since", since)) if v is not None})
        connection = self._connection(idle_timeout_s)
        headers = {"Accept": "text/event-stream"}
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        try:
            connection.request("GET", f"/api/events?{query}", headers=headers)
            response = connection.getresponse()
            if response.status != 200:
                raise DaemonError(f"rig daemon {self.url}: event stream refused ({response.status})", response.status)
            fields: dict[str, str] = {}
            while True:
                line = response.readline()
                if not line:
                    return
                text = line.decode().rstrip("\r\n")
                if text == "":
                    if "data" in fields:
                        identifier = fields.get("id")
                        yield StreamEvent(
                            int(identifier) if identifier and identifier.isdigit() else None,
                            fields.get("event", "message"),
                            json.loads(fields["data"]),
                        )
                    fields = {}
                elif not text.startswith(":") and ":" in text:
                    name, value = text.split(":", 1)
                    fields[name] = value[1:] if value.startswith(" ") else value
        except TimeoutError:
            raise DaemonError(f"the rig daemon at {self.url} went silent (no event for {idle_timeout_s:g} s)") from None
        except (OSError, http.client.HTTPException) as exc:
            raise DaemonError(f"lost the rig daemon at {self.url} ({exc})") from None
        finally:
            connection.close()


def daemon_url(data_root: Path | None, environ: dict[str, str] | None = None) -> tuple[str | None, str]:
    """(URL, where it came from): `$RIG_DAEMON`, else `<data_root>/daemon/daemon.json`; (None, why) when switched
    off or when no daemon of this data root announced itself."""
    environ = dict(os.environ if environ is None else environ)
    configured = environ.get("RIG_DAEMON", "").strip()
    if configured:
        if configured.lower() in OFF:
            return None, "RIG_DAEMON"
        return configured, "RIG_DAEMON"
    if data_root is not None:
        announced = Path(data_root) / "daemon" / "daemon.json"
        try:
            url = json.loads(announced.read_text()).get("url")
        except (OSError, ValueError, AttributeError):
            url = None
        if isinstance(url, str) and url:
            return url, str(announced)
    return None, "no daemon.json"


def read_token(data_root: Path | None, environ: dict[str, str] | None = None) -> str | None:
    """`$RIG_DAEMON_TOKEN`, else the token in `<data_root>/daemon/token` (None when neither is there or readable)."""
    environ = dict(os.environ if environ is None else environ)
    token = environ.get("RIG_DAEMON_TOKEN", "").strip()
    if token:
        return token
    if data_root is None:
        return None
    try:
        return (Path(data_root) / "daemon" / "token").read_text().strip() or None
    except OSError:
        return None


def find_daemon(
    data_root: Path | None, environ: dict[str, str] | None = None, timeout_s: float = 1.0
) -> tuple[DaemonClient | None, dict[str, Any] | None]:
    """(client with its token, the daemon's full status) when the daemon of `data_root` (or `$RIG_DAEMON`) answers
    and proves it holds the token, else (None, None) when none answers there (capture in-process). A rig daemon
    that answers while no token can be read is a ConfigError; a server that fails the proof is DaemonNotProven
    (the token is never sent to it)."""
    environ = dict(os.environ if environ is None else environ)
    url, source = daemon_url(data_root, environ)
    if url is None:
        return None, None
    try:
        DaemonClient(url).hello(timeout_s=timeout_s)
    except DaemonError:
        return None, None  # nothing answers there, or not a rig daemon
    token = read_token(data_root, environ)
    if token is None:
        where = f"{Path(data_root) / 'daemon' / 'token'}" if data_root is not None else "a data root"
        raise ConfigError(
            f"a rig daemon answers at {url} (from {source}), but there is no token: none in $RIG_DAEMON_TOKEN and "
            f"none readable in {where}. Set RIG_DAEMON_TOKEN to the daemon's token (or give --data the daemon's data "
            "root), or RIG_DAEMON=off to capture without the daemon"
        )
    client = DaemonClient(url, token)
    try:
        status = client.status(timeout_s=timeout_s)
    except DaemonNotProven as exc:
        hint = (
            f" If the daemon of this data root is not running, {source} is stale: delete it."
            if source != "RIG_DAEMON"
            else " Check RIG_DAEMON and RIG_DAEMON_TOKEN."
        )
        raise DaemonNotProven(f"{exc}.{hint} RIG_DAEMON=off captures without a daemon", exc.status) from None
    return client, status
