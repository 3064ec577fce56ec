"""The OpenCV pinhole camera with OpenCV's distortion model: project, unproject, undistort.

Pixel centres are at integer coordinates (OpenCV's convention). Distortion coefficients are in OpenCV's order
(k1, k2, p1, p2, k3[, k4, k5, k6[, s1, s2, s3, s4[, tau_x, tau_y]]]).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import cv2
import numpy as np
from scipy.interpolate import make_interp_spline

from rig.geometry.transforms import Transform

_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)
_VALID_DIST_LENGTHS = (0, 4, 5, 8, 12, 14)
_KNOT_STEP_PX = 8.0


# pixel_rays by intrinsics (size, K, dist), shared by every camera object with the same ones (the views of a turntable
# sweep are a few physical cameras at many table angles) and bounded in bytes: at 1170x1762 one field is 25 MB, and a
# 110-view lumigraph caching one per view held 2.7 GB
_RAYS: OrderedDict[tuple, np.ndarray] = OrderedDict()
_RAYS_LOCK = threading.Lock()
_RAYS_BUDGET_BYTES = 256 * 2**20


@dataclass(frozen=True, eq=False)
class CameraModel:
    """A calibrated camera.

    image_size: (width, height) pixels.
    K: (3, 3) float64 intrinsic matrix.
    dist: (n,) float64 distortion, n in {0, 4, 5, 8, 12, 14}.
    T_cam_rig: pose, mapping rig-frame points (metres) into this camera's OpenCV frame.
    """

    image_size: tuple[int, int]
    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    T_cam_rig: Transform = field(default_factory=Transform.identity)
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __getstate__(self) -> dict[str, Any]:
        # the caches (undistortion maps, knots) are rebuilt on demand; a pickled camera (an executor task) stays small
        return {**self.__dict__, "_cache": {}}

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        dist = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        if dist.size not in _VALID_DIST_LENGTHS:
            raise ValueError(f"distortion must have one of {_VALID_DIST_LENGTHS} coefficients, got {dist.size}")
        width, height = (int(v) for v in self.image_size)
        if width <= 0 or height <= 0:
            raise ValueError(f"image_size must be positive, got {self.image_size}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "image_size", (width, height))

    @property
    def width(self) -> int:
        return self.image_size[0]

    @property
    def height(self) -> int:
        return self.image_size[1]

    @property
    def center_rig(self) -> np.ndarray:
        """(3,) the optical centre in the rig frame, metres."""
        return self.T_cam_rig.inverse().t

    def with_pose(self, T_cam_rig: Transform) -> CameraModel:
        """The same intrinsics at another pose."""
        return CameraModel(self.image_size, self.K, self.dist, T_cam_rig)

    # --- projection -------------------------------------------------------------------------------------------------
    def project(self, points_rig: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project rig-frame points.

        points_rig: (N, 3) float64 metres. Returns pixels (N, 2) float64 and z (N,) float64 metres: the depth along
        the optical axis; points with z <= 0 are behind the camera and their pixels are NaN.
        """
        points_cam = self.T_cam_rig.apply(np.asarray(points_rig, dtype=np.float64).reshape(-1, 3))
        return self.project_cam(points_cam), points_cam[:, 2].copy()

    def project_cam(self, points_cam: np.ndarray) -> np.ndarray:
        """Project camera-frame points (N, 3) metres to pixels (N, 2); NaN for points with z <= 0."""
        points_cam = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        front = points_cam[:, 2] > 0
        if front.all():
            return _distort_project(points_cam, self.K, self.dist)
        pixels = np.full((len(points_cam), 2), np.nan)
        if front.any():
            pixels[front] = _distort_project(points_cam[front], self.K, self.dist)
        return pixels

    def project_rows(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`project_cam` for camera-frame points given as three (N,) coordinate arrays, all with z > 0 (the caller
        selects them): pixel coordinates u, v (N,). For large clouds in (3, N) layout, which transform faster."""
        if _tilted(self.dist):
            pixels = _distort_project(np.stack([x, y, z], axis=1), self.K, self.dist)
            return pixels[:, 0], pixels[:, 1]
        return _project_rows(x, y, z, self.K, self.dist)

    def undistort_points(self, pixels: np.ndarray) -> np.ndarray:
        """Normalised image coordinates (N, 2) (x/z, y/z in the camera frame) of distorted pixels (N, 2)."""
        pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        if len(pixels) == 0:
            return np.zeros((0, 2))
        if not self.dist.any():
            normalized = (pixels.reshape(-1, 2) - self.K[:2, 2]) @ np.linalg.inv(self.K[:2, :2]).T
            return normalized
        return cv2.undistortPoints(pixels, self.K, self.dist, None, None, None, _UNDISTORT_CRITERIA).reshape(-1, 2)

    def unproject(self, pixels: np.ndarray, depth: np.ndarray | None = None) -> np.ndarray:
        """Back-project pixels (N, 2): with `depth` (N,) metres along z, the camera-frame points (N, 3); without it,
        unit ray directions (N, 3) in the camera frame."""
        normalized = self.undistort_points(pixels)
        rays = np.concatenate([normalized, np.ones((len(normalized), 1))], axis=1)
        if depth is None:
            return rays / np.linalg.norm(rays, axis=1, keepdims=True)
        return rays * np.asarray(depth, dtype=np.float64).reshape(-1, 1)

    def pixel_rays(self) -> np.ndarray:
        """(H, W, 3) float32 unit ray directions in the camera frame through every pixel centre (cached, read-only).

        The undistortion is solved exactly at knots every 8 pixels and interpolated with a cubic spline in between
        (as separable weight matrices, so the whole grid is two matrix products); the distortion model is a smooth
        polynomial, so the interpolation error stays far below 1e-3 px (tested).
        """
        key = self._rays_key()
        with _RAYS_LOCK:
            rays = _RAYS.get(key)
            if rays is not None:
                _RAYS.move_to_end(key)
                return rays
        rays = self._rays_on_grid(slice(None), slice(None))
        rays.flags.writeable = False  # shared by every camera with these intrinsics
        with _RAYS_LOCK:
            _RAYS[key] = rays
            while len(_RAYS) > 1 and sum(r.nbytes for r in _RAYS.values()) > _RAYS_BUDGET_BYTES:
                _RAYS.popitem(last=False)
        return rays

    def pixel_rays_grid(self, rows: slice, cols: slice) -> np.ndarray:
        """pixel_rays()[rows, cols] for slices of pixel rows and columns, computed for those pixels only (not
        cached) unless the whole field is cached already: the many views of a large lumigraph, each with its own
        intrinsics, sampled on a pixel lattice."""
        key = self._rays_key()
        with _RAYS_LOCK:
            rays = _RAYS.get(key)
        if rays is not None:
            return rays[rows, cols]
        return self._rays_on_grid(rows, cols)

    def _rays_key(self) -> tuple:
        """What the shared ray fields are cached by: the intrinsics."""
        return (self.image_size, self.K.tobytes(), self.dist.tobytes())

    def _rays_on_grid(self, rows: slice, cols: slice) -> np.ndarray:
        """(h, w, 3) float32 unit rays at the pixel centres rows x cols: the spline of `pixel_rays`."""
        xs, ys, normalized = self._normalized_knots()
        weights_x = _cubic_spline_weights(xs, self.width)[cols]  # (w, nx)
        weights_y = _cubic_spline_weights(ys, self.height)[rows]  # (h, ny)
        x = (weights_y @ (normalized[..., 0] @ weights_x.T)).astype(np.float32)
        y = (weights_y @ (normalized[..., 1] @ weights_x.T)).astype(np.float32)
        inverse_length = x * x
        inverse_length += y * y
        inverse_length += np.float32(1.0)
        np.sqrt(inverse_length, out=inverse_length)
        np.reciprocal(inverse_length, out=inverse_length)
        rays = np.empty((*x.shape, 3), dtype=np.float32)
        np.multiply(x, inverse_length, out=rays[..., 0])
        np.multiply(y, inverse_length, out=rays[..., 1])
        rays[..., 2] = inverse_length
        return rays

    def rays_at(self, pixels: np.ndarray) -> np.ndarray:
        """Unit ray directions (N, 3) float32 in the camera frame through (sub-)pixel positions (N, 2) inside the
        image: bilinear between the pixel-centre rays of `pixel_rays`, renormalised (the ray field is so smooth that
        this adds under 1e-5 px)."""
        pixels = np.asarray(pixels, dtype=np.float32).reshape(-1, 2)
        rays = self.pixel_rays()
        x = np.clip(pixels[:, 0], 0, self.width - 1)
        y = np.clip(pixels[:, 1], 0, self.height - 1)
        x0 = np.minimum(x.astype(np.int32), self.width - 2)
        y0 = np.minimum(y.astype(np.int32), self.height - 2)
        fx = (x - x0)[:, None]
        fy = (y - y0)[:, None]
        top = rays[y0, x0] * (1 - fx) + rays[y0, x0 + 1] * fx
        bottom = rays[y0 + 1, x0] * (1 - fx) + rays[y0 + 1, x0 + 1] * fx
        blended = top * (1 - fy) + bottom * fy
        return blended / np.sqrt(np.einsum("ij,ij->i", blended, blended))[:, None]

    def _normalized_knots(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Knot positions xs (nx,), ys (ny,) in pixels and the exact normalised coordinates there (ny, nx, 2)."""
        if "knots" not in self._cache:
            xs = np.arange(-2 * _KNOT_STEP_PX, self.width + 3 * _KNOT_STEP_PX, _KNOT_STEP_PX)
            ys = np.arange(-2 * _KNOT_STEP_PX, self.height + 3 * _KNOT_STEP_PX, _KNOT_STEP_PX)
            grid = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
            self._cache["knots"] = (xs, ys, self.undistort_points(grid).reshape(len(ys), len(xs), 2))
        return self._cache["knots"]

    # --- images -----------------------------------------------------------------------------------------------------
    def undistort_image(self, image: np.ndarray, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
        """The image as an ideal pinhole camera with the same K would see it. image: (H, W[, C]) any dtype."""
        if "undistort_maps" not in self._cache:
            self._cache["undistort_maps"] = cv2.initUndistortRectifyMap(
                self.K, self.dist, None, self.K, self.image_size, cv2.CV_32FC1
            )
        map_x, map_y = self._cache["undistort_maps"]
        return cv2.remap(image, map_x, map_y, interpolation)

    # --- serialisation (calibration.json schema) --------------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        """The calibration.json camera entry: image_size, K, dist, R_cam_rig, t_cam_rig (metres)."""
        return {
            "image_size": list(self.image_size),
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
            "R_cam_rig": self.T_cam_rig.R.tolist(),
            "t_cam_rig": self.T_cam_rig.t.tolist(),
        }

    @classmethod
    def from_json(cls, entry: dict[str, Any]) -> CameraModel:
        """Inverse of `to_json`."""
        return cls(
            tuple(entry["image_size"]),
            np.array(entry["K"]),
            np.array(entry["dist"]),
            Transform(np.array(entry["R_cam_rig"]), np.array(entry["t_cam_rig"])),
        )


def intrinsics_from_fov(image_size: tuple[int, int], horizontal_fov_deg: float) -> np.ndarray:
    """(3, 3) K with square pixels and the principal point at the image centre for a horizontal field of view."""
    width, height = image_size
    fx = (width / 2) / np.tan(np.radians(horizontal_fov_deg) / 2)
    return np.array([[fx, 0, (width - 1) / 2], [0, fx, (height - 1) / 2], [0, 0, 1.0]])


def _cubic_spline_weights(knots: np.ndarray, count: int) -> np.ndarray:
    """(count, len(knots)) weights W such that W @ values interpolates values at the knots with a cubic spline,
    evaluated at the integer positions 0..count-1."""
    return _cubic_spline_weights_cached(float(knots[0]), float(knots[1] - knots[0]), len(knots), count)


@lru_cache(maxsize=16)
def _cubic_spline_weights_cached(first: float, step: float, n_knots: int, count: int) -> np.ndarray:
    knots = first + step * np.arange(n_knots)
    return make_interp_spline(knots, np.eye(n_knots), k=3)(np.arange(count, dtype=np.float64))


def _tilted(dist: np.ndarray) -> bool:
    """The 14-coefficient model with a non-zero sensor tilt (tau_x, tau_y), which only OpenCV projects here."""
    return len(dist) == 14 and bool(dist[12] or dist[13])


def _distort_project(points_cam: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of camera-frame points (N, 3) in front of the camera: OpenCV's model (cv2.projectPoints, which
    uses fx, fy, cx, cy of K, not its skew) in numpy (`_project_rows`). cv2.projectPoints also computes the (2N, 15)
    Jacobian, 3 us a point (7.6 s for the 2.5 M points of a gnome-sized morph stage, per view); this took 0.37 s for
    them. The tilted model (14 coefficients with a non-zero tilt) goes to OpenCV."""
    if _tilted(dist):
        projected, _ = cv2.projectPoints(points_cam, np.zeros(3), np.zeros(3), K, np.asarray(dist, np.float64))
        return projected.reshape(-1, 2)
    pixels = np.empty((len(points_cam), 2))
    pixels[:, 0], pixels[:, 1] = _project_rows(points_cam[:, 0], points_cam[:, 1], points_cam[:, 2], K, dist)
    return pixels


def _project_rows(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, K: np.ndarray, dist: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (u, v) of camera-frame points given as coordinate arrays (z > 0), OpenCV's untilted model.
    Terms whose coefficients are all zero are skipped (they add exact zeros, so the result is the same)."""
    d = np.zeros(14)
    d[: len(dist)] = dist
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = d[:12]
    x = x / z
    y = y / z
    r2 = x * x
    r2 += y * y
    xd, yd = x.copy(), y.copy()
    if k1 or k2 or k3 or k4 or k5 or k6:
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        if k4 or k5 or k6:
            radial /= 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
        xd *= radial
        yd *= radial
    if p1 or p2:
        xy2 = 2 * x * y
        xd += p1 * xy2
        xd += p2 * (r2 + 2 * x * x)
        yd += p1 * (r2 + 2 * y * y)
        yd += p2 * xy2
    if s1 or s2 or s3 or s4:
        r4 = r2 * r2
        xd += s1 * r2
        xd += s2 * r4
        yd += s3 * r2
        yd += s4 * r4
    xd *= K[0, 0]
    xd += K[0, 2]
    yd *= K[1, 1]
    yd += K[1, 2]
    return xd, yd
