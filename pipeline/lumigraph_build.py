"""A lumigraph from a turntable sweep capture (seed 001, section 2; issue 5 item 1): one view per (frameset, camera),
named `f<kkk>_r<row>c<col>`, cameras in the table (object) frame, colour from the frames, depth from the capture's
depth images or rendered from the proxy, and a proxy from the sim's ground truth, a visual hull of the masks, a mesh
file, or photogrammetry.

Cameras: `calibration` (a calibration.json; None = the sim capture's `ground_truth/cameras.json`, which has the same
schema) gives K_i and T_cam_rig; its `turntable: {axis_rig, point_rig}` and each frameset's commanded `turntable_deg`
give the table's pose (`rig.geometry.calibration.T_rig_table`), and T_cam_table = T_cam_rig @ T_rig_table(θ).
A capture whose framesets all share one angle (or have none) and a calibration without a turntable use the rig
frame. Without any calibration (a hardware capture with none) only `proxy="colmap"` works: cameras and proxy come from
structure from motion, in COLMAP's frame and scale.

Masks (`masks`): "truth" the sim's `ground_truth/masks/`, "segment" `pipeline.segment` against a background capture
(`background`, the empty rig), "none"; "auto" takes the first available of these. Depth outside the mask is set to 0
(no surface), so unstructured lumigraph rendering and the morph ignore the backdrop wherever the proxy is larger
than the object (a visual hull always is).

Proxies (`proxy`): "ground-truth" (the sim's `ground_truth/scene.ply` placed by its `T_table_scene`), "hull"
(`pipeline.visual_hull` of the masks), "colmap" (`pipeline.photogrammetry`; registered onto the calibrated cameras
when there is a calibration), a mesh file path (in the table frame), or "auto": the ground truth when the capture
has one, else the hull when there are masks, else photogrammetry.
"""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from capture.store import read_manifest
from pipeline.lumigraph import Lumigraph, render_depth, scale_camera
from rig.errors import ConfigError, ExportError, RigError, StorageError
from rig.geometry.calibration import calibration_for_capture, world_poses
from rig.geometry.camera import CameraModel
from rig.geometry.mesh import TriangleMesh
from rig.geometry.transforms import Transform
from rig.image_files import read_image

log = logging.getLogger(__name__)

PROXIES = ("auto", "ground-truth", "hull", "colmap")
MASK_SOURCES = ("auto", "truth", "segment", "none")
_VIEW_NAME = re.compile(r"^f(\d{3})_(r\d+c\d+)$")


@dataclass(eq=False)
class SweepViews:
    """The views of a sweep capture before a proxy is chosen, in order: frameset, then camera (row-major).

    names: `f<kkk>_r<row>c<col>`; cameras: CameraModel with T_cam_rig mapping `frame` points into the camera (None
    before photogrammetry when there is no calibration); images (H, W, 3) uint8 BGR; masks (H, W) bool or None;
    depths: (H, W) float32 metres from the capture's depth images, or None; frame: "table", "rig" or "colmap".
    """

    capture_dir: Path
    names: list[str]
    camera_ids: list[str]
    framesets: list[int]
    cameras: list[CameraModel] | None
    images: list[np.ndarray]
    masks: list[np.ndarray] | None
    depths: list[np.ndarray] | None
    frame: str
    info: dict = field(default_factory=dict)


@dataclass(eq=False)
class BuildResult:
    """The lumigraph, its masks ((H, W) bool per view or None) and what was used (proxy, masks, frame, counts)."""

    lumigraph: Lumigraph
    masks: list[np.ndarray] | None
    info: dict


def from_capture(
    capture_dir: str | Path,
    *,
    calibration: str | Path | None = None,
    proxy: str | Path = "auto",
    scale: float = 1.0,
    views: Sequence[str] | None = None,
    masks: str = "auto",
    background: str | Path | None = None,
    hull_resolution: int = 128,
) -> Lumigraph:
    """The lumigraph of a turntable sweep capture (see the module doc); `build` with the same arguments also returns
    the masks and what was used.

    scale: resample every view by this factor (cameras scaled to match). views: restrict to these view names
    (`f000_r0c1`) or camera ids (`r0c1`: that camera in every frameset). Errors name the capture and what is missing:
    StorageError for an incomplete capture or a missing file, ConfigError for a calibration that lacks a camera or
    the turntable, an unknown view, a proxy that cannot be built from what the capture has.
    """
    return build(
        capture_dir,
        calibration=calibration,
        proxy=proxy,
        scale=scale,
        views=views,
        masks=masks,
        background=background,
        hull_resolution=hull_resolution,
    ).lumigraph


