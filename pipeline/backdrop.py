"""The subject of a photo whose backdrop no background plate fits (a camera that is not the rig's, another backdrop,
another exposure): the backdrop modelled from the photo itself.

- `fit_plain_backdrop`: a plain backdrop (a cloth or wall of one colour, lit smoothly) is a low-order polynomial
  surface per channel; it is fitted robustly to the pixels outside where the subject can be, then to every pixel it
  explains, and serves as the plate for `pipeline.segment.segment`. It says how much of the free border it explains:
  a textured backdrop (a room, a bookshelf) is not plain.
- `grabcut_subject`: for a textured backdrop, OpenCV's GrabCut (colour mixtures of subject and backdrop, graph cut)
  seeded by where the model's subjects lie in every view: surely the subject inside the core all views share, surely
  the backdrop well outside any view's silhouette.

Pixels near the sensor's white or black clip carry no noise; the noise is estimated on the others
(`unclipped_noise`), since a photo at +30 % exposure can have most of a pale backdrop clipped.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.segment import chi2_quantile, estimate_noise, to_float

POLY_DEGREE = 3  # the sim backdrop's shading (a clipped linear ramp in the ray's elevation) fits to 0.1 grey level
FIT_SIZE = (160, 120)  # the surface is fitted on a block-averaged image (noise down 4x at 640x480)
FIT_FALSE_ALARM = 1e-3  # a fitted pixel is backdrop when its residual is noise at this false-alarm rate
# the share of the free border (outside where the subject can be) a plain backdrop's surface explains: measured
# 0.99+ on the sim's plain backdrops (the rig's, other colours, any exposure), under 0.6 on a textured wall
PLAIN_MIN_EXPLAINED = 0.9
CLIP_MARGIN = 2.5 / 255.0


@dataclass(frozen=True)
class PlainBackdrop:
    """plate: (H, W, 3) float32 [0, 1], the fitted surface at the photo's size; explained: the share of the free
    border it explains to the noise; rms: its residual RMS there ([0, 1] units); colour_bgr: (3,) its median colour."""

    plate: np.ndarray
    explained: float
    rms: float
    colour_bgr: np.ndarray

    @property
    def plain(self) -> bool:
        return self.explained >= PLAIN_MIN_EXPLAINED


def unclipped(image: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels whose every channel lies off the sensor's clip (0 or 1) by CLIP_MARGIN."""
    image = to_float(image)
    return ((image > CLIP_MARGIN) & (image < 1 - CLIP_MARGIN)).all(axis=2)


def unclipped_noise(image: np.ndarray) -> np.ndarray:
    """(3,) float64 noise sigma of `image` ((H, W, 3) uint8 or float [0, 1]) estimated on its unclipped pixels
    (a clipped region reads noiseless and would pull the median down); estimate_noise when too few are left."""
    values = to_float(image)
    keep = cv2.erode(unclipped(values).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    if keep.mean() > 0.5 or keep.sum() < 1000:
        return estimate_noise(values)
    ys, xs = np.nonzero(keep)
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    # the operator is local: evaluate it on the unclipped pixels' box, with clipped pixels replaced by a blur
    crop = values[y0:y1, x0:x1].copy()
    blurred = cv2.GaussianBlur(crop, (0, 0), 2.0)
    crop[~keep[y0:y1, x0:x1]] = blurred[~keep[y0:y1, x0:x1]]
    kernel = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], dtype=np.float32)
    sigma = np.empty(3)
    inside = keep[y0:y1, x0:x1]
    for channel in range(3):
        response = cv2.filter2D(crop[:, :, channel], cv2.CV_32F, kernel, borderType=cv2.BORDER_REFLECT)
        sigma[channel] = float(np.median(np.abs(response[inside]))) / 0.6744897501960817 / 6.0
    return np.maximum(sigma, 1.0 / (255.0 * np.sqrt(12.0)))


def _basis(width: int, height: int) -> np.ndarray:
    """(height * width, terms) float64: the monomials x^i y^j, i + j <= POLY_DEGREE, of coordinates in [-1, 1]."""
    x = np.linspace(-1, 1, width)[None, :].repeat(height, 0).ravel()
    y = np.linspace(-1, 1, height)[:, None].repeat(width, 1).ravel()
    return np.stack([x**i * y**j for i in range(POLY_DEGREE + 1) for j in range(POLY_DEGREE + 1 - i)], axis=1)


