"""Dense 2D warps by flow fields: backward warping with validity, flow inversion, forward warping, composition.

Convention (shared with `pipeline.flow`): a flow F is an (H, W, 2) float32 field on a *source grid*; the pixel x of
that grid corresponds to the point x + F(x) of a *target image* (F[..., 0] = dx, F[..., 1] = dy, pixels, pixel
centres at integer coordinates). `backward_warp(target, F)` brings the target into the source grid's geometry.
`forward_warp(values, F)` does the opposite: it moves values given on the source grid to x + F(x), by inverting the
flow (a fixed-point iteration that converges for smooth fields whose Jacobian stays away from folds).

Validity travels with the images: every warp returns an (H, W) float32 weight in [0, 1] that is 0 where a sample
fell outside the image or outside the source's mask (interpolated, so a sample half over the mask's edge weighs
one half). Callers average with these weights instead of letting the background leak into the subject.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

INVERSION_ITERATIONS = 20
TOLERANCE_PX = 0.01
UNSETTLED_SHARE = 0.01


@lru_cache(maxsize=8)
def pixel_grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) float32 x and y coordinates of every pixel centre (read-only, cached)."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    x.setflags(write=False)
    y.setflags(write=False)
    return x, y


@lru_cache(maxsize=8)
def pixel_grid2(height: int, width: int) -> np.ndarray:
    """(H, W, 2) float32 (x, y) of every pixel centre (read-only, cached): a remap map for the identity."""
    x, y = pixel_grid(height, width)
    grid = np.ascontiguousarray(np.stack([x, y], axis=2))
    grid.setflags(write=False)
    return grid


def flow_map(flow: np.ndarray) -> np.ndarray:
    """The (H, W, 2) float32 remap map x + F(x) of a flow."""
    flow = np.asarray(flow, np.float32)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"a flow must be (H, W, 2), got {flow.shape}")
    return pixel_grid2(*flow.shape[:2]) + flow


def sample(image: np.ndarray, map_x: np.ndarray, map_y: np.ndarray | None = None) -> np.ndarray:
    """image (h, w[, C]) sampled bilinearly at (map_x, map_y) (H, W float32 pixels), or at map_x alone when it is
    an (H, W, 2) map; 0 outside the image."""
    image = np.asarray(image)
    if image.dtype == np.float64:
        image = image.astype(np.float32)
    if image.ndim == 3 and image.shape[2] > 4:
        # cv2.remap handles at most 4 channels: sample the rest in groups of four
        parts = [sample(image[..., k : k + 4], map_x, map_y) for k in range(0, image.shape[2], 4)]
        return np.concatenate([p if p.ndim == 3 else p[..., None] for p in parts], axis=2)
    out = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    if image.ndim == 3 and out.ndim == 2:
        out = out[..., None]
    return out


_POINT_COLUMNS = 1024  # cv2.remap maps stay below 32767 per side: N samples are laid out as (N / 1024, 1024)


def sample_points(image: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """(N[, C]) bilinear samples of `image` (h, w[, C], at most 4 channels) at the pixel positions `pixels` (N, 2)
    (x, y), in the image's dtype; beyond the image the nearest edge pixel's value (BORDER_REPLICATE)."""
    image = np.asarray(image)
    n = len(pixels)
    if n == 0:
        return np.zeros((0, *image.shape[2:]), image.dtype)
    rows = -(-n // _POINT_COLUMNS)
    grid = np.zeros((rows * _POINT_COLUMNS, 2), np.float32)
    grid[:n] = pixels
    sampled = cv2.remap(
        image,
        grid[:, 0].reshape(rows, _POINT_COLUMNS),
        grid[:, 1].reshape(rows, _POINT_COLUMNS),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return sampled.reshape(rows * _POINT_COLUMNS, *image.shape[2:])[:n]


def backward_warp(image: np.ndarray, flow: np.ndarray, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """`image` (H', W'[, C]) brought onto the flow's source grid: out(x) = image(x + F(x)).

    mask: optional (H', W') bool/float validity of `image` (e.g. the subject's segmentation). Returns (warped
    (H, W[, C]) float32, weight (H, W) float32 in [0, 1]): 0 where x + F(x) is outside the image or the mask."""
    mapping = flow_map(flow)
    validity = np.ones(np.asarray(image).shape[:2], np.float32) if mask is None else np.asarray(mask, np.float32)
    warped = sample(np.asarray(image, np.float32), mapping)
    weight = sample(validity, mapping)
    return warped, np.clip(weight, 0.0, 1.0)


def invert_flow(flow: np.ndarray, iterations: int = INVERSION_ITERATIONS) -> np.ndarray:
    """G with y + G(y) = x wherever y = x + F(x): the inverse field, on the target grid (same size).

    Fixed point G(y) = -F(y + G(y)), started from -F(y), until fewer than 1 % of the pixels move by more than
    TOLERANCE_PX in a step (at most `iterations` steps). Where y is reached by no x (outside F's image) G continues
    the field smoothly; callers weight those pixels out with the warped validity."""
    flow = np.asarray(flow, np.float32)
    grid = pixel_grid2(*flow.shape[:2])
    inverse = -flow
    for _ in range(iterations):
        # BORDER_REPLICATE: a point mapped outside still sees the nearest edge flow (keeps the iteration stable)
        updated = cv2.remap(flow, grid + inverse, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        np.negative(updated, out=updated)
        # converged when (almost) no pixel moves any more: a few pixels at folds of the field oscillate forever
        converged = float((np.abs(updated - inverse) > TOLERANCE_PX).mean()) < UNSETTLED_SHARE
        inverse = updated
        if converged:
            break
    return inverse


def forward_warp(
    values: np.ndarray, flow: np.ndarray, weight: np.ndarray | None = None, iterations: int = INVERSION_ITERATIONS
) -> tuple[np.ndarray, np.ndarray]:
    """Values on the flow's source grid moved to x + F(x): out(x + F(x)) = values(x). Returns (out (H, W[, C])
    float32, weight (H, W) float32): the source's `weight` (default 1) carried along, 0 where nothing lands."""
    inverse = invert_flow(flow, iterations)
    return backward_warp(values, inverse, weight)


def compose(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """The flow x -> x + first(x) -> y + second(y): first (H, W, 2) on grid A into grid B, second on grid B."""
    along = cv2.remap(
        np.asarray(second, np.float32), flow_map(first), None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    return np.asarray(first, np.float32) + along


def weighted_mean(values: np.ndarray, weights: np.ndarray, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Mean of `values` (..., H, W[, C]) weighted by `weights` (..., H, W) along `axis`; returns (mean, total
    weight). Pixels where every weight is 0 get 0."""
    values = np.asarray(values, np.float32)
    weights = np.asarray(weights, np.float32)
    w = weights[..., None] if values.ndim == weights.ndim + 1 else weights
    total = w.sum(axis=axis)
    mean = (values * w).sum(axis=axis) / np.maximum(total, 1e-6)
    return mean, total[..., 0] if values.ndim == weights.ndim + 1 else total
