"""Light field rendering of the morphable model from a virtual camera anywhere inside the grid, traversals along the
manifold while the camera moves (the seed paper's Figure 5); `pipeline.video` writes them as a video or an image
sequence.

A virtual camera at continuous grid position (row, col) sits in a cell of up to four real views (its corners, with
bilinear weights w_k). `render_view` interpolates the views through the model's correspondences (view morphing): for
each pixel x of the anchor (the nearest corner) on the average light field's grid, x_k = x + path_flow(anchor, k)(x)
is the same point of the average in corner k; the instance (b, c) shows it at y_k = x_k + S_k(x_k), S_k = sum c_i S_i
at view k, with colour T_k(x_k), T_k = sum b_i T_i. The virtual camera sees it at p(x) = sum w_k y_k with colour
sum w_k T_k(x_k); the colours are forward-warped from the anchor's grid by p(x) - x, and where the virtual camera
sees past the anchor's frame the other corners, rendering from their own grids, fill in. At a grid position this is
exactly `LightFieldModel.synthesize_view`. `blend_view` is the baseline without correspondences: the corner views
synthesised and cross-faded.

`views_from_input` infers the real views of a matched person from the input image itself: each view samples the
image along the model's correspondences between the views and takes the view's colour response from the matched
texture combination (`view_colour_gain`); `pipeline.match` uses it by default.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np

from pipeline.model import LightFieldModel
from pipeline.warp import backward_warp, flow_map, invert_flow, pixel_grid, sample
from rig.errors import ConfigError, StorageError
from rig.image_files import read_image

TextureAt = Callable[[int], np.ndarray]  # view index -> (H, W, 3) float32 texture on the average's grid there
Keyframe = int | tuple[Sequence[float], Sequence[float]]  # a prototype index, or (b, c)
_WEIGHT_EPS = 1e-9


def cell_weights(grid: tuple[int, int], row: float, col: float) -> dict[str, float]:
    """The corner views of the grid cell holding (row, col) and their bilinear weights (summing to 1, zero weights
    left out; one view at a grid position), views as r<row>c<col>. ConfigError outside [0, rows-1] x [0, cols-1]."""
    rows, cols = grid
    row, col = float(row), float(col)
    if not (math.isfinite(row) and math.isfinite(col)) or not (0 <= row <= rows - 1 and 0 <= col <= cols - 1):
        raise ConfigError(
            f"virtual camera position (row {row:g}, col {col:g}) is outside the {rows}x{cols} grid: rows run "
            f"0..{rows - 1} and columns 0..{cols - 1}"
        )
    r0, c0 = min(math.floor(row), rows - 1), min(math.floor(col), cols - 1)
    fr, fc = row - r0, col - c0
    weights: dict[str, float] = {}
    for dr, wr in ((0, 1 - fr), (1, fr)):
        for dc, wc in ((0, 1 - fc), (1, fc)):
            if wr * wc > _WEIGHT_EPS:
                name = f"r{min(r0 + dr, rows - 1)}c{min(c0 + dc, cols - 1)}"
                weights[name] = weights.get(name, 0.0) + wr * wc
    return weights


def _coefficients(model: LightFieldModel, b: Sequence[float], c: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    b_array, c_array = np.asarray(b, np.float32).ravel(), np.asarray(c, np.float32).ravel()
    n = model.prototypes
    if b_array.size != n or c_array.size != n:
        raise ConfigError(
            f"b and c need one weight per prototype of the model ({n}), got {b_array.size} and {c_array.size}"
        )
    return b_array, c_array


def render_view(
    model: LightFieldModel,
    row: float,
    col: float,
    b: Sequence[float],
    c: Sequence[float],
    texture_at: TextureAt | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The instance (b, c) seen by a virtual camera at grid position (row, col), interpolated through the model's
    correspondences. b, c: (n,) weights of the prototypes. texture_at(view index) -> (H, W, 3) float32: the texture
    on the average's grid at that view (default sum b_i T_i; e.g. a match's texture with its details transferred).
    Returns (image (H, W, 3) float32 BGR [0, 1], black outside the subject; mask (H, W) bool).

    The anchor (nearest corner) renders every pixel its frame reaches; where the virtual camera sees past the
    anchor's frame (the views' framing differs by several pixels: mounting tolerances), the other corners, each
    rendering from its own grid the same way, fill in with their bilinear weights."""
    b_array, c_array = _coefficients(model, b, c)
    corners = cell_weights(model.grid, row, col)
    order = sorted(corners, key=lambda v: -corners[v])  # the anchor first; ties keep row-major order
    fields: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for view in order:
        k = model.view_index(view)
        texture = model.view_texture(k, b_array) if texture_at is None else np.asarray(texture_at(k), np.float32)
        fields[view] = (model.view_shape(k, c_array), texture)
    image, subject, known = _render_from(model, order[0], corners, fields)
    mask = subject > 0.5
    hole = known < 0.5
    if len(order) > 1 and hole.any():
        total = np.zeros_like(image)
        subject_total = np.zeros_like(subject)
        known_total = np.zeros_like(known)
        for view in order[1:]:
            image_j, subject_j, known_j = _render_from(model, view, corners, fields)
            share = np.float32(corners[view]) * subject_j
            total += share[..., None] * image_j
            subject_total += share
            known_total += np.float32(corners[view]) * known_j
        filled = hole & (subject_total > 0.5 * np.maximum(known_total, np.float32(1e-6)))
        image = np.where(hole[..., None], total / np.maximum(subject_total, np.float32(1e-6))[..., None], image)
        mask = np.where(hole, filled, mask)
    return np.clip(image, 0, 1) * mask[..., None], mask


