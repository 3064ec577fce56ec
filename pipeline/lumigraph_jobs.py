"""The lumigraph work a command or a daemon job asks for by paths: a morph between two lumigraphs (or captures, or
COLMAP models) into a morph directory, a lumigraph built from a capture, one imported from a COLMAP model, one cut
to its object. Each checks its inputs before any work, refuses an occupied output directory, and returns its JSON
summary. A morph and a lumigraph build keep a resume journal in `out/.resume/` until they are finished: `resume=True`
continues the interrupted work (finished views, stages and the proxy kept), to the same bytes as an uninterrupted
run."""

from __future__ import annotations

import io
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.executor import WorkJournal, file_sha256
from pipeline.morph import RESUME_DIR, MorphSettings
from rig import __version__
from rig.atomic import write_atomic
from rig.errors import ConfigError, StorageError

PROXIES = ("auto", "ground-truth", "hull", "colmap")


def _silent(phase: str, done: int, total: int) -> None:
    pass


def _check_proxy(proxy: str) -> None:
    if proxy not in PROXIES and not Path(proxy).is_file():
        raise ConfigError(f"--proxy {proxy!r}: choose one of {', '.join(PROXIES)} or give a mesh file that exists")


def _check_new_output(out: Path, what: str, resume: bool = False) -> None:
    """A new or empty `out`; one holding an interrupted `what` (its resume journal) with `resume`."""
    if out.exists() and not out.is_dir():
        raise StorageError(f"--out {out} exists and is not a directory; choose a new directory for the {what}")
    interrupted = (out / RESUME_DIR / "journal.json").is_file()
    if interrupted and not resume:
        raise StorageError(
            f"--out {out} holds an interrupted {what} ({RESUME_DIR}/journal.json); run the same command again with "
            f"--resume to continue it, or remove {out} to start over"
        )
    if not interrupted and out.exists() and any(out.iterdir()):
        hint = f" and holds no interrupted {what} to resume" if resume else ""
        raise StorageError(f"--out {out} already exists and is not empty{hint}; choose a new directory for the {what}")


def _input_sha256(path: Path) -> str | None:
    """The sha256 of what identifies a capture, lumigraph or COLMAP model (manifest.json, cameras.json or
    images.txt), for a resume journal."""
    for name in ("manifest.json", "cameras.json", "images.txt"):
        if (path / name).is_file():
            return file_sha256(path / name)
    return None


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
    resume: bool = False,
) -> dict[str, Any]:
    """Morph `source` into `target` (captures, lumigraphs or COLMAP models) into the new directory `out` with
    `settings` (stages, Poisson depth, pairs, workers); `correspondences`: a correspondence file or "auto".
    resume: continue the morph interrupted in `out` (pipeline.morph's journal; other settings or inputs refused
    before the lumigraphs load)."""
    from pipeline.morph import morph_identity, morph_journal, open_lumigraph, run_morph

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
    _check_new_output(out, "morph", resume)
    for path, role in ((source, "source"), (target, "target")):
        if not path.is_dir():
            raise StorageError(f"{role} {path}: no such directory; give a capture, a lumigraph or a COLMAP model")
    inputs: dict[str, Any] = {"source": str(source), "target": str(target), "proxy": proxy, "scale": scale}
    inputs.update(
        calibration=None if calibration is None else str(calibration),
        calibration_sha256=file_sha256(Path(calibration)) if calibration is not None else None,
        source_sha256=_input_sha256(source),
        target_sha256=_input_sha256(target),
    )
    journal = morph_journal(out)
    if resume and journal.exists():  # other settings or inputs refused now, not after the lumigraphs loaded
        journal.begin(morph_identity(settings, correspondences, inputs), f"the morph in {out}")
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
        inputs={**inputs, "load_s": load_s},
        resume=resume,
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
    resume: bool = False,
) -> dict[str, Any]:
    """The lumigraph of the capture in `capture_dir` (pipeline.lumigraph_build.build) saved into the new
    directory `out`; `progress(phase, done, total)` hears each step. Returns the JSON summary. resume: continue
    the build interrupted in `out`: its proxy (out/.resume/proxy.npz) and the views it saved are kept."""
    from pipeline.lumigraph_build import build

    report = progress or _silent
    _check_proxy(proxy)
    if not (0 < scale <= 1):
        raise ConfigError(f"--scale {scale}: give a factor in (0, 1] (the views are resampled by it)")
    _check_new_output(out, "lumigraph", resume)
    journal = WorkJournal(out / RESUME_DIR, out)
    identity = {
        "software": __version__,
        "capture": str(Path(capture_dir).absolute()),
        "manifest_sha256": _input_sha256(Path(capture_dir)),
        "calibration": None if calibration is None else str(Path(calibration).absolute()),
        "calibration_sha256": file_sha256(Path(calibration)) if calibration is not None else None,
        "proxy": proxy,
        "proxy_sha256": file_sha256(Path(proxy)) if Path(proxy).is_file() else None,
        "scale": scale,
    }
    resumed = journal.begin(identity, f"the lumigraph build in {out}")
    started = time.perf_counter()
    report("building the lumigraph", 0, 1)
    cache = _ProxyCache(journal, resumed)
    lumigraph = build(capture_dir, calibration=calibration, proxy=proxy, scale=scale, proxy_cache=cache).lumigraph
    report("building the lumigraph", 1, 1)
    _save_resumable(lumigraph, out, journal, resumed, report)
    journal.remove()
    return _summary(lumigraph, out, started)


