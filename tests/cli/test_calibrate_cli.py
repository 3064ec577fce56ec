"""`rig calibrate export|diff|list`, `rig models list` and `rig export colmap --undistort` through the CLI, on a small
sim capture whose ground truth is a calibration in calibration.json's schema."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np

from tests.rig_command import rig_json, run_rig

RIG = """
[rig]
name = "calibrate-cli"
rows = 2
cols = 2
[cameras]
width = 96
height = 72
"""


def test_calibration_exports_diff_and_lists(tmp_path: Path) -> None:
    (tmp_path / "rig.toml").write_text(RIG)
    env = {**os.environ, "RIG_DAEMON": "off"}
    captured = rig_json("capture", "-s", "3", "--rig", "rig.toml", cwd=tmp_path, env=env)
    truth = Path(captured["capture_dir"]) / "ground_truth" / "cameras.json"

    opencv = rig_json("calibrate", "export", str(truth), "--format", "opencv", "--out", "cv", cwd=tmp_path, env=env)
    assert opencv["ok"] and opencv["cameras"] == 4 and len(opencv["files"]) == 4
    stored = cv2.FileStorage(str(tmp_path / "cv" / Path(opencv["files"][0]).name), cv2.FILE_STORAGE_READ)
    document = json.loads(truth.read_text())
    view = Path(opencv["files"][0]).stem
    np.testing.assert_allclose(stored.getNode("camera_matrix").mat(), document["cameras"][view]["K"], atol=1e-9)
    stored.release()
    again = run_rig("calibrate", "export", str(truth), "--format", "opencv", "--out", "cv", cwd=tmp_path, check=False)
    assert again.returncode == 1 and "Traceback" not in again.stderr  # never overwritten

    same = rig_json("calibrate", "diff", str(truth), str(truth), "--out", "d.png", cwd=tmp_path, env=env)
    assert same["ok"] and same["median_px"] < 1e-6 and (tmp_path / "d.png").is_file()

    listed = rig_json("calibrate", "list", cwd=tmp_path, env=env)
    assert listed == {"ok": True, "calibrations": []}
    assert rig_json("models", "list", cwd=tmp_path, env=env) == {"ok": True, "models": []}

    colmap = rig_json(
        "export", "colmap", captured["capture_dir"], "--out", "colmap", "--undistort", cwd=tmp_path, env=env
    )
    assert colmap["ok"] and colmap["undistorted"] is True
    assert set(colmap["camera_models"]) == {"PINHOLE"}
    bad = run_rig(
        "export",
        "colmap",
        captured["capture_dir"],
        "--out",
        "c2",
        "--undistort",
        "--new-camera",
        "wide",
        cwd=tmp_path,
        env=env,
        check=False,
    )
    assert bad.returncode == 1 and "wide" in bad.stderr and "Traceback" not in bad.stderr
