"""Export a capture for other tools: a COLMAP text model (`export_colmap`) or a nerfstudio `transforms.json`
(`export_nerfstudio`), with the frames copied under `out_dir/images/`.

World frame: for a capture whose framesets carry turntable angles, with a calibration that has a `turntable` entry,
the world is the table frame (the subject is static in it); otherwise the rig frame. The table frame at angle 0 is
built from the calibration's axis alone: origin at `point_rig`, z along `axis_rig` (up), x along the rig's x made
perpendicular to the axis, y = z x x. (For the sim this is exactly the frame of `ground_truth/scene.ply`.) The table
turns by +turntable_deg about its z axis (counter-clockwise seen from above): T_rig_table(θ) = T_rig_table(0) @ Rz(θ).

Pixels: ours put pixel centres at integer coordinates (OpenCV); COLMAP and nerfstudio put them at +0.5 (COLMAP's
default principal point is width/2; nerfstudio casts the ray of pixel (i, j) through (i + 0.5, j + 0.5)), so both
exports write cx + 0.5, cy + 0.5 and the same focal lengths and distortion.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from capture.store import read_manifest
from rig.errors import ConfigError, ExportError
from rig.geometry.calibration import calibration_for_capture, validate_calibration, world_poses
from rig.geometry.camera import CameraModel
from rig.geometry.transforms import Transform
from rig.types import CameraId

PIXEL_CENTRE_SHIFT_PX = 0.5  # COLMAP / nerfstudio image coordinates = ours + 0.5
# OpenGL camera axes (x right, y up, z back) expressed in OpenCV camera axes (x right, y down, z forward).
_OPENCV_FROM_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


# --- capture contents -----------------------------------------------------------------------------------------------
def _complete_manifest(capture_dir: Path, allow_incomplete: bool) -> dict[str, Any]:
    manifest = read_manifest(capture_dir)
    if manifest.get("complete") is not True and not allow_incomplete:
        raise ExportError(
            f"capture {capture_dir} is incomplete (status {manifest.get('status')!r}); refusing to export it. "
            "Capture again, or pass allow_incomplete=True to export the frames it has."
        )
    if not manifest.get("framesets"):
        raise ExportError(f"capture {capture_dir} has no framesets to export")
    return manifest


def _capture_views(manifest: Mapping[str, Any], calibration: Mapping[str, Any]) -> list[str]:
    """The views the capture has, in row-major order; ConfigError when the calibration lacks some or disagrees on
    their image size."""
    views = sorted({view for fs in manifest["framesets"] for view in fs["views"]}, key=CameraId.parse)
    cameras = calibration["cameras"]
    missing = [view for view in views if view not in cameras]
    if missing:
        raise ConfigError(f"the calibration has no camera for view(s) {', '.join(missing)} of this capture")
    for view in views:
        settings = manifest.get("camera_settings", {}).get(view, {})
        size = [settings.get("width"), settings.get("height")]
        if None not in size and list(cameras[view]["image_size"]) != size:
            raise ConfigError(
                f"the calibration of {view} is for {cameras[view]['image_size']} pixels but the capture's frames are "
                f"{size}; use the calibration of this rig setting"
            )
    return views


def _copy_frames(capture_dir: Path, manifest: Mapping[str, Any], images_dir: Path) -> dict[tuple[int, str], str]:
    """Copy every frame into `images_dir`; returns (frameset position, view) -> name relative to `images_dir`
    (the path under the capture's frames/, e.g. "000/r0c0.png")."""
    root = capture_dir.resolve()
    names: dict[tuple[int, str], str] = {}
    for position, frameset in enumerate(manifest["framesets"]):
        for view, entry in frameset["views"].items():
            source = (capture_dir / entry["path"]).resolve()
            if root not in source.parents or not source.is_file():
                raise ExportError(f"frame {entry['path']} of {capture_dir} is missing or outside the capture")
            relative = source.relative_to(root)
            name = relative.relative_to("frames").as_posix() if relative.parts[0] == "frames" else relative.as_posix()
            target = images_dir / name
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(source, target)
            names[(position, view)] = name
    return names


def _prepare_out_dir(out_dir: Path) -> None:
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise ExportError(f"the output directory {out_dir} exists and is not empty; choose a new --out DIR")
    out_dir.mkdir(parents=True, exist_ok=True)


def _distortion_8(dist: np.ndarray, view: str) -> np.ndarray:
    """(8,) k1, k2, p1, p2, k3, k4, k5, k6 from an OpenCV vector; ExportError if thin-prism or tilt terms are used."""
    dist = np.asarray(dist, dtype=np.float64).reshape(-1)
    if np.any(dist[8:] != 0):
        raise ExportError(f"{view}: thin-prism/tilt distortion (s1..s4, tau) has no COLMAP or nerfstudio model")
    padded = np.zeros(8)
    padded[: min(8, dist.size)] = dist[:8]
    return padded


# --- COLMAP ---------------------------------------------------------------------------------------------------------
def colmap_camera(camera: CameraModel, camera_id: int, view: str) -> pycolmap.Camera:
    """A pycolmap camera equal to `camera` in COLMAP's pixel convention: OPENCV (fx fy cx cy k1 k2 p1 p2), or
    FULL_OPENCV (... k3 k4 k5 k6) when k3..k6 are used."""
    fx, fy = camera.K[0, 0], camera.K[1, 1]
    cx, cy = camera.K[0, 2] + PIXEL_CENTRE_SHIFT_PX, camera.K[1, 2] + PIXEL_CENTRE_SHIFT_PX
    if abs(camera.K[0, 1]) > 1e-12:
        raise ExportError(f"{view}: K has a skew term, which COLMAP's camera models cannot represent")
    k1, k2, p1, p2, *rational = _distortion_8(camera.dist, view)
    if any(rational):
        model, params = "FULL_OPENCV", [fx, fy, cx, cy, k1, k2, p1, p2, *rational]
    else:
        model, params = "OPENCV", [fx, fy, cx, cy, k1, k2, p1, p2]
    return pycolmap.Camera(
        camera_id=camera_id, model=model, width=camera.width, height=camera.height, params=[float(p) for p in params]
    )


def _rigid3d(transform: Transform) -> pycolmap.Rigid3d:
    return pycolmap.Rigid3d(pycolmap.Rotation3d(transform.R), transform.t)


def build_colmap_reconstruction(
    manifest: Mapping[str, Any], calibration: Mapping[str, Any], names: Mapping[tuple[int, str], str]
) -> tuple[pycolmap.Reconstruction, str]:
    """The capture as a pycolmap reconstruction: one camera per view, the array as one rig (reference sensor = the
    first view), one frame per frameset (rig_from_world = T_ref_world), one image per frame file. Returns it and
    the world frame's name."""
    views = _capture_views(manifest, calibration)
    models = {view: CameraModel.from_json(calibration["cameras"][view]) for view in views}
    camera_ids = {view: index + 1 for index, view in enumerate(views)}
    reconstruction = pycolmap.Reconstruction()
    for view in views:
        reconstruction.add_camera(colmap_camera(models[view], camera_ids[view], view))
    reference = views[0]
    T_rig_ref = models[reference].T_cam_rig.inverse()
    rig = pycolmap.Rig(rig_id=1)
    rig.add_ref_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, camera_ids[reference]))
    for view in views[1:]:
        sensor = pycolmap.sensor_t(pycolmap.SensorType.CAMERA, camera_ids[view])
        rig.add_sensor(sensor, _rigid3d(models[view].T_cam_rig @ T_rig_ref))
    reconstruction.add_rig(rig)
    world, poses = world_poses(manifest, calibration)
    image_id = 0
    for position, (frameset, T_rig_world) in enumerate(zip(manifest["framesets"], poses, strict=True)):
        frame = pycolmap.Frame(frame_id=position + 1, rig_id=1)
        frame.rig_from_world = _rigid3d(models[reference].T_cam_rig @ T_rig_world)
        images = []
        for view in sorted(frameset["views"], key=CameraId.parse):
            image_id += 1
            sensor = pycolmap.sensor_t(pycolmap.SensorType.CAMERA, camera_ids[view])
            frame.add_data_id(pycolmap.data_t(sensor, image_id))
            image = pycolmap.Image(name=names[(position, view)], camera_id=camera_ids[view], image_id=image_id)
            image.frame_id = position + 1
            images.append(image)
        reconstruction.add_frame(frame)
        for image in images:
            reconstruction.add_image(image)
        reconstruction.register_frame(position + 1)
    return reconstruction, world


