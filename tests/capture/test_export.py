"""Exporters on sim captures: COLMAP text models read back by pycolmap and nerfstudio transforms.json project the
scene's true points where our camera model does, in the table frame for a sweep."""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from capture.export import export_capture, export_colmap, export_nerfstudio
from capture.plans import light_field_plan, sweep_plan
from capture.runner import Runner
from capture.store import CaptureStore
from rig.errors import ConfigError, ExportError
from rig.geometry.calibration import calibration_for_capture, load_calibration
from rig.geometry.camera import CameraModel
from rig.geometry.transforms import Transform
from sim.rig import build_sim_rig
from tests.conftest import small_config

TOLERANCE_PX = 1e-6  # both sides are exact float64 projections of the same model


def make_capture(data_root: Path, plan) -> Path:
    store = CaptureStore(data_root, durable=False)
    try:
        with build_sim_rig(small_config(), "sphere") as devices:
            return Runner(devices, store).run(plan, 12, {"scene": {"name": "sphere"}}).capture_dir
    finally:
        store.close()


@pytest.fixture(scope="module")
def sweep_capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_capture(tmp_path_factory.mktemp("sweep"), sweep_plan(0, 60, 30))


@pytest.fixture(scope="module")
def light_field_capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_capture(tmp_path_factory.mktemp("lightfield"), light_field_plan())


def scene_points(capture_dir: Path, count: int = 40) -> np.ndarray:
    """(count, 3) float64 vertices of ground_truth/scene.ply (binary PLY, xyz float32 + rgb uchar), table frame."""
    data = (capture_dir / "ground_truth/scene.ply").read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode()
    vertices = int(next(line.split()[2] for line in header.splitlines() if line.startswith("element vertex")))
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    table = np.frombuffer(data, dtype=dtype, count=vertices, offset=end)
    xyz = np.stack([table["x"], table["y"], table["z"]], axis=1).astype(np.float64)
    return xyz[np.linspace(0, vertices - 1, count).astype(int)]


def truth_T_rig_table(capture_dir: Path) -> dict[str, Transform]:
    """Per frameset directory name ("000"), the sim's true T_rig_table."""
    scene = json.loads((capture_dir / "ground_truth/scene.json").read_text())
    return {key: Transform.from_matrix(np.array(value["T_rig_table"])) for key, value in scene["framesets"].items()}


def our_pixels(calibration: dict, view: str, points_rig: np.ndarray) -> np.ndarray:
    pixels, depth = CameraModel.from_json(calibration["cameras"][view]).project(points_rig)
    assert np.all(depth > 0)
    return pixels


def split_name(name: str) -> tuple[str, str]:
    """Split an image name: 001/r0c2.png -> ("001", "r0c2")."""
    frameset, file_name = name.split("/")
    return frameset, file_name.split(".")[0]


# --- COLMAP ---------------------------------------------------------------------------------------------------------
def test_colmap_model_reads_back_and_projects_true_points_like_our_camera_model(sweep_capture, tmp_path) -> None:
    calibration = calibration_for_capture(sweep_capture)
    summary = export_colmap(sweep_capture, tmp_path / "colmap", calibration)
    assert summary["world"] == "table" and summary["camera_models"] == ["OPENCV"]
    model = pycolmap.Reconstruction(tmp_path / "colmap")
    assert (model.num_cameras(), model.num_images(), model.num_frames(), model.num_rigs()) == (6, 12, 2, 1)
    assert summary["cameras"] == 6 and summary["images"] == 12 and summary["frames"] == 2
    (rig,) = model.rigs.values()
    assert rig.num_sensors() == 6
    for image in model.images.values():
        assert (tmp_path / "colmap/images" / image.name).is_file()
    points_table = scene_points(sweep_capture)
    poses = truth_T_rig_table(sweep_capture)
    for image in model.images.values():
        frameset, view = split_name(image.name)
        entry = calibration["cameras"][view]
        camera = model.camera(image.camera_id)
        K = np.array(entry["K"])
        expected_params = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, *entry["dist"][:4]]
        np.testing.assert_allclose(camera.params, expected_params, rtol=1e-14, atol=1e-15)
        assert (camera.width, camera.height) == tuple(entry["image_size"])
        colmap = np.array([image.project_point(point) for point in points_table])
        ours = our_pixels(calibration, view, poses[frameset].apply(points_table))
        np.testing.assert_allclose(colmap - 0.5, ours, atol=TOLERANCE_PX, rtol=0)


