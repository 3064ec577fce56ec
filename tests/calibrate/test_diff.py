"""calibrate diff: projection differences between two calibrations against differences known in closed form (a
principal point shift, a focal length scale, a turned camera), in both modes, and the heatmap on one colour scale."""

from __future__ import annotations

import copy
import json
import math

import cv2
import numpy as np
import pytest

from calibrate.diff import camera_projection_diff, diff_calibrations, projection_diff, write_heatmap
from rig.errors import ConfigError
from rig.geometry.camera import CameraModel
from rig.geometry.transforms import Transform, rotation_about_axis
from tests.calibrate.test_exports import rig_calibration

ROUND_TRIP_PX = 1e-6  # unproject (cv2.undistortPoints iterated to 1e-10) then project: both are the same model


def edited(calibration: dict, view: str, **changes) -> dict:
    other = copy.deepcopy(calibration)
    other["cameras"][view].update(changes)
    return other


def test_identical_calibrations_differ_by_nothing_in_either_mode() -> None:
    calibration = rig_calibration()
    for mode in ("rotation", "rig"):
        for d in projection_diff(calibration, calibration, mode=mode).values():
            assert d.difference_px.shape == (40, 60) and d.max_px < ROUND_TRIP_PX


def test_principal_point_shift_is_its_length_in_rig_mode_and_mostly_a_rotation_otherwise() -> None:
    calibration = rig_calibration()
    K = np.array(calibration["cameras"]["r0c1"]["K"])
    K[0, 2] += 1.5
    K[1, 2] -= 2.0
    other = edited(calibration, "r0c1", K=K.tolist())
    rig = projection_diff(calibration, other, mode="rig")
    np.testing.assert_allclose(rig["r0c1"].difference_px, 2.5, atol=ROUND_TRIP_PX)  # cx, cy add after distortion
    assert rig["r0c0"].max_px < ROUND_TRIP_PX
    rotation = projection_diff(calibration, other)["r0c1"]
    # A rotation by about atan(2.5 px / f) absorbs most of the shift; the rest is the lens's non-uniform scale.
    assert rotation.rotation_deg == pytest.approx(math.degrees(math.atan(2.5 / K[0, 0])), rel=0.05)
    assert rotation.median_px < 0.5 < 2.5


def test_focal_scale_grows_with_the_distance_from_the_principal_point() -> None:
    """q = f * distorted(x) + c, so scaling f by s moves every pixel by (s - 1) |q - c| exactly."""
    calibration = rig_calibration()
    K = np.array(calibration["cameras"]["r1c0"]["K"])
    longer = K.copy()
    longer[0, 0] *= 1.001
    longer[1, 1] *= 1.001
    other = edited(calibration, "r1c0", K=longer.tolist())
    d = projection_diff(calibration, other, mode="rig")["r1c0"]
    xs, ys = np.meshgrid(d.xs, d.ys)
    expected = 0.001 * np.hypot(xs - K[0, 2], ys - K[1, 2])
    np.testing.assert_allclose(d.difference_px, expected, atol=ROUND_TRIP_PX)
    # No rotation makes a lens longer: the rotation mode sees the same difference, near the fitted centre at least.
    rotated = projection_diff(calibration, other)["r1c0"]
    assert rotated.max_px == pytest.approx(d.max_px, rel=0.1) and rotated.rotation_deg < 0.01


def test_a_turned_camera_is_no_difference_of_the_lens_but_is_one_in_the_rig_frame() -> None:
    calibration = rig_calibration()
    entry = calibration["cameras"]["r1c1"]
    turn = rotation_about_axis(np.array([0.3, 1.0, 0.1]), math.radians(0.5))
    T_cam_rig = Transform(np.array(entry["R_cam_rig"]), np.array(entry["t_cam_rig"]))
    turned = Transform(turn, np.zeros(3)) @ T_cam_rig  # the camera turned about its own centre
    other = edited(calibration, "r1c1", R_cam_rig=turned.R.tolist(), t_cam_rig=turned.t.tolist())
    rotation = projection_diff(calibration, other)["r1c1"]
    assert rotation.max_px < ROUND_TRIP_PX and rotation.rotation_deg < 1e-9  # the poses do not enter
    rig = projection_diff(calibration, other, mode="rig", distance_m=1.0)["r1c1"]
    focal = entry["K"][0][0]
    assert rig.median_px == pytest.approx(focal * math.radians(0.5), rel=0.1)  # ~7 px for 0.5 deg at f = 830


