"""Coverage bookkeeping of the guided calibration capture, against exact projections of known board poses."""

from __future__ import annotations

import numpy as np
import pytest

from calibrate.coverage import (
    GRID_COLUMNS,
    GRID_ROWS,
    LEFT_RIGHT,
    UP_DOWN,
    Coverage,
    CoverageTargets,
    board_tilt,
    cell_name,
    grid_cells,
)
from calibrate.detect import BoardDetection
from rig.boards import BoardSpec
from rig.geometry.camera import CameraModel
from rig.geometry.transforms import Transform, rotation_from_rvec

SIZE = (640, 480)
FOCAL = 600.0
SPEC = BoardSpec(squares_x=9, squares_y=6, square_m=0.035, marker_m=0.026)
BOARD = SPEC.chessboard_corners()


def camera(focal: float = FOCAL) -> CameraModel:
    K = np.array([[focal, 0, 319.5], [0, focal, 239.5], [0, 0, 1]])
    return CameraModel(SIZE, K, np.zeros(5), Transform.identity())


def board_at(centre_px: tuple[float, float], distance_m: float, rvec: tuple[float, float, float]) -> Transform:
    """T_cam_board with the board centre on the ray through `centre_px` at `distance_m`, turned by `rvec`."""
    direction = np.array([(centre_px[0] - 319.5) / FOCAL, (centre_px[1] - 239.5) / FOCAL, 1.0])
    R = rotation_from_rvec(np.array(rvec))
    return Transform(R, direction * distance_m - R @ BOARD.mean(axis=0))


def detection(T_cam_board: Transform, cam: CameraModel | None = None) -> BoardDetection:
    """What a perfect detector reports: the corners that project inside the image."""
    pixels, z = (cam or camera()).project(T_cam_board.apply(BOARD))
    inside = (z > 0) & (pixels[:, 0] >= 0) & (pixels[:, 0] <= SIZE[0] - 1) & (pixels[:, 1] >= 0)
    inside &= pixels[:, 1] <= SIZE[1] - 1
    ids = np.nonzero(inside)[0].astype(np.int32)
    return BoardDetection(ids, pixels[ids], 20, False, SIZE)


def cells_by_loops(pixels: np.ndarray) -> np.ndarray:
    """The grid counts, computed the slow obvious way (cell edges at multiples of width/4, height/3 - 0.5)."""
    counts = np.zeros((GRID_ROWS, GRID_COLUMNS), dtype=int)
    x_edges = [k * SIZE[0] / GRID_COLUMNS - 0.5 for k in range(GRID_COLUMNS + 1)]
    y_edges = [k * SIZE[1] / GRID_ROWS - 0.5 for k in range(GRID_ROWS + 1)]
    for x, y in pixels:
        for r in range(GRID_ROWS):
            for c in range(GRID_COLUMNS):
                if x_edges[c] <= x < x_edges[c + 1] and y_edges[r] <= y < y_edges[r + 1]:
                    counts[r, c] += 1
    return counts


def test_grid_cells_count_pixels_per_cell_and_ignore_outside() -> None:
    rng = np.random.default_rng(0)
    pixels = rng.uniform([-20, -20], [660, 500], (500, 2))
    np.testing.assert_array_equal(grid_cells(pixels, SIZE), cells_by_loops(pixels))
    assert grid_cells(pixels, SIZE).sum() < 500  # the ones outside the image are not counted
    assert grid_cells(np.array([[0.0, 0.0], [639.0, 479.0]]), SIZE)[[0, -1], [0, -1]].tolist() == [1, 1]


def test_cell_names() -> None:
    assert cell_name(2, 0) == "lower-left corner"
    assert cell_name(0, 3) == "upper-right corner"
    assert cell_name(1, 0) == "middle-left"
    assert cell_name(0, 1) == "upper centre-left"
    assert cell_name(2, 2) == "lower centre-right"


@pytest.mark.parametrize(
    ("rvec", "tilt", "direction"),
    [((0.0, 0.0, 0.0), 0.0, None), ((0.0, 0.45, 0.0), 25.8, LEFT_RIGHT), ((0.6, 0.0, 0.1), 34.4, UP_DOWN)],
)
def test_board_tilt_against_the_true_pose(rvec, tilt, direction) -> None:
    T = board_at((330, 250), 0.6, rvec)
    true_tilt = np.degrees(np.arccos(abs(T.R[2, 2])))
    assert true_tilt == pytest.approx(tilt, abs=0.1)
    found = detection(T)
    estimate, axis = board_tilt(BOARD[found.ids], found.corners, FOCAL, SIZE)
    assert estimate == pytest.approx(true_tilt, abs=0.2)  # exact corners, exact focal
    if direction is not None:
        assert axis == direction
    # The live guide knows the lens only nominally: 25 % off in focal length still gives the tilt within 4 deg.
    wrong, _ = board_tilt(BOARD[found.ids], found.corners, FOCAL * 1.25, SIZE)
    assert abs(wrong - true_tilt) < 4.0


