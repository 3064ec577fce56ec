"""`rig captures list|show`: browse the catalog of the data root."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from rigctl.options import DataOption, JsonOption, command_group, emit, parse_subject, run

app = command_group("Browse the captures in the data root.")


@app.command("list")
def captures_list(
    data: DataOption = None,
    subject: Annotated[
        str | None, typer.Option("--subject", "-s", help="Only this subject.", show_default=False, metavar="N")
    ] = None,
    limit: Annotated[
        int,
        typer.Option("--limit", help="At most this many, newest first (1..100000).", metavar="N", min=1, max=100_000),
    ] = 50,
    as_json: JsonOption = False,
) -> None:
    """List captures in the data root, newest first."""

    def body() -> None:
        from capture.store import CaptureStore
        from rig.config import default_data_root

        store = CaptureStore(data or default_data_root())
        rows = store.catalog.captures(parse_subject(subject), limit)
        if as_json:
            emit({"ok": True, "data_root": str(store.root), "captures": rows}, True)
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
            emit({"ok": not (verify and summary["problems"]), **summary}, True)
        else:
            for key, value in summary.items():
                if key == "views":
                    value = f"{len(value)} ({', '.join(value[:4])}{', ...' if len(value) > 4 else ''})"
                typer.echo(f"{key:12s} {value}")
        if verify and summary["problems"]:
            raise StorageError(f"{directory}: {len(summary['problems'])} file(s) fail verification")

    run(as_json, body)


@app.command("recover")
def captures_recover(
    capture: Annotated[str, typer.Argument(help="A capture id or a capture directory.", metavar="ID|DIR")],
    data: DataOption = None,
    force: Annotated[
        bool, typer.Option("--force", help="Recover even if the capture's writer still seems to be running.")
    ] = False,
    as_json: JsonOption = False,
) -> None:
    """Re-index a capture that was killed (kill -9, power loss): hash every whole frame, mark the framesets and views
    that are missing, rewrite its manifest and update the catalog. Complete only when truly complete."""

    def body() -> None:
        from capture.recovery import recover_capture
        from capture.store import CaptureStore
        from rig.config import default_data_root

        store = CaptureStore(data or default_data_root())
        try:
            report = recover_capture(store, capture, force=force)
        finally:
            store.close()
        partial = report.get("framesets_partial") or {}
        whole = len(report["framesets_whole"])
        text = (
            f"{report['capture_dir']}: {whole} of {report['framesets_planned']} framesets whole, "
            f"{len(partial)} partial, {len(report.get('framesets_missing') or [])} missing; status {report['status']}"
            f"{' (complete)' if report['complete'] else ''}"
        )
        emit({"ok": True, **report}, as_json, text)

    run(as_json, body)


catalog_app = command_group("The catalog (catalog.sqlite) of the data root.")


@catalog_app.command("rebuild")
def catalog_rebuild(data: DataOption = None, as_json: JsonOption = False) -> None:
    """Rebuild DATA/catalog.sqlite from the capture directories (a damaged catalog is moved aside first); says what
    it indexed and what it skipped and why. Run it with no capture or daemon using the data root."""

    def body() -> None:
        from capture.catalog import rebuild_catalog
        from capture.daemon.lock import RigLock
        from rig.config import default_data_root

        root = data or default_data_root()
        lock = RigLock(root, holder="rig catalog rebuild").acquire()  # no daemon or capture has the catalog open
        try:
            report = rebuild_catalog(root)
        finally:
            lock.release()
        skipped = report.get("skipped") or []
        lines = [
            f"catalog rebuilt: {report['catalog']} ({len(report.get('indexed') or [])} indexed, {len(skipped)} skipped)"
        ]
        if report.get("moved_aside"):
            lines.append(f"the damaged catalog was moved aside to {report['moved_aside']}")
        lines += [f"  skipped {entry}" for entry in skipped[:20]]
        emit({"ok": True, **report}, as_json, "\n".join(lines))

    run(as_json, body)


def register(root: typer.Typer) -> None:
    root.add_typer(app, name="captures")
    root.add_typer(catalog_app, name="catalog")
