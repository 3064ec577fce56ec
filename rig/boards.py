"""Calibration board specs (the data both the simulator and the calibration need): ChArUco boards and Kalibr's
AprilGrid.

ChArUco (`BoardSpec`): the board frame is OpenCV's: origin at the outer corner of the first chessboard square, x along
the columns, y along the rows, z into the board (away from the viewer); metres. Corner ids are OpenCV's ChArUco ids
(row-major over the inner corners).

AprilGrid (`AprilGridSpec`): Kalibr's target (aslam_cameras_april GridCalibrationTargetAprilgrid and
kalibr_create_target_pdf): tag_rows x tag_cols AprilTag 36h11 tags of tag_size_m (the black border's outer edge, with
Kalibr's 2-bit black border), tag_spacing x tag_size_m apart, and a black square of the gap's size at every gap
crossing (and round the outside), touching the tag corners diagonally, so that every tag corner is a saddle. The
board frame is Kalibr's: origin at the lower-left corner of tag 0 (the printed sheet's lower-left tag), x to the right
along the columns, y up along the rows, z out of the sheet (towards the viewer); metres. Tag ids run along x, then up:
tag t is in column t % tag_cols, row t // tag_cols. Corner ids are Kalibr's point indices: with 2 * tag_cols points a
row, point r * 2 * tag_cols + c is at x = (c // 2) * (1 + spacing) * size + (c % 2) * size, and y likewise from r; tag
t's corners are, counter-clockwise from its lower-left, base, base + 1, base + 2 * tag_cols + 1, base + 2 * tag_cols
with base = (t // tag_cols) * 4 * tag_cols + (t % tag_cols) * 2.

`load_board(path)` / `board_from_json(data)` read either kind (and Kalibr's target.yaml); `BoardSpec.load` and
`BoardSpec.from_json` do the same, so every `--board FILE` takes both.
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

    def corner_markers(self) -> tuple[np.ndarray, np.ndarray]:
        """What a detector needs to see to return each corner: (markers (Q, 4, 3) float64, every marker's corners in
        the board frame; adjacent (N, 2) int64, the two markers each corner touches, by corner id). A ChArUco corner
        is interpolated from its adjacent markers' homographies."""
        markers = np.asarray(self.opencv_board().getObjPoints(), dtype=np.float64).reshape(-1, 4, 3)
        centres = markers.mean(axis=1)
        corners = self.chessboard_corners()
        distance = np.linalg.norm(corners[:, None, :2] - centres[None, :, :2], axis=2)
        # a corner's two markers sit on its diagonal, half a square's diagonal away; the next are 1.58 squares away
        return markers, np.argsort(distance, axis=1, kind="stable")[:, :2].astype(np.int64)

    def describe(self) -> str:
        """The board in words, for messages: kind, size, square and marker, dictionary, inversion."""
        return (
            f"ChArUco {self.squares_x}x{self.squares_y} squares of {self.square_m * 1000:g} mm, markers "
            f"{self.marker_m * 1000:g} mm, dictionary {self.dictionary}, "
            f"{'inverted' if self.inverted else 'not inverted'}"
        )

    def to_json(self) -> dict[str, Any]:
        return {"type": "charuco", **asdict(self)}

    @classmethod
    def from_json(cls, data: dict[str, Any], source: str = "board spec") -> AnyBoard:
        """A board spec of either kind from its JSON/TOML keys (`board_from_json`): a ChArUco BoardSpec, or an
        AprilGridSpec for `"type": "aprilgrid"` or a Kalibr target (`target_type`)."""
        return board_from_json(data, source)

    @classmethod
    def load(cls, path: str | Path) -> AnyBoard:
        """Read a board spec file of either kind (`load_board`): JSON, TOML, or Kalibr's target.yaml."""
        return load_board(path)


