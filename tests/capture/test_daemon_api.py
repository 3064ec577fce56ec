"""The daemon's HTTP API against a real `rig daemon` process on a loopback port: the job flow end to end (submit,
progress events over SSE, files on disk, catalog rows), auth, request validation, pause / resume / cancel / e-stop,
concurrent clients, and a bounded schemathesis run against the OpenAPI schema."""

from __future__ import annotations

import http.client
import json
import sqlite3
import stat
import threading
import time
import urllib.parse
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode

from capture.store import read_manifest, verify_capture
from tests.capture.daemon_process import DaemonProcess, EventRecorder, rig_toml, wait_for, wait_job

SLOW = "[sim.timing]\ndegrees_per_s = 60.0\n"  # a 30 deg move takes 0.5 s: long enough to pause and e-stop in


def raw(url: str, method: str, path: str, body: Any = None, headers: dict | None = None) -> tuple:
    """(status, headers, decoded JSON or bytes) of one request, with exactly the headers given (an iterable `body`
    is sent chunked)."""
    parts = urllib.parse.urlsplit(url)
    connection = http.client.HTTPConnection(parts.hostname, parts.port, timeout=30)
    try:
        chunked = body is not None and not isinstance(body, bytes | str)
        connection.request(method, path, body=body, headers=headers or {}, encode_chunked=chunked)
        response = connection.getresponse()
        data = response.read()
    finally:
        connection.close()
    kind = response.getheader("content-type", "")
    return response.status, dict(response.getheaders()), json.loads(data) if "json" in kind else data


@pytest.fixture(scope="module")
def daemon(tmp_path_factory: pytest.TempPathFactory):
    """One daemon for the module (a slow turntable, so sweeps last long enough to act on)."""
    root = tmp_path_factory.mktemp("daemon-api")
    (root / "rig.toml").write_text(rig_toml(extra=SLOW))
    with DaemonProcess(root / "data", root / "rig.toml") as process:
        yield process


def test_submit_progress_events_files_on_disk_and_catalog(daemon: DaemonProcess) -> None:
    client = daemon.client()
    recorder = EventRecorder(client)
    answer = client.submit({"kind": "capture", "subject": 12})
    assert answer["state"] == "queued" and answer["job"]["request"]["subject"] == 12
    job = wait_job(client, answer["id"], ("succeeded", "failed"))
    assert job["state"] == "succeeded", job
    directory = Path(job["capture_dir"])
    assert directory.parent == daemon.data / "subjects" / "0012" / "captures"
    manifest = read_manifest(directory)
    assert manifest["complete"] is True and len(manifest["framesets"][0]["views"]) == 6
    assert verify_capture(directory) == []
    assert job["result"]["frames"] == 6 and job["progress"]["fraction"] == 1.0
    # the catalog: the job row (original columns kept) and the capture row
    with sqlite3.connect(daemon.data / "catalog.sqlite") as db:
        row = db.execute(
            "SELECT kind, state, payload, capture_id, error FROM jobs WHERE id = ?", (job["id"],)
        ).fetchone()
    assert row[:2] == ("capture", "succeeded") and json.loads(row[2])["subject"] == 12 and row[3] == job["capture_id"]
    captures = client.request("GET", "/api/captures?subject=12")["captures"]
    assert captures[0]["capture_id"] == job["capture_id"] and captures[0]["complete"] == 1
    # the event stream: the job's life, progress up to every frame, a thumbnail per view
    wait_for(lambda: any(e.data.get("job", {}).get("state") == "succeeded" for e in recorder.of("job")), 10)
    states = [e.data["job"]["state"] for e in recorder.of("job") if e.data["job_id"] == job["id"]]
    assert states[0] == "queued" and "running" in states and states[-1] == "succeeded"
    frames = [e.data["frames_done"] for e in recorder.of("progress") if e.data["event"] == "frame"]
    assert frames == sorted(frames) and frames[-1] == 6
    assert {e.data["view"] for e in recorder.of("thumbnail")} >= {f"r{r}c{c}" for r in range(2) for c in range(3)}
    ids = [e.id for e in recorder.events]
    assert ids == sorted(ids) and len(set(ids)) == len(ids)
    # the thumbnail, the manifest and a frame over HTTP with the token (the frame is the file's bytes)
    auth = {"Authorization": f"Bearer {daemon.token}"}
    status, headers, body = raw(daemon.url, "GET", "/api/thumbnails/r1c2", headers=auth)
    assert status == 200 and headers["content-type"] == "image/jpeg" and body[:2] == b"\xff\xd8"
    shown = client.request("GET", f"/api/captures/{job['capture_id']}")
    assert shown["manifest"]["capture_id"] == job["capture_id"]
    status, _, body = raw(daemon.url, "GET", f"/api/captures/{job['capture_id']}/frames/0/r0c1", headers=auth)
    assert status == 200 and body == (directory / "frames/000/r0c1.png").read_bytes()


