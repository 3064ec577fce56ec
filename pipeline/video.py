"""Writing frames as a video or an image sequence: an .mp4 that browsers play (H.264 by libx264 through PyAV, yuv420p,
moov atom first, read back by decoding to check it) or a folder of numbered PNGs, written beside the output as
<name>.partial and renamed when complete (renders of the light field morphable model, `pipeline.render`, and of
lumigraphs, `pipeline.morph_video`)."""

from __future__ import annotations

import contextlib
import errno
import math
import os
import shutil
from collections.abc import Iterable
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import cv2
import numpy as np
from av.video.reformatter import ColorPrimaries, ColorRange, Colorspace, ColorTrc, Interpolation

from rig.errors import ConfigError, DiskFull, StorageError

VIDEO_SUFFIXES = (".mp4",)
# libx264 from PyAV's wheel (OpenCV's wheels have no H.264 encoder; their mp4v, MPEG-4 Part 2, is not played by
# browsers). yuv420p is the pixel format every browser decodes.
VIDEO_CODEC = "libx264"
VIDEO_PIX_FMT = "yuv420p"
# crf 18: x264's usual "visually lossless" point, at a modest size (measured: 83 kB for 100 frames of a moving
# 320x240 gradient, written and read back in 0.65 s on a loaded 2-core machine). crf 20 saves ~15 % for 0.1-0.25
# grey levels more error (below); renders are small, so the quality is kept.
VIDEO_CRF = 18
# The read back compares the decoded first and last frames with the written ones as a mean absolute difference in BGR
# of 8x8 block means: 4:2:0 chroma and the codec drop fine detail (uniform noise differs by 47 grey levels per pixel
# at crf 18), which averages out, while a wrong conversion or a broken encoder does not (swapped channels: 58).
# Measured at crf 18 (20), 320x240: 0.65 (0.73) for a photograph, 1.2 (1.45) for smooth colour waves, 1.3 (1.5) for
# a moving gradient, 2.1 (2.3) for uniform noise; flat greys 1.0 (limited range rounding).
READBACK_BLOCK = 8
READBACK_MAX_DIFFERENCE = 4.0
# Colour: the frames are sRGB. BT.601 matrix (SMPTE 170M), limited range, tagged in the stream with sRGB's primaries
# (BT.709) and transfer (IEC 61966-2-1) so that browsers and decoders convert back the same way. Headless Chromium
# (software decoding, read through a canvas) shows flat colour patches within 2 grey levels of what was written this
# way, and up to 12 off with the BT.709 matrix (measured on the primaries, white, black, grey and two mixed colours).
# ACCURATE_RND, both ways: swscale's default rounding darkens by ~1.8 grey levels (measured on a grey ramp: 0.1 with
# it, encoding and decoding).
_ENCODE = {"dst_colorspace": Colorspace.ITU601, "dst_color_range": ColorRange.MPEG}
_ENCODE_INTERPOLATION = Interpolation.BILINEAR | Interpolation.ACCURATE_RND
_DECODE_INTERPOLATION = Interpolation.BICUBIC | Interpolation.ACCURATE_RND | Interpolation.FULL_CHR_H_INT
_TAGS = {
    "colorspace": 6,  # AVCOL_SPC_SMPTE170M (the BT.601 matrix)
    "color_primaries": int(ColorPrimaries.BT709),  # sRGB's primaries
    "color_trc": int(ColorTrc.IEC61966_2_1),  # sRGB's transfer
    "color_range": int(ColorRange.MPEG),  # limited, 16-235
}
_NO_VIDEO = "give a folder instead to write numbered PNGs"


