"""Live coverage bookkeeping for a guided calibration capture: what each camera has seen of the board so far, and
what it still needs (pure: detections in, counts and hints out; the terminal loop is `rig calibrate capture
--guided`).

Per camera: how many framesets showed it the board (a view: at least `MIN_CORNERS_PER_VIEW` corners, as the
solver's per-camera start needs), how many corners fell in each cell of a coarse grid over the image (4 columns x 3
rows), and how far the board was tilted from face-on in each view (from a PnP pose with a nominal focal length: the
lens is not calibrated yet, so the tilt is approximate — a 30 % focal error moves a 30 deg tilt by a few degrees).
A camera is done when it has `CoverageTargets.views` views, `corners_per_cell` corners in every cell, and
`tilted_views` views tilted at least `tilt_deg`, tilted both about the image's vertical axis (left/right) and about
its horizontal axis (up/down): face-on views leave the focal length and the distortion poorly determined.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from calibrate.detect import BoardDetection
from calibrate.initialize import MIN_CORNERS_PER_VIEW

GRID_COLUMNS = 4
GRID_ROWS = 3
ROW_WORDS = ("upper", "middle", "lower")
COLUMN_WORDS = ("left", "centre-left", "centre-right", "right")
LEFT_RIGHT = "left/right"  # the board turned about the image's vertical axis
UP_DOWN = "up/down"  # the board tipped about the image's horizontal axis


@dataclass(frozen=True)
class CoverageTargets:
    """When a camera has seen enough of the board (the documented defaults of `rig calibrate capture --guided`)."""

    views: int = 12  # framesets in which the camera saw >= MIN_CORNERS_PER_VIEW corners
    corners_per_cell: int = 4  # corners seen in every cell of the 4 x 3 grid over the image
    tilted_views: int = 3  # views with the board at least tilt_deg from face-on ...
    tilt_deg: float = 20.0
    both_tilt_directions: bool = True  # ... among them tilts left/right and tilts up/down

    def to_json(self) -> dict[str, Any]:
        return {
            "views": self.views,
            "corners_per_cell": self.corners_per_cell,
            "grid": [GRID_COLUMNS, GRID_ROWS],
            "tilted_views": self.tilted_views,
            "tilt_deg": self.tilt_deg,
            "both_tilt_directions": self.both_tilt_directions,
        }


def grid_cells(pixels: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """(GRID_ROWS, GRID_COLUMNS) int: how many of the pixels (N, 2) (x, y) fall in each cell of the image grid;
    pixels outside the image are not counted."""
    width, height = image_size
    pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    inside = (
        (pixels[:, 0] >= -0.5) & (pixels[:, 0] < width - 0.5) & (pixels[:, 1] >= -0.5) & (pixels[:, 1] < height - 0.5)
    )
    column = np.clip(((pixels[inside, 0] + 0.5) * GRID_COLUMNS / width).astype(int), 0, GRID_COLUMNS - 1)
    row = np.clip(((pixels[inside, 1] + 0.5) * GRID_ROWS / height).astype(int), 0, GRID_ROWS - 1)
    cells = np.zeros((GRID_ROWS, GRID_COLUMNS), dtype=np.int64)
    np.add.at(cells, (row, column), 1)
    return cells


def board_tilt(
    board_points: np.ndarray, pixels: np.ndarray, focal_px: float, image_size: tuple[int, int]
) -> tuple[float, str] | None:
    """The board's tilt from face-on (deg) and its direction (LEFT_RIGHT or UP_DOWN: about which image axis it is
    turned most), from corners (N, 3) metres in the board frame seen at pixels (N, 2), with a pinhole of `focal_px`
    centred on the image; None when the pose cannot be found."""
    if len(pixels) < 4:
        return None
    K = np.array([[focal_px, 0, (image_size[0] - 1) / 2], [0, focal_px, (image_size[1] - 1) / 2], [0, 0, 1.0]])
    ok, rvec, _ = cv2.solvePnP(
        np.asarray(board_points, np.float64), np.asarray(pixels, np.float64), K, None, flags=cv2.SOLVEPNP_IPPE
    )
    if not ok:
        return None
    normal = cv2.Rodrigues(rvec)[0][:, 2]  # the board's z axis in the camera frame
    tilt = float(np.degrees(np.arccos(np.clip(abs(normal[2]), 0.0, 1.0))))
    return tilt, LEFT_RIGHT if abs(normal[0]) >= abs(normal[1]) else UP_DOWN


def cell_name(row: int, column: int) -> str:
    """'lower-left corner', 'middle-right', 'upper centre-right', ... for a cell of the grid."""
    if row != 1 and column in (0, GRID_COLUMNS - 1):
        return f"{ROW_WORDS[row]}-{COLUMN_WORDS[column]} corner"
    if row == 1 and column in (0, GRID_COLUMNS - 1):
        return f"middle-{COLUMN_WORDS[column]}"
    return f"{ROW_WORDS[row]} {COLUMN_WORDS[column]}"


@dataclass
class CameraCoverage:
    """What one camera has seen: views (count), cells (GRID_ROWS, GRID_COLUMNS) corner counts, and per view the
    frameset it came from and the tilt (deg) and its direction (None where the pose was not found)."""

    image_size: tuple[int, int]
    views: int = 0
    cells: np.ndarray = field(default_factory=lambda: np.zeros((GRID_ROWS, GRID_COLUMNS), dtype=np.int64))
    tilts: list[tuple[float, str] | None] = field(default_factory=list)
    framesets: list[int] = field(default_factory=list)

    def tilted(self, targets: CoverageTargets) -> list[tuple[float, str]]:
        return [t for t in self.tilts if t is not None and t[0] >= targets.tilt_deg]

    def needs(self, targets: CoverageTargets) -> list[str]:
        """What this camera still needs, as operator hints (empty when it is done)."""
        hints = []
        missing = [
            (r, c) for r in range(GRID_ROWS) for c in range(GRID_COLUMNS) if self.cells[r, c] < targets.corners_per_cell
        ]
        if missing:
            names = [cell_name(r, c) for r, c in missing]
            if len(names) > 3:
                names = [*names[:3], f"{len(names) - 3} more area{'s' if len(names) > 4 else ''}"]
            hints.append("needs the board in the " + ", ".join(names))
        tilted = self.tilted(targets)
        if len(tilted) < targets.tilted_views:
            hints.append(f"tilt the board ≥{targets.tilt_deg:g}° ({len(tilted)}/{targets.tilted_views} tilted views)")
        elif targets.both_tilt_directions:
            seen = {direction for _, direction in tilted}
            for direction in (LEFT_RIGHT, UP_DOWN):
                if direction not in seen:
                    hints.append(f"tilt the board {direction} too")
        if self.views < targets.views:
            hints.append(f"{targets.views - self.views} more view{'s' if targets.views - self.views > 1 else ''}")
        return hints

    def to_json(self, targets: CoverageTargets) -> dict[str, Any]:
        return {
            "views": self.views,
            "cells": self.cells.tolist(),
            "cells_covered": int((self.cells >= targets.corners_per_cell).sum()),
            "tilted_views": len(self.tilted(targets)),
            "max_tilt_deg": max((t[0] for t in self.tilts if t is not None), default=0.0),
            "framesets": list(self.framesets),
            "tilts_deg": [None if t is None else round(t[0], 2) for t in self.tilts],
            "needs": self.needs(targets),
        }


class Coverage:
    """The coverage of every camera of a rig during a guided capture.

    views: camera names; image_sizes: per view (width, height); board_points: (M, 3) corner positions by id,
    metres; focal_px: the nominal focal length used for the tilt (one value, or per view).
    """

    def __init__(
        self,
        views: list[str],
        image_sizes: Mapping[str, tuple[int, int]],
        board_points: np.ndarray,
        focal_px: float | Mapping[str, float],
        targets: CoverageTargets | None = None,
    ):
        self.targets = targets or CoverageTargets()
        self.board_points = np.asarray(board_points, dtype=np.float64)
        self.focal_px = {v: float(focal_px if not isinstance(focal_px, Mapping) else focal_px[v]) for v in views}
        self.cameras = {view: CameraCoverage(tuple(image_sizes[view])) for view in views}
        self.framesets = 0

    def add_frameset(self, detections: Mapping[str, BoardDetection]) -> list[str]:
        """Count one frameset's detections (by view); returns the views that saw the board (a view each). A frameset
        that no camera saw the board in is not counted (`framesets` numbers the counted ones from 0)."""
        counted = []
        for view, detection in detections.items():
            if len(detection) < MIN_CORNERS_PER_VIEW:
                continue
            camera = self.cameras[view]
            camera.views += 1
            camera.cells += grid_cells(detection.corners, camera.image_size)
            points = self.board_points[detection.ids]
            camera.tilts.append(board_tilt(points, detection.corners, self.focal_px[view], camera.image_size))
            camera.framesets.append(self.framesets)
            counted.append(view)
        if counted:
            self.framesets += 1
        return counted

    def cell_map(self, view: str) -> list[str]:
        """GRID_ROWS strings of GRID_COLUMNS marks for a camera's image: █ enough corners seen there, ▒ some, · none."""
        enough = self.targets.corners_per_cell
        cells = self.cameras[view].cells
        return ["".join("█" if n >= enough else "▒" if n else "·" for n in row) for row in cells]

    def tilt_histogram(self) -> dict[str, int]:
        """How many views (all cameras) had the board tilted 0-10, 10-20, 20-30, 30-45 and 45-90 deg."""
        edges = [0, 10, 20, 30, 45, 90]
        tilts = [t[0] for camera in self.cameras.values() for t in camera.tilts if t is not None]
        counts = np.histogram(tilts, bins=edges)[0] if tilts else np.zeros(len(edges) - 1, dtype=int)
        return {f"{a}-{b}°": int(n) for a, b, n in zip(edges[:-1], edges[1:], counts, strict=True)}

    def needs(self) -> dict[str, list[str]]:
        """Per camera that is not done yet, its hints (grid order)."""
        pending = {view: camera.needs(self.targets) for view, camera in self.cameras.items()}
        return {view: hints for view, hints in pending.items() if hints}

    @property
    def complete(self) -> bool:
        return not self.needs()

    def to_json(self) -> dict[str, Any]:
        return {
            "targets": self.targets.to_json(),
            "framesets": self.framesets,
            "targets_met": self.complete,
            "cameras": {view: camera.to_json(self.targets) for view, camera in self.cameras.items()},
        }
