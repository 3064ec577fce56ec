"""The status page in headless Chromium (Debian's /usr/bin/chromium, driven by playwright): a subject queued from
the page, the 6x8 contact sheet of 48 thumbnails appearing and updating during the capture, and the e-stop button.

Skipped, with the reason, where /usr/bin/chromium is absent (.ci/run installs Debian's chromium when it can)."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.browser import chromium_page, needs_chromium
from tests.capture.daemon_process import DaemonProcess, rig_toml, wait_for, wait_job

pytestmark = needs_chromium
ALL_LOADED = "[...document.querySelectorAll('#sheet img')].every(i => i.complete && i.naturalWidth > 0)"
SLOW = "[sim.timing]\ndegrees_per_s = 60.0\n"  # 0.5 s per 30 deg move: time to watch
VERSIONS = "Object.fromEntries([...document.querySelectorAll('#sheet img')].map(i => [i.alt, +i.dataset.version]))"


@pytest.fixture
def page() -> Iterator[Any]:
    with chromium_page(viewport={"width": 1400, "height": 1000}) as new_page:
        yield new_page


def test_contact_sheet_fills_and_updates_during_a_capture_and_the_estop_button_works(page, tmp_path: Path) -> None:
    (tmp_path / "rig.toml").write_text(rig_toml(rows=6, cols=8, width=64, height=48, extra=SLOW))
    with DaemonProcess(tmp_path / "data", tmp_path / "rig.toml") as daemon:
        client = daemon.client()
        page.goto(f"{daemon.url}/#token={daemon.token}")
        page.wait_for_selector("#state[data-state='idle']")
        assert page.locator("#sheet img.thumb").count() == 48
        assert "#token" not in page.url  # the token is kept in the page's storage, not left in the address bar
        # queue subject 12 from the page: a sweep of 4 framesets
        page.select_option("#kind", "sweep")
        page.fill("#subject", "12")
        page.fill("#stop", "120")
        page.fill("#step", "30")
        page.click("#submit")
        job_id = wait_for(lambda: client.request("GET", "/api/jobs")["jobs"], 10, "the job from the page")[-1]["id"]
        seen: dict[str, set[int]] = {}
        while client.job(job_id)["state"] in ("queued", "running"):
            for view, version in page.evaluate(VERSIONS).items():
                seen.setdefault(view, set()).add(version)
            time.sleep(0.1)
        job = client.job(job_id)
        assert job["state"] == "succeeded" and job["request"] == {**job["request"], "subject": 12, "kind": "sweep"}
        page.wait_for_function(ALL_LOADED, timeout=10_000)
        assert len(seen) == 48
        updated = [view for view, versions in seen.items() if len(versions - {0}) >= 2]
        assert len(updated) >= 40, f"only {len(updated)} thumbnails changed while the capture ran"
        page.wait_for_selector(f"#captures li a[href='/api/captures/{job['capture_id']}']", timeout=5_000)
        page.screenshot(path=str(tmp_path / "status-page.png"))
        # the e-stop button during a long sweep
        running = client.submit({"kind": "sweep", "subject": 13, "start_deg": 0, "stop_deg": 360, "step_deg": 30})
        wait_for(lambda: client.job(running["id"])["progress"].get("frames_done", 0) >= 48, 60, "the sweep to run")
        page.click("#estop")
        page.wait_for_selector("#state[data-state='estop']", timeout=5_000)
        assert client.status()["state"] == "estop"
        stopped = wait_job(client, running["id"], ("cancelled", "failed", "succeeded"), 10)
        assert stopped["state"] == "cancelled" and "e-stop" in stopped["error"]
        assert "E-STOP" in page.inner_text("#message")
        page.click("#estop-clear")
        page.wait_for_selector("#state[data-state='idle']", timeout=5_000)


def _queue_capture(page, kind: str, subject: int | None = None) -> None:
    page.select_option("#kind", kind)
    if subject is not None:
        page.fill("#subject", str(subject))
    page.click("#submit")
    page.wait_for_selector("#message:has-text('queued job')", timeout=5_000)
    page.evaluate("document.getElementById('message').textContent = ''")


def _wait_result(page, area: str, timeout_ms: int) -> str:
    """The id of the newest result of `area` linked from the recent jobs (a failed job fails the test at once)."""
    page.wait_for_function(
        f"document.querySelector(\"#recent a[data-result^='{area}/']\") || document.querySelector('#recent td.error')",
        timeout=timeout_ms,
    )
    errors = page.locator("#recent td.error").all_inner_texts()
    assert not errors, errors
    return page.get_attribute(f"#recent a[data-result^='{area}/']", "data-result").split("/", 1)[1]


def test_the_whole_workflow_through_the_page(page, tmp_path: Path) -> None:
    """Capture subjects, build a model, match a photo and view the result (48 views on the full rig; 6 here) with
    the page alone; the capture page shows every view and the verification; after a restart the contact sheet
    shows the newest capture."""
    (tmp_path / "rig.toml").write_text(rig_toml(rows=2, cols=3, width=64, height=48))
    data = tmp_path / "data"
    with DaemonProcess(data, tmp_path / "rig.toml") as daemon:
        page.goto(f"{daemon.url}/#token={daemon.token}")
        page.wait_for_selector("#state[data-state='idle']")
        _queue_capture(page, "background")
        for subject in (1, 2, 3, 4):
            _queue_capture(page, "capture", subject)
        page.select_option("#proc-kind", "model")
        page.fill("#model-subjects", "1-3")
        page.select_option("#model-size", "64x48")
        page.select_option("#model-masks", "segment")
        page.click("#proc-submit")  # queued behind the captures: it starts once they have ended
        model_id = _wait_result(page, "models", 240_000)
        # the photo to match: subject 4 (not in the model) as camera r0c1 saw it, a file on the operator's machine
        client = daemon.client()
        fourth = client.request("GET", "/api/captures?subject=4")["captures"][0]
        photo = tmp_path / "photo.png"
        photo.write_bytes((data / fourth["path"] / "frames" / "000" / "r0c1.png").read_bytes())
        page.select_option("#proc-kind", "match")
        page.wait_for_selector(f"#match-model option[value='{model_id}']", state="attached", timeout=10_000)
        page.select_option("#match-model", model_id)
        page.set_input_files("#match-photo", str(photo))
        page.click("#proc-submit")
        match_id = _wait_result(page, "matches", 120_000)
        page.click(f"#recent a[data-result='matches/{match_id}']")
        page.wait_for_function(
            "document.querySelectorAll('#match-views img').length === 6 && "
            "[...document.querySelectorAll('#match-views img')].every(i => i.complete && i.naturalWidth === 64)",
            timeout=15_000,
        )
        pose = page.inner_text("#match-pose")
        match = client.request("GET", f"/api/results/matches/{match_id}")["document"]
        assert match["pose"]["view"] in pose and "pose view" in pose
        page.screenshot(path=str(tmp_path / "match.png"), full_page=True)
        # the capture page: every view, the manifest summary, verified
        page.click(f"#captures a[data-capture='{fourth['capture_id']}']")
        page.wait_for_selector("#capture-verify[data-state='intact']", timeout=15_000)
        page.wait_for_function(
            "[...document.querySelectorAll('#capture-views img')].filter(i => i.complete && i.naturalWidth).length"
            " === 6",
            timeout=15_000,
        )
        assert "subject" in page.inner_text("#capture-summary") and "4" in page.inner_text("#capture-summary")
        page.screenshot(path=str(tmp_path / "capture.png"), full_page=True)
        # the model's page: its subjects and convergence log
        page.click("#browse button[data-area='models']")
        page.click(f"#browse-list a[data-result='models/{model_id}']")
        page.wait_for_selector("#model-convergence")
        assert "1, 2, 3" in page.inner_text("#viewer-body")
    with DaemonProcess(data, tmp_path / "rig.toml") as restarted:  # the sheet shows the newest capture again
        page.goto(f"{restarted.url}/#token={restarted.token}")
        page.wait_for_selector("#state[data-state='idle']")
        page.wait_for_function(
            "[...document.querySelectorAll('#sheet img')].filter(i => i.complete && i.naturalWidth > 0).length === 6",
            timeout=15_000,
        )
        page.screenshot(path=str(tmp_path / "restarted.png"), full_page=True)


def test_a_guided_calibration_from_the_page_shows_the_suggestion_and_takes_and_stops(page, tmp_path: Path) -> None:
    """Queue a guided calibration on the page; its panel shows the planner's suggestion and the targets' progress;
    Take takes framesets (the sim's operator holds the board where the planner said) and Stop finishes the capture,
    complete, its manifest saying the operator ended it."""
    (tmp_path / "rig.toml").write_text(rig_toml(rows=2, cols=3, width=320, height=240))  # the board needs pixels
    with DaemonProcess(tmp_path / "data", tmp_path / "rig.toml") as daemon:
        client = daemon.client()
        page.goto(f"{daemon.url}/#token={daemon.token}")
        page.wait_for_selector("#state[data-state='idle']")
        assert page.locator("#guided").is_hidden()
        page.select_option("#kind", "guided")
        assert page.locator("#subject").is_disabled()
        page.click("#submit")
        page.wait_for_selector("#guided[data-waiting='true']", timeout=30_000)
        job_id = int(page.get_attribute("#guided", "data-job"))
        assert client.job(job_id)["kind"] == "guided"
        assert page.inner_text("#guided-suggestion").startswith("hold the ChArUco")
        assert "0 of 6 cameras meet the targets" in page.inner_text("#guided-progress")
        for framesets in (1, 2):
            page.click("#guided-take")
            page.wait_for_selector(f"#guided[data-framesets='{framesets}'][data-waiting='true']", timeout=30_000)
            shown = page.inner_text("#guided-suggestion")
            status = client.status()["job"]["progress"]["guided"]
            assert status["framesets"] == framesets and shown == status["suggestion"]["text"]
            assert shown.startswith("next: hold the board's centre")
            assert page.inner_text("#guided-pose").startswith("board centre at (")
            assert "worst ratio" in page.inner_text("#guided-progress")
        page.screenshot(path=str(tmp_path / "guided.png"), full_page=True)
        page.click("#guided-stop")
        job = wait_job(client, job_id, ("succeeded", "failed", "cancelled"), 30)
        assert job["state"] == "succeeded" and job["result"]["ended"] == "operator" and job["result"]["framesets"] == 2
        page.wait_for_selector("#guided", state="hidden", timeout=10_000)
        page.wait_for_selector(f"#recent tr[data-job='{job_id}']", timeout=10_000)
        assert "operator" in page.inner_text(f"#recent tr[data-job='{job_id}']")
        manifest = client.request("GET", f"/api/captures/{job['capture_id']}")["manifest"]
        assert manifest["complete"] and manifest["guided"]["ended"] == "operator" and len(manifest["framesets"]) == 2
