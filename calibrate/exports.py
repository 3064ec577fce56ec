"""A calibration in other tools' formats: mrcal `.cameramodel` files, OpenCV YAML (cv2.FileStorage) and caliscope's
`camera_array.toml`; and readers of the first two (for checks and for `calibrate diff` of foreign files).

Frames: every camera's pose is written as rig-to-camera (`x_cam = R_cam_rig x_rig + t_cam_rig`, metres), the
reference frame of mrcal's `extrinsics` (rt_cam_ref, ref = our rig), OpenCV's `R`/`T` and caliscope's
`rotation`/`translation` (caliscope's world = our rig).

Pixels: all three put pixel centres at integer coordinates, as we do (mrcal's LENSMODEL_OPENCV4/5/8/12 are "described
in the OpenCV documentation", mrcal doc/lensmodels.org; caliscope calibrates with OpenCV), so K is written unchanged.

mrcal's file (mrcal/cameramodel.py): a Python dict literal read with `ast.literal_eval`, keys `lensmodel`,
`intrinsics` (fx, fy, cx, cy, then the distortion in OpenCV's order), `extrinsics` (rt_fromref: a Rodrigues vector,
then the translation) and `imagersize` [width, height]; `#` comments allowed. Numbers are written with `repr`
(shortest exact round trip), not mrcal's 10 significant digits.
"""

from __future__ import annotations

import ast
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rig.errors import ConfigError, ExportError
from rig.geometry.calibration import load_calibration, validate_calibration
from rig.geometry.camera import CameraModel
from rig.geometry.transforms import Transform
from rig.types import CameraId

FORMATS = ("mrcal", "opencv", "caliscope")
# our distortion vector length -> mrcal lens model (LENSMODEL_PINHOLE has the 4 core parameters only)
_MRCAL_MODELS = {0: "LENSMODEL_PINHOLE", 4: "LENSMODEL_OPENCV4", 5: "LENSMODEL_OPENCV5", 8: "LENSMODEL_OPENCV8"}
_MRCAL_MODELS[12] = "LENSMODEL_OPENCV12"
_MRCAL_DISTORTION_COUNT = {name: count for count, name in _MRCAL_MODELS.items()}
_MRCAL_KEYS = ("lensmodel", "intrinsics", "extrinsics", "imagersize")


def _cameras(calibration: Mapping[str, Any]) -> dict[str, CameraModel]:
    """The calibration's cameras in row-major view order (folder-named cameras of an image solve: by name)."""

    def order(view: str) -> tuple:
        try:
            camera = CameraId.parse(view)
            return (0, camera.row, camera.col, view)
        except ConfigError:
            return (1, 0, 0, view)

    return {
        view: CameraModel.from_json(calibration["cameras"][view]) for view in sorted(calibration["cameras"], key=order)
    }


def _no_skew(camera: CameraModel, view: str, tool: str) -> None:
    if abs(camera.K[0, 1]) > 1e-12:
        raise ExportError(f"{view}: K has a skew term, which {tool}'s camera model cannot represent")


def _new_files(out_dir: Path, names: list[str]) -> list[Path]:
    """The paths to write under `out_dir` (created); ExportError when any of them exists (never overwritten)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise ExportError(f"--out {out_dir} is a file; give a directory to write the exported calibration into")
    paths = [out_dir / name for name in names]
    existing = [str(path) for path in paths if path.exists()]
    if existing:
        raise ExportError(f"{', '.join(existing)} exist already; choose a new --out DIR (exports never overwrite)")
    out_dir.mkdir(parents=True, exist_ok=True)
    return paths


# --- mrcal ----------------------------------------------------------------------------------------------------------
def mrcal_lensmodel(camera: CameraModel, view: str) -> tuple[str, list[float]]:
    """mrcal's lens model name and its intrinsics (fx, fy, cx, cy, distortion...) for `camera`; ExportError for a
    skew or a sensor tilt (tau_x, tau_y), which mrcal's OpenCV models do not have."""
    _no_skew(camera, view, "mrcal")
    dist = camera.dist
    if dist.size == 14:
        if np.any(dist[12:] != 0):
            raise ExportError(f"{view}: the tilted-sensor terms (tau_x, tau_y) have no mrcal lens model")
        dist = dist[:12]
    core = [camera.K[0, 0], camera.K[1, 1], camera.K[0, 2], camera.K[1, 2]]
    return _MRCAL_MODELS[dist.size], [float(v) for v in (*core, *dist)]