def test_colmap_principal_point_convention_is_pixel_centres_at_half() -> None:
    """COLMAP's default principal point is width/2 (pixel centres at +0.5), ours would be (width - 1)/2."""
    camera = pycolmap.Camera.create_from_model_name(1, "PINHOLE", 100.0, 160, 120)
    assert list(camera.params[2:]) == [80.0, 60.0]
    np.testing.assert_allclose(camera.img_from_cam(np.array([0.0, 0.0, 1.0])), [80.0, 60.0])


def test_colmap_rig_sensors_are_poses_relative_to_the_reference_camera(sweep_capture, tmp_path) -> None:
    calibration = calibration_for_capture(sweep_capture)
    export_colmap(sweep_capture, tmp_path / "colmap", calibration)
    model = pycolmap.Reconstruction(tmp_path / "colmap")
    (rig,) = model.rigs.values()
    cameras = {model.camera(image.camera_id).camera_id: split_name(image.name)[1] for image in model.images.values()}
    T_ref_rig = CameraModel.from_json(calibration["cameras"]["r0c0"]).T_cam_rig
    assert cameras[rig.ref_sensor_id.id] == "r0c0"
    for sensor_id in rig.non_ref_sensors:
        T_cam_rig = CameraModel.from_json(calibration["cameras"][cameras[sensor_id.id]]).T_cam_rig
        expected = (T_cam_rig @ T_ref_rig.inverse()).as_matrix()[:3]
        np.testing.assert_allclose(rig.sensor_from_rig(sensor_id).matrix(), expected, atol=1e-12)


def test_sweep_world_is_the_table_frame(sweep_capture, tmp_path) -> None:
    """A table-fixed point keeps one world position across framesets, and the cameras orbit the table axis."""
    calibration = calibration_for_capture(sweep_capture)
    export_colmap(sweep_capture, tmp_path / "colmap", calibration)
    model = pycolmap.Reconstruction(tmp_path / "colmap")
    by_name = {image.name: image for image in model.images.values()}
    centre_0 = by_name["000/r0c0.png"].projection_center()
    centre_30 = by_name["001/r0c0.png"].projection_center()
    # The table turned +30 deg (counter-clockwise from above), so in the table frame the camera moved -30 deg.
    angle = np.radians(-30.0)
    R_z = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    np.testing.assert_allclose(centre_30, R_z @ centre_0, atol=1e-12)
    point = scene_points(sweep_capture, 1)[0]
    poses = truth_T_rig_table(sweep_capture)
    for name in ("000/r1c1.png", "001/r1c1.png"):
        ours = our_pixels(calibration, "r1c1", poses[name[:3]].apply(point[None]))[0]
        np.testing.assert_allclose(by_name[name].project_point(point) - 0.5, ours, atol=TOLERANCE_PX)


def test_full_opencv_model_when_k3_or_rational_terms_are_used(light_field_capture, tmp_path) -> None:
    calibration = copy.deepcopy(calibration_for_capture(light_field_capture))
    for entry in calibration["cameras"].values():
        entry["dist"] = [*entry["dist"][:4], 0.01, 0.002, -0.001, 0.0005]
    summary = export_colmap(light_field_capture, tmp_path / "colmap", calibration)
    assert summary["camera_models"] == ["FULL_OPENCV"] and summary["world"] == "rig"
    model = pycolmap.Reconstruction(tmp_path / "colmap")
    rng = np.random.default_rng(3)
    points_rig = np.array([0.0, 0.0, 1.0]) + rng.uniform(-0.1, 0.1, (30, 3))
    for image in model.images.values():
        view = split_name(image.name)[1]
        colmap = np.array([image.project_point(point) for point in points_rig])
        np.testing.assert_allclose(colmap - 0.5, our_pixels(calibration, view, points_rig), atol=TOLERANCE_PX)