def test_every_job_kind_lands_where_the_store_puts_it(daemon: DaemonProcess) -> None:
    client = daemon.client()
    requests = [
        {"kind": "sweep", "subject": 3, "start_deg": 0, "stop_deg": 60, "step_deg": 30},
        {"kind": "background"},
        {"kind": "calibration", "poses": 3},
        {"kind": "capture", "subject": 4, "scene": "torus", "seed": 5},
    ]
    ids = [client.submit(request)["id"] for request in requests]
    jobs = [wait_job(client, job_id, ("succeeded", "failed", "cancelled")) for job_id in ids]
    # at this rig's 64x48 no camera can read the board's markers anywhere, so no pose can be planned: the
    # calibration job fails with the reason, before any capture (test_daemon_jobs calibrates a 320x240 rig)
    assert [j["state"] for j in jobs] == ["succeeded", "succeeded", "failed", "succeeded"], [j["error"] for j in jobs]
    assert "no reachable board pose" in jobs[2]["error"] and "64x48" in jobs[2]["error"]
    assert not (daemon.data / "calibration-captures").exists() or not any(
        (daemon.data / "calibration-captures").iterdir()
    )
    sweep, background, torus = (Path(jobs[k]["capture_dir"]) for k in (0, 1, 3))
    assert jobs[0]["result"]["framesets"] == 2 and sweep.parent.parent.name == "0003"
    assert background.parent == daemon.data / "background-captures"
    assert read_manifest(torus)["sim"] == {"seed": 5, "scene": "torus"}
    listed = client.request("GET", "/api/jobs")["jobs"]
    assert [j["id"] for j in listed] == sorted(j["id"] for j in listed)


def test_every_api_endpoint_needs_the_token_but_the_challenge_and_the_public_status(daemon: DaemonProcess) -> None:
    token_file = daemon.data / "daemon" / "token"
    assert stat.S_IMODE(token_file.stat().st_mode) == 0o600
    assert any(daemon.token in line for line in daemon.stdout_lines)  # printed at the first start
    mutating = ["/api/jobs", "/api/jobs/1/cancel", "/api/pause", "/api/resume", "/api/estop", "/api/estop/clear"]
    body = json.dumps({"kind": "capture", "subject": 1}).encode()
    for path in mutating:
        for headers in ({}, {"Authorization": "Bearer not-the-token"}, {"Authorization": f"Basic {daemon.token}"}):
            status, answer_headers, answer = raw(
                daemon.url, "POST", path, body, {**headers, "Content-Type": "application/json"}
            )
            assert status == 401, (path, headers, status)
            assert answer_headers.get("www-authenticate") == "Bearer" and "token" in answer["error"]
            assert str(daemon.data) not in answer["error"]  # the 401 does not say where the token is
    assert daemon.client().request("GET", "/api/status")["state"] != "estop"  # nothing above got through
    # reads too: subjects' photos, manifests, jobs, captures and events are nobody else's business
    reads = ["/api/jobs", "/api/jobs/1", "/api/thumbnails", "/api/thumbnails/r0c0", "/api/captures", "/api/events"]
    reads += ["/api/captures/20200101T000000-abcdef", "/api/captures/20200101T000000-abcdef/frames/0/r0c0"]
    for path in reads:
        for headers in ({}, {"Authorization": "Bearer not-the-token"}):
            status, answer_headers, answer = raw(daemon.url, "GET", path, headers=headers)
            assert status == 401 and answer_headers.get("www-authenticate") == "Bearer", (path, headers, status)
    for path in ("/api/status", f"/api/hello?nonce={'ab' * 16}", "/openapi.json", "/", "/static/app.js"):
        assert raw(daemon.url, "GET", path)[0] == 200, path


