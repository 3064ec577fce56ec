"""Oriented normals and screened Poisson surface reconstruction of a morph stage's points (seed 001, section 4.3), the
steps 4-5 of `pipeline.reconstruct.reconstruct`:

4. normals (`point_normals`): pymeshlab `compute_normal_for_point_clouds` (k, smoothiter), oriented towards the
   cameras that saw each point when the viewpoints are known (`orient_normals`). A point seen from both sides of the
   surface (an open shell: looking into the chair's open bottom shows the inside of the same thin walls seen from
   outside) becomes two points offset by `two_sided_offset_cells` Poisson cells to either side with opposite normals
   (`two_sided_samples`), so Poisson closes the shell into a thin solid instead of cancelling it. Without viewpoints
   MeshLab's own (spanning-tree) orientation is used, flipped as a whole if it points inwards on average;
5. `generate_surface_reconstruction_screened_poisson` at `poisson_depth` (`screened_poisson`); its per-vertex scalar
   is the sampling density.
"""

from __future__ import annotations

import numpy as np

from pipeline.mesh_metrics import is_closed
from pipeline.reconstruct_settings import ReconstructSettings


def point_normals(points: np.ndarray, settings: ReconstructSettings) -> np.ndarray:
    """(N, 3) unit normals, unoriented: MeshLab's `compute_normal_for_point_clouds` (plane fit over k neighbours,
    smoothed `normal_smooth_iterations` times)."""
    import pymeshlab

    meshes = pymeshlab.MeshSet()
    meshes.add_mesh(pymeshlab.Mesh(vertex_matrix=points))
    meshes.compute_normal_for_point_clouds(
        k=settings.normal_neighbours, smoothiter=settings.normal_smooth_iterations, flipflag=False
    )
    return meshes.current_mesh().vertex_normal_matrix()


def orient_normals(
    points: np.ndarray,
    normals: np.ndarray,
    directions: np.ndarray | None,
    voxel: np.ndarray,
    settings: ReconstructSettings,
) -> tuple[np.ndarray, np.ndarray]:
    """Normals flipped towards the side the cameras saw each point from, and (N,) bool two-sided points: seen from
    both sides of the surface (an open shell such as a chair seen into its open bottom), each side weighing at
    least `two_sided_ratio` of the other (weights |cos| of the viewing angle, so grazing views count little).
    Without viewing directions: MeshLab's orientation, flipped as a whole if it points inwards on average; nothing
    two-sided."""
    if directions is None:  # MeshLab's own orientation is consistent (spanning-tree propagation); fix its sign
        outward = np.einsum("ij,ij->i", normals, points - points.mean(axis=0)).mean() >= 0
        return normals if outward else -normals, np.zeros(len(points), bool)
    cosine = np.einsum("ij,ij->i", directions, normals[voxel])
    front = np.bincount(voxel, np.clip(cosine, 0, None), len(points))
    back = np.bincount(voxel, np.clip(-cosine, 0, None), len(points))
    sign = np.where(front >= back, 1.0, -1.0)
    strong, weak = np.maximum(front, back), np.minimum(front, back)
    two_sided = (strong > 0) & (weak >= settings.two_sided_ratio * strong)
    return normals * sign[:, None], two_sided


def screened_poisson(
    points: np.ndarray, normals: np.ndarray, settings: ReconstructSettings
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Screened Poisson through oriented points: vertices (V, 3), faces (F, 3), density (V,) (MeshLab's vertex
    scalar; inf when absent) and the box scale used. Poisson's surface is closed unless it leaves its box (a cube
    `scale` times the points' extent), which an unconstrained cap over a large unseen region can: then it is solved
    again in a box 1.5 times larger (twice at most; not when trimming faces, which opens such caps anyway)."""
    import pymeshlab

    scale = settings.poisson_scale
    for attempt in range(3):
        meshes = pymeshlab.MeshSet()
        meshes.add_mesh(pymeshlab.Mesh(vertex_matrix=points, v_normals_matrix=normals))
        meshes.generate_surface_reconstruction_screened_poisson(
            depth=settings.poisson_depth,
            scale=scale,
            samplespernode=settings.poisson_samples_per_node,
            pointweight=settings.poisson_point_weight,
            iters=settings.poisson_iterations,
            preclean=False,
            threads=settings.poisson_threads,
        )
        surface = meshes.current_mesh()
        vertices, faces = surface.vertex_matrix(), surface.face_matrix()
        if attempt == 2 or len(faces) == 0 or settings.trim == "faces" or is_closed(faces):
            break
        scale *= 1.5
    density = surface.vertex_scalar_array() if surface.has_vertex_scalar() else np.full(len(vertices), np.inf)
    return vertices, faces, density, scale


def poisson_cell(points: np.ndarray, scale: float, depth: int) -> float:
    """The finest octree cell of screened Poisson: the points' largest extent times the box scale over 2^depth."""
    return float(np.ptp(points, axis=0).max()) * scale / 2**depth


def two_sided_samples(
    points: np.ndarray, normals: np.ndarray, two_sided: np.ndarray, settings: ReconstructSettings
) -> tuple[np.ndarray, np.ndarray]:
    """Poisson's samples (M, 3) and normals (M, 3): `points` (N, 3) with their oriented `normals`, each `two_sided`
    (N,) bool point moved `two_sided_offset_cells` Poisson cells along its normal and a copy moved as far the other
    way with the opposite normal (appended after the N points)."""
    if not two_sided.any():
        return points, normals
    cell = poisson_cell(points, settings.poisson_scale, settings.poisson_depth)
    shift = settings.two_sided_offset_cells * cell * normals[two_sided]
    samples = np.concatenate([points, points[two_sided] - shift])
    sample_normals = np.concatenate([normals, -normals[two_sided]])
    samples[: len(points)][two_sided] += shift
    return samples, sample_normals
