"""3D shape and texture morphing of two lumigraphs (seed 001, section 4): the whole run behind `rig morph`.

1. open both lumigraphs (a capture, a saved lumigraph directory or a COLMAP text model) and align them: view i of
   both has camera K_i (`pipeline.align`);
2. the morph specification: a correspondence file (checked against both proxies) or automatic proposals;
3. per view, for every stage α_k = k / (M − 1): the 2D morph of colour and depth (`pipeline.morph2d`), written
   straight into `DIR/stages/<kk>/views/` and `depth/`. Views are independent: one task per view through the
   executor (local processes, or dask with a scheduler address), each task doing all stages of its view;
4. per stage: the morphed depth of every view unprojected into one point cloud, filtered, normals, screened Poisson
   at one depth for all stages, colour carried to the mesh (`pipeline.reconstruct`), so `DIR/stages/<kk>/` is a
   complete lumigraph L_α (mesh.ply, views/, depth/, cameras.json; `pipeline.lumigraph.load` reads it);
5. `DIR/morph.json`: stages, α, the spec used, per-stage point counts and timings. Written last: a morph directory
   without it is incomplete.

Resume: `DIR/.resume/` journals what the morph is made from and every finished view (its files in every stage, by
sha256) and stage (mesh and views); `run_morph(..., resume=True)` keeps those and does the rest, so the result is
byte for byte the uninterrupted run's (morph.json's `created` and timings aside). The journal goes before morph.json
is written.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline import lumigraph as lumigraph_io
from pipeline.executor import WorkJournal, file_sha256, run_tasks
from pipeline.lumigraph import Lumigraph
from rig import __version__
from rig.errors import ConfigError, StorageError
from rig.geometry.camera import CameraModel
from rig.geometry.mesh import TriangleMesh

Progress = Callable[[str, int, int], None]  # (phase, done, total)
MAX_STAGES = 1000
MAX_POISSON_DEPTH = 14
MAX_PAIRS = 100_000
RESUME_DIR = ".resume"
REGISTER_MODES = ("auto", "always", "none")
# a stage's geometry: the paper's reconstruction from its views' 2D-morphed depth (pipeline.reconstruct), or the
# blend of the two proxies' signed distances (one 3D object; pipeline.morph_volume)
GEOMETRIES = ("views", "volume")
MIN_VOLUME_CELLS, MAX_VOLUME_CELLS = 32, 1024


@dataclass(frozen=True)
class MorphSettings:
    """stages: M ≥ 2, equally spaced in α from 0 to 1. poisson_depth: the octree depth of screened Poisson (one for
    all stages). max_pairs: the cap on automatic correspondences. scheduler/workers: see `pipeline.executor`.
    register: "auto" carries the target into the source's frame when their proxies are not in one frame (two
    lumigraphs reconstructed independently), "always" does so in any case, "none" never (`pipeline.register`).
    geometry: each stage's mesh is the zero set of the blended signed distances of the two proxies ("volume", the
    default, `pipeline.morph_volume`, on a grid of volume_cells along its longest side), or is reconstructed from
    the stage's 2D-morphed depth images by screened Poisson at poisson_depth ("views", the paper's path, whose
    independently morphed views disagree into spurious handles; docs/morph.md)."""

    stages: int = 15
    poisson_depth: int = 8
    max_pairs: int = 400
    scheduler: str | None = None
    workers: int | None = None
    seed: int = 0
    register: str = "auto"
    geometry: str = "volume"
    volume_cells: int = 256
    extra: dict[str, Any] = field(default_factory=dict)

    def check(self) -> None:
        """ConfigError unless 2 <= stages <= MAX_STAGES, 1 <= poisson_depth <= MAX_POISSON_DEPTH and
        3 <= max_pairs <= MAX_PAIRS (what a user can give, checked before any work)."""
        self.alphas()
        if not 1 <= self.poisson_depth <= MAX_POISSON_DEPTH:
            raise ConfigError(
                f"--poisson-depth {self.poisson_depth}: the octree depth is 1..{MAX_POISSON_DEPTH} (each level "
                "multiplies the memory by up to 8)"
            )
        if not 3 <= self.max_pairs <= MAX_PAIRS:
            raise ConfigError(f"--max-pairs {self.max_pairs}: a morph uses 3..{MAX_PAIRS} automatic pairs")
        if self.register not in REGISTER_MODES:
            raise ConfigError(f"--register {self.register!r}: choose one of {', '.join(REGISTER_MODES)}")
        if self.geometry not in GEOMETRIES:
            raise ConfigError(f"--geometry {self.geometry!r}: choose one of {', '.join(GEOMETRIES)}")
        if not MIN_VOLUME_CELLS <= self.volume_cells <= MAX_VOLUME_CELLS:
            raise ConfigError(
                f"--volume-cells {self.volume_cells}: the grid has {MIN_VOLUME_CELLS}..{MAX_VOLUME_CELLS} cells along "
                "its longest side (memory grows with the cube: 256 takes about 70 MB a field)"
            )

    def alphas(self) -> list[float]:
        if not 2 <= self.stages <= MAX_STAGES:
            raise ConfigError(
                f"--stages {self.stages}: a morph has 2..{MAX_STAGES} stages, at least 2 stages (α = 0 and α = 1) "
                "and at most that many (each stage is a whole lumigraph on disk)"
            )
        return [k / (self.stages - 1) for k in range(self.stages)]


def open_lumigraph(
    path: str | Path, *, calibration: str | Path | None = None, proxy: str = "auto", scale: float = 1.0
) -> Lumigraph:
    """A lumigraph from `path`: a capture directory (manifest.json; built by `pipeline.lumigraph_build`), a saved
    lumigraph (cameras.json + views/) or a COLMAP text model (cameras.txt + images.txt). StorageError otherwise."""
    path = Path(path)
    if (path / "manifest.json").is_file():
        from pipeline.lumigraph_build import from_capture

        return from_capture(path, calibration=calibration, proxy=proxy, scale=scale)
    if (path / "cameras.json").is_file():
        lumigraph = lumigraph_io.load(path)
    elif (path / "cameras.txt").is_file() and (path / "images.txt").is_file():
        lumigraph = lumigraph_io.import_colmap(path)
    else:
        raise StorageError(
            f"{path} is neither a capture (manifest.json), a lumigraph (cameras.json, views/) nor a COLMAP text "
            "model (cameras.txt, images.txt)"
        )
    if scale != 1.0:
        lumigraph = lumigraph_io.resize(lumigraph, scale)
    return lumigraph if lumigraph.depths is not None else lumigraph_io.render_depth(lumigraph)


def morph_spec(
    source: Lumigraph, target: Lumigraph, correspondences: Any, settings: MorphSettings, moved: Any = None
) -> Any:
    """The MorphSpec: `auto` proposes pairs from image features; a path is loaded, and a MorphSpec already loaded
    (`pipeline.morph_spec.load_spec`) taken as it is; either is checked against both proxies. `moved`: the
    similarity (`pipeline.register.Similarity`) the target was registered by; a file's target points, given in the
    target's own frame, are moved by it."""
    from pipeline.morph_spec import MorphSpec, check_spec, load_spec

    if not isinstance(correspondences, MorphSpec) and str(correspondences) == "auto":
        from pipeline.correspondence_auto import auto_correspondences

        return auto_correspondences(source, target, max_pairs=settings.max_pairs, seed=settings.seed)
    spec = correspondences if isinstance(correspondences, MorphSpec) else load_spec(correspondences)
    if moved is not None:
        from pipeline.register import move_spec_target

        spec = move_spec_target(spec, moved)
    check_spec(spec, source.proxy, target.proxy)
    return spec