@pytest.mark.parametrize(
    ("body", "status", "words"),
    [
        ({"kind": "capture", "subject": 0}, 422, ["capture.subject: subject 0: a subject number is 1..9999"]),
        ({"kind": "capture", "subject": 10000}, 422, ["subject 10000: a subject number is 1..9999", "four digits"]),
        ({"kind": "capture", "subject": True}, 422, ["subject", "valid integer", "True"]),
        ({"kind": "capture", "subject": "12"}, 422, ["subject", "valid integer"]),
        ({"kind": "capture", "subject": 12.0}, 422, ["subject", "valid integer"]),
        ({"kind": "capture", "subject": 1, "seed": -1}, 422, ["seed -1: a seed is 0..4294967295"]),
        ({"kind": "capture", "subject": 1, "seed": 2**32}, 422, ["seed 4294967296"]),
        ({"kind": "capture", "subject": 1, "turntable_deg": 1e300}, 422, ["turntable_deg", "beyond"]),
        ({"kind": "sweep", "subject": 1, "start_deg": -1e308, "stop_deg": 1e308, "step_deg": 1e305}, 422, ["beyond"]),
        ({"kind": "capture"}, 422, ["subject", "required"]),
        ({"kind": "teleport", "subject": 1}, 422, ["teleport"]),
        ({"kind": "capture", "subject": 1, "scene": "/etc/passwd"}, 422, ["scene"]),
        ({"kind": "capture", "subject": 1, "path": "/tmp/x"}, 422, ["path", "not permitted"]),
        ({"kind": "sweep", "subject": 1, "step_deg": 0}, 422, ["STEP must be non-zero"]),
        ({"kind": "sweep", "subject": 1, "step_deg": 0.01}, 422, ["more than 3600"]),
        ({"kind": "calibration", "poses": 2}, 422, ["poses 2: a calibration takes 3..400 board poses"]),
        ({"kind": "calibration", "poses": True}, 422, ["poses", "valid integer"]),
        ("not json", 422, ["JSON"]),
        ('{"kind": "capture", "subject": 1, "turntable_deg": NaN}', 422, ["turntable_deg", "finite number", "nan"]),
        ('{"kind": "capture", "subject": 1, "turntable_deg": Infinity}', 422, ["turntable_deg", "finite number"]),
        ('{"kind": "sweep", "subject": 1, "step_deg": -Infinity}', 422, ["step_deg", "finite number"]),
        ('{"kind": "capture", "subject": NaN}', 422, ["subject", "valid integer"]),
    ],
)
def test_request_bodies_are_validated_with_clear_4xx(daemon: DaemonProcess, body, status: int, words: list) -> None:
    data = body.encode() if isinstance(body, str) else json.dumps(body).encode()
    headers = {"Authorization": f"Bearer {daemon.token}", "Content-Type": "application/json"}
    got, _, answer = raw(daemon.url, "POST", "/api/jobs", data, headers)
    assert got == status, answer
    assert all(word.lower() in answer["error"].lower() for word in words), answer["error"]


