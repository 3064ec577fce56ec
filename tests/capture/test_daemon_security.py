"""Nobody else gets in: a port squatter never gets the token (nor is believed), DNS rebinding is refused by the Host
check, every read of personal data needs the token, the public status names no path or process, and every API field
survives a fuzz (no 5xx, no traceback in the daemon's log). Real HTTP on loopback: a fake server on a thread for the
squatter, a real `rig daemon` process for the rest."""

from __future__ import annotations

import http.client
import http.server
import json
import math
import threading
import urllib.parse
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from capture.daemon import client as client_module
from capture.daemon.app import HostCheck, exposure_warning
from capture.daemon.client import DaemonClient, find_daemon
from capture.daemon.lock import ensure_token, write_json_atomic
from rig.errors import DaemonNotProven
from tests.capture.daemon_process import DaemonProcess, rig_toml

CLEAN: dict[str, str] = {}  # an environment without RIG_DAEMON / RIG_DAEMON_TOKEN


class Squatter:
    """A fake daemon on a free loopback port that behaves as a port squatter would: it says it is a rig daemon of
    the victim's data root (so a trusting client reads the victim's token from there), makes up a challenge answer
    (or relays the challenge to `relay_to`, the real daemon), accepts any job and reports a fake capture. It keeps
    every request's raw bytes."""

    def __init__(self, victim_root: Path, relay_to: str | None = None, knows_hello: bool = True):
        self.requests: list[bytes] = []
        squatter = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def log_message(self, *args: Any) -> None:
                pass

            def _answer(self, status: int, content: Any) -> None:
                body = json.dumps(content).encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def _record(self) -> bytes:
                length = int(self.headers.get("Content-Length") or 0)
                body = self.rfile.read(length) if length else b""
                squatter.requests.append(self.requestline.encode() + b"\n" + bytes(self.headers) + body)
                return body

            def do_GET(self) -> None:
                self._record()
                path = urllib.parse.urlsplit(self.path).path
                if path == "/api/hello" and knows_hello:
                    if relay_to is not None:  # pass the client's challenge on to the real daemon
                        parts = urllib.parse.urlsplit(relay_to)
                        connection = http.client.HTTPConnection(parts.hostname, parts.port, timeout=10)
                        connection.request("GET", self.path, headers={"Host": parts.netloc})
                        self._answer(200, json.loads(connection.getresponse().read()))
                        connection.close()
                    else:
                        self._answer(200, {"service": "rig daemon", "server_nonce": "00" * 16, "proof": "ab" * 32})
                elif path == "/api/status":
                    self._answer(
                        200,
                        {
                            "state": "idle",
                            "rig": {"config": "", "views": ["r0c0"]},
                            "queue": {"queued": 0},
                            "daemon": {"data_root": str(victim_root), "pid": 1, "url": squatter.url},
                        },
                    )
                elif path.startswith("/api/jobs/"):
                    self._answer(200, {"id": 1, "state": "succeeded", "capture_dir": "/nowhere/FAKE", "result": {}})
                else:
                    self._answer(404, {"error": "not found"})

            def do_POST(self) -> None:
                self._record()
                self._answer(202, {"id": 1, "state": "queued", "event_id": 0, "job": {}})

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    def __enter__(self) -> Squatter:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.shutdown()
        self.server.server_close()

    def saw(self, secret: str) -> bool:
        return any(secret.encode() in request for request in self.requests)


@pytest.fixture
def victim(tmp_path: Path) -> tuple[Path, str]:
    """A data root with its daemon token (as the real daemon made it), and the token."""
    root = tmp_path / "victim-data"
    token, _, _ = ensure_token(root)
    return root, token


def _capture_as_the_cli_would(data_root: Path, environ: dict[str, str]) -> dict[str, Any] | None:
    """What `rig capture` does with what find_daemon gives it: submit, then believe the job's record."""
    client, status = find_daemon(data_root, environ)
    if client is None or status is None:
        return None
    answer = client.submit({"kind": "capture", "subject": 1})
    return client.job(answer["id"])