def register_target(
    source: Lumigraph, target: Lumigraph, correspondences: Any, mode: str, seed: int = 0
) -> tuple[Lumigraph, Any, dict[str, Any]]:
    """(target, the similarity it was moved by or None, what morph.json records): with mode "auto" only when the
    proxies are not in one frame (`pipeline.register.in_one_frame`). correspondences: "auto" or a loaded
    MorphSpec, whose pairs give the start (their least-squares similarity); else the proxies' centres, sizes and
    the cameras' up."""
    from pipeline.register import in_one_frame, register, start_from_pairs, transform_lumigraph

    same, figures = in_one_frame(source, target)
    record: dict[str, Any] = {"mode": mode, "in_one_frame": same, **figures}
    if mode == "none" or (mode == "auto" and same):
        return target, None, {**record, "registered": False}
    from pipeline.morph_spec import MorphSpec

    start = start_from_pairs(correspondences) if isinstance(correspondences, MorphSpec) else None
    found = register(source, target, seed=seed, start=start)
    return (
        transform_lumigraph(target, found.similarity),
        found.similarity,
        {
            **record,
            "registered": True,
            **found.to_json(),
        },
    )


@dataclass
class _ViewTask:
    """One view of the aligned lumigraphs, morphed at every α and written into every stage directory."""

    name: str
    camera: CameraModel
    source_image: np.ndarray
    source_depth: np.ndarray
    target_image: np.ndarray
    target_depth: np.ndarray
    spec: Any
    alphas: list[float]
    stage_dirs: list[str]
    depth_scale_m: float


