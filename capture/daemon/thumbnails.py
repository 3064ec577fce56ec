"""The contact sheet: the latest frame of every view as a small JPEG, kept in memory.

The runner hands each stored frame to `offer()` (on its writer threads); making a thumbnail from the frame already in
memory costs well under a millisecond (an area resize and a small JPEG), so the page can show a capture live without
reading anything back from disk.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from rig.types import Frame

THUMBNAIL_WIDTH = 96  # px; the 6x8 sheet is then ~770 px wide
_JPEG = [cv2.IMWRITE_JPEG_QUALITY, 75]


@dataclass(frozen=True)
class Thumbnail:
    view: str
    version: int  # increases with every new thumbnail of any view (a cache key for the page)
    frameset: int
    jpeg: bytes
    size: tuple[int, int]  # (w, h) px


def make_thumbnail(image: np.ndarray, width: int = THUMBNAIL_WIDTH) -> tuple[bytes, tuple[int, int]]:
    """JPEG bytes and (w, h) of `image` ((H, W, 3) uint8 BGR, or (H, W) grey) scaled to `width` px wide."""
    height, full_width = image.shape[:2]
    size = (width, max(1, round(height * width / full_width)))
    small = cv2.resize(image, size, interpolation=cv2.INTER_AREA) if full_width > width else image
    ok, buffer = cv2.imencode(".jpg", small, _JPEG)
    if not ok:
        raise ValueError(f"could not encode a {image.shape} thumbnail")
    return buffer.tobytes(), (int(small.shape[1]), int(small.shape[0]))


class ThumbnailSheet:
    """Latest thumbnail per view. `on_update(thumbnail)` is called after each new one (must not raise)."""

    def __init__(self, on_update: Callable[[Thumbnail], None] | None = None):
        self._lock = threading.Lock()
        self._thumbnails: dict[str, Thumbnail] = {}
        # Versions go on from the clock, so a page open across a daemon restart never takes the new thumbnails for
        # older ones than those it shows (it keeps the highest version it drew).
        self._version = time.time_ns() // 1_000_000
        self.on_update = on_update

    def offer(self, index: int, frame: Frame) -> None:
        """Make and keep the thumbnail of one stored frame (frameset `index`)."""
        image = frame.image
        if image is None and frame.encoded is not None:  # a JPEG as the camera sent it: decode at 1/4 size
            image = cv2.imdecode(np.frombuffer(frame.encoded, np.uint8), cv2.IMREAD_REDUCED_COLOR_4)
        if image is None:
            return
        self._keep(str(frame.camera), index, image, replace=True)

    def offer_file(self, view: str, index: int, path: Path) -> None:
        """The thumbnail of a stored frame file (PNG or JPEG), kept only where `view` has none yet (a frame of the
        running capture is newer than any file read at start)."""
        image = cv2.imread(str(path), cv2.IMREAD_REDUCED_COLOR_2 if path.suffix == ".jpg" else cv2.IMREAD_COLOR)
        if image is not None:
            self._keep(view, index, image, replace=False)

    def _keep(self, view: str, index: int, image: np.ndarray, replace: bool) -> None:
        jpeg, size = make_thumbnail(image)
        with self._lock:
            if not replace and view in self._thumbnails:
                return
            self._version += 1
            thumbnail = Thumbnail(view, self._version, int(index), jpeg, size)
            self._thumbnails[thumbnail.view] = thumbnail
        if self.on_update is not None:
            self.on_update(thumbnail)

    def get(self, view: str) -> Thumbnail | None:
        with self._lock:
            return self._thumbnails.get(view)

    def versions(self) -> dict[str, int]:
        """{view: version} of every view that has a thumbnail."""
        with self._lock:
            return {view: t.version for view, t in self._thumbnails.items()}
