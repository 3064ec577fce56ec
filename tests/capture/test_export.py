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
from rig.geometry.calibration import calibration_for_capture, load_calibration, table_frame_at_zero
from rig.geometry.camera import CameraModel
from rig.geometry.mesh import TriangleMesh
from rig.geometry.raycast import RayCaster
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
    """Split an image name: 001/r0c2.png (COLMAP) or f001_r0c2.png (nerfstudio) -> ("001", "r0c2")."""
    if "/" in name:
        frameset, file_name = name.split("/")
        return frameset, file_name.split(".")[0]
    frameset, view = Path(name).stem.split("_")
    return frameset.removeprefix("f"), view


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
    export_nerfstudio(light_field_capture, tmp_path / "ns", calibration, z_up=False)  # the rig frame, as compared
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


# --- nerfstudio: masks, depth, point cloud, unique names, z up ------------------------------------------------------
NERFSTUDIO_CAMERA_MODELS = ("PERSPECTIVE", "OPENCV", "OPENCV_FISHEYE", "EQUIRECTANGULAR", "OMNIDIRECTIONALSTEREO_L")
NERFSTUDIO_ORIENTATIONS = ("pca", "up", "vertical", "none")


def read_like_nerfstudio(data_dir: Path) -> dict:
    """transforms.json read the way nerfstudio 1.1.5's Nerfstudio dataparser (nerfstudio_dataparser.py) reads it:
    per-frame intrinsics (fl_x, fl_y, cx, cy, w, h, k1, k2, k3, p1, p2), mask_path / depth_file_path for every frame
    or none, ply_file_path relative to the data directory, camera_model and orientation_override from its lists;
    its downscale folders (images_2/, masks_2/, depths_2/) hold files by base name, so base names must be unique."""
    meta = json.loads((data_dir / "transforms.json").read_text())
    assert meta["camera_model"] in NERFSTUDIO_CAMERA_MODELS
    assert meta.get("orientation_override", "up") in NERFSTUDIO_ORIENTATIONS
    frames = meta["frames"]
    for key in ("fl_x", "fl_y", "cx", "cy", "w", "h", "transform_matrix"):
        assert all(key in frame for frame in frames), key
    for key, prefix in (("file_path", "images_"), ("mask_path", "masks_"), ("depth_file_path", "depths_")):
        paths = [Path(frame[key]) for frame in frames if key in frame]
        assert len(paths) in (0, len(frames)), f"{key} must be on every frame or none"
        assert len({path.name for path in paths}) == len(paths), f"{prefix}N/ would mix up frames by base name"
        assert all((data_dir / path).is_file() for path in paths)
    if "ply_file_path" in meta:
        assert (data_dir / meta["ply_file_path"]).is_file()
    for frame in frames:
        matrix = np.array(frame["transform_matrix"])
        assert matrix.shape == (4, 4) and np.allclose(matrix[3], [0, 0, 0, 1])
    return meta


