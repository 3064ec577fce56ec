"""A small client of the rig daemon's HTTP API, on the standard library only (it loads in milliseconds, so `rig
capture` can look for a daemon before every capture).

Where the daemon is (`find_daemon`):
1. `$RIG_DAEMON`: its URL (e.g. `http://127.0.0.1:8470`); `off` (or `none`, `0`) never uses a daemon;
2. else the URL a running daemon of this data root wrote to `<data>/daemon/daemon.json`;
3. else the default `http://127.0.0.1:8470`.
The token: `$RIG_DAEMON_TOKEN`, else `<the daemon's data root>/daemon/token` (readable by the user who started it).
"""

from __future__ import annotations

import http.client
import json
import os
import urllib.parse
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rig.errors import ConfigError, RigError

DEFAULT_URL = "http://127.0.0.1:8470"
OFF = ("off", "none", "0", "no", "false")


class DaemonError(RigError, ConnectionError):
    """The daemon could not be reached, or answered with an error (the message has its answer)."""

    def __init__(self, message: str, status: int | None = None, body: dict[str, Any] | None = None):
        super().__init__(message)
        self.status = status
        self.body = body or {}


@dataclass(frozen=True)
class StreamEvent:
    id: int | None
    kind: str
    data: dict[str, Any]


class DaemonClient:
    """Calls one daemon. `token` is needed for the mutating calls (submit, cancel, pause, resume, estop)."""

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
        return http.client.HTTPConnection(self.host, self.port, timeout=timeout_s or self.timeout_s)

    def request(self, method: str, path: str, body: Any = None, timeout_s: float | None = None) -> dict[str, Any]:
        """One call; the decoded JSON answer. DaemonError for a refused connection or an HTTP error (with the
        daemon's own message)."""
        headers = {"Accept": "application/json"}
        data = None
        if body is not None:
            data = json.dumps(body).encode()
            headers["Content-Type"] = "application/json"
        if self.token and method != "GET":
            headers["Authorization"] = f"Bearer {self.token}"
        connection = self._connection(timeout_s)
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
    def status(self, timeout_s: float | None = None) -> dict[str, Any]:
        return self.request("GET", "/api/status", timeout_s=timeout_s)

    def submit(self, request: dict[str, Any]) -> dict[str, Any]:
        return self.request("POST", "/api/jobs", request)

    def job(self, job_id: int) -> dict[str, Any]:
        return self.request("GET", f"/api/jobs/{int(job_id)}")

    def cancel(self, job_id: int) -> dict[str, Any]:
        return self.request("POST", f"/api/jobs/{int(job_id)}/cancel")

    def events(
        self, job: int | None = None, since: int | None = None, idle_timeout_s: float = 60.0
    ) -> Iterator[StreamEvent]:
        """The Server-Sent Events stream (of one job, and the daemon-wide events); ends when the daemon ends it.
        The daemon sends a keepalive every 10 s, so `idle_timeout_s` of silence means it is gone (DaemonError)."""
        query = urllib.parse.urlencode({k: v for k, v in (("job", job), ("since", since)) if v is not None})
        connection = self._connection(idle_timeout_s)
        try:
            connection.request("GET", f"/api/events?{query}", headers={"Accept": "text/event-stream"})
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
    """(URL or None when switched off, where it came from)."""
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
    return DEFAULT_URL, "default"


def find_daemon(
    data_root: Path | None, environ: dict[str, str] | None = None, timeout_s: float = 1.0
) -> tuple[DaemonClient | None, dict[str, Any] | None]:
    """(client with its token, the daemon's status) when a rig daemon answers at the configured address, else
    (None, None). The token is read here; a daemon without a readable token is an error (ConfigError)."""
    environ = dict(os.environ if environ is None else environ)
    url, _ = daemon_url(data_root, environ)
    if url is None:
        return None, None
    client = DaemonClient(url)
    try:
        status = client.status(timeout_s=timeout_s)
    except DaemonError:
        return None, None
    if not isinstance(status.get("daemon"), dict) or "data_root" not in status["daemon"]:
        return None, None  # something else listens there
    token = environ.get("RIG_DAEMON_TOKEN", "").strip()
    if not token:
        path = Path(status["daemon"]["data_root"]) / "daemon" / "token"
        try:
            token = path.read_text().strip()
        except OSError as exc:
            raise ConfigError(
                f"a rig daemon runs at {url}, but its token {path} cannot be read ({exc.strerror}); set "
                "RIG_DAEMON_TOKEN to the token, or RIG_DAEMON=off to capture without the daemon"
            ) from None
    client.token = token
    return client, status
