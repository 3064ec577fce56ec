"""Kalibr's AprilGrid: the spec (Kalibr's target.yaml and ours, bad files), its geometry against Kalibr's definition,
the printed sheet (SVG, PDF, PNG, the CLI command), detection on sim renders against the exact projection, and a small
sim calibration solved from AprilGrid captures."""

from __future__ import annotations

import json
import re
import xml.etree.ElementTree as ET
import zlib
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from calibrate.aprilgrid import aprilgrid_corners, find_tags
from calibrate.detect import detect_board, require_detections
from calibrate.targets import board_pdf, board_png, board_svg, page_size_m, write_board
from rig.boards import AprilGridSpec, BoardSpec, board_from_json, load_board
from rig.errors import ConfigError
from tests.calibrate.test_detect import POSES, VIEWS, sim_view
from tests.calibrate.test_targets import rasterise_svg

# Kalibr's own template (its wiki, "Calibration targets"), comments and all.
KALIBR_TARGET_YAML = """\
target_type: 'aprilgrid' #gridtype
tagCols: 6               #number of apriltags
tagRows: 6               #number of apriltags
tagSize: 0.088           #size of apriltag, edge to edge [m]
tagSpacing: 0.3          #ratio of space between tags to tagSize
                         #example: tagSize=2m, spacing=0.5m --> tagSpacing=0.3[-]
"""
SMALL = AprilGridSpec(tag_cols=3, tag_rows=2, tag_size_m=0.03, tag_spacing=0.25, margin_m=0.008)


def test_kalibrs_target_yaml_is_read_as_kalibr_defines_it(tmp_path: Path) -> None:
    path = tmp_path / "april_6x6.yaml"
    path.write_text(KALIBR_TARGET_YAML)
    spec = load_board(path)
    assert spec == AprilGridSpec(tag_cols=6, tag_rows=6, tag_size_m=0.088, tag_spacing=0.3)
    assert BoardSpec.load(path) == spec  # every --board FILE takes it
    assert spec.gap_m == pytest.approx(0.0264) and spec.size_m == pytest.approx((6 * 0.1144 + 0.0264,) * 2)
    assert load_board(path).to_kalibr() == {
        "target_type": "aprilgrid",
        "tagCols": 6,
        "tagRows": 6,
        "tagSize": 0.088,
        "tagSpacing": 0.3,
    }


@pytest.mark.parametrize("spec", [SMALL, AprilGridSpec()])
def test_our_spec_and_kalibrs_round_trip(spec: AprilGridSpec, tmp_path: Path) -> None:
    (tmp_path / "target.yaml").write_text(spec.kalibr_yaml())
    # Kalibr's format has no margin: ours is the default one
    assert load_board(tmp_path / "target.yaml") == replace(spec, margin_m=0.01)
    (tmp_path / "grid.json").write_text(json.dumps(spec.to_json()))
    assert load_board(tmp_path / "grid.json") == spec
    toml = "\n".join(f"{k} = {json.dumps(v)}" for k, v in spec.to_json().items())
    (tmp_path / "grid.toml").write_text(toml)
    assert load_board(tmp_path / "grid.toml") == spec
    assert board_from_json(spec.to_json()) == spec and BoardSpec.from_json(spec.to_json()) == spec
    assert isinstance(load_board(tmp_path / "grid.json"), AprilGridSpec)


