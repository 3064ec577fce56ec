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

nerfstudio's world is +Z up (docs.nerf.studio, "Data conventions": "Our world space is oriented such that the up
vector is +Z"). A sweep's table frame is already z up (z = the calibrated table axis). Any other capture (a light
field, whose framesets carry no table angle) is exported in a rig-fixed z-up frame: with a turntable calibration the
table frame at 0 deg (`table_at_0`: z = the calibrated axis), else `rig_z_up` (x = rig x, y = rig z towards the
subject, z = -rig y, the array's up as mounted). `orientation_override: "none"` asks nerfstudio to keep that frame.
Image, mask and depth files get one flat name per frameset and view (`images/f000_r0c0.png`): nerfstudio's
downscale folders (`images_2/`, `masks_2/`, `depths_2/`) key on the base name, so frames/000/r0c0.png and
frames/001/r0c0.png would collide there.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pycolmap

from capture.store import read_manifest
from rig.errors import ConfigError, ExportError
from rig.geometry.calibration import calibration_for_capture, table_frame_at_zero, validate_calibration, world_poses
from rig.geometry.camera import CameraModel
from rig.geometry.transforms import Transform
from rig.image_files import read_image
from rig.types import CameraId

PIXEL_CENTRE_SHIFT_PX = 0.5  # COLMAP / nerfstudio image coordinates = ours + 0.5
# OpenGL camera axes (x right, y up, z back) expressed in OpenCV camera axes (x right, y down, z forward).
_OPENCV_FROM_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])
# rig_z_up axes in rig coordinates (columns): x = rig x, y = rig z (towards the subject), z = -rig y (rig y is down)
_R_RIG_RIG_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
NERFSTUDIO_DEPTH_UNIT_M = 1e-3  # nerfstudio's default depth_unit_scale_factor: uint16 depth PNGs in millimetres
UNDISTORT_NEW_CAMERA = ("keep", "alpha0")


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


def _frame_source(capture_dir: Path, entry: Mapping[str, Any]) -> Path:
    """The frame file of a manifest view entry; ExportError when it is missing or outside the capture."""
    root = capture_dir.resolve()
    source = (capture_dir / entry["path"]).resolve()
    if root not in source.parents or not source.is_file():
        raise ExportError(f"frame {entry['path']} of {capture_dir} is missing or outside the capture")
    return source


def flat_name(frameset: Mapping[str, Any], position: int, view: str, suffix: str) -> str:
    """One file name per frameset and view, unique by base name: "f000_r0c0.png" (frameset index, 3 digits)."""
    return f"f{int(frameset.get('index', position)):03d}_{view}{suffix}"


def _copy_frames(
    capture_dir: Path,
    manifest: Mapping[str, Any],
    images_dir: Path,
    flat: bool = False,
    undistort: Mapping[str, tuple[np.ndarray, np.ndarray]] | None = None,
) -> dict[tuple[int, str], str]:
    """Copy every frame into `images_dir`; returns (frameset position, view) -> name relative to `images_dir`: the
    path under the capture's frames/ ("000/r0c0.png"), or with `flat` the `flat_name` ("f000_r0c0.png"). With
    `undistort` (view -> cv2 remap maps x, y) each frame is remapped instead (PNG lossless, JPEG at quality 95)."""
    root = capture_dir.resolve()
    names: dict[tuple[int, str], str] = {}
    for position, frameset in enumerate(manifest["framesets"]):
        for view, entry in frameset["views"].items():
            source = _frame_source(capture_dir, entry)
            relative = source.relative_to(root)
            if flat:
                name = flat_name(frameset, position, view, source.suffix)
            elif relative.parts[0] == "frames":
                name = relative.relative_to("frames").as_posix()
            else:
                name = relative.as_posix()
            target = images_dir / name
            target.parent.mkdir(parents=True, exist_ok=True)
            if undistort is None:
                shutil.copyfile(source, target)
            else:
                _write_undistorted(source, target, *undistort[view])
            names[(position, view)] = name
    return names


