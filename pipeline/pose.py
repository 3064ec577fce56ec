"""The pose of an image matched to the light field morphable model (the seed paper's section 4, step 1): which view of
the model the image shows.

The view of the average light field with the least mean squared error against the image (subject on black; the image
is segmented at its own resolution against the background plate it matches when the model has plates, or a mask is
given), the error taken on grey gradients (`pose_features`) rather than colours. When the backdrop behind the person
matches one camera's plate to the noise (`camera_candidates`: the image comes from a camera of the rig), only the
views whose plates fit as well are candidates; otherwise every view is, and the pose is refined between the views
(`refine_pose`).
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from pipeline.bootstrap import masked
from pipeline.lightfield import resize_image, resize_mask
from pipeline.model import LightFieldModel
from pipeline.pose_features import average_features, pose_features
from rig.errors import ModelError


def corrected(model: LightFieldModel, image: np.ndarray, index: int) -> np.ndarray:
    """The input as camera `index` would give it after the model's colour correction (none when the model has none
    for that view): value' = gain * value + offset per BGR channel, [0, 1] units."""
    correction = (model.info.get("color") or {}).get(model.views[index])
    if not correction:
        return image
    gain = np.asarray(correction["gain_bgr"], np.float32)
    offset = np.asarray(correction["offset_bgr"], np.float32)
    return np.clip(image * gain + offset, 0, 1)


SEGMENT_MAX_SCALE = 2  # the input is segmented at its own resolution, up to twice the working size


def segmentation_image(model: LightFieldModel, image: np.ndarray) -> np.ndarray:
    """The input (H, W, 3) uint8 or float BGR as float32 [0, 1] at the resolution it is segmented at: its own, or
    SEGMENT_MAX_SCALE times the working size when larger (area-averaged)."""
    image = np.asarray(image)
    image = image.astype(np.float32) / np.float32(255.0) if image.dtype == np.uint8 else image.astype(np.float32)
    w, h = model.size
    if image.shape[1] > SEGMENT_MAX_SCALE * w:
        image = resize_image(image, (SEGMENT_MAX_SCALE * w, SEGMENT_MAX_SCALE * h))
    return image


def segment_against(model: LightFieldModel, image: np.ndarray, index: int) -> np.ndarray:
    """The subject's mask (working size, bool) in `image` (float [0, 1], any size with the model's aspect ratio,
    colour-corrected for view `index`), segmented at the image's own size against view `index`'s plate resized to
    it (bilinear: the backdrop is smooth), then area-averaged to the working size like the model's own masks.
    Measured on 10 held-out sim inputs at 640x480: IoU 0.9975 against the truth, where segmenting the image shrunk
    to 320x240 gave 0.993."""
    from pipeline.segment import segment

    plate = np.asarray(model.plates[index])
    h, w = image.shape[:2]
    if (w, h) != (plate.shape[1], plate.shape[0]):
        plate = cv2.resize(plate, (w, h), interpolation=cv2.INTER_LINEAR)
    mask = segment((np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8), plate)
    return resize_mask(mask, model.size)


def pose_error(image: np.ndarray, mask: np.ndarray, reference: np.ndarray) -> float:
    """MSE of the pose features of the subject (image, mask) against those of `reference` (a subject on black)."""
    return float(np.mean((pose_features(masked(image, mask)) - pose_features(reference)) ** 2))


def estimate_pose(
    model: LightFieldModel, image: np.ndarray, mask: np.ndarray | None, full: np.ndarray | None = None
) -> tuple[int, dict[str, float], np.ndarray, dict[str, Any]]:
    """(view index, pose error per view, the image's mask at that view, pose info): least MSE against the average
    light field's views, on the pose features. image: (H, W, 3) float32 at the working size; full: the same image
    at the resolution it is segmented at (`segmentation_image`; default `image`); mask: the subject's (H, W) bool
    mask at the working size, or None to segment against the plates. When the backdrop identifies the camera
    (`camera_candidates`), only its candidate views compete. Pose info: view_by_subject (the least-MSE view over
    all views), backdrop_views (the candidates, or None)."""
    errors: dict[str, float] = {}
    candidates = None
    if mask is None:
        if model.plates is None:
            raise ModelError("this model has no background plates: give the input's mask (--mask FILE)")
        scores = plate_scores(model, image)
        candidates = camera_candidates(model, image, scores)
        full = image if full is None else full
        if candidates is None:
            return photo_pose(model, image, full)
        plate_index = int(np.argmax(scores[0]))
        mask = segment_against(model, corrected(model, full, plate_index), plate_index)
    for index, view in enumerate(model.views):
        features = pose_features(masked(corrected(model, image, index), mask))
        errors[view] = float(np.mean((features - average_features(model, index)) ** 2))
    by_subject = min(errors, key=errors.get)
    allowed = [model.views[i] for i in candidates] if candidates is not None else list(model.views)
    best = min(allowed, key=errors.get)
    info: dict[str, Any] = {"view_by_subject": by_subject, "backdrop_views": None if candidates is None else allowed}
    if candidates is not None:
        info["segmentation"] = "plate"
        if errors[best] > SUBJECT_AGREEMENT * errors[by_subject]:
            # a photo from elsewhere whose backdrop one rig camera happens to see alike: the subject disagrees
            info["reasons"] = [
                f"the backdrop fits {best}'s plate, but the subject fits {by_subject} better (pose error "
                f"{errors[best]:.4g} against {errors[by_subject]:.4g}): the photo may not be from a rig camera"
            ]
    return model.views.index(best), errors, mask, info


