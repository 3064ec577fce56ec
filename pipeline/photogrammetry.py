"""Photogrammetry with pycolmap for lumigraphs of captures without a usable calibration: SIFT features, exhaustive
matching with geometric verification, incremental mapping (COLMAP's structure from motion), and a proxy mesh from
the sparse points (screened Poisson, `pipeline.reconstruct`).

The model's frame and scale are COLMAP's (arbitrary). When calibrated cameras are known for the same views,
`register` finds the similarity (scale, rotation, translation) that takes the SfM camera centres onto them, so the
proxy can be moved into the calibrated frame.

Pixels: COLMAP puts pixel centres at +0.5; cameras are converted with `pipeline.lumigraph`'s COLMAP conversion
(the same as `import_colmap`).
"""

from __future__ import annotations

import logging
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from pipeline.lumigraph import _camera_from_colmap
from pipeline.point_proxy import POINT_PROXY_SETTINGS, proxy_from_points
from pipeline.reconstruct_settings import ReconstructSettings
from rig.errors import ConfigError
from rig.geometry.camera import CameraModel
from rig.geometry.mesh import TriangleMesh
from rig.geometry.transforms import Transform

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SfMSettings:
    """peak_threshold: SIFT's contrast threshold (COLMAP's default 0.0067; lower finds more features on weak
    texture). max_image_size: images are downscaled to this longest side for features. min_registered: fewest
    registered views accepted. threads: CPU threads (1 on this shared 2-core VM: see ReconstructSettings). seed: the
    mapper's random seed. max_mapping_s: stop incremental mapping after this long and keep what it registered (COLMAP's
    max_runtime_seconds; None: no limit). camera_model: COLMAP's camera model (None: OPENCV for grouped views,
    SIMPLE_RADIAL per view otherwise). proxy: the reconstruction settings for the sparse points' proxy
    (`pipeline.point_proxy.POINT_PROXY_SETTINGS`: no merging, depth 7, low-density faces trimmed)."""

    peak_threshold: float = 0.0067
    max_image_size: int = 1600
    min_registered: int = 3
    threads: int = 1
    seed: int = 0
    max_mapping_s: int | None = None
    camera_model: str | None = None
    proxy: ReconstructSettings = field(default_factory=lambda: POINT_PROXY_SETTINGS)


@dataclass(eq=False)
class SfMResult:
    """names: the registered views; cameras: their CameraModel, T_cam_rig mapping the model's frame into each camera;
    points (P, 3) float64 sparse points in that frame, colours (P, 3) uint8 BGR, viewpoints (P, 3) the mean centre of
    the cameras observing each point; info: counts and timings."""

    names: list[str]
    cameras: list[CameraModel]
    points: np.ndarray
    colours: np.ndarray
    viewpoints: np.ndarray
    info: dict


