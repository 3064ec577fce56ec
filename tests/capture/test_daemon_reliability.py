"""The daemon when things go wrong, with real processes: kill -9 during a capture, SIGTERM, a full disk, 100 queued
jobs across a restart, an e-stop across a restart, and the rig lock (two processes never drive the same rig)."""

from __future__ import annotations

import json
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

from capture.store import read_manifest, verify_capture
from tests.capture.daemon_process import DaemonProcess, clean_environment, rig_toml, wait_for, wait_job

SLOW = "[sim.timing]\ndegrees_per_s = 60.0\n"
LONG_SWEEP = {"kind": "sweep", "subject": 5, "start_deg": 0, "stop_deg": 360, "step_deg": 30}  # 12 x 0.5 s moves


def _rig(tmp_path: Path, extra: str = SLOW) -> Path:
    path = tmp_path / "rig.toml"
    path.write_text(rig_toml(extra=extra))
    return path


def test_kill_9_during_a_capture_then_restart_interrupts_the_job_and_the_queue_continues(tmp_path: Path) -> None:
    rig, data = _rig(tmp_path), tmp_path / "data"
    daemon = DaemonProcess(data, rig).start()
    client = daemon.client()
    running = client.submit(LONG_SWEEP)["id"]
    behind = client.submit({"kind": "capture", "subject": 6})["id"]
    wait_for(lambda: client.job(running)["progress"].get("frames_done", 0) >= 6, 60, "the sweep to store frames")
    daemon.signal(signal.SIGKILL)
    assert daemon.wait() == -signal.SIGKILL
    with sqlite3.connect(data / "catalog.sqlite") as db:  # what the killed daemon left: a job still marked running
        assert db.execute("SELECT state FROM jobs WHERE id = ?", (running,)).fetchone()[0] == "running"
    restarted = DaemonProcess(data, rig).start()  # the kernel dropped the dead daemon's lock
    try:
        client = restarted.client()
        job = client.job(running)
        assert job["state"] == "interrupted" and "stopped (killed or crashed)" in job["error"]
        directory = Path(job["capture_dir"])
        manifest = read_manifest(directory)
        assert manifest["complete"] is False and manifest["status"] == "interrupted"
        assert list(directory.glob("frames/000/*.png")), "the frames stored before the kill are kept"
        assert verify_capture(directory), "an interrupted capture must not verify as complete"
        row = client.request("GET", "/api/captures?subject=5")["captures"][0]
        assert row["capture_id"] == job["capture_id"] and row["status"] == "interrupted" and row["complete"] == 0
        assert wait_job(client, behind, ("succeeded", "failed"))["state"] == "succeeded"  # the queue continues
        assert not any(restarted.token in line for line in restarted.stdout_lines)  # printed once, at the first start
    finally:
        restarted.stop()


def test_sigterm_interrupts_the_running_job_cleanly_and_exits_0(tmp_path: Path) -> None:
    rig, data = _rig(tmp_path), tmp_path / "data"
    daemon = DaemonProcess(data, rig).start()
    client = daemon.client()
    running = client.submit(LONG_SWEEP)["id"]
    behind = client.submit({"kind": "capture", "subject": 6})["id"]
    wait_for(lambda: client.job(running)["progress"].get("frames_done", 0) >= 6, 60, "the sweep to store frames")
    started = time.monotonic()
    daemon.signal(signal.SIGTERM)
    assert daemon.wait(30) == 0
    assert time.monotonic() - started < 10
    wait_for(lambda: "rig daemon stopped" in daemon.stdout_lines, 5, "the goodbye line")
    assert not (data / "daemon" / "daemon.json").exists()
    with sqlite3.connect(data / "catalog.sqlite") as db:
        db.row_factory = sqlite3.Row
        job = dict(db.execute("SELECT * FROM jobs WHERE id = ?", (running,)).fetchone())
        queued = db.execute("SELECT state FROM jobs WHERE id = ?", (behind,)).fetchone()[0]
    assert job["state"] == "interrupted" and "SIGTERM" in job["error"]
    manifest = read_manifest(job["capture_dir"])
    assert manifest["complete"] is False and manifest["status"] == "aborted" and "SIGTERM" in manifest["error"]
    assert queued == "queued"  # kept for the next start (that the queue then goes on: the kill -9 test)


def test_a_full_disk_fails_the_job_clearly_and_the_daemon_stays_up(tmp_path: Path) -> None:
    rig = _rig(tmp_path, "[sim.faults]\ndisk_full_after_mb = 0.01\n")
    with DaemonProcess(tmp_path / "data", rig) as daemon:
        client = daemon.client()
        first = client.submit({"kind": "capture", "subject": 2})["id"]
        second = client.submit({"kind": "sweep", "subject": 3, "stop_deg": 60, "step_deg": 30})["id"]
        failed = wait_job(client, first, ("succeeded", "failed"))
        assert failed["state"] == "failed" and failed["error_type"] == "DiskFull", failed
        assert "is full" in failed["error"] and "Free space or choose another --data" in failed["error"]
        assert read_manifest(failed["capture_dir"])["complete"] is False
        assert wait_job(client, second, ("succeeded", "failed"))["error_type"] == "DiskFull"  # still full: clean
        assert daemon.process.poll() is None and client.status()["state"] == "idle"
        assert client.submit({"kind": "capture", "subject": 4})["state"] == "queued"