def _write_undistorted(source: Path, target: Path, map_x: np.ndarray, map_y: np.ndarray) -> None:
    """Remap one frame (any depth and channel count, as stored) through undistortion maps and write it."""
    image = read_image(source, cv2.IMREAD_UNCHANGED, where="undistorted COLMAP export")
    if image.shape[:2] != map_x.shape:
        raise ExportError(
            f"frame {source} is {image.shape[1]}x{image.shape[0]} pixels but its calibration is for "
            f"{map_x.shape[1]}x{map_x.shape[0]}; use the calibration of this rig setting"
        )
    remapped = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    parameters = [cv2.IMWRITE_JPEG_QUALITY, 95] if target.suffix.lower() in (".jpg", ".jpeg") else []
    ok, encoded = cv2.imencode(target.suffix, remapped, parameters)
    if not ok:
        raise ExportError(f"cannot encode the undistorted frame {target.name} as {target.suffix}")
    target.write_bytes(encoded.tobytes())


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


def pinhole_camera(K: np.ndarray, image_size: tuple[int, int], camera_id: int) -> pycolmap.Camera:
    """A pycolmap PINHOLE camera (fx fy cx cy) for an undistorted image with intrinsics K (ours, (3, 3))."""
    params = [K[0, 0], K[1, 1], K[0, 2] + PIXEL_CENTRE_SHIFT_PX, K[1, 2] + PIXEL_CENTRE_SHIFT_PX]
    width, height = image_size
    return pycolmap.Camera(
        camera_id=camera_id, model="PINHOLE", width=width, height=height, params=[float(p) for p in params]
    )


def undistortion(camera: CameraModel, view: str, new_camera: str = "keep") -> tuple[np.ndarray, tuple]:
    """The pinhole K (3, 3) an undistorted image of `camera` gets, and the cv2.remap maps (x, y), each (H, W)
    float32, that make it: `new_camera` "keep" keeps K (focal length and principal point; where the distorted image
    does not reach, the undistorted one is black), "alpha0" takes cv2.getOptimalNewCameraMatrix with alpha 0 (every
    pixel valid: the focal length grows as the image is cropped to what the lens saw)."""
    if new_camera not in UNDISTORT_NEW_CAMERA:
        raise ConfigError(f"unknown new camera {new_camera!r} for undistortion; choose one of {UNDISTORT_NEW_CAMERA}")
    if abs(camera.K[0, 1]) > 1e-12:
        raise ExportError(f"{view}: K has a skew term, which COLMAP's PINHOLE model cannot represent")
    if new_camera == "keep":
        K = camera.K.copy()
    else:
        K, _ = cv2.getOptimalNewCameraMatrix(camera.K, camera.dist, camera.image_size, 0.0, camera.image_size)
    maps = cv2.initUndistortRectifyMap(camera.K, camera.dist, None, K, camera.image_size, cv2.CV_32FC1)
    return K, maps


def _rigid3d(transform: Transform) -> pycolmap.Rigid3d:
    return pycolmap.Rigid3d(pycolmap.Rotation3d(transform.R), transform.t)


