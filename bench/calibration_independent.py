"""Benchmark: the joint calibration checked on images its own renderer did not make, side by side with OpenCV's
per-camera `calibrateCamera` + pairwise `stereoCalibrate`, both against the truth. Prints one JSON object.

    python bench/calibration_independent.py [--rows 2] [--cols 3] [--poses 30] [--fov DEG] [--size 640x480]
                                            [--board 10x7@0.04] [--seed 0] [--supersample 4] [--blur 0.7]
                                            [--read-noise 2.0]

The cameras are the sim array's true cameras (`sim.array.build_array` of a rows x cols rig; 2 x 3 = 6 cameras by
default, 6 x 8 the full array), the board poses those of bench/calibration.py's design (spread over every image,
tilted 10-40 deg, 0.6-1.3 m for the 28 deg lens, scaled with --fov). Every (camera, pose) where the printed side
faces the camera and some of the paper falls in the image is rendered by bench/charuco_render.py (its own
undistortion, a homography to the board plane per sub-pixel sample, bilinear lookup, box supersampling, blur, read
noise; not the sim's ray caster) and the board detected by `calibrate.detect.detect_board`. Views with at least 8
corners spanning 3 board rows and 3 columns are kept, for both solvers:

- ours: `calibrate.solver.calibrate_rig` on `BoardObservations.from_detections` (all cameras and poses jointly);
- OpenCV: `cv2.calibrateCamera` per camera (5 coefficients, flags 0, OpenCV's default criteria), then
  `cv2.stereoCalibrate` of each camera to our solve's reference camera with `CALIB_FIX_INTRINSIC` on the frames both
  saw (the corners both found).

Errors against the truth (bench/calibration.py's `errors`): focal length %, principal point px, rotation deg and
translation mm of T_cam_ref (the estimated rig frame aligned to the truth through the reference camera), worst and
median over the cameras; also the detector's corner error against the exact projections.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from copy import deepcopy
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import calibration as synthetic  # bench/calibration.py: the pose design and the error figures
from charuco_render import RenderSettings, board_texture, render, sample_rays
from machine import machine, peak_rss_mb

MIN_CORNERS = 8
MIN_ROWS_COLS = 3
STEREO_MIN_FRAMES = 3
WINDOW_CHECKS = 5  # views rendered both ways


def paper_outline(spec) -> np.ndarray:
    """(4 * 20, 3) float64: points along the paper's edge in the board frame (margin included), metres."""
    w, h = spec.size_m
    m = spec.margin_m
    s = np.linspace(0.0, 1.0, 20, endpoint=False)
    x0, x1, y0, y1 = -m, w + m, -m, h + m
    edges = [
        np.column_stack([x0 + (x1 - x0) * s, np.full_like(s, y0)]),
        np.column_stack([np.full_like(s, x1), y0 + (y1 - y0) * s]),
        np.column_stack([x1 - (x1 - x0) * s, np.full_like(s, y1)]),
        np.column_stack([np.full_like(s, x0), y1 - (y1 - y0) * s]),
    ]
    xy = np.concatenate(edges)
    return np.column_stack([xy, np.zeros(len(xy))])


def paper_window(camera, T_cam_board, points: np.ndarray) -> tuple[int, int, int, int] | None:
    """Where the paper can be in the image: the bounding box (x0, y0, x1, y1) of its outline `points` (board frame)
    projected through the true camera, padded for the blur; the whole image when part of the outline is behind the
    camera or far off-axis (over 45 deg, where a projection may fold); None when it misses the image."""
    w, h = camera.image_size
    p_cam = points @ T_cam_board.R.T + T_cam_board.t
    if (p_cam[:, 2] <= 1e-6).any() or (np.hypot(p_cam[:, 0], p_cam[:, 1]) > p_cam[:, 2]).any():
        return 0, 0, w, h
    pixel = cv2.projectPoints(p_cam, np.zeros(3), np.zeros(3), camera.K, camera.dist)[0].reshape(-1, 2)
    pad = 6
    x0, y0 = np.floor(pixel.min(axis=0)).astype(int) - pad
    x1, y1 = np.ceil(pixel.max(axis=0)).astype(int) + pad + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    return (int(x0), int(y0), int(x1), int(y1)) if x1 > x0 and y1 > y0 else None


