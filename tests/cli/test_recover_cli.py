"""`rig captures recover` and `rig catalog rebuild` on a capture killed with SIGKILL in the middle of a sweep."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from capture.store import verify_capture
from tests.rig_command import rig_json as rig

RIG = """
[rig]
name = "recover-cli"
rows = 2
cols = 2
[cameras]
width = 160
height = 120
[sim.timing]
degrees_per_s = 30.0
"""


def test_a_killed_sweep_is_recovered_and_the_catalog_rebuilt(tmp_path: Path) -> None:
    (tmp_path / "rig.toml").write_text(RIG)
    env = {**os.environ, "RIG_DAEMON": "off"}
    process = subprocess.Popen(
        [sys.executable, "-m", "rigctl", "capture", "-s", "7", "--sweep", "0:360:30", "--rig", "rig.toml"],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    captures = tmp_path / "rig-data" / "subjects" / "0007" / "captures"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:  # kill it once two framesets are on disk
        done = list(captures.glob("*/frames/001/r1c1.png")) if captures.is_dir() else []
        if done:
            break
        time.sleep(0.05)
    process.send_signal(signal.SIGKILL)
    process.wait(30)
    (directory,) = captures.iterdir()
    report = rig("captures", "recover", directory.name, cwd=tmp_path)
    assert report["ok"] is True and report["complete"] is False
    assert report["framesets_planned"] == 12 and 1 <= len(report["framesets_whole"]) < 12
    manifest = json.loads((directory / "manifest.json").read_text())
    assert manifest["complete"] is False
    process = subprocess.run(
        [sys.executable, "-m", "rigctl", "captures", "show", directory.name, "--verify", "--json"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    shown = json.loads(process.stdout.strip().splitlines()[-1])
    # every frame the manifest names is whole and hashed: the only problem left is the framesets never taken
    assert process.returncode == 1 and shown["error_type"] == "StorageError" and "1 file(s)" in shown["error"]
    whole = len(manifest["framesets"])
    assert verify_capture(directory) == [f"manifest: {whole} framesets, the plan had 12"]
    rebuilt = rig("catalog", "rebuild", cwd=tmp_path)
    assert rebuilt["ok"] is True and manifest["capture_id"] in rebuilt["indexed"]