def build(
    capture_dir: str | Path,
    *,
    calibration: str | Path | None = None,
    proxy: str | Path = "auto",
    scale: float = 1.0,
    views: Sequence[str] | None = None,
    masks: str = "auto",
    background: str | Path | None = None,
    hull_resolution: int = 128,
    proxy_cache: Any = None,
) -> BuildResult:
    """`from_capture`, returning a BuildResult. proxy_cache: where an interrupted build kept its proxy (resume), an
    object with load() -> TriangleMesh | None and save(mesh); used only where the proxy leaves the views as they are
    (not for photogrammetry without a calibration, which also makes the cameras)."""
    capture_dir = Path(capture_dir)
    kind = _proxy_kind(proxy)
    has_truth = (capture_dir / "ground_truth" / "cameras.json").is_file()
    calibrated = calibration is not None or has_truth
    if not calibrated and kind not in ("auto", "colmap"):
        raise ConfigError(
            f"{capture_dir} has no calibration (only sim captures carry ground_truth/cameras.json): pass "
            f"calibration=<calibration.json>, or proxy='colmap' to recover the cameras by photogrammetry"
        )
    sweep = sweep_views(
        capture_dir, calibration=calibration, scale=scale, views=views, masks=masks, background=background
    )
    if kind == "auto":
        if (capture_dir / "ground_truth" / "scene.ply").is_file() and sweep.frame != "colmap":
            kind = "ground-truth"
        elif sweep.masks is not None and sweep.cameras is not None:
            kind = "hull"
        else:
            kind = "colmap"
    info: dict[str, Any] = {**sweep.info, "proxy": kind}
    cacheable = proxy_cache is not None and sweep.cameras is not None
    mesh = proxy_cache.load() if cacheable else None
    if mesh is not None:
        info["proxy_resumed"] = True
    elif kind == "ground-truth":
        mesh = ground_truth_proxy(capture_dir, sweep)
    elif kind == "hull":
        mesh = hull_proxy(sweep, hull_resolution, info)
    elif kind == "colmap":
        mesh = _photogrammetry_proxy(sweep, info)
    else:
        mesh = _read_mesh(Path(kind), capture_dir)
        info["proxy"] = str(kind)
    if cacheable and "proxy_resumed" not in info:
        proxy_cache.save(mesh)
    assert sweep.cameras is not None  # photogrammetry filled them in
    lumigraph = Lumigraph(mesh, sweep.names, sweep.cameras, sweep.images, sweep.depths)
    if lumigraph.depths is None:
        lumigraph = render_depth(lumigraph)
        info["depth"] = "rendered from the proxy"
    else:
        info["depth"] = "captured"
    if sweep.masks is not None:
        lumigraph = lumigraph.with_depths(
            [np.where(m, d, 0).astype(np.float32) for m, d in zip(sweep.masks, lumigraph.depths, strict=True)]
        )
    info.update(views=len(lumigraph), proxy_faces=len(mesh.faces))
    return BuildResult(lumigraph, sweep.masks, info)