def test_sizes_paths_and_states_are_checked(daemon: DaemonProcess) -> None:
    headers = {"Authorization": f"Bearer {daemon.token}", "Content-Type": "application/json"}
    big = json.dumps({"kind": "capture", "subject": 1, "pad": "x" * 20_000}).encode()
    assert raw(daemon.url, "POST", "/api/jobs", big, headers)[0] == 413
    # the same body chunked (no Content-Length): 413 as well, not the 400 of a body the application failed to read
    chunks = iter([big[:8000], big[8000:16000], big[16000:]])
    assert raw(daemon.url, "POST", "/api/jobs", chunks, {**headers, "Transfer-Encoding": "chunked"})[0] == 413
    refused = (404, 422)  # a traversal attempt matches no route (404) or fails its pattern (422); never a file
    auth = {"Authorization": f"Bearer {daemon.token}"}
    for path, expected in [
        ("/api/jobs/0", (422,)),
        (f"/api/jobs/{2**63}", (422,)),
        ("/api/jobs/999999", (404,)),
        ("/api/thumbnails/..%2F..%2Fetc%2Fpasswd", refused),
        ("/api/thumbnails/..", refused),
        ("/api/thumbnails/r9c9", (404,)),
        ("/api/captures/..%2F..%2Fcatalog.sqlite", refused),
        ("/api/captures/..", refused),
        ("/api/captures/20200101T000000-abcdef", (404,)),
        ("/api/captures/20200101T000000-abcdef/frames/0/r0c0", (404,)),
        ("/static/..%2F..%2F..%2Fstore.py", (404,)),
        ("/static/../worker.py", (404,)),
    ]:
        status, _, body = raw(daemon.url, "GET", path, headers=auth)
        assert status in expected, (path, status)
        assert b"import" not in (body if isinstance(body, bytes) else json.dumps(body).encode())
    assert raw(daemon.url, "POST", "/api/jobs/999999/cancel", b"", headers)[0] == 404
    client = daemon.client()
    done = wait_job(client, client.submit({"kind": "capture", "subject": 2})["id"], ("succeeded",))
    status, _, answer = raw(daemon.url, "POST", f"/api/jobs/{done['id']}/cancel", b"", headers)
    assert status == 409 and "already ended (succeeded)" in answer["error"]
    assert raw(daemon.url, "POST", "/api/estop/clear", b"", headers)[0] == 409  # not e-stopped


def test_pause_resume_cancel_and_estop_of_a_running_sweep(daemon: DaemonProcess) -> None:
    client = daemon.client()
    sweep = {"kind": "sweep", "subject": 7, "start_deg": 0, "stop_deg": 360, "step_deg": 30}  # 12 moves of 0.5 s
    job_id = client.submit(sweep)["id"]
    wait_for(lambda: client.job(job_id)["progress"].get("frames_done", 0) >= 6, 60, "the sweep to start")
    assert client.request("POST", "/api/pause")["state"] == "paused"
    wait_for(lambda: client.status()["job"]["progress"].get("event") == "paused", 10, "the runner to hold")
    time.sleep(0.3)  # the frames of the last frameset may still be being written
    held = client.status()["job"]["progress"]["frames_done"]
    time.sleep(1.2)  # two table moves' worth: nothing may happen while paused
    assert client.status()["job"]["progress"]["frames_done"] == held
    assert client.request("POST", "/api/resume")["state"] == "busy"
    wait_for(lambda: client.job(job_id)["progress"]["frames_done"] > held, 10, "the sweep to go on")
    queued = client.submit({"kind": "capture", "subject": 8})["id"]
    assert client.cancel(queued)["state"] == "cancelled"  # a queued job: cancelled, never run
    cancelled = client.cancel(job_id)
    assert cancelled["state"] == "cancelled" and "cancelled by the operator" in cancelled["error"]
    manifest = read_manifest(cancelled["capture_dir"])
    assert manifest["complete"] is False and manifest["status"] == "aborted"
    assert client.job(queued)["started"] is None
    # the e-stop: the running sweep stops, nothing runs until it is cleared
    job_id = client.submit(sweep)["id"]
    wait_for(lambda: client.job(job_id)["progress"].get("frames_done", 0) >= 6, 60, "the second sweep to start")
    waiting = client.submit({"kind": "capture", "subject": 9})["id"]
    status = client.request("POST", "/api/estop")
    assert status["state"] == "estop" and status["estop"]["reason"]
    stopped = client.job(job_id)
    assert stopped["state"] == "cancelled" and "e-stop" in stopped["error"]
    assert read_manifest(stopped["capture_dir"])["complete"] is False
    time.sleep(0.8)
    assert client.job(waiting)["state"] == "queued"
    with pytest.raises(Exception, match="409"):
        client.request("POST", "/api/resume")
    assert client.request("POST", "/api/estop/clear")["state"] in ("idle", "busy")
    assert wait_job(client, waiting, ("succeeded", "failed"))["state"] == "succeeded"


