"""Matching one 2D image to the light field morphable model (the seed paper's section 4) and inferring every view.

1. Pose: the view of the average light field with the least mean squared error against the image (subject on black;
   the image is segmented at its own resolution against the background plate it matches when the model has plates,
   or a mask is given), the error taken on grey gradients (`pose_features`) rather than colours. When the backdrop
   behind the person matches one camera's plate to the noise (`camera_candidates`: the image comes from a camera of
   the rig), only the views whose plates fit as well are candidates; otherwise every view is, and the pose is
   refined between the views (`refine_pose`).
2. Shape and texture of the image: S_novel = flow from the average's view to the image; T_novel = the image
   backward-warped onto the average's grid.
3. Coefficients: c from S_novel ~ sum c_i S_i and b from T_novel ~ sum b_i T_i at that view (the paper's equation 5),
   with sum c_i = sum b_i = 1 (a combination of prototypes around their mean). Solvers: "linear" (ridge-regularised
   least squares over all prototypes), "pca" (the model's principal components with a Gaussian prior by their
   eigenvalues), and "lm" (the pca solution, then the texture refined by Levenberg-Marquardt on the paper's
   objective, equation 4, in the novel image's frame: the synthesised view against the image).
4. Synthesis of every view. `synthesis="input"` (default): each view drawn from the image itself along the model's
   correspondences between the views, in that view's colour response taken from the matched texture combination
   (`pipeline.render.views_from_input`). `synthesis="model"`: the paper's L = (sum b_i T_i) o (sum c_i S_i) per
   view; beyond the paper (`transfer_detail`, on by default) what the model misses of the image at its view —
   texture T_novel - sum b_i T_i where the image sees the subject, and shape S_novel - sum c_i S_i (continued
   smoothly outside) — is carried to every other view along the average light field's inter-view correspondences
   and added to that view's texture and shape. On held-out sim people the first is several dB closer to the truth
   (docs/pipeline.md): the prototypes' per-view shapes are too noisy (DIS flows, ~1.4 px median disagreement between
   neighbouring views) to move the person's features between views as well as the average's own correspondences do.

The result carries a confidence check: an image with (almost) no subject, or whose synthesised view stays far from
it, is flagged `low_confidence` with the reason, never returned as a silent guess.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from pipeline.bootstrap import masked
from pipeline.lightfield import resize_image, resize_mask
from pipeline.model import LightFieldModel, ModelError
from pipeline.warp import backward_warp, flow_map, invert_flow, sample

SOLVERS = ("linear", "pca", "lm")
DEFAULT_SOLVER = "lm"
SYNTHESES = ("input", "model")
DEFAULT_SYNTHESIS = "input"
RIDGE = 1e-3  # "linear": Tikhonov weight relative to the mean squared singular value
# "pca": the residual noise per element the prior is weighed against: the flow's error on a sim head between
# neighbouring cameras is ~0.5 px (bench/flow.py: DIS 0.61 px mean), a texture's ~0.02 (sensor noise plus warping)
SHAPE_NOISE_PX = 0.5
TEXTURE_NOISE = 0.02
MIN_SUBJECT_SHARE = 0.2
MIN_REGION_PX = 100  # of the average's mask area: smaller means no person in the image
MAX_RESIDUAL_RMS = 0.12  # [0, 1] grey RMS of the synthesised view against the image, inside the subject


@dataclass
class MatchResult:
    """view: the estimated pose (a view name); view_errors: MSE per view; b, c: (n,) weights of the prototypes;
    images (V, H, W, 3) float32 and masks (V, H, W) bool: the inferred light field; pose_info: view_by_subject
    and backdrop_views (see estimate_pose); synthesis: how the views were inferred ("input" or "model")."""

    view: str
    view_errors: dict[str, float]
    b: np.ndarray
    c: np.ndarray
    images: np.ndarray
    masks: np.ndarray
    residual_rms: float
    subject_share: float
    low_confidence: bool
    reasons: list[str] = field(default_factory=list)
    timings_s: dict[str, float] = field(default_factory=dict)
    solver: str = DEFAULT_SOLVER
    position: dict[str, Any] | None = None  # the pose refined between the views: row, col, mse, refined
    pose_info: dict[str, Any] = field(default_factory=dict)  # view_by_subject, backdrop candidates
    synthesis: str = DEFAULT_SYNTHESIS

    def to_json(self, model: LightFieldModel) -> dict[str, Any]:
        return {
            "pose": {
                "view": self.view,
                "method": "least MSE against the average light field's views",
                **self.pose_info,
                **(self.position or {}),
            },
            "view_errors": {k: round(v, 6) for k, v in self.view_errors.items()},
            "solver": self.solver,
            "synthesis": self.synthesis,
            "b": [round(float(v), 6) for v in self.b],
            "c": [round(float(v), 6) for v in self.c],
            "subjects": model.subjects,
            "residual_rms": round(self.residual_rms, 5),
            "subject_share": round(self.subject_share, 4),
            "low_confidence": self.low_confidence,
            "reasons": self.reasons,
            "timings_s": {k: round(v, 4) for k, v in self.timings_s.items()},
            "model": str(model.directory),
        }


def prepare_image(model: LightFieldModel, image: np.ndarray) -> np.ndarray:
    """An input image (H, W, 3) uint8 or float BGR at the model's aspect ratio, as float32 [0, 1] at its size."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ModelError(f"the input must be a colour image (H, W, 3), got shape {image.shape}")
    w, h = model.size
    if abs(image.shape[1] * h - image.shape[0] * w) > max(w, h):
        raise ModelError(
            f"the input is {image.shape[1]}x{image.shape[0]}, the model's views {w}x{h}: another aspect ratio "
            "(an image from another camera or rig?)"
        )
    if image.dtype == np.uint8:
        image = image.astype(np.float32) / np.float32(255.0)
    return resize_image(np.asarray(image, np.float32), (w, h))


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


