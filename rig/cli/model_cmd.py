"""`rig model build`, `rig match` and `rig render`: the light field morphable model over the capture store."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

from rig.errors import ConfigError, StorageError


def parse_subjects(text: str) -> list[int]:
    """'1-50', '1,3,7-9' -> sorted unique subject ids (positive). ConfigError naming the bad part."""
    subjects: set[int] = set()
    for part in text.replace(" ", "").split(","):
        if not part:
            continue
        try:
            if "-" in part:
                low, high = (int(v) for v in part.split("-", 1))
                if low > high:
                    raise ValueError
                subjects.update(range(low, high + 1))
            else:
                subjects.add(int(part))
        except ValueError:
            raise ConfigError(f"--subjects {text!r}: {part!r} is not a subject id or a range like 1-50") from None
    if not subjects or min(subjects) < 1:
        raise ConfigError(f"--subjects {text!r}: give positive subject ids, e.g. 1-50 or 1,3,7-9")
    return sorted(subjects)


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
        if w < 16 or h < 16:
            raise ValueError
    except ValueError:
        raise ConfigError(f"--size {text!r}: expected WIDTHxHEIGHT such as 320x240 (at least 16x16)") from None
    return w, h


def latest_captures(store: Any, subjects: list[int]) -> list[Any]:
    """The newest complete light-field capture of each subject, as CaptureViews. ConfigError naming the subjects
    without one."""
    from pipeline.lightfield import capture_views

    found, missing = [], []
    for subject in subjects:
        rows = [
            r
            for r in store.catalog.captures(subject=subject, kind="lightfield", complete=True)
            if (store.root / r["path"]).is_dir()
        ]
        if not rows:
            missing.append(subject)
            continue
        found.append(capture_views(store.root / rows[0]["path"]))
    if missing:
        listed = ", ".join(str(s) for s in missing)
        raise ConfigError(
            f"no complete light-field capture of subject(s) {listed} in {store.root}; capture them first "
            f"(rig capture --subject N)"
        )
    return found


def latest_background(store: Any) -> Any | None:
    """The newest complete background (empty rig) capture as CaptureViews, or None."""
    from pipeline.lightfield import capture_views

    directory = store.latest_background()
    return None if directory is None else capture_views(directory)


def find_calibration(data_root: Path, given: str | None) -> tuple[dict | None, str | None]:
    """(calibration.json document, id): `given` as a file, a directory or an id under DATA/calibrations; by
    default the newest calibration there (None when there is none)."""
    if given:
        path = Path(given)
        if path.is_dir():
            path = path / "calibration.json"
        elif not path.exists():
            path = data_root / "calibrations" / given / "calibration.json"
        if not path.is_file():
            raise ConfigError(f"--calibration {given!r}: no calibration.json there or in {data_root / 'calibrations'}")
        return json.loads(path.read_text()), path.parent.name
    candidates = sorted((data_root / "calibrations").glob("*/calibration.json"), key=lambda p: p.stat().st_mtime)
    if not candidates:
        return None, None
    return json.loads(candidates[-1].read_text()), candidates[-1].parent.name


def run_model_build(
    subjects_text: str,
    out: Path | None,
    data: Path | None,
    calibration: str | None,
    background: Path | None,
    size_text: str,
    flow: str,
    masks: str,
    pca: float,
    workers: int | None,
    scheduler: str | None,
    quiet: bool,
) -> dict[str, Any]:
    from capture.store import CaptureStore
    from pipeline.flow import FLOW_METHODS
    from pipeline.lightfield import capture_views
    from pipeline.model import BuildSettings, build_model
    from rig.config import default_data_root

    if flow not in FLOW_METHODS:
        raise ConfigError(f"--flow {flow!r}: choose one of {', '.join(FLOW_METHODS)}")
    subjects = parse_subjects(subjects_text)
    root = Path(data) if data else default_data_root()
    store = CaptureStore(root)
    try:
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
            print("warning: no calibration found; building without colour correction", file=sys.stderr)
        model_id = time.strftime("m%Y%m%d-%H%M%S", time.gmtime()) + f"-s{subjects[0]}-{subjects[-1]}"
        target = Path(out) if out else root / "models" / model_id
        settings = BuildSettings(size=parse_size(size_text), method=flow, mask_source=masks, pca_variance=pca)
        started = time.perf_counter()

        def progress(stage: str, done: int, total: int) -> None:
            if not quiet:
                print(f"\r{stage}: {done}/{total} views", end="\n" if done == total else "", file=sys.stderr)

        directory = build_model(
            captures, target, settings, document, calibration_id, plate, scheduler, workers, progress
        )
        info = json.loads((directory / "model.json").read_text())
        store.catalog.record_model(directory.name, str(directory), info["created"], info)
    finally:
        store.close()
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


def run_match(
    image_path: Path,
    model_dir: Path,
    view: str,
    out: Path,
    mask_path: Path | None,
    solver: str,
    synthesis: str = "input",
) -> dict[str, Any]:
    import cv2
    import numpy as np

    from pipeline.lightfield import read_image
    from pipeline.match import match_image
    from pipeline.model import LightFieldModel

    if out.exists() and any(out.iterdir()):
        raise StorageError(f"--out {out} exists and is not empty; matches are never overwritten")
    model = LightFieldModel(model_dir)
    image = read_image(image_path)
    mask = None
    if mask_path is not None:
        mask = read_image(mask_path)[..., 0] > 127
        if mask.shape != image.shape[:2]:
            raise ConfigError(f"--mask {mask_path}: {mask.shape[::-1]} but the image is {image.shape[1::-1]}")
    result = match_image(model, image, mask, None if view == "auto" else view, solver, synthesis=synthesis)
    partial = out.with_name(out.name + ".partial")
    (partial / "views").mkdir(parents=True, exist_ok=True)
    for name, picture, picture_mask in zip(model.views, result.images, result.masks, strict=True):
        pixels = (np.clip(picture, 0, 1) * 255 + 0.5).astype(np.uint8)
        cv2.imwrite(str(partial / "views" / f"{name}.png"), pixels)
        cv2.imwrite(str(partial / "views" / f"{name}.mask.png"), picture_mask.astype(np.uint8) * 255)
    document = {"input": str(image_path), **result.to_json(model)}
    (partial / "match.json").write_text(json.dumps(document, indent=2))
    if out.exists():
        out.rmdir()
    partial.rename(out)
    return {"ok": True, "out": str(out), **{k: document[k] for k in ("pose", "low_confidence", "reasons", "timings_s")}}