def build_colmap_reconstruction(
    manifest: Mapping[str, Any],
    calibration: Mapping[str, Any],
    names: Mapping[tuple[int, str], str],
    undistorted_K: Mapping[str, np.ndarray] | None = None,
) -> tuple[pycolmap.Reconstruction, str]:
    """The capture as a pycolmap reconstruction: one camera per view, the array as one rig (reference sensor = the
    first view), one frame per frameset (rig_from_world = T_ref_world), one image per frame file. With
    `undistorted_K` (view -> (3, 3) K of its undistorted images) the cameras are PINHOLE with those intrinsics.
    Returns it and the world frame's name."""
    views = _capture_views(manifest, calibration)
    models = {view: CameraModel.from_json(calibration["cameras"][view]) for view in views}
    camera_ids = {view: index + 1 for index, view in enumerate(views)}
    reconstruction = pycolmap.Reconstruction()
    for view in views:
        if undistorted_K is not None:
            reconstruction.add_camera(pinhole_camera(undistorted_K[view], models[view].image_size, camera_ids[view]))
        else:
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
    capture_dir: str | Path,
    out_dir: str | Path,
    calibration: Mapping[str, Any],
    allow_incomplete: bool = False,
    undistort: bool = False,
    new_camera: str = "keep",
) -> dict[str, Any]:
    """Write a COLMAP text model (cameras, images, rigs, frames, empty points3D .txt) to `out_dir` and the frames to
    `out_dir/images/` (COLMAP's image path). Poses are world-to-camera in the world frame of `world_poses`.
    With `undistort` the images are remapped to PINHOLE cameras (what nerfstudio's COLMAP reader and most NeRF /
    splatting tools need) whose K `new_camera` chooses (see `undistortion`); otherwise the frames are copied and
    the cameras keep their distortion (OPENCV or FULL_OPENCV).
    Returns a summary: out_dir, images_dir, world, cameras, images, frames, camera_models, undistorted[, new_camera]."""
    capture_dir, out_dir = Path(capture_dir), Path(out_dir)
    validate_calibration(calibration)
    manifest = _complete_manifest(capture_dir, allow_incomplete)
    views = _capture_views(manifest, calibration)
    world_poses(manifest, calibration)  # refuse before copying anything
    maps: dict[str, tuple] | None = None
    undistorted_K: dict[str, np.ndarray] | None = None
    if undistort:
        undistorted_K, maps = {}, {}
        for view in views:
            undistorted_K[view], maps[view] = undistortion(
                CameraModel.from_json(calibration["cameras"][view]), view, new_camera
            )
    _prepare_out_dir(out_dir)
    names = _copy_frames(capture_dir, manifest, out_dir / "images", undistort=maps)
    reconstruction, world = build_colmap_reconstruction(manifest, calibration, names, undistorted_K)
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
        "undistorted": bool(undistort),
        **({"new_camera": new_camera} if undistort else {}),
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


def nerfstudio_world_poses(
    manifest: Mapping[str, Any], calibration: Mapping[str, Any], z_up: bool = True
) -> tuple[str, list[Transform]]:
    """The nerfstudio export's world frame and, per frameset, T_rig_world: `world_poses`, except that with `z_up`
    a capture in the rig frame is given a z-up rig-fixed frame ("table_at_0" or "rig_z_up", see the module doc)."""
    world, poses = world_poses(manifest, calibration)
    if world != "rig" or not z_up:
        return world, poses
    turntable = calibration.get("turntable")
    if turntable is not None:
        return "table_at_0", [table_frame_at_zero(turntable) for _ in poses]
    return "rig_z_up", [Transform(_R_RIG_RIG_Z_UP, np.zeros(3)) for _ in poses]


def _ground_truth_file(capture_dir: Path, kind: str, frame_source: Path) -> Path | None:
    """ground_truth/<kind>/<kkk>/<view>.png beside a frame frames/<kkk>/<view>.<ext> (sim captures), if present."""
    path = capture_dir / "ground_truth" / kind / frame_source.parent.name / f"{frame_source.stem}.png"
    return path if path.is_file() else None


def _frame_extras(capture_dir: Path, manifest: Mapping[str, Any]) -> dict[tuple[int, str], dict[str, Path]]:
    """Per (frameset position, view) the mask and depth files the capture has: `mask` from ground_truth/masks,
    `depth` from the view's own depth image (a depth camera) or else ground_truth/depth."""
    extras: dict[tuple[int, str], dict[str, Path]] = {}
    for position, frameset in enumerate(manifest["framesets"]):
        for view, entry in frameset["views"].items():
            source = _frame_source(capture_dir, entry)
            found: dict[str, Path] = {}
            mask = _ground_truth_file(capture_dir, "masks", source)
            if mask is not None:
                found["mask"] = mask
            own_depth = entry.get("depth", {}).get("path") if isinstance(entry.get("depth"), Mapping) else None
            depth = capture_dir / own_depth if own_depth else _ground_truth_file(capture_dir, "depth", source)
            if depth is not None and depth.is_file():
                found["depth"] = depth
            extras[(position, view)] = found
    return extras


