"""The sensor model against its own definition: colour response, saturation, noise level, determinism."""

from __future__ import annotations

import numpy as np

from sim.sensor import SHOT_NOISE_GREY_LEVELS, expose


def flat(level: float, size: int = 400) -> np.ndarray:
    return np.full((size, size, 3), level, dtype=np.float32)


def test_mean_follows_gain_and_offset_and_noise_follows_read_plus_shot() -> None:
    gain, offset = np.array([0.9, 1.0, 1.1]), np.array([0.01, 0.0, -0.01])
    for level in (0.2, 0.6):
        image = expose(flat(level), gain, offset, 1.0, 1.5, np.random.default_rng(1)).astype(np.float64)
        expected = (gain * level + offset) * 255
        np.testing.assert_allclose(image.mean(axis=(0, 1)), expected, atol=0.1)
        signal = expected  # grey levels
        sigma = np.sqrt(1.5**2 + signal * SHOT_NOISE_GREY_LEVELS**2 / 255)
        # quantisation to integers adds 1/12 grey level^2 of variance
        np.testing.assert_allclose(image.std(axis=(0, 1)), np.sqrt(sigma**2 + 1 / 12), rtol=0.05)


def test_saturation_and_exposure() -> None:
    gain, offset = np.ones(3), np.zeros(3)
    bright = expose(flat(0.8), gain, offset, 2.0, 0.0, np.random.default_rng(2))
    assert np.median(bright) == 255  # 1.6 x full scale saturates
    half = expose(flat(0.8), gain, offset, 0.5, 0.0, np.random.default_rng(2)).astype(float)
    assert abs(half.mean() - 0.4 * 255) < 0.2


def test_noise_is_deterministic_per_generator_and_differs_between_frames() -> None:
    a = expose(flat(0.5, 100), np.ones(3), np.zeros(3), 1.0, 2.0, np.random.default_rng([0, 7]))
    b = expose(flat(0.5, 100), np.ones(3), np.zeros(3), 1.0, 2.0, np.random.default_rng([0, 7]))
    c = expose(flat(0.5, 100), np.ones(3), np.zeros(3), 1.0, 2.0, np.random.default_rng([0, 8]))
    np.testing.assert_array_equal(a, b)
    assert np.abs(a.astype(int) - c.astype(int)).mean() > 1.0
    assert abs(np.corrcoef(a.ravel().astype(float), c.ravel().astype(float))[0, 1]) < 0.05
