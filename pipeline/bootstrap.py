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
from collections.abc import Mapping
from dataclasses import dataclass, field

import cv2
import numpy as np

from pipeline.executor import release_pages
from pipeline.flow import compute_flow, to_grey_uint8
from pipeline.warp import backward_warp, compose, forward_warp, invert_flow

log = logging.getLogger(__name__)

DEFAULT_LIMIT = 0.01
DEFAULT_MAX_ITERATIONS = 8


@dataclass
class ViewCorrespondence:
    """One view of the model. reference (H, W, 3) float32: the average view; reference_mask (H, W) bool;
    shapes (n, H, W, 2) float32: flow from the reference to prototype i; textures (n, H, W, 3): prototype i on the
    reference grid (filled with the reference where it had no valid sample); coverage (n, H, W): the valid-sample
    weight before filling (float32 in [0, 1], or uint8 times 255 when the array given to write it into is uint8);
    changes: mean grey change per iteration; converged."""

    reference: np.ndarray
    reference_mask: np.ndarray
    shapes: np.ndarray
    textures: np.ndarray
    coverage: np.ndarray
    changes: list[float] = field(default_factory=list)
    converged: bool = False
    start: int = 0


def coverage_bytes(coverage: np.ndarray) -> np.ndarray:
    """A texture's valid-sample weight in [0, 1] as a model stores it: uint8, times 255, rounded."""
    return np.round(np.clip(coverage, 0.0, 1.0) * 255.0).astype(np.uint8)


PROTOTYPES_RESIDENT = 8  # prototypes read or written between two releases of a memory-mapped stack's pages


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


def correspond_one(
    source: np.ndarray, image: np.ndarray, mask: np.ndarray, method: str, initial: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The flow from `source` (the reference on black) to one prototype and the prototype warped onto the
    reference: (shape (H, W, 2), texture (H, W, 3), weight (H, W)). initial: a starting flow (then refined instead
    of computed from scratch)."""
    target = masked(image, mask)
    flow = compute_flow(source, target, method) if initial is None else refine_flow(source, target, initial)
    texture, weight = backward_warp(image, flow, mask)
    return flow, texture, weight


class _PassSums:
    """One correspondence pass summed prototype by prototype: what `average_view` needs from the whole stack.
    Summed in prototype order in float32, as numpy sums a stack along its first axis, so the average is the same
    bytes as from the stacked arrays (checked on a 10-subject build: every model file identical)."""

    def __init__(self, h: int, w: int) -> None:
        self.count = 0
        self.shape = np.zeros((h, w, 2), np.float32)
        self.texture = np.zeros((h, w, 3), np.float32)
        self.weight = np.zeros((h, w, 1), np.float32)

    def add(self, shape: np.ndarray, texture: np.ndarray, weight: np.ndarray) -> None:
        self.count += 1
        self.shape += shape
        self.texture += texture * weight[..., None]
        self.weight += weight[..., None]

    def mean_texture(self) -> np.ndarray:
        return self.texture / np.maximum(self.weight, 1e-6)

    def average_view(self) -> tuple[np.ndarray, np.ndarray]:
        """The average view from this pass: (image (H, W, 3), mask (H, W) bool). The mask is where at least half
        the prototypes cover the pixel, moved by the mean shape."""
        support = (self.weight[..., 0] / self.count >= 0.5).astype(np.float32)
        mean_shape = self.shape / self.count
        image, image_weight = forward_warp(self.mean_texture() * support[..., None], mean_shape, support)
        mask = image_weight > 0.5
        return image * mask[..., None], mask


def release_every(index: int, total: int, *arrays: np.ndarray) -> None:
    """Drop memory-mapped stacks' pages from this process after every PROTOTYPES_RESIDENT-th prototype (and the
    last of `total`), so a worker's resident set is that of a few prototypes however many the model has."""
    if (index + 1) % PROTOTYPES_RESIDENT == 0 or index + 1 == total:
        release_pages(*arrays, flush=False)  # the caller flushes what must reach the disk