def cameramodel_text(camera: CameraModel, view: str, note: str = "") -> str:
    """The `.cameramodel` text of one camera (mrcal's file syntax; the reference frame is the rig)."""
    lensmodel, intrinsics = mrcal_lensmodel(camera, view)
    extrinsics = [float(v) for v in (*camera.T_cam_rig.rvec(), *camera.T_cam_rig.t)]
    lines = [f"# {line}" for line in note.splitlines()]
    lines += [
        f"# camera {view}; extrinsics map the rig frame to this camera (metres); pixel centres at integer coordinates",
        "{",
        f"    'lensmodel':  '{lensmodel}',",
        "",
        "    # intrinsics are fx,fy,cx,cy,distortion0,distortion1,....",
        "    'intrinsics': [" + "".join(f" {value!r}," for value in intrinsics) + "],",
        "",
        "    # extrinsics are rt_fromref",
        "    'extrinsics': [" + "".join(f" {value!r}," for value in extrinsics) + "],",
        "",
        f"    'imagersize': [ {camera.width}, {camera.height},],",
        "}",
    ]
    return "\n".join(lines) + "\n"


def parse_cameramodel(text: str, source: str = "the camera model") -> dict[str, Any]:
    """A `.cameramodel` text as a dict (lensmodel, intrinsics, extrinsics, imagersize), checked as mrcal checks it;
    ConfigError naming `source` and what is wrong. Older files' `lens_model` / `distortion_model` keys are read too."""
    try:
        model = ast.literal_eval(text)
    except (ValueError, SyntaxError) as exc:
        raise ConfigError(f"{source} is not an mrcal camera model (a Python dict literal): {exc}") from None
    if not isinstance(model, dict):
        raise ConfigError(f"{source} is not an mrcal camera model: expected a {{...}} dict")
    if "lensmodel" not in model:
        legacy = model.pop("lens_model", None) or model.pop("distortion_model", "")
        model["lensmodel"] = legacy.replace("DISTORTION", "LENSMODEL") or None
    missing = [key for key in _MRCAL_KEYS if model.get(key) is None]
    if missing:
        raise ConfigError(f"{source}: mrcal camera model without {', '.join(missing)}")
    lensmodel = model["lensmodel"]
    if lensmodel not in _MRCAL_DISTORTION_COUNT:
        raise ConfigError(f"{source}: lens model {lensmodel} is not one of {', '.join(_MRCAL_DISTORTION_COUNT)}")
    if len(model["intrinsics"]) != 4 + _MRCAL_DISTORTION_COUNT[lensmodel]:
        raise ConfigError(f"{source}: {lensmodel} has {4 + _MRCAL_DISTORTION_COUNT[lensmodel]} intrinsics")
    if len(model["extrinsics"]) != 6 or len(model["imagersize"]) != 2:
        raise ConfigError(f"{source}: extrinsics must be 6 numbers (rt_fromref), imagersize 2 integers")
    return model


def read_cameramodel(path: str | Path) -> CameraModel:
    """One mrcal `.cameramodel` file as our camera (T_cam_rig = its rt_fromref)."""
    path = Path(path)
    model = parse_cameramodel(path.read_text(), str(path))
    fx, fy, cx, cy, *dist = (float(v) for v in model["intrinsics"])
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    extrinsics = np.asarray(model["extrinsics"], dtype=np.float64)
    T_cam_rig = Transform.from_rvec(extrinsics[:3], extrinsics[3:])
    return CameraModel(tuple(int(v) for v in model["imagersize"]), K, np.array(dist), T_cam_rig)


def write_mrcal(calibration: Mapping[str, Any], out_dir: str | Path, note: str = "") -> list[Path]:
    """One `<view>.cameramodel` per camera in `out_dir`; returns the files."""
    cameras = _cameras(calibration)
    texts = {view: cameramodel_text(camera, view, note) for view, camera in cameras.items()}
    paths = _new_files(Path(out_dir), [f"{view}.cameramodel" for view in cameras])
    for path, text in zip(paths, texts.values(), strict=True):
        path.write_text(text)
    return paths


# --- OpenCV YAML ----------------------------------------------------------------------------------------------------
def write_opencv(calibration: Mapping[str, Any], out_dir: str | Path) -> list[Path]:
    """One `<view>.yml` per camera (cv2.FileStorage YAML): camera_name, image_width, image_height, camera_matrix
    (3x3), distortion_coefficients (1xN, OpenCV's order), R (3x3) and T (3x1, metres) mapping the rig frame to the
    camera, reference_frame "rig", and rms_px when the calibration has one. Returns the files."""
    cameras = _cameras(calibration)
    paths = _new_files(Path(out_dir), [f"{view}.yml" for view in cameras])
    per_camera_rms = calibration.get("per_camera_rms_px") or {}
    for path, (view, camera) in zip(paths, cameras.items(), strict=True):
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_FORMAT_YAML)
        try:
            storage.write("camera_name", view)
            storage.write("image_width", camera.width)
            storage.write("image_height", camera.height)
            storage.write("camera_matrix", camera.K)
            storage.write("distortion_coefficients", camera.dist.reshape(1, -1))
            storage.write("R", camera.T_cam_rig.R)
            storage.write("T", camera.T_cam_rig.t.reshape(3, 1))
            storage.write("reference_frame", "rig")
            rms = per_camera_rms.get(view, calibration.get("rms_px"))
            if rms is not None:
                storage.write("rms_px", float(rms))
        finally:
            storage.release()
    return paths