def _write_depth_mm(source: Path, target: Path, depth_scale_m: float) -> None:
    """Re-encode a uint16 depth PNG (units of `depth_scale_m`) as uint16 millimetres (nerfstudio's default unit);
    0 stays "no depth", depths beyond 65.535 m become 0."""
    raw = read_image(source, cv2.IMREAD_UNCHANGED, where="nerfstudio export depth")
    if raw.ndim != 2:
        raise ExportError(f"depth image {source} has {raw.shape[2]} channels; expected one (uint16 depth)")
    millimetres = np.rint(raw.astype(np.float64) * (depth_scale_m / NERFSTUDIO_DEPTH_UNIT_M))
    millimetres[millimetres > np.iinfo(np.uint16).max] = 0
    if not cv2.imwrite(str(target), millimetres.astype(np.uint16)):
        raise ExportError(f"cannot write the depth image {target}")


def scene_points_world(capture_dir: Path, manifest: Mapping[str, Any], T_rig_world: Transform) -> tuple:
    """The sim's ground-truth mesh vertices in the export's world frame: points (N, 3) float64 metres and colours
    (N, 3) uint8 RGB, or None when the capture has no ground_truth/scene.ply (hardware) or it is empty. The mesh is
    placed by the truth of the first frameset (scene.json: T_rig_table @ T_table_scene)."""
    import trimesh

    mesh_path, scene_path = capture_dir / "ground_truth/scene.ply", capture_dir / "ground_truth/scene.json"
    if not mesh_path.is_file() or not scene_path.is_file():
        return None
    scene = json.loads(scene_path.read_text())
    first = manifest["framesets"][0]
    key = f"{int(first.get('index', 0)):03d}"
    truth = scene.get("framesets", {}).get(key)
    if truth is None:
        return None
    mesh = trimesh.load(mesh_path, process=False, force="mesh")
    vertices = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), dtype=np.float64)
    if len(vertices) == 0:
        return None
    T_rig_scene = Transform.from_matrix(np.array(truth["T_rig_table"])) @ Transform.from_matrix(
        np.array(truth.get("T_table_scene", np.eye(4)))
    )
    colours = np.asarray(mesh.visual.vertex_colors, dtype=np.uint8)[:, :3]
    return (T_rig_world.inverse() @ T_rig_scene).apply(vertices), colours


def write_point_cloud_ply(path: Path, points: np.ndarray, colours: np.ndarray) -> None:
    """A binary little-endian PLY point cloud: x, y, z float32 and red, green, blue uchar per vertex.
    points: (N, 3) float64 metres; colours: (N, 3) uint8 RGB."""
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(points)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    record = np.dtype([("xyz", "<f4", 3), ("rgb", "u1", 3)])
    table = np.empty(len(points), dtype=record)
    table["xyz"], table["rgb"] = points, colours
    path.write_bytes(header.encode("ascii") + table.tobytes())