@pytest.mark.parametrize(
    ("name", "text", "message"),
    [
        ("t.yaml", KALIBR_TARGET_YAML.replace("tagSize: 0.088", "#"), r"t\.yaml: tagSize missing"),
        ("t.yaml", KALIBR_TARGET_YAML.replace("tagCols: 6", "tagCols: 6x"), r"t\.yaml: tagCols must be a whole"),
        ("t.yaml", KALIBR_TARGET_YAML.replace("tagRows: 6", "tagRows: 0"), r"tagRows must be a whole number .* got 0"),
        ("t.yaml", KALIBR_TARGET_YAML.replace("tagSize: 0.088", "tagSize: -1"), r"tagSize must be a number > 0"),
        ("t.yaml", KALIBR_TARGET_YAML.replace("0.3 ", "1.5 "), r"tagSpacing must be a number > 0 and <= 1.*1\.5"),
        ("t.yaml", KALIBR_TARGET_YAML.replace("'aprilgrid'", "'checkerboard'"), r"target_type 'checkerboard' is not"),
        ("t.yaml", KALIBR_TARGET_YAML + "tagStartId: 4\n", r"t\.yaml: unknown key\(s\) tagStartId"),
        ("t.yaml", KALIBR_TARGET_YAML.replace("tagRows: 6", "tagRows: [6"), r"t\.yaml does not parse as YAML"),
        ("t.yaml", "- 1\n- 2\n", r"t\.yaml: a board spec is a table of keys"),
        ("t.yaml", KALIBR_TARGET_YAML.replace("tagRows: 6", "tagRows: 100"), r"600 tags: AprilTag 36h11 has 587"),
        ("g.json", '{"type": "aprilgrid", "tag_cols": 3, "tag_rows": 2}', r"g\.json: tag_size_m, tag_spacing missing"),
        (
            "g.json",
            '{"type": "aprilgrid", "tag_cols": 1, "tag_rows": 1, "tag_size_m": 0.03, "tag_spacing": 0.3}',
            "2 tags",
        ),
        ("g.json", '{"type": "aprilgrid", "tag_colz": 3}', r"g\.json: unknown key\(s\) tag_colz; an AprilGrid has"),
        ("g.json", '{"type": "circles"}', r"g\.json: board type 'circles' is not supported \(charuco or aprilgrid\)"),
        (
            "g.toml",
            'type = "aprilgrid"\ntag_cols = 3\ntag_rows = 2\ntag_size_m = "3cm"\ntag_spacing = 0.3',
            "tag_size_m",
        ),
    ],
)
def test_bad_spec_files_say_which_key_in_which_file(tmp_path: Path, name: str, text: str, message: str) -> None:
    (tmp_path / name).write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_board(tmp_path / name)


def test_corners_are_kalibrs_points_by_hand() -> None:
    """Kalibr's createGridPoints for 6x6 tags of 88 mm, spacing 0.3 (pitch 114.4 mm): point r * 12 + c."""
    spec = AprilGridSpec(tag_cols=6, tag_rows=6, tag_size_m=0.088, tag_spacing=0.3)
    points = spec.chessboard_corners()
    assert points.shape == (144, 3) and (points[:, 2] == 0).all()
    expected = {
        0: (0, 0),
        1: (0.088, 0),
        2: (0.1144, 0),
        3: (0.2024, 0),
        11: (5 * 0.1144 + 0.088, 0),
        12: (0, 0.088),
        24: (0, 0.1144),
        26: (0.1144, 0.1144),
        143: (5 * 0.1144 + 0.088, 5 * 0.1144 + 0.088),
    }
    for index, xy in expected.items():
        np.testing.assert_allclose(points[index, :2], xy, atol=1e-12, err_msg=f"point {index}")
    # tag 7 (column 1, row 1): Kalibr's base id 26, corners 26, 27, 39, 38 counter-clockwise from the lower-left;
    # OpenCV reports the printed tag's lower-right first (the print is OpenCV's marker turned by 180 degrees).
    np.testing.assert_array_equal(spec.tag_corner_ids()[7], [27, 26, 38, 39])
    np.testing.assert_allclose(
        points[[26, 27, 39, 38], :2],
        [[0.1144, 0.1144], [0.2024, 0.1144], [0.2024, 0.2024], [0.1144, 0.2024]],
        atol=1e-12,
    )
    assert sorted(spec.tag_corner_ids().ravel().tolist()) == list(range(144))


