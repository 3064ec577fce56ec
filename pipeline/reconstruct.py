"""Reconstruction of a morph stage's geometry (seed 001, section 4.3): the depth images of every view unprojected into
one point cloud, filtered and smoothed, normals from MeshLab's point-cloud filter, screened Poisson surface
reconstruction (pymeshlab), low-density parts trimmed and the points' colours carried to the mesh.

Steps of `reconstruct` (all parameters in `ReconstructSettings`, constant for all stages of a morph):

1. merge duplicates: one point per voxel of `voxel_size` (default: the median pixel footprint depth / f of the
   samples, at least half a Poisson cell), position and colour averaged (views overlap; the paper's "duplicate points");
2. statistical outlier removal: a point whose mean distance to its `outlier_neighbours` nearest points exceeds the
   mean of that figure by `outlier_std_ratio` standard deviations is dropped;
3. smoothing: each point is moved onto the least-squares plane of its `smooth_neighbours` nearest points
   (`smooth_iterations` times; a first-order moving least squares);
4. normals: pymeshlab `compute_normal_for_point_clouds` (k, smoothiter), oriented towards the cameras that saw each
   point when the viewpoints are known (`reconstruct_views`, or `viewpoints=`). A point seen from both sides of the
   surface (an open shell: looking into the chair's open bottom shows the inside of the same thin walls seen from
   outside) becomes two points offset by `two_sided_offset_cells` Poisson cells to either side with opposite
   normals, so Poisson closes the shell into a thin solid instead of cancelling it. Without viewpoints MeshLab's own
   (spanning-tree) orientation is used, flipped as a whole if it points inwards on average;
5. `generate_surface_reconstruction_screened_poisson` at `poisson_depth`; its per-vertex scalar is the sampling
   density;
6. trimming (`trim`): "components" drops connected components that are tiny or lie entirely below the density
   threshold (spurious shells; keeps the surface closed, so an open-bottom object comes out watertight as in the
   paper's section 5.1), "faces" also drops every face whose corners are all below it (opens the surface where there
   was no data, as PoissonRecon's SurfaceTrimmer), "none";
7. closing (`close_radius_cells`, on in `ReconstructSettings.for_morph`): tunnels and perforations thinner than
   about twice that many Poisson cells are filled by a morphological closing of the solid (`_close_handles`);
8. colour: inverse-distance blend of the `colour_neighbours` nearest points.

`point_cloud` does the unprojection with depth-edge rejection: a pixel is kept where its 3x3 neighbourhood's depth
range is below `edge_threshold` of its depth and it is at least `edge_erosion_px` inside the valid region (mixed
pixels along silhouettes and depth steps land between surfaces).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np
from scipy.spatial import cKDTree

from pipeline import mesh_metrics
from rig.errors import ConfigError
from rig.geometry.camera import CameraModel
from rig.geometry.mesh import TriangleMesh

TRIM_MODES = ("components", "faces", "none")


@dataclass(frozen=True)
class ReconstructSettings:
    """Parameters of the stage reconstruction (lengths in the lumigraph's units, metres for captures).

    poisson_depth: octree depth of screened Poisson (8: 256 cells along the 1.3x enlarged bounding box).
    poisson_scale / poisson_samples_per_node / poisson_point_weight / poisson_iterations: MeshLab's `scale`,
        `samplespernode`, `pointweight` (screening weight) and `iters`. The scale is 1.3 rather than MeshLab's 1.1:
        where the views miss a region (the poles of a sphere seen by near-horizontal cameras) Poisson's closing cap
        bulges out, and in a 1.1 box it was cut open; a surface that still leaves the box is solved again in a larger
        one (stats poisson_scale).
    poisson_threads: OpenMP threads for Poisson. 1 by default: on this 2-core VM under load 2 threads took 85 s where
        1 took 10 s (OpenMP busy-waits when the cores are shared); stages run in parallel through the executor.
    voxel_size: merge points closer than this (None: the median pixel footprint of the samples or half a Poisson
        cell, whichever is larger: finer detail is lost in Poisson anyway; 0: no merging).
    edge_threshold / edge_erosion_px: depth-edge rejection in `point_cloud` (see module doc).
    outlier_neighbours / outlier_std_ratio: statistical outlier removal (0 neighbours: off).
    smooth_neighbours / smooth_iterations: plane-projection smoothing (0 iterations: off).
    normal_neighbours / normal_smooth_iterations: `compute_normal_for_point_clouds` k and smoothiter.
    two_sided_ratio: a point is seen from both sides when the weaker side's weight is at least this fraction of the
        stronger's; two_sided_offset_cells: how far (Poisson cells) its two copies move apart to either side.
    trim: one of TRIM_MODES; trim_density_drop: the density threshold is the median vertex density minus this
        (PoissonRecon's density is in octree-depth units: about 6.8 on well sampled surface at depth 8, 3.4 on a
        cap closing a hole); min_component_fraction: components with fewer faces than this fraction of the largest
        are dropped in every mode but "none".
    colour_neighbours: points blended for a vertex colour.
    close_radius_cells: the radius (Poisson cells) of a morphological closing of the trimmed closed mesh's solid
        (`_close_handles`): tunnels and perforations thinner than about twice it are filled; 0: off.
    consistency_tolerance / consistency_max_share: `consistent_points` in `reconstruct_views` drops a point that, in
        more than this share of the views it projects into (and at least 2), lies in front of what the view saw there
        by more than the tolerance (relative depth) or (consistency_silhouette) where the view saw no surface, more than
        consistency_margin_px pixels outside its surface; 0 share turns it off.
    """

    poisson_depth: int = 8
    poisson_scale: float = 1.3
    poisson_samples_per_node: float = 1.5
    poisson_point_weight: float = 4.0
    poisson_iterations: int = 8
    poisson_threads: int = 1
    voxel_size: float | None = None
    edge_threshold: float = 0.02
    edge_erosion_px: int = 1
    outlier_neighbours: int = 16
    outlier_std_ratio: float = 3.0
    smooth_neighbours: int = 32
    smooth_iterations: int = 2
    normal_neighbours: int = 12
    normal_smooth_iterations: int = 2
    two_sided_ratio: float = 0.25
    two_sided_offset_cells: float = 1.0
    trim: str = "components"
    trim_density_drop: float = 2.0
    min_component_fraction: float = 0.01
    colour_neighbours: int = 4
    close_radius_cells: float = 0.0
    consistency_tolerance: float = 0.01
    consistency_max_share: float = 0.1
    consistency_silhouette: bool = True
    consistency_margin_px: float = 4.0

    @classmethod
    def for_morph(cls, poisson_depth: int = 8, **changes) -> ReconstructSettings:
        """The settings of a morph stage (`pipeline.morph`): the views' 2D morphs are made independently, so their
        surfaces disagree by a few millimetres (several Poisson cells at depth 8) between the correspondences, and
        Poisson fits those layers with handles. More samples per octree node (8: PoissonRecon's advice for noisy
        samples is 15-20) keep its cells coarser where the layers are."""
        settings = {"poisson_samples_per_node": 8.0, "close_radius_cells": 1.5, **changes}
        return cls(poisson_depth=poisson_depth, **settings)

    def __post_init__(self) -> None:
        if self.trim not in TRIM_MODES:
            raise ConfigError(f"reconstruction trim must be one of {', '.join(TRIM_MODES)}, got {self.trim!r}")
        if not 1 <= self.poisson_depth <= 16:
            raise ConfigError(f"poisson_depth must be in 1..16, got {self.poisson_depth}")


@dataclass(eq=False)
class PointCloud:
    """points (N, 3) float64, colours (N, 3) uint8 BGR, viewpoints (N, 3) float64: the centre of the camera that saw
    each point, footprint (N,) float32: the pixel's size on the surface (depth / f)."""

    points: np.ndarray
    colours: np.ndarray
    viewpoints: np.ndarray
    footprint: np.ndarray
    stats: dict = field(default_factory=dict)


# --- point cloud ----------------------------------------------------------------------------------------------------
def point_cloud(
    cameras: Sequence[CameraModel],
    images: Sequence[np.ndarray],
    depths: Sequence[np.ndarray],
    masks: Sequence[np.ndarray | None] | None = None,
    settings: ReconstructSettings | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Every kept depth pixel of every view unprojected into the cameras' common frame.

    cameras: K_i with T_cam_rig; images: (H, W, 3) uint8 BGR; depths: (H, W) float32 along the optical axis, 0 or
    NaN = none; masks: optional (H, W) bool per view (None = where the depth is). Returns points (N, 3) float64 and
    colours (N, 3) uint8 BGR. ConfigError naming the view whose image, depth or mask has the wrong size.
    """
    cloud = point_cloud_views(cameras, images, depths, masks, settings)
    return cloud.points, cloud.colours


def point_cloud_views(
    cameras: Sequence[CameraModel],
    images: Sequence[np.ndarray],
    depths: Sequence[np.ndarray],
    masks: Sequence[np.ndarray | None] | None = None,
    settings: ReconstructSettings | None = None,
) -> PointCloud:
    """`point_cloud` with each point's viewpoint and footprint (what `reconstruct` orients normals and merges by)."""
    settings = settings or ReconstructSettings()
    if not len(cameras) == len(images) == len(depths) or (masks is not None and len(masks) != len(cameras)):
        raise ConfigError(
            f"point cloud: {len(cameras)} cameras, {len(images)} images, {len(depths)} depths"
            + ("" if masks is None else f", {len(masks)} masks")
            + "; give one of each per view"
        )
    parts: list[tuple[np.ndarray, ...]] = []
    rejected = 0
    kept = []
    for index, (camera, image, depth) in enumerate(zip(cameras, images, depths, strict=True)):
        mask = None if masks is None else masks[index]
        expected = (camera.height, camera.width)
        for what, array in (("colour image", image), ("depth image", depth), ("mask", mask)):
            if array is not None and np.shape(array)[:2] != expected:
                raise ConfigError(
                    f"point cloud view {index}: the {what} is {np.shape(array)[:2]}, the camera's image is {expected}"
                )
        keep, edges = _kept_pixels(np.asarray(depth, np.float32), mask, settings)
        rejected += edges
        kept.append(keep)
    stride = _pixel_stride(sum(int(np.count_nonzero(k)) for k in kept))
    for index, (camera, image, depth, keep) in enumerate(zip(cameras, images, depths, kept, strict=True)):
        # every stride-th pixel of each axis, each view on its own lattice offset; rays for the lattice only (the
        # views of a large lumigraph have 55 intrinsics, too many full ray fields to cache)
        dy, dx = divmod((index * 7) % (stride * stride), stride)
        lattice = (slice(dy, None, stride), slice(dx, None, stride))
        rows, cols = np.nonzero(keep[lattice])
        rays = camera.pixel_rays_grid(*lattice)[rows, cols].astype(np.float64)
        rows, cols = dy + stride * rows, dx + stride * cols
        z = depth[rows, cols].astype(np.float64)
        points_cam = rays * (z / rays[:, 2])[:, None]
        T_rig_cam = camera.T_cam_rig.inverse()
        centre = T_rig_cam.t
        parts.append(
            (
                T_rig_cam.apply(points_cam),
                np.asarray(image)[rows, cols],
                np.broadcast_to(centre, (len(z), 3)),
                (z / camera.K[0, 0]).astype(np.float32),
            )
        )
    if not parts or sum(len(p[0]) for p in parts) == 0:
        empty = np.zeros((0, 3))
        return PointCloud(empty, np.zeros((0, 3), np.uint8), empty, np.zeros(0, np.float32), {"points_raw": 0})
    points, colours, viewpoints, footprint = (np.concatenate([p[i] for p in parts]) for i in range(4))
    stats = {"points_raw": len(points), "edge_rejected": rejected, "pixel_stride": stride}
    return PointCloud(points, colours, viewpoints, footprint, stats)


MAX_RAW_POINTS = 2_000_000


def _pixel_stride(pixels: int) -> int:
    """The pixel step per axis that keeps a cloud of `pixels` depth samples within MAX_RAW_POINTS: 1 for the sim's
    working sizes (54 views of 320x240: 0.3-0.8 M); a gnome-sized stage (110 views of 1170x1762) has ~10 M kept
    pixels, and stride 3 takes 1.1 M of them. The views overlap many times and each has its own lattice offset:
    merged into voxels of one pixel's footprint that made 398 k points for Poisson, against 505 k at stride 2,
    for a third of the time of the vote, the merge and the smoothing."""
    return max(1, int(np.ceil(np.sqrt(pixels / MAX_RAW_POINTS))))


def _kept_pixels(depth: np.ndarray, mask: np.ndarray | None, settings: ReconstructSettings) -> tuple[np.ndarray, int]:
    """(H, W) bool pixels to unproject and the number rejected at depth edges (worked out in the box around the
    valid pixels)."""
    valid_full = depth > 0  # NaN is no depth
    if mask is not None:
        valid_full &= np.asarray(mask, bool)
    keep_full = np.zeros_like(valid_full)
    x, y, w, h = cv2.boundingRect(valid_full.astype(np.uint8))
    band = max(settings.edge_erosion_px, 1) + 1
    box = slice(max(y - band, 0), y + h + band), slice(max(x - band, 0), x + w + band)
    valid, depth = valid_full[box], np.where(valid_full[box], depth[box], np.float32(0)).astype(np.float32)
    kernel = np.ones((3, 3), np.uint8)
    if settings.edge_erosion_px > 0:
        size = 2 * settings.edge_erosion_px + 1
        inner = cv2.erode(valid.astype(np.uint8), np.ones((size, size), np.uint8), borderValue=0).astype(bool)
    else:
        inner = valid
    highest = cv2.dilate(depth, kernel)
    lowest = cv2.erode(np.where(valid, depth, np.float32(np.inf)), kernel)
    smooth = (highest - lowest) <= settings.edge_threshold * np.maximum(depth, 1e-12)
    keep = keep_full[box]
    np.logical_and(inner, smooth, out=keep)
    return keep_full, int(valid.sum() - keep.sum())


# --- reconstruction -------------------------------------------------------------------------------------------------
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
    merged, merged_colours, voxel = _merge(points, colours.astype(np.float64), footprint, settings, stats)
    keep = _inliers(merged, settings, stats)
    if keep.sum() < 16:
        raise ConfigError(
            f"reconstruct: only {int(keep.sum())} points left after filtering; the depth images are (nearly) empty"
        )
    renumber = np.cumsum(keep) - 1
    merged, merged_colours = _smooth(merged[keep], settings), merged_colours[keep]
    if directions is not None:
        seen = keep[voxel]
        directions, voxel = directions[seen], renumber[voxel[seen]]

    began = time.perf_counter()
    normals = _normals(merged, settings)
    oriented, two_sided = _orient(merged, normals, directions, voxel, settings)
    stats["normals_s"] = round(time.perf_counter() - began, 3)
    samples, sample_normals = merged, oriented
    if two_sided.any():
        cell = _poisson_cell(merged, settings.poisson_scale, settings.poisson_depth)
        shift = settings.two_sided_offset_cells * cell * oriented[two_sided]
        samples = np.concatenate([merged, merged[two_sided] - shift])
        sample_normals = np.concatenate([oriented, -oriented[two_sided]])
        samples[: len(merged)][two_sided] += shift
    stats["points"], stats["two_sided"] = len(merged), int(two_sided.sum())

    began = time.perf_counter()
    vertices, faces, density, stats["poisson_scale"] = _poisson(samples, sample_normals, settings)
    stats["poisson_s"] = round(time.perf_counter() - began, 3)
    vertices, faces, trimmed = _trim(vertices, faces, density, settings)
    stats["trimmed_faces"] = trimmed
    if settings.close_radius_cells > 0 and len(faces):
        cell = _poisson_cell(merged, stats["poisson_scale"], settings.poisson_depth)  # the box Poisson solved in
        vertices, faces = _close_handles(vertices, faces, cell, settings, stats)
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


def consistent_points(
    points: np.ndarray,
    cameras: Sequence[CameraModel],
    depths: Sequence[np.ndarray],
    tolerance: float = 0.01,
    max_share: float = 0.1,
    silhouette: bool = True,
    margin_px: float = 0.0,
) -> np.ndarray:
    """(N,) bool: the points the views agree on. Each view that `points` (N, 3) project into votes against a point
    that it contradicts everywhere within `margin_px` of the point's projection: lying in front of the nearest
    surface the view saw there (D_j, (H, W) float32, 0 = no surface) by more than `tolerance` × depth, or (with
    `silhouette`) more than `margin_px` outside its surface (free space for that view). The 2D morphs of the views
    are made independently, so between the correspondence pairs their surfaces disagree by millimetres and their
    silhouettes by pixels (on steep and grazing surfaces a small offset along the normal is a large one along the
    ray); a point that more than `max_share` of its views (and at least 2) see through is a floater, and floaters
    are what give Poisson spurious handles. margin_px 0: the pixel and its 8 neighbours.

    Each view's verdict is one (H, W) float32 image, the depth a point must reach there not to be voted against
    (+inf where the view saw free space), and the points go through it in chunks of `_VOTE_CHUNK`, so that the
    temporaries stay small and are reused (see `_view_votes`)."""
    columns = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3).T)  # (3, N): see _view_votes
    votes = np.zeros(columns.shape[1], np.int32)
    seen = np.zeros(columns.shape[1], np.int32)
    kernel = np.ones((3, 3), np.uint8)
    if margin_px > 0:
        reach = int(np.ceil(margin_px))
        window = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * reach + 1, 2 * reach + 1))
    else:  # the pixel and its 8 neighbours (a 3x3 ellipse would be a cross)
        window = kernel
    limits: dict[tuple[int, int], np.ndarray] = {}
    band = int(np.ceil(max(margin_px, 1.0))) + 1  # how far from the surface a pixel's verdict can depend on it
    for camera, depth in zip(cameras, depths, strict=True):
        depth = np.asarray(depth, np.float32)
        # the verdicts are worked out in the box around the view's surface: beyond it is free space
        x, y, w, h = cv2.boundingRect((depth > 0).astype(np.uint8))  # NaN is no surface
        x0, y0 = max(x - band, 0), max(y - band, 0)
        x1, y1 = min(x + w + band, camera.width), min(y + h + band, camera.height)
        crop = depth[y0:y1, x0:x1]
        surface = crop > 0
        # a view votes only against what it contradicts everywhere within margin_px of the point's projection: in
        # front of the nearest surface it saw there (on steep and grazing surfaces a small offset along the normal
        # is a large one along the ray, and the views' silhouettes differ by pixels), or no surface there at all
        nearest = cv2.erode(np.where(surface, crop, np.float32(np.inf)), window)
        if margin_px > 0:  # pixels within margin_px of the surface count as covered
            gap = cv2.distanceTransform((~surface).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
            covered = gap <= margin_px
        else:
            covered = cv2.dilate(surface.astype(np.uint8), kernel).astype(bool)
        # a point at depth z is voted against where z < limit: in front of the surface by more than the tolerance,
        # or anywhere in the free space outside the covered pixels
        limit = limits.get((camera.height, camera.width))
        if limit is None:
            limit = limits[(camera.height, camera.width)] = np.empty((camera.height, camera.width), np.float32)
        limit.fill(np.inf)
        box = limit[y0:y1, x0:x1]
        np.multiply(nearest, np.float32(1.0 - tolerance), out=box)
        if silhouette:
            box[~covered] = np.inf
        _view_votes(columns, camera, limit.reshape(-1), votes, seen)
    return votes <= np.maximum(1, np.floor(max_share * seen))


_VOTE_CHUNK = 1 << 16


def _view_votes(
    columns: np.ndarray, camera: CameraModel, limit: np.ndarray, votes: np.ndarray, seen: np.ndarray
) -> None:
    """One view's votes on points given as (3, N) coordinate rows: `seen` += 1 where a point projects into the image
    in front of the camera, `votes` += 1 where its depth is also below `limit` ((H W,) float32) at its nearest
    pixel. In chunks of `_VOTE_CHUNK` points: with whole-cloud (N, 3) temporaries a gnome-sized stage (2.5 M points)
    took 1.8 s a view, most of it the page faults of fresh 60 MB arrays and (N, 3) @ (3, 3) products."""
    R, t = camera.T_cam_rig.R, camera.T_cam_rig.t[:, None]
    width, height = camera.width, camera.height
    for begin in range(0, columns.shape[1], _VOTE_CHUNK):
        points_cam = R @ columns[:, begin : begin + _VOTE_CHUNK]
        points_cam += t
        front = np.flatnonzero(points_cam[2] > 0)
        x, y, z = points_cam[:, front]
        u, v = camera.project_rows(x, y, z)
        u, v = np.rint(u, out=u), np.rint(v, out=v)
        inside = (u >= 0) & (v >= 0) & (u < width) & (v < height)
        index = front[inside]
        flat = v[inside].astype(np.intp) * width + u[inside].astype(np.intp)
        seen[begin + index] += 1
        votes[begin + index] += z[inside] < limit[flat]


def _merge(
    points: np.ndarray, colours: np.ndarray, footprint: np.ndarray | None, settings: ReconstructSettings, stats: dict
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One point per voxel (mean position and colour); returns them and each input point's voxel (N,) int."""
    size = settings.voxel_size
    if size is None and len(points):
        extent = np.percentile(points, 99, axis=0) - np.percentile(points, 1, axis=0)  # robust to outliers
        half_cell = 0.5 * float(extent.max()) * settings.poisson_scale / 2**settings.poisson_depth
        size = max(half_cell, float(np.median(footprint)) if footprint is not None and len(footprint) else 0.0)
    stats["voxel_size"] = size
    if not size or len(points) == 0:
        stats["merged_away"] = 0
        return points, colours, np.arange(len(points))
    cells = np.floor((points - points.min(axis=0)) / size).astype(np.int64)
    extent = cells.max(axis=0) + 1
    keys = cells[:, 0] + extent[0] * (cells[:, 1] + extent[1] * cells[:, 2])
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)

    def mean(values: np.ndarray) -> np.ndarray:
        summed = [np.bincount(inverse, values[:, a], len(counts)) for a in range(values.shape[1])]
        return np.stack(summed, 1) / counts[:, None]

    stats["merged_away"] = int(len(points) - len(counts))
    return mean(points), mean(colours), inverse


def _inliers(points: np.ndarray, settings: ReconstructSettings, stats: dict) -> np.ndarray:
    """(N,) bool: statistical outlier removal (mean distance to the k nearest against the population)."""
    k = settings.outlier_neighbours
    if k <= 0 or len(points) <= k:
        stats["outliers"] = 0
        return np.ones(len(points), bool)
    distances, _ = cKDTree(points).query(points, k + 1)
    mean_distance = distances[:, 1:].mean(axis=1)
    keep = mean_distance <= mean_distance.mean() + settings.outlier_std_ratio * mean_distance.std()
    stats["outliers"] = int((~keep).sum())
    return keep


def _normals(points: np.ndarray, settings: ReconstructSettings) -> np.ndarray:
    """(N, 3) unit normals, unoriented: MeshLab's `compute_normal_for_point_clouds` (plane fit over k neighbours,
    smoothed `normal_smooth_iterations` times)."""
    import pymeshlab

    meshes = pymeshlab.MeshSet()
    meshes.add_mesh(pymeshlab.Mesh(vertex_matrix=points))
    meshes.compute_normal_for_point_clouds(
        k=settings.normal_neighbours, smoothiter=settings.normal_smooth_iterations, flipflag=False
    )
    return meshes.current_mesh().vertex_normal_matrix()


def _orient(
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


def _poisson(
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
        if attempt == 2 or len(faces) == 0 or settings.trim == "faces" or _closed(faces):
            break
        scale *= 1.5
    density = surface.vertex_scalar_array() if surface.has_vertex_scalar() else np.full(len(vertices), np.inf)
    return vertices, faces, density, scale


def _closed(faces: np.ndarray) -> bool:
    """Every edge shared by exactly two faces."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    keys = edges[:, 0].astype(np.int64) * (int(faces.max()) + 1) + edges[:, 1]
    _, counts = np.unique(keys, return_counts=True)
    return bool(np.all(counts == 2))


def _smooth(points: np.ndarray, settings: ReconstructSettings) -> np.ndarray:
    """Project every point onto the least-squares plane of its k nearest neighbours (itself included)."""
    k = min(settings.smooth_neighbours, len(points))
    for _ in range(settings.smooth_iterations if k >= 4 else 0):
        _, neighbours = cKDTree(points).query(points, k)
        moved = np.empty_like(points)
        # in chunks: the (N, k, 3) neighbourhoods of a gnome-sized stage are 390 MB, and working through them
        # whole took 12 s of page faults and cache misses against 1.7 s
        for begin in range(0, len(points), _SMOOTH_CHUNK):
            end = begin + _SMOOTH_CHUNK
            local = points[neighbours[begin:end]]  # (n, k, 3)
            centre = local.mean(axis=1)
            offsets = local - centre[:, None]
            covariance = np.einsum("nki,nkj->nij", offsets, offsets)
            _, vectors = np.linalg.eigh(covariance)
            normal = vectors[:, :, 0]  # smallest eigenvalue's eigenvector
            own = points[begin:end]
            moved[begin:end] = own - np.einsum("ij,ij->i", own - centre, normal)[:, None] * normal
        points = moved
    return points


_SMOOTH_CHUNK = 1 << 15


def _poisson_cell(points: np.ndarray, scale: float, depth: int) -> float:
    """The finest octree cell of screened Poisson: the points' largest extent times the box scale over 2^depth."""
    return float(np.ptp(points, axis=0).max()) * scale / 2**depth


def _close_handles(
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
    if not _closed(faces):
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
        # specks the re-extraction may leave (isolated voxels): dropped as `_trim` drops tiny components
        labels = _face_components(faces_out, len(vertices_out))
        sizes = np.bincount(labels)
        vertices, faces = _compact(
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


def _trim(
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
    labels = _face_components(faces, len(vertices))
    sizes = np.bincount(labels[keep], minlength=labels.max() + 1)
    dense = np.zeros(labels.max() + 1, bool)
    np.logical_or.at(dense, labels, ~low[faces].all(axis=1))
    component_ok = (sizes >= settings.min_component_fraction * sizes.max()) & dense
    keep &= component_ok[labels]
    return (*_compact(vertices, faces, keep), int((~keep).sum()))


def _compact(vertices: np.ndarray, faces: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The faces `keep` (F,) bool selects and the vertices they use, renumbered."""
    used = np.zeros(len(vertices), bool)
    used[faces[keep].ravel()] = True
    remap = np.cumsum(used) - 1
    return vertices[used], remap[faces[keep]].astype(np.int32)


def _face_components(faces: np.ndarray, vertex_count: int) -> np.ndarray:
    """(F,) component label of each face (faces connected through shared vertices)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    rows = np.repeat(np.arange(len(faces)), 3)
    incidence = coo_matrix((np.ones(rows.size), (rows, faces.ravel())), shape=(len(faces), vertex_count)).tocsr()
    _, vertex_labels = connected_components(incidence.T @ incidence, directed=False)
    return vertex_labels[faces[:, 0]]


def _transfer_colours(vertices: np.ndarray, points: np.ndarray, colours: np.ndarray, k: int) -> np.ndarray:
    """(V, 3) float64 BGR 0..255: inverse-distance blend of the k nearest points' colours."""
    k = max(1, min(k, len(points)))
    distances, neighbours = cKDTree(points).query(vertices, k)
    if k == 1:
        return colours[neighbours]
    weights = 1.0 / np.maximum(distances, 1e-12)
    weights /= weights.sum(axis=1, keepdims=True)
    return np.einsum("vk,vkc->vc", weights, colours[neighbours])
