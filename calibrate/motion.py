"""A moving board seen by free-running (unsynchronised) cameras: per-view exposure time offsets.

Cameras that are not hardware-triggered (USB webcams recording video) expose each "frame" of a sync group at their
own moment, and a hand-held board moves between those moments. The bundle adjustment then models the board as
moving: each frame f has its pose at the time of one camera (the frame's clock camera: the reference camera when it
saw the frame, else the first camera that did), and every other camera c saw the board at t_f + tau_cf, with one
unknown offset tau_cf per view. The board's velocity at frame f comes from its neighbouring frames' poses (central
differences in time; one-sided at the ends or across a gap), so it is not a free unknown: only the offsets are.

    R(tau) = exp(omega_f tau) R_f,   p(tau) = exp(omega_f tau) (p_f - c_f) + c_f + v_f tau

with c_f the board centre at frame f, v_f its velocity and omega_f the board's angular velocity (rig frame).

Why (measured on the caliscope recording, four free-running 1280x720 webcams, bench/calibration_real.py): one
offset per view lowers the joint RMS from 1.09 px to about 0.42 px, while the same number of offsets along the
motion of another frame (a control) only reaches 0.88 px; the offsets found (e.g. one webcam 66-280 ms late) vary
from frame to frame, so one constant offset per camera is not enough (0.77 px).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from calibrate.projection import rotations_from_rvecs
from rig.errors import ConfigError

MAX_GAP_FACTOR = 2.5  # a neighbour farther than this many median frame intervals gives no velocity
PRIOR_SIGMA_INTERVALS = 1.0  # weak prior on each offset: one frame interval costs as much as a 1 px residual


@dataclass(frozen=True)
class FrameTiming:
    """When each frame was taken and which frames neighbour it in time.

    times_s: (F,) float64 seconds per frame index; previous, following: (F,) int64 frame indices of the neighbours
    used for the velocity (the frame itself where there is none); interval_s: the median frame interval.
    """

    times_s: np.ndarray
    previous: np.ndarray
    following: np.ndarray
    interval_s: float

    @property
    def prior_weight(self) -> float:
        """Weight w of the prior residual w * tau (px per second)."""
        return 1.0 / (PRIOR_SIGMA_INTERVALS * self.interval_s)


def frame_timing(frames: tuple[str, ...], times_s: Mapping[str, float]) -> FrameTiming:
    """The timing of `frames` (frame names in observation order) from their times (seconds, any origin)."""
    missing = [name for name in frames if name not in times_s]
    if missing:
        raise ConfigError(
            f"frame times are missing for {len(missing)} frame(s) ({', '.join(missing[:5])}...); the moving-board "
            "model needs one time per frame"
        )
    times = np.array([float(times_s[name]) for name in frames])
    if len(frames) < 2:
        raise ConfigError("the moving-board model needs at least two frames")
    order = np.argsort(times, kind="stable")
    gaps = np.diff(times[order])
    if np.any(gaps <= 0):
        raise ConfigError("two frames have the same time; the moving-board model needs distinct frame times")
    interval = float(np.median(gaps))
    previous = np.arange(len(frames))
    following = np.arange(len(frames))
    for rank, f in enumerate(order):
        if rank > 0 and times[f] - times[order[rank - 1]] <= MAX_GAP_FACTOR * interval:
            previous[f] = order[rank - 1]
        if rank + 1 < len(order) and times[order[rank + 1]] - times[f] <= MAX_GAP_FACTOR * interval:
            following[f] = order[rank + 1]
    return FrameTiming(times, previous, following, interval)


def time_colours(timing: FrameTiming) -> np.ndarray:
    """(F,) int in 0..2: frames of one colour share no observation's pose dependency (rank in time mod 3)."""
    colours = np.zeros(len(timing.times_s), dtype=np.int64)
    colours[np.argsort(timing.times_s, kind="stable")] = np.arange(len(timing.times_s)) % 3
    return colours


def rotation_logs(R: np.ndarray) -> np.ndarray:
    """(K, 3) axis-angle vectors (radians) of (K, 3, 3) rotations with angles below pi."""
    cos = np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(cos)
    axis = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    sin = np.sin(angle)
    scale = np.where(sin > 1e-9, angle / (2 * np.where(sin > 1e-9, sin, 1.0)), 0.5)
    return axis * scale[:, None]


def board_velocities(
    R_frame: np.ndarray, t_frame: np.ndarray, centre_board: np.ndarray, timing: FrameTiming
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Angular velocity (F, 3) rad/s, board-centre velocity (F, 3) m/s and the board centre (F, 3) metres in the rig
    frame, from the frame poses R_frame (F, 3, 3), t_frame (F, 3) and the centre in the board frame (3,)."""
    centre = np.einsum("fij,j->fi", R_frame, centre_board) + t_frame
    before, after = timing.previous, timing.following
    span = timing.times_s[after] - timing.times_s[before]
    moving = span > 0
    safe = np.where(moving, span, 1.0)[:, None]
    omega = rotation_logs(R_frame[after] @ np.transpose(R_frame[before], (0, 2, 1))) / safe
    velocity = (centre[after] - centre[before]) / safe
    omega[~moving] = 0.0
    velocity[~moving] = 0.0
    return omega, velocity, centre


def moved_points(
    points_board: np.ndarray,
    frame: np.ndarray,
    offset_s: np.ndarray,
    R_frame: np.ndarray,
    t_frame: np.ndarray,
    centre_board: np.ndarray,
    timing: FrameTiming,
) -> np.ndarray:
    """(N, 3) rig-frame positions of board points (N, 3) seen in frame[i] (N,) at offset_s[i] (N,) seconds from the
    frame's time, for frame poses R_frame (F, 3, 3), t_frame (F, 3)."""
    omega, velocity, centre = board_velocities(R_frame, t_frame, centre_board, timing)
    p_rig = np.einsum("nij,nj->ni", R_frame[frame], points_board) + t_frame[frame]
    turn = rotations_from_rvecs(omega[frame] * offset_s[:, None])
    relative = p_rig - centre[frame]
    return np.einsum("nij,nj->ni", turn, relative) + centre[frame] + velocity[frame] * offset_s[:, None]