def _charuco_from_json(data: dict[str, Any], source: str) -> BoardSpec:
    known = {f.name for f in fields(BoardSpec)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{source}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    try:
        return BoardSpec(**data)
    except TypeError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


# Kalibr's AprilGrid: the tags' black border is 2 bits wide (kalibr_create_target_pdf's borderBits, the detector's
# blackTagBorder), and the family is AprilTag 36h11 (the only one GridCalibrationTargetAprilgrid decodes).
APRILGRID_BORDER_BITS = 2
APRILGRID_DICTIONARY = "apriltag_36h11"
# Kalibr's target.yaml keys for an AprilGrid, and ours for the same quantities.
KALIBR_APRILGRID_KEYS = {
    "tagCols": "tag_cols",
    "tagRows": "tag_rows",
    "tagSize": "tag_size_m",
    "tagSpacing": "tag_spacing",
}


@dataclass(frozen=True)
class AprilGridSpec:
    """Kalibr's AprilGrid: tag_cols x tag_rows AprilTag 36h11 tags of tag_size_m (metres, outer edge of the black
    border), tag_spacing x tag_size_m apart (Kalibr's tagSpacing: a ratio of tagSize), black squares of that gap at
    every gap crossing; margin_m of white paper round the outermost squares. See the module docstring for the frame and
    the corner ids.

    The default (6 x 4 tags of 40 mm, spacing 0.3: a 324 x 220 mm pattern, 96 corners) is of the sim's ChArUco board's
    size (315 x 210 mm)."""

    tag_cols: int = 6
    tag_rows: int = 4
    tag_size_m: float = 0.04
    tag_spacing: float = 0.3
    margin_m: float = 0.01  # white paper round the pattern (the outermost corner squares)

    def __post_init__(self) -> None:
        problems = _aprilgrid_problems({f.name: getattr(self, f.name) for f in fields(self)}, lambda name: name)
        if problems:
            raise ConfigError("AprilGrid spec: " + "; ".join(problems))
        for name in ("tag_size_m", "tag_spacing", "margin_m"):
            object.__setattr__(self, name, float(getattr(self, name)))

    dictionary = APRILGRID_DICTIONARY
    border_bits = APRILGRID_BORDER_BITS

    @property
    def gap_m(self) -> float:
        """The white gap between neighbouring tags, which is also the side of the black corner squares, metres."""
        return self.tag_spacing * self.tag_size_m

    @property
    def pitch_m(self) -> float:
        """Tag to tag, metres: tag_size_m + gap_m."""
        return self.tag_size_m + self.gap_m

    @property
    def size_m(self) -> tuple[float, float]:
        """(width, height) of the printed pattern, outer corner squares included (no margin), metres."""
        return self.tag_cols * self.pitch_m + self.gap_m, self.tag_rows * self.pitch_m + self.gap_m

    @property
    def sheet_size_m(self) -> tuple[float, float]:
        """(width, height) of the sheet: the pattern and its margin on every side, metres."""
        width_m, height_m = self.size_m
        return width_m + 2 * self.margin_m, height_m + 2 * self.margin_m

    @property
    def tag_count(self) -> int:
        return self.tag_cols * self.tag_rows

    def chessboard_corners(self) -> np.ndarray:
        """(4 * tag_count, 3) float64: every tag corner in the board frame (Kalibr's), indexed by Kalibr's point index
        (named as BoardSpec's method, so the observations code takes either board)."""
        cols, rows = 2 * self.tag_cols, 2 * self.tag_rows
        c, r = np.meshgrid(np.arange(cols), np.arange(rows))
        x = (c // 2) * self.pitch_m + (c % 2) * self.tag_size_m
        y = (r // 2) * self.pitch_m + (r % 2) * self.tag_size_m
        return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1).astype(np.float64)

    def corner_markers(self) -> tuple[np.ndarray, np.ndarray]:
        """As BoardSpec's: (markers (tag_count, 4, 3), every tag's corners in the board frame; adjacent (N, 1), the
        tag each corner belongs to)."""
        ids = self.tag_corner_ids()
        adjacent = np.empty(4 * self.tag_count, np.int64)
        adjacent[ids.ravel()] = np.repeat(np.arange(self.tag_count), 4)
        return self.chessboard_corners()[ids], adjacent[:, None]

    def tag_corner_ids(self) -> np.ndarray:
        """(tag_count, 4) int64: for tag t, the corner ids of OpenCV's four detected marker corners in OpenCV's order
        (clockwise from the top-left of the marker's own image). Kalibr prints each tag turned by 180 degrees from
        OpenCV's marker image (its bits agree with OpenCV's DICT_APRILTAG_36h11 so), so OpenCV's first corner is the
        printed tag's lower-right: corners (lower-right, lower-left, upper-left, upper-right)."""
        t = np.arange(self.tag_count)
        row_points = 2 * self.tag_cols
        base = (t // self.tag_cols) * 2 * row_points + (t % self.tag_cols) * 2
        return np.stack([base + 1, base, base + row_points, base + row_points + 1], axis=1).astype(np.int64)

    def board_to_sheet(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) board-frame points (x, y, metres) -> sheet coordinates (metres from the sheet's top-left, y down)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        top_m = self.tag_rows * self.pitch_m  # the board y of the pattern's top edge
        return np.stack([xy[:, 0] + self.gap_m + self.margin_m, top_m - xy[:, 1] + self.margin_m], axis=1)

    def tag_image(self, tag_id: int) -> np.ndarray:
        """(6 + 2 * border_bits,) ** 2 bool: True where tag `tag_id` is black, as printed (top row first, seen from the
        front): OpenCV's marker image with a 2-bit border, turned by 180 degrees (Kalibr's print)."""
        dictionary = cv2.aruco.getPredefinedDictionary(DICTIONARIES[self.dictionary])
        cells = dictionary.markerSize + 2 * self.border_bits
        marker = cv2.aruco.generateImageMarker(dictionary, int(tag_id), cells, borderBits=self.border_bits)
        return np.rot90(marker < 128, 2)

    def sheet_black_rects_m(self) -> np.ndarray:
        """(K, 4) float64 [x0, y0, x1, y1]: the black ink of the sheet as rectangles that do not overlap (runs of black
        tag cells along each cell row, and the corner squares), in sheet coordinates (metres, y down)."""
        rects = []
        cell = self.tag_size_m / (6 + 2 * self.border_bits)
        for t in range(self.tag_count):
            column, row = t % self.tag_cols, t // self.tag_cols
            # the tag's upper-left corner on the sheet (its board y is the tag's top edge)
            x0, y0 = self.board_to_sheet([[column * self.pitch_m, row * self.pitch_m + self.tag_size_m]])[0]
            black = self.tag_image(t)
            for i, line in enumerate(black):
                padded = np.concatenate([[False], line, [False]]).astype(np.int8)
                starts = np.flatnonzero(np.diff(padded) == 1)
                ends = np.flatnonzero(np.diff(padded) == -1)
                for a, b in zip(starts, ends, strict=True):
                    rects.append([x0 + a * cell, y0 + i * cell, x0 + b * cell, y0 + (i + 1) * cell])
        g = self.gap_m
        for j in range(self.tag_rows + 1):
            for i in range(self.tag_cols + 1):
                # the square whose upper-right corner is the lower-left corner of tag (i, j) (outside the grid too)
                x0, y0 = self.board_to_sheet([[i * self.pitch_m - g, j * self.pitch_m]])[0]
                rects.append([x0, y0, x0 + g, y0 + g])
        return np.asarray(rects, dtype=np.float64)

    def ink_coverage(self, size: tuple[int, int], pixels_per_m: float | None = None) -> np.ndarray:
        """(size[1], size[0]) float32 in [0, 1]: the fraction of each pixel of the sheet covered by black ink
        (`sheet_black_rects_m`, exact areas: edges between pixels are grey). Pixel (i, j) covers [j, j + 1) x
        [i, i + 1) of the sheet scaled by `pixels_per_m`, or, without it, scaled to fill `size` exactly (a texture
        spanning the sheet)."""
        width, height = size
        sheet_w, sheet_h = self.sheet_size_m
        scale = [width / sheet_w, height / sheet_h] if pixels_per_m is None else [pixels_per_m] * 2
        rects = self.sheet_black_rects_m() * np.array(scale * 2)
        ink = np.zeros((height, width), np.float64)
        for x0, y0, x1, y1 in rects:
            rows, row_cover = _pixel_cover(y0, y1, height)
            cols, col_cover = _pixel_cover(x0, x1, width)
            ink[rows, cols] += np.outer(row_cover, col_cover)
        return np.clip(ink, 0.0, 1.0).astype(np.float32)

    def describe(self) -> str:
        """The board in words, for messages."""
        return (
            f"AprilGrid {self.tag_cols}x{self.tag_rows} tags of {self.tag_size_m * 1000:g} mm, spacing "
            f"{self.tag_spacing:g} ({self.gap_m * 1000:g} mm), AprilTag 36h11 with a {self.border_bits}-bit border"
        )

    def to_json(self) -> dict[str, Any]:
        return {"type": "aprilgrid", **asdict(self)}

    def to_kalibr(self) -> dict[str, Any]:
        """Kalibr's target.yaml content for this grid (its margin is not part of Kalibr's format)."""
        return {
            "target_type": "aprilgrid",
            "tagCols": self.tag_cols,
            "tagRows": self.tag_rows,
            "tagSize": self.tag_size_m,
            "tagSpacing": self.tag_spacing,
        }

    def kalibr_yaml(self) -> str:
        """Kalibr's target.yaml text for this grid, commented as Kalibr's template is."""
        return (
            "target_type: 'aprilgrid' #gridtype\n"
            f"tagCols: {self.tag_cols}               #number of apriltags\n"
            f"tagRows: {self.tag_rows}               #number of apriltags\n"
            f"tagSize: {self.tag_size_m!r}           #size of apriltag, edge to edge [m]\n"
            f"tagSpacing: {self.tag_spacing!r}          #ratio of space between tags to tagSize\n"
        )

    @classmethod
    def from_kalibr(cls, data: dict[str, Any], source: str = "target.yaml", margin_m: float = 0.01) -> AprilGridSpec:
        """The grid of a Kalibr target.yaml's content (target_type 'aprilgrid', tagCols, tagRows, tagSize [m],
        tagSpacing [ratio]); ConfigError naming the key that is missing, unknown or wrong, and `source`."""
        target_type = data.get("target_type")
        if target_type != "aprilgrid":
            raise ConfigError(
                f"{source}: Kalibr target_type {target_type!r} is not supported; only 'aprilgrid' (ChArUco boards use "
                "our JSON/TOML spec, see docs/calibration.md)"
            )
        missing = [key for key in KALIBR_APRILGRID_KEYS if key not in data]
        if missing:
            raise ConfigError(
                f"{source}: {', '.join(missing)} missing; Kalibr's AprilGrid target.yaml needs target_type, "
                + ", ".join(KALIBR_APRILGRID_KEYS)
            )
        unknown = sorted(set(data) - set(KALIBR_APRILGRID_KEYS) - {"target_type"})
        if unknown:
            raise ConfigError(
                f"{source}: unknown key(s) {', '.join(unknown)}; an AprilGrid target.yaml has target_type, "
                + ", ".join(KALIBR_APRILGRID_KEYS)
            )
        values = {ours: data[theirs] for theirs, ours in KALIBR_APRILGRID_KEYS.items()}
        theirs_of = {ours: theirs for theirs, ours in KALIBR_APRILGRID_KEYS.items()}
        problems = _aprilgrid_problems(values, lambda name: theirs_of[name])
        if problems:
            raise ConfigError(f"{source}: " + "; ".join(problems))
        return cls(**values, margin_m=margin_m)


def _pixel_cover(a: float, b: float, n: int) -> tuple[slice, np.ndarray]:
    """The pixels (pixel i covers [i, i + 1), 0 <= i < n) that [a, b] touches, and how much of each it covers."""
    first, last = max(int(np.floor(a)), 0), min(int(np.ceil(b)), n)
    i = np.arange(first, last)
    return slice(first, last), np.clip(np.minimum(b, i + 1) - np.maximum(a, i), 0.0, 1.0)


def _aprilgrid_problems(values: dict[str, Any], key: Any) -> list[str]:
    """What is wrong with an AprilGrid's values (by our field name; margin_m optional), each named by key(field)."""
    problems = []
    for name in ("tag_cols", "tag_rows"):
        value = values[name]
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            problems.append(f"{key(name)} must be a whole number of tags >= 1, got {value!r}")
    limits = {
        "tag_size_m": ("> 0 (metres)", 0.0, np.inf),
        "tag_spacing": ("> 0 and <= 1 (a ratio of the tag size)", 0.0, 1.0),
        "margin_m": (">= 0 (metres)", -np.finfo(float).tiny, np.inf),
    }
    for name, (rule, low, high) in limits.items():
        if name not in values:
            continue
        value = values[name]
        number = not isinstance(value, bool) and isinstance(value, int | float)
        if not number or not low < value <= high:
            problems.append(f"{key(name)} must be a number {rule}, got {value!r}")
    if not problems:
        count = values["tag_cols"] * values["tag_rows"]
        capacity = cv2.aruco.getPredefinedDictionary(DICTIONARIES[APRILGRID_DICTIONARY]).bytesList.shape[0]
        if count < 2:
            problems.append(f"{key('tag_cols')} x {key('tag_rows')}: a grid needs at least 2 tags, got {count}")
        elif count > capacity:
            problems.append(f"{count} tags: AprilTag 36h11 has {capacity} ids (tags 0..{capacity - 1})")
    return problems


AnyBoard = BoardSpec | AprilGridSpec


def board_from_json(data: Any, source: str = "board spec") -> AnyBoard:
    """A board spec of either kind from a parsed spec file: our keys (`"type": "charuco"`, the default, or
    `"aprilgrid"`), or Kalibr's target.yaml keys (`target_type: 'aprilgrid'`). ConfigError naming `source` otherwise."""
    if not isinstance(data, dict):
        raise ConfigError(
            f"{source}: a board spec is a table of keys (JSON object / TOML / YAML mapping), got {type(data).__name__}"
        )
    data = dict(data)
    if "target_type" in data:
        return AprilGridSpec.from_kalibr(data, source)
    kind = data.pop("type", "charuco")
    if kind == "charuco":
        return _charuco_from_json(data, source)
    if kind == "aprilgrid":
        known = [f.name for f in fields(AprilGridSpec)]
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ConfigError(f"{source}: unknown key(s) {', '.join(unknown)}; an AprilGrid has {', '.join(known)}")
        missing = [name for name in known if name not in data and name != "margin_m"]
        if missing:
            raise ConfigError(f"{source}: {', '.join(missing)} missing; an AprilGrid spec needs {', '.join(known[:4])}")
        problems = _aprilgrid_problems({"margin_m": 0.01, **data}, lambda name: name)
        if problems:
            raise ConfigError(f"{source}: " + "; ".join(problems))
        return AprilGridSpec(**data)
    raise ConfigError(f"{source}: board type {kind!r} is not supported (charuco or aprilgrid)")


def load_board(path: str | Path) -> AnyBoard:
    """Read a board spec file: JSON, TOML (.toml) or YAML (.yaml/.yml, e.g. Kalibr's target.yaml) with the keys of
    `board_from_json`. ConfigError naming the file (and the line, for a parse error) when it cannot be used."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read board spec {path}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"board spec {path} is not a text file (JSON, TOML or YAML)") from None
    suffix = path.suffix.lower()
    try:
        if suffix == ".toml":
            import tomllib

            data = tomllib.loads(text)
        elif suffix in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
    except ValueError as exc:
        raise ConfigError(f"board spec {path} does not parse: {exc}") from None
    except Exception as exc:  # yaml.YAMLError (imported lazily): its text has the line and column
        if type(exc).__module__.startswith("yaml"):
            raise ConfigError(f"board spec {path} does not parse as YAML: {' '.join(str(exc).split())}") from None
        raise
    return board_from_json(data, str(path))
