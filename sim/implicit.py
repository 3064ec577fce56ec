"""Implicit surfaces for the sim: signed distance primitives, smooth blends, and a closed triangle mesh of a level set.

A field is a function `f(points: (N, 3) float64 metres) -> (N,) float64`, negative inside, about a distance in metres
near the surface (the primitives are exact or close to it, so a blend radius is a length). `mesh_level_set` meshes
the zero set by marching cubes (scikit-image), evaluating the field exactly only near the surface.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from rig.geometry.mesh import TriangleMesh

Field = Callable[[np.ndarray], np.ndarray]
_COARSE = 4  # the coarse grid's spacing, in fine voxels


def ellipsoid(points: np.ndarray, centre: np.ndarray, axes: np.ndarray, R: np.ndarray | None = None) -> np.ndarray:
    """(N,) approximate signed distance to an ellipsoid with semi-axes `axes` (3,) about `centre` (3,), its axes
    the columns of `R` (3, 3) (identity by default): the first-order distance (|q| - 1) |q| / |grad q|."""
    local = points - centre
    if R is not None:
        local = local @ R
    q = local / axes
    k0 = np.sqrt(np.einsum("ij,ij->i", q, q))
    k1 = np.sqrt(np.einsum("ij,ij->i", q / axes, q / axes))
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)


def superellipsoid(points: np.ndarray, centre: np.ndarray, axes: np.ndarray, exponent: float) -> np.ndarray:
    """(N,) approximate signed distance to the superellipsoid |x/a|^p + |y/b|^p + |z/c|^p = 1 (p = `exponent`;
    2 is an ellipsoid, larger is boxier), scaled by its smallest semi-axis so that it is about metres near it."""
    q = np.abs((points - centre) / axes)
    norm = (q**exponent).sum(axis=1) ** (1.0 / exponent)
    return (norm - 1.0) * float(np.min(axes))


def capsule(points: np.ndarray, a: np.ndarray, b: np.ndarray, radius_a: float, radius_b: float) -> np.ndarray:
    """(N,) signed distance (exact for equal radii) to the segment a-b (3,) thickened by a radius that runs
    linearly from `radius_a` to `radius_b`."""
    ab = b - a
    t = np.clip((points - a) @ ab / float(ab @ ab), 0.0, 1.0)
    nearest = a + t[:, None] * ab
    return np.linalg.norm(points - nearest, axis=1) - (radius_a + (radius_b - radius_a) * t)


def torus_z(points: np.ndarray, centre: np.ndarray, major: float, minor: float) -> np.ndarray:
    """(N,) exact signed distance to a torus about `centre` (3,) whose ring lies in the plane z = centre z."""
    local = points - centre
    ring = np.hypot(local[:, 0], local[:, 1]) - major
    return np.hypot(ring, local[:, 2]) - minor


def smooth_union(a: np.ndarray, b: np.ndarray, radius: float) -> np.ndarray:
    """(N,) polynomial smooth minimum of two fields: their union, blended over about `radius` metres."""
    h = np.clip(0.5 + 0.5 * (b - a) / radius, 0.0, 1.0)
    return b + (a - b) * h - radius * h * (1.0 - h)


def smooth_subtract(a: np.ndarray, b: np.ndarray, radius: float) -> np.ndarray:
    """(N,) field `a` with field `b`'s inside carved out, the edge rounded over about `radius` metres."""
    return -smooth_union(-a, b, radius)


def smooth_intersect(a: np.ndarray, b: np.ndarray, radius: float) -> np.ndarray:
    """(N,) the intersection of two fields, the edge rounded over about `radius` metres."""
    return -smooth_union(-a, -b, radius)


def mesh_level_set(field: Field, lo: np.ndarray, hi: np.ndarray, voxel: float) -> TriangleMesh:
    """The zero set of `field` inside the box `lo`..`hi` (3,) metres as a closed mesh (faces counter-clockwise seen
    from outside, where the field is positive), marching cubes on a grid of `voxel` metres. The field must be
    positive on the box's faces. It is evaluated on a grid `_COARSE` times coarser first, then exactly only on the
    fine nodes near the surface (elsewhere the nearest coarse value, whose sign is right there)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    shape = np.ceil((hi - lo) / voxel).astype(int) + 1
    shape = ((shape + _COARSE - 2) // _COARSE) * _COARSE + 1  # coarse nodes land on fine nodes
    coarse_shape = (shape - 1) // _COARSE + 1
    coarse_axes = [lo[i] + voxel * _COARSE * np.arange(coarse_shape[i]) for i in range(3)]
    coarse = field(_grid_points(coarse_axes)).reshape(coarse_shape)
    # Each fine node takes its nearest coarse node's value, half a coarse diagonal away at most. A node whose cube
    # the surface crosses is within a fine diagonal of it; with a field that is at most twice a distance, such a
    # node's coarse value is under the threshold, so every node near the surface is evaluated exactly (and every
    # other one has the right sign, which is all marching cubes needs of it).
    threshold = 2.0 * np.sqrt(3.0) * (1.0 + _COARSE / 2.0) * voxel
    nearest = [np.minimum((np.arange(shape[i]) + _COARSE // 2) // _COARSE, coarse_shape[i] - 1) for i in range(3)]
    values = coarse[np.ix_(*nearest)]
    near = np.abs(values) < threshold
    index = np.nonzero(near)
    fine_axes = [lo[i] + voxel * np.arange(shape[i]) for i in range(3)]
    points = np.stack([fine_axes[i][index[i]] for i in range(3)], axis=1)
    values[index] = field(points)
    if (values[[0, -1]] <= 0).any() or (values[:, [0, -1]] <= 0).any() or (values[:, :, [0, -1]] <= 0).any():
        raise ValueError("mesh_level_set: the surface reaches the box's faces; enlarge the box")
    from skimage.measure import marching_cubes

    vertices, faces, _, _ = marching_cubes(
        values.astype(np.float32), 0.0, spacing=(voxel, voxel, voxel), allow_degenerate=False
    )
    vertices = vertices.astype(np.float64) + lo
    faces = faces.astype(np.int64)
    mesh = TriangleMesh(vertices, faces)
    if _signed_volume(mesh) < 0:
        mesh = TriangleMesh(vertices, faces[:, ::-1])
    return mesh


def _grid_points(axes: list[np.ndarray]) -> np.ndarray:
    x, y, z = np.meshgrid(*axes, indexing="ij")
    return np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)


def _signed_volume(mesh: TriangleMesh) -> float:
    tri = mesh.triangles
    return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)