# --- nerfstudio -----------------------------------------------------------------------------------------------------
def nerfstudio_project(frame: dict, points_world: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) in our convention from a transforms.json frame: undo the OpenGL flip and the +0.5 shift."""
    camera_to_world = np.array(frame["transform_matrix"]) @ np.diag([1.0, -1.0, -1.0, 1.0])
    T_cam_world = Transform.from_matrix(camera_to_world).inverse()
    K = np.array([[frame["fl_x"], 0, frame["cx"] - 0.5], [0, frame["fl_y"], frame["cy"] - 0.5], [0, 0, 1.0]])
    dist = np.array([frame["k1"], frame["k2"], frame["p1"], frame["p2"], frame.get("k3", 0.0)])
    pixels, _ = cv2.projectPoints(points_world, T_cam_world.rvec(), T_cam_world.t, K, dist)
    return pixels.reshape(-1, 2)


def test_nerfstudio_transforms_project_true_points_like_our_camera_model(sweep_capture, tmp_path) -> None:
    calibration = calibration_for_capture(sweep_capture)
    out = tmp_path / "ns"
    summary = export_nerfstudio(sweep_capture, out, calibration)
    transforms = json.loads((out / "transforms.json").read_text())
    assert summary["frames"] == len(transforms["frames"]) == 12 and transforms["camera_model"] == "OPENCV"
    points_table = scene_points(sweep_capture)
    poses = truth_T_rig_table(sweep_capture)
    for frame in transforms["frames"]:
        assert (out / frame["file_path"]).is_file()
        frameset, view = split_name(frame["file_path"].removeprefix("images/"))
        assert (frame["w"], frame["h"]) == tuple(calibration["cameras"][view]["image_size"])
        ours = our_pixels(calibration, view, poses[frameset].apply(points_table))
        np.testing.assert_allclose(nerfstudio_project(frame, points_table), ours, atol=TOLERANCE_PX, rtol=0)


def test_nerfstudio_camera_looks_along_minus_z_with_y_up(light_field_capture, tmp_path) -> None:
    calibration = calibration_for_capture(light_field_capture)
    export_nerfstudio(light_field_capture, tmp_path / "ns", calibration)
    frame = json.loads((tmp_path / "ns/transforms.json").read_text())["frames"][0]
    camera_to_world = np.array(frame["transform_matrix"])
    T_cam_rig = CameraModel.from_json(calibration["cameras"]["r0c0"]).T_cam_rig
    np.testing.assert_allclose(camera_to_world[:3, 2], -T_cam_rig.R[2], atol=1e-12)  # -z_gl = optical axis (rig)
    np.testing.assert_allclose(camera_to_world[:3, 1], -T_cam_rig.R[1], atol=1e-12)  # +y_gl = image up


def test_nerfstudio_refuses_rational_distortion(light_field_capture, tmp_path) -> None:
    calibration = copy.deepcopy(calibration_for_capture(light_field_capture))
    calibration["cameras"]["r0c1"]["dist"] = [0.0, 0.0, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0]
    with pytest.raises(ExportError, match=r"r0c1.*rational"):
        export_nerfstudio(light_field_capture, tmp_path / "ns", calibration)


# --- refusals and calibration errors --------------------------------------------------------------------------------
def copy_capture(capture_dir: Path, target: Path, complete: bool = True, ground_truth: bool = True) -> Path:
    shutil.copytree(capture_dir, target, ignore=None if ground_truth else shutil.ignore_patterns("ground_truth"))
    manifest = json.loads((target / "manifest.json").read_text())
    manifest.update(complete=complete, status="complete" if complete else "aborted")
    (target / "manifest.json").write_text(json.dumps(manifest))
    return target


def test_incomplete_capture_is_refused_unless_allowed(light_field_capture, tmp_path) -> None:
    capture = copy_capture(light_field_capture, tmp_path / "capture", complete=False)
    calibration = calibration_for_capture(capture)
    for exporter in (export_colmap, export_nerfstudio):
        with pytest.raises(ExportError, match=r"incomplete.*aborted"):
            exporter(capture, tmp_path / exporter.__name__, calibration)
        assert not (tmp_path / exporter.__name__).exists()
    assert export_colmap(capture, tmp_path / "allowed", calibration, allow_incomplete=True)["images"] == 6


def test_missing_calibration_asks_for_one(light_field_capture, tmp_path) -> None:
    capture = copy_capture(light_field_capture, tmp_path / "capture", ground_truth=False)
    with pytest.raises(ConfigError, match="--calibration FILE"):
        export_capture("colmap", capture, tmp_path / "out")
    with pytest.raises(ConfigError, match="does not exist"):
        calibration_for_capture(capture, tmp_path / "nowhere.json")
    calibration_file = tmp_path / "calibration.json"
    shutil.copyfile(light_field_capture / "ground_truth/cameras.json", calibration_file)
    assert export_capture("nerfstudio", capture, tmp_path / "out", calibration_file)["frames"] == 6


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda c: c["cameras"]["r0c1"].pop("K"), r"cameras\.r0c1\.K is missing"),
        (lambda c: c["cameras"]["r1c0"].update(dist=[0.1, 0.2, 0.3]), r"cameras\.r1c0\.dist"),
        (lambda c: c["cameras"]["r0c0"].update(R_cam_rig=[[2, 0, 0], [0, 1, 0], [0, 0, 1]]), r"r0c0\.R_cam_rig"),
        (lambda c: c["cameras"]["r0c2"].update(t_cam_rig=[0, 0]), r"cameras\.r0c2\.t_cam_rig must have shape"),
        (lambda c: c["turntable"].update(axis_rig=[0, 0, 0]), r"turntable\.axis_rig"),
        (lambda c: c.pop("cameras"), r"'cameras'"),
    ],
)
def test_malformed_calibration_names_the_file_and_key(light_field_capture, tmp_path, edit, message) -> None:
    calibration = json.loads((light_field_capture / "ground_truth/cameras.json").read_text())
    edit(calibration)
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(calibration))
    with pytest.raises(ConfigError, match=message) as raised:
        load_calibration(path)
    assert str(path) in str(raised.value)


def test_calibration_that_is_not_json_is_a_config_error(tmp_path) -> None:
    path = tmp_path / "calibration.json"
    path.write_text("{not json")
    with pytest.raises(ConfigError, match="cannot read calibration file"):
        load_calibration(path)


def test_sweep_without_turntable_calibration_is_refused(sweep_capture, tmp_path) -> None:
    calibration = copy.deepcopy(calibration_for_capture(sweep_capture))
    del calibration["turntable"]
    with pytest.raises(ExportError, match="turntable"):
        export_colmap(sweep_capture, tmp_path / "colmap", calibration)


def test_calibration_missing_a_view_and_occupied_out_dir_are_refused(light_field_capture, tmp_path) -> None:
    calibration = copy.deepcopy(calibration_for_capture(light_field_capture))
    del calibration["cameras"]["r1c2"]
    with pytest.raises(ConfigError, match="r1c2"):
        export_colmap(light_field_capture, tmp_path / "colmap", calibration)
    occupied = tmp_path / "occupied"
    occupied.mkdir()
    (occupied / "keep.txt").write_text("mine")
    with pytest.raises(ExportError, match="not empty"):
        export_nerfstudio(light_field_capture, occupied, calibration_for_capture(light_field_capture))