def frame_rate(fps: float) -> Fraction:
    """`fps` as an exact rate for the stream's time base: NTSC rates (23.976, 29.97, 59.94) as n*1000/1001, others
    as the nearest fraction with a denominator up to 1001. ConfigError when that leaves 0."""
    ntsc = round(fps * 1.001)
    if ntsc >= 1 and ntsc != fps and abs(fps - ntsc * 1000 / 1001) < 5e-3:
        return Fraction(ntsc * 1000, 1001)
    rate = Fraction(fps).limit_denominator(1001)
    if rate <= 0:
        raise ConfigError(f"fps must be at least 1/1001, got {fps}")
    return rate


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
    """Write `frames` ((H, W, 3) float32 [0, 1] or uint8 BGR, all one size) as an .mp4 (H.264, yuv420p, libx264 at
    crf `VIDEO_CRF` through PyAV; browsers play it) or, when `path` has no suffix, as a folder of numbered PNGs
    (frame_00000.png, ...). An odd-sized video is padded with a black line to even (w, h) (yuv420p needs them); the
    frame rate is `frame_rate(fps)` (exact for 23.976, 29.97, 59.94). The output is written beside `path` as
    <name>.partial and renamed when complete; the video is first decoded back and checked (h264, the frame count
    and size, the first and last frames within `READBACK_MAX_DIFFERENCE`). Returns {path, format, frames,
    size: [w, h], fps}. ConfigError for a bad path, fps or frame; StorageError when the output exists or cannot be
    written (a PyAV error, naming the path; a PyAV without libx264; a read back that differs)."""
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
    """An H.264 .mp4 through PyAV, opened at the first frame's size (padded to even), decoded back on close."""

    def __init__(self, path: Path, fps: float):
        self.path = path
        self.rate = frame_rate(fps)
        self.container: av.container.OutputContainer | None = None
        self.stream: av.video.stream.VideoStream | None = None
        self.size = (0, 0)
        self.first: np.ndarray | None = None
        self.last: np.ndarray | None = None

    def _open(self, w: int, h: int) -> None:
        try:
            av.codec.Codec(VIDEO_CODEC, "w")
        except av.codec.codec.UnknownCodecError:
            raise StorageError(f"this PyAV build has no {VIDEO_CODEC} encoder for {self.path}; {_NO_VIDEO}") from None
        # yuv420p codes even sizes only: pad odd frames by one black line
        self.size = (w + w % 2, h + h % 2)
        with self._errors("open"):
            # +faststart: the index (moov) before the frames, so that a browser plays while the file downloads
            self.container = av.open(str(self.path), "w", format="mp4", container_options={"movflags": "+faststart"})
            stream = self.container.add_stream(VIDEO_CODEC, rate=self.rate, options={"crf": str(VIDEO_CRF)})
            stream.width, stream.height = self.size
            stream.pix_fmt = VIDEO_PIX_FMT
            for name, value in _TAGS.items():
                setattr(stream.codec_context, name, value)
            self.stream = stream

    @contextlib.contextmanager
    def _errors(self, doing: str):
        """PyAV's errors (FFmpegError is an OSError for I/O) as StorageError naming the path (DiskFull for ENOSPC)."""
        try:
            yield
        except (av.FFmpegError, OSError) as exc:
            kind = DiskFull if getattr(exc, "errno", None) == errno.ENOSPC else StorageError
            raise kind(f"cannot {doing} the video {self.path}: {exc}; {_NO_VIDEO}") from None

    def write(self, pixels: np.ndarray) -> None:
        h, w = pixels.shape[:2]
        if self.stream is None:
            self._open(w, h)
        assert self.container is not None and self.stream is not None
        if (w, h) != self.size:
            pixels = cv2.copyMakeBorder(pixels, 0, self.size[1] - h, 0, self.size[0] - w, cv2.BORDER_CONSTANT, value=0)
        else:
            pixels = pixels.copy()  # the caller may reuse its buffer; the first and last frames are checked on close
        if self.first is None:
            self.first = pixels
        self.last = pixels
        with self._errors("write"):
            for packet in self.stream.encode(yuv420p(pixels)):
                self.container.mux(packet)

    def close(self, frames: int) -> tuple[int, int]:
        assert self.container is not None and self.stream is not None
        with self._errors("write"):
            for packet in self.stream.encode():  # flush the encoder's delayed frames
                self.container.mux(packet)
            self.container.close()
        self.container = self.stream = None
        found, problems = self._read_back(frames)
        if problems:
            raise StorageError(
                f"{self.path}: the video read back is not what was written ({'; '.join(problems)}; {found} frames "
                f"decoded); {_NO_VIDEO}"
            )
        return self.size

    def _read_back(self, frames: int) -> tuple[int, list[str]]:
        """Decode the whole file: (frames found, what differs from what was written)."""
        assert self.first is not None and self.last is not None
        problems: list[str] = []
        found = 0
        try:
            with av.open(str(self.path)) as container:
                stream = container.streams.video[0]
                if stream.codec_context.name != "h264":
                    problems.append(f"codec {stream.codec_context.name}, not h264")
                first = last = None
                for frame in container.decode(stream):
                    if first is None:
                        first = frame
                    last = frame
                    found += 1
        except (av.FFmpegError, IndexError) as exc:
            return found, [f"cannot decode it: {exc or 'no video stream'}"]
        if found != frames:
            problems.append(f"{found} of {frames} frames")
        if first is None or last is None:
            return found, problems
        if (first.width, first.height) != self.size or first.format.name != VIDEO_PIX_FMT:
            problems.append(
                f"{first.width}x{first.height} {first.format.name}, written {self.size[0]}x{self.size[1]} "
                f"{VIDEO_PIX_FMT}"
            )
            return found, problems
        for name, decoded, written in (("first", first, self.first), ("last", last, self.last)):
            difference = block_difference(bgr(decoded), written)
            if not difference < READBACK_MAX_DIFFERENCE:
                problems.append(
                    f"the {name} frame differs by {difference:.1f} grey levels (mean of {READBACK_BLOCK}x"
                    f"{READBACK_BLOCK} blocks; at most {READBACK_MAX_DIFFERENCE:g} expected at crf {VIDEO_CRF})"
                )
        return found, problems

    def abort(self) -> None:
        if self.container is not None:
            with contextlib.suppress(av.FFmpegError, OSError):
                self.container.close()
            self.container = self.stream = None


def yuv420p(pixels: np.ndarray) -> av.VideoFrame:
    """A BGR uint8 frame (even size) as the encoder's yuv420p frame (BT.601 matrix, limited range)."""
    frame = av.VideoFrame.from_ndarray(pixels, format="bgr24")
    return frame.reformat(format=VIDEO_PIX_FMT, interpolation=_ENCODE_INTERPOLATION, **_ENCODE)


def bgr(frame: av.VideoFrame) -> np.ndarray:
    """A decoded frame as BGR uint8, converted by the colour space the stream is tagged with."""
    return frame.to_ndarray(format="bgr24", interpolation=_DECODE_INTERPOLATION)


def block_difference(a: np.ndarray, b: np.ndarray, block: int = READBACK_BLOCK) -> float:
    """Mean absolute difference (grey levels, over B, G and R) of two same-sized images' `block`x`block` means."""
    h, w = a.shape[:2]
    size = (max(1, w // block), max(1, h // block))
    coarse = [cv2.resize(x.astype(np.float32), size, interpolation=cv2.INTER_AREA) for x in (a, b)]
    return float(np.abs(coarse[0] - coarse[1]).mean())
