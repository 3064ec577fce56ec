"""Benchmark: the joint calibration of a real recording, caliscope's 4-webcam ChArUco video. Prints one JSON object.

    python bench/calibration_real.py [--data tests/data/caliscope-4cam-charuco] [--quick] [--seed 0]

The board (inverted, DICT_4X4_1000, 4x5 squares of 5.4 cm: 12 corners) is detected in every frame of the four
extrinsic videos (1280x720, 57 sync groups at 6 fps) and the rig solved jointly, with the figures that locate why a
plain joint solve stays near 1 px while each camera alone fits 0.2-0.3 px:

- `detector`: our corners against caliscope's own (median distance), and each camera calibrated alone from either
  set of corners (the better detector fits better);
- `plain`: the joint solve with 5 (and 8, 12) distortion coefficients; `synchronised_subset`: only the sync groups
  whose recorded frame times agree within 2 ms;
- `moving_board`: the moving-board model for free-running cameras (`calibrate.motion`: one exposure time offset per
  view, the board's velocity from its neighbouring frames) and its `control`: the same number of offsets, but the
  frame times shuffled so that the velocities belong to other frames;
- `board_deflection`: the moving-board solve with the board bent by +-2 mm at its centre (a flatness check);
- `caliscope_calibration`: caliscope's own camera_array.toml on our corners (board poses fitted, cameras fixed);
- `extrinsics_vs_caliscope` and `intrinsics_vs_caliscope`, and `repeatability`: the extrinsics solved on the first
  and second half of the recording, which shows which model gives a rig that does not depend on the frames used.
`--quick` leaves out the 8 and 12 coefficient solves and the deflection check (each about a minute).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import machine, peak_rss_mb

DEFAULT_DATA = Path(__file__).resolve().parents[1] / "tests" / "data" / "caliscope-4cam-charuco"
TARGET_RMS_PX = 0.5
SYNC_TOLERANCE_S = 0.002


def _round(value, digits: int = 3):
    if isinstance(value, dict):
        return {k: _round(v, digits) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_round(v, digits) for v in value]
    if isinstance(value, float | np.floating):
        return round(float(value), digits)
    return value


def _summary(result, seconds: float) -> dict:
    return {
        "rms_px": result.rms_px,
        "per_camera_rms_px": result.per_camera_rms_px,
        "outliers": int((~result.inlier).sum()),
        "observations": int(result.observations.count),
        "solve_s": seconds,
    }


def _solve(observations, **kwargs):
    from calibrate.solver import calibrate_rig

    start = time.perf_counter()
    result = calibrate_rig(observations, reference=observations.views[0], **kwargs)
    return result, time.perf_counter() - start


def detector_comparison(ours, theirs) -> dict:
    """Median distance between our and caliscope's corners, per camera, and each camera calibrated alone from each."""
    from calibrate.initialize import calibrate_each_camera

    def keyed(observations):
        return {
            (int(c), int(f), int(k)): p
            for c, f, k, p in zip(
                observations.camera, observations.frame, observations.corner, observations.pixel, strict=True
            )
        }

    mine, other = keyed(ours), keyed(theirs)
    distance = {}
    for c, view in enumerate(ours.views):
        shared = [np.linalg.norm(mine[key] - other[key]) for key in mine if key[0] == c and key in other]
        distance[view] = float(np.median(shared)) if shared else None
    alone_ours = calibrate_each_camera(ours)[3]
    alone_theirs = calibrate_each_camera(theirs)[3]
    return {
        "our_corners": int(ours.count),
        "caliscope_corners": int(theirs.count),
        "median_distance_px": distance,
        "each_camera_alone_rms_px": {
            "ours": {v: alone_ours[c] for c, v in enumerate(ours.views)},
            "caliscope_corners": {v: alone_theirs[c] for c, v in enumerate(ours.views)},
        },
    }


def image_speed(observations, times: dict[str, float]) -> dict[str, float]:
    """Per camera, the median speed of the board's corners in the image between consecutive frames, px/s."""
    speeds = {}
    frame_times = np.array([times[name] for name in observations.frames])
    for c, view in enumerate(observations.views):
        mine = observations.camera == c
        position = {
            (int(f), int(k)): p
            for f, k, p in zip(
                observations.frame[mine], observations.corner[mine], observations.pixel[mine], strict=True
            )
        }
        values = [
            np.linalg.norm(position[(f + 1, k)] - p) / (frame_times[f + 1] - frame_times[f])
            for (f, k), p in position.items()
            if (f + 1, k) in position
        ]
        speeds[view] = float(np.median(values)) if values else None
    return speeds


