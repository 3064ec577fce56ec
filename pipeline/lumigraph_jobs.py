"""The lumigraph work a command or a daemon job asks for by paths: a morph between two lumigraphs (or captures, or
COLMAP models) into a morph directory, a lumigraph built from a capture, one imported from a COLMAP model. Each
checks its inputs before any work, refuses an occupied output directory, and returns its JSON summary."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.morph import MorphSettings
from rig.errors import ConfigError, StorageError

PROXIES = ("auto", "ground-truth", "hull", "colmap")


def _silent(phase: str, done: int, total: int) -> None:
    pass


def _check_proxy(proxy: str) -> None:
    if proxy not in PROXIES and not Path(proxy).is_file():
        raise ConfigError(f"--proxy {proxy!r}: choose one of {', '.join(PROXIES)} or give a mesh file that exists")


def _check_new_output(out: Path, what: str) -> None:
    if out.exists() and not out.is_dir():
        raise StorageError(f"--out {out} exists and is not a directory; choose a new directory for the {what}")
    if out.exists() and any(out.iterdir()):
        raise StorageError(f"--out {out} already exists and is not empty; choose a new directory for the {what}")


@dataclass(frozen=True)
class LumigraphSource:
    """How to open captures as lumigraphs: their `calibration` (default: the sim's truth), the `proxy` (auto,
    ground-truth, hull, colmap or a mesh file) and a resampling `scale` in (0, 1]."""

    calibration: Path | None = None
    proxy: str = "auto"
    scale: float = 1.0


def morph_paths(
    source: Path,
    target: Path,
    correspondences: str,
    out: Path,
    settings: MorphSettings,
    opening: LumigraphSource = LumigraphSource(),
    progress: Callable[[str, int, int], None] | None = None,
) -> dict[str, Any]:
    """Morph `source` into `target` (captures, lumigraphs or COLMAP models) into the new directory `out` with
    `settings` (stages, Poisson depth, pairs, workers); `correspondences`: a correspondence file or "auto"."""
    from pipeline.morph import open_lumigraph, run_morph

    calibration, proxy, scale = opening.calibration, opening.proxy, opening.scale

    report = progress or _silent
    _check_proxy(proxy)
    if correspondences != "auto" and not Path(correspondences).is_file():
        raise ConfigError(
            f"--correspondences {correspondences!r}: no such file; give a correspondence file (docs/morph.md) or auto"
        )
    if not (0 < scale <= 1):  # NaN fails too
        raise ConfigError(f"--scale {scale}: give a factor in (0, 1] (the views are resampled by it)")
    settings.check()  # --stages, --poisson-depth, --max-pairs before any work
    _check_new_output(out, "morph")
    for path, role in ((source, "source"), (target, "target")):
        if not path.is_dir():
            raise StorageError(f"{role} {path}: no such directory; give a capture, a lumigraph or a COLMAP model")
    # the file is parsed before the lumigraphs load (minutes for big sweeps); its points are checked against the
    # proxies once they are there
    spec: str | Any = correspondences
    if correspondences != "auto":
        from pipeline.morph_spec import load_spec

        spec = load_spec(correspondences)
    started = time.perf_counter()
    lumigraphs = []
    for done, path in enumerate((source, target)):
        report("loading the lumigraphs", done, 2)
        lumigraphs.append(open_lumigraph(path, calibration=calibration, proxy=proxy, scale=scale))
    report("loading the lumigraphs", 2, 2)
    load_s = time.perf_counter() - started
    document = run_morph(
        *lumigraphs,
        spec,
        out,
        settings,
        report,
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


def build_lumigraph(
    capture_dir: Path,
    out: Path,
    calibration: Path | None,
    proxy: str,
    scale: float,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict[str, Any]:
    """The lumigraph of the capture in `capture_dir` (pipeline.lumigraph_build.from_capture) saved into the new
    directory `out`; `progress(phase, done, total)` hears each step. Returns the JSON summary."""
    from pipeline.lumigraph import save
    from pipeline.lumigraph_build import from_capture

    report = progress or _silent
    _check_proxy(proxy)
    if not (0 < scale <= 1):
        raise ConfigError(f"--scale {scale}: give a factor in (0, 1] (the views are resampled by it)")
    _check_new_output(out, "lumigraph")
    started = time.perf_counter()
    report("building the lumigraph", 0, 1)
    lumigraph = from_capture(capture_dir, calibration=calibration, proxy=proxy, scale=scale)
    report("building the lumigraph", 1, 1)
    report("saving", 0, 1)
    save(lumigraph, out)
    report("saving", 1, 1)
    return _summary(lumigraph, out, started)


def import_lumigraph(
    directory: Path,
    out: Path,
    images: str,
    scale: float,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict[str, Any]:
    """The COLMAP text model in `directory` (photos under `images`) imported as a lumigraph into the new directory
    `out`, resampled by `scale`, with depth rendered from its proxy; `progress(phase, done, total)` hears each view
    of the depth rendering (the slow part). Returns the JSON summary."""
    from pipeline.lumigraph import import_colmap, resize, save

    report = progress or _silent
    if not (0 < scale <= 1):
        raise ConfigError(f"--scale {scale}: give a factor in (0, 1] (the views are resampled by it)")
    _check_new_output(out, "lumigraph")
    started = time.perf_counter()
    report("reading the COLMAP model", 0, 1)
    lumigraph = import_colmap(directory, images)
    if scale != 1.0:
        lumigraph = resize(lumigraph, scale)
    report("reading the COLMAP model", 1, 1)
    # pipeline.lumigraph.render_depth, one view at a time so each can be reported
    caster = lumigraph.caster
    depths = []
    for done, camera in enumerate(lumigraph.cameras):
        report("rendering depth from the proxy", done, len(lumigraph))
        depths.append(caster.render(camera, camera.T_cam_rig).depth)
    report("rendering depth from the proxy", len(lumigraph), len(lumigraph))
    lumigraph = lumigraph.with_depths(depths)
    report("saving", 0, 1)
    save(lumigraph, out)
    report("saving", 1, 1)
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
