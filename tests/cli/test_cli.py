"""The `rig` command as an operator runs it: real subprocesses, real files, bad input, Ctrl-C."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.rig_command import last_json
from tests.rig_command import run_rig as rig

SMALL_RIG = """
[rig]
name = "cli-test"
rows = 2
cols = 3
[cameras]
width = 160
height = 120
[sim]
column_spacing_m = 0.12
row_spacing_m = 0.12
"""


@pytest.fixture
def small_rig(tmp_path: Path, clean_env) -> Path:
    path = tmp_path / "small.toml"
    path.write_text(SMALL_RIG)
    return path


def test_help_lists_commands_and_every_command_takes_json(tmp_path: Path, clean_env) -> None:
    out = rig("--help", cwd=tmp_path).stdout
    for command in ("capture", "probe", "captures"):
        assert command in out
    for command in (["capture"], ["probe"], ["captures", "list"], ["captures", "show"]):
        assert "--json" in rig(*command, "--help", cwd=tmp_path).stdout


def test_default_capture_of_subject_12_is_a_complete_48_view_light_field(tmp_path: Path, clean_env) -> None:
    """The README's main job: `rig capture --subject 12` on the built-in simulated 6x8 rig."""
    result = last_json(rig("capture", "--subject", "12", "--json", cwd=tmp_path))
    directory = Path(result["capture_dir"])
    assert directory.is_relative_to(tmp_path / "rig-data" / "subjects" / "0012" / "captures")
    assert result["subject"] == 12 and result["framesets"] == 1 and result["elapsed_s"] > 0
    manifest = json.loads((directory / "manifest.json").read_text())
    assert manifest["complete"] and len(manifest["framesets"][0]["views"]) == 48
    image = cv2.imread(str(directory / "frames/000/r2c3.png"))
    assert image.shape == (480, 640, 3)
    for name in ("cameras.json", "scene.json", "scene.ply"):
        assert (directory / "ground_truth" / name).is_file()
    assert len(list((directory / "ground_truth/masks/000").glob("*.png"))) == 48
    shown = last_json(rig("captures", "show", result["capture_id"], "--verify", "--json", cwd=tmp_path))
    assert shown["problems"] == [] and shown["complete"] is True
    listed = last_json(rig("captures", "list", "--json", cwd=tmp_path))
    assert [c["capture_id"] for c in listed["captures"]] == [result["capture_id"]]


def test_same_subject_and_seed_give_identical_images_and_subjects_differ(tmp_path: Path, small_rig: Path) -> None:
    def capture(subject: str, seed: str) -> Path:
        args = ("capture", "--subject", subject, "--rig", str(small_rig), "--seed", seed, "--json")
        return Path(last_json(rig(*args, cwd=tmp_path))["capture_dir"])

    def images(directory: Path) -> list[np.ndarray]:
        return [cv2.imread(str(p)) for p in sorted((directory / "frames/000").glob("*.png"))]

    first, again, other = capture("12", "3"), capture("12", "3"), capture("13", "3")
    assert first != again  # a new capture never reuses a directory
    for a, b in zip(images(first), images(again), strict=True):
        np.testing.assert_array_equal(a, b)
    differences = [
        np.abs(a.astype(int) - b.astype(int)).mean() for a, b in zip(images(first), images(other), strict=True)
    ]
    assert min(differences) > 3.0  # a different person, not just noise (noise alone gives ~1.5)
    mask_12 = cv2.imread(str(first / "ground_truth/masks/000/r0c1.png"), cv2.IMREAD_UNCHANGED) > 0
    mask_13 = cv2.imread(str(other / "ground_truth/masks/000/r0c1.png"), cv2.IMREAD_UNCHANGED) > 0
    assert (mask_12 != mask_13).mean() > 0.005  # different head shapes


