"""`rig calibrate capture --guided` on the sim: a scripted operator moves the sim's board holder between framesets,
input is fed non-interactively, and the live coverage is checked against the sim's ground truth."""

from __future__ import annotations

import io
import json
import subprocess
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from rich.console import Console

from calibrate.coverage import GRID_COLUMNS, GRID_ROWS, Coverage, CoverageTargets, grid_cells
from calibrate.detect import detect_board
from calibrate.initialize import MIN_CORNERS_PER_VIEW
from rig.boards import CALIBRATION_BOARD, BoardSpec
from rig.geometry.camera import CameraModel
from rig.geometry.transforms import Transform
from rigctl.commands.calibrate import run_guided_calibration_capture
from sim.board import T_table_board_default
from tests.rig_command import run_rig

RIG = """
[rig]
name = "guided-test"
rows = 2
cols = 3
[cameras]
width = 320
height = 240
[sim]
column_spacing_m = 0.12
row_spacing_m = 0.12
"""
SPEC = BoardSpec(**CALIBRATION_BOARD)
TARGETS = CoverageTargets(views=5, corners_per_cell=2, tilted_views=2, tilt_deg=20.0)


@pytest.fixture
def rig_file(tmp_path: Path) -> Path:
    path = tmp_path / "rig.toml"
    path.write_text(RIG)
    return path


def true_pixels(capture_dir: Path, view: str, frameset: int) -> np.ndarray:
    """(M, 2) the sim's exact pixels of every board corner (by id) in `view` at `frameset`."""
    return _truth(capture_dir)[(view, frameset)][0]


def true_views(capture_dir: Path) -> dict[tuple[str, int], tuple[np.ndarray, float]]:
    """Per (view, frameset): the sim's exact pixels of the board corners that face the camera and fall inside its
    image, and the true tilt of the board from face-on (deg)."""
    return {key: (pixels[inside], tilt) for key, (pixels, tilt, inside) in _truth(capture_dir).items()}


def _truth(capture_dir: Path) -> dict[tuple[str, int], tuple[np.ndarray, float, np.ndarray]]:
    """Per (view, frameset): the exact pixels of all corners, the true tilt (deg) and which corners are visible."""
    truth = json.loads((capture_dir / "ground_truth" / "scene.json").read_text())
    cameras = json.loads((capture_dir / "ground_truth" / "cameras.json").read_text())["cameras"]
    corners = SPEC.chessboard_corners()
    out = {}
    for name, frameset in truth["framesets"].items():
        T_rig_board = (
            Transform.from_matrix(np.array(frameset["T_rig_table"]))
            @ Transform.from_matrix(np.array(frameset["T_table_scene"]))
            @ T_table_board_default(SPEC)
        )
        for view, entry in cameras.items():
            camera = CameraModel.from_json(entry)
            R_cam_board = camera.T_cam_rig.R @ T_rig_board.R
            pixels, z = camera.project(T_rig_board.apply(corners))
            w, h = camera.image_size
            inside = (z > 0) & (pixels[:, 0] >= 0) & (pixels[:, 0] <= w - 1) & (pixels[:, 1] >= 0)
            inside &= (pixels[:, 1] <= h - 1) & (R_cam_board[2, 2] > 0)  # board z (into it) points away: faces us
            tilt = float(np.degrees(np.arccos(min(abs(R_cam_board[2, 2]), 1.0))))
            out[(view, int(name))] = (pixels, tilt, inside)
    return out


