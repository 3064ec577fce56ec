"""The `rig` command: the root typer app, with each command group registered by its module under `rigctl.commands`.

Heavy modules load inside the commands, so `rig --help` stays fast. See `rigctl.options` for the output contract.
"""

from __future__ import annotations

import sys

import typer

from rigctl.commands import calibrate, capture, captures, daemon, export, model, morph, probe, render, turntable

app = typer.Typer(
    name="rig",
    help="Light-field capture rig: capture subjects on the 6x8 camera array (or the built-in simulated rig), "
    "browse the capture store, probe devices, calibrate, export captures to COLMAP and nerfstudio, build light field "
    "morphable models, match an image to one and render virtual views.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
for module in (capture, probe, captures, calibrate, export, model, render, morph, daemon, turntable):
    module.register(app)


def main() -> None:
    """Console-script entry point."""
    try:
        app()
    except KeyboardInterrupt:
        typer.echo("error: interrupted", err=True)
        sys.exit(130)
