"""Per-view 2D morphs (seed 001, section 4.2): the 3D pairs projected into one view of two aligned lumigraphs,
triangulated in each target's image, and colour and depth warped by the same dense map and blended.

`prepare_view` (once per view): project the pairs with K_i; depth test against D_i: a pair is visible in both
targets, in the source only, in the target only, or in neither (discarded); a Delaunay triangulation of each
target's visible points plus fixed border points just outside the image, so the whole image is covered.
`morph_view` (per view and α): every vertex moves to (1 − α) s + α t (s, t: its pair's projections in the source
and target image, also where the other target does not see it); each target's image and depth are warped by its
mesh (`pipeline.piecewise_affine`); a pixel is kept only where both targets contribute surface (for 0 < α < 1; at
α = 0 and 1 the source, resp. the target, is kept whole, see `morph_view`'s single_target); colour and depth are
blended (1 − α, α), except where a sample is not on the surface between its triangle's pairs or the two samples are
not partners (outside the depth range of the triangle's pairs, resp. of their partners, by `surface_tolerance`: the
far side seen through a hole, the occluder of a partially occluded pair). Where a mesh folds over itself, the
nearer triangle wins (painter's order by the interpolated vertex depth): the paper's depth test where warped
regions overlap.

Frames: the lumigraphs are aligned, so view i of both has camera K_i; source points are in the source proxy frame,
target points in the target proxy frame, and after alignment both are the cameras' frame.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from scipy.spatial import Delaunay

from pipeline.morph_spec import MorphSpec
from pipeline.piecewise_affine import TriangleWarp, Workspace, barycentric_matrices, rasterize, warp_map
from rig.errors import ConfigError
from rig.geometry.camera import CameraModel

BOTH, SOURCE_ONLY, TARGET_ONLY, DISCARDED = 0, 1, 2, 3
CLASS_NAMES = ("both", "source-only", "target-only", "discarded")
SINGLE_TARGET = ("endpoints", "discard", "dominant")  # what becomes of pixels one target alone covers
MIN_PAIRS = 3
DEPTH_TOLERANCE = 0.01  # relative: a projected point is visible where |D - z| <= 1 % of z (as pipeline.ulr)
SURFACE_TOLERANCE = 0.03  # relative: a sample this far outside its triangle's pair depth range is another surface
_BORDER_MARGIN_PX = 16.0  # border points sit this far outside the image
_BORDER_STEPS = 8  # border points per image side
_FAR_FACTOR = 3.0  # projections more than 3 image sizes outside the image are unusable partners
_RASTER_LIMIT_PX = 15_000.0  # and beyond what the rasterizer's fixed point takes (TriangleWarp: 16384 px)


@dataclass(eq=False)
class MorphMesh:
    """One target's triangulation T^i (source or target side). Vertices: that side's visible pairs, then the
    fixed border points.

    pairs: (V,) int64 pair index into the spec, -1 for border points.
    source_xy, target_xy: (V, 2) float64 the vertex's projection in the source and the target image, pixels.
    source_z, target_z: (V,) float64 the pair's depth along the optical axis in each (NaN for border points).
    triangles: (T, 3) int32, Delaunay in this side's own image, counter-clockwise there.
    content: (T,) bool: the triangle holds surface of this side's depth image (others sample background).
    silhouette: this side's surface outline as (triangle (M,) int64, barycentrics (M, 3)) in its own image, to
        bound where its warped surface can land.
    """

    side: str
    pairs: np.ndarray
    source_xy: np.ndarray
    target_xy: np.ndarray
    source_z: np.ndarray
    target_z: np.ndarray
    triangles: np.ndarray
    content: np.ndarray
    silhouette: tuple[np.ndarray, np.ndarray]

    @property
    def own_xy(self) -> np.ndarray:
        return self.source_xy if self.side == "source" else self.target_xy

    @property
    def features(self) -> int:
        return int(np.sum(self.pairs >= 0))

    def positions(self, alpha: float) -> np.ndarray:
        """(V, 2) float64 vertex positions at α."""
        return (1.0 - alpha) * self.source_xy + alpha * self.target_xy

    def warp(self, alpha: float) -> TriangleWarp:
        """The backward warp at α: output pixels of the morph sample this side's image."""
        depth = (1.0 - alpha) * self.source_z + alpha * self.target_z
        corner_depth = depth[self.triangles]
        known = np.isfinite(corner_depth)
        keys = np.divide(
            np.where(known, corner_depth, 0.0).sum(axis=1),
            known.sum(axis=1),
            out=np.full(len(self.triangles), np.inf),
            where=known.any(axis=1),
        )
        keys[~self.content] = np.inf
        return TriangleWarp(self.positions(alpha), self.own_xy, self.triangles, keys)

    def reach(self, alpha: float, warp: TriangleWarp) -> tuple[float, float, float, float] | None:
        """(x0, y0, x1, y1) bounding box of where this side's surface lands at α (its outline moved with the mesh,
        plus the corners of folded triangles), or None when it has no surface."""
        triangle, weights = self.silhouette
        if len(triangle) == 0:
            return None
        corners = warp.positions[self.triangles[triangle]]  # (M, 3, 2)
        moved = np.einsum("mk,mkd->md", weights, corners)
        folded = warp.folded() & self.content
        if folded.any():
            moved = np.concatenate([moved, warp.positions[self.triangles[folded]].reshape(-1, 2)])
        lo, hi = moved.min(axis=0), moved.max(axis=0)
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


