"""Dense backward maps of piecewise-affine warps, for the 2D morphs (seed 001, section 4.2).

A warp is a triangle mesh whose vertices sit at `positions` in the output image and at `samples` in the input
image; an output pixel centre p inside triangle t samples the input at A_t (x, y, 1), the affine map that takes the
triangle's output corners to its sample corners. `warp_map` gives the (h, w, 2) float32 map `cv2.remap` takes.

How, and why this way: the triangle id of every pixel is rasterized with `cv2.fillConvexPoly` (vertices in 1/16 px
fixed point), then the six affine coefficients are gathered per pixel as three float64 words (each holding the x and
y coefficient as two float32), so the map is formed by contiguous (h, w, 2) arithmetic into reused buffers
(`Workspace`: a fresh 16 MB array costs milliseconds of page faults on the VM). Six float32 gathers took about
twice as long; a coarse node grid with bilinear interpolation in between is cheaper still but errs by up to ~1 px
near the edges of noisy meshes (measured: 99th percentile 0.3 px at 1 px vertex noise, 8 px cells).

Overlaps (a mesh folding over itself as its vertices move) are resolved by the painter's algorithm: when any
triangle is folded, triangles are drawn from the farthest to the nearest `keys` value, so the nearest triangle owns
a pixel (a per-triangle depth test). OpenCV's fill also takes pixels up to ~0.5 px outside a triangle's edges, so a
pixel by an edge may take the neighbour's map; the map is continuous there, so that moves the sample by at most
(0.5 px) x (the jump in slope between the two). Without folds the steepest triangles (slivers) are drawn first, so
such boundary pixels go to the better-conditioned neighbour.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

OUTSIDE = -1e6  # map value of pixels no triangle covers: samples outside any image (remap's border value)
_SHIFT = 4  # fractional bits of the fixed-point vertex coordinates given to fillConvexPoly
_LIMIT_PX = 2**14  # |coordinate| OpenCV's drawing code handles with _SHIFT fractional bits, with margin


@dataclass(frozen=True, eq=False)
class TriangleWarp:
    """A piecewise-affine warp.

    positions: (V, 2) float64 vertex positions in the output image, pixels (x, y), pixel centres at integers;
        |x|, |y| < 16384.
    samples: (V, 2) float64 where each vertex samples the input image, pixels.
    triangles: (T, 3) int32 vertex indices (any orientation; a triangle oriented against the majority is folded).
    keys: (T,) float64 depth order, smaller = nearer, inf = behind everything; None = no order.
    """

    positions: np.ndarray
    samples: np.ndarray
    triangles: np.ndarray
    keys: np.ndarray | None = None
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        if len(self.positions) and np.abs(self.positions).max() >= _LIMIT_PX:
            raise ValueError(f"warp vertex positions must lie within ±{_LIMIT_PX} px")

    @property
    def barycentric(self) -> tuple[np.ndarray, np.ndarray]:
        """(T, 3, 3) float64 L with barycentric (l0, l1, l2) = L @ (x, y, 1) of an output point, and (T,) float64
        twice the signed area in the output image (0 for degenerate triangles, whose L is 0)."""
        if "barycentric" not in self._cache:
            self._cache["barycentric"] = barycentric_matrices(self.positions[self.triangles])
        return self._cache["barycentric"]

    @property
    def affine(self) -> np.ndarray:
        """(T, 2, 3) float64 A: an output point p in triangle t samples the input at A[t] @ (x, y, 1)."""
        if "affine" not in self._cache:
            L, _ = self.barycentric
            S = self.samples[self.triangles].transpose(0, 2, 1)  # (T, 2, 3): columns are the sample corners
            self._cache["affine"] = S @ L
        return self._cache["affine"]

    def folded(self) -> np.ndarray:
        """(T,) bool: triangles turned over against the majority orientation, or degenerate."""
        if "folded" not in self._cache:
            _, det = self.barycentric
            majority = 1.0 if np.count_nonzero(det > 0) >= np.count_nonzero(det < 0) else -1.0
            self._cache["folded"] = det * majority <= 0
        return self._cache["folded"]


def barycentric_matrices(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For triangles with corners (T, 3, 2): L (T, 3, 3) with barycentrics = L @ (x, y, 1), and twice the signed
    area (T,); degenerate triangles (area below 1e-12 of their extent squared) get L = 0 and area 0."""
    p = np.asarray(corners, dtype=np.float64)
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    extent = np.abs(p).max(axis=(1, 2), initial=0.0) + 1.0
    good = np.abs(det) > 1e-12 * extent * extent
    inv = np.divide(1.0, det, out=np.zeros_like(det), where=good)
    L = np.zeros((len(det), 3, 3))
    # l1 = (e2y (x - p0x) - e2x (y - p0y)) / det;  l2 = (e1x (y - p0y) - e1y (x - p0x)) / det;  l0 = 1 - l1 - l2
    L[:, 1, 0], L[:, 1, 1] = e2[:, 1] * inv, -e2[:, 0] * inv
    L[:, 1, 2] = -(L[:, 1, 0] * p[:, 0, 0] + L[:, 1, 1] * p[:, 0, 1])
    L[:, 2, 0], L[:, 2, 1] = -e1[:, 1] * inv, e1[:, 0] * inv
    L[:, 2, 2] = -(L[:, 2, 0] * p[:, 0, 0] + L[:, 2, 1] * p[:, 0, 1])
    L[:, 0] = -L[:, 1] - L[:, 2]
    L[:, 0, 2] += 1.0
    L[~good] = 0.0
    return L, np.where(good, det, 0.0)


