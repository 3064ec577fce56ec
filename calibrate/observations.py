"""Board observations: which camera saw which board corner where, in which frame."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class BoardObservations:
    """Corner detections of one board across the cameras of a rig.

    views: camera names (`r<row>c<col>`); frames: frame names (e.g. a frameset index "000" or a file stem);
    image_sizes: per view (width, height) px; board_points: (M, 3) float64 corner positions in the board frame,
    metres, indexed by corner id. Per observation i: camera[i] (index into views), frame[i] (index into frames),
    corner[i] (corner id), pixel[i] (2,) px in our convention (pixel centres at integer coordinates).
    """

    views: tuple[str, ...]
    frames: tuple[str, ...]
    image_sizes: dict[str, tuple[int, int]]
    board_points: np.ndarray
    camera: np.ndarray
    frame: np.ndarray
    corner: np.ndarray
    pixel: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.camera)
        for name in ("frame", "corner"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"observations: {name} has {len(getattr(self, name))} entries, camera has {n}")
        if np.asarray(self.pixel).shape != (n, 2):
            raise ValueError(f"observations: pixel must be ({n}, 2), got {np.asarray(self.pixel).shape}")

    @property
    def count(self) -> int:
        return len(self.camera)

    def select(self, keep: np.ndarray) -> BoardObservations:
        """The observations where `keep` (N,) bool is true."""
        return BoardObservations(
            self.views,
            self.frames,
            self.image_sizes,
            self.board_points,
            self.camera[keep],
            self.frame[keep],
            self.corner[keep],
            self.pixel[keep],
        )

    def per_camera_frames(self) -> dict[int, set[int]]:
        """For each camera index, the frame indices in which it saw the board."""
        seen: dict[int, set[int]] = {c: set() for c in range(len(self.views))}
        for c, f in set(zip(self.camera.tolist(), self.frame.tolist(), strict=True)):
            seen[c].add(f)
        return seen

    def without_frames(self, frames: set[int]) -> BoardObservations:
        """Drop these frame indices entirely (their observations too) and renumber the rest."""
        kept = [f for f in range(len(self.frames)) if f not in frames]
        new_index = np.full(len(self.frames), -1)
        new_index[kept] = np.arange(len(kept))
        keep = new_index[self.frame] >= 0
        return BoardObservations(
            self.views,
            tuple(self.frames[f] for f in kept),
            self.image_sizes,
            self.board_points,
            self.camera[keep],
            new_index[self.frame[keep]],
            self.corner[keep],
            self.pixel[keep],
        )
