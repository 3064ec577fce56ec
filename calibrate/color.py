"""Per-camera colour calibration from the ChArUco board's black and white areas: gain and offset per BGR channel that
map each camera's values onto a reference camera's.

Model (the sim's sensor, docs/sim.md "Sensor"): a camera records `value = gain * min(exposure * ideal, 1) + offset`
per channel, in [0, 1] units. Between two cameras seeing the same (unsaturated) surface, value_ref = g * value_cam + o
per channel with g = g_ref / g_cam and o = o_ref - g * o_cam; `fit_gain_offset` estimates (g, o) by least squares over
corresponding board squares, `apply_color_correction` applies them to 8-bit images.

Sampling (`square_samples`): the board's layout (`board_layout`: drawn from the board's exact geometry, inverted when
`spec.inverted`) is mapped into the image by the homography from the detected corners. In OpenCV's layout the
squares without a marker are the dark ones (the top-left square is dark; the markers sit in the light squares). Every
square contributes one sample of its own colour: the pixels of that colour in the square, eroded by `ERODE_PX` image
pixels away from every colour edge (for a plain square its interior, for a marker square the ring around the marker
and the marker's light cells). A square is sampled only if all of its neighbouring inner corners were detected (so
nothing is extrapolated beyond the seen board).

The layout is not OpenCV's `CharucoBoard.generateImage`: that fails an assertion (cv2.error ... roi) for some sizes
(60, 130, 200, ... px per square, every 70, for the 9x6 35/26 mm calibration board; measured on OpenCV 5.1) because it
takes every marker's side from its x scale and rounds each marker's origin and side separately, so where the marker
zone's y scale is smaller than its x scale (its two ends are rounded independently) the last row's markers end one
pixel below the zone. It also snaps every marker to whole pixels, up to a pixel off the printed geometry.

Robust mean: the grouped (interpolated) median per channel of the 8-bit values. It is insensitive to stray edge pixels,
continuous (not quantised to grey levels) and unaffected by clipping at 0 or 255 as long as fewer than half the pixels
clip. Dark squares of a camera with a negative offset clip more than that (the sim's black is ~10 grey levels, offsets
reach -9): then the level is the mean of a Gaussian censored at 0, fitted to two quantiles of the unclipped part, up to
MAX_CLIPPED_FRACTION clipped; beyond that (or a white level above 255) the channel is not measurable and is NaN.
"""

from __future__ import annotations

from collections.abc import Mapping
from statistics import NormalDist
from typing import Any

import cv2
import numpy as np

from calibrate.detect import MIN_CORNERS_FOR_A_BOARD, BoardDetection
from rig.boards import BoardSpec
from rig.errors import ColorCalibrationError

ERODE_PX = 2  # image pixels kept clear of every colour edge (render blur, homography and lens-distortion error)
MIN_PIXELS_PER_SQUARE = 12  # fewer pure pixels than this: the square is not sampled
TEMPLATE_OVERSAMPLING = 3  # layout template pixels per image pixel (across one square)
MAX_CLIPPED_FRACTION = 0.85  # a square channel with more of its pixels at 0 or 255 is not measurable
MIN_LEVEL_SPREAD = 0.2  # [0, 1] units: black and white must differ by this much in a channel to fit gain and offset
MODEL = "gain_offset"


def square_colors(spec: BoardSpec) -> np.ndarray:
    """(squares_y, squares_x) bool: True where the square is light (white) as printed (inversion applied).

    The squares holding a marker are the light ones (OpenCV's layout)."""
    light = np.zeros((spec.squares_y, spec.squares_x), bool)
    for (column, row), _ in _marker_squares(spec).items():
        light[row, column] = True
    return ~light if spec.inverted else light


