"""Automatic morph correspondences from image features (beyond the paper, issue 5 item 3): proposals a user adjusts
(tens of pairs) instead of placing hundreds.

1. Per view i of the ALIGNED lumigraphs (the same camera K_i in both), SIFT keypoints on each target's surface
   (depth > 0, away from silhouettes), on contrast-normalised grey images (CLAHE: two subjects' skin tones differ).
2. Guided matching: a source keypoint is matched only to target keypoints within `search` (a fraction of the image
   diagonal) of its own position, since aligned targets sit in the same place; Lowe's ratio test among those,
   and mutual best matches only.
3. In each view the displacement field must be smooth: a match is kept where its image displacement agrees with
   the median of its nearest neighbours' (RANSAC-free local consensus; a global model does not fit two different
   shapes).
4. Each match is lifted to 3D with each target's depth and camera (source point in the source proxy frame, target
   point in the target proxy frame) and must agree across views: its 3D displacement matches the median of its 3D
   neighbours', which come from other views as well.
5. Duplicates (the same point seen in several views) are merged; matches are thinned to a spacing so they spread
   over the surface.
6. Coverage: the rest of the surface is sampled by farthest-point sampling; each sample's partner is its position
   moved by the displacement interpolated from nearby feature pairs and put on the target proxy ("interpolated"),
   or, with no feature pair near, the paper's bounding-sphere proposal ("sphere").

The spec's meta carries per pair `origin` ("feature", "interpolated", "sphere") and `support` (views that agree),
so a user reviews the weakest first; meta["auto"] has the counts.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from pipeline.lumigraph import Lumigraph, render_depth
from pipeline.mesh_metrics import sample_surface
from pipeline.morph_spec import MorphSpec, closest_points, propose_partners
from rig.errors import ConfigError


@dataclass(frozen=True)
class AutoSettings:
    """ratio: Lowe's ratio test. search: matching radius, fraction of the image diagonal. neighbours: matches in
    the local consensus. agreement: how far (fraction of the image diagonal in 2D, of the proxy diagonal in 3D) a
    displacement may differ from its neighbours' median. spacing: the least distance between pairs, in units of
    sqrt(surface area / max_pairs). interpolate_radius: feature pairs used for a coverage sample within this many
    spacings."""

    ratio: float = 0.8
    search: float = 0.08
    neighbours: int = 8
    agreement_2d: float = 0.012
    agreement_3d: float = 0.015
    spacing: float = 0.6
    interpolate_radius: float = 3.0
    sift_features: int = 4000
    contrast_threshold: float = 0.02


def auto_correspondences(
    source: Lumigraph,
    target: Lumigraph,
    *,
    max_pairs: int = 400,
    seed: int = 0,
    settings: AutoSettings | None = None,
) -> MorphSpec:
    """Proposed pairs between two aligned lumigraphs (see the module doc): at most `max_pairs`, features first.
    ConfigError when the lumigraphs are not aligned (views or cameras differ: align them with pipeline.align)."""
    settings = settings or AutoSettings()
    if max_pairs < 1:
        raise ConfigError(f"max_pairs must be at least 1, got {max_pairs}")
    _check_aligned(source, target)
    source = source if source.depths is not None else render_depth(source)
    target = target if target.depths is not None else render_depth(target)
    rng = np.random.default_rng(seed)

    matches = [_view_matches(source, target, i, settings) for i in range(len(source))]
    found = sum(len(m[0]) for m in matches)
    source_3d = np.concatenate([m[0] for m in matches]).reshape(-1, 3)
    target_3d = np.concatenate([m[1] for m in matches]).reshape(-1, 3)
    views = np.concatenate([np.full(len(m[0]), i) for i, m in enumerate(matches)]).astype(np.int64)
    diagonal = _diagonal(source.proxy)
    keep, support = _consensus_3d(source_3d, target_3d, views, settings.neighbours, settings.agreement_3d * diagonal)
    source_3d, target_3d, support = source_3d[keep], target_3d[keep], support[keep]

    spacing = settings.spacing * np.sqrt(_area(source.proxy) / max_pairs)
    chosen = _thin(source_3d, support, spacing)[:max_pairs]
    source_3d, target_3d, support = source_3d[chosen], target_3d[chosen], support[chosen]
    source_3d, _ = closest_points(source.proxy, source_3d)  # lifted points sit on the depth, not exactly the proxy
    target_3d, _ = closest_points(target.proxy, target_3d)

    fill_source = _fill(source.proxy, source_3d, max_pairs - len(source_3d), spacing, rng)
    fill_target, origin = _fill_partners(
        fill_source, source_3d, target_3d, source.proxy, target.proxy, settings.interpolate_radius * spacing
    )
    origins = ["feature"] * len(source_3d) + origin
    stats = {
        "views": len(source),
        "matches": found,
        "consistent": int(keep.sum()),
        "feature": len(source_3d),
        "interpolated": origin.count("interpolated"),
        "sphere": origin.count("sphere"),
        "spacing": float(spacing),
    }
    return MorphSpec(
        np.concatenate([source_3d, fill_source]).reshape(-1, 3),
        np.concatenate([target_3d, fill_target]).reshape(-1, 3),
        ["pair"] * len(origins),
        {
            "units": "m",
            "origin": origins,
            "support": [int(s) for s in support] + [0] * len(origin),
            "auto": stats,
            "path": "automatic correspondences",
        },
        items=[f"auto pair {i} ({o})" for i, o in enumerate(origins)],
    )


def _check_aligned(source: Lumigraph, target: Lumigraph) -> None:
    if len(source) != len(target):
        raise ConfigError(
            f"automatic correspondences need aligned lumigraphs: {len(source)} source views, {len(target)} target "
            "views; align them first (pipeline.align)"
        )
    for name, a, b in zip(source.names, source.cameras, target.cameras, strict=True):
        same = a.image_size == b.image_size and np.allclose(a.K, b.K, rtol=1e-6, atol=1e-9)
        same = same and np.allclose(a.T_cam_rig.as_matrix(), b.T_cam_rig.as_matrix(), rtol=1e-6, atol=1e-9)
        if not same:
            raise ConfigError(
                f"automatic correspondences need aligned lumigraphs: view {name} has different cameras in the source "
                "and the target; align them first (pipeline.align)"
            )


def _diagonal(mesh) -> float:
    bounds = mesh.bounds()
    return float(np.linalg.norm(bounds[1] - bounds[0]))


def _area(mesh) -> float:
    triangles = mesh.triangles
    return float(
        0.5
        * np.linalg.norm(np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]), axis=1).sum()
    )


# --- per view -------------------------------------------------------------------------------------------------------
def _view_matches(source: Lumigraph, target: Lumigraph, index: int, settings: AutoSettings):
    """(source points (M, 3), target points (M, 3)) of the consistent feature matches of view `index`."""
    camera_s, camera_t = source.cameras[index], target.cameras[index]
    features = [
        _features(image, depth, settings)
        for image, depth in ((source.images[index], source.depths[index]), (target.images[index], target.depths[index]))
    ]
    (points_s, descriptors_s), (points_t, descriptors_t) = features
    empty = (np.zeros((0, 3)), np.zeros((0, 3)))
    if len(points_s) < 2 or len(points_t) < 2:
        return empty
    diagonal = float(np.hypot(camera_s.width, camera_s.height))
    pairs = _guided_matches(
        points_s, descriptors_s, points_t, descriptors_t, settings.search * diagonal, settings.ratio
    )
    if len(pairs) < 3:
        return empty
    ps, pt = points_s[pairs[:, 0]], points_t[pairs[:, 1]]
    keep, _ = _consensus(ps, pt - ps, settings.neighbours, settings.agreement_2d * diagonal)
    ps, pt = ps[keep], pt[keep]
    depth_s, ok_s = _depth_at(source.depths[index], ps)
    depth_t, ok_t = _depth_at(target.depths[index], pt)
    ok = ok_s & ok_t
    if not ok.any():
        return empty
    lifted_s = camera_s.T_cam_rig.inverse().apply(camera_s.unproject(ps[ok], depth_s[ok]))
    lifted_t = camera_t.T_cam_rig.inverse().apply(camera_t.unproject(pt[ok], depth_t[ok]))
    return lifted_s, lifted_t


def _features(image: np.ndarray, depth: np.ndarray, settings: AutoSettings) -> tuple[np.ndarray, np.ndarray]:
    """SIFT keypoint positions (K, 2) float64 and descriptors (K, 128) float32 on the surface, away from the
    silhouette (3 px), on a CLAHE-normalised grey image."""
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    surface = (np.nan_to_num(depth) > 0).astype(np.uint8)
    grey = cv2.createCLAHE(clipLimit=3.0, tileGridSize=(8, 8)).apply(grey)
    mask = cv2.erode(surface, np.ones((7, 7), np.uint8))
    sift = cv2.SIFT_create(nfeatures=settings.sift_features, contrastThreshold=settings.contrast_threshold)
    keypoints, descriptors = sift.detectAndCompute(grey, mask)
    if descriptors is None or not keypoints:
        return np.zeros((0, 2)), np.zeros((0, 128), np.float32)
    return np.array([k.pt for k in keypoints], dtype=np.float64), descriptors


def _guided_matches(
    points_s: np.ndarray, descriptors_s: np.ndarray, points_t: np.ndarray, descriptors_t: np.ndarray,
    radius: float, ratio: float,
) -> np.ndarray:  # fmt: skip
    """(P, 2) index pairs: mutual best descriptor matches among keypoints within `radius` px of each other, each
    passing the ratio test against the second best within the radius."""
    candidates = cKDTree(points_t).query_ball_point(points_s, radius)
    counts = np.array([len(c) for c in candidates])
    if counts.sum() == 0:
        return np.zeros((0, 2), np.int64)
    i = np.repeat(np.arange(len(points_s)), counts)
    j = np.concatenate([np.asarray(c, np.int64) for c in candidates if len(c)])
    distance = np.empty(len(i), np.float32)
    for start in range(0, len(i), 50_000):  # chunks keep the gathered descriptors small
        part = slice(start, start + 50_000)
        distance[part] = np.linalg.norm(descriptors_s[i[part]] - descriptors_t[j[part]], axis=1)
    by_source = np.lexsort((distance, i))
    first = np.r_[True, i[by_source][1:] != i[by_source][:-1]]
    best = by_source[first]  # the best candidate of every source keypoint that has one
    group_start = np.flatnonzero(first)
    group_size = np.diff(np.r_[group_start, len(by_source)])
    second = np.full(len(best), np.inf, np.float32)
    has_second = group_size > 1
    second[has_second] = distance[by_source[group_start[has_second] + 1]]
    passes = distance[best] < ratio * second
    by_target = np.lexsort((distance, j))
    first_t = np.r_[True, j[by_target][1:] != j[by_target][:-1]]
    best_source_of_target = np.full(len(points_t), -1, np.int64)
    best_source_of_target[j[by_target[first_t]]] = i[by_target[first_t]]
    mutual = best_source_of_target[j[best]] == i[best]
    chosen = best[passes & mutual]
    return np.stack([i[chosen], j[chosen]], axis=1)


def _depth_at(depth: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depth at sub-pixel points (bilinear) and whether it is reliable: all four taps on the surface, and no
    depth step among them (spread under 1 % of the depth)."""
    depth = np.nan_to_num(np.asarray(depth, np.float32))
    h, w = depth.shape
    x0 = np.clip(np.floor(points[:, 0]).astype(np.int64), 0, w - 2)
    y0 = np.clip(np.floor(points[:, 1]).astype(np.int64), 0, h - 2)
    fx = np.clip(points[:, 0] - x0, 0, 1)
    fy = np.clip(points[:, 1] - y0, 0, 1)
    taps = np.stack([depth[y0, x0], depth[y0, x0 + 1], depth[y0 + 1, x0], depth[y0 + 1, x0 + 1]], axis=1)
    value = (taps[:, 0] * (1 - fx) + taps[:, 1] * fx) * (1 - fy) + (taps[:, 2] * (1 - fx) + taps[:, 3] * fx) * fy
    ok = (taps > 0).all(axis=1) & (taps.max(axis=1) - taps.min(axis=1) <= 0.01 * taps.max(axis=1))
    return value.astype(np.float64), ok


