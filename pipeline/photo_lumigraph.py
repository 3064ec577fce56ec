"""A lumigraph from a folder of photos (hand-held or turntable, no calibration): structure from motion with
pycolmap on the CPU (`pipeline.photogrammetry`), a proxy mesh through its triangulated points
(`pipeline.point_proxy`), the frame made upright and scaled, per-view depth rendered from the proxy, and the
lumigraph written in the stage layout (`pipeline.lumigraph.save`) with `photo_lumigraph.json` (what was done).

Photos: every file in the folder (not its sub-folders) whose name ends in one of PHOTO_SUFFIXES, in name order, the
view named by the file name without its extension. By default each photo gets its own camera (COLMAP's
SIMPLE_RADIAL per image: focal length, principal point, k1), so photos of different sizes, crops or zoom settings
are accepted; `cameras="size"` shares one camera among the photos of each size instead. The cameras are converted
to OpenCV's with pixel centres at integer coordinates (COLMAP's at 0.5). Features are found on copies downscaled to
`SfMSettings.max_image_size`; the cameras are those of the photos at full size.

The output frame (`rig` in `CameraModel.T_cam_rig`, the proxy's frame): origin at the point nearest to every
camera's optical axis (what the photos look at), z up, x along the cameras' mean x axis made horizontal. Up is the
normal of the dominant plane of the points (a table top or floor: RANSAC, at least `plane_min_share` of the points
within `plane_tolerance` of the points' spread of it, and within 45 degrees of the cameras' level up), else the
cameras' level up (`scene_geometry.level_up`: the direction perpendicular to their image-right axes, signed by their
mean image-up -y, which alone leans towards the cameras by their elevation: 44.9 degrees on the real cube's photos,
at the edge of that 45-degree test). Unit: the cameras' RMS distance from their mean is `camera_spread` (1 by
default; give it in metres when that distance is known, to get metres).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.lumigraph import Lumigraph, render_depth, resize, save_new
from pipeline.photogrammetry import SfMSettings, structure_from_motion
from pipeline.point_proxy import proxy_from_points
from pipeline.scene_geometry import dominant_plane, level_up, look_at_point
from rig.errors import ConfigError, StorageError
from rig.geometry.camera import CameraModel
from rig.geometry.mesh import TriangleMesh
from rig.geometry.transforms import Transform
from rig.image_files import read_image

log = logging.getLogger(__name__)

PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")
MIN_PHOTOS = 3
INFO_FILE = "photo_lumigraph.json"
CAMERA_SHARING = ("photo", "size")


@dataclass(frozen=True)
class PhotoLumigraphSettings:
    """sfm: structure from motion (features at 1000 px on the longest side by default). require_all: a photo that
    does not register is an error (default: it is left out, listed in info["left_out"], with a warning).
    camera_spread: the cameras' RMS distance from their mean in output units (see the module). plane_tolerance /
    plane_min_share: the dominant plane for the up direction (a fraction of the points' median distance from their
    median; the share of the points on it). cameras: "photo" (one SIMPLE_RADIAL camera per photo: the default, best on
    the real cube's hand-held photos) or "size" (one camera shared by the photos of each image size: photos from one
    fixed camera, e.g. a turntable sweep; 0.99 % of the ring's spread on the sim person where "photo" gave 11.5 %).
    scale: the lumigraph's views are the photos resampled by this factor in (0, 1] (SfM always sees the photos)."""

    sfm: SfMSettings = field(default_factory=lambda: SfMSettings(max_image_size=1000, camera_model="SIMPLE_RADIAL"))
    require_all: bool = False
    camera_spread: float = 1.0
    plane_tolerance: float = 0.02
    plane_min_share: float = 0.2
    cameras: str = "photo"
    scale: float = 1.0

    def check(self) -> None:
        """ConfigError for a setting out of range (before any work)."""
        if not (self.camera_spread > 0 and np.isfinite(self.camera_spread)):
            raise ConfigError(f"camera_spread {self.camera_spread}: give a positive length (output units)")
        if self.sfm.max_image_size < 64:
            raise ConfigError(f"max_image_size {self.sfm.max_image_size}: give at least 64 pixels")
        if not (0 < self.scale <= 1):  # NaN fails too
            raise ConfigError(f"scale {self.scale}: give a factor in (0, 1] (the views are resampled by it)")
        if self.cameras not in CAMERA_SHARING:
            raise ConfigError(f"cameras {self.cameras!r}: give one of {', '.join(CAMERA_SHARING)}")
        if self.sfm.threads < 1:
            raise ConfigError(f"threads {self.sfm.threads}: give at least 1")


@dataclass(eq=False)
class PhotoLumigraph:
    """lumigraph: the registered views with depth; info: photos, registered, left_out, image_sizes, sfm (counts and
    timings), proxy (reconstruction stats), frame (up, up_from, origin, scale, T_out_colmap), timings;
    directory: where it was written (None when not saved); points (P, 3) float64, colours (P, 3) uint8 BGR and
    viewpoints (P, 3): the sparse points the proxy was built from, in the output frame."""

    lumigraph: Lumigraph
    info: dict
    directory: Path | None
    points: np.ndarray
    colours: np.ndarray
    viewpoints: np.ndarray


def list_photos(photos_dir: str | Path) -> list[Path]:
    """The photo files of a folder (PHOTO_SUFFIXES, any case), sorted by name. StorageError when the folder does not
    exist; ConfigError when it holds fewer than MIN_PHOTOS photos or two photos share a view name (a.jpg, a.png)."""
    directory = Path(photos_dir)
    if not directory.is_dir():
        raise StorageError(f"photos folder {directory} does not exist or is not a folder; give a folder of photos")
    photos = sorted(p for p in directory.iterdir() if p.is_file() and p.suffix.lower() in PHOTO_SUFFIXES)
    if len(photos) < MIN_PHOTOS:
        found = ", ".join(p.name for p in photos) or "none"
        raise ConfigError(
            f"photos folder {directory} has {len(photos)} photo(s) ({found}); structure from motion needs at least "
            f"{MIN_PHOTOS} overlapping photos of the object from different viewpoints ({', '.join(PHOTO_SUFFIXES)})"
        )
    stems: dict[str, Path] = {}
    for photo in photos:
        if photo.stem in stems:
            raise ConfigError(
                f"photos {stems[photo.stem].name} and {photo.name} in {directory} would both be view {photo.stem!r}; "
                "rename or remove one"
            )
        stems[photo.stem] = photo
    return photos


def build_lumigraph_from_photos(
    photos_dir: str | Path,
    out_dir: str | Path | None,
    settings: PhotoLumigraphSettings | None = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> PhotoLumigraph:
    """Build (and, with `out_dir`, write) the lumigraph of a folder of photos; see the module for the frame.

    out_dir: a new or empty folder (written through a temporary sibling and renamed, so a failure leaves nothing);
    None: not written. progress(phase, done, total) hears "reading" (each photo), "features", "matching", "mapping"
    (registered views), "proxy", "depth" (each view) and "writing". Errors: StorageError for a missing folder or an
    unreadable photo (named); ConfigError for too few photos, photos that do not register (named; all of them
    with `require_all`), or too few points for a proxy.
    """
    settings = settings or PhotoLumigraphSettings()
    settings.check()
    report = progress or _silent
    started = time.perf_counter()
    target = _check_new_output(out_dir) if out_dir is not None else None
    photos = list_photos(photos_dir)
    images = []
    for index, photo in enumerate(photos):
        report("reading", index, len(photos))
        images.append(read_image(photo, where=f"photos folder {Path(photos_dir)}", hint="remove it or re-export it"))
    report("reading", len(photos), len(photos))
    names = [photo.stem for photo in photos]
    read_s = time.perf_counter() - started

    groups = [f"{image.shape[1]}x{image.shape[0]}" for image in images] if settings.cameras == "size" else None
    result = structure_from_motion(images, names, groups=groups, settings=settings.sfm, progress=report)
    left_out = [name for name in names if name not in set(result.names)]
    if left_out and settings.require_all:
        raise ConfigError(
            f"{len(left_out)} of {len(names)} photos in {Path(photos_dir)} did not register: "
            f"{', '.join(_file_names(photos, left_out))}; they share too few features with the others (retake them "
            "with more overlap, or leave require_all off to build from the rest)"
        )
    if left_out:
        log.warning("%d photos did not register and are left out: %s", len(left_out), ", ".join(left_out))

    report("proxy", 0, 1)
    began = time.perf_counter()
    mesh, proxy_stats = proxy_from_points(
        result.points, result.colours, result.viewpoints, settings.sfm.proxy, f"photos folder {Path(photos_dir)}"
    )
    proxy_s = time.perf_counter() - began
    report("proxy", 1, 1)

    scale, T_out_colmap, frame = upright_frame(result.cameras, result.points, settings)
    cameras = [move_camera(camera, scale, T_out_colmap) for camera in result.cameras]
    proxy = TriangleMesh(scale * T_out_colmap.apply(mesh.vertices), mesh.faces, mesh.vertex_colors)
    kept = [names.index(name) for name in result.names]
    lumigraph = Lumigraph(proxy, result.names, cameras, [images[i] for i in kept])
    if settings.scale != 1:
        lumigraph = resize(lumigraph, settings.scale)
    began = time.perf_counter()
    lumigraph = render_depth(lumigraph, report, "depth")
    depth_s = time.perf_counter() - began

    sizes: dict[str, int] = {}
    for image in images:
        key = f"{image.shape[1]}x{image.shape[0]}"
        sizes[key] = sizes.get(key, 0) + 1
    info = {
        "photos_dir": str(Path(photos_dir)),
        "photos": len(photos),
        "registered": len(result.names),
        "left_out": _file_names(photos, left_out),
        "image_sizes": sizes,
        "sfm": result.info,
        "proxy": {key: value for key, value in proxy_stats.items() if key != "settings"},
        "frame": frame,
        "settings": {
            "camera_spread": settings.camera_spread,
            "cameras": settings.cameras,
            "scale": settings.scale,
            "sfm": _jsonable(asdict(settings.sfm)),
        },
        "timings": {"read_s": round(read_s, 3), "proxy_s": round(proxy_s, 3), "depth_s": round(depth_s, 3)},
    }
    if target is not None:
        report("writing", 0, 1)
        save_new(lumigraph, target, {INFO_FILE: info})
        report("writing", 1, 1)
    info["timings"]["total_s"] = round(time.perf_counter() - started, 3)
    points = scale * T_out_colmap.apply(result.points)
    viewpoints = scale * T_out_colmap.apply(result.viewpoints)
    return PhotoLumigraph(lumigraph, info, target, points, result.colours, viewpoints)


def photo_lumigraph_summary(built: PhotoLumigraph) -> dict[str, Any]:
    """What `rig lumigraph build --photos` prints of a built lumigraph (JSON-ready)."""
    info = built.info
    return {
        "ok": True,
        "lumigraph_dir": None if built.directory is None else str(built.directory),
        "views": len(built.lumigraph),
        "photos": info["photos"],
        "registered": info["registered"],
        "left_out": info["left_out"],
        "image_sizes": info["image_sizes"],
        "up_from": info["frame"].get("up_from"),
        "scale": info["frame"].get("scale"),
        "points": info["sfm"].get("points"),
        "proxy_faces": info["proxy"].get("faces"),
        "timings": info["timings"],
    }


def upright_frame(
    cameras: Sequence[CameraModel], points: np.ndarray, settings: PhotoLumigraphSettings | None = None
) -> tuple[float, Transform, dict]:
    """The similarity x_out = s (R x + t) into the upright frame of the module docstring, from the SfM cameras and
    points (P, 3). Returns s, Transform(R, t) and a JSON description (up in the SfM frame, up_from "plane" or
    "cameras", plane_share, origin, scale, T_out_colmap as a 4x4 with the scale folded in)."""
    settings = settings or PhotoLumigraphSettings()
    points = np.asarray(points, np.float64).reshape(-1, 3)
    rotations = np.array([camera.T_cam_rig.R for camera in cameras])
    centres = np.array([camera.center_rig for camera in cameras])
    try:
        camera_up = level_up(cameras)  # level however far the photos look down (their mean -y leans towards them)
    except ValueError:
        raise ConfigError("the registered photos' up directions cancel out (half of them upside down?)") from None
    normal, _, share, _ = dominant_plane(points, settings.plane_tolerance)
    if normal is not None and share >= settings.plane_min_share and abs(normal @ camera_up) >= np.cos(np.pi / 4):
        up, up_from = normal * np.sign(normal @ camera_up), "plane"
    else:
        up, up_from = camera_up, "cameras"
    x_axis = rotations[:, 0, :].mean(axis=0)
    x_axis -= (x_axis @ up) * up
    if np.linalg.norm(x_axis) < 1e-6:  # cameras' x axes cancel out: any horizontal direction
        x_axis = np.cross(up, np.eye(3)[np.argmin(np.abs(up))])
    x_axis /= np.linalg.norm(x_axis)
    R = np.stack([x_axis, np.cross(up, x_axis), up])  # rows: the output axes in the SfM frame
    origin = look_at_point(cameras, points)
    spread = float(np.sqrt(np.mean(np.sum((centres - centres.mean(axis=0)) ** 2, axis=1))))
    if not spread > 0:
        raise ConfigError("the registered photos were all taken from one point; move between photos")
    scale = settings.camera_spread / spread
    T = Transform(R, -R @ origin)
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = scale * R, scale * T.t
    frame = {
        "up_colmap": up.tolist(),
        "up_from": up_from,
        "plane_share": round(float(share), 4),
        "origin_colmap": origin.tolist(),
        "scale": scale,
        "camera_spread": settings.camera_spread,
        "T_out_colmap": matrix.tolist(),
    }
    return scale, T, frame


def move_camera(camera: CameraModel, scale: float, T_out_colmap: Transform) -> CameraModel:
    """The camera in the output frame x_out = s T(x): T_cam_out = (R_c R^T, s (t_c - R_c R^T t))."""
    R_cam = camera.T_cam_rig.R @ T_out_colmap.R.T
    t_cam = scale * (camera.T_cam_rig.t - R_cam @ T_out_colmap.t)
    return camera.with_pose(Transform(R_cam, t_cam))


def _check_new_output(out_dir: str | Path) -> Path:
    target = Path(out_dir)
    if target.exists() and (not target.is_dir() or any(target.iterdir())):
        raise ConfigError(f"output {target} exists and is not an empty folder; give a new folder")
    if not target.parent.is_dir():
        raise StorageError(f"the parent of the output folder {target} does not exist; create it first")
    return target


def _file_names(photos: Sequence[Path], names: Sequence[str]) -> list[str]:
    by_stem = {photo.stem: photo.name for photo in photos}
    return [by_stem[name] for name in names]


def _jsonable(value: object) -> object:
    if isinstance(value, dict):
        return {key: _jsonable(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(item) for item in value]
    return value if isinstance(value, (str, int, float, bool, type(None))) else str(value)


def _silent(phase: str, done: int, total: int) -> None:
    pass