@dataclass(eq=False)
class ViewPairs:
    """The projected pairs of one view and the two triangulations.

    image_size: (width, height). source_xy, target_xy: (N, 2) float64 projections (NaN behind the camera);
    source_z, target_z: (N,) float64 depth along the optical axis; source_visible, target_visible: (N,) bool (the
    depth test); classes: (N,) int8 BOTH / SOURCE_ONLY / TARGET_ONLY / DISCARDED (CLASS_NAMES); source_mesh,
    target_mesh: the triangulations; counts: pairs per class; fallback: why the view is not warped (fewer than
    MIN_PAIRS visible in a target: both images are then cross-dissolved unwarped), or None.
    """

    name: str | None
    image_size: tuple[int, int]
    source_xy: np.ndarray
    target_xy: np.ndarray
    source_z: np.ndarray
    target_z: np.ndarray
    source_visible: np.ndarray
    target_visible: np.ndarray
    classes: np.ndarray
    source_mesh: MorphMesh
    target_mesh: MorphMesh
    counts: dict[str, int]
    fallback: str | None
    _cache: dict = field(default_factory=dict, repr=False)


@dataclass(eq=False)
class ViewMorph:
    """image: (H, W, 3) uint8 BGR; depth: (H, W) float32 along the optical axis, 0 = none; mask: (H, W) bool, the
    pixels where both targets contributed (image and depth are 0 elsewhere); info: counts, fallback, roi, timing."""

    image: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    info: dict


# --- preparation (once per view) ------------------------------------------------------------------------------------
def prepare_view(
    spec: MorphSpec,
    camera: CameraModel,
    source_depth: np.ndarray,
    target_depth: np.ndarray,
    *,
    name: str | None = None,
    depth_tolerance: float = DEPTH_TOLERANCE,
) -> ViewPairs:
    """Project `spec` into the view seen by `camera` and triangulate (see the module doc).

    source_depth, target_depth: (H, W) float32 D_i of the two targets (camera.image_size), 0 or NaN = no surface.
    depth_tolerance: relative; a pair point is visible where the depth image is within that fraction of its depth
    (at the nearest pixel or one of its 8 neighbours, so silhouettes and steep surfaces pass).
    ConfigError (naming the view and which image) for a depth image of the wrong size."""
    where = f"view {name}" if name else "morph view"
    size = camera.image_size
    source_depth = _checked_depth(source_depth, size, f"{where}: source depth image")
    target_depth = _checked_depth(target_depth, size, f"{where}: target depth image")
    source_xy, source_z = camera.project(spec.source_points)
    target_xy, target_z = camera.project(spec.target_points)
    source_visible = _visible(source_xy, source_z, source_depth, depth_tolerance)
    target_visible = _visible(target_xy, target_z, target_depth, depth_tolerance)
    usable = _usable(source_xy, size) & _usable(target_xy, size)
    source_visible &= usable
    target_visible &= usable
    classes = np.full(len(spec), DISCARDED, dtype=np.int8)
    classes[source_visible & target_visible] = BOTH
    classes[source_visible & ~target_visible] = SOURCE_ONLY
    classes[~source_visible & target_visible] = TARGET_ONLY
    counts = {label: int(np.sum(classes == code)) for code, label in enumerate(CLASS_NAMES)}
    counts["pairs"] = len(spec)
    in_source, in_target = int(source_visible.sum()), int(target_visible.sum())
    fallback = None
    if min(in_source, in_target) < MIN_PAIRS:
        fallback = (
            f"{in_source} pair(s) visible in the source and {in_target} in the target image; a triangulation needs "
            f"{MIN_PAIRS} in each: the view is cross-dissolved without warping"
        )
        source_visible = target_visible = np.zeros(len(spec), dtype=bool)
    border = _border_points(size)
    args = (source_xy, target_xy, source_z, target_z, border)
    source_mesh = _mesh("source", np.flatnonzero(source_visible), *args, source_depth)
    target_mesh = _mesh("target", np.flatnonzero(target_visible), *args, target_depth)
    return ViewPairs(
        name,
        size,
        source_xy,
        target_xy,
        source_z,
        target_z,
        source_visible,
        target_visible,
        classes,
        source_mesh,
        target_mesh,
        counts,
        fallback,
    )


