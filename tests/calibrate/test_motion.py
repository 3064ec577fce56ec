"""The moving-board model (free-running cameras): exact for a constant screw motion, and against synthetic ground
truth of unsynchronised cameras filming a smoothly moving board."""

from __future__ import annotations

import numpy as np
import pytest

from calibrate.motion import frame_timing, moved_points
from calibrate.observations import BoardObservations
from calibrate.projection import rotations_from_rvecs
from calibrate.solver import calibrate_rig
from rig.boards import BoardSpec
from rig.errors import ConfigError
from rig.geometry.camera import CameraModel
from rig.geometry.transforms import Transform, angle_between_rotations_rad, look_at

NOISE_PX = 0.2
FPS = 6.0


def test_moved_points_are_exact_for_a_constant_screw_motion() -> None:
    """Constant angular velocity about the board centre and constant centre velocity: the central differences are
    exact, so the model must reproduce the true pose at any offset."""
    rng = np.random.default_rng(1)
    points = BoardSpec().chessboard_corners()
    centre = points.mean(axis=0)
    omega, velocity = np.array([0.3, -0.5, 0.2]), np.array([0.1, 0.05, -0.08])
    R0, c0 = rotations_from_rvecs(np.array([0.2, -0.1, 2.9]))[0], np.array([0.05, -0.02, 0.9])

    def pose(t: float) -> tuple[np.ndarray, np.ndarray]:
        R = rotations_from_rvecs(omega * t)[0] @ R0
        return R, c0 + velocity * t - R @ centre

    times = np.arange(5) / FPS
    timing = frame_timing(tuple(str(i) for i in range(5)), {str(i): t for i, t in enumerate(times)})
    R_frame, t_frame = (np.stack(parts) for parts in zip(*(pose(t) for t in times), strict=True))
    frame = rng.integers(0, 5, 200)
    offset = rng.uniform(-0.2, 0.2, 200)
    corner = rng.integers(0, len(points), 200)
    moved = moved_points(points[corner], frame, offset, R_frame, t_frame, centre, timing)
    for i in range(200):
        R, t = pose(times[frame[i]] + offset[i])
        np.testing.assert_allclose(moved[i], R @ points[corner[i]] + t, atol=1e-12)


def test_frame_timing_neighbours_skip_gaps_and_reject_bad_times() -> None:
    times = {"a": 0.0, "b": 1.0, "c": 2.0, "d": 10.0, "e": 11.0}
    timing = frame_timing(tuple(times), times)
    assert timing.interval_s == 1.0
    assert timing.previous.tolist() == [0, 0, 1, 3, 3]  # d's previous (c) is 8 intervals away: none
    assert timing.following.tolist() == [1, 2, 2, 4, 4]
    with pytest.raises(ConfigError, match="missing"):
        frame_timing(("a", "z"), times)
    with pytest.raises(ConfigError, match="same time"):
        frame_timing(("a", "b"), {"a": 1.0, "b": 1.0})


def _pose_at(t: float, centre: np.ndarray) -> Transform:
    """A smooth hand-held-like trajectory: the board centre drifts ~0.1 m, the board turns up to ~30 deg."""
    c = np.array([0.10 * np.sin(0.7 * t), 0.06 * np.sin(0.9 * t + 1.0), 0.8 + 0.08 * np.sin(0.5 * t + 2.0)])
    rvec = np.array([0.45 * np.sin(0.6 * t), 0.45 * np.sin(0.8 * t + 0.5), 0.2 * np.sin(0.4 * t)])
    R = rotations_from_rvecs(rvec)[0]  # board z (into the board) along rig z: the printed side faces the cameras
    return Transform(R, c - R @ centre)


