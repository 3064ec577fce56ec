"""Ray casting of triangle meshes (Embree through `embreex`), and rendering a mesh's geometry through a camera model.

Embree queries on one scene are thread-safe and `embreex` releases the GIL, so callers may cast from several threads.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh as _EmbreeMesh

from rig.geometry.camera import CameraModel
from rig.geometry.mesh import TriangleMesh
from rig.geometry.transforms import Transform


@dataclass(eq=False)
class RayHits:
    """Closest hits of N rays.

    distance: (N,) float32 metres along the (unit) direction; inf where the ray missed.
    triangle: (N,) int32 face index; -1 where the ray missed.
    barycentric: (N, 2) float32 weights (u, v) of the face's vertices 1 and 2 (vertex 0 has 1 - u - v).
    normal: (N, 3) float32 unit geometric normals in the mesh frame, facing the side of the face's CCW winding.

    Embree works in single precision: distances are good to about 1e-7 of the scene's size.
    """

    distance: np.ndarray
    triangle: np.ndarray
    barycentric: np.ndarray
    face_normals: np.ndarray  # (F, 3) of the mesh the rays were cast against

    @property
    def hit(self) -> np.ndarray:
        """(N,) bool."""
        return self.triangle >= 0

    @property
    def normal(self) -> np.ndarray:
        """(N, 3) float32 unit geometric normals (mesh frame, CCW side); zero where the ray missed."""
        normal = np.zeros((len(self.triangle), 3), dtype=np.float32)
        hit = self.hit
        normal[hit] = self.face_normals[self.triangle[hit]]
        return normal


@dataclass(eq=False)
class GeometryImage:
    """A mesh's geometry seen through a camera, per pixel (H, W).

    depth: (H, W) float32 metres along the optical axis (z in the camera frame), 0 where no surface.
    normal: (H, W, 3) float32 unit geometric normals in the camera frame, 0 where no surface.
    triangle: (H, W) int32 face index, -1 where no surface.
    barycentric: (H, W, 2) float32 (u, v) weights of the face's vertices 1 and 2.
    distance: (H, W) float32 metres along the pixel's ray, inf where no surface.
    """

    depth: np.ndarray
    normal: np.ndarray
    triangle: np.ndarray
    barycentric: np.ndarray
    distance: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool: pixels that see the mesh."""
        return self.triangle >= 0


class RayCaster:
    """Closest-hit queries against one triangle mesh (its frame is the frame of the rays)."""

    def __init__(self, mesh: TriangleMesh):
        self.mesh = mesh
        self._scene = rtcore_scene.EmbreeScene()
        if len(mesh.faces):
            _EmbreeMesh(self._scene, mesh.triangles.astype(np.float32))

    def cast(self, origins: np.ndarray, directions: np.ndarray, unit: bool = False) -> RayHits:
        """Cast rays. origins: (N, 3) or (3,) metres; directions: (N, 3), normalised here unless `unit` says they
        already are."""
        directions = np.asarray(directions).reshape(-1, 3)
        if not unit:
            directions = directions / np.linalg.norm(directions, axis=1, keepdims=True)
        origins = np.broadcast_to(np.asarray(origins, dtype=np.float32), directions.shape)
        n = len(directions)
        if n == 0 or len(self.mesh.faces) == 0:
            return RayHits(
                np.full(n, np.inf, np.float32),
                np.full(n, -1, np.int32),
                np.zeros((n, 2), np.float32),
                self.mesh.face_normals,
            )
        result = self._scene.run(
            np.ascontiguousarray(origins, dtype=np.float32),
            np.ascontiguousarray(directions, dtype=np.float32),
            output=1,
        )
        triangle = result["primID"].astype(np.int32)
        hit = triangle >= 0
        distance = np.where(hit, result["tfar"], np.float32(np.inf))
        barycentric = np.stack([result["u"], result["v"]], axis=1)
        # Normals come from the mesh (not Embree's Ng) so the orientation convention is ours and exact.
        return RayHits(distance, triangle, barycentric, self.mesh.face_normals)

    def render(self, camera: CameraModel, T_cam_mesh: Transform) -> GeometryImage:
        """Cast one ray through every pixel centre of `camera` (distortion included).

        T_cam_mesh maps mesh-frame points into the camera frame.
        """
        rays_cam = camera.pixel_rays().reshape(-1, 3)
        T_mesh_cam = T_cam_mesh.inverse()
        hits = self.cast(T_mesh_cam.t, T_mesh_cam.rotate(rays_cam).astype(np.float32), unit=True)
        h, w = camera.height, camera.width
        depth = np.where(hits.hit, hits.distance * rays_cam[:, 2], 0.0)
        normal_cam = T_cam_mesh.rotate(hits.normal) * hits.hit[:, None]
        return GeometryImage(
            depth=depth.reshape(h, w).astype(np.float32),
            normal=normal_cam.reshape(h, w, 3).astype(np.float32),
            triangle=hits.triangle.reshape(h, w),
            barycentric=hits.barycentric.reshape(h, w, 2).astype(np.float32),
            distance=hits.distance.reshape(h, w).astype(np.float32),
        )


def interpolate_vertex_attribute(
    mesh: TriangleMesh, values: np.ndarray, triangle: np.ndarray, barycentric: np.ndarray
) -> np.ndarray:
    """Barycentric interpolation of a per-vertex attribute at ray hits.

    values: (V, C) per-vertex; triangle: (N,) face ids (>= 0); barycentric: (N, 2). Returns (N, C) float64.
    """
    corners = mesh.faces[triangle]
    u = barycentric[:, 0:1].astype(np.float64)
    v = barycentric[:, 1:2].astype(np.float64)
    return (1 - u - v) * values[corners[:, 0]] + u * values[corners[:, 1]] + v * values[corners[:, 2]]