# --- views, cameras, masks ------------------------------------------------------------------------------------------
def sweep_views(
    capture_dir: str | Path,
    *,
    calibration: str | Path | None = None,
    scale: float = 1.0,
    views: Sequence[str] | None = None,
    masks: str = "auto",
    background: str | Path | None = None,
) -> SweepViews:
    """The selected views of a complete sweep capture with their cameras (None when there is neither a calibration
    nor ground truth), images, masks and captured depth, resampled by `scale`."""
    capture_dir = Path(capture_dir)
    if masks not in MASK_SOURCES:
        raise ConfigError(f"masks must be one of {', '.join(MASK_SOURCES)}, got {masks!r}")
    if not scale > 0:
        raise ConfigError(f"scale must be positive, got {scale}")
    manifest = read_manifest(capture_dir)
    if manifest.get("complete") is not True:
        raise StorageError(f"capture {capture_dir} is incomplete (status {manifest.get('status')!r}); capture it again")
    entries = _select(capture_dir, manifest, views)
    calibrated = calibration is not None or (capture_dir / "ground_truth" / "cameras.json").is_file()
    cameras, frame, color = None, "colmap", {}
    if calibrated:
        cameras, frame, document = _cameras(capture_dir, manifest, calibration, entries)
        if calibration is not None:  # a solved calibration's correction; the sim's truth holds the response instead
            color = (document.get("color") or {}).get("cameras", {})
    images, depths, mask_list = [], [], []
    source = _mask_source(capture_dir, masks, background)
    plates = _plates(background, color) if source == "segment" else {}
    depth_scale = float(manifest.get("depth_scale_m", 1e-4))
    for frameset, camera_id, entry in entries:
        image = _read(capture_dir / entry["path"], cv2.IMREAD_COLOR, capture_dir)
        if camera_id in color:
            from calibrate.color import apply_color_correction

            image = apply_color_correction(image, color[camera_id])
        depth = None
        if "depth" in entry:
            raw = _read(capture_dir / entry["depth"]["path"], cv2.IMREAD_UNCHANGED, capture_dir)
            depth = raw.astype(np.float32) * np.float32(depth_scale)
        images.append(image)
        depths.append(depth)
        mask_list.append(_mask(capture_dir, source, frameset, camera_id, image, depth, plates))
    if cameras is not None:
        for name, camera, image in zip(_names(entries), cameras, images, strict=True):
            if (image.shape[1], image.shape[0]) != camera.image_size:
                raise ConfigError(
                    f"capture {capture_dir}, view {name}: the frame is {image.shape[1]}x{image.shape[0]} but the "
                    f"calibration's camera is {camera.width}x{camera.height}; use the calibration of this rig setting"
                )
    captured_depth = all(d is not None for d in depths)
    result = SweepViews(
        capture_dir,
        _names(entries),
        [camera_id for _, camera_id, _ in entries],
        [frameset for frameset, _, _ in entries],
        cameras,
        images,
        mask_list if source != "none" else None,
        depths if captured_depth else None,
        frame,
        {"capture": str(capture_dir), "frame": frame, "masks": source, "scale": scale},
    )
    return _rescale(result, scale) if scale != 1.0 else result


def _select(capture_dir: Path, manifest: dict, views: Sequence[str] | None) -> list[tuple[int, str, dict]]:
    """(frameset index, camera id, manifest entry) of the selected views, ordered by frameset then row-major."""
    from rig.types import CameraId

    entries = []
    for frameset in manifest.get("framesets", []):
        for camera_id in sorted(frameset["views"], key=CameraId.parse):
            entries.append((int(frameset["index"]), camera_id, frameset["views"][camera_id]))
    if not entries:
        raise StorageError(f"capture {capture_dir} has no frames")
    if views is None:
        return entries
    names = _names(entries)
    wanted = set(views)
    unknown = sorted(wanted - set(names) - {camera_id for _, camera_id, _ in entries})
    if unknown:
        raise ConfigError(
            f"capture {capture_dir} has no view(s) {', '.join(unknown)}; its views are {names[0]} ... {names[-1]} "
            "(f<frameset>_r<row>c<col>) of cameras " + ", ".join(sorted({c for _, c, _ in entries}))
        )
    return [e for e, name in zip(entries, names, strict=True) if name in wanted or e[1] in wanted]


def _names(entries: list[tuple[int, str, dict]]) -> list[str]:
    return [f"f{frameset:03d}_{camera_id}" for frameset, camera_id, _ in entries]


def _cameras(
    capture_dir: Path, manifest: dict, calibration: str | Path | None, entries: list[tuple[int, str, dict]]
) -> tuple[list[CameraModel], str, dict]:
    """Per view the camera in the table frame (or the rig frame for a capture that does not turn the table), the
    frame's name and the calibration document."""
    document = calibration_for_capture(capture_dir, calibration)
    source = calibration or capture_dir / "ground_truth" / "cameras.json"
    try:
        frame, poses = world_poses(manifest, document)
    except ExportError as exc:
        raise ConfigError(f"capture {capture_dir} with calibration {source}: {exc}") from None
    pose_of = {int(f["index"]): pose for f, pose in zip(manifest["framesets"], poses, strict=True)}
    missing = sorted({c for _, c, _ in entries} - set(document["cameras"]))
    if missing:
        raise ConfigError(f"calibration {source} has no camera for {', '.join(missing)} of capture {capture_dir}")
    models = {camera_id: CameraModel.from_json(entry) for camera_id, entry in document["cameras"].items()}
    cameras = [
        models[camera_id].with_pose(models[camera_id].T_cam_rig @ pose_of[frameset])
        for frameset, camera_id, _ in entries
    ]
    return cameras, frame, document


def _mask_source(capture_dir: Path, masks: str, background: str | Path | None) -> str:
    truth = (capture_dir / "ground_truth" / "masks").is_dir()
    if masks == "auto":
        return "truth" if truth else "segment" if background is not None else "none"
    if masks == "truth" and not truth:
        raise ConfigError(
            f"capture {capture_dir} has no ground_truth/masks (only sim captures do); use masks='segment' with a "
            "background capture, or masks='none'"
        )
    if masks == "segment" and background is None:
        raise ConfigError(
            f"segmenting capture {capture_dir} needs a background capture of the empty rig (rig capture --background)"
        )
    return masks


