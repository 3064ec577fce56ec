"""Unstructured lumigraph rendering (Buehler, Bosse, McMillan, Gortler, Cohen 2001) of a lumigraph from a novel camera.

For every pixel of the novel camera (centre C) the proxy is ray cast to a surface point p. Each source camera i
(centre c_i) that sees p (in front, inside its image, not occluded according to its depth image D_i) gets a penalty

    penalty_i = angle(p - C, p - c_i)  +  resolution_weight * max(0, |p - c_i| / |p - C| - 1)

(radians; the second term penalises cameras farther from p than the novel one, which see it at lower resolution).
With p_thresh the (k+1)-th smallest penalty, the k best cameras get w_i = (1 - penalty_i / p_thresh) * fov_i, where
fov_i falls smoothly from 1 to 0 over a border of the source image (so a camera's weight vanishes before its image
ends); the weights are normalised and the source colours, sampled bilinearly (cv2.remap), blended. Where fewer than
k + 1 cameras see p, p_thresh is just above the largest penalty, so every seeing camera contributes.

`blend_equal` is the baseline with the same geometry and visibility and equal weights for every seeing camera.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.lumigraph import Lumigraph, render_depth
from pipeline.warp import sample_points
from rig.errors import ConfigError
from rig.geometry.camera import CameraModel


@dataclass(frozen=True)
class BlendSettings:
    """resolution_weight: weight of the resolution penalty (distance ratio - 1) against the angle in radians.
    fov_border: width of the field-of-view falloff, a fraction of the source image's smaller side.
    depth_tolerance: relative depth slack of the visibility test (p is hidden in camera i when its depth there
        exceeds the source depth, dilated over 3x3 pixels, by more than this fraction)."""

    resolution_weight: float = 0.1
    fov_border: float = 0.05
    depth_tolerance: float = 0.01


@dataclass(eq=False)
class _Samples:
    """Per source camera (M) and visible proxy point (N): penalties (M, N) float32 (inf = unusable), fov falloff
    (M, N) float32, pixel positions (M, N, 2) float32 in the source image."""

    penalty: np.ndarray
    fov: np.ndarray
    pixels: np.ndarray


def render(
    lumigraph: Lumigraph, camera: CameraModel, k: int = 4, settings: BlendSettings | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The lumigraph seen by `camera` (T_cam_rig in the proxy's frame) with ULR blending of the k best cameras.

    Returns image (H, W, 3) uint8 BGR (black outside the mask) and mask (H, W) bool: pixels whose ray hits the proxy
    and that at least one source camera sees. Depth images are rendered from the proxy when the lumigraph has none.
    """
    if k < 1:
        raise ConfigError(f"ULR needs k >= 1 cameras per pixel, got k={k}")
    weights, pixels, hit = _weights(lumigraph, camera, settings or BlendSettings(), k)
    return _blend(lumigraph, weights, pixels, hit)


