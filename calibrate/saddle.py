"""Sub-pixel refinement of X-junctions (a chessboard's saddle corners) by a quadratic fit to the blurred image.

Around a saddle the blurred intensity is, to second order, I(x, y) = a x^2 + b xy + c y^2 + d x + e y + f with
4ac - b^2 < 0; its saddle point, where the gradient vanishes, is the corner. `refine_saddles` blurs the image by
SADDLE_BLUR_SIGMA_PX and fits the quadric by weighted least squares to a (2h+1)^2 window centred on each corner's
current estimate (Gaussian weights of sigma 0.7 h), moves to its saddle point and repeats until the step is under
0.002 px (at most 8 times). The window is sampled bilinearly at the estimate, so it stays centred on it: fitting the
pixels as they are, with the weights centred on the estimate instead, was measured worse (640x480 0.032 px against
0.029, 1280x960 0.026 against 0.017, on the renders below). All corners are fitted at once (one gather and one solve
per step).

The window must stay inside the clear area around the junction: on a ChArUco board the markers' black borders lie
(square - marker) / 2 from it, about 5 px for the default board at 640x480, and a window that reaches them pulls the
estimate. `calibrate.detect` takes h from each corner's distance to its nearest decoded marker corner,
`calibrate.aprilgrid` from the tag's size.

Measured on sim renders of the default board (8 poses tilted up to 55 deg x 4 cameras, adaptive anti-aliasing, read
noise 3 grey levels; RMS against the exact projection; OpenCV's ChArUco corners -> this fit, h and sigma swept over
1-5 px and 0.6-1.6 px with a first version that sampled through cv2.remap, which gives the same figures): 640x480
0.089 -> 0.027 px (h 3, sigma 1.0-1.6; 754 corners), 320x240 0.289 -> 0.053 px (h 1-2; 235 corners), 1280x960
0.100 -> 0.016 px (h 5; 768 corners); no fit failed. OpenCV's cornerSubPix run again on the same corners with
windows 2-4 gave 0.083-0.102 px at 640x480: its gradient criterion takes in the marker edges and the anti-aliasing
steps along the square edges, which the fitted quadric averages out.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

SADDLE_BLUR_SIGMA_PX = 1.2  # the Gaussian blur before the fit (1.0-1.6 px measured alike at every size above)
SADDLE_ITERATIONS = 8
SADDLE_TOLERANCE_PX = 0.002
MAX_SADDLE_HALF_PX = 6


def _patches(image: np.ndarray, centres: np.ndarray, half: int) -> np.ndarray:
    """(R, m, m) with m = 2h + 1: `image` sampled bilinearly at each of `centres` (R, 2) + integer offsets -h..h, in
    float64 (cv2.remap quantises sample positions to 1/32 px). Every sample of a patch shares the centre's
    fraction. Cubic convolution (Keys) instead gave the same corners to 0.001 px RMS at every size measured."""
    height, width = image.shape
    base = np.floor(centres).astype(np.int64)
    fx, fy = (centres - base).T
    span = np.arange(-half, half + 2)
    xs = np.clip(base[:, 0, None] + span[None, :], 0, width - 1)
    ys = np.clip(base[:, 1, None] + span[None, :], 0, height - 1)
    block = image[ys[:, :, None], xs[:, None, :]]  # (R, m + 1, m + 1)
    rows = block[:, :-1, :] * (1.0 - fy[:, None, None]) + block[:, 1:, :] * fy[:, None, None]
    return rows[:, :, :-1] * (1.0 - fx[:, None, None]) + rows[:, :, 1:] * fx[:, None, None]


@lru_cache(maxsize=MAX_SADDLE_HALF_PX)
def _fit_matrix(half: int) -> np.ndarray:
    """(6, m*m): the weighted least-squares solve of the quadric's coefficients from a (2h+1)^2 window (the same for
    every corner and step of that h: computed once)."""
    yy, xx = np.mgrid[-half : half + 1, -half : half + 1].astype(np.float64)
    x, y = xx.ravel(), yy.ravel()
    design = np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], axis=1)
    weights = np.exp(-(x * x + y * y) / (2.0 * (0.7 * half) ** 2))
    weighted = design * weights[:, None]
    solve = np.linalg.solve(design.T @ weighted, weighted.T)
    solve.flags.writeable = False  # shared by every caller
    return solve


def _fit_step(image: np.ndarray, centres: np.ndarray, half: int) -> tuple[np.ndarray, np.ndarray]:
    """(step (R, 2) px from each of `centres` (R, 2) to its fitted quadric's saddle point, saddle (R,) bool: the
    quadric is a saddle)."""
    patches = _patches(image, centres, half).reshape(len(centres), -1)
    a, b, c, d, e, _f = _fit_matrix(half) @ patches.T
    det = 4.0 * a * c - b * b
    saddle = det < 0
    safe = np.where(saddle, det, -1.0)
    return np.stack([(b * e - 2.0 * c * d) / safe, (b * d - 2.0 * a * e) / safe], axis=1), saddle


def refine_saddles(
    gray: np.ndarray, corners: np.ndarray, halves: np.ndarray, max_shift_px: float = 1.5
) -> tuple[np.ndarray, np.ndarray]:
    """(refined (N, 2) float64 px, ok (N,) bool) for `corners` (N, 2) px in `gray` (H, W) uint8, fitted over windows
    of half-size `halves` (N,) px (rounded, clipped to 1..MAX_SADDLE_HALF_PX). A corner comes back unchanged with ok
    False where a step's quadric is not a saddle, a step is longer than h in x or y, the corner moves more than
    `max_shift_px` from where it started, or its window (h + 1 px round it) leaves the image. A corner still
    moving after SADDLE_ITERATIONS steps keeps its last estimate (ok True): on noisy junctions 8 and 100 steps gave
    the same corners."""
    corners = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    refined = corners.copy()
    ok = np.zeros(len(corners), dtype=bool)
    if len(corners) == 0:
        return refined, ok
    blurred = cv2.GaussianBlur(gray.astype(np.float64), (0, 0), SADDLE_BLUR_SIGMA_PX)
    halves = np.clip(np.rint(np.asarray(halves, dtype=np.float64).ravel()).astype(int), 1, MAX_SADDLE_HALF_PX)
    height, width = gray.shape
    for half in np.unique(halves):
        members = np.flatnonzero(halves == half)
        estimate = corners[members].copy()
        active = np.ones(len(members), dtype=bool)
        good = np.zeros(len(members), dtype=bool)
        for _ in range(SADDLE_ITERATIONS):
            rows = np.flatnonzero(active)
            if len(rows) == 0:
                break
            base = np.floor(estimate[rows])
            inside = (base.min(axis=1) >= half + 1) & (base[:, 0] + half + 2 <= width - 1)
            inside &= base[:, 1] + half + 2 <= height - 1  # the window and its bilinear taps, unclipped
            step, saddle = _fit_step(blurred, estimate[rows], int(half))
            sane = inside & saddle & (np.abs(step).max(axis=1) <= half)
            estimate[rows[sane]] += step[sane]
            moved = np.linalg.norm(estimate[rows] - corners[members[rows]], axis=1)
            failed = ~sane | (moved > max_shift_px)
            settled = sane & ~failed & (np.abs(step).max(axis=1) < SADDLE_TOLERANCE_PX)
            good[rows[settled]] = True
            active[rows[failed | settled]] = False
        # the last step of an unsettled corner is still a saddle's, within the shift: keep it
        good |= active & (np.linalg.norm(estimate - corners[members], axis=1) <= max_shift_px)
        refined[members[good]] = estimate[good]
        ok[members[good]] = True
    return refined, ok