def test_background_capture_of_the_empty_rig_is_stored_catalogued_and_listed(tmp_path: Path, small_rig: Path) -> None:
    result = last_json(rig("capture", "--background", "--rig", str(small_rig), "--json", cwd=tmp_path))
    directory = Path(result["capture_dir"])
    assert directory.parent == tmp_path / "rig-data" / "background-captures"
    assert result["kind"] == "background" and result["subject"] is None and result["complete"] is True
    manifest = json.loads((directory / "manifest.json").read_text())
    assert manifest["kind"] == "background" and manifest["scene"]["name"] == "empty"
    mask = cv2.imread(str(directory / "ground_truth/masks/000/r1c2.png"), cv2.IMREAD_UNCHANGED)
    assert mask.shape == (120, 160) and not mask.any()
    shown = last_json(rig("captures", "show", result["capture_id"], "--verify", "--json", cwd=tmp_path))
    assert shown["problems"] == [] and shown["kind"] == "background" and shown["scene"] == "empty"
    (row,) = last_json(rig("captures", "list", "--json", cwd=tmp_path))["captures"]
    assert row["capture_id"] == result["capture_id"] and row["kind"] == "background" and row["complete"] == 1
    listing = rig("captures", "list", cwd=tmp_path).stdout
    assert f"{result['capture_id']}     bg  background" in listing
    for args, text in (
        (("--subject", "3"), "takes no --subject"),
        (("--sim-scene", "sphere"), "would put something on the table"),
    ):
        process = rig("capture", "--background", *args, "--rig", str(small_rig), cwd=tmp_path, check=False)
        assert process.returncode == 1 and text in process.stderr and "Traceback" not in process.stderr


@pytest.mark.parametrize("subject", ["0", "-3", "abc", "1.5", ""])
def test_subject_must_be_a_positive_integer(tmp_path: Path, small_rig: Path, subject: str) -> None:
    process = rig("capture", "--subject", subject, "--rig", str(small_rig), "--json", cwd=tmp_path, check=False)
    assert process.returncode == 1
    assert "positive integer" in process.stderr and "Traceback" not in process.stderr
    assert last_json(process)["ok"] is False
    assert not (tmp_path / "rig-data" / "subjects").exists()


@pytest.mark.parametrize(
    ("toml", "expected"),
    [
        ("[rig]\nbackend = 'webcam'\n", ["rig.backend", "webcam", "sim, v4l2, oak"]),
        ("[sim]\nnoise_sigma = 'loud'\n", ["sim.noise_sigma", "loud"]),
        ("[rig]\nbackend = 'v4l2'\n", ["v4l2", "no device or serial"]),
    ],
)
def test_bad_rig_config_names_the_key_and_the_file(tmp_path: Path, clean_env, toml: str, expected: list) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(toml)
    process = rig("capture", "--subject", "1", "--rig", str(path), cwd=tmp_path, check=False)
    assert process.returncode == 1 and "Traceback" not in process.stderr
    assert str(path) in process.stderr
    for text in expected:
        assert text in process.stderr


def test_bad_sweep_spec_and_scene(tmp_path: Path, small_rig: Path) -> None:
    process = rig("capture", "-s", "1", "--rig", str(small_rig), "--sweep", "0:360", cwd=tmp_path, check=False)
    assert process.returncode == 1 and "START:STOP:STEP" in process.stderr
    process = rig("capture", "-s", "1", "--rig", str(small_rig), "--sim-scene", "teapot", cwd=tmp_path, check=False)
    assert process.returncode == 1 and "teapot" in process.stderr and "sphere" in process.stderr


