"""`rig daemon` and `rig capture` through it, as an operator runs them: real processes on loopback ports."""

from __future__ import annotations

import json
import os
import signal
import socket
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from capture.store import read_manifest
from tests.capture.daemon_process import DaemonProcess, clean_environment, rig_toml, wait_for, wait_job
from tests.rig_command import last_json
from tests.rig_command import run_rig as rig

SLOW = "[sim.timing]\ndegrees_per_s = 60.0\n"


@pytest.fixture(scope="module")
def daemon(tmp_path_factory: pytest.TempPathFactory):
    root = tmp_path_factory.mktemp("daemon-cli")
    (root / "rig.toml").write_text(rig_toml(extra=SLOW))
    with DaemonProcess(root / "data", root / "rig.toml") as process:
        yield process


def test_rig_capture_submits_to_the_running_daemon_and_prints_the_same_summary(
    daemon: DaemonProcess, tmp_path: Path
) -> None:
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    through = rig(
        "capture",
        "--subject",
        "12",
        "--json",
        cwd=elsewhere,
        env=clean_environment(RIG_DAEMON=daemon.url, RIG_DAEMON_TOKEN=daemon.token),
    )
    summary = last_json(through)
    assert "submitting to the rig daemon at" in through.stderr
    assert summary["ok"] is True and summary["daemon"] == daemon.url and summary["job"] >= 1
    assert Path(summary["capture_dir"]).parent == daemon.data / "subjects" / "0012" / "captures"
    assert summary["subject"] == 12 and summary["framesets"] == 1 and summary["frames"] == 6
    assert summary["complete"] is True and read_manifest(summary["capture_dir"])["complete"] is True
    assert not (elsewhere / "rig-data").exists()  # nothing was captured in-process
    # the same command without a daemon: the same summary keys (the daemon adds its address and the job)
    alone = last_json(
        rig(
            "capture",
            "-s",
            "12",
            "--rig",
            str(daemon.rig),
            "--json",
            cwd=elsewhere,
            env=clean_environment(RIG_DAEMON="off"),
        )
    )
    assert set(summary) - set(alone) == {"daemon", "job"} and set(alone) <= set(summary)
    # found through <data>/daemon/daemon.json when the data root is given; a sweep
    swept = last_json(
        rig(
            "capture",
            "-s",
            "3",
            "--data",
            str(daemon.data),
            "--sweep",
            "0:60:30",
            "--json",
            cwd=elsewhere,
            env=clean_environment(),
        )
    )
    assert swept["daemon"] == daemon.url and swept["framesets"] == 2 and swept["kind"] == "sweep"
    assert daemon.client().job(swept["job"])["state"] == "succeeded"


def test_what_the_daemon_cannot_take_is_refused_clearly(daemon: DaemonProcess, tmp_path: Path) -> None:
    env = clean_environment(RIG_DAEMON=daemon.url, RIG_DAEMON_TOKEN=daemon.token)
    other = tmp_path / "other.toml"
    other.write_text(rig_toml(rows=1, cols=2))
    for args, words in [
        (["--data", str(tmp_path / "other-data")], ["owns the rig", str(daemon.data), "RIG_DAEMON=off"]),
        (["--rig", str(other)], ["owns the rig", "rig config", "RIG_DAEMON=off"]),
        (["--sim-scene", "board"], ["owns the rig", "board"]),
    ]:
        process = rig(
            "capture", *([] if "--sim-scene" in args else ["-s", "1"]), *args, cwd=tmp_path, env=env, check=False
        )
        assert process.returncode == 1 and "Traceback" not in process.stderr, process.stderr
        assert all(word in process.stderr for word in words), process.stderr
    assert not (tmp_path / "other-data").exists()


