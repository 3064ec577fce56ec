"""The guided calibration capture (hardware; the sim with --guided): the operator holds the board in front of the
cameras, a frameset is taken on each of their commands (or every few seconds), the board is detected in every
camera, the framesets that show it are kept, and each camera's coverage is shown until every camera meets the
coverage targets or the operator finishes. It is an OperatorPlan run by the capture `Runner`, so the triggering,
retries, storage, abort and ground truth are every capture's.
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
from capture.runner import CaptureEvent, Runner
from capture.store import CaptureStore
from rig.boards import BoardSpec
from rig.errors import CaptureAborted
from rig.protocols import RigDevices
from rig.types import Frame

DEFAULT_FOV_DEG = 60.0  # nominal lens for the live tilt estimate when the rig config does not say (hardware)
MAX_FRAMESETS = 400
EOF_MARK = object()


class GuidedDisplay(Protocol):
    """What the operator sees: messages, and the coverage after each kept frameset."""

    def message(self, text: str) -> None: ...

    def coverage(self, coverage: Coverage, index: int, seen: int) -> None: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class GuidedSettings:
    """`interval_s`: take a frameset every that many seconds instead of on each command; `fov_deg`: the nominal
    horizontal field of view for the live tilt; `targets`: when a camera is done; `max_framesets`: the most kept."""

    interval_s: float | None = None
    fov_deg: float = DEFAULT_FOV_DEG
    targets: CoverageTargets = field(default_factory=CoverageTargets)
    max_framesets: int = MAX_FRAMESETS


def guided_capture(
    store: CaptureStore,
    devices: RigDevices,
    spec: BoardSpec,
    info: dict[str, Any],
    display: GuidedDisplay,
    settings: GuidedSettings = GuidedSettings(),
    commands: Iterable[str] | None = None,
    operator: Callable[[RigDevices, int], None] | None = None,
    planner: LivePlan | None = None,
    on_suggestion: Callable[[Candidate], None] | None = None,
) -> dict[str, Any]:
    """Run the guided capture into `store` (a calibration capture) through the capture Runner, as an OperatorPlan,
    and return its JSON summary.

    commands: the operator's lines (default stdin): Enter takes a frameset, q finishes (the capture is then complete,
    with the targets not met named in its manifest); Ctrl-C, the end of the input or an error leave it incomplete.
    operator(devices, attempt): called before each frameset (tests: a scripted operator moving the sim's board).
    planner: the uncertainty planner (calibrate.planning.LivePlan): after each kept frameset it is told the
    detections and suggests where to hold the board next (shown, and passed to `on_suggestion`); the capture then
    ends when the coverage targets and its sigma targets are both met.
    """
    cameras = {str(v): c for v, c in devices.cameras.items()}
    camera_settings = {view: camera.read_configuration() for view, camera in cameras.items()}
    sizes = {v: (int(s.get("width", 640)), int(s.get("height", 480))) for v, s in camera_settings.items()}
    focal = {v: size[0] / 2 / math.tan(math.radians(settings.fov_deg) / 2) for v, size in sizes.items()}
    coverage = Coverage(list(camera_settings), sizes, spec.chessboard_corners(), focal, settings.targets)
    holder = devices.extras.get("board")
    state: dict[str, Any] = {"ended": "operator", "done": False}
    inbox = _command_inbox(commands)

    def framesets() -> Iterator[Acquire]:
        """One Acquire per operator command, until q, the targets, or the most framesets a capture takes."""
        attempt = 0
        while coverage.framesets < settings.max_framesets:
            command = _next_command(inbox, settings.interval_s)
            if command is EOF_MARK:
                raise CaptureAborted("the operator's input ended before the capture was finished")
            if command.strip().lower() in ("q", "quit", "done"):
                break
            if operator is not None:
                operator(devices, attempt)
            attempt += 1
            yield Acquire(coverage.framesets)
            if coverage.complete and (planner is None or planner.met):
                state["ended"] = "targets met"
                break
        else:
            state["ended"] = f"{settings.max_framesets} framesets (the most a guided capture takes)"
        if coverage.framesets == 0:
            raise CaptureAborted("no frameset showed the board")
        state["done"] = True

    def judge(index: int, frames: dict[str, Frame]) -> Kept | None:
        detections = detect_frames(frames, spec)
        seen = coverage.add_frameset(detections)
        if not seen:
            display.message("no camera saw the board: frameset not kept")
            return None
        display.coverage(coverage, index, len(seen))
        if planner is not None:
            planner.add_frameset(detections)
            suggestion = planner.suggest()
            if suggestion is None:
                display.message("every camera meets the σ targets")
            else:
                display.message(f"next: {describe_pose(suggestion)} (worst σ ratio {planner.worst:.2f})")
                if on_suggestion is not None:
                    on_suggestion(suggestion)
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
                + (f"a frameset every {settings.interval_s:g} s" if settings.interval_s else "Enter takes a frameset")
                + ", q then Enter finishes, Ctrl-C abandons"
            )
        elif event.kind == "skipped" and event.message.startswith("frameset not taken"):
            display.message(f"[red]{event.message}[/red]")

    plan = OperatorPlan(
        "calibration", "guided board capture", framesets(), judge, manifest, parameters={"guided": True}
    )
    runner = Runner(devices, store, retries=1, on_event=on_event, rig_info=info.get("rig"))
    try:
        result = runner.run(plan, None, {**info, "board": spec.to_json()})
    finally:
        display.close()
    pending = coverage.needs()
    if pending:
        display.message(f"[yellow]finished with {len(pending)} camera(s) short of the targets[/yellow]")
    return {
        "ok": True,
        "capture_dir": str(result.capture_dir),
        "capture_id": result.capture_id,
        "framesets": coverage.framesets,
        "complete": result.manifest["complete"],
        "kind": result.manifest["kind"],
        "guided": True,
        "ended": state["ended"],
        "targets_met": coverage.complete and (planner is None or planner.met),
        "cameras_short": dict(pending.items()),
        **(
            {"sigma_targets_met": planner.met, "worst_sigma_ratio": planner.to_json()["worst_ratio"]} if planner else {}
        ),
    }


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


def _command_inbox(commands: Iterable[str] | None) -> queue.Queue:
    """A queue that a daemon thread fills with the operator's lines (then EOF_MARK)."""
    stream = commands if commands is not None else sys.stdin
    inbox: queue.Queue = queue.Queue()

    def read() -> None:
        for line in stream:
            inbox.put(line)
        inbox.put(EOF_MARK)

    threading.Thread(target=read, name="guided-input", daemon=True).start()
    return inbox


def _next_command(inbox: queue.Queue, interval_s: float | None) -> Any:
    """The operator's next line; with an interval, "" (take a frameset) when none comes within it."""
    if interval_s is None:
        return inbox.get()
    try:
        return inbox.get(timeout=interval_s)
    except queue.Empty:
        return ""
