"""Lumigraphs (seed 001, section 2): proxy geometry G, cameras K_i, colour images C_i and depth images D_i, in one
order named by view. Imported from a COLMAP text model, depth rendered from the proxy, and stored in the stage
layout of DESIGN.md (`mesh.ply`, `views/<name>.png`, `depth/<name>.png`, `cameras.json`).

Frames and units: the proxy and the cameras share one frame, called `rig` in `CameraModel.T_cam_rig` (for an import
it is the COLMAP model's world frame, in the model's units, which SfM leaves arbitrary). Pixel centres are at integer
coordinates; COLMAP puts them at 0.5, so an import subtracts 0.5 from the principal point (the inverse of
`capture.export`).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

import cv2
import numpy as np
import pycolmap

from capture.export import PIXEL_CENTRE_SHIFT_PX
from capture.ground_truth import mesh_to_ply
from capture.store import DEPTH_SCALE_M, depth_from_png, depth_to_png, encode_png
from rig.errors import ConfigError, StorageError
from rig.geometry.camera import CameraModel
from rig.geometry.mesh import TriangleMesh
from rig.geometry.raycast import RayCaster
from rig.geometry.transforms import Transform
from rig.image_files import read_image

# COLMAP camera models we convert: name -> number of parameters.
_COLMAP_MODELS = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8, "FULL_OPENCV": 12}
_PROXY_NAMES = ("proxy.obj", "proxy.ply")
_UINT16_MAX = 65535


@dataclass(eq=False)
class Lumigraph:
    """A lumigraph: views named `names[i]` seen by `cameras[i]`, with `images[i]` and (optionally) `depths[i]`.

    proxy: the proxy geometry G in the cameras' frame (a TriangleMesh, or anything with `vertices` (V, 3) and
        `faces` (F, 3), e.g. a trimesh.Trimesh).
    cameras: K_i, CameraModel with T_cam_rig mapping proxy-frame points into camera i.
    images: C_i, (H_i, W_i, 3) uint8 BGR, the size of camera i.
    depths: D_i, (H_i, W_i) float32 along each camera's optical axis (proxy units), 0 = no surface; or None.
    ConfigError (naming the view) when the lists disagree in length or an image or depth has the wrong size.
    """

    proxy: TriangleMesh
    names: list[str]
    cameras: list[CameraModel]
    images: list[np.ndarray]
    depths: list[np.ndarray] | None = None
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.proxy, TriangleMesh):
            self.proxy = TriangleMesh(np.asarray(self.proxy.vertices), np.asarray(self.proxy.faces))
        self.names, self.cameras, self.images = list(self.names), list(self.cameras), list(self.images)
        counts = {"names": len(self.names), "cameras": len(self.cameras), "images": len(self.images)}
        if self.depths is not None:
            self.depths = [np.asarray(d, dtype=np.float32) for d in self.depths]
            counts["depths"] = len(self.depths)
        if len(set(counts.values())) != 1:
            raise ConfigError(f"lumigraph: views disagree in number ({counts}); give one entry per view for each")
        if len(set(self.names)) != len(self.names):
            raise ConfigError(f"lumigraph: view names must be unique, got {self.names}")
        for index, (name, camera, image) in enumerate(zip(self.names, self.cameras, self.images, strict=True)):
            expected = (camera.height, camera.width)
            if image.dtype != np.uint8 or image.shape != (*expected, 3):
                raise ConfigError(
                    f"lumigraph view {name}: colour image is {image.shape} {image.dtype}, expected "
                    f"{(*expected, 3)} uint8 (the camera's image_size {list(camera.image_size)})"
                )
            if self.depths is not None and self.depths[index].shape != expected:
                raise ConfigError(
                    f"lumigraph view {name}: depth image is {self.depths[index].shape}, expected {expected} "
                    f"(the camera's image_size {list(camera.image_size)})"
                )

    def __len__(self) -> int:
        return len(self.names)

    @property
    def caster(self) -> RayCaster:
        """An Embree ray caster over the proxy (built once)."""
        if "caster" not in self._cache:
            self._cache["caster"] = RayCaster(self.proxy)
        return self._cache["caster"]

    def index(self, name: str) -> int:
        """Position of view `name`; ConfigError listing the views when there is none."""
        try:
            return self.names.index(name)
        except ValueError:
            raise ConfigError(f"lumigraph has no view {name!r}; views: {', '.join(self.names)}") from None

    def subset(self, names: Sequence[str]) -> Lumigraph:
        """The same lumigraph restricted to `names`, in that order (e.g. all views but a held-out one)."""
        indices = [self.index(name) for name in names]
        depths = None if self.depths is None else [self.depths[i] for i in indices]
        subset = Lumigraph(
            self.proxy,
            [self.names[i] for i in indices],
            [self.cameras[i] for i in indices],
            [self.images[i] for i in indices],
            depths,
        )
        subset._cache.update({k: v for k, v in self._cache.items() if k == "caster"})
        return subset

    def with_depths(self, depths: list[np.ndarray]) -> Lumigraph:
        """The same views with other depth images (one per view, each its camera's size)."""
        lumigraph = Lumigraph(self.proxy, self.names, self.cameras, self.images, depths)
        lumigraph._cache.update({k: v for k, v in self._cache.items() if k == "caster"})
        return lumigraph


# --- depth ----------------------------------------------------------------------------------------------------------
def render_depth(
    lumigraph: Lumigraph, progress: Callable[[str, int, int], None] | None = None, phase: str = "depth"
) -> Lumigraph:
    """The lumigraph with D_i rendered from the proxy through every camera (Embree ray casting, distortion
    included): (H, W) float32 depth along the optical axis, 0 where the pixel misses the proxy.
    `progress(phase, done, total)` hears each view (the slow part of an import, a photo build or a crop)."""
    caster = lumigraph.caster
    depths = []
    for done, camera in enumerate(lumigraph.cameras):
        if progress is not None:
            progress(phase, done, len(lumigraph))
        depths.append(caster.render(camera, camera.T_cam_rig).depth)
    if progress is not None:
        progress(phase, len(lumigraph), len(lumigraph))
    return lumigraph.with_depths(depths)


# --- COLMAP import --------------------------------------------------------------------------------------------------
def import_colmap(directory: str | Path, images_dir: str = "images") -> Lumigraph:
    """A lumigraph from a COLMAP text model: `cameras.txt`, `images.txt` (world-to-camera poses), the photos under
    `images_dir`, and the proxy mesh `proxy.obj` (or `proxy.ply`) in the model's frame; without one, a proxy is
    built from `points3D.txt` or, when that has no points, by triangulating images.txt's observations
    (`pipeline.point_proxy`, as for a lumigraph from photos). Views are named by the image file name without its
    extension ('/' in sub-folders becomes '_') and ordered by that name; no depth (see `render_depth`).

    Camera models SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV and FULL_OPENCV convert exactly to
    OpenCV's (SIMPLE_RADIAL's k is k1). ConfigError naming the file and line for a malformed or unsupported line;
    StorageError for a missing model file or photo, or a model with no proxy and no points to build one from.
    """
    directory = Path(directory)
    cameras_txt, images_txt = directory / "cameras.txt", directory / "images.txt"
    for path in (cameras_txt, images_txt):
        if not path.is_file():
            raise StorageError(f"{path} does not exist; a COLMAP text model needs cameras.txt and images.txt")
    camera_lines = _check_cameras_txt(cameras_txt)
    image_lines = _check_images_txt(images_txt, camera_lines)
    proxy_path = next((directory / n for n in _PROXY_NAMES if (directory / n).is_file()), None)
    reconstruction = _read_reconstruction(directory)
    if proxy_path is None and not len(reconstruction.points3D) and not _observes_points(reconstruction):
        raise StorageError(
            f"{directory} has no proxy mesh ({' or '.join(_PROXY_NAMES)}), no points in points3D.txt and no "
            "observations of 3D points in images.txt (POINTS2D with a POINT3D_ID) to build one from; add the proxy "
            "geometry in the model's frame, or export the model with its points3D.txt"
        )

    entries = []
    for image in reconstruction.images.values():
        line = image_lines[image.name]
        colmap_camera = reconstruction.cameras[image.camera_id]
        camera = _camera_from_colmap(colmap_camera, f"{cameras_txt}:{camera_lines[image.camera_id]}")
        pose = image.cam_from_world()
        T_cam_world = Transform(pose.rotation.matrix(), np.asarray(pose.translation))
        photo = directory / images_dir / image.name
        entries.append((_view_name(image.name), camera.with_pose(T_cam_world), photo, f"{images_txt}:{line}"))
    entries.sort(key=lambda entry: entry[0])
    names = [entry[0] for entry in entries]
    if len(set(names)) != len(names):
        raise ConfigError(f"{images_txt}: image names map to duplicate view names {sorted(names)}")
    images = [_read_photo(photo, where) for _, _, photo, where in entries]
    cameras = [
        _fit_to_photo(camera, image, f"{photo} ({where})")
        for (_, camera, photo, where), image in zip(entries, images, strict=True)
    ]
    if proxy_path is not None:
        return Lumigraph(_read_mesh(proxy_path), names, cameras, images)
    by_image = {_view_name(image.name): image for image in reconstruction.images.values()}
    model_cameras = [entry[1] for entry in entries]
    proxy = _proxy_from_model(directory, reconstruction, [by_image[name] for name in names], model_cameras, images)
    return Lumigraph(proxy, names, cameras, images)


def _proxy_from_model(
    directory: Path,
    reconstruction: pycolmap.Reconstruction,
    colmap_images: Sequence[pycolmap.Image],
    cameras: Sequence[CameraModel],
    photos: Sequence[np.ndarray],
) -> TriangleMesh:
    """The proxy of a model that has none, built as a lumigraph from photos builds it (`pipeline.point_proxy`): from
    points3D.txt's points when there are any, else from images.txt's observations (POINTS2D with a POINT3D_ID)
    triangulated with the model's cameras (at the model's image size); `import_colmap` refused a model with neither.
    ConfigError when too few points are left for a mesh."""
    from pipeline.point_proxy import proxy_from_points, triangulate_tracks

    where = f"{directory} (no {' or '.join(_PROXY_NAMES)}: building one from the model's points)"
    index_of = {image.image_id: index for index, image in enumerate(colmap_images)}
    if len(reconstruction.points3D):
        points, colours, viewpoints = [], [], []
        for point in reconstruction.points3D.values():
            observers = [
                cameras[index_of[e.image_id]].center_rig for e in point.track.elements if e.image_id in index_of
            ]
            if observers:
                points.append(np.asarray(point.xyz, np.float64))
                colours.append(np.asarray(point.color, np.uint8)[::-1])  # RGB -> BGR
                viewpoints.append(np.mean(observers, axis=0))
        mesh, _ = proxy_from_points(np.array(points), np.array(colours), np.array(viewpoints), where=where)
        return mesh
    track_ids, views, pixels = [], [], []
    for index, image in enumerate(colmap_images):
        for point in image.points2D:
            if point.has_point3D():
                track_ids.append(point.point3D_id)
                views.append(index)
                pixels.append(np.asarray(point.xy, np.float64) - PIXEL_CENTRE_SHIFT_PX)
    ids, points, viewpoints, _ = triangulate_tracks(cameras, np.array(track_ids), np.array(views), np.array(pixels))
    first = {}
    for track_id, view, pixel in zip(track_ids, views, pixels, strict=True):
        first.setdefault(track_id, (view, pixel))
    colours = np.zeros((len(ids), 3), np.uint8)
    for row, track_id in enumerate(ids):
        view, pixel = first[int(track_id)]
        photo, camera = photos[view], cameras[view]
        x, y = (pixel + PIXEL_CENTRE_SHIFT_PX) * (photo.shape[1] / camera.width) - PIXEL_CENTRE_SHIFT_PX
        colours[row] = photo[
            int(np.clip(round(y), 0, photo.shape[0] - 1)), int(np.clip(round(x), 0, photo.shape[1] - 1))
        ]
    mesh, _ = proxy_from_points(points, colours, viewpoints, where=where)
    return mesh


def _observes_points(reconstruction: pycolmap.Reconstruction) -> bool:
    return any(point.has_point3D() for image in reconstruction.images.values() for point in image.points2D)


def _data_lines(path: Path) -> list[tuple[int, str]]:
    """(line number, stripped text) of the non-comment lines; empty lines kept (images.txt has empty POINTS2D)."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise StorageError(f"cannot read {path}: {exc}") from None
    return [(number, line.strip()) for number, line in enumerate(text.splitlines(), 1) if not line.startswith("#")]


def _check_cameras_txt(path: Path) -> dict[int, int]:
    """Camera id -> line number; ConfigError naming the line for a malformed or unsupported camera."""
    lines: dict[int, int] = {}
    for number, line in _data_lines(path):
        if not line:
            continue
        where = f"{path}:{number}"
        tokens = line.split()
        if len(tokens) < 4:
            raise ConfigError(f"{where}: expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...', got {line!r}")
        model = tokens[1]
        if model not in _COLMAP_MODELS:
            raise ConfigError(
                f"{where}: camera model {model} is not supported; use one of {', '.join(_COLMAP_MODELS)} "
                "(undistort the images with COLMAP's image_undistorter for others)"
            )
        try:
            camera_id, width, height = int(tokens[0]), int(tokens[2]), int(tokens[3])
            params = [float(v) for v in tokens[4:]]
        except ValueError:
            raise ConfigError(
                f"{where}: camera id, width and height must be integers, params numbers: {line!r}"
            ) from None
        if width <= 0 or height <= 0:
            raise ConfigError(f"{where}: image size must be positive, got {width}x{height}")
        if len(params) != _COLMAP_MODELS[model] or not np.all(np.isfinite(params)):
            raise ConfigError(f"{where}: {model} takes {_COLMAP_MODELS[model]} finite parameters, got {tokens[4:]}")
        if camera_id in lines:
            raise ConfigError(f"{where}: camera id {camera_id} already defined on line {lines[camera_id]}")
        lines[camera_id] = number
    if not lines:
        raise ConfigError(f"{path}: no cameras defined")
    return lines


def _check_images_txt(path: Path, camera_lines: dict[int, int]) -> dict[str, int]:
    """Image name -> line number of its pose line; ConfigError naming the line for a malformed one."""
    lines: dict[str, int] = {}
    data = _data_lines(path)
    position = 0
    while position < len(data):
        number, line = data[position]
        if not line and position + 1 >= len(data):
            break  # trailing empty line
        where = f"{path}:{number}"
        tokens = line.split(maxsplit=9)
        if len(tokens) != 10:
            raise ConfigError(f"{where}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME', got {line!r}")
        try:
            int(tokens[0])
            pose = np.array([float(v) for v in tokens[1:8]])
            camera_id = int(tokens[8])
        except ValueError:
            raise ConfigError(f"{where}: IMAGE_ID and CAMERA_ID must be integers, the pose numbers: {line!r}") from None
        if not np.all(np.isfinite(pose)) or np.linalg.norm(pose[:4]) < 1e-9:
            raise ConfigError(f"{where}: the pose must be finite with a non-zero quaternion, got {tokens[1:8]}")
        if camera_id not in camera_lines:
            raise ConfigError(f"{where}: camera id {camera_id} is not in cameras.txt")
        name = tokens[9]
        if name in lines:
            raise ConfigError(f"{where}: image {name} already listed on line {lines[name]}")
        lines[name] = number
        if position + 1 < len(data):  # the POINTS2D line (X Y POINT3D_ID triplets) follows
            points_number, points = data[position + 1]
            if len(points.split()) % 3:
                raise ConfigError(f"{path}:{points_number}: POINTS2D must be (X, Y, POINT3D_ID) triplets")
        position += 2
    if not lines:
        raise ConfigError(f"{path}: no images listed")
    return lines


def _read_reconstruction(directory: Path) -> pycolmap.Reconstruction:
    """pycolmap's reader wants points3D.txt (and reads rigs/frames when present); give it the model through a
    temporary folder of links with an empty points3D.txt when the model has none."""
    with tempfile.TemporaryDirectory(prefix="lumigraph-colmap-") as scratch:
        for name in ("cameras.txt", "images.txt", "points3D.txt", "rigs.txt", "frames.txt"):
            if (directory / name).is_file():
                os.symlink((directory / name).resolve(), Path(scratch) / name)
        if not (directory / "points3D.txt").is_file():
            (Path(scratch) / "points3D.txt").write_text("")
        try:
            return pycolmap.Reconstruction(scratch)
        except (ValueError, RuntimeError) as exc:
            raise ConfigError(f"{directory}: COLMAP could not read the model: {exc}") from None


def _camera_from_colmap(camera: pycolmap.Camera, where: str) -> CameraModel:
    """The OpenCV camera (pixel centres at integer coordinates) equal to a COLMAP camera."""
    model, p = camera.model.name, [float(v) for v in camera.params]
    dist = np.zeros(5)
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        fx = fy = p[0]
        cx, cy = p[1], p[2]
        dist[: len(p) - 3] = p[3:]
    elif model in ("PINHOLE", "OPENCV", "FULL_OPENCV"):
        fx, fy, cx, cy = p[:4]
        if model == "FULL_OPENCV":
            dist = np.array(p[4:12])  # k1 k2 p1 p2 k3 k4 k5 k6: OpenCV's order
        else:
            dist[: len(p) - 4] = p[4:]
    else:
        raise ConfigError(f"{where}: camera model {model} is not supported")
    K = np.array([[fx, 0.0, cx - PIXEL_CENTRE_SHIFT_PX], [0.0, fy, cy - PIXEL_CENTRE_SHIFT_PX], [0.0, 0.0, 1.0]])
    return CameraModel((int(camera.width), int(camera.height)), K, dist)


def _view_name(image_name: str) -> str:
    return str(PurePosixPath(image_name).with_suffix("")).replace("/", "_")


def _read_photo(path: Path, where: str) -> np.ndarray:
    return read_image(path, where=where, hint="put the photo there or remove its lines")


def _fit_to_photo(camera: CameraModel, image: np.ndarray, where: str) -> CameraModel:
    """The camera for a photo stored downscaled from the size the model was solved at (the width sets the scale
    s; u' = s u in COLMAP's corner-origin pixels; a height off by up to 1 % of the scaled height, the rounding or
    cropping of the resize, is accepted as rows cut at the bottom). ConfigError when the photo is not such a copy."""
    height, width = image.shape[:2]
    if (width, height) == camera.image_size:
        return camera
    s = width / camera.width
    if abs(height - s * camera.height) > max(1.0, 0.01 * s * camera.height):
        raise ConfigError(
            f"{where}: the photo is {width}x{height}, the camera says {camera.width}x{camera.height} "
            "and that is not a uniform rescale; re-export the photos at the model's size"
        )
    return scale_camera(camera, s, (width, height))


def scale_camera(camera: CameraModel, s: float, image_size: tuple[int, int]) -> CameraModel:
    """The camera whose images are `camera`'s resampled by `s` (u' = s u with the image's outer corner at 0, i.e.
    pixel centres move as (u + 0.5) s - 0.5), at `image_size` (width, height); same pose and distortion."""
    K = camera.K.copy()
    K[:2, :2] *= s
    K[:2, 2] = s * (K[:2, 2] + PIXEL_CENTRE_SHIFT_PX) - PIXEL_CENTRE_SHIFT_PX
    return CameraModel(image_size, K, camera.dist, camera.T_cam_rig)


def resize(lumigraph: Lumigraph, s: float) -> Lumigraph:
    """The lumigraph with every view resampled by `s` (colour with INTER_AREA when shrinking; depth with nearest
    neighbour so no depth is invented across silhouettes), cameras scaled to match."""
    cameras, images, depths = [], [], []
    for index, (camera, image) in enumerate(zip(lumigraph.cameras, lumigraph.images, strict=True)):
        size = (max(1, round(camera.width * s)), max(1, round(camera.height * s)))
        cameras.append(scale_camera(camera, size[0] / camera.width, size))
        images.append(cv2.resize(image, size, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR))
        if lumigraph.depths is not None:
            depths.append(cv2.resize(lumigraph.depths[index], size, interpolation=cv2.INTER_NEAREST))
    resized = Lumigraph(lumigraph.proxy, lumigraph.names, cameras, images, depths or None)
    resized._cache.update({k: v for k, v in lumigraph._cache.items() if k == "caster"})
    return resized


def _read_mesh(path: Path) -> TriangleMesh:
    import trimesh

    try:
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many kinds on malformed files
        raise ConfigError(f"cannot read the mesh {path}: {exc}") from None
    if not hasattr(mesh, "faces") or len(mesh.faces) == 0:
        raise ConfigError(f"mesh {path} has no triangles")
    return TriangleMesh(np.asarray(mesh.vertices), np.asarray(mesh.faces))


# --- stage layout on disk -------------------------------------------------------------------------------------------
def save(lumigraph: Lumigraph, directory: str | Path) -> Path:
    """Write `mesh.ply`, `views/<name>.png`, `depth/<name>.png` (uint16; only with depths) and `cameras.json`
    (calibration.json schema, plus `views` (the order) and `depth_scale_m`: one depth unit, DEPTH_SCALE_M unless the
    farthest depth needs a coarser step to fit 16 bits). Returns the directory."""
    directory = Path(directory)
    scale = depth_scale_for(lumigraph.depths)
    write_mesh(directory, lumigraph.proxy)
    for index, (name, image) in enumerate(zip(lumigraph.names, lumigraph.images, strict=True)):
        depth = None if lumigraph.depths is None else lumigraph.depths[index]
        write_view(directory, name, image, depth, scale)
    write_cameras(directory, lumigraph.names, lumigraph.cameras, scale)
    return directory


def save_new(lumigraph: Lumigraph, target: str | Path, extra_json: dict[str, Any] | None = None) -> Path:
    """`save` into the new or empty folder `target`, with `extra_json` (file name: content) beside it, written
    through a temporary sibling folder renamed onto `target`, so a failure leaves no partial lumigraph. StorageError
    naming the folder when it cannot be written."""
    target = Path(target)
    try:
        scratch = Path(tempfile.mkdtemp(prefix=f".{target.name}.partial-", dir=target.parent))
    except OSError as exc:
        raise StorageError(f"cannot write the lumigraph next to {target}: {exc}") from None
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(scratch, 0o777 & ~umask)  # mkdtemp's folder is the owner's alone; a lumigraph is as any folder
        save(lumigraph, scratch)
        for name, content in (extra_json or {}).items():
            (scratch / name).write_text(json.dumps(content, indent=1))
        if target.exists():
            target.rmdir()  # the caller checked it is empty
        scratch.rename(target)
    except OSError as exc:
        raise StorageError(f"cannot write the lumigraph to {target}: {exc}") from None
    finally:
        if scratch.exists():
            shutil.rmtree(scratch, ignore_errors=True)
    return target


def write_mesh(directory: str | Path, mesh: TriangleMesh) -> None:
    """`directory/mesh.ply`: binary PLY with vertex colours when the mesh has them."""
    directory = Path(directory)
    try:
        directory.mkdir(parents=True, exist_ok=True)
        (directory / "mesh.ply").write_bytes(mesh_to_ply(mesh.vertices, mesh.faces, mesh.vertex_colors))
    except OSError as exc:
        raise StorageError(f"cannot write {directory / 'mesh.ply'}: {exc}") from None


def write_view(
    directory: str | Path, name: str, image: np.ndarray, depth: np.ndarray | None, depth_scale_m: float
) -> None:
    """One view of the stage layout: `views/<name>.png` ((H, W, 3) uint8 BGR) and, with a depth ((H, W) float32,
    0 = none), `depth/<name>.png` in uint16 units of `depth_scale_m` (from `depth_scale_for`)."""
    directory = Path(directory)
    try:
        (directory / "views").mkdir(parents=True, exist_ok=True)
        (directory / "views" / f"{name}.png").write_bytes(encode_png(image))
        if depth is not None:
            (directory / "depth").mkdir(exist_ok=True)
            values = depth_to_png(depth * np.float32(DEPTH_SCALE_M / depth_scale_m))
            (directory / "depth" / f"{name}.png").write_bytes(encode_png(values, "smooth"))
    except OSError as exc:
        raise StorageError(f"cannot write view {name} of the lumigraph in {directory}: {exc}") from None


def write_cameras(
    directory: str | Path, names: Sequence[str], cameras: Sequence[CameraModel], depth_scale_m: float
) -> None:
    """`directory/cameras.json`: calibration.json's `cameras`, plus `views` (the order) and `depth_scale_m`."""
    directory = Path(directory)
    content: dict[str, Any] = {
        "cameras": {name: camera.to_json() for name, camera in zip(names, cameras, strict=True)},
        "views": list(names),
        "depth_scale_m": depth_scale_m,
    }
    try:
        directory.mkdir(parents=True, exist_ok=True)
        (directory / "cameras.json").write_text(json.dumps(content, indent=1))
    except OSError as exc:
        raise StorageError(f"cannot write {directory / 'cameras.json'}: {exc}") from None


