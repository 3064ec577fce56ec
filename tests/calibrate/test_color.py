"""Colour calibration from the board's black and white squares, against the sim's per-camera colour truth."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from calibrate.color import (
    ERODE_PX,
    apply_color_correction,
    board_layout,
    color_json,
    fit_gain_offset,
    square_colors,
    square_samples,
)
from calibrate.detect import BoardDetection, detect_board
from rig.boards import CALIBRATION_BOARD, BoardSpec
from rig.errors import ColorCalibrationError
from sim.board import board_texture
from sim.rig import build_sim_rig
from tests.conftest import small_config

SPEC = BoardSpec()  # the sim's board scene uses the default spec (sim/board.py make_board_scene)
REFERENCE = "r1c1"
# Exposure 0.85: the sim's white squares record ~230 grey levels at exposure 1, so any camera with a colour gain above
# 255 / 230 = 1.11 (1.4 sigma at a jitter of 0.08) clips its whites and cannot be calibrated (see the clipping test).
JITTER = {"color_gain_jitter": 0.08, "color_offset_jitter": 0.02}
# Tolerances. Per square the robust level of ~100-500 pixels has an error of ~0.1-0.2 grey levels (read noise 1.5 plus
# shot noise ~1.7 at white, median efficiency), ~0.05 grey levels over the ~17 squares of each colour; the 8-bit
# rounding is dithered by that noise and the interpolated median is continuous, so it adds no 0.5-level step. What
# remains is the scene itself: the board's specular term (0.02) makes the ideal black level differ by up to 0.6 grey
# levels between these cameras (measured, 9.95 .. 10.57) and white by ~0.5 (195.7 .. 196.4 of ~196), which a
# gain/offset fit turns into <= ~(0.6 + 0.5) / 186 = 0.6 % of gain and <= ~1 grey level of offset.
# Measured (seeded): |gain error| <= 0.10 %, |offset error| <= 0.45 grey levels.
GAIN_TOL = 0.006
OFFSET_TOL = 1.0 / 255


def _capture(sim: dict) -> tuple[dict, dict]:
    """(view -> (H, W, 3) uint8 image, view -> SimCameraTruth) of the board through a 2x3 640x480 sim rig."""
    config = small_config(rows=2, cols=3, width=640, height=480, sim=sim)
    with build_sim_rig(config, "board") as devices:
        frames = [s.wait(30) for s in [c.trigger() for c in devices.cameras.values()]]
        images = {str(view): frame.image for view, frame in zip(devices.cameras, frames, strict=True)}
        truth = {str(view): devices.ground_truth.array.cameras[view] for view in devices.cameras}
    return images, truth


@pytest.fixture(scope="module")
def captured() -> tuple[dict, dict, dict]:
    images, truth = _capture({**JITTER, "exposure": 0.85})
    detections = {view: detect_board(image, SPEC) for view, image in images.items()}
    samples = {view: square_samples(images[view], detections[view], SPEC, view) for view in images}
    return images, truth, {"detections": detections, "samples": samples}


def test_square_layout_plain_squares_are_dark_and_inversion_swaps() -> None:
    colors = square_colors(SPEC)
    assert colors.shape == (SPEC.squares_y, SPEC.squares_x)
    assert not colors[0, 0] and colors[0, 1]  # OpenCV's layout: top-left square dark, markers in the light squares
    board = SPEC.opencv_board().generateImage((SPEC.squares_x * 100, SPEC.squares_y * 100), marginSize=0, borderBits=1)
    centres = board[50::100, 50::100]
    assert (centres[~colors] == 0).all()  # dark squares carry no marker: their centre is dark
    inverted = BoardSpec(inverted=True)
    np.testing.assert_array_equal(square_colors(inverted), ~colors)


def test_square_samples_shapes_and_levels(captured) -> None:
    _, truth, data = captured
    n_dark = int((~square_colors(SPEC)).sum())
    for view, (black, white) in data["samples"].items():
        assert black.shape == (n_dark, 3) and white.shape == (SPEC.squares_x * SPEC.squares_y - n_dark, 3)
        assert np.isfinite(black).all(axis=1).sum() >= 10 and np.isfinite(white).all(axis=1).sum() >= 10, view
        # ideal level = (value - offset) / gain: the same board for every camera, black ~10, white ~196 grey levels
        t = truth[view]
        ideal_black = (np.nanmedian(black, axis=0) - t.color_offset) / t.color_gain * 255
        ideal_white = (np.nanmedian(white, axis=0) - t.color_offset) / t.color_gain * 255
        assert np.all(np.abs(ideal_black - 10.2) < 1.0) and np.all(np.abs(ideal_white - 196.0) < 1.5), view


def test_fit_recovers_the_relative_gain_and_offset(captured) -> None:
    _, truth, data = captured
    fit = fit_gain_offset(data["samples"], REFERENCE)
    assert set(fit) == set(truth)
    g_ref, o_ref = truth[REFERENCE].color_gain, truth[REFERENCE].color_offset
    gain_errors, offset_errors = [], []
    for view, correction in fit.items():
        expected_gain = g_ref / truth[view].color_gain
        expected_offset = o_ref - expected_gain * truth[view].color_offset
        gain_errors.append(np.asarray(correction["gain_bgr"]) - expected_gain)
        offset_errors.append(np.asarray(correction["offset_bgr"]) - expected_offset)
    gain_errors, offset_errors = np.abs(gain_errors), np.abs(offset_errors)
    print(f"max |gain error| {gain_errors.max():.5f}, max |offset error| {offset_errors.max() * 255:.3f} grey levels")
    assert gain_errors.max() < GAIN_TOL and offset_errors.max() < OFFSET_TOL
    np.testing.assert_array_equal(fit[REFERENCE]["gain_bgr"], [1, 1, 1])  # the reference maps onto itself


def test_corrected_cameras_agree(captured) -> None:
    """Spread across cameras (max - min) of the mean black and white square levels, per channel, before and after."""
    images, _, data = captured
    fit = fit_gain_offset(data["samples"], REFERENCE)
    corrected = {
        view: square_samples(apply_color_correction(images[view], fit[view]), data["detections"][view], SPEC, view)
        for view in images
    }

    def spread(samples: dict) -> np.ndarray:
        levels = np.array([[np.nanmean(black, axis=0), np.nanmean(white, axis=0)] for black, white in samples.values()])
        return np.ptp(levels, axis=0) * 255  # (2 levels, 3 channels), grey levels

    before, after = spread(data["samples"]), spread(corrected)
    print(f"spread before (black, white) x BGR:\n{before.round(2)}\nafter:\n{after.round(2)}")
    assert before.max() > 20  # the jitter makes the cameras disagree by tens of grey levels
    assert after.max() < 2.0 and after.max() < before.max() / 20


def test_saturated_whites_are_an_error_naming_the_view() -> None:
    """At exposure 1 a camera with colour gain > 1.11 clips its whites at 255: that channel cannot be fitted."""
    images, truth = _capture(JITTER)
    samples = {view: square_samples(image, detect_board(image, SPEC), SPEC, view) for view, image in images.items()}
    clipped = [view for view, t in truth.items() if (t.color_gain * 230 > 262).any()]  # clearly saturated
    assert clipped, "this seed should have a camera that clips"
    for view in clipped:
        assert np.isnan(samples[view][1]).any()
    reference = next(view for view in truth if view not in clipped)
    with pytest.raises(ColorCalibrationError, match=f"({'|'.join(clipped)}).*channel"):
        fit_gain_offset(samples, reference)


def test_no_board_is_a_clear_error_naming_the_view() -> None:
    blank = np.full((480, 640, 3), 128, np.uint8)
    detection = detect_board(blank, SPEC)
    with pytest.raises(ColorCalibrationError, match=r"r0c2.*not detected"):
        square_samples(blank, detection, SPEC, "r0c2")
    with pytest.raises(ColorCalibrationError, match="reference camera r9c9"):
        fit_gain_offset({"r0c0": (np.zeros((17, 3)), np.ones((18, 3)))}, "r9c9")


def test_apply_color_correction_rounds_and_clips() -> None:
    image = np.array([[[0, 100, 250]]], np.uint8)
    np.testing.assert_array_equal(
        apply_color_correction(image, {"gain_bgr": [1, 1, 1], "offset_bgr": [0, 0, 0]}), image
    )
    out = apply_color_correction(image, {"gain_bgr": [1.0, 0.5, 1.1], "offset_bgr": [-1 / 255, 0.3 / 255, 0.0]})
    assert out.dtype == np.uint8
    np.testing.assert_array_equal(out, [[[0, 50, 255]]])  # -1 clips to 0, 50.3 rounds to 50, 275 clips to 255
    with pytest.raises(ValueError, match="uint8"):
        apply_color_correction(image.astype(np.float32), {"gain_bgr": [1, 1, 1], "offset_bgr": [0, 0, 0]})


def test_color_json_is_the_calibration_entry(captured) -> None:
    fit = fit_gain_offset(captured[2]["samples"], REFERENCE)
    entry = json.loads(json.dumps(color_json(fit, REFERENCE)))
    assert entry["reference"] == REFERENCE and entry["model"] == "gain_offset"
    assert set(entry["cameras"]) == set(fit)
    assert all(len(c["gain_bgr"]) == 3 and len(c["offset_bgr"]) == 3 for c in entry["cameras"].values())


# Boards for the layout sweep: the calibration board, the default, inverted, other dictionaries and odd/even sizes.
LAYOUT_BOARDS = [
    BoardSpec(**CALIBRATION_BOARD),
    BoardSpec(),
    BoardSpec(inverted=True),
    BoardSpec(squares_x=5, squares_y=8, square_m=0.04, marker_m=0.03, dictionary="5x5_1000"),
    BoardSpec(squares_x=11, squares_y=7, square_m=0.02, marker_m=0.015, dictionary="4x4_1000"),
    BoardSpec(squares_x=6, squares_y=5, square_m=0.05, marker_m=0.037, dictionary="apriltag_25h9"),
]


def _opencv_layout(spec: BoardSpec, px_per_square: int) -> np.ndarray:
    """OpenCV's drawing of the board sampled at the layout's pixel centres: generateImage at k times the size (the
    first odd k for which it does not assert), its pixel k*u + (k-1)/2 centred on the layout's pixel u."""
    board = spec.opencv_board()
    for k in (1, 3, 5, 7):
        size = (spec.squares_x * k * px_per_square, spec.squares_y * k * px_per_square)
        try:
            image = board.generateImage(size, marginSize=0, borderBits=1)[(k - 1) // 2 :: k, (k - 1) // 2 :: k]
        except cv2.error:
            continue
        return 255 - image if spec.inverted else image
    raise AssertionError(f"OpenCV draws {spec} at none of 1, 3, 5, 7 x {px_per_square} px per square")


def _board_id(spec: BoardSpec) -> str:
    return f"{spec.squares_x}x{spec.squares_y}-{spec.dictionary}{'-inverted' if spec.inverted else ''}"


@pytest.mark.parametrize("spec", LAYOUT_BOARDS, ids=_board_id)
def test_board_layout_agrees_with_opencv_at_every_size(spec: BoardSpec) -> None:
    """Every size from 8 to 160 px per square and the calibration board's failing ones above: the layout differs from
    OpenCV's drawing only within 2 px of one of its own colour edges. OpenCV rounds each marker's origin and side to
    whole pixels (<= 0.5 px each) and resizes the marker's cells by nearest neighbour (<= 0.5 px a cell edge), so its
    edges lie up to 1.5 px from the true ones; anything farther would be a wrong square, marker or cell."""
    near_edge = np.ones((5, 5), np.uint8)
    for px_per_square in [*range(8, 161), 200, 270, 340]:
        layout = board_layout(spec, px_per_square)
        assert layout.shape == (spec.squares_y * px_per_square, spec.squares_x * px_per_square)
        assert layout.dtype == np.uint8 and set(np.unique(layout)) <= {0, 255}
        edges = cv2.morphologyEx(layout, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
        allowed = cv2.dilate(edges.astype(np.uint8), near_edge) > 0
        wrong = (layout != _opencv_layout(spec, px_per_square)) & ~allowed
        assert not wrong.any(), f"{px_per_square} px per square: {int(wrong.sum())} pixels off OpenCV's layout"


def test_board_layout_is_the_exact_geometry() -> None:
    """At 140 px per square the calibration board's edges fall on pixel edges (4 px/mm: 18 px margin around a 104 px
    marker of 8 cells of 13 px), so the layout must equal the geometry pixel for pixel."""
    spec = BoardSpec(**CALIBRATION_BOARD)
    layout = board_layout(spec, 140)
    dictionary = spec.opencv_board().getDictionary()
    colors = square_colors(spec)
    ids = iter(np.asarray(spec.opencv_board().getIds()).ravel())
    for row in range(spec.squares_y):
        for column in range(spec.squares_x):
            square = layout[row * 140 : (row + 1) * 140, column * 140 : (column + 1) * 140]
            if not colors[row, column]:
                assert (square == 0).all(), (row, column)
                continue
            bits = cv2.aruco.generateImageMarker(dictionary, int(next(ids)), 8, borderBits=1)
            expected = np.full((140, 140), 255, np.uint8)
            expected[18:122, 18:122] = np.kron(bits, np.ones((13, 13), np.uint8))
            np.testing.assert_array_equal(square, expected, err_msg=f"square ({row}, {column})")


@pytest.mark.parametrize("template_px_per_square", [60, 130, 61, 129])
def test_square_samples_on_the_calibration_board_at_every_scale(template_px_per_square: int) -> None:
    """The calibration board (9x6, 35/26 mm) seen at (p - 0.5) / 3 image px per square, so that square_samples draws
    its layout at p px per square: 60 and 130 are sizes at which OpenCV's generateImage asserts (the crash of
    `rig calibrate solve` on the default sim calibration). The image is the sim's printed texture (OpenCV's drawing at
    210 px per square) warped to that scale, noise-free: every square is sampled at the texture's exact levels."""
    spec = BoardSpec(**CALIBRATION_BOARD)
    texture_px_per_m = 6000.0
    texture = np.rint(board_texture(spec, texture_px_per_m)[..., 0] * 255).astype(np.uint8)
    image_px_per_m = (template_px_per_square - 0.5) / 3 / spec.square_m
    origin = np.array([40.0, 30.0])  # image position of the board frame's origin
    # image pixel (u, v) -> board (u, v) - origin) / image_px_per_m -> texture pixel (board + margin) * 6000 - 0.5
    scale = texture_px_per_m / image_px_per_m
    shift = (spec.margin_m - origin / image_px_per_m) * texture_px_per_m - 0.5
    to_texture = np.array([[scale, 0, shift[0]], [0, scale, shift[1]]])
    width = int(origin[0] * 2 + spec.size_m[0] * image_px_per_m)
    height = int(origin[1] * 2 + spec.size_m[1] * image_px_per_m)
    gray = cv2.warpAffine(
        texture, to_texture, (width, height), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderValue=255
    )
    image = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
    board_xy = spec.chessboard_corners()[:, :2]
    ids = np.arange(len(board_xy), dtype=np.int32)
    detection = BoardDetection(ids, origin + board_xy * image_px_per_m, 0, False, (width, height))

    black, white = square_samples(image, detection, spec, "r0c0")

    black_level, white_level = np.rint(0.04 * 255), np.rint(0.9 * 255)  # the texture's albedo, 8-bit
    black_level, white_level = np.rint(0.04 * 255), np.rint(0.9 * 255)  # the texture's albedo, 8-bit
    assert np.isfinite(black).all()  # every dark square sampled (all corners "detected")
    np.testing.assert_allclose(black * 255, black_level, atol=0.5)
    # A light square's pure pixels are the ring around its marker (4.5 mm) and the marker's light cells (3.25 mm),
    # eroded by ERODE_PX from both edges: at ~20 px per square (2.6 px ring, 1.9 px cells) nothing is left, so no light
    # square can be sampled; at ~43 px per square (5.6 px ring) every one is.
    ring_px = (spec.square_m - spec.marker_m) / 2 * image_px_per_m
    if ring_px > 2 * ERODE_PX + 1:
        assert np.isfinite(white).all()
        np.testing.assert_allclose(white * 255, white_level, atol=0.5)
    else:
        assert np.isnan(white).all()