def _consensus(positions: np.ndarray, displacement: np.ndarray, neighbours: int, tolerance: float):
    """(keep (M,) bool, agreeing neighbours (M,) int): a match agrees with the median displacement of its nearest
    `neighbours` others within `tolerance`."""
    count = len(positions)
    if count <= 2:
        return np.ones(count, bool), np.zeros(count, np.int64)
    k = min(neighbours, count - 1)
    _, index = cKDTree(positions).query(positions, k + 1)
    others = displacement[index[:, 1:]]  # (M, k, D)
    median = np.median(others, axis=1)
    keep = np.linalg.norm(displacement - median, axis=1) <= tolerance
    agreeing = (np.linalg.norm(others - displacement[:, None], axis=2) <= tolerance).sum(axis=1)
    return keep, agreeing


def _consensus_3d(
    source: np.ndarray, target: np.ndarray, views: np.ndarray, neighbours: int, tolerance: float
) -> tuple[np.ndarray, np.ndarray]:
    """keep (M,) bool and support (M,) int (distinct views, its own included, of the agreeing neighbours within
    `tolerance` of its 3D displacement)."""
    count = len(source)
    if count == 0:
        return np.zeros(0, bool), np.zeros(0, np.int64)
    keep, _ = _consensus(source, target - source, neighbours, tolerance)
    k = min(neighbours, count - 1)
    support = np.ones(count, np.int64)
    if k > 0:
        _, index = cKDTree(source).query(source, k + 1)
        displacement = target - source
        agree = np.linalg.norm(displacement[index] - displacement[:, None], axis=2) <= tolerance
        near = np.linalg.norm(source[index] - source[:, None], axis=2) <= 4 * tolerance
        view_of = np.where(agree & near, views[index], -1)
        support = np.array([len(set(row[row >= 0].tolist())) for row in view_of])
    if len(set(views.tolist())) > 1:
        keep &= support >= 2  # seen consistently in at least two views
    return keep, support