@dataclass(eq=False)
class WarpMap:
    """map: (h, w, 2) float32 input sample positions (x, y) of the output pixels of `roi`, OUTSIDE where no
    triangle covers a pixel. roi: (x0, y0, x1, y1), the half-open pixel ranges [x0, x1) x [y0, y1) of the output
    image. stats: triangles, folded (count), uncovered (pixels). triangle: (h, w) intp the triangle whose map each
    pixel took (`rasterize`: len(triangles) where none; for per-triangle lookups with np.take), None for an empty
    roi."""

    map: np.ndarray
    roi: tuple[int, int, int, int]
    stats: dict
    triangle: np.ndarray | None = None


class Workspace:
    """Reusable scratch arrays. A fresh 16 MB array costs ~4-16 ms of page faults on the 2-core VM, more than the
    arithmetic done in it, so per-pixel stages write into buffers kept here. Not thread-safe: one per thread."""

    def __init__(self) -> None:
        self._buffers: dict[str, np.ndarray] = {}

    def get(self, name: str, shape: tuple[int, ...], dtype: type) -> np.ndarray:
        """A C-contiguous array of `shape` and `dtype` (contents undefined), valid until `name` is asked for again."""
        dtype = np.dtype(dtype)
        size = int(np.prod(shape)) * dtype.itemsize
        buffer = self._buffers.get(name)
        if buffer is None or buffer.nbytes < size:
            buffer = self._buffers[name] = np.empty(max(size, 1), dtype=np.uint8)
        return buffer[:size].view(dtype).reshape(shape)


def rasterize(warp: TriangleWarp, roi: tuple[int, int, int, int], out: np.ndarray | None = None) -> np.ndarray:
    """(h, w) int32 triangle id of every pixel centre of `roi`, len(triangles) where none covers it. Degenerate
    triangles are skipped; with folds, nearer (smaller key) triangles are drawn over farther ones; without, the
    steeper maps first. A pixel within ~0.5 px of an edge may take the neighbour across it. `out`: an (h, w)
    int32 C-contiguous array to draw into."""
    x0, y0, x1, y1 = roi
    count = len(warp.triangles)
    shape = (max(y1 - y0, 0), max(x1 - x0, 0))
    tid = np.empty(shape, dtype=np.int32) if out is None else out
    tid.fill(count)
    if tid.size == 0 or count == 0:
        return tid
    _, det = warp.barycentric
    order = np.flatnonzero(det != 0)
    if warp.folded().any() and warp.keys is not None:
        keys = np.where(np.isnan(warp.keys), np.inf, warp.keys)
        order = order[np.argsort(-keys[order], kind="stable")]  # farthest first, nearest drawn last
    else:
        # OpenCV fills up to ~0.5 px past a triangle's edges; draw the steepest maps (slivers) first so that
        # their better-conditioned neighbours own the shared boundary pixels
        slope = np.linalg.norm(warp.affine[order, :, :2], axis=(1, 2))
        order = order[np.argsort(-slope, kind="stable")]
    fixed = np.round((warp.positions - (x0, y0)) * (1 << _SHIFT)).astype(np.int32)
    polygons = fixed[warp.triangles]
    for t in order.tolist():
        cv2.fillConvexPoly(tid, polygons[t], t, lineType=cv2.LINE_8, shift=_SHIFT)
    return tid


def warp_map(
    warp: TriangleWarp, roi: tuple[int, int, int, int], workspace: Workspace | None = None, slot: str = ""
) -> WarpMap:
    """The dense backward map of `warp` over the output pixels of `roi` (see the module doc). With a `workspace`
    the map and the triangle ids live in its buffers `slot + "map"` and `slot + "index"` (valid until the next call
    with that slot)."""
    x0, y0, x1, y1 = roi
    h, w = max(y1 - y0, 0), max(x1 - x0, 0)
    space = workspace if workspace is not None else Workspace()
    tid = rasterize(warp, roi, space.get(slot + "tid", (h, w), np.int32))
    count = len(warp.triangles)
    stats = {"triangles": count, "folded": int(warp.folded().sum()) if count else 0}
    result = space.get(slot + "map", (h, w, 2), np.float32)
    if tid.size == 0:
        return WarpMap(result, roi, stats)
    # Coefficient table, one row per triangle plus the "uncovered" row: for k = x, y, 1 the (x, y) output pair as
    # two float32 in one float64 word, so one gather fetches both map channels' coefficient.
    table = np.zeros((count + 1, 3, 2), dtype=np.float32)
    table[:count] = warp.affine.transpose(0, 2, 1)
    table[count, 2] = OUTSIDE
    words = table.view(np.float64).reshape(count + 1, 3)
    index = space.get(slot + "index", (h, w), np.intp)
    np.copyto(index, tid)
    pairs = result.view(np.float64).reshape(h, w)
    np.take(np.ascontiguousarray(words[:, 0]), index, out=pairs, mode="clip")
    result *= _columns(x0, w)  # (1, w, 2): rows broadcast, so no full-size grid is read
    term = space.get(slot + "term", (h, w, 2), np.float32)
    np.take(np.ascontiguousarray(words[:, 1]), index, out=term.view(np.float64).reshape(h, w), mode="clip")
    term *= np.arange(y0, y1, dtype=np.float32)[:, None, None]
    result += term
    np.take(np.ascontiguousarray(words[:, 2]), index, out=term.view(np.float64).reshape(h, w), mode="clip")
    result += term
    stats["uncovered"] = int(np.count_nonzero(tid == count))
    return WarpMap(result, roi, stats, index)


def _columns(x0: int, width: int) -> np.ndarray:
    """(1, width, 2) float32: both channels the x coordinate of the columns from x0 on."""
    x = np.arange(x0, x0 + width, dtype=np.float32)
    return np.repeat(x[:, None], 2, axis=1)[None]
