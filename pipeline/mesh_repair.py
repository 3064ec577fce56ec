"""Repair of a morph stage's Poisson mesh (seed 001, section 4.3), the steps 6-7 of `pipeline.reconstruct.reconstruct`:

6. trimming (`trim`): "components" drops connected components that are tiny or lie entirely below the density
   threshold (spurious shells; keeps the surface closed, so an open-bottom object comes out watertight as in the
   paper's section 5.1), "faces" also drops every face whose corners are all below it (opens the surface where there
   was no data, as PoissonRecon's SurfaceTrimmer), "none";
7. closing (`close_handles`, `close_radius_cells`, on in `ReconstructSettings.for_morph`): tunnels and perforations
   thinner than about twice that many Poisson cells are filled by a morphological closing of the solid.

Both drop faces and renumber the vertices that are left (`compact`).
"""

from __future__ import annotations

import time

import numpy as np
from scipy.spatial import cKDTree

from pipeline import mesh_metrics
from pipeline.reconstruct_settings import ReconstructSettings
from rig.geometry.mesh import TriangleMesh


def close_handles(
    vertices: np.ndarray, faces: np.ndarray, cell: float, settings: ReconstructSettings, stats: dict
) -> tuple[np.ndarray, np.ndarray]:
    """A morphological closing of the solid a closed mesh bounds, by `close_radius_cells` Poisson cells: tunnels and
    perforations thinner than about twice that are filled. Where two surfaces of a morph stage come closer than a
    Poisson cell or two (the front and back of the membrane across a torus's opening while it thins, the two sides
    of a chair's thin walls), the indicator function dips below its iso-value in scattered places and the mesh gets
    handles that are noise at this resolution.

    The solid is sampled on a grid of `cell`, the Poisson cell (skipped, with stats close_skipped, when that takes
    more than `_CLOSE_GRID_CELLS` cells along the longest side, as Poisson depth 10 on a gnome-sized stage does:
    re-extracted on a coarser grid the whole surface would lose its detail): inside or outside by the parity of the
    mesh's crossings along grid rows, and the distance to dense surface samples in a band about the surface; closed
    by a digital ball (dilation, then erosion). Where the closing added no voxel the Poisson mesh is kept as it is,
    else the surface is extracted again by marching cubes (the original signed distance wherever the closing left
    the solid as it was, so the unchanged surface moves by a fraction of a cell) and components smaller than
    `min_component_fraction` of the largest are dropped. Stats: close_s, closed_voxels, close_cell,
    genus_before_close."""
    from scipy import ndimage
    from skimage.measure import marching_cubes

    began = time.perf_counter()
    radius = settings.close_radius_cells
    extent = float(np.ptp(vertices, axis=0).max())
    if extent / cell > _CLOSE_GRID_CELLS:  # a coarser grid would lose the Poisson mesh's detail everywhere
        stats["close_skipped"] = f"{extent / cell:.0f} Poisson cells along the longest side (> {_CLOSE_GRID_CELLS})"
        return vertices, faces
    if not mesh_metrics.is_closed(faces):
        stats["close_skipped"] = "the mesh is not closed"
        return vertices, faces
    pad = int(np.ceil(radius)) + 3
    origin = vertices.min(axis=0) - pad * cell
    shape = tuple(np.ceil((vertices.max(axis=0) - origin) / cell).astype(int) + pad + 1)
    triangles = vertices[faces]
    inside = _inside_voxels(triangles, origin, cell, shape)
    reach = int(np.floor(radius))
    offsets = np.indices((2 * reach + 1,) * 3) - reach
    ball = (offsets**2).sum(axis=0) <= radius * radius  # the digital ball of the radius
    closed = ndimage.binary_erosion(ndimage.binary_dilation(inside, ball), ball)
    added = closed & ~inside
    stats.update(close_cell=cell, closed_voxels=int(added.sum()))
    if added.any():
        stats["genus_before_close"] = mesh_metrics.topology(TriangleMesh(vertices, faces))["genus"]
        # samples every ~0.3 cells: a barycentric lattice of each face
        edge = float(np.median(np.linalg.norm(triangles[:, 1] - triangles[:, 0], axis=1)))
        steps = int(np.clip(np.ceil(edge / (0.3 * cell)), 1, 4))
        weights = np.array([(i, j, steps - i - j) for i in range(steps + 1) for j in range(steps + 1 - i)]) / steps
        samples = np.einsum("wk,fkd->fwd", weights, triangles).reshape(-1, 3)
        index = np.floor((samples - origin) / cell).astype(np.intp)
        shell = np.zeros(shape, bool)
        shell[index[:, 0], index[:, 1], index[:, 2]] = True
        # signed distance (cells, > 0 inside): to the nearest surface sample in a band about the surface, ±3 beyond
        field = np.where(inside, np.float32(3.0), np.float32(-3.0))
        at = np.argwhere(ndimage.binary_dilation(shell, iterations=2))
        distance, _ = cKDTree(samples).query(origin + (at + 0.5) * cell)
        field[tuple(at.T)] = np.where(inside[tuple(at.T)], distance, -distance) / cell
        field[added] = 0.5
        surface, triangles_out, _, _ = marching_cubes(field, 0.0)
        faces_out = triangles_out[:, ::-1].astype(np.int32)  # outward, as the Poisson mesh's faces
        vertices_out = origin + (surface + 0.5) * cell
        corners = vertices_out[faces_out]
        cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        if np.einsum("ij,ij->", corners[:, 0], cross) < 0:
            faces_out = faces_out[:, ::-1].copy()
        # specks the re-extraction may leave (isolated voxels): dropped as `trim` drops tiny components
        labels = mesh_metrics.face_components(faces_out, len(vertices_out))
        sizes = np.bincount(labels)
        vertices, faces = compact(
            vertices_out, faces_out, sizes[labels] >= settings.min_component_fraction * sizes.max()
        )
    stats["close_s"] = round(time.perf_counter() - began, 3)
    return vertices, faces