def photo_pose(
    model: LightFieldModel, image: np.ndarray, full: np.ndarray
) -> tuple[int, dict[str, float], np.ndarray, dict[str, Any]]:
    """estimate_pose for a photo whose backdrop no plate fits (`pipeline.offrig.locate_photo`): segmented without
    the plates, a continuous pose (row, col, scale), the photo brought into the nearest view's frame and colour.
    Pose info as estimate_pose's (backdrop_views None) plus segmentation, backdrop, exposure, colour_gain_bgr, and
    for `pipeline.match`, to take out before writing: image ((H, W, 3) float32, the photo in that view's frame and
    colour, used instead of the input), position (row, col, scale, mse, refined, outline_iou, starts) and reasons
    (why the pose is uncertain, for low_confidence)."""
    from pipeline.offrig import locate_photo

    fit, info = locate_photo(model, image, full)
    by_subject = min(fit.view_errors, key=fit.view_errors.get)
    info = {"view_by_subject": by_subject, "backdrop_views": None, **info}
    info.update(image=fit.image, position=fit.position(), reasons=list(fit.reasons))
    return fit.index, fit.view_errors, fit.mask, info


PLATE_SCALE = 2  # plates are compared at half the working size (the noise averaged down, 4x fewer pixels)
# [0, 1]: a pixel matches a plate within this in every channel, at half the working size. Measured on the default
# rig (2 people x 48 views, no colour correction): 0.005 and 0.01 pick the right plate for every view, 0.02 for 90 %
# at 160x120 (neighbouring cameras see nearly the same backdrop), the median difference for 98 %.
PLATE_MATCH_TOLERANCE = 0.01
# A rig camera's own plate matches its image's backdrop to the noise: the median over the image of the squared BGR
# difference is then about 2 sigma^2 x the median of chi-square(3) (both images noisy, 3 channels), measured
# 3.3e-5 for 3.0e-5 expected on the default sim rig; another camera's plate differs by its colour response and
# view of the backdrop (measured 1.25x to 20x the right one's). The plate fits "to the noise" within
# PLATE_NOISE_FACTOR of that expectation; its camera's candidates are the views within PLATE_CANDIDATE_RATIO of it.
# A camera between the grid positions (sim.offrig, neutral colour response) sees nearly the same backdrop as its
# neighbours: measured on the default rig (a 45-person model, 5 people), a rig camera's own plate fits at 0.94-1.23x
# the expectation, the best plate of 20 off-rig photos (between columns, between four cameras, 25 % farther, a 1.3x
# lens) at 1.59-8.5x; at the former 2.0, 3 of those 20 passed for rig cameras and took a wrong view.
PLATE_NOISE_FACTOR = 1.45
PLATE_CANDIDATE_RATIO = 2.0
# ... and with the same colour response: the per-channel median ratio of the image to that plate is grey. Measured
# (same photos): a rig camera's own plate 0.0002-0.0016 apart between the channels, off-rig photos' best plates
# 0.0026-0.019 (the sim's rig cameras differ by 4 % per channel; a real other camera by its own response).
PLATE_CHROMA_TOLERANCE = 0.002
# the subject's pose error at the backdrop's view against its best over all views, beyond which the two disagree:
# measured 1.0 for 5 of 5 rig cameras (default rig, 45-person model), 1.13 for a photo half-way between r0c1 and
# r0c2 whose backdrop r1c4's plate fits to the noise and in colour (neutral response)
SUBJECT_AGREEMENT = 1.1
_CHI2_3_MEDIAN = 2.3660