def export_colmap(
    capture_dir: str | Path, out_dir: str | Path, calibration: Mapping[str, Any], allow_incomplete: bool = False
) -> dict[str, Any]:
    """Write a COLMAP text model (cameras, images, rigs, frames, empty points3D .txt) to `out_dir` and the frames to
    `out_dir/images/` (COLMAP's image path). Poses are world-to-camera in the world frame of `world_poses`.
    Returns a summary: out_dir, images_dir, world, cameras, images, frames, camera_models."""
    capture_dir, out_dir = Path(capture_dir), Path(out_dir)
    validate_calibration(calibration)
    manifest = _complete_manifest(capture_dir, allow_incomplete)
    _capture_views(manifest, calibration)
    world_poses(manifest, calibration)  # refuse before copying anything
    _prepare_out_dir(out_dir)
    names = _copy_frames(capture_dir, manifest, out_dir / "images")
    reconstruction, world = build_colmap_reconstruction(manifest, calibration, names)
    reconstruction.write_text(str(out_dir))
    return {
        "format": "colmap-text",
        "out_dir": str(out_dir),
        "images_dir": str(out_dir / "images"),
        "world": world,
        "cameras": reconstruction.num_cameras(),
        "images": reconstruction.num_images(),
        "frames": reconstruction.num_frames(),
        "camera_models": sorted({camera.model.name for camera in reconstruction.cameras.values()}),
    }