def unsynchronised_recording(frames: int = 20, seed: int = 0):
    """Four 70-degree cameras on an arc 1 m from the board; camera 0 is the clock, cameras 1-3 expose each frame
    at their own offset (per camera mean -100, 20, 40 ms, jitter 25 ms). Returns observations, frame times, the
    true cameras and the true offsets (C, F) seconds."""
    rng = np.random.default_rng(seed)
    spec = BoardSpec(squares_x=8, squares_y=6, square_m=0.05, marker_m=0.035)
    board = spec.chessboard_corners()
    centre = board.mean(axis=0)
    size = (640, 480)
    focal = size[0] / 2 / np.tan(np.radians(35))
    cameras = []
    for c, angle in enumerate(np.radians([-45, -15, 15, 45])):
        eye = np.array([np.sin(angle), 0.15 * (c - 1.5), 1.0 - np.cos(angle)])
        T_cam_rig = look_at(eye, np.array([0.0, 0.0, 0.8]), np.array([0.0, -1.0, 0.0]))
        K = np.array([[focal * (1 + 0.01 * c), 0, 320 + 3 * c], [0, focal * (1 + 0.01 * c), 240 - 2 * c], [0, 0, 1]])
        cameras.append(CameraModel(size, K, np.array([-0.05 * (c + 1), 0.02, 0, 0, 0]), T_cam_rig))
    mean_offset = np.array([0.0, -0.100, 0.020, 0.040])
    offsets = mean_offset[:, None] + rng.normal(0, 0.025, (4, frames))
    offsets[0] = 0.0
    times = np.arange(frames) / FPS
    cams, frame_ids, corners, pixels = [], [], [], []
    for f in range(frames):
        for c, camera in enumerate(cameras):
            pixel, z = camera.project(_pose_at(times[f] + offsets[c, f], centre).apply(board))
            inside = (z > 0) & (pixel[:, 0] > 2) & (pixel[:, 0] < size[0] - 3)
            inside &= (pixel[:, 1] > 2) & (pixel[:, 1] < size[1] - 3)
            ids = np.nonzero(inside)[0]
            if len(ids) < 8:
                continue
            cams += [c] * len(ids)
            frame_ids += [f] * len(ids)
            corners += ids.tolist()
            pixels.append(pixel[ids] + rng.normal(0, NOISE_PX, (len(ids), 2)))
    views = tuple(f"r0c{c}" for c in range(4))
    names = tuple(f"{f:03d}" for f in range(frames))
    observations = BoardObservations(
        views,
        names,
        {v: size for v in views},
        board,
        np.array(cams),
        np.array(frame_ids),
        np.array(corners),
        np.concatenate(pixels),
    )
    return observations, dict(zip(names, times.tolist(), strict=True)), cameras, offsets


@pytest.fixture(scope="module")
def recording():
    return unsynchronised_recording()


def test_moving_board_model_recovers_offsets_and_rig(recording) -> None:
    observations, times, cameras, true_offsets = recording
    moving = calibrate_rig(observations, reference="r0c0", frame_times_s=times)
    offsets = sum(len(v) for v in moving.time_offsets_s.values())
    parameters = 4 * 9 + 3 * 6 + 6 * len(observations.frames) + offsets
    floor = NOISE_PX * np.sqrt(2 * (1 - parameters / (2 * observations.count)))
    # Without the model the same data give ~1.05 px (measured; the board moves 5-15 px per frame interval).
    assert moving.rms_px < 1.05 * floor, (moving.rms_px, floor)
    assert offsets == 3 * len(observations.frames)  # every view but camera 0's (the clock)
    errors = [
        1000 * (offset - true_offsets[int(view[-1]), int(frame)])
        for view, per_frame in moving.time_offsets_s.items()
        for frame, offset in per_frame.items()
    ]
    assert np.sqrt(np.mean(np.square(errors))) < 5.0, np.sqrt(np.mean(np.square(errors)))  # ms, of 25 ms jitter
    summary = moving.to_json()["time_offsets"]["cameras"]
    assert summary["r0c1"]["median_ms"] == pytest.approx(-100, abs=10)
    assert summary["r0c3"]["median_ms"] == pytest.approx(40, abs=10)
    T0 = cameras[0].T_cam_rig
    for c, camera in enumerate(cameras[1:], start=1):
        truth = camera.T_cam_rig @ T0.inverse()
        estimate = moving.cameras[f"r0c{c}"].T_cam_rig
        std = moving.extrinsic_std[f"r0c{c}"]
        rotation = angle_between_rotations_rad(estimate.R, truth.R)
        assert rotation < 4 * np.linalg.norm(std[:3]), (c, np.degrees(rotation), np.degrees(std[:3]))
        assert np.linalg.norm(estimate.t - truth.t) < 4 * np.linalg.norm(std[3:]), (c, estimate.t - truth.t, std)
        assert abs(moving.cameras[f"r0c{c}"].K[0, 0] - camera.K[0, 0]) < 4 * moving.intrinsic_std[f"r0c{c}"][0]


def test_moving_board_model_and_turntable_frames_are_refused(recording) -> None:
    observations, times, _, _ = recording
    with pytest.raises(ConfigError, match="turntable"):
        calibrate_rig(observations, frame_times_s=times, turntable_deg={"000": 0.0})