def _thin(points: np.ndarray, support: np.ndarray, spacing: float) -> np.ndarray:
    """Indices of a subset at least `spacing` apart, best supported first (greedy non-maximum suppression)."""
    order = np.argsort(-support, kind="stable")
    chosen: list[int] = []
    if len(points) == 0:
        return np.zeros(0, np.int64)
    tree = cKDTree(points)
    taken = np.zeros(len(points), bool)
    for i in order:
        if taken[i]:
            continue
        chosen.append(int(i))
        taken[tree.query_ball_point(points[i], spacing)] = True
    return np.array(chosen, np.int64)


# --- coverage -------------------------------------------------------------------------------------------------------
def _fill(mesh, existing: np.ndarray, count: int, spacing: float, rng: np.random.Generator) -> np.ndarray:
    """Up to `count` surface points by farthest-point sampling, starting from `existing`, stopping when the next one
    would be nearer than `spacing` to the others."""
    if count <= 0:
        return np.zeros((0, 3))
    candidates = _surface_samples(mesh, 20_000, rng)
    distance = np.full(len(candidates), np.inf)
    if len(existing):
        distance, _ = cKDTree(existing).query(candidates)
    chosen = []
    for _ in range(count):
        best = int(np.argmax(distance))
        if distance[best] < spacing:
            break
        chosen.append(best)
        distance = np.minimum(distance, np.linalg.norm(candidates - candidates[best], axis=1))
    return candidates[chosen].reshape(-1, 3)


