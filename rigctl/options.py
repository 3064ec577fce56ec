"""What every command shares: the options declared once, the JSON output and the one-line error handling.

Every command takes `--json` and then prints one JSON object as its last line of standard output; progress and
messages go to standard error. Errors print without a traceback and exit non-zero (1; 130 when interrupted).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer
from typer.core import TyperArgument


def _argument_type_in_help(self: TyperArgument, ctx: object) -> str | None:
    """An argument with a metavar shows only that (typer 0.29 appends the bare type, `ID|DIR <str>`, even then)."""
    return None if self.metavar is not None else self.display_type(ctx)


TyperArgument.display_type_rich = _argument_type_in_help  # tests/cli/test_help.py checks every command's help

DataOption = Annotated[
    Path | None,
    typer.Option("--data", help="Data root (default: $RIG_DATA, else ./rig-data).", show_default=False, metavar="DIR"),
]
RigOption = Annotated[
    Path | None,
    typer.Option(
        "--rig",
        help="Rig config (default: $RIG_CONFIG, else ./rig.toml, else the built-in simulated 6x8 rig).",
        show_default=False,
        metavar="FILE",
    ),
]
JsonOption = Annotated[bool, typer.Option("--json", help="Print one JSON object as the last line of output.")]
SeedOption = Annotated[
    int | None, typer.Option("--seed", help="Sim backend only: override sim.seed.", show_default=False, metavar="N")
]
WorkersOption = Annotated[
    int | None,
    typer.Option("--workers", help="Local worker processes (default: one per core).", show_default=False, metavar="N"),
]
SchedulerOption = Annotated[
    str | None,
    typer.Option(
        "--scheduler", help="dask.distributed scheduler address, tcp://host:port.", show_default=False, metavar="URL"
    ),
]


def command_group(help_text: str) -> typer.Typer:
    """A group of commands (`rig captures ...`), formatted like the root: plain help, where an option shows its
    value's kind (N, PATH, DIR, ...) and a flag shows none."""
    return typer.Typer(help=help_text, no_args_is_help=True, rich_markup_mode=None, pretty_exceptions_enable=False)


def emit(payload: dict[str, Any], as_json: bool, text: str | None = None) -> None:
    """Print the command's result: `payload` as one JSON line with --json, else `text` (when given)."""
    if as_json:
        typer.echo(json.dumps(payload, default=str))
    elif text is not None:
        typer.echo(text)


def run(as_json: bool, body: Callable[[], None]) -> None:
    """Run a command body, turning the project's errors into a one-line message and an exit code."""
    from rig.errors import CaptureAborted, RigError

    try:
        body()
    except CaptureAborted as exc:
        fail(as_json, exc, 130)
    except KeyboardInterrupt as exc:  # Ctrl-C; SIGTERM too (rigctl.main turns it into one, with the signal's name)
        fail(as_json, CaptureAborted(f"interrupted ({exc.args[0]})" if exc.args else "interrupted"), 130)
    except RigError as exc:
        fail(as_json, exc, 1)
    except OSError as exc:  # a path the user gave that the system refuses (too long, not a directory, ...)
        from rig.errors import StorageError

        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        fail(as_json, StorageError(f"{exc.strerror or exc}{where}"), 1)


def fail(as_json: bool, exc: BaseException, code: int) -> None:
    """Print `exc` as one line on stderr (and as the JSON result with --json) and exit with `code`."""
    typer.echo(f"error: {exc}", err=True)
    if as_json:
        payload: dict[str, Any] = {"ok": False, "error": str(exc), "error_type": type(exc).__name__}
        if getattr(exc, "capture_dir", None) is not None:
            payload["capture_dir"] = str(exc.capture_dir)
        if getattr(exc, "failures", None):
            payload["failed_views"] = sorted(exc.failures)
        typer.echo(json.dumps(payload))
    raise typer.Exit(code)


def parse_subject(text: str | None) -> int | None:
    """A subject number (rig.values.check_subject: 1..9999), or None when not given."""
    from rig.values import check_subject

    return None if text is None else check_subject(text)


MAX_VIDEO_FRAMES = 100_000  # over an hour at 24 fps
MAX_FPS = 1000


def check_video(frames: int, fps: float) -> None:
    """ConfigError unless 1 <= frames <= MAX_VIDEO_FRAMES and 0 < fps <= MAX_FPS (checked before any frame)."""
    from rig.errors import ConfigError

    if not 1 <= frames <= MAX_VIDEO_FRAMES:
        raise ConfigError(f"--frames {frames}: a video has 1..{MAX_VIDEO_FRAMES} frames")
    if not 1 <= fps <= MAX_FPS:
        raise ConfigError(f"--fps {fps}: frames per second are 1..{MAX_FPS}")


def named(path: Path) -> Path:
    """`path`, made absolute when it has no name of its own ("" and "." are the working directory), so that messages
    and sibling paths (<name>.partial) have one."""
    return path.resolve() if not path.name else path
