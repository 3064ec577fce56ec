"""Printable ChArUco boards at exact physical scale: SVG (vector, sized in mm), PNG (at a given DPI) and the spec.

The SVG's user unit is the millimetre (viewBox in mm, width/height with "mm"), so it prints 1:1 at 100 % scale. The
page is the chessboard plus `spec.margin_m` on every side; the spec is printed as text in the bottom margin. Inverted
specs are printed white-on-black (the whole sheet inverted, as `sim.board` renders them).
"""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path
from xml.sax.saxutils import escape

import cv2
import numpy as np

from rig.boards import DICTIONARIES, BoardSpec

METRES_PER_INCH = 0.0254


def page_size_m(spec: BoardSpec) -> tuple[float, float]:
    """(width, height) of the printed sheet: the chessboard plus its margin on every side, metres."""
    width_m, height_m = spec.size_m
    return width_m + 2 * spec.margin_m, height_m + 2 * spec.margin_m


def _marker_squares(spec: BoardSpec) -> dict[tuple[int, int], tuple[int, np.ndarray]]:
    """(column, row) of each square holding a marker -> (marker id, (4, 2) marker corners in the board frame, m)."""
    board = spec.opencv_board()
    squares = {}
    for marker_id, corners in zip(np.asarray(board.getIds()).ravel(), board.getObjPoints(), strict=True):
        corners = np.asarray(corners, dtype=np.float64).reshape(4, 3)[:, :2]
        column, row = (corners.mean(axis=0) // spec.square_m).astype(int)
        squares[(int(column), int(row))] = (int(marker_id), corners)
    return squares


def _marker_bits(spec: BoardSpec, marker_id: int) -> np.ndarray:
    """(n + 2, n + 2) bool: True where the marker (with its one-bit black border) is white."""
    dictionary = cv2.aruco.getPredefinedDictionary(DICTIONARIES[spec.dictionary])
    cells = dictionary.markerSize + 2
    return cv2.aruco.generateImageMarker(dictionary, marker_id, cells, borderBits=1) > 127


def _fmt(value_m: float) -> str:
    """Metres as millimetres for SVG attributes (micrometre precision)."""
    return f"{value_m * 1000:.4f}".rstrip("0").rstrip(".")


def spec_text(spec: BoardSpec) -> str:
    """One line describing the board, as printed in its margin."""
    return (
        f"ChArUco {spec.squares_x}x{spec.squares_y} squares, dictionary {spec.dictionary}, "
        f"square {spec.square_m * 1000:g} mm, marker {spec.marker_m * 1000:g} mm"
        f"{', inverted' if spec.inverted else ''} - print at 100 % (no fit to page)"
    )


def board_svg(spec: BoardSpec) -> str:
    """The board as an SVG document (str) whose width and height are the sheet's size in mm."""
    page_w, page_h = page_size_m(spec)
    ink, paper = ("white", "black") if spec.inverted else ("black", "white")
    m = spec.margin_m
    markers = _marker_squares(spec)
    rects = [f'<rect x="0" y="0" width="{_fmt(page_w)}" height="{_fmt(page_h)}" fill="{paper}"/>']
    for row in range(spec.squares_y):
        for column in range(spec.squares_x):
            if (column, row) in markers:
                continue
            x, y = m + column * spec.square_m, m + row * spec.square_m
            size = _fmt(spec.square_m)
            rects.append(f'<rect x="{_fmt(x)}" y="{_fmt(y)}" width="{size}" height="{size}" fill="{ink}"/>')
    for marker_id, corners in markers.values():
        bits = _marker_bits(spec, marker_id)
        cell = spec.marker_m / bits.shape[0]
        x0, y0 = corners.min(axis=0) + m
        size = _fmt(spec.marker_m)
        rects.append(f'<rect x="{_fmt(x0)}" y="{_fmt(y0)}" width="{size}" height="{size}" fill="{ink}"/>')
        for row, column in zip(*np.nonzero(bits), strict=True):
            x, y = x0 + column * cell, y0 + row * cell
            rects.append(
                f'<rect x="{_fmt(x)}" y="{_fmt(y)}" width="{_fmt(cell)}" height="{_fmt(cell)}" fill="{paper}"/>'
            )
    font_mm = min(3.0, spec.margin_m * 1000 * 0.4)
    text_y = _fmt(page_h - m / 2 + font_mm / 3000)
    text = (
        f'<text x="{_fmt(m)}" y="{text_y}" font-family="sans-serif" font-size="{font_mm:g}" fill="{ink}">'
        f"{escape(spec_text(spec))}</text>"
    )
    width_mm, height_mm = _fmt(page_w), _fmt(page_h)
    return "\n".join(
        [
            '<?xml version="1.0" encoding="UTF-8"?>',
            f'<svg xmlns="http://www.w3.org/2000/svg" width="{width_mm}mm" height="{height_mm}mm" '
            f'viewBox="0 0 {width_mm} {height_mm}" shape-rendering="crispEdges">',
            f"<title>{escape(spec_text(spec))}</title>",
            '<g id="board">',
            *rects,
            "</g>",
            text,
            "</svg>",
            "",
        ]
    )


def board_png(spec: BoardSpec, dpi: float = 300) -> np.ndarray:
    """(H, W) uint8 image of the sheet (board and margin) at `dpi` pixels per inch; W = page width x dpi / 0.0254."""
    page_w, page_h = page_size_m(spec)
    pixels_per_m = dpi / METRES_PER_INCH
    size = (round(page_w * pixels_per_m), round(page_h * pixels_per_m))
    margin_px = round(spec.margin_m * pixels_per_m)
    board_size = (size[0] - 2 * margin_px, size[1] - 2 * margin_px)
    image = _board_image(spec, board_size)
    image = cv2.copyMakeBorder(image, margin_px, margin_px, margin_px, margin_px, cv2.BORDER_CONSTANT, value=255)
    return 255 - image if spec.inverted else image


def _board_image(spec: BoardSpec, size: tuple[int, int]) -> np.ndarray:
    """(size[1], size[0]) uint8: the chessboard (no margin) filling `size` (width, height) pixels.

    OpenCV's generateImage fails an assertion for many sizes that are not a whole number of pixels per square; those
    are drawn at a whole (4x oversampled) number of pixels per square and area-averaged down (grey edge pixels)."""
    board = spec.opencv_board()
    try:
        return board.generateImage(size, marginSize=0, borderBits=1)
    except cv2.error:
        per_square = 4 * int(np.ceil(max(size[0] / spec.squares_x, size[1] / spec.squares_y)))
        large_size = (per_square * spec.squares_x, per_square * spec.squares_y)
        large = board.generateImage(large_size, marginSize=0, borderBits=1)
        return cv2.resize(large, size, interpolation=cv2.INTER_AREA)


def _png_with_dpi(image: np.ndarray, dpi: float) -> bytes:
    """PNG bytes of `image` with a pHYs chunk recording `dpi`, so viewers and printers know the physical size."""
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeError("OpenCV could not encode the board as PNG")
    data = encoded.tobytes()
    pixels_per_m = round(dpi / METRES_PER_INCH)
    body = b"pHYs" + struct.pack(">IIB", pixels_per_m, pixels_per_m, 1)
    chunk = struct.pack(">I", 9) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)
    end_of_header = 8 + 8 + 13 + 4  # signature, IHDR length+type, IHDR data, CRC
    return data[:end_of_header] + chunk + data[end_of_header:]


def write_board(spec: BoardSpec, out_dir: str | Path, dpi: float = 300) -> dict[str, Path]:
    """Write board.svg, board.png (at `dpi`) and board.json (the spec) into `out_dir`; returns their paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"svg": out_dir / "board.svg", "png": out_dir / "board.png", "json": out_dir / "board.json"}
    paths["svg"].write_text(board_svg(spec))
    paths["png"].write_bytes(_png_with_dpi(board_png(spec, dpi), dpi))
    paths["json"].write_text(json.dumps(spec.to_json(), indent=2) + "\n")
    return paths
