"""Benchmark: pycolmap's (Ceres) bundle adjustment as a back end for the rig calibration, against ours on the same
observations, from the same start, at equal accuracy. Prints one JSON object.

    python bench/calibration_ceres.py [--poses 40] [--rows 6] [--cols 8] [--noise 0.2] [--seed 0]
                                      [--distortion 5|8] [--solvers SPARSE_SCHUR,DENSE_SCHUR,...] [--threads N]

The observations are bench/calibration.py's synthetic set (the sim array's exact cameras, its pose design, Gaussian
corner noise). One starting point for everyone: `calibrate.initialize.initial_guess` (per-camera OpenCV calibration
chained through the camera graph). Then, timed one after the other on the same machine:

- ours, as a user runs it: `calibrate.solver.calibrate_rig` (its own start, soft-L1 pass, rejection, final pass,
  covariance);
- ours, the plain least-squares adjustment alone from the shared start (`calibrate.solver._levenberg_marquardt`
  with no robust loss: the work pycolmap does below);
- pycolmap 4.x `create_default_bundle_adjuster` on a `Reconstruction` holding the same problem: one camera per view
  (COLMAP's pixel centres at 0.5: observations and cx, cy shifted by +0.5), the array as one rig (reference sensor =
  our reference camera, sensor_from_rig = T_cam_ref), one frame per board pose (rig_from_world = T_ref_board: the
  board is the world), one image per (camera, pose) seen, one Point3D per board corner, held constant (the board's
  known geometry), principal points refined, trivial loss; for each Ceres linear solver named.

Lens models: with --distortion 5 (the default, as our solver's) COLMAP has no 5-coefficient model: its OPENCV (k1 k2
p1 p2, k3 = 0) is compared with ours (k3 free); the sim's lenses have k3 = 0, so that favours COLMAP slightly. With
--distortion 8 both solve the same model (our k1 k2 p1 p2 k3 k4 k5 k6 = COLMAP's FULL_OPENCV), but on this set
neither converges in 100 iterations (measured; the rational terms are nearly degenerate with k1..k3).

Figures per solver: wall time, iterations, RMS (all computed by our projection on the result), focal %, principal
point px, rotation deg and translation mm against the truth (bench/calibration.py's `errors`), and the largest
difference from our plain solution (to say "equal accuracy").
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import calibration as synthetic  # bench/calibration.py: observations and error figures
from machine import machine, peak_rss_mb

COLMAP_PIXEL_SHIFT = 0.5  # COLMAP's pixel centres are at 0.5, ours at integers


def rigid3d(pycolmap, T):
    return pycolmap.Rigid3d(pycolmap.Rotation3d(T.R), T.t)


def transform(rigid):
    from rig.geometry.transforms import Transform

    return Transform(np.asarray(rigid.rotation.matrix(), float), np.asarray(rigid.translation, float).ravel())


def colmap_reconstruction(observations, guess, distortion: int):
    """The calibration problem as a pycolmap Reconstruction (see the module docstring) and its ids:
    (reconstruction, camera id per camera index, image id per (camera, frame), point3D id per corner id)."""
    import pycolmap

    reconstruction = pycolmap.Reconstruction()
    views = observations.views
    camera_ids = {c: c + 1 for c in range(len(views))}
    for c, view in enumerate(views):
        K, dist = guess.K[c], np.asarray(guess.dist[c], float)
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2] + COLMAP_PIXEL_SHIFT, K[1, 2] + COLMAP_PIXEL_SHIFT
        if distortion == 8:
            model, params = "FULL_OPENCV", [fx, fy, cx, cy, *dist[:5], 0.0, 0.0, 0.0]
        else:
            model, params = "OPENCV", [fx, fy, cx, cy, *dist[:4]]
        w, h = observations.image_sizes[view]
        reconstruction.add_camera(
            pycolmap.Camera(camera_id=camera_ids[c], model=model, width=w, height=h, params=[float(p) for p in params])
        )
    sensor = {c: pycolmap.sensor_t(pycolmap.SensorType.CAMERA, camera_ids[c]) for c in camera_ids}
    rig = pycolmap.Rig(rig_id=1)
    rig.add_ref_sensor(sensor[guess.reference])
    for c in range(len(views)):
        if c != guess.reference:
            rig.add_sensor(sensor[c], rigid3d(pycolmap, guess.T_cam_ref[c]))
    reconstruction.add_rig(rig)
    pairs = sorted(set(zip(observations.camera.tolist(), observations.frame.tolist(), strict=True)))
    image_ids = {pair: i + 1 for i, pair in enumerate(pairs)}
    rows_of: dict[tuple[int, int], np.ndarray] = {}
    order = np.lexsort((observations.frame, observations.camera))
    keys = observations.camera[order] * len(observations.frames) + observations.frame[order]
    starts = np.r_[0, np.nonzero(np.diff(keys))[0] + 1, len(order)]
    for a, b in itertools.pairwise(starts):
        rows_of[(int(observations.camera[order[a]]), int(observations.frame[order[a]]))] = order[a:b]
    for f in range(len(observations.frames)):
        frame = pycolmap.Frame(frame_id=f + 1, rig_id=1)
        frame.rig_from_world = rigid3d(pycolmap, guess.T_ref_board[f])
        images = []
        for c in range(len(views)):
            if (c, f) not in image_ids:
                continue
            image_id = image_ids[(c, f)]
            frame.add_data_id(pycolmap.data_t(sensor[c], image_id))
            keypoints = observations.pixel[rows_of[(c, f)]] + COLMAP_PIXEL_SHIFT
            image = pycolmap.Image(name=f"{views[c]}/{f:03d}", keypoints=keypoints, camera_id=camera_ids[c])
            image.image_id = image_id
            image.frame_id = f + 1
            images.append(image)
        reconstruction.add_frame(frame)
        for image in images:
            reconstruction.add_image(image)
        reconstruction.register_frame(f + 1)
    elements: dict[int, list] = {}
    for pair, rows in rows_of.items():
        for index, corner in enumerate(observations.corner[rows].tolist()):
            elements.setdefault(corner, []).append(pycolmap.TrackElement(image_ids[pair], index))
    point_ids = {
        corner: reconstruction.add_point3D(observations.board_points[corner], pycolmap.Track(track))
        for corner, track in sorted(elements.items())
    }
    return reconstruction, camera_ids, image_ids, point_ids


def colmap_solve(reconstruction, point_ids, solver: str, threads: int) -> dict:
    """Bundle-adjust in place: intrinsics (principal point included), sensor_from_rig, rig_from_world; the board's
    points constant. Returns the Ceres summary figures and the solve time."""
    import pycolmap

    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = True
    options.refine_principal_point = True
    options.refine_extra_params = True
    options.refine_points3D = False
    options.print_summary = False
    ceres = options.ceres
    solver_options = ceres.solver_options
    solver_options.num_threads = threads
    solver_options.max_num_iterations = 100
    solver_options.function_tolerance = 1e-10  # our LM stops at a relative cost decrease below 1e-10
    solver_options.gradient_tolerance = 1e-12
    solver_options.parameter_tolerance = 1e-10
    if solver != "auto":
        ceres.auto_select_solver_type = False
        solver_options.linear_solver_type = type(solver_options.linear_solver_type).__members__[solver]
        if solver == "ITERATIVE_SCHUR":
            solver_options.preconditioner_type = type(solver_options.preconditioner_type).__members__["SCHUR_JACOBI"]
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in reconstruction.images:
        config.add_image(image_id)
    for point_id in point_ids.values():
        config.add_constant_point(point_id)
    started = time.perf_counter()
    adjuster = pycolmap.create_default_bundle_adjuster(options, config, reconstruction)
    setup_s = time.perf_counter() - started
    summary = adjuster.solve()
    solve_s = time.perf_counter() - started
    out = {"setup_s": round(setup_s, 3), "solve_s": round(solve_s, 3)}
    ceres_summary = getattr(summary, "ceres_summary", None)
    if ceres_summary is not None:
        for name in (
            "num_successful_steps",
            "num_unsuccessful_steps",
            "linear_solver_type_used",
            "termination_type",
            "initial_cost",
            "final_cost",
        ):
            value = getattr(ceres_summary, name, None)
            if value is not None:
                out[name] = value if isinstance(value, int | float) else str(value)
    return out


def from_colmap(reconstruction, observations, camera_ids, reference: int, distortion: int):
    """Our parameters (InitialGuess-shaped: K, dist (d,), T_cam_ref, T_ref_board per index) from the solved model."""
    K, dist, T_cam_ref, T_ref_board = {}, {}, {}, {}
    rig = reconstruction.rig(1)
    import pycolmap

    for c in range(len(observations.views)):
        params = np.asarray(reconstruction.camera(camera_ids[c]).params, float)
        fx, fy, cx, cy = params[:4]
        K[c] = np.array([[fx, 0, cx - COLMAP_PIXEL_SHIFT], [0, fy, cy - COLMAP_PIXEL_SHIFT], [0, 0, 1.0]])
        d = np.zeros(distortion)
        d[: len(params) - 4] = params[4:]
        dist[c] = d
        if c != reference:
            T_cam_ref[c] = transform(rig.sensor_from_rig(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, camera_ids[c])))
    for f in range(len(observations.frames)):
        T_ref_board[f] = transform(reconstruction.frame(f + 1).rig_from_world)
    return K, dist, T_cam_ref, T_ref_board


def pack(layout, K, dist, T_cam_ref, T_ref_board) -> np.ndarray:
    """Our parameter vector (calibrate.layout) from per-index K (3, 3), dist (d,), T_cam_ref, T_ref_board."""
    from calibrate.layout import POSE

    x = np.zeros(layout.size)
    for c in range(layout.cameras):
        d = np.zeros(layout.distortion)
        d[: len(dist[c])] = dist[c][: layout.distortion]
        x[c * layout.intrinsic_size : (c + 1) * layout.intrinsic_size] = [
            K[c][0, 0],
            K[c][1, 1],
            K[c][0, 2],
            K[c][1, 2],
            *d,
        ]
    for c, slot in layout.extrinsic_slot.items():
        x[layout.extrinsics_start + slot * POSE : layout.extrinsics_start + (slot + 1) * POSE] = [
            *T_cam_ref[c].rvec(),
            *T_cam_ref[c].t,
        ]
    for f in layout.free_frames:
        start = layout.frames_start + layout.frame_slot[f] * POSE
        x[start : start + POSE] = [*T_ref_board[f].rvec(), *T_ref_board[f].t]
    return x


def figures(x, layout, observations, truth, reference_view: str) -> tuple[dict, dict]:
    """RMS (our projection) and the errors against the truth of parameter vector x; and the estimated cameras."""
    from calibrate.solver import _residuals
    from rig.geometry.transforms import Transform

    residual = _residuals(x, layout, observations).reshape(-1, 2)
    intrinsics, rvecs, tvecs, _ = layout.unpack(x)
    estimated = {}
    for c, view in enumerate(observations.views):
        fx, fy, cx, cy = intrinsics[c, :4]
        estimated[view] = (np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), Transform.from_rvec(rvecs[c], tvecs[c]))
    errors = synthetic.errors(estimated, truth, reference_view, list(observations.views))
    rms = float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))
    return {"rms_px": round(rms, 6), "errors": errors}, estimated


def difference(a: dict, b: dict, reference: str) -> dict:
    """Largest difference between two solutions' cameras: focal %, principal point px, rotation deg, position mm."""
    from rig.geometry.transforms import angle_between_rotations_rad

    focal, pp, rot, trans = [], [], [], []
    for view, (K, T) in a.items():
        K2, T2 = b[view]
        focal.append(100 * abs(K[0, 0] / K2[0, 0] - 1))
        pp.append(float(np.hypot(K[0, 2] - K2[0, 2], K[1, 2] - K2[1, 2])))
        if view != reference:
            rot.append(np.degrees(angle_between_rotations_rad(T.R, T2.R)))
            trans.append(1e3 * float(np.linalg.norm(T.t - T2.t)))
    return {
        "focal_pct": float(f"{max(focal):.3g}"),
        "principal_point_px": float(f"{max(pp):.3g}"),
        "rotation_deg": float(f"{max(rot):.3g}"),
        "translation_mm": float(f"{max(trans):.3g}"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--poses", type=int, default=40)
    parser.add_argument("--rows", type=int, default=6)
    parser.add_argument("--cols", type=int, default=8)
    parser.add_argument("--noise", type=float, default=0.2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--distortion", type=int, choices=(5, 8), default=5)
    parser.add_argument("--solvers", default="auto,SPARSE_SCHUR,DENSE_SCHUR,SPARSE_NORMAL_CHOLESKY")
    parser.add_argument("--threads", type=int, default=len(os.sched_getaffinity(0)))
    parser.add_argument("--skip-full", action="store_true", help="skip the full calibrate_rig run")
    args = parser.parse_args()
    started = time.perf_counter()

    import pycolmap

    from calibrate.initialize import initial_guess
    from calibrate.layout import ParameterLayout
    from calibrate.solver import _levenberg_marquardt, _pack, calibrate_rig
    from rig.config import RigConfig

    config = RigConfig.model_validate({"rig": {"rows": args.rows, "cols": args.cols}})
    observations, array, _, _, _, _ = synthetic.synthetic_observations(
        config, args.poses, args.noise, args.seed, 0.0, synthetic.parse_board("10x7@0.04")
    )
    truth = {str(v): t.camera for v, t in array.cameras.items()}
    results: dict = {
        "benchmark": "calibration_ceres",
        "machine": machine(),
        "pycolmap": pycolmap.__version__,
        "cameras": len(observations.views),
        "poses": args.poses,
        "noise_px": args.noise,
        "seed": args.seed,
        "corners": int(observations.count),
        "views": len(set(zip(observations.camera.tolist(), observations.frame.tolist(), strict=True))),
        "distortion": args.distortion,
        "colmap_model": "FULL_OPENCV" if args.distortion == 8 else "OPENCV (k3 = 0)",
        "threads": args.threads,
    }
    unseen = set(range(len(observations.frames))) - set(observations.frame.tolist())
    observations = observations.without_frames(unseen) if unseen else observations

    t0 = time.perf_counter()
    guess = initial_guess(observations)
    results["initial_guess_s"] = round(time.perf_counter() - t0, 2)
    reference = observations.views[guess.reference]
    results["reference"] = reference
    layout = ParameterLayout(
        len(observations.views),
        len(observations.frames),
        guess.reference,
        args.distortion,
        centre_board=observations.board_points.mean(axis=0),
    )
    x0 = _pack(guess, layout)
    start, _ = figures(x0, layout, observations, truth, reference)
    results["start"] = start

    if not args.skip_full:
        t0 = time.perf_counter()
        full = calibrate_rig(observations, distortion=args.distortion)
        full_s = time.perf_counter() - t0
        estimated = {v: (cam.K, cam.T_cam_rig) for v, cam in full.cameras.items()}
        results["ours_calibrate_rig"] = {
            "solve_s": round(full_s, 2),
            "what": "initial guess + soft-L1 pass + rejection + final pass + covariance",
            "iterations": full.iterations,
            "rms_px": round(full.rms_px, 6),
            "outliers": int((~full.inlier).sum()),
            "errors": synthetic.errors(estimated, truth, full.reference, list(observations.views)),
        }

    t0 = time.perf_counter()
    x_ours, iterations = _levenberg_marquardt(x0, layout, observations, None, 100)
    ours_s = time.perf_counter() - t0
    ours, ours_cameras = figures(x_ours, layout, observations, truth, reference)
    results["ours_plain_lm"] = {"solve_s": round(ours_s, 2), "iterations": iterations, **ours}

    colmap_runs = {}
    for solver in [s.strip() for s in args.solvers.split(",") if s.strip()]:
        t0 = time.perf_counter()
        reconstruction, camera_ids, _, point_ids = colmap_reconstruction(observations, guess, args.distortion)
        build_s = time.perf_counter() - t0
        try:
            run = colmap_solve(reconstruction, point_ids, solver, args.threads)
        except Exception as exc:  # a solver Ceres refuses for this problem: say so and go on
            colmap_runs[solver] = {"failed": f"{type(exc).__name__}: {exc}"[:500]}
            continue
        K, dist, T_cam_ref, T_ref_board = from_colmap(
            reconstruction, observations, camera_ids, guess.reference, args.distortion
        )
        x = pack(layout, K, dist, T_cam_ref, T_ref_board)
        solved, cameras = figures(x, layout, observations, truth, reference)
        colmap_runs[solver] = {
            "build_reconstruction_s": round(build_s, 2),
            **run,
            **solved,
            "max_difference_from_ours_plain": difference(cameras, ours_cameras, reference),
        }
    results["pycolmap_bundle_adjustment"] = colmap_runs
    results["total_s"] = round(time.perf_counter() - started, 1)
    results["peak_rss_mb"] = round(peak_rss_mb(), 1)
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
