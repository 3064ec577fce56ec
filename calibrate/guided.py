"""The guided calibration capture (hardware; the sim with --guided): the operator holds the board in front of the
cameras, a frameset is taken on each of their commands (or every few seconds), the board is detected in every
camera, the framesets that show it are kept, and each camera's coverage is shown until every camera meets the
coverage targets or the operator finishes. Frames are taken by the capture `Runner`'s acquisition (the same
triggering and retries as every capture).
"""

from __future__ import annotations

import contextlib
import math
import queue
import sys
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Protocol

import cv2
import numpy as np

from calibrate.coverage import Coverage, CoverageTargets
from calibrate.detect import BoardDetection, detect_board
from capture.runner import Runner
from capture.store import CaptureStore
from rig.boards import BoardSpec
from rig.errors import CameraErrors, CaptureAborted, DeviceTimeout, RigError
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
) -> dict[str, Any]:
    """Run the guided capture into `store` (a calibration capture) and return its JSON summary.

    commands: the operator's lines (default stdin): Enter takes a frameset, q finishes (the capture is then complete,
    with the targets not met named in its manifest); Ctrl-C, the end of the input or an error leave it incomplete.
    operator(devices, attempt): called before each frameset (tests: a scripted operator moving the sim's board).
    """
    cameras = {str(v): c for v, c in devices.cameras.items()}
    camera_settings = {view: camera.read_configuration() for view, camera in cameras.items()}
    sizes = {v: (int(s.get("width", 640)), int(s.get("height", 480))) for v, s in camera_settings.items()}
    focal = {v: size[0] / 2 / math.tan(math.radians(settings.fov_deg) / 2) for v, size in sizes.items()}
    coverage = Coverage(list(camera_settings), sizes, spec.chessboard_corners(), focal, settings.targets)
    info = {**info, "camera_settings": camera_settings, "board": spec.to_json()}
    writer = store.begin(None, "calibration", devices.backend, info)
    runner = Runner(devices, store, retries=1)
    holder = devices.extras.get("board")
    board_settings: list[dict[str, float]] = []
    staged: list[Any] = []
    ended = "operator"
    inbox = _command_inbox(commands)
    display.message(
        f"guided calibration capture into {writer.directory}: hold the {spec.squares_x}x{spec.squares_y} board in "
        "front of the cameras; "
        + (f"a frameset every {settings.interval_s:g} s" if settings.interval_s else "Enter takes a frameset")
        + ", q then Enter finishes, Ctrl-C abandons"
    )
    try:
        for camera in cameras.values():
            camera.stage()
            staged.append(camera)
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
            try:
                acquired, _ = runner.acquire_frameset(coverage.framesets)
            except (CameraErrors, DeviceTimeout) as exc:
                display.message(f"[red]frameset not taken: {exc}[/red]")
                continue
            frames = {str(view): frame for view, frame in acquired.items()}
            index = coverage.framesets
            seen = coverage.add_frameset(detect_frames(frames, spec))
            if not seen:
                display.message("no camera saw the board: frameset not kept")
                continue
            for frame in frames.values():
                writer.add_frame(index, None, frame)
            stamps = [f.timestamp_ns for f in frames.values()]
            writer.set_frameset_info(index, None, spread_ns=int(max(stamps) - min(stamps)), board_views=len(seen))
            if holder is not None:
                board_settings.append({"board": float(holder.locate())})
            writer.manifest["guided"] = coverage.to_json()
            writer.write_manifest()
            display.coverage(coverage, index, len(seen))
            if coverage.complete:
                ended = "targets met"
                break
        else:
            ended = f"{settings.max_framesets} framesets (the most a guided capture takes)"
        if coverage.framesets == 0:
            raise CaptureAborted("no frameset showed the board")
        if devices.ground_truth is not None:
            from capture.ground_truth import write_ground_truth

            write_ground_truth(writer, devices.ground_truth, [None] * coverage.framesets, board_settings or None)
        writer.manifest["plan"]["framesets"] = coverage.framesets
        writer.manifest["guided"] = {**coverage.to_json(), "ended": ended}
        manifest = writer.finish()
    except KeyboardInterrupt:
        writer.fail("aborted", "interrupted (Ctrl-C)")
        raise CaptureAborted(
            f"capture interrupted; the partial capture is kept at {writer.directory} (complete: false)"
        ) from None
    except CaptureAborted as exc:
        writer.fail("aborted", str(exc))
        raise CaptureAborted(f"{exc}; the partial capture is kept at {writer.directory} (complete: false)") from None
    except BaseException as exc:
        writer.fail("failed", f"{type(exc).__name__}: {exc}")
        if isinstance(exc, RigError):
            exc.capture_dir = writer.directory  # type: ignore[attr-defined]
        raise
    finally:
        display.close()
        for camera in staged:
            with contextlib.suppress(Exception):  # releasing must not hide the capture's own error
                camera.unstage()
    pending = coverage.needs()
    if pending:
        display.message(f"[yellow]finished with {len(pending)} camera(s) short of the targets[/yellow]")
    return {
        "ok": True,
        "capture_dir": str(writer.directory),
        "capture_id": manifest["capture_id"],
        "framesets": coverage.framesets,
        "complete": manifest["complete"],
        "kind": manifest["kind"],
        "guided": True,
        "ended": ended,
        "targets_met": coverage.complete,
        "cameras_short": dict(pending.items()),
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