def _segment_against(model: LightFieldModel, image: np.ndarray, index: int) -> np.ndarray:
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


POSE_BLUR_PX = 1.0


def pose_features(image: np.ndarray) -> np.ndarray:
    """What the pose is judged on: the grey gradient (Sobel after a 1 px Gaussian) of the subject on black, (H, W, 2).

    Measured on the default rig at 320x240 (a model of 8 sim people, 4 others' 192 views as inputs): plain MSE of the
    colour images found the right view for 61 %, brightness-normalised colour 87 %, the gradients 99.5 % (the
    subject's skin and hair tone dominates a colour MSE; the gradients carry where the features and the outline are)."""
    grey = cv2.GaussianBlur(np.asarray(image, np.float32).mean(axis=-1), (0, 0), POSE_BLUR_PX)
    return np.stack([cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1)], axis=-1)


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
    cache = model.__dict__.setdefault("_pose_features", {})
    candidates = None
    if mask is None:
        if model.plates is None:
            raise ModelError("this model has no background plates: give the input's mask (--mask FILE)")
        scores = plate_scores(model, image)
        candidates = camera_candidates(model, image, scores)
        plate_index = int(np.argmax(scores[0]))
        full = image if full is None else full
        mask = _segment_against(model, corrected(model, full, plate_index), plate_index)
    for index, view in enumerate(model.views):
        if index not in cache:
            cache[index] = pose_features(np.asarray(model.average[index]))
        features = pose_features(masked(corrected(model, image, index), mask))
        errors[view] = float(np.mean((features - cache[index]) ** 2))
    by_subject = min(errors, key=errors.get)
    allowed = [model.views[i] for i in candidates] if candidates is not None else list(model.views)
    best = min(allowed, key=errors.get)
    info = {"view_by_subject": by_subject, "backdrop_views": None if candidates is None else allowed}
    return model.views.index(best), errors, mask, info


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
PLATE_NOISE_FACTOR = 2.0
PLATE_CANDIDATE_RATIO = 2.0
_CHI2_3_MEDIAN = 2.3660


