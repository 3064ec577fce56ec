"""The operator's side of a guided calibration job in the daemon: the commands that the HTTP API's take and stop
give (POST /api/jobs/{id}/take, /stop) where the terminal's guided capture reads Enter and q, and what the
operator is shown (the messages, the live state: suggestion, coverage and sigma progress, framesets).

`GuidedControl` is what the composition root hands calibrate.guided's loop as its commands (GuidedCommands), its
display (GuidedDisplay) and its `on_state`; this module knows nothing of calibrate (the capture layer may not
import it): the coverage the display is given is not read here, the loop's state arrives as JSON.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Callable
from typing import Any

from rig.errors import CaptureAborted, JobConflict

MAX_PENDING_TAKES = 8  # takes queued while a frameset is being taken (a double click takes two; more is a mistake)
KEEP_MESSAGES = 12
TAKE, STOP = "", "q"  # the lines the terminal's loop reads for Enter and q


class GuidedControl:
    """Commands and display of one running guided job. Thread-safe: the HTTP threads call `take` / `stop`, the
    job's worker thread waits in `next_command`; `abandon(reason)` (cancel, e-stop, shutdown) ends that wait with
    CaptureAborted. `on_change(state)` is called (on the worker thread) with `state()` whenever it changes."""

    def __init__(self, on_change: Callable[[dict[str, Any]], None] | None = None):
        self.on_change = on_change
        self._lock = threading.Condition(threading.Lock())
        self._publishing = threading.Lock()  # a state is computed and handed on in turn: the last one is the latest
        self._takes = 0  # takes asked for and not yet handed to the loop
        self._stop: str | None = None  # who asked to stop
        self._abandoned: str | None = None
        self._waiting = False
        self._loop_state: dict[str, Any] = {}
        self._messages: deque[str] = deque(maxlen=KEEP_MESSAGES)

    # --- the HTTP side ----------------------------------------------------------------------------------------------
    def take(self) -> int:
        """Ask for the next frameset (the terminal's Enter); returns the takes waiting. JobConflict once the job is
        stopping or when MAX_PENDING_TAKES are already waiting."""
        with self._lock:
            if self._stop is not None or self._abandoned is not None:
                raise JobConflict("this guided job is finishing: it takes no more framesets")
            if self._takes >= MAX_PENDING_TAKES:
                raise JobConflict(
                    f"{self._takes} takes are already waiting for the frameset in progress; wait for them "
                    "(the job's progress.guided.takes_pending)"
                )
            self._takes += 1
            self._lock.notify_all()
            pending = self._takes
        self._changed()
        return pending

    def stop(self, who: str = "the operator") -> None:
        """Finish after the frameset in progress (the terminal's q): takes still waiting are dropped; the capture
        ends complete with what it has (its manifest's guided.ended says `operator`)."""
        with self._lock:
            if self._abandoned is not None:
                raise JobConflict(f"this guided job is being abandoned ({self._abandoned})")
            self._stop = self._stop or who
            self._takes = 0
            self._lock.notify_all()
        self._changed()

    def abandon(self, reason: str) -> None:
        """End the wait for a command with CaptureAborted(reason): the capture is left incomplete (cancel, e-stop,
        daemon shutdown; the runner is aborted beside it)."""
        with self._lock:
            self._abandoned = self._abandoned or reason
            self._lock.notify_all()

    # --- the loop's side (calibrate.guided's GuidedCommands, GuidedDisplay and on_state) -----------------------------
    def next_command(self, timeout_s: float | None) -> str | None:
        """ "" for a take, "q" for a stop; with `timeout_s` (interval mode) "" when nothing came within it."""
        with self._lock:
            self._waiting = True
        self._changed()
        try:
            with self._lock:
                arrived = self._lock.wait_for(
                    lambda: self._abandoned is not None or self._stop is not None or self._takes > 0, timeout_s
                )
                if self._abandoned is not None:
                    raise CaptureAborted(self._abandoned)
                if self._stop is not None:
                    return STOP
                if arrived:
                    self._takes -= 1
                return TAKE
        finally:
            with self._lock:
                self._waiting = False
            self._changed()

    def message(self, text: str) -> None:
        with self._lock:
            self._messages.append(_plain(text))
        self._changed()

    def coverage(self, coverage: Any, index: int, seen: int) -> None:
        """The loop's coverage display: the same figures reach `state()` through `update`."""

    def close(self) -> None:
        """The display's end (nothing to release)."""

    def update(self, state: dict[str, Any]) -> None:
        """The loop's live state (calibrate.guided.GuidedPlan.state(), JSON)."""
        with self._lock:
            self._loop_state = _json_safe(state)
        self._changed()

    # --- what the job's status shows -------------------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        """The loop's state plus `waiting` (the loop waits for a take), `takes_pending`, `stopping` and the latest
        `messages` (oldest first, the words the terminal shows)."""
        with self._lock:
            return {
                **self._loop_state,
                "waiting": self._waiting and self._stop is None and self._abandoned is None,
                "takes_pending": self._takes,
                "stopping": self._stop is not None,
                "messages": list(self._messages),
            }

    def _changed(self) -> None:
        if self.on_change is not None:
            with self._publishing:
                self.on_change(self.state())


def _plain(text: str) -> str:
    """A display message without the terminal's rich markup ([red]...[/red])."""
    import re

    return re.sub(r"\[/?(red|yellow|green|bold|dim)\]", "", text)


def _json_safe(value: Any) -> Any:
    """`value` with every non-finite float as None (JSON has no Infinity; the page parses strict JSON)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value
