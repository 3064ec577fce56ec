"""Family B through the CLI as an operator runs it: `rig capture --sim-scene person-b` end to end on a small rig (a
person for the model build), and `rig sim photo` writing an off-rig photo with its truth."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np

from capture.store import CaptureStore
from pipeline.model_store import latest_captures
from tests.rig_command import rig_json, run_rig

RIG = """
[rig]
name = "family-b"
rows = 2
cols = 3
[cameras]
width = 160
height = 120
[sim]
depth = true
"""


def _env() -> dict:
    return {**os.environ, "RIG_DAEMON": "off"}


def test_capture_of_a_family_b_subject(tmp_path: Path) -> None:
    (tmp_path / "rig.toml").write_text(RIG)
    args = ("capture", "--subject", "7", "--sim-scene", "person-b", "--rig", "rig.toml", "--data", "data")
    result = rig_json(*args, cwd=tmp_path, env=_env())
    capture = Path(result["capture_dir"])
    manifest = json.loads((capture / "manifest.json").read_text())
    assert manifest["complete"] and manifest["subject"] == 7
    assert manifest["scene"]["name"] == "person-b-0007" and manifest["sim"]["scene"] == "person-b"
    views = manifest["framesets"][0]["views"]
    assert len(views) == 6
    for entry in views.values():
        image = cv2.imread(str(capture / entry["path"]))
        assert image.shape == (120, 160, 3) and image.std() > 5
    landmarks = json.loads((capture / "ground_truth" / "scene.json").read_text())["landmarks"]
    assert set(landmarks) >= {"nose_tip", "left_eye", "right_eye", "mouth", "chin"}
    store = CaptureStore(tmp_path / "data")
    try:
        (found,) = latest_captures(store, [7])  # a person, as the model build takes it
        assert Path(found.capture_dir) == capture
    finally:
        store.close()
    bad = run_rig("capture", "-s", "7", "--sim-scene", "person-q", "--rig", "rig.toml", "--data", "data",
                  cwd=tmp_path, env=_env(), check=False)  # fmt: skip
    assert bad.returncode == 1 and "person-q" in bad.stderr and "person-b" in bad.stderr


def test_sim_photo_command(tmp_path: Path) -> None:
    (tmp_path / "rig.toml").write_text(RIG)
    common = ("sim", "photo", "--rig", "rig.toml", "--subject", "2", "--sim-scene", "person-b")
    result = rig_json(*common, "--row", "0.5", "--col", "1.25", "--distance-scale", "1.2", "--exposure", "1.3",
                      "--backdrop", "pattern:3", "--out", "photo/p.png", cwd=tmp_path, env=_env())  # fmt: skip
    assert result["ok"] and result["truth"]["grid_pose"]["col"] == 1.25 and result["truth"]["exposure"] == 1.3
    image = cv2.imread(str(tmp_path / "photo" / "p.png"))
    mask = cv2.imread(str(tmp_path / "photo" / "p.mask.png"), cv2.IMREAD_GRAYSCALE)
    depth = cv2.imread(str(tmp_path / "photo" / "p.depth.png"), cv2.IMREAD_UNCHANGED)
    truth = json.loads((tmp_path / "photo" / "p.json").read_text())
    assert image.shape == (120, 160, 3) and mask.dtype == np.uint8 and depth.dtype == np.uint16
    metres = depth[mask > 0] * truth["depth_scale_m"]
    assert 0.9 < np.median(metres) < 1.4  # the table axis is 1 m from the grid, 1.2 x as far here
    assert set(truth["camera"]) >= {"K", "dist", "R_cam_rig", "t_cam_rig", "image_size"}
    view = rig_json(*common, "--view", "r1c2", "--out", "v.png", cwd=tmp_path, env=_env())
    assert view["truth"]["view"] == "r1c2"
    for extra, message in (
        (("--view", "r1c2", "--row", "1"), "--view is a rig camera exactly"),
        (("--row", "1"), "both --row and --col"),
        (("--row", "0", "--col", "9"), "off the 2x3 grid"),
        (("--view", "r0c0", "--backdrop", "blue"), "--backdrop 'blue'"),
        (("--view", "r0c0", "--out", "x.jpg"), "ending in .png"),
    ):
        out = () if "--out" in extra else ("--out", "x.png")
        bad = run_rig(*common, *extra, *out, cwd=tmp_path, env=_env(), check=False)
        assert bad.returncode == 1 and message in bad.stderr and "Traceback" not in bad.stderr, (extra, bad.stderr)
