"""Benchmark: joint rig calibration on the simulated 6x8 array against ground truth. Prints one JSON object.

    python bench/calibration.py [--poses 40] [--noise 0.2] [--seed 0] [--drop 0.0] [--opencv-timeout 600]
                                [--fov DEG] [--board 10x7@0.04]

Synthetic board corners are projected through the sim array's exact cameras (`sim.array.build_array`) from random
board poses that cover each camera's whole image (board centre spread past the image edges, strong tilts, a range of
distances), with Gaussian corner noise. `calibrate.solver.calibrate_rig` solves all 48 cameras and every pose; the
figures are the final RMS against its noise floor sigma * sqrt((2N - P) / N), per-camera focal length, principal
point and extrinsic errors (the extrinsics in the reference camera's frame, which is how the estimated rig frame is
aligned to the truth: T_cam_ref = T_cam_rig_true @ inv(T_ref_rig_true)), the largest error in units of the solver's
own standard deviation, and the solve time. Side by side, OpenCV's `cv2.calibrateMultiview` on the complete-board
subset (only the (camera, pose) pairs in which every board corner is visible), with the same figures.

`--fov` gives the sim cameras another horizontal field of view (the default rig has 28 deg; the caliscope USB webcams
in ../shared/data have 70-80 deg) and scales the pose design with it (board distances by tan(14 deg) / tan(fov / 2),
lateral spread by the fov) so the board covers the images the same way. The principal point and the camera
rotation are nearly interchangeable in a narrow lens (a pp shift and a rotation differ by only (x / f)^2 ~ tan^2(fov /
2) at the image edge), so their errors scale like 1 / tan^2(fov / 2); the figures include the solver's own standard
deviations, which the errors follow.

Targets (the calibration issue): RMS within 5 % of the noise floor; focal length within 0.05 %, principal point
within 0.3 px; extrinsics within 0.05 deg and 0.5 mm; solve time for 48 cameras x 40 poses <= 60 s on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
import time
import traceback
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import machine, peak_rss_mb

TARGETS = {
    "rms_vs_floor_rel": 0.05,
    "focal_rel_pct": 0.05,
    "principal_point_px": 0.3,
    "rotation_deg": 0.05,
    "translation_mm": 0.5,
    "solve_s": 60.0,
}

# Board-pose design for the default 28 deg lens (rig frame: x right, y down, z forward from the array; cameras
# converge on (0, 0, 1) m); `scaled_design` adapts it to another lens.
DEFAULT_FOV_DEG = 28.0
POSE_DESIGN = {
    "distance_m": [0.6, 1.3],  # board centre z, uniform
    # board centre x, y uniform in +-(z * tan(a) + margin), a = 0.7 of the cameras' half fov (14 x 10.6 deg): the
    # 0.36 x 0.24 m corner grid then reaches every image edge and corner (see image_coverage) while the far, central
    # poses still give OpenCV complete views
    "lateral_half_fov_deg": [9.93, 7.46],
    "lateral_margin_m": [0.0, 0.0],
    "tilt_deg": [10.0, 40.0],  # tilt magnitude uniform, about a random in-plane axis (board normal off the rig z)
    "roll_deg": [-30.0, 30.0],  # rotation about the board normal, uniform
    "min_corners_per_view": 8,
    # and spanning at least 3 board rows and 3 board columns (a view whose corners lie on one or two board lines
    # is degenerate for cv2.calibrateCamera's homography initialisation; a detector would not report it)
    "min_rows_cols_per_view": 3,
    "facing_threshold": 0.1,  # views where the board normal's z in the camera is below this are dropped
}


def scaled_design(fov_deg: float, aspect: float) -> dict:
    """POSE_DESIGN for a lens of horizontal field of view `fov_deg` (image width / height = aspect): the board
    distances scaled by tan(14 deg) / tan(fov / 2), the lateral spread kept at 0.7 of the half field of view (in
    tangent; the default design's values, rounded, for 28 deg)."""
    half = np.radians(fov_deg / 2)
    scale = np.tan(np.radians(DEFAULT_FOV_DEG / 2)) / np.tan(half)
    half_v = np.arctan(np.tan(half) / aspect)
    return {
        **POSE_DESIGN,
        "distance_m": [round(float(d * scale), 4) for d in POSE_DESIGN["distance_m"]],
        "lateral_half_fov_deg": [
            round(float(np.degrees(np.arctan(0.7 * np.tan(half)))), 3),
            round(float(np.degrees(np.arctan(0.7 * np.tan(half_v)))), 3),
        ],
    }


def parse_board(text: str):
    """'SXxSY@SQUARE_M' (squares across, down, square side in metres; markers 0.75 of a square) -> BoardSpec."""
    from rig.boards import BoardSpec

    try:
        squares, square = text.lower().split("@")
        sx, sy = (int(v) for v in squares.split("x"))
        return BoardSpec(squares_x=sx, squares_y=sy, square_m=float(square), marker_m=0.75 * float(square))
    except (ValueError, TypeError) as error:
        raise SystemExit(f"--board {text!r}: expected SXxSY@SQUARE_M such as 10x7@0.04 ({error})") from None


def board_pose(rng: np.random.Generator, centre: np.ndarray):
    from rig.geometry.transforms import Transform, rotation_about_axis

    d = POSE_DESIGN
    z = rng.uniform(*d["distance_m"])
    half_x = z * np.tan(np.radians(d["lateral_half_fov_deg"][0])) + d["lateral_margin_m"][0]
    half_y = z * np.tan(np.radians(d["lateral_half_fov_deg"][1])) + d["lateral_margin_m"][1]
    position = np.array([rng.uniform(-half_x, half_x), rng.uniform(-half_y, half_y), z])
    tilt = np.radians(rng.uniform(*d["tilt_deg"]))
    azimuth = rng.uniform(0, 2 * np.pi)
    roll = np.radians(rng.uniform(*d["roll_deg"]))
    R = rotation_about_axis(np.array([np.cos(azimuth), np.sin(azimuth), 0.0]), tilt) @ rotation_about_axis(
        np.array([0.0, 0.0, 1.0]), roll
    )
    return Transform(R, position - R @ centre), float(np.degrees(tilt))


def synthetic_observations(config, poses: int, noise_px: float, seed: int, drop: float, spec=None):
    """Like tests/calibrate/test_solver.py::synthetic_observations, with the pose design above. Also returns the
    noisy per-(camera, frame) corner arrays of the complete views (every corner visible) for OpenCV."""
    from calibrate.observations import BoardObservations
    from rig.boards import BoardSpec
    from sim.array import build_array
    from sim.board_views import observe_board

    rng = np.random.default_rng(seed)
    array = build_array(config)
    spec = spec or BoardSpec(squares_x=10, squares_y=7, square_m=0.04, marker_m=0.03)
    board = spec.chessboard_corners()
    centre = board.mean(axis=0)
    views = [str(v) for v in array.cameras]
    complete: dict[tuple[int, int], np.ndarray] = {}
    seen = []
    tilts = []
    thin = [0]

    def spans_enough(ids: np.ndarray) -> bool:  # corners on at least this many distinct board rows and columns
        spans = min(len(np.unique(np.round(board[ids, 0], 6))), len(np.unique(np.round(board[ids, 1], 6))))
        thin[0] += spans < POSE_DESIGN["min_rows_cols_per_view"]
        return spans >= POSE_DESIGN["min_rows_cols_per_view"]

    cameras = [truth.camera for truth in array.cameras.values()]
    for f in range(poses):
        T_rig_board, tilt = board_pose(rng, centre)
        tilts.append(tilt)
        views_seen = observe_board(
            cameras,
            T_rig_board,
            board,
            rng,
            noise_px,
            drop,
            POSE_DESIGN["facing_threshold"],
            POSE_DESIGN["min_corners_per_view"],
            spans_enough,
        )
        for c, ids, noisy in views_seen:
            seen.append((c, f, ids, noisy))
            if len(ids) == len(board):
                complete[(c, f)] = noisy
    skipped_thin = thin[0]
    observations = BoardObservations.from_corners(
        tuple(views),
        tuple(f"{f:03d}" for f in range(poses)),
        {v: tuple(t.camera.image_size) for v, t in zip(views, array.cameras.values(), strict=True)},
        board,
        seen,
    )
    return observations, array, board, complete, tilts, skipped_thin


def coverage(observations) -> dict:
    """How much of each image the corners cover: per camera the share of a 8x6 grid of cells with a corner."""
    shares = []
    for c, view in enumerate(observations.views):
        w, h = observations.image_sizes[view]
        p = observations.pixel[observations.camera == c]
        cells = set(zip((p[:, 0] * 8 // w).astype(int).tolist(), (p[:, 1] * 6 // h).astype(int).tolist(), strict=True))
        shares.append(len(cells) / 48)
    return {"min": round(min(shares), 3), "median": round(float(np.median(shares)), 3)}


def stats(values) -> dict:
    a = np.abs(np.asarray(values, dtype=float))
    return {"max": float(f"{a.max():.4g}"), "median": float(f"{np.median(a):.4g}")}


def errors(estimated: dict, truth: dict, reference: str, views: list[str], std: dict | None = None) -> dict:
    """Per-camera errors of intrinsics and of T_cam_ref against truth, for cameras in `views`.
    estimated: view -> (K, T_cam_ref as Transform); truth: view -> CameraModel (T_cam_rig in the sim's rig frame).
    std: view -> (intrinsic std (4+), extrinsic std (6,)) for the errors in units of the solver's own std."""
    from rig.geometry.transforms import angle_between_rotations_rad

    T_ref_true = truth[reference].T_cam_rig
    focal, pp, rot, trans = [], [], [], []
    in_std = {"fx_fy": [], "cx_cy": [], "rvec": [], "tvec": []}
    worst = {}
    for view in views:
        K, T = estimated[view]
        true = truth[view]
        d_focal = [K[0, 0] / true.K[0, 0] - 1, K[1, 1] / true.K[1, 1] - 1]
        d_pp = [K[0, 2] - true.K[0, 2], K[1, 2] - true.K[1, 2]]
        focal.append(100 * max(abs(v) for v in d_focal))
        pp.append(float(np.hypot(*d_pp)))
        if view == reference:
            continue
        T_true = true.T_cam_rig @ T_ref_true.inverse()
        rot.append(np.degrees(angle_between_rotations_rad(T.R, T_true.R)))
        trans.append(1e3 * float(np.linalg.norm(T.t - T_true.t)))
        if std is not None:
            s_int, s_ext = std[view]
            in_std["fx_fy"] += [abs(K[0, 0] - true.K[0, 0]) / s_int[0], abs(K[1, 1] - true.K[1, 1]) / s_int[1]]
            in_std["cx_cy"] += [abs(d_pp[0]) / s_int[2], abs(d_pp[1]) / s_int[3]]
            in_std["rvec"] += (np.abs(T.rvec() - T_true.rvec()) / s_ext[:3]).tolist()
            in_std["tvec"] += (np.abs(T.t - T_true.t) / s_ext[3:]).tolist()
    if std is not None:  # the reference camera's intrinsics too
        K, _ = estimated[reference]
        s_int, _ = std[reference]
        true = truth[reference]
        in_std["fx_fy"] += [abs(K[0, 0] - true.K[0, 0]) / s_int[0], abs(K[1, 1] - true.K[1, 1]) / s_int[1]]
        in_std["cx_cy"] += [abs(K[0, 2] - true.K[0, 2]) / s_int[2], abs(K[1, 2] - true.K[1, 2]) / s_int[3]]
    worst_view = {
        "focal": views[int(np.argmax(focal))],
        "principal_point": views[int(np.argmax(pp))],
    }
    others = [v for v in views if v != reference]
    if rot:
        worst_view["rotation"] = others[int(np.argmax(rot))]
        worst_view["translation"] = others[int(np.argmax(trans))]
    out = {
        "cameras": len(views),
        "focal_err_pct": stats(focal),
        "principal_point_err_px": stats(pp),
        "rotation_err_deg": stats(rot) if rot else None,
        "translation_err_mm": stats(trans) if trans else None,
        "worst_camera": worst_view,
    }
    if std is not None:
        out["max_err_in_own_std"] = {k: round(float(max(v)), 2) for k, v in in_std.items() if v}
        out["rms_err_in_own_std"] = {k: round(float(np.sqrt(np.mean(np.square(v)))), 2) for k, v in in_std.items() if v}
    worst.update(out)
    return worst


def meets(errs: dict, rms_rel: float | None, solve_s: float | None) -> dict:
    t = TARGETS
    out = {
        "focal": errs["focal_err_pct"]["max"] <= t["focal_rel_pct"],
        "principal_point": errs["principal_point_err_px"]["max"] <= t["principal_point_px"],
        "rotation": errs["rotation_err_deg"]["max"] <= t["rotation_deg"],
        "translation": errs["translation_err_mm"]["max"] <= t["translation_mm"],
    }
    if rms_rel is not None:
        out["rms_vs_floor"] = abs(rms_rel) <= t["rms_vs_floor_rel"]
    if solve_s is not None:
        out["solve_time"] = solve_s <= t["solve_s"]
    return {k: bool(v) for k, v in out.items()}


def _opencv_worker(args, queue) -> None:
    try:
        queue.put(("ok", _opencv(*args)))
    except Exception as exc:
        queue.put(("error", f"{type(exc).__name__}: {exc}".strip()[:2000], traceback.format_exc()[-1500:]))


def _opencv(board, complete_items, image_sizes, num_cameras, num_frames):
    import cv2

    cv2.setNumThreads(len(os.sched_getaffinity(0)))
    complete = {(c, f): p for c, f, p in complete_items}
    obj = board.astype(np.float32)
    object_points = [obj for _ in range(num_frames)]
    image_points = [
        [complete.get((c, f), np.zeros((len(board), 2))).astype(np.float32) for f in range(num_frames)]
        for c in range(num_cameras)
    ]
    mask = np.zeros((num_cameras, num_frames), dtype=np.uint8)
    for c, f in complete:
        mask[c, f] = 1
    models = np.full(num_cameras, cv2.CALIB_MODEL_PINHOLE, dtype=np.uint8)
    flags_intrinsics = np.zeros(num_cameras, dtype=np.int32)  # 5 coefficients k1 k2 p1 p2 k3, all free
    started = time.perf_counter()
    out = cv2.calibrateMultiview(
        object_points,
        image_points,
        [tuple(s) for s in image_sizes],
        mask,
        models,
        None,
        None,
        None,
        None,
        flagsForIntrinsics=flags_intrinsics,
        flags=0,
    )
    elapsed = time.perf_counter() - started
    rms, Ks, dists, Rs, Ts = out[:5]
    Rs = [
        cv2.Rodrigues(np.asarray(r, float).reshape(3))[0] if np.asarray(r).size == 3 else np.asarray(r, float)
        for r in Rs
    ]
    return {
        "rms": float(rms),
        "time_s": elapsed,
        "K": [np.asarray(k, float).reshape(3, 3) for k in Ks],
        "dist": [np.asarray(d, float).ravel() for d in dists],
        "R": Rs,
        "t": [np.asarray(t, float).reshape(3) for t in Ts],
        "returned": len(out),
    }


def opencv_baseline(board, complete, observations, truth, timeout_s: float, max_frames: int | None) -> dict:
    from rig.geometry.transforms import Transform

    views = list(observations.views)
    per_camera = {c: sorted(f for cc, f in complete if cc == c) for c in range(len(views))}
    frames_used = sorted({f for _, f in complete})
    note = None
    if max_frames is not None and len(frames_used) > max_frames:
        frames_used = frames_used[:max_frames]
        note = f"capped to the first {max_frames} frames with a complete view"
    # Only cameras with a complete view in at least 2 frames can be calibrated by OpenCV.
    cameras = [c for c in range(len(views)) if len([f for f in per_camera[c] if f in frames_used]) >= 2]
    excluded = [views[c] for c in range(len(views)) if c not in cameras]
    frame_index = {f: i for i, f in enumerate(frames_used)}
    cam_index = {c: i for i, c in enumerate(cameras)}
    items = [(cam_index[c], frame_index[f], p) for (c, f), p in complete.items() if c in cam_index and f in frame_index]
    info: dict = {
        "subset": "(camera, pose) pairs with every board corner visible",
        "complete_views": len(items),
        "frames": len(frames_used),
        "cameras": len(cameras),
        "cameras_excluded_fewer_than_2_complete_views": excluded,
        "complete_views_per_camera": stats([len([f for f in per_camera[c] if f in frame_index]) for c in cameras])
        if cameras
        else None,
        "corners": len(items) * len(board),
        "flags": "models CALIB_MODEL_PINHOLE, flagsForIntrinsics 0 (5 coefficients), flags 0 (no guesses)",
    }
    if note:
        info["cap"] = note
    if len(cameras) < 2:
        info["failed"] = "fewer than 2 cameras with complete views"
        return info
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    sizes = [observations.image_sizes[views[c]] for c in cameras]
    process = ctx.Process(target=_opencv_worker, args=((board, items, sizes, len(cameras), len(frames_used)), queue))
    started = time.perf_counter()
    process.start()
    try:
        message = queue.get(timeout=timeout_s)
    except Exception:
        process.kill()
        process.join()
        info["failed"] = f"timed out after {timeout_s:.0f} s (killed)"
        info["wall_s"] = round(time.perf_counter() - started, 1)
        return info
    process.join()
    info["wall_s"] = round(time.perf_counter() - started, 1)
    if message[0] != "ok":
        info["failed"] = message[1]
        info["traceback_tail"] = message[2]
        return info
    out = message[1]
    info["rms_px"] = round(out["rms"], 5)
    info["solve_s"] = round(out["time_s"], 2)
    # OpenCV's poses: camera i's R, t map camera 0's (the subset's first camera) frame into camera i's.
    ref = cameras[0]
    estimated = {}
    for i, c in enumerate(cameras):
        estimated[views[c]] = (out["K"][i], Transform(out["R"][i], out["t"][i]))
    info["reference"] = views[ref]
    info["errors"] = errors(estimated, truth, views[ref], [views[c] for c in cameras])
    info["meets_targets"] = meets(info["errors"], None, out["time_s"])
    return info


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--poses", type=int, default=40)
    parser.add_argument("--noise", type=float, default=0.2, help="corner noise, px (1 sigma per coordinate)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--drop", type=float, default=0.0, help="share of visible corners randomly not detected")
    parser.add_argument("--opencv-timeout", type=float, default=600.0, help="s; 0 skips the OpenCV baseline")
    parser.add_argument("--opencv-max-frames", type=int, default=None)
    parser.add_argument("--fov", type=float, default=None, help="sim lens horizontal field of view, deg (rig: 28)")
    parser.add_argument("--board", default="10x7@0.04", help="SXxSY@SQUARE_M, markers 0.75 of a square")
    args = parser.parse_args()
    spec = parse_board(args.board)

    started = time.perf_counter()
    from calibrate.solver import calibrate_rig
    from rig.config import RigConfig

    imports_s = time.perf_counter() - started
    config = RigConfig()
    if args.fov is not None:
        sim = config.sim.model_copy(update={"horizontal_fov_deg": args.fov})
        config = config.model_copy(update={"sim": sim})
        POSE_DESIGN.update(scaled_design(args.fov, config.cameras.width / config.cameras.height))
    observations, array, board, complete, tilts, skipped_thin = synthetic_observations(
        config, args.poses, args.noise, args.seed, args.drop, spec
    )
    truth = {str(v): t.camera for v, t in array.cameras.items()}
    views = list(observations.views)
    pairs = set(zip(observations.camera.tolist(), observations.frame.tolist(), strict=True))
    results: dict = {
        "benchmark": "calibration",
        "machine": machine(),
        "imports_s": round(imports_s, 3),
        "cameras": len(views),
        "image_size": [config.cameras.width, config.cameras.height],
        "horizontal_fov_deg": config.sim.horizontal_fov_deg,
        "board": {"squares": [spec.squares_x, spec.squares_y], "square_m": spec.square_m, "corners": len(board)},
        "poses": args.poses,
        "noise_px": args.noise,
        "seed": args.seed,
        "drop": args.drop,
        "pose_design": {**POSE_DESIGN, "tilt_deg_drawn": stats(tilts)},
        "corners": int(observations.count),
        "views_dropped_fewer_than_3_rows_or_cols": skipped_thin,
        "views_with_board": len(pairs),
        "views_per_camera": stats(np.bincount([c for c, _ in pairs], minlength=len(views))),
        "image_coverage_8x6_cells": coverage(observations),
    }

    t0 = time.perf_counter()
    result = calibrate_rig(observations)
    solve_s = time.perf_counter() - t0
    n = int(result.inlier.sum())
    frames = len(result.board_poses)
    unknowns = len(views) * (4 + 5) + (len(views) - 1) * 6 + frames * 6
    floor = args.noise * np.sqrt((2 * n - unknowns) / n)
    rel = (result.rms_px - floor) / floor
    estimated = {v: (cam.K, cam.T_cam_rig) for v, cam in result.cameras.items()}
    std = {v: (result.intrinsic_std[v], result.extrinsic_std[v]) for v in views}
    errs = errors(estimated, truth, result.reference, views, std)
    results["solver"] = {
        "solve_s": round(solve_s, 2),
        "iterations": result.iterations,
        "reference": result.reference,
        "frames_solved": frames,
        "inlier_corners": n,
        "outliers": int((~result.inlier).sum()),
        "unknowns": unknowns,
        "rms_px": round(result.rms_px, 5),
        "noise_floor_px": round(float(floor), 5),
        "rms_over_floor": round(float(result.rms_px / floor), 4),
        "errors": errs,
        "own_std": {
            "fx_px": stats([result.intrinsic_std[v][0] for v in views]),
            "cx_px": stats([result.intrinsic_std[v][2] for v in views]),
            "cy_px": stats([result.intrinsic_std[v][3] for v in views]),
            "rvec_deg": stats(
                [np.degrees(np.linalg.norm(result.extrinsic_std[v][:3])) for v in views if v != result.reference]
            ),
            "tvec_mm": stats(
                [1e3 * np.linalg.norm(result.extrinsic_std[v][3:]) for v in views if v != result.reference]
            ),
        },
        "warnings": len(result.warnings),
        "meets_targets": meets(errs, rel, solve_s if args.poses == 40 else None),
    }
    if args.opencv_timeout > 0:
        results["opencv_calibrateMultiview"] = opencv_baseline(
            board, complete, observations, truth, args.opencv_timeout, args.opencv_max_frames
        )
    results["targets"] = TARGETS
    results["total_s"] = round(time.perf_counter() - started, 2)
    results["peak_rss_mb"] = round(peak_rss_mb(), 1)
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
