"""`rig captures list|show`: browse the catalog of the data root."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from rigctl.options import DataOption, JsonOption, emit, parse_subject, run

app = typer.Typer(help="Browse the captures in the data root.", no_args_is_help=True)


@app.command("list")
def captures_list(
    data: DataOption = None,
    subject: Annotated[
        str | None, typer.Option("--subject", "-s", help="Only this subject.", show_default=False, metavar="N")
    ] = None,
    limit: Annotated[int, typer.Option("--limit", help="At most this many, newest first.", metavar="N")] = 50,
    as_json: JsonOption = False,
) -> None:
    """List captures in the data root, newest first."""

    def body() -> None:
        from capture.store import CaptureStore
        from rig.config import default_data_root

        store = CaptureStore(data or default_data_root())
        rows = store.catalog.captures(parse_subject(subject), limit)
        if as_json:
            emit({"data_root": str(store.root), "captures": rows}, True)
            return
        if not rows:
            typer.echo(f"no captures in {store.root}")
        for row in rows:
            if row["subject"] is not None:
                who = f"{row['subject']:>5d}"
            else:  # no subject: a background plate of the empty rig, or a calibration board capture
                who = "   bg" if row["kind"] == "background" else "calib"
            typer.echo(
                f"{row['capture_id']}  {who}  {row['kind']:10s} {row['status']:11s} "
                f"{row['framesets']:>3d} x {row['views'] // max(row['framesets'], 1):>2d} views  {row['path']}"
            )

    run(as_json, body)


@app.command("show")
def captures_show(
    capture: Annotated[str, typer.Argument(help="A capture id or a capture directory.", metavar="ID|DIR")],
    data: DataOption = None,
    verify: Annotated[bool, typer.Option("--verify", help="Re-hash every file against the manifest.")] = False,
    as_json: JsonOption = False,
) -> None:
    """Show one capture's manifest summary (and check its files with --verify)."""

    def body() -> None:
        from capture.inspect import describe_capture
        from capture.store import CaptureStore
        from rig.config import default_data_root
        from rig.errors import StorageError

        directory = Path(capture)
        if not (directory / "manifest.json").is_file():
            directory = CaptureStore(data or default_data_root()).find(capture)
        summary = describe_capture(directory, verify)
        if as_json:
            emit(summary, True)
        else:
            for key, value in summary.items():
                if key == "views":
                    value = f"{len(value)} ({', '.join(value[:4])}{', ...' if len(value) > 4 else ''})"
                typer.echo(f"{key:12s} {value}")
        if verify and summary["problems"]:
            raise StorageError(f"{directory}: {len(summary['problems'])} file(s) fail verification")

    run(as_json, body)


def register(root: typer.Typer) -> None:
    root.add_typer(app, name="captures")