def test_coverage_bookkeeping_and_hints_follow_the_true_projections() -> None:
    targets = CoverageTargets(views=4, corners_per_cell=3, tilted_views=2, tilt_deg=20.0)
    coverage = Coverage(["r0c0", "r0c1"], {"r0c0": SIZE, "r0c1": SIZE}, BOARD, FOCAL, targets)
    # r0c0 sees the board face-on in the upper half, then tilted left/right on the right; r0c1 never sees it.
    poses = [board_at((200, 120), 0.9, (0, 0, 0)), board_at((440, 120), 0.9, (0, 0, 0.1))]
    poses += [board_at((470, 300), 0.8, (0, 0.5, 0)), board_at((320, 240), 0.8, (0, 0.45, 0))]
    truth = np.zeros((GRID_ROWS, GRID_COLUMNS), dtype=int)
    for k, pose in enumerate(poses):
        found = detection(pose)
        truth += cells_by_loops(found.corners)
        nothing = BoardDetection(np.zeros(0, np.int32), np.zeros((0, 2)), 0, False, SIZE)
        assert coverage.add_frameset({"r0c0": found, "r0c1": nothing}) == ["r0c0"]
        assert coverage.framesets == k + 1
    r0c0 = coverage.cameras["r0c0"]
    assert r0c0.views == 4 and r0c0.framesets == [0, 1, 2, 3]
    np.testing.assert_array_equal(r0c0.cells, truth)
    true_tilts = [np.degrees(np.arccos(abs(pose.R[2, 2]))) for pose in poses]
    np.testing.assert_allclose([t[0] for t in r0c0.tilts], true_tilts, atol=0.2)
    needs = coverage.needs()
    assert set(needs) == {"r0c0", "r0c1"}
    # The lower-left of r0c0's image was never reached, and it saw no up/down tilt.
    missing = [cell_name(r, c) for r in range(GRID_ROWS) for c in range(GRID_COLUMNS) if truth[r, c] < 3]
    assert "lower-left corner" in missing and len(missing) <= 3
    assert needs["r0c0"][0] == "needs the board in the " + ", ".join(missing)
    assert f"tilt the board {UP_DOWN} too" in needs["r0c0"]
    assert "4 more views" in needs["r0c1"] and any("tilt the board" in h for h in needs["r0c1"])
    assert not coverage.complete
    # A frameset that shows the board with too few corners (a sliver at the edge) counts for nobody.
    sliver = detection(board_at((720, 240), 0.9, (0, 0, 0)))
    assert 0 < len(sliver) < 6
    assert coverage.add_frameset({"r0c0": sliver}) == [] and coverage.framesets == 4
    document = coverage.to_json()
    assert document["cameras"]["r0c0"]["views"] == 4 and document["targets_met"] is False
    assert document["cameras"]["r0c0"]["cells"] == truth.tolist()


def test_coverage_is_complete_exactly_when_every_target_is_met() -> None:
    targets = CoverageTargets(views=3, corners_per_cell=2, tilted_views=2, tilt_deg=20.0)
    coverage = Coverage(["r0c0"], {"r0c0": SIZE}, BOARD, FOCAL, targets)
    # Close, tilted boards in the four quadrants cover every cell and tilt both ways.
    plan = [
        ((160, 120), (0.0, 0.5, 0.0)),
        ((480, 120), (0.5, 0.0, 0.0)),
        ((160, 360), (0.0, -0.5, 0.0)),
        ((480, 360), (-0.5, 0.0, 0.0)),
        ((320, 240), (0.0, 0.0, 0.0)),
    ]
    history = []
    for centre, rvec in plan:
        coverage.add_frameset({"r0c0": detection(board_at(centre, 0.35, rvec))})
        history.append(coverage.complete)
        if coverage.complete:
            break
    camera = coverage.cameras["r0c0"]
    assert history[-1] and not any(history[:-1])
    assert (camera.cells >= 2).all() and camera.views >= 3
    assert {d for _, d in camera.tilted(targets)} == {LEFT_RIGHT, UP_DOWN}
    assert coverage.needs() == {} and coverage.cell_map("r0c0") == ["████"] * 3
    histogram = coverage.tilt_histogram()
    assert sum(histogram.values()) == camera.views
