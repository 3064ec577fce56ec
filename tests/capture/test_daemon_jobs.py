"""Processing jobs on the daemon (calibration solve, model build, match, morph, lumigraph build): the order against
captures (a job waits for the captures queued before it and never holds up a later one), progress, cancel,
failures, shutdown, the rig never opened for them; request validation; the photo upload's own body limit; the
results and a capture's verification over HTTP; a real lumigraph build and morph (with its video) run by the daemon's
own processors (rigctl.backends.processors)."""

from __future__ import annotations

import base64
import json
import sqlite3
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from pydantic import ValidationError

from capture.daemon.specs import parse_request
from capture.daemon.worker import Daemon
from capture.store import CaptureStore
from rig.config import load_config
from rig.errors import JobConflict, StorageError
from rigctl.backends import BackendRig
from tests.capture.daemon_process import DaemonProcess, rig_toml, wait_for
from tests.capture.test_daemon_api import raw

CAPTURE_ID = "20200101T000000-abcdef"


class CountingRig(BackendRig):
    """The sim rig, counting which job kinds opened it."""

    def __init__(self, config: Any):
        super().__init__(config)
        self.opened: list[str] = []

    def open(self, request: Any) -> Any:
        self.opened.append(request.kind)
        return super().open(request)


@pytest.fixture
def embedded(tmp_path: Path):
    """An in-process daemon on a small sim rig; `make(processors)` starts it (stopped at the end)."""
    (tmp_path / "rig.toml").write_text(rig_toml())
    started: list[Daemon] = []

    def make(processors: dict) -> Daemon:
        store = CaptureStore(tmp_path / "data")
        daemon = Daemon(store, CountingRig(load_config(tmp_path / "rig.toml")), processors=processors)
        daemon.start()
        started.append(daemon)
        return daemon

    yield make
    for daemon in started:
        daemon.stop()
        daemon.store.close()


def submit(daemon: Daemon, request: dict) -> int:
    return daemon.submit(parse_request(request)).id


def wait_state(daemon: Daemon, job_id: int, states: tuple[str, ...], timeout_s: float = 60.0) -> Any:
    return wait_for(lambda: (job := daemon.job(job_id)).state in states and job, timeout_s, f"job {job_id} {states}")


MODEL = {"kind": "model", "subjects": "1", "size": "64x48"}


def test_a_processing_job_waits_for_earlier_captures_and_never_blocks_a_later_one(embedded) -> None:
    release = threading.Event()
    seen: dict[str, Any] = {}

    def model(task, progress, cancelled) -> dict:
        seen["states_at_start"] = [daemon.job(i).state for i in (first, later)]
        seen["task"] = task
        progress("working", 0, 1)
        assert release.wait(30)
        progress("working", 1, 1)
        return {"ok": True, "model_dir": str(task.data_root / "models" / "m-test"), "model_id": "m-test"}

    daemon = embedded({"model": model})
    daemon.pause()  # queue all three before anything runs
    first = submit(daemon, {"kind": "capture", "subject": 1})
    processing = submit(daemon, MODEL)
    later = submit(daemon, {"kind": "capture", "subject": 2})
    daemon.resume()
    wait_state(daemon, processing, ("running",))
    # the job is "running" a moment before its processor's first line runs (on a slow VM the check came first)
    wait_for(lambda: "states_at_start" in seen, 30.0, "the model job's processor to start")
    assert seen["states_at_start"][0] == "succeeded"  # the capture queued before it had ended
    assert wait_state(daemon, later, ("succeeded", "failed")).state == "succeeded"  # ran beside it
    assert daemon.job(processing).state == "running" and daemon.status()["processing"]["id"] == processing
    release.set()
    job = wait_state(daemon, processing, ("succeeded", "failed"))
    assert job.state == "succeeded" and job.result["browse"] == {"area": "models", "id": "m-test"}
    assert seen["task"].out is None and seen["task"].request.subjects == "1"
    assert daemon.provider.opened == ["capture", "capture"]  # the rig is opened for captures only