def test_concurrent_clients_all_answered(daemon: DaemonProcess) -> None:
    """20 clients at once, reading and submitting while captures run: every request answered, every job queued in
    the order the daemon accepted it."""
    client = daemon.client()
    submitted: list[int] = []
    failures: list[str] = []
    lock = threading.Lock()

    def work(index: int) -> None:
        mine = daemon.client()
        try:
            for round_ in range(15):
                mine.status()
                mine.request("GET", "/api/jobs?state=queued&limit=50")
                if round_ % 5 == index % 5:
                    answer = mine.submit({"kind": "capture", "subject": 100 + index})
                    with lock:
                        submitted.append(answer["id"])
        except Exception as exc:  # collected and asserted below
            failures.append(f"{index}: {exc}")

    threads = [threading.Thread(target=work, args=(i,)) for i in range(20)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(120)
    assert failures == []
    assert len(submitted) == 60 == len(set(submitted))
    for job_id in submitted:
        if client.job(job_id)["state"] == "queued":
            client.cancel(job_id)
    listed = [j["id"] for j in client.request("GET", "/api/jobs?limit=1000")["jobs"]]
    assert [i for i in listed if i in set(submitted)] == sorted(submitted)


def test_fuzz_the_openapi_schema_finds_no_server_error(daemon: DaemonProcess) -> None:
    """A bounded schemathesis run: for every operation of the daemon's own /openapi.json, 10 requests that fit the
    schema and 10 that do not (deterministic), with the token; none may get a 5xx. The daemon is paused first, so
    the valid jobs are validated, queued and stored without the rig running them; the event stream (endless) and
    the four state switches (no inputs) are left out."""
    client = daemon.client()
    client.request("POST", "/api/pause")
    schema = schemathesis.openapi.from_url(f"{daemon.url}/openapi.json")
    schema = schema.exclude(path_regex=r"^/api/(events|pause|resume|estop|estop/clear)$")
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 8, [op.label for op in operations]
    headers = {"Authorization": f"Bearer {daemon.token}"}
    server_errors: list[str] = []
    calls = 0

    for operation in operations:
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):

            @settings(
                max_examples=10,
                deadline=None,
                derandomize=True,
                database=None,
                suppress_health_check=list(HealthCheck),
                phases=[Phase.explicit, Phase.generate],
            )
            @given(case=operation.as_strategy(generation_mode=mode))
            def call(case) -> None:
                nonlocal calls
                response = case.call(base_url=daemon.url, headers=headers, timeout=30)
                calls += 1
                if response.status_code >= 500:
                    server_errors.append(f"{case.method} {case.formatted_path}: {response.status_code}")

            try:
                call()
            except Unsatisfiable:  # an operation without inputs has no invalid request to make
                assert mode is GenerationMode.NEGATIVE, operation.label
    assert server_errors == []
    assert calls >= 100, calls
    assert client.status()["state"] == "paused"


def test_the_daemon_loads_no_sim_module() -> None:
    """The layer rule: the daemon (capture.daemon) and its composition root's module load no `sim` module; only a
    sim job's device opening does."""
    import subprocess
    import sys

    code = (
        "import sys, capture.daemon.app, capture.daemon.worker, capture.daemon.client, capture.daemon.jobs, "
        "rigctl.commands.daemon, rigctl.backends; "
        "print(sorted(m for m in sys.modules if m == 'sim' or m.startswith('sim.')))"
    )
    root = Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
