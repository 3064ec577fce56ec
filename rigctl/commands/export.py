"""`rig export colmap|nerfstudio`: a calibrated capture for other tools."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from rigctl.options import JsonOption, emit, run


def export(
    format_name: Annotated[str, typer.Argument(metavar="FORMAT", help="colmap or nerfstudio.")],
    capture: Annotated[Path, typer.Argument(metavar="DIR", help="A capture directory.")],
    out: Annotated[
        Path, typer.Option("--out", metavar="DIR", help="Output directory (new or empty).", show_default=False)
    ],
    calibration: Annotated[
        Path | None,
        typer.Option(
            "--calibration",
            metavar="FILE",
            help="calibration.json (default: the capture's sim ground truth, if it has one).",
            show_default=False,
        ),
    ] = None,
    allow_incomplete: Annotated[
        bool, typer.Option("--allow-incomplete", help="Export a capture whose manifest says complete: false.")
    ] = False,
    undistort: Annotated[
        bool,
        typer.Option(
            "--undistort", help="COLMAP: write undistorted images and PINHOLE cameras (for nerfstudio's COLMAP reader)."
        ),
    ] = False,
    new_camera: Annotated[
        str,
        typer.Option(
            "--new-camera",
            help="With --undistort: keep (the same K; black where the lens saw nothing) or alpha0 (every pixel valid).",
            metavar="keep|alpha0",
        ),
    ] = "keep",
    as_json: JsonOption = False,
) -> None:
    """Export a calibrated capture as a COLMAP text model (cameras, images, rigs, frames; --undistort for PINHOLE)
    or a nerfstudio transforms.json (masks, depth and a point cloud where the capture has them; +Z up), with the
    images copied beside it."""

    def body() -> None:
        from capture.export import export_capture

        summary = export_capture(format_name, capture, out, calibration, allow_incomplete, undistort, new_camera)
        emit({"ok": True, **summary}, as_json, f"exported {format_name} to {out}")

    run(as_json, body)


def register(app: typer.Typer) -> None:
    app.command("export")(export)