def _render_from(
    model: LightFieldModel,
    anchor: str,
    corners: dict[str, float],
    fields: dict[str, tuple[np.ndarray, np.ndarray]],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The virtual view forward-warped from `anchor`'s grid (see the module docstring). fields: view -> (shape
    (H, W, 2), texture (H, W, 3)) of the instance. Returns (image (H, W, 3) float32, subject weight (H, W): the
    anchor's mask carried along, known (H, W): 1 where the pixel comes from inside the anchor's frame)."""
    w, h = model.size
    x, y = pixel_grid(h, w)
    a = model.view_index(anchor)
    displacement = np.zeros((h, w, 2), np.float32)
    geometry_weight = np.zeros((h, w), np.float32)
    colour = np.zeros((h, w, 3), np.float32)
    colour_weight = np.zeros((h, w), np.float32)
    ones = np.ones((h, w), np.float32)
    for view, weight in corners.items():
        shape, texture = fields[view]
        if view == anchor:
            offset, valid, inside = shape, ones, ones
        else:
            flow = model.path_flow(anchor, view)
            map_x, map_y = x + flow[..., 0], y + flow[..., 1]
            # where x_k leaves corner k's image its shape is unknown; where it leaves the subject, its colour
            inside = sample(ones, map_x, map_y)
            valid = sample(np.asarray(model.average_mask[model.view_index(view)], np.float32), map_x, map_y)
            offset = flow + sample(shape, map_x, map_y)
            texture = sample(texture, map_x, map_y)
        displacement += (np.float32(weight) * inside)[..., None] * offset
        geometry_weight += np.float32(weight) * inside
        colour += (np.float32(weight) * valid)[..., None] * texture
        colour_weight += np.float32(weight) * valid
    displacement /= np.maximum(geometry_weight, np.float32(1e-6))[..., None]
    colour /= np.maximum(colour_weight, np.float32(1e-6))[..., None]
    inverse = invert_flow(displacement)
    image, subject = backward_warp(colour, inverse, np.asarray(model.average_mask[a]))
    known = sample(ones, x + inverse[..., 0], y + inverse[..., 1])
    return image, subject, known


def synthesize_view(
    model: LightFieldModel, index: int, b: Sequence[float], c: Sequence[float], texture_at: TextureAt | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """One real view of the instance (b, c) (`LightFieldModel.synthesize_view`, with an optional texture_at)."""
    b_array, c_array = _coefficients(model, b, c)
    texture = None if texture_at is None else np.asarray(texture_at(index), np.float32)
    return model.synthesize_view(index, b_array, c_array, texture)


COLOUR_SAMPLE_STEP_PX = 4  # the colour gains are fitted on every 4th pixel of each axis (~1000 samples of a head)
COLOUR_MIN_SAMPLES = 50


def view_colour_gain(
    model: LightFieldModel,
    source: int,
    target: int,
    b: Sequence[float],
    source_to_target: np.ndarray,
    source_texture: np.ndarray | None = None,
) -> np.ndarray:
    """(3,) float32 BGR gains from view `source` to view `target` of the instance b: colour_target = gain *
    colour_source, the ratio of the mean texture sum b_i T_i over corresponding points of the two views (the
    point x of the target's grid inside the average's silhouette and x + flow(x) of the source's;
    `source_to_target` is that (H, W, 2) float32 flow, e.g. `model.path_flow(target_view, source_view)`). It
    carries the cameras' different colour responses (the sim's: a gain per channel, plus a small offset) and the
    person's average shading change between the views. Ones where fewer than COLOUR_MIN_SAMPLES points correspond.

    Measured on 5 people not in the model (10 inputs, docs/pipeline.md): these gains add 0.34 dB and 0.004 SSIM to
    the views drawn from the input; a full affine colour map fitted by least squares adds 0.44 dB but costs 0.003
    SSIM (it flattens contrast: regression towards the mean of noisy, slightly misregistered samples)."""
    ones = np.ones(3, np.float32)
    if source == target:
        return ones
    b_array = np.asarray(b, np.float32).ravel()
    step = COLOUR_SAMPLE_STEP_PX
    target_mask = np.asarray(model.average_mask[target])[::step, ::step]
    flow = np.asarray(source_to_target, np.float32)[::step, ::step]
    ys, xs = np.nonzero(target_mask)
    if len(ys) < COLOUR_MIN_SAMPLES:
        return ones
    points = np.stack([xs * step + flow[ys, xs, 0], ys * step + flow[ys, xs, 1]], axis=1).astype(np.float32)
    points = points.reshape(-1, 1, 2)
    source_mask = np.asarray(model.average_mask[source], np.float32)
    inside = cv2.remap(source_mask, points, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT).ravel() > 0.99
    if inside.sum() < COLOUR_MIN_SAMPLES:
        return ones
    if source_texture is None:
        source_texture = model.view_texture(source, b_array)
    seen = cv2.remap(np.asarray(source_texture, np.float32), points[inside], None, cv2.INTER_LINEAR).reshape(-1, 3)
    rows, cols = ys[inside] * step, xs[inside] * step
    wanted = np.tensordot(b_array, np.asarray(model.textures[target][:, rows, cols], np.float32), axes=1)
    return (wanted.mean(axis=0) / np.maximum(seen.mean(axis=0), 1e-6)).astype(np.float32)


def views_from_input(
    model: LightFieldModel,
    index: int,
    image: np.ndarray,
    mask: np.ndarray,
    b: Sequence[float],
    colour: bool = True,
    flows: Sequence[np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Every real view of the person in `image`, drawn from the image itself: view k's pixel x shows the image at
    x + path_flow(k, view index)(x), the model's correspondence between the views, in the colour response of
    view k (`view_colour_gain` of the matched texture weights b; colour=False keeps the image's). flows: per view
    (index order) the (H, W, 2) flow from its pixels to the image's to use instead of the average's path flows
    (`pipeline.person_views.person_flows`: the matched person's own correspondence).

    image (H, W, 3) float32 [0, 1] BGR at the model's working size, seen from view `index`; mask (H, W) bool, the
    person in it. The samples are weighted by the mask (the backdrop never mixes into the person's edge) and the
    image's border rows and columns continue beyond the frame (a neck cut by the frame's bottom edge stays cut
    there, not short of it). A view's mask is the image's mask carried the same way (> 1/2).
    Returns images (V, H, W, 3) float32, black outside the person, and masks (V, H, W) bool."""
    b_array, _ = _coefficients(model, b, b)
    weight = np.asarray(mask, np.float32)
    weighted = np.asarray(image, np.float32) * weight[..., None]
    source_texture = model.view_texture(index, b_array) if colour else None
    images, masks = [], []
    for target, flow in enumerate(model.path_flows_to(model.views[index]) if flows is None else flows):
        mapping = flow_map(flow)
        samples = cv2.remap(weighted, mapping, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        coverage = cv2.remap(weight, mapping, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        view_mask = coverage > 0.5
        colours = samples / np.maximum(coverage, np.float32(1e-3))[..., None]
        if colour and target != index:
            colours = colours * view_colour_gain(model, index, target, b_array, flow, source_texture)
        images.append(np.clip(colours, 0, 1) * view_mask[..., None])
        masks.append(view_mask)
    return np.stack(images), np.stack(masks)


def blend_view(
    model: LightFieldModel,
    row: float,
    col: float,
    b: Sequence[float],
    c: Sequence[float],
    texture_at: TextureAt | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The baseline without correspondences: the cell's corner views of (b, c) synthesised and blended with their
    bilinear weights (normalised by the views' masks, so the subject does not fade into the black around it).
    Returns (image (H, W, 3) float32, mask (H, W) bool: where the corners' weighted coverage exceeds one half)."""
    corners = cell_weights(model.grid, row, col)
    w, h = model.size
    total = np.zeros((h, w, 3), np.float32)
    coverage = np.zeros((h, w), np.float32)
    for view, weight in corners.items():
        image, mask = synthesize_view(model, model.view_index(view), b, c, texture_at)
        share = np.float32(weight) * mask.astype(np.float32)
        total += share[..., None] * image
        coverage += share
    mask = coverage > 0.5
    return total / np.maximum(coverage, np.float32(1e-6))[..., None] * mask[..., None], mask


def texture_from_views(
    model: LightFieldModel, folder: str | Path, b: Sequence[float], c: Sequence[float]
) -> TextureAt | None:
    """texture_at for an instance whose views were written as images (a match's `views/<view>.png` with
    `<view>.mask.png`): each view brought back onto the average's grid by its shape sum c_i S_i, sum b_i T_i where
    it shows no subject. None when `folder` holds no views; StorageError for an unreadable or wrongly sized one."""
    folder = Path(folder)
    if not folder.is_dir() or not any((folder / f"{v}.png").exists() for v in model.views):
        return None
    b_array, c_array = _coefficients(model, b, c)
    w, h = model.size

    def read(path: Path) -> np.ndarray:
        image = read_image(path)
        if image.shape[:2] != (h, w):
            raise StorageError(f"{path} is {image.shape[1]}x{image.shape[0]}, the model's views {w}x{h}")
        return image

    def texture_at(index: int) -> np.ndarray:
        view = model.views[index]
        base = model.view_texture(index, b_array)
        if not (folder / f"{view}.png").exists():
            return base
        image = read(folder / f"{view}.png").astype(np.float32) / np.float32(255)
        mask_path = folder / f"{view}.mask.png"
        mask = read(mask_path)[..., 0] > 127 if mask_path.exists() else image.max(axis=2) > 0
        texture, weight = backward_warp(image, model.view_shape(index, c_array), mask)
        return weight[..., None] * texture + (1 - weight[..., None]) * base

    return texture_at


def keyframe_coefficients(model: LightFieldModel, keyframe: Keyframe) -> tuple[np.ndarray, np.ndarray]:
    """(b, c) of a keyframe: a prototype index (b = c = its unit vector) or a (b, c) pair."""
    if isinstance(keyframe, int | np.integer):
        if not 0 <= int(keyframe) < model.prototypes:
            raise ConfigError(f"prototype index {keyframe} is outside the model's 0..{model.prototypes - 1}")
        unit = np.zeros(model.prototypes, np.float32)
        unit[int(keyframe)] = 1
        return unit, unit.copy()
    b, c = keyframe
    return _coefficients(model, b, c)


def traversal_plan(
    model: LightFieldModel, keyframes: Sequence[Keyframe], camera_path: Sequence[tuple[float, float]], frames: int
) -> list[tuple[np.ndarray, np.ndarray, float, float]]:
    """Per frame (b, c, row, col): linear in b and c between consecutive keyframes (equal time each), the camera at
    constant speed along the piecewise linear `camera_path` (grid units); both from the first to the last."""
    if frames < 1:
        raise ConfigError(f"a traversal needs at least one frame, got {frames}")
    if not keyframes:
        raise ConfigError("a traversal needs at least one keyframe (a prototype index or a (b, c) pair)")
    if not camera_path:
        raise ConfigError("a traversal needs at least one camera position (row, col)")
    coefficients = [keyframe_coefficients(model, k) for k in keyframes]
    points = np.array([(float(r), float(c)) for r, c in camera_path], np.float64)
    for r, c in points:
        cell_weights(model.grid, r, c)
    lengths = np.linalg.norm(np.diff(points, axis=0), axis=1)
    along = np.concatenate([[0.0], np.cumsum(lengths)])
    plan = []
    for i in range(frames):
        t = i / (frames - 1) if frames > 1 else 0.0
        s = t * (len(coefficients) - 1)
        j = min(int(s), max(len(coefficients) - 2, 0))
        u = np.float32(s - j)
        b0, c0 = coefficients[j]
        b1, c1 = coefficients[min(j + 1, len(coefficients) - 1)]
        if along[-1] > 0:
            row = float(np.interp(t * along[-1], along, points[:, 0]))
            col = float(np.interp(t * along[-1], along, points[:, 1]))
        else:
            row, col = points[0]
        plan.append(((1 - u) * b0 + u * b1, (1 - u) * c0 + u * c1, row, col))
    return plan


def traversal(
    model: LightFieldModel, keyframes: Sequence[Keyframe], camera_path: Sequence[tuple[float, float]], frames: int
) -> Iterator[np.ndarray]:
    """The frames (H, W, 3) float32 of a walk along the manifold between consecutive keyframes (prototype indices
    or (b, c) pairs) while the virtual camera moves along `camera_path` ((row, col) points), like Figure 5."""
    for b, c, row, col in traversal_plan(model, keyframes, camera_path, frames):
        yield render_view(model, row, col, b, c)[0]
