"""Benchmark: Kalibr's AprilGrid beside the ChArUco board, on the same sim rig and the same board poses: corner
accuracy against the sim's exact projection (raw and refined) and the calibration's errors against the truth.
Prints one JSON object.

    python bench/aprilgrid.py [--rows 2] [--cols 3] [--size 640x480] [--poses 12] [--seed 0]

For each board (the sim's default ChArUco board, `rig.boards.CALIBRATION_BOARD`: 9x6 squares of 35 mm, 40 corners;
the default `AprilGridSpec`: 6x4 tags of 40 mm, spacing 0.3, 96 corners; patterns of 315 x 210 and 324 x 220 mm),
`rig calibrate capture --board FILE --poses N` is run on the sim (the board holder's poses of `--seed`: the same for
both boards, about the board's centre) into a temporary data root, and the capture is solved as `rig calibrate solve`
does (`calibrate.workflow.gather_observations`, `calibrate.solver.calibrate_rig`).

- corners: every detected corner against the exact projection of the true board pose through the true camera
  (ground_truth/scene.json, cameras.json): mean offset (x, y), RMS and max px, and the share of the corners in view
  (facing the camera, inside the image) that were found. For the AprilGrid also OpenCV's own tag corners (no
  refinement, its contour refinement, its apriltag refinement) beside ours (contour + saddle cornerSubPix); a
  ChArUco detection has one kind (OpenCV's interpolated saddles with its own cornerSubPix).
- calibration: RMS px, and bench/calibration.py's `errors` (focal %, principal point px, rotation deg and translation
  mm of T_cam_ref, worst / median over the cameras, the worst errors in the solver's own standard deviations), and
  calibrate.truth's `worst_error_in_sigmas`.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import calibration as synthetic  # bench/calibration.py: the error figures
from machine import machine, peak_rss_mb

RIG_TOML = """
[rig]
name = "aprilgrid-bench"
rows = {rows}
cols = {cols}
[cameras]
width = {width}
height = {height}
[sim]
column_spacing_m = 0.12
row_spacing_m = 0.12
"""


def corner_stats(errors: list[np.ndarray], found: int, in_view: int) -> dict:
    """Mean offset, RMS and max of (N, 2) detected - true offsets, and the share of the corners in view found."""
    e = np.concatenate(errors) if errors else np.zeros((0, 2))
    norms = np.linalg.norm(e, axis=1)
    return {
        "corners": len(e),
        "found_of_in_view": round(found / max(in_view, 1), 4),
        "mean_offset_px": [round(float(v), 4) for v in e.mean(axis=0)] if len(e) else None,
        "rms_px": round(float(np.sqrt(np.mean(norms**2))), 4) if len(e) else None,
        "max_px": round(float(norms.max()), 3) if len(e) else None,
    }


def true_views(capture_dir: Path, spec) -> dict[tuple[str, str], tuple[np.ndarray, np.ndarray, Path]]:
    """Per (frameset name, view): the exact pixels of every corner (by id), which are in view (facing the camera and
    inside the image), and the image's path."""
    from capture.store import read_manifest
    from rig.geometry.camera import CameraModel
    from rig.geometry.transforms import Transform

    scene = json.loads((capture_dir / "ground_truth" / "scene.json").read_text())
    cameras = json.loads((capture_dir / "ground_truth" / "cameras.json").read_text())["cameras"]
    T_table_board = Transform.from_matrix(np.array(scene["T_table_board"]))
    corners = spec.chessboard_corners()
    # the printed side faces the camera when the board's z axis points away from it (ChArUco: z into the board) or
    # towards it (AprilGrid, Kalibr's frame: z out of the sheet)
    facing_sign = 1.0 if spec.to_json()["type"] == "charuco" else -1.0
    out = {}
    for frameset in read_manifest(capture_dir)["framesets"]:
        name = f"{frameset['index']:03d}"
        truth = scene["framesets"][name]
        T_rig_board = (
            Transform.from_matrix(np.array(truth["T_rig_table"]))
            @ Transform.from_matrix(np.array(truth["T_table_scene"]))
            @ T_table_board
        )
        for view, entry in frameset["views"].items():
            camera = CameraModel.from_json(cameras[view])
            pixels, z = camera.project(T_rig_board.apply(corners))
            w, h = camera.image_size
            facing = facing_sign * (camera.T_cam_rig.R @ T_rig_board.R)[2, 2] > 0
            inside = (z > 0) & (pixels[:, 0] >= 0) & (pixels[:, 0] <= w - 1) & (pixels[:, 1] >= 0)
            inside &= (pixels[:, 1] <= h - 1) & facing
            out[(name, view)] = (pixels, inside, capture_dir / entry["path"])
    return out


