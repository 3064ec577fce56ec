"""Printable boards: the SVG's physical size and content, the PNG's size at a DPI, and that both detect fully."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibrate.detect import detect_board
from calibrate.targets import board_png, board_svg, page_size_m, write_board
from rig.boards import BoardSpec

SVG = "{http://www.w3.org/2000/svg}"
SMALL = BoardSpec(squares_x=5, squares_y=4, square_m=0.03, marker_m=0.022, margin_m=0.01)
CALISCOPE = BoardSpec(squares_x=4, squares_y=5, square_m=0.054, marker_m=0.0405, dictionary="4x4_1000", inverted=True)


def rasterise_svg(svg: str, pixels_per_mm: float) -> np.ndarray:
    """(H, W) uint8: paint the SVG's rects (the only shapes a board uses) in document order, pixel-exact."""
    root = ET.fromstring(svg)
    width, height = (float(root.get(key).removesuffix("mm")) for key in ("width", "height"))
    image = np.zeros((round(height * pixels_per_mm), round(width * pixels_per_mm)), np.uint8)
    for rect in root.iter(f"{SVG}rect"):
        x, y, w, h = (float(rect.get(key)) * pixels_per_mm for key in ("x", "y", "width", "height"))
        x0, y0, x1, y1 = round(x), round(y), round(x + w), round(y + h)
        image[y0:y1, x0:x1] = 255 if rect.get("fill") == "white" else 0
    return image


@pytest.mark.parametrize("spec", [SMALL, CALISCOPE, BoardSpec()])
def test_svg_is_xml_sized_in_mm_to_the_board_and_margins(spec: BoardSpec) -> None:
    svg = board_svg(spec)
    root = ET.fromstring(svg)
    assert root.tag == f"{SVG}svg"
    width_m, height_m = spec.size_m
    assert root.get("width") == f"{(width_m + 2 * spec.margin_m) * 1000:.4f}".rstrip("0").rstrip(".") + "mm"
    assert float(root.get("width").removesuffix("mm")) == pytest.approx((width_m + 2 * spec.margin_m) * 1000)
    assert float(root.get("height").removesuffix("mm")) == pytest.approx((height_m + 2 * spec.margin_m) * 1000)
    assert [float(v) for v in root.get("viewBox").split()][2:] == pytest.approx(np.array(page_size_m(spec)) * 1000)
    text = " ".join(t.text or "" for t in root.iter(f"{SVG}text"))
    for expected in (
        spec.dictionary,
        f"{spec.squares_x}x{spec.squares_y}",
        f"{spec.square_m * 1000:g} mm",
        f"{spec.marker_m * 1000:g} mm",
        "100 %",
    ):
        assert expected in text


@pytest.mark.parametrize("spec", [SMALL, CALISCOPE])
def test_rasterised_svg_detects_every_corner_where_the_print_puts_it(spec: BoardSpec) -> None:
    pixels_per_mm = 4.0
    image = rasterise_svg(board_svg(spec), pixels_per_mm)
    detection = detect_board(image, spec)
    corners_m = spec.chessboard_corners()
    np.testing.assert_array_equal(detection.ids, np.arange(len(corners_m)))
    assert detection.inverted == spec.inverted
    # A point u mm from the page's edge lies at u * scale - 0.5 px with pixel centres at integers.
    expected = (corners_m[:, :2] + spec.margin_m) * 1000 * pixels_per_mm - 0.5
    assert np.abs(detection.corners - expected).max() < 0.1


@pytest.mark.parametrize("dpi", [72, 150, 300])
def test_png_size_is_the_page_size_at_the_dpi(dpi: int) -> None:
    image = board_png(SMALL, dpi)
    assert image.dtype == np.uint8 and image.ndim == 2
    width_m, height_m = page_size_m(SMALL)
    assert abs(image.shape[1] - width_m * dpi / 0.0254) <= 1
    assert abs(image.shape[0] - height_m * dpi / 0.0254) <= 1
    assert (image[:3] == 255).all() and (image[:, :3] == 255).all()  # white paper margin


@pytest.mark.parametrize("spec", [SMALL, CALISCOPE])
def test_png_detects_the_full_corner_set(spec: BoardSpec) -> None:
    image = board_png(spec, 100)
    assert (image[:3] == (0 if spec.inverted else 255)).all()
    detection = detect_board(image, spec)
    np.testing.assert_array_equal(detection.ids, np.arange(len(spec.chessboard_corners())))
    assert detection.inverted == spec.inverted


def test_inverted_png_is_found_even_when_the_spec_says_plain() -> None:
    inverted = BoardSpec(squares_x=5, squares_y=4, square_m=0.03, marker_m=0.022, inverted=True)
    image = board_png(inverted, 100)
    np.testing.assert_array_equal(image, 255 - board_png(SMALL, 100))
    detection = detect_board(cv2.cvtColor(image, cv2.COLOR_GRAY2BGR), SMALL)
    assert detection.inverted
    assert len(detection) == len(SMALL.chessboard_corners())


def test_write_board_writes_svg_png_and_the_spec(tmp_path: Path) -> None:
    paths = write_board(CALISCOPE, tmp_path / "out", dpi=120)
    assert {p.name for p in (tmp_path / "out").iterdir()} == {"board.svg", "board.png", "board.json"}
    assert BoardSpec.load(paths["json"]) == CALISCOPE
    assert json.loads(paths["json"].read_text())["inverted"] is True
    ET.parse(paths["svg"])
    image = cv2.imread(str(paths["png"]), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(image, board_png(CALISCOPE, 120))
    data = paths["png"].read_bytes()
    assert data[37:41] == b"pHYs" and int.from_bytes(data[41:45], "big") == round(120 / 0.0254)