def residual_structure(result, times: dict[str, float]) -> dict:
    """Whether the joint residuals follow the board's motion: per view (camera, frame), its RMS against the speed of
    its corners in the image (px/s, from the neighbouring frames); Spearman correlation and the share of views
    above 1 px."""
    from scipy.stats import spearmanr

    o, residuals = result.observations, result.residuals_px
    frame_times = np.array([times[name] for name in o.frames])
    position = {(int(c), int(f), int(k)): p for c, f, k, p in zip(o.camera, o.frame, o.corner, o.pixel, strict=True)}
    view_rms, view_speed = [], []
    for c, f in sorted(set(zip(o.camera.tolist(), o.frame.tolist(), strict=True))):
        rows = (o.camera == c) & (o.frame == f) & result.inlier
        speeds = []
        for k in o.corner[rows]:
            before, after = position.get((c, f - 1, int(k))), position.get((c, f + 1, int(k)))
            if before is not None and after is not None:
                speeds.append(np.linalg.norm(after - before) / (frame_times[f + 1] - frame_times[f - 1]))
        if rows.sum() >= 4 and speeds:
            view_rms.append(float(np.sqrt(np.mean(np.sum(residuals[rows] ** 2, axis=1)))))
            view_speed.append(float(np.median(speeds)))
    return {
        "views": len(view_rms),
        "views_over_1px": float(np.mean(np.array(view_rms) > 1.0)),
        "spearman_view_rms_vs_image_speed": float(spearmanr(view_rms, view_speed).statistic),
    }


def fit_board_poses(observations, cameras: dict) -> dict:
    """RMS of fixed cameras (caliscope's) on the observations: each frame's board pose fitted (soft-L1 least
    squares), then corners beyond 4.5 robust sigma left out as the joint solver does."""
    import cv2
    from scipy.optimize import least_squares

    from calibrate.projection import project, rotations_from_rvecs
    from rig.geometry.transforms import Transform

    models = [cameras[view] for view in observations.views]
    R_cam = np.stack([m.T_cam_rig.R for m in models])
    t_cam = np.stack([m.T_cam_rig.t for m in models])
    intrinsics = np.stack([[m.K[0, 0], m.K[1, 1], m.K[0, 2], m.K[1, 2]] for m in models])
    dist = np.stack([np.resize(m.dist, 5) for m in models])
    residuals = np.full((observations.count, 2), np.nan)
    for f in range(len(observations.frames)):
        rows = np.nonzero(observations.frame == f)[0]
        cams = observations.camera[rows]
        best = np.bincount(cams, minlength=len(models)).argmax()
        mine = rows[cams == best]
        if len(mine) < 4:
            continue
        points = observations.board_points[observations.corner[rows]]
        _, rvec, tvec = cv2.solvePnP(
            observations.board_points[observations.corner[mine]],
            observations.pixel[mine],
            models[best].K,
            models[best].dist,
        )
        T_world_board = models[best].T_cam_rig.inverse() @ Transform.from_rvec(rvec.ravel(), tvec.ravel())

        def residual(x, rows=rows, cams=cams, points=points):
            p_world = points @ rotations_from_rvecs(x[:3])[0].T + x[3:]
            p_cam = np.einsum("nij,nj->ni", R_cam[cams], p_world) + t_cam[cams]
            return (project(p_cam, intrinsics[cams], dist[cams]) - observations.pixel[rows]).ravel()

        x0 = np.concatenate([T_world_board.rvec(), T_world_board.t])
        residuals[rows] = least_squares(residual, x0, loss="soft_l1", f_scale=1.0).fun.reshape(-1, 2)
    valid = np.isfinite(residuals[:, 0])
    sigma = 1.4826 * np.median(np.abs(residuals[valid]))
    norm = np.linalg.norm(np.nan_to_num(residuals, nan=np.inf), axis=1)
    inlier = valid & (norm <= 4.5 * sigma * np.sqrt(2))

    def rms(mask):
        return float(np.sqrt(np.mean(np.sum(residuals[mask] ** 2, axis=1))))

    return {
        "rms_px": rms(inlier),
        "per_camera_rms_px": {v: rms(inlier & (observations.camera == c)) for c, v in enumerate(observations.views)},
        "outliers": int((valid & ~inlier).sum()),
    }


