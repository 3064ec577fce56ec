"""Dense optical flow between two views: one interface over OpenCV's methods.

`compute_flow(reference, image, method)` returns F on the reference's pixel grid with reference(x) ≈ image(x + F(x)),
so `cv2.remap(image, x + F[..., 0], y + F[..., 1], ...)` backward-warps `image` into the reference's geometry (the
light field morphable model's correspondence fields S).

Measured with bench/flow.py at 320x240 on the 2-core development VM (Intel Xeon, OpenCV 5.1 with 2 threads, other
jobs running beside it: times vary up to 2x between runs). ms: mean wall time per call; EPE: end-point error, mean /
95th percentile, px. "smooth": a textured image warped by low-frequency sinusoids (≤ 4 px) plus a global shift, drawn
at 4x and area-averaged so its truth is exact (the pair of tests/pipeline/test_flow.py). "head": two neighbouring sim
cameras (r2c3 → r2c4, 6 cm apart, motion 9-20 px) rendering sim person 12, with sensor noise and per-camera colour
gains, the true flow from the rendered depth, scored on the head pixels visible in both views.

    method                   ms     smooth EPE      head EPE
    dis (medium, default)     8     0.106 / 0.27    0.61 / 1.8
    dis fast / ultrafast    3 / 1.5 0.39 / 0.92     1.3 / 2.6 (fast)
    deepflow                230     0.046 / 0.11    0.35 / 1.2
    farneback                50     0.102 / 0.22    8.4 / 20   (fails: large motion over the flat backdrop)
    lk (default)             50     0.065 / 0.15    0.46 / 1.4
    lk, every pixel tracked 1000    0.085 / 0.19    0.68 / 2.4
    lk, no forward-backward  40     0.094 / 0.14    2.0 / 8.7

DIS medium is the default: fastest, and good enough on both. DeepFlow is the most accurate everywhere at ~30x the
cost. Farneback is accurate for small motion of textured content, but where a large motion crosses untextured regions
it breaks down (on the head pair, and on one head view merely translated by 4-18 px: EPE 0.9-5 px).

"lk" is the paper's multi-resolution Lucas-Kanade made dense: pyramidal LK (OpenCV's calcOpticalFlowPyrLK, 7x7 window,
pyramid levels 0..3, i.e. 1/1 to 1/8 scale, 30 iterations or 0.01 px per level) tracked from a grid of reference
pixels every 4 px; a track is kept only if tracking back from where it landed returns within 0.5 px of its start
(forward-backward check); lost nodes take the Gaussian-weighted mean of good nodes within ~2 nodes, else the nearest
good node; bilinear interpolation then gives every pixel. Measured against this: tracking every pixel was ~20x slower
and less accurate on smooth motion (the interpolation averages LK's per-window noise); it gained only at a motion
discontinuity (a disc moving over a background: EPE 0.056 vs 0.067 px). Without the forward-backward check, tracks in
the untextured backdrop and hair "succeed" with wrong motions and bleed into the face (head EPE 2.0 vs 0.46 px).
Windows of 5, 9, 11, 15 and 21 px with the check: 7 was best on the smooth and head pairs, 5 on a shorter-wavelength
(40-80 px) warp (0.20 vs 0.23 px).
"""

from __future__ import annotations

import functools
import os
import threading
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np

from rig.errors import ConfigError

FLOW_METHODS = ("dis", "deepflow", "lk", "farneback")
DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}

# Farneback: 5 pyramid levels at scale 0.5, 15 px averaging window, 5 iterations per level, 7-pixel polynomial
# neighbourhood (sigma 1.5), Gaussian window. Against OpenCV's sample settings (3 levels, 3 iterations, poly_n 5,
# ~20 ms): EPE 0.102 vs 0.115 px on the smooth warp, 0.31 vs 0.49 on a 40-80 px wavelength warp, 0.063 vs 0.077 at a
# moving disc's edges, for ~2.5x the time.
FARNEBACK_PARAMETERS = {
    "pyr_scale": 0.5,
    "levels": 5,
    "winsize": 15,
    "iterations": 5,
    "poly_n": 7,
    "poly_sigma": 1.5,
    "flags": cv2.OPTFLOW_FARNEBACK_GAUSSIAN,
}

LK_WINDOW_PX = 7
LK_PYRAMID_LEVELS = 3  # 0-based top level: 4 levels, 1/1 .. 1/8 scale
LK_GRID_STEP_PX = 4
LK_FORWARD_BACKWARD_PX = 0.5
_LK_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
_FILL_SIGMA_NODES = 2.0  # Gaussian support (in grid nodes) of the neighbour average that fills lost LK nodes