def _checked_depth(depth: np.ndarray, size: tuple[int, int], what: str) -> np.ndarray:
    depth = np.asarray(depth)
    if depth.shape != (size[1], size[0]):
        raise ConfigError(
            f"{what} is {depth.shape}, expected {(size[1], size[0])} (the camera's image_size {list(size)}); "
            "render or resize the depth images to the camera's size"
        )
    depth = depth.astype(np.float32, copy=False)
    return np.where(np.isnan(depth), np.float32(0), depth) if np.isnan(depth).any() else depth


def _visible(xy: np.ndarray, z: np.ndarray, depth: np.ndarray, tolerance: float) -> np.ndarray:
    """(N,) bool: in front of the camera, inside the image, and the depth image agrees with z near the point."""
    h, w = depth.shape
    finite = np.isfinite(xy).all(axis=1) & (z > 0)
    col = np.rint(np.where(finite, xy[:, 0], -1)).astype(np.int64)
    row = np.rint(np.where(finite, xy[:, 1], -1)).astype(np.int64)
    inside = finite & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    visible = np.zeros(len(z), dtype=bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            d = depth[np.clip(row + dy, 0, h - 1), np.clip(col + dx, 0, w - 1)]
            visible |= (d > 0) & (np.abs(d - z) <= tolerance * z)
    return visible & inside


def _usable(xy: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(N,) bool: a finite projection no more than _FAR_FACTOR image sizes outside the image and within
    _RASTER_LIMIT_PX of the origin (a partner position the rasterizer can take)."""
    w, h = size
    x, y = xy[:, 0], xy[:, 1]
    finite = np.isfinite(xy).all(axis=1)
    with np.errstate(invalid="ignore"):
        near = (np.abs(x - w / 2) < (0.5 + _FAR_FACTOR) * w) & (np.abs(y - h / 2) < (0.5 + _FAR_FACTOR) * h)
        near &= (np.abs(x) < _RASTER_LIMIT_PX) & (np.abs(y) < _RASTER_LIMIT_PX)
    return finite & near


def _border_points(size: tuple[int, int]) -> np.ndarray:
    """(B, 2) fixed points on a rectangle _BORDER_MARGIN_PX outside the image (corners included)."""
    w, h = size
    left, top = -0.5 - _BORDER_MARGIN_PX, -0.5 - _BORDER_MARGIN_PX
    right, bottom = w - 0.5 + _BORDER_MARGIN_PX, h - 0.5 + _BORDER_MARGIN_PX
    steps = np.linspace(0.0, 1.0, _BORDER_STEPS + 1)[:-1]
    xs, ys = left + steps * (right - left), top + steps * (bottom - top)
    return np.concatenate(
        [
            np.stack([xs, np.full_like(xs, top)], 1),
            np.stack([np.full_like(ys, right), ys], 1),
            np.stack([right - steps * (right - left), np.full_like(xs, bottom)], 1),
            np.stack([np.full_like(ys, left), bottom - steps * (bottom - top)], 1),
        ]
    )


def _mesh(
    side: str,
    pairs: np.ndarray,
    source_xy: np.ndarray,
    target_xy: np.ndarray,
    source_z: np.ndarray,
    target_z: np.ndarray,
    border: np.ndarray,
    depth: np.ndarray,
) -> MorphMesh:
    nan = np.full(len(border), np.nan)
    mesh_source = np.concatenate([source_xy[pairs], border])
    mesh_target = np.concatenate([target_xy[pairs], border])
    own = mesh_source if side == "source" else mesh_target
    triangulation = Delaunay(own)
    triangles = triangulation.simplices.astype(np.int32)
    _, det = barycentric_matrices(own[triangles])
    triangles[det < 0] = triangles[det < 0][:, [0, 2, 1]]  # counter-clockwise in the own image (y down)
    silhouette = _silhouette(triangulation, triangles, det != 0, depth)
    triangles, renumber = triangles[det != 0], np.cumsum(det != 0) - 1
    silhouette = (renumber[silhouette[0]], silhouette[1])
    has_feature = (triangles < len(pairs)).any(axis=1)
    content = has_feature.copy()
    if len(silhouette[0]):
        content[np.unique(silhouette[0])] = True
    return MorphMesh(
        side,
        np.concatenate([pairs, np.full(len(border), -1)]).astype(np.int64),
        mesh_source,
        mesh_target,
        np.concatenate([source_z[pairs], nan]),
        np.concatenate([target_z[pairs], nan]),
        triangles,
        content,
        silhouette,
    )


def _silhouette(
    triangulation: Delaunay, triangles: np.ndarray, good: np.ndarray, depth: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The outline of the surface (dilated by 2 px: the reach of a bilinear tap plus the half pixel from a pixel
    centre to its square's edge) as triangle ids (rows of `triangles`, the oriented simplices of `triangulation`;
    only `good` ones) and barycentrics there."""
    surface = cv2.dilate((depth > 0).astype(np.uint8), np.ones((5, 5), np.uint8))
    contours, _ = cv2.findContours(surface, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return np.zeros(0, np.int64), np.zeros((0, 3))
    outline = np.concatenate([c.reshape(-1, 2) for c in contours]).astype(np.float64)
    # locate the outline pixels with the rasterizer (Delaunay.find_simplex walks slowly from a far start)
    x0, y0 = (int(v) for v in outline.min(axis=0))
    x1, y1 = (int(v) + 1 for v in outline.max(axis=0))
    own = triangulation.points
    tid = rasterize(TriangleWarp(own, own, triangles), (x0, y0, x1, y1))
    simplex = tid[outline[:, 1].astype(np.int64) - y0, outline[:, 0].astype(np.int64) - x0].astype(np.int64)
    keep = simplex < len(triangles)
    keep[keep] = good[simplex[keep]]
    triangle = simplex[keep]
    L, _ = barycentric_matrices(own[triangles[triangle]])
    homogeneous = np.concatenate([outline[keep], np.ones((int(keep.sum()), 1))], axis=1)
    return triangle, np.einsum("mkj,mj->mk", L, homogeneous)


# --- the morph at one α -----------------------------------------------------------------------------------------------
_THREAD = threading.local()
_POOL: ThreadPoolExecutor | None = None


def morph_view(
    pairs: ViewPairs,
    source_image: np.ndarray,
    source_depth: np.ndarray,
    target_image: np.ndarray,
    target_depth: np.ndarray,
    alpha: float,
    *,
    single_target: str = "endpoints",
    threads: int | None = None,
    surface_tolerance: float | None = SURFACE_TOLERANCE,
) -> ViewMorph:
    """The 2D morph of one view at α in [0, 1] (see the module doc).

    source_image, target_image: (H, W, 3) uint8 BGR C_i; source_depth, target_depth: (H, W) float32 D_i, 0 = none.
    single_target: what becomes of a pixel only one target contributes to. "discard": dropped (the paper's rule,
    at every α); "endpoints" (default): dropped for 0 < α < 1, kept at α = 0 from the source and at α = 1 from the
    target, so the end stages are the two targets whole (under "discard" a source region the target lacks, such as
    a torus's hole, is missing already at α = 0); "dominant": kept from the source for α < 0.5 and from the target
    for α > 0.5.
    threads: warp the two targets in parallel threads (default: when OpenCV may use more than one thread, i.e. not
    inside an executor worker). The images are packed once per ViewPairs and kept while the same arrays are passed
    again (every stage of a view): pass new arrays, not the old ones changed in place.
    ConfigError (naming the view and the image) for an image or depth of the wrong size or type."""
    started = time.perf_counter()
    if not 0.0 <= alpha <= 1.0:
        raise ConfigError(f"α must lie in [0, 1], got {alpha}")
    if single_target not in SINGLE_TARGET:
        raise ConfigError(f"single_target must be one of {list(SINGLE_TARGET)}, got {single_target!r}")
    keep_source, keep_target = {
        "discard": (False, False),
        "endpoints": (alpha == 0.0, alpha == 1.0),
        "dominant": (alpha < 0.5, alpha > 0.5),
    }[single_target]
    width, height = pairs.image_size
    where = f"view {pairs.name}" if pairs.name else "morph view"
    packed = [
        _packed(pairs, "source", source_image, source_depth, where),
        _packed(pairs, "target", target_image, target_depth, where),
    ]
    meshes = (pairs.source_mesh, pairs.target_mesh)
    warps = [mesh.warp(alpha) for mesh in meshes]
    reaches = [mesh.reach(alpha, warp) for mesh, warp in zip(meshes, warps, strict=True)]
    roi = _roi(reaches, (keep_source, keep_target), width, height)
    image = np.zeros((height, width, 3), np.uint8)
    depth = np.zeros((height, width), np.float32)
    mask = np.zeros((height, width), bool)
    info: dict[str, Any] = {
        "view": pairs.name,
        "alpha": float(alpha),
        "pairs": dict(pairs.counts),
        "fallback": pairs.fallback,
        "single_target": single_target,
        "roi": list(roi),
        "triangles": {m.side: len(m.triangles) for m in meshes},
        "folded_triangles": {m.side: int(w.folded().sum()) for m, w in zip(meshes, warps, strict=True)},
        "contributing": {"source": 0, "target": 0},
        "mask_pixels": 0,
    }
    if roi[2] > roi[0] and roi[3] > roi[1]:
        jobs = [(warps[k], roi, packed[k], surface_tolerance, meshes[k].side) for k in range(2)]
        parallel = threads if threads is not None else (2 if cv2.getNumThreads() > 1 else 1)
        if parallel > 1:
            sides = list(_pool().map(lambda job: _warp_side(*job), jobs))
        else:
            sides = [_warp_side(*job) for job in jobs]
        (colour_s, depth_s, valid_s, bounds_s), (colour_t, depth_t, valid_t, bounds_t) = sides
        keep = cv2.bitwise_and(valid_s, valid_t)  # uint8 255 / 0
        if surface_tolerance is not None:
            both = cv2.countNonZero(keep)
            # each mesh says, per triangle, how deep its own sample should lie if it is on the surface between the
            # pairs, and how deep its partner in the other target (the pairs' partner depths): where the own sample
            # is not (the far side seen through a hole), or the other target's sample is not (the partner is
            # occluded there and the other target shows its occluder), the pixel is not kept
            for (low, high), own, other in ((bounds_s, depth_s, depth_t), (bounds_t, depth_t, depth_s)):
                keep = cv2.bitwise_and(keep, cv2.inRange(cv2.merge([own, other]), low, high))
            info["range_rejected"] = both - cv2.countNonZero(keep)
        colour = cv2.addWeighted(colour_s, 1.0 - alpha, colour_t, alpha, 0.0)
        blend_depth = cv2.addWeighted(depth_s, 1.0 - alpha, depth_t, alpha, 0.0)
        blended = keep.copy()
        for kept, valid, own_colour, own_depth in (
            (keep_source, valid_s, colour_s, depth_s),
            (keep_target, valid_t, colour_t, depth_t),
        ):
            if kept:  # pixels of this target not blended (it alone covers them): its own colour and depth
                alone = cv2.bitwise_and(valid, cv2.bitwise_not(blended))
                cv2.copyTo(own_colour, alone, colour)
                cv2.copyTo(own_depth, alone, blend_depth)
                keep = cv2.bitwise_or(keep, alone)
        x0, y0, x1, y1 = roi
        # written straight into the (zeroed) full-size outputs' roi; masked pixels only
        cv2.copyTo(cv2.cvtColor(colour, cv2.COLOR_BGRA2BGR), keep, image[y0:y1, x0:x1])
        cv2.bitwise_and(blend_depth, blend_depth, dst=depth[y0:y1, x0:x1], mask=keep)
        np.not_equal(keep, 0, out=mask[y0:y1, x0:x1])
        info["contributing"] = {"source": cv2.countNonZero(valid_s), "target": cv2.countNonZero(valid_t)}
        info["mask_pixels"] = cv2.countNonZero(keep)
    info["seconds"] = time.perf_counter() - started
    return ViewMorph(image, depth, mask, info)


def _pool() -> ThreadPoolExecutor:
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(2, thread_name_prefix="morph2d")
    return _POOL


def _workspace() -> Workspace:
    if not hasattr(_THREAD, "workspace"):
        _THREAD.workspace = Workspace()
    return _THREAD.workspace


def _packed(pairs: ViewPairs, side: str, image: np.ndarray, depth: np.ndarray, where: str) -> tuple:
    """(BGRA uint8 with alpha 255 on surface pixels, depth float32 with NaN as 0), cached per ViewPairs while the
    same arrays are passed."""
    cached = pairs._cache.get(side)
    if cached is not None and cached[0] is image and cached[1] is depth:
        return cached[2]
    width, height = pairs.image_size
    image = np.asarray(image)
    if image.shape != (height, width, 3) or image.dtype != np.uint8:
        raise ConfigError(
            f"{where}: {side} image is {image.shape} {image.dtype}, expected {(height, width, 3)} uint8 BGR "
            f"(the camera's image_size {[width, height]})"
        )
    surface = _checked_depth(depth, (width, height), f"{where}: {side} depth image")
    bgra = np.empty((height, width, 4), np.uint8)
    bgra[..., :3] = image
    bgra[..., 3] = np.where(surface > 0, np.uint8(255), np.uint8(0))
    mesh = pairs.source_mesh if side == "source" else pairs.target_mesh
    own_z, other_z = (mesh.source_z, mesh.target_z) if side == "source" else (mesh.target_z, mesh.source_z)
    value = (bgra, np.ascontiguousarray(surface), _depth_ranges(mesh, own_z, other_z))
    pairs._cache[side] = (image, depth, value)
    return value


def _roi(reaches: list, kept: tuple[bool, bool], width: int, height: int) -> tuple[int, int, int, int]:
    """The output pixels that can be kept: where both targets' surfaces may land (the intersection of their
    boxes), grown to the whole box of a target whose lone pixels are kept; 2 px margin."""
    boxes = []
    if all(r is not None for r in reaches):
        lo = (max(r[0] for r in reaches), max(r[1] for r in reaches))
        hi = (min(r[2] for r in reaches), min(r[3] for r in reaches))
        if hi[0] > lo[0] and hi[1] > lo[1]:
            boxes.append((*lo, *hi))
    boxes += [r for r, k in zip(reaches, kept, strict=True) if k and r is not None]
    if not boxes:
        return (0, 0, 0, 0)
    x0 = max(min(b[0] for b in boxes) - 2.0, 0.0)
    y0 = max(min(b[1] for b in boxes) - 2.0, 0.0)
    x1 = min(max(b[2] for b in boxes) + 3.0, float(width))
    y1 = min(max(b[3] for b in boxes) + 3.0, float(height))
    if x1 <= x0 or y1 <= y0:
        return (0, 0, 0, 0)
    return (int(np.floor(x0)), int(np.floor(y0)), int(np.ceil(x1)), int(np.ceil(y1)))


def _depth_ranges(mesh: MorphMesh, *depths: np.ndarray) -> np.ndarray:
    """(T + 1, 2 C) float32 for C vertex depths (V,) (this side's own pair depths, then the partners'): per
    triangle the least of its three corner depths of each, then the greatest of each; 0 for triangles with a
    border point (no depth there) and in the last row (pixels no triangle covers)."""
    count = len(mesh.triangles)
    table = np.zeros((count + 1, 2 * len(depths)), np.float32)
    if count:
        corners = np.stack([z[mesh.triangles] for z in depths], axis=-1)  # (T, 3, C)
        known = (np.isfinite(corners) & (corners > 0)).all(axis=(1, 2))
        table[:count][known] = np.concatenate([corners.min(axis=1), corners.max(axis=1)], axis=1)[known]
    return table


def _warp_side(
    warp: TriangleWarp,
    roi: tuple[int, int, int, int],
    packed: tuple,
    surface_tolerance: float | None = None,
    slot: str = "",
) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray] | None]:
    """Warp one target's colour and depth into the roi: (BGRA (h, w, 4) uint8, depth (h, w) float32, contributes
    (h, w) uint8 255/0, bounds). A pixel contributes where at least half of its bilinear sample's weight falls on
    surface; its depth is the bilinear depth over the surface taps alone (no mixing with the background's 0).
    bounds (with a surface_tolerance): (low, high), each (h, w, 2) float32, the depth range (widened by the
    tolerance) of the triangle each pixel's map came from, for this side's sample (channel 0) and for its partner
    in the other target (channel 1); ±inf where unknown. They live in this thread's workspace under `slot`."""
    bgra, surface, ranges = packed
    space = _workspace()
    warped = warp_map(warp, roi, space)  # this thread's buffers: used up before its next call
    coords = warped.map
    # float maps: measured faster here than cv2.convertMaps to fixed point plus the fixed-point remap
    colour = cv2.remap(bgra, coords, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    depth = cv2.remap(surface, coords, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    weight = cv2.extractChannel(colour, 3)  # (4-channel cv2.inRange measured 5x slower than this)
    valid = cv2.compare(weight, 255, cv2.CMP_EQ)  # alpha 255: every tap on the surface
    points = cv2.findNonZero(cv2.inRange(weight, 1, 254))  # (x, y) rows; far faster than np.flatnonzero
    if points is not None:
        points = points.reshape(-1, 2)
        partial = points[:, 1].astype(np.int64) * weight.shape[1] + points[:, 0]
        share, renormalised = _surface_taps(surface, coords.reshape(-1, 2)[partial])
        valid.reshape(-1)[partial] = np.where(share >= 0.5, np.uint8(255), np.uint8(0))
        depth.reshape(-1)[partial] = renormalised
    bounds = None
    if surface_tolerance is not None:
        # looked up by the triangle each output pixel's map came from, as (channel 0, channel 1) pairs of float32
        # in one float64 word: one gather per bound
        unknown = ranges[:, 0] <= 0
        low = ranges[:, :2] * np.float32(1 - surface_tolerance)
        high = ranges[:, 2:] * np.float32(1 + surface_tolerance)
        low[unknown], high[unknown] = -np.inf, np.inf
        h, w = coords.shape[:2]
        bounds = (space.get(slot + "low", (h, w, 2), np.float32), space.get(slot + "high", (h, w, 2), np.float32))
        for table, out in zip((low, high), bounds, strict=True):
            words = np.ascontiguousarray(table).view(np.float64).reshape(-1)
            np.take(words, warped.triangle, out=out.view(np.float64).reshape(h, w), mode="clip")
    return colour, depth, valid, bounds


def _surface_taps(surface: np.ndarray, coords: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """At sample positions (M, 2): the bilinear weight on surface pixels (M,) and the bilinear depth over the
    surface taps only (M,) (0 where there are none)."""
    h, w = surface.shape
    x0 = np.floor(coords[:, 0]).astype(np.int64)
    y0 = np.floor(coords[:, 1]).astype(np.int64)
    fx = coords[:, 0] - x0
    fy = coords[:, 1] - y0
    share = np.zeros(len(coords))
    total = np.zeros(len(coords))
    for dy, wy in ((0, 1 - fy), (1, fy)):
        for dx, wx in ((0, 1 - fx), (1, fx)):
            x, y = x0 + dx, y0 + dy
            inside = (x >= 0) & (x < w) & (y >= 0) & (y < h)
            d = np.where(inside, surface[np.clip(y, 0, h - 1), np.clip(x, 0, w - 1)], 0.0)
            weight = wx * wy * (d > 0)
            share += weight
            total += weight * d
    return share, np.divide(total, share, out=np.zeros_like(total), where=share > 0)