def test_progress_is_published_and_cancel_stops_the_job_at_its_next_report(embedded) -> None:
    def morph(task, progress, cancelled) -> dict:
        for done in range(100_000):
            progress("per view", done, 100_000)
            time.sleep(0.005)
        raise AssertionError("never cancelled")

    daemon = embedded({"morph": morph})
    job_id = submit(daemon, {"kind": "morph", "source": CAPTURE_ID, "target": CAPTURE_ID})
    # the inputs are looked up when the job runs: no such capture fails it, naming the id
    failed = wait_state(daemon, job_id, ("failed", "succeeded"))
    assert failed.error_type == "StorageError" and CAPTURE_ID in failed.error
    directory = run_capture(daemon)
    job_id = submit(daemon, {"kind": "morph", "source": directory.name, "target": directory.name})
    wait_for(lambda: daemon.job(job_id).progress.get("done", 0) >= 5, 30, "progress")
    events = [e.data for e in daemon.hub.since(0) if e.kind == "progress" and e.data["job_id"] == job_id]
    assert events and events[-1]["phase"] == "per view" and events[-1]["total"] == 100_000
    ended = daemon.cancel(job_id)
    ended = wait_state(daemon, job_id, ("cancelled", "failed", "succeeded"), 10)
    assert ended.state == "cancelled" and "cancelled by the operator" in ended.error
    assert ended.progress["phase"] == "per view"


def run_capture(daemon: Daemon) -> Path:
    job = wait_state(daemon, submit(daemon, {"kind": "capture", "subject": 3}), ("succeeded", "failed"))
    assert job.state == "succeeded", job.error
    return Path(job.capture_dir)


def test_a_failing_processor_fails_its_job_and_the_queue_goes_on(embedded) -> None:
    calls: list[str] = []

    def lumigraph(task, progress, cancelled) -> dict:
        calls.append(task.inputs["capture"].name)
        if len(calls) == 1:
            raise StorageError(f"cannot write {task.out}: disk full")
        return {"ok": True, "views": 6}

    daemon = embedded({"lumigraph": lumigraph})
    directory = run_capture(daemon)
    first = submit(daemon, {"kind": "lumigraph", "capture": directory.name})
    second = submit(daemon, {"kind": "lumigraph", "capture": directory.name})
    failed, done = (wait_state(daemon, i, ("succeeded", "failed")) for i in (first, second))
    assert failed.state == "failed" and failed.error_type == "StorageError" and "disk full" in failed.error
    assert done.state == "succeeded" and done.result["browse"] == {"area": "lumigraphs", "id": f"job-{second:06d}"}


def test_a_kind_without_a_processor_is_refused_and_missing_inputs_fail_clearly(embedded) -> None:
    daemon = embedded({"match": lambda task, progress, cancelled: {"ok": True}})
    with pytest.raises(JobConflict, match="runs no 'model' jobs"):
        submit(daemon, MODEL)
    job_id = submit(daemon, {"kind": "match", "model": "m-none", "upload": "0123456789abcdef"})
    job = wait_state(daemon, job_id, ("failed", "succeeded"))
    assert job.state == "failed" and "no model 'm-none'" in job.error and "build one first" in job.error
    (daemon.store.root / "models" / "m-one").mkdir(parents=True)
    (daemon.store.root / "models" / "m-one" / "model.json").write_text("{}")
    job = wait_state(daemon, submit(daemon, {**daemon.job(job_id).request, "model": "m-one"}), ("failed", "succeeded"))
    assert job.state == "failed" and "upload it first (POST /api/uploads)" in job.error