def export_nerfstudio(
    capture_dir: str | Path,
    out_dir: str | Path,
    calibration: Mapping[str, Any],
    allow_incomplete: bool = False,
    z_up: bool = True,
) -> dict[str, Any]:
    """Write `out_dir/transforms.json` (nerfstudio's format, camera_model OPENCV, per-frame intrinsics and
    transform_matrix, `orientation_override: "none"`), the frames to `out_dir/images/f<kkk>_<view>.<ext>` and what
    the capture has besides: `masks/` (`mask_path`, white = keep; sim ground truth), `depths/` (`depth_file_path`,
    uint16 millimetres: nerfstudio's default `depth_unit_scale_factor` 1e-3, also written at the top level; z-depth,
    nerfstudio's default `is_euclidean_depth: false`) and `points3D.ply` (`ply_file_path`: the sim's ground-truth
    mesh vertices with colours, for splatfacto's initialisation). Masks and depth are written for every frame or
    for none (nerfstudio requires that). `z_up` False keeps the rig frame of `world_poses` for a light field.
    Returns a summary: out_dir, transforms, world, frames, masks, depths, points."""
    capture_dir, out_dir = Path(capture_dir), Path(out_dir)
    validate_calibration(calibration)
    manifest = _complete_manifest(capture_dir, allow_incomplete)
    views = _capture_views(manifest, calibration)
    models = {view: CameraModel.from_json(calibration["cameras"][view]) for view in views}
    intrinsics = {view: nerfstudio_intrinsics(models[view], view) for view in views}
    world, poses = nerfstudio_world_poses(manifest, calibration, z_up)
    extras = _frame_extras(capture_dir, manifest)
    with_masks = bool(extras) and all("mask" in found for found in extras.values())
    with_depth = bool(extras) and all("depth" in found for found in extras.values())
    depth_scale_m = float(manifest.get("depth_scale_m") or 0.0)
    if with_depth and depth_scale_m <= 0:
        raise ExportError(f"capture {capture_dir} has depth images but its manifest has no depth_scale_m")
    _prepare_out_dir(out_dir)
    names = _copy_frames(capture_dir, manifest, out_dir / "images", flat=True)
    frames = []
    for position, (frameset, T_rig_world) in enumerate(zip(manifest["framesets"], poses, strict=True)):
        for view in sorted(frameset["views"], key=CameraId.parse):
            T_cam_world = models[view].T_cam_rig @ T_rig_world
            name = names[(position, view)]
            frame: dict[str, Any] = {
                "file_path": f"images/{name}",
                "transform_matrix": opengl_camera_to_world(T_cam_world).tolist(),
                **intrinsics[view],
            }
            stem = Path(name).stem
            if with_masks:
                (out_dir / "masks").mkdir(exist_ok=True)
                shutil.copyfile(extras[(position, view)]["mask"], out_dir / "masks" / f"{stem}.png")
                frame["mask_path"] = f"masks/{stem}.png"
            if with_depth:
                (out_dir / "depths").mkdir(exist_ok=True)
                _write_depth_mm(extras[(position, view)]["depth"], out_dir / "depths" / f"{stem}.png", depth_scale_m)
                frame["depth_file_path"] = f"depths/{stem}.png"
            frames.append(frame)
    transforms: dict[str, Any] = {"camera_model": "OPENCV", "orientation_override": "none", "world": world}
    if with_depth:
        transforms["depth_unit_scale_factor"] = NERFSTUDIO_DEPTH_UNIT_M
    cloud = scene_points_world(capture_dir, manifest, poses[0])
    if cloud is not None:
        write_point_cloud_ply(out_dir / "points3D.ply", *cloud)
        transforms["ply_file_path"] = "points3D.ply"
    transforms["frames"] = frames
    (out_dir / "transforms.json").write_text(json.dumps(transforms, indent=1) + "\n")
    return {
        "format": "nerfstudio",
        "out_dir": str(out_dir),
        "transforms": str(out_dir / "transforms.json"),
        "world": world,
        "frames": len(frames),
        "masks": len(frames) if with_masks else 0,
        "depths": len(frames) if with_depth else 0,
        "points": 0 if cloud is None else len(cloud[0]),
    }


EXPORTERS = {"colmap": export_colmap, "nerfstudio": export_nerfstudio}


def export_capture(
    kind: str,
    capture_dir: str | Path,
    out_dir: str | Path,
    calibration_path: str | Path | None = None,
    allow_incomplete: bool = False,
    undistort: bool = False,
    new_camera: str = "keep",
) -> dict[str, Any]:
    """`rig export {colmap,nerfstudio} CAPTURE_DIR [--calibration FILE] --out DIR [--undistort [--new-camera
    keep|alpha0]]` as one call (undistortion is COLMAP's: nerfstudio's OPENCV model carries the distortion)."""
    if kind not in EXPORTERS:
        raise ConfigError(f"unknown export format {kind!r}; choose one of {', '.join(EXPORTERS)}")
    if undistort and kind != "colmap":
        raise ConfigError(
            f"--undistort applies to the colmap export only; the {kind} export keeps the distortion in its camera "
            "model (drop --undistort, or export colmap)"
        )
    calibration = calibration_for_capture(capture_dir, calibration_path)
    if kind == "colmap":
        return export_colmap(
            capture_dir, out_dir, calibration, allow_incomplete, undistort=undistort, new_camera=new_camera
        )
    return EXPORTERS[kind](capture_dir, out_dir, calibration, allow_incomplete=allow_incomplete)
