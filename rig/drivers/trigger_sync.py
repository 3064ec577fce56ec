"""Frames of externally triggered cameras matched to the trigger board's pulses (pure functions, no devices).

The trigger board reports each pulse with its id and its time on the board's clock (`rig.drivers.trigger.Pulse`:
`board_time_us`, and `host_time_ns` when the report was read: the board time plus a serial latency of one to a few
milliseconds that varies with the line's load). A camera that takes the pulse on its trigger input exposes at the
pulse and its frame arrives with a host timestamp (V4L2's buffer time, CLOCK_MONOTONIC) some fixed delay later
(exposure, readout, USB transfer), plus jitter. To tag a frame with its pulse:

1. `fit_board_clock(pulses)`: the board clock in host time, from the earliest-arriving reports (the lower envelope of
   host minus board time: the report latency's floor), so that serial latency does not bias it; it also measures the
   crystal's drift against the host.
2. `pulse_host_times_ns(fit, pulses)`: each pulse's rising edge on the host's clock.
3. `match_frames(frame_times_ns, pulse_times_ns, ...)`: each frame to the nearest pulse at `delay_ns` before it,
   within `tolerance_ns`, one frame per pulse; unmatched frames (a frame with no pulse: a camera that free-runs or
   double-fires) and pulses with no frame (a dropped frame) are listed. `estimate_delay_ns` measures the delay.

A free-running camera (most UVC webcams: they have no trigger input) cannot be matched this way: its frames are not
caused by the pulses, and a match within the tolerance would be a coincidence. Such cameras keep the software sync
(rig.drivers.sync) and its +-1/2 frame accuracy (docs/drivers-trigger.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from rig.drivers.trigger import Pulse
from rig.errors import ConfigError


@dataclass(frozen=True)
class BoardClockFit:
    """host_ns = offset_ns + board_us * ns_per_board_us, fitted on the reports' lower envelope.

    latency_p50_ns: the median of the reports' latency above the envelope (the envelope is the fastest report);
    drift_ppm: how fast the board's crystal runs against the host (positive: the board's microsecond is shorter)."""

    offset_ns: float
    ns_per_board_us: float
    reports: int
    latency_p50_ns: float

    @property
    def drift_ppm(self) -> float:
        return (1000.0 / self.ns_per_board_us - 1.0) * 1e6

    def host_ns(self, board_us: np.ndarray | float) -> np.ndarray:
        """Board microseconds (any shape) -> host nanoseconds, float64."""
        return self.offset_ns + np.asarray(board_us, dtype=np.float64) * self.ns_per_board_us


def fit_board_clock(pulses: Sequence[Pulse], windows: int = 8) -> BoardClockFit:
    """Fit the board clock against the host clock from pulse reports (at least two, with distinct board times).

    The reports are split into `windows` spans of board time; in each the report with the smallest host-minus-board
    time (the one that waited least) is kept, and a line is fitted through those (a single span: the drift is taken
    as zero). ConfigError when there is not enough to fit."""
    if len(pulses) < 2:
        raise ConfigError(f"the board clock needs at least two pulse reports to fit, got {len(pulses)}")
    board = np.array([p.board_time_us for p in pulses], dtype=np.float64)
    host = np.array([p.host_time_ns for p in pulses], dtype=np.float64)
    if np.ptp(board) <= 0:
        raise ConfigError("the pulse reports all carry the same board time; no clock can be fitted")
    edges = np.linspace(board.min(), board.max(), max(int(windows), 1) + 1)
    keep: list[int] = []
    for index in range(len(edges) - 1):
        inside = np.flatnonzero((board >= edges[index]) & (board <= edges[index + 1]))
        if inside.size:
            keep.append(int(inside[np.argmin(host[inside] - board[inside] * 1000.0)]))
    keep = sorted(set(keep))
    if len(keep) >= 2 and np.ptp(board[keep]) > 0:
        slope, intercept = np.polyfit(board[keep], host[keep], 1)
    else:
        slope = 1000.0
        intercept = float(np.min(host - board * 1000.0))
    # The line through the window minima can sit above a few reports between them: lower it onto the envelope.
    residual = host - (intercept + slope * board)
    intercept += float(residual.min())
    residual -= residual.min()
    return BoardClockFit(float(intercept), float(slope), len(pulses), float(np.median(residual)))


def pulse_host_times_ns(fit: BoardClockFit, pulses: Sequence[Pulse]) -> np.ndarray:
    """(M,) int64: each pulse's rising edge on the host's monotonic clock, nanoseconds."""
    return np.rint(fit.host_ns(np.array([p.board_time_us for p in pulses], dtype=np.float64))).astype(np.int64)


@dataclass(frozen=True)
class FrameMatch:
    """Frame `frame` (its index in the frame stream) was exposed at pulse `pulse` (its index in the pulse stream);
    error_ns = frame time - delay - pulse time."""

    frame: int
    pulse: int
    error_ns: int


@dataclass(frozen=True)
class Association:
    """The result of match_frames: matched pairs in frame order, frames without a pulse, pulses without a frame."""

    matches: tuple[FrameMatch, ...]
    unmatched_frames: tuple[int, ...]
    unmatched_pulses: tuple[int, ...]

    def pulse_of(self) -> dict[int, int]:
        """{frame index: pulse index}."""
        return {m.frame: m.pulse for m in self.matches}


def match_frames(
    frame_times_ns: np.ndarray | Sequence[int],
    pulse_times_ns: np.ndarray | Sequence[int],
    *,
    tolerance_ns: int,
    delay_ns: int = 0,
) -> Association:
    """Associate frames with the pulses that triggered them.

    frame_times_ns: (N,) int64 host times of the frames (any order); pulse_times_ns: (M,) int64 host times of the
    pulses' rising edges (any order); delay_ns: from the pulse to the frame's timestamp (estimate_delay_ns);
    tolerance_ns: the largest |frame - delay - pulse| accepted, which must be under half the pulse period (else a
    frame could match its neighbour's pulse). Each pulse takes at most one frame (the closest); every frame is either
    matched or listed as unmatched, every pulse likewise."""
    frames = np.asarray(frame_times_ns, dtype=np.int64).reshape(-1)
    pulses = np.asarray(pulse_times_ns, dtype=np.int64).reshape(-1)
    if tolerance_ns <= 0:
        raise ConfigError(f"trigger match tolerance must be positive, got {tolerance_ns} ns")
    if pulses.size == 0 or frames.size == 0:
        return Association((), tuple(range(frames.size)), tuple(range(pulses.size)))
    order = np.argsort(pulses, kind="stable")
    sorted_pulses = pulses[order]
    expected = frames - int(delay_ns)
    right = np.clip(np.searchsorted(sorted_pulses, expected), 0, sorted_pulses.size - 1)
    left = np.clip(right - 1, 0, sorted_pulses.size - 1)
    pick = np.where(np.abs(expected - sorted_pulses[left]) <= np.abs(expected - sorted_pulses[right]), left, right)
    error = expected - sorted_pulses[pick]
    best: dict[int, int] = {}  # pulse (sorted index) -> frame with the smallest error
    for frame in np.flatnonzero(np.abs(error) <= tolerance_ns):
        slot = int(pick[frame])
        if slot not in best or abs(int(error[frame])) < abs(int(error[best[slot]])):
            best[slot] = int(frame)
    matched = sorted((frame, int(order[slot])) for slot, frame in best.items())
    matches = tuple(FrameMatch(frame, pulse, int(error[frame])) for frame, pulse in matched)
    taken_frames = {m.frame for m in matches}
    taken_pulses = {m.pulse for m in matches}
    return Association(
        matches,
        tuple(i for i in range(frames.size) if i not in taken_frames),
        tuple(i for i in range(pulses.size) if i not in taken_pulses),
    )


def estimate_delay_ns(
    frame_times_ns: np.ndarray | Sequence[int], pulse_times_ns: np.ndarray | Sequence[int], period_ns: int
) -> int:
    """The pulse-to-frame delay: the median of each frame's time since the latest pulse before it, folded into one
    period (so a delay longer than a period is found modulo the period: give the expected delay's whole periods to
    match_frames yourself). ConfigError without frames or pulses."""
    frames = np.sort(np.asarray(frame_times_ns, dtype=np.int64).reshape(-1))
    pulses = np.sort(np.asarray(pulse_times_ns, dtype=np.int64).reshape(-1))
    if frames.size == 0 or pulses.size == 0:
        raise ConfigError("estimating the trigger delay needs frames and pulses")
    before = np.searchsorted(pulses, frames, side="right") - 1
    valid = before >= 0
    if not valid.any():
        raise ConfigError("every frame is older than the first pulse: no trigger delay can be estimated")
    since = (frames[valid] - pulses[before[valid]]) % int(period_ns)
    return int(np.median(since))


def frame_trigger_metadata(pulse: Pulse, error_ns: int) -> dict[str, Any]:
    """What a matched frame records (its manifest entry): the pulse's id and board time, and the match's error."""
    return {"trigger_pulse_id": pulse.id, "trigger_board_time_us": pulse.board_time_us, "trigger_error_ns": error_ns}
