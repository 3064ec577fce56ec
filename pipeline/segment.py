"""Subject vs background from a background plate (the empty rig seen by the same camera), with colour and depth cues.

Each test is a significance test against the sensor noise, which is estimated from the images themselves (so the
same settings hold for any camera, gain or working resolution):

1. **Difference to the plate**: per pixel, the noise-normalised colour difference (a chi-square statistic with three
   degrees of freedom), both raw and after a small Gaussian blur (which lowers the noise, so subjects close to the
   backdrop's colour are still found); foreground where either exceeds the quantile of `false_alarm`.
2. **Shadows** (colour cue): a pixel that is the plate scaled darker, with no significant change of chroma or
   texture, is the backdrop in a shadow, not the subject.
3. **Depth** where the camera gives it: a valid depth nearer than the plate's (or where the plate has none) is
   foreground, a valid depth at the plate's is background, whatever the colour says — except along the silhouette,
   which colour decides (step 4).
4. **Cleanup**: the subject's connected components (the largest, and others at least `keep_fraction` of it), holes
   filled (except where depth sees the backdrop through them); a band along the border is then decided by each pixel's
   coverage (its difference from the local backdrop as a fraction of the nearby subject's contrast, > 1/2), so the
   silhouette sits where the subject covers half a pixel rather than wherever a sliver of it makes a pixel
   significant.

An image with nothing in front of the backdrop gives an empty mask; the caller decides what that means.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rig.errors import ConfigError, StorageError

# Immerkaer's noise operator: the difference of two Laplacians, zero on any locally linear image, so on smooth content
# its output is noise alone with standard deviation 6 sigma (the kernel's L2 norm is 6).
_NOISE_KERNEL = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], dtype=np.float32)
_MAD_TO_SIGMA = 1.0 / 0.6744897501960817  # median absolute deviation of a normal distribution, in sigmas
# 8-bit capture: rounding alone leaves noise of 1/sqrt(12) of a grey level, so no estimate can honestly go below it.
_QUANTISATION_SIGMA = 1.0 / (255.0 * math.sqrt(12.0))
_BLUR_SIGMA_PX = 1.0  # the blurred test: noise down to 0.28 of a pixel's, edges moved by at most ~1 px
_BLUR_TAPS = 7  # +-3 sigma
# A cast shadow still receives the ambient and fill light: under the sim's lights (ambient 0.28, key 0.62, fill 0.28)
# the key light's shadow keeps 0.47 of the lit value; anything darker than 0.35 of the plate is taken for the subject.
SHADOW_MIN_RATIO = 0.35


def to_float(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 BGR or float in [0, 1] -> (H, W, 3) float32 in [0, 1]."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ConfigError(f"expected an (H, W, 3) BGR image, got shape {image.shape}")
    if image.dtype == np.uint8:
        return image.astype(np.float32) * np.float32(1.0 / 255.0)
    if not np.issubdtype(image.dtype, np.floating):
        raise ConfigError(f"expected a uint8 or float [0, 1] image, got {image.dtype}")
    return image.astype(np.float32, copy=False)


def estimate_noise(image: np.ndarray) -> np.ndarray:
    """(3,) float64: the per-channel noise standard deviation of `image` ((H, W, 3) uint8 or float [0, 1]), in [0, 1]
    units. Immerkaer's operator with a median (not a mean) of its magnitude, so edges and texture, which touch only a
    minority of pixels, do not inflate it; floored at the 8-bit quantisation noise."""
    values = to_float(image)
    sigma = np.empty(3)
    for channel in range(3):
        response = cv2.filter2D(values[:, :, channel], cv2.CV_32F, _NOISE_KERNEL, borderType=cv2.BORDER_REFLECT)
        # Every other row and column: a quarter of the samples gives the same median to well under 1 %, 4x faster.
        sigma[channel] = float(np.median(np.abs(response[1:-1:2, 1:-1:2]))) * _MAD_TO_SIGMA / 6.0
    return np.maximum(sigma, _QUANTISATION_SIGMA)


def chi2_survival(x: float, dof: int) -> float:
    """P(chi-square(dof) > x) for a whole dof >= 1, in closed form: e^(-x/2) sum_{j < dof/2} (x/2)^j / j! for an
    even dof; erfc(sqrt(x/2)) + e^(-x/2) sum_{j < (dof-1)/2} (x/2)^(j+1/2) / Gamma(j + 3/2) for an odd one."""
    if x <= 0:
        return 1.0
    half = x / 2.0
    if dof % 2 == 0:
        return math.exp(-half) * sum(half**j / math.factorial(j) for j in range(dof // 2))
    tail = math.erfc(math.sqrt(half))
    return tail + math.exp(-half) * sum(half ** (j + 0.5) / math.gamma(j + 1.5) for j in range((dof - 1) // 2))


def chi2_quantile(false_alarm: float, dof: int) -> float:
    """The chi-square threshold that noise alone exceeds with probability `false_alarm` (dof degrees of freedom): the
    survival function inverted by bisection to double precision. Not scipy.stats.chi2.isf (equal to it within 1e-11
    relative, tested; 1.1e-13 measured): importing scipy.stats took 0.74-1.31 s of a 3.7 s `rig match` process
    (measured), for five numbers."""
    if not 0.0 < false_alarm < 1.0 or dof < 1:
        raise ValueError(f"chi2_quantile needs 0 < false_alarm < 1 and dof >= 1, got {false_alarm}, {dof}")
    high = 1.0
    while chi2_survival(high, dof) > false_alarm:
        high *= 2.0
    return _bisect(lambda x: chi2_survival(x, dof) > false_alarm, 0.0, high)


def _bisect(below: Any, low: float, high: float) -> float:
    """The point in [low, high] where `below(x)` (True left of it, False right of it) turns, to double precision."""
    for _ in range(200):
        middle = 0.5 * (low + high)
        if middle in (low, high):
            break
        if below(middle):
            low = middle
        else:
            high = middle
    return 0.5 * (low + high)


def segment(
    image: np.ndarray,
    plate: np.ndarray,
    depth: np.ndarray | None = None,
    *,
    plate_depth: np.ndarray | None = None,
    false_alarm: float = 1e-6,
    shadows: bool = True,
    depth_tolerance: float = 0.03,
    keep_fraction: float = 0.1,
    min_area_fraction: float = 0.001,
    fill_holes: bool = True,
    refine_border: bool = True,
    image_noise: np.ndarray | None = None,
) -> np.ndarray:
    """(H, W) bool: where `image` shows something in front of the backdrop that `plate` shows.

    image, plate: (H, W, 3) uint8 BGR or float32 [0, 1], the same camera with and without the subject (the same
        exposure and colour correction). A size mismatch is a ConfigError naming both sizes.
    depth: optional (H, W) float32 metres of the image (0 or NaN = no measurement); plate_depth: the plate's, same
        shape. Without plate_depth the backdrop is taken to be out of the depth camera's range (as in the sim), so
        any valid depth is foreground; with it, foreground is nearer than the plate by more than `depth_tolerance`
        (relative; stereo depth noise is 1-2 % of the distance at 1-2 m).
    false_alarm: the probability that sensor noise alone makes a backdrop pixel foreground, per pixel and test.
    shadows: treat the backdrop darkened without a change of chroma (down to SHADOW_MIN_RATIO) as background.
    keep_fraction: components smaller than this fraction of the largest are dropped; min_area_fraction: so is
        anything smaller than this fraction of the image (an image with nothing bigger gives an empty mask).
    fill_holes: fill background enclosed by the subject; refine_border: decide the silhouette band by coverage.
    image_noise: (3,) the image's noise sigma per channel in [0, 1] units, when the caller knows it better than
        `estimate_noise` (e.g. `pipeline.backdrop.unclipped_noise` for a photo whose backdrop is partly clipped).
    """
    image_f, plate_f = to_float(image), to_float(plate)
    if image_f.shape != plate_f.shape:
        raise ConfigError(
            f"the image is {_size(image_f)} but its background plate is {_size(plate_f)}; segment against a plate "
            "of the same camera at the same resolution"
        )
    h, w = image_f.shape[:2]
    noise = estimate_noise(image_f) if image_noise is None else np.asarray(image_noise, np.float64)
    sigma = np.sqrt(noise**2 + estimate_noise(plate_f) ** 2).astype(np.float32)  # of the difference
    difference = image_f - plate_f
    threshold = chi2_quantile(false_alarm, 3)
    raw = _normalised_square(difference, sigma)
    image_b, plate_b = _blur(image_f), _blur(plate_f)
    blur_gain = _blur_noise_gain()
    smooth = _normalised_square(image_b - plate_b, sigma * blur_gain)
    mask = (raw > threshold) | (smooth > threshold)

    if shadows and mask.any():
        y0, y1, x0, x1 = _bounding_box(mask, 2)  # the 5x5 medians reach 2 px
        window = np.s_[y0:y1, x0:x1]
        mask[window] &= ~_shadow(image_f[window], plate_f[window], sigma, false_alarm, mask[window])

    near = far = None
    if depth is not None:
        near, far = _depth_cues(depth, plate_depth, (h, w), depth_tolerance)
        mask = (mask & ~far) | near

    mask = keep_subject(mask, keep_fraction, math.ceil(min_area_fraction * h * w))
    if not mask.any():
        return mask
    if fill_holes:
        mask = fill_enclosed(mask) & (~far if far is not None else True)
    if refine_border:
        mask = _refine_border(mask, image_f, plate_f, sigma, false_alarm)
        mask = keep_subject(mask, keep_fraction, math.ceil(min_area_fraction * h * w))
    return mask


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two (H, W) masks (anything non-zero is inside); 1.0 when both are empty."""
    a, b = np.asarray(a).astype(bool), np.asarray(b).astype(bool)
    if a.shape != b.shape:
        raise ConfigError(f"cannot compare masks of shapes {a.shape} and {b.shape}")
    union = np.count_nonzero(a | b)
    return 1.0 if union == 0 else np.count_nonzero(a & b) / union


