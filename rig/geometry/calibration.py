"""`calibration.json` (DESIGN.md's schema): read, check, find and write it; and the turntable frame it defines.

`cameras: {r0c0: {image_size: [w, h], K, dist, R_cam_rig, t_cam_rig}, ...}` in metres, an optional
`turntable: {axis_rig, point_rig}` and `rms_px` (plus what the solve adds: colour, warnings, counts, ...).

The table frame at angle 0 is built from the calibration's axis alone: origin at `point_rig`, z along `axis_rig` (up),
x along the rig's x made perpendicular to the axis, y = z x x. (For the sim this is exactly the frame of
`ground_truth/scene.ply`.) The table turns by +turntable_deg about its z axis (counter-clockwise seen from above):
T_rig_table(θ) = T_rig_table(0) @ Rz(θ).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from rig.atomic import write_atomic
from rig.errors import ConfigError, ExportError, StorageError
from rig.geometry.transforms import Transform, rotation_about_axis
from rig.types import CameraId

VALID_DIST_LENGTHS = (0, 4, 5, 8, 12, 14)  # OpenCV's distortion vector lengths


def load_calibration(path: str | Path) -> dict[str, Any]:
    """Read and check a calibration.json (DESIGN.md schema); ConfigError naming the file and the key when malformed."""
    path = Path(path)
    try:
        data = json.loads(path.read_bytes())
    except FileNotFoundError:
        raise ConfigError(f"calibration file {path} does not exist; pass an existing --calibration FILE") from None
    except (OSError, ValueError) as exc:
        raise ConfigError(f"cannot read calibration file {path}: {exc}") from None
    validate_calibration(data, str(path))
    return data


def validate_calibration(data: Any, source: str = "the calibration") -> None:
    """Check calibration.json content: `cameras` (per view image_size, K, dist, R_cam_rig, t_cam_rig), optional
    `turntable` (axis_rig, point_rig). ConfigError naming `source` and the offending key."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source}: expected a JSON object with a 'cameras' key")
    cameras = data.get("cameras")
    if not isinstance(cameras, Mapping) or not cameras:
        raise ConfigError(f"{source}: 'cameras' must be a non-empty object of views (r0c0: {{K, dist, ...}})")
    for view, entry in cameras.items():
        try:
            CameraId.parse(view)
        except ConfigError:
            raise ConfigError(f"{source}: cameras.{view} is not a camera id; expected r<row>c<col>") from None
        _validate_camera(entry, f"{source}: cameras.{view}")
    turntable = data.get("turntable")
    if turntable is not None:
        if not isinstance(turntable, Mapping):
            raise ConfigError(f"{source}: 'turntable' must be an object with axis_rig and point_rig")
        axis = _array(turntable, "axis_rig", (3,), f"{source}: turntable")
        _array(turntable, "point_rig", (3,), f"{source}: turntable")
        if np.linalg.norm(axis) < 1e-9:
            raise ConfigError(f"{source}: turntable.axis_rig must be a non-zero direction")


def _validate_camera(entry: Any, where: str) -> None:
    if not isinstance(entry, Mapping):
        raise ConfigError(f"{where} must be an object with image_size, K, dist, R_cam_rig, t_cam_rig")
    size = _array(entry, "image_size", (2,), where)
    if np.any(size <= 0) or np.any(size != np.round(size)):
        raise ConfigError(f"{where}.image_size must be two positive integers [width, height], got {size.tolist()}")
    _array(entry, "K", (3, 3), where)
    dist = _array(entry, "dist", None, where)
    if dist.ndim != 1 or dist.size not in VALID_DIST_LENGTHS:
        raise ConfigError(f"{where}.dist must be a list of {VALID_DIST_LENGTHS} coefficients, got {dist.size}")
    R = _array(entry, "R_cam_rig", (3, 3), where)
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ConfigError(f"{where}.R_cam_rig is not a rotation matrix (orthonormal, determinant +1)")
    _array(entry, "t_cam_rig", (3,), where)