def _surface_samples(mesh, count: int, rng: np.random.Generator) -> np.ndarray:
    """`count` points uniformly over the surface area."""
    return sample_surface(mesh, count, rng)


def _fill_partners(
    points: np.ndarray, feature_source: np.ndarray, feature_target: np.ndarray, source_proxy, target_proxy,
    radius: float,
) -> tuple[np.ndarray, list[str]]:  # fmt: skip
    """Partners of coverage samples: the bounding-sphere proposal, corrected by the feature pairs' residuals
    against their own bounding-sphere proposals (Gaussian kernel of width `radius`, shrunk towards no correction
    where few features are near), put on the target surface. origin "interpolated" where a feature pair lies
    within 2 `radius`, else "sphere"."""
    if len(points) == 0:
        return np.zeros((0, 3)), []
    partners, _ = propose_partners(points, source_proxy, target_proxy)
    near = np.zeros(len(points), bool)
    if len(feature_source):
        proposed, _ = propose_partners(feature_source, source_proxy, target_proxy)
        residual = feature_target - proposed
        k = min(16, len(feature_source))
        distance, index = cKDTree(feature_source).query(points, k)
        distance, index = distance.reshape(len(points), k), index.reshape(len(points), k)
        weight = np.exp(-0.5 * (distance / radius) ** 2)
        correction = np.einsum("mk,mkd->md", weight, residual[index]) / (1.0 + weight.sum(axis=1, keepdims=True))
        near = distance[:, 0] <= 2 * radius
        partners[near], _ = closest_points(target_proxy, partners[near] + correction[near])
    return partners, ["interpolated" if n else "sphere" for n in near]
