"""A subject's light field L(u, v, s, t) from a capture: the views of one frameset on the rig's grid, at a working
resolution, colour-corrected by the calibration, with the subject's mask.

Views are named r<row>c<col> (DESIGN.md); (u, v) = (row, col). Images are (H, W, 3) float32 BGR in [0, 1] at the
working size (default 320x240, downsampled from the capture with cv2.INTER_AREA); masks (H, W) bool. Loading is per
view (`load_view`) so a model build can stream one view of every subject at a time.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from capture.store import depth_from_png, read_manifest
from rig.errors import ConfigError, StorageError
from rig.image_files import read_image

DEFAULT_SIZE = (320, 240)  # working (width, height)
MASK_SOURCES = ("segment", "truth", "none")
_VIEW = re.compile(r"^r(\d+)c(\d+)$")


def view_position(view: str) -> tuple[int, int]:
    """(row, col) of a view named r<row>c<col>; ConfigError otherwise."""
    match = _VIEW.match(view)
    if not match:
        raise ConfigError(f"view {view!r} is not named r<row>c<col>")
    return int(match.group(1)), int(match.group(2))


def grid_shape(views: list[str] | tuple[str, ...]) -> tuple[int, int]:
    """(rows, cols) of a complete grid of views; ConfigError naming the missing views otherwise."""
    positions = [view_position(v) for v in views]
    rows = max(r for r, _ in positions) + 1
    cols = max(c for _, c in positions) + 1
    missing = sorted(set(grid_views(rows, cols)) - set(views))
    if missing:
        raise ConfigError(f"the views do not fill a {rows}x{cols} grid: {', '.join(missing)} missing")
    return rows, cols


def grid_views(rows: int, cols: int) -> tuple[str, ...]:
    """Every view of a rows x cols grid, row-major."""
    return tuple(f"r{r}c{c}" for r in range(rows) for c in range(cols))


@dataclass(frozen=True)
class CaptureViews:
    """Where one frameset of a capture keeps each view (paths absolute). depth / truth_mask: per view where present."""

    capture_dir: Path
    capture_id: str
    subject: int | None
    views: tuple[str, ...]
    image: dict[str, Path]
    depth: dict[str, Path]
    truth_mask: dict[str, Path]
    depth_scale_m: float
    scene: str | None

    @property
    def grid(self) -> tuple[int, int]:
        return grid_shape(self.views)


def capture_views(capture_dir: str | Path, frameset: int = 0, require_complete: bool = True) -> CaptureViews:
    """The views of frameset `frameset` of the capture in `capture_dir`. StorageError when the capture is incomplete
    (and `require_complete`) or lacks the frameset; ConfigError naming the views missing from the grid."""
    directory = Path(capture_dir)
    manifest = read_manifest(directory)
    if require_complete and not manifest.get("complete"):
        raise StorageError(f"{directory}: the capture is incomplete (status {manifest.get('status')!r}); capture again")
    framesets = {int(f["index"]): f for f in manifest.get("framesets", [])}
    if frameset not in framesets:
        raise StorageError(f"{directory}: no frameset {frameset} (has {sorted(framesets)})")
    entries = framesets[frameset]["views"]
    expected = set(manifest.get("camera_settings") or entries)
    missing = sorted(expected - set(entries))
    if missing:
        raise StorageError(f"{directory}: frameset {frameset} has no frame from {', '.join(missing)}")
    views = tuple(sorted(entries, key=view_position))
    grid_shape(views)
    truth_masks = {}
    if manifest.get("ground_truth"):
        for view in views:
            path = directory / f"ground_truth/masks/{frameset:03d}/{view}.png"
            if path.exists():
                truth_masks[view] = path
    return CaptureViews(
        capture_dir=directory,
        capture_id=str(manifest.get("capture_id", directory.name)),
        subject=manifest.get("subject"),
        views=views,
        image={v: directory / entries[v]["path"] for v in views},
        depth={v: directory / entries[v]["depth"]["path"] for v in views if "depth" in entries[v]},
        truth_mask=truth_masks,
        depth_scale_m=float(manifest.get("depth_scale_m", 1e-4)),
        scene=(manifest.get("scene") or {}).get("name") if isinstance(manifest.get("scene"), dict) else None,
    )


def resize_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W, C) to size (w, h) with INTER_AREA (downsampling) or INTER_LINEAR (upsampling)."""
    if (image.shape[1], image.shape[0]) == tuple(size):
        return image
    shrink = size[0] < image.shape[1]
    return cv2.resize(image, tuple(size), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def resize_mask(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W) bool to size (w, h): area-averaged, then > 0.5."""
    return resize_image(mask.astype(np.float32), size) > 0.5


def load_view(
    capture: CaptureViews,
    view: str,
    size: tuple[int, int] = DEFAULT_SIZE,
    color: Mapping[str, Any] | None = None,
    plate: np.ndarray | None = None,
    plate_depth: np.ndarray | None = None,
    mask_source: str = "segment",
) -> tuple[np.ndarray, np.ndarray]:
    """One view at the working size: (image (H, W, 3) float32 BGR [0, 1], mask (H, W) bool).

    color: the calibration's per-camera correction {"gain_bgr", "offset_bgr"} for this view (applied at capture
    resolution, before resizing). mask_source: "segment" (against `plate`, the background capture's view at capture
    resolution, colour-corrected the same way, plus depth where both have it), "truth" (the sim's ground-truth mask),
    "none" (everything)."""
    from calibrate.color import apply_color_correction

    if mask_source not in MASK_SOURCES:
        raise ConfigError(f"mask source must be one of {', '.join(MASK_SOURCES)}, got {mask_source!r}")
    image = read_image(capture.image[view])
    if color is not None:
        image = apply_color_correction(image, color)
    if mask_source == "truth":
        if view not in capture.truth_mask:
            raise StorageError(f"{capture.capture_dir}: no ground-truth mask for {view} (only sim captures have them)")
        mask = cv2.imread(str(capture.truth_mask[view]), cv2.IMREAD_GRAYSCALE) > 127
    elif mask_source == "segment":
        if plate is None:
            raise ConfigError(
                f"segmenting {view} needs a background capture of the empty rig (rig capture --background)"
            )
        from pipeline.segment import segment

        depth = None
        if view in capture.depth and plate_depth is not None:
            depth = depth_from_png(cv2.imread(str(capture.depth[view]), cv2.IMREAD_UNCHANGED))
        mask = segment(image, plate, depth=depth, plate_depth=plate_depth)
    else:
        mask = np.ones(image.shape[:2], bool)
    if mask.shape != image.shape[:2]:
        raise StorageError(f"{capture.capture_dir}: the mask of {view} is {mask.shape}, its image {image.shape[:2]}")
    small = resize_image(image, size).astype(np.float32) / np.float32(255.0)
    return small, resize_mask(mask, size)


@dataclass
class LightField:
    """All views of one subject: images (V, H, W, 3) float32 BGR [0, 1] and masks (V, H, W) bool, views row-major."""

    views: tuple[str, ...]
    images: np.ndarray
    masks: np.ndarray
    subject: int | None = None
    capture_id: str | None = None

    @property
    def grid(self) -> tuple[int, int]:
        return grid_shape(self.views)

    @property
    def size(self) -> tuple[int, int]:
        return int(self.images.shape[2]), int(self.images.shape[1])

    def view(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        i = self.views.index(name)
        return self.images[i], self.masks[i]


def load_light_field(
    capture_dir: str | Path,
    size: tuple[int, int] = DEFAULT_SIZE,
    calibration: Mapping[str, Any] | None = None,
    plates: Mapping[str, np.ndarray] | None = None,
    mask_source: str = "segment",
) -> LightField:
    """Every view of frameset 0 of a capture (see `load_view`). calibration: the calibration.json document (its
    `color` entry is applied when present); plates: view -> background image at capture resolution."""
    capture = capture_views(capture_dir)
    color = ((calibration or {}).get("color") or {}).get("cameras", {})
    images, masks = [], []
    for view in capture.views:
        plate = None if plates is None else plates.get(view)
        if plate is not None and view in color:
            from calibrate.color import apply_color_correction

            plate = apply_color_correction(plate, color[view])
        image, mask = load_view(capture, view, size, color.get(view), plate, None, mask_source)
        images.append(image)
        masks.append(mask)
    return LightField(capture.views, np.stack(images), np.stack(masks), capture.subject, capture.capture_id)