def kalibr_tag(code: int) -> np.ndarray:
    """(10, 10) bool, True = black: kalibr_create_target_pdf's generateAprilTag for a 36-bit code, seen from the
    front (top row first): a 2-bit black border; bit 6 i + j clear -> black cell (i, j) of the code matrix, which is
    turned by 180 degrees (rotation=2) and drawn with its row i at height (1 + 6 - i) cells from the tag's bottom."""
    code_matrix = np.array([[not code & (1 << (6 * i + j)) for j in range(6)] for i in range(6)])
    tag = np.ones((10, 10), bool)
    tag[2:8, 2:8] = np.rot90(code_matrix, 2)
    return tag


@pytest.mark.parametrize(("tag_id", "code"), [(0, 0xD5D628584), (1, 0xD97F18B49), (2, 0xDD280910E)])
def test_printed_tags_are_kalibrs(tag_id: int, code: int) -> None:
    """The first codes of Kalibr's t36h11 table (kalibr_create_target_pdf's AprilTagCodes) drawn by Kalibr's rule."""
    np.testing.assert_array_equal(AprilGridSpec().tag_image(tag_id), kalibr_tag(code))


def test_every_tag_corner_is_a_saddle_with_a_corner_square_of_the_gap() -> None:
    spec = SMALL
    dpi = 1270  # 0.02 mm pixels
    image = board_png(spec, dpi).astype(int)
    scale = dpi / 0.0254
    assert abs(image.shape[1] - page_size_m(spec)[0] * scale) <= 1
    quarter = 0.25 * spec.gap_m * scale  # a quarter of the gap (and of the square) from the corner
    for index, xy in enumerate(spec.chessboard_corners()[:, :2]):
        u, v = spec.board_to_sheet(xy[None])[0] * scale
        # the four quadrants round the corner (image rows grow downwards, board y upwards)
        quadrants = [
            image[round(v + dv * quarter), round(u + du * quarter)] for du, dv in ((-1, -1), (1, -1), (1, 1), (-1, 1))
        ]
        column, row = index % (2 * spec.tag_cols), index // (2 * spec.tag_cols)
        # which quadrant holds the tag: towards the tag's centre from this corner
        tag_du, tag_dv = (1 if column % 2 == 0 else -1), (-1 if row % 2 == 0 else 1)
        expected = [
            0 if (du, dv) in ((tag_du, tag_dv), (-tag_du, -tag_dv)) else 255
            for du, dv in ((-1, -1), (1, -1), (1, 1), (-1, 1))
        ]
        assert quadrants == expected, f"corner {index}"
    squares = [r for r in spec.sheet_black_rects_m() if np.allclose(r[2:] - r[:2], spec.gap_m)]
    assert len(squares) >= (spec.tag_cols + 1) * (spec.tag_rows + 1)
    width_m, height_m = spec.size_m
    assert width_m == pytest.approx(3 * 0.03 + 4 * 0.0075) and height_m == pytest.approx(2 * 0.03 + 3 * 0.0075)


def expected_print_corners(spec: AprilGridSpec, pixels_per_m: float) -> np.ndarray:
    """Every corner where a print at `pixels_per_m` puts it, px (pixel centres at integers)."""
    return spec.board_to_sheet(spec.chessboard_corners()[:, :2]) * pixels_per_m - 0.5


def test_svg_is_sized_in_mm_and_detects_where_the_print_puts_it() -> None:
    spec = SMALL
    svg = board_svg(spec)
    root = ET.fromstring(svg)
    width_m, height_m = page_size_m(spec)
    assert float(root.get("width").removesuffix("mm")) == pytest.approx(width_m * 1000)
    assert float(root.get("height").removesuffix("mm")) == pytest.approx(height_m * 1000)
    assert "tagCols 3 tagRows 2 tagSize 0.03 tagSpacing 0.25" in svg and "100 %" in svg
    pixels_per_mm = 8.0
    detection = detect_board(rasterise_svg(svg, pixels_per_mm), spec)
    np.testing.assert_array_equal(detection.ids, np.arange(4 * spec.tag_count))
    expected = expected_print_corners(spec, pixels_per_mm * 1000)
    assert np.abs(detection.corners - expected).max() < 0.1