def start_index(images: np.ndarray, masks: np.ndarray) -> int:
    """The prototype nearest (MSE, subject on black) the pixel mean of all prototypes."""
    n = len(images)
    total = np.zeros(images.shape[1:], np.float32)
    for i in range(n):
        total += masked(np.asarray(images[i], np.float32), np.asarray(masks[i]))
        release_every(i, n, images, masks)
    mean = total / n
    errors = []
    for i in range(n):
        errors.append(((masked(np.asarray(images[i], np.float32), np.asarray(masks[i])) - mean) ** 2).mean())
        release_every(i, n, images, masks)
    return int(np.argmin(errors))


def bootstrap_view(
    images: np.ndarray,
    masks: np.ndarray,
    method: str = "dis",
    limit: float = DEFAULT_LIMIT,
    max_iterations: int = DEFAULT_MAX_ITERATIONS,
    start: int | None = None,
    out: Mapping[str, np.ndarray] | None = None,
) -> ViewCorrespondence:
    """Algorithm 1 on one view. images (n, H, W, 3) float32 [0, 1]; masks (n, H, W) bool.

    The stacks are read one prototype at a time and only the pass's sums are kept, so `images` and `masks` may be
    memory maps (a model build's worker keeps them in a scratch file) and `out` may hold the model's own files'
    slots: {"shapes": (n, H, W, 2) float32 (also the passes' state), "textures": (n, H, W, 3), "coverage":
    (n, H, W)}, written prototype by prototype (a uint8 coverage as `coverage_bytes`). Memory-mapped arrays have
    their pages dropped every PROTOTYPES_RESIDENT prototypes: measured on the 100-subject build, a worker that held
    the view's stacks in memory grew 6.9 MiB per subject. Without `out` the results are new in-memory arrays."""
    n, h, w = masks.shape
    if out is None:
        out = {
            "shapes": np.zeros((n, h, w, 2), np.float32),
            "textures": np.zeros((n, h, w, 3), np.float32),
            "coverage": np.zeros((n, h, w), np.float32),
        }
    shapes, textures, coverage = out["shapes"], out["textures"], out["coverage"]
    if shapes.dtype != np.float32:
        raise ValueError(f"the shapes are the passes' state and must be float32, got {shapes.dtype}")
    start = start_index(images, masks) if start is None else start
    reference = masked(np.asarray(images[start], np.float32), np.asarray(masks[start], bool))
    reference_mask = np.array(masks[start], bool)
    changes: list[float] = []
    converged = False
    to_old = None
    for _ in range(max_iterations):
        sums = _PassSums(h, w)
        source = masked(reference, reference_mask)
        for i in range(n):
            # a later pass starts from the previous flow carried onto the new reference (module docstring)
            initial = None if to_old is None else compose(to_old, shapes[i])
            image, mask = np.asarray(images[i], np.float32), np.asarray(masks[i], bool)
            shape, texture, weight = correspond_one(source, image, mask, method, initial)
            shapes[i] = shape
            sums.add(shape, texture, weight)
            release_every(i, n, images, masks, shapes)
        new_reference, new_mask = sums.average_view()
        region = reference_mask | new_mask
        change = float(np.abs(grey(new_reference) - grey(reference))[region].mean()) if region.any() else 0.0
        changes.append(change)
        if change < limit:
            converged = True
            break
        reference, reference_mask = new_reference, new_mask
        to_old = invert_flow(sums.shape / sums.count)  # new reference pixel y -> y + to_old(y) on the old one
    if not converged:
        log.warning("bootstrap did not converge in %d iterations (changes %s)", max_iterations, changes)
    # shapes/textures are against `reference` (the last one the flows were computed to): fill its holes with the
    # last pass's mean texture; each prototype's texture is warped again from its stored flow (the same values)
    mean_texture = sums.mean_texture()
    for i in range(n):
        texture, weight = backward_warp(np.asarray(images[i], np.float32), shapes[i], np.asarray(masks[i], bool))
        textures[i] = texture * weight[..., None] + mean_texture * (1.0 - weight[..., None])
        coverage[i] = coverage_bytes(weight) if coverage.dtype == np.uint8 else weight
        release_every(i, n, images, masks, shapes, textures, coverage)
    return ViewCorrespondence(
        reference=reference.astype(np.float32),
        reference_mask=reference_mask,
        shapes=shapes,
        textures=textures,
        coverage=coverage,
        changes=changes,
        converged=converged,
        start=start,
    )
