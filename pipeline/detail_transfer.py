"""What the light field morphable model misses of a matched image, carried to every view (`synthesis="model"` of
`pipeline.match.match_image`, beyond the paper): the texture and shape residuals at the image's view moved to the
other views along the average light field's inter-view correspondences."""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

from pipeline.model import LightFieldModel
from pipeline.warp import flow_map, sample

SHAPE_FILL_SIGMA_PX = 8.0


def _smooth_fill(field: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """`field` (H, W, C) kept where `valid`, continued smoothly elsewhere (normalised Gaussian convolution)."""
    w = valid.astype(np.float32)
    spread = cv2.GaussianBlur(field * w[..., None], (0, 0), SHAPE_FILL_SIGMA_PX)
    weight = cv2.GaussianBlur(w, (0, 0), SHAPE_FILL_SIGMA_PX)[..., None]
    filled = spread / np.maximum(weight, 1e-6) * (weight > 1e-3)
    return np.where(valid[..., None], field, filled).astype(np.float32)


def detail_transfer(
    model: LightFieldModel,
    index: int,
    texture: np.ndarray,
    weight: np.ndarray,
    shape: np.ndarray,
    b: np.ndarray,
    c: np.ndarray,
) -> tuple[Callable[[int], np.ndarray], Callable[[int], np.ndarray]]:
    """(texture_at, shape_at)(view index) for synthesis: sum b_i T_i and sum c_i S_i at that view plus what the
    model leaves unexplained at the image's view (`texture` and `shape` = the image's T_novel and S_novel on view
    `index`'s grid, `weight` their validity), carried there along the average's correspondences. At the image's own
    view this gives back the image; nearby views inherit its details and its exact outline, far ones the model."""
    valid = weight > 0.5
    texture_residual = (texture - model.view_texture(index, b)) * valid[..., None]
    shape_residual = _smooth_fill(shape - model.view_shape(index, c), valid)
    paths = model.path_flows_to(model.views[index])
    maps = {}

    def carried(field: np.ndarray, target: int) -> np.ndarray:
        if target == index:
            return field
        if target not in maps:
            maps[target] = flow_map(paths[target])
        return sample(field, maps[target])

    def texture_at(target: int) -> np.ndarray:
        return model.view_texture(target, b) + carried(texture_residual, target)

    def shape_at(target: int) -> np.ndarray:
        return model.view_shape(target, c) + carried(shape_residual, target)

    return texture_at, shape_at