def structure_from_motion(
    images: Sequence[np.ndarray],
    names: Sequence[str],
    *,
    masks: Sequence[np.ndarray | None] | None = None,
    groups: Sequence[str] | None = None,
    settings: SfMSettings | None = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> SfMResult:
    """Cameras and sparse points from photos alone.

    images: (H, W, 3) uint8 BGR per view; names: unique view names; masks: optional (H, W) bool per view (features
    only where True: keep them on the turning object, off the still backdrop); groups: optional per view the physical
    camera it was taken with (views of one group share intrinsics, e.g. the camera id of a turntable sweep; None: one
    camera per view). progress(phase, done, total) hears "features" (0 and 1 of 1), "matching" (same) and
    "mapping" (each registered view of `len(images)`). ConfigError when fewer than `settings.min_registered` views
    register (the message names the views that did not and says what to try).
    """
    import pycolmap

    settings = settings or SfMSettings()
    names = list(names)
    if len(names) != len(images) or len(set(names)) != len(names):
        raise ConfigError(f"structure from motion: {len(images)} images need as many unique names, got {names}")
    level, pycolmap.logging.minloglevel = pycolmap.logging.minloglevel, max(pycolmap.logging.minloglevel, 1)
    try:
        run, relative = _run_colmap(images, names, masks, groups, settings, progress or _silent)
    finally:
        pycolmap.logging.minloglevel = level  # COLMAP logs every image and pair at INFO: warnings and errors only
    timings = {key: round(value, 3) for key, value in run["timings"].items()}
    models = run["models"]
    if not models:
        raise ConfigError(
            f"structure from motion registered none of the {len(names)} views (too little texture or overlap); "
            "lower SfMSettings.peak_threshold, give masks of the object, or calibrate the rig instead"
        )
    model = max(models.values(), key=lambda m: m.num_reg_images())
    by_file = {path: name for name, path in relative.items()}
    result = _convert(model, by_file)
    result.info.update(views=len(names), registered=len(result.names), models=len(models), **timings)
    if len(result.names) < settings.min_registered:
        missing = [name for name in names if name not in set(result.names)]
        raise ConfigError(
            f"structure from motion registered only {len(result.names)} of {len(names)} views "
            f"({', '.join(result.names) or 'none'}); not registered: {', '.join(missing)}; at least "
            f"{settings.min_registered} are needed: lower SfMSettings.peak_threshold, give masks of the object, or "
            "calibrate the rig instead"
        )
    log.info("SfM registered %d of %d views, %d points", len(result.names), len(names), len(result.points))
    return result


def sparse_proxy(result: SfMResult, settings: SfMSettings | None = None) -> tuple[TriangleMesh, dict]:
    """A proxy mesh through the sparse points (screened Poisson with normals oriented towards the observing
    cameras), in the model's frame."""
    settings = settings or SfMSettings()
    return proxy_from_points(result.points, result.colours, result.viewpoints, settings.proxy, "structure from motion")


def register(source_centres: np.ndarray, target_centres: np.ndarray) -> tuple[float, Transform, float]:
    """The similarity x_target = s R x_source + t that best maps camera centres (N, 3) onto others (N, 3), N >= 3
    (Umeyama 1991, least squares). Returns s, Transform(R, t) and the RMS residual in target units; ConfigError when
    the centres are degenerate (fewer than 3, or all on a line)."""
    source, target = np.asarray(source_centres, np.float64), np.asarray(target_centres, np.float64)
    if len(source) < 3 or source.shape != target.shape:
        raise ConfigError(f"registering the SfM model needs 3 or more matching camera centres, got {len(source)}")
    mean_source, mean_target = source.mean(axis=0), target.mean(axis=0)
    a, b = source - mean_source, target - mean_target
    U, singular, Vt = np.linalg.svd(b.T @ a / len(source))
    if singular[1] < 1e-9 * max(singular[0], 1e-300):
        raise ConfigError("registering the SfM model: the camera centres lie on a line; the similarity is ambiguous")
    sign = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ sign @ Vt
    s = float(np.trace(np.diag(singular) @ sign) / np.mean(np.sum(a * a, axis=1)))
    t = mean_target - s * R @ mean_source
    residual = float(np.sqrt(np.mean(np.sum((s * source @ R.T + t - target) ** 2, axis=1))))
    return s, Transform(R, t), residual


def _run_colmap(
    images: Sequence[np.ndarray],
    names: list[str],
    masks: Sequence[np.ndarray | None] | None,
    groups: Sequence[str] | None,
    settings: SfMSettings,
    progress: Callable[[str, int, int], None],
) -> tuple[dict, dict[str, str]]:
    """Features, exhaustive matching and incremental mapping in a scratch folder: ({"models": {id: Reconstruction},
    "timings": {...}}, view name -> image path relative to the image folder)."""
    import pycolmap

    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="rig-sfm-") as scratch:
        root = Path(scratch)
        relative = _write_inputs(root, images, names, masks, groups)
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = settings.camera_model or ("OPENCV" if groups is not None else "SIMPLE_RADIAL")
        if masks is not None:
            reader.mask_path = str(root / "masks")
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.num_threads = settings.threads
        extraction.max_image_size = settings.max_image_size
        extraction.sift.peak_threshold = settings.peak_threshold
        database = root / "database.db"
        progress("features", 0, 1)
        mode = pycolmap.CameraMode.PER_FOLDER if groups is not None else pycolmap.CameraMode.PER_IMAGE
        pycolmap.extract_features(
            database,
            root / "images",
            image_names=list(relative.values()),
            camera_mode=mode,
            reader_options=reader,
            extraction_options=extraction,
            device=pycolmap.Device.cpu,
        )
        features_s = time.perf_counter() - started
        progress("features", 1, 1)
        progress("matching", 0, 1)
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = settings.threads
        pycolmap.match_exhaustive(database, matching_options=matching, device=pycolmap.Device.cpu)
        matching_s = time.perf_counter() - started - features_s
        progress("matching", 1, 1)
        mapping = pycolmap.IncrementalPipelineOptions()
        mapping.num_threads = settings.threads
        mapping.random_seed = settings.seed
        if settings.max_mapping_s is not None:
            mapping.max_runtime_seconds = int(settings.max_mapping_s)
        registered = [0]

        def count(views: int) -> Callable[[], None]:
            def registered_views() -> None:
                registered[0] += views
                progress("mapping", min(registered[0], len(names)), len(names))

            return registered_views

        progress("mapping", 0, len(names))
        models = pycolmap.incremental_mapping(
            database,
            root / "images",
            root / "sparse",
            mapping,
            initial_image_pair_callback=count(2),  # the initial pair registers two views
            next_image_callback=count(1),
        )
        mapping_s = time.perf_counter() - started - features_s - matching_s
    timings = {"features_s": features_s, "matching_s": matching_s, "mapping_s": mapping_s}
    return {"models": models, "timings": timings}, relative


