"""The guided calibration capture (hardware; the sim with --guided; the daemon's `guided` jobs): the operator holds
the board in front of the cameras, a frameset is taken on each of their commands (or every few seconds), the board
is detected in every camera, the framesets that show it are kept, and each camera's coverage is shown until every
camera meets the coverage targets or the operator finishes. It is an OperatorPlan run by the capture `Runner`, so
the triggering, retries, storage, abort and ground truth are every capture's.

`guided_plan` builds the plan (the loop) for any front end: the terminal's `guided_capture` runs it with its own
Runner, reading commands from stdin; the daemon runs it with its Runner, its commands coming over HTTP. Both see
the same live state (`GuidedPlan.state()`, also passed to `on_state` after every frameset).
"""

from __future__ import annotations

import math
import queue
import sys
import threading
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol

import cv2
import numpy as np

from calibrate.coverage import Coverage, CoverageTargets
from calibrate.detect import BoardDetection, detect_board
from calibrate.planning import Candidate, LivePlan, describe_pose
from capture.plans import Acquire, Kept, OperatorPlan
from capture.runner import CaptureEvent, CaptureResult, Runner
from capture.store import CaptureStore
from rig.boards import BoardSpec
from rig.errors import CaptureAborted
from rig.protocols import RigDevices
from rig.types import Frame

DEFAULT_FOV_DEG = 60.0  # nominal lens for the live tilt estimate when the rig config does not say (hardware)
MAX_FRAMESETS = 400
EOF_MARK = object()
TERMINAL_CONTROLS = "Enter takes a frameset, q then Enter finishes, Ctrl-C abandons"
QUIT_WORDS = ("q", "quit", "done")


class GuidedDisplay(Protocol):
    """What the operator sees: messages, and the coverage after each kept frameset."""

    def message(self, text: str) -> None: ...

    def coverage(self, coverage: Coverage, index: int, seen: int) -> None: ...

    def close(self) -> None: ...


class GuidedCommands(Protocol):
    """Where the operator's commands come from (the terminal's lines, the daemon's HTTP requests)."""

    def next_command(self, timeout_s: float | None) -> str | None:
        """The next command: "" (or any line but q) takes a frameset, "q" finishes; None when the input ended.
        With `timeout_s`, "" when none comes within it (interval mode). May raise CaptureAborted to abandon."""
        ...


@dataclass(frozen=True)
class GuidedSettings:
    """`interval_s`: take a frameset every that many seconds instead of on each command; `fov_deg`: the nominal
    horizontal field of view for the live tilt; `targets`: when a camera is done; `max_framesets`: the most kept;
    `controls`: how the operator commands, in the start message."""

    interval_s: float | None = None
    fov_deg: float = DEFAULT_FOV_DEG
    targets: CoverageTargets = field(default_factory=CoverageTargets)
    max_framesets: int = MAX_FRAMESETS
    controls: str = TERMINAL_CONTROLS


@dataclass(eq=False)
class GuidedPlan:
    """A guided capture ready to run: the OperatorPlan, the event handler that shows the runner's messages, the
    live state (JSON) and, once the runner has stored the capture, its summary."""

    plan: OperatorPlan
    on_event: Callable[[CaptureEvent], None]
    state: Callable[[], dict[str, Any]]
    summary: Callable[[CaptureResult], dict[str, Any]]