def test_shutdown_interrupts_a_running_processing_job(embedded) -> None:
    def model(task, progress, cancelled) -> dict:
        while True:
            progress("bootstrap", 1, 10)
            time.sleep(0.01)

    daemon = embedded({"model": model})
    job_id = submit(daemon, MODEL)
    wait_state(daemon, job_id, ("running",))
    daemon.shutdown("the daemon was stopped (SIGTERM) during this job")
    job = wait_state(daemon, job_id, ("interrupted", "cancelled", "failed"), 10)
    assert job.state == "interrupted" and "SIGTERM" in job.error


@pytest.mark.parametrize(
    ("request_body", "words"),
    [
        ({"kind": "model", "subjects": "0"}, ["model.subjects", "1..9999"]),
        ({"kind": "model", "subjects": "1-3", "size": "8x8"}, ["model.size", "16..4096"]),
        ({"kind": "model", "subjects": 3}, ["model.subjects", "valid string"]),
        ({"kind": "model", "subjects": "1", "pca": 1.5}, ["model.pca"]),
        ({"kind": "solve", "captures": []}, ["solve.captures", "at least 1"]),
        ({"kind": "solve", "captures": [CAPTURE_ID], "distortion": 6}, ["distortion 6: 5, 8 or 12"]),
        ({"kind": "solve", "captures": ["../../etc"]}, ["solve.captures", "pattern"]),
        ({"kind": "match", "model": "../x", "upload": "0123456789abcdef"}, ["match.model", "pattern"]),
        ({"kind": "match", "model": "m1", "upload": "/etc/passwd"}, ["match.upload", "pattern"]),
        ({"kind": "morph", "source": CAPTURE_ID, "target": CAPTURE_ID, "stages": 1}, ["morph.stages"]),
        ({"kind": "morph", "source": CAPTURE_ID, "target": CAPTURE_ID, "video": 1}, ["morph.video", "boolean"]),
        ({"kind": "morph", "source": CAPTURE_ID, "target": CAPTURE_ID, "geometry": "mesh"}, ["morph.geometry"]),
        ({"kind": "morph", "source": CAPTURE_ID, "target": CAPTURE_ID, "volume_cells": 8}, ["morph.volume_cells"]),
        ({"kind": "lumigraph", "capture": CAPTURE_ID, "proxy": "/tmp/mesh.ply"}, ["lumigraph.proxy"]),
        ({"kind": "lumigraph", "capture": CAPTURE_ID, "scale": 0}, ["lumigraph.scale"]),
    ],
)
def test_processing_requests_are_validated_strictly(request_body: dict, words: list[str]) -> None:
    with pytest.raises(ValidationError) as caught:
        parse_request(request_body)
    assert all(word in str(caught.value) for word in words), str(caught.value)


# --- over HTTP, with the daemon's own processors -----------------------------------------------------------------
@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory):
    root = tmp_path_factory.mktemp("daemon-jobs")
    (root / "rig.toml").write_text(rig_toml())
    with DaemonProcess(root / "data", root / "rig.toml") as process:
        yield process


