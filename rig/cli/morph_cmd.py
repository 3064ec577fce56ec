"""`rig morph` and `rig lumigraph build|import|render`: 3D morphs of lumigraphs (seed 001) and the lumigraphs
themselves (built from captures, imported from COLMAP, rendered by unstructured lumigraph rendering)."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

from rig.errors import ConfigError, StorageError

PROXIES = ("auto", "ground-truth", "hull", "colmap")


def _progress(quiet: bool):
    def report(phase: str, done: int, total: int) -> None:
        if not quiet:
            print(f"\r{phase}: {done}/{total}", end="\n" if done == total else "", file=sys.stderr)

    return report


def _check_proxy(proxy: str) -> None:
    if proxy not in PROXIES and not Path(proxy).is_file():
        raise ConfigError(f"--proxy {proxy!r}: choose one of {', '.join(PROXIES)} or give a mesh file that exists")


def _check_new_output(out: Path, what: str) -> None:
    if out.exists() and any(out.iterdir()):
        raise StorageError(f"--out {out} already exists and is not empty; choose a new directory for the {what}")


def run_morph_command(
    source: Path,
    target: Path,
    correspondences: str,
    stages: int,
    out: Path,
    calibration: Path | None,
    proxy: str,
    scale: float,
    poisson_depth: int,
    max_pairs: int,
    workers: int | None,
    scheduler: str | None,
    quiet: bool,
) -> dict[str, Any]:
    from pipeline.morph import MorphSettings, open_lumigraph, run_morph

    _check_proxy(proxy)
    if correspondences != "auto" and not Path(correspondences).is_file():
        raise ConfigError(
            f"--correspondences {correspondences!r}: no such file; give a correspondence file (docs/morph.md) or auto"
        )
    if scale <= 0 or scale > 1:
        raise ConfigError(f"--scale {scale}: give a factor in (0, 1] (the views are resampled by it)")
    settings = MorphSettings(
        stages=stages, poisson_depth=poisson_depth, max_pairs=max_pairs, scheduler=scheduler, workers=workers
    )
    settings.alphas()  # checks --stages before any work
    _check_new_output(out, "morph")
    started = time.perf_counter()
    lumigraphs = [open_lumigraph(p, calibration=calibration, proxy=proxy, scale=scale) for p in (source, target)]
    load_s = time.perf_counter() - started
    document = run_morph(
        *lumigraphs,
        correspondences,
        out,
        settings,
        _progress(quiet),
        inputs={"source": str(source), "target": str(target), "proxy": proxy, "scale": scale, "load_s": load_s},
    )
    return {
        "ok": True,
        "morph_dir": str(out),
        "stages": len(document["stages"]),
        "views": len(document["views"]),
        "pairs": document["correspondences"]["pairs"],
        "fallback_views": document["fallback_views"],
        "timings": document["timings"],
        "elapsed_s": time.perf_counter() - started,
    }


def run_lumigraph_build(
    capture_dir: Path, out: Path, calibration: Path | None, proxy: str, scale: float
) -> dict[str, Any]:
    from pipeline.lumigraph import save
    from pipeline.lumigraph_build import from_capture

    _check_proxy(proxy)
    _check_new_output(out, "lumigraph")
    started = time.perf_counter()
    lumigraph = from_capture(capture_dir, calibration=calibration, proxy=proxy, scale=scale)
    save(lumigraph, out)
    return _summary(lumigraph, out, started)


def run_lumigraph_import(directory: Path, out: Path, images: str, scale: float) -> dict[str, Any]:
    from pipeline.lumigraph import import_colmap, render_depth, resize, save

    _check_new_output(out, "lumigraph")
    started = time.perf_counter()
    lumigraph = import_colmap(directory, images)
    if scale != 1.0:
        lumigraph = resize(lumigraph, scale)
    lumigraph = render_depth(lumigraph)
    save(lumigraph, out)
    return _summary(lumigraph, out, started)


def _summary(lumigraph: Any, out: Path, started: float) -> dict[str, Any]:
    return {
        "ok": True,
        "lumigraph_dir": str(out),
        "views": len(lumigraph),
        "proxy_vertices": len(lumigraph.proxy.vertices),
        "proxy_faces": len(lumigraph.proxy.faces),
        "image_size": list(lumigraph.cameras[0].image_size),
        "elapsed_s": time.perf_counter() - started,
    }


def run_lumigraph_render(
    directory: Path,
    out: Path,
    view: str | None,
    camera_file: Path | None,
    hold_out: bool,
    k: int,
    frames: int,
    fps: int,
) -> dict[str, Any]:
    """One image from a camera (a view's own camera, optionally held out, or a camera JSON), or a video (a morph
    directory, or `out` with a video suffix): see docs/morph.md."""
    import numpy as np

    from capture.store import encode_png
    from pipeline.evaluate import region_psnr
    from pipeline.lumigraph import load
    from pipeline.morph import stage_directories
    from pipeline.morph_video import camera_path, morph_video, orbit_keys
    from pipeline.render import write_video
    from pipeline.ulr import blend_equal, render
    from rig.geometry.camera import CameraModel

    started = time.perf_counter()
    if (directory / "morph.json").is_file():
        if view or camera_file:
            raise ConfigError(f"{directory} is a morph: it renders as a video (--out FILE.mp4), not from one camera")
        info = morph_video(stage_directories(directory), out, frames, fps, k)
        return {"ok": True, **info, "elapsed_s": time.perf_counter() - started}
    lumigraph = load(directory)
    if view is None and camera_file is None:
        keys = [lumigraph.cameras[i] for i in orbit_keys(lumigraph.cameras, lumigraph.proxy.vertices.mean(axis=0))]
        from pipeline.morph_video import morph_frames

        info = write_video(morph_frames(lambda _: lumigraph, 1, camera_path(keys, frames), k), out, fps)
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
        if hold_out:
            truth = lumigraph.images[index]
            sources = lumigraph.subset([n for n in lumigraph.names if n != view])
        else:
            sources = lumigraph
    image, mask = render(sources, camera, k=k)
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