def _marker_squares(spec: BoardSpec) -> dict[tuple[int, int], int]:
    """(column, row) of each square holding a marker -> the marker's id (from OpenCV's board geometry)."""
    board = spec.opencv_board()
    squares = {}
    for marker_id, corners in zip(np.asarray(board.getIds()).ravel(), board.getObjPoints(), strict=True):
        centre = np.asarray(corners, np.float64).reshape(4, 3)[:, :2].mean(axis=0)
        column, row = (centre // spec.square_m).astype(int)
        squares[(int(column), int(row))] = int(marker_id)
    return squares


def board_layout(spec: BoardSpec, px_per_square: int) -> np.ndarray:
    """(squares_y * p, squares_x * p) uint8 layout of the chessboard area as printed (0 dark, 255 light), p pixels a
    square; inversion applied. Every pixel has the colour of the board at its centre, board point
    ((u + 0.5, v + 0.5) * square_m / p), from the exact geometry: markers of marker_m centred in their squares, each
    of markerSize + 2 cells (a one-cell black border), as `calibrate.targets` prints them. Any p >= 1 works."""
    p = int(px_per_square)
    if p < 1:
        raise ValueError(f"board_layout needs at least 1 pixel per square, got {px_per_square}")
    dictionary = spec.opencv_board().getDictionary()
    cells = dictionary.markerSize + 2
    # table[row, column, cell_y, cell_x]: 255 light, 0 dark; cell index `cells` is the square outside its marker.
    table = np.zeros((spec.squares_y, spec.squares_x, cells + 1, cells + 1), np.uint8)
    for (column, row), marker_id in _marker_squares(spec).items():
        table[row, column] = 255
        table[row, column, :cells, :cells] = cv2.aruco.generateImageMarker(dictionary, marker_id, cells, borderBits=1)

    def along(squares: int) -> tuple[np.ndarray, np.ndarray]:
        """Per pixel along one axis: (square index, marker cell index or `cells` outside the marker)."""
        centres = (np.arange(squares * p) + 0.5) / p  # pixel centres, in squares
        square = np.floor(centres).astype(np.intp)
        offset = ((centres - square) * spec.square_m - (spec.square_m - spec.marker_m) / 2) / spec.marker_m * cells
        cell = np.floor(offset).astype(np.intp)
        cell[(cell < 0) | (cell >= cells)] = cells
        return square, cell

    row, cell_y = along(spec.squares_y)
    column, cell_x = along(spec.squares_x)
    image = table[row[:, None], column[None, :], cell_y[:, None], cell_x[None, :]]
    return 255 - image if spec.inverted else image


def _sampled_squares(spec: BoardSpec, ids: np.ndarray) -> np.ndarray:
    """(squares_y, squares_x) bool: squares all of whose neighbouring inner corners are among `ids`."""
    nx, ny = spec.squares_x - 1, spec.squares_y - 1  # inner corners per row, rows of inner corners
    seen = np.zeros((ny, nx), bool)
    ids = ids[(ids >= 0) & (ids < nx * ny)]
    seen.flat[ids] = True
    # Square (r, c) has inner corners (r-1..r, c-1..c) where they exist; pad with True outside the inner grid.
    padded = np.ones((ny + 2, nx + 2), bool)
    padded[1:-1, 1:-1] = seen
    return padded[:-1, :-1] & padded[:-1, 1:] & padded[1:, :-1] & padded[1:, 1:]


def _grouped_quantile(counts: np.ndarray, cumulative: np.ndarray, p: float) -> float:
    """Interpolated `p` quantile of 8-bit data given its level `counts` (256,) and their cumulative sum, grey levels."""
    target = p * cumulative[-1]
    k = int(np.searchsorted(cumulative, target))  # first level whose cumulative count reaches the target
    below = cumulative[k] - counts[k]
    # Level k stands for [k - 0.5, k + 0.5) (the sensor rounds); interpolate inside it.
    return k - 0.5 + (target - below) / counts[k]


def _robust_level(values: np.ndarray) -> float:
    """Robust level of uint8 `values` (N,) of one uniform surface, grey levels (continuous, not quantised).

    The interpolated median while fewer than half the values clip (at 0 or 255); when up to MAX_CLIPPED_FRACTION
    clip, the mean of a Gaussian censored there, from two interpolated quantiles of the unclipped part; else NaN."""
    counts = np.bincount(values, minlength=256).astype(np.float64)
    cumulative = np.cumsum(counts)
    n = cumulative[-1]
    low, high = counts[0] / n, counts[255] / n
    if low < 0.5 and high < 0.5:
        return _grouped_quantile(counts, cumulative, 0.5)
    if (low >= 0.5 and high >= 0.5) or max(low, high) > MAX_CLIPPED_FRACTION:
        return float("nan")
    # Two quantiles within the unclipped part, on the side away from the clipping.
    a, b = (low + (1 - low) / 3, low + 2 * (1 - low) / 3) if low >= 0.5 else ((1 - high) / 3, 2 * (1 - high) / 3)
    qa, qb = _grouped_quantile(counts, cumulative, a), _grouped_quantile(counts, cumulative, b)
    za, zb = NormalDist().inv_cdf(a), NormalDist().inv_cdf(b)
    sigma = (qb - qa) / (zb - za)
    return qa - sigma * za


def square_samples(
    image: np.ndarray, detection: BoardDetection, spec: BoardSpec, view: str = "image"
) -> tuple[np.ndarray, np.ndarray]:
    """Robust BGR levels of the board's dark and light squares in one image.

    image: (H, W, 3) uint8 BGR; detection: `calibrate.detect.detect_board(image, spec)`; view names the image in errors.
    Returns (black (K, 3), white (M, 3)) float64 in [0, 1] units: one row per dark / light square of the board, in
    row-major square order (K + M = squares_x * squares_y, the same rows for every camera, so rows correspond across
    cameras); a row is NaN where the square was not sampled (not fully seen, too few pure pixels) and a single
    channel is NaN where it clips (more than MAX_CLIPPED_FRACTION of the pixels at 0 or 255).
    Raises ColorCalibrationError (naming `view`) when the board was not detected.
    """
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"{view}: square_samples needs an (H, W, 3) uint8 BGR image, got {image.dtype} {image.shape}")
    if len(detection) < MIN_CORNERS_FOR_A_BOARD:
        raise ColorCalibrationError(
            f"{view}: the calibration board was not detected ({len(detection)} corners, at least "
            f"{MIN_CORNERS_FOR_A_BOARD} needed) so its colours cannot be sampled"
        )
    height, width = image.shape[:2]
    board_xy = spec.chessboard_corners()[detection.ids, :2]
    # Scale: the median distance between neighbouring detected corners, image pixels per square.
    spacing = np.linalg.norm(np.diff(detection.corners, axis=0), axis=1) / np.maximum(
        np.linalg.norm(np.diff(board_xy, axis=0), axis=1) / spec.square_m, 1e-9
    )
    px_per_square = int(np.clip(np.ceil(np.median(spacing) * TEMPLATE_OVERSAMPLING), 16, 1024))
    template = board_layout(spec, px_per_square)
    # Template pixel (u, v) has its centre at board (u + 0.5, v + 0.5) * square_m / px_per_square.
    template_xy = board_xy * (px_per_square / spec.square_m) - 0.5
    H, _ = cv2.findHomography(template_xy, detection.corners, 0)
    if H is None:
        raise ColorCalibrationError(f"{view}: no homography from the {len(detection)} detected board corners")

    colors = square_colors(spec)
    sampled = _sampled_squares(spec, detection.ids)
    square_index = np.arange(spec.squares_x * spec.squares_y, dtype=np.float32).reshape(colors.shape)
    index_template = np.kron(square_index, np.ones((px_per_square, px_per_square), np.float32))
    light = template > 127
    own_color = light == np.kron(colors, np.ones((px_per_square, px_per_square), bool))
    index_template[~own_color] = -1  # pixels of the other colour (marker cells) belong to no sample

    warp = {"dsize": (width, height), "flags": cv2.INTER_NEAREST, "borderMode": cv2.BORDER_CONSTANT}
    index_image = cv2.warpPerspective(index_template, H, borderValue=-1, **warp)
    light_image = cv2.warpPerspective(light.astype(np.uint8), H, borderValue=2, **warp)  # 2: off the board
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * ERODE_PX + 1, 2 * ERODE_PX + 1))
    pure = np.zeros((height, width), bool)
    for level in (0, 1):
        pure |= cv2.erode((light_image == level).astype(np.uint8), kernel, borderValue=0).astype(bool)
    labels = np.where(pure, index_image, -1).astype(np.int32)

    black, white = [], []
    flat_labels = labels.ravel()
    order = np.argsort(flat_labels, kind="stable")
    sorted_labels = flat_labels[order]
    pixels = image.reshape(-1, 3)
    for index in range(colors.size):
        row = np.full(3, np.nan)
        if sampled.flat[index]:
            lo, hi = np.searchsorted(sorted_labels, [index, index + 1])
            if hi - lo >= MIN_PIXELS_PER_SQUARE:
                values = pixels[order[lo:hi]]
                row = np.array([_robust_level(values[:, ch]) for ch in range(3)]) / 255.0
        (white if colors.flat[index] else black).append(row)
    return np.array(black).reshape(-1, 3), np.array(white).reshape(-1, 3)


