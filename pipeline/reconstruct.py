"""Reconstruction of a morph stage's geometry (seed 001, section 4.3): the depth images of every view unprojected into
one point cloud, filtered and smoothed, normals from MeshLab's point-cloud filter, screened Poisson surface
reconstruction (pymeshlab), low-density parts trimmed and the points' colours carried to the mesh.

`reconstruct_views` runs one stage: the views' points (`pipeline.stage_points.point_cloud_views`), the cross-view
vote (`pipeline.consistency.consistent_points`), then `reconstruct`. The steps of `reconstruct` (all parameters in
`ReconstructSettings`, constant for all stages of a morph):

1. merge duplicates, 2. statistical outlier removal, 3. smoothing: `pipeline.stage_points`;
4. normals oriented towards the cameras that saw each point, points seen from both sides of a thin shell doubled,
   5. screened Poisson at `poisson_depth`: `pipeline.poisson`;
6. trimming of low-density faces or components (`trim`), 7. the morphological closing of thin tunnels
   (`close_radius_cells`): `pipeline.mesh_repair`;
8. colour: inverse-distance blend of the `colour_neighbours` nearest points.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict

import numpy as np
from scipy.spatial import cKDTree

from pipeline import mesh_metrics
from pipeline.consistency import consistent_points
from pipeline.mesh_repair import close_handles, trim
from pipeline.poisson import orient_normals, point_normals, poisson_cell, screened_poisson, two_sided_samples
from pipeline.reconstruct_settings import ReconstructSettings
from pipeline.stage_points import PointCloud, inliers, merge_duplicates, point_cloud_views, smooth
from rig.errors import ConfigError
from rig.geometry.camera import CameraModel
from rig.geometry.mesh import TriangleMesh


def reconstruct(
    points: np.ndarray,
    colours: np.ndarray,
    settings: ReconstructSettings | None = None,
    *,
    viewpoints: np.ndarray | None = None,
    footprint: np.ndarray | None = None,
) -> tuple[TriangleMesh, dict]:
    """A closed (per `settings.trim`) triangle mesh through the points, with vertex colours.

    points: (N, 3) float64; colours: (N, 3) uint8 BGR; viewpoints: optional (N, 3) the centre of the camera that saw
    each point (orients the normals and finds surfaces seen from both sides; without it MeshLab's propagated
    orientation is used, which fails on open shells seen from both sides such as the chair); footprint: optional
    (N,) pixel size on the surface (the default voxel size; without it half a Poisson cell). Returns the mesh
    (vertex_colors BGR in [0, 1]) and stats: points_in, points (into Poisson), two_sided, voxel_size, merged_away,
    outliers, normals_s, poisson_s, poisson_scale, total_s, vertices, faces, trimmed_faces, and watertight, euler,
    genus, components (pipeline.mesh_metrics.topology).
    ConfigError when fewer than 16 points are left (nothing to reconstruct: name the stage in the caller).
    """
    settings = settings or ReconstructSettings()
    started = time.perf_counter()
    points = np.asarray(points, np.float64).reshape(-1, 3)
    colours = np.asarray(colours).reshape(-1, 3)
    if len(colours) != len(points):
        raise ConfigError(f"reconstruct: {len(points)} points but {len(colours)} colours")
    stats: dict = {"points_in": len(points), "settings": asdict(settings)}
    directions = None
    if viewpoints is not None:
        offset = np.asarray(viewpoints, np.float64).reshape(-1, 3) - points
        directions = offset / np.maximum(np.linalg.norm(offset, axis=1, keepdims=True), 1e-12)
    merged, merged_colours, voxel = merge_duplicates(points, colours.astype(np.float64), footprint, settings, stats)
    keep = inliers(merged, settings, stats)
    if keep.sum() < 16:
        raise ConfigError(
            f"reconstruct: only {int(keep.sum())} points left after filtering; the depth images are (nearly) empty"
        )
    renumber = np.cumsum(keep) - 1
    merged, merged_colours = smooth(merged[keep], settings), merged_colours[keep]
    if directions is not None:
        seen = keep[voxel]
        directions, voxel = directions[seen], renumber[voxel[seen]]

    began = time.perf_counter()
    normals = point_normals(merged, settings)
    oriented, two_sided = orient_normals(merged, normals, directions, voxel, settings)
    stats["normals_s"] = round(time.perf_counter() - began, 3)
    samples, sample_normals = two_sided_samples(merged, oriented, two_sided, settings)
    stats["points"], stats["two_sided"] = len(merged), int(two_sided.sum())

    began = time.perf_counter()
    vertices, faces, density, stats["poisson_scale"] = screened_poisson(samples, sample_normals, settings)
    stats["poisson_s"] = round(time.perf_counter() - began, 3)
    vertices, faces, trimmed = trim(vertices, faces, density, settings)
    stats["trimmed_faces"] = trimmed
    if settings.close_radius_cells > 0 and len(faces):
        cell = poisson_cell(merged, stats["poisson_scale"], settings.poisson_depth)  # the box Poisson solved in
        vertices, faces = close_handles(vertices, faces, cell, settings, stats)
    vertex_colours = _transfer_colours(vertices, merged, merged_colours, settings.colour_neighbours)
    mesh = TriangleMesh(vertices, faces, (vertex_colours / 255.0).astype(np.float32))
    topology = mesh_metrics.topology(mesh)
    stats.update({key: topology[key] for key in ("watertight", "euler", "genus", "components")})
    stats.update(vertices=len(vertices), faces=len(faces))
    stats["total_s"] = round(time.perf_counter() - started, 3)
    return mesh, stats


def reconstruct_views(
    cameras: Sequence[CameraModel],
    images: Sequence[np.ndarray],
    depths: Sequence[np.ndarray],
    masks: Sequence[np.ndarray | None] | None = None,
    settings: ReconstructSettings | None = None,
) -> tuple[TriangleMesh, dict]:
    """`point_cloud_views`, then `consistent_points` across the views, then `reconstruct` with the viewpoints and
    footprints (one call per stage); stats also carry points_raw, edge_rejected, inconsistent and point_cloud_s."""
    settings = settings or ReconstructSettings()
    began = time.perf_counter()
    cloud = point_cloud_views(cameras, images, depths, masks, settings)
    inconsistent = 0
    if settings.consistency_max_share > 0 and len(cloud.points):
        views = [
            np.where(np.asarray(m, bool), d, 0) if m is not None else d
            for m, d in zip(masks or [None] * len(depths), depths, strict=True)
        ]
        keep = consistent_points(
            cloud.points,
            cameras,
            views,
            settings.consistency_tolerance,
            settings.consistency_max_share,
            settings.consistency_silhouette,
            settings.consistency_margin_px,
        )
        inconsistent = int((~keep).sum())
        cloud = PointCloud(
            cloud.points[keep], cloud.colours[keep], cloud.viewpoints[keep], cloud.footprint[keep], cloud.stats
        )
    cloud_s = round(time.perf_counter() - began, 3)
    mesh, stats = reconstruct(
        cloud.points, cloud.colours, settings, viewpoints=cloud.viewpoints, footprint=cloud.footprint
    )
    return mesh, {**cloud.stats, "inconsistent": inconsistent, "point_cloud_s": cloud_s, **stats}


def _transfer_colours(vertices: np.ndarray, points: np.ndarray, colours: np.ndarray, k: int) -> np.ndarray:
    """(V, 3) float64 BGR 0..255: inverse-distance blend of the k nearest points' colours."""
    k = max(1, min(k, len(points)))
    distances, neighbours = cKDTree(points).query(vertices, k)
    if k == 1:
        return colours[neighbours]
    weights = 1.0 / np.maximum(distances, 1e-12)
    weights /= weights.sum(axis=1, keepdims=True)
    return np.einsum("vk,vkc->vc", weights, colours[neighbours])
