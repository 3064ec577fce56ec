"""Printable boards at exact physical scale (ChArUco, and Kalibr's AprilGrid): SVG and PDF (vector, sized in mm),
PNG (at a given DPI) and the spec (our JSON, and Kalibr's target.yaml for an AprilGrid).

The SVG's user unit is the millimetre (viewBox in mm, width/height with "mm"), so it prints 1:1 at 100 % scale; the
PDF's page (MediaBox) is the sheet's size in points (1/72 inch). The page is the board plus `spec.margin_m` on every
side (an AprilGrid's board includes its outer corner squares); the spec is printed as text in the bottom margin.
Inverted ChArUco specs are printed white-on-black (the whole sheet inverted, as `sim.board` renders them). Both
formats are drawn from one list of rectangles (`sheet_rects`) in paint order; an AprilGrid's are
`AprilGridSpec.sheet_black_rects_m`, which the sim renders too.
"""

from __future__ import annotations

import io
import json
import struct
import zlib
from pathlib import Path
from xml.sax.saxutils import escape

import cv2
import numpy as np

from rig.boards import DICTIONARIES, AnyBoard, AprilGridSpec, BoardSpec

METRES_PER_INCH = 0.0254
POINTS_PER_INCH = 72.0
# One rectangle of ink or paper on the sheet: x, y (top-left, metres from the sheet's top-left, y down), width,
# height (metres), fill ("black" or "white").
Rect = tuple[float, float, float, float, str]


def page_size_m(spec: AnyBoard) -> tuple[float, float]:
    """(width, height) of the printed sheet: the board plus its margin on every side, metres."""
    if isinstance(spec, AprilGridSpec):
        return spec.sheet_size_m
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


def spec_text(spec: AnyBoard) -> str:
    """One line describing the board, as printed in its margin."""
    if isinstance(spec, AprilGridSpec):
        return (
            f"AprilGrid {spec.tag_cols}x{spec.tag_rows} tags (AprilTag 36h11, ids 0-{spec.tag_count - 1}), "
            f"tag {spec.tag_size_m * 1000:g} mm, spacing {spec.tag_spacing:g} ({spec.gap_m * 1000:g} mm); Kalibr "
            f"tagCols {spec.tag_cols} tagRows {spec.tag_rows} tagSize {spec.tag_size_m:g} tagSpacing "
            f"{spec.tag_spacing:g} - print at 100 % (no fit to page)"
        )
    return (
        f"ChArUco {spec.squares_x}x{spec.squares_y} squares, dictionary {spec.dictionary}, "
        f"square {spec.square_m * 1000:g} mm, marker {spec.marker_m * 1000:g} mm"
        f"{', inverted' if spec.inverted else ''} - print at 100 % (no fit to page)"
    )


def sheet_rects(spec: AnyBoard) -> list[Rect]:
    """The whole sheet as rectangles in paint order (later ones cover earlier ones), the first being the paper."""
    page_w, page_h = page_size_m(spec)
    if isinstance(spec, AprilGridSpec):
        rects: list[Rect] = [(0.0, 0.0, page_w, page_h, "white")]
        rects += [(x0, y0, x1 - x0, y1 - y0, "black") for x0, y0, x1, y1 in spec.sheet_black_rects_m().tolist()]
        return rects
    ink, paper = ("white", "black") if spec.inverted else ("black", "white")
    m = spec.margin_m
    markers = _marker_squares(spec)
    rects = [(0.0, 0.0, page_w, page_h, paper)]
    for row in range(spec.squares_y):
        for column in range(spec.squares_x):
            if (column, row) not in markers:
                rects.append((m + column * spec.square_m, m + row * spec.square_m, spec.square_m, spec.square_m, ink))
    for marker_id, corners in markers.values():
        bits = _marker_bits(spec, marker_id)
        cell = spec.marker_m / bits.shape[0]
        x0, y0 = corners.min(axis=0) + m
        rects.append((float(x0), float(y0), spec.marker_m, spec.marker_m, ink))
        for row, column in zip(*np.nonzero(bits), strict=True):
            rects.append((float(x0 + column * cell), float(y0 + row * cell), cell, cell, paper))
    return rects


def _text_placement(spec: AnyBoard) -> tuple[float, float, float, str]:
    """(x, baseline y (metres), font size (mm), colour) of the spec line in the bottom margin."""
    page_w, page_h = page_size_m(spec)
    m = spec.margin_m
    x_m = m + spec.gap_m if isinstance(spec, AprilGridSpec) else m
    # at most 3 mm, 0.4 of the margin, and small enough that the line (sans-serif: ~0.55 em a character) fits
    fit_mm = (page_w - 2 * x_m) * 1000 / (0.55 * len(spec_text(spec)))
    font_mm = min(3.0, m * 1000 * 0.4, fit_mm)
    inverted = isinstance(spec, BoardSpec) and spec.inverted
    return x_m, page_h - m / 2 + font_mm / 3000, font_mm, "white" if inverted else "black"


