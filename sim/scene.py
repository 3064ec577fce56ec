"""What the simulated world contains: surfaces (a mesh with a material) placed on the turntable."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rig.geometry.mesh import TriangleMesh


@dataclass(frozen=True, eq=False)
class Material:
    """How a surface reflects light.

    color: (3,) BGR albedo in [0, 1], used when the mesh has neither vertex colours nor a texture.
    texture: optional (H, W, 3) float32 BGR albedo in [0, 1], sampled bilinearly at the mesh's uv.
    specular: strength of the Blinn-Phong highlight (0 = matte); the highlight is view dependent.
    shininess: Blinn-Phong exponent (larger = tighter highlight).
    opacity: 1 = opaque; below 1 the surface is see-through (glasses' lenses): the renderer blends what lies behind.
    """

    color: tuple[float, float, float] = (0.7, 0.7, 0.7)
    texture: np.ndarray | None = None
    specular: float = 0.0
    shininess: float = 32.0
    opacity: float = 1.0


@dataclass(frozen=True, eq=False)
class Surface:
    """A named mesh with its material. The mesh is in the table frame (metres, z up, -y towards the array)."""

    name: str
    mesh: TriangleMesh
    material: Material = field(default_factory=Material)


@dataclass(frozen=True, eq=False)
class Scene:
    """Everything that sits on the turntable, plus what the name says it is (for manifests and logs)."""

    name: str
    surfaces: tuple[Surface, ...]
    description: str = ""
    metadata: dict = field(default_factory=dict)  # JSON-ready facts for the ground truth (e.g. a board's pose)

    def combined_mesh(self) -> TriangleMesh:
        """All surfaces as one mesh in the table frame (for ground truth export)."""
        return TriangleMesh.concatenate([s.mesh for s in self.surfaces])