def extrinsics_vs(result, reference_cameras: dict) -> dict:
    """Per camera: rotation difference (deg), camera-centre distance (mm) and baseline to the reference camera (ours
    and theirs, mm), in the reference camera's frame; and the solver's own rotation / translation std."""
    from rig.geometry.transforms import angle_between_rotations_rad

    reference = result.reference
    T_ref_world = reference_cameras[reference].T_cam_rig
    out = {}
    for view, camera in result.cameras.items():
        if view == reference:
            continue
        theirs = reference_cameras[view].T_cam_rig @ T_ref_world.inverse()
        ours = camera.T_cam_rig
        std = result.extrinsic_std[view]
        out[view] = {
            "rotation_deg": float(np.degrees(angle_between_rotations_rad(ours.R, theirs.R))),
            "centre_mm": float(1000 * np.linalg.norm(ours.inverse().t - theirs.inverse().t)),
            "baseline_mm": {
                "ours": float(1000 * np.linalg.norm(ours.t)),
                "caliscope": float(1000 * np.linalg.norm(theirs.t)),
            },
            "solver_std": {
                "rotation_deg": float(np.degrees(np.linalg.norm(std[:3]))),
                "translation_mm": float(1000 * np.linalg.norm(std[3:])),
            },
        }
    return out


def intrinsics_vs(result, reference_cameras: dict) -> dict:
    """Per camera: focal length (ours, caliscope's, px) and principal point distance (px)."""
    out = {}
    for view, camera in result.cameras.items():
        theirs = reference_cameras[view].K
        out[view] = {
            "focal_px": {"ours": float(camera.K[0, 0]), "caliscope": float(theirs[0, 0])},
            "focal_std_px": float(result.intrinsic_std[view][0]),
            "principal_point_distance_px": float(np.linalg.norm(camera.K[:2, 2] - theirs[:2, 2])),
        }
    return out


def relative_poses_differ(first, second) -> dict:
    """Per camera: how far two solves' extrinsics (same reference camera) are apart, deg and mm."""
    from rig.geometry.transforms import angle_between_rotations_rad

    out = {}
    for view in first.cameras:
        if view == first.reference or view not in second.cameras:
            continue
        a, b = first.cameras[view].T_cam_rig, second.cameras[view].T_cam_rig
        out[view] = {
            "rotation_deg": float(np.degrees(angle_between_rotations_rad(a.R, b.R))),
            "centre_mm": float(1000 * np.linalg.norm(a.inverse().t - b.inverse().t)),
        }
    return out


def bent(observations, deflection_m: float):
    """The observations with the board bent: z += d (1 - u^2)(1 - v^2), u, v in [-1, 1] across the corner grid."""
    from calibrate.observations import BoardObservations

    points = observations.board_points.copy()
    centre = points.mean(axis=0)
    half = np.maximum(np.abs(points - centre).max(axis=0), 1e-9)
    u = (points - centre) / half
    points[:, 2] += deflection_m * (1 - u[:, 0] ** 2) * (1 - u[:, 1] ** 2)
    o = observations
    return BoardObservations(o.views, o.frames, o.image_sizes, points, o.camera, o.frame, o.corner, o.pixel)