def test_the_upload_has_its_own_limit_and_takes_only_images(served: DaemonProcess) -> None:
    headers = {"Authorization": f"Bearer {served.token}", "Content-Type": "application/json"}
    page = (Path(__file__).resolve().parents[2] / "capture/daemon/static/index.html").read_bytes()  # not an image
    status, _, answer = raw(
        served.url, "POST", "/api/uploads", json.dumps({"image_base64": "bm90IGFuIGltYWdl"}), headers
    )
    assert status == 422 and "not a PNG or JPEG" in answer["error"]
    body = json.dumps({"image_base64": base64.b64encode(page).decode()})
    assert raw(served.url, "POST", "/api/uploads", body, headers)[0] == 422
    assert raw(served.url, "POST", "/api/uploads", '{"image_base64": "***"}', headers)[0] == 422
    # a real photo of 100 kB is far over /api/jobs' 16 KiB and fine here
    import cv2
    import numpy as np

    noise = np.random.default_rng(1).integers(0, 256, (240, 320, 3), dtype=np.uint8)
    photo = cv2.imencode(".png", noise)[1].tobytes()
    assert len(photo) > 100_000
    status, _, answer = raw(
        served.url, "POST", "/api/uploads", json.dumps({"image_base64": base64.b64encode(photo).decode()}), headers
    )
    assert status == 201 and answer["size"] == [320, 240] and answer["format"] == "png"
    kept = served.data / "daemon" / "uploads" / f"{answer['upload_id']}.png"
    assert kept.read_bytes() == photo
    assert (
        raw(served.url, "POST", "/api/jobs", json.dumps({"kind": "capture", "subject": 1, "x": "y" * 20_000}), headers)[
            0
        ]
        == 413
    )
    # over the upload's limit: 413 with what to do, by Content-Length and chunked alike
    big = json.dumps({"image_base64": "A" * (12 * 1024 * 1024)}).encode()
    status, _, answer = raw(served.url, "POST", "/api/uploads", big, headers)
    assert status == 413 and "at most 8 MiB" in answer["error"] and "scale it down" in answer["error"]
    chunks = iter([big[i : i + 1_000_000] for i in range(0, len(big), 1_000_000)])
    assert raw(served.url, "POST", "/api/uploads", chunks, {**headers, "Transfer-Encoding": "chunked"})[0] == 413
    # the token, as everywhere under /api
    for path in (
        "/api/uploads",
        "/api/results/models",
        "/api/results/matches/job-000001",
        f"/api/captures/{CAPTURE_ID}/verify",
    ):
        method = "POST" if path == "/api/uploads" else "GET"
        assert raw(served.url, method, path, b"{}", {"Content-Type": "application/json"})[0] == 401, path


def test_results_are_served_from_their_folder_only(served: DaemonProcess) -> None:
    auth = {"Authorization": f"Bearer {served.token}"}
    (served.data / "secret.txt").write_text("not a result")
    for path, expected in [
        ("/api/results/etc", (422,)),
        ("/api/results/models/..", (404, 422)),
        ("/api/results/models/..%2F..", (404, 422)),
        ("/api/results/models/none", (404,)),
        ("/api/results/matches/job-000001/files/..%2F..%2Fsecret.txt", (404,)),
        ("/api/results/matches/job-000001/files/../../secret.txt", (404,)),
    ]:
        status, _, body = raw(served.url, "GET", path, headers=auth)
        assert status in expected, (path, status, body)
        assert b"not a result" not in (body if isinstance(body, bytes) else json.dumps(body).encode())


def test_a_lumigraph_and_a_morph_with_its_video_run_on_the_daemon(served: DaemonProcess) -> None:
    client = served.client()
    sweeps = [
        client.submit({"kind": "sweep", "subject": s, "start_deg": 0, "stop_deg": 360, "step_deg": 90})["id"]
        for s in (5, 6)
    ]
    source, target = (
        wait_for(lambda i=i: (j := client.job(i))["state"] in ("succeeded", "failed") and j, 120) for i in sweeps
    )
    assert source["state"] == target["state"] == "succeeded"
    verified = client.request("GET", f"/api/captures/{source['capture_id']}/verify")
    assert verified == {"capture_id": source["capture_id"], "intact": True, "problems": []}
    lumigraph = client.submit({"kind": "lumigraph", "capture": source["capture_id"]})["id"]
    morph = client.submit(
        {
            "kind": "morph",
            "source": source["capture_id"],
            "target": target["capture_id"],
            "stages": 3,
            "geometry": "volume",
            "volume_cells": 64,
            "frames": 8,
            "fps": 8,
        }
    )["id"]
    done = [
        wait_for(lambda i=i: (j := client.job(i))["state"] in ("succeeded", "failed") and j, 400)
        for i in (lumigraph, morph)
    ]
    assert [j["state"] for j in done] == ["succeeded", "succeeded"], [j["error"] for j in done]
    assert done[0]["result"]["views"] == 24 and done[0]["result"]["browse"] == {
        "area": "lumigraphs",
        "id": f"job-{lumigraph:06d}",
    }
    assert done[1]["progress"]["fraction"] == 1.0
    shown = client.request("GET", f"/api/results/morphs/job-{morph:06d}")
    assert shown["document"]["stages"] and "morph.mp4" in shown["files"]
    settings = shown["document"]["settings"]
    assert settings["geometry"] == "volume" and settings["volume_cells"] == 64  # the request's, not the defaults
    assert sum(f.startswith("stages/02/views/") for f in shown["files"]) == 24
    auth = {"Authorization": f"Bearer {served.token}"}
    status, headers, video = raw(
        served.url, "GET", f"/api/results/morphs/job-{morph:06d}/files/morph.mp4", headers=auth
    )
    assert (
        status == 200
        and headers["content-type"] == "video/mp4"
        and video == (served.data / "morphs" / f"job-{morph:06d}" / "morph.mp4").read_bytes()
    )
    listed = client.request("GET", "/api/results/morphs")["results"]
    assert [r["id"] for r in listed] == [f"job-{morph:06d}"]


