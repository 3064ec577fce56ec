"""Benchmark: board poses planned by uncertainty against the present fixed plan, on the 48-camera sim. Prints JSON.

    python bench/calibration_plan.py [--noise 0.023] [--max-poses 400] [--sweep -45:60:15] [--skip-solves]
                                     [--board FILE]

1. The plan `rig calibrate capture` uses (rigctl.backends.planned_board_scene: the rig's nominal cameras, the
   default sigma targets, until every camera meets them) and the present fixed plan (sim.rig.calibration_poses:
   the 64 poses the sim's board holder had before, tilted up to ~40 deg and moved across the volume): each one's
   predicted worst standard deviations (calibrate.planning.InformationModel) after n poses, and how many planned
   poses reach what 40 and 64 present poses reach; the present plan's count for the targets extrapolated (its
   sigmas fall as 1 / sqrt(n), measured between 40 and 64).
2. Synthetic corners (sim.board_views.observe_board through the sim's TRUE cameras, `--noise` px per coordinate:
   default: the noise the sim's plan assumes, rigctl.backends.PLAN_CORNER_NOISE_PX, 0.023 px: the sim's detector at
   640x480 solves to that with the saddle fit, 0.054 px with OpenCV's corners) for both plans, plus the turntable
   sweep with the board as placed, solved by calibrate.solver.calibrate_rig: errors per camera against the truth
   (worst and median: focal, principal point, rotation, translation of T_cam_ref), the turntable axis error, the
   largest error in the solver's own sigmas, the solve time and the number of poses.

Targets (issue 18): worst focal <= 0.05 %, principal point <= 0.3 px, rotation <= 0.05 deg, position <= 0.5 mm,
turntable axis <= 0.02 deg; solve <= 60 s on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import machine, peak_rss_mb

TARGETS = {"focal_pct": 0.05, "principal_point_px": 0.3, "rotation_deg": 0.05, "translation_mm": 0.5, "axis_deg": 0.02}


def predicted(model) -> dict:
    sigmas = model.sigmas()
    return {
        k: round(max(s.to_json()[k] for s in sigmas), 5)
        for k in ("focal_pct", "principal_point_px", "rotation_deg", "position_mm")
    }


def trajectory(cameras, views, board, poses_rig, noise, checkpoints) -> dict[int, dict]:
    """Predicted worst sigmas after every second pose of poses_rig (in order), the last and the checkpoints: one
    pass of the information model."""
    from calibrate.planning import InformationModel

    model = InformationModel(cameras, views, 0, board, sigma_px=noise)
    out = {}
    for k, T in enumerate(poses_rig, start=1):
        model.add(model.frame_information(T))
        if k % 2 == 0 or k == len(poses_rig) or k in checkpoints:
            out[k] = predicted(model)
    return out


def first_reaching(path: dict[int, dict], pp_sigma: float) -> int | None:
    """The fewest poses of a trajectory whose worst principal point sigma is pp_sigma or below."""
    return next((k for k in sorted(path) if path[k]["principal_point_px"] <= pp_sigma), None)


def solve(array, board, poses_rig, sweep_deg, T_table_board, noise, seed):
    """Synthetic corners of poses_rig and of the sweep through the true cameras; the joint solve against truth."""
    from calibrate.observations import BoardObservations
    from calibrate.solver import calibrate_rig
    from rig.geometry.transforms import angle_between_rotations_rad
    from sim.board_views import observe_board

    rng = np.random.default_rng(seed)
    views = [str(v) for v in array.cameras]
    cameras = [t.camera for t in array.cameras.values()]

    def spans(ids):
        return min(len(np.unique(np.round(board[ids, 0], 6))), len(np.unique(np.round(board[ids, 1], 6)))) >= 3

    seen, frames, turntable = [], [], {}
    all_poses = [(f"{k:03d}", T, None) for k, T in enumerate(poses_rig)]
    all_poses += [(f"t{k:02d}", array.T_rig_table(a) @ T_table_board, a) for k, a in enumerate(sweep_deg)]
    for name, T, angle in all_poses:
        views_seen = observe_board(cameras, T, board, rng, noise, facing_threshold=0.3, accept=spans)
        if not views_seen:
            continue
        f = len(frames)
        frames.append(name)
        if angle is not None:
            turntable[name] = float(angle)
        seen += [(c, f, ids, pixels) for c, ids, pixels in views_seen]
    sizes = {v: tuple(c.image_size) for v, c in zip(views, cameras, strict=True)}
    obs = BoardObservations.from_corners(tuple(views), tuple(frames), sizes, board, seen)
    start = time.perf_counter()
    result = calibrate_rig(obs, turntable_deg=turntable or None)
    solve_s = time.perf_counter() - start
    truth = {v: t.camera for v, t in zip(views, array.cameras.values(), strict=True)}
    ref = truth[result.reference].T_cam_rig
    focal, pp, rot, trans, in_sigma = [], [], [], [], []
    for view in views:
        est, true = result.cameras[view], truth[view]
        focal.append(100 * abs(est.K[0, 0] / true.K[0, 0] - 1))
        d_pp = est.K[:2, 2] - true.K[:2, 2]
        pp.append(float(np.hypot(*d_pp)))
        s_int = result.intrinsic_std[view]
        in_sigma += [abs(est.K[0, 0] - true.K[0, 0]) / s_int[0], *(np.abs(d_pp) / s_int[2:4])]
        if view == result.reference:
            continue
        T_true = true.T_cam_rig @ ref.inverse()
        rot.append(float(np.degrees(angle_between_rotations_rad(est.T_cam_rig.R, T_true.R))))
        trans.append(1000 * float(np.linalg.norm(est.T_cam_rig.t - T_true.t)))
    out = {
        "poses": len(poses_rig),
        "sweep_angles": len(turntable),
        "frames_seen": len(frames),
        "views": len({(int(c), int(f)) for c, f in zip(obs.camera, obs.frame, strict=True)}),
        "corners": int(obs.count),
        "rms_px": round(result.rms_px, 4),
        "solve_s": round(solve_s, 1),
        "iterations": result.iterations,
        "focal_err_pct": {"worst": round(max(focal), 4), "median": round(float(np.median(focal)), 4)},
        "principal_point_err_px": {"worst": round(max(pp), 3), "median": round(float(np.median(pp)), 3)},
        "rotation_err_deg": {"worst": round(max(rot), 4), "median": round(float(np.median(rot)), 4)},
        "translation_err_mm": {"worst": round(max(trans), 3), "median": round(float(np.median(trans)), 3)},
        "worst_err_in_own_sigmas": round(float(max(in_sigma)), 2),
        "solver_sigma_worst": {
            "focal_pct": round(max(100 * result.intrinsic_std[v][0] / result.cameras[v].K[0, 0] for v in views), 4),
            "principal_point_px": round(
                max(
                    float(np.sqrt((result.intrinsic_std[v][2] ** 2 + result.intrinsic_std[v][3] ** 2) / 2))
                    for v in views
                ),
                3,
            ),
        },
    }
    if result.turntable:
        true_axis = np.array(array.turntable_json()["axis_rig"])
        axis_true = ref.R @ true_axis
        axis = np.array(result.turntable["axis_rig"])
        out["axis_err_deg"] = round(float(np.degrees(np.arccos(np.clip(abs(axis @ axis_true), -1, 1)))), 4)
    meets = {
        "focal": out["focal_err_pct"]["worst"] <= TARGETS["focal_pct"],
        "principal_point": out["principal_point_err_px"]["worst"] <= TARGETS["principal_point_px"],
        "rotation": out["rotation_err_deg"]["worst"] <= TARGETS["rotation_deg"],
        "translation": out["translation_err_mm"]["worst"] <= TARGETS["translation_mm"],
        **({"axis": out["axis_err_deg"] <= TARGETS["axis_deg"]} if "axis_err_deg" in out else {}),
        "solve_time": solve_s <= 60.0,
    }
    out["meets"] = {key: bool(value) for key, value in meets.items()}
    print(json.dumps(out), file=sys.stderr, flush=True)  # each solve as it ends (they take minutes)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    from rigctl.backends import PLAN_CORNER_NOISE_PX

    parser.add_argument(
        "--noise", type=float, default=PLAN_CORNER_NOISE_PX, help="corner noise, px a coordinate (default %(default)s)"
    )
    parser.add_argument("--max-poses", type=int, default=400)
    parser.add_argument("--sweep", default="-45:60:15", help="turntable angles START:STOP:STEP, or none")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--skip-solves", action="store_true", help="only the predicted sigmas")
    parser.add_argument("--data", type=Path, help="a data root whose plan cache to use (as rig calibrate capture)")
    parser.add_argument("--board", type=Path, help="a board spec file (default: the default ChArUco board)")
    args = parser.parse_args()

    from calibrate.planning import SigmaTargets
    from capture.plans import parse_sweep, sweep_plan
    from rig.boards import CALIBRATION_BOARD, BoardSpec
    from rig.config import RigConfig
    from rig.geometry.transforms import Transform
    from rigctl.backends import nominal_cameras, planned_board_scene
    from sim.array import build_array
    from sim.board import T_table_board_default
    from sim.rig import calibration_poses

    config = RigConfig()
    spec = BoardSpec.load(args.board) if args.board else BoardSpec(**CALIBRATION_BOARD)
    board = spec.chessboard_corners()
    array = build_array(config)
    T0, T_table_board = array.T_rig_table(0.0), T_table_board_default(spec)
    views, nominal = nominal_cameras(config)
    sweep = [] if args.sweep == "none" else [a for a in sweep_plan(*parse_sweep(args.sweep)).angles() if a is not None]

    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as cache:
        scene = planned_board_scene(config, spec, args.max_poses, args.data or Path(cache))
    plan_s = time.perf_counter() - start
    planned = [T0 @ Transform.from_matrix(np.array(m)) @ T_table_board for m in scene.metadata["holder_poses"]]
    present = [T0 @ T @ T_table_board for T in calibration_poses(config.sim.seed, 64)]

    checkpoints = {10, 20, 40, 64, 100, 150, 200, 250, 300, len(planned)}
    planned_path = trajectory(nominal, views, board, planned, args.noise, checkpoints)
    planned_sigmas = {k: v for k, v in planned_path.items() if k in checkpoints}
    present_sigmas = {
        k: v for k, v in trajectory(nominal, views, board, present, args.noise, set()).items() if k in (10, 20, 40, 64)
    }
    pp40, pp64 = present_sigmas[40]["principal_point_px"], present_sigmas[64]["principal_point_px"]
    # the present design's sigmas fall as 1/sqrt(n): its count for the principal point target, extrapolated
    targets = SigmaTargets()
    target_pp_sigma = targets.principal_point_px
    exponent = np.log(pp40 / pp64) / np.log(64 / 40)
    present_needed = int(np.ceil(64 * (pp64 / target_pp_sigma) ** (1 / exponent)))
    report = {
        "bench": "calibration_plan",
        "machine": machine(),
        "corner_noise_px": args.noise,
        "board": spec.to_json(),
        "sigma_targets": targets.to_json(),
        "planning_s": round(plan_s, 1),
        "planned_poses": len(planned),
        "planned_targets_met": scene.metadata["pose_plan"]["targets_met"],
        "predicted_worst_sigma": {
            "planned": {str(k): v for k, v in sorted(planned_sigmas.items())},
            "present": {str(k): v for k, v in sorted(present_sigmas.items())},
        },
        "planned_poses_to_match_present": {
            "40": first_reaching(planned_path, pp40),
            "64": first_reaching(planned_path, pp64),
        },
        "present_poses_for_targets_extrapolated": present_needed,
        "present_sigma_exponent": round(float(exponent), 3),
    }
    if not args.skip_solves:
        report["solve"] = {
            "present_40": solve(array, board, present[:40], sweep, T_table_board, args.noise, args.seed),
            "present_64": solve(array, board, present, sweep, T_table_board, args.noise, args.seed),
            "planned": solve(array, board, planned, sweep, T_table_board, args.noise, args.seed),
        }
    report["peak_rss_mb"] = peak_rss_mb()
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