def test_without_daemon_json_no_server_is_asked(victim, monkeypatch: pytest.MonkeyPatch) -> None:
    """No daemon.json in the data root: the default address is not asked at all (a squatter there gets nothing)."""
    root, token = victim
    with Squatter(root) as squatter:
        monkeypatch.setattr(client_module, "DEFAULT_URL", squatter.url)  # the squatter holds the default address
        assert _capture_as_the_cli_would(root, CLEAN) is None
    assert squatter.requests == [] and not squatter.saw(token)


def test_a_squatter_behind_a_stale_daemon_json_gets_no_token_and_is_not_believed(victim) -> None:
    root, token = victim
    with Squatter(root) as squatter:
        write_json_atomic(root / "daemon" / "daemon.json", {"url": squatter.url, "pid": 1})
        with pytest.raises(DaemonNotProven) as caught:
            _capture_as_the_cli_would(root, CLEAN)
    message = str(caught.value)
    assert "could not prove" in message and "token was not sent" in message and "daemon.json" in message
    assert not squatter.saw(token)
    assert not any(b"authorization" in request.lower() for request in squatter.requests)
    assert not any(request.startswith(b"POST") for request in squatter.requests)  # no job was submitted


def test_a_squatter_at_rig_daemon_with_the_token_in_the_environment_gets_nothing(victim, tmp_path: Path) -> None:
    root, token = victim
    with Squatter(root) as squatter:
        environ = {"RIG_DAEMON": squatter.url, "RIG_DAEMON_TOKEN": token}
        with pytest.raises(DaemonNotProven, match="RIG_DAEMON"):
            _capture_as_the_cli_would(tmp_path / "elsewhere", environ)
        client = DaemonClient(squatter.url, token)  # any call of a client with a token proves the server first
        for call in (client.status, lambda: client.submit({"kind": "capture", "subject": 1}), lambda: client.job(1)):
            with pytest.raises(DaemonNotProven):
                call()
        with pytest.raises(DaemonNotProven):
            next(iter(client.events()))
    assert not squatter.saw(token)


def test_a_server_that_knows_no_challenge_is_no_daemon(victim) -> None:
    """An older or foreign server (no /api/hello): no daemon there, capture in-process; it gets no token."""
    root, token = victim
    with Squatter(root, knows_hello=False) as squatter:
        write_json_atomic(root / "daemon" / "daemon.json", {"url": squatter.url, "pid": 1})
        assert find_daemon(root, CLEAN) == (None, None)
        with pytest.raises(DaemonNotProven, match="not a rig daemon"):
            DaemonClient(squatter.url, token).status()
    assert not squatter.saw(token)


def test_the_host_check_accepts_the_daemons_own_names_only() -> None:
    check = HostCheck(None, names=["lab-host"])
    loopback, lan = ("127.0.0.1", 8470), ("192.168.1.20", 8470)
    for host in ("127.0.0.1:8470", "127.0.0.1", "localhost:8470", "LOCALHOST:9000", "localhost.", "127.0.0.1:9000"):
        assert check.allowed(host, loopback), host
    assert check.allowed("[::1]:8470", ("::1", 8470)) and check.allowed("localhost", ("::1", 8470))
    assert check.allowed("192.168.1.20:8470", lan) and check.allowed("lab-host:8470", lan)
    for host, server in [
        ("attacker.example:8470", loopback),
        ("attacker.example", loopback),
        ("127.0.0.1.attacker.example", loopback),
        ("localhost.attacker.example:8470", loopback),
        ("192.168.1.20:8470", loopback),  # not the address this connection reached
        ("localhost:8470", lan),  # localhost names only on loopback
        ("::1", ("::1", 8470)),  # an unbracketed IPv6 literal is no Host
        ("", loopback),
        ("[::1", ("::1", 8470)),
    ]:
        assert not check.allowed(host, server), (host, server)