def blend_equal(
    lumigraph: Lumigraph, camera: CameraModel, settings: BlendSettings | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Baseline: every source camera that sees the proxy point, weighted equally (same geometry and visibility as
    `render`, no angular, resolution or field-of-view weighting). Same returns as `render`."""
    settings = settings or BlendSettings()
    lumigraph = _with_depths(lumigraph)
    samples, hit = _sample_sources(lumigraph, camera, settings)
    weights = np.isfinite(samples.penalty).astype(np.float32)
    return _blend(lumigraph, weights, samples.pixels, hit)


def blending_weights(
    lumigraph: Lumigraph, camera: CameraModel, k: int = 4, settings: BlendSettings | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The normalised ULR weights: (M, H, W) float32 per source camera (summing to 1 where the mask is set), and the
    mask (H, W) bool."""
    weights, _, hit = _weights(lumigraph, camera, settings or BlendSettings(), k)
    total = weights.sum(axis=0)
    normalised = np.divide(weights, total, out=np.zeros_like(weights), where=total > 0)
    full = np.zeros((len(lumigraph), camera.height * camera.width), np.float32)
    full[:, hit.ravel()] = normalised
    mask = np.zeros(camera.height * camera.width, bool)
    mask[hit.ravel()] = total > 0
    return full.reshape(-1, camera.height, camera.width), mask.reshape(camera.height, camera.width)


# --- internals ------------------------------------------------------------------------------------------------------
def _with_depths(lumigraph: Lumigraph) -> Lumigraph:
    return lumigraph if lumigraph.depths is not None else render_depth(lumigraph)


def _weights(
    lumigraph: Lumigraph, camera: CameraModel, settings: BlendSettings, k: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unnormalised ULR weights (M, N), source pixels (M, N, 2) and the hit mask (H, W) of the N proxy pixels."""
    lumigraph = _with_depths(lumigraph)
    samples, hit = _sample_sources(lumigraph, camera, settings)
    penalty = samples.penalty
    ordered = np.sort(penalty, axis=0)
    usable = np.isfinite(penalty).sum(axis=0)
    largest = np.take_along_axis(ordered, np.maximum(usable - 1, 0)[None], axis=0)[0]
    fallback = largest * np.float32(1 + 1e-3) + np.float32(1e-6)
    threshold = ordered[k] if len(ordered) > k else np.full(penalty.shape[1], np.inf, np.float32)
    threshold = np.where(np.isfinite(threshold), threshold, fallback)
    with np.errstate(invalid="ignore"):
        weights = np.clip(1 - penalty / np.maximum(threshold, np.float32(1e-12)), 0, 1)
    weights = np.where(np.isfinite(penalty), weights * samples.fov, np.float32(0)).astype(np.float32)
    return weights, samples.pixels, hit


def _sample_sources(lumigraph: Lumigraph, camera: CameraModel, settings: BlendSettings) -> tuple[_Samples, np.ndarray]:
    """Ray cast the proxy from `camera`; for each source camera, where the hit points land, whether it sees them
    and its penalty there."""
    geometry = lumigraph.caster.render(camera, camera.T_cam_rig)
    hit = geometry.mask
    T_rig_cam = camera.T_cam_rig.inverse()
    rays_cam = camera.pixel_rays()[hit].astype(np.float64)
    distance_novel = geometry.distance[hit].astype(np.float64)
    points = T_rig_cam.apply(rays_cam * distance_novel[:, None])  # (N, 3) proxy frame
    rays_novel = T_rig_cam.rotate(rays_cam)  # unit, from C towards p
    n, m = len(points), len(lumigraph)
    penalty = np.full((m, n), np.inf, np.float32)
    fov = np.zeros((m, n), np.float32)
    pixels = np.full((m, n, 2), -1.0, np.float32)
    for index, (source, depth) in enumerate(zip(lumigraph.cameras, lumigraph.depths, strict=True)):
        projected, z = _project(source, points)
        inside = np.isfinite(projected).all(axis=1)
        inside &= (projected[:, 0] >= 0) & (projected[:, 0] <= source.width - 1)
        inside &= (projected[:, 1] >= 0) & (projected[:, 1] <= source.height - 1)
        pixels[index][inside] = projected[inside]
        visible = inside & _visible(depth, projected, z, settings.depth_tolerance)
        offset = points - source.center_rig
        distance_source = np.linalg.norm(offset, axis=1)
        cosine = np.einsum("ij,ij->i", offset, rays_novel) / np.maximum(distance_source, 1e-12)
        angle = np.arccos(np.clip(cosine, -1.0, 1.0))
        resolution = np.maximum(0.0, distance_source / np.maximum(distance_novel, 1e-12) - 1.0)
        penalty[index] = np.where(visible, angle + settings.resolution_weight * resolution, np.inf)
        fov[index] = np.where(visible, _fov_falloff(projected, source, settings.fov_border), 0.0)
    return _Samples(penalty, fov, pixels), hit


def _project(camera: CameraModel, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """camera.project (pixels (N, 2), NaN behind the camera; z (N,)) in NumPy for OpenCV's first eight distortion
    terms (cv2.projectPoints took 0.16 s per 187k points here, this a tenth); other models go through OpenCV."""
    if camera.dist.size > 8:
        return camera.project(points)
    points_cam = points @ camera.T_cam_rig.R.T + camera.T_cam_rig.t
    z = points_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = points_cam[:, 0] / z, points_cam[:, 1] / z
    k1, k2, p1, p2, k3, k4, k5, k6 = np.pad(camera.dist, (0, 8 - camera.dist.size))
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    K = camera.K
    pixels = np.stack([K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]], axis=1)
    pixels[z <= 0] = np.nan
    return pixels, z


def _visible(depth: np.ndarray, projected: np.ndarray, z: np.ndarray, tolerance: float) -> np.ndarray:
    """(N,) bool: points at pixels `projected` (N, 2) and depth z (N,) are not behind the source's depth image
    (dilated 3x3, so grazing surfaces and silhouettes within a pixel pass); depth 0 there = no surface = unseen."""
    nearest = np.rint(np.nan_to_num(projected, nan=-1.0)).astype(np.int64)
    h, w = depth.shape
    inside = (nearest[:, 0] >= 0) & (nearest[:, 0] < w) & (nearest[:, 1] >= 0) & (nearest[:, 1] < h)
    dilated = cv2.dilate(np.nan_to_num(depth, nan=0.0), np.ones((3, 3), np.uint8))
    seen = np.zeros(len(z), np.float32)
    seen[inside] = dilated[nearest[inside, 1], nearest[inside, 0]]
    return inside & (seen > 0) & (z > 0) & (z <= seen * (1 + tolerance))


def _fov_falloff(projected: np.ndarray, camera: CameraModel, border: float) -> np.ndarray:
    """(N,) in [0, 1]: smoothstep of the distance to the nearest image edge over `border` of the smaller side."""
    width_px = max(border * min(camera.width, camera.height), 1e-6)
    edge = np.minimum.reduce(
        [projected[:, 0], camera.width - 1 - projected[:, 0], projected[:, 1], camera.height - 1 - projected[:, 1]]
    )
    t = np.clip(np.nan_to_num(edge, nan=-1.0) / width_px, 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _blend(
    lumigraph: Lumigraph, weights: np.ndarray, pixels: np.ndarray, hit: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Normalised blend of the source colours sampled at `pixels` with `weights` (M, N) into the hit pixels."""
    n = weights.shape[1]
    accumulated = np.zeros((n, 3), np.float32)
    total = weights.sum(axis=0)
    for index, image in enumerate(lumigraph.images):
        used = weights[index] > 0
        if not used.any():
            continue
        sampled = sample_points(image, pixels[index])
        accumulated[used] += weights[index, used, None] * sampled[used].astype(np.float32)
    covered = total > 0
    colors = np.zeros((n, 3), np.float32)
    colors[covered] = accumulated[covered] / total[covered, None]
    h, w = hit.shape
    image = np.zeros((h * w, 3), np.uint8)
    mask = np.zeros(h * w, bool)
    flat_hit = np.flatnonzero(hit.ravel())
    image[flat_hit] = np.clip(colors + 0.5, 0, 255).astype(np.uint8)
    mask[flat_hit] = covered
    return image.reshape(h, w, 3), mask.reshape(h, w)