def spans_enough(board: np.ndarray, ids: np.ndarray) -> bool:
    rows = len(np.unique(np.round(board[ids, 1], 6)))
    cols = len(np.unique(np.round(board[ids, 0], 6)))
    return len(ids) >= MIN_CORNERS and min(rows, cols) >= MIN_ROWS_COLS


def render_and_detect(array, views, poses, spec, settings: RenderSettings, seed: int) -> dict:
    """Render every viewable (camera, pose) and detect the board. Returns detections {(view, frame): BoardDetection},
    the corner errors against the truth, and counts and timings."""
    from calibrate.detect import detect_board

    texture = board_texture(spec, settings)
    board = spec.chessboard_corners()
    outline = paper_outline(spec)
    rng = np.random.default_rng([seed, 0x1D])
    detections, errors = {}, []
    counts = {"rendered": 0, "back_facing": 0, "paper_outside_image": 0, "detected_any": 0, "kept": 0}
    render_s = detect_s = rays_s = 0.0
    window_diff = 0
    for view in views:
        camera = array.cameras[view].camera
        t0 = time.perf_counter()
        rays = sample_rays(camera.K, camera.dist, camera.image_size, settings.supersample)
        rays_s += time.perf_counter() - t0
        for f, T_rig_board in enumerate(poses):
            T_cam_board = camera.T_cam_rig @ T_rig_board
            if T_cam_board.R[2, 2] < synthetic.POSE_DESIGN["facing_threshold"]:  # board z (into it) away from camera
                counts["back_facing"] += 1
                continue
            window = paper_window(camera, T_cam_board, outline)
            if window is None:
                counts["paper_outside_image"] += 1
                continue
            if counts["rendered"] < WINDOW_CHECKS:  # the window is a bound: the full render must be the same
                full = render(rays, (T_cam_board.R, T_cam_board.t), texture, settings, deepcopy(rng))
            t0 = time.perf_counter()
            image = render(rays, (T_cam_board.R, T_cam_board.t), texture, settings, rng, window)
            t1 = time.perf_counter()
            if counts["rendered"] < WINDOW_CHECKS:
                window_diff = max(window_diff, int(np.abs(image.astype(int) - full).max()))
            detection = detect_board(image, spec)
            detect_s += time.perf_counter() - t1
            render_s += t1 - t0
            counts["rendered"] += 1
            if len(detection.ids) == 0:
                continue
            counts["detected_any"] += 1
            truth = cv2.projectPoints(board[detection.ids], T_cam_board.rvec(), T_cam_board.t, camera.K, camera.dist)[
                0
            ].reshape(-1, 2)
            errors.append(detection.corners - truth)
            if spans_enough(board, detection.ids):
                counts["kept"] += 1
                detections[(str(view), f"{f:03d}")] = detection
        del rays
    e = np.concatenate(errors) if errors else np.zeros((0, 2))
    distance = np.linalg.norm(e, axis=1)
    corner_error = {
        "corners": len(e),
        "rms_px": round(float(np.sqrt(np.mean(distance**2))), 4),
        "median_px": round(float(np.median(distance)), 4),
        "max_px": round(float(distance.max()), 4),
        "mean_offset_px": np.round(e.mean(axis=0), 4).tolist(),
        "beyond_1px": int((distance > 1).sum()),
    }
    timing = {
        "rays_s": round(rays_s, 1),
        "render_s": round(render_s, 1),
        "detect_s": round(detect_s, 1),
        f"window_vs_full_render_max_diff_grey_first_{WINDOW_CHECKS}": window_diff,
    }
    return {"detections": detections, "corner_error": corner_error, "counts": counts, "timing": timing}


def ours(observations) -> tuple[dict, dict]:
    from calibrate.solver import calibrate_rig

    t0 = time.perf_counter()
    result = calibrate_rig(observations)
    solve_s = time.perf_counter() - t0
    estimated = {v: (cam.K, cam.T_cam_rig) for v, cam in result.cameras.items()}
    std = {v: (result.intrinsic_std[v], result.extrinsic_std[v]) for v in observations.views}
    info = {
        "solve_s": round(solve_s, 2),
        "reference": result.reference,
        "rms_px": round(result.rms_px, 4),
        "outliers": int((~result.inlier).sum()),
        "iterations": result.iterations,
        "warnings": result.warnings,
    }
    return info, {"estimated": estimated, "std": std, "reference": result.reference}