def _morph_view_task(task: _ViewTask) -> dict[str, Any]:
    from pipeline.morph2d import morph_view, prepare_view

    started = time.perf_counter()
    pairs = prepare_view(task.spec, task.camera, task.source_depth, task.target_depth, name=task.name)
    prepare_s = time.perf_counter() - started
    morph_s = save_s = 0.0
    info: dict[str, Any] = {}
    for alpha, directory in zip(task.alphas, task.stage_dirs, strict=True):
        tick = time.perf_counter()
        result = morph_view(pairs, task.source_image, task.source_depth, task.target_image, task.target_depth, alpha)
        depth = np.where(result.mask, result.depth, 0).astype(np.float32)
        image = np.where(result.mask[..., None], result.image, 0).astype(np.uint8)
        tock = time.perf_counter()
        lumigraph_io.write_view(directory, task.name, image, depth, task.depth_scale_m)
        morph_s += tock - tick
        save_s += time.perf_counter() - tock
        info = dict(result.info)
    return {"view": task.name, "prepare_s": prepare_s, "morph_s": morph_s, "save_s": save_s, "info": info}


@dataclass
class _StageTask:
    index: int
    alpha: float
    directory: str
    names: list[str]
    cameras: list[CameraModel]
    poisson_depth: int
    automatic: bool = False  # the correspondences were found automatically (what an empty stage's error says)
    volume: str | None = None  # geometry "volume": the directory of the two proxies' signed distances


