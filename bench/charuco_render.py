"""An independent ChArUco renderer: board images that neither the sim's ray caster nor `rig.geometry` made, to check the
calibration on images its own renderer did not produce.

For every output pixel, s x s sub-pixel samples (pixel centres at integer coordinates, a sample at
(x + (i + 0.5) / s - 0.5, y + (j + 0.5) / s - 0.5)) are undistorted to a ray in the camera frame by Newton's method
on OpenCV's 5-coefficient model (k1, k2, p1, p2, k3; written here from the model's formula, not OpenCV's
`undistortPoints` nor `rig.geometry`), the ray meets the board plane through the inverse of the board-to-normalised-
image homography [r1 r2 t], and the board's picture is looked up with bilinear interpolation (`cv2.remap`). The
samples are averaged (a box pixel), blurred by a Gaussian point spread, read noise is added and the value rounded to
8 bits. The board picture is `calibrate.color.board_layout` (the exact geometry at any resolution: OpenCV's
`CharucoBoard.generateImage` asserts for some sizes on OpenCV 5.1 and snaps markers to whole pixels) inside a white
margin of `BoardSpec.margin_m`; outside the paper the background is a flat grey.

    python bench/charuco_render.py      # self-check: undistortion round trip, corner accuracy of the detector
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


@dataclass(frozen=True)
class RenderSettings:
    """supersample: s (s x s samples a pixel); px_per_square: the board picture's resolution; blur_sigma_px: the
    Gaussian point spread, image pixels; read_noise_grey: N(0, sigma) added before rounding, grey levels; dark, light,
    background: grey levels of the black squares and cells, the white paper, and what lies around the board."""

    supersample: int = 4
    px_per_square: int = 240
    blur_sigma_px: float = 0.7
    read_noise_grey: float = 2.0
    dark: float = 30.0
    light: float = 220.0
    background: float = 110.0


@dataclass(frozen=True)
class BoardTexture:
    """The board's picture: image (H, W) float32 grey levels; px_per_m: its pixels per metre; origin_px: the picture
    coordinate of the board frame's origin (the first square's outer corner), pixel centres at integers."""

    image: np.ndarray
    px_per_m: float
    origin_px: float


def board_texture(spec, settings: RenderSettings) -> BoardTexture:
    """The printed board (chessboard area from `board_layout`, white margin around it) in grey levels."""
    from calibrate.color import board_layout

    p = settings.px_per_square
    layout = board_layout(spec, p).astype(np.float32) / 255.0
    margin = round(spec.margin_m / spec.square_m * p)  # the white paper, to the nearest picture pixel
    picture = np.pad(layout, margin, constant_values=1.0)
    grey = settings.dark + (settings.light - settings.dark) * picture
    # board point X (metres) lies at picture coordinate X * px_per_m + margin - 0.5 (pixel u covers [u - .5, u + .5])
    return BoardTexture(grey.astype(np.float32), p / spec.square_m, margin - 0.5)


def distort(xn: np.ndarray, yn: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's 5-coefficient distortion of normalised coordinates (any shape, float64)."""
    k1, k2, p1, p2, k3 = dist
    r2 = xn * xn + yn * yn
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    return (
        xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn),
        yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn,
    )