def corner_accuracy(capture_dir: Path, spec) -> dict:
    """Corner errors against the exact projection, per detector (refinement)."""
    from calibrate.aprilgrid import REFINEMENTS, aprilgrid_corners, find_tags
    from calibrate.detect import detect_board
    from rig.boards import AprilGridSpec

    views = true_views(capture_dir, spec)
    kinds = ("ours", *(r for r in REFINEMENTS if r != "saddle")) if isinstance(spec, AprilGridSpec) else ("ours",)
    errors: dict[str, list[np.ndarray]] = {kind: [] for kind in kinds}
    found = dict.fromkeys(kinds, 0)
    in_view = 0
    timings = dict.fromkeys(kinds, 0.0)
    for pixels, inside, path in views.values():
        gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        in_view += int(inside.sum())
        for kind in kinds:
            start = time.perf_counter()
            if kind == "ours":
                detection = detect_board(gray, spec)
                ids, corners = detection.ids, detection.corners
            else:
                ids, corners = aprilgrid_corners(find_tags(gray, spec, kind), spec)
            timings[kind] += time.perf_counter() - start
            errors[kind].append(corners - pixels[ids])
            found[kind] += len(ids)
    names = {"ours": "ours", "none": "opencv_raw", "contour": "opencv_contour", "apriltag": "opencv_apriltag"}
    return {
        names[kind]: {
            **corner_stats(errors[kind], found[kind], in_view),
            "ms_per_image": round(1000 * timings[kind] / max(len(views), 1), 1),
        }
        for kind in kinds
    }


def calibrate_capture(capture_dir: Path) -> dict:
    """The solve of `rig calibrate solve` (without its colour step) and its errors against the truth."""
    from calibrate.solver import calibrate_rig
    from calibrate.truth import compare_with_truth
    from calibrate.workflow import CalibrationInputs, gather_observations
    from rig.geometry.camera import CameraModel

    start = time.perf_counter()
    gathered = gather_observations(CalibrationInputs((capture_dir,)))
    detect_s = time.perf_counter() - start
    start = time.perf_counter()
    result = calibrate_rig(gathered.observations)
    solve_s = time.perf_counter() - start
    cameras = json.loads((capture_dir / "ground_truth" / "cameras.json").read_text())["cameras"]
    truth = {view: CameraModel.from_json(entry) for view, entry in cameras.items()}
    views = list(result.cameras)
    estimated = {view: (camera.K, camera.T_cam_rig) for view, camera in result.cameras.items()}
    std = {view: (result.intrinsic_std[view], result.extrinsic_std[view]) for view in views}
    errors = synthetic.errors(estimated, truth, result.reference, views, std)
    vs_truth = compare_with_truth(capture_dir, result)
    return {
        "observations": int(gathered.observations.count),
        "images_with_board": int(gathered.counts["images_with_board"]),
        "images": int(gathered.counts["images"]),
        "rms_px": round(float(result.rms_px), 4),
        "errors": errors,
        "worst_error_in_sigmas": round(float(vs_truth["worst_error_in_sigmas"]), 2),
        "detect_s": round(detect_s, 2),
        "solve_s": round(solve_s, 2),
    }


def run_board(name: str, spec, root: Path, args: argparse.Namespace) -> dict:
    from calibrate.targets import spec_files
    from rigctl.commands.calibrate import run_calibration_capture

    spec_path, text = spec_files(spec, root / name)["kalibr" if name == "aprilgrid" else "json"]
    spec_path.write_text(text)
    start = time.perf_counter()
    captured = run_calibration_capture(root / "data", root / "rig.toml", args.poses, spec_path, args.seed)
    capture_s = time.perf_counter() - start
    capture_dir = Path(captured["capture_dir"])
    return {
        "board": spec.describe(),
        "spec_file": spec_path.name,
        "capture_s": round(capture_s, 1),
        "corners": corner_accuracy(capture_dir, spec),
        "calibration": calibrate_capture(capture_dir),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rows", type=int, default=2)
    parser.add_argument("--cols", type=int, default=3)
    parser.add_argument("--size", default="640x480", help="WIDTHxHEIGHT of every camera")
    parser.add_argument("--poses", type=int, default=12)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.lower().split("x"))

    from rig.boards import CALIBRATION_BOARD, AprilGridSpec, BoardSpec

    report: dict = {
        "machine": machine(),
        "rig": {"rows": args.rows, "cols": args.cols, "size": [width, height], "poses": args.poses, "seed": args.seed},
    }
    with tempfile.TemporaryDirectory(prefix="aprilgrid-bench-") as temporary:
        root = Path(temporary)
        (root / "rig.toml").write_text(RIG_TOML.format(rows=args.rows, cols=args.cols, width=width, height=height))
        for name, spec in (("charuco", BoardSpec(**CALIBRATION_BOARD)), ("aprilgrid", AprilGridSpec())):
            report[name] = run_board(name, spec, root, args)
    report["peak_rss_mb"] = round(peak_rss_mb(), 1)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