def _array(entry: Mapping, key: str, shape: tuple[int, ...] | None, where: str) -> np.ndarray:
    """entry[key] as a finite float64 array of `shape` (None: any); ConfigError naming `where.key` otherwise."""
    if key not in entry:
        raise ConfigError(f"{where}.{key} is missing")
    try:
        value = np.asarray(entry[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}.{key} must be numbers, got {entry[key]!r}") from None
    if shape is not None and value.shape != shape:
        raise ConfigError(f"{where}.{key} must have shape {list(shape)}, got {list(value.shape)}")
    if not np.all(np.isfinite(value)):
        raise ConfigError(f"{where}.{key} must be finite numbers")
    return value


def calibration_for_capture(capture_dir: str | Path, calibration_path: str | Path | None = None) -> dict[str, Any]:
    """The calibration to export a capture with: `calibration_path` if given, else the sim's ground truth
    (`ground_truth/cameras.json`), else ConfigError asking for `--calibration FILE`."""
    if calibration_path is not None:
        return load_calibration(calibration_path)
    truth = Path(capture_dir) / "ground_truth" / "cameras.json"
    if truth.is_file():
        return load_calibration(truth)
    raise ConfigError(
        f"no calibration for {capture_dir}: it has no ground_truth/cameras.json (only sim captures do); "
        "pass the rig's calibration with --calibration FILE (a calibrations/<id>/calibration.json)"
    )


# --- the turntable frame --------------------------------------------------------------------------------------------
def table_frame_at_zero(turntable: Mapping[str, Any]) -> Transform:
    """T_rig_table at turntable angle 0 from the calibration's `turntable` {axis_rig, point_rig} (see module doc)."""
    z = np.asarray(turntable["axis_rig"], dtype=np.float64)
    z = z / np.linalg.norm(z)
    x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    if np.linalg.norm(x) < 1e-6:  # axis along rig x: take rig z instead
        x = np.array([0.0, 0.0, 1.0]) - z[2] * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return Transform(np.stack([x, y, z], axis=1), np.asarray(turntable["point_rig"], dtype=np.float64))


def T_rig_table(turntable: Mapping[str, Any], turntable_deg: float) -> Transform:
    """Pose of the table frame at `turntable_deg` (degrees, counter-clockwise seen from above) in the rig frame."""
    turn = Transform(rotation_about_axis(np.array([0.0, 0.0, 1.0]), np.radians(turntable_deg)), np.zeros(3))
    return table_frame_at_zero(turntable) @ turn


def world_poses(manifest: Mapping[str, Any], calibration: Mapping[str, Any]) -> tuple[str, list[Transform]]:
    """The export's world frame ("table" or "rig") and, per frameset, T_rig_world (metres)."""
    framesets = manifest["framesets"]
    angles = [frameset.get("turntable_deg") for frameset in framesets]
    turntable = calibration.get("turntable")
    if turntable is not None and angles and all(angle is not None for angle in angles):
        return "table", [T_rig_table(turntable, float(angle)) for angle in angles]
    if len({angle for angle in angles if angle is not None}) > 1:
        raise ExportError(
            f"capture {manifest.get('capture_id')} turns the table between framesets but the calibration has no "
            "'turntable' entry (axis_rig, point_rig); calibrate the turntable axis (rig calibrate) and pass that "
            "calibration with --calibration FILE"
        )
    return "rig", [Transform.identity() for _ in framesets]


# --- writing and finding --------------------------------------------------------------------------------------------
def write_calibration_file(path: str | Path, document: Mapping[str, Any]) -> Path:
    """Write `document` to `path` atomically (a temporary file beside it, fsynced, renamed into place): a reader sees
    the old file or the whole new one. (Cameras of an image-folder solve keep their folder names, so the rig's view
    names are checked where a calibration is read for the rig, not here.)"""
    path = Path(path)
    try:
        write_atomic(path, (json.dumps(document, indent=1) + "\n").encode())
    except OSError as exc:
        raise StorageError(f"cannot write {path}: {exc}") from None
    return path


def find_calibration(data_root: Path, given: str | None) -> tuple[dict | None, str | None]:
    """(calibration.json document, id): `given` as a file, a directory or an id under DATA/calibrations; by
    default the newest calibration there (None when there is none)."""
    if given:
        path = Path(given)
        if path.is_dir():
            path = path / "calibration.json"
        elif not path.exists():
            path = data_root / "calibrations" / given / "calibration.json"
        if not path.is_file():
            raise ConfigError(f"--calibration {given!r}: no calibration.json there or in {data_root / 'calibrations'}")
        return load_calibration(path), path.parent.name
    candidates = sorted((data_root / "calibrations").glob("*/calibration.json"), key=lambda p: p.stat().st_mtime)
    if not candidates:
        return None, None
    return load_calibration(candidates[-1]), candidates[-1].parent.name