def cover(a: float, b: float, n: int) -> tuple[slice, np.ndarray]:
    """The pixels (pixel i covers [i, i + 1)) that [a, b] touches, and the fraction of each that it covers."""
    first, last = max(int(np.floor(a)), 0), min(int(np.ceil(b)), n)
    i = np.arange(first, last)
    return slice(first, last), np.clip(np.minimum(b, i + 1) - np.maximum(a, i), 0.0, 1.0)


def rasterise_pdf(pdf: bytes, pixels_per_point: float) -> tuple[np.ndarray, tuple[float, float]]:
    """(H, W) uint8 of a PDF page whose content is filled axis-aligned quadrilaterals (what board_pdf writes, via
    matplotlib: 'x y m', 'x y l' x 3, 'h', 'f', with fills '0 g' black and '1 g' white), with each pixel's exact
    area coverage, and the page's (width, height) in points. The page is drawn as board_pdf paints it: white paper,
    then black rectangles that do not overlap, then white cells inside them (ChArUco marker bits), so the ink is
    the black rectangles' coverage less the white cells' painted after the first black."""
    media = re.search(rb"/MediaBox \[\s*([\d.]+) ([\d.]+) ([\d.]+) ([\d.]+)\s*\]", pdf)
    width_pt, height_pt = float(media.group(3)), float(media.group(4))
    ink = np.zeros((round(height_pt * pixels_per_point), round(width_pt * pixels_per_point)))
    streams = [m.group(1) for m in re.finditer(rb"stream\r?\n(.*?)\r?\nendstream", pdf, re.S)]
    content = max((zlib.decompress(s) for s in streams if s[:1] == b"x"), key=len).decode("latin-1")
    grey, path, inked = 1.0, [], False
    tokens = content.split()
    for i, token in enumerate(tokens):
        if token == "g":
            grey = float(tokens[i - 1])
            assert grey in (0.0, 1.0)
        elif token in ("m", "l"):
            path.append((float(tokens[i - 2]), float(tokens[i - 1])))
        elif token == "f":
            (x0, y0), (x1, y1) = np.min(path, axis=0) * pixels_per_point, np.max(path, axis=0) * pixels_per_point
            top, bottom = height_pt * pixels_per_point - y1, height_pt * pixels_per_point - y0  # PDF y is up
            rows, row_cover = cover(top, bottom, ink.shape[0])
            cols, col_cover = cover(x0, x1, ink.shape[1])
            inked |= grey == 0.0
            if inked:
                ink[rows, cols] += (1 if grey == 0.0 else -1) * np.outer(row_cover, col_cover)
            path = []
        elif token == "n":
            path = []
    return np.rint(255 * (1 - np.clip(ink, 0, 1))).astype(np.uint8), (width_pt, height_pt)


@pytest.mark.parametrize("spec", [SMALL, BoardSpec(squares_x=5, squares_y=4, square_m=0.03, marker_m=0.022)])
def test_pdf_page_is_the_sheet_and_its_board_detects_where_the_print_puts_it(spec) -> None:
    pdf = board_pdf(spec)
    assert pdf.startswith(b"%PDF") and pdf.count(b"/Type /Page\n") + pdf.count(b"/Type /Page ") >= 1
    pixels_per_point = 4.0
    image, (width_pt, height_pt) = rasterise_pdf(pdf, pixels_per_point)
    width_m, height_m = page_size_m(spec)
    assert width_pt == pytest.approx(width_m / 0.0254 * 72, abs=1e-6)
    assert height_pt == pytest.approx(height_m / 0.0254 * 72, abs=1e-6)
    detection = detect_board(image, spec)
    pixels_per_m = pixels_per_point * 72 / 0.0254
    if isinstance(spec, AprilGridSpec):
        expected = expected_print_corners(spec, pixels_per_m)
    else:
        expected = (spec.chessboard_corners()[:, :2] + spec.margin_m) * pixels_per_m - 0.5
    np.testing.assert_array_equal(detection.ids, np.arange(len(expected)))
    assert np.abs(detection.corners - expected).max() < 0.1


