"""Dense warps against analytic fields: backward warping with validity, inversion, forward warping, composition."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.warp import backward_warp, compose, forward_warp, invert_flow, sample_points, weighted_mean

H, W = 120, 160


def smooth_field() -> np.ndarray:
    y, x = np.mgrid[0:H, 0:W].astype(np.float32)
    return np.stack([2.5 * np.sin(x / 25.0) + 1.5, 2.0 * np.cos(y / 20.0) - 0.5], axis=2).astype(np.float32)


def texture() -> np.ndarray:
    rng = np.random.default_rng(3)
    return cv2.GaussianBlur(rng.random((H, W, 3)).astype(np.float32), (0, 0), 2.5)


def interior(a: np.ndarray) -> np.ndarray:
    return a[8:-8, 8:-8]


def test_backward_warp_of_a_translation_and_validity() -> None:
    image = texture()
    flow = np.zeros((H, W, 2), np.float32)
    flow[..., 0] = 3.0  # out(x) = image(x + 3)
    warped, weight = backward_warp(image, flow)
    assert np.allclose(warped[:, :-3], image[:, 3:], atol=1e-5)
    assert (weight[:, -2:] == 0).all() and (weight[:, :-4] == 1).all()  # samples past the right edge carry no weight
    mask = np.zeros((H, W), bool)
    mask[:, : W // 2] = True
    _, masked_weight = backward_warp(image, flow, mask)
    # the source's mask travels: x + 3 must fall inside it
    assert (masked_weight[:, : W // 2 - 4] == 1).all() and (masked_weight[:, W // 2 :] == 0).all()


def test_invert_compose_and_forward_warp_round_trip() -> None:
    flow = smooth_field()
    inverse = invert_flow(flow)
    # x -> x + F(x) -> that point + G(that point) returns to x
    assert np.abs(interior(compose(flow, inverse))).max() < 0.01
    image = texture()
    moved, weight = forward_warp(image, flow)
    back, _ = backward_warp(moved, flow)
    assert np.abs(interior(back - image)).max() < 0.01
    assert interior(weight).min() > 0.99


def test_forward_warp_moves_values_the_right_way() -> None:
    image = np.zeros((H, W), np.float32)
    image[60, 40] = 1.0
    flow = np.zeros((H, W, 2), np.float32)
    flow[..., 0], flow[..., 1] = 5.0, -2.0
    moved, _ = forward_warp(image, flow)
    assert np.unravel_index(np.argmax(moved), moved.shape) == (58, 45)


def test_weighted_mean_ignores_zero_weights() -> None:
    values = np.stack([np.full((H, W, 3), 0.2, np.float32), np.full((H, W, 3), 0.8, np.float32)])
    weights = np.stack([np.ones((H, W), np.float32), np.zeros((H, W), np.float32)])
    mean, total = weighted_mean(values, weights)
    assert np.allclose(mean, 0.2) and np.allclose(total, 1.0)


def test_bad_flow_shape() -> None:
    with pytest.raises(ValueError, match=r"\(H, W, 2\)"):
        backward_warp(texture(), np.zeros((H, W, 3), np.float32))


def test_sample_points_is_bilinear_with_the_edge_replicated() -> None:
    """More samples than one row of the remap layout (1024), a 3-channel float image and a 1-channel one, against
    the bilinear formula with coordinates clamped to the image (BORDER_REPLICATE)."""
    rng = np.random.default_rng(5)
    image = rng.random((H, W, 3)).astype(np.float32)
    pixels = np.column_stack([rng.uniform(-3, W + 2, 2500), rng.uniform(-3, H + 2, 2500)]).astype(np.float32)

    def bilinear(values: np.ndarray) -> np.ndarray:
        x0, y0 = np.floor(pixels[:, 0]).astype(int), np.floor(pixels[:, 1]).astype(int)
        fx, fy = pixels[:, 0] - x0, pixels[:, 1] - y0
        at = lambda dx, dy: values[np.clip(y0 + dy, 0, H - 1), np.clip(x0 + dx, 0, W - 1)]  # noqa: E731
        wx, wy = (fx[:, None], fy[:, None]) if values.ndim == 3 else (fx, fy)
        return (1 - wy) * ((1 - wx) * at(0, 0) + wx * at(1, 0)) + wy * ((1 - wx) * at(0, 1) + wx * at(1, 1))

    sampled = sample_points(image, pixels)
    assert sampled.shape == (2500, 3) and sampled.dtype == np.float32
    # OpenCV's bilinear weights are fixed point (1/32 of a pixel): within 1/32 of the values' range of the formula
    assert np.abs(sampled - bilinear(image)).max() < 1 / 32
    grey = image[..., 0].copy()
    assert sample_points(grey, pixels).shape == (2500,)
    assert np.abs(sample_points(grey, pixels) - bilinear(grey)).max() < 1 / 32
    at_centres = np.column_stack([np.arange(W, dtype=np.float32), np.full(W, 7.0, np.float32)])
    assert np.array_equal(sample_points(image, at_centres), image[7])
    assert sample_points(image, np.zeros((0, 2), np.float32)).shape == (0, 3)