def plate_scores(model: LightFieldModel, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per view, how the image's backdrop matches that view's background plate, the image colour-corrected as that
    camera would give it, both at 1/PLATE_SCALE of the working size: (matching (V,), the share of pixels within
    PLATE_MATCH_TOLERANCE in every channel; errors (V,), the median over the image of the squared BGR difference).
    Both look past the person, who covers well under half of the frame."""
    small = _plate_size(model)
    matching, errors = np.empty(len(model.views)), np.empty(len(model.views))
    for index in range(len(model.views)):
        difference = cv2.resize(corrected(model, image, index), small, interpolation=cv2.INTER_AREA)
        difference -= small_plate(model, index)
        matching[index] = float((np.abs(difference) < PLATE_MATCH_TOLERANCE).all(axis=2).mean())
        errors[index] = float(np.median((difference**2).sum(axis=2)))
    return matching, errors


def _plate_size(model: LightFieldModel) -> tuple[int, int]:
    w, h = model.size
    return max(w // PLATE_SCALE, 8), max(h // PLATE_SCALE, 8)


def small_plate(model: LightFieldModel, index: int) -> np.ndarray:
    """View `index`'s background plate, float32 [0, 1], at 1/PLATE_SCALE of the working size (cached on the model)."""
    cache = model.__dict__.setdefault("_small_plates", {})
    if index not in cache:
        plate = np.asarray(model.plates[index], np.float32) / np.float32(255.0)
        cache[index] = cv2.resize(plate, _plate_size(model), interpolation=cv2.INTER_AREA)
    return cache[index]


def nearest_plate(model: LightFieldModel, image: np.ndarray) -> int:
    """The view whose background plate the image's background matches: the plate that the most pixels (at half the
    working size) equal within PLATE_MATCH_TOLERANCE. Behind the person the right plate matches to the noise, while
    another camera's plate differs a little everywhere (its view of the backdrop, its colour response). The image is
    then segmented once, against that plate."""
    return int(np.argmax(plate_scores(model, image)[0]))


def camera_candidates(
    model: LightFieldModel, image: np.ndarray, scores: tuple[np.ndarray, np.ndarray] | None = None
) -> list[int] | None:
    """The views the image can come from, judged by its backdrop: when the best plate fits to the noise (the image
    comes from a camera of the rig, under the plates' exposure and lights) and both plate scores agree on it, the
    views whose plates fit within PLATE_CANDIDATE_RATIO of it; else None (an image from between the cameras, or the
    backdrop changed: every view stays a candidate). image: (H, W, 3) float32 at the working size; scores: its
    `plate_scores`."""
    from pipeline.segment import estimate_noise

    matching, errors = plate_scores(model, image) if scores is None else scores
    best = int(np.argmin(errors))
    if best != int(np.argmax(matching)):
        return None
    seen = cv2.resize(corrected(model, image, best), _plate_size(model), interpolation=cv2.INTER_AREA)
    expected = 2.0 * float(np.mean(estimate_noise(seen) ** 2)) * _CHI2_3_MEDIAN
    if errors[best] > PLATE_NOISE_FACTOR * expected:
        return None
    plate = small_plate(model, best)
    ratio = np.median(seen.reshape(-1, 3) / np.maximum(plate.reshape(-1, 3), 1e-3), axis=0)
    if float(ratio.max() - ratio.min()) > PLATE_CHROMA_TOLERANCE:
        return None  # another camera's colour response (or light): not this rig camera
    return [int(i) for i in np.flatnonzero(errors <= PLATE_CANDIDATE_RATIO * errors[best])]


def refine_pose(
    model: LightFieldModel, image: np.ndarray, mask: np.ndarray, index: int, errors: dict[str, float]
) -> dict[str, Any]:
    """The pose between the views: a parabola through the MSE of the best view and its neighbours along each grid
    axis gives a continuous (row, col) within half a view of it; the average light field rendered there through its
    correspondences (pipeline.render) must fit the image better than the view itself, else the view stands."""
    from pipeline.lightfield import view_position
    from pipeline.render import render_view

    row, col = view_position(model.views[index])
    rows, cols = model.grid
    best = errors[model.views[index]]

    def vertex(low: str, high: str) -> float:
        if low not in errors or high not in errors:
            return 0.0
        e_low, e_high = errors[low], errors[high]
        curvature = e_low - 2 * best + e_high
        if curvature <= 0:
            return 0.0
        return float(np.clip(0.5 * (e_low - e_high) / curvature, -0.5, 0.5))

    d_row = vertex(f"r{row - 1}c{col}", f"r{row + 1}c{col}")
    d_col = vertex(f"r{row}c{col - 1}", f"r{row}c{col + 1}")
    refined = {"row": float(row), "col": float(col), "mse": best, "refined": False}
    if d_row == 0.0 and d_col == 0.0:
        return refined
    u, v = float(np.clip(row + d_row, 0, rows - 1)), float(np.clip(col + d_col, 0, cols - 1))
    n = model.prototypes
    mean = np.full(n, 1.0 / n, np.float32)
    # both through the same renderer: the prototypes' mean at the view and between the views
    at_view, _ = render_view(model, float(row), float(col), mean, mean)
    between, _ = render_view(model, u, v, mean, mean)
    best = pose_error(image, mask, at_view)
    mse = pose_error(image, mask, between)
    refined["mse"] = best
    if mse < best:
        refined = {"row": round(u, 3), "col": round(v, 3), "mse": mse, "refined": True}
    return refined