def fit_plain_backdrop(image: np.ndarray, free: np.ndarray) -> PlainBackdrop:
    """The plain backdrop behind the subject of `image` ((H, W, 3) uint8 or float [0, 1] BGR): a polynomial surface
    of degree POLY_DEGREE per channel. free: (h, w) bool at any size, where the subject cannot be (the fit starts
    there, then takes every pixel the surface explains to the noise). Its `explained` share of `free` says whether
    the backdrop is plain."""
    values = to_float(image)
    h, w = values.shape[:2]
    small = cv2.resize(values, FIT_SIZE, interpolation=cv2.INTER_AREA).reshape(-1, 3).astype(np.float64)
    free_small = cv2.resize(np.asarray(free, np.float32), FIT_SIZE, interpolation=cv2.INTER_AREA).ravel() > 0.99
    valid = cv2.resize(unclipped(values).astype(np.float32), FIT_SIZE, interpolation=cv2.INTER_AREA).ravel() > 0.99
    basis = _basis(*FIT_SIZE)
    # block averaging by (w / 160) x (h / 120) pixels lowers the noise by its square root
    sigma = unclipped_noise(values) / np.sqrt(max(w * h / (FIT_SIZE[0] * FIT_SIZE[1]), 1.0))
    threshold = chi2_quantile(FIT_FALSE_ALARM, 3)
    use = free_small.copy()
    coefficients = np.zeros((basis.shape[1], 3))
    for _ in range(4):
        if use.sum() < 4 * basis.shape[1]:
            break
        coefficients, *_ = np.linalg.lstsq(basis[use], small[use], rcond=None)
        fitted = np.clip(basis @ coefficients, 0, 1)
        residual = small - fitted
        # clipped pixels agree with the clipped surface or not at all
        explained = ((residual / sigma) ** 2).sum(axis=1) <= threshold
        use = explained & (valid | (np.abs(residual).max(axis=1) < CLIP_MARGIN))
    fitted = np.clip(basis @ coefficients, 0, 1)
    residual = small - fitted
    explained_free = float(use[free_small].mean()) if free_small.any() else 0.0
    rms = float(np.sqrt(np.mean(residual[free_small] ** 2))) if free_small.any() else float("inf")
    full = _evaluate(coefficients, w, h)
    return PlainBackdrop(full, explained_free, rms, np.median(small[use] if use.any() else small, axis=0))


def _evaluate(coefficients: np.ndarray, width: int, height: int) -> np.ndarray:
    """(height, width, 3) float32: the surface at every pixel of a photo of that size (coordinates as fitted)."""
    x = np.linspace(-1, 1, width, dtype=np.float64)
    y = np.linspace(-1, 1, height, dtype=np.float64)
    out = np.zeros((height, width, 3))
    k = 0
    for i in range(POLY_DEGREE + 1):
        for j in range(POLY_DEGREE + 1 - i):
            out += (y[:, None, None] ** j) * (x[None, :, None] ** i) * coefficients[k][None, None, :]
            k += 1
    return np.clip(out, 0, 1).astype(np.float32)


GRABCUT_ITERATIONS = 6


def grabcut_subject(image: np.ndarray, sure: np.ndarray, likely: np.ndarray, possible: np.ndarray) -> np.ndarray:
    """(H, W) bool: the subject of `image` ((H, W, 3) uint8 or float [0, 1] BGR) in front of a textured backdrop, by
    GrabCut. sure, likely, possible: (H, W) bool seeds, nested: surely the subject; probably the subject; where the
    subject may be at all (outside it, surely the backdrop). The subject's largest components are kept and enclosed
    holes filled, as `pipeline.segment.segment` does."""
    from pipeline.segment import fill_enclosed, keep_subject

    values = to_float(image)
    image8 = (np.clip(values, 0, 1) * 255 + 0.5).astype(np.uint8)
    seeds = np.full(values.shape[:2], cv2.GC_BGD, np.uint8)
    seeds[possible] = cv2.GC_PR_BGD
    seeds[likely] = cv2.GC_PR_FGD
    seeds[sure] = cv2.GC_FGD
    background_model = np.zeros((1, 65), np.float64)
    foreground_model = np.zeros((1, 65), np.float64)
    cv2.setRNGSeed(0)  # GrabCut's k-means initialisation draws from OpenCV's global generator
    cv2.grabCut(image8, seeds, None, background_model, foreground_model, GRABCUT_ITERATIONS, cv2.GC_INIT_WITH_MASK)
    mask = (seeds == cv2.GC_FGD) | (seeds == cv2.GC_PR_FGD)
    mask = keep_subject(mask, 0.1, int(0.001 * mask.size))
    return fill_enclosed(mask) if mask.any() else mask
