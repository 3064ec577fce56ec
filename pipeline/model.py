"""The light field morphable model (the seed paper's section 3): per view, the average light field, the shapes S_i
(flows from the average to prototype i) and textures T_i (prototype i warped onto the average), built by bootstrapping
each view through an executor; the model directory that holds it; synthesis of L = (sum b_i T_i) o (sum c_i S_i).

Model directory (format 2; `model.json` is written last, the directory is built under `<out>.partial` and renamed;
`<out>.partial/resume/` journals the finished views so an interrupted build continues with `resume=True`, see
docs/pipeline.md, "Resuming a build"):

    model.json            subjects, capture ids, views, grid, working size, flow method, bootstrap log per view,
                          PCA summary, calibration and background ids, software version, timings
    average.npy           (V, H, W, 3) float32 BGR [0, 1]: the average light field
    average_mask.npy      (V, H, W) bool
    shapes.npy            (V, n, H, W, 2) float16 px (float32 in models built before 2026-12-21; both are read,
                          as float32): S_i per view, one object over the camera grid (format 2): fitted per point to
                          every view's flow by `pipeline.grid_shapes` (model.json's "shapes" says how, and how far
                          neighbouring views' shapes agree before and after). float16 holds |S| < 64 px to 0.016 px;
                          the views `rig match` infers with it differ from float32's by 56 dB PSNR or more (measured).
                          The per-view shape model (a comparison, not the default) keeps its flows in float32
    textures.npy          (V, n, H, W, 3) float16 BGR [0, 1]: T_i per view
    coverage.npy          (V, n, H, W) uint8: valid-sample weight of T_i before hole filling, times 255 (float16 in
                          models built before 2026-12-21); kept for inspection, not read by matching or synthesis
    interview.npy         (V, 8, H, W, 2) float32 px: the average's correspondence from each view to its 8
                          neighbours (NEIGHBOURS order; zero where there is none), by default the mean of the
                          prototypes' own flows between the views carried by their shapes (`prototype_interview`;
                          model.json's "interview" says which); chained, they carry a pixel of one view to its
                          corresponding pixel in any other (rendering between views, texture transfer)
    plates.npy            (V, H, W, 3) uint8: the background plate per view at the working size (when segmented)
    pca.npz               per kind (shape, texture): eigenvalues and the (n, k) mixing matrix of the principal
                          components (components are combinations of the prototypes' deviations from the mean)

Arrays load memory-mapped (`LightFieldModel(directory)`), so a model is cheap to open.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import shutil
import time
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.bootstrap import DEFAULT_LIMIT, DEFAULT_MAX_ITERATIONS, bootstrap_view, masked, release_every
from pipeline.executor import WorkJournal, differences, release_pages, run_tasks
from pipeline.grid_shapes import NEIGHBOURS, GridShapeTask, fit_anchor_task, grid_shape_consistency
from pipeline.lightfield import (
    DEFAULT_SIZE,
    CaptureViews,
    grid_shape,
    load_view,
    read_image,
    resize_image,
    view_position,
)
from pipeline.stacks import deviation_gram, slot_hashes, slots_match
from pipeline.warp import forward_warp
from rig.atomic import write_atomic
from rig.errors import ConfigError, ModelError, StorageError

log = logging.getLogger(__name__)

FORMAT_VERSION = 2
SHAPE_MODELS = ("grid", "view")
MIN_SUBJECTS = 3
BOX_MARGIN_PX = 4


def software_version() -> str:
    try:
        return metadata.version("lightfield-rig")
    except metadata.PackageNotFoundError:  # pragma: no cover - running from a source tree
        return "unknown"


@dataclass(frozen=True)
class BuildSettings:
    """How to build: working size (w, h), flow method, bootstrap limit and iterations, mask source, PCA share of
    explained variance to keep (0 = no PCA), the shapes' model ("grid": fitted over the camera grid,
    `pipeline.grid_shapes`, with its grid_sigma; "view": the per-view flows as they are, the format-1 shapes), the
    inter-view correspondence A (`INTERVIEW_SOURCES`: "average", flows between the average's views; "prototypes",
    the mean over the prototypes of their own flows between the views carried by their shapes, `prototype_interview`).
    resume: continue an interrupted build of the same inputs and settings (not a setting of the model: never
    recorded nor compared)."""

    size: tuple[int, int] = DEFAULT_SIZE
    method: str = "dis"
    limit: float = DEFAULT_LIMIT
    max_iterations: int = DEFAULT_MAX_ITERATIONS
    mask_source: str = "segment"
    pca_variance: float = 0.98
    shape_model: str = "grid"
    grid_sigma: float = 2.0
    interview: str = "prototypes"
    resume: bool = field(default=False, compare=False)


@dataclass(frozen=True)
class ViewTask:
    """Everything one worker needs for one view (picklable; files by path). The worker writes the view's part
    (`index`) of the model arrays in `partial` itself, so a dask worker must see `partial` at the same path."""

    view: str
    index: int
    captures: tuple[CaptureViews, ...]
    settings: BuildSettings
    color: Mapping[str, Any] | None
    background: CaptureViews | None
    partial: Path
    arrays: tuple[str, ...]  # the model arrays in `partial` the view's slots are written to (`build_model` made them)


def load_view_stack(
    task: ViewTask, images: np.ndarray, masks: np.ndarray, greys: np.ndarray | None = None
) -> np.ndarray | None:
    """The view of every subject at the working size into `images` (n, H, W, 3) float32 and `masks` (n, H, W)
    bool (memory maps: written subject by subject, pages dropped as it goes). Returns the plate (H, W, 3) uint8 at
    the working size or None. ModelError naming the captures whose mask is empty."""
    from calibrate.color import apply_color_correction

    plate = None
    if task.background is not None:
        plate = read_image(task.background.image[task.view])
        if task.color is not None:
            plate = apply_color_correction(plate, task.color)
    empty = []
    for k, capture in enumerate(task.captures):
        image, mask = load_view(
            capture, task.view, task.settings.size, task.color, plate, None, task.settings.mask_source
        )
        images[k] = image
        masks[k] = mask
        if greys is not None:  # what a flow sees of the subject on black (`prototype_interview` reads it)
            from pipeline.flow import to_grey_uint8

            greys[k] = to_grey_uint8(masked(image, mask))
        if mask.mean() < 0.002:
            empty.append(capture.capture_dir.name)
        # the scratch never needs to reach the disk; the greys are flushed with the view's other parts
        release_pages(images, masks, greys, flush=False)
    if empty:
        raise ModelError(f"{task.view}: no subject found (empty mask) in {', '.join(empty)}")
    return None if plate is None else resize_image(plate, task.settings.size)


def build_view(task: ViewTask) -> dict[str, Any]:
    """Bootstrap one view (worker side) into its part of the model arrays in `task.partial`, through a scratch
    stack of the view's images beside them (removed after). Returns the bootstrap log, the view's Gram matrices and
    its parts' sha256 (the resume journal's record): nothing that grows with the subjects but the (n, n) Grams."""
    started = time.perf_counter()
    # the arrays the main process made and checks on resume, memory-mapped for writing
    arrays = {name: np.load(task.partial / f"{name}.npy", mmap_mode="r+") for name in task.arrays}
    n, (w, h), index = len(task.captures), task.settings.size, task.index
    scratch = task.partial / f"{SCRATCH_PREFIX}{task.view}"
    shutil.rmtree(scratch, ignore_errors=True)
    scratch.mkdir()
    try:
        images = np.lib.format.open_memmap(scratch / "images.npy", "w+", np.float32, (n, h, w, 3))
        masks = np.lib.format.open_memmap(scratch / "masks.npy", "w+", np.bool_, (n, h, w))
        plate = load_view_stack(task, images, masks, arrays["greys"][index] if "greys" in arrays else None)
        loaded = time.perf_counter()
        out = {"shapes": arrays["view_shapes"][index], "textures": arrays["textures"][index]}
        out["coverage"] = arrays["coverage"][index]
        result = bootstrap_view(
            images, masks, task.settings.method, task.settings.limit, task.settings.max_iterations, out=out
        )
        del images, masks
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    arrays["average"][index] = result.reference
    arrays["average_mask"][index] = result.reference_mask
    if plate is not None:
        arrays["plates"][index] = plate
    gram_shape = deviation_gram(out["shapes"]) if task.settings.shape_model == "view" else None
    gram_texture = deviation_gram(out["textures"])
    for array in arrays.values():
        array.flush()
    slots = slot_hashes(arrays, index)
    release_pages(*arrays.values())
    return {
        "view": task.view,
        "changes": result.changes,
        "converged": result.converged,
        "start_subject_index": result.start,
        # the shapes' Gram of the per-view flows: the "grid" model's comes from its fitted shapes instead
        "gram_shape": None if gram_shape is None else gram_shape.tolist(),
        "gram_texture": gram_texture.tolist(),
        "slots": slots,
        "load_s": loaded - started,
        "bootstrap_s": time.perf_counter() - loaded,
    }


SCRATCH_PREFIX = "scratch-"


@dataclass(frozen=True)
class InterviewTask:
    view: str
    image: np.ndarray
    mask: np.ndarray
    neighbours: tuple[tuple[np.ndarray, np.ndarray] | None, ...]
    method: str


def interview_flows(task: InterviewTask) -> tuple[str, np.ndarray]:
    """Flows of the average light field from one view to its NEIGHBOURS (zeros where absent)."""
    from pipeline.flow import compute_flow

    h, w = task.mask.shape
    flows = np.zeros((len(NEIGHBOURS), h, w, 2), np.float32)
    source = masked(task.image, task.mask)
    for k, neighbour in enumerate(task.neighbours):
        if neighbour is not None:
            flows[k] = compute_flow(source, masked(*neighbour), task.method)
    return task.view, flows


INTERVIEW_SOURCES = ("average", "prototypes")


@dataclass(frozen=True)
class PrototypeInterviewTask:
    """One view's A to its NEIGHBOURS from the prototypes (`prototype_interview`): the arrays by path."""

    view: str
    index: int
    neighbours: tuple[int | None, ...]  # each NEIGHBOURS entry's view index, None where the grid has none
    partial: Path
    method: str


