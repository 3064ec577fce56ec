"""Core value types: camera ids on the grid, frames, and framesets."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rig.errors import ConfigError

_VIEW_RE = re.compile(r"^r(\d+)c(\d+)$")


@dataclass(frozen=True, order=True)
class CameraId:
    """A camera named by its grid position; `str()` gives the canonical `r<row>c<col>` used in files, JSON and logs."""

    row: int
    col: int

    def __post_init__(self) -> None:
        if self.row < 0 or self.col < 0:
            raise ConfigError(f"camera id r{self.row}c{self.col}: row and column must be >= 0")

    def __str__(self) -> str:
        return f"r{self.row}c{self.col}"

    @classmethod
    def parse(cls, text: str) -> CameraId:
        """Parse `r<row>c<col>`; raises ConfigError naming the text otherwise."""
        match = _VIEW_RE.match(str(text).strip())
        if not match:
            raise ConfigError(f"{text!r} is not a camera id; expected r<row>c<col>, e.g. r0c0 or r5c7")
        return cls(int(match.group(1)), int(match.group(2)))


def grid_ids(rows: int, cols: int) -> list[CameraId]:
    """All camera ids of a rows x cols grid in row-major order."""
    return [CameraId(r, c) for r in range(rows) for c in range(cols)]


@dataclass(eq=False)
class Frame:
    """One image from one camera.

    image: (H, W, 3) uint8 BGR, or None when the frame is still encoded (`encoded` holds the bytes as received).
    depth: optional (H, W) float32 metres, 0 where there is no surface.
    timestamp_ns: the device's capture time on the host's monotonic clock, nanoseconds.
    sequence: the device's frame counter (gaps mean drops).
    encoded/encoding: the bytes as the device delivered them (e.g. MJPEG "jpg"), stored without re-encoding.
    """

    camera: CameraId
    image: np.ndarray | None
    timestamp_ns: int
    sequence: int = 0
    depth: np.ndarray | None = None
    encoded: bytes | None = None
    encoding: str = "png"
    metadata: dict[str, Any] = field(default_factory=dict)
    truth: dict[str, np.ndarray] | None = None  # simulated backends only: exact "depth" (H, W) and "mask" (H, W)


@dataclass(eq=False)
class FrameSet:
    """The frames of all cameras for one trigger, at one turntable angle (degrees, as commanded)."""

    index: int
    turntable_deg: float | None
    frames: dict[CameraId, Frame] = field(default_factory=dict)

    def spread_ns(self) -> int:
        """Largest minus smallest timestamp in the set (0 for fewer than two frames)."""
        stamps = [f.timestamp_ns for f in self.frames.values()]
        return int(max(stamps) - min(stamps)) if len(stamps) > 1 else 0