def depth_scale_for(depths: Sequence[np.ndarray] | None) -> float:
    """The depth PNG step (metres, or proxy units) for these depths: DEPTH_SCALE_M, or the next power of ten up when
    the farthest depth does not fit 16 bits."""
    farthest = max((float(np.nanmax(d, initial=0.0)) for d in depths), default=0.0) if depths else 0.0
    scale = DEPTH_SCALE_M
    while farthest / scale > _UINT16_MAX - 1:
        scale *= 10
    return scale


def load(directory: str | Path) -> Lumigraph:
    """Inverse of `save`. StorageError naming a missing file; ConfigError naming the file and key of a malformed
    cameras.json, or the view whose image or depth has the wrong size."""
    directory = Path(directory)
    cameras_path = directory / "cameras.json"
    try:
        content = json.loads(cameras_path.read_bytes())
    except FileNotFoundError:
        raise StorageError(
            f"{cameras_path} does not exist; is {directory} a lumigraph (mesh.ply, views/, ...)?"
        ) from None
    except (OSError, ValueError) as exc:
        raise ConfigError(f"cannot read {cameras_path}: {exc}") from None
    entries = content.get("cameras") if isinstance(content, dict) else None
    if not isinstance(entries, dict) or not entries:
        raise ConfigError(f"{cameras_path}: 'cameras' must be a non-empty object of views")
    names = content.get("views", list(entries))
    if not isinstance(names, list) or sorted(names) != sorted(entries):
        raise ConfigError(f"{cameras_path}: 'views' must list exactly the views of 'cameras'")
    cameras = []
    for name in names:
        try:
            cameras.append(CameraModel.from_json(entries[name]))
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"{cameras_path}: cameras.{name} is malformed ({type(exc).__name__}: {exc})") from None
    scale = float(content.get("depth_scale_m", DEPTH_SCALE_M))
    mesh_path = directory / "mesh.ply"
    if not mesh_path.is_file():
        raise StorageError(f"{mesh_path} does not exist")
    images = [read_png(directory / "views" / f"{name}.png", cv2.IMREAD_COLOR) for name in names]
    depths = None
    if (directory / "depth").is_dir():
        depths = [
            depth_from_png(read_png(directory / "depth" / f"{name}.png", cv2.IMREAD_UNCHANGED))
            * (scale / DEPTH_SCALE_M)
            for name in names
        ]
    return Lumigraph(_read_mesh(mesh_path), names, cameras, images, depths)


def read_png(path: Path, flags: int) -> np.ndarray:
    """An image file read with cv2 `flags`; StorageError naming a missing or undecodable file."""
    return read_image(path, flags)