def cause(results: dict) -> str:
    """The finding, in words, from this run's figures."""
    speeds = [v for v in results["board_image_speed_px_per_s"].values() if v]
    plain = results["plain"]
    offsets = results["moving_board"]["time_offsets"]["cameras"]
    alone = results["detector"]["each_camera_alone_rms_px"]
    text = (
        "The webcams are free-running: each exposes a sync group's frame at its own moment while the hand-held board "
        f"moves ({min(speeds):.0f}-{max(speeds):.0f} px/s in the images, median per camera). One exposure offset per "
        "view, with the board's velocity from its neighbouring frames, brings the joint RMS from "
        f"{plain['distortion_5']['rms_px']:.2f} to {results['moving_board']['rms_px']:.2f} px; as many offsets with "
        f"the velocities of other frames (shuffled times) reach only {results['control_shuffled_times']['rms_px']:.2f}"
        " px. Offsets found against cam_0 (median, min..max, ms): "
        + "; ".join(f"{v} {o['median_ms']:.0f} ({o['min_ms']:.0f}..{o['max_ms']:.0f})" for v, o in offsets.items())
        + ". Not the cause: the distortion model (plain joint RMS "
        + ", ".join(f"{key.split('_')[1]} coefficients {value['rms_px']:.2f}" for key, value in plain.items())
        + f" px); the recorded frame times (sync groups within {results['synchronised_subset']['tolerance_ms']:g} ms: "
        f"{results['synchronised_subset']['rms_px']:.2f} px); our detector (each camera alone: "
        f"{min(alone['ours'].values()):.2f}-{max(alone['ours'].values()):.2f} px on our corners, "
        f"{min(alone['caliscope_corners'].values()):.2f}-{max(alone['caliscope_corners'].values()):.2f} px on "
        "caliscope's)"
    )
    if "board_deflection" in results:
        bend = results["board_deflection"]
        pairs = zip(bend["bend_mm"], bend["rms_px"], strict=True)
        text += (
            "; board flatness (RMS with the board bent at its centre: "
            + ", ".join(f"{mm:+g} mm {rms:.2f} px" for mm, rms in pairs)
            + ")"
        )
    return text + "."


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the caliscope project folder")
    parser.add_argument("--quick", action="store_true", help="skip the 8/12-coefficient and deflection solves")
    parser.add_argument("--seed", type=int, default=0, help="seed of the control's frame-time shuffle")
    args = parser.parse_args()

    from calibrate.caliscope import caliscope_cameras, caliscope_corners, caliscope_recording

    started = time.perf_counter()
    recording = caliscope_recording(args.data)
    observations, times = recording.observations, recording.frame_times_s
    detect_s = time.perf_counter() - started
    theirs = caliscope_cameras(args.data)
    their_corners = caliscope_corners(args.data, observations)
    results: dict = {
        "benchmark": "calibration_real",
        "machine": machine(),
        "data": str(args.data),
        "images": recording.images,
        "images_with_board": recording.images_with_board,
        "frames": len(observations.frames),
        "detect_s": detect_s,
        "board_image_speed_px_per_s": image_speed(observations, times),
        "detector": detector_comparison(observations, their_corners),
    }

    plain, seconds = _solve(observations)
    results["plain"] = {"distortion_5": _summary(plain, seconds)}
    results["plain_residual_structure"] = residual_structure(plain, times)
    if not args.quick:
        for d in (8, 12):
            result, seconds = _solve(observations, distortion=d)
            results["plain"][f"distortion_{d}"] = _summary(result, seconds)

    spread = {}
    for (_, name), t in recording.view_times_s.items():
        low, high = spread.get(name, (t, t))
        spread[name] = (min(low, t), max(high, t))
    unsynchronised = {
        f for f, name in enumerate(observations.frames) if spread[name][1] - spread[name][0] > SYNC_TOLERANCE_S
    }
    subset, seconds = _solve(observations.without_frames(unsynchronised))
    results["synchronised_subset"] = {
        "tolerance_ms": 1000 * SYNC_TOLERANCE_S,
        "frames": len(subset.board_poses),
        **_summary(subset, seconds),
    }

    moving, seconds = _solve(observations, frame_times_s=times)
    results["moving_board"] = {**_summary(moving, seconds), "time_offsets": moving.time_offset_summary()}
    results["moving_board_residual_structure"] = residual_structure(moving, times)
    names = list(times)
    shuffled = np.random.default_rng(args.seed).permutation(len(names))
    control, seconds = _solve(
        observations, frame_times_s={name: times[names[j]] for name, j in zip(names, shuffled, strict=True)}
    )
    results["control_shuffled_times"] = _summary(control, seconds)
    if not args.quick:
        results["board_deflection"] = {"bend_mm": [0.0], "rms_px": [moving.rms_px]}
        for deflection in (-0.002, 0.002):
            result, _ = _solve(bent(observations, deflection), frame_times_s=times)
            results["board_deflection"]["bend_mm"].append(1000 * deflection)
            results["board_deflection"]["rms_px"].append(result.rms_px)

    results["caliscope_calibration"] = fit_board_poses(observations, theirs)
    results["extrinsics_vs_caliscope"] = {
        "plain": extrinsics_vs(plain, theirs),
        "moving_board": extrinsics_vs(moving, theirs),
    }
    results["intrinsics_vs_caliscope"] = {
        "plain": intrinsics_vs(plain, theirs),
        "moving_board": intrinsics_vs(moving, theirs),
    }

    half = len(observations.frames) // 2
    first, second = set(range(half, len(observations.frames))), set(range(half))
    repeat = {}
    for label, kwargs in (("plain", {}), ("moving_board", {"frame_times_s": times})):
        a, _ = _solve(observations.without_frames(first), **kwargs)
        b, _ = _solve(observations.without_frames(second), **kwargs)
        repeat[label] = relative_poses_differ(a, b)
    results["repeatability_first_vs_second_half"] = repeat

    results["target_rms_px"] = TARGET_RMS_PX
    results["target_met"] = bool(moving.rms_px <= TARGET_RMS_PX)
    results["cause"] = cause(results)
    results["elapsed_s"] = time.perf_counter() - started
    results["peak_rss_mb"] = peak_rss_mb()
    print(json.dumps(_round(results), indent=2))


if __name__ == "__main__":
    main()