def _plates(background: str | Path | None, color: dict) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
    """camera id -> (plate image, plate depth or None) from frameset 0 of the background capture."""
    from pipeline.segment import load_plate_depths, load_plates

    plates = load_plates(background)  # type: ignore[arg-type]
    plate_depths = load_plate_depths(background)  # type: ignore[arg-type]
    if color:
        from calibrate.color import apply_color_correction

        plates = {v: apply_color_correction(p, color[v]) if v in color else p for v, p in plates.items()}
    return {view: (plate, plate_depths.get(view)) for view, plate in plates.items()}


def _mask(
    capture_dir: Path,
    source: str,
    frameset: int,
    camera_id: str,
    image: np.ndarray,
    depth: np.ndarray | None,
    plates: dict[str, tuple[np.ndarray, np.ndarray | None]],
) -> np.ndarray | None:
    if source == "truth":
        path = capture_dir / "ground_truth" / "masks" / f"{frameset:03d}" / f"{camera_id}.png"
        return _read(path, cv2.IMREAD_GRAYSCALE, capture_dir) > 127
    if source == "segment":
        from pipeline.segment import segment

        if camera_id not in plates:
            raise ConfigError(f"the background capture has no plate of {camera_id} (needed for capture {capture_dir})")
        plate, plate_depth = plates[camera_id]
        return segment(image, plate, depth if plate_depth is not None else None, plate_depth=plate_depth)
    return None


def _rescale(sweep: SweepViews, s: float) -> SweepViews:
    """Every view resampled by s: colour INTER_AREA (shrinking) / linear, masks by area > 1/2, depth nearest."""
    sizes = [(max(1, round(i.shape[1] * s)), max(1, round(i.shape[0] * s))) for i in sweep.images]
    interpolation = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    sweep.images = [
        cv2.resize(i, size, interpolation=interpolation) for i, size in zip(sweep.images, sizes, strict=True)
    ]
    if sweep.masks is not None:
        sweep.masks = [
            cv2.resize(m.astype(np.float32), size, interpolation=interpolation) > 0.5
            for m, size in zip(sweep.masks, sizes, strict=True)
        ]
    if sweep.depths is not None:
        sweep.depths = [
            cv2.resize(d, size, interpolation=cv2.INTER_NEAREST) for d, size in zip(sweep.depths, sizes, strict=True)
        ]
    if sweep.cameras is not None:
        sweep.cameras = [scale_camera(c, size[0] / c.width, size) for c, size in zip(sweep.cameras, sizes, strict=True)]
    return sweep


# --- proxies --------------------------------------------------------------------------------------------------------
def ground_truth_proxy(capture_dir: Path, sweep: SweepViews) -> TriangleMesh:
    """The sim's scene mesh (ground_truth/scene.ply, scene frame) in the views' frame: T_table_scene, the same for
    every frameset used (ConfigError if the scene moved on the table), then T_rig_table for a rig-frame capture."""
    scene_path = capture_dir / "ground_truth" / "scene.json"
    mesh_path = capture_dir / "ground_truth" / "scene.ply"
    if not scene_path.is_file() or not mesh_path.is_file():
        raise ConfigError(
            f"capture {capture_dir} has no ground-truth scene (ground_truth/scene.json and scene.ply; only sim "
            "captures do); use proxy='hull' with masks, 'colmap', or a mesh file"
        )
    scene = json.loads(scene_path.read_bytes())
    poses = [np.array(scene["framesets"][f"{k:03d}"]["T_table_scene"]) for k in sorted(set(sweep.framesets))]
    if any(not np.allclose(pose, poses[0], atol=1e-9) for pose in poses):
        raise ConfigError(
            f"capture {capture_dir}: the scene moves on the table between framesets (T_table_scene differs), so one "
            "proxy cannot hold for all views; build from one frameset (views=[...])"
        )
    T = Transform.from_matrix(poses[0])
    if sweep.frame == "rig":
        T = Transform.from_matrix(np.array(scene["framesets"][f"{sweep.framesets[0]:03d}"]["T_rig_table"])) @ T
    mesh = _read_mesh(mesh_path, capture_dir)
    if len(mesh.faces) == 0:
        raise ConfigError(f"capture {capture_dir} is of the empty rig (its ground-truth mesh has no faces)")
    return mesh.transformed(T.R, T.t)


