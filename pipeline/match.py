"""Matching one 2D image to the light field morphable model (the seed paper's section 4) and inferring every view.

1. Pose (`pipeline.pose`): the view of the average light field with the least mean squared error against the image
   (subject on black; the image is segmented at its own resolution against the background plate it matches when
   the model has plates, or a mask is given), the error taken on grey gradients (`pose_features`) rather than
   colours. When the backdrop behind the person matches one camera's plate to the noise (`camera_candidates`: the
   image comes from a camera of the rig), only the views whose plates fit as well are candidates; otherwise every
   view is, and the pose is refined between the views (`refine_pose`).
2. Shape and texture of the image: S_novel = flow from the average's view to the image; T_novel = the image
   backward-warped onto the average's grid.
3. Coefficients (`pipeline.match_solvers`): c from S_novel ~ sum c_i S_i and b from T_novel ~ sum b_i T_i at that
   view (the paper's equation 5), with sum c_i = sum b_i = 1 (a combination of prototypes around their mean).
   Solvers: "linear" (ridge-regularised least squares over all prototypes), "pca" (the model's principal components
   with a Gaussian prior by their eigenvalues), and "lm" (the pca solution, then the texture refined by
   Levenberg-Marquardt on the paper's objective, equation 4, in the novel image's frame: the synthesised view against
   the image).
4. Synthesis of every view. `synthesis="input"` (default): each view drawn from the image itself along the model's
   correspondences between the views, in that view's colour response taken from the matched texture combination
   (`pipeline.render.views_from_input`). `synthesis="model"`: the paper's L = (sum b_i T_i) o (sum c_i S_i) per
   view; beyond the paper (`transfer_detail`, on by default; `pipeline.detail_transfer`) what the model misses of
   the image at its view — texture T_novel - sum b_i T_i where the image sees the subject, and shape S_novel -
   sum c_i S_i (continued smoothly outside) — is carried to every other view along the average light field's
   inter-view correspondences and added to that view's texture and shape. On held-out sim people the first is
   several dB closer to the truth (docs/pipeline.md). `correspondence="person"` draws the input's pixels along the
   matched person's own correspondence instead of the average's (`pipeline.person_views`); measured, it loses to
   the average's (docs/pipeline.md: the average's correspondence is off every person's true one by a common error
   that no person's shape carries, and the person-specific part is below what the flows between people resolve).

The result carries a confidence check: an image with (almost) no subject, or whose synthesised view stays far from
it, is flagged `low_confidence` with the reason, never returned as a silent guess. `pipeline.match_output` writes a
match to disk.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.bootstrap import masked
from pipeline.detail_transfer import detail_transfer
from pipeline.lightfield import resize_image, resize_mask
from pipeline.match_solvers import (
    RIDGE,
    SHAPE_NOISE_PX,
    TEXTURE_NOISE,
    affine_solve,
    pca_solve,
    refine_texture,
)
from pipeline.model import LightFieldModel
from pipeline.pose import corrected, estimate_pose, refine_pose, segment_against, segmentation_image
from pipeline.warp import backward_warp
from rig.errors import ModelError

SOLVERS = ("linear", "pca", "lm")
DEFAULT_SOLVER = "lm"
SYNTHESES = ("input", "model")
DEFAULT_SYNTHESIS = "input"
CORRESPONDENCES = ("average", "person")
DEFAULT_CORRESPONDENCE = "average"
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


def match_image(
    model: LightFieldModel,
    image: np.ndarray,
    mask: np.ndarray | None = None,
    view: str | None = None,
    solver: str = DEFAULT_SOLVER,
    synthesize: bool = True,
    transfer_detail: bool = True,
    synthesis: str = DEFAULT_SYNTHESIS,
    correspondence: str = DEFAULT_CORRESPONDENCE,
    shape_weight: float = 1.0,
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
    if correspondence not in CORRESPONDENCES:
        raise ModelError(f"correspondence must be one of {', '.join(CORRESPONDENCES)}, got {correspondence!r}")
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
            small_mask if small_mask is not None else segment_against(model, corrected(model, full, index), index)
        )
        errors = {}
    # a photo no plate fits (pipeline.pose.photo_pose) comes in the view's frame and colour, its pose already found
    photo, position = pose_info.pop("image", None), pose_info.pop("position", None)
    novel = corrected(model, novel, index) if photo is None else photo
    # a pose the backdrop pinned to a camera of the rig is that camera's view; otherwise refined between the views
    if position is None and errors and pose_info.get("backdrop_views"):
        from pipeline.lightfield import view_position

        row, col = view_position(model.views[index])
        position = {"row": float(row), "col": float(col), "mse": errors[model.views[index]], "refined": False}
    elif position is None and errors:
        position = refine_pose(model, novel, novel_mask, index, errors)
    t_pose = time.perf_counter()
    reasons: list[str] = list(pose_info.pop("reasons", []))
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
    shapes = np.asarray(model.shapes[index, :, y0:y1, x0:x1], np.float32)[:, inside]  # (n, P, 2)
    textures = np.asarray(model.textures[index, :, y0:y1, x0:x1], np.float32)[:, inside]  # (n, P, 3)
    n = shapes.shape[0]
    s_basis, s_target = shapes.reshape(n, -1).astype(np.float64), flow[region].ravel().astype(np.float64)
    t_basis, t_target = textures.reshape(n, -1).astype(np.float64), texture[region].ravel().astype(np.float64)
    if region.sum() < MIN_REGION_PX:
        # nothing to fit: the mean of the prototypes, flagged
        reasons.append(f"only {int(region.sum())} pixels of the subject correspond to the model (need {MIN_REGION_PX})")
        c = b = np.full(n, 1.0 / n)
    elif solver == "linear":
        c = affine_solve(s_basis, s_target, RIDGE)
        b = affine_solve(t_basis, t_target, RIDGE)
    else:
        pca = model.pca
        c = pca_solve(s_basis, s_target, pca["shape_mixing"], pca["shape_eigenvalues"], SHAPE_NOISE_PX**2)
        b = pca_solve(t_basis, t_target, pca["texture_mixing"], pca["texture_eigenvalues"], TEXTURE_NOISE**2)
    if solver == "lm" and region.sum() >= MIN_REGION_PX:
        b = refine_texture(model, index, novel, novel_mask, b, c)
    t_solve = time.perf_counter()

    synthesized, synthesized_mask = model.synthesize_view(index, b, c)
    both = synthesized_mask & novel_mask
    residual = float(np.sqrt(np.mean((synthesized[both] - novel[both]) ** 2))) if both.any() else float("inf")
    if residual > MAX_RESIDUAL_RMS:
        reasons.append(f"the synthesised view differs from the image by {residual:.3f} RMS (limit {MAX_RESIDUAL_RMS})")
    if synthesize and synthesis == "input":
        from pipeline.render import views_from_input

        flows = None
        if correspondence == "person":
            from pipeline.person_views import person_flows

            flows = person_flows(model, index, c, flow, region, shape_weight)
        images, masks = views_from_input(model, index, novel, novel_mask, b, flows=flows)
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