_CLOSE_GRID_CELLS = 320


def _inside_voxels(triangles: np.ndarray, origin: np.ndarray, cell: float, shape: tuple[int, int, int]) -> np.ndarray:
    """(shape) bool: the voxel centres inside a closed triangle mesh (T, 3, 3), by the parity of its crossings with
    lines along x through every (y, z) row of centres (each crossing toggles the voxels beyond it)."""
    toggles = np.zeros(shape, np.int8)
    grid = (triangles - origin) / cell - 0.5  # voxel-centre units: centre (i, j, k) at (i, j, k)
    # rays at irrational-ish offsets from the centres would move the centres; instead the triangles move by a tiny
    # amount so that no row passes exactly through a vertex or an edge
    grid[..., 1:] += np.array([1.1e-6, 1.7e-6])
    a, b, c = grid[:, 0], grid[:, 1], grid[:, 2]
    low = np.ceil(np.minimum(np.minimum(a[:, 1:], b[:, 1:]), c[:, 1:])).astype(np.intp)
    high = np.floor(np.maximum(np.maximum(a[:, 1:], b[:, 1:]), c[:, 1:])).astype(np.intp)
    span = high - low
    for dy in range(int(span[:, 0].max(initial=-1)) + 1):
        for dz in range(int(span[:, 1].max(initial=-1)) + 1):
            pick = np.flatnonzero((span[:, 0] >= dy) & (span[:, 1] >= dz))
            y, z = low[pick, 0] + dy, low[pick, 1] + dz
            pa, pb, pc = a[pick], b[pick], c[pick]
            # barycentric coordinates of (y, z) in the triangle's yz projection
            det = (pb[:, 1] - pa[:, 1]) * (pc[:, 2] - pa[:, 2]) - (pc[:, 1] - pa[:, 1]) * (pb[:, 2] - pa[:, 2])
            with np.errstate(divide="ignore", invalid="ignore"):
                u = ((y - pa[:, 1]) * (pc[:, 2] - pa[:, 2]) - (pc[:, 1] - pa[:, 1]) * (z - pa[:, 2])) / det
                v = ((pb[:, 1] - pa[:, 1]) * (z - pa[:, 2]) - (y - pa[:, 1]) * (pb[:, 2] - pa[:, 2])) / det
            hit = (det != 0) & (u >= 0) & (v >= 0) & (u + v <= 1)
            x = pa[hit, 0] + u[hit] * (pb[hit, 0] - pa[hit, 0]) + v[hit] * (pc[hit, 0] - pa[hit, 0])
            start = np.clip(np.ceil(x).astype(np.intp), 0, shape[0] - 1)
            np.add.at(toggles, (start, y[hit], z[hit]), 1)
    return (np.cumsum(toggles, axis=0, dtype=np.int16) & 1).astype(bool)


def trim(
    vertices: np.ndarray, faces: np.ndarray, density: np.ndarray, settings: ReconstructSettings
) -> tuple[np.ndarray, np.ndarray, int]:
    """Drop low-density faces / components per `settings.trim`; returns compacted vertices, faces and the count."""
    if settings.trim == "none" or len(faces) == 0:
        return vertices, faces, 0
    threshold = float(np.median(density)) - settings.trim_density_drop
    low = density < threshold
    keep = np.ones(len(faces), bool)
    if settings.trim == "faces":
        keep &= ~low[faces].all(axis=1)
    labels = mesh_metrics.face_components(faces, len(vertices))
    sizes = np.bincount(labels[keep], minlength=labels.max() + 1)
    dense = np.zeros(labels.max() + 1, bool)
    np.logical_or.at(dense, labels, ~low[faces].all(axis=1))
    component_ok = (sizes >= settings.min_component_fraction * sizes.max()) & dense
    keep &= component_ok[labels]
    return (*compact(vertices, faces, keep), int((~keep).sum()))


def compact(vertices: np.ndarray, faces: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The faces `keep` (F,) bool selects and the vertices they use, renumbered."""
    used = np.zeros(len(vertices), bool)
    used[faces[keep].ravel()] = True
    remap = np.cumsum(used) - 1
    return vertices[used], remap[faces[keep]].astype(np.int32)