def keep_subject(mask: np.ndarray, keep_fraction: float = 0.1, min_area: int = 1) -> np.ndarray:
    """(H, W) bool: the 8-connected components of `mask` at least `keep_fraction` of the largest and `min_area`
    pixels (none when the largest is smaller)."""
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if count <= 1:
        return np.zeros_like(mask, dtype=bool)
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = np.flatnonzero(areas >= max(min_area, keep_fraction * areas.max())) + 1
    lookup = np.zeros(count, dtype=bool)
    lookup[keep] = True
    return lookup[labels]


def fill_enclosed(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool: `mask` with every background region that does not reach the image border filled."""
    count, labels = cv2.connectedComponents((~mask).astype(np.uint8), connectivity=4)
    border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    outside = np.zeros(count, dtype=bool)
    outside[border] = True
    outside[0] = False  # label 0 is the mask itself
    return ~outside[labels]


def _normalised_square(difference: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """(H, W) float32: sum over channels of (difference / sigma)^2."""
    return _weighted_dot(difference, difference, 1.0 / np.square(sigma))


def _weighted_dot(a: np.ndarray, b: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """(H, W) float32: sum over channels c of weight[c] * a[..., c] * b[..., c] for (H, W, 3) float32 a, b."""
    return cv2.transform(a * b, np.asarray(weight, dtype=np.float32).reshape(1, 3))


def _blur_noise_gain() -> float:
    """How much the blur scales white noise's standard deviation: the 2D kernel k k^T has L2 norm sum(k^2)."""
    kernel = cv2.getGaussianKernel(_BLUR_TAPS, _BLUR_SIGMA_PX).ravel()
    return float(np.sum(kernel**2))


def _shadow(
    image: np.ndarray, plate: np.ndarray, sigma: np.ndarray, false_alarm: float, mask: np.ndarray
) -> np.ndarray:
    """(H, W) bool: the pixels of `mask` that are the backdrop in a shadow: the plate darkened by a factor s >=
    SHADOW_MIN_RATIO with its chroma and texture unchanged, in a region of such pixels where the darkening is
    significant somewhere (so a faint penumbra belongs to its shadow, while faint edges of the subject next to the
    plain backdrop, where s ~ 1, are left alone).

    image, plate: (H, W, 3) float32; sigma: (3,) the noise of their difference. s is the median over 5x5 pixels of the
    per-pixel noise-weighted scale of the plate onto the image (a shadow varies slowly; the median ignores the
    subject where it covers less than half the window). The residual image - s * plate must then be noise both at the
    pixel (chi-square, 3 degrees of freedom) and over the window (its median): a shadow darkens the backdrop's own
    texture, while a subject of the backdrop's hue (grey hair on a grey cloth) has texture of its own (strands,
    shading) that the window's median sees."""
    weight = 1.0 / np.square(sigma)
    plate_energy = _weighted_dot(plate, plate, weight)
    scale = _weighted_dot(image, plate, weight) / np.maximum(plate_energy, 1e-12)
    scale = cv2.medianBlur(scale.astype(np.float32), 5)
    weak = mask & (scale >= SHADOW_MIN_RATIO) & (scale < 1.0)
    if not weak.any():
        return weak
    energy = _normalised_square(image - scale[:, :, None] * plate, sigma)
    weak &= energy <= chi2_quantile(false_alarm, 3)
    weak &= cv2.medianBlur(energy, 5) <= _median_chi2_quantile(false_alarm, 3, 25)
    # Significant: darker than noise could make a pixel (one degree of freedom, the brightness).
    strong = weak & (np.square(1.0 - scale) * plate_energy > chi2_quantile(false_alarm, 1))
    if not strong.any():
        return strong
    count, labels = cv2.connectedComponents(weak.astype(np.uint8), connectivity=8)
    seeded = np.zeros(count, dtype=bool)
    seeded[np.unique(labels[strong])] = True
    seeded[0] = False
    return seeded[labels]


def _median_chi2_quantile(false_alarm: float, dof: int, samples: int) -> float:
    """The threshold t that the median of `samples` independent chi-square(dof) values exceeds with probability
    `false_alarm`: the median exceeds t when more than half of them do (a binomial tail in p = P(chi2 > t))."""
    half = samples // 2  # the median exceeds t when at least half + 1 of the samples do

    def exceeds(q: float) -> float:  # P(more than `half` of the samples exceed t) when each does with probability q
        return sum(math.comb(samples, j) * q**j * (1.0 - q) ** (samples - j) for j in range(half + 1, samples + 1))

    # exceeds() rises with q (scipy's brentq and binom cost the import chi2_quantile avoids)
    return chi2_quantile(_bisect(lambda q: exceeds(q) < false_alarm, 1e-12, 0.5), dof)


def _blur(image: np.ndarray) -> np.ndarray:
    return cv2.GaussianBlur(image, (_BLUR_TAPS, _BLUR_TAPS), _BLUR_SIGMA_PX, borderType=cv2.BORDER_REFLECT)


def _depth_cues(
    depth: np.ndarray, plate_depth: np.ndarray | None, shape: tuple[int, int], tolerance: float
) -> tuple[np.ndarray, np.ndarray]:
    """(near, far) (H, W) bool: valid depth in front of the plate's (or where the plate has none), valid depth at it."""
    depth = np.asarray(depth, dtype=np.float32)
    if depth.shape != shape:
        raise ConfigError(f"the depth image is {_size(depth)} but its colour image is {shape[1]}x{shape[0]}")
    valid = np.isfinite(depth) & (depth > 0)
    if plate_depth is None:
        return valid, np.zeros(shape, dtype=bool)
    plate_depth = np.asarray(plate_depth, dtype=np.float32)
    if plate_depth.shape != shape:
        raise ConfigError(f"the plate's depth image is {_size(plate_depth)} but the image is {shape[1]}x{shape[0]}")
    plate_valid = np.isfinite(plate_depth) & (plate_depth > 0)
    with np.errstate(invalid="ignore"):
        in_front = depth < plate_depth * np.float32(1.0 - tolerance)
    near = valid & (~plate_valid | in_front)
    return near, valid & plate_valid & ~in_front


def _refine_border(
    mask: np.ndarray, image: np.ndarray, plate: np.ndarray, sigma: np.ndarray, false_alarm: float
) -> np.ndarray:
    """Re-decide the band 3 px either side of the silhouette (as far as the blurred test can spread the mask) by
    coverage. A mixed pixel is alpha * F + (1 - alpha) * B: F is the mean colour of the subject's interior nearby, B
    the plate scaled per channel by how the backdrop nearby differs from it in this image (a shadow, a change of
    exposure), and the pixel is foreground when alpha, its difference from B projected onto F - B, exceeds 1/2.
    Pixels with no interior nearby, or no significant F - B, keep their value. Depth does not overrule this: at a
    silhouette a depth pixel is one sample (on a stereo camera, a guess, and flying pixels sit on the backdrop), while
    the colour says how much of the pixel the subject covers."""
    # The band's half width; the neighbourhood (px) that gives F and B, weighted by a Gaussian so the nearest interior
    # and exterior count most (15 px reaches the interior from the band's far side).
    reach, window, spread_px = 3, 15, 2.0
    y0, y1, x0, x1 = _bounding_box(mask, reach + window)
    crop = mask[y0:y1, x0:x1].astype(np.uint8)
    image, plate = image[y0:y1, x0:x1], plate[y0:y1, x0:x1]
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * reach + 1, 2 * reach + 1))
    interior = cv2.erode(crop, kernel, borderType=cv2.BORDER_REPLICATE)
    exterior = cv2.erode(1 - crop, kernel, borderType=cv2.BORDER_REPLICATE)
    band = (interior == 0) & (exterior == 0)
    if not band.any():
        return mask

    def local_sum(values: np.ndarray) -> np.ndarray:
        return cv2.GaussianBlur(values, (window, window), spread_px, borderType=cv2.BORDER_CONSTANT)

    inside, outside = interior.astype(np.float32), exterior.astype(np.float32)
    inside_weight, outside_weight = local_sum(inside), local_sum(outside)
    gain = local_sum(image * outside[:, :, None]) / np.maximum(local_sum(plate * outside[:, :, None]), 1e-30)
    gain[outside_weight == 0] = 1.0
    background = plate * gain
    foreground = local_sum(image * inside[:, :, None]) / np.maximum(inside_weight, 1e-30)[:, :, None]
    contrast = foreground - background
    weight_c = 1.0 / np.square(sigma)
    contrast_sq = _weighted_dot(contrast, contrast, weight_c)
    alpha = _weighted_dot(image - background, contrast, weight_c) / np.maximum(contrast_sq, np.float32(1e-12))
    decidable = band & (inside_weight > 0) & (contrast_sq > chi2_quantile(false_alarm, 3))
    refined = mask.copy()
    refined[y0:y1, x0:x1][decidable] = alpha[decidable] > 0.5
    return refined