def test_100_queued_jobs_the_pause_and_the_estop_survive_a_restart_in_order(tmp_path: Path) -> None:
    rig, data = _rig(tmp_path), tmp_path / "data"
    subjects = [1 + (i * 37) % 100 for i in range(100)]
    with DaemonProcess(data, rig) as daemon:
        client = daemon.client()
        assert client.request("POST", "/api/pause")["state"] == "paused"
        ids = [client.submit({"kind": "capture", "subject": subject})["id"] for subject in subjects]
        assert ids == sorted(ids)
        assert client.request("POST", "/api/estop")["state"] == "estop"
    with DaemonProcess(data, rig) as restarted:
        client = restarted.client()
        status = client.status()
        assert status["state"] == "estop" and status["estop"]["reason"] and status["paused"] is True
        jobs = client.request("GET", "/api/jobs?limit=1000")["jobs"]
        assert [j["id"] for j in jobs] == ids and {j["state"] for j in jobs} == {"queued"}
        assert [j["request"]["subject"] for j in jobs] == subjects
        assert client.request("POST", "/api/estop/clear")["state"] == "paused"  # the pause was kept too
        time.sleep(0.8)
        assert client.job(ids[0])["state"] == "queued"
        client.request("POST", "/api/resume")
        assert wait_job(client, ids[0], ("succeeded",))["state"] == "succeeded"  # the first in line runs first
        assert client.job(ids[-1])["state"] == "queued"


def test_two_processes_never_drive_the_same_rig(tmp_path: Path) -> None:
    rig, data = _rig(tmp_path, ""), tmp_path / "data"
    with DaemonProcess(data, rig) as daemon:
        second = subprocess.run(
            [sys.executable, "-m", "rigctl", "daemon", "--port", "0", "--data", str(data), "--rig", str(rig)],
            env=clean_environment(),
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert second.returncode == 1 and "Traceback" not in second.stderr
        pid = daemon.process.pid
        assert f"in use by rig daemon (pid {pid})" in second.stderr
        in_process = subprocess.run(
            [sys.executable, "-m", "rigctl", "capture", "-s", "1", "--data", str(data), "--rig", str(rig), "--json"],
            env=clean_environment(RIG_DAEMON="off"),
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert in_process.returncode == 1 and f"in use by rig daemon (pid {pid})" in in_process.stderr
        assert json.loads(in_process.stdout.splitlines()[-1])["error_type"] == "RigBusy"
        assert not list(data.glob("subjects/*/captures/*")), "the refused capture must not have started"
        assert daemon.client().status()["state"] == "idle"


def test_estop_holds_the_turntable_and_unstages_every_camera(tmp_path: Path) -> None:
    """In-process, to look at the devices themselves: the e-stop reaches the turntable as stop(emergency=True) and
    leaves no camera staged, while the job ends cancelled and nothing else starts."""
    from capture.daemon.specs import parse_request
    from capture.daemon.worker import Daemon
    from capture.store import CaptureStore
    from rig.config import load_config
    from rigctl.backends import BackendRig

    opened: list = []

    class Recording(BackendRig):
        def open(self, request):
            rig = super().open(request)
            opened.append(rig.devices)
            return rig

    store = CaptureStore(tmp_path / "data")
    daemon = Daemon(store, Recording(load_config(_rig(tmp_path))))
    daemon.start()
    try:
        job = daemon.submit(parse_request(LONG_SWEEP))
        wait_for(lambda: daemon.job(job.id).progress.get("frames_done", 0) >= 6, 60, "the sweep to run")
        devices = opened[-1]
        staged_during = {c.read_configuration()["state"] for c in devices.cameras.values()}
        waiting = daemon.submit(parse_request({"kind": "capture", "subject": 2}))
        status = daemon.estop("test")
        assert status["state"] == "estop"
        assert devices.turntable.state == "estop"  # the sim table latched the emergency stop
        assert {c.read_configuration()["state"] for c in devices.cameras.values()} == {"idle"}
        assert staged_during == {"streaming"}
        assert daemon.job(job.id).state == "cancelled" and "e-stop" in daemon.job(job.id).error
        time.sleep(0.6)
        assert daemon.job(waiting.id).state == "queued" and len(opened) == 1
        daemon.clear_estop()
        wait_for(lambda: daemon.job(waiting.id).state == "succeeded", 60, "the queue to go on after the clear")
    finally:
        daemon.stop()
        store.close()