def board_svg(spec: AnyBoard) -> str:
    """The board as an SVG document (str) whose width and height are the sheet's size in mm."""
    page_w, page_h = page_size_m(spec)
    rects = [
        f'<rect x="{_fmt(x)}" y="{_fmt(y)}" width="{_fmt(w)}" height="{_fmt(h)}" fill="{fill}"/>'
        for x, y, w, h, fill in sheet_rects(spec)
    ]
    text_x, text_y, font_mm, colour = _text_placement(spec)
    text = (
        f'<text x="{_fmt(text_x)}" y="{_fmt(text_y)}" font-family="sans-serif" font-size="{font_mm:g}" fill="{colour}">'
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


def board_pdf(spec: AnyBoard) -> bytes:
    """The board as a one-page PDF (matplotlib's PDF backend, vector rectangles) whose page is the sheet's size."""
    from matplotlib.backends.backend_pdf import FigureCanvasPdf
    from matplotlib.collections import PatchCollection
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    page_w, page_h = page_size_m(spec)
    figure = Figure(figsize=(page_w / METRES_PER_INCH, page_h / METRES_PER_INCH))
    FigureCanvasPdf(figure)
    axes = figure.add_axes((0, 0, 1, 1))
    axes.set_xlim(0, page_w * 1000)
    axes.set_ylim(page_h * 1000, 0)  # y down, as the sheet's coordinates
    axes.set_axis_off()
    rects = sheet_rects(spec)
    patches = [Rectangle((x * 1000, y * 1000), w * 1000, h * 1000) for x, y, w, h, _ in rects]
    collection = PatchCollection(
        patches, facecolors=[fill for *_, fill in rects], edgecolors="none", linewidths=0, antialiased=False
    )
    axes.add_collection(collection)
    text_x, text_y, font_mm, colour = _text_placement(spec)
    points = font_mm / 1000 / METRES_PER_INCH * POINTS_PER_INCH
    axes.text(
        text_x * 1000, text_y * 1000, spec_text(spec), fontsize=points, family="sans-serif", color=colour, va="baseline"
    )
    out = io.BytesIO()
    metadata = {"Title": spec_text(spec), "Creator": "rig calibrate board", "CreationDate": None}
    figure.savefig(out, format="pdf", metadata=metadata)
    return out.getvalue()


def board_png(spec: AnyBoard, dpi: float = 300) -> np.ndarray:
    """(H, W) uint8 image of the sheet (board and margin) at `dpi` pixels per inch; W = page width x dpi / 0.0254."""
    page_w, page_h = page_size_m(spec)
    pixels_per_m = dpi / METRES_PER_INCH
    size = (round(page_w * pixels_per_m), round(page_h * pixels_per_m))
    if isinstance(spec, AprilGridSpec):
        return np.rint(255 * (1 - spec.ink_coverage(size, pixels_per_m))).astype(np.uint8)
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


def board_file_bytes(spec: AnyBoard, suffix: str, dpi: float = 300) -> bytes:
    """The board as a file of the kind `suffix` names (.svg, .pdf or .png at `dpi`)."""
    suffix = suffix.lower()
    if suffix == ".svg":
        return board_svg(spec).encode("utf-8")
    if suffix == ".pdf":
        return board_pdf(spec)
    if suffix == ".png":
        return _png_with_dpi(board_png(spec, dpi), dpi)
    raise ValueError(f"a board prints as .svg, .pdf or .png, not {suffix or 'a file without a suffix'}")


def spec_files(spec: AnyBoard, stem: Path) -> dict[str, tuple[Path, str]]:
    """The spec files that go beside a printed board `stem`.*: "json" (our spec, for --board FILE) and, for an
    AprilGrid, "kalibr" (Kalibr's target.yaml content, which --board FILE reads too): kind -> (path, text)."""
    files = {"json": (stem.with_suffix(".json"), json.dumps(spec.to_json(), indent=2) + "\n")}
    if isinstance(spec, AprilGridSpec):
        files["kalibr"] = (stem.with_suffix(".yaml"), spec.kalibr_yaml())
    return files


def write_board(spec: AnyBoard, out_dir: str | Path, dpi: float = 300) -> dict[str, Path]:
    """Write board.svg, board.png (at `dpi`) and board.json (the spec; an AprilGrid also Kalibr's board.yaml) into
    `out_dir`; returns their paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"svg": out_dir / "board.svg", "png": out_dir / "board.png"}
    for kind, path in paths.items():
        path.write_bytes(board_file_bytes(spec, f".{kind}", dpi))
    for kind, (path, text) in spec_files(spec, out_dir / "board").items():
        path.write_text(text)
        paths[kind] = path
    return paths
