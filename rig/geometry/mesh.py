"""Triangle meshes: a plain array container plus the few derived quantities every user needs."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True, eq=False)
class TriangleMesh:
    """A triangle mesh in some named frame (the owner says which).

    vertices: (V, 3) float64, metres.
    faces: (F, 3) int32, counter-clockwise seen from outside (outward normals).
    vertex_colors: optional (V, 3) float32 in [0, 1], BGR order (the image convention).
    uv: optional (V, 2) float32 texture coordinates in [0, 1]; u along the texture's columns, v along its rows
        (v = 0 is the texture's first row).
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray | None = None
    uv: np.ndarray | None = None
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        vertices = np.ascontiguousarray(self.vertices, dtype=np.float64)
        faces = np.ascontiguousarray(self.faces, dtype=np.int32)
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise ValueError(f"vertices must be (V, 3), got {vertices.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"faces must be (F, 3), got {faces.shape}")
        if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
            raise ValueError("faces index vertices that do not exist")
        object.__setattr__(self, "vertices", vertices)
        object.__setattr__(self, "faces", faces)
        for name, width in (("vertex_colors", 3), ("uv", 2)):
            value = getattr(self, name)
            if value is not None:
                value = np.ascontiguousarray(value, dtype=np.float32)
                if value.shape != (len(vertices), width):
                    raise ValueError(f"{name} must be ({len(vertices)}, {width}), got {value.shape}")
                object.__setattr__(self, name, value)

    @property
    def triangles(self) -> np.ndarray:
        """(F, 3, 3) float64: the corner positions of every face."""
        return self.vertices[self.faces]

    @property
    def face_normals(self) -> np.ndarray:
        """(F, 3) float64 unit normals (zero for degenerate faces)."""
        if "face_normals" not in self._cache:
            tri = self.triangles
            normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            length = np.linalg.norm(normals, axis=1, keepdims=True)
            self._cache["face_normals"] = np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)
        return self._cache["face_normals"]

    @property
    def vertex_normals(self) -> np.ndarray:
        """(V, 3) float64 unit normals: area-weighted average of the adjacent face normals."""
        if "vertex_normals" not in self._cache:
            tri = self.triangles
            weighted = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2 * area
            corners = self.faces.ravel()
            normals = np.stack(
                [np.bincount(corners, np.repeat(weighted[:, axis], 3), len(self.vertices)) for axis in range(3)],
                axis=1,
            )
            length = np.linalg.norm(normals, axis=1, keepdims=True)
            self._cache["vertex_normals"] = np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)
        return self._cache["vertex_normals"]

    def transformed(self, R: np.ndarray, t: np.ndarray) -> TriangleMesh:
        """The same mesh with vertices mapped x' = R @ x + t. R: (3, 3), t: (3,), metres."""
        return TriangleMesh(self.vertices @ np.asarray(R).T + np.asarray(t), self.faces, self.vertex_colors, self.uv)

    @staticmethod
    def concatenate(meshes: list[TriangleMesh]) -> TriangleMesh:
        """One mesh holding all faces of `meshes` in order (colours/uv kept only when every mesh has them)."""
        if not meshes:
            return TriangleMesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int32))
        offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
        vertices = np.concatenate([m.vertices for m in meshes])
        faces = np.concatenate([m.faces + o for m, o in zip(meshes, offsets, strict=True)])
        colors = (
            np.concatenate([m.vertex_colors for m in meshes])
            if all(m.vertex_colors is not None for m in meshes)
            else None
        )
        uv = np.concatenate([m.uv for m in meshes]) if all(m.uv is not None for m in meshes) else None
        return TriangleMesh(vertices, faces, colors, uv)

    def bounds(self) -> np.ndarray:
        """(2, 3) float64: the minimum and maximum corner of the axis-aligned bounding box."""
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])
