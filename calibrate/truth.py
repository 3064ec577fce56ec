"""A sim calibration against the truth its capture records: per camera the focal, principal point, rotation and
translation errors in the estimated rig frame (the reference camera's), the same in the solver's own standard
deviations, the turntable axis and the colour correction."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from rig.geometry.camera import CameraModel
from rig.geometry.transforms import angle_between_rotations_rad


def compare_with_truth(capture_dir: Path, result: Any, color_document: dict | None = None) -> dict[str, Any] | None:
    """Errors of `result` (calibrate.solver.CalibrationResult) against the true cameras of the sim capture in
    `capture_dir` (ground_truth/cameras.json), in the estimated rig frame; None when the capture has no truth. The
    largest of each kind, and under "cameras" every camera's errors and the same in the solver's sigmas."""
    path = capture_dir / "ground_truth" / "cameras.json"
    if not path.is_file():
        return None
    document = json.loads(path.read_text())
    truth = {v: CameraModel.from_json(e) for v, e in document["cameras"].items()}
    reference = truth[result.reference]
    focal, principal, rotation, translation, sigmas = [], [], [], [], []
    cameras: dict[str, dict[str, float]] = {}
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
        own = [abs(camera.K[0, 0] - true.K[0, 0]) / std_intrinsic[0], *(pp_error / std_intrinsic[2:4])]
        entry = {
            "focal_error_percent": 100 * focal[-1],
            "focal_error_percent_sigmas": float(own[0]),
            "principal_point_error_px": principal[-1],
            "principal_point_error_px_sigmas": float(max(own[1:])),
            "rotation_error_deg": float(rotation[-1]),
            "translation_error_mm": 1000 * translation[-1],
        }
        if view != result.reference:
            pose_sigmas = [angle / np.linalg.norm(std_pose[:3]), translation[-1] / np.linalg.norm(std_pose[3:])]
            own += pose_sigmas
            entry["rotation_error_deg_sigmas"] = float(pose_sigmas[0])
            entry["translation_error_mm_sigmas"] = float(pose_sigmas[1])
        sigmas += own
        cameras[view] = entry
    return {
        "max_focal_error_percent": 100 * max(focal),
        "max_principal_point_error_px": max(principal),
        "max_rotation_error_deg": max(rotation),
        "max_translation_error_mm": 1000 * max(translation),
        "worst_error_in_sigmas": float(max(sigmas)),
        **_turntable_errors(result, reference, document.get("turntable")),
        **_color_errors(color_document, document.get("color")),
        "cameras": cameras,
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
