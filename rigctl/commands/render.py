"""`rig render` and `rig render traversal`: virtual views of the light field morphable model from anywhere inside the
camera grid, and videos moving along the model's manifold between subjects while the camera moves (Figure 5)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from rig.errors import ConfigError, StorageError
from rigctl.options import JsonOption, emit, run

app = typer.Typer(
    help="Render a model's light field from a virtual camera anywhere inside the grid, or a traversal video.",
    no_args_is_help=True,
)


@app.command("view")
def render_view_command(
    model: Annotated[Path, typer.Option("--model", help="Model directory.", show_default=False)],
    out: Annotated[Path, typer.Option("--out", help="Output image (.png); a .mask.png is written beside it.")],
    row: Annotated[float, typer.Option("--row", help="Virtual camera row, 0..rows-1 (fractions between views).")],
    col: Annotated[float, typer.Option("--col", help="Virtual camera column, 0..cols-1.")],
    subject: Annotated[
        int | None, typer.Option("--subject", help="A subject of the model (default: the average).", show_default=False)
    ] = None,
    match_dir: Annotated[
        Path | None, typer.Option("--match", help="A `rig match` output directory to render.", show_default=False)
    ] = None,
    as_json: JsonOption = False,
) -> None:
    """One virtual view, interpolated through the model's correspondences (not a blend of the nearest views)."""

    def body() -> None:
        result = run_render(model, out, row, col, subject, match_dir)
        emit(result, as_json, f"rendered {out}")

    run(as_json, body)


@app.command("traversal")
def render_traversal_command(
    model: Annotated[Path, typer.Option("--model", help="Model directory.", show_default=False)],
    out: Annotated[Path, typer.Option("--out", help="Output .mp4, or a directory for numbered PNGs.")],
    subjects: Annotated[
        str | None,
        typer.Option("--subjects", help="Subjects to travel through, in order (default: all).", show_default=False),
    ] = None,
    frames: Annotated[int, typer.Option("--frames", help="Frames in the video.")] = 120,
    fps: Annotated[int, typer.Option("--fps", help="Frames per second.")] = 24,
    path: Annotated[
        str | None,
        typer.Option(
            "--path", help="Camera path 'ROW,COL;ROW,COL;...' (default: once around the grid).", show_default=False
        ),
    ] = None,
    as_json: JsonOption = False,
) -> None:
    """A traversal along the manifold between subjects while the virtual camera moves (the paper's Figure 5)."""

    def body() -> None:
        from pipeline.model_store import parse_subjects

        chosen = parse_subjects(subjects) if subjects else []
        result = run_traversal(model, out, chosen, frames, fps, path)
        emit(result, as_json, f"traversal: {out}")

    run(as_json, body)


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


def subject_index(model: Any, subject: int) -> int:
    """The prototype index of subject id `subject`; ConfigError listing the model's subjects otherwise."""
    subjects = model.subjects
    if subject not in subjects:
        raise ConfigError(
            f"subject {subject} is not in the model {model.directory} (its subjects: "
            f"{', '.join(str(s) for s in subjects)}); build a model with it or pick one of these"
        )
    return subjects.index(subject)


def read_match(model: Any, match_dir: Path) -> tuple[list[float], list[float], Any]:
    """(b, c, texture_at or None) of a match directory (match.json from `rig match`): when its inferred views are
    there at the model's size, their textures (details included) are used instead of sum b_i T_i."""
    from pipeline.render import texture_from_views

    path = Path(match_dir) / "match.json"
    try:
        document = json.loads(path.read_text())
    except FileNotFoundError:
        raise StorageError(f"{match_dir} is not a match directory: no match.json (make one with rig match)") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise StorageError(f"cannot read {path}: {exc}") from None
    b, c = document.get("b"), document.get("c")
    if not isinstance(b, list) or not isinstance(c, list):
        raise StorageError(f"{path} has no b and c weight lists")
    if len(b) != model.prototypes or len(c) != model.prototypes:
        raise ConfigError(
            f"{path} has {len(b)} weights, the model {model.directory} {model.prototypes} prototypes: the match was "
            "made against another model"
        )
    texture_at = texture_from_views(model, Path(match_dir) / "views", b, c)
    return [float(v) for v in b], [float(v) for v in c], texture_at


def _check_out(out: Path, suffixes: tuple[str, ...], what: str) -> Path:
    out = Path(out)
    if out.suffix.lower() not in suffixes:
        raise ConfigError(f"--out {out}: {what} must end in {', '.join(suffixes)}")
    if out.exists():
        raise StorageError(f"--out {out} already exists; renders are never overwritten")
    return out


def run_render(
    model_dir: Path,
    out: Path,
    row: float,
    col: float,
    subject: int | None = None,
    match_dir: Path | None = None,
) -> dict[str, Any]:
    """Render the virtual view at grid position (row, col) of prototype `subject` (a subject id of the model), of a
    match (`match_dir`), or of the average head (neither), to the image `out` (+ `<stem>.mask.png`). Returns the
    JSON summary."""
    import cv2
    import numpy as np

    from pipeline.model import LightFieldModel
    from pipeline.render import cell_weights, render_view, to_uint8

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


def run_traversal(
    model_dir: Path,
    out: Path,
    subjects: list[int],
    frames: int,
    fps: int,
    path: str | None = None,
) -> dict[str, Any]:
    """Render a traversal along the manifold through the prototypes of `subjects` (subject ids, in order; empty =
    all the model's) while the camera moves along `path` ('ROW,COL;ROW,COL;...', default once around the grid),
    `frames` frames at `fps`, to `out` (.mp4, or a folder for numbered PNGs). Returns the JSON summary."""
    from pipeline.model import LightFieldModel
    from pipeline.render import traversal, traversal_plan, write_video

    started = time.perf_counter()
    out = Path(out)
    if out.suffix:
        _check_out(out, (".mp4",), "a traversal video")
    if frames < 1:
        raise ConfigError(f"--frames {frames}: a traversal needs at least one frame")
    if fps <= 0:
        raise ConfigError(f"--fps {fps}: frames per second must be positive")
    model = LightFieldModel(model_dir)
    chosen = list(subjects) or model.subjects
    keyframes = [subject_index(model, s) for s in chosen]
    camera_path = parse_camera_path(path) if path else loop_path(model.grid)
    traversal_plan(model, keyframes, camera_path, 1)  # every position checked before any frame is rendered
    summary = write_video(traversal(model, keyframes, camera_path, frames), out, fps)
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


def register(root: typer.Typer) -> None:
    root.add_typer(app, name="render")
