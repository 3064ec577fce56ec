"""A light field morphable model built over the capture store: each subject's newest complete light field, the
newest background capture for segmentation, the newest (or a given) calibration for colour, and the model recorded
in the catalog."""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from capture.store import CaptureStore
from pipeline.model import BuildSettings
from rig.errors import ConfigError
from rig.geometry.calibration import find_calibration

log = logging.getLogger(__name__)


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
        if w < 16 or h < 16:
            raise ValueError
    except ValueError:
        raise ConfigError(f"--size {text!r}: expected WIDTHxHEIGHT such as 320x240 (at least 16x16)") from None
    return w, h


def latest_captures(store: Any, subjects: list[int]) -> list[Any]:
    """The newest complete light-field capture of each subject that shows a person (object captures under the same
    subject number, e.g. `--sim-scene torus`, are skipped with a warning naming them), as CaptureViews. ConfigError
    naming the subjects without one."""
    from pipeline.lightfield import capture_views

    found, missing = [], []
    for subject in subjects:
        rows = [
            r
            for r in store.catalog.captures(subject=subject, kind="lightfield", complete=True, scene="person")
            if (store.root / r["path"]).is_dir()
        ]
        objects = store.catalog.captures(subject=subject, kind="lightfield", complete=True, scene="object")
        if objects:
            log.warning(
                "subject %d: skipping %d object capture(s) (%s): a model is built from persons only",
                subject,
                len(objects),
                ", ".join(r["capture_id"] for r in objects[:3]),
            )
        if not rows:
            missing.append(subject)
            continue
        found.append(capture_views(store.root / rows[0]["path"]))
    if missing:
        listed = ", ".join(str(s) for s in missing)
        raise ConfigError(
            f"no complete light-field capture of a person for subject(s) {listed} in {store.root}; capture them first "
            f"(rig capture --subject N)"
        )
    return found


def latest_background(store: Any) -> Any | None:
    """The newest complete background (empty rig) capture as CaptureViews, or None."""
    from pipeline.lightfield import capture_views

    directory = store.latest_background()
    return None if directory is None else capture_views(directory)


@dataclass(frozen=True)
class StoreBuild:
    """A model build over the capture store: `subjects`, the model directory `out` (default
    DATA/models/<model-id>), the `calibration` (file, directory or id; default the newest), the `background` capture
    (default the newest), the per-view work on `workers` local processes or a dask `scheduler`."""

    subjects: tuple[int, ...]
    settings: BuildSettings
    out: Path | None = None
    calibration: str | None = None
    background: Path | None = None
    workers: int | None = None
    scheduler: str | None = None
    resume: bool = False  # continue an interrupted build of the same inputs and settings (pipeline.model)


def build_model_from_store(
    store: CaptureStore, build: StoreBuild, progress: Callable[[str, int, int], None] | None = None
) -> dict[str, Any]:
    """Build the model of `build.subjects`' newest light fields in `store`, record it in the catalog, and return its
    summary (model_dir, model_id, subjects, views, size, bootstrap iterations, convergence, elapsed_s)."""
    from pipeline.flow import FLOW_METHODS
    from pipeline.lightfield import capture_views
    from pipeline.model import build_model

    settings = build.settings
    if settings.method not in FLOW_METHODS:
        raise ConfigError(f"--flow {settings.method!r}: choose one of {', '.join(FLOW_METHODS)}")
    subjects = list(build.subjects)
    root = store.root
    masks, background, calibration, out = settings.mask_source, build.background, build.calibration, build.out
    captures = latest_captures(store, subjects)
    plate = None
    if masks == "segment":
        plate = capture_views(background) if background else latest_background(store)
        if plate is None:
            raise ConfigError(
                f"segmenting the subjects needs a capture of the empty rig and none is in {root}: run "
                "`rig capture --background` first (or --masks truth on sim captures)"
            )
    document, calibration_id = find_calibration(root, calibration)
    if document is None:
        log.warning("no calibration found; building without colour correction")
    model_id = time.strftime("m%Y%m%d-%H%M%S", time.gmtime()) + f"-s{subjects[0]}-{subjects[-1]}"
    target = Path(out) if out else root / "models" / model_id
    started = time.perf_counter()
    directory = build_model(
        captures,
        target,
        settings,
        document,
        calibration_id,
        plate,
        build.scheduler,
        build.workers,
        progress,
        resume=build.resume,
    )
    info = json.loads((directory / "model.json").read_text())
    store.catalog.record_model(directory.name, str(directory), info["created"], info)
    return {
        "ok": True,
        "model_dir": str(directory),
        "model_id": directory.name,
        "subjects": subjects,
        "views": len(info["views"]),
        "size": info["size"],
        "bootstrap_max_iterations": info["bootstrap"]["max_iterations_used"],
        "all_converged": info["bootstrap"]["all_converged"],
        "elapsed_s": round(time.perf_counter() - started, 2),
    }