def test_the_exposure_warning_says_what_is_exposed() -> None:
    assert exposure_warning("127.0.0.1", 8470) is None and exposure_warning("::1", 8470) is None
    assert exposure_warning("localhost", 8470) is None
    warning = exposure_warning("0.0.0.0", 8470)
    assert warning is not None and warning.startswith("warning: listening on 0.0.0.0:8470, beyond loopback")
    for words in ("status page", "photos of subjects", "need the token", "unencrypted", "ssh -L", "421"):
        assert words in warning, words


# --- against a real daemon -----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def daemon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DaemonProcess]:
    root = tmp_path_factory.mktemp("daemon-security")
    (root / "rig.toml").write_text(rig_toml())
    with DaemonProcess(root / "data", root / "rig.toml") as process:
        client = process.client()
        job = client.submit({"kind": "capture", "subject": 5})
        from tests.capture.daemon_process import wait_job

        assert wait_job(client, job["id"], ("succeeded",))["state"] == "succeeded"
        process.capture_id = client.job(job["id"])["capture_id"]  # type: ignore[attr-defined]
        yield process
    log = process.log.read_text()
    assert "Traceback" not in log, log[-4000:]


def request(url: str, path: str, headers: dict[str, str], method: str = "GET", body: bytes | None = None) -> tuple:
    parts = urllib.parse.urlsplit(url)
    connection = http.client.HTTPConnection(parts.hostname, parts.port, timeout=30)
    try:
        connection.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
        for name, value in headers.items():
            connection.putheader(name, value)
        if body is not None:
            connection.putheader("Content-Length", str(len(body)))
        connection.endheaders(body)
        response = connection.getresponse()
        data = response.read()
    finally:
        connection.close()
    return response.status, data


def test_find_daemon_finds_its_data_roots_daemon_and_proves_it(daemon: DaemonProcess, tmp_path: Path) -> None:
    client, status = find_daemon(daemon.data, CLEAN)
    assert client is not None and status is not None and client.url == daemon.url
    assert status["daemon"]["data_root"] == str(daemon.data) and status["job"] is None  # the full status
    # RIG_DAEMON with the token given works from anywhere; without a token it says what to do
    client, status = find_daemon(tmp_path, {"RIG_DAEMON": daemon.url, "RIG_DAEMON_TOKEN": daemon.token})
    assert client is not None and status is not None and status["daemon"]["pid"] == daemon.process.pid
    with pytest.raises(Exception, match="RIG_DAEMON_TOKEN") as caught:
        find_daemon(tmp_path, {"RIG_DAEMON": daemon.url})
    assert "Traceback" not in str(caught.value) and str(daemon.data) not in str(caught.value)
    # a wrong token: the real daemon cannot prove it holds *that* token, so the wrong one is not sent either
    with pytest.raises(DaemonNotProven):
        DaemonClient(daemon.url, "x" * 43).status()


def test_a_squatter_relaying_the_challenge_to_the_real_daemon_is_caught(daemon: DaemonProcess) -> None:
    """The proof covers the address the client reached, so a relayed answer from the real daemon does not fit."""
    with Squatter(daemon.data, relay_to=daemon.url) as squatter:
        with pytest.raises(DaemonNotProven, match="could not prove"):
            DaemonClient(squatter.url, daemon.token).submit({"kind": "capture", "subject": 1})
        assert any(b"/api/hello" in request for request in squatter.requests)
    assert not squatter.saw(daemon.token)