def test_ctrl_c_while_following_cancels_the_job(daemon: DaemonProcess, tmp_path: Path) -> None:
    command = [sys.executable, "-m", "rigctl", "capture", "-s", "7", "--sweep", "0:360:30", "--json"]
    process = subprocess.Popen(
        command,
        cwd=tmp_path,
        env=clean_environment(RIG_DAEMON=daemon.url, RIG_DAEMON_TOKEN=daemon.token),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    client = daemon.client()

    def running_job() -> dict | None:
        jobs = client.request("GET", "/api/jobs?state=running")["jobs"]
        return jobs[0] if jobs and jobs[0]["progress"].get("frames_done", 0) >= 6 else None

    job = wait_for(running_job, 60, "the CLI's job to run")
    process.send_signal(signal.SIGINT)
    stdout, stderr = process.communicate(timeout=60)
    assert process.returncode == 130 and "Traceback" not in stderr, stderr
    assert f"job {job['id']} was cancelled in the daemon" in stderr
    assert json.loads(stdout.strip().splitlines()[-1])["ok"] is False
    assert wait_job(client, job["id"], ("cancelled",))["state"] == "cancelled"


def test_a_failed_job_fails_the_command_like_an_in_process_capture(tmp_path: Path) -> None:
    full = tmp_path / "full.toml"
    full.write_text(rig_toml(extra="[sim.faults]\ndisk_full_after_mb = 0.01\n"))
    with DaemonProcess(tmp_path / "data", full) as daemon:
        process = rig(
            "capture",
            "-s",
            "2",
            "--json",
            cwd=tmp_path,
            env=clean_environment(RIG_DAEMON=daemon.url, RIG_DAEMON_TOKEN=daemon.token),
            check=False,
        )
    assert process.returncode == 1 and "Traceback" not in process.stderr
    assert "error:" in process.stderr and "is full" in process.stderr
    result = last_json(process)
    assert result["ok"] is False and result["error_type"] == "DiskFull"
    assert read_manifest(result["capture_dir"])["complete"] is False


def test_no_daemon_at_the_address_means_in_process(tmp_path: Path) -> None:
    with socket.socket() as probe:  # a port nobody listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    small = tmp_path / "small.toml"
    small.write_text(rig_toml())
    env = clean_environment(RIG_DAEMON=f"http://127.0.0.1:{port}")
    result = last_json(rig("capture", "-s", "4", "--rig", str(small), "--json", cwd=tmp_path, env=env))
    assert result["ok"] is True and "daemon" not in result
    assert Path(result["capture_dir"]).is_relative_to(tmp_path / "rig-data")
    assert not (tmp_path / "rig-data" / "daemon" / "rig.lock").read_text(), "the in-process lock is released"


def test_daemon_command_line(tmp_path: Path) -> None:
    env = clean_environment()
    out = rig("daemon", "--help", cwd=tmp_path, env=env).stdout
    assert all(option in out for option in ("--host", "--port", "--data", "--rig"))
    assert "daemon" in rig("--help", cwd=tmp_path, env=env).stdout
    small = tmp_path / "small.toml"
    small.write_text(rig_toml())
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = str(taken.getsockname()[1])
        process = rig(
            "daemon",
            "--port",
            port,
            "--data",
            str(tmp_path / "d"),
            "--rig",
            str(small),
            cwd=tmp_path,
            env=env,
            check=False,
        )
    assert process.returncode == 1 and "Traceback" not in process.stderr
    assert f"cannot listen on 127.0.0.1:{port}" in process.stderr and "--port" in process.stderr
    token = tmp_path / "d" / "daemon" / "token"
    token.write_text("a-token-that-others-can-read\n")
    os.chmod(token, 0o644)
    process = rig(
        "daemon", "--port", "0", "--data", str(tmp_path / "d"), "--rig", str(small), cwd=tmp_path, env=env, check=False
    )
    assert process.returncode == 1 and "readable by other users" in process.stderr and "chmod 600" in process.stderr
    assert stat.S_IMODE(token.stat().st_mode) == 0o644  # left for the operator to decide
