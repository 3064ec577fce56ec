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


def skew(v: np.ndarray) -> np.ndarray:
    """(N, 3, 3) cross-product matrices of (N, 3) vectors: skew(v) @ u = v x u."""
    v = np.asarray(v, dtype=np.float64).reshape(-1, 3)
    S = np.zeros((len(v), 3, 3))
    S[:, 0, 1], S[:, 0, 2] = -v[:, 2], v[:, 1]
    S[:, 1, 0], S[:, 1, 2] = v[:, 2], -v[:, 0]
    S[:, 2, 0], S[:, 2, 1] = -v[:, 1], v[:, 0]
    return S


def projection_derivatives(
    points_cam: np.ndarray, intrinsics: np.ndarray, dist: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Derivatives of `project` at camera-frame points (N, 3) with z > 0, per point's intrinsics (N, 4) and
    distortion (N, n): d pixel / d point (N, 2, 3) and d pixel / d (fx, fy, cx, cy, dist...) (N, 2, 4 + n). K's are
    exact; the point's and the distortion's are forward differences (the distortion is cheap to evaluate)."""
    points_cam = np.asarray(points_cam, dtype=np.float64)
    q = np.asarray(intrinsics, dtype=np.float64)
    dist = np.asarray(dist, dtype=np.float64)
    n = len(points_cam)

    def pixels(points: np.ndarray, coefficients: np.ndarray) -> np.ndarray:
        xd, yd = distort(points[:, 0] / points[:, 2], points[:, 1] / points[:, 2], coefficients)
        return np.stack([q[:, 0] * xd + q[:, 2], q[:, 1] * yd + q[:, 3]], axis=1)

    base = pixels(points_cam, dist)
    d_point = np.empty((n, 2, 3))
    for j in range(3):
        step = 1e-7 * np.maximum(np.abs(points_cam[:, 2]), 1e-3)
        shifted = points_cam.copy()
        shifted[:, j] += step
        d_point[:, :, j] = (pixels(shifted, dist) - base) / step[:, None]
    xd, yd = distort(points_cam[:, 0] / points_cam[:, 2], points_cam[:, 1] / points_cam[:, 2], dist)
    d_intrinsic = np.zeros((n, 2, 4 + dist.shape[1]))
    d_intrinsic[:, 0, 0], d_intrinsic[:, 1, 1] = xd, yd
    d_intrinsic[:, 0, 2], d_intrinsic[:, 1, 3] = 1.0, 1.0
    for j in range(dist.shape[1]):
        step = 1e-6 * np.maximum(np.abs(dist[:, j]), 1e-2)
        shifted = dist.copy()
        shifted[:, j] += step
        d_intrinsic[:, :, 4 + j] = (pixels(points_cam, shifted) - base) / step[:, None]
    return d_point, d_intrinsic