def test_png_and_write_board_with_kalibrs_target_yaml(tmp_path: Path) -> None:
    paths = write_board(SMALL, tmp_path, dpi=200)
    assert {p.name for p in tmp_path.iterdir()} == {"board.svg", "board.png", "board.json", "board.yaml"}
    assert load_board(paths["json"]) == SMALL
    assert load_board(paths["kalibr"]) == replace(SMALL, margin_m=0.01)
    image = cv2.imread(str(paths["png"]), cv2.IMREAD_GRAYSCALE)
    assert abs(image.shape[1] - page_size_m(SMALL)[0] * 200 / 0.0254) <= 1
    detection = detect_board(image, SMALL)
    assert len(detection) == 4 * SMALL.tag_count
    assert np.abs(detection.corners - expected_print_corners(SMALL, 200 / 0.0254)[detection.ids]).max() < 0.1


def board_cli() -> typer.Typer:
    """`rig calibrate`'s group with only the board command registered (as rigctl.commands.calibrate does)."""
    from rigctl.commands import calibrate_board

    app = typer.Typer()

    @app.callback()
    def calibrate() -> None:
        """Calibrate."""

    calibrate_board.register(app)
    return app


@pytest.mark.parametrize("suffix", [".pdf", ".svg"])
def test_cli_board_writes_the_sheet_at_its_size_and_the_spec_files(tmp_path: Path, suffix: str) -> None:
    target = tmp_path / "kalibr.yaml"
    target.write_text(KALIBR_TARGET_YAML)
    out = tmp_path / f"grid{suffix}"
    runner = CliRunner()
    result = runner.invoke(board_cli(), ["board", "--target", str(target), "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output.strip().splitlines()[-1])
    spec = AprilGridSpec(tag_cols=6, tag_rows=6, tag_size_m=0.088, tag_spacing=0.3)
    width_mm, height_mm = (1000 * v for v in page_size_m(spec))
    assert summary["page_mm"] == pytest.approx([width_mm, height_mm]) and summary["type"] == "aprilgrid"
    assert load_board(tmp_path / "grid.json") == spec and load_board(tmp_path / "grid.yaml") == spec
    data = out.read_bytes()
    if suffix == ".pdf":
        _, (width_pt, height_pt) = rasterise_pdf(data, 0.1)
        assert (width_pt, height_pt) == pytest.approx((width_mm / 25.4 * 72, height_mm / 25.4 * 72), abs=1e-6)
    else:
        root = ET.fromstring(data)
        assert float(root.get("width").removesuffix("mm")) == pytest.approx(width_mm)
        assert float(root.get("height").removesuffix("mm")) == pytest.approx(height_mm)
    again = runner.invoke(board_cli(), ["board", "--target", str(target), "--out", str(out)])
    assert again.exit_code == 1 and "use --force" in again.output
    default = runner.invoke(board_cli(), ["board", "--out", str(tmp_path / "charuco.svg"), "--json"])
    assert default.exit_code == 0 and json.loads(default.output.strip().splitlines()[-1])["type"] == "charuco"
    assert not (tmp_path / "charuco.yaml").exists() and load_board(tmp_path / "charuco.json") == BoardSpec(
        squares_x=9, squares_y=6, square_m=0.035, marker_m=0.026
    )
    bad = runner.invoke(board_cli(), ["board", "--out", str(tmp_path / "board.eps")])
    assert bad.exit_code == 1 and "name a .pdf, .svg or .png" in bad.output


def test_sim_renders_detect_within_a_tenth_of_a_pixel_of_the_exact_projection() -> None:
    """Measured (seeded) on these 4 views (2 poses x 2 cameras at 640x480, read noise 3): RMS 0.039 px, max 0.091 px,
    mean offset below 0.003 px, with cornerSubPix then the quadric fit (cornerSubPix alone: RMS 0.086, max 0.19);
    OpenCV's own marker corners are ~2 px off (RMS 2.2) and its apriltag refinement 0.47 px in x and y
    (calibrate/aprilgrid.py). 0.07 px leaves room for seeds and poses; a pixel-convention error would show as a mean
    offset of 0.5."""
    spec = AprilGridSpec()
    errors, raw = [], []
    for pose in range(len(POSES[(640, 480)])):
        for view in VIEWS:
            image, expected = sim_view(spec, (640, 480), pose, view)
            detection = detect_board(image, spec)
            assert detection.marker_count == spec.tag_count and len(detection) == 4 * spec.tag_count
            assert not detection.inverted and (np.diff(detection.ids) > 0).all()
            errors.append(detection.corners - expected[detection.ids])
            ids, corners = aprilgrid_corners(find_tags(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), spec, "none"), spec)
            raw.append(corners - expected[ids])
    errors, raw = np.concatenate(errors), np.concatenate(raw)
    rms = float(np.sqrt(np.mean(np.sum(errors**2, axis=1))))
    assert rms < 0.07, f"corner RMS {rms:.3f} px"
    assert np.abs(errors.mean(axis=0)).max() < 0.03
    assert np.linalg.norm(errors, axis=1).max() < 0.2
    assert float(np.sqrt(np.mean(np.sum(raw**2, axis=1)))) > 5 * rms  # the refinement is what gets it there


def test_stray_tags_are_ignored_and_a_wrong_spec_is_named() -> None:
    spec = SMALL
    cell = 6

    def canvas_with(tags: list[tuple[int, int, int]]) -> np.ndarray:
        canvas = np.full((40 * cell, 60 * cell), 255, np.uint8)
        for tag_id, x, y in tags:
            tag = np.kron(AprilGridSpec().tag_image(tag_id), np.ones((cell, cell), bool))
            canvas[y * cell : y * cell + tag.shape[0], x * cell : x * cell + tag.shape[1]][tag] = 0
        return canvas

    stray = [(2, 3, 3), (2, 20, 3), (23, 20, 20)]  # tag 2 twice (a stray copy in view); 23 is not in a 3x2 grid
    tags = find_tags(canvas_with([*stray, (4, 3, 20)]), spec)
    assert tags.ids.tolist() == [4] and tags.wild == 3
    # its outline's corners (pixel edges 18..78 x 120..180), in OpenCV's order from the printed lower-right
    np.testing.assert_allclose(tags.corners[0], [[77.5, 179.5], [17.5, 179.5], [17.5, 119.5], [77.5, 119.5]], atol=0.2)
    detection = detect_board(canvas_with(stray), spec)
    assert len(detection) == 0 and detection.marker_count == 0
    with pytest.raises(ConfigError, match=r"found in 0 of 1 images.*AprilGrid 3x2 tags of 30 mm"):
        require_detections({"r0c0": detection}, spec)


def test_an_aprilgrid_sim_capture_solves_within_its_own_sigmas(tmp_path: Path) -> None:
    """`rig calibrate capture --board target.yaml` on the sim (2x3 cameras at 320x240, 8 poses), then the solve's own
    path (gather_observations, calibrate_rig) and the truth. Measured with the saddle fit: RMS 0.047 px over 4,585
    corners, focal 0.052 %, principal point 0.95 px (the 28 deg lens: see docs/calibration.md), rotation 0.070 deg,
    0.18 mm, worst error 2.41 sigma (with cornerSubPix alone, and the plan of the time: RMS 0.104 px over 1,840
    corners, principal point 3.0 px)."""
    from calibrate.solver import calibrate_rig
    from calibrate.truth import compare_with_truth
    from calibrate.workflow import CalibrationInputs, gather_observations
    from rigctl.commands.calibrate import run_calibration_capture

    (tmp_path / "rig.toml").write_text(
        '[rig]\nname = "aprilgrid"\nrows = 2\ncols = 3\n[cameras]\nwidth = 320\nheight = 240\n'
        "[sim]\ncolumn_spacing_m = 0.12\nrow_spacing_m = 0.12\n"
    )
    (tmp_path / "target.yaml").write_text(AprilGridSpec().kalibr_yaml())
    captured = run_calibration_capture(tmp_path / "data", tmp_path / "rig.toml", 8, tmp_path / "target.yaml", 0)
    capture_dir = Path(captured["capture_dir"])
    scene = json.loads((capture_dir / "ground_truth" / "scene.json").read_text())
    assert scene["board"]["type"] == "aprilgrid"
    gathered = gather_observations(CalibrationInputs((capture_dir,)))  # the board as the capture records it
    assert gathered.spec == AprilGridSpec()
    # the board is found in (nearly) every image where the sim's exact projection puts 8 or more corners inside it,
    # with the corners the truth has there (the poses are planned, so some cameras miss some of them)
    in_view, corners_in_view = _truly_in_view(capture_dir, AprilGridSpec())
    assert gathered.counts["images_with_board"] >= 0.9 * in_view, (gathered.counts, in_view)
    assert gathered.observations.count > 0.8 * corners_in_view, (gathered.observations.count, corners_in_view)
    result = calibrate_rig(gathered.observations)
    truth = compare_with_truth(capture_dir, result)
    assert result.rms_px < 0.1
    assert truth["worst_error_in_sigmas"] < 4.0
    assert truth["max_focal_error_percent"] < 0.5 and truth["max_rotation_error_deg"] < 0.5
    assert truth["max_translation_error_mm"] < 2.0
    # `rig calibrate solve` itself: the colour correction (a ChArUco board's squares) is skipped with a warning, and
    # the solve agrees with the steps above (measured RMS 0.04676 against 0.04672 px)
    from rigctl.commands.calibrate import run_calibration_solve

    summary = run_calibration_solve([capture_dir], None, 5, None, tmp_path / "data")
    document = json.loads((Path(summary["calibration_dir"]) / "calibration.json").read_text())
    assert any(w.startswith("no colour correction") and "AprilGrid" in w for w in document["warnings"]), document
    assert "color" not in document and document["rms_px"] == pytest.approx(result.rms_px, rel=0.01)


def _truly_in_view(capture_dir: Path, spec: AprilGridSpec, min_corners: int = 8) -> tuple[int, int]:
    """(images, corners): the (view, frameset) images of a sim capture in which at least `min_corners` of the
    board's corners project inside the image with the board facing the camera, and those corners, from the
    capture's ground truth."""
    from rig.geometry.camera import CameraModel
    from rig.geometry.transforms import Transform

    scene = json.loads((capture_dir / "ground_truth" / "scene.json").read_text())
    cameras = json.loads((capture_dir / "ground_truth" / "cameras.json").read_text())["cameras"]
    T_table_board = Transform.from_matrix(np.array(scene["T_table_board"]))
    points = spec.chessboard_corners()
    images = corners = 0
    for frameset in scene["framesets"].values():
        T_rig_board = (
            Transform.from_matrix(np.array(frameset["T_rig_table"]))
            @ Transform.from_matrix(np.array(frameset["T_table_scene"]))
            @ T_table_board
        )
        for entry in cameras.values():
            camera = CameraModel.from_json(entry)
            if (camera.T_cam_rig.R @ T_rig_board.R)[2, 2] <= 0:
                continue
            pixels, z = camera.project(T_rig_board.apply(points))
            w, h = camera.image_size
            inside = (z > 0) & (pixels[:, 0] >= 0) & (pixels[:, 0] <= w - 1) & (pixels[:, 1] >= 0)
            inside &= pixels[:, 1] <= h - 1
            if inside.sum() >= min_corners:
                images += 1
                corners += int(inside.sum())
    return images, corners
