"""The `rig` command: the root typer app, with each command group registered by its module under `rigctl.commands`.

Heavy modules load inside the commands, so `rig --help` stays fast. See `rigctl.options` for the output contract.
"""

from __future__ import annotations

import importlib.abc
import signal
import sys
import threading
from pathlib import Path
from typing import Any

import typer

from rigctl.commands import (
    calibrate,
    capture,
    captures,
    daemon,
    doctor,
    export,
    model,
    morph,
    probe,
    render,
    sim_photo,
    turntable,
)

app = typer.Typer(
    name="rig",
    help="Light-field capture rig: capture subjects on the 6x8 camera array (or the built-in simulated rig), "
    "browse the capture store, probe devices, calibrate, export captures to COLMAP and nerfstudio, build light field "
    "morphable models, match an image to one and render virtual views.",
    no_args_is_help=True,
    add_completion=True,  # rig --install-completion / --show-completion (bash, zsh, fish, PowerShell)
    rich_markup_mode=None,  # plain help: an option shows its value's kind (N, PATH, DIR, ...), a flag none
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        from importlib.metadata import PackageNotFoundError, version

        try:
            number = version("lightfield-rig")
        except PackageNotFoundError:  # run from a source tree that is not installed
            number = "unknown (not installed)"
        typer.echo(f"rig (lightfield-rig) {number}")
        raise typer.Exit()


@app.callback()
def root(
    show_version: bool = typer.Option(
        False, "--version", help="Print the version and exit.", callback=_version, is_eager=True
    ),
    verbose: int = typer.Option(
        0, "--verbose", "-v", count=True, help="Log more on stderr: -v the steps (INFO), -vv everything (DEBUG)."
    ),
    log_file: Path | None = typer.Option(
        None, "--log-file", help="Also write the log to FILE (appended; DEBUG with -vv).", metavar="FILE"
    ),
) -> None:
    """Light-field capture rig: capture subjects on the 6x8 camera array (or the built-in simulated rig), browse the
    capture store, probe devices, calibrate, export captures to COLMAP and nerfstudio, build light field morphable
    models, match an image to one and render virtual views."""
    if verbose or log_file is not None:
        from rigctl.display import configure_logging
        from rigctl.options import run

        run(False, lambda: configure_logging(verbose, log_file))


for module in (capture, probe, captures, calibrate, export, model, render, morph, daemon, turntable, doctor, sim_photo):
    module.register(app)


def _terminate(signum: int, frame: object) -> None:
    raise KeyboardInterrupt("SIGTERM")


class _KeepSignalHandlers(importlib.abc.MetaPathFinder):
    """pycolmap, when imported, installs glog's failure handler for SIGTERM (a C stack dump, then death) over ours;
    once such a module has loaded, the handlers Python has on record are installed again (main thread only)."""

    OVERRIDERS = frozenset({"pycolmap"})

    def find_spec(self, name: str, path: Any = None, target: Any = None) -> Any:
        if name not in self.OVERRIDERS:
            return None
        for finder in sys.meta_path:
            if finder is self or not hasattr(finder, "find_spec"):
                continue
            spec = finder.find_spec(name, path, target)
            if spec is not None and spec.loader is not None and hasattr(spec.loader, "exec_module"):
                spec.loader.exec_module = _rearmed(spec.loader.exec_module)
                return spec
        return None


def _rearmed(load: Any) -> Any:
    """`load` (a loader's exec_module), then Python's SIGTERM handler installed again."""

    def exec_module(module: Any) -> None:
        try:
            load(module)
        finally:
            if threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGTERM, signal.getsignal(signal.SIGTERM))

    return exec_module


def main() -> None:
    """Console-script entry point. SIGTERM stops a command as Ctrl-C does: workers are stopped, what was written is
    kept or cleaned up as for an interrupt, one line says so, and the exit status is 130 for both."""
    signal.signal(signal.SIGTERM, _terminate)
    sys.meta_path.insert(0, _KeepSignalHandlers())
    try:
        app()
    except KeyboardInterrupt as exc:
        typer.echo(f"error: interrupted ({exc.args[0]})" if exc.args else "error: interrupted", err=True)
        sys.exit(130)
