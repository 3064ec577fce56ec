"""`rig calibrate capture` and `rig calibrate solve`."""

from __future__ import annotations

import json
import secrets
from pathlib import Path
from typing import Any

import numpy as np

from rig.config import default_data_root, resolve_config
from rig.errors import ConfigError

CALIBRATION_BOARD = {"squares_x": 9, "squares_y": 6, "square_m": 0.035, "marker_m": 0.026}


def run_calibration_capture(
    data: Path | None,
    rig_file: Path | None,
    poses: int,
    board_file: Path | None,
    seed: int | None,
    sweep: str | None = None,
) -> dict[str, Any]:
    """Sim: the board holder moves a ChArUco board through `poses` poses that every camera sees."""
    from capture.plans import board_pose_plan
    from rig.boards import BoardSpec
    from rig.cli.backends import open_store_and_devices
    from rig.cli.capture_cmd import run_plan

    config = resolve_config(rig_file)
    if config.rig.backend != "sim":
        raise ConfigError(
            f"rig calibrate capture drives the sim's board holder; for backend {config.rig.backend!r} the operator "
            "guide with live coverage is not written yet — capture board images and use rig calibrate solve --images"
        )
    if seed is not None:
        config = config.with_updates(sim={"seed": seed})
    spec = BoardSpec.load(board_file) if board_file else BoardSpec(**CALIBRATION_BOARD)
    from capture.plans import parse_sweep
    from sim.board import make_board_scene  # the composition root may pick the sim's scene

    plan = board_pose_plan(poses, parse_sweep(sweep) if sweep else None)
    store, devices = open_store_and_devices(config, data or default_data_root(), make_board_scene(spec))
    info = {"scene": devices.ground_truth.scene_info(), "board": spec.to_json()}
    summary = run_plan(config, store, devices, plan, None, info)
    return {"ok": True, **{k: v for k, v in summary.items() if k not in ("subject", "complete")}}


def run_calibration_solve(
    capture_dirs: list[Path],
    board_file: Path | None,
    distortion: int,
    out: Path | None,
    data: Path | None,
    images: Path | None = None,
) -> dict[str, Any]:
    """Detect, solve, write calibration.json (and compare with the sim's truth when the captures have it). With
    `images`, the frames come from a folder DIR/<camera-name>/<frame>.png|jpg instead of captures."""
    from calibrate.from_captures import board_spec_of, observations_from_captures
    from calibrate.solver import calibrate_rig
    from capture.store import CaptureStore, now_iso
    from rig.boards import BoardSpec

    if images is not None and capture_dirs:
        raise ConfigError("give capture directories or --images DIR, not both")
    if images is None and not capture_dirs:
        raise ConfigError("name at least one calibration capture directory (or --images DIR --board FILE)")
    if board_file is not None:
        spec = BoardSpec.load(board_file)
    elif images is not None:
        raise ConfigError("--images needs the board's spec: --board FILE (JSON or TOML, see docs/calibration.md)")
    else:
        spec = board_spec_of(capture_dirs[0])
        if spec is None:
            raise ConfigError(f"{capture_dirs[0]} does not say which board it shows; give its spec with --board FILE")
    if images is not None:
        from calibrate.from_images import observations_from_image_folder

        observations, counts = observations_from_image_folder(Path(images), spec)
        counts = {k: v for k, v in counts.items() if k != "cameras"}
        turntable: dict[str, float] = {}
    else:
        observations, counts = observations_from_captures([Path(d) for d in capture_dirs], spec)
        turntable = counts.pop("turntable_deg")
    result = calibrate_rig(observations, distortion=distortion, turntable_deg=turntable or None)
    created = now_iso()
    calibration_id = f"{created[:19].replace('-', '').replace(':', '')}-{secrets.token_hex(3)}"
    store = CaptureStore(data or default_data_root())
    directory = Path(out) if out else store.root / "calibrations" / calibration_id
    directory.mkdir(parents=True, exist_ok=False)
    document = {
        **result.to_json(),
        "calibration_id": calibration_id,
        "created": created,
        "captures": [str(d) for d in capture_dirs],
        **({"images": str(images)} if images is not None else {}),
        "board": spec.to_json(),
        **counts,
    }
    color, color_problem, truth = None, "no capture to take colours from (--images)", None
    if capture_dirs:
        color, color_problem = _color_correction(Path(capture_dirs[0]), spec, result.reference)
    if color is not None:
        document["color"] = color
        if color_problem:
            document["warnings"] = [
                *document["warnings"],
                f"no colour correction for {', '.join(color['uncorrected'])}: {color_problem}",
            ]
    else:
        document["warnings"] = [*document["warnings"], f"no colour correction: {color_problem}"]
    if capture_dirs:
        truth = _compare_with_truth(Path(capture_dirs[0]), result, color)
    if truth is not None:
        document["vs_ground_truth"] = truth
    (directory / "calibration.json").write_text(json.dumps(document, indent=1) + "\n")
    from calibrate.report import write_report

    report = str(write_report(result, directory))
    with store.catalog.transaction() as db:
        db.execute(
            "INSERT INTO calibrations (calib_id, path, created, rms_px, info) VALUES (?, ?, ?, ?, ?)",
            (calibration_id, str(directory), created, result.rms_px, json.dumps({"cameras": len(result.cameras)})),
        )
    store.close()
    return {
        "ok": True,
        "calibration_dir": str(directory),
        "calibration_id": calibration_id,
        "rms_px": round(result.rms_px, 4),
        "cameras": len(result.cameras),
        "observations": result.observations.count,
        "outliers": int((~result.inlier).sum()),
        "warnings": document["warnings"],
        "report": report,
        **counts,
        **({"vs_ground_truth": truth} if truth else {}),
    }


