"""Geometry: camera models, frame-named transforms, triangle meshes and ray casting through a camera model."""

from rig.geometry.camera import CameraModel, intrinsics_from_fov
from rig.geometry.mesh import TriangleMesh
from rig.geometry.raycast import GeometryImage, RayCaster, RayHits, interpolate_vertex_attribute
from rig.geometry.transforms import Transform, look_at, rotation_about_axis

__all__ = [
    "CameraModel",
    "GeometryImage",
    "RayCaster",
    "RayHits",
    "Transform",
    "TriangleMesh",
    "interpolate_vertex_attribute",
    "intrinsics_from_fov",
    "look_at",
    "rotation_about_axis",
]
