"""`pipeline.video`'s .mp4: decoded here with PyAV on its own (not through the module's helpers) to check that it is
H.264 in yuv420p with the moov atom first, the frames, the size (odd frames padded), the pixels and the frame rate; what
a failed write leaves (nothing); and once in headless Chromium (tests/browser.py: Debian's /usr/bin/chromium driven by
playwright; skipped where it is absent) that a browser plays it."""

from __future__ import annotations

import functools
import http.server
import re
import threading
from collections.abc import Iterator
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest

from pipeline import video
from pipeline.video import frame_rate, write_video
from rig.errors import ConfigError, StorageError
from tests.browser import chromium_page, needs_chromium


def gradient(n: int, w: int, h: int) -> list[np.ndarray]:
    """n BGR uint8 frames: a horizontal ramp moving by 8 grey levels a frame (blue, wrapping: a sharp edge that moves),
    a vertical ramp (green) and a diagonal one (red)."""
    y, x = np.mgrid[0:h, 0:w]
    ramps = [y * 255 // (h - 1), (x + y) * 255 // (w + h - 2)]
    return [np.stack([(x * 255 // (w - 1) + 8 * i) % 256, *ramps], -1).astype(np.uint8) for i in range(n)]


def decode(path: Path) -> tuple[dict[str, object], list[av.VideoFrame]]:
    """The video stream's codec, profile, frame rate and colour tags, and its decoded frames."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        c = stream.codec_context
        tags = (c.colorspace, c.color_primaries, c.color_trc, c.color_range)
        info = {"codec": c.name, "profile": c.profile, "rate": stream.average_rate, "tags": tags}
        return info, list(container.decode(stream))


def top_level_boxes(path: Path) -> list[str]:
    """The MP4's top-level box types in file order."""
    data, boxes, at = path.read_bytes(), [], 0
    while at + 8 <= len(data):
        size = int.from_bytes(data[at : at + 4], "big")
        boxes.append(data[at + 4 : at + 8].decode("latin-1"))
        if size == 1:
            size = int.from_bytes(data[at + 8 : at + 16], "big")
        at += size if size else len(data)
    return boxes


def test_mp4_is_h264_yuv420p_with_the_index_first_and_decodes_to_the_frames(tmp_path: Path) -> None:
    frames = gradient(24, 81, 61)  # odd: padded to 82x62
    summary = write_video(frames, tmp_path / "walk.mp4", fps=24)
    assert summary == {"path": str(tmp_path / "walk.mp4"), "format": "mp4", "frames": 24, "size": [82, 62], "fps": 24}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["walk.mp4"]
    boxes = top_level_boxes(tmp_path / "walk.mp4")
    assert boxes[0] == "ftyp" and boxes.index("moov") < boxes.index("mdat"), boxes  # +faststart
    info, decoded = decode(tmp_path / "walk.mp4")
    # BT.601 matrix, sRGB's primaries and transfer, limited range
    assert info == {"codec": "h264", "profile": "High", "rate": 24, "tags": (6, 1, 13, 1)}
    assert len(decoded) == 24
    written = [f.astype(np.float32) for f in frames]
    for i, frame in enumerate(decoded):
        assert (frame.width, frame.height, frame.format.name) == (82, 62, "yuv420p")
        assert frame.time == pytest.approx(i / 24, abs=1e-3)
        image = frame.to_ndarray(format="bgr24").astype(np.float32)
        luma = frame.to_ndarray(format="gray")
        assert luma[61].max() <= 16 and luma[:, 81].max() <= 16  # the black padding (measured at most 9: ringing)
        errors = [np.abs(image[:61, :81] - w).mean() for w in written]
        # measured: at most 3.9 grey levels per pixel (PyAV's default conversion alone darkens by ~1.8), 6.1 or more
        # from every other frame
        assert errors[i] < 5 and int(np.argmin(errors)) == i, (i, errors[i], sorted(errors)[:2])


@pytest.mark.parametrize(
    ("fps", "rate"),
    [(24, Fraction(24)), (30, Fraction(30)), (29.97, Fraction(30000, 1001)), (23.976, Fraction(24000, 1001))],
)
def test_frame_rate_is_exact_in_the_stream(tmp_path: Path, fps: float, rate: Fraction) -> None:
    assert frame_rate(fps) == rate
    write_video([np.full((16, 16, 3), 20 * i, np.uint8) for i in range(10)], tmp_path / "rate.mp4", fps=fps)
    info, decoded = decode(tmp_path / "rate.mp4")
    assert info["rate"] == rate and len(decoded) == 10
    assert decoded[-1].time == pytest.approx(9 / rate, abs=1e-4)
    assert frame_rate(12.5) == Fraction(25, 2)
    with pytest.raises(ConfigError, match="fps"):
        frame_rate(1e-6)


def test_a_frame_of_another_size_midway_leaves_nothing_behind(tmp_path: Path) -> None:
    def frames() -> Iterator[np.ndarray]:
        yield from gradient(5, 32, 24)
        yield np.zeros((24, 30, 3), np.uint8)

    with pytest.raises(ConfigError, match="frame 5 is 30x24, the first was 32x24"):
        write_video(frames(), tmp_path / "walk.mp4")
    assert list(tmp_path.iterdir()) == []

    def failing() -> Iterator[np.ndarray]:
        yield from gradient(5, 32, 24)
        raise RuntimeError("the renderer failed")

    with pytest.raises(RuntimeError, match="renderer"):
        write_video(failing(), tmp_path / "walk.mp4")
    assert list(tmp_path.iterdir()) == []


def test_an_existing_video_is_never_overwritten_and_a_stale_partial_is_replaced(tmp_path: Path) -> None:
    (tmp_path / "walk.mp4").write_bytes(b"earlier render")
    with pytest.raises(StorageError, match="already exists"):
        write_video(gradient(3, 16, 16), tmp_path / "walk.mp4")
    assert (tmp_path / "walk.mp4").read_bytes() == b"earlier render"
    (tmp_path / "next.partial.mp4").write_bytes(b"left by a crash")
    assert write_video(gradient(3, 16, 16), tmp_path / "next.mp4")["frames"] == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["next.mp4", "walk.mp4"]
    assert len(decode(tmp_path / "next.mp4")[1]) == 3


def test_a_pyav_error_is_a_storage_error_naming_the_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    missing = tmp_path / "gone" / "walk.partial.mp4"  # as if the folder vanished after the checks
    monkeypatch.setattr(video, "_prepare_output", lambda path: missing)
    with pytest.raises(StorageError, match=rf"{re.escape(str(missing))}.*No such file.*give a folder instead"):
        write_video(gradient(12, 32, 24), tmp_path / "walk.mp4")
    assert list(tmp_path.iterdir()) == []


def test_the_read_back_catches_a_wrong_encode_and_a_lost_frame(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    frames = gradient(12, 32, 24)
    with monkeypatch.context() as patch:
        right = video.yuv420p
        patch.setattr(video, "yuv420p", lambda pixels: right(np.ascontiguousarray(pixels[..., ::-1])))  # RGB as BGR
        with pytest.raises(StorageError, match=r"first frame differs by \d+\.\d grey levels.*give a folder instead"):
            write_video(frames, tmp_path / "swapped.mp4")
    assert list(tmp_path.iterdir()) == []
    written = video._Mp4Sink.write
    calls: list[int] = []

    def drop_the_third(self: video._Mp4Sink, pixels: np.ndarray) -> None:
        calls.append(1)
        if len(calls) != 3:
            written(self, pixels)

    monkeypatch.setattr(video._Mp4Sink, "write", drop_the_third)
    with pytest.raises(StorageError, match="11 of 12 frames"):
        write_video(frames, tmp_path / "short.mp4")
    assert list(tmp_path.iterdir()) == []


def test_a_pyav_without_libx264_is_a_storage_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(video, "VIDEO_CODEC", "no-such-encoder")
    with pytest.raises(StorageError, match=r"no no-such-encoder encoder.*give a folder instead"):
        write_video(gradient(2, 16, 16), tmp_path / "walk.mp4")
    assert list(tmp_path.iterdir()) == []


# --- in a browser -----------------------------------------------------------------------------------------------------

PATCHES = np.array(
    [
        [0, 0, 255],
        [0, 255, 0],
        [255, 0, 0],
        [255, 255, 255],
        [0, 0, 0],
        [128, 128, 128],
        [40, 180, 220],
        [200, 100, 30],
    ],
    np.uint8,
)  # BGR
DRAWN = """() => {
  const c = document.createElement('canvas');
  c.width = v.videoWidth; c.height = v.videoHeight;
  const g = c.getContext('2d'); g.drawImage(v, 0, 0);
  return Array.from(g.getImageData(0, 0, c.width, c.height).data);
}"""


def patches(order: np.ndarray) -> np.ndarray:
    """A 65x131 BGR frame of 2x4 flat 33x33 patches of PATCHES[order] (odd: padded to 66x132)."""
    return np.ascontiguousarray(np.repeat(np.repeat(PATCHES[order].reshape(2, 4, 3), 33, 0), 33, 1)[:65, :131])


def avc1(path: Path) -> str:
    """The RFC 6381 codec string of the file's H.264 stream (its avcC box: profile, constraints, level)."""
    data = path.read_bytes()
    at = data.index(b"avcC") + 5
    return "avc1." + data[at : at + 3].hex().upper()


@needs_chromium
def test_headless_chromium_plays_the_mp4(tmp_path: Path) -> None:
    order = np.arange(8)
    frames = [patches(order)] * 6 + [patches(order[::-1])] * 6  # the patches reversed halfway
    write_video(frames, tmp_path / "clip.mp4", fps=24)
    codecs = avc1(tmp_path / "clip.mp4")
    page_html = '<video id="v" src="clip.mp4" muted preload="auto"></video>'
    (tmp_path / "index.html").write_text(page_html + '<script>const v = document.getElementById("v")</script>')
    quiet = type("Quiet", (http.server.SimpleHTTPRequestHandler,), {"log_message": lambda *_: None})
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(quiet, directory=str(tmp_path)))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        with chromium_page() as page:
            page.goto(f"http://127.0.0.1:{server.server_port}/index.html")
            for codec in ("avc1.42E01E", codecs):  # Baseline, and this file's own profile and level
                assert page.evaluate(f"v.canPlayType('video/mp4; codecs=\"{codec}\"')") != "", codec
            page.wait_for_function("v.readyState >= 2 || v.error !== null", timeout=10_000)  # loadeddata
            assert page.evaluate("[v.error, v.videoWidth, v.videoHeight]") == [None, 132, 66]
            assert page.evaluate("v.duration") == pytest.approx(0.5, abs=0.05)
            shown = [rendered(page.evaluate(DRAWN))]
            page.evaluate("v.play()")
            page.wait_for_function("v.ended || v.error !== null", timeout=10_000)
            assert page.evaluate("v.error") is None
            shown.append(rendered(page.evaluate(DRAWN)))
    finally:
        server.shutdown()
        server.server_close()
    # measured: within 2 grey levels of what was written at the patches' centres, the first and the last frame
    for image, expected in zip(shown, (PATCHES[order], PATCHES[order[::-1]]), strict=True):
        centres = image[16::33, 16::33].reshape(-1, 3).astype(int)
        assert np.abs(centres - expected).max() <= 6, centres - expected


def rendered(rgba: list[int]) -> np.ndarray:
    """The canvas's RGBA bytes of the 132x66 video as a BGR image."""
    return np.array(rgba, np.uint8).reshape(66, 132, 4)[..., 2::-1]
