"""pipeline.scene_geometry and the upright frame built on it: the level up of photos taken from one side looking
down, the dominant plane, the look-at point."""

from __future__ import annotations

import numpy as np

from pipeline.photo_lumigraph import upright_frame
from pipeline.scene_geometry import dominant_plane, level_up, look_at_point
from rig.geometry.camera import CameraModel
from rig.geometry.transforms import Transform

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])


def _arc(tilt: np.ndarray) -> list[CameraModel]:
    """Seven cameras on a 60-degree arc, 45 degrees above a point at the origin and looking at it, in a frame turned
    by `tilt` (3x3) from the level one."""
    cameras = []
    for azimuth in np.radians(np.linspace(-30, 30, 7)):
        centre = 2.0 * np.array([np.sin(azimuth), -np.cos(azimuth), 1.0]) / np.sqrt(2)
        forward = -centre / np.linalg.norm(centre)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        R = np.stack([right, np.cross(forward, right), forward]) @ tilt.T  # rows: the camera's axes in the frame
        cameras.append(CameraModel((640, 480), K, np.zeros(5), Transform(R, -R @ (tilt @ centre))))
    return cameras


def _tilt(degrees: float) -> np.ndarray:
    a = np.radians(degrees)
    return np.array([[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)], [0.0, np.sin(a), np.cos(a)]])


def test_level_up_and_look_at_of_photos_from_one_side() -> None:
    tilt = _tilt(20.0)
    cameras = _arc(tilt)
    up = level_up(cameras)
    assert np.degrees(np.arccos(np.clip(up @ tilt[:, 2], -1, 1))) < 0.01
    mean_up = -np.mean([c.T_cam_rig.R[1] for c in cameras], axis=0)
    assert np.degrees(np.arccos(mean_up @ tilt[:, 2] / np.linalg.norm(mean_up))) > 40  # what the mean gives
    assert np.linalg.norm(look_at_point(cameras, np.ones((5, 3)))) < 1e-9


def test_without_a_plane_the_upright_frame_takes_the_level_up() -> None:
    """Points on a sphere (no plane holds 20 % of them): up_from is "cameras", and the output's z is the tilted
    frame's true up, where the mean image-up would lean 45 degrees."""
    tilt = _tilt(20.0)
    rng = np.random.default_rng(1)
    points = rng.normal(size=(2000, 3))
    points = 0.1 * points / np.linalg.norm(points, axis=1, keepdims=True)
    _, T, frame = upright_frame(_arc(tilt), points @ tilt.T)
    assert frame["up_from"] == "cameras"
    z_out = T.R[2]  # the output's z axis in the input frame
    assert np.degrees(np.arccos(np.clip(z_out @ tilt[:, 2], -1, 1))) < 0.01


def test_dominant_plane_finds_the_table_under_clutter() -> None:
    rng = np.random.default_rng(2)
    table = np.column_stack([rng.uniform(-1, 1, (600, 2)), 0.3 + 0.001 * rng.normal(size=600)])
    clutter = rng.uniform(-1, 1, (400, 3))
    normal, point, share, band = dominant_plane(np.vstack([table, clutter]), 0.02)
    assert abs(abs(normal[2]) - 1) < 1e-4 and abs(point[2] - 0.3) < 1e-3
    assert 0.6 <= share < 0.65 and band > 0
    assert dominant_plane(np.zeros((2, 3)), 0.02)[0] is None
