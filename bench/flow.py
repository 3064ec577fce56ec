"""Benchmark: the optical-flow methods of pipeline.flow at 320x240. Prints one JSON object.

    python bench/flow.py [--repeats 5] [--no-head]

Cases: "smooth_warp", a textured image warped by low-frequency sinusoids (≤ 4 px) plus a global shift (the same
construction as tests/pipeline/test_flow.py), scored on the pixels whose true match lies inside the image; and
"sim_head_pair", two neighbouring sim cameras (r2c3 → r2c4) rendering sim person 12 with sensor noise and per-camera
colour gains, the true flow from the rendered depth and the true cameras, scored on the head pixels visible in both
views. Figures per method and case: mean (and fastest) wall time and mean CPU time per call after one warm-up
call, and end-point error (mean and 95th percentile, px). The 1x warp is drawn at 4x and area-averaged, so its truth
is exact to < 0.01 px. Besides the four methods: DIS's faster presets, and two Lucas-Kanade variants (every pixel
tracked; no forward-backward check) that show why "lk" is built as it is.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import machine, peak_rss_mb

WIDTH, HEIGHT = 320, 240


SUPERSAMPLING = 4  # the synthetic pair is drawn and warped at 4x, then area-averaged: exact to < 0.01 px


def textured_image(rng: np.random.Generator, height: int, width: int, scale: int = 1) -> np.ndarray:
    """(height, width) float32 in [0, 1] drawn at `scale` x its pixel size (lengths below are in 1x pixels): two
    scales of blurred noise (sigma 1.5 and 6 px) plus a few soft-edged discs and rectangles."""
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


def smooth_field(x: np.ndarray, y: np.ndarray, shift: tuple[float, float] = (1.5, -1.0)) -> np.ndarray:
    """(..., 2) float32 px at pixel positions x, y (px) of a WIDTH x HEIGHT image: a global shift plus low-frequency
    sinusoids (wavelengths 160-560 px) of up to 4 px."""
    dx = 2.4 * np.sin(2 * np.pi * x / WIDTH + 0.3) * np.cos(1.4 * np.pi * y / HEIGHT)
    dx += 1.6 * np.sin(4 * np.pi * (x + y) / (WIDTH + HEIGHT))
    dy = 2.4 * np.cos(1.6 * np.pi * x / WIDTH) * np.sin(2.4 * np.pi * y / HEIGHT + 0.5)
    dy += 1.6 * np.cos(4 * np.pi * (x - y) / (WIDTH + HEIGHT))
    return np.stack([shift[0] + dx, shift[1] + dy], axis=-1).astype(np.float32)


def warped_pair(
    field: Callable[[np.ndarray, np.ndarray], np.ndarray], seed: int = 0, margin: int = 16
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """reference, image: (H, W) float32 in [0, 1], with reference(x) = image(x + F(x)) for the true flow
    F = field(x, y) (H, W, 2) float32 px. Both are drawn at SUPERSAMPLING x, the reference warped there, then
    area-averaged to 1x, so interpolation errors stay far below the flow methods' errors."""
    s = SUPERSAMPLING
    big = textured_image(np.random.default_rng(seed), s * (HEIGHT + 2 * margin), s * (WIDTH + 2 * margin), s)
    v, u = np.mgrid[0 : s * HEIGHT, 0 : s * WIDTH].astype(np.float32)
    fine_flow = field((u - (s - 1) / 2) / s, (v - (s - 1) / 2) / s)  # at each fine pixel's 1x position
    fine_reference = cv2.remap(
        big, u + s * margin + s * fine_flow[..., 0], v + s * margin + s * fine_flow[..., 1], cv2.INTER_CUBIC
    )
    image = big[s * margin : s * (margin + HEIGHT), s * margin : s * (margin + WIDTH)]
    y, x = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float32)
    return (
        np.clip(cv2.resize(fine_reference, (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA), 0.0, 1.0),
        cv2.resize(image, (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA),
        field(x, y),
    )


def smooth_warp_pair(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """reference, image, true flow as warped_pair for smooth_field; valid (H, W) bool: the true match lies inside
    the image."""
    reference, image, flow = warped_pair(smooth_field, seed)
    y, x = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float32)
    match_x, match_y = x + flow[..., 0], y + flow[..., 1]
    valid = (match_x >= 0) & (match_x <= WIDTH - 1) & (match_y >= 0) & (match_y <= HEIGHT - 1)
    return reference, image, flow, valid


def sim_head_pair(subject: int = 12) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """reference (r2c3), image (r2c4): (H, W, 3) uint8 BGR renders of sim person `subject`; true flow (H, W, 2) float32
    px; valid (H, W) bool: a head pixel of the reference whose surface point is visible in the image."""
    from rig.config import RigConfig
    from sim.rig import build_sim_rig

    config = RigConfig().with_updates(cameras={"width": WIDTH, "height": HEIGHT})
    views = {str(view): view for view in config.views}
    devices = build_sim_rig(config, "person", subject)
    try:
        frames = [devices.cameras[views[name]].trigger().wait(120) for name in ("r2c3", "r2c4")]
        cameras = [devices.ground_truth.array.cameras[views[name]].camera for name in ("r2c3", "r2c4")]
    finally:
        devices.close()
    depth_a, depth_b = (frame.truth["depth"] for frame in frames)
    y, x = np.mgrid[0:HEIGHT, 0:WIDTH]
    pixels = np.stack([x.ravel(), y.ravel()], axis=1).astype(np.float64)
    surface = depth_a.ravel() > 0
    points_rig = cameras[0].T_cam_rig.inverse().apply(cameras[0].unproject(pixels[surface], depth_a.ravel()[surface]))
    matches, z_b = cameras[1].project(points_rig)
    flow = np.zeros((HEIGHT * WIDTH, 2))
    flow[surface] = np.nan_to_num(matches - pixels[surface])
    inside = np.isfinite(matches).all(axis=1)
    inside &= (matches[:, 0] >= 0) & (matches[:, 0] <= WIDTH - 1) & (matches[:, 1] >= 0) & (matches[:, 1] <= HEIGHT - 1)
    nearest = np.rint(np.nan_to_num(matches)).astype(int).clip(0, [WIDTH - 1, HEIGHT - 1])
    seen_depth = depth_b[nearest[:, 1], nearest[:, 0]]
    visible = inside & (seen_depth > 0) & (np.abs(seen_depth - z_b) < 0.01)  # not occluded: same depth within 1 cm
    valid = np.zeros(HEIGHT * WIDTH, bool)
    valid[surface] = visible
    return (
        frames[0].image,
        frames[1].image,
        flow.reshape(HEIGHT, WIDTH, 2).astype(np.float32),
        valid.reshape(HEIGHT, WIDTH),
    )


def measure(run: Callable[[], np.ndarray], truth: np.ndarray, valid: np.ndarray, repeats: int) -> dict[str, float]:
    """Mean and fastest wall-clock ms per call after one warm-up call, mean CPU ms per call (all of this process's
    threads), and the EPE (px) of the last call on the valid pixels."""
    run()
    seconds = []
    cpu_started = time.process_time()
    for _ in range(repeats):
        started = time.perf_counter()
        flow = run()
        seconds.append(time.perf_counter() - started)
    cpu_seconds = time.process_time() - cpu_started
    error = np.linalg.norm(flow - truth, axis=2)[valid]
    return {
        "ms": round(1000 * float(np.mean(seconds)), 1),
        "ms_min": round(1000 * min(seconds), 1),
        "cpu_ms": round(1000 * cpu_seconds / repeats, 1),
        "epe_mean_px": round(float(error.mean()), 4),
        "epe_p95_px": round(float(np.percentile(error, 95)), 3),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per method and case (after a warm-up)")
    parser.add_argument("--no-head", action="store_true", help="skip the sim head pair (needs the sim renderer)")
    args = parser.parse_args()

    from pipeline.flow import FLOW_METHODS, compute_flow, lucas_kanade_flow

    cases = {"smooth_warp": smooth_warp_pair()}
    if not args.no_head:
        cases["sim_head_pair"] = sim_head_pair()
    variants: dict[str, Callable[[np.ndarray, np.ndarray], np.ndarray]] = {
        method: (lambda a, b, method=method: compute_flow(a, b, method)) for method in FLOW_METHODS
    }
    variants["dis_fast"] = lambda a, b: compute_flow(a, b, "dis", preset="fast")
    variants["dis_ultrafast"] = lambda a, b: compute_flow(a, b, "dis", preset="ultrafast")
    variants["lk_every_pixel"] = lambda a, b: lucas_kanade_flow(a, b, grid_step_px=1)
    variants["lk_without_forward_backward"] = lambda a, b: lucas_kanade_flow(a, b, forward_backward_px=None)

    results: dict = {
        "benchmark": "flow",
        "machine": machine(),
        "load_average_1min_at_start": round(os.getloadavg()[0], 2),  # other work on the machine skews the times
        "opencv": cv2.__version__,
        "opencv_threads": cv2.getNumThreads(),
        "image_size": [WIDTH, HEIGHT],
        "repeats": args.repeats,
        "cases": {
            name: {
                "valid_pixels": int(valid.sum()),
                "true_flow_max_px": round(float(np.linalg.norm(truth, axis=2)[valid].max()), 2),
            }
            for name, (_, _, truth, valid) in cases.items()
        },
        "methods": {},
    }
    for variant, run in variants.items():
        results["methods"][variant] = {
            name: measure(lambda run=run, a=a, b=b: run(a, b), truth, valid, args.repeats)
            for name, (a, b, truth, valid) in cases.items()
        }
    results["issue_reference_smooth_warp"] = {
        "dis": {"ms": 18, "epe_mean_px": 0.10},
        "deepflow": {"ms": 462, "epe_mean_px": 0.047},
        "farneback": {"ms": 20, "epe_mean_px": 0.094},
    }
    results["load_average_1min_at_end"] = round(os.getloadavg()[0], 2)
    results["peak_rss_mb"] = round(peak_rss_mb(), 1)
    print(json.dumps(results))


if __name__ == "__main__":
    main()