def prototype_interview(task: PrototypeInterviewTask) -> tuple[str, np.ndarray]:
    """The average's correspondence from one view k to its NEIGHBOURS l, from the prototypes' own views: the
    average's pixel x is prototype i's x + S_i^k(x) in view k, which i's own flow F_i (view k to view l, the
    subjects on black, `greys.npy`) carries to x + S_i^k(x) + F_i(x + S_i^k(x)) in view l; with the shapes'
    mean zero (the bootstrap's average is the mean shape), the average's point in l is the mean of those over the
    prototypes, so A(k -> l)(x) = mean_i [S_i^k(x) + F_i(x + S_i^k(x))] (S: the per-view bootstrap flows).

    Why: the flows between the average's own views (the "average" source) are 0.56-0.93 px (median, 320x240, 50
    subjects, five neighbour pairs, `bench/lfmm_interview.py`) off the prototypes' mean true motion on the sim, this
    0.21-0.41 px: each view's average is a blend bootstrapped on its own, soft where the prototypes disagree, while
    a person's own views are sharp (docs/pipeline.md)."""
    from pipeline.flow import compute_flow
    from pipeline.warp import pixel_grid2

    greys = np.load(task.partial / "greys.npy", mmap_mode="r")
    shapes = np.load(task.partial / "view_shapes.npy", mmap_mode="r")
    n, h, w = greys.shape[1:4]
    grid = pixel_grid2(h, w)
    sums = np.zeros((len(NEIGHBOURS), h, w, 2), np.float32)
    for i in range(n):
        shape = np.asarray(shapes[task.index, i], np.float32)
        points = grid + shape
        here = np.asarray(greys[task.index, i])
        for j, other in enumerate(task.neighbours):
            if other is None:
                continue
            flow = compute_flow(here, np.asarray(greys[other, i]), task.method)
            sums[j] += shape + cv2.remap(flow, points, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        release_every(i, n, greys, shapes)  # read only
    return task.view, sums / np.float32(n)


def _check_captures(captures: Sequence[CaptureViews]) -> tuple[str, ...]:
    if len(captures) < MIN_SUBJECTS:
        raise ModelError(f"a model needs at least {MIN_SUBJECTS} subjects, got {len(captures)}")
    views = captures[0].views
    for capture in captures[1:]:
        if capture.views != views:
            missing = sorted(set(views) - set(capture.views))
            extra = sorted(set(capture.views) - set(views))
            raise ModelError(
                f"{capture.capture_dir}: its views differ from {captures[0].capture_dir}'s"
                + (f" (missing {', '.join(missing)})" if missing else "")
                + (f" (extra {', '.join(extra)})" if extra else "")
            )
    sizes = {}
    for capture in captures:
        image = cv2.imread(str(capture.image[views[0]]), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise StorageError(f"cannot read {capture.image[views[0]]}")
        sizes.setdefault((image.shape[1], image.shape[0]), []).append(capture.capture_dir.name)
    if len(sizes) > 1:
        described = "; ".join(f"{w}x{h}: {', '.join(names)}" for (w, h), names in sizes.items())
        raise ModelError(f"the captures have mixed resolutions ({described}); build from captures of one rig setup")
    return views


def build_model(
    captures: Sequence[CaptureViews],
    out_dir: str | Path,
    settings: BuildSettings = BuildSettings(),
    calibration: Mapping[str, Any] | None = None,
    calibration_id: str | None = None,
    background: CaptureViews | None = None,
    scheduler: str | None = None,
    workers: int | None = None,
    progress: Callable[[str, int, int], None] | None = None,
    resume: bool | None = None,
) -> Path:
    """Build the model of `captures` (one per subject) into `out_dir` (must not exist). Streams: each worker loads
    one view of every subject. calibration: calibration.json (its colour correction is applied); background: the
    empty-rig capture (needed when settings.mask_source is "segment"). progress(stage, done, total).

    resume (default settings.resume): continue the interrupted build in `<out_dir>.partial` (or, when there is none,
    the newest unfinished build of the same inputs and settings beside it, whose name the returned path has): its
    finished views are kept, the rest done; the result is byte for byte the uninterrupted build's (model.json's
    `created` and `timings_s` aside). ConfigError naming the differences when the unfinished build was made from
    other inputs or settings; without resume, StorageError when an unfinished build is there."""
    started = time.perf_counter()
    resume = settings.resume if resume is None else resume
    out = Path(out_dir)
    if out.exists():
        raise StorageError(f"{out} already exists; models are never overwritten")
    if settings.shape_model not in SHAPE_MODELS:
        raise ConfigError(f"shape_model must be one of {', '.join(SHAPE_MODELS)}, got {settings.shape_model!r}")
    if settings.interview not in INTERVIEW_SOURCES:
        raise ConfigError(f"interview must be one of {', '.join(INTERVIEW_SOURCES)}, got {settings.interview!r}")
    views = _check_captures(captures)
    rows, cols = grid_shape(views)
    if settings.mask_source == "segment":
        if background is None:
            raise ModelError("segmenting the subjects needs a background capture (rig capture --background)")
        missing = sorted(set(views) - set(background.views))
        if missing:
            raise ModelError(f"the background capture {background.capture_dir} lacks {', '.join(missing)}")
    color = ((calibration or {}).get("color") or {}).get("cameras", {})
    n, (w, h), V = len(captures), settings.size, len(views)
    out = Path(out).absolute()  # "." has no name to make the .partial sibling from
    identity = _build_identity(captures, views, settings, calibration_id, color, background)
    if resume and not out.with_name(out.name + ".partial").exists():
        out = _unfinished_build(out, identity) or out
    partial = out.with_name(out.name + ".partial")
    journal = WorkJournal(partial / RESUME_DIR, partial)
    if partial.exists() and not resume:
        raise StorageError(
            f"{partial} holds an unfinished build of this model (interrupted); run the same build again with --resume "
            f"to continue it, or remove {partial} to start over"
        )
    if partial.exists() and not journal.exists():
        log.warning("%s has no resume journal (left by an older build); starting over", partial)
        shutil.rmtree(partial)
    partial.mkdir(parents=True, exist_ok=True)
    resumed = journal.begin(identity, f"the model build in {partial}")
    for leftover in partial.glob(f"{SCRATCH_PREFIX}*"):  # an interrupted view's scratch stack
        shutil.rmtree(leftover, ignore_errors=True)
    average = _model_array(partial / "average.npy", np.float32, (V, h, w, 3), resumed)
    average_mask = _model_array(partial / "average_mask.npy", np.bool_, (V, h, w), resumed)
    shapes = _model_array(partial / "view_shapes.npy", np.float32, (V, n, h, w, 2), resumed)
    textures = _model_array(partial / "textures.npy", np.float16, (V, n, h, w, 3), resumed)
    coverage = _model_array(partial / "coverage.npy", np.uint8, (V, n, h, w), resumed)
    plates = _model_array(partial / "plates.npy", np.uint8, (V, h, w, 3), resumed) if background is not None else None
    per_view = {"average": average, "average_mask": average_mask, "view_shapes": shapes, "textures": textures}
    per_view.update(coverage=coverage, **({"plates": plates} if plates is not None else {}))
    if settings.interview == "prototypes":  # the subjects' grey views for A; removed when the model is finished
        per_view["greys"] = _model_array(partial / "greys.npy", np.uint8, (V, n, h, w), resumed)
    records: dict[int, dict[str, Any]] = {}
    for index, view in enumerate(views):
        record = journal.finished("views", view) if resumed else None
        if record is not None and slots_match(per_view, index, record["slots"]):
            records[index] = _grams_as_arrays(record)
    if records:
        log.info("resuming %s: %d of %d views already bootstrapped", partial, len(records), V)
    todo = [i for i in range(V) if i not in records]
    if progress:
        progress("bootstrap", len(records), V)
    names = tuple(per_view)
    tasks = [
        ViewTask(views[i], i, tuple(captures), settings, color.get(views[i]), background, partial, names) for i in todo
    ]
    results = run_tasks(build_view, tasks, scheduler, workers)
    for done, (k, result) in enumerate(results, start=len(records) + 1):
        index = todo[k]
        records[index] = {
            "log": {
                "iterations": len(result["changes"]),
                "changes": [round(c, 6) for c in result["changes"]],
                "converged": result["converged"],
                "start_subject": captures[result["start_subject_index"]].subject,
            },
            "gram_shape": result["gram_shape"],
            "gram_texture": result["gram_texture"],
            "load_s": result["load_s"],
            "bootstrap_s": result["bootstrap_s"],
            "slots": result["slots"],
        }
        journal.record("views", result["view"], records[index])
        records[index] = _grams_as_arrays(records[index])
        log.info("view %s: %d iterations, changes %s", result["view"], len(result["changes"]), result["changes"])
        if progress:
            progress("bootstrap", done, V)
    built = time.perf_counter()
    # summed in view order, not completion order: the same bytes however the work was split or resumed
    gram_shape = np.zeros((n, n))
    gram_texture = np.zeros((n, n))
    for index in range(V):
        if settings.shape_model == "view":
            gram_shape += records[index]["gram_shape"]
        gram_texture += records[index]["gram_texture"]
    bootstrap_log = {views[i]: records[i]["log"] for i in range(V)}
    interview = _model_array(partial / "interview.npy", np.float32, (V, len(NEIGHBOURS), h, w, 2), resumed)
    index_of = {v: i for i, v in enumerate(views)}
    interviewed = {
        i
        for i, v in enumerate(views)
        if resumed
        and (record := journal.finished("interview", v)) is not None
        and slots_match({"interview": interview}, i, record["slots"])
    }
    inter_tasks: list[Any] = []
    for v in views:
        if index_of[v] in interviewed:
            continue
        r, c = view_position(v)
        if settings.interview == "prototypes":
            around = tuple(index_of.get(f"r{r + dr}c{c + dc}") for dr, dc in NEIGHBOURS)
            inter_tasks.append(PrototypeInterviewTask(v, index_of[v], around, partial, settings.method))
            continue
        neighbours = []
        for dr, dc in NEIGHBOURS:
            name = f"r{r + dr}c{c + dc}"
            neighbours.append((average[index_of[name]], average_mask[index_of[name]]) if name in index_of else None)
        inter_tasks.append(
            InterviewTask(
                v,
                np.array(average[index_of[v]]),
                np.array(average_mask[index_of[v]]),
                tuple(neighbours),
                settings.method,
            )
        )
    interview_function = prototype_interview if settings.interview == "prototypes" else interview_flows
    results = run_tasks(interview_function, inter_tasks, scheduler, workers)
    for done, (_, (view, flows)) in enumerate(results, start=len(interviewed) + 1):
        interview[index_of[view]] = flows
        interview.flush()
        journal.record("interview", view, {"slots": slot_hashes({"interview": interview}, index_of[view])})
        release_pages(interview, average, average_mask)
        if progress:
            progress("interview flows", done, V)
    interview_done = time.perf_counter()
    consistency = None
    if settings.shape_model == "grid":
        gram_shape, consistency = _fit_grid_shapes(
            partial, views, journal, resumed, settings, scheduler, workers, progress
        )
        del shapes
        (partial / "view_shapes.npy").unlink()
    else:
        del shapes
        (partial / "view_shapes.npy").rename(partial / "shapes.npy")
    if "greys" in per_view:  # kept to here: an interrupted build's finished views are checked with them
        del per_view["greys"]
        (partial / "greys.npy").unlink()
    pca = _pca(gram_shape, gram_texture, settings.pca_variance)
    _save_npz(partial / "pca.npz", {k: v for k, v in pca.items() if isinstance(v, np.ndarray)})
    document = {
        "format": "lightfield-morphable-model",
        "format_version": FORMAT_VERSION,
        "software": {"name": "lightfield-rig", "version": software_version()},
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "subjects": [c.subject for c in captures],
        "captures": [c.capture_id for c in captures],
        "views": list(views),
        "grid": [rows, cols],
        "size": [w, h],
        "flow_method": settings.method,
        "interview": settings.interview,
        "mask_source": settings.mask_source,
        "bootstrap": {
            "limit": settings.limit,
            "max_iterations": settings.max_iterations,
            "views": bootstrap_log,
            "max_iterations_used": max(b["iterations"] for b in bootstrap_log.values()),
            "all_converged": all(b["converged"] for b in bootstrap_log.values()),
        },
        "pca": {k: v for k, v in pca.items() if not isinstance(v, np.ndarray)},
        "shapes": {"model": settings.shape_model, "grid_sigma": settings.grid_sigma, "consistency": consistency},
        "calibration_id": calibration_id,
        "color_corrected": bool(color),
        "color": {view: dict(color[view]) for view in views if view in color},
        "background_capture": background.capture_id if background is not None else None,
        "timings_s": {
            "total": round(time.perf_counter() - started, 2),
            "bootstrap_wall": round(built - started, 2),
            "interview_wall": round(interview_done - built, 2),
            "grid_shapes_wall": round(time.perf_counter() - interview_done, 2),
            "load_cpu": round(sum(records[i]["load_s"] for i in range(V)), 2),
            "bootstrap_cpu": round(sum(records[i]["bootstrap_s"] for i in range(V)), 2),
            # not a time: how many views an interrupted build had finished (0 for a build that ran through)
            "resumed_views": V - len(todo),
        },
        "scheduler": scheduler,
    }
    journal.remove()
    (partial / "model.json").write_text(json.dumps(document, indent=2))
    partial.rename(out)
    return out


RESUME_DIR = "resume"


def _fit_grid_shapes(
    partial: Path,
    views: Sequence[str],
    journal: WorkJournal,
    resumed: bool,
    settings: BuildSettings,
    scheduler: str | None,
    workers: int | None,
    progress: Callable[[str, int, int], None] | None,
) -> tuple[np.ndarray, dict[str, Any]]:
    """The build's stage after the inter-view flows: `partial/shapes.npy` fitted over the grid
    (`pipeline.grid_shapes.fit_anchor`) from the per-view flows in `partial/view_shapes.npy`, one task per anchor
    view (dask workers must see `partial` at the same path), each anchor journalled under "grid" so an interrupted
    build resumes here. Returns the (n, n) Gram matrix of the fitted shapes' deviations from their mean (summed in
    view order) and their consistency against the per-view flows' (`grid_shape_consistency`)."""
    per_view = np.load(partial / "view_shapes.npy", mmap_mode="r")
    V, n = per_view.shape[:2]
    shapes = _model_array(partial / "shapes.npy", SHAPES_DTYPE, per_view.shape, resumed)
    records: dict[int, dict[str, Any]] = {}
    for index, view in enumerate(views):
        record = journal.finished("grid", view) if resumed else None
        if record is not None and slots_match({"shapes": shapes}, index, record["slots"]):
            records[index] = _grams_as_arrays(record)
    paths = (partial / "view_shapes.npy", partial / "interview.npy", partial / "average_mask.npy")
    paths += (partial / "shapes.npy",)
    tasks = [
        GridShapeTask(v, tuple(views), *paths, settings.grid_sigma) for i, v in enumerate(views) if i not in records
    ]
    results = run_tasks(fit_anchor_task, tasks, scheduler, workers)
    for done, (_, (anchor, record)) in enumerate(results, start=len(records) + 1):
        journal.record("grid", anchor, record)
        records[list(views).index(anchor)] = _grams_as_arrays(record)  # its Gram as stored: of the float16 shapes
        if progress:
            progress("shapes over the grid", done, V)
    gram = np.zeros((n, n))
    for index in range(V):
        gram += records[index]["gram_shape"]
    interview = np.load(partial / "interview.npy", mmap_mode="r")
    masks = np.load(partial / "average_mask.npy", mmap_mode="r")
    consistency = grid_shape_consistency(per_view, shapes, interview, masks, views)
    consistency["sigma"] = settings.grid_sigma
    return gram, consistency


def _build_identity(
    captures: Sequence[CaptureViews],
    views: Sequence[str],
    settings: BuildSettings,
    calibration_id: str | None,
    color: Mapping[str, Any],
    background: CaptureViews | None,
) -> dict[str, Any]:
    """What a build is made from, for its resume journal: the settings, every capture (id, directory and its
    manifest's sha256), the views, the calibration and its colour correction, the background capture."""

    def capture(views_of: CaptureViews) -> dict[str, Any]:
        manifest = Path(views_of.capture_dir) / "manifest.json"
        digest = hashlib.sha256(manifest.read_bytes()).hexdigest() if manifest.is_file() else None
        return {"capture_id": views_of.capture_id, "dir": str(views_of.capture_dir), "manifest_sha256": digest}

    return {
        "format_version": FORMAT_VERSION,
        "software": software_version(),
        "settings": {k: v for k, v in asdict(settings).items() if k != "resume"},
        "captures": [capture(c) for c in captures],
        "views": list(views),
        "calibration_id": calibration_id,
        "color": {view: color[view] for view in views if view in color},
        "background": None if background is None else capture(background),
    }


def _unfinished_build(out: Path, identity: dict[str, Any]) -> Path | None:
    """The model directory of the newest unfinished build beside `out` (`<name>.partial` with a resume journal)
    made from `identity`, or None: what `resume` continues when `out` has no unfinished build of its own (a build
    into the data root's models/ whose name was its start time)."""
    found = []
    for candidate in out.parent.glob("*.partial"):
        path = candidate / RESUME_DIR / "journal.json"
        try:
            same = not differences(json.loads(path.read_text()), json.loads(json.dumps(identity)))
        except (OSError, ValueError):
            continue
        target = candidate.with_name(candidate.name.removesuffix(".partial"))
        if same and not target.exists():
            found.append((path.stat().st_mtime, target))
    if not found:
        return None
    target = max(found)[1]
    log.info("resuming the unfinished build %s.partial", target)
    return target


# The fitted shapes on disk: half of float32's bytes, to 0.016 px (0.74 GB less for 50 subjects at 320x240; with
# the coverage in bytes a 50-subject model went from 3.24 to 2.32 GB)
SHAPES_DTYPE = np.float16


def _grams_as_arrays(record: dict[str, Any]) -> dict[str, Any]:
    """A view's journal record with its (n, n) Gram matrices as float64 arrays instead of the JSON lists: 48 views'
    lists of Python floats were ~40 MB of the main process's memory at 100 subjects (growing as n squared)."""
    return {k: np.asarray(v, np.float64) if k.startswith("gram_") and v is not None else v for k, v in record.items()}


def _model_array(path: Path, dtype: Any, shape: tuple[int, ...], reuse: bool) -> np.memmap:
    """A model array file memory-mapped for writing: the one already there when `reuse` and it has this dtype and
    shape (an unfinished build's), else a new one of zeros."""
    fmt = np.lib.format
    if reuse and path.is_file():
        try:
            array = fmt.open_memmap(path, "r+")
            if array.dtype == np.dtype(dtype) and array.shape == shape:
                return array
        except (OSError, ValueError):
            pass
    return fmt.open_memmap(path, "w+", dtype, shape)


def _save_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    """np.savez's layout (one .npy member per array, stored), with a fixed member date so the file's bytes depend
    on the arrays only; written atomically."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_STORED) as archive:
        for name, array in arrays.items():
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asanyarray(array), allow_pickle=False)
            archive.writestr(zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0)), member.getvalue())
    write_atomic(path, buffer.getvalue())


def _pca(gram_shape: np.ndarray, gram_texture: np.ndarray, keep: float) -> dict[str, Any]:
    """Principal components of the prototypes' deviations from their mean, from the (n, n) Gram matrices: component
    k = sum_i mixing[i, k] (X_i - mean), unit norm; eigenvalues = squared norms of the projections."""
    out: dict[str, Any] = {"explained_variance_kept": keep}
    for name, gram in (("shape", gram_shape), ("texture", gram_texture)):
        values, vectors = np.linalg.eigh(gram)
        order = np.argsort(values)[::-1]
        values, vectors = np.clip(values[order], 0, None), vectors[:, order]
        share = np.cumsum(values) / max(values.sum(), 1e-12)
        k = int(np.searchsorted(share, keep) + 1) if keep > 0 else len(values) - 1
        k = max(1, min(k, len(values) - 1))
        mixing = vectors[:, :k] / np.sqrt(np.maximum(values[:k], 1e-12))
        out[f"{name}_eigenvalues"] = values[:k]
        out[f"{name}_mixing"] = mixing
        out[f"{name}_components"] = k
        out[f"{name}_explained"] = round(float(share[k - 1]), 4)
    return out


@dataclass
class LightFieldModel:
    """A model directory opened lazily (arrays memory-mapped). See the module docstring for the layout."""

    directory: Path
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.directory = Path(self.directory).absolute()  # "" or "." name the working directory, which has a name
        path = self.directory / "model.json"
        if not path.exists():
            partial = self.directory.with_name(self.directory.name + ".partial")
            hint = f" (an unfinished build is at {partial})" if partial.exists() else ""
            raise StorageError(f"{self.directory} is not a model directory: no model.json{hint}")
        self.info = json.loads(path.read_text())
        if self.info.get("format_version") != FORMAT_VERSION:
            subjects = self.info.get("subjects") or []
            spec = ",".join(str(s) for s in subjects) if subjects else "<the subjects>"
            raise StorageError(
                f"{path}: model format {self.info.get('format_version')}, this software reads {FORMAT_VERSION} (the "
                f"shapes are now fitted over the camera grid); rebuild it: rig model build --subjects {spec} --out "
                f"<new dir>"
            )

        def load(name: str) -> np.ndarray:
            return np.load(self.directory / name, mmap_mode="r")

        self.average = load("average.npy")
        self.average_mask = load("average_mask.npy")
        self.shapes = load("shapes.npy")
        self.textures = load("textures.npy")
        self.coverage = load("coverage.npy")
        self.interview = load("interview.npy")
        plates = self.directory / "plates.npy"
        self.plates = np.load(plates, mmap_mode="r") if plates.exists() else None
        with np.load(self.directory / "pca.npz") as pca:
            self.pca = {k: pca[k] for k in pca.files}

    @property
    def views(self) -> list[str]:
        return list(self.info["views"])

    @property
    def grid(self) -> tuple[int, int]:
        rows, cols = self.info["grid"]
        return int(rows), int(cols)

    @property
    def size(self) -> tuple[int, int]:
        w, h = self.info["size"]
        return int(w), int(h)

    @property
    def subjects(self) -> list[int]:
        return list(self.info["subjects"])

    @property
    def prototypes(self) -> int:
        return int(self.shapes.shape[1])

    def view_index(self, view: str) -> int:
        try:
            return self.views.index(view)
        except ValueError:
            raise ConfigError(f"view {view!r} is not in the model (views {self.views[0]}..{self.views[-1]})") from None

    def view_box(self, index: int) -> tuple[int, int, int, int]:
        """(y0, y1, x0, x1): the part of view `index` that matters for synthesis, the average's silhouette grown by
        BOX_MARGIN_PX (outside it textures carry no weight)."""
        boxes = self.__dict__.setdefault("_boxes", {})
        if index not in boxes:
            mask = np.asarray(self.average_mask[index])
            h, w = mask.shape
            ys, xs = np.nonzero(mask)
            if len(ys) == 0:
                boxes[index] = (0, h, 0, w)
            else:
                m = BOX_MARGIN_PX
                boxes[index] = (
                    max(0, int(ys.min()) - m),
                    min(h, int(ys.max()) + m + 1),
                    max(0, int(xs.min()) - m),
                    min(w, int(xs.max()) + m + 1),
                )
        return boxes[index]

    def view_shape(self, index: int, c: np.ndarray) -> np.ndarray:
        """sum_i c_i S_i at view `index`: (H, W, 2), computed inside view_box and continued to the edges outside."""
        y0, y1, x0, x1 = self.view_box(index)
        part = np.tensordot(
            np.asarray(c, np.float32), np.asarray(self.shapes[index, :, y0:y1, x0:x1], np.float32), axes=1
        )
        h, w = self.average_mask.shape[1:]
        return cv2.copyMakeBorder(part, y0, h - y1, x0, w - x1, cv2.BORDER_REPLICATE)

    def view_texture(self, index: int, b: np.ndarray) -> np.ndarray:
        """sum_i b_i T_i at view `index`: (H, W, 3), 0 outside view_box."""
        y0, y1, x0, x1 = self.view_box(index)
        h, w = self.average_mask.shape[1:]
        out = np.zeros((h, w, 3), np.float32)
        part = np.asarray(self.textures[index, :, y0:y1, x0:x1], np.float32)
        out[y0:y1, x0:x1] = np.tensordot(np.asarray(b, np.float32), part, axes=1)
        return out

    def synthesize_view(
        self,
        index: int,
        b: np.ndarray,
        c: np.ndarray,
        texture: np.ndarray | None = None,
        shape: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """One view of L = (sum b_i T_i) o (sum c_i S_i): (image (H, W, 3) float32, mask (H, W) bool).
        texture / shape: an (H, W, 3) texture / (H, W, 2) shape on the average's grid to use instead of sum b_i T_i
        / sum c_i S_i."""
        texture = self.view_texture(index, b) if texture is None else texture
        shape = self.view_shape(index, c) if shape is None else shape
        image, weight = forward_warp(texture, shape, np.asarray(self.average_mask[index]))
        mask = weight > 0.5
        return np.clip(image, 0, 1) * mask[..., None], mask

    def synthesize(
        self,
        b: np.ndarray,
        c: np.ndarray,
        texture_at: Callable[[int], np.ndarray] | None = None,
        shape_at: Callable[[int], np.ndarray] | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Every view: images (V, H, W, 3) float32, masks (V, H, W) bool. texture_at(index) / shape_at(index): the
        texture / shape per view (default sum b_i T_i / sum c_i S_i)."""
        pairs = [
            self.synthesize_view(
                i,
                b,
                c,
                None if texture_at is None else texture_at(i),
                None if shape_at is None else shape_at(i),
            )
            for i in range(len(self.views))
        ]
        return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])

    def neighbour_flow(self, index: int, d_row: int, d_col: int) -> np.ndarray:
        """The average's flow from view `index` to its neighbour (d_row, d_col), both in -1..1: (H, W, 2)."""
        return np.asarray(self.interview[index, NEIGHBOURS.index((d_row, d_col))])

    def path_flow(self, source: str, target: str) -> np.ndarray:
        """Flow from the average's view `source` to its view `target` (H, W, 2), chained through neighbours
        (diagonal steps first, then straight): the pixel x of `source` corresponds to x + flow(x) in `target`."""
        from pipeline.warp import compose

        (r, c), (tr, tc) = view_position(source), view_position(target)
        if (r, c) == (tr, tc):
            w, h = self.size
            return np.zeros((h, w, 2), np.float32)
        dr, dc = int(np.sign(tr - r)), int(np.sign(tc - c))
        step = self.neighbour_flow(self.view_index(source), dr, dc)
        return compose(step, self.path_flow(f"r{r + dr}c{c + dc}", target))

    def path_flows_to(self, target: str) -> list[np.ndarray]:
        """path_flow(view, target) for every view (index order), built outward from `target` so each view costs one
        composition (the same chains as path_flow: diagonal steps first, then straight)."""
        from pipeline.warp import compose

        tr, tc = view_position(target)
        w, h = self.size
        flows: dict[tuple[int, int], np.ndarray] = {(tr, tc): np.zeros((h, w, 2), np.float32)}
        rows, cols = self.grid
        # by distance from the target: a view's first step leads to a view one step closer, already done
        order = sorted(
            ((r, c) for r in range(rows) for c in range(cols)), key=lambda p: max(abs(p[0] - tr), abs(p[1] - tc))
        )
        for r, c in order:
            if (r, c) in flows:
                continue
            dr, dc = int(np.sign(tr - r)), int(np.sign(tc - c))
            step = self.neighbour_flow(self.view_index(f"r{r}c{c}"), dr, dc)
            flows[r, c] = compose(step, flows[r + dr, c + dc])
        return [flows[view_position(v)] for v in self.views]

    def prototype_view(self, index: int, prototype: int) -> tuple[np.ndarray, np.ndarray]:
        """Prototype `prototype` re-synthesised at view `index` (its own b = c = unit vector)."""
        unit = np.zeros(self.prototypes, np.float32)
        unit[prototype] = 1
        return self.synthesize_view(index, unit, unit)
