"""Board observations: which camera saw which board corner where, in which frame."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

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

    @classmethod
    def from_detections(
        cls,
        views: tuple[str, ...],
        frames: tuple[str, ...],
        image_sizes: dict[str, tuple[int, int]],
        board_points: np.ndarray,
        detections: Iterable[tuple[str, str, Any]],
    ) -> BoardObservations:
        """The observations of `detections`: (view name, frame name, detection) with the detection's `ids` (K,) and
        `corners` (K, 2) px (calibrate.detect.BoardDetection); views and frames index the names."""
        view_index = {view: i for i, view in enumerate(views)}
        frame_index = {frame: i for i, frame in enumerate(frames)}
        corners = (
            (view_index[view], frame_index[name], detection.ids, detection.corners)
            for view, name, detection in detections
        )
        return cls.from_corners(views, frames, image_sizes, board_points, corners)

    @classmethod
    def from_corners(
        cls,
        views: tuple[str, ...],
        frames: tuple[str, ...],
        image_sizes: dict[str, tuple[int, int]],
        board_points: np.ndarray,
        corners: Iterable[tuple[int, int, np.ndarray, np.ndarray]],
    ) -> BoardObservations:
        """The observations of `corners`: (camera index, frame index, corner ids (K,), pixels (K, 2) px)."""
        camera: list[int] = []
        frame: list[int] = []
        corner: list[int] = []
        pixel: list[np.ndarray] = []
        for c, f, ids, pixels in corners:
            if len(ids):
                camera += [c] * len(ids)
                frame += [f] * len(ids)
                corner += np.asarray(ids).tolist()
                pixel.append(np.asarray(pixels, dtype=np.float64).reshape(-1, 2))
        return cls(
            views,
            frames,
            image_sizes,
            board_points,
            np.array(camera, dtype=np.int64),
            np.array(frame, dtype=np.int64),
            np.array(corner, dtype=np.int64),
            np.concatenate(pixel) if pixel else np.zeros((0, 2)),
        )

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
