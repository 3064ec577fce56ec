"""What the pose of an image is judged on (`pipeline.pose`, `pipeline.offrig`): the grey gradients of the subject
on black."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

POSE_BLUR_PX = 1.0


def pose_features(image: np.ndarray, blur_px: float = POSE_BLUR_PX) -> np.ndarray:
    """What the pose is judged on: the grey gradient (Sobel after a `blur_px` Gaussian, 1 px by default) of the
    subject on black, (H, W, 2).

    Measured on the default rig at 320x240 (a model of 8 sim people, 4 others' 192 views as inputs): plain MSE of the
    colour images found the right view for 61 %, brightness-normalised colour 87 %, the gradients 99.5 % (the
    subject's skin and hair tone dominates a colour MSE; the gradients carry where the features and the outline are)."""
    grey = cv2.GaussianBlur(np.asarray(image, np.float32).mean(axis=-1), (0, 0), blur_px)
    return np.stack([cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1)], axis=-1)


def average_features(model: Any, index: int, level: int = 1, blur_px: float = POSE_BLUR_PX) -> np.ndarray:
    """The pose features of the average light field's view `index` (a `LightFieldModel`'s) at 1/level of the
    working size, cached on the model, one cache per level (`pipeline.pose` at level 1, `pipeline.offrig`'s search
    at its own level and blur)."""
    cache = model.__dict__.setdefault("_pose_features" if level == 1 else f"_pose_features_{level}", {})
    if index not in cache:
        average = np.asarray(model.average[index])
        if level != 1:
            h, w = average.shape[:2]
            average = cv2.resize(average, (w // level, h // level), interpolation=cv2.INTER_AREA)
        cache[index] = pose_features(average, blur_px)
    return cache[index]
