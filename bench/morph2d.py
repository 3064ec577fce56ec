"""Benchmark: one view-stage of the 2D morph (pipeline.morph2d: colour + depth of both targets, warped and blended)
against scikit-image's PiecewiseAffineTransform + warp on the same input. Prints one JSON object.

    python bench/morph2d.py [--size 1170x1762] [--pairs 400] [--alpha 0.5] [--repeats 7] [--skip-baseline]

Input (the paper's gnome figures: 1170x1762 images, 390 pairs): sim persons 1 and 2 (sim.heads, one template mesh
deformed, so skin vertex i is the same anatomical point on both) rendered with colour and depth through one
portrait camera 0.8 m in front of the face, the head filling most of the frame as in a photogrammetry photo. Pairs:
`--pairs` skin vertices by farthest-point sampling over the template, the same vertex on both heads (front and back
of the head, so the depth test sorts them into all four classes).

Figures: `prepare_view` once per view (projection, depth test, triangulations); `morph_view` per view-stage at
--alpha: wall time (min and median over --repeats, after one warm-up call) with two threads (the two targets in
parallel, OpenCV on two threads) and with one (OpenCV on one thread, as inside an executor worker, where the
cores run different views), and CPU time; none of it includes saving. The baseline: PiecewiseAffineTransform
estimated from the same vertex positions (output at α -> each target's image) and skimage.transform.warp (order 1)
of colour and depth of both targets, then the same masked blend; timed once. "agreement_psnr_db" compares the two
results' colour where both kept pixels (they differ where scikit-image triangulates the moved positions, we the
target's own, and in its slightly different pixel sampling).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import machine, peak_rss_mb


def render_pair(size: tuple[int, int], pairs: int) -> dict:
    """Colour and depth of sim persons 1 and 2 through one camera, and the spec of `pairs` shared skin vertices."""
    from pipeline.morph_spec import MorphSpec
    from rig.geometry.camera import CameraModel
    from rig.geometry.transforms import look_at
    from sim.heads import make_head
    from sim.render import SceneRenderer

    width, height = size
    focal = height / 2 / np.tan(np.radians(31.0) / 2)  # ~0.45 m of height visible at 0.8 m
    K = np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1.0]])
    pose = look_at(np.array([0.0, -0.8, -0.03]), np.array([0.0, 0.0, -0.03]), up=np.array([0.0, 0.0, 1.0]))
    camera = CameraModel(size, K, np.zeros(5), pose)
    views, skins = [], []
    for subject in (1, 2):
        scene = make_head(subject)
        view = SceneRenderer(scene).render(camera, camera.T_cam_rig, np.eye(3))
        views.append((np.clip(view.color * 255 + 0.5, 0, 255).astype(np.uint8), view.depth))
        skins.append(next(s.mesh for s in scene.surfaces if s.name == "skin"))
    chosen = farthest_points(skins[0].vertices, pairs)
    spec = MorphSpec(skins[0].vertices[chosen], skins[1].vertices[chosen], ["pair"] * len(chosen))
    return {"camera": camera, "source": views[0], "target": views[1], "spec": spec}


def farthest_points(points: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """Indices of `count` points spread by farthest-point sampling."""
    rng = np.random.default_rng(seed)
    chosen = [int(rng.integers(len(points)))]
    distance = np.linalg.norm(points - points[chosen[0]], axis=1)
    for _ in range(count - 1):
        chosen.append(int(np.argmax(distance)))
        distance = np.minimum(distance, np.linalg.norm(points - points[chosen[-1]], axis=1))
    return np.array(chosen)


def cpu_ticks() -> tuple[int, int]:
    """(steal, total) jiffies of all CPUs from /proc/stat (0, 0 where unavailable)."""
    try:
        fields = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    except (OSError, ValueError, IndexError):
        return 0, 0
    return (fields[7] if len(fields) > 7 else 0), sum(fields[:8])


def time_calls(function, repeats: int) -> dict:
    function()  # warm-up: first-touch of buffers and grids
    walls, cpus = [], []
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        function()
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    return {
        "min_ms": 1e3 * min(walls),
        "median_ms": 1e3 * float(np.median(walls)),
        "cpu_median_ms": 1e3 * float(np.median(cpus)),
    }


def baseline(pairs, data: dict, alpha: float) -> tuple[dict, np.ndarray, np.ndarray]:
    """scikit-image: PiecewiseAffineTransform + warp of colour and depth of both targets, the same masked blend."""
    from skimage.transform import PiecewiseAffineTransform, warp

    started = time.perf_counter()
    warped = []
    for mesh, (image, depth) in zip(
        (pairs.source_mesh, pairs.target_mesh), (data["source"], data["target"]), strict=True
    ):
        transform = PiecewiseAffineTransform.from_estimate(mesh.positions(alpha), mesh.own_xy)
        colour = warp(image.astype(np.float32) / 255, transform, order=1, mode="constant", cval=0.0)
        surface = warp(depth, transform, order=1, mode="constant", cval=0.0)
        valid = warp((depth > 0).astype(np.float32), transform, order=1, mode="constant", cval=0.0) >= 0.5
        warped.append((colour, surface, valid))
    (colour_s, depth_s, valid_s), (colour_t, depth_t, valid_t) = warped
    mask = valid_s & valid_t
    image = np.clip(((1 - alpha) * colour_s + alpha * colour_t) * 255 + 0.5, 0, 255).astype(np.uint8) * mask[..., None]
    depth = np.where(mask, (1 - alpha) * depth_s + alpha * depth_t, 0.0).astype(np.float32)
    elapsed = time.perf_counter() - started
    return {"wall_s": elapsed, "warps": 6, "depth_pixels": int(np.count_nonzero(depth))}, image, mask


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", default="1170x1762", help="image size WxH (default: the paper's gnome views)")
    parser.add_argument("--pairs", type=int, default=400)
    parser.add_argument("--alpha", type=float, default=0.5)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--skip-baseline", action="store_true", help="skip scikit-image (about a minute)")
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.lower().split("x"))

    from pipeline.evaluate import masked_psnr
    from pipeline.morph2d import morph_view, prepare_view

    tick = time.perf_counter()
    data = render_pair((width, height), args.pairs)
    render_s = time.perf_counter() - tick
    camera, spec = data["camera"], data["spec"]
    (source_image, source_depth), (target_image, target_depth) = data["source"], data["target"]

    def prepare():
        return prepare_view(spec, camera, source_depth, target_depth, name="bench")

    prepare_timing = time_calls(prepare, max(1, args.repeats // 2))
    pairs = prepare()

    def run(threads: int):
        def call():
            return morph_view(
                pairs, source_image, source_depth, target_image, target_depth, args.alpha, threads=threads
            )

        return call

    steal_start, total_start = cpu_ticks()
    cv2.setNumThreads(2)
    two = time_calls(run(2), args.repeats)
    cv2.setNumThreads(1)
    one = time_calls(run(1), args.repeats)
    steal_end, total_end = cpu_ticks()
    cv2.setNumThreads(2)
    result = run(2)()
    report = {
        "benchmark": "morph2d",
        "image_size": [width, height],
        "pairs": len(spec),
        "pair_classes": pairs.counts,
        "triangles": result.info["triangles"],
        "folded_triangles": result.info["folded_triangles"],
        "alpha": args.alpha,
        "roi": result.info["roi"],
        "mask_pixels": result.info["mask_pixels"],
        "prepare_view": prepare_timing,
        "morph_view_two_threads": two,
        "morph_view_one_thread": one,
        "target_ms": 50.0,
        "render_inputs_s": render_s,
    }
    if not args.skip_baseline:
        timing, image, mask = baseline(pairs, data, args.alpha)
        both = mask & result.mask
        report["skimage_piecewise_affine"] = timing
        report["speedup_vs_skimage"] = timing["wall_s"] * 1e3 / two["median_ms"]
        report["agreement_psnr_db"] = masked_psnr(result.image / np.float32(255), both, image / np.float32(255), both)
        report["agreement_mask_iou"] = float((mask & result.mask).sum() / max((mask | result.mask).sum(), 1))
    report["machine"] = machine()
    report["load_average_1min"] = os.getloadavg()[0]  # other jobs on the machine inflate every figure
    # share of CPU time the hypervisor gave to other guests while morph_view was timed (inflates all of it)
    report["cpu_steal_share"] = (steal_end - steal_start) / max(total_end - total_start, 1)
    report["peak_rss_mb"] = peak_rss_mb()
    print(json.dumps(report))


if __name__ == "__main__":
    main()