def _read_stage_views(stage: Path, names: list[str]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """A stage's 2D-morphed views as written: colour images and depth in metres (the stage's depth step)."""
    scale = np.float32(json.loads((stage / "cameras.json").read_text())["depth_scale_m"])
    images, depths = [], []
    for name in names:
        images.append(lumigraph_io.read_png(stage / "views" / f"{name}.png", cv2.IMREAD_COLOR))
        depths.append(lumigraph_io.read_png(stage / "depth" / f"{name}.png", cv2.IMREAD_UNCHANGED) * scale)
    return images, depths


def _reconstruct_stage_task(task: _StageTask) -> dict[str, Any]:
    from pipeline.reconstruct import reconstruct_views
    from pipeline.reconstruct_settings import ReconstructSettings

    if task.volume is not None:
        return _volume_stage_task(task)
    started = time.perf_counter()
    stage = Path(task.directory)
    images, depths = _read_stage_views(stage, task.names)
    read_s = time.perf_counter() - started
    if sum(int(np.count_nonzero(d)) for d in depths) < 100:
        raise ConfigError(
            f"stage {task.index:02d} (α = {task.alpha:.3f}): almost no surface in the morphed depth of all views; "
            + (
                "the automatic correspondences do not pair the two objects' surfaces (check both lumigraphs' proxies "
                "and depth: `rig lumigraph render` of each, or give a few pairs with --correspondences FILE)"
                if task.automatic
                else "the correspondences do not cover the objects (check that they pair points on both objects' "
                "surfaces, or use --correspondences auto)"
            )
        )
    # the camera centres go with the points, so walls seen from both sides (an open bottom) are told apart; the
    # morphed depth is 0 wherever the view's mask is, so it is its own mask
    mesh, stats = reconstruct_views(
        task.cameras, images, depths, None, ReconstructSettings.for_morph(task.poisson_depth)
    )
    lumigraph_io.write_mesh(stage, mesh)
    return {
        "index": task.index,
        "alpha": task.alpha,
        "read_s": read_s,
        **{key: value for key, value in stats.items() if isinstance(value, int | float | str | bool) or value is None},
    }


def _volume_stage_task(task: _StageTask) -> dict[str, Any]:
    """A stage's mesh as the zero set of the blended signed distances (`pipeline.morph_volume`), coloured from the
    stage's 2D-morphed views (the nearest of their unprojected pixels, as `pipeline.reconstruct` colours)."""
    from pipeline.mesh_metrics import topology
    from pipeline.morph_volume import blended_field, load_fields, surface
    from pipeline.reconstruct import _transfer_colours
    from pipeline.reconstruct_settings import ReconstructSettings
    from pipeline.stage_points import point_cloud_views

    started = time.perf_counter()
    grid, source_distance, target_distance = load_fields(task.volume)
    mesh = surface(blended_field(source_distance, target_distance, task.alpha), grid)
    surface_s = time.perf_counter() - started
    stage = Path(task.directory)
    images, depths = _read_stage_views(stage, task.names)
    cloud = point_cloud_views(task.cameras, images, depths, None, ReconstructSettings.for_morph(task.poisson_depth))
    if len(cloud.points):
        colours = _transfer_colours(mesh.vertices, cloud.points, cloud.colours.astype(np.float64), 4)
        mesh = TriangleMesh(mesh.vertices, mesh.faces, (colours / 255.0).astype(np.float32))
    lumigraph_io.write_mesh(stage, mesh)
    shape = topology(mesh)
    return {
        "index": task.index,
        "alpha": task.alpha,
        "geometry": "volume",
        "vertices": shape["vertices"],
        "faces": len(mesh.faces),
        "points_raw": int(cloud.stats.get("points_raw", 0)),
        "surface_s": round(surface_s, 3),
        "total_s": round(time.perf_counter() - started, 3),
        **{key: shape[key] for key in ("watertight", "euler", "genus", "components")},
    }


def morph_identity(settings: MorphSettings, correspondences: Any, inputs: dict[str, Any] | None) -> dict[str, Any]:
    """What a morph is made from, for its resume journal: the settings that shape the result, the correspondences'
    source (auto, or the file with its sha256) and the caller's `inputs` (timings, keys ending in _s, left out)."""
    where = "auto" if str(correspondences) == "auto" else _spec_source(correspondences)
    digest = file_sha256(Path(where)) if where != "auto" and Path(where).is_file() else None
    return {
        "software": __version__,
        "settings": {
            "stages": settings.stages,
            "poisson_depth": settings.poisson_depth,
            "max_pairs": settings.max_pairs,
            "seed": settings.seed,
            "register": settings.register,
            "geometry": settings.geometry,
            "volume_cells": settings.volume_cells,
            "extra": settings.extra,
        },
        "correspondences": {"source": where, "sha256": digest},
        "inputs": {k: v for k, v in (inputs or {}).items() if not k.endswith("_s")},
    }


def morph_journal(out: str | Path) -> WorkJournal:
    """The resume journal of a morph into `out`."""
    return WorkJournal(Path(out) / RESUME_DIR, Path(out))


def run_morph(
    source: Lumigraph,
    target: Lumigraph,
    correspondences: Any,
    out: str | Path,
    settings: MorphSettings = MorphSettings(),
    progress: Progress | None = None,
    inputs: dict[str, Any] | None = None,
    resume: bool = False,
) -> dict[str, Any]:
    """Morph `source` into `target` in `settings.stages` stages under `out` (DESIGN.md's layout); returns morph.json's
    content. `correspondences`: "auto", a correspondence file, or a MorphSpec loaded from one. `out` must not already
    hold a morph (StorageError); a failed run leaves no morph.json. resume: continue the interrupted morph in `out`
    (its journal, see the module doc), ConfigError naming what differs when it was made from other settings or
    inputs; without resume an interrupted morph in `out` is refused (StorageError naming --resume)."""
    out = Path(out)
    if (out / "morph.json").exists():
        raise StorageError(f"{out} already holds a morph (morph.json); choose another --out or remove it")
    journal = morph_journal(out)
    if journal.exists() and not resume:
        raise StorageError(
            f"{out} holds an interrupted morph ({RESUME_DIR}/journal.json); run the same morph again with --resume to "
            f"continue it, or remove {out} to start over"
        )
    what = f"the morph in {out}"
    resumed = journal.begin(morph_identity(settings, correspondences, inputs), what)
    report = progress or (lambda phase, done, total: None)
    alphas = settings.alphas()
    timings: dict[str, float] = {}
    started = time.perf_counter()

    from pipeline.align import align
    from pipeline.morph_spec import MorphSpec, load_spec

    given = correspondences  # a correspondence file is read once, here: registering and the spec both use it
    if str(correspondences) != "auto" and not isinstance(correspondences, MorphSpec):
        given = load_spec(correspondences)
    tick = time.perf_counter()
    report("registering", 0, 1)
    target, moved, registration = register_target(source, target, given, settings.register, settings.seed)
    report("registering", 1, 1)
    timings["register_s"] = time.perf_counter() - tick
    tick = time.perf_counter()
    report("aligning", 0, 1)
    source, target = align(source, target)
    report("aligning", 1, 1)
    timings["align_s"] = time.perf_counter() - tick
    if source.depths is None or target.depths is None:
        raise ConfigError("both lumigraphs need depth images after alignment (render them from the proxies)")
    _check_target_seen(target, registration)

    tick = time.perf_counter()
    report("correspondences", 0, 1)
    spec = morph_spec(source, target, given, settings, moved)
    report("correspondences", 1, 1)
    timings["correspondences_s"] = time.perf_counter() - tick
    if len(spec.source_points) < 3:
        raise ConfigError(f"the morph needs at least 3 correspondence pairs, got {len(spec.source_points)}")

    stage_dirs = [out / "stages" / f"{k:02d}" for k in range(len(alphas))]
    if (out / "stages").exists() and not resumed:
        shutil.rmtree(out / "stages")  # left by a run from before resume journals (no morph.json): start clean
    depth_scale = lumigraph_io.depth_scale_for([*source.depths, *target.depths])
    from pipeline.morph_spec import save_spec

    save_spec(spec, out / "correspondences.json")  # its bytes say whether a resume has the same correspondences
    cameras = hashlib.sha256(json.dumps([c.to_json() for c in source.cameras]).encode()).hexdigest()
    derived = {"views": source.names, "cameras_sha256": cameras, "depth_scale_m": depth_scale}
    journal.update({"derived": {**derived, "spec_sha256": file_sha256(out / "correspondences.json")}}, what)
    for directory in stage_dirs:
        lumigraph_io.write_cameras(directory, source.names, source.cameras, depth_scale)

    tasks = [
        _ViewTask(
            name,
            source.cameras[i],
            source.images[i],
            source.depths[i],
            target.images[i],
            target.depths[i],
            spec,
            alphas,
            [str(d) for d in stage_dirs],
            depth_scale,
        )
        for i, name in enumerate(source.names)
    ]
    tick = time.perf_counter()
    views: list[dict[str, Any]] = [{} for _ in tasks]
    for index, name in enumerate(source.names):
        record = journal.finished("views", name) if resumed else None
        if record is not None:
            views[index] = record["result"]
    todo = [i for i, v in enumerate(views) if not v]
    resumed_views = len(tasks) - len(todo)
    report("2d-morph", len(tasks) - len(todo), len(tasks))
    results = run_tasks(_morph_view_task, [tasks[i] for i in todo], settings.scheduler, settings.workers)
    for done, (k, result) in enumerate(results, start=len(tasks) - len(todo) + 1):
        index = todo[k]
        views[index] = {**result, "info": {"fallback": result["info"].get("fallback")}}
        name = source.names[index]
        written = [d / kind / f"{name}.png" for d in stage_dirs for kind in ("views", "depth")]
        journal.record("views", name, {"result": views[index]}, written)
        report("2d-morph", done, len(tasks))
    timings["morph2d_wall_s"] = time.perf_counter() - tick
    timings["morph2d_per_view_stage_ms"] = 1e3 * sum(v["morph_s"] for v in views) / (len(tasks) * len(alphas))
    timings["save_per_view_stage_ms"] = 1e3 * sum(v["save_s"] for v in views) / (len(tasks) * len(alphas))
    fallbacks = {v["view"]: v["info"].get("fallback") for v in views if v["info"].get("fallback")}

    volume, volume_info = None, None
    if settings.geometry == "volume":
        from pipeline.morph_volume import save_fields

        tick = time.perf_counter()
        report("distance fields", 0, 1)
        volume = out / RESUME_DIR / "volume"
        # an interrupted morph's fields are kept (the carving of an open proxy alone took 33 s for the real cube)
        record = journal.finished("volume", "fields") if resumed else None
        if record is not None:
            volume_info = record["result"]
        else:
            volume_info = save_fields(source.proxy, target.proxy, settings.volume_cells, volume, source.cameras)
            written = [volume / name for name in ("grid.json", "source.npy", "target.npy")]
            journal.record("volume", "fields", {"result": volume_info}, written)
        report("distance fields", 1, 1)
        timings["volume_fields_s"] = time.perf_counter() - tick
    stage_tasks = [
        _StageTask(
            k,
            alpha,
            str(stage_dirs[k]),
            source.names,
            source.cameras,
            settings.poisson_depth,
            str(given) == "auto",
            None if volume is None else str(volume),
        )
        for k, alpha in enumerate(alphas)
    ]
    tick = time.perf_counter()
    stages: list[dict[str, Any]] = [{} for _ in stage_tasks]
    for index in range(len(stage_tasks)):
        record = journal.finished("stages", f"{index:02d}") if resumed else None
        if record is not None:
            stages[index] = record["result"]
    todo = [i for i, stage in enumerate(stages) if not stage]
    report("reconstruct", len(stages) - len(todo), len(stage_tasks))
    results = run_tasks(_reconstruct_stage_task, [stage_tasks[i] for i in todo], settings.scheduler, settings.workers)
    for done, (k, result) in enumerate(results, start=len(stages) - len(todo) + 1):
        index = todo[k]
        stages[index] = {**result, "dir": str(stage_dirs[index].relative_to(out))}
        directory = stage_dirs[index]
        written = [directory / "mesh.ply", directory / "cameras.json"]
        written += [directory / kind / f"{name}.png" for name in source.names for kind in ("views", "depth")]
        journal.record("stages", f"{index:02d}", {"result": stages[index]}, written)
        report("reconstruct", done, len(stage_tasks))
    timings["reconstruct_wall_s"] = time.perf_counter() - tick
    # not times: what an interrupted run had finished (0 for a run that went through)
    timings["resumed_views"], timings["resumed_stages"] = resumed_views, len(stages) - len(todo)
    timings["total_s"] = time.perf_counter() - started

    document = {
        "format": 1,
        "software": {"name": "lightfield-rig", "version": __version__},
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "inputs": inputs or {},
        "views": source.names,
        "stages": stages,
        "alphas": alphas,
        "correspondences": {
            "source": "auto" if str(correspondences) == "auto" else _spec_source(correspondences),
            "pairs": len(spec.source_points),
            "kinds": sorted(set(spec.kinds)),
        },
        "settings": {
            "stages": settings.stages,
            "poisson_depth": settings.poisson_depth,
            "max_pairs": settings.max_pairs,
            "scheduler": settings.scheduler,
            "register": settings.register,
            "geometry": settings.geometry,
            "volume_cells": settings.volume_cells if settings.geometry == "volume" else None,
        },
        "registration": registration,
        "volume": volume_info,
        "fallback_views": fallbacks,
        "timings": timings,
    }
    journal.remove()
    temporary = out / "morph.json.partial"
    temporary.write_text(json.dumps(document, indent=1))
    temporary.replace(out / "morph.json")
    return document


MIN_TARGET_SHARE = 0.01  # of the aligned views' pixels: less target surface there is "not seen"


def _frame_words(registration: dict[str, Any]) -> str:
    return (
        f"their proxies' centres are {registration['centre_offset']:.3g} apart "
        f"({registration['centre_offset_share']:.2g} of the larger radius) and their sizes differ "
        f"{registration['size_ratio']:.3g}x"
    )


def _check_target_seen(target: Lumigraph, registration: dict[str, Any]) -> None:
    """ConfigError naming the cause when the target, resampled at the source's cameras, shows (almost) no surface:
    the two lumigraphs are in different frames (reconstructed independently) and were not registered."""
    surface = sum(int(np.count_nonzero(d)) for d in target.depths)
    pixels = sum(d.size for d in target.depths)
    if surface >= MIN_TARGET_SHARE * pixels:
        return
    cause = (
        f"the lumigraphs are not in one frame: {_frame_words(registration)}; lumigraphs reconstructed independently "
        "(e.g. from two photo sets) live in unrelated frames and scales: morph with --register auto"
        if not registration["in_one_frame"] and not registration["registered"]
        else (
            f"registered (scale {registration['scale']:.3g}, residual {registration['rms_share_of_radius']:.2g} of "
            "the source's radius), the target's proxy still lies outside the source's views: check that both proxies "
            "are the objects alone (a lumigraph from photos of a tabletop keeps the table and what stands around it: "
            "its whole scene is then fitted to the other object; `rig lumigraph crop` cuts the object out), or give "
            "a few pairs with --correspondences FILE"
        )
        if registration["registered"]
        else "the target's proxy lies outside the source's views"
    )
    raise ConfigError(
        f"the target is almost not seen by the source's cameras ({surface} of {pixels} depth pixels are surface): "
        + cause
    )


def _spec_source(correspondences: Any) -> str:
    """Where a correspondence file came from, for morph.json: its path."""
    from pipeline.morph_spec import MorphSpec

    return correspondences.where if isinstance(correspondences, MorphSpec) else str(correspondences)


def stage_directories(morph_dir: str | Path) -> list[Path]:
    """The stage lumigraphs of a finished morph, in α order; StorageError when `morph_dir` has no morph.json."""
    morph_dir = Path(morph_dir)
    path = morph_dir / "morph.json"
    try:
        document = json.loads(path.read_text())
    except FileNotFoundError:
        raise StorageError(
            f"{path} does not exist: {morph_dir} is not a finished morph (rig morph writes it last)"
        ) from None
    return [morph_dir / stage["dir"] for stage in document["stages"]]
