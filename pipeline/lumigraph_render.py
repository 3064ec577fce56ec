"""A lumigraph rendered to files (docs/morph.md, docs/lumigraph.md): one image by unstructured lumigraph rendering
(`pipeline.ulr`) from a view's own camera (optionally held out and compared against it) or a camera JSON, or a video
from a camera circling the object (`pipeline.morph_video`; for a morph directory α goes from 0 to 1 during it)."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from capture.store import encode_png
from pipeline.evaluate import region_psnr
from pipeline.lumigraph import load
from pipeline.morph import stage_directories
from pipeline.morph_video import camera_path, morph_frames, orbit_keys
from pipeline.ulr import blend_equal, render
from pipeline.video import write_video
from rig.errors import ConfigError, StorageError
from rig.geometry.camera import CameraModel


@dataclass(frozen=True)
class LumigraphRenderSettings:
    """What to render: view, a view's own camera (with hold_out: that view left out of the sources and compared
    against); camera_file, a camera JSON (one entry of calibration.json's cameras); neither: a video. k: the best
    cameras blended per pixel; frames and fps: the video's."""

    view: str | None = None
    camera_file: Path | None = None
    hold_out: bool = False
    k: int = 4
    frames: int = 120
    fps: int = 24


def render_lumigraph(
    directory: Path,
    out: Path,
    settings: LumigraphRenderSettings | None = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict[str, Any]:
    """Render the lumigraph (or morph directory, always a video) in `directory` to `out`: a PNG and `<out>.mask.png`
    from one camera, or a video (.mp4, or a folder of numbered PNGs). Returns the JSON summary: ok, out, view,
    covered (the share of pixels rendered), and with hold_out held_out_psnr_db and equal_blend_psnr_db (the
    equal-weights baseline over the same pixels); for a video `pipeline.video.write_video`'s summary; elapsed_s.
    ConfigError for a camera asked of a morph, both view and camera_file, a bad camera JSON or an unknown view;
    StorageError for a missing camera file or an output that cannot be written. `progress(phase, done, total)`
    hears every frame of a video."""
    settings = settings or LumigraphRenderSettings()
    view, camera_file, k = settings.view, settings.camera_file, settings.k
    report = progress or (lambda phase, done, total: None)
    if k < 1:
        raise ConfigError(f"--k {k}: blend at least 1 camera per pixel")
    if not directory.is_dir():
        raise StorageError(f"{directory}: no such directory; give a lumigraph or a morph directory")
    started = time.perf_counter()
    if (directory / "morph.json").is_file():
        if view or camera_file:
            raise ConfigError(f"{directory} is a morph: it renders as a video (--out FILE.mp4), not from one camera")
        stage_dirs = stage_directories(directory)
        if len(stage_dirs) < 2:
            raise ConfigError(f"a morph video needs at least 2 stages, got {len(stage_dirs)}")
        # pipeline.morph_video.morph_video, with every frame reported
        first = load(stage_dirs[0])
        keys = [first.cameras[i] for i in orbit_keys(first.cameras, first.proxy.vertices.mean(axis=0))]
        path = camera_path(keys, settings.frames)
        frames = morph_frames(lambda kk: first if kk == 0 else load(stage_dirs[kk]), len(stage_dirs), path, k)
        info = write_video(_reported(frames, len(path), report), out, settings.fps)
        return {"ok": True, **info, "elapsed_s": time.perf_counter() - started}
    lumigraph = load(directory)
    if view is None and camera_file is None:
        keys = [lumigraph.cameras[i] for i in orbit_keys(lumigraph.cameras, lumigraph.proxy.vertices.mean(axis=0))]
        path = camera_path(keys, settings.frames)
        frames = morph_frames(lambda _: lumigraph, 1, path, k)
        info = write_video(_reported(frames, len(path), report), out, settings.fps)
        return {"ok": True, **info, "elapsed_s": time.perf_counter() - started}
    if view is not None and camera_file is not None:
        raise ConfigError("give --view or --camera, not both")
    truth = None
    if camera_file is not None:
        try:
            camera = CameraModel.from_json(json.loads(Path(camera_file).read_text()))
        except FileNotFoundError:
            raise StorageError(f"--camera {camera_file}: no such file") from None
        except (ValueError, KeyError, TypeError) as exc:
            raise ConfigError(
                f"--camera {camera_file}: not a camera ({type(exc).__name__}: {exc}); give one entry of "
                "calibration.json's cameras (image_size, K, dist, R_cam_rig, t_cam_rig)"
            ) from None
        sources = lumigraph
    else:
        index = lumigraph.index(view)
        camera = lumigraph.cameras[index]
        if settings.hold_out:
            truth = lumigraph.images[index]
            sources = lumigraph.subset([n for n in lumigraph.names if n != view])
        else:
            sources = lumigraph
    report("rendering", 0, 1)
    image, mask = render(sources, camera, k=k)
    report("rendering", 1, 1)
    image = np.where(mask[..., None], image, 0).astype(np.uint8)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        out.write_bytes(encode_png(image))
        out.with_suffix(".mask.png").write_bytes(encode_png(mask.astype(np.uint8) * 255))
    except OSError as exc:
        raise StorageError(f"cannot write {out}: {exc}") from None
    result: dict[str, Any] = {"ok": True, "out": str(out), "view": view, "covered": float(mask.mean())}
    if truth is not None:
        baseline, baseline_mask = blend_equal(sources, camera)
        both = mask & baseline_mask
        result["held_out_psnr_db"] = region_psnr(image, truth, both)
        result["equal_blend_psnr_db"] = region_psnr(baseline, truth, both)
    result["elapsed_s"] = time.perf_counter() - started
    return result


def _reported(
    frames: Iterable[np.ndarray], total: int, report: Callable[[str, int, int], None]
) -> Iterator[np.ndarray]:
    """`frames` passed through, reporting ("rendering frames", done, total) as each is rendered."""
    report("rendering frames", 0, total)
    for done, frame in enumerate(frames, start=1):
        yield frame
        report("rendering frames", done, total)
