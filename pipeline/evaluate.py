"""Image comparison inside the subject: masked PSNR and SSIM, and the baselines an inferred light field is judged
against (the average light field, the nearest prototype, the input copied, the input warped along the average's
inter-view correspondences); and, for sim captures, the true correspondence between two views from the ground
truth depth and cameras."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.model import LightFieldModel
from pipeline.warp import flow_map, sample
from rig.geometry.camera import CameraModel


def _on_black(
    truth: np.ndarray, true_mask: np.ndarray, predicted: np.ndarray, predicted_mask: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Both subjects on black (H, W, 3) float32 and the union of their masks (H, W) bool."""
    region = np.asarray(true_mask, bool) | np.asarray(predicted_mask, bool)
    a = np.asarray(truth, np.float32) * np.asarray(true_mask, np.float32)[..., None]
    b = np.asarray(predicted, np.float32) * np.asarray(predicted_mask, np.float32)[..., None]
    return a, b, region


def masked_psnr(truth: np.ndarray, true_mask: np.ndarray, predicted: np.ndarray, predicted_mask: np.ndarray) -> float:
    """PSNR (dB, peak 1) of the subjects on black, over the union of both masks. Images (H, W, 3) in [0, 1]."""
    a, b, region = _on_black(truth, true_mask, predicted, predicted_mask)
    if not region.any():
        return float("nan")
    mse = float(np.mean((a[region] - b[region]) ** 2))
    return float(10 * np.log10(1.0 / max(mse, 1e-12)))


def masked_ssim(truth: np.ndarray, true_mask: np.ndarray, predicted: np.ndarray, predicted_mask: np.ndarray) -> float:
    """Mean SSIM (scikit-image, 7x7 window, colour) of the subjects on black, over the union of both masks."""
    from skimage.metrics import structural_similarity

    a, b, region = _on_black(truth, true_mask, predicted, predicted_mask)
    if not region.any():
        return float("nan")
    _, full = structural_similarity(a, b, data_range=1.0, channel_axis=2, full=True)
    return float(full.mean(axis=2)[region].mean())


def warp_along_average(
    model: LightFieldModel, image: np.ndarray, mask: np.ndarray, source: str
) -> tuple[np.ndarray, np.ndarray]:
    """Baseline: the input image (at view `source`, working size) carried to every view by the average light
    field's correspondences. Returns images (V, H, W, 3), masks (V, H, W)."""
    images, masks = [], []
    for flow in model.path_flows_to(source):
        mapping = flow_map(flow)
        warped_mask = sample(np.asarray(mask, np.float32), mapping) > 0.5
        images.append(sample(np.asarray(image, np.float32), mapping) * warped_mask[..., None])
        masks.append(warped_mask)
    return np.stack(images), np.stack(masks)


def region_psnr(image: np.ndarray, truth: np.ndarray, region: np.ndarray) -> float | None:
    """PSNR (dB, peak 255) of two (H, W, 3) uint8 images inside `region` (H, W) bool; None for an empty region,
    inf for identical pixels."""
    if not region.any():
        return None
    error = (image.astype(np.float64) - truth.astype(np.float64))[region]
    mse = float(np.mean(error**2))
    return float("inf") if mse == 0 else float(10 * np.log10(255.0**2 / mse))


def true_correspondence(capture: Any, view: str, other: str) -> tuple[np.ndarray, np.ndarray]:
    """The sim's truth (a capture with `ground_truth/`, `CaptureViews`): for every pixel of `view`, at the capture's
    size, where its surface point lies in `other` ((H, W, 2) float32 pixels) and whether `other` sees it ((H, W)
    bool: its depth there agrees within 1 cm), from the ground-truth depth and cameras."""
    from capture.store import depth_from_png

    truth = Path(capture.capture_dir) / "ground_truth"
    entries = json.loads((truth / "cameras.json").read_text())["cameras"]

    def depth(name: str) -> np.ndarray:
        return depth_from_png(cv2.imread(str(truth / "depth" / "000" / f"{name}.png"), cv2.IMREAD_UNCHANGED))

    here, there = CameraModel.from_json(entries[view]), CameraModel.from_json(entries[other])
    z = depth(view).astype(np.float64)
    h, w = z.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    points_cam = here.unproject(np.stack([xs.ravel(), ys.ravel()], 1), z.ravel())
    projected, z_other = there.project(here.T_cam_rig.inverse().apply(points_cam))
    px = np.clip(np.nan_to_num(np.round(projected[:, 0])), 0, w - 1).astype(int)
    py = np.clip(np.nan_to_num(np.round(projected[:, 1])), 0, h - 1).astype(int)
    seen = (z.ravel() > 0) & (np.abs(depth(other)[py, px] - z_other) < 0.01)
    return projected.reshape(h, w, 2).astype(np.float32), seen.reshape(h, w)