def _pairs(cam: tuple[np.ndarray, np.ndarray], ref: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) camera and reference levels of the squares both sampled (black rows then white rows)."""
    x = np.concatenate([np.asarray(cam[0], float).reshape(-1, 3), np.asarray(cam[1], float).reshape(-1, 3)])
    y = np.concatenate([np.asarray(ref[0], float).reshape(-1, 3), np.asarray(ref[1], float).reshape(-1, 3)])
    if x.shape != y.shape:
        raise ValueError(f"samples of different boards: {x.shape[0]} squares vs {y.shape[0]} for the reference")
    return x, y


def fit_gain_offset(
    samples_by_camera: Mapping[Any, tuple[np.ndarray, np.ndarray]], reference: str
) -> dict[Any, dict[str, list[float]]]:
    """Per camera and BGR channel, (gain, offset) with value_ref ~ gain * value_cam + offset, [0, 1] units.

    samples_by_camera: view -> (black (K, 3), white (M, 3)) from `square_samples` (rows correspond across cameras;
    NaN entries are skipped). reference: the view (or its string) all cameras are mapped onto (gain 1, offset 0).
    Least squares per channel over the squares sampled in both the camera and the reference; needs black and white
    squares in every channel (levels at least MIN_LEVEL_SPREAD apart). Returns view -> {"gain_bgr": [3],
    "offset_bgr": [3]}, keyed as given. Raises ColorCalibrationError naming the view and channel otherwise.
    """
    by_name = {str(view): view for view in samples_by_camera}
    if str(reference) not in by_name:
        raise ColorCalibrationError(f"reference camera {reference} has no colour samples (have {sorted(by_name)})")
    ref_samples = samples_by_camera[by_name[str(reference)]]
    result: dict[Any, dict[str, list[float]]] = {}
    for view, samples in samples_by_camera.items():
        x, y = _pairs(samples, ref_samples)
        gain, offset = np.ones(3), np.zeros(3)
        if str(view) != str(reference):
            for ch in range(3):
                ok = np.isfinite(x[:, ch]) & np.isfinite(y[:, ch])
                xs, ys = x[ok, ch], y[ok, ch]
                if xs.size < 2 or np.ptp(xs) < MIN_LEVEL_SPREAD or np.ptp(ys) < MIN_LEVEL_SPREAD:
                    raise ColorCalibrationError(
                        f"{view}: channel {'BGR'[ch]} has no black and white squares measured in both it and the "
                        f"reference {reference} ({xs.size} squares; a level clips or the board was not seen)"
                    )
                A = np.stack([xs, np.ones_like(xs)], axis=1)
                (gain[ch], offset[ch]), *_ = np.linalg.lstsq(A, ys, rcond=None)
        result[view] = {"gain_bgr": gain.tolist(), "offset_bgr": offset.tolist()}
    return result


def apply_color_correction(image: np.ndarray, correction: Mapping[str, Any]) -> np.ndarray:
    """(H, W, 3) uint8 BGR corrected: value' = gain * value + offset per channel ([0, 1] units), clipped and rounded.

    correction: {"gain_bgr": [3], "offset_bgr": [3]} (one camera's entry of `fit_gain_offset` / the calibration)."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"apply_color_correction needs an (H, W, 3) uint8 BGR image, got {image.dtype} {image.shape}")
    gain = np.asarray(correction["gain_bgr"], np.float32).reshape(3)
    offset = np.asarray(correction["offset_bgr"], np.float32).reshape(3) * np.float32(255.0)
    out = image.astype(np.float32) * gain + offset
    np.clip(np.rint(out, out=out), 0, 255, out=out)
    return out.astype(np.uint8)


def color_json(corrections: Mapping[Any, Mapping[str, Any]], reference: str) -> dict[str, Any]:
    """The calibration.json `color` entry: {"reference": view, "model": "gain_offset", "cameras": {view: {...}}}."""
    return {
        "reference": str(reference),
        "model": MODEL,
        "cameras": {
            str(view): {
                "gain_bgr": [float(g) for g in c["gain_bgr"]],
                "offset_bgr": [float(o) for o in c["offset_bgr"]],
            }
            for view, c in corrections.items()
        },
    }
