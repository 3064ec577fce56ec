"""`rig calibrate board`: a printable calibration board at 1:1 scale (PDF, SVG or PNG) with its spec file beside it
(and Kalibr's target.yaml for an AprilGrid), from a spec file (--target FILE) or the defaults (--kind)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from rigctl.options import JsonOption, emit, run

KINDS = ("charuco", "aprilgrid")


def board_command(
    out: Annotated[
        Path,
        typer.Option(
            "--out", metavar="FILE", help="The board to write: FILE.pdf, FILE.svg or FILE.png (spec files beside it)."
        ),
    ],
    target: Annotated[
        Path | None,
        typer.Option(
            "--target",
            metavar="FILE",
            help="Board spec (our JSON/TOML, or Kalibr's AprilGrid target.yaml); default: --kind's default board.",
        ),
    ] = None,
    kind: Annotated[
        str,
        typer.Option(
            "--kind",
            metavar="charuco|aprilgrid",
            help="Without --target: the sim's ChArUco board (9x6, 35 mm) or a 6x4 AprilGrid of 40 mm tags.",
        ),
    ] = "charuco",
    dpi: Annotated[float, typer.Option("--dpi", metavar="DPI", help="PNG only: pixels per inch (50..1200).")] = 300,
    force: Annotated[bool, typer.Option("--force", help="Overwrite the board and spec files if they exist.")] = False,
    as_json: JsonOption = False,
) -> None:
    """Write a printable board at 1:1 scale, with its spec file beside it (FILE.json, for --board FILE; for an
    AprilGrid also FILE.yaml, Kalibr's target.yaml). Print at 100 % (no fit to page) and check the printed size."""

    def body() -> None:
        result = write_printable_board(out, target, kind, dpi, force)
        emit(result, as_json, f"board: {result['board']} ({result['page_mm'][0]:g} x {result['page_mm'][1]:g} mm)")

    run(as_json, body)


def write_printable_board(
    out: Path, target: Path | None = None, kind: str = "charuco", dpi: float = 300, force: bool = False
) -> dict[str, Any]:
    """Write the board `out` (.pdf, .svg or .png) and its spec files beside it; their paths and the page size."""
    from calibrate.targets import board_file_bytes, page_size_m, spec_files, spec_text
    from rig.atomic import write_atomic
    from rig.boards import CALIBRATION_BOARD, AprilGridSpec, BoardSpec, load_board
    from rig.errors import ConfigError

    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in (".pdf", ".svg", ".png"):
        raise ConfigError(f"--out {out}: name a .pdf, .svg or .png file (the board's format is taken from it)")
    if kind not in KINDS:
        raise ConfigError(f"--kind {kind!r}: choose charuco or aprilgrid")
    if not 50 <= dpi <= 1200:
        raise ConfigError(f"--dpi {dpi:g}: give 50..1200 pixels per inch")
    if target is not None:
        spec = load_board(target)
    else:
        spec = AprilGridSpec() if kind == "aprilgrid" else BoardSpec(**CALIBRATION_BOARD)
    files = spec_files(spec, out)
    paths = [out, *(path for path, _ in files.values())]
    if not force:
        existing = [str(path) for path in paths if path.exists()]
        if existing:
            raise ConfigError(f"{', '.join(existing)} exist{'s' if len(existing) == 1 else ''}; use --force to replace")
    if target is not None and Path(target).resolve() in {path.resolve() for path in paths}:
        raise ConfigError(f"--target {target} is one of the files this would write; choose another --out")
    if not out.parent.is_dir():
        raise ConfigError(f"--out {out}: directory {out.parent} does not exist")
    write_atomic(out, board_file_bytes(spec, suffix, dpi))
    for path, text in files.values():
        write_atomic(path, text.encode("utf-8"))
    width_m, height_m = page_size_m(spec)
    return {
        "ok": True,
        "board": str(out),
        "spec": {name: str(path) for name, (path, _) in files.items()},
        "type": spec.to_json()["type"],
        "page_mm": [round(width_m * 1000, 4), round(height_m * 1000, 4)],
        "description": spec_text(spec),
    }


def register(calibrate_app: typer.Typer) -> None:
    """Add `board` to the `rig calibrate` group."""
    calibrate_app.command("board")(board_command)