def test_rig_mode_range_matters_for_a_moved_camera() -> None:
    """A camera moved 5 mm sideways: at range d the pixels move by f * 5 mm / d (rig mode), nothing in rotation
    mode (points at infinity)."""
    calibration = rig_calibration()
    entry = calibration["cameras"]["r0c0"]
    other = edited(calibration, "r0c0", t_cam_rig=(np.array(entry["t_cam_rig"]) + np.array([0.005, 0, 0])).tolist())
    focal = entry["K"][0][0]
    for distance in (0.5, 2.0):
        d = projection_diff(calibration, other, mode="rig", distance_m=distance)["r0c0"]
        assert d.difference_px[20, 30] == pytest.approx(focal * 0.005 / distance, rel=0.02)
    assert projection_diff(calibration, other)["r0c0"].max_px < ROUND_TRIP_PX


def test_rig_mode_default_distance_is_to_the_turntable_point() -> None:
    calibration = rig_calibration()
    calibration["turntable"] = {"axis_rig": [0.0, -1.0, 0.0], "point_rig": [0.0, 0.0, 1.2]}
    d = projection_diff(calibration, calibration, mode="rig")["r0c0"]
    centre = CameraModel.from_json(calibration["cameras"]["r0c0"]).center_rig
    assert d.distance_m == pytest.approx(np.linalg.norm(np.array([0, 0, 1.2]) - centre))


def test_refusals_say_what_to_do() -> None:
    calibration = rig_calibration()
    smaller = edited(calibration, "r0c0", image_size=[320, 240])
    with pytest.raises(ConfigError, match=r"r0c0.*different image sizes.*same camera setting"):
        projection_diff(calibration, smaller)
    renamed = {"cameras": {"r5c7": calibration["cameras"]["r0c0"]}}
    with pytest.raises(ConfigError, match="no camera in common"):
        projection_diff(calibration, renamed)
    camera = CameraModel.from_json(calibration["cameras"]["r0c0"])
    with pytest.raises(ConfigError, match="rotation, rig"):
        camera_projection_diff(camera, camera, "r0c0", mode="both")
    with pytest.raises(ConfigError, match="2x2"):
        camera_projection_diff(camera, camera, "r0c0", grid=(1, 10))


def test_diff_calibrations_files_summary_and_heatmap_on_one_scale(tmp_path) -> None:
    calibration = rig_calibration()
    K = np.array(calibration["cameras"]["r0c1"]["K"])
    K[0, 2] += 3.0
    other = edited(calibration, "r0c1", K=K.tolist())
    del other["cameras"]["r1c1"]
    (tmp_path / "a").mkdir()
    (tmp_path / "a/calibration.json").write_text(json.dumps(calibration))
    (tmp_path / "b.json").write_text(json.dumps(other))
    summary = diff_calibrations(tmp_path / "a", tmp_path / "b.json", tmp_path / "diff.png", mode="rig")
    assert summary["a"] == str(tmp_path / "a/calibration.json") and summary["mode"] == "rig"
    assert list(summary["cameras"]) == ["r0c0", "r0c1", "r1c0"] and summary["only_in_a"] == ["r1c1"]
    assert summary["worst"] == {"view": "r0c1", "max_px": pytest.approx(3.0, abs=1e-5)}
    assert summary["cameras"]["r0c1"]["median_px"] == pytest.approx(3.0, abs=1e-5)
    assert summary["color_scale_px"] == pytest.approx(3.0, abs=1e-5)  # the largest difference of any camera
    image = cv2.imread(summary["heatmap"])
    assert image is not None and image.shape[0] > 100 and image.shape[1] > 100
    same = projection_diff(calibration, calibration)
    assert write_heatmap(same, tmp_path / "same.png") == pytest.approx(max(d.max_px for d in same.values()))
