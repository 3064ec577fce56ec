"""Optical flow against ground truth: a textured image warped by a known displacement field.

The synthetic pair is drawn and warped at 4x resolution and area-averaged to 320x240 (bench/flow.py builds the same
pair), so its true flow is exact to well under 0.01 px (DeepFlow recovers a pure translation to 0.007 px); warping at
1x with cubic interpolation instead biases the truth by ~0.04 px at quarter-pixel shifts.

EPE bounds are the measured figures (OpenCV 5.1, x86-64) times ~1.5, rounded up: the computation is deterministic, so
the margin is for other OpenCV builds and SIMD paths. All stay well below the 0.5 px a half-pixel convention slip
costs, and far below the ~2|F| (≈ 6 px here) of a flow with the wrong sign or on the wrong grid.
"""

from __future__ import annotations

import multiprocessing
import threading
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor

import cv2
import numpy as np
import pytest

from pipeline.flow import FLOW_METHODS, compute_flow, lucas_kanade_flow
from rig.errors import ConfigError

WIDTH, HEIGHT, SUPERSAMPLING, MARGIN = 320, 240, 4, 16

# method: bounds on the EPE mean and 95th percentile (px) on the smooth warp, over pixels whose match is in the image
SMOOTH_WARP_BOUNDS = {
    "dis": (0.16, 0.40),  # measured 0.106 / 0.268
    "deepflow": (0.07, 0.16),  # measured 0.046 / 0.107
    "lk": (0.10, 0.23),  # measured 0.065 / 0.150
    "farneback": (0.15, 0.33),  # measured 0.102 / 0.219
}
# method: bound on |median flow - shift| and on the mean EPE (px) for a pure translation, 8 px border excluded
TRANSLATION_BOUNDS = {
    "dis": (0.065, 0.086),  # measured: median off by 0.041, EPE 0.057 (DIS's patches carry a small bias)
    "deepflow": (0.012, 0.015),  # 0.0062, 0.0073
    "lk": (0.016, 0.04),  # 0.0103, 0.027
    "farneback": (0.012, 0.033),  # 0.0078, 0.022
}


def textured_image(rng: np.random.Generator, height: int, width: int, scale: int) -> np.ndarray:
    """(height, width) float32 in [0, 1] drawn at `scale` x (lengths in 1x px): noise blurred at sigma 1.5 and 6 px,
    plus soft-edged discs and rectangles."""
    fine = cv2.GaussianBlur(rng.random((height, width), dtype=np.float32), (0, 0), 1.5 * scale)
    coarse = cv2.GaussianBlur(rng.random((height, width), dtype=np.float32), (0, 0), 6.0 * scale)
    image = 0.5 + 2.0 * scale * (fine - fine.mean()) + 3.0 * scale * (coarse - coarse.mean())
    shapes = np.zeros((height, width), np.float32)
    for _ in range(8):
        centre = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        level = float(rng.uniform(-0.3, 0.3))
        if rng.random() < 0.5:
            cv2.circle(shapes, centre, int(rng.integers(10, 40)) * scale, level, -1)
        else:
            corner = (centre[0] + int(rng.integers(10, 50)) * scale, centre[1] + int(rng.integers(10, 50)) * scale)
            cv2.rectangle(shapes, centre, corner, level, -1)
    return np.clip(image + cv2.GaussianBlur(shapes, (0, 0), 1.0 * scale), 0.0, 1.0)