def plate_scores(model: LightFieldModel, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per view, how the image's backdrop matches that view's background plate, the image colour-corrected as that
    camera would give it, both at 1/PLATE_SCALE of the working size: (matching (V,), the share of pixels within
    PLATE_MATCH_TOLERANCE in every channel; errors (V,), the median over the image of the squared BGR difference).
    Both look past the person, who covers well under half of the frame."""
    w, h = model.size
    small = (max(w // PLATE_SCALE, 8), max(h // PLATE_SCALE, 8))
    cache = model.__dict__.setdefault("_small_plates", {})
    matching, errors = np.empty(len(model.views)), np.empty(len(model.views))
    for index in range(len(model.views)):
        if index not in cache:
            plate = np.asarray(model.plates[index], np.float32) / np.float32(255.0)
            cache[index] = cv2.resize(plate, small, interpolation=cv2.INTER_AREA)
        difference = cv2.resize(corrected(model, image, index), small, interpolation=cv2.INTER_AREA) - cache[index]
        matching[index] = float((np.abs(difference) < PLATE_MATCH_TOLERANCE).all(axis=2).mean())
        errors[index] = float(np.median((difference**2).sum(axis=2)))
    return matching, errors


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
    w, h = model.size
    small = (max(w // PLATE_SCALE, 8), max(h // PLATE_SCALE, 8))
    seen = cv2.resize(corrected(model, image, best), small, interpolation=cv2.INTER_AREA)
    expected = 2.0 * float(np.mean(estimate_noise(seen) ** 2)) * _CHI2_3_MEDIAN
    if errors[best] > PLATE_NOISE_FACTOR * expected:
        return None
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


def _affine_solve(basis: np.ndarray, target: np.ndarray, ridge: float) -> np.ndarray:
    """Weights w (sum 1) minimising ||basis^T w - target||^2 + ridge * ||w - mean||^2 * scale; basis (n, P)."""
    n = basis.shape[0]
    mean = basis.mean(axis=0)
    deviations = basis - mean  # (n, P)
    gram = deviations @ deviations.T
    scale = np.trace(gram) / n
    rhs = deviations @ (target - mean)
    alpha = np.linalg.solve(gram + ridge * scale * np.eye(n), rhs)
    alpha -= alpha.mean()
    return 1.0 / n + alpha


def _pca_solve(
    basis: np.ndarray, target: np.ndarray, mixing: np.ndarray, eigenvalues: np.ndarray, noise_variance: float
) -> np.ndarray:
    """Weights (sum 1) whose deviation from the mean lies in the span of the principal components: the MAP
    estimate with residual noise of variance `noise_variance` per element and a Gaussian prior on each component's
    coefficient of variance eigenvalue / n (the prototypes' spread along it). basis (n, P); mixing (n, k)."""
    n = basis.shape[0]
    mean = basis.mean(axis=0)
    components = mixing.T @ (basis - mean)  # (k, P): the unit components' entries at this view's pixels
    normal = components @ components.T / noise_variance + np.diag(n / np.maximum(eigenvalues, 1e-12))
    beta = np.linalg.solve(normal, components @ (target - mean) / noise_variance)
    alpha = mixing @ beta
    alpha -= alpha.mean()
    return 1.0 / n + alpha


def match_image(
    model: LightFieldModel,
    image: np.ndarray,
    mask: np.ndarray | None = None,
    view: str | None = None,
    solver: str = DEFAULT_SOLVER,
    synthesize: bool = True,
    transfer_detail: bool = True,
    synthesis: str = DEFAULT_SYNTHESIS,
) -> MatchResult:
    """Match `image` (any size with the model's aspect ratio, BGR) and infer every view. mask: the subject's
    (H, W) bool mask at the image's size (default: segmented against the model's plates). view: a known pose
    (default: estimated). synthesis: "input" (the views drawn from the image) or "model" (L = (sum b_i T_i) o
    (sum c_i S_i), with the image's residuals carried when transfer_detail); see the module docstring."""
    from pipeline.flow import compute_flow

    if solver not in SOLVERS:
        raise ModelError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
    if synthesis not in SYNTHESES:
        raise ModelError(f"synthesis must be one of {', '.join(SYNTHESES)}, got {synthesis!r}")
    t0 = time.perf_counter()
    novel = prepare_image(model, image)
    full = segmentation_image(model, image) if mask is None else None
    small_mask = None if mask is None else resize_mask(np.asarray(mask, bool), model.size)
    pose_info: dict[str, Any] = {}
    if view is None:
        index, errors, novel_mask, pose_info = estimate_pose(model, novel, small_mask, full)
    else:
        index = model.view_index(view)
        novel_mask = (
            small_mask if small_mask is not None else _segment_against(model, corrected(model, full, index), index)
        )
        errors = {}
    novel = corrected(model, novel, index)
    # a pose the backdrop pinned to a camera of the rig is that camera's view; otherwise refined between the views
    position = None
    if errors and pose_info.get("backdrop_views"):
        from pipeline.lightfield import view_position

        row, col = view_position(model.views[index])
        position = {"row": float(row), "col": float(col), "mse": errors[model.views[index]], "refined": False}
    elif errors:
        position = refine_pose(model, novel, novel_mask, index, errors)
    t_pose = time.perf_counter()
    reasons: list[str] = []
    average_mask = np.asarray(model.average_mask[index])
    share = float(novel_mask.sum() / max(average_mask.sum(), 1))
    if share < MIN_SUBJECT_SHARE:
        reasons.append(
            f"almost no subject in the image ({share:.0%} of the average's silhouette at {model.views[index]})"
        )
    average = np.asarray(model.average[index])
    flow = compute_flow(masked(average, average_mask), masked(novel, novel_mask), model.info["flow_method"])
    texture, weight = backward_warp(novel, flow, novel_mask)
    t_flow = time.perf_counter()

    region = average_mask & (weight > 0.5)
    y0, y1, x0, x1 = model.view_box(index)  # the region lies inside the average's silhouette, so inside its box
    inside = region[y0:y1, x0:x1]
    shapes = np.asarray(model.shapes[index, :, y0:y1, x0:x1])[:, inside]  # (n, P, 2)
    textures = np.asarray(model.textures[index, :, y0:y1, x0:x1], np.float32)[:, inside]  # (n, P, 3)
    n = shapes.shape[0]
    s_basis, s_target = shapes.reshape(n, -1).astype(np.float64), flow[region].ravel().astype(np.float64)
    t_basis, t_target = textures.reshape(n, -1).astype(np.float64), texture[region].ravel().astype(np.float64)
    if region.sum() < MIN_REGION_PX:
        # nothing to fit: the mean of the prototypes, flagged
        reasons.append(f"only {int(region.sum())} pixels of the subject correspond to the model (need {MIN_REGION_PX})")
        c = b = np.full(n, 1.0 / n)
    elif solver == "linear":
        c = _affine_solve(s_basis, s_target, RIDGE)
        b = _affine_solve(t_basis, t_target, RIDGE)
    else:
        pca = model.pca
        c = _pca_solve(s_basis, s_target, pca["shape_mixing"], pca["shape_eigenvalues"], SHAPE_NOISE_PX**2)
        b = _pca_solve(t_basis, t_target, pca["texture_mixing"], pca["texture_eigenvalues"], TEXTURE_NOISE**2)
    if solver == "lm" and region.sum() >= MIN_REGION_PX:
        b = _refine_texture(model, index, novel, novel_mask, b, c)
    t_solve = time.perf_counter()

    synthesized, synthesized_mask = model.synthesize_view(index, b, c)
    both = synthesized_mask & novel_mask
    residual = float(np.sqrt(np.mean((synthesized[both] - novel[both]) ** 2))) if both.any() else float("inf")
    if residual > MAX_RESIDUAL_RMS:
        reasons.append(f"the synthesised view differs from the image by {residual:.3f} RMS (limit {MAX_RESIDUAL_RMS})")
    if synthesize and synthesis == "input":
        from pipeline.render import views_from_input

        images, masks = views_from_input(model, index, novel, novel_mask, b)
    elif synthesize:
        texture_at = shape_at = None
        if transfer_detail:
            texture_at, shape_at = detail_transfer(model, index, texture, weight * average_mask, flow, b, c)
        images, masks = model.synthesize(b, c, texture_at, shape_at)
    else:
        images = masks = np.zeros((0,))
    t_end = time.perf_counter()
    return MatchResult(
        view=model.views[index],
        view_errors=errors,
        b=b,
        c=c,
        images=images,
        masks=masks,
        residual_rms=residual,
        subject_share=share,
        low_confidence=bool(reasons),
        reasons=reasons,
        timings_s={
            "pose": t_pose - t0,
            "flow": t_flow - t_pose,
            "solve": t_solve - t_flow,
            "synthesis": t_end - t_solve,
            "total": t_end - t0,
        },
        solver=solver,
        position=position,
        pose_info=pose_info,
        synthesis=synthesis,
    )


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


def _refine_texture(
    model: LightFieldModel, index: int, novel: np.ndarray, novel_mask: np.ndarray, b: np.ndarray, c: np.ndarray
) -> np.ndarray:
    """Levenberg-Marquardt on equation 4 over b with c fixed: residual = synthesised view - image inside both
    silhouettes, in the image's frame. The synthesised view is linear in b (the warp by sum c_i S_i is fixed), so
    the Jacobian is the prototypes' textures warped into the image's frame."""
    from scipy.optimize import least_squares

    mapping = flow_map(invert_flow(model.view_shape(index, c)))
    support = sample(np.asarray(model.average_mask[index], np.float32), mapping) > 0.5
    region = support & novel_mask
    if region.sum() < 50:
        return b
    # the prototypes' textures at the mapped points of the region (inside the average's silhouette, so inside its
    # box: only that part of the textures is read and converted)
    y0, y1, x0, x1 = model.view_box(index)
    textures = np.asarray(model.textures[index, :, y0:y1, x0:x1], np.float32)
    points = (mapping[region] - np.array([x0, y0], np.float32)).reshape(-1, 1, 2)
    warped = np.stack([cv2.remap(t, points, None, cv2.INTER_LINEAR).reshape(-1) for t in textures])  # (n, P)
    target = novel[region].ravel()
    n = len(b)
    mean = warped.mean(axis=0)
    deviations = warped - mean  # rows sum to zero: the Jacobian of the residual with respect to alpha
    gram = deviations @ deviations.T
    prior = RIDGE * np.trace(gram) / n
    # The residual is linear in alpha, so its squared norm equals that of the n-row reduced residual
    # L^T alpha - L^-1 J^T r0 (J^T J + prior = L L^T) plus a constant: LM runs on the reduced form, same minimiser.
    normal = gram + prior * np.eye(n)
    lower = np.linalg.cholesky(normal)
    reduced_target = np.linalg.solve(lower, deviations @ (target - mean))

    def residuals(alpha: np.ndarray) -> np.ndarray:
        return lower.T @ alpha - reduced_target

    solution = least_squares(residuals, b - 1.0 / n, jac=lambda _: lower.T, method="lm", max_nfev=20)
    alpha = solution.x - solution.x.mean()
    return 1.0 / n + alpha