def test_a_calibration_solve_runs_on_the_daemon_and_its_report_is_served(tmp_path: Path) -> None:
    (tmp_path / "rig.toml").write_text(rig_toml(width=320, height=240))  # the board needs the pixels to be found
    with DaemonProcess(tmp_path / "data", tmp_path / "rig.toml") as daemon:
        client = daemon.client()
        capture = client.submit({"kind": "calibration", "poses": 8})["id"]
        captured = wait_for(lambda: (j := client.job(capture))["state"] in ("succeeded", "failed") and j, 120)
        assert captured["state"] == "succeeded", captured["error"]
        calibration = Path(captured["capture_dir"])  # where the store puts a calibration capture
        assert calibration.parent == daemon.data / "calibration-captures" and captured["result"]["framesets"] == 8
        assert json.loads((calibration / "manifest.json").read_text())["board"]["squares_x"] == 9
        solve_id = client.submit({"kind": "solve", "captures": [captured["capture_id"]]})["id"]
        job = wait_for(lambda: (j := client.job(solve_id))["state"] in ("succeeded", "failed") and j, 300)
        assert job["state"] == "succeeded", job["error"]
        browse = job["result"]["browse"]
        assert browse["area"] == "calibrations" and browse["id"] == job["result"]["calibration_id"]
        assert job["result"]["rms_px"] < 1.0 and job["result"]["report"] == "report.html"
        shown = client.request("GET", f"/api/results/calibrations/{browse['id']}")
        assert {"calibration.json", "report.html", "rms.png", "residuals.png"} <= set(shown["files"])
        assert len(shown["document"]["cameras"]) == 6
        auth = {"Authorization": f"Bearer {daemon.token}"}
        status, headers, body = raw(
            daemon.url, "GET", f"/api/results/calibrations/{browse['id']}/files/report.html", headers=auth
        )
        assert status == 200 and headers["content-type"].startswith("text/html") and b'src="rms.png"' in body
        assert "default-src 'none'" in headers["content-security-policy"]
        with sqlite3.connect(daemon.data / "catalog.sqlite") as db:
            rows = db.execute("SELECT calib_id FROM calibrations").fetchall()
        assert rows == [(browse["id"],)]


def test_a_morph_request_offers_the_geometries_rig_morph_has() -> None:
    from capture.daemon.specs import GEOMETRIES
    from pipeline.morph import GEOMETRIES as MORPH_GEOMETRIES
    from pipeline.morph import MorphSettings

    assert set(GEOMETRIES) == set(MORPH_GEOMETRIES)
    request = parse_request({"kind": "morph", "source": CAPTURE_ID, "target": CAPTURE_ID})
    assert request.geometry == MorphSettings().geometry and request.volume_cells == MorphSettings().volume_cells