def _bounding_box(mask: np.ndarray, margin: int) -> tuple[int, int, int, int]:
    """(y0, y1, x0, x1), ends exclusive: the box around a non-empty mask's pixels, grown by `margin`, in the image."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    return (
        max(rows[0] - margin, 0),
        min(rows[-1] + margin + 1, mask.shape[0]),
        max(cols[0] - margin, 0),
        min(cols[-1] + margin + 1, mask.shape[1]),
    )


def _size(array: np.ndarray) -> str:
    return f"{array.shape[1]}x{array.shape[0]}"


def load_plates(capture_dir: str | Path, frameset: int = 0) -> dict[str, np.ndarray]:
    """view -> (H, W, 3) uint8 BGR plate of one frameset of a background capture (rig capture --background).

    ConfigError when the capture is not a background capture or has no such frameset; StorageError when it is
    incomplete or a file cannot be read."""
    directory = Path(capture_dir)
    plates = {}
    for view, entry in _background_views(directory, frameset).items():
        image = cv2.imread(str(directory / entry["path"]), cv2.IMREAD_COLOR)
        if image is None:
            raise StorageError(f"cannot read the plate {directory / entry['path']}")
        plates[view] = image
    return plates


def load_plate_depths(capture_dir: str | Path, frameset: int = 0) -> dict[str, np.ndarray]:
    """view -> (H, W) float32 metres (0 = none) for the views of a background capture's frameset that have depth."""
    from capture.store import depth_from_png

    directory = Path(capture_dir)
    depths = {}
    for view, entry in _background_views(directory, frameset).items():
        if "depth" in entry:
            values = cv2.imread(str(directory / entry["depth"]["path"]), cv2.IMREAD_UNCHANGED)
            if values is None:
                raise StorageError(f"cannot read the plate depth {directory / entry['depth']['path']}")
            depths[view] = depth_from_png(values)
    return depths


def _background_views(directory: Path, frameset: int) -> dict[str, dict]:
    """The manifest's view entries of one frameset of a complete background capture (paths relative to it)."""
    from capture.store import BACKGROUND_KIND, read_manifest

    manifest = read_manifest(directory)
    if manifest.get("kind") != BACKGROUND_KIND:
        raise ConfigError(
            f"{directory} is a {manifest.get('kind')!r} capture, not a background capture of the empty rig "
            "(rig capture --background)"
        )
    if manifest.get("complete") is not True:
        raise StorageError(
            f"{directory}: the background capture is incomplete ({manifest.get('status')}); take another"
        )
    framesets = {f.get("index"): f for f in manifest.get("framesets", [])}
    if frameset not in framesets:
        raise ConfigError(f"{directory} has no frameset {frameset} (it has {sorted(framesets)})")
    return framesets[frameset]["views"]