def undistort(xd: np.ndarray, yd: np.ndarray, dist: np.ndarray, iterations: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Normalised undistorted coordinates whose distortion is (xd, yd) (any shape, float64): Newton's method with the
    model's analytic Jacobian, from (xd, yd)."""
    k1, k2, p1, p2, k3 = dist
    x, y = xd.copy(), yd.copy()
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        slope = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r2
        fx = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd
        fy = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - yd
        a = radial + 2 * x * x * slope + 2 * p1 * y + 6 * p2 * x  # d fx / dx
        b = 2 * x * y * slope + 2 * p1 * x + 2 * p2 * y  # d fx / dy = d fy / dx
        d = radial + 2 * y * y * slope + 6 * p1 * y + 2 * p2 * x  # d fy / dy
        det = a * d - b * b
        x -= (d * fx - b * fy) / det
        y -= (a * fy - b * fx) / det
    return x, y


def sample_rays(K: np.ndarray, dist: np.ndarray, image_size: tuple[int, int], supersample: int) -> np.ndarray:
    """(s*s, H, W, 2) float32: the normalised undistorted coordinates (x/z, y/z) of the camera-frame ray of every
    sub-pixel sample (sample k = j * s + i of pixel (y, x) at [k, y, x])."""
    dist = np.asarray(dist, dtype=np.float64).ravel()
    if dist.size > 5 and np.any(dist[5:]):
        raise ValueError("the independent renderer handles OpenCV's 5-coefficient model only")
    dist = np.pad(dist[:5], (0, 5 - min(dist.size, 5)))
    w, h = image_size
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    fx, fy, cx, cy, skew = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    rays = np.empty((supersample * supersample, h, w, 2), np.float32)
    columns, rows = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    for j, dy in enumerate(offsets):
        for i, dx in enumerate(offsets):
            yd = (rows + dy - cy) / fy
            xd = (columns + dx - cx - skew * yd) / fx
            x, y = undistort(xd, yd, dist)
            rays[j * supersample + i, ..., 0], rays[j * supersample + i, ..., 1] = x, y
    return rays


def render(
    rays: np.ndarray,
    T_cam_board: tuple[np.ndarray, np.ndarray],
    texture: BoardTexture,
    settings: RenderSettings,
    rng: np.random.Generator,
    window: tuple[int, int, int, int] | None = None,
) -> np.ndarray:
    """(H, W) uint8: the board at T_cam_board = (R (3, 3), t (3,) metres) seen through the rays of `sample_rays`.
    `window` (x0, y0, x1, y1), when given, is where the paper can be (the caller's bound): only those pixels are
    sampled, the others are the background (a saving, not an approximation, when the bound holds)."""
    s2, h, w, _ = rays.shape
    x0, y0, x1, y1 = window if window is not None else (0, 0, w, h)
    if x1 <= x0 or y1 <= y0:
        x0, y0, x1, y1 = 0, 0, 1, 1
    sub = np.ascontiguousarray(rays[:, y0:y1, x0:x1]).reshape(-1, 1, 2)
    R, t = T_cam_board
    M = np.column_stack([R[:, 0], R[:, 1], t])  # board (X, Y, 1) -> ray (x, y, 1), up to scale
    to_picture = np.array(
        [[texture.px_per_m, 0, texture.origin_px], [0, texture.px_per_m, texture.origin_px], [0, 0, 1]]
    )
    G = to_picture @ np.linalg.inv(M)  # ray (x, y, 1) -> picture (u, v, 1), up to a scale of 1 / depth
    picture = cv2.perspectiveTransform(sub, G).reshape(s2 * (y1 - y0), x1 - x0, 2)
    inverse_depth = (sub.reshape(-1, 2) @ G[2, :2].astype(np.float32) + np.float32(G[2, 2])).reshape(picture.shape[:2])
    picture[inverse_depth <= 1e-9] = -10.0  # the plane is met behind the camera: background
    samples = cv2.remap(
        texture.image, picture, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=settings.background
    )
    image = np.full((h, w), settings.background, np.float32)
    image[y0:y1, x0:x1] = samples.reshape(s2, y1 - y0, x1 - x0).mean(axis=0)
    if settings.blur_sigma_px > 0:
        image = cv2.GaussianBlur(image, (0, 0), settings.blur_sigma_px, borderType=cv2.BORDER_REPLICATE)
    image = image + rng.normal(0.0, settings.read_noise_grey, image.shape)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def _self_check() -> dict:
    """Undistortion round trip on a strong lens and the detector's corner error on a few rendered poses."""
    from calibrate.detect import detect_board
    from rig.boards import BoardSpec
    from rig.geometry.transforms import rotation_about_axis

    K = np.array([[600.0, 0, 322.0], [0, 601.0, 238.0], [0, 0, 1]])
    dist = np.array([-0.30, 0.12, 1e-3, -8e-4, -0.02])
    rng = np.random.default_rng(0)
    xn, yn = rng.uniform(-0.5, 0.5, 10000), rng.uniform(-0.4, 0.4, 10000)
    xd, yd = distort(xn, yn, dist)
    ux, uy = undistort(xd, yd, dist)
    projected = cv2.projectPoints(np.column_stack([xn, yn, np.ones_like(xn)]), np.zeros(3), np.zeros(3), K, dist)[0]
    ours = np.column_stack([K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]])
    spec = BoardSpec(squares_x=10, squares_y=7, square_m=0.04, marker_m=0.03)
    settings = RenderSettings()
    texture = board_texture(spec, settings)
    size = (640, 480)
    rays = sample_rays(K, dist, size, settings.supersample)
    board = spec.chessboard_corners()
    errors = []
    for tilt in (0.0, 20.0, 40.0):
        R = rotation_about_axis(np.array([1.0, 0.3, 0.0]) / np.hypot(1, 0.3), np.radians(tilt))
        t = np.array([0.0, 0.0, 0.75]) - R @ board.mean(axis=0)
        image = render(rays, (R, t), texture, settings, rng)
        detection = detect_board(image, spec)
        truth = cv2.projectPoints(board[detection.ids], cv2.Rodrigues(R)[0], t, K, dist)[0].reshape(-1, 2)
        errors.append(detection.corners - truth)
    e = np.concatenate(errors)
    return {
        "check": "charuco_render",
        "distort_vs_cv2_projectPoints_max_px": float(np.abs(ours - projected.reshape(-1, 2)).max()),
        "undistort_round_trip_max": float(max(np.abs(ux - xn).max(), np.abs(uy - yn).max())),
        "corners_detected": len(e),
        "corner_rms_px": round(float(np.sqrt(np.mean(np.sum(e**2, axis=1)))), 4),
        "corner_mean_offset_px": np.round(e.mean(axis=0), 4).tolist(),
    }


if __name__ == "__main__":
    print(json.dumps(_self_check()))