def read_opencv(path: str | Path) -> CameraModel:
    """One camera written by `write_opencv` (or any FileStorage file with those keys) as our camera."""
    path = Path(path)
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        if not storage.isOpened():
            raise ConfigError(f"cannot open {path} as an OpenCV FileStorage file")
        nodes = {key: storage.getNode(key) for key in ("image_width", "image_height", "camera_matrix", "R", "T")}
        missing = [key for key, node in nodes.items() if node.empty()]
        if missing:
            raise ConfigError(f"{path}: OpenCV calibration without {', '.join(missing)}")
        dist_node = storage.getNode("distortion_coefficients")
        dist = np.zeros(0) if dist_node.empty() else dist_node.mat().reshape(-1)
        size = (int(nodes["image_width"].real()), int(nodes["image_height"].real()))
        T = Transform(nodes["R"].mat(), nodes["T"].mat().reshape(3))
        return CameraModel(size, nodes["camera_matrix"].mat(), dist, T)
    finally:
        storage.release()


# --- caliscope ------------------------------------------------------------------------------------------------------
def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | np.integer):
        return str(int(value))
    if isinstance(value, float | np.floating):
        return repr(float(value))
    if isinstance(value, list | tuple | np.ndarray):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {value!r}")


def caliscope_text(calibration: Mapping[str, Any]) -> tuple[str, dict[str, int]]:
    """caliscope's camera_array.toml for the calibration, and the caliscope id of each view (row-major order).
    The schema of a real caliscope project (tests/data/caliscope-4cam-charuco): per `[cameras.N]` cam_id,
    rotation_count, error (the camera's RMS, px), exposure, grid_count, ignore, size, matrix, distortions (OpenCV's
    5), verified_resolutions, translation and rotation (3x3, rig to camera). calibration.json records neither the
    exposure nor per-camera board counts: both are written as 0."""
    cameras = _cameras(calibration)
    per_camera_rms = calibration.get("per_camera_rms_px") or {}
    ids = {view: index for index, view in enumerate(cameras)}
    lines = ["# caliscope camera array exported by lightfield-rig; world = the rig frame (metres)"]
    lines += [f"# cam_id {index} = {view}" for view, index in ids.items()]
    for view, camera in cameras.items():
        _no_skew(camera, view, "caliscope")
        if np.any(camera.dist[5:] != 0):
            raise ExportError(f"{view}: caliscope's cameras carry OpenCV's 5 distortion coefficients; k4.. are used")
        distortions = np.zeros(5)
        distortions[: min(5, camera.dist.size)] = camera.dist[:5]
        entry = {
            "cam_id": ids[view],
            "rotation_count": 0,
            "error": float(per_camera_rms.get(view, calibration.get("rms_px", 0.0)) or 0.0),
            "exposure": 0,
            "grid_count": 0,
            "ignore": False,
            "size": list(camera.image_size),
            "matrix": camera.K.tolist(),
            "distortions": distortions.tolist(),
            "verified_resolutions": [list(camera.image_size)],
            "translation": camera.T_cam_rig.t.tolist(),
            "rotation": camera.T_cam_rig.R.tolist(),
        }
        lines += ["", f"[cameras.{ids[view]}]"] + [f"{key} = {_toml_value(value)}" for key, value in entry.items()]
    return "\n".join(lines) + "\n", ids


def write_caliscope(calibration: Mapping[str, Any], out_dir: str | Path) -> tuple[Path, dict[str, int]]:
    """`out_dir/camera_array.toml`; returns it and the caliscope id of each view."""
    text, ids = caliscope_text(calibration)
    (path,) = _new_files(Path(out_dir), ["camera_array.toml"])
    path.write_text(text)
    return path, ids


# --- one call -------------------------------------------------------------------------------------------------------
def export_calibration(calibration: str | Path | Mapping[str, Any], fmt: str, out_dir: str | Path) -> dict[str, Any]:
    """`rig calibrate export CALIB --format mrcal|opencv|caliscope --out DIR`: CALIB is a calibration.json path (or
    its directory) or its content. Returns format, out_dir, cameras, files (and caliscope's ids)."""
    if fmt not in FORMATS:
        raise ConfigError(f"unknown calibration format {fmt!r}; choose one of {', '.join(FORMATS)}")
    source = "the calibration"
    if not isinstance(calibration, Mapping):
        path = Path(calibration)
        path = path / "calibration.json" if path.is_dir() else path
        source, calibration = str(path), load_calibration(path)
    validate_calibration(calibration, source)
    summary: dict[str, Any] = {"format": fmt, "out_dir": str(out_dir), "cameras": len(calibration["cameras"])}
    if fmt == "mrcal":
        files = write_mrcal(calibration, out_dir, note=f"exported from {source}")
    elif fmt == "opencv":
        files = write_opencv(calibration, out_dir)
    else:
        path, summary["caliscope_ids"] = write_caliscope(calibration, out_dir)
        files = [path]
    summary["files"] = [str(path) for path in files]
    return summary
