"""The matched person's own correspondence between the views (the seed paper's L = ... o (sum c_i S_i), used to move
the input's pixels): for every view t, the flow from t's pixels to the input image's.

The average light field's point x of view t is the average's x_k = x + A(t -> k)(x) in the input's view k (A: the
model's chained inter-view correspondence). The person shows it at x + P_t(x) in view t and at
x_k + S_novel(x_k) in the image, S_novel the flow measured from the average's view k to the image. The person's
shape at t is the model's at t plus what the model misses at k carried along A:

    P_t(x) = S_novel(x_k) + w * (sum c_i S_i^t(x) - sum c_i S_i^k(x_k))

(w = shape_weight; with w = 1 it is sum c_i S_i^t(x) plus the model's miss at k, S_novel - sum c_i S_i^k, carried),
so P_t differs from the image's own shape, carried, by the model's change of the person's deviation between the
views, sum c_i (S_i^t(x) - S_i^k(x_k)): the person's disparity relative to the average's, from the shapes fitted
over the grid (`pipeline.grid_shapes`). With w = 0 the image's shape is carried as it is, and the views differ from
the average's correspondences only where A varies between x and the person's pixel.
View t's pixel y is the point x with x + P_t(x) = y (P_t inverted), so it shows the image at
x_k(x) + S_novel(x_k(x)).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from pipeline.model import LightFieldModel
from pipeline.warp import compose, invert_flow

RESIDUAL_FILL_SIGMA_PX = 8.0


def smooth_fill(field: np.ndarray, valid: np.ndarray, sigma: float = RESIDUAL_FILL_SIGMA_PX) -> np.ndarray:
    """`field` (H, W, C) float32 kept where `valid` (H, W) bool, continued smoothly elsewhere (normalised Gaussian
    convolution, then the nearest continued value)."""
    w = valid.astype(np.float32)
    spread = cv2.GaussianBlur(field * w[..., None], (0, 0), sigma)
    weight = cv2.GaussianBlur(w, (0, 0), sigma)[..., None]
    filled = spread / np.maximum(weight, 1e-6)
    far = weight[..., 0] < 1e-3
    if far.any() and (~far).any():
        # beyond the blur's reach: the mean of what was reached (a constant continuation)
        filled[far] = filled[~far].mean(axis=0)
    elif far.all():
        filled[:] = 0
    return np.where(valid[..., None], field, filled).astype(np.float32)


def person_flows(
    model: LightFieldModel,
    index: int,
    c: Sequence[float],
    novel_shape: np.ndarray,
    valid: np.ndarray,
    shape_weight: float = 1.0,
) -> list[np.ndarray]:
    """For every view t (index order): (H, W, 2) float32, the flow from view t's pixels to the image's (the
    person's correspondence, see the module docstring). novel_shape (H, W, 2): S_novel, the flow from the average's
    view `index` to the image; valid (H, W) bool: where it is measured (the person, inside the average's
    silhouette); c (n,): the matched shape weights."""
    c_array = np.asarray(c, np.float32).ravel()
    novel_shape = np.asarray(novel_shape, np.float32)
    at_input = model.view_shape(index, c_array)
    # the image's shape where measured, the model's change carried on smoothly elsewhere
    residual = smooth_fill(novel_shape - at_input, np.asarray(valid, bool))
    measured = at_input + residual  # = S_novel where valid
    flows = []
    for target, to_input in enumerate(model.path_flows_to(model.views[index])):
        if target == index:
            flows.append(np.zeros_like(measured))  # the image is the person's view there
            continue
        # the average's point x of view t -> the image's pixel x_k + S_novel(x_k)
        to_image = compose(to_input, measured)
        if shape_weight == 0:
            shape_t = sample_along(measured, to_input)
        else:
            change = model.view_shape(target, c_array) - sample_along(at_input, to_input)
            shape_t = sample_along(measured, to_input) + np.float32(shape_weight) * change
        # view t's pixel y = x + P_t(x): x = y + G(y), G the inverse of P_t; then y -> x -> the image
        flows.append(compose(invert_flow(shape_t), to_image))
    return flows


def sample_along(field: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """`field` (H, W, C) at x + flow(x), the nearest edge value beyond the frame."""
    from pipeline.grid_shapes import sample_border
    from pipeline.warp import flow_map

    return sample_border(field, flow_map(flow))