# --- nerfstudio -----------------------------------------------------------------------------------------------------
def nerfstudio_intrinsics(camera: CameraModel, view: str) -> dict[str, float | int]:
    """nerfstudio's per-frame OPENCV intrinsics (fl_x, fl_y, cx, cy, w, h, k1, k2, p1, p2[, k3]) in its pixel
    convention; ExportError for rational (k4..k6) terms, which nerfstudio's OPENCV model does not have."""
    k1, k2, p1, p2, k3, *rational = _distortion_8(camera.dist, view)
    if any(rational):
        raise ExportError(f"{view}: rational distortion (k4..k6) cannot be written in nerfstudio's OPENCV model")
    if abs(camera.K[0, 1]) > 1e-12:
        raise ExportError(f"{view}: K has a skew term, which nerfstudio's camera model cannot represent")
    intrinsics: dict[str, float | int] = {
        "fl_x": float(camera.K[0, 0]),
        "fl_y": float(camera.K[1, 1]),
        "cx": float(camera.K[0, 2] + PIXEL_CENTRE_SHIFT_PX),
        "cy": float(camera.K[1, 2] + PIXEL_CENTRE_SHIFT_PX),
        "w": camera.width,
        "h": camera.height,
        "k1": float(k1),
        "k2": float(k2),
        "p1": float(p1),
        "p2": float(p2),
    }
    if k3:
        intrinsics["k3"] = float(k3)
    return intrinsics


def opengl_camera_to_world(T_cam_world: Transform) -> np.ndarray:
    """(4, 4) nerfstudio `transform_matrix`: camera-to-world with OpenGL camera axes (x right, y up, z back)."""
    return T_cam_world.inverse().as_matrix() @ _OPENCV_FROM_OPENGL


def export_nerfstudio(
    capture_dir: str | Path, out_dir: str | Path, calibration: Mapping[str, Any], allow_incomplete: bool = False
) -> dict[str, Any]:
    """Write `out_dir/transforms.json` (nerfstudio's format, camera_model OPENCV, per-frame intrinsics and
    transform_matrix) and the frames to `out_dir/images/`. Returns a summary: out_dir, transforms, world, frames."""
    capture_dir, out_dir = Path(capture_dir), Path(out_dir)
    validate_calibration(calibration)
    manifest = _complete_manifest(capture_dir, allow_incomplete)
    views = _capture_views(manifest, calibration)
    models = {view: CameraModel.from_json(calibration["cameras"][view]) for view in views}
    intrinsics = {view: nerfstudio_intrinsics(models[view], view) for view in views}
    world, poses = world_poses(manifest, calibration)
    _prepare_out_dir(out_dir)
    names = _copy_frames(capture_dir, manifest, out_dir / "images")
    frames = []
    for position, (frameset, T_rig_world) in enumerate(zip(manifest["framesets"], poses, strict=True)):
        for view in sorted(frameset["views"], key=CameraId.parse):
            T_cam_world = models[view].T_cam_rig @ T_rig_world
            frames.append(
                {
                    "file_path": f"images/{names[(position, view)]}",
                    "transform_matrix": opengl_camera_to_world(T_cam_world).tolist(),
                    **intrinsics[view],
                }
            )
    transforms = {"camera_model": "OPENCV", "world": world, "frames": frames}
    (out_dir / "transforms.json").write_text(json.dumps(transforms, indent=1) + "\n")
    return {
        "format": "nerfstudio",
        "out_dir": str(out_dir),
        "transforms": str(out_dir / "transforms.json"),
        "world": world,
        "frames": len(frames),
    }


EXPORTERS = {"colmap": export_colmap, "nerfstudio": export_nerfstudio}


def export_capture(
    kind: str,
    capture_dir: str | Path,
    out_dir: str | Path,
    calibration_path: str | Path | None = None,
    allow_incomplete: bool = False,
) -> dict[str, Any]:
    """`rig export {colmap,nerfstudio} CAPTURE_DIR [--calibration FILE] --out DIR` as one call."""
    if kind not in EXPORTERS:
        raise ConfigError(f"unknown export format {kind!r}; choose one of {', '.join(EXPORTERS)}")
    calibration = calibration_for_capture(capture_dir, calibration_path)
    return EXPORTERS[kind](capture_dir, out_dir, calibration, allow_incomplete=allow_incomplete)
