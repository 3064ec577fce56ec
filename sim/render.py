"""Ray-cast rendering of a scene through an exact camera model: colour, depth, mask, anti-aliased.

Shading: Lambert plus Blinn-Phong highlights from directional lights fixed in the world (they do not turn with the
table), see-through surfaces blended with what lies behind them (one level), a plain backdrop. Anti-aliasing is
adaptive by default: pixels on silhouettes, surface boundaries and strong colour edges get four rotated-grid samples;
`NxN` modes supersample every pixel.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import cv2
import numpy as np

from rig.geometry.camera import CameraModel
from rig.geometry.mesh import TriangleMesh
from rig.geometry.raycast import RayCaster, RayHits
from rig.geometry.transforms import Transform
from sim.scene import Scene

_RGSS_OFFSETS = np.array([[-0.375, -0.125], [0.125, -0.375], [0.375, 0.125], [-0.125, 0.375]])
_EDGE_CONTRAST = 0.06  # colour step (of 1.0) between neighbours that triggers supersampling
_CONTINUE_EPS_M = 1e-5
_HIGHLIGHT_MIN_LIGHT = 0.3  # only lights at least this strong draw specular highlights (the key light)
BACKDROP_UPS = 4  # the backdrop images kept: per camera, for this many scene orientations (framesets in flight)


@dataclass(frozen=True)
class Light:
    """A directional light: `direction_world` points from the scene towards the light."""

    direction_world: tuple[float, float, float]
    intensity: float


DEFAULT_LIGHTS = (
    Light((-0.45, -1.0, 0.55), 0.62),  # key: upper left, in front
    Light((0.7, -0.8, 0.05), 0.28),  # fill: right
    Light((0.0, 0.6, 0.9), 0.15),  # rim: behind, above
)
DEFAULT_AMBIENT = 0.28


@dataclass(eq=False)
class RenderedView:
    """One camera's noiseless render.

    color: (H, W, 3) float32 BGR radiance, 1 = white paper under the lights; highlights may exceed 1 (the sensor
        saturates them).
    depth: (H, W) float32 metres along the optical axis, 0 where there is no surface.
    mask: (H, W) bool, the scene covers the pixel centre.
    triangle: (H, W) int32 face of the scene's combined mesh at the pixel centre, -1 for the backdrop.
    """

    color: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    triangle: np.ndarray


class SceneRenderer:
    """Renders one scene (built once: the ray-casting structure and the per-face material tables)."""

    def __init__(
        self,
        scene: Scene,
        background_bgr: tuple[float, float, float] = (0.80, 0.78, 0.74),
        antialias: str = "adaptive",
        lights: tuple[Light, ...] = DEFAULT_LIGHTS,
        ambient: float = DEFAULT_AMBIENT,
    ):
        self.scene = scene
        self.background = np.asarray(background_bgr, dtype=np.float64)
        self.antialias = antialias
        self.lights = lights
        self.ambient = ambient
        meshes, albedo, normals, surface_of_face = [], [], [], []
        for index, surface in enumerate(scene.surfaces):
            mesh = surface.mesh
            meshes.append(mesh)
            if mesh.vertex_colors is not None:
                albedo.append(mesh.vertex_colors.astype(np.float64))
            else:
                albedo.append(np.tile(np.asarray(surface.material.color, dtype=np.float64), (len(mesh.vertices), 1)))
            normals.append(mesh.vertex_normals)  # per surface, so normals never blend across surfaces
            surface_of_face.append(np.full(len(mesh.faces), index, dtype=np.int32))
        self.mesh = TriangleMesh.concatenate(meshes)
        self.uv = (
            np.concatenate([m.uv if m.uv is not None else np.zeros((len(m.vertices), 2), np.float32) for m in meshes])
            if meshes
            else np.zeros((0, 2), np.float32)
        )
        albedo_array = np.concatenate(albedo) if albedo else np.zeros((0, 3))
        normal_array = np.concatenate(normals) if normals else np.zeros((0, 3))
        # One (V, 6) table so a hit gathers albedo and normal in one pass.
        self.vertex_table = np.concatenate([albedo_array, normal_array], axis=1).astype(np.float32)
        self._backdrops: dict[tuple, dict[int, np.ndarray]] = {}  # world up in the frame -> camera -> image
        self.surface_of_face = np.concatenate(surface_of_face) if surface_of_face else np.zeros(0, np.int32)
        materials = [s.material for s in scene.surfaces]
        self.specular = np.array([m.specular for m in materials], dtype=np.float32)
        self.shininess = np.array([m.shininess for m in materials], dtype=np.float32)
        self.opacity = np.array([m.opacity for m in materials], dtype=np.float32)
        self.textures = [m.texture for m in materials]
        self.textured_surface = np.array([t is not None for t in self.textures] + [False])  # [-1] = the backdrop
        self.bounds = self.mesh.bounds() if len(self.mesh.faces) else None
        self.face_normals = self.mesh.face_normals.astype(np.float32)
        self.vertex_normals = np.ascontiguousarray(self.vertex_table[:, 3:])
        self.has_see_through = bool((self.opacity < 1.0).any())
        self._lightings: dict[tuple, _Lighting] = {}
        self._lighting_lock = threading.Lock()
        self.caster = RayCaster(self.mesh)

    # --- public -----------------------------------------------------------------------------------------------------
    def render(self, camera: CameraModel, T_cam_table: Transform, R_table_world: np.ndarray) -> RenderedView:
        """Render the scene (in the table frame) seen by `camera`.

        T_cam_table: the table frame in this camera's frame. R_table_world: (3, 3) rotation of world directions into
        the table frame (the lights are fixed in the world).
        """
        h, w = camera.height, camera.width
        T_table_cam = T_cam_table.inverse()
        lighting = self._lighting(np.asarray(R_table_world, dtype=np.float64))
        up_table = lighting.up_table
        R_table_cam = T_table_cam.R.T.astype(np.float32)
        all_rays = camera.pixel_rays()
        # The backdrop and the lights do not move with the table, so a camera's backdrop image is the same for every
        # frameset with the same world up in this frame: cached per camera for the latest BACKDROP_UPS of them (a
        # board holder moves the scene, and so its frame, at every pose: unbounded, this cache held 3.7 MB per camera
        # and pose, 24 GB by pose 170 of a 48-camera calibration, measured).
        up_key = tuple(np.round(up_table, 9))
        with self._lighting_lock:
            images = self._backdrops.get(up_key)
            if images is None:
                images = self._backdrops[up_key] = {}
                while len(self._backdrops) > BACKDROP_UPS:
                    del self._backdrops[next(iter(self._backdrops))]  # the oldest (dicts keep insertion order)
        backdrop = images.get(id(camera))
        if backdrop is None:
            backdrop = images[id(camera)] = self._backdrop(all_rays.reshape(-1, 3) @ R_table_cam, up_table).reshape(
                h, w, 3
            )
        color = backdrop.copy()
        depth = np.zeros((h, w), dtype=np.float32)
        triangle = np.full((h, w), -1, dtype=np.int32)

        # Only pixels inside the scene's projected bounding box can see it; the rest is backdrop.
        x0, y0, x1, y1 = self._footprint(camera, T_cam_table)
        if x1 > x0 and y1 > y0:
            rays_cam = all_rays[y0:y1, x0:x1].reshape(-1, 3)
            directions = rays_cam @ R_table_cam
            hits = self.caster.cast(T_table_cam.t, directions, unit=True)
            crop_color = self._shade(
                T_table_cam.t,
                directions,
                hits,
                lighting,
                backdrop=color[y0:y1, x0:x1].reshape(-1, 3),
            )
            color[y0:y1, x0:x1] = crop_color.reshape(y1 - y0, x1 - x0, 3)
            triangle[y0:y1, x0:x1] = hits.triangle.reshape(y1 - y0, x1 - x0)
            crop_depth = np.where(hits.hit, hits.distance * rays_cam[:, 2], np.float32(0.0))
            depth[y0:y1, x0:x1] = crop_depth.reshape(y1 - y0, x1 - x0)

            if self.antialias == "adaptive":
                pixels = self._edge_pixels(color[y0:y1, x0:x1], triangle[y0:y1, x0:x1]) + np.array([x0, y0])
                if len(pixels):
                    samples = self._sample(camera, T_table_cam, pixels, _RGSS_OFFSETS, lighting)
                    color[pixels[:, 1], pixels[:, 0]] = samples
            elif self.antialias != "none":
                n = int(self.antialias.split("x")[0])
                grid = (np.arange(n) + 0.5) / n - 0.5
                offsets = np.stack(np.meshgrid(grid, grid), axis=-1).reshape(-1, 2)
                ys, xs = np.mgrid[y0:y1, x0:x1]
                pixels = np.stack([xs.ravel(), ys.ravel()], axis=1)
                samples = self._sample(camera, T_table_cam, pixels, offsets, lighting)
                color[y0:y1, x0:x1] = samples.reshape(y1 - y0, x1 - x0, 3)
        return RenderedView(color, depth, triangle >= 0, triangle)

    def _footprint(self, camera: CameraModel, T_cam_table: Transform) -> tuple[int, int, int, int]:
        """Pixel box (x0, y0, x1, y1), end exclusive, that contains the scene's image (2 px margin)."""
        if self.bounds is None:
            return 0, 0, 0, 0
        lo, hi = self.bounds
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        points_cam = T_cam_table.apply(corners)
        if np.any(points_cam[:, 2] <= 1e-3):
            return 0, 0, camera.width, camera.height  # the box reaches behind the camera: cast everything
        # The box's edges can bulge outwards under distortion, so bound a dense sampling of its surface.
        t = np.linspace(0.0, 1.0, 9)
        samples = np.concatenate(
            [corners[i] + t[:, None] * (corners[j] - corners[i]) for i in range(8) for j in range(i + 1, 8)]
        )
        pixels = camera.project_cam(T_cam_table.apply(samples))
        x0, y0 = np.floor(np.nanmin(pixels, axis=0)).astype(int) - 2
        x1, y1 = np.ceil(np.nanmax(pixels, axis=0)).astype(int) + 3
        return max(x0, 0), max(y0, 0), min(x1, camera.width), min(y1, camera.height)

    # --- internals --------------------------------------------------------------------------------------------------
    def _edge_pixels(self, color: np.ndarray, triangle: np.ndarray) -> np.ndarray:
        """(M, 2) int (x, y) of pixels whose neighbourhood crosses a surface boundary (silhouettes included) or a
        strong colour edge of a textured surface (a printed board). Vertex-coloured surfaces are band-limited by their
        vertex spacing already, so their shading needs no extra samples."""
        surface = np.where(triangle >= 0, self.surface_of_face[np.maximum(triangle, 0)], -1)
        textured = self.textured_surface[surface]
        check_color = bool(textured.any())
        grey = color.sum(axis=2, dtype=np.float32) if check_color else None
        edge = np.zeros(triangle.shape, dtype=bool)
        for axis in (0, 1):
            step = np.diff(surface, axis=axis) != 0
            if check_color:
                either_textured = _pairwise(textured, axis, np.logical_or)
                step |= either_textured & (np.abs(np.diff(grey, axis=axis)) > 3 * _EDGE_CONTRAST)
            if axis == 0:
                edge[:-1] |= step
                edge[1:] |= step
            else:
                edge[:, :-1] |= step
                edge[:, 1:] |= step
        ys, xs = np.nonzero(edge)
        return np.stack([xs, ys], axis=1)

    def _sample(
        self,
        camera: CameraModel,
        T_table_cam: Transform,
        pixels: np.ndarray,
        offsets: np.ndarray,
        lighting: _Lighting,
        chunk: int = 400_000,
    ) -> np.ndarray:
        """(M, 3) mean colour of `pixels` (M, 2) over sub-pixel `offsets` (S, 2)."""
        positions = (pixels[:, None, :] + offsets[None, :, :]).reshape(-1, 2)
        sums = np.zeros((len(positions), 3), dtype=np.float32)
        for start in range(0, len(positions), chunk):
            part = positions[start : start + chunk]
            part = np.clip(part, 0.0, [camera.width - 1, camera.height - 1])
            directions = camera.rays_at(part) @ T_table_cam.R.T.astype(np.float32)
            hits = self.caster.cast(T_table_cam.t, directions, unit=True)
            sums[start : start + chunk] = self._shade(T_table_cam.t, directions, hits, lighting)
        return sums.reshape(len(pixels), len(offsets), 3).mean(axis=1)

    def _backdrop(self, directions: np.ndarray, up_table: np.ndarray) -> np.ndarray:
        """(N, 3) float32: the plain backdrop cloth seen along `directions`, a little darker towards the floor."""
        shade = np.clip(directions @ (3 * up_table).astype(np.float32), -1, 1) * np.float32(0.07) + np.float32(0.93)
        return shade[:, None] * self.background.astype(np.float32)[None, :]

    def _lighting(self, R_table_world: np.ndarray) -> _Lighting:
        """The lights in the table frame and the diffuse shading of every vertex at this table angle (cached: all
        cameras of a frameset share it). Lambert shading is done per vertex (Gouraud) on both sides of each surface,
        the view-dependent highlight per pixel."""
        key = tuple(np.round(R_table_world, 9).ravel())
        with self._lighting_lock:  # all cameras of a frameset ask at once: compute it once, the others wait
            cached = self._lightings.get(key)
            if cached is None:
                cached = self._lightings[key] = self._compute_lighting(R_table_world)
                if len(self._lightings) > 64:
                    self._lightings = {key: cached}
        return cached

    def _compute_lighting(self, R_table_world: np.ndarray) -> _Lighting:
        lights = [(R_table_world @ _unit(np.asarray(light.direction_world)), light.intensity) for light in self.lights]
        albedo = self.vertex_table[:, :3]
        normals = self.vertex_table[:, 3:]
        sides = []
        for sign in (1.0, -1.0):
            irradiance = np.full(len(normals), self.ambient, dtype=np.float32)
            for direction, intensity in lights:
                irradiance += np.float32(intensity) * np.clip(sign * (normals @ direction.astype(np.float32)), 0, None)
            sides.append(np.concatenate([albedo * irradiance[:, None], irradiance[:, None], sign * normals], axis=1))
        lighting = _Lighting(
            up_table=R_table_world @ np.array([0.0, 0.0, 1.0]),
            highlight_lights=[(d.astype(np.float32), np.float32(i)) for d, i in lights if i >= _HIGHLIGHT_MIN_LIGHT],
            vertex_shading=np.ascontiguousarray(np.concatenate(sides, axis=0), dtype=np.float32),
        )
        return lighting

    def _shade(
        self,
        origin: np.ndarray,
        directions: np.ndarray,
        hits: RayHits,
        lighting: _Lighting,
        allow_see_through: bool = True,
        backdrop: np.ndarray | None = None,
    ) -> np.ndarray:
        """(N, 3) float32 BGR radiance along each ray (the backdrop, or `backdrop` (N, 3) if given, where it missed)."""
        color = self._backdrop(directions, lighting.up_table) if backdrop is None else backdrop.copy()
        hit = np.nonzero(hits.hit)[0]
        if len(hit) == 0:
            return color
        triangle = hits.triangle[hit]
        bary = hits.barycentric[hit]
        corners = self.mesh.faces[triangle]
        weights = np.stack([1 - bary[:, 0] - bary[:, 1], bary[:, 0], bary[:, 1]], axis=1)
        surface = self.surface_of_face[triangle]
        view = -directions[hit]
        front = np.einsum("ij,ij->i", self.face_normals[triangle], view) >= 0  # two-sided: open shapes show inside
        # One gather from the (2V, 7) table: the front rows for faces seen from outside, the back rows otherwise.
        rows = corners + (~front * len(self.vertex_normals)).astype(corners.dtype)[:, None]
        shading = _interpolate(lighting.vertex_shading, rows, weights)  # (N, 7): albedo * E, E, normal to the viewer
        shaded = np.ascontiguousarray(shading[:, 0:3])
        for index, texture in enumerate(self.textures):
            if texture is None:
                continue
            on = np.nonzero(surface == index)[0]
            if len(on):
                uv = _interpolate(self.uv, corners[on], weights[on])
                shaded[on] = _sample_bilinear(texture, uv) * shading[on, 3:4]
        diffuse_only = shaded.copy() if allow_see_through and self.has_see_through else None

        specular = self.specular[surface]
        glossy = specular > 0
        if glossy.any():
            # Most pixels of a person are glossy (skin): compute highlights for all hits rather than gather a subset.
            every = glossy.mean() > 0.5
            pick = slice(None) if every else np.nonzero(glossy)[0]
            normal = _unit_rows(shading[pick, 4:7])
            strength = specular[pick]
            shininess = self.shininess[surface[pick]]
            highlight = np.zeros(len(normal), dtype=np.float32)
            for direction, intensity in lighting.highlight_lights:
                half = _unit_rows(view[pick] + direction[None, :])
                n_dot_h = np.clip(np.einsum("ij,ij->i", normal, half), 0.0, 1.0)
                lit = (normal @ direction) > 0
                highlight += np.where(lit, intensity * strength * n_dot_h**shininess, np.float32(0.0))
            shaded[pick] += highlight[:, None]

        if diffuse_only is not None:
            see_through = np.nonzero(self.opacity[surface] < 1.0)[0]
            if len(see_through):
                rows = hit[see_through]
                points = (origin + directions[rows] * (hits.distance[rows, None] + _CONTINUE_EPS_M)).astype(np.float32)
                behind_hits = self.caster.cast(points, directions[rows], unit=True)
                behind = self._shade(points, directions[rows], behind_hits, lighting, False)
                a = self.opacity[surface[see_through], None]
                highlight_part = shaded[see_through] - diffuse_only[see_through]
                shaded[see_through] = a * diffuse_only[see_through] + (1 - a) * behind + highlight_part
        color[hit] = shaded
        return color


