"""What a set of cameras and a point cloud say about the scene they hold: the level up of upright photos, the
point every camera looks at, and the dominant plane (a table top or floor). Math on arrays and cameras only; used by
the upright frame of photo lumigraphs (`pipeline.photo_lumigraph`), the registration of two lumigraphs
(`pipeline.register`) and cutting an object out of its scene (`pipeline.lumigraph_crop`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from rig.geometry.camera import CameraModel

# The image-right axes must turn by at least this much about one axis for the direction perpendicular to all of
# them to be defined; below it (cameras all facing one way) the mean image-up is the up.
UP_SPREAD_DEG = 10.0


def level_up(cameras: Sequence[CameraModel]) -> np.ndarray:
    """The unit up direction of upright photos in the cameras' frame: the direction most nearly perpendicular to
    every camera's image-right axis (+x), which is level in an upright photo however far the camera looks down,
    signed by the mean image-up (-y). The mean image-up alone leans towards the cameras by their elevation unless
    they surround the object: the 13 hand-held photos of the real cube, taken from one side looking down, lean it
    45 degrees, and a bunny registered onto the cube by it lay on its side. Where the image-right axes do not span
    a plane (the cameras all face one way, within UP_SPREAD_DEG), the mean image-up is used. ValueError when the
    cameras' image-up directions cancel out."""
    rights = np.array([camera.T_cam_rig.R[0] for camera in cameras])
    up = -np.sum([camera.T_cam_rig.R[1] for camera in cameras], axis=0)
    norm = np.linalg.norm(up)
    if norm < 1e-9:
        raise ValueError("the cameras' up directions cancel out")
    up /= norm
    values, vectors = np.linalg.eigh(rights.T @ rights / len(rights))
    if values[1] >= np.sin(np.radians(UP_SPREAD_DEG)) ** 2:  # the right axes turn about some axis by this much
        level = vectors[:, 0] * np.sign(vectors[:, 0] @ up)
        if level @ up > 0:
            return level
    return up


def dominant_plane(
    points: np.ndarray, tolerance: float, iterations: int = 500
) -> tuple[np.ndarray | None, np.ndarray | None, float, float]:
    """The plane through most of the points (P, 3): RANSAC with a fixed seed, refined by a least-squares fit of its
    inliers. Returns its unit normal and a point on it (None, None for fewer than 3 points), the share of the points
    within the threshold of it, and that threshold: `tolerance` x the points' median distance from their median."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if len(points) < 3:
        return None, None, 0.0, 0.0
    rng = np.random.default_rng(0)
    centre = np.median(points, axis=0)
    threshold = tolerance * float(np.median(np.linalg.norm(points - centre, axis=1)))
    best, best_count = None, 0
    for _ in range(iterations):
        a, b, c = points[rng.choice(len(points), 3, replace=False)]
        normal = np.cross(b - a, c - a)
        length = np.linalg.norm(normal)
        if length < 1e-12:
            continue
        normal /= length
        count = int(np.count_nonzero(np.abs((points - a) @ normal) < threshold))
        if count > best_count:
            best, best_count = (normal, a), count
    if best is None:
        return None, None, 0.0, threshold
    inliers = points[np.abs((points - best[1]) @ best[0]) < threshold]
    point = inliers.mean(axis=0)
    normal = np.linalg.svd(inliers - point)[2][2]
    share = float(np.count_nonzero(np.abs((points - point) @ normal) < threshold)) / len(points)
    return normal, point, share, threshold


def look_at_point(cameras: Sequence[CameraModel], points: np.ndarray) -> np.ndarray:
    """The point nearest to every camera's optical axis (least squares); the points' median when the axes are
    (nearly) parallel, as for photos all taken facing one way."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    normal, right = np.zeros((3, 3)), np.zeros(3)
    for camera in cameras:
        axis = camera.T_cam_rig.R[2]
        projector = np.eye(3) - np.outer(axis, axis)
        normal += projector
        right += projector @ camera.center_rig
    eigenvalues = np.linalg.eigvalsh(normal)
    if eigenvalues[0] < 0.01 * len(cameras) or len(points) == 0:
        return np.median(points, axis=0) if len(points) else np.mean([c.center_rig for c in cameras], axis=0)
    return np.linalg.solve(normal, right)