def frame_pixel_to_world(frame: dict, pixels: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
    """(N, 3) world points of pixels (N, 2, our convention) at z-depths (N,) metres through a transforms.json frame."""
    K = np.array([[frame["fl_x"], 0, frame["cx"] - 0.5], [0, frame["fl_y"], frame["cy"] - 0.5], [0, 0, 1.0]])
    dist = np.array([frame["k1"], frame["k2"], frame["p1"], frame["p2"], frame.get("k3", 0.0)])
    normalized = cv2.undistortPoints(pixels.reshape(-1, 1, 2), K, dist).reshape(-1, 2)
    points_cam = np.column_stack([normalized * depth_m[:, None], depth_m])
    camera_to_world = np.array(frame["transform_matrix"]) @ np.diag([1.0, -1.0, -1.0, 1.0])
    return Transform.from_matrix(camera_to_world).apply(points_cam)


def test_nerfstudio_sweep_carries_masks_depth_and_points_with_unique_names(sweep_capture, tmp_path) -> None:
    import trimesh
    from PIL import Image

    out = tmp_path / "ns"
    summary = export_nerfstudio(sweep_capture, out, calibration_for_capture(sweep_capture))
    meta = read_like_nerfstudio(out)
    assert summary["world"] == "table" and summary["masks"] == summary["depths"] == summary["frames"] == 12
    names = sorted(frame["file_path"] for frame in meta["frames"])
    assert "images/f000_r0c0.png" in names and "images/f001_r0c0.png" in names
    assert meta["depth_unit_scale_factor"] == 1e-3  # nerfstudio's default: millimetres
    # The point cloud is the true scene mesh in the table frame (the world of a sweep).
    cloud = trimesh.load(out / meta["ply_file_path"], process=False)
    mesh = trimesh.load(sweep_capture / "ground_truth/scene.ply", process=False, force="mesh")
    assert summary["points"] == len(cloud.vertices) == len(mesh.vertices)
    np.testing.assert_allclose(cloud.vertices, mesh.vertices, atol=1e-6)  # float32 storage
    np.testing.assert_array_equal(np.asarray(cloud.colors)[:, :3], np.asarray(mesh.visual.vertex_colors)[:, :3])
    surface = RayCaster(TriangleMesh(np.asarray(cloud.vertices, dtype=np.float64), np.asarray(mesh.faces, np.int32)))
    for frame in meta["frames"]:
        frameset, view = split_name(frame["file_path"].removeprefix("images/"))
        mask = np.array(Image.open(out / frame["mask_path"]))
        assert mask.ndim == 2  # nerfstudio: "The mask image should have 1 channel"
        truth_mask = cv2.imread(str(sweep_capture / f"ground_truth/masks/{frameset}/{view}.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(mask.astype(bool), truth_mask > 0)  # white = keep = the subject
        depth_m = cv2.imread(str(out / frame["depth_file_path"]), cv2.IMREAD_ANYDEPTH) * meta["depth_unit_scale_factor"]
        truth_raw = cv2.imread(str(sweep_capture / f"ground_truth/depth/{frameset}/{view}.png"), cv2.IMREAD_UNCHANGED)
        truth_m = truth_raw * 1e-4
        assert np.all(np.abs(depth_m - truth_m) <= 0.5e-3 + 1e-9)  # millimetre rounding
        np.testing.assert_array_equal(depth_m > 0, truth_m > 0)
        # Depth, pose and point cloud agree: surface pixels at their depth lie on the exported surface, measured
        # along the pixel's ray from the camera centre (mm rounding of the depth; Embree's float32 hits).
        rows, cols = np.nonzero(truth_mask > 0)
        pick = np.linspace(0, len(rows) - 1, 25).astype(int)
        pixels = np.column_stack([cols[pick], rows[pick]]).astype(np.float64)
        world = frame_pixel_to_world(frame, pixels, depth_m[rows[pick], cols[pick]])
        centre = np.array(frame["transform_matrix"])[:3, 3]
        hits = surface.cast(centre, world - centre)
        np.testing.assert_allclose(hits.distance, np.linalg.norm(world - centre, axis=1), atol=1e-3)


@pytest.mark.parametrize("turntable", [True, False])
def test_nerfstudio_light_field_world_is_z_up(light_field_capture, tmp_path, turntable) -> None:
    calibration = copy.deepcopy(calibration_for_capture(light_field_capture))
    if not turntable:
        del calibration["turntable"]
    out = tmp_path / "ns"
    summary = export_nerfstudio(light_field_capture, out, calibration)
    meta = read_like_nerfstudio(out)
    if turntable:  # the table frame at 0 deg: z is the calibrated axis
        assert summary["world"] == meta["world"] == "table_at_0"
        T_rig_world = table_frame_at_zero(calibration["turntable"])
        np.testing.assert_allclose(
            T_rig_world.inverse().rotate(np.array(calibration["turntable"]["axis_rig"])), [0, 0, 1]
        )
    else:  # the rig turned so that z = -rig y (up as the array is mounted)
        assert summary["world"] == meta["world"] == "rig_z_up"
        T_rig_world = Transform(np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]), np.zeros(3))
    assert meta["orientation_override"] == "none"
    points_rig = np.array([0.0, 0.0, 1.0]) + np.random.default_rng(5).uniform(-0.1, 0.1, (30, 3))
    points_world = T_rig_world.inverse().apply(points_rig)
    for frame in meta["frames"]:
        view = split_name(frame["file_path"].removeprefix("images/"))[1]
        ours = our_pixels(calibration, view, points_rig)
        np.testing.assert_allclose(nerfstudio_project(frame, points_world), ours, atol=TOLERANCE_PX, rtol=0)
        up_gl = np.array(frame["transform_matrix"])[:3, 1]  # image up in the world
        assert up_gl[2] > np.cos(np.radians(5))  # the sim's cameras stand upright within a few degrees


def test_nerfstudio_without_ground_truth_has_no_masks_depth_or_points(light_field_capture, tmp_path) -> None:
    capture = copy_capture(light_field_capture, tmp_path / "capture", ground_truth=False)
    summary = export_nerfstudio(capture, tmp_path / "ns", calibration_for_capture(light_field_capture))
    meta = read_like_nerfstudio(tmp_path / "ns")
    assert (summary["masks"], summary["depths"], summary["points"]) == (0, 0, 0)
    assert not any("mask_path" in f or "depth_file_path" in f for f in meta["frames"]) and "ply_file_path" not in meta


# --- COLMAP: undistorted PINHOLE ------------------------------------------------------------------------------------
def test_colmap_undistorted_is_pinhole_and_projects_like_the_undistorted_camera(sweep_capture, tmp_path) -> None:
    calibration = calibration_for_capture(sweep_capture)
    summary = export_colmap(sweep_capture, tmp_path / "colmap", calibration, undistort=True)
    assert summary["camera_models"] == ["PINHOLE"] and summary["undistorted"] and summary["new_camera"] == "keep"
    model = pycolmap.Reconstruction(tmp_path / "colmap")
    points_table = scene_points(sweep_capture)
    poses = truth_T_rig_table(sweep_capture)
    for image in model.images.values():
        frameset, view = split_name(image.name)
        camera = CameraModel.from_json(calibration["cameras"][view])
        pinhole = CameraModel(camera.image_size, camera.K, np.zeros(5), camera.T_cam_rig)
        ours = pinhole.project(poses[frameset].apply(points_table))[0]
        colmap = np.array([image.project_point(point) for point in points_table])
        np.testing.assert_allclose(colmap - 0.5, ours, atol=TOLERANCE_PX, rtol=0)
        assert cv2.imread(str(tmp_path / "colmap/images" / image.name)).shape == (camera.height, camera.width, 3)


def test_colmap_undistorted_images_are_the_frames_remapped(light_field_capture, tmp_path) -> None:
    """Frames replaced by a linear ramp I(x, y) = 20 + 1.2 x + 0.2 y: the undistorted image at pixel p must be
    I(distort(p)), to uint8 rounding twice (bilinear interpolation of a linear ramp is exact)."""
    capture = copy_capture(light_field_capture, tmp_path / "capture")
    calibration = copy.deepcopy(calibration_for_capture(capture))
    for entry in calibration["cameras"].values():
        entry["dist"] = [-0.3, 0.08, 0.001, -0.002, 0.0]  # ~3 px at the corners: a wrong map shows
    manifest = json.loads((capture / "manifest.json").read_text())
    width, height = calibration["cameras"]["r0c0"]["image_size"]
    xs, ys = np.meshgrid(np.arange(width), np.arange(height))
    ramp = np.clip(np.rint(20 + 1.2 * xs + 0.2 * ys), 0, 255).astype(np.uint8)
    for entry in manifest["framesets"][0]["views"].values():
        cv2.imwrite(str(capture / entry["path"]), np.dstack([ramp] * 3))
    export_colmap(capture, tmp_path / "colmap", calibration, undistort=True)
    for view, entry in calibration["cameras"].items():
        camera = CameraModel.from_json(entry)
        undistorted = cv2.imread(str(tmp_path / f"colmap/images/000/{view}.png"))[..., 0].astype(float)
        pixels = np.column_stack([xs.ravel(), ys.ravel()]).astype(float)
        normalized = (pixels - camera.K[:2, 2]) / np.diag(camera.K)[:2]
        source = camera.project_cam(np.column_stack([normalized, np.ones(len(normalized))]))
        inside = np.all((source >= 1) & (source <= [width - 2, height - 2]), axis=1)
        expected = 20 + 1.2 * source[inside, 0] + 0.2 * source[inside, 1]
        assert np.abs(undistorted.ravel()[inside] - expected).max() <= 1.0
        assert inside.mean() > 0.9


def test_colmap_undistorted_alpha0_has_every_pixel_valid(light_field_capture, tmp_path) -> None:
    capture = copy_capture(light_field_capture, tmp_path / "capture")
    calibration = copy.deepcopy(calibration_for_capture(capture))
    for entry in calibration["cameras"].values():
        entry["dist"] = [0.3, 0.08, 0.0, 0.0, 0.0]  # pincushion: the corners of the same K look past the sensor
    manifest = json.loads((capture / "manifest.json").read_text())
    for entry in manifest["framesets"][0]["views"].values():
        frame = cv2.imread(str(capture / entry["path"]))
        cv2.imwrite(str(capture / entry["path"]), np.full_like(frame, 200))
    keep = export_colmap(capture, tmp_path / "keep", calibration, undistort=True)
    alpha0 = export_colmap(capture, tmp_path / "alpha0", calibration, undistort=True, new_camera="alpha0")
    assert keep["new_camera"] == "keep" and alpha0["new_camera"] == "alpha0"
    keep_image = cv2.imread(str(tmp_path / "keep/images/000/r0c0.png"))
    alpha0_image = cv2.imread(str(tmp_path / "alpha0/images/000/r0c0.png"))
    assert (keep_image == 0).all(axis=2).any()  # K kept: black corners where the lens saw nothing
    assert alpha0_image[1:-1, 1:-1].min() == 200  # alpha 0 crops to what the lens saw
    model = pycolmap.Reconstruction(tmp_path / "alpha0")
    for image in model.images.values():  # cropping magnifies: a longer focal length than the lens's
        view = split_name(image.name)[1]
        assert model.camera(image.camera_id).params[0] > calibration["cameras"][view]["K"][0][0]


def test_undistort_is_refused_for_nerfstudio_and_unknown_new_camera(light_field_capture, tmp_path) -> None:
    with pytest.raises(ConfigError, match="colmap export only"):
        export_capture("nerfstudio", light_field_capture, tmp_path / "ns", undistort=True)
    with pytest.raises(ConfigError, match="alpha0"):
        export_capture("colmap", light_field_capture, tmp_path / "colmap", undistort=True, new_camera="wide")
    assert not (tmp_path / "ns").exists() and not (tmp_path / "colmap").exists()
