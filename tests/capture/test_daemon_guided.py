"""Guided calibration jobs on a real `rig daemon` over loopback HTTP (the sim backend, a 2x3 rig at 320x240: the
board's corners need the pixels): the job's status carries the planner's suggestion (its words and its pose), the
coverage and sigma progress and the framesets; POST /api/jobs/{id}/take takes each frameset (the sim's operator
holds the board where the planner suggested) until the job ends by itself when the targets are met; /stop finishes
it with a complete capture whose manifest says the operator ended it; cancel abandons it; take and stop need the
token and a running guided job."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError

from capture.daemon.client import DaemonClient
from capture.daemon.specs import parse_request
from capture.daemon.worker import Daemon, OpenedRig
from capture.store import CaptureStore
from rig.boards import CALIBRATION_BOARD, BoardSpec
from rig.errors import DaemonError, JobConflict
from rig.geometry.transforms import Transform
from sim.board import T_table_board_default
from tests.capture.daemon_process import DaemonProcess, EventRecorder, rig_toml, wait_for, wait_job
from tests.capture.test_daemon_api import raw

SPEC = BoardSpec(**CALIBRATION_BOARD)
# Small targets, so that a capture meets them in about a dozen framesets (the CLI's planner test measured 13).
QUICK = {
    "kind": "guided",
    "coverage": {"views": 3, "corners_per_cell": 1, "tilted_views": 1, "tilt_deg": 15.0},
    "sigma": {"focal_pct": 0.6, "principal_point_px": 3.0, "rotation_deg": 0.25, "position_mm": 2.0},
}
MAX_TAKES = 40
ENDED = ("succeeded", "failed", "cancelled", "interrupted")
VIEWS = [f"r{r}c{c}" for r in (0, 1) for c in (0, 1, 2)]


@pytest.fixture(scope="module")
def daemon(tmp_path_factory: pytest.TempPathFactory):
    root = tmp_path_factory.mktemp("daemon-guided")
    (root / "rig.toml").write_text(rig_toml(width=320, height=240))
    with DaemonProcess(root / "data", root / "rig.toml") as process:
        yield process


def ready(client: DaemonClient, job_id: int, takes: int, timeout_s: float = 60.0) -> dict[str, Any]:
    """The job once it waits for its next take after `takes` takes (or once it has ended)."""

    def check() -> dict[str, Any] | None:
        job = client.job(job_id)
        guided = job["progress"].get("guided") or {}
        if job["state"] in ENDED:
            return job
        waiting = guided.get("waiting") and guided.get("takes_pending") == 0 and guided.get("attempts") == takes
        return job if job["state"] == "running" and waiting else None

    return wait_for(check, timeout_s, f"job {job_id} to wait for take {takes + 1}")


def manifest_of(job: dict[str, Any]) -> dict[str, Any]:
    return json.loads((Path(job["capture_dir"]) / "manifest.json").read_text())


def test_takes_over_http_until_the_job_meets_the_targets_by_itself(daemon: DaemonProcess) -> None:
    client = daemon.client()
    recorder = EventRecorder(client)
    job_id = client.submit(QUICK)["id"]
    first = ready(client, job_id, 0)
    guided = first["progress"]["guided"]
    assert guided["framesets"] == 0 and guided["suggestion"]["pose"] is None
    assert guided["suggestion"]["text"].startswith("hold the ChArUco") and not guided["targets_met"]
    assert guided["coverage"] == {**guided["coverage"], "cameras": 6, "cameras_met": 0, "targets_met": False}
    assert set(guided["coverage"]["needs"]) == set(VIEWS)
    assert guided["sigma"]["targets"] == QUICK["sigma"] and guided["sigma"]["targets_met"] is False
    assert any("Take takes a frameset" in m for m in guided["messages"])  # the start message, the daemon's words
    status = client.status()  # the status endpoint carries the same live block
    assert status["job"]["id"] == job_id and status["job"]["progress"]["guided"]["suggestion"] == guided["suggestion"]

    suggestions: list[dict[str, Any]] = []
    ratios: list[float] = []
    takes = 0
    job = first
    while job["state"] == "running":
        assert takes < MAX_TAKES, "the targets were never met"
        answer = client.take(job_id)
        # one take queued, or already handed to the loop (it waits for a take, so it may take it at once)
        assert answer["takes_pending"] in (0, 1) and answer["job"]["id"] == job_id
        takes += 1
        job = ready(client, job_id, takes)
        guided = job["progress"]["guided"]
        if job["state"] != "running":
            break
        last = guided["last"]  # kept: the planner's poses aim at image edges, so not every camera sees each one
        assert guided["framesets"] == takes and last["index"] == takes - 1 and last["kept"]
        assert 1 <= last["views_seen"] <= 6
        suggestion = guided["suggestion"]
        assert suggestion["text"].startswith("next: hold the board's centre") and "worst σ ratio" in suggestion["text"]
        assert suggestion["text"] == guided["messages"][-1]  # the words the terminal shows
        assert np.asarray(suggestion["pose"]["T_rig_board"]).shape == (4, 4) and suggestion["pose"]["tilt_deg"] >= 0
        suggestions.append(suggestion)
        ratios.append(guided["sigma"]["worst_ratio"])
        assert 0.0 <= job["progress"]["fraction"] < 1.0
    assert job["state"] == "succeeded", job["error"]
    result = job["result"]
    assert result["ended"] == "targets met" and result["targets_met"] and result["sigma_targets_met"]
    assert result["framesets"] == takes and result["frames"] == 6 * takes and result["complete"]
    assert result["cameras_short"] == {} and result["worst_sigma_ratio"] <= 1.0
    assert ratios[-1] < ratios[0]  # the sigmas shrank as framesets came in
    final = job["progress"]["guided"]
    assert final["ended"] == "targets met" and final["suggestion"] is None and final["fraction"] == 1.0
    assert "every camera meets the σ targets" in final["messages"]

    # The capture on disk: complete, every frameset whole and hashed, the plan's suggestions those the status showed
    manifest = manifest_of(job)
    assert manifest["complete"] and manifest["status"] == "complete" and manifest["kind"] == "calibration"
    assert manifest["guided"]["ended"] == "targets met" and manifest["guided"]["plan"]["targets_met"]
    assert [f["index"] for f in manifest["framesets"]] == list(range(takes))
    assert all(len(f["views"]) == 6 for f in manifest["framesets"])
    verified = client.request("GET", f"/api/captures/{job['capture_id']}/verify")
    assert verified["intact"], verified["problems"]
    planned = manifest["guided"]["plan"]["suggested"]
    assert [s["T_rig_board"] for s in planned] == [s["pose"]["T_rig_board"] for s in suggestions]
    # ... and the sim's operator held the board where each suggestion said (the sim's truth of every frameset)
    scene = json.loads((Path(job["capture_dir"]) / "ground_truth" / "scene.json").read_text())
    for k in range(1, takes):
        frameset = scene["framesets"][f"{k:03d}"]
        T_rig_board = (
            Transform.from_matrix(np.array(frameset["T_rig_table"]))
            @ Transform.from_matrix(np.array(frameset["T_table_scene"]))
            @ T_table_board_default(SPEC)
        )
        np.testing.assert_allclose(T_rig_board.as_matrix(), planned[k - 1]["T_rig_board"], atol=1e-9, err_msg=str(k))

    guided_events = [e.data for e in recorder.of("progress") if e.data.get("job_id") == job_id]
    guided_events = [e for e in guided_events if e["event"] == "guided"]
    texts = [e["guided"]["suggestion"]["text"] for e in guided_events if e["guided"].get("suggestion")]
    assert {s["text"] for s in suggestions} <= set(texts)  # the event stream carried every suggestion
    with pytest.raises(DaemonError) as ended:
        client.take(job_id)
    assert ended.value.status == 409 and f"job {job_id} has ended (succeeded)" in str(ended.value)


def test_stop_leaves_a_complete_capture_whose_manifest_says_the_operator_ended_it(daemon: DaemonProcess) -> None:
    client = daemon.client()
    job_id = client.submit({"kind": "guided"})["id"]  # the default targets: far more than two framesets
    ready(client, job_id, 0)
    for takes in (1, 2):
        client.take(job_id)
        ready(client, job_id, takes)
    # take and stop need the token, as every action: refused without it and with a wrong one, the job untouched
    for headers in ({}, {"Authorization": "Bearer wrong"}):
        for action in ("take", "stop"):
            status, _, answer = raw(daemon.url, "POST", f"/api/jobs/{job_id}/{action}", b"", headers)
            assert status == 401 and "needs Authorization: Bearer <token>" in answer["error"], (action, headers)
    assert ready(client, job_id, 2)["progress"]["guided"]["framesets"] == 2
    job = client.stop(job_id)
    if job["state"] == "running":  # the frameset store took over 10 s on a loaded machine
        job = wait_job(client, job_id, ENDED)
    assert job["state"] == "succeeded", job["error"]
    result = job["result"]
    assert result["ended"] == "operator" and result["framesets"] == 2 and result["complete"]
    assert not result["targets_met"] and set(result["cameras_short"]) == set(VIEWS)
    manifest = manifest_of(job)
    assert manifest["complete"] and manifest["status"] == "complete" and len(manifest["framesets"]) == 2
    assert manifest["guided"]["ended"] == "operator" and manifest["guided"]["targets_met"] is False
    assert manifest["guided"]["plan"]["targets_met"] is False and len(manifest["guided"]["plan"]["suggested"]) == 2
    assert job["progress"]["guided"]["ended"] == "operator"


def test_take_and_stop_are_refused_clearly_where_no_guided_job_runs(daemon: DaemonProcess) -> None:
    client = daemon.client()
    running = client.submit({"kind": "guided"})["id"]
    ready(client, running, 0)
    capture = client.submit({"kind": "capture", "subject": 3})["id"]  # queued behind the guided job
    queued = client.submit({"kind": "guided"})["id"]

    def refused(job_id: int, action: str) -> DaemonError:
        with pytest.raises(DaemonError) as caught:
            client.request("POST", f"/api/jobs/{job_id}/{action}")
        return caught.value

    for action in ("take", "stop"):
        error = refused(capture, action)
        assert error.status == 409 and f"job {capture} is a 'capture' job" in str(error), str(error)
        assert "guided calibration jobs" in str(error)
        error = refused(queued, action)
        assert error.status == 409 and f"job {queued} is queued" in str(error), str(error)
        assert refused(999_999, action).status == 404
    assert "/cancel" in str(refused(capture, "stop"))  # what ends a job that is not guided
    # cancel abandons the running guided job at once (it waits for the operator): its capture is incomplete
    cancelled = client.cancel(running)
    assert cancelled["state"] == "cancelled" and "cancelled by the operator" in cancelled["error"]
    directory = Path(cancelled["capture_dir"])
    assert json.loads((directory / "manifest.json").read_text())["complete"] is False
    assert client.cancel(queued)["state"] == "cancelled"
    assert wait_job(client, capture, ENDED)["state"] == "succeeded"  # the queue went on


def test_the_estop_abandons_a_guided_job_that_waits_for_a_take(daemon: DaemonProcess) -> None:
    client = daemon.client()
    job_id = client.submit({"kind": "guided"})["id"]
    ready(client, job_id, 0)
    client.request("POST", "/api/estop")
    try:
        job = wait_job(client, job_id, ENDED, 10)
        assert job["state"] == "cancelled" and "stopped by the e-stop" in job["error"]
        assert manifest_of(job)["complete"] is False
    finally:
        client.request("POST", "/api/estop/clear")


@pytest.mark.parametrize(
    ("request_body", "words"),
    [
        ({"kind": "guided", "coverage": {"views": 0}}, ["guided.coverage.views", "greater than or equal to 1"]),
        ({"kind": "guided", "coverage": {"tilt_deg": 95.0}}, ["guided.coverage.tilt_deg", "less than 90"]),
        ({"kind": "guided", "coverage": {"cells": 3}}, ["guided.coverage.cells", "Extra inputs"]),
        ({"kind": "guided", "sigma": {"focal_pct": -0.1}}, ["guided.sigma.focal_pct", "greater than 0"]),
        ({"kind": "guided", "sigma": {"position_mm": float("nan")}}, ["guided.sigma.position_mm", "finite"]),
        ({"kind": "guided", "sigma": {"rotation_deg": "0.1"}}, ["guided.sigma.rotation_deg", "valid number"]),
        ({"kind": "guided", "max_framesets": 0}, ["guided.max_framesets", "greater than or equal to 1"]),
        ({"kind": "guided", "max_framesets": 401}, ["guided.max_framesets", "less than or equal to 400"]),
        ({"kind": "guided", "fov_deg": 200.0}, ["guided.fov_deg", "less than 179"]),
        ({"kind": "guided", "poses": 12}, ["guided.poses", "Extra inputs"]),
        ({"kind": "guided", "seed": -1}, ["guided.seed"]),
    ],
)
def test_guided_requests_are_validated_strictly(request_body: dict, words: list[str]) -> None:
    with pytest.raises(ValidationError) as caught:
        parse_request(request_body)
    assert all(word in str(caught.value) for word in words), str(caught.value)


def test_an_invalid_guided_request_over_http_says_what_was_wrong(daemon: DaemonProcess) -> None:
    headers = {"Authorization": f"Bearer {daemon.token}", "Content-Type": "application/json"}
    body = json.dumps({"kind": "guided", "coverage": {"views": 0}})
    status, _, answer = raw(daemon.url, "POST", "/api/jobs", body, headers)
    assert status == 422 and "guided.coverage.views" in answer["error"], answer


class _CaptureOnlyRig:
    """A provider without open_guided (an embedded daemon that captures only)."""

    def __init__(self) -> None:
        self.rig_info: dict[str, Any] = {"name": "none", "backend": "sim", "rows": 1, "cols": 1, "views": ["r0c0"]}

    def open(self, request: Any) -> OpenedRig:
        raise AssertionError("no job runs in this test")


def test_a_daemon_whose_provider_has_no_guided_loop_refuses_guided_jobs(tmp_path: Path) -> None:
    store = CaptureStore(tmp_path / "data")
    daemon = Daemon(store, _CaptureOnlyRig())
    daemon.start()
    try:
        with pytest.raises(JobConflict, match="runs no guided calibration jobs"):
            daemon.submit(parse_request({"kind": "guided"}))
    finally:
        daemon.stop()
        store.close()
