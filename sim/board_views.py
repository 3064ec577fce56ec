"""Synthetic board observations without rendering: a board pose projected through the true cameras, the corners each
camera sees, with pixel noise. The solver's tests and bench/calibration.py build their observations from these."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from rig.geometry.camera import CameraModel
from rig.geometry.transforms import Transform

EDGE_MARGIN_PX = 2  # a corner closer than this to the image border is not detected


def observe_board(
    cameras: Sequence[CameraModel],
    T_rig_board: Transform,
    board: np.ndarray,
    rng: np.random.Generator,
    noise_px: float,
    drop: float = 0.0,
    facing_threshold: float = 0.1,
    min_corners: int = 8,
    accept: Callable[[np.ndarray], bool] | None = None,
) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """For each camera that sees the printed side of the board (the board's z axis, which points into the board,
    has a camera-z component of at least `facing_threshold`): the ids of the corners inside its image, less a random
    share `drop` of them (drawn only when drop > 0), if at least `min_corners` remain and `accept(ids)` (optional)
    agrees, with their projections plus N(0, noise_px) noise.

    board: (M, 3) float64 corner positions in the board frame, metres. Returns [(camera index, ids (K,) int,
    pixels (K, 2) float64 px)]. The random draws, in order per camera: the drop (if any), then the noise."""
    points_rig = T_rig_board.apply(board)
    seen = []
    for c, camera in enumerate(cameras):
        pixel, z = camera.project(points_rig)
        normal_cam = (camera.T_cam_rig.R @ T_rig_board.R)[:, 2]
        if normal_cam[2] < facing_threshold:  # the printed side faces away or is edge-on
            continue
        w, h = camera.image_size
        m = EDGE_MARGIN_PX
        visible = (
            (z > 0) & (pixel[:, 0] > m) & (pixel[:, 0] < w - 1 - m) & (pixel[:, 1] > m) & (pixel[:, 1] < h - 1 - m)
        )
        if drop > 0:
            visible &= rng.random(len(board)) > drop
        ids = np.nonzero(visible)[0]
        if len(ids) < min_corners or (accept is not None and not accept(ids)):
            continue
        seen.append((c, ids, pixel[ids] + rng.normal(0, noise_px, (len(ids), 2))))
    return seen