def guided_plan(
    devices: RigDevices,
    spec: BoardSpec,
    display: GuidedDisplay,
    settings: GuidedSettings = GuidedSettings(),
    commands: Iterable[str] | GuidedCommands | None = None,
    operator: Callable[[RigDevices, int], None] | None = None,
    planner: LivePlan | None = None,
    on_suggestion: Callable[[Candidate], None] | None = None,
    on_state: Callable[[dict[str, Any]], None] | None = None,
) -> GuidedPlan:
    """The guided capture of `devices` as an OperatorPlan (see `guided_capture` for `commands`, `operator`,
    `planner` and `on_suggestion`). `on_state(state)` gets the live state (`GuidedPlan.state()`) at the start and
    after every frameset and the end: the framesets kept, the suggestion (the words the display shows and the pose,
    `Candidate.to_json()`, when the planner gave one), the coverage and sigma progress."""
    cameras = {str(v): c for v, c in devices.cameras.items()}
    camera_settings = {view: camera.read_configuration() for view, camera in cameras.items()}
    sizes = {v: (int(s.get("width", 640)), int(s.get("height", 480))) for v, s in camera_settings.items()}
    focal = {v: size[0] / 2 / math.tan(math.radians(settings.fov_deg) / 2) for v, size in sizes.items()}
    coverage = Coverage(list(camera_settings), sizes, spec.chessboard_corners(), focal, settings.targets)
    holder = devices.extras.get("board")
    first = f"hold the {spec.describe()} in front of the cameras, facing them"
    state: dict[str, Any] = {
        "ended": "operator",
        "done": False,
        "attempts": 0,
        "last": None,
        "suggestion": {"text": first, "pose": None},
    }
    source = commands if hasattr(commands, "next_command") else _LineCommands(commands)  # type: ignore[arg-type]

    def targets_met() -> bool:
        return coverage.complete and (planner is None or planner.met)

    def live() -> dict[str, Any]:
        views = len(coverage.cameras)
        covered = views - len(coverage.needs())
        fraction = covered / views if views else 0.0
        sigma = None
        if planner is not None:
            plan = planner.to_json()
            sigma = {key: plan[key] for key in ("targets", "worst_ratio", "targets_met", "worst_sigma")}
            worst = planner.worst  # inf before the first frameset
            fraction = min(fraction, min(1.0, 1.0 / worst) if math.isfinite(worst) and worst > 0 else 0.0)
        if not targets_met():
            fraction = min(fraction, 0.9999)  # 1 only once the capture is done
        return {
            "framesets": coverage.framesets,
            "attempts": state["attempts"],
            "last": state["last"],
            "suggestion": state["suggestion"],
            "coverage": {
                "targets": settings.targets.to_json(),
                "targets_met": coverage.complete,
                "cameras": views,
                "cameras_met": covered,
                "needs": coverage.needs(),
            },
            "sigma": sigma,
            "targets_met": targets_met(),
            "fraction": round(fraction, 4),
            "max_framesets": settings.max_framesets,
            "ended": state["ended"] if state["done"] else None,
        }

    def publish() -> None:
        if on_state is not None:
            on_state(live())

    def framesets() -> Iterator[Acquire]:
        """One Acquire per operator command, until q, the targets, or the most framesets a capture takes."""
        publish()
        while coverage.framesets < settings.max_framesets:
            command = source.next_command(settings.interval_s)
            if command is None:
                raise CaptureAborted("the operator's input ended before the capture was finished")
            if command.strip().lower() in QUIT_WORDS:
                break
            if operator is not None:
                operator(devices, state["attempts"])
            state["attempts"] += 1
            yield Acquire(coverage.framesets)
            if targets_met():
                state["ended"] = "targets met"
                break
        else:
            state["ended"] = f"{settings.max_framesets} framesets (the most a guided capture takes)"
        if coverage.framesets == 0:
            raise CaptureAborted("no frameset showed the board")
        state["done"] = True
        publish()

    def judge(index: int, frames: dict[str, Frame]) -> Kept | None:
        detections = detect_frames(frames, spec)
        seen = coverage.add_frameset(detections)
        state["last"] = {"index": index, "kept": bool(seen), "views_seen": len(seen)}
        if not seen:
            display.message("no camera saw the board: frameset not kept")
            publish()
            return None
        display.coverage(coverage, index, len(seen))
        if planner is not None:
            planner.add_frameset(detections)
            suggestion = planner.suggest()
            if suggestion is None:
                words = (
                    "every camera meets the σ targets"
                    if planner.met
                    else "no reachable board pose shows the board's markers readably to the cameras still short of "
                    "the σ targets: move the board by the coverage view"
                )
                state["suggestion"] = None
                display.message(words)
            else:
                words = f"next: {describe_pose(suggestion)} (worst σ ratio {planner.worst:.2f})"
                state["suggestion"] = {"text": words, "pose": suggestion.to_json()}
                display.message(words)
                if on_suggestion is not None:
                    on_suggestion(suggestion)
        elif coverage.complete:
            state["suggestion"] = None
        publish()
        board = {"board": float(holder.locate())} if holder is not None else {}
        return Kept(info={"board_views": len(seen)}, settings=board)

    def manifest() -> dict[str, Any]:
        plan = {"plan": planner.to_json()} if planner is not None else {}
        return {"guided": {**coverage.to_json(), **plan, **({"ended": state["ended"]} if state["done"] else {})}}

    def on_event(event: CaptureEvent) -> None:
        if event.kind == "start":
            display.message(
                f"guided calibration capture into {event.data.get('capture_dir')}: hold the "
                f"{spec.describe()} in front of the cameras; "
                + (f"a frameset every {settings.interval_s:g} s, " if settings.interval_s else "")
                + settings.controls
            )
        elif event.kind == "skipped" and event.message.startswith("frameset not taken"):
            display.message(f"[red]{event.message}[/red]")

    def summary(result: CaptureResult) -> dict[str, Any]:
        pending = coverage.needs()
        return {
            "ok": True,
            "capture_dir": str(result.capture_dir),
            "capture_id": result.capture_id,
            "framesets": coverage.framesets,
            "frames": sum(len(f.get("views") or {}) for f in result.manifest.get("framesets") or []),
            "complete": result.manifest["complete"],
            "kind": result.manifest["kind"],
            "guided": True,
            "ended": state["ended"],
            "targets_met": targets_met(),
            "cameras_short": dict(pending.items()),
            **(
                {"sigma_targets_met": planner.met, "worst_sigma_ratio": planner.to_json()["worst_ratio"]}
                if planner
                else {}
            ),
        }

    plan = OperatorPlan(
        "calibration", "guided board capture", framesets(), judge, manifest, parameters={"guided": True}
    )
    return GuidedPlan(plan, on_event, live, summary)


