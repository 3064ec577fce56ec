"""Reading an image file at the edge: the array, or a StorageError that names the file and what is wrong with it."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from rig.errors import StorageError


def read_image(path: Path, flags: int = cv2.IMREAD_COLOR, where: str = "", hint: str = "") -> np.ndarray:
    """The image at `path` decoded with cv2 `flags` ((H, W, 3) uint8 BGR for the default IMREAD_COLOR; (H, W) for
    IMREAD_GRAYSCALE; as stored, e.g. uint16, for IMREAD_UNCHANGED). StorageError when the file is missing, empty or
    cannot be decoded: "<where>: image <path> does not exist[; <hint>]" (where and hint optional)."""
    path = Path(path)
    prefix = f"{where}: " if where else ""
    if not path.is_file():
        raise StorageError(f"{prefix}image {path} does not exist" + (f"; {hint}" if hint else ""))
    data = np.fromfile(path, np.uint8)
    image = cv2.imdecode(data, flags) if data.size else None
    if image is None:
        raise StorageError(f"{prefix}image {path} could not be decoded (a truncated or non-image file?)")
    return image
