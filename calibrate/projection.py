"""Vectorised OpenCV projection for the bundle adjustment: many cameras, poses and points in one call.

The same model as `cv2.projectPoints` (tested against it): pinhole, radial k1..k6 (rational), tangential p1 p2,
thin prism s1..s4; pixel centres at integer coordinates.
"""

from __future__ import annotations

import numpy as np

DISTORTION_SIZES = (5, 8, 12)


def rotations_from_rvecs(rvecs: np.ndarray) -> np.ndarray:
    """(K, 3, 3) rotation matrices from (K, 3) axis-angle vectors (radians), Rodrigues' formula."""
    rvecs = np.asarray(rvecs, dtype=np.float64).reshape(-1, 3)
    theta = np.linalg.norm(rvecs, axis=1)
    small = theta < 1e-12
    k = rvecs / np.where(small, 1.0, theta)[:, None]
    K = np.zeros((len(rvecs), 3, 3))
    K[:, 0, 1], K[:, 0, 2] = -k[:, 2], k[:, 1]
    K[:, 1, 0], K[:, 1, 2] = k[:, 2], -k[:, 0]
    K[:, 2, 0], K[:, 2, 1] = -k[:, 1], k[:, 0]
    sin = np.sin(theta)[:, None, None]
    cos = np.cos(theta)[:, None, None]
    R = np.eye(3)[None] + sin * K + (1 - cos) * (K @ K)
    R[small] = np.eye(3)
    return R


def distort(x: np.ndarray, y: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Apply OpenCV distortion to normalised coordinates. x, y: (N,); dist: (N, n) or (n,), n in 5, 8, 12."""
    dist = np.asarray(dist, dtype=np.float64)
    if dist.ndim == 1:
        dist = np.broadcast_to(dist, (len(x), dist.size))
    n = dist.shape[1]
    k1, k2, p1, p2, k3 = (dist[:, i] for i in range(5))
    r2 = x * x + y * y
    r4 = r2 * r2
    radial = 1 + k1 * r2 + k2 * r4 + k3 * r4 * r2
    if n >= 8:
        k4, k5, k6 = dist[:, 5], dist[:, 6], dist[:, 7]
        radial = radial / (1 + k4 * r2 + k5 * r4 + k6 * r4 * r2)
    xy = x * y
    xd = x * radial + 2 * p1 * xy + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * xy
    if n >= 12:
        s1, s2, s3, s4 = (dist[:, i] for i in range(8, 12))
        xd = xd + s1 * r2 + s2 * r4
        yd = yd + s3 * r2 + s4 * r4
    return xd, yd


def project(points_cam: np.ndarray, intrinsics: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of camera-frame points (N, 3) metres; intrinsics (N, 4) or (4,) = fx, fy, cx, cy;
    dist (N, n) or (n,). Points with z <= 0 give NaN."""
    points_cam = np.asarray(points_cam, dtype=np.float64)
    z = points_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.where(z > 0, points_cam[:, 0] / z, np.nan)
        y = np.where(z > 0, points_cam[:, 1] / z, np.nan)
    xd, yd = distort(x, y, dist)
    intrinsics = np.asarray(intrinsics, dtype=np.float64)
    if intrinsics.ndim == 1:
        intrinsics = np.broadcast_to(intrinsics, (len(x), 4))
    return np.stack([intrinsics[:, 0] * xd + intrinsics[:, 2], intrinsics[:, 1] * yd + intrinsics[:, 3]], axis=1)