def smooth_field(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(..., 2) float32 px: a (1.5, -1) px shift plus sinusoids of wavelength 160-560 px, up to 4 px."""
    dx = 2.4 * np.sin(2 * np.pi * x / WIDTH + 0.3) * np.cos(1.4 * np.pi * y / HEIGHT)
    dx += 1.6 * np.sin(4 * np.pi * (x + y) / (WIDTH + HEIGHT))
    dy = 2.4 * np.cos(1.6 * np.pi * x / WIDTH) * np.sin(2.4 * np.pi * y / HEIGHT + 0.5)
    dy += 1.6 * np.cos(4 * np.pi * (x - y) / (WIDTH + HEIGHT))
    return np.stack([1.5 + dx, -1.0 + dy], axis=-1).astype(np.float32)


def warped_pair(
    field: Callable[[np.ndarray, np.ndarray], np.ndarray], seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """reference, image (H, W) float32 in [0, 1] and the true flow (H, W, 2) px: reference(x) = image(x + F(x))."""
    s = SUPERSAMPLING
    big = textured_image(np.random.default_rng(seed), s * (HEIGHT + 2 * MARGIN), s * (WIDTH + 2 * MARGIN), s)
    v, u = np.mgrid[0 : s * HEIGHT, 0 : s * WIDTH].astype(np.float32)
    fine_flow = field((u - (s - 1) / 2) / s, (v - (s - 1) / 2) / s)
    fine_reference = cv2.remap(
        big, u + s * MARGIN + s * fine_flow[..., 0], v + s * MARGIN + s * fine_flow[..., 1], cv2.INTER_CUBIC
    )
    image = big[s * MARGIN : s * (MARGIN + HEIGHT), s * MARGIN : s * (MARGIN + WIDTH)]
    y, x = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float32)
    return (
        np.clip(cv2.resize(fine_reference, (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA), 0.0, 1.0),
        cv2.resize(image, (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA),
        field(x, y),
    )


def inside(flow: np.ndarray, border: int = 0) -> np.ndarray:
    """(H, W) bool: pixels `border` px clear of the edge whose true match x + F(x) lies inside the image."""
    y, x = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float32)
    match_x, match_y = x + flow[..., 0], y + flow[..., 1]
    valid = (match_x >= 0) & (match_x <= WIDTH - 1) & (match_y >= 0) & (match_y <= HEIGHT - 1)
    valid[:border], valid[HEIGHT - border :], valid[:, :border], valid[:, WIDTH - border :] = False, False, False, False
    return valid


def backward_warp(image: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """`image` brought into the reference's geometry: image(x + F(x)), bilinear."""
    y, x = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float32)
    return cv2.remap(image, x + flow[..., 0], y + flow[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


@pytest.fixture(scope="module")
def smooth_warp() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return warped_pair(smooth_field, seed=0)


@pytest.fixture(scope="module")
def smooth_flows(smooth_warp: tuple[np.ndarray, np.ndarray, np.ndarray]) -> dict[str, np.ndarray]:
    reference, image, _ = smooth_warp
    return {method: compute_flow(reference, image, method) for method in FLOW_METHODS}


def test_the_synthetic_truth_reproduces_the_reference(smooth_warp: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
    """Guards the test data: remapping with the true flow leaves only the 1x bilinear interpolation's residual
    (measured 0.0045, against 0.089 unwarped); a truth off by ~0.1 px would add ~0.0025."""
    reference, image, truth = smooth_warp
    valid = inside(truth, border=2)
    residual = np.abs(backward_warp(image, truth) - reference)[valid].mean()
    unwarped = np.abs(image - reference)[valid].mean()
    assert residual < 0.006 < 0.06 < unwarped


@pytest.mark.parametrize("method", FLOW_METHODS)
def test_flow_recovers_a_smooth_warp(
    method: str, smooth_warp: tuple[np.ndarray, np.ndarray, np.ndarray], smooth_flows: dict[str, np.ndarray]
) -> None:
    _, _, truth = smooth_warp
    flow = smooth_flows[method]
    assert flow.shape == (HEIGHT, WIDTH, 2) and flow.dtype == np.float32
    error = np.linalg.norm(flow - truth, axis=2)[inside(truth)]
    mean_bound, p95_bound = SMOOTH_WARP_BOUNDS[method]
    assert error.mean() < mean_bound, f"{method}: EPE {error.mean():.4f} px"
    assert np.percentile(error, 95) < p95_bound, f"{method}: EPE p95 {np.percentile(error, 95):.3f} px"


@pytest.mark.parametrize("method", FLOW_METHODS)
def test_remapping_the_image_with_the_flow_reproduces_the_reference(
    method: str, smooth_warp: tuple[np.ndarray, np.ndarray, np.ndarray], smooth_flows: dict[str, np.ndarray]
) -> None:
    """The binding convention: cv2.remap(image, x + F_x, y + F_y) brings `image` into the reference's geometry."""
    reference, image, truth = smooth_warp
    valid = inside(truth, border=8)
    residual = np.abs(backward_warp(image, smooth_flows[method]) - reference)[valid].mean()
    with_truth = np.abs(backward_warp(image, truth) - reference)[valid].mean()
    with_opposite = np.abs(backward_warp(image, -smooth_flows[method]) - reference)[valid].mean()
    # measured: 0.0047-0.0055 with the computed flow, 0.0045 with the truth, 0.113 with the flow's negative
    assert residual < 1.6 * with_truth
    assert with_opposite > 10 * with_truth


SHIFT = np.float32([2.25, -1.75])


@pytest.fixture(scope="module")
def translation() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return warped_pair(lambda x, y: np.broadcast_to(SHIFT, (*np.shape(x), 2)), seed=1)


@pytest.mark.parametrize("method", FLOW_METHODS)
def test_flow_of_a_pure_translation(method: str, translation: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
    reference, image, truth = translation
    shift = SHIFT
    flow = compute_flow(reference, image, method)
    interior = inside(truth, border=8)
    median_bound, mean_bound = TRANSLATION_BOUNDS[method]
    median_error = np.abs(np.median(flow[interior], axis=0) - shift).max()
    assert median_error < median_bound, f"{method}: median flow {np.median(flow[interior], axis=0)} for {shift}"
    error = np.linalg.norm(flow - shift, axis=2)[interior].mean()
    assert error < mean_bound, f"{method}: EPE {error:.4f} px"


def test_colour_float_and_uint8_inputs_agree(smooth_warp: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
    reference, image, _ = smooth_warp
    grey = compute_flow(reference, image, "dis")
    colour = compute_flow(np.dstack([reference] * 3), np.dstack([image] * 3), "dis")
    as_uint8 = compute_flow(*(np.rint(a * 255).astype(np.uint8) for a in (reference, image)), "dis")
    np.testing.assert_array_equal(colour, grey)
    np.testing.assert_array_equal(as_uint8, grey)


def test_dis_presets_trade_accuracy_for_speed(smooth_warp: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
    reference, image, truth = smooth_warp
    valid = inside(truth)
    errors = {
        preset: np.linalg.norm(compute_flow(reference, image, "dis", preset=preset) - truth, axis=2)[valid].mean()
        for preset in ("ultrafast", "fast", "medium")
    }
    np.testing.assert_array_equal(
        compute_flow(reference, image, "dis", preset="medium"), compute_flow(reference, image)
    )
    assert errors["medium"] < errors["fast"] < 0.6 and errors["ultrafast"] < 0.6  # measured 0.11, 0.38, 0.41


def test_lucas_kanade_settings(smooth_warp: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
    reference, image, truth = smooth_warp
    np.testing.assert_array_equal(lucas_kanade_flow(reference, image), compute_flow(reference, image, "lk"))
    every_pixel = lucas_kanade_flow(reference, image, grid_step_px=1)
    error = np.linalg.norm(every_pixel - truth, axis=2)[inside(truth)].mean()
    assert error < 0.13  # measured 0.085
    for bad in ({"window_px": 6}, {"window_px": 1}, {"grid_step_px": 0}, {"pyramid_levels": -1}):
        with pytest.raises(ConfigError, match="Lucas-Kanade"):
            lucas_kanade_flow(reference, image, **bad)


@pytest.mark.parametrize("method", FLOW_METHODS)
def test_textureless_images_give_finite_zero_flow(method: str) -> None:
    flat = np.full((HEIGHT, WIDTH), 0.5, np.float32)
    flow = compute_flow(flat, flat, method)
    assert flow.shape == (HEIGHT, WIDTH, 2) and np.isfinite(flow).all() and np.abs(flow).max() < 1e-3


def test_mismatched_sizes_are_refused_naming_both_shapes() -> None:
    with pytest.raises(ConfigError, match=r"\(240, 320, 3\).*\(120, 160, 3\)"):
        compute_flow(np.zeros((240, 320, 3), np.float32), np.zeros((120, 160, 3), np.float32))


def test_unknown_method_lists_the_choices() -> None:
    image = np.zeros((24, 32), np.float32)
    with pytest.raises(ConfigError, match="raft") as error:
        compute_flow(image, image, "raft")
    assert all(method in str(error.value) for method in FLOW_METHODS)


@pytest.mark.parametrize(
    ("image", "method", "preset", "match"),
    [
        (np.zeros((24, 32, 4), np.float32), "dis", None, "shape"),
        (np.zeros((24,), np.float32), "dis", None, "shape"),
        (np.zeros((24, 32), np.int32), "dis", None, "dtype"),
        (np.zeros((24, 32), np.float32), "dis", "slow", "preset"),
        (np.zeros((24, 32), np.float32), "farneback", "fast", "dis"),
    ],
)
def test_bad_inputs_are_refused(image: np.ndarray, method: str, preset: str | None, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        compute_flow(image, image, method, preset=preset)


def _flow_in_worker(pair: tuple[np.ndarray, np.ndarray], method: str) -> np.ndarray:
    return compute_flow(*pair, method)


def test_flow_is_the_same_in_worker_processes_and_threads(
    smooth_warp: tuple[np.ndarray, np.ndarray, np.ndarray], smooth_flows: dict[str, np.ndarray]
) -> None:
    """The cached DIS object (created above in this process) is neither shared with forked workers nor threads."""
    pair = smooth_warp[:2]
    methods = ["dis", "lk", "dis", "lk"]
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("fork")) as pool:
        in_workers = list(pool.map(_flow_in_worker, [pair] * len(methods), methods))
    for method, flow in zip(methods, in_workers, strict=True):
        np.testing.assert_array_equal(flow, smooth_flows[method])
    in_threads: list[np.ndarray | None] = [None] * 4
    threads = [
        threading.Thread(target=lambda k=k: in_threads.__setitem__(k, compute_flow(*pair, "dis"))) for k in range(4)
    ]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    for flow in in_threads:
        np.testing.assert_array_equal(flow, smooth_flows["dis"])


def test_a_tiny_image_does_not_change_later_flows(smooth_warp: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
    """OpenCV's DIS lowers its finest scale for an image too small for it and keeps it: the cached object must not
    carry that into the next, larger flow."""
    reference, image = smooth_warp[:2]
    before = compute_flow(reference, image, "dis")
    tiny = cv2.resize(np.asarray(reference), (32, 24), interpolation=cv2.INTER_AREA)
    compute_flow(tiny, tiny, "dis")
    np.testing.assert_array_equal(compute_flow(reference, image, "dis"), before)