def opencv(observations, reference: str) -> tuple[dict, dict]:
    """calibrateCamera per camera, then stereoCalibrate (CALIB_FIX_INTRINSIC) of each camera to `reference`."""
    from rig.geometry.transforms import Transform

    views = list(observations.views)
    board = observations.board_points.astype(np.float32)
    per_view: dict[str, dict[int, tuple[np.ndarray, np.ndarray]]] = {v: {} for v in views}
    for c, view in enumerate(views):
        mine = observations.camera == c
        for f in np.unique(observations.frame[mine]):
            rows = mine & (observations.frame == f)
            per_view[view][int(f)] = (observations.corner[rows], observations.pixel[rows].astype(np.float32))
    K, dist, rms, calibrate_s = {}, {}, {}, {}
    for view in views:
        frames = sorted(per_view[view])
        t0 = time.perf_counter()
        out = cv2.calibrateCamera(
            [board[per_view[view][f][0]] for f in frames],
            [per_view[view][f][1] for f in frames],
            tuple(observations.image_sizes[view]),
            None,
            None,
        )
        calibrate_s[view] = time.perf_counter() - t0
        rms[view], K[view], dist[view] = float(out[0]), np.asarray(out[1]), np.asarray(out[2]).ravel()
    estimated = {reference: (K[reference], Transform(np.eye(3), np.zeros(3)))}
    stereo_rms, stereo_s, excluded = {}, {}, {}
    size = tuple(observations.image_sizes[reference])
    for view in views:
        if view == reference:
            continue
        shared = sorted(set(per_view[view]) & set(per_view[reference]))
        objects, image_ref, image_cam = [], [], []
        for f in shared:
            ids_ref, px_ref = per_view[reference][f]
            ids_cam, px_cam = per_view[view][f]
            common, in_ref, in_cam = np.intersect1d(ids_ref, ids_cam, return_indices=True)
            if len(common) >= MIN_CORNERS:
                objects.append(board[common])
                image_ref.append(px_ref[in_ref])
                image_cam.append(px_cam[in_cam])
        if len(objects) < STEREO_MIN_FRAMES:
            excluded[view] = f"{len(objects)} frames with {MIN_CORNERS}+ corners shared with {reference}"
            continue
        t0 = time.perf_counter()
        out = cv2.stereoCalibrate(
            objects,
            image_ref,
            image_cam,
            K[reference],
            dist[reference],
            K[view],
            dist[view],
            size,
            flags=cv2.CALIB_FIX_INTRINSIC,
        )
        stereo_s[view] = time.perf_counter() - t0
        stereo_rms[view] = float(out[0])
        estimated[view] = (K[view], Transform(np.asarray(out[5], float), np.asarray(out[6], float).ravel()))
    info = {
        "method": "cv2.calibrateCamera per camera (5 coefficients, flags 0), cv2.stereoCalibrate to the reference "
        "camera (CALIB_FIX_INTRINSIC, shared frames, common corners)",
        "solve_s": round(sum(calibrate_s.values()) + sum(stereo_s.values()), 2),
        "calibrateCamera_s": round(sum(calibrate_s.values()), 2),
        "stereoCalibrate_s": round(sum(stereo_s.values()), 2),
        "per_camera_rms_px": synthetic.stats(list(rms.values())),
        "stereo_rms_px": synthetic.stats(list(stereo_rms.values())) if stereo_rms else None,
        "excluded": excluded,
    }
    return info, {"estimated": estimated}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rows", type=int, default=2)
    parser.add_argument("--cols", type=int, default=3)
    parser.add_argument("--poses", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--fov", type=float, default=None, help="horizontal field of view, deg (sim default 28)")
    parser.add_argument("--size", default="640x480", help="WxH pixels")
    parser.add_argument("--board", default="10x7@0.04", help="SXxSY@SQUARE_M, markers 0.75 of a square")
    parser.add_argument("--supersample", type=int, default=RenderSettings.supersample)
    parser.add_argument("--blur", type=float, default=RenderSettings.blur_sigma_px, help="PSF sigma, px")
    parser.add_argument("--read-noise", type=float, default=RenderSettings.read_noise_grey, help="grey levels")
    args = parser.parse_args()
    started = time.perf_counter()

    from calibrate.observations import BoardObservations
    from rig.config import RigConfig
    from sim.array import build_array

    spec = synthetic.parse_board(args.board)
    width, height = (int(v) for v in args.size.lower().split("x"))
    config = RigConfig.model_validate(
        {"rig": {"rows": args.rows, "cols": args.cols}, "cameras": {"width": width, "height": height}}
    )
    if args.fov is not None:
        config = config.model_copy(update={"sim": config.sim.model_copy(update={"horizontal_fov_deg": args.fov})})
        synthetic.POSE_DESIGN.update(synthetic.scaled_design(args.fov, width / height))
    array = build_array(config)
    views = list(array.cameras)
    rng = np.random.default_rng(args.seed)
    board = spec.chessboard_corners()
    poses, tilts = [], []
    for _ in range(args.poses):
        T_rig_board, tilt = synthetic.board_pose(rng, board.mean(axis=0))
        poses.append(T_rig_board)
        tilts.append(tilt)
    settings = RenderSettings(supersample=args.supersample, blur_sigma_px=args.blur, read_noise_grey=args.read_noise)
    rendered = render_and_detect(array, views, poses, spec, settings, args.seed)
    detections = rendered["detections"]
    names = tuple(str(v) for v in views)
    frames = tuple(f"{f:03d}" for f in range(args.poses))
    observations = BoardObservations.from_detections(
        names,
        frames,
        {str(v): tuple(array.cameras[v].camera.image_size) for v in views},
        board,
        ((view, frame, d) for (view, frame), d in sorted(detections.items())),
    )
    truth = {str(v): t.camera for v, t in array.cameras.items()}
    views_per_camera = np.bincount(
        [names.index(v) for v, _ in detections], minlength=len(names)
    )  # kept views per camera
    results: dict = {
        "benchmark": "calibration_independent",
        "machine": machine(),
        "cameras": len(names),
        "grid": [args.rows, args.cols],
        "image_size": [width, height],
        "horizontal_fov_deg": config.sim.horizontal_fov_deg,
        "board": {"squares": [spec.squares_x, spec.squares_y], "square_m": spec.square_m, "corners": len(board)},
        "poses": args.poses,
        "seed": args.seed,
        "tilt_deg_drawn": synthetic.stats(tilts),
        "renderer": {
            "what": "bench/charuco_render.py: per sub-pixel sample own undistortion + board-plane homography, "
            "bilinear lookup of calibrate.color.board_layout, box supersampling, Gaussian blur, read noise",
            **{k: getattr(settings, k) for k in settings.__dataclass_fields__},
            **rendered["timing"],
        },
        "views": {**rendered["counts"], "kept_per_camera": synthetic.stats(views_per_camera)},
        "kept_rule": f">= {MIN_CORNERS} corners spanning >= {MIN_ROWS_COLS} board rows and columns",
        "observations": int(observations.count),
        "detector_corner_error_vs_truth": rendered["corner_error"],
    }
    info, solved = ours(observations)
    reference = solved["reference"]
    info["errors"] = synthetic.errors(solved["estimated"], truth, reference, list(names), solved["std"])
    info["meets_targets"] = synthetic.meets(info["errors"], None, None)
    results["ours_calibrate_rig"] = info
    cv_info, cv_solved = opencv(observations, reference)
    solved_views = [v for v in names if v in cv_solved["estimated"]]
    cv_info["errors"] = synthetic.errors(cv_solved["estimated"], truth, reference, solved_views)
    cv_info["meets_targets"] = synthetic.meets(cv_info["errors"], None, None)
    results["opencv_calibrateCamera_stereoCalibrate"] = cv_info
    results["targets"] = {k: v for k, v in synthetic.TARGETS.items() if k not in ("rms_vs_floor_rel", "solve_s")}
    results["total_s"] = round(time.perf_counter() - started, 1)
    results["peak_rss_mb"] = round(peak_rss_mb(), 1)
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