@dataclass(eq=False)
class _Lighting:
    up_table: np.ndarray  # (3,) the world's up in the table frame
    highlight_lights: list  # [(direction (3,) float32 in the table frame, intensity)] that make highlights
    vertex_shading: np.ndarray  # (2V, 7) float32: rows [0, V) front, [V, 2V) back: albedo * E (3), E, signed normal


def _pairwise(values: np.ndarray, axis: int, combine: np.ufunc) -> np.ndarray:
    """combine(values[i], values[i + 1]) along `axis` (the shape np.diff gives)."""
    if axis == 0:
        return combine(values[:-1], values[1:])
    return combine(values[:, :-1], values[:, 1:])


def _unit(vector: np.ndarray) -> np.ndarray:
    return vector / np.linalg.norm(vector)


def _unit_rows(vectors: np.ndarray) -> np.ndarray:
    length = np.sqrt(np.einsum("ij,ij->i", vectors, vectors))
    return vectors / np.maximum(length, np.float32(1e-12))[:, None]


def _interpolate(values: np.ndarray, corners: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(N, C) barycentric blend of per-vertex `values` (V, C) at faces with `corners` (N, 3), `weights` (N, 3)."""
    out = np.take(values, np.ascontiguousarray(corners[:, 0]), axis=0)
    out *= weights[:, 0:1]
    for k in (1, 2):
        part = np.take(values, np.ascontiguousarray(corners[:, k]), axis=0)
        part *= weights[:, k : k + 1]
        out += part
    return out


def _sample_bilinear(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N, 3) bilinear samples of `texture` (H, W, 3) float32 at uv (N, 2) in [0, 1] (texel centres at
    (i + 0.5) / size), edges clamped. Done by OpenCV's remap (1/32-texel interpolation steps), which measured 10x
    faster than NumPy gathers on board textures."""
    h, w = texture.shape[:2]
    n = len(uv)
    columns = 1024  # remap wants a 2D map under 32767 on a side
    rows = max(1, -(-n // columns))
    maps = np.zeros((2, rows * columns), dtype=np.float32)
    maps[0, :n] = uv[:, 0] * w - 0.5
    maps[1, :n] = uv[:, 1] * h - 0.5
    sampled = cv2.remap(
        texture,
        maps[0].reshape(rows, columns),
        maps[1].reshape(rows, columns),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return sampled.reshape(-1, texture.shape[2])[:n]
