"""The simulated image sensor: exposure, per-camera colour gain and offset, shot and read noise, 8-bit quantisation."""

from __future__ import annotations

from functools import lru_cache

import numpy as np

SHOT_NOISE_GREY_LEVELS = 2.0  # standard deviation (of 255) at full white; scales with sqrt(signal)
_NOISE_BANK_SIZE = 1 << 21  # twice a 640x480x3 frame


@lru_cache(maxsize=1)
def _noise_bank() -> np.ndarray:
    """A fixed bank of standard normal samples (float32). Drawing 1M fresh normals costs ~16 ms a frame, a random
    window into this bank costs nothing; within a frame the samples are independent."""
    return np.random.default_rng(0x5E5502).standard_normal(_NOISE_BANK_SIZE, dtype=np.float32)


def standard_noise(shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """Standard normal float32 noise of `shape`, chosen by `rng` (deterministic for a seeded generator)."""
    count = int(np.prod(shape))
    bank = _noise_bank()
    if count > len(bank) // 2:
        return rng.standard_normal(shape, dtype=np.float32)
    start = int(rng.integers(0, len(bank) - count))
    return bank[start : start + count].reshape(shape)  # a read-only view: callers multiply it into their own arrays


def expose(
    color: np.ndarray,
    gain_bgr: np.ndarray,
    offset_bgr: np.ndarray,
    exposure: float,
    read_noise_grey_levels: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """The 8-bit image a camera records.

    color: (H, W, 3) float32 BGR in [0, 1], what an ideal camera would record at unit exposure.
    gain_bgr, offset_bgr: (3,) the camera's colour response: value = gain * min(exposure * color, 1) + offset.
    read_noise_grey_levels: standard deviation of the signal-independent noise, in grey levels of 255; shot noise
    (SHOT_NOISE_GREY_LEVELS at full white, growing with the square root of the signal) is added on top.
    Returns (H, W, 3) uint8 BGR.
    """
    full_scale = np.asarray(gain_bgr, dtype=np.float32) * np.float32(255.0)  # grey levels at saturation, per channel
    signal = np.multiply(color, full_scale * np.float32(exposure), dtype=np.float32)
    np.minimum(signal, full_scale, out=signal)  # the sensor saturates
    signal += np.asarray(offset_bgr, dtype=np.float32) * np.float32(255.0) + np.float32(0.5)
    # Variance in grey levels^2: read noise plus shot noise proportional to the signal.
    variance = np.maximum(signal, np.float32(0.0)) * np.float32(SHOT_NOISE_GREY_LEVELS**2 / 255.0)
    variance += np.float32(read_noise_grey_levels**2)
    np.sqrt(variance, out=variance)
    variance *= standard_noise(signal.shape, rng)
    signal += variance
    np.clip(signal, 0, 255, out=signal)
    return signal.astype(np.uint8)