_local = threading.local()


def compute_flow(
    reference: np.ndarray, image: np.ndarray, method: str = "dis", *, preset: str | None = None
) -> np.ndarray:
    """Dense flow from `reference` to `image`.

    reference, image: (H, W, 3) BGR or (H, W) grey, float32/float64 in [0, 1] or uint8, both the same size.
    method: one of FLOW_METHODS. preset: DIS only, one of DIS_PRESETS (default "medium").
    Returns F: (H, W, 2) float32 pixels on the reference grid, F[..., 0] = dx, F[..., 1] = dy, such that
    reference(x, y) ≈ image(x + F[y, x, 0], y + F[y, x, 1]).
    Raises ConfigError for mismatched sizes, unsupported images, an unknown method or preset.
    """
    if method not in FLOW_METHODS:
        raise ConfigError(f"unknown optical flow method {method!r}; choose one of {', '.join(FLOW_METHODS)}")
    if preset is not None and method != "dis":
        raise ConfigError(f"optical flow preset {preset!r} applies to method 'dis' only, not {method!r}")
    if preset is not None and preset not in DIS_PRESETS:
        raise ConfigError(f"unknown DIS preset {preset!r}; choose one of {', '.join(DIS_PRESETS)}")
    reference_grey, image_grey = _grey_pair(reference, image)
    if method == "dis":
        name = preset or "medium"
        dis = _cached(("dis", name), lambda: cv2.DISOpticalFlow_create(DIS_PRESETS[name]))
        # OpenCV's DIS lowers its finest scale for good when an image is too small for it (a 32x24 image takes it
        # from 1 to 0), which would change every later flow of the cached object: the preset's scale every call
        dis.setFinestScale(_dis_finest_scale(name))
        flow = dis.calc(reference_grey, image_grey, None)
    elif method == "deepflow":
        flow = _cached(("deepflow",), cv2.optflow.createOptFlow_DeepFlow).calc(reference_grey, image_grey, None)
    elif method == "farneback":
        flow = cv2.calcOpticalFlowFarneback(reference_grey, image_grey, None, **FARNEBACK_PARAMETERS)
    else:
        flow = _lucas_kanade(reference_grey, image_grey)
    return np.ascontiguousarray(flow, dtype=np.float32)


def lucas_kanade_flow(
    reference: np.ndarray,
    image: np.ndarray,
    *,
    window_px: int = LK_WINDOW_PX,
    pyramid_levels: int = LK_PYRAMID_LEVELS,
    grid_step_px: int = LK_GRID_STEP_PX,
    forward_backward_px: float | None = LK_FORWARD_BACKWARD_PX,
) -> np.ndarray:
    """Dense multi-resolution Lucas-Kanade flow (the "lk" method) with its settings exposed.

    reference, image: as for compute_flow. window_px: LK window side (odd, ≥ 3). pyramid_levels: highest 0-based
    pyramid level (0 = no pyramid). grid_step_px: spacing of the tracked reference pixels (1 = every pixel).
    forward_backward_px: keep a track only if tracking back returns within this many pixels (None: no check).
    Returns (H, W, 2) float32 flow, convention as compute_flow.
    """
    if window_px < 3 or window_px % 2 == 0:
        raise ConfigError(f"Lucas-Kanade window_px must be odd and at least 3, got {window_px}")
    if grid_step_px < 1 or pyramid_levels < 0:
        raise ConfigError(
            f"Lucas-Kanade grid_step_px must be ≥ 1 and pyramid_levels ≥ 0, got {grid_step_px}, {pyramid_levels}"
        )
    reference_grey, image_grey = _grey_pair(reference, image)
    return _lucas_kanade(reference_grey, image_grey, window_px, pyramid_levels, grid_step_px, forward_backward_px)


def to_grey_uint8(image: np.ndarray, name: str = "image") -> np.ndarray:
    """(H, W) uint8 grey of an (H, W, 3) BGR or (H, W) grey image, uint8 or float in [0, 1] (clipped, rounded)."""
    image = np.asarray(image)
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3) or min(image.shape[:2]) < 1:
        raise ConfigError(f"optical flow {name} must be (H, W, 3) BGR or (H, W) grey, got shape {image.shape}")
    if image.dtype == np.uint8:
        grey = image
    elif np.issubdtype(image.dtype, np.floating):
        grey = np.clip(np.rint(image.astype(np.float32) * 255.0), 0, 255).astype(np.uint8)
    else:
        raise ConfigError(f"optical flow {name} must be uint8 or float in [0, 1], got dtype {image.dtype}")
    if grey.ndim == 3:
        grey = cv2.cvtColor(grey, cv2.COLOR_BGR2GRAY)
    return np.ascontiguousarray(grey)


