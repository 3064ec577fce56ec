"""Masked image comparison: PSNR and SSIM inside the union of the subjects' masks."""

from __future__ import annotations

import numpy as np

from pipeline.evaluate import masked_psnr, masked_ssim


def test_psnr_and_ssim_inside_the_masks() -> None:
    rng = np.random.default_rng(0)
    image = rng.random((60, 80, 3)).astype(np.float32)
    mask = np.zeros((60, 80), bool)
    mask[10:50, 20:60] = True
    assert masked_psnr(image, mask, image, mask) > 100 and abs(masked_ssim(image, mask, image, mask) - 1) < 1e-6
    shifted = np.clip(image + 0.1, 0, 1)
    # outside the masks nothing counts: garbage there changes nothing
    other = shifted.copy()
    other[~mask] = 0.5
    expected = 10 * np.log10(1 / np.mean((shifted[mask] - image[mask]) ** 2))
    assert abs(masked_psnr(image, mask, other, mask) - expected) < 1e-3
    # a silhouette that misses half the subject: those pixels count as black against the truth
    half = mask.copy()
    half[:, 40:] = False
    assert masked_psnr(image, mask, image, half) < masked_psnr(image, mask, image, mask) - 20
    assert np.isnan(masked_psnr(image, np.zeros_like(mask), image, np.zeros_like(mask)))