def _write_inputs(
    root: Path,
    images: Sequence[np.ndarray],
    names: Sequence[str],
    masks: Sequence[np.ndarray | None] | None,
    groups: Sequence[str] | None,
) -> dict[str, str]:
    """Write the images (and COLMAP masks: <image path>.png, 0 = ignore) under root; name -> relative image path."""
    relative = {}
    for index, (name, image) in enumerate(zip(names, images, strict=True)):
        path = f"{groups[index]}/{name}.png" if groups is not None else f"{name}.png"
        target = root / "images" / path
        target.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(target), image)
        if masks is not None:
            mask_file = root / "masks" / f"{path}.png"
            mask_file.parent.mkdir(parents=True, exist_ok=True)
            mask = masks[index]
            values = np.full(image.shape[:2], 255, np.uint8) if mask is None else np.asarray(mask, np.uint8) * 255
            cv2.imwrite(str(mask_file), values)
        relative[name] = path
    return relative


def _convert(model: object, by_file: dict[str, str]) -> SfMResult:
    """Our cameras (ordered by view name) and the sparse points of a pycolmap reconstruction."""
    entries = []
    centres = {}
    for image_id, image in model.images.items():  # type: ignore[attr-defined]
        pose = image.cam_from_world()
        T_cam_world = Transform(pose.rotation.matrix(), np.asarray(pose.translation))
        camera = _camera_from_colmap(model.cameras[image.camera_id], f"SfM camera {image.camera_id}")  # type: ignore[attr-defined]
        entries.append((by_file[image.name], camera.with_pose(T_cam_world)))
        centres[image_id] = T_cam_world.inverse().t
    entries.sort(key=lambda entry: entry[0])
    points, colours, viewpoints = [], [], []
    for point in model.points3D.values():  # type: ignore[attr-defined]
        observers = [centres[element.image_id] for element in point.track.elements if element.image_id in centres]
        if not observers:
            continue
        points.append(np.asarray(point.xyz, np.float64))
        colours.append(np.asarray(point.color, np.uint8)[::-1])  # RGB -> BGR
        viewpoints.append(np.mean(observers, axis=0))
    return SfMResult(
        [name for name, _ in entries],
        [camera for _, camera in entries],
        np.asarray(points, np.float64).reshape(-1, 3),
        np.asarray(colours, np.uint8).reshape(-1, 3),
        np.asarray(viewpoints, np.float64).reshape(-1, 3),
        {"points": len(points), "mean_reprojection_error_px": float(model.compute_mean_reprojection_error())},  # type: ignore[attr-defined]
    )


def _silent(phase: str, done: int, total: int) -> None:
    pass
