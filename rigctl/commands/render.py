"""`rig render` and `rig render traversal`: virtual views of the light field morphable model from anywhere inside the
camera grid, and videos moving along the model's manifold between subjects while the camera moves (Figure 5)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from rigctl.options import JsonOption, check_video, command_group, emit, named, run

app = command_group(
    "Render a model's light field from a virtual camera anywhere inside the grid, or a traversal video."
)


@app.command("view")
def render_view_command(
    model: Annotated[Path, typer.Option("--model", metavar="DIR", help="Model directory.", show_default=False)],
    out: Annotated[
        Path, typer.Option("--out", metavar="PATH", help="Output image (.png); a .mask.png is written beside it.")
    ],
    row: Annotated[
        float, typer.Option("--row", metavar="ROW", help="Virtual camera row, 0..rows-1 (fractions between views).")
    ],
    col: Annotated[float, typer.Option("--col", metavar="COL", help="Virtual camera column, 0..cols-1.")],
    subject: Annotated[
        int | None,
        typer.Option(
            "--subject", metavar="N", help="A subject of the model (default: the average).", show_default=False
        ),
    ] = None,
    match_dir: Annotated[
        Path | None,
        typer.Option("--match", metavar="DIR", help="A `rig match` output directory to render.", show_default=False),
    ] = None,
    as_json: JsonOption = False,
) -> None:
    """One virtual view, interpolated through the model's correspondences (not a blend of the nearest views)."""

    def body() -> None:
        from pipeline.render_output import write_rendered_view

        result = write_rendered_view(named(model), out, row, col, subject=subject, match_dir=match_dir)
        emit(result, as_json, f"rendered {out}")

    run(as_json, body)


@app.command("traversal")
def render_traversal_command(
    model: Annotated[Path, typer.Option("--model", metavar="DIR", help="Model directory.", show_default=False)],
    out: Annotated[Path, typer.Option("--out", metavar="PATH", help="Output .mp4, or a directory for numbered PNGs.")],
    subjects: Annotated[
        str | None,
        typer.Option(
            "--subjects",
            metavar="SPEC",
            help="Subjects to travel through, in order (default: all).",
            show_default=False,
        ),
    ] = None,
    frames: Annotated[int, typer.Option("--frames", metavar="N", help="Frames in the video.")] = 120,
    fps: Annotated[int, typer.Option("--fps", metavar="N", help="Frames per second.")] = 24,
    path: Annotated[
        str | None,
        typer.Option(
            "--path",
            metavar="ROW,COL;...",
            help="Camera path 'ROW,COL;ROW,COL;...' (default: once around the grid).",
            show_default=False,
        ),
    ] = None,
    as_json: JsonOption = False,
) -> None:
    """A traversal along the manifold between subjects while the virtual camera moves (the paper's Figure 5)."""

    def body() -> None:
        from pipeline.render_output import TraversalSettings, parse_camera_path, write_traversal
        from rig.values import parse_subjects

        check_video(frames, fps)
        chosen = tuple(parse_subjects(subjects)) if subjects else ()
        camera_path = parse_camera_path(path) if path else None
        result = write_traversal(named(model), out, TraversalSettings(chosen, frames, fps, camera_path))
        emit(result, as_json, f"traversal: {out}")

    run(as_json, body)


def register(root: typer.Typer) -> None:
    root.add_typer(app, name="render")