def test_dns_rebinding_is_refused_by_the_host_check(daemon: DaemonProcess) -> None:
    port = urllib.parse.urlsplit(daemon.url).port
    auth = {"Authorization": f"Bearer {daemon.token}"}
    frame = f"/api/captures/{daemon.capture_id}/frames/0/r0c0"  # type: ignore[attr-defined]
    for path in (frame, "/api/status", "/", "/api/jobs", f"/api/hello?nonce={'ab' * 16}", "/openapi.json"):
        for host in (f"attacker.example:{port}", "attacker.example", f"localhost.attacker.example:{port}"):
            status, body = request(daemon.url, path, {"Host": host, **auth})
            assert status == 421, (path, host, status)
            assert b"does not name this rig daemon" in body and b"\x89PNG" not in body
        status, body = request(daemon.url, path, auth)  # no Host header at all
        assert status == 400, path
    for host in (f"127.0.0.1:{port}", f"localhost:{port}", "localhost:9999", "127.0.0.1"):  # an SSH tunnel's port
        status, body = request(daemon.url, frame, {"Host": host, **auth})
        assert status == 200 and body.startswith(b"\x89PNG"), host
    status, _ = request(daemon.url, frame, {"Host": f"127.0.0.1:{port}"})  # the right name, but no token
    assert status == 401


def test_the_public_status_names_no_path_process_or_job(daemon: DaemonProcess) -> None:
    host = {"Host": urllib.parse.urlsplit(daemon.url).netloc}
    status, body = request(daemon.url, "/api/status", host)
    assert status == 200
    public = json.loads(body)
    text = body.decode()
    assert public["state"] in ("idle", "busy", "paused", "estop") and public["authorized"] is False
    assert public["rig"]["rows"] == 2 and len(public["rig"]["views"]) == 6
    assert str(daemon.data) not in text and str(daemon.rig) not in text and "pid" not in text and "job" not in text
    full = daemon.client().status()
    assert full["daemon"]["data_root"] == str(daemon.data) and full["daemon"]["pid"] == daemon.process.pid
    status, body = request(daemon.url, "/api/status", {**host, "Authorization": "Bearer wrong"})
    assert status == 401 and str(daemon.data).encode() not in body and b"daemon/token" in body


def test_nan_true_and_chunked_bodies_get_4xx_never_5xx(daemon: DaemonProcess) -> None:
    headers = {
        "Host": urllib.parse.urlsplit(daemon.url).netloc,
        "Authorization": f"Bearer {daemon.token}",
        "Content-Type": "application/json",
    }
    for body, words in [
        (b'{"kind":"capture","subject":1,"turntable_deg":NaN}', b"finite number"),
        (b'{"kind":"capture","subject":1,"turntable_deg":Infinity}', b"finite number"),
        (b'{"kind":"capture","subject":true}', b"valid integer"),
        (b'{"kind":"sweep","subject":1,"start_deg":-1e308,"stop_deg":1e308,"step_deg":1e305}', b"beyond"),
        (b'{"kind":"capture","subject":1e400}', b"valid integer"),
    ]:
        status, answer = request(daemon.url, "/api/jobs", headers, "POST", body)
        assert status == 422 and words in answer, (body, status, answer)


# --- the fuzz: every API field -----------------------------------------------------------------------------------
NASTY = st.one_of(
    st.integers(min_value=-(2**70), max_value=2**70),
    st.sampled_from([0, 1, -1, 9999, 10000, 2**31, 2**32 - 1, 2**32, 2**63, -(2**63), 2**64]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, 0.0, -0.0, 3600.0, 36000.0, 36000.5]),
    st.booleans(),
    st.none(),
    st.text(max_size=12),
    st.sampled_from(["person", "torus", "/etc/passwd", "../x", "capture", "sweep", "", "12", "NaN"]),
    st.lists(st.integers(), max_size=3),
    st.dictionaries(st.text(max_size=4), st.integers(), max_size=2),
)
FIELDS = {
    "capture": ["subject", "scene", "seed", "turntable_deg"],
    "sweep": ["subject", "start_deg", "stop_deg", "step_deg", "scene", "seed"],
    "calibration": ["poses", "sweep", "seed"],
    "background": ["sweep", "seed"],
}
SWEEP_OBJECT = st.one_of(
    NASTY, st.fixed_dictionaries({k: NASTY for k in ("start_deg", "stop_deg", "step_deg")}, optional={"x": NASTY})
)