def test_scripted_operator_reaches_the_targets_and_coverage_matches_the_truth(rig_file: Path, tmp_path: Path) -> None:
    moves: list[int] = []

    def operator(devices, attempt: int) -> None:  # the person holding the board, one pose per frameset
        pose = 1 + attempt % 63
        devices.extras["board"].set(pose).wait(5)
        moves.append(pose)

    screen = io.StringIO()
    result = run_guided_calibration_capture(
        tmp_path / "data",
        rig_file,
        None,
        targets=TARGETS,
        commands=io.StringIO("\n" * 40 + "q\n"),
        operator=operator,
        console=Console(file=screen, width=120),
        sigma_targets=None,  # the coverage targets alone end it (the planner's test is below)
    )
    assert result["ended"] == "targets met" and result["targets_met"] and result["complete"]
    assert result["cameras_short"] == {}
    n = result["framesets"]
    assert 5 <= n == len(moves) < 40  # stopped by the targets, long before the input ran out
    directory = Path(result["capture_dir"])
    assert directory.parent == tmp_path / "data" / "calibration-captures"
    manifest = json.loads((directory / "manifest.json").read_text())
    assert manifest["complete"] and manifest["status"] == "complete" and manifest["kind"] == "calibration"
    assert [f["index"] for f in manifest["framesets"]] == list(range(n))
    assert all(len(f["views"]) == 6 for f in manifest["framesets"])
    guided = manifest["guided"]
    assert guided["ended"] == "targets met" and guided["targets"]["views"] == TARGETS.views
    scene = json.loads((directory / "ground_truth" / "scene.json").read_text())
    assert [f["settings"]["board"] for f in scene["framesets"].values()] == moves  # the poses the operator chose

    truth = true_views(directory)
    for view, recorded in guided["cameras"].items():
        # A view counts when the detector found >= 6 corners: never where the truth has fewer, always where the
        # whole board was in view.
        possible = {k for k in range(n) if len(truth[(view, k)][0]) >= MIN_CORNERS_PER_VIEW}
        certain = {k for k in range(n) if len(truth[(view, k)][0]) == len(SPEC.chessboard_corners())}
        assert certain <= set(recorded["framesets"]) <= possible, view
        assert recorded["views"] == len(recorded["framesets"])
        # The corners the loop counted are where the sim put them, and the cells are theirs (at 320x240 the detector
        # finds about 60 % of the visible corners of a tilted 35 mm board, so the truth's cells hold more).
        cells = np.zeros((GRID_ROWS, GRID_COLUMNS), dtype=int)
        for k in recorded["framesets"]:
            found = detect_board(cv2.imread(str(directory / manifest["framesets"][k]["views"][view]["path"])), SPEC)
            exact = true_pixels(directory, view, k)[found.ids]
            error = np.linalg.norm(found.corners - exact, axis=1)  # a wrong id would be off by a square, ~20 px
            assert error.max() < 2.0 and np.median(error) < 0.3, (view, k, error)
            cells += grid_cells(exact, (320, 240))
            assert (grid_cells(truth[(view, k)][0], (320, 240)) >= grid_cells(exact, (320, 240))).all()
        assert np.abs(np.array(recorded["cells"]) - cells).max() <= 1, (view, recorded["cells"], cells)
        true_tilts = [truth[(view, k)][1] for k in recorded["framesets"]]
        # The live tilt uses the nominal lens (the sim's 28 deg, focal jitter 1 %, k1 -0.06): within 3 deg.
        np.testing.assert_allclose(recorded["tilts_deg"], true_tilts, atol=3.0, err_msg=view)

    # The loop stopped at the first frameset that met the targets: without the last one they are not met.
    coverage = Coverage(
        list(guided["cameras"]),
        {v: (320, 240) for v in guided["cameras"]},
        SPEC.chessboard_corners(),
        320 / 2 / np.tan(np.radians(28.0) / 2),
        TARGETS,
    )
    for k in range(n):
        assert not coverage.complete, k
        images = {v: cv2.imread(str(directory / e["path"])) for v, e in manifest["framesets"][k]["views"].items()}
        coverage.add_frameset({v: detect_board(image, SPEC) for v, image in images.items()})
    assert coverage.complete
    assert (
        f"frameset {n - 1} kept" in screen.getvalue() and "every camera meets the coverage targets" in screen.getvalue()
    )
    assert "still need the board" in screen.getvalue()  # earlier framesets listed what was missing


def test_interval_mode_takes_framesets_until_the_operator_quits(rig_file: Path, tmp_path: Path) -> None:
    def slow_operator_input():
        time.sleep(1.5)
        yield "q\n"

    result = run_guided_calibration_capture(
        tmp_path / "data",
        rig_file,
        None,
        interval_s=0.2,
        commands=slow_operator_input(),
        console=Console(file=io.StringIO()),
    )
    assert result["ended"] == "operator" and result["framesets"] >= 1 and result["complete"]
    assert not result["targets_met"] and result["cameras_short"]


def rig_cli(*args: str, stdin: str, cwd: Path) -> subprocess.CompletedProcess:
    return run_rig(*args, cwd=cwd, check=False, timeout=120, stdin=stdin)