def _color_correction(capture_dir: Path, spec: Any, reference: str) -> tuple[dict | None, str | None]:
    """Gain/offset per camera onto the reference camera from the board's squares in the first frameset (where the
    board faces the whole array); (None, why) when that is not possible (board not seen by all, clipped whites)."""
    import cv2

    from calibrate.color import ColorCalibrationError, color_json, fit_gain_offset, square_samples
    from calibrate.detect import detect_board
    from capture.store import read_manifest

    frameset = read_manifest(capture_dir)["framesets"][0]
    samples = {}
    problems = []
    for view, entry in frameset["views"].items():
        image = cv2.imread(str(capture_dir / entry["path"]), cv2.IMREAD_COLOR)
        try:
            samples[view] = square_samples(image, detect_board(image, spec), spec, view)
        except ColorCalibrationError as exc:
            problems.append(str(exc))
    if reference not in samples:
        return None, "; ".join(problems) or f"the reference camera {reference} has no colour samples"
    # camera by camera, so one camera whose whites clip (or that missed the board) leaves the others corrected
    corrections = {}
    for view in samples:
        try:
            corrections.update(fit_gain_offset({view: samples[view], reference: samples[reference]}, reference))
        except ColorCalibrationError as exc:
            problems.append(str(exc))
    document = color_json({v: corrections[v] for v in samples if v in corrections}, reference)
    if problems:
        document["uncorrected"] = sorted(set(frameset["views"]) - set(document["cameras"]))
        return document, "; ".join(problems)
    return document, None


def _compare_with_truth(capture_dir: Path, result: Any, color_document: dict | None = None) -> dict[str, float] | None:
    """Errors against a sim capture's true cameras, in the estimated rig frame (the reference camera's)."""
    path = capture_dir / "ground_truth" / "cameras.json"
    if not path.is_file():
        return None
    from rig.geometry.camera import CameraModel
    from rig.geometry.transforms import angle_between_rotations_rad

    document = json.loads(path.read_text())
    truth = {v: CameraModel.from_json(e) for v, e in document["cameras"].items()}
    reference = truth[result.reference]
    focal, principal, rotation, translation, sigmas = [], [], [], [], []
    for view, camera in result.cameras.items():
        true = truth[view]
        std_intrinsic, std_pose = result.intrinsic_std[view], result.extrinsic_std[view]
        focal.append(abs(camera.K[0, 0] / true.K[0, 0] - 1))
        pp_error = np.abs(camera.K[:2, 2] - true.K[:2, 2])
        principal.append(float(pp_error.max()))
        T = true.T_cam_rig @ reference.T_cam_rig.inverse()
        angle = angle_between_rotations_rad(camera.T_cam_rig.R, T.R)
        rotation.append(np.degrees(angle))
        translation.append(float(np.linalg.norm(camera.T_cam_rig.t - T.t)))
        # The same errors in units of the solver's own standard deviations (is its uncertainty honest?).
        sigmas.append(abs(camera.K[0, 0] - true.K[0, 0]) / std_intrinsic[0])
        sigmas += list(pp_error / std_intrinsic[2:4])
        if view != result.reference:
            sigmas += [angle / np.linalg.norm(std_pose[:3]), translation[-1] / np.linalg.norm(std_pose[3:])]
    return {
        "max_focal_error_percent": 100 * max(focal),
        "max_principal_point_error_px": max(principal),
        "max_rotation_error_deg": max(rotation),
        "max_translation_error_mm": 1000 * max(translation),
        "worst_error_in_sigmas": float(max(sigmas)),
        **_turntable_errors(result, reference, document.get("turntable")),
        **_color_errors(color_document, document.get("color")),
    }


def _color_errors(estimated: dict | None, true_color: dict | None) -> dict[str, float]:
    """The largest error of the estimated camera-to-reference gain (relative) and offset (grey levels)."""
    if not estimated or not true_color:
        return {}
    reference = true_color[estimated["reference"]]
    g_r, o_r = np.array(reference["gain_bgr"]), np.array(reference["offset_bgr"])
    gain_errors, offset_errors = [], []
    for view, fitted in estimated["cameras"].items():
        g_c, o_c = np.array(true_color[view]["gain_bgr"]), np.array(true_color[view]["offset_bgr"])
        gain, offset = g_r / g_c, o_r - g_r / g_c * o_c
        gain_errors.append(np.abs(np.array(fitted["gain_bgr"]) / gain - 1).max())
        offset_errors.append(255 * np.abs(np.array(fitted["offset_bgr"]) - offset).max())
    return {
        "color_gain_error_percent": 100 * float(max(gain_errors)),
        "color_offset_error_grey_levels": float(max(offset_errors)),
    }


def _turntable_errors(result: Any, reference: Any, true_turntable: dict | None) -> dict[str, float]:
    """Axis direction and position errors, both in the estimated rig frame (the reference camera's)."""
    if not result.turntable or not true_turntable:
        return {}
    axis_true = reference.T_cam_rig.R @ np.array(true_turntable["axis_rig"])
    point_true = reference.T_cam_rig.apply(np.array(true_turntable["point_rig"]))
    axis = np.array(result.turntable["axis_rig"])
    offset = np.array(result.turntable["point_rig"]) - point_true
    offset -= (offset @ axis_true) * axis_true
    return {
        "turntable_axis_error_deg": float(np.degrees(np.arccos(np.clip(axis @ axis_true, -1.0, 1.0)))),
        "turntable_axis_offset_mm": float(1000 * np.linalg.norm(offset)),
    }