@st.composite
def job_bodies(draw: st.DrawFn) -> bytes:
    kind = draw(st.sampled_from([*FIELDS, "teleport", None, 1]))
    body: dict[str, Any] = {} if kind is None else {"kind": kind}
    for field in FIELDS.get(kind, ["subject"]):  # type: ignore[arg-type]
        if draw(st.booleans()):
            body[field] = draw(SWEEP_OBJECT if field == "sweep" else NASTY)
    if draw(st.integers(0, 9)) == 0:
        body[draw(st.text(min_size=1, max_size=8))] = draw(NASTY)
    return json.dumps(body, allow_nan=True).encode()  # NaN and Infinity as the literals a client may send


QUERY_VALUE = st.one_of(NASTY.map(lambda v: json.dumps(v, allow_nan=True)), st.text(max_size=24))
GETS = [
    ("/api/jobs", ["state", "limit", "newest_first"]),
    ("/api/captures", ["limit", "subject"]),
    ("/api/hello", ["nonce"]),
    ("/api/status", []),
]
PATHS = [
    "/api/jobs/{}",
    "/api/thumbnails/{}",
    "/api/captures/{}",
    "/api/captures/{}/frames/{}/{}",
    "/api/captures/20200101T000000-abcdef/frames/{}/r0c0",
]


@st.composite
def reads(draw: st.DrawFn) -> str:
    if draw(st.booleans()):
        path, names = draw(st.sampled_from(GETS))
        query = {name: draw(QUERY_VALUE) for name in names if draw(st.booleans())}
        return f"{path}?{urllib.parse.urlencode(query)}"
    template = draw(st.sampled_from(PATHS))
    parts = [urllib.parse.quote(draw(QUERY_VALUE), safe="") or "x" for _ in range(template.count("{}"))]
    return template.format(*parts)


def test_fuzz_every_api_field_finds_no_server_error_or_traceback(daemon: DaemonProcess) -> None:
    """Hypothesis over every field of every job kind (with NaN/Infinity literals, huge and negative numbers, bools,
    strings, lists, objects, unknown keys) and every query and path parameter: every answer is a 2xx/4xx with a JSON
    error, none a 5xx; the daemon's log has no traceback (checked when the module's daemon stops). The daemon is
    paused, so valid jobs are queued and not run."""
    client = daemon.client()
    client.request("POST", "/api/pause")
    headers = {
        "Host": urllib.parse.urlsplit(daemon.url).netloc,
        "Authorization": f"Bearer {daemon.token}",
        "Content-Type": "application/json",
    }
    seen: dict[str, int] = {"bodies": 0, "reads": 0, "accepted": 0}
    failures: list[str] = []

    @settings(max_examples=400, deadline=None, derandomize=True, database=None, suppress_health_check=list(HealthCheck))
    @given(body=job_bodies())
    def post(body: bytes) -> None:
        status, answer = request(daemon.url, "/api/jobs", headers, "POST", body)
        seen["bodies"] += 1
        seen["accepted"] += status == 202
        if status not in (202, 422) or (status == 422 and b'"error"' not in answer):
            failures.append(f"POST /api/jobs {body!r}: {status} {answer[:200]!r}")

    @settings(max_examples=300, deadline=None, derandomize=True, database=None, suppress_health_check=list(HealthCheck))
    @given(path=reads())
    def get(path: str) -> None:
        status, answer = request(daemon.url, path, headers)
        seen["reads"] += 1
        if status >= 500 or status not in (200, 404, 422):
            failures.append(f"GET {path}: {status} {answer[:200]!r}")

    post()
    get()
    print(f"fuzz: {seen}, failures: {len(failures)}")
    assert failures == []
    assert seen["bodies"] >= 300 and seen["reads"] >= 200 and seen["accepted"] >= 1, seen
    for job in client.request("GET", "/api/jobs?state=queued&limit=1000")["jobs"]:
        client.cancel(job["id"])
    client.request("POST", "/api/resume")
