"""Renders of the light field morphable model written to files: one virtual view (`write_rendered_view`: an image and
its mask) and a traversal video (`write_traversal`) along the model's manifold between subjects while the camera
moves (the seed paper's Figure 5). The views and frames come from `pipeline.render`, the video writer from
`pipeline.video`; `parse_camera_path` reads a camera path given as text."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.match_output import read_match
from pipeline.model import LightFieldModel
from pipeline.render import cell_weights, render_view, traversal, traversal_plan
from pipeline.video import to_uint8, write_video
from rig.errors import ConfigError, StorageError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


def parse_camera_path(text: str) -> list[tuple[float, float]]:
    """'0,0;5,7;0,7' -> [(0, 0), (5, 7), (0, 7)]: (row, col) grid positions. ConfigError naming the bad point."""
    points = []
    for part in text.replace(" ", "").split(";"):
        if not part:
            continue
        try:
            row, col = (float(v) for v in part.split(","))
        except ValueError:
            raise ConfigError(
                f"--path {text!r}: {part!r} is not a grid position ROW,COL; give points like 0,0;5,7;0,7"
            ) from None
        points.append((row, col))
    if not points:
        raise ConfigError(f"--path {text!r}: give at least one grid position ROW,COL, e.g. 0,0;5,7;0,7")
    return points


def loop_path(grid: tuple[int, int]) -> list[tuple[float, float]]:
    """The default camera path: once around the grid's border, starting and ending at r0c0."""
    rows, cols = grid
    last_row, last_col = float(rows - 1), float(cols - 1)
    return [(0.0, 0.0), (0.0, last_col), (last_row, last_col), (last_row, 0.0), (0.0, 0.0)]


def subject_index(model: LightFieldModel, subject: int) -> int:
    """The prototype index of subject id `subject`; ConfigError listing the model's subjects otherwise."""
    subjects = model.subjects
    if subject not in subjects:
        raise ConfigError(
            f"subject {subject} is not in the model {model.directory} (its subjects: "
            f"{', '.join(str(s) for s in subjects)}); build a model with it or pick one of these"
        )
    return subjects.index(subject)


def _check_out(out: Path, suffixes: tuple[str, ...], what: str) -> Path:
    out = Path(out)
    if out.suffix.lower() not in suffixes:
        raise ConfigError(f"--out {out}: {what} must end in {', '.join(suffixes)}")
    if out.exists():
        raise StorageError(f"--out {out} already exists; renders are never overwritten")
    return out


def write_rendered_view(
    model_dir: Path,
    out: Path,
    row: float,
    col: float,
    *,
    subject: int | None = None,
    match_dir: Path | None = None,
) -> dict[str, Any]:
    """Render the virtual view at grid position (row, col) of prototype `subject` (a subject id of the model), of a
    match (`match_dir`, `pipeline.match_output`), or of the average head (neither), to the new image `out` (one of
    IMAGE_SUFFIXES; the mask beside it as `<stem>.mask.png`). Returns the JSON summary: ok, out, mask, model_dir,
    subject | match | average, row, col, views (the corner views' weights), size, subject_pixels, elapsed_s.
    ConfigError for both subject and match, a subject not in the model, a position outside the grid or another
    suffix; StorageError when `out` exists or cannot be written."""
    started = time.perf_counter()
    if subject is not None and match_dir is not None:
        raise ConfigError("give --subject or --match, not both")
    out = _check_out(out, IMAGE_SUFFIXES, "the rendered image")
    model = LightFieldModel(model_dir)
    weights = cell_weights(model.grid, row, col)
    texture_at = None
    if match_dir is not None:
        b, c, texture_at = read_match(model, Path(match_dir))
        what: dict[str, Any] = {"match": str(match_dir)}
    elif subject is not None:
        unit = np.zeros(model.prototypes, np.float32)
        unit[subject_index(model, subject)] = 1
        b = c = unit.tolist()
        what = {"subject": subject}
    else:
        b = c = [1.0 / model.prototypes] * model.prototypes
        what = {"average": True}
    image, mask = render_view(model, row, col, b, c, texture_at)
    mask_path = out.with_name(out.stem + ".mask.png")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise StorageError(f"--out {out}: cannot create {out.parent}: {exc.strerror or exc}") from None
    if not (cv2.imwrite(str(out), to_uint8(image)) and cv2.imwrite(str(mask_path), mask.astype(np.uint8) * 255)):
        raise StorageError(f"--out {out}: cannot write the image there (is the folder writable?)")
    return {
        "ok": True,
        "out": str(out),
        "mask": str(mask_path),
        "model_dir": str(model.directory),
        **what,
        "row": float(row),
        "col": float(col),
        "views": {view: round(w, 6) for view, w in weights.items()},
        "size": list(model.size),
        "subject_pixels": int(mask.sum()),
        "elapsed_s": round(time.perf_counter() - started, 3),
    }


@dataclass(frozen=True)
class TraversalSettings:
    """A traversal: subjects, the model's subject ids to pass through in order (empty: all the model's); frames and
    fps of the video; camera_path, (row, col) grid positions the camera moves through (None: once around the grid,
    `loop_path`; `parse_camera_path` reads one from text)."""

    subjects: Sequence[int] = ()
    frames: int = 120
    fps: int = 24
    camera_path: Sequence[tuple[float, float]] | None = None


def write_traversal(model_dir: Path, out: Path, settings: TraversalSettings | None = None) -> dict[str, Any]:
    """Render a traversal along the manifold through the prototypes of `settings.subjects` while the camera moves
    along its path, to `out` (.mp4, or a folder for numbered PNGs; `pipeline.video.write_video`). Every position is
    checked before any frame is rendered. Returns the JSON summary: ok, out, format, frames, fps, size, model_dir,
    subjects, camera_path, elapsed_s. ConfigError for no frames, fps <= 0, a subject not in the model or a position
    outside the grid; StorageError when `out` exists."""
    settings = settings or TraversalSettings()
    started = time.perf_counter()
    out = Path(out)
    if out.suffix:
        _check_out(out, (".mp4",), "a traversal video")
    if settings.frames < 1:
        raise ConfigError(f"--frames {settings.frames}: a traversal needs at least one frame")
    if settings.fps <= 0:
        raise ConfigError(f"--fps {settings.fps}: frames per second must be positive")
    model = LightFieldModel(model_dir)
    chosen = list(settings.subjects) or model.subjects
    keyframes = [subject_index(model, s) for s in chosen]
    camera_path = list(settings.camera_path) if settings.camera_path else loop_path(model.grid)
    traversal_plan(model, keyframes, camera_path, 1)  # every position checked before any frame is rendered
    summary = write_video(traversal(model, keyframes, camera_path, settings.frames), out, settings.fps)
    return {
        "ok": True,
        "out": summary["path"],
        "format": summary["format"],
        "frames": summary["frames"],
        "fps": summary["fps"],
        "size": summary["size"],
        "model_dir": str(model.directory),
        "subjects": chosen,
        "camera_path": [list(p) for p in camera_path],
        "elapsed_s": round(time.perf_counter() - started, 3),
    }