class _ProxyCache:
    """A lumigraph build's proxy kept in its resume journal (`proxy.npz`: the exact arrays, not the PLY's float32)."""

    def __init__(self, journal: WorkJournal, resumed: bool) -> None:
        self.journal, self.resumed = journal, resumed
        self.path = journal.directory / "proxy.npz"

    def load(self) -> Any:
        from rig.geometry.mesh import TriangleMesh

        if not self.resumed or self.journal.finished("proxy", "proxy") is None:
            return None
        with np.load(self.path) as arrays:
            colours = arrays["vertex_colors"] if "vertex_colors" in arrays.files else None
            return TriangleMesh(arrays["vertices"], arrays["faces"], colours)

    def save(self, mesh: Any) -> None:
        arrays = {"vertices": mesh.vertices, "faces": mesh.faces}
        if mesh.vertex_colors is not None:
            arrays["vertex_colors"] = mesh.vertex_colors
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            write_atomic(self.path, buffer.getvalue())
        except OSError as error:
            raise StorageError(f"cannot write {self.path}: {error}") from None
        self.journal.record("proxy", "proxy", {}, [self.path])


def _save_resumable(
    lumigraph: Any, out: Path, journal: WorkJournal, resumed: bool, report: Callable[[str, int, int], None]
) -> None:
    """pipeline.lumigraph.save, one view at a time with a journal record each (views already saved by an
    interrupted build are kept), the mesh and cameras.json last."""
    from pipeline.lumigraph import depth_scale_for, write_cameras, write_mesh, write_view

    scale = depth_scale_for(lumigraph.depths)
    report("saving", 0, 1)
    for index, (name, image) in enumerate(zip(lumigraph.names, lumigraph.images, strict=True)):
        record = journal.finished("views", name) if resumed else None
        if record is not None and record.get("depth_scale_m") == scale:
            continue
        depth = None if lumigraph.depths is None else lumigraph.depths[index]
        write_view(out, name, image, depth, scale)
        written = [out / "views" / f"{name}.png"] + ([out / "depth" / f"{name}.png"] if depth is not None else [])
        journal.record("views", name, {"depth_scale_m": scale}, written)
    write_mesh(out, lumigraph.proxy)
    write_cameras(out, lumigraph.names, lumigraph.cameras, scale)
    report("saving", 1, 1)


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
    from pipeline.lumigraph import import_colmap, render_depth, resize, save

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
    lumigraph = render_depth(lumigraph, report, "rendering depth from the proxy")
    report("saving", 0, 1)
    save(lumigraph, out)
    report("saving", 1, 1)
    return _summary(lumigraph, out, started)


CROP_FILE = "lumigraph_crop.json"


def crop_lumigraph_dir(
    directory: Path,
    out: Path,
    settings: Any,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict[str, Any]:
    """The lumigraph in `directory` with its proxy cut to the object (`pipeline.lumigraph_crop`, `settings` a
    CropSettings) and its depth rendered again, written into the new directory `out` with `lumigraph_crop.json`
    (what was found and kept) and, from a photo lumigraph, its `photo_lumigraph.json` (the frame is unchanged).
    Returns the JSON summary, with the crop's plane, pieces and faces kept."""
    import json

    from pipeline.lumigraph import load, save_new
    from pipeline.lumigraph_crop import crop_lumigraph
    from pipeline.photo_lumigraph import INFO_FILE

    report = progress or _silent
    settings.check()
    _check_new_output(out, "lumigraph")
    if not out.parent.is_dir():
        raise StorageError(f"the parent of --out {out} does not exist; create it first")
    started = time.perf_counter()
    photo_info = None
    if (directory / INFO_FILE).is_file():
        try:
            photo_info = json.loads((directory / INFO_FILE).read_text())
        except (OSError, ValueError) as exc:
            raise ConfigError(f"cannot read {directory / INFO_FILE}: {exc}") from None
    report("reading the lumigraph", 0, 1)
    lumigraph = load(directory)
    report("reading the lumigraph", 1, 1)
    cropped, info = crop_lumigraph(lumigraph, settings, report)
    info["source"] = str(directory)
    report("saving", 0, 1)
    extra = {CROP_FILE: json.loads(json.dumps(info, default=float))}
    if isinstance(photo_info, dict):  # the frame still holds; its proxy figures are the uncut proxy's
        extra[INFO_FILE] = photo_info | {"cropped": f"the proxy was cut afterwards: see {CROP_FILE}"}
    save_new(cropped, out, extra)
    report("saving", 1, 1)
    summary = _summary(cropped, out, started)
    summary["crop"] = {
        "faces_in": info["faces_in"],
        "faces_out": info["faces_out"],
        "plane": info["plane"],
        "pieces": len(info["pieces"]),
        "views_seeing_the_object": info["views_seeing_the_object"],
        "depth_pixel_share": info["depth_pixel_share"],
    }
    return summary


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
