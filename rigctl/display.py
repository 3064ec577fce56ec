"""What the terminal shows while a command works: capture progress (a rich bar on a terminal, plain lines
otherwise) and the guided calibration capture's coverage view. Everything goes to standard error."""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from capture.runner import CaptureEvent


class ProgressDisplay:
    """A rich progress bar on a terminal; plain lines (start, moves, retries, framesets) otherwise. Always stderr."""

    def __init__(self, total: int):
        self.total = total
        self.interactive = sys.stderr.isatty()
        self._progress: Any = None
        self._task: Any = None

    def __enter__(self) -> ProgressDisplay:
        if self.interactive:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._progress = Progress(
                TextColumn("{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                console=Console(stderr=True),
                transient=False,
            )
            self._progress.start()
            self._task = self._progress.add_task("capturing", total=self.total)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._progress is not None:
            self._progress.stop()

    def on_event(self, event: CaptureEvent) -> None:
        if self._progress is not None:
            if event.kind == "frame":
                self._progress.update(self._task, completed=event.frames_done)
            elif event.kind in ("move", "retry", "start"):
                self._progress.console.print(event.message)
                if event.kind == "move":
                    self._progress.update(self._task, description=event.message)
            return
        if event.kind in ("start", "move", "retry", "frameset", "done"):
            print(f"[{event.frames_done}/{event.frames_total}] {event.message}", file=sys.stderr, flush=True)


class CoverageView:
    """The coverage display: redrawn in place (rich Live) on a terminal, printed after each frameset otherwise."""

    def __init__(self, console: Any):
        self.console = console
        self.live: Any = None

    def show(self, renderable: Any) -> None:
        if not self.console.is_terminal:
            self.console.print(renderable)
            return
        if self.live is None:
            from rich.live import Live

            self.live = Live(renderable, console=self.console, auto_refresh=False)
            self.live.start()
        self.live.update(renderable, refresh=True)

    def close(self) -> None:
        if self.live is not None:
            self.live.stop()


def stderr_console() -> Any:
    from rich.console import Console

    return Console(stderr=True)


def coverage_table(coverage: Any, index: int, seen: int) -> Any:
    """A rich renderable of the coverage after frameset `index`: the cameras in their grid, each with its views, its
    4x3 map of the image (calibrate.coverage.Coverage.cell_map) and largest tilt; then the tilts seen and what the
    cameras that are not done still need."""
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    from rig.types import CameraId

    pending = coverage.needs()
    positions = {view: CameraId.parse(view) for view in coverage.cameras}
    grid = Table(show_header=False, show_lines=True, padding=(0, 1))
    for _ in range(max(p.col for p in positions.values()) + 1):
        grid.add_column(no_wrap=True)
    cells: dict[tuple[int, int], Text] = {}
    styles = {"█": "green", "▒": "yellow", "·": "red"}
    for view, camera in coverage.cameras.items():
        text = Text(f"{view} {camera.views}v\n", style="bold" if view in pending else "bold green")
        for line in coverage.cell_map(view):
            text.append_text(Text.assemble(*((mark, styles[mark]) for mark in line), "\n"))
        text.append(f"tilt ≤{max((t[0] for t in camera.tilts if t), default=0.0):.0f}°")
        cells[(positions[view].row, positions[view].col)] = text
    for r in range(max(p.row for p in positions.values()) + 1):
        grid.add_row(*(cells.get((r, c), Text("")) for c in range(len(grid.columns))))
    histogram = ", ".join(f"{name}: {n}" for name, n in coverage.tilt_histogram().items())
    lines = [
        Text(f"frameset {index} kept: the board in {seen} of {len(coverage.cameras)} cameras", style="bold"),
        Text(f"tilts seen (all views): {histogram}"),
    ]
    if not pending:
        lines.append(Text("every camera meets the coverage targets", style="bold green"))
    else:
        lines.append(Text(f"{len(pending)} camera(s) still need the board:", style="yellow"))
        lines += [Text(f"  {view}: " + "; ".join(hints)) for view, hints in list(pending.items())[:12]]
        if len(pending) > 12:
            lines.append(Text(f"  ... and {len(pending) - 12} more"))
    return Group(grid, *lines)


class GuidedConsole:
    """The guided calibration capture's display (calibrate.guided.GuidedDisplay) on a rich Console."""

    def __init__(self, console: Any = None):
        self.console = console or stderr_console()
        self.view = CoverageView(self.console)

    def message(self, text: str) -> None:
        self.console.print(text)

    def coverage(self, coverage: Any, index: int, seen: int) -> None:
        self.view.show(coverage_table(coverage, index, seen))

    def close(self) -> None:
        self.view.close()


def phase_progress(quiet: bool = False, stream: Any = None) -> Any:
    """A progress callback (phase, done, total) for long work, on stderr (also with --json: stdout keeps the one
    JSON line). On a terminal one line per phase is redrawn in place (at most every 0.5 s); otherwise (a log, a pipe)
    each phase prints whole lines: when it starts, at most every 5 s, and when it ends. `quiet`: print nothing."""
    import time

    last: dict[str, Any] = {"phase": None, "shown": 0.0, "open": False}

    def report(phase: str, done: int, total: int) -> None:
        if quiet:
            return
        out = stream or sys.stderr
        interactive = out.isatty()
        now = time.monotonic()
        final = done >= total
        changed = phase != last["phase"]
        if not changed and not final and now - last["shown"] < (0.5 if interactive else 5.0):
            return
        if interactive:
            if changed and last["open"]:
                print(file=out)
            print(f"\r{phase}: {done}/{total}", end="\n" if final else "", file=out, flush=True)
            last["open"] = not final
        else:
            print(f"{phase}: {done}/{total}", file=out, flush=True)
        last.update(phase=phase, shown=now)

    return report


def configure_logging(verbose: int, log_file: Any = None) -> None:
    """The log on stderr at WARNING, INFO (-v) or DEBUG (-vv), and appended to `log_file` when given (at INFO, or
    DEBUG with -vv). The daemon's own INFO log goes to the same handlers."""
    import logging

    from rig.errors import ConfigError

    level = logging.DEBUG if verbose >= 2 else logging.INFO if verbose == 1 else logging.WARNING
    handlers: list[logging.Handler] = [logging.StreamHandler(sys.stderr)]
    handlers[0].setLevel(level)
    if log_file is not None:
        try:
            file_handler = logging.FileHandler(log_file, encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"--log-file {log_file}: cannot write it ({exc.strerror})") from None
        file_handler.setLevel(logging.DEBUG if verbose >= 2 else logging.INFO)
        handlers.append(file_handler)
    logging.basicConfig(
        level=min(h.level for h in handlers),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        handlers=handlers,
        force=True,
    )
