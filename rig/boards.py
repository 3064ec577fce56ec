"""Calibration board specs (the data both the simulator and the calibration need): ChArUco boards.

The board frame is OpenCV's: origin at the outer corner of the first chessboard square, x along the columns, y along
the rows, z into the board (away from the viewer); metres. Corner ids are OpenCV's ChArUco ids (row-major over the
inner corners).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rig.errors import ConfigError

DICTIONARIES = {
    "apriltag_36h11": cv2.aruco.DICT_APRILTAG_36h11,
    "apriltag_25h9": cv2.aruco.DICT_APRILTAG_25h9,
    "4x4_1000": cv2.aruco.DICT_4X4_1000,
    "5x5_1000": cv2.aruco.DICT_5X5_1000,
}

# The board `rig calibrate capture` shows the cameras when no --board is given (and the daemon's calibration jobs):
# a 9x6 ChArUco board of 35 mm squares with 26 mm AprilTag 36h11 markers.
CALIBRATION_BOARD: dict[str, Any] = {"squares_x": 9, "squares_y": 6, "square_m": 0.035, "marker_m": 0.026}


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: squares_x columns by squares_y rows of square_m squares, markers of marker_m (metres)."""

    squares_x: int = 7
    squares_y: int = 5
    square_m: float = 0.03
    marker_m: float = 0.022
    dictionary: str = "apriltag_36h11"
    margin_m: float = 0.01  # white paper around the chessboard
    inverted: bool = False  # printed white-on-black

    def __post_init__(self) -> None:
        if self.dictionary not in DICTIONARIES:
            raise ConfigError(f"board dictionary {self.dictionary!r} unknown; choose one of {', '.join(DICTIONARIES)}")
        if self.squares_x < 2 or self.squares_y < 2:
            raise ConfigError(f"a board needs at least 2x2 squares, got {self.squares_x}x{self.squares_y}")
        if not 0 < self.marker_m < self.square_m:
            raise ConfigError(f"marker_m {self.marker_m} must be > 0 and smaller than square_m {self.square_m}")

    def opencv_board(self) -> cv2.aruco.CharucoBoard:
        dictionary = cv2.aruco.getPredefinedDictionary(DICTIONARIES[self.dictionary])
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_m, self.marker_m, dictionary)

    @property
    def size_m(self) -> tuple[float, float]:
        """(width, height) of the chessboard area, metres."""
        return self.squares_x * self.square_m, self.squares_y * self.square_m

    def chessboard_corners(self) -> np.ndarray:
        """(N, 3) float64: the inner (ChArUco) corners in the board frame, indexed by corner id."""
        return np.asarray(self.opencv_board().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)

    def to_json(self) -> dict[str, Any]:
        return {"type": "charuco", **asdict(self)}

    @classmethod
    def from_json(cls, data: dict[str, Any], source: str = "board spec") -> BoardSpec:
        data = dict(data)
        kind = data.pop("type", "charuco")
        if kind != "charuco":
            raise ConfigError(f"{source}: board type {kind!r} is not supported (charuco)")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"{source}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        try:
            return cls(**data)
        except TypeError as exc:
            raise ConfigError(f"{source}: {exc}") from None

    @classmethod
    def load(cls, path: str | Path) -> BoardSpec:
        """Read a board spec file (JSON, or TOML with the same keys)."""
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"cannot read board spec {path}: {exc.strerror}") from None
        except UnicodeDecodeError:
            raise ConfigError(f"board spec {path} is not a text file (JSON or TOML)") from None
        try:
            if path.suffix == ".toml":
                import tomllib

                data = tomllib.loads(text)
            else:
                data = json.loads(text)
        except ValueError as exc:
            raise ConfigError(f"board spec {path} does not parse: {exc}") from None
        return cls.from_json(data, str(path))
