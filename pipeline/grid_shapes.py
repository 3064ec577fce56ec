"""The prototypes' shapes as one object over the camera grid: S_i at every view from a per-point model of how a
prototype's deviation from the average changes with the camera's grid position, fitted to all views' flows.

A point p of the average light field, seen at pixel x_v(p) = p + A(a -> v)(p) of view v (A: the average's
inter-view correspondence, the model's chained neighbour flows), is seen in prototype i at x_v(p) + S_i^v(x_v(p)).
On a planar camera array the deviation is, to first order in the camera's offset, affine in the grid position:

    S_i^v(x_v(p)) = s_i(p) + (col_v - col_a) * g_i(p) + (row_v - row_a) * h_i(p)

s_i(p) is the prototype's 2D deviation at the anchor view a, g_i and h_i (px per grid step) its change along the
columns and rows: the prototype's disparity relative to the average's (a point 5 mm nearer than the average's moves
~0.2 px per camera step at 320x240 on the sim rig), plus the first-order effect of the cameras' toe-in. For each
anchor view the three fields are fitted per pixel by weighted least squares to the per-view (DIS) flows of every
view, sampled along A; the anchor's stored shape is s_i. Each view's S_i is so an average over the grid's views of
the independent flows, and neighbouring views' shapes differ by the fitted disparity term (plus what the average's
chained correspondences disagree by), not by the per-view flows' independent errors (~1.1-1.4 px median between
neighbours on the default rig, docs/pipeline.md).

Weights: view v counts at p by the average's mask there (the point is on the person in v), inside the frame, and
by exp(-d^2 / 2 sigma^2) of its grid distance d from the anchor (the first-order model and the chained
correspondences hold best near the anchor); the anchor's own flow always counts (so p outside every mask keeps its
flow), and a small ridge pulls g and h to 0 where few views see p.

`shape_consistency` measures the property: S_i at view k carried along the average's correspondence to a
neighbouring view l, minus S_i at l (px), its median over the prototypes' pixels inside both silhouettes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.executor import release_pages
from pipeline.stacks import deviation_gram, slot_hashes
from pipeline.warp import pixel_grid2, sample

# (d_row, d_col) of the 8 neighbours a view keeps the average's flows to (the model's interview.npy order)
NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))
DEFAULT_SIGMA = 2.0  # grid steps
RIDGE = 0.5  # weight of the prior g = h = 0, in views' worth (per grid step squared)
ANCHOR_WEIGHT = 1.0
MIN_VIEW_WEIGHT = 1e-3
BOX_MARGIN_PX = 4
MASK_INSIDE = 0.5


def _position(view: str) -> tuple[int, int]:
    row, col = view[1:].split("c")
    return int(row), int(col)


def path_flows_from(
    interview: np.ndarray, views: Sequence[str], anchor: str, box: tuple[int, int, int, int] | None = None
) -> dict[str, np.ndarray]:
    """The average's correspondence from view `anchor` to every view: {view: (H, W, 2) float32 flow} chained
    through the neighbour flows `interview` (V, 8, H, W, 2) (NEIGHBOURS order), diagonal steps first, then straight
    (the chains of `LightFieldModel.path_flow`). box (y0, y1, x0, x1): only the anchor's pixels inside it (the
    flows are then (y1 - y0, x1 - x0, 2), in full-frame pixel units)."""
    index = {v: i for i, v in enumerate(views)}
    ar, ac = _position(anchor)
    h, w = interview.shape[2:4]
    y0, y1, x0, x1 = box if box is not None else (0, h, 0, w)
    flows: dict[tuple[int, int], np.ndarray] = {(ar, ac): np.zeros((y1 - y0, x1 - x0, 2), np.float32)}
    grid = pixel_grid2(h, w)[y0:y1, x0:x1]
    positions = sorted((_position(v) for v in views), key=lambda p: max(abs(p[0] - ar), abs(p[1] - ac)))
    for r, c in positions:
        if (r, c) in flows:
            continue
        dr, dc = r - ar, c - ac
        # the last step of the chain anchor -> (r, c): straight where the offsets differ in size, else diagonal
        if abs(dr) > abs(dc):
            step = (int(np.sign(dr)), 0)
        elif abs(dc) > abs(dr):
            step = (0, int(np.sign(dc)))
        else:
            step = (int(np.sign(dr)), int(np.sign(dc)))
        previous = (r - step[0], c - step[1])
        before = flows[previous]
        neighbour = np.asarray(interview[index[f"r{previous[0]}c{previous[1]}"], NEIGHBOURS.index(step)])
        flows[r, c] = before + sample_border(neighbour, grid + before)
    return {v: flows[_position(v)] for v in views}


def sample_border(field: np.ndarray, points: np.ndarray) -> np.ndarray:
    """`field` (H, W[, C]) sampled bilinearly at `points` (h, w, 2), the nearest edge value beyond the frame; more
    than 4 channels are sampled in groups of 4 (cv2.remap's limit)."""
    field = np.asarray(field, np.float32)
    points = np.asarray(points, np.float32)
    if field.ndim == 3 and field.shape[2] > 4:
        return np.concatenate([sample_border(field[..., k : k + 4], points) for k in range(0, field.shape[2], 4)], 2)
    out = cv2.remap(field, points, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out[..., None] if field.ndim == 3 and out.ndim == 2 else out


@dataclass(frozen=True)
class GridShapeTask:
    """One anchor view's fit (picklable: the arrays by path, memory-mapped by the worker)."""

    anchor: str
    views: tuple[str, ...]
    shapes_path: Path
    interview_path: Path
    mask_path: Path
    out_path: Path
    sigma: float = DEFAULT_SIGMA
    ridge: float = RIDGE


def fit_anchor(
    shapes: np.ndarray,
    interview: np.ndarray,
    masks: np.ndarray,
    views: Sequence[str],
    anchor: str,
    sigma: float = DEFAULT_SIGMA,
    ridge: float = RIDGE,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """s_i at view `anchor` for every prototype: (n, H, W, 2). shapes (V, n, H, W, 2) the per-view flows S_i^v;
    interview (V, 8, H, W, 2); masks (V, H, W) bool, the average's silhouettes (see the module docstring). out: the
    (n, H, W, 2) array to write (e.g. the model file's slot), else a new float32 one. The prototypes are fitted
    PROTOTYPE_CHUNK at a time, and memory-mapped inputs and `out` have their pages dropped after each chunk: the
    worker's memory is that of one chunk, not of the model."""
    _, n, h, w, _ = shapes.shape
    views = list(views)
    a = views.index(anchor)
    ar, ac = _position(anchor)
    out = np.zeros((n, h, w, 2), np.float32) if out is None else out
    anchor_mask = np.asarray(masks[a])
    ys, xs = np.nonzero(anchor_mask)
    if len(ys) == 0:
        for p0 in range(0, n, PROTOTYPE_CHUNK):
            out[p0 : p0 + PROTOTYPE_CHUNK] = shapes[a, p0 : p0 + PROTOTYPE_CHUNK]
            release_pages(shapes, out, flush=False)
        return out
    y0, y1 = max(0, int(ys.min()) - BOX_MARGIN_PX), min(h, int(ys.max()) + BOX_MARGIN_PX + 1)
    x0, x1 = max(0, int(xs.min()) - BOX_MARGIN_PX), min(w, int(xs.max()) + BOX_MARGIN_PX + 1)
    box_h, box_w = y1 - y0, x1 - x0
    flows = path_flows_from(interview, views, anchor, (y0, y1, x0, x1))
    grid = pixel_grid2(h, w)[y0:y1, x0:x1]
    normal = np.zeros((box_h, box_w, 3, 3), np.float64)
    weights = {}
    ones = np.ones((h, w), np.float32)
    on_person = anchor_mask[y0:y1, x0:x1].astype(np.float32)
    for v, flow in flows.items():
        r, c = _position(v)
        d_row, d_col = r - ar, c - ac
        if v == anchor:
            weight = np.full((box_h, box_w), ANCHOR_WEIGHT, np.float32)
        else:
            distance = max(abs(d_row), abs(d_col))
            fall = np.float32(np.exp(-(distance**2) / (2 * sigma**2)))
            if fall < MIN_VIEW_WEIGHT:
                continue
            points = grid + flow
            mask = sample(np.asarray(masks[views.index(v)], np.float32), points)
            inside = sample(ones, points)
            # on the person in both views (the anchor's flow alone matters off the person)
            weight = fall * (mask > MASK_INSIDE) * (inside > 0.99) * on_person
        design = np.array([1.0, d_col, d_row])
        normal += weight[..., None, None].astype(np.float64) * np.outer(design, design)
        weights[v] = (weight.astype(np.float32), design.astype(np.float32), points if v != anchor else None)
    # where no other view sees p only the anchor's flow is left: g = h = 0 by the ridge (never singular)
    normal[..., 1, 1] += max(ridge, 1e-6)
    normal[..., 2, 2] += max(ridge, 1e-6)
    first = np.linalg.inv(normal)[..., 0, :].astype(np.float32)  # (box_h, box_w, 3): row 0 of the inverse gives s
    terms = []  # per view: (its index, coefficient (box_h, box_w), None for the anchor's own box or its region+maps)
    for v, (weight, design, points) in weights.items():
        coefficient = weight * (first @ design)
        if not coefficient.any():
            continue
        if points is None:
            terms.append((views.index(v), coefficient, None))
            continue
        # only the part of view v the points reach is read; one remap per prototype (contiguous 2-channel fields)
        (px0, py0), (px1, py1) = np.floor(points.min(axis=(0, 1))), np.ceil(points.max(axis=(0, 1)))
        cx0, cy0 = int(np.clip(px0 - 1, 0, w - 1)), int(np.clip(py0 - 1, 0, h - 1))
        cx1, cy1 = int(np.clip(px1 + 2, cx0 + 1, w)), int(np.clip(py1 + 2, cy0 + 1, h))
        local = np.ascontiguousarray(points - np.array([cx0, cy0], np.float32))
        maps = cv2.convertMaps(local, None, cv2.CV_16SC2)  # fixed point (1/32 px): twice as fast
        terms.append((views.index(v), coefficient, ((cy0, cy1, cx0, cx1), maps)))
    for p0 in range(0, n, PROTOTYPE_CHUNK):
        p1 = min(n, p0 + PROTOTYPE_CHUNK)
        # outside the anchor's silhouette (its box) only its own flow counts
        chunk = np.array(shapes[a, p0:p1], np.float32)
        fitted = np.zeros((p1 - p0, box_h, box_w, 2), np.float32)
        for k, coefficient, region in terms:
            if region is None:
                fitted += np.asarray(shapes[k, p0:p1, y0:y1, x0:x1], np.float32) * coefficient[None, ..., None]
                continue
            (cy0, cy1, cx0, cx1), (map1, map2) = region
            part = np.asarray(shapes[k, p0:p1, cy0:cy1, cx0:cx1], np.float32)
            # each view's part is read once a chunk: the worker holds one view's part of one chunk (reading all
            # 48 views' parts before dropping them held 390 MiB of the file at 10 subjects, measured)
            release_pages(shapes, flush=False)
            for i in range(p1 - p0):
                sampled = cv2.remap(part[i], map1, map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                fitted[i] += sampled * coefficient[..., None]
        chunk[:, y0:y1, x0:x1] = fitted
        out[p0:p1] = chunk
        release_pages(shapes, out, flush=False)  # fit_anchor_task flushes the slot once
    return out


PROTOTYPE_CHUNK = 16


def fit_anchor_task(task: GridShapeTask) -> tuple[str, dict[str, Any]]:
    """Worker side of `fit_anchor`: writes the anchor's fitted shapes into its slot of `task.out_path` (the model's
    shapes file, made by the build) and returns (anchor, {"gram_shape": the (n, n) Gram of the stored shapes'
    deviations (list), "slots": {"shapes": the slot's sha256}}) - the resume journal's record."""
    shapes = np.load(task.shapes_path, mmap_mode="r")
    interview = np.load(task.interview_path, mmap_mode="r")
    masks = np.load(task.mask_path, mmap_mode="r")
    stored = np.load(task.out_path, mmap_mode="r+")
    index = task.views.index(task.anchor)
    fit_anchor(shapes, interview, masks, task.views, task.anchor, task.sigma, task.ridge, out=stored[index])
    stored.flush()
    record = {"gram_shape": deviation_gram(stored[index]).tolist(), "slots": slot_hashes({"shapes": stored}, index)}
    release_pages(stored)
    return task.anchor, record


def shape_consistency(
    shapes: np.ndarray,
    interview: np.ndarray,
    masks: np.ndarray,
    views: Sequence[str],
    prototypes: Sequence[int] | None = None,
    step: int = 2,
) -> dict[str, Any]:
    """How far the prototypes' shapes disagree between neighbouring views: for each view k, each of its right,
    lower and diagonal neighbours l and each prototype i, |S_i^k(x) - S_i^l(x + A(k -> l)(x))| (px) over the
    pixels x (every `step`-th of each axis) inside k's silhouette whose point lies inside l's. Returns the median
    and mean over all, and the median per neighbour direction ("right", "down", "diagonal", "antidiagonal")."""
    _, n, h, w, _ = shapes.shape
    prototypes = list(range(n)) if prototypes is None else list(prototypes)
    index = {v: i for i, v in enumerate(views)}
    grid = pixel_grid2(h, w)[::step, ::step]
    directions = {"right": (0, 1), "down": (1, 0), "diagonal": (1, 1), "antidiagonal": (1, -1)}
    found: dict[str, list[np.ndarray]] = {name: [] for name in directions}
    for v in views:
        r, c = _position(v)
        k = index[v]
        for name, (dr, dc) in directions.items():
            other = f"r{r + dr}c{c + dc}"
            if other not in index:
                continue
            flow = np.asarray(interview[k, NEIGHBOURS.index((dr, dc))])[::step, ::step]
            points = grid + flow
            inside = np.asarray(masks[k])[::step, ::step] & (
                sample(np.asarray(masks[index[other]], np.float32), points) > 0.99
            )
            if not inside.any():
                continue
            for i in prototypes:
                here = np.asarray(shapes[k, i][::step, ::step], np.float32)
                there = sample_border(np.asarray(shapes[index[other], i], np.float32), points)
                found[name].append(np.linalg.norm(here - there, axis=-1)[inside])
        release_pages(shapes, interview, masks)  # a build's main process reads every view once: keep it flat
    every = np.concatenate([np.concatenate(f) for f in found.values() if f])
    return {
        "median_px": round(float(np.median(every)), 4),
        "mean_px": round(float(every.mean()), 4),
        "median_px_by_direction": {
            name: round(float(np.median(np.concatenate(f))), 4) for name, f in found.items() if f
        },
    }


def grid_shape_consistency(
    per_view: np.ndarray, fitted: np.ndarray, interview: np.ndarray, masks: np.ndarray, views: Sequence[str]
) -> dict[str, Any]:
    """What the build records in model.json: `shape_consistency` of the per-view flows and of the fitted shapes
    (every (n // CONSISTENCY_PROTOTYPES)-th prototype, every CONSISTENCY_STEP_PX-th pixel of each axis)."""
    n = per_view.shape[1]
    sampled = list(range(0, n, max(1, n // CONSISTENCY_PROTOTYPES)))
    return {
        "per_view_flows": shape_consistency(per_view, interview, masks, views, sampled, CONSISTENCY_STEP_PX),
        "grid": shape_consistency(fitted, interview, masks, views, sampled, CONSISTENCY_STEP_PX),
        "prototypes_measured": len(sampled),
        "pixel_step": CONSISTENCY_STEP_PX,
    }


CONSISTENCY_PROTOTYPES = 10
CONSISTENCY_STEP_PX = 3
