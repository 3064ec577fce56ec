"""Writing frames as a video or an image sequence: an .mp4 (OpenCV, fourcc mp4v, read back to check it) or a folder
of numbered PNGs, written beside the output as <name>.partial and renamed when complete (renders of the light field
morphable model, `pipeline.render`, and of lumigraphs, `pipeline.morph_video`)."""

from __future__ import annotations

import math
import os
import shutil
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rig.errors import ConfigError, StorageError

VIDEO_SUFFIXES = (".mp4",)
VIDEO_FOURCC = "mp4v"


def to_uint8(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) float [0, 1] or uint8 -> uint8 (rounded, clipped). ConfigError for any other shape or dtype."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ConfigError(f"a frame must be an (H, W, 3) BGR image, got shape {image.shape}")
    if image.dtype == np.uint8:
        return image
    if not np.issubdtype(image.dtype, np.floating):
        raise ConfigError(f"a frame must be uint8 or float in [0, 1], got dtype {image.dtype}")
    return (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)


def _prepare_output(path: Path) -> Path:
    """The partial path to write to (beside `path`); StorageError when `path` is taken or its folder unwritable."""
    if path.exists() and (path.is_file() or any(path.iterdir())):
        raise StorageError(f"{path} already exists; renders are never overwritten (choose another output)")
    parent = path.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise StorageError(f"cannot create the output folder {parent}: {exc.strerror or exc}") from None
    if not os.access(parent, os.W_OK):
        raise StorageError(f"the output folder {parent} is not writable")
    partial = path.with_name(path.stem + ".partial" + path.suffix)
    if partial.is_dir():
        shutil.rmtree(partial)
    elif partial.exists():
        partial.unlink()
    return partial


def write_video(frames: Iterable[np.ndarray], path: str | Path, fps: float = 24) -> dict[str, Any]:
    """Write `frames` ((H, W, 3) float32 [0, 1] or uint8 BGR, all one size) as an .mp4 (OpenCV, fourcc mp4v) or,
    when `path` has no suffix, as a folder of numbered PNGs (frame_00000.png, ...). An odd-sized video is padded
    with a black line to even (w, h) (MPEG-4 needs them). The output is written beside `path` as <name>.partial and
    renamed when complete; the video is read back to check it. Returns {path, format, frames, size: [w, h], fps}.
    ConfigError for a bad path, fps or frame; StorageError when the output exists or cannot be written (including
    an OpenCV build without the mp4v codec)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix and suffix not in VIDEO_SUFFIXES:
        raise ConfigError(f"{path}: write a video as {', '.join(VIDEO_SUFFIXES)} or an image sequence to a folder")
    if not (math.isfinite(fps) and fps > 0):
        raise ConfigError(f"fps must be a positive number, got {fps}")
    partial = _prepare_output(path)
    sink: _Mp4Sink | _PngSink = _Mp4Sink(partial, fps) if suffix else _PngSink(partial)
    size: tuple[int, int] | None = None
    count = 0
    try:
        for frame in frames:
            pixels = to_uint8(frame)
            if size is None:
                size = (pixels.shape[1], pixels.shape[0])
            elif (pixels.shape[1], pixels.shape[0]) != size:
                raise ConfigError(
                    f"frame {count} is {pixels.shape[1]}x{pixels.shape[0]}, the first was {size[0]}x{size[1]}"
                )
            sink.write(pixels)
            count += 1
        if size is None:
            raise ConfigError(f"{path}: no frames to write")
        written_size = sink.close(count)
        if path.is_dir():
            path.rmdir()  # empty (checked above)
        partial.rename(path)
    except BaseException:
        sink.abort()
        if partial.is_dir():
            shutil.rmtree(partial, ignore_errors=True)
        elif partial.exists():
            partial.unlink()
        raise
    return {
        "path": str(path),
        "format": "mp4" if suffix else "png-sequence",
        "frames": count,
        "size": list(written_size),
        "fps": float(fps),
    }


class _PngSink:
    """Numbered PNGs in a new folder."""

    def __init__(self, folder: Path):
        self.folder = folder
        self.count = 0
        self.size = (0, 0)
        folder.mkdir()

    def write(self, pixels: np.ndarray) -> None:
        name = self.folder / f"frame_{self.count:05d}.png"
        if not cv2.imwrite(str(name), pixels):
            raise StorageError(f"cannot write {name}")
        self.count += 1
        self.size = (pixels.shape[1], pixels.shape[0])

    def close(self, frames: int) -> tuple[int, int]:
        return self.size

    def abort(self) -> None:
        pass


class _Mp4Sink:
    """An MPEG-4 video through cv2.VideoWriter, opened at the first frame's size (padded to even), read back on
    close."""

    def __init__(self, path: Path, fps: float):
        self.path = path
        self.fps = float(fps)
        self.writer: cv2.VideoWriter | None = None
        self.size = (0, 0)

    def write(self, pixels: np.ndarray) -> None:
        h, w = pixels.shape[:2]
        if self.writer is None:
            # MPEG-4 codes even sizes only (OpenCV would silently crop): pad odd frames by one black line
            self.size = (w + w % 2, h + h % 2)
            self.writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*VIDEO_FOURCC), self.fps, self.size)
            if not self.writer.isOpened():
                raise StorageError(
                    f"OpenCV cannot write {self.path.suffix} video to {self.path.parent} (codec {VIDEO_FOURCC!r} "
                    "missing from this build, or the folder is unwritable); give a folder instead to write "
                    "numbered PNGs"
                )
        if (w, h) != self.size:
            pixels = cv2.copyMakeBorder(pixels, 0, self.size[1] - h, 0, self.size[0] - w, cv2.BORDER_CONSTANT, value=0)
        self.writer.write(pixels)

    def close(self, frames: int) -> tuple[int, int]:
        self.abort()
        capture = cv2.VideoCapture(str(self.path))
        try:
            opened = capture.isOpened()
            found = int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) if opened else 0
            size = (int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        finally:
            capture.release()
        if not opened or found != frames or size != self.size:
            raise StorageError(
                f"{self.path}: OpenCV wrote a video it cannot read back ({found} of {frames} frames, "
                f"{size[0]}x{size[1]} for {self.size[0]}x{self.size[1]}); this build's {VIDEO_FOURCC!r} codec seems "
                "broken; give a folder instead to write numbered PNGs"
            )
        return self.size

    def abort(self) -> None:
        if self.writer is not None:
            self.writer.release()
            self.writer = None