def _grey_pair(reference: np.ndarray, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    reference_shape, image_shape = np.shape(reference), np.shape(image)
    if reference_shape[:2] != image_shape[:2]:
        raise ConfigError(
            f"optical flow needs images of one size: reference is {reference_shape}, image is {image_shape}"
        )
    return to_grey_uint8(reference, "reference"), to_grey_uint8(image, "image")


@functools.cache
def _dis_finest_scale(preset: str) -> int:
    """The finest scale a fresh DIS object of `preset` starts with."""
    return int(cv2.DISOpticalFlow_create(DIS_PRESETS[preset]).getFinestScale())


def _cached(key: tuple[str, ...], factory: Callable[[], Any]) -> Any:
    """One OpenCV flow object per key, per process and thread (the objects keep per-call buffers, so they are
    shared by neither threads nor forked workers)."""
    if getattr(_local, "pid", None) != os.getpid():
        _local.pid = os.getpid()
        _local.objects = {}
    objects: dict[tuple[str, ...], Any] = _local.objects
    if key not in objects:
        objects[key] = factory()
    return objects[key]


def _lucas_kanade(
    reference: np.ndarray,
    image: np.ndarray,
    window_px: int = LK_WINDOW_PX,
    pyramid_levels: int = LK_PYRAMID_LEVELS,
    grid_step_px: int = LK_GRID_STEP_PX,
    forward_backward_px: float | None = LK_FORWARD_BACKWARD_PX,
) -> np.ndarray:
    """Pyramidal LK from grid nodes of the (H, W) uint8 reference into the (H, W) uint8 image, filled and
    interpolated to (H, W, 2) float32."""
    height, width = reference.shape
    xs = np.unique(np.r_[np.arange(0, width, grid_step_px), width - 1]).astype(np.float32)
    ys = np.unique(np.r_[np.arange(0, height, grid_step_px), height - 1]).astype(np.float32)
    grid_x, grid_y = np.meshgrid(xs, ys)
    start = np.stack([grid_x.ravel(), grid_y.ravel()], axis=1).reshape(-1, 1, 2)
    window = (window_px, window_px)
    end, found, _ = cv2.calcOpticalFlowPyrLK(
        reference, image, start, None, winSize=window, maxLevel=pyramid_levels, criteria=_LK_CRITERIA
    )
    good = found.ravel().astype(bool)
    if forward_backward_px is not None:
        back, found_back, _ = cv2.calcOpticalFlowPyrLK(
            image, reference, end, None, winSize=window, maxLevel=pyramid_levels, criteria=_LK_CRITERIA
        )
        returned = np.linalg.norm((back - start).reshape(-1, 2), axis=1) < forward_backward_px
        good &= found_back.ravel().astype(bool) & returned
    nodes = _fill_lost((end - start).reshape(len(ys), len(xs), 2), good.reshape(len(ys), len(xs)))
    if grid_step_px == 1:
        return nodes
    node_x = np.interp(np.arange(width), xs, np.arange(len(xs))).astype(np.float32)
    node_y = np.interp(np.arange(height), ys, np.arange(len(ys))).astype(np.float32)
    map_x, map_y = np.meshgrid(node_x, node_y)
    return cv2.remap(nodes, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _fill_lost(flow: np.ndarray, good: np.ndarray) -> np.ndarray:
    """Replace the flow at lost nodes (good False) of (h, w, 2) `flow` by a Gaussian-weighted average of the good
    nodes nearby, or by the nearest good node where none is near; all lost gives zero flow."""
    flow = flow.astype(np.float32)
    if good.all():
        return flow
    if not good.any():
        return np.zeros_like(flow)
    weight = good.astype(np.float32)
    total = cv2.GaussianBlur(flow * weight[..., None], (0, 0), _FILL_SIGMA_NODES, borderType=cv2.BORDER_REPLICATE)
    support = cv2.GaussianBlur(weight, (0, 0), _FILL_SIGMA_NODES, borderType=cv2.BORDER_REPLICATE)
    near = support > 1e-3
    averaged = total / np.where(near, support, 1.0)[..., None]
    from scipy import ndimage  # here, not at the module's top: its import was 0.35 s of every `rig match` process

    _, (row, col) = ndimage.distance_transform_edt(~good, return_indices=True)
    nearest = flow[row, col]
    filled = np.where(near[..., None], averaged, nearest)
    return np.where(good[..., None], flow, filled).astype(np.float32)
