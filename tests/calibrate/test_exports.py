"""Calibrations in other tools' formats, read back through those formats: mrcal .cameramodel (parsed by mrcal's
grammar, a Python dict literal), OpenCV YAML (cv2.FileStorage), caliscope's camera_array.toml (the project's
caliscope reader, and the schema of a real caliscope project); and the catalog's calibrations query."""

from __future__ import annotations

import json
import shutil
import textwrap
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibrate.caliscope import caliscope_cameras
from calibrate.exports import (
    cameramodel_text,
    export_calibration,
    parse_cameramodel,
    read_cameramodel,
    read_opencv,
    write_caliscope,
    write_mrcal,
    write_opencv,
)
from capture.catalog import Catalog
from rig.errors import ConfigError, ExportError
from rig.geometry.camera import CameraModel
from rig.geometry.transforms import Transform, look_at

CALISCOPE_PROJECT = Path(__file__).parent.parent / "data" / "caliscope-4cam-charuco"
DISTORTIONS = {
    "r0c0": [-0.12, 0.03, 0.0008, -0.0004],
    "r0c1": [-0.2, 0.09, -0.001, 0.0006, -0.02],
    "r1c0": [0.3, -0.1, 0.0005, 0.0002, 0.01, 0.2, -0.05, 0.02],
    "r1c1": [-0.1, 0.02, 0.0003, 0.0001, 0.001, 0.01, 0.002, 0.0005, 0.001, -0.0005, 0.0007, 0.0002],
}


