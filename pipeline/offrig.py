"""The pose of a photo that no camera of the rig took: a continuous grid position (row, col) and a scale (the subject
nearer or farther, another focal length) found against the average light field, and the photo brought into the
frame of the nearest view so the rest of the match treats it as that view's image.

The model of the photo's camera: a virtual camera at grid position (u, v) sees the average's point x of view k at
p(x) = x + sum_j w_j(u, v) F_kj(x) (F_kj the average's correspondence from view k to the corner j of (u, v)'s grid
cell, w_j the bilinear weights; `pipeline.render` uses the same), and a camera farther away or with another lens
sees it scaled about the principal point: q(x) = centre + s (p(x) - centre). For each candidate (u, v, s) the photo
is sampled at q(x), the subject on black, and compared with view k of the average on the pose features (grey
gradients, `pipeline.pose_features`). The search: every view at a ladder of scales, then the three best views
refined by Nelder-Mead over (u, v, log s) within one grid spacing of them; the least error wins.

Confidence: such a pose is always reported as uncertain (`low_confidence`): measured on the default rig
(bench/lfmm_offrig.py, docs/pipeline.md) the subject alone does not pin it to 0.25 grid spacings reliably. The
reasons say more when another refined start more than one grid spacing away fits almost as well
(`AMBIGUITY_RATIO`), the subject's outline brought into the view overlaps the average's silhouette there too little
(`MIN_OUTLINE_IOU`), or the scale lies at the edge of the search.

`segment_photo` finds the subject without the plates (`pipeline.backdrop`) and says whether the backdrop is the
rig's (then the exposure and the camera's colour response follow from the plate, `plate_gain`); `locate_photo`
puts the two together for `pipeline.pose.photo_pose`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from pipeline.bootstrap import masked
from pipeline.lightfield import view_position
from pipeline.model import LightFieldModel
from pipeline.segment import iou

SCALES = tuple(float(s) for s in np.exp(np.linspace(np.log(0.65), np.log(1.55), 13)))  # the coarse ladder
MIN_SCALE, MAX_SCALE = 0.6, 1.65  # the subject's size in the photo relative to the rig's views
STARTS = 3  # refined starts (the best views of the coarse search)
# another start ending more than AMBIGUITY_DISTANCE grid spacings away within this ratio of the best error
AMBIGUITY_RATIO = 1.15
AMBIGUITY_DISTANCE = 1.0
# the outline brought into the view against the average's silhouette there
MIN_OUTLINE_IOU = 0.8


@dataclass
class GridFit:
    """The pose found: row, col (continuous grid position), scale (the subject's size relative to the views), the
    anchor view index (nearest to (row, col)), its error (pose-feature MSE), image and mask: (H, W, 3) float32 and
    (H, W) bool, the photo in the anchor view's frame; starts: every refined start (row, col, scale, error);
    outline_iou; reasons: why the pose is uncertain (empty when it is not)."""

    row: float
    col: float
    scale: float
    index: int
    error: float
    image: np.ndarray
    mask: np.ndarray
    view_errors: dict[str, float]
    starts: list[dict[str, float]] = field(default_factory=list)
    outline_iou: float = 0.0
    reasons: list[str] = field(default_factory=list)

    def position(self) -> dict[str, Any]:
        return {
            "row": round(self.row, 3),
            "col": round(self.col, 3),
            "scale": round(self.scale, 4),
            "mse": self.error,
            "refined": True,
            "outline_iou": round(self.outline_iou, 4),
            "starts": self.starts,
        }


SEARCH_LEVEL = 2  # the coarse search and the lattice run at half the working size
SEARCH_BLUR_PX = 1.25  # and on features blurred more (at half size: 2.5 px of the working size): wider basins


def _shrink(image: np.ndarray, level: int) -> np.ndarray:
    if level == 1:
        return image
    h, w = image.shape[:2]
    return cv2.resize(image, (w // level, h // level), interpolation=cv2.INTER_AREA)


def _pose_features(image: np.ndarray, level: int) -> np.ndarray:
    from pipeline.pose_features import pose_features

    return pose_features(image) if level == 1 else pose_features(image, SEARCH_BLUR_PX)


def _features(model: LightFieldModel, index: int, level: int = 1) -> np.ndarray:
    """The pose features of the average's view `index` at 1/level of the working size (cached on the model)."""
    from pipeline.pose_features import POSE_BLUR_PX, average_features

    return average_features(model, index, level, POSE_BLUR_PX if level == 1 else SEARCH_BLUR_PX)


class _Anchor:
    """The photo seen from anchor view k: the correspondences from k to its 3x3 neighbourhood, and the sampling."""

    def __init__(self, model: LightFieldModel, index: int, image: np.ndarray, mask: np.ndarray, level: int = 1) -> None:
        self.model, self.index, self.level = model, index, level
        self.row, self.col = view_position(model.views[index])
        rows, cols = model.grid
        self.flows: dict[tuple[int, int], np.ndarray] = {}
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                r, c = self.row + dr, self.col + dc
                if 0 <= r < rows and 0 <= c < cols:
                    if (dr, dc) == (0, 0):
                        continue
                    self.flows[r, c] = _shrink(np.asarray(model.neighbour_flow(index, dr, dc)), level) / level
        w, h = model.size[0] // level, model.size[1] // level
        self.x, self.y = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        self.centre = np.float32((w - 1) / 2), np.float32((h - 1) / 2)
        self.image, self.mask = _shrink(image, level), _shrink(mask.astype(np.float32), level)
        self.subject = self.image * self.mask[..., None]
        self.reference = _features(model, index, level)

    def clamp(self, u: float, v: float) -> tuple[float, float]:
        rows, cols = self.model.grid
        u = float(np.clip(u, max(self.row - 1, 0), min(self.row + 1, rows - 1)))
        v = float(np.clip(v, max(self.col - 1, 0), min(self.col + 1, cols - 1)))
        return u, v

    def maps(self, u: float, v: float, scale: float) -> tuple[np.ndarray, np.ndarray]:
        """(map_x, map_y) (H, W) float32: where view k's pixel x lies in the photo, q(x) of the module doc."""
        u, v = self.clamp(u, v)
        dx = np.zeros_like(self.x)
        dy = np.zeros_like(self.y)
        r0, c0 = int(np.floor(u)), int(np.floor(v))
        for r, wr in ((r0, 1 - (u - r0)), (r0 + 1, u - r0)):
            for c, wc in ((c0, 1 - (v - c0)), (c0 + 1, v - c0)):
                weight = wr * wc
                if weight <= 1e-9 or (r, c) == (self.row, self.col):
                    continue
                flow = self.flows[r, c]
                dx += np.float32(weight) * flow[..., 0]
                dy += np.float32(weight) * flow[..., 1]
        cx, cy = self.centre
        s = np.float32(scale)
        return cx + s * (self.x + dx - cx), cy + s * (self.y + dy - cy)

    def error(self, u: float, v: float, scale: float) -> float:
        map_x, map_y = self.maps(u, v, scale)
        seen = cv2.remap(self.subject, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return float(np.mean((_pose_features(seen, self.level) - self.reference) ** 2))

    def view(self, u: float, v: float, scale: float) -> tuple[np.ndarray, np.ndarray]:
        """The photo and its mask in view k's frame at pose (u, v, scale); the photo's border continues beyond it."""
        map_x, map_y = self.maps(u, v, scale)
        image = cv2.remap(self.image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        mask = cv2.remap(self.mask, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE) > 0.5
        return image, mask


def _scaled_error(model: LightFieldModel, subject: np.ndarray, index: int, scale: float) -> float:
    """Pose-feature MSE at SEARCH_LEVEL of `subject` (the photo's subject on black, at SEARCH_LEVEL) scaled about
    the centre against view `index` of the average."""
    h, w = subject.shape[:2]
    centre = ((w - 1) / 2, (h - 1) / 2)
    affine = np.array([[scale, 0, centre[0] * (1 - scale)], [0, scale, centre[1] * (1 - scale)]], np.float32)
    seen = cv2.warpAffine(
        subject, affine, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE
    )
    return float(np.mean((_pose_features(seen, SEARCH_LEVEL) - _features(model, index, SEARCH_LEVEL)) ** 2))


def coarse_errors(model: LightFieldModel, image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(V, len(SCALES)) pose-feature MSE (at SEARCH_LEVEL) of the photo scaled by each of SCALES against every view
    of the average."""
    w, h = model.size[0] // SEARCH_LEVEL, model.size[1] // SEARCH_LEVEL
    centre = ((w - 1) / 2, (h - 1) / 2)
    subject = _shrink(masked(image, mask), SEARCH_LEVEL)
    errors = np.empty((len(model.views), len(SCALES)))
    for j, scale in enumerate(SCALES):
        # view pixel x shows the photo at centre + scale (x - centre)
        affine = np.array([[scale, 0, centre[0] * (1 - scale)], [0, scale, centre[1] * (1 - scale)]], np.float32)
        seen = cv2.warpAffine(
            subject, affine, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE
        )
        features = _pose_features(seen, SEARCH_LEVEL)
        for index in range(len(model.views)):
            errors[index, j] = float(np.mean((features - _features(model, index, SEARCH_LEVEL)) ** 2))
    return errors


def _refine_scale(model: LightFieldModel, image: np.ndarray, mask: np.ndarray, index: int, scale: float) -> float:
    """The scale of the photo against view `index`, refined from the ladder's `scale` by golden-section search
    within a ladder step either side."""
    from scipy.optimize import minimize_scalar

    step = float(np.log(SCALES[1] / SCALES[0]))
    subject = _shrink(masked(image, mask), SEARCH_LEVEL)
    result = minimize_scalar(
        lambda t: _scaled_error(model, subject, index, float(np.exp(t))),
        bounds=(np.log(scale) - step, np.log(scale) + step),
        method="bounded",
        options={"xatol": 0.003},
    )
    return float(np.exp(result.x))


LATTICE_STEP = 0.5  # grid spacings between the positions the search starts from


def lattice_errors(
    model: LightFieldModel, image: np.ndarray, mask: np.ndarray, scale: float, anchors: dict[int, _Anchor]
) -> dict[tuple[float, float], float]:
    """(row, col) -> pose-feature MSE of the photo at scale `scale` seen from every position of the grid's
    LATTICE_STEP lattice, each through its nearest view (`anchors`, filled as needed)."""
    rows, cols = model.grid
    errors = {}
    for u in np.arange(0, rows - 1 + 1e-9, LATTICE_STEP):
        for v in np.arange(0, cols - 1 + 1e-9, LATTICE_STEP):
            index = model.view_index(f"r{int(np.floor(u + 0.5))}c{int(np.floor(v + 0.5))}")
            if index not in anchors:
                anchors[index] = _Anchor(model, index, image, mask, SEARCH_LEVEL)
            errors[float(u), float(v)] = anchors[index].error(float(u), float(v), scale)
    return errors


def fit_grid_pose(model: LightFieldModel, image: np.ndarray, mask: np.ndarray) -> GridFit:
    """The continuous pose of `image` ((H, W, 3) float32 [0, 1] BGR at the model's working size, colour-corrected as
    the rig's views are) whose subject is `mask` ((H, W) bool); see the module docstring."""
    from scipy.optimize import minimize

    coarse = coarse_errors(model, image, mask)
    best_scale = coarse.argmin(axis=1)
    view_errors = {view: float(coarse[i, best_scale[i]]) for i, view in enumerate(model.views)}
    first = int(coarse.min(axis=1).argmin())
    scale0 = _refine_scale(model, image, mask, first, SCALES[int(best_scale[first])])
    anchors: dict[int, _Anchor] = {}
    lattice = lattice_errors(model, image, mask, scale0, anchors)
    # the best lattice positions at least a grid spacing apart start the refinement
    picked: list[tuple[float, float]] = []
    for point in sorted(lattice, key=lattice.get):
        if all(np.hypot(point[0] - p[0], point[1] - p[1]) > AMBIGUITY_DISTANCE for p in picked):
            picked.append(point)
        if len(picked) == STARTS:
            break
    starts = []
    for u0, v0 in picked:
        index = model.view_index(f"r{int(np.floor(u0 + 0.5))}c{int(np.floor(v0 + 0.5))}")
        anchor = _Anchor(model, index, image, mask)

        def objective(p: np.ndarray, anchor: _Anchor = anchor) -> float:
            scale = float(np.exp(p[2]))
            if not MIN_SCALE <= scale <= MAX_SCALE:
                return 1e9
            return anchor.error(p[0], p[1], scale)

        start = np.array([u0, v0, np.log(scale0)])
        simplex = start + np.array([[0, 0, 0], [0.2, 0, 0], [0, 0.2, 0], [0, 0, 0.04]])
        result = minimize(
            objective,
            start,
            method="Nelder-Mead",
            options={"initial_simplex": simplex, "xatol": 0.01, "fatol": 1e-7, "maxfev": 80},
        )
        u, v = anchor.clamp(result.x[0], result.x[1])
        starts.append({"row": u, "col": v, "scale": float(np.exp(result.x[2])), "mse": float(result.fun)})
    best = min(range(len(starts)), key=lambda i: starts[i]["mse"])
    u, v, scale, error = (starts[best][k] for k in ("row", "col", "scale", "mse"))
    nearest = model.view_index(f"r{int(np.floor(u + 0.5))}c{int(np.floor(v + 0.5))}")
    anchor = _Anchor(model, nearest, image, mask)
    seen, seen_mask = anchor.view(u, v, scale)
    outline = iou(seen_mask, np.asarray(model.average_mask[nearest]))
    # measured on the default rig (bench/lfmm_offrig.py): the subject alone pins the pose within 0.25 grid spacings
    # for only part of the photos (the average differs from a person more than from its neighbouring view), so a
    # pose no backdrop pinned is always reported as uncertain, with what else was found
    reasons = [
        f"pose (row {u:.2f}, col {v:.2f}, scale {scale:.2f}) from the subject alone: no background plate fits the "
        "photo's backdrop, so no rig camera pins it"
    ]
    for i, other in enumerate(starts):
        distance = np.hypot(other["row"] - u, other["col"] - v)
        if i != best and distance > AMBIGUITY_DISTANCE and other["mse"] <= AMBIGUITY_RATIO * starts[best]["mse"]:
            reasons.append(
                f"ambiguous pose: (row {other['row']:.2f}, col {other['col']:.2f}) fits within "
                f"{other['mse'] / starts[best]['mse'] - 1:.0%} of (row {u:.2f}, col {v:.2f}), {distance:.1f} grid "
                "spacings away"
            )
            break
    if outline < MIN_OUTLINE_IOU:
        reasons.append(
            f"the subject's outline brought into {model.views[nearest]} overlaps the average's by IoU {outline:.2f} "
            f"(need {MIN_OUTLINE_IOU}): the segmentation or the pose is off"
        )
    if not MIN_SCALE * 1.02 <= scale <= MAX_SCALE / 1.02:
        reasons.append(f"the subject's scale {scale:.2f} is at the edge of the search ({MIN_SCALE}..{MAX_SCALE})")
    rounded = [{k: round(val, 4) for k, val in s.items()} for s in starts]
    return GridFit(u, v, scale, nearest, error, seen, seen_mask, view_errors, rounded, outline, reasons)


FREE_SCALE = 1.4  # the subject lies inside the union of the average's silhouettes scaled by this about the centre
GRABCUT_SEEDS = (0.8, 0.9, 1.3)  # sure (intersection of the silhouettes), likely and possible (their union) scales
# a plain backdrop whose colour is a plate's times one factor, within 15 % between the channels, is the rig's (its
# exposure then follows from the plate); the other backdrop (0.55, 0.68, 0.82) against the sim rig's
# (0.80, 0.78, 0.74) is 61 % apart, the rig cameras' colour responses (4 % per channel) under 15 %
RIG_BACKDROP_CHROMA = 0.15


def _scaled_mask(mask: np.ndarray, scale: float, size: tuple[int, int]) -> np.ndarray:
    """(h, w) bool: `mask` scaled by `scale` about its centre and resized to `size` (w, h)."""
    h, w = mask.shape
    affine = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), 0, scale)
    scaled = cv2.warpAffine(mask.astype(np.uint8), affine, (w, h), flags=cv2.INTER_NEAREST)
    return cv2.resize(scaled, size, interpolation=cv2.INTER_NEAREST) > 0


def segment_photo(model: LightFieldModel, full: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
    """The subject of a photo no plate fits: (mask (H, W) bool at the working size, info). full: (H, W, 3) float32
    [0, 1] at the resolution it is segmented at. A plain backdrop is fitted (`pipeline.backdrop`) and the photo
    segmented against it; a textured one goes to GrabCut seeded by the model's silhouettes. info: segmentation
    ("fitted backdrop" or "grabcut"), backdrop (kind "rig" when its colour is the plates' up to one factor, else
    "plain" or "textured"; explained share; colour), and exposure: that factor (None when the backdrop is not the
    rig's: then the photo's exposure cannot be told from it)."""
    from pipeline.backdrop import fit_plain_backdrop, grabcut_subject, unclipped_noise
    from pipeline.lightfield import resize_image, resize_mask
    from pipeline.segment import segment

    silhouettes = np.asarray(model.average_mask)
    union = silhouettes.any(axis=0)
    h, w = full.shape[:2]
    free = ~_scaled_mask(union, FREE_SCALE, (w, h))
    fitted = fit_plain_backdrop(full, free)
    info: dict[str, Any] = {"backdrop": {"explained": round(fitted.explained, 4)}, "exposure": None}
    if fitted.plain:
        mask = segment(
            (np.clip(full, 0, 1) * 255 + 0.5).astype(np.uint8), fitted.plate, image_noise=unclipped_noise(full)
        )
        mask = resize_mask(mask, model.size)
        info["segmentation"] = "fitted backdrop"
        info["backdrop"]["colour_bgr"] = [round(float(v), 4) for v in fitted.colour_bgr]
        if model.plates is not None:
            # against the plate of the closest chroma: the rig cameras' colour responses differ by a few per cent
            plates = np.asarray(model.plates, np.float32).reshape(len(model.views), -1, 3)
            ratios = fitted.colour_bgr[None, :] / np.maximum(np.median(plates, axis=1) / 255.0, 1e-3)
            spread = ratios.max(axis=1) / ratios.min(axis=1) - 1
            rig = bool(spread.min() <= RIG_BACKDROP_CHROMA)
            info["backdrop"]["kind"] = "rig" if rig else "plain"
            info["backdrop"]["chroma_spread"] = round(float(spread.min()), 4)
            info["exposure"] = round(float(ratios[int(spread.argmin())].mean()), 4) if rig else None
        else:
            info["backdrop"]["kind"] = "plain"
    else:
        small = resize_image(full, model.size)
        size = model.size
        sure = _scaled_mask(silhouettes.all(axis=0), GRABCUT_SEEDS[0], size)
        likely = _scaled_mask(union, GRABCUT_SEEDS[1], size)
        possible = _scaled_mask(union, GRABCUT_SEEDS[2], size)
        mask = grabcut_subject(small, sure, likely & ~sure, possible & ~likely & ~sure)
        info["segmentation"] = "grabcut"
        info["backdrop"]["kind"] = "textured"
    return mask, info


def plate_gain(model: LightFieldModel, image: np.ndarray, mask: np.ndarray, index: int) -> np.ndarray:
    """(3,) float32 per-channel gain that brings the backdrop of `image` ((H, W, 3) float32 in view `index`'s frame;
    `mask` its subject) to view `index`'s plate: the ratio of their medians over the backdrop away from the
    subject (the photo's exposure and its camera's colour response against that rig camera's)."""
    ring = ~cv2.dilate(mask.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    plate = np.asarray(model.plates[index], np.float32) / np.float32(255.0)
    if ring.sum() < 100:
        return np.ones(3, np.float32)
    return (np.median(plate[ring], axis=0) / np.maximum(np.median(image[ring], axis=0), 1e-3)).astype(np.float32)


def locate_photo(
    model: LightFieldModel, image: np.ndarray, full: np.ndarray, mask: np.ndarray | None = None
) -> tuple[GridFit, dict[str, Any]]:
    """The pose of a photo from a camera that is not the rig's, with its segmentation and exposure: (the fit, with
    the photo brought into the nearest view's frame and that camera's colour; info for match.json). image: (H, W, 3)
    float32 [0, 1] at the working size; full: the same at the resolution it is segmented at; mask: the subject's at
    the working size if known."""
    info: dict[str, Any] = {"segmentation": "given"} if mask is not None else {}
    if mask is None:
        mask, info = segment_photo(model, full)
    exposure = info.get("exposure")
    normalised = image / np.float32(exposure) if exposure else image
    fit = fit_grid_pose(model, np.clip(normalised, 0, 1), mask)
    if info.get("backdrop", {}).get("kind") == "rig":
        # the whole photo (subject and backdrop) in the anchor's frame, then its backdrop against that plate
        seen = _Anchor(model, fit.index, image, np.ones_like(mask)).view(fit.row, fit.col, fit.scale)[0]
        gain = plate_gain(model, seen, fit.mask, fit.index)
        fit.image = np.clip(seen * gain, 0, 1)
        info["colour_gain_bgr"] = [round(float(g), 4) for g in gain]
    return fit, info
