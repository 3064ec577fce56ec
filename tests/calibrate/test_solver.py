"""The joint bundle adjustment against synthetic ground truth (the sim array's exact cameras)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from calibrate.observations import BoardObservations
from calibrate.projection import project, rotations_from_rvecs
from calibrate.solver import calibrate_rig
from rig.boards import BoardSpec
from rig.errors import ConfigError
from rig.geometry.transforms import Transform, angle_between_rotations_rad, rotation_from_rvec
from sim.array import build_array
from sim.board_views import observe_board
from tests.conftest import small_config

NOISE_PX = 0.2


def synthetic_observations(
    config, poses: int, seed: int = 0, drop: float = 0.15, outliers: float = 0.0, tilt_deg: float = 35.0
):
    """Board corners seen by the true cameras from random board poses in front of the array, with noise."""
    rng = np.random.default_rng(seed)
    array = build_array(config)
    spec = BoardSpec(squares_x=10, squares_y=7, square_m=0.04, marker_m=0.03)
    board = spec.chessboard_corners()
    centre = board.mean(axis=0)
    views = [str(v) for v in array.cameras]
    cameras = [truth.camera for truth in array.cameras.values()]
    seen = []
    for f in range(poses):
        R = rotation_from_rvec(rng.normal(0, np.radians(tilt_deg) / 1.5, 3))
        position = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.15, 0.15), rng.uniform(0.7, 1.2)])
        T_rig_board = Transform(R, position - R @ centre)
        seen += [
            (c, f, ids, noisy) for c, ids, noisy in observe_board(cameras, T_rig_board, board, rng, NOISE_PX, drop)
        ]
    observations = BoardObservations.from_corners(
        tuple(views),
        tuple(f"{f:03d}" for f in range(poses)),
        {v: tuple(t.camera.image_size) for v, t in zip(views, array.cameras.values(), strict=True)},
        board,
        seen,
    )
    pixels = observations.pixel
    planted = rng.random(len(pixels)) < outliers
    pixels[planted] += rng.choice([-1, 1], (planted.sum(), 2)) * rng.uniform(3, 8, (planted.sum(), 2))
    return observations, array, planted


def test_projection_matches_opencv() -> None:
    import cv2

    rng = np.random.default_rng(3)
    points = rng.uniform([-0.3, -0.2, 0.8], [0.3, 0.2, 1.2], (100, 3))
    K = np.array([[900.0, 0, 330.0], [0, 905.0, 238.0], [0, 0, 1]])
    for dist in (
        [-0.2, 0.05, 1e-3, -2e-3, 0.01],
        [-0.2, 0.05, 1e-3, -2e-3, 0.01, 0.02, -0.01, 0.003],
        [-0.2, 0.05, 1e-3, -2e-3, 0.01, 0.02, -0.01, 0.003, 1e-3, -2e-4, 5e-4, 1e-4],
    ):
        expected, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), K, np.array(dist))
        ours = project(points, np.array([900.0, 905.0, 330.0, 238.0]), np.array(dist))
        np.testing.assert_allclose(ours, expected.reshape(-1, 2), atol=1e-8)
    R = rotations_from_rvecs(np.array([[0.1, -0.2, 0.3], [0.0, 0.0, 0.0]]))
    np.testing.assert_allclose(R[0], cv2.Rodrigues(np.array([0.1, -0.2, 0.3]))[0], atol=1e-12)
    np.testing.assert_allclose(R[1], np.eye(3))


def test_joint_solve_recovers_the_true_rig() -> None:
    config = small_config(rows=3, cols=4, width=640, height=480)
    observations, array, _ = synthetic_observations(config, poses=24)
    started = time.perf_counter()
    result = calibrate_rig(observations)
    elapsed = time.perf_counter() - started
    truth = {str(v): t.camera for v, t in array.cameras.items()}
    reference = truth[result.reference]
    # Noise floor of the RMS per corner: sigma * sqrt((2N - P) / N) for N corners, P unknowns.
    n = int(result.inlier.sum())
    unknowns = len(truth) * (4 + 5) + (len(truth) - 1) * 6 + len(observations.frames) * 6
    floor = NOISE_PX * np.sqrt((2 * n - unknowns) / n)
    assert abs(result.rms_px - floor) / floor < 0.05, (result.rms_px, floor)
    for view, camera in result.cameras.items():
        true = truth[view]
        # Errors stay within 4 standard deviations of the solver's own covariance (so that covariance is honest) ...
        std = result.intrinsic_std[view]
        errors = np.array(
            [
                camera.K[0, 0] - true.K[0, 0],
                camera.K[1, 1] - true.K[1, 1],
                camera.K[0, 2] - true.K[0, 2],
                camera.K[1, 2] - true.K[1, 2],
            ]
        )
        assert (np.abs(errors) < 4 * std[:4]).all(), (view, errors, std[:4])
        assert abs(camera.K[0, 0] / true.K[0, 0] - 1) < 4 * std[0] / true.K[0, 0] < 2e-3, view
        # Extrinsics relative to the reference camera (the estimated rig frame) against the truth's, within 4 sigma.
        T_true = true.T_cam_rig @ reference.T_cam_rig.inverse()
        pose_std = result.extrinsic_std[view]
        angle = angle_between_rotations_rad(camera.T_cam_rig.R, T_true.R)
        assert angle <= 4 * np.linalg.norm(pose_std[:3]) + 1e-9, (view, np.degrees(angle), pose_std[:3])
        assert np.linalg.norm(camera.T_cam_rig.t - T_true.t) <= 4 * np.linalg.norm(pose_std[3:]) + 1e-9, view
        assert np.degrees(angle) < 0.5 and np.linalg.norm(camera.T_cam_rig.t - T_true.t) < 5e-3, view
    assert (~result.inlier).sum() < 0.002 * len(result.inlier)  # Gaussian noise: almost nothing rejected
    assert elapsed < 60


def test_planted_outliers_are_rejected_and_do_not_bias_the_solve() -> None:
    config = small_config(rows=2, cols=3, width=640, height=480)
    observations, _, planted = synthetic_observations(config, poses=16, seed=1, outliers=0.01)
    result = calibrate_rig(observations)
    assert planted.sum() > 10
    rejected = ~result.inlier
    assert rejected[planted].mean() > 0.95  # the planted ones are found ...
    assert rejected[~planted].mean() < 0.005  # ... and little else
    assert result.rms_px < 1.5 * NOISE_PX * np.sqrt(2)


def test_disconnected_cameras_are_named() -> None:
    config = small_config(rows=1, cols=2, width=640, height=480)
    observations, _, _ = synthetic_observations(config, poses=12, seed=2)
    # Keep camera 0 only in even frames and camera 1 only in odd frames: they never share one.
    keep = ((observations.camera == 0) & (observations.frame % 2 == 0)) | (
        (observations.camera == 1) & (observations.frame % 2 == 1)
    )
    with pytest.raises(ConfigError, match=r"\{r0c0\}; \{r0c1\}"):
        calibrate_rig(observations.select(keep))


def test_camera_that_never_sees_the_board_is_named() -> None:
    config = small_config(rows=1, cols=2, width=640, height=480)
    observations, _, _ = synthetic_observations(config, poses=8, seed=3)
    with pytest.raises(ConfigError, match="r0c1 never sees the board"):
        calibrate_rig(observations.select(observations.camera == 0))


def test_fronto_parallel_poses_warn_about_focal_length() -> None:
    config = small_config(rows=1, cols=2, width=640, height=480, sim={"rotation_jitter_deg": 0.0, "converge": False})
    observations, _, _ = synthetic_observations(config, poses=8, seed=4, tilt_deg=0.5)
    result = calibrate_rig(observations)
    assert any("poorly conditioned" in w for w in result.warnings)


def test_turntable_axis_is_recovered_inside_the_adjustment() -> None:
    """A board standing on the table, seen at 7 commanded angles over a 90 deg arc, plus free poses."""
    observations, array, angles = turntable_observations()
    result = calibrate_rig(observations, turntable_deg={f"table{k}": a for k, a in enumerate(angles)})
    assert result.turntable is not None
    T_ref_rig = array.cameras[next(v for v in array.cameras if str(v) == result.reference)].camera.T_cam_rig
    axis_true = T_ref_rig.R @ np.array(array.turntable_json()["axis_rig"])
    point_true = T_ref_rig.apply(np.array(array.turntable_json()["point_rig"]))
    axis = np.array(result.turntable["axis_rig"])
    angle_error = np.degrees(np.arccos(np.clip(axis @ axis_true, -1, 1)))
    offset = np.array(result.turntable["point_rig"]) - point_true
    offset -= (offset @ axis_true) * axis_true  # distance between the two (nearly parallel) lines
    # Measured here (6 cameras, 7 angles over 90 deg, 0.2 px): 0.039 deg and 0.35 mm.
    assert angle_error < 0.05, angle_error
    assert np.linalg.norm(offset) < 0.5e-3, offset
    assert abs(result.rms_px - NOISE_PX * np.sqrt(2)) < 0.1 * NOISE_PX * np.sqrt(2)


def test_the_chain_rule_jacobian_equals_the_differenced_one() -> None:
    """The adjustment's Jacobian by the chain rule (camera and free-frame poses through SO(3)'s left Jacobian, the
    turntable unknowns differenced on their frames) equals forward differences of every column group, at the start
    and at a point moved off it (rotation vectors of every size), on a rig with turntable frames."""
    from calibrate.initialize import initial_guess
    from calibrate.layout import ParameterLayout
    from calibrate.solver import _jacobian_chain, _jacobian_differenced, _pack, _residuals

    observations, _, angles = turntable_observations()
    guess = initial_guess(observations, None)
    table = {observations.frames.index(f"table{k}"): a for k, a in enumerate(angles)}
    layout = ParameterLayout(
        len(observations.views),
        len(observations.frames),
        guess.reference,
        5,
        table,
        None,
        None,
        observations.board_points.mean(axis=0),
    )
    x0 = _pack(guess, layout)
    moved = x0 + np.random.default_rng(1).normal(0, 1e-3, len(x0)) * np.maximum(np.abs(x0), 1e-2)
    for x in (x0, moved):
        chain = _jacobian_chain(x, layout, observations).toarray()
        differenced = _jacobian_differenced(x, _residuals(x, layout, observations), layout, observations).toarray()
        scale = np.abs(differenced).max(axis=0) + 1e-9  # per column
        assert np.abs(chain - differenced).max(axis=0).max() > 0  # two computations, not one
        assert (np.abs(chain - differenced).max(axis=0) / scale).max() < 1e-4
        assert ((chain != 0) <= (differenced != 0) | (np.abs(chain) < 1e-6 * scale)).all()


def turntable_observations():
    """Synthetic corners of 14 free poses and of a board on the table at 7 angles over 90 deg (2x3 cameras)."""
    config = small_config(rows=2, cols=3, width=640, height=480)
    free, array, _ = synthetic_observations(config, poses=14, seed=5)
    rng = np.random.default_rng(6)
    spec = BoardSpec(squares_x=10, squares_y=7, square_m=0.04, marker_m=0.03)
    board = spec.chessboard_corners()
    # Board frame on the table: x along table x, y down (-z), z into the board (+y), centred on the axis.
    T_table_board = Transform(np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]), [-0.18, -0.02, 0.12])
    angles = [-45.0, -30.0, -15.0, 0.0, 15.0, 30.0, 45.0]
    cams, frames, corners, pixels = [free.camera], [free.frame], [free.corner], [free.pixel]
    for k, angle in enumerate(angles):
        points = (array.T_rig_table(angle) @ T_table_board).apply(board)
        for c, truth in enumerate(array.cameras.values()):
            pixel, z = truth.camera.project(points)
            w, h = truth.camera.image_size
            ok = (z > 0) & (pixel[:, 0] > 2) & (pixel[:, 0] < w - 3) & (pixel[:, 1] > 2) & (pixel[:, 1] < h - 3)
            ids = np.nonzero(ok)[0]
            if len(ids) < 8:
                continue
            cams.append(np.full(len(ids), c))
            frames.append(np.full(len(ids), len(free.frames) + k))
            corners.append(ids)
            pixels.append(pixel[ids] + rng.normal(0, NOISE_PX, (len(ids), 2)))
    names = (*free.frames, *[f"table{k}" for k in range(len(angles))])
    observations = BoardObservations(
        free.views,
        names,
        free.image_sizes,
        free.board_points,
        np.concatenate(cams),
        np.concatenate(frames),
        np.concatenate(corners),
        np.concatenate(pixels),
    )
    return observations, array, angles


def test_a_view_of_one_row_of_corners_does_not_break_the_start() -> None:
    """A camera that saw only one board row in some frame: OpenCV's calibrateCamera cannot take that view."""
    config = small_config(rows=1, cols=2, width=640, height=480)
    observations, _, _ = synthetic_observations(config, poses=8, seed=7)
    board = observations.board_points
    one_row = np.nonzero(np.isclose(board[:, 1], board[0, 1]))[0]  # corner ids of the first row
    keep = np.ones(observations.count, bool)
    first = (observations.camera == 0) & (observations.frame == 0)
    keep[first & ~np.isin(observations.corner, one_row)] = False
    reduced = observations.select(keep)
    assert np.isin(reduced.corner[(reduced.camera == 0) & (reduced.frame == 0)], one_row).all()
    result = calibrate_rig(reduced)
    assert result.rms_px < 2 * NOISE_PX * np.sqrt(2)