def rig_calibration() -> dict:
    """Four cameras looking at a point 1 m in front of the rig, each with a different distortion length."""
    rng = np.random.default_rng(11)
    cameras = {}
    for index, (view, dist) in enumerate(DISTORTIONS.items()):
        centre = np.array([0.1 * (index % 2), 0.1 * (index // 2), 0.0]) + rng.normal(0, 0.005, 3)
        T_cam_rig = look_at(centre, np.array([0.0, 0.0, 1.0]) + rng.normal(0, 0.02, 3), np.array([0.0, -1.0, 0.0]))
        K = np.array([[800 + 10 * index, 0, 319.3 + index], [0, 801 + 10 * index, 241.7 - index], [0, 0, 1]])
        cameras[view] = CameraModel((640, 480), K, np.array(dist), T_cam_rig).to_json()
    return {"cameras": cameras, "rms_px": 0.21, "per_camera_rms_px": {"r0c0": 0.2, "r0c1": 0.22}}


def sample_points(count: int = 200) -> np.ndarray:
    """(count, 3) rig points around 1 m in front of the array."""
    return np.array([0.05, 0.05, 1.0]) + np.random.default_rng(4).uniform(-0.15, 0.15, (count, 3))


def assert_same_camera(read: CameraModel, original: dict, atol_px: float = 1e-9) -> None:
    original = CameraModel.from_json(original)
    assert read.image_size == original.image_size
    np.testing.assert_allclose(read.K, original.K, rtol=0, atol=1e-12)
    points = sample_points()
    np.testing.assert_allclose(read.project(points)[0], original.project(points)[0], rtol=0, atol=atol_px)


# --- mrcal ----------------------------------------------------------------------------------------------------------
def test_mrcal_files_parse_by_mrcal_grammar_and_project_as_ours(tmp_path) -> None:
    calibration = rig_calibration()
    files = write_mrcal(calibration, tmp_path / "mrcal")
    assert [path.name for path in files] == [f"{view}.cameramodel" for view in DISTORTIONS]
    expected_models = {"r0c0": "OPENCV4", "r0c1": "OPENCV5", "r1c0": "OPENCV8", "r1c1": "OPENCV12"}
    for path in files:
        view = path.stem
        model = parse_cameramodel(path.read_text(), str(path))
        assert model["lensmodel"] == f"LENSMODEL_{expected_models[view]}"
        entry = calibration["cameras"][view]
        K = np.array(entry["K"])
        assert model["intrinsics"] == [K[0, 0], K[1, 1], K[0, 2], K[1, 2], *entry["dist"]]  # exact: repr round trip
        assert model["imagersize"] == [640, 480]
        T = Transform(np.array(entry["R_cam_rig"]), np.array(entry["t_cam_rig"]))
        np.testing.assert_allclose(cv2.Rodrigues(np.array(model["extrinsics"][:3]))[0], T.R, atol=1e-12)
        np.testing.assert_array_equal(model["extrinsics"][3:], entry["t_cam_rig"])
        assert_same_camera(read_cameramodel(path), entry)


def test_mrcal_grammar_reads_comments_trailing_commas_and_the_older_key() -> None:
    """A model as older mrcal releases wrote it ('lens_model'), with comments and trailing commas."""
    text = textwrap.dedent(
        """\
    # a hand-written model
    {
        'lens_model': 'LENSMODEL_OPENCV4',
        # fx fy cx cy k1 k2 p1 p2
        'intrinsics': [ 1000.5, 1001.25, 639.5, 359.5, -0.1, 0.02, 0.001, -0.002,],
        'extrinsics': [ 0, 0, 0, 0.1, 0, 0,],  # rt_fromref
        'imagersize': [ 1280, 720,],
    }
    """
    )
    model = parse_cameramodel(text)
    assert model["lensmodel"] == "LENSMODEL_OPENCV4" and model["imagersize"] == [1280, 720]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("{'lensmodel': 'LENSMODEL_OPENCV4'", "not an mrcal camera model"),
        ("[1, 2]", "expected a"),
        ("{'lensmodel': 'LENSMODEL_OPENCV4', 'intrinsics': [1, 2, 3, 4]}", "without extrinsics, imagersize"),
        (
            "{'lensmodel': 'LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=30_Ny=20_fov_x_deg=170', 'intrinsics': [],"
            " 'extrinsics': [0, 0, 0, 0, 0, 0], 'imagersize': [1, 1]}",
            "SPLINED_STEREOGRAPHIC.*is not one of",
        ),
        (
            "{'lensmodel': 'LENSMODEL_CAHVOR', 'intrinsics': [1, 1, 1, 1, 1, 1, 1, 1, 1],"
            " 'extrinsics': [0, 0, 0, 0, 0, 0], 'imagersize': [10, 10]}",
            "LENSMODEL_CAHVOR is not one of",
        ),
        (
            "{'lensmodel': 'LENSMODEL_OPENCV5', 'intrinsics': [1, 1, 1, 1, 1, 1, 1, 1],"
            " 'extrinsics': [0, 0, 0, 0, 0, 0], 'imagersize': [10, 10]}",
            "LENSMODEL_OPENCV5 has 9 intrinsics",
        ),
    ],
)
def test_mrcal_parse_errors_say_what_is_wrong(text, message) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_cameramodel(text, "model.cameramodel")


def test_mrcal_refuses_tilt_and_skew() -> None:
    calibration = rig_calibration()
    tilted = CameraModel.from_json({**calibration["cameras"]["r1c1"], "dist": [*DISTORTIONS["r1c1"], 0.01, 0.0]})
    with pytest.raises(ExportError, match=r"r1c1.*tilted"):
        cameramodel_text(tilted, "r1c1")
    untilted = CameraModel.from_json({**calibration["cameras"]["r1c1"], "dist": [*DISTORTIONS["r1c1"], 0.0, 0.0]})
    assert "LENSMODEL_OPENCV12" in cameramodel_text(untilted, "r1c1")
    skewed = dict(calibration["cameras"]["r0c0"])
    skewed["K"] = [[800, 0.5, 320], [0, 800, 240], [0, 0, 1]]
    with pytest.raises(ExportError, match=r"r0c0.*skew"):
        cameramodel_text(CameraModel.from_json(skewed), "r0c0")


# --- OpenCV ---------------------------------------------------------------------------------------------------------
def test_opencv_yaml_reads_back_through_filestorage(tmp_path) -> None:
    calibration = rig_calibration()
    files = write_opencv(calibration, tmp_path / "opencv")
    assert [path.name for path in files] == [f"{view}.yml" for view in DISTORTIONS]
    for path in files:
        view = path.stem
        entry = calibration["cameras"][view]
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        assert storage.getNode("camera_name").string() == view
        assert (storage.getNode("image_width").real(), storage.getNode("image_height").real()) == (640, 480)
        np.testing.assert_array_equal(storage.getNode("camera_matrix").mat(), entry["K"])
        np.testing.assert_array_equal(storage.getNode("distortion_coefficients").mat(), [entry["dist"]])
        np.testing.assert_array_equal(storage.getNode("R").mat(), entry["R_cam_rig"])
        np.testing.assert_array_equal(storage.getNode("T").mat(), np.reshape(entry["t_cam_rig"], (3, 1)))
        assert storage.getNode("reference_frame").string() == "rig"
        expected_rms = calibration["per_camera_rms_px"].get(view, calibration["rms_px"])
        assert storage.getNode("rms_px").real() == expected_rms
        storage.release()
        assert_same_camera(read_opencv(path), entry)


def test_opencv_reader_names_missing_keys(tmp_path) -> None:
    path = tmp_path / "bad.yml"
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    storage.write("camera_matrix", np.eye(3))
    storage.release()
    with pytest.raises(ConfigError, match=r"bad\.yml.*image_width, image_height, R, T"):
        read_opencv(path)


# --- caliscope ------------------------------------------------------------------------------------------------------
def test_caliscope_export_of_a_real_caliscope_array_reads_back_the_same(tmp_path) -> None:
    """caliscope's own camera_array.toml -> calibration.json -> ours: the project's caliscope reader gives back
    the same cameras, and our file has every key the real one has, with the same types."""
    original = caliscope_cameras(CALISCOPE_PROJECT)
    calibration = {"cameras": {view: camera.to_json() for view, camera in original.items()}, "rms_px": 0.4}
    path, ids = write_caliscope(calibration, tmp_path / "caliscope")
    assert ids == {"cam_0": 0, "cam_1": 1, "cam_2": 2, "cam_3": 3}
    read = caliscope_cameras(tmp_path / "caliscope")
    assert list(read) == list(original)
    for view, camera in original.items():
        assert read[view].image_size == camera.image_size
        np.testing.assert_array_equal(read[view].K, camera.K)
        np.testing.assert_array_equal(read[view].dist, camera.dist)
        np.testing.assert_array_equal(read[view].T_cam_rig.R, camera.T_cam_rig.R)
        np.testing.assert_array_equal(read[view].T_cam_rig.t, camera.T_cam_rig.t)
    real = tomllib.loads((CALISCOPE_PROJECT / "camera_array.toml").read_text())["cameras"]
    ours = tomllib.loads(path.read_text())["cameras"]
    assert sorted(ours) == sorted(real)
    for key in real:
        assert sorted(ours[key]) == sorted(real[key])
        for field, value in real[key].items():
            assert type(ours[key][field]) is type(value), field
        assert ours[key]["error"] == 0.4


def test_caliscope_rig_export_names_ids_and_refuses_rational_terms(tmp_path) -> None:
    calibration = rig_calibration()
    with pytest.raises(ExportError, match=r"r1c0.*5 distortion"):
        write_caliscope(calibration, tmp_path / "refused")
    assert not (tmp_path / "refused" / "camera_array.toml").exists()
    del calibration["cameras"]["r1c0"], calibration["cameras"]["r1c1"]
    path, ids = write_caliscope(calibration, tmp_path / "caliscope")
    assert ids == {"r0c0": 0, "r0c1": 1}
    assert "# cam_id 1 = r0c1" in path.read_text()
    read = caliscope_cameras(tmp_path / "caliscope")
    np.testing.assert_array_equal(read["cam_0"].dist, [*DISTORTIONS["r0c0"], 0.0])  # OpenCV's 5, k3 = 0
    assert_same_camera(read["cam_1"], calibration["cameras"]["r0c1"])
    assert tomllib.loads(path.read_text())["cameras"]["0"]["error"] == 0.2


# --- one call and refusals ------------------------------------------------------------------------------------------
def test_export_calibration_reads_a_calibration_directory_and_never_overwrites(tmp_path) -> None:
    directory = tmp_path / "calibrations" / "c1"
    directory.mkdir(parents=True)
    (directory / "calibration.json").write_text(json.dumps(rig_calibration()))
    summary = export_calibration(directory, "opencv", tmp_path / "out")
    assert summary["format"] == "opencv" and summary["cameras"] == 4 and len(summary["files"]) == 4
    with pytest.raises(ExportError, match="exist already"):
        export_calibration(directory / "calibration.json", "opencv", tmp_path / "out")
    mrcal = export_calibration(directory, "mrcal", tmp_path / "mrcal")
    assert str(directory / "calibration.json") in Path(mrcal["files"][0]).read_text()
    with pytest.raises(ConfigError, match="mrcal, opencv, caliscope"):
        export_calibration(directory, "kalibr", tmp_path / "kalibr")
    with pytest.raises(ConfigError, match="does not exist"):
        export_calibration(tmp_path / "nowhere.json", "mrcal", tmp_path / "x")
    (tmp_path / "file").write_text("")
    with pytest.raises(ExportError, match="is a file"):
        export_calibration(directory, "mrcal", tmp_path / "file")
    shutil.rmtree(tmp_path / "out")


# --- rig calibrate list: the catalog's calibrations -----------------------------------------------------------------
def test_catalog_lists_calibrations_newest_first_with_info(tmp_path) -> None:
    catalog = Catalog(tmp_path / "catalog.sqlite")
    try:
        catalog.record_calibration("c-old", "/data/calibrations/c-old", "2026-01-01T00:00:00Z", 0.31, {"cameras": 48})
        catalog.record_calibration("c-new", "/data/calibrations/c-new", "2026-02-01T00:00:00Z", 0.28, {"cameras": 6})
        rows = catalog.calibrations()
        assert [row["calib_id"] for row in rows] == ["c-new", "c-old"]
        assert rows[0]["info"] == {"cameras": 6} and rows[1]["rms_px"] == 0.31
        assert rows[0]["path"] == "/data/calibrations/c-new"
        assert [row["calib_id"] for row in catalog.calibrations(limit=1)] == ["c-new"]
    finally:
        catalog.close()
    assert Catalog(tmp_path / "empty.sqlite").calibrations() == []
