"""Photos from a camera that is not one of the rig's: anywhere between or beyond the grid positions, nearer or
farther, another focal length or roll, in front of the rig's backdrop or another one, at another exposure. For
matching a photo to a light field model and scoring the pose it finds ("pose error in grid spacings").

A `GridPose` says where such a camera is in the rig's own terms: a fractional (row, col) on the grid, whose camera is
the bilinear blend of the four rig cameras around it (positions, orientations, intrinsics and distortion, from the
sim's ground truth, so (2, 3) is exactly camera r2c3), then moved towards or away from the table axis by
`distance_scale`, its focal length scaled by `focal_scale` and rolled about its optical axis. Any other camera is a
`rig.geometry.camera.CameraModel` (its T_cam_rig in the rig frame). The photo is rendered by `sim.render` exactly as
a rig camera's frame is, then exposed by `sim.sensor`.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from rig.config import RigConfig
from rig.errors import ConfigError
from rig.geometry.camera import CameraModel
from rig.geometry.mesh import TriangleMesh
from rig.geometry.transforms import Transform, rotation_about_axis
from rig.types import CameraId
from sim.array import TABLE_AXIS_WORLD, SimArray, build_array
from sim.render import SceneRenderer
from sim.scene import Material, Scene, Surface
from sim.sensor import expose

GRID_MARGIN = 1.0  # how far (in grid spacings) a GridPose may lie outside the grid


@dataclass(frozen=True)
class GridPose:
    """A camera in the rig's terms. row, col: fractional grid position (0..rows-1, 0..cols-1, up to GRID_MARGIN
    beyond). distance_scale: the camera's distance from the table axis point it aims at, relative to the rig
    camera's there (1.25: 25 % farther). focal_scale: focal length relative to the blended rig camera's.
    roll_deg: turned about its optical axis (positive: clockwise in the image)."""

    row: float
    col: float
    distance_scale: float = 1.0
    focal_scale: float = 1.0
    roll_deg: float = 0.0

    def to_json(self) -> dict[str, float]:
        return {k: float(getattr(self, k)) for k in ("row", "col", "distance_scale", "focal_scale", "roll_deg")}


@dataclass(frozen=True, eq=False)
class TexturedBackdrop:
    """A picture on a wall behind the subject, fixed in the world (it does not turn with the table) and lit like
    the subject. image: (H, W, 3) float32 BGR albedo in [0, 1]; the wall is the plane `distance_m` behind the table
    axis (world +y), `width_m` wide (its height by the image's aspect), centred on the axis at `centre_z_m`. Beyond
    it the rig's plain backdrop shows, in `surround_bgr` if given."""

    image: np.ndarray
    width_m: float = 1.6
    distance_m: float = 0.45
    centre_z_m: float = 0.0
    surround_bgr: tuple[float, float, float] | None = None

    def describe(self) -> dict[str, Any]:
        return {"kind": "textured", "width_m": self.width_m, "distance_m": self.distance_m,
                "centre_z_m": self.centre_z_m, "image_size": [self.image.shape[1], self.image.shape[0]]}  # fmt: skip


Backdrop = None | tuple[float, float, float] | TexturedBackdrop


@dataclass(eq=False)
class Photo:
    """One off-rig photo and its ground truth.

    image: (H, W, 3) uint8 BGR, what the camera records. color: (H, W, 3) float32 BGR, the noiseless radiance
    before the sensor. depth: (H, W) float32 metres along the optical axis to the subject, 0 elsewhere (the
    backdrop is not the subject). mask: (H, W) bool, the subject covers the pixel centre. triangle: (H, W) int32,
    the face of the scene's combined mesh (`Scene.combined_mesh`, table frame) at the pixel centre, -1 off the
    subject. camera: its exact model.
    truth: JSON-ready facts (camera in calibration.json's schema, the grid pose if any, exposure, backdrop, scene).
    """

    image: np.ndarray
    color: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    triangle: np.ndarray
    camera: CameraModel
    truth: dict[str, Any] = field(default_factory=dict)


def grid_camera(array: SimArray, pose: GridPose, image_size: tuple[int, int] | None = None) -> CameraModel:
    """The camera at `pose` on `array`'s grid (see the module doc). image_size: (width, height) pixels of another
    sensor with the same field of view (default: the rig cameras'). ConfigError for a pose off the grid's margin
    or non-positive scales."""
    rows = 1 + max(v.row for v in array.cameras)
    cols = 1 + max(v.col for v in array.cameras)
    for name, value, count in (("row", pose.row, rows), ("col", pose.col, cols)):
        if not np.isfinite(value) or not -GRID_MARGIN <= value <= count - 1 + GRID_MARGIN:
            raise ConfigError(
                f"grid pose {name} {value!r} is off the {rows}x{cols} grid (allowed {-GRID_MARGIN:g}.."
                f"{count - 1 + GRID_MARGIN:g}: {GRID_MARGIN:g} spacing beyond the outer cameras)"
            )
    for name in ("distance_scale", "focal_scale"):
        value = getattr(pose, name)
        if not np.isfinite(value) or not 0.1 <= value <= 10:
            raise ConfigError(f"grid pose {name} {value!r}: must be 0.1..10")
    if not np.isfinite(pose.roll_deg):
        raise ConfigError(f"grid pose roll_deg {pose.roll_deg!r}: must be finite")
    weights = _bilinear_weights(pose.row, rows)[:, None] * _bilinear_weights(pose.col, cols)[None, :]
    models = {(v.row, v.col): truth.camera for v, truth in array.cameras.items()}
    centre = np.zeros(3)
    rotation = np.zeros((3, 3))
    K = np.zeros((3, 3))
    size = next(iter(models.values())).image_size
    dist_length = max(len(m.dist) for m in models.values())
    dist = np.zeros(dist_length)
    for (r, c), w in np.ndenumerate(weights):
        if w == 0.0:
            continue
        model = models[(r, c)]
        centre += w * model.center_rig
        rotation += w * model.T_cam_rig.R
        K += w * model.K
        dist += w * np.pad(model.dist, (0, dist_length - len(model.dist)))
    u, _, vt = np.linalg.svd(rotation)
    R_cam_rig = u @ vt  # the nearest rotation (exact where one weight is 1)
    aim = array.T_rig_world.t  # the table axis at the grid's height, where the rig cameras converge
    centre = aim + pose.distance_scale * (centre - aim)
    R_cam_rig = rotation_about_axis(np.array([0.0, 0.0, 1.0]), np.radians(pose.roll_deg)) @ R_cam_rig
    K = K.copy()
    K[0, 0] *= pose.focal_scale
    K[1, 1] *= pose.focal_scale
    if image_size is not None and tuple(image_size) != tuple(size):
        K = _rescaled(K, size, image_size)
        size = (int(image_size[0]), int(image_size[1]))
    return CameraModel(size, K, dist, Transform(R_cam_rig, -R_cam_rig @ centre))


def _bilinear_weights(value: float, count: int) -> np.ndarray:
    """(count,) weights of the grid lines around `value` (linear inside, extrapolated from the end cell beyond)."""
    weights = np.zeros(count)
    if count == 1:
        weights[0] = 1.0
        return weights
    low = int(np.clip(np.floor(value), 0, count - 2))
    t = value - low
    weights[low], weights[low + 1] = 1.0 - t, t
    return weights


def _rescaled(K: np.ndarray, size: tuple[int, int], new_size: tuple[int, int]) -> np.ndarray:
    """K of the same optics on a sensor of `new_size` pixels (pixel centres at integers: scaled about -0.5)."""
    sx, sy = new_size[0] / size[0], new_size[1] / size[1]
    out = K.copy()
    out[0] *= sx
    out[1] *= sy
    out[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    out[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    out[2] = [0.0, 0.0, 1.0]
    return out


def render_photo(
    config: RigConfig,
    scene: Scene,
    camera: str | GridPose | CameraModel,
    *,
    backdrop: Backdrop = None,
    exposure: float = 1.0,
    table_deg: float = 0.0,
    seed: int = 0,
    noise: bool = True,
    color_gain_bgr: tuple[float, float, float] | None = None,
    color_offset_bgr: tuple[float, float, float] | None = None,
    image_size: tuple[int, int] | None = None,
) -> Photo:
    """A photo of `scene` (on the table at `table_deg`) by `camera`: a rig view name ("r2c3": that camera exactly,
    its colour response included), a GridPose (see `grid_camera`), or any CameraModel (T_cam_rig in the rig frame).

    backdrop: None for the rig's (`sim.background_bgr`), a BGR colour (3,) in [0, 1] for another plain backdrop, or
    a TexturedBackdrop. exposure: relative to the rig's (1.3: +30 %); the sensor clips at white. noise: the sensor's
    read and shot noise (seeded by `seed`), else the noiseless 8-bit value. color_gain_bgr / color_offset_bgr: the
    camera's colour response (default: a rig view's own, else neutral 1 and 0). image_size: (width, height) for a
    GridPose on another sensor.
    """
    array = build_array(config)
    settings = config.view_settings(next(iter(array.cameras)))
    gain, offset = np.ones(3), np.zeros(3)
    pose_json = None
    if isinstance(camera, str):
        view = _rig_view(array, camera)
        truth = array.cameras[view]
        model, gain, offset = truth.camera, truth.color_gain, truth.color_offset
        settings = config.view_settings(view)
        name = str(view)
        if image_size is not None:
            raise ConfigError("image_size applies to a GridPose; a rig view keeps its own sensor")
    elif isinstance(camera, GridPose):
        model = grid_camera(array, camera, image_size)
        pose_json = camera.to_json()
        name = "grid-pose"
    elif isinstance(camera, CameraModel):
        model, name = camera, "camera"
    else:
        raise ConfigError(f"camera must be a view name, a GridPose or a CameraModel, got {type(camera).__name__}")
    if color_gain_bgr is not None:
        gain = np.asarray(color_gain_bgr, dtype=np.float64)
    if color_offset_bgr is not None:
        offset = np.asarray(color_offset_bgr, dtype=np.float64)
    if not np.isfinite(exposure) or exposure <= 0:
        raise ConfigError(f"exposure {exposure!r}: must be a positive factor (1.3 = 30 % more light)")

    background, surround_scene, backdrop_json = _backdrop(config, scene, backdrop, table_deg)
    renderer = SceneRenderer(surround_scene, background, config.sim.antialias)
    T_rig_table = array.T_rig_table(table_deg)
    R_table_world = rotation_about_axis(TABLE_AXIS_WORLD, np.radians(table_deg)).T
    rendered = renderer.render(model, model.T_cam_rig @ T_rig_table, R_table_world)
    subject_faces = sum(len(s.mesh.faces) for s in scene.surfaces)
    mask = (rendered.triangle >= 0) & (rendered.triangle < subject_faces)
    depth = np.where(mask, rendered.depth, np.float32(0.0)).astype(np.float32)
    scale = config.sim.exposure * exposure * settings["exposure_us"] / 10000.0 * settings["gain"]
    if noise:
        rng = np.random.default_rng([seed, 0x0FF816, zlib.crc32(f"{scene.name}/{name}".encode())])
        image = expose(rendered.color, gain, offset, scale, config.sim.noise_sigma, rng)
    else:
        full = gain.astype(np.float32) * np.float32(255.0)
        signal = np.minimum(rendered.color * np.float32(scale) * full, full) + offset.astype(np.float32) * 255 + 0.5
        image = np.clip(signal, 0, 255).astype(np.uint8)
    truth_json = {
        "camera": model.to_json(),
        "grid_pose": pose_json,
        "view": name if isinstance(camera, str) else None,
        "exposure": float(exposure),
        "color": {"gain_bgr": np.asarray(gain).tolist(), "offset_bgr": np.asarray(offset).tolist()},
        "backdrop": backdrop_json,
        "scene": scene.name,
        "table_deg": float(table_deg),
        "noise": bool(noise),
        "seed": int(seed),
    }
    triangle = np.where(mask, rendered.triangle, -1).astype(np.int32)
    return Photo(image, rendered.color, depth, mask, triangle, model, truth_json)


def _rig_view(array: SimArray, name: str) -> CameraId:
    try:
        view = CameraId.parse(name)
    except Exception:
        raise ConfigError(f"camera {name!r}: not a view name (r<row>c<col>)") from None
    if view not in array.cameras:
        raise ConfigError(f"camera {name}: the rig has no such view ({len(array.cameras)} views)")
    return view


def _backdrop(
    config: RigConfig, scene: Scene, backdrop: Backdrop, table_deg: float
) -> tuple[tuple[float, float, float], Scene, dict[str, Any]]:
    """(plain backdrop colour, the scene to render (with a textured wall added), the backdrop's JSON)."""
    rig_colour = tuple(float(c) for c in config.sim.background_bgr)
    if backdrop is None:
        return rig_colour, scene, {"kind": "rig", "bgr": list(rig_colour)}  # type: ignore[return-value]
    if isinstance(backdrop, TexturedBackdrop):
        image = np.asarray(backdrop.image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.float32:
            raise ConfigError(f"a textured backdrop's image must be (H, W, 3) float32 BGR, got {image.shape}")
        wall = _wall(backdrop, table_deg)
        surround = rig_colour if backdrop.surround_bgr is None else _colour(backdrop.surround_bgr)
        walled = Scene(scene.name, (*scene.surfaces, wall), scene.description, scene.metadata)
        return surround, walled, backdrop.describe()  # type: ignore[return-value]
    colour = _colour(backdrop)
    return colour, scene, {"kind": "plain", "bgr": list(colour)}


def _colour(value: Any) -> tuple[float, float, float]:
    colour = np.asarray(value, dtype=np.float64).reshape(-1)
    if colour.shape != (3,) or not np.isfinite(colour).all() or (colour < 0).any() or (colour > 1).any():
        raise ConfigError(f"backdrop colour {value!r}: must be three BGR fractions in 0..1")
    return (float(colour[0]), float(colour[1]), float(colour[2]))


def _wall(backdrop: TexturedBackdrop, table_deg: float) -> Surface:
    """The textured wall as a surface in the table frame at `table_deg` (it stays put in the world)."""
    h, w = backdrop.image.shape[:2]
    half_w, half_h = backdrop.width_m / 2, backdrop.width_m * h / w / 2
    z0, z1, y = backdrop.centre_z_m - half_h, backdrop.centre_z_m + half_h, backdrop.distance_m
    corners_world = np.array([[-half_w, y, z0], [half_w, y, z0], [half_w, y, z1], [-half_w, y, z1]])
    R_table_world = rotation_about_axis(TABLE_AXIS_WORLD, np.radians(table_deg)).T
    mesh = TriangleMesh(
        corners_world @ R_table_world.T,
        np.array([[0, 1, 2], [0, 2, 3]]),  # counter-clockwise seen from the array (-y)
        uv=np.array([[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]]),
    )
    return Surface("backdrop-wall", mesh, Material(texture=np.ascontiguousarray(backdrop.image)))


def pattern_backdrop(seed: int, size: tuple[int, int] = (800, 600), **placement: Any) -> TexturedBackdrop:
    """A busy room wall (deterministic per `seed`): coloured panels, posters and shelves of books on a painted wall,
    `size` (width, height) texels; `placement` as TexturedBackdrop's fields."""
    rng = np.random.default_rng([seed, 0xBAC0])
    w, h = size
    wall = np.array(rng.uniform(0.35, 0.85, 3), dtype=np.float32)
    image = np.empty((h, w, 3), np.float32)
    image[:] = wall
    for _ in range(int(rng.integers(6, 12))):
        x0, y0 = int(rng.integers(0, w - 40)), int(rng.integers(0, h - 40))
        x1, y1 = x0 + int(rng.integers(40, w // 3)), y0 + int(rng.integers(40, h // 3))
        cv2.rectangle(image, (x0, y0), (x1, y1), rng.uniform(0.05, 0.95, 3).tolist(), -1)
    for _ in range(int(rng.integers(1, 4))):
        y = int(rng.integers(h // 4, h - 20))
        x = int(rng.integers(0, w // 2))
        while x < w:
            width = int(rng.integers(6, 18))
            top = y - int(rng.integers(30, 70))
            cv2.rectangle(image, (x, top), (x + width, y), rng.uniform(0.05, 0.9, 3).tolist(), -1)
            x += width + int(rng.integers(0, 3))
        cv2.rectangle(image, (0, y), (w, y + 6), (0.3, 0.25, 0.2), -1)
    image *= np.float32(1.0) + np.float32(0.04) * rng.standard_normal((h, w, 1)).astype(np.float32)
    return TexturedBackdrop(np.clip(image, 0, 1).astype(np.float32), **placement)


DEPTH_SCALE_M = 1e-4  # metres per unit of the written depth PNG (uint16: up to 6.5 m)


def write_photo(photo: Photo, out: Any) -> dict[str, str]:
    """Write `photo` as OUT (PNG, 8-bit BGR), OUT's stem + `.mask.png` (0/255), `.depth.png` (uint16, DEPTH_SCALE_M
    metres a unit, 0 = no subject) and `.json` (its truth, with `depth_scale_m`). Returns the paths written."""
    import json
    from pathlib import Path

    from rig.errors import StorageError

    out = Path(out)
    if out.suffix.lower() != ".png":
        raise ConfigError(f"--out {out}: the photo is written as PNG; give a path ending in .png")
    out.parent.mkdir(parents=True, exist_ok=True)
    stem = out.with_suffix("")
    paths = {"image": out, "mask": Path(f"{stem}.mask.png"), "depth": Path(f"{stem}.depth.png"),
             "truth": Path(f"{stem}.json")}  # fmt: skip
    depth_units = np.clip(np.round(photo.depth / DEPTH_SCALE_M), 0, 65535).astype(np.uint16)
    for key, array in (("image", photo.image), ("mask", photo.mask.astype(np.uint8) * 255), ("depth", depth_units)):
        if not cv2.imwrite(str(paths[key]), array):
            raise StorageError(f"could not write {paths[key]}")
    paths["truth"].write_text(json.dumps({**photo.truth, "depth_scale_m": DEPTH_SCALE_M}, indent=1))
    return {key: str(path) for key, path in paths.items()}