def guided_capture(
    store: CaptureStore,
    devices: RigDevices,
    spec: BoardSpec,
    info: dict[str, Any],
    display: GuidedDisplay,
    settings: GuidedSettings = GuidedSettings(),
    commands: Iterable[str] | GuidedCommands | None = None,
    operator: Callable[[RigDevices, int], None] | None = None,
    planner: LivePlan | None = None,
    on_suggestion: Callable[[Candidate], None] | None = None,
) -> dict[str, Any]:
    """Run the guided capture into `store` (a calibration capture) through the capture Runner, as an OperatorPlan,
    and return its JSON summary.

    commands: the operator's lines (default stdin; or a GuidedCommands): Enter takes a frameset, q finishes (the
    capture is then complete, with the targets not met named in its manifest); Ctrl-C, the end of the input or an
    error leave it incomplete.
    operator(devices, attempt): called before each frameset (tests: a scripted operator moving the sim's board).
    planner: the uncertainty planner (calibrate.planning.LivePlan): after each kept frameset it is told the
    detections and suggests where to hold the board next (shown, and passed to `on_suggestion`); the capture then
    ends when the coverage targets and its sigma targets are both met.
    """
    guided = guided_plan(devices, spec, display, settings, commands, operator, planner, on_suggestion)
    runner = Runner(devices, store, retries=1, on_event=guided.on_event, rig_info=info.get("rig"))
    try:
        result = runner.run(guided.plan, None, {**info, "board": spec.to_json()})
    finally:
        display.close()
    summary = guided.summary(result)
    if summary["cameras_short"]:
        short = len(summary["cameras_short"])
        display.message(f"[yellow]finished with {short} camera(s) short of the targets[/yellow]")
    return summary


def detect_frames(frames: dict[str, Frame], spec: BoardSpec) -> dict[str, BoardDetection]:
    """The board in every frame by view (decoding frames that arrived encoded), on two threads."""
    from concurrent.futures import ThreadPoolExecutor

    def detect(frame: Frame) -> BoardDetection:
        image = frame.image
        if image is None:
            image = cv2.imdecode(np.frombuffer(frame.encoded, np.uint8), cv2.IMREAD_GRAYSCALE)
        return detect_board(image, spec)

    with ThreadPoolExecutor(max_workers=2) as pool:
        return dict(zip(frames, pool.map(detect, frames.values()), strict=True))


class _LineCommands:
    """GuidedCommands from lines (default stdin), read by a daemon thread into a queue (then EOF_MARK)."""

    def __init__(self, commands: Iterable[str] | None):
        stream = commands if commands is not None else sys.stdin
        self.inbox: queue.Queue = queue.Queue()

        def read() -> None:
            for line in stream:
                self.inbox.put(line)
            self.inbox.put(EOF_MARK)

        threading.Thread(target=read, name="guided-input", daemon=True).start()

    def next_command(self, timeout_s: float | None) -> str | None:
        """The operator's next line; with an interval, "" (take a frameset) when none comes within it."""
        try:
            line = self.inbox.get() if timeout_s is None else self.inbox.get(timeout=timeout_s)
        except queue.Empty:
            return ""
        return None if line is EOF_MARK else line