def test_unwritable_data_root(tmp_path: Path, small_rig: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    for data in (blocker, blocker / "below"):
        process = rig("capture", "-s", "1", "--rig", str(small_rig), "--data", str(data), cwd=tmp_path, check=False)
        assert process.returncode == 1 and "Traceback" not in process.stderr
        assert str(blocker) in process.stderr


def test_full_disk_fault_fails_with_a_clear_error_and_keeps_the_capture_incomplete(
    tmp_path: Path, small_rig: Path
) -> None:
    full = tmp_path / "full.toml"
    full.write_text(SMALL_RIG + "[sim.faults]\ndisk_full_after_mb = 0.05\n")
    process = rig("capture", "-s", "2", "--rig", str(full), "--json", cwd=tmp_path, check=False)
    assert process.returncode == 1 and "full" in process.stderr
    manifest = json.loads((Path(last_json(process)["capture_dir"]) / "manifest.json").read_text())
    assert manifest["complete"] is False
    assert rig("capture", "-s", "2", "--rig", str(small_rig), cwd=tmp_path).returncode == 0


def test_ctrl_c_mid_capture_leaves_it_incomplete_and_the_next_capture_works(tmp_path: Path, small_rig: Path) -> None:
    slow = tmp_path / "slow.toml"
    slow.write_text(SMALL_RIG + "[sim.timing]\ndegrees_per_s = 40.0\n")
    process = subprocess.Popen(
        [sys.executable, "-m", "rigctl", "capture", "-s", "5", "--rig", str(slow), "--sweep", "0:360:30", "--json"],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    captures = tmp_path / "rig-data" / "subjects" / "0005" / "captures"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not list(captures.glob("*/frames/000/*.png")):
        time.sleep(0.05)
    assert list(captures.glob("*/frames/000/*.png")), "the capture never started"
    process.send_signal(signal.SIGINT)
    stdout, stderr = process.communicate(timeout=60)
    assert process.returncode == 130, stderr
    assert "interrupted" in stderr and "Traceback" not in stderr
    (directory,) = captures.iterdir()
    manifest = json.loads((directory / "manifest.json").read_text())
    assert manifest["complete"] is False and manifest["status"] == "aborted"
    assert json.loads(stdout.strip().splitlines()[-1])["ok"] is False
    done = last_json(rig("capture", "-s", "5", "--rig", str(small_rig), "--json", cwd=tmp_path))
    assert json.loads((Path(done["capture_dir"]) / "manifest.json").read_text())["complete"] is True
    listed = last_json(rig("captures", "list", "--subject", "5", "--json", cwd=tmp_path))
    assert sorted(c["status"] for c in listed["captures"]) == ["aborted", "complete"]


def test_probe_lists_the_configured_devices(tmp_path: Path, clean_env) -> None:
    result = last_json(rig("probe", "--json", cwd=tmp_path))
    assert result["backend"] == "sim" and len(result["cameras"]) == 48
    assert result["cameras"]["r5c7"]["width"] == 640 and result["turntable"]["homed"] is False


def test_mesh_file_scene_from_real_data(tmp_path: Path, small_rig: Path, shared: Path) -> None:
    """A real proxy mesh (the lumigraph-cube's, COLMAP units) scaled to 15 cm and captured as --sim-scene FILE."""
    import trimesh

    mesh = trimesh.load(shared / "data/lumigraph-cube/proxy.obj", force="mesh", process=False)
    unscaled = tmp_path / "cube-colmap-units.ply"
    mesh.export(unscaled)
    process = rig(
        "capture", "-s", "3", "--rig", str(small_rig), "--sim-scene", str(unscaled), cwd=tmp_path, check=False
    )
    assert process.returncode == 1 and "metres" in process.stderr
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    mesh.apply_scale(0.15 / mesh.extents.max())
    scaled = tmp_path / "cube.ply"
    mesh.export(scaled)
    args = ("capture", "-s", "3", "--rig", str(small_rig), "--sim-scene", str(scaled), "--json")
    directory = Path(last_json(rig(*args, cwd=tmp_path))["capture_dir"])
    mask = cv2.imread(str(directory / "ground_truth/masks/000/r0c0.png"), cv2.IMREAD_UNCHANGED) > 0
    assert 0.02 < mask.mean() < 0.8
    assert json.loads((directory / "manifest.json").read_text())["scene"]["name"] == "cube"


def test_environment_defaults_for_data_root_and_config(tmp_path: Path, small_rig: Path) -> None:
    env = {**os.environ, "RIG_DATA": str(tmp_path / "elsewhere"), "RIG_CONFIG": str(small_rig)}
    result = last_json(rig("capture", "-s", "4", "--json", cwd=tmp_path, env=env))
    assert Path(result["capture_dir"]).is_relative_to(tmp_path / "elsewhere")
    assert result["frames"] == 6


def test_killed_capture_stays_visibly_incomplete(tmp_path: Path, small_rig: Path) -> None:
    """kill -9 gives the process no chance to clean up: the first manifest (complete: false) must be what remains."""
    slow = tmp_path / "slow.toml"
    slow.write_text(SMALL_RIG + "[sim.timing]\ndegrees_per_s = 40.0\n")
    process = subprocess.Popen(
        [sys.executable, "-m", "rigctl", "capture", "-s", "6", "--rig", str(slow), "--sweep", "0:360:30"],
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    captures = tmp_path / "rig-data" / "subjects" / "0006" / "captures"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not list(captures.glob("*/frames/000/*.png")):
        time.sleep(0.05)
    process.kill()
    process.wait(timeout=30)
    (directory,) = captures.iterdir()
    manifest = json.loads((directory / "manifest.json").read_text())
    assert manifest["complete"] is False and manifest["status"] == "in_progress"
    for path in directory.rglob("*.png"):  # every file with a final name is whole (written, then renamed)
        assert cv2.imread(str(path), cv2.IMREAD_UNCHANGED) is not None, path
    shown = last_json(rig("captures", "show", str(directory), "--json", cwd=tmp_path))
    assert shown["complete"] is False
    assert rig("capture", "-s", "6", "--rig", str(small_rig), cwd=tmp_path).returncode == 0


def test_export_a_sweep_to_colmap_and_nerfstudio(tmp_path: Path, small_rig: Path) -> None:
    import pycolmap

    args = ("capture", "-s", "8", "--rig", str(small_rig), "--sweep", "0:60:30", "--sim-scene", "sphere", "--json")
    directory = last_json(rig(*args, cwd=tmp_path))["capture_dir"]
    colmap = last_json(rig("export", "colmap", directory, "--out", str(tmp_path / "colmap"), "--json", cwd=tmp_path))
    assert colmap["ok"] and colmap["world"] == "table"
    model = pycolmap.Reconstruction(str(tmp_path / "colmap"))
    assert len(model.cameras) == 6 and len(model.images) == 12
    ns = last_json(rig("export", "nerfstudio", directory, "--out", str(tmp_path / "ns"), "--json", cwd=tmp_path))
    transforms = json.loads((tmp_path / "ns" / "transforms.json").read_text())
    assert ns["ok"] and len(transforms["frames"]) == 12
    again = rig("export", "colmap", directory, "--out", str(tmp_path / "colmap"), cwd=tmp_path, check=False)
    assert again.returncode == 1 and "Traceback" not in again.stderr  # never written over
    unknown = rig("export", "ply", directory, "--out", str(tmp_path / "x"), cwd=tmp_path, check=False)
    assert unknown.returncode == 1 and "colmap" in unknown.stderr


def test_calibrate_capture_and_solve_on_the_sim(tmp_path: Path, clean_env) -> None:
    config = tmp_path / "cal.toml"
    config.write_text(SMALL_RIG.replace("width = 160", "width = 320").replace("height = 120", "height = 240"))
    args = ("calibrate", "capture", "--rig", str(config), "--poses", "10", "--sweep", "-45:60:15", "--json")
    capture = last_json(rig(*args, cwd=tmp_path))
    directory = Path(capture["capture_dir"])
    assert directory.parent == tmp_path / "rig-data" / "calibration-captures" and capture["framesets"] == 10 + 7
    scene = json.loads((directory / "ground_truth/scene.json").read_text())
    poses = [np.array(f["T_table_scene"]) for f in scene["framesets"].values()]
    assert not np.allclose(poses[1], poses[2])  # the holder moved the board between framesets
    solved = last_json(rig("calibrate", "solve", str(directory), "--json", cwd=tmp_path))
    assert solved["images_with_board"] >= 0.9 * solved["images"]
    # Sim renders at 320x240: corners good to ~0.1 px, so the joint RMS stays well under 0.3 px.
    assert solved["rms_px"] < 0.3
    truth = solved["vs_ground_truth"]
    # Every error against the sim's true cameras is within 4 of the solver's own standard deviations ...
    assert truth["worst_error_in_sigmas"] < 4, truth
    # ... and ten poses at 320x240 already pin the focal lengths to well under 1 % and the table axis to < 0.5 deg.
    assert truth["max_focal_error_percent"] < 1.0, truth
    assert truth["turntable_axis_error_deg"] < 0.5 and truth["turntable_axis_offset_mm"] < 5, truth
    calibration = json.loads((Path(solved["calibration_dir"]) / "calibration.json").read_text())
    assert set(calibration["cameras"]) == {f"r{r}c{c}" for r in range(2) for c in range(3)}
    assert {"image_size", "K", "dist", "R_cam_rig", "t_cam_rig"} <= set(calibration["cameras"]["r0c0"])
    wrong = tmp_path / "wrong-board.json"
    wrong.write_text(
        json.dumps({"squares_x": 5, "squares_y": 4, "square_m": 0.05, "marker_m": 0.04, "dictionary": "5x5_1000"})
    )
    failed = rig("calibrate", "solve", str(directory), "--board", str(wrong), cwd=tmp_path, check=False)
    assert failed.returncode == 1 and "board spec" in failed.stderr and "Traceback" not in failed.stderr


def test_calibrate_solve_from_an_image_folder_of_real_data(tmp_path: Path, clean_env, shared: Path) -> None:
    """Any rig's images as DIR/<camera>/<frame>.png: the real 4-webcam caliscope recording, every 4th frame."""
    import csv

    extrinsic = shared / "data/caliscope-4cam-charuco/calibration/extrinsic"
    rows = list(csv.DictReader((extrinsic / "timestamps.csv").open()))
    images = tmp_path / "images"
    for camera in range(4):
        syncs = [int(r["sync_index"]) for r in rows if r["cam_id"] == str(camera)]
        video = cv2.VideoCapture(str(extrinsic / f"cam_{camera}.mp4"))
        if not video.isOpened():
            pytest.skip("this OpenCV build cannot decode the mp4 recording")
        (images / f"cam_{camera}").mkdir(parents=True)
        for sync in syncs:
            ok, frame = video.read()
            if ok and sync % 4 == 0:
                cv2.imwrite(str(images / f"cam_{camera}" / f"{sync}.png"), frame)
    board = tmp_path / "board.json"
    board.write_text(
        json.dumps(
            {
                "squares_x": 4,
                "squares_y": 5,
                "square_m": 0.054,
                "marker_m": 0.0405,
                "dictionary": "4x4_1000",
                "inverted": True,
            }
        )
    )
    missing = rig("calibrate", "solve", "--images", str(images), cwd=tmp_path, check=False)
    assert missing.returncode == 1 and "--board" in missing.stderr
    solved = last_json(
        rig("calibrate", "solve", "--images", str(images), "--board", str(board), "--json", cwd=tmp_path)
    )
    assert solved["cameras"] == 4 and solved["images_with_board"] >= 0.8 * solved["images"]
    assert solved["rms_px"] < 1.5  # measured 0.91 px here (the 0.5 px target is not met yet)
    calibration = json.loads((Path(solved["calibration_dir"]) / "calibration.json").read_text())
    assert set(calibration["cameras"]) == {"cam_0", "cam_1", "cam_2", "cam_3"}
    assert (Path(solved["calibration_dir"]) / "report.html").is_file()


def test_the_report_names_a_camera_on_a_loose_mount(tmp_path: Path, clean_env) -> None:
    """A planted sim fault (r0c2 turns a little at every exposure) shows as the outlier camera in the report."""
    config = tmp_path / "loose.toml"
    config.write_text(
        SMALL_RIG.replace("width = 160", "width = 640").replace("height = 120", "height = 480")
        + "[sim.faults]\nloose = ['r0c2']\nloose_deg = 0.1\n"
    )
    capture = last_json(rig("calibrate", "capture", "--rig", str(config), "--poses", "8", "--json", cwd=tmp_path))
    solved = last_json(rig("calibrate", "solve", capture["capture_dir"], "--json", cwd=tmp_path))
    html = Path(solved["report"]).read_text()
    problems = html.split('id="problems"', 1)[1].split("<h2>", 2)[1]  # the Problems section only
    assert "r0c2" in problems
    assert not any(f"r{r}c{c}" in problems for r in range(2) for c in range(3) if (r, c) != (0, 2))
    calibration = json.loads((Path(solved["calibration_dir"]) / "calibration.json").read_text())
    rms = calibration["per_camera_rms_px"]
    assert rms["r0c2"] > 2 * np.median(list(rms.values()))