def test_cli_quit_early_is_complete_with_the_short_cameras_named(rig_file: Path, tmp_path: Path, clean_env) -> None:
    done = rig_cli("calibrate", "capture", "--guided", "--rig", str(rig_file), "--json", stdin="\n\nq\n", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["complete"] and result["framesets"] == 2 and result["ended"] == "operator"
    assert not result["targets_met"] and set(result["cameras_short"]) == {
        f"r{r}c{c}" for r in (0, 1) for c in (0, 1, 2)
    }
    assert "needs the board" in done.stderr and "more views" in done.stderr  # the live feedback went to stderr
    manifest = json.loads((Path(result["capture_dir"]) / "manifest.json").read_text())
    assert manifest["complete"] and manifest["guided"]["targets_met"] is False


def test_cli_input_ending_leaves_the_capture_visibly_incomplete(rig_file: Path, tmp_path: Path, clean_env) -> None:
    cut = rig_cli("calibrate", "capture", "--guided", "--rig", str(rig_file), "--json", stdin="\n", cwd=tmp_path)
    assert cut.returncode == 130 and "Traceback" not in cut.stderr
    result = json.loads(cut.stdout.strip().splitlines()[-1])
    assert result["ok"] is False and "complete: false" in result["error"]
    capture_dir = next((tmp_path / "rig-data" / "calibration-captures").iterdir())
    manifest = json.loads((capture_dir / "manifest.json").read_text())
    assert manifest["complete"] is False and manifest["status"] == "aborted"
    assert len(manifest["framesets"]) == 1 and (capture_dir / "frames" / "000" / "r0c0.png").is_file()
    wrong = rig_cli("calibrate", "capture", "--rig", str(rig_file), "--interval", "2", stdin="", cwd=tmp_path)
    assert wrong.returncode == 1 and "--guided" in wrong.stderr


def test_an_operator_who_follows_the_planner_meets_the_sigma_targets_sooner(rig_file: Path, tmp_path: Path) -> None:
    """The planner suggests where to hold the board after each frameset (on the terminal, and to on_suggestion); a
    scripted operator who puts the sim's board there ends the capture when every camera meets the sigma targets,
    in fewer framesets than the fixed poses of the scripted operator above need for the same targets."""
    from calibrate.planning import Candidate, SigmaTargets
    from rig.config import load_config
    from sim.array import build_array

    targets = SigmaTargets(focal_rel=0.006, principal_point_px=3.0, rotation_deg=0.25, position_mm=2.0)
    config = load_config(rig_file)
    T_rig_table0 = build_array(config).T_rig_table(0.0)
    T_table_board = T_table_board_default(SPEC)
    suggestions: list[Candidate] = []

    def operator(devices, attempt: int) -> None:  # holds the board where the planner said, after the first view
        holder = devices.extras["board"]
        if suggestions:
            T = T_rig_table0.inverse() @ suggestions[-1].T_rig_board @ T_table_board.inverse()
            holder.poses.append(T)
            holder.set(len(holder.poses) - 1).wait(5)
        else:
            holder.set(0).wait(5)

    def guided(data: Path, operator, lines: int, console: Console, **options) -> dict:
        return run_guided_calibration_capture(
            data,
            rig_file,
            None,
            targets=CoverageTargets(views=3, corners_per_cell=1, tilted_views=1, tilt_deg=15.0),
            commands=io.StringIO("\n" * lines + "q\n"),
            operator=operator,
            console=console,
            sigma_targets=targets,
            **options,
        )

    screen = io.StringIO()
    result = guided(tmp_path / "data", operator, 40, Console(file=screen, width=160), on_suggestion=suggestions.append)
    assert result["ended"] == "targets met" and result["sigma_targets_met"] and result["worst_sigma_ratio"] <= 1.0
    followed = result["framesets"]
    assert (
        "next: hold the board's centre" in screen.getvalue() and "every camera meets the σ targets" in screen.getvalue()
    )
    plan = json.loads((Path(result["capture_dir"]) / "manifest.json").read_text())["guided"]["plan"]
    assert plan["targets_met"] and len(plan["suggested"]) == len(suggestions) == followed - 1

    # The same targets with the fixed poses 1, 2, 3, ... of the operator above, through the same loop (measured:
    # 9 framesets followed against 11 fixed with the saddle fit's corners; 13 against 16 with OpenCV's).
    def fixed_operator(devices, attempt: int) -> None:
        devices.extras["board"].set(1 + attempt % 63).wait(5)

    fixed = guided(tmp_path / "fixed", fixed_operator, 60, Console(file=io.StringIO()))
    assert fixed["ended"] == "targets met" and followed < fixed["framesets"], (followed, fixed["framesets"])
    print(f"followed: {followed} framesets; fixed poses: {fixed['framesets']}")
