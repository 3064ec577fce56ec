"""A morph stage's points (seed 001, section 4.3): the depth images of every view unprojected into one point cloud, then
the cloud's duplicates merged, its outliers removed and its points smoothed, ready for normals and Poisson
(`pipeline.poisson`). The steps 1-3 of `pipeline.reconstruct.reconstruct`:

1. merge duplicates (`merge_duplicates`): one point per voxel of `voxel_size` (default: the median pixel footprint
   depth / f of the samples, at least half a Poisson cell), position and colour averaged (views overlap; the paper's
   "duplicate points");
2. statistical outlier removal (`inliers`): a point whose mean distance to its `outlier_neighbours` nearest points
   exceeds the mean of that figure by `outlier_std_ratio` standard deviations is dropped;
3. smoothing (`smooth`): each point is moved onto the least-squares plane of its `smooth_neighbours` nearest points
   (`smooth_iterations` times; a first-order moving least squares).

`point_cloud` does the unprojection with depth-edge rejection: a pixel is kept where its 3x3 neighbourhood's depth
range is below `edge_threshold` of its depth and it is at least `edge_erosion_px` inside the valid region (mixed
pixels along silhouettes and depth steps land between surfaces).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial import cKDTree

from pipeline.reconstruct_settings import ReconstructSettings
from rig.errors import ConfigError
from rig.geometry.camera import CameraModel


@dataclass(eq=False)
class PointCloud:
    """points (N, 3) float64, colours (N, 3) uint8 BGR, viewpoints (N, 3) float64: the centre of the camera that saw
    each point, footprint (N,) float32: the pixel's size on the surface (depth / f)."""

    points: np.ndarray
    colours: np.ndarray
    viewpoints: np.ndarray
    footprint: np.ndarray
    stats: dict = field(default_factory=dict)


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


def merge_duplicates(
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


def inliers(points: np.ndarray, settings: ReconstructSettings, stats: dict) -> np.ndarray:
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


def smooth(points: np.ndarray, settings: ReconstructSettings) -> np.ndarray:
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
