"""The average light field by bootstrapping (the seed paper's Algorithm 1, after Vetter, Jones and Poggio), one view
at a time as the paper does ("for efficiency we applied the algorithm independently on each view").

For one view: pick a reference (the prototype nearest the pixel mean), then repeat: flow from the reference to every
prototype, backward-warp each prototype onto the reference (samples outside its mask carry no weight), average the
flows (shape) and the warped prototypes (texture), forward-warp the average texture by the average shape: the new
reference. Stop when the mean grey-value change of the reference (inside the subject, [0, 1] units) falls under the
limit (paper: 0.01, 3-5 iterations). The last correspondence pass is against the final reference, so the shapes
S_i (reference -> prototype flows) and textures T_i (prototypes on the reference grid) describe it exactly.

The first pass computes each flow from scratch with the chosen method. Later passes start from the previous flow
carried onto the new reference (the new reference's pixel y sits at y + G(y) on the old one, G the inverse of the
mean shape, so the flow starts as G composed with S_i) and refine it with OpenCV's variational refinement. Measured
on one view of the default sim rig at 320x240 (10 subjects): recomputing DIS flows from scratch every pass never
settled (changes 0.058, 0.021, 0.012, 0.014, 0.012, 0.009, 0.007 - DIS's patch grid is not shift-equivariant, so
every new reference gets slightly different flows), while the warm-started passes gave 0.058, 0.0070, 0.0031 (50
subjects: 0.065, 0.0048); DeepFlow from scratch also settles (0.065, 0.011, 0.0035) at 25 times the cost.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np

from pipeline.flow import compute_flow, to_grey_uint8
from pipeline.warp import backward_warp, compose, forward_warp, invert_flow, weighted_mean

log = logging.getLogger(__name__)

DEFAULT_LIMIT = 0.01
DEFAULT_MAX_ITERATIONS = 8


@dataclass
class ViewCorrespondence:
    """One view of the model. reference (H, W, 3) float32: the average view; reference_mask (H, W) bool;
    shapes (n, H, W, 2) float32: flow from the reference to prototype i; textures (n, H, W, 3) float32: prototype i
    on the reference grid (filled with the reference where it had no valid sample); coverage (n, H, W) float32:
    the valid-sample weight before filling; changes: mean grey change per iteration; converged."""

    reference: np.ndarray
    reference_mask: np.ndarray
    shapes: np.ndarray
    textures: np.ndarray
    coverage: np.ndarray
    changes: list[float] = field(default_factory=list)
    converged: bool = False
    start: int = 0


def masked(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The subject on black: what the flow sees (the silhouette is a strong, consistent feature)."""
    return image * mask[..., None].astype(np.float32)


def grey(image: np.ndarray) -> np.ndarray:
    return image.mean(axis=-1)


REFINEMENT_FIXED_POINT_ITERATIONS = 5


def refine_flow(reference: np.ndarray, image: np.ndarray, initial: np.ndarray) -> np.ndarray:
    """`initial` (H, W, 2) refined by OpenCV's variational refinement between the two images (grey)."""
    refinement = cv2.VariationalRefinement_create()
    refinement.setFixedPointIterations(REFINEMENT_FIXED_POINT_ITERATIONS)
    flow = np.ascontiguousarray(initial, np.float32).copy()
    refinement.calc(to_grey_uint8(reference), to_grey_uint8(image), flow)
    return flow


def correspond(
    reference: np.ndarray,
    reference_mask: np.ndarray,
    images: np.ndarray,
    masks: np.ndarray,
    method: str,
    initial: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flows from the reference to every prototype and the prototypes warped onto the reference. initial: (n, H, W,
    2) starting flows (then refined instead of computed from scratch). Returns shapes (n, H, W, 2), textures
    (n, H, W, 3), weights (n, H, W)."""
    source = masked(reference, reference_mask)
    shapes, textures, weights = [], [], []
    for i, (image, mask) in enumerate(zip(images, masks, strict=True)):
        target = masked(image, mask)
        flow = compute_flow(source, target, method) if initial is None else refine_flow(source, target, initial[i])
        texture, weight = backward_warp(image, flow, mask)
        shapes.append(flow)
        textures.append(texture)
        weights.append(weight)
    return np.stack(shapes), np.stack(textures), np.stack(weights)


def average_view(
    shapes: np.ndarray, textures: np.ndarray, weights: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The average view from one correspondence pass: (image (H, W, 3), mask (H, W) bool, mean texture on the
    reference grid). The mask is where at least half the prototypes cover the pixel, moved by the mean shape."""
    mean_texture, total = weighted_mean(textures, weights)
    support = (total / len(weights) >= 0.5).astype(np.float32)
    mean_shape = shapes.mean(axis=0)
    image, image_weight = forward_warp(mean_texture * support[..., None], mean_shape, support)
    mask = image_weight > 0.5
    return image * mask[..., None], mask, mean_texture


def start_index(images: np.ndarray, masks: np.ndarray) -> int:
    """The prototype nearest (MSE, subject on black) the pixel mean of all prototypes."""
    subjects = images * masks[..., None]
    mean = subjects.mean(axis=0)
    return int(np.argmin(((subjects - mean) ** 2).mean(axis=(1, 2, 3))))


def bootstrap_view(
    images: np.ndarray,
    masks: np.ndarray,
    method: str = "dis",
    limit: float = DEFAULT_LIMIT,
    max_iterations: int = DEFAULT_MAX_ITERATIONS,
    start: int | None = None,
) -> ViewCorrespondence:
    """Algorithm 1 on one view. images (n, H, W, 3) float32 [0, 1]; masks (n, H, W) bool."""
    images = np.asarray(images, np.float32)
    masks = np.asarray(masks, bool)
    start = start_index(images, masks) if start is None else start
    reference, reference_mask = masked(images[start], masks[start]), masks[start]
    changes: list[float] = []
    converged = False
    initial = None
    for _ in range(max_iterations):
        shapes, textures, weights = correspond(reference, reference_mask, images, masks, method, initial)
        new_reference, new_mask, _ = average_view(shapes, textures, weights)
        region = reference_mask | new_mask
        change = float(np.abs(grey(new_reference) - grey(reference))[region].mean()) if region.any() else 0.0
        changes.append(change)
        if change < limit:
            converged = True
            break
        reference, reference_mask = new_reference, new_mask
        to_old = invert_flow(shapes.mean(axis=0))  # new reference pixel y -> y + to_old(y) on the old one
        initial = np.stack([compose(to_old, shape) for shape in shapes])
    if not converged:
        log.warning("bootstrap did not converge in %d iterations (changes %s)", max_iterations, changes)
    # shapes/textures are against `reference` (the last one the flows were computed to): fill its holes
    mean_texture, _ = weighted_mean(textures, weights)
    filled = textures * weights[..., None] + mean_texture[None] * (1.0 - weights[..., None])
    return ViewCorrespondence(
        reference=reference.astype(np.float32),
        reference_mask=reference_mask,
        shapes=shapes.astype(np.float32),
        textures=filled.astype(np.float32),
        coverage=weights.astype(np.float32),
        changes=changes,
        converged=converged,
        start=start,
    )