def hull_proxy(sweep: SweepViews, resolution: int = 128, info: dict | None = None) -> TriangleMesh:
    """The visual hull of the sweep's masks: carved once coarsely in a box around the cameras' common focus, then at
    `resolution` in the box around what the first carving kept (info gets hull_bounds and hull_voxel_m)."""
    from pipeline.visual_hull import bounds_from_cameras, carve, fit_bounds, visual_hull

    if sweep.masks is None or sweep.cameras is None:
        raise ConfigError(
            f"capture {sweep.capture_dir}: a visual hull needs masks and calibrated cameras; give masks='segment' "
            "with a background capture (rig capture --background) or a calibration"
        )
    try:
        volume, origin, voxel = carve(sweep.masks, sweep.cameras, bounds_from_cameras(sweep.cameras), 48)
        bounds = fit_bounds(volume, origin, voxel, margin_voxels=2)
        if info is not None:
            info.update(
                hull_bounds=bounds.tolist(), hull_voxel_m=float(np.ptp(bounds, axis=0).max()) / (resolution - 1)
            )
        return visual_hull(sweep.masks, sweep.cameras, bounds, resolution)
    except ConfigError as exc:
        raise ConfigError(f"capture {sweep.capture_dir}: {exc}") from None


def _photogrammetry_proxy(sweep: SweepViews, info: dict) -> TriangleMesh:
    """Structure from motion over the sweep's images: the proxy, and the cameras too when there are none. With
    calibrated cameras the SfM model is registered onto them (a similarity of the camera centres)."""
    from pipeline.photogrammetry import register, sparse_proxy, structure_from_motion

    try:
        result = structure_from_motion(sweep.images, sweep.names, masks=sweep.masks, groups=sweep.camera_ids)
    except RigError as exc:
        raise ConfigError(f"capture {sweep.capture_dir}: {exc}") from None
    mesh, stats = sparse_proxy(result)
    info["sfm"] = {**result.info, "proxy_points": stats["points"]}
    if sweep.cameras is None:
        kept = [sweep.names.index(name) for name in result.names]
        sweep.cameras = list(result.cameras)
        for attribute in ("images", "masks", "depths", "camera_ids", "framesets"):
            values = getattr(sweep, attribute)
            if values is not None:
                setattr(sweep, attribute, [values[i] for i in kept])
        left_out = sorted(set(sweep.names) - set(result.names))
        info["sfm"]["left_out"] = left_out
        if left_out:
            log.warning("photogrammetry did not register %d views; they are left out", len(left_out))
        sweep.names = list(result.names)
        return mesh
    known = np.array([sweep.cameras[sweep.names.index(name)].center_rig for name in result.names])
    s, T, residual = register(np.array([c.center_rig for c in result.cameras]), known)
    info["sfm"].update(registration_scale=s, registration_rms=residual)
    return TriangleMesh(s * mesh.vertices @ T.R.T + T.t, mesh.faces, mesh.vertex_colors)


def _proxy_kind(proxy: str | Path) -> str:
    if isinstance(proxy, Path) or str(proxy) not in PROXIES:
        path = Path(proxy)
        if not path.is_file():
            raise ConfigError(f"proxy {str(proxy)!r} is neither one of {', '.join(PROXIES)} nor a mesh file")
        return str(path)
    return str(proxy)


def _read_mesh(path: Path, capture_dir: Path) -> TriangleMesh:
    """A mesh file (trimesh, vertex order kept) with its vertex colours (BGR [0, 1]) when it has them."""
    import trimesh

    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many kinds on malformed files
        raise ConfigError(f"cannot read the proxy mesh {path} (for capture {capture_dir}): {exc}") from None
    colours = None
    visual = getattr(loaded, "visual", None)
    if getattr(visual, "kind", None) == "vertex" and len(loaded.vertices):
        colours = np.asarray(visual.vertex_colors[:, [2, 1, 0]], np.float32) / 255.0
    return TriangleMesh(np.asarray(loaded.vertices), np.asarray(loaded.faces).reshape(-1, 3), colours)


def _read(path: Path, flags: int, capture_dir: Path) -> np.ndarray:
    return read_image(path, flags, where=f"capture {capture_dir}")


def parse_view_name(name: str) -> tuple[int, str]:
    """(frameset index, camera id) of a view named f<kkk>_r<row>c<col>; ConfigError otherwise."""
    match = _VIEW_NAME.match(name)
    if not match:
        raise ConfigError(f"view {name!r} is not named f<kkk>_r<row>c<col>")
    return int(match.group(1)), match.group(2)
