"""The calibration report on a synthetic rig with one noisy camera and one camera that only saw one image quadrant,
with and without a calibration document (colour, truth, turntable, plan advice)."""

from __future__ import annotations

import dataclasses
import math
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibrate.observations import BoardObservations
from calibrate.report import (
    array_up,
    axis_tilt_deg,
    board_outline,
    color_problems,
    coverage_fraction,
    plot_scene,
    plot_uncertainty,
    projection_uncertainty_px,
    summarize,
    write_report,
)
from calibrate.solver import calibrate_rig
from rig.boards import BoardSpec
from rig.geometry.camera import CameraModel
from rig.geometry.transforms import Transform
from tests.browser import chromium_page, needs_chromium
from tests.calibrate.test_solver import synthetic_observations
from tests.conftest import small_config

NOISY_CAMERA = 2  # gets 1.5 px extra noise (the board corners are at 0.2 px)
CROPPED_CAMERA = 4  # keeps only corners in the top-left quadrant of its image


class _Page(HTMLParser):
    """Image and link targets, the text of the Problems section, and the classes of the table rows by id."""

    def __init__(self) -> None:
        super().__init__()
        self.sources: list[str] = []
        self.problems_text = ""
        self.row_classes: dict[str, str] = {}
        self._depth = 0  # > 0 while inside <section id="problems">

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        attributes = dict(attrs)
        if tag == "img":
            self.sources.append(attributes["src"] or "")
        if tag == "a" and attributes.get("href") and not (attributes["href"] or "").startswith("#"):
            self.sources.append(attributes["href"] or "")  # links within the page are not files
        if tag == "section" and (self._depth or attributes.get("id") == "problems"):
            self._depth += 1
        if tag == "tr" and attributes.get("id"):
            self.row_classes[attributes["id"] or ""] = attributes.get("class") or ""

    def handle_endtag(self, tag: str) -> None:
        if tag == "section" and self._depth:
            self._depth -= 1

    def handle_data(self, data: str) -> None:
        if self._depth:
            self.problems_text += data


@pytest.fixture(scope="module")
def result():
    config = small_config(rows=2, cols=3, width=640, height=480)
    observations, _, _ = synthetic_observations(config, poses=12, seed=1)
    rng = np.random.default_rng(5)
    pixel = observations.pixel.copy()
    noisy = observations.camera == NOISY_CAMERA
    pixel[noisy] += rng.normal(0, 1.5, (noisy.sum(), 2))
    width, height = observations.image_sizes[observations.views[CROPPED_CAMERA]]
    keep = (observations.camera != CROPPED_CAMERA) | ((pixel[:, 0] < width / 2) & (pixel[:, 1] < height / 2))
    planted = BoardObservations(
        observations.views,
        observations.frames,
        observations.image_sizes,
        observations.board_points,
        observations.camera,
        observations.frame,
        observations.corner,
        pixel,
    )
    return calibrate_rig(planted.select(keep))


@pytest.fixture(scope="module")
def report(result, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, _Page]:
    path = write_report(result, tmp_path_factory.mktemp("report"))
    page = _Page()
    page.feed(path.read_text(encoding="utf-8"))
    page.close()
    return path, page


def test_report_files_exist_and_the_page_references_only_existing_pngs(report) -> None:
    path, page = report
    assert path.name == "report.html" and path.is_file()
    assert {"rms.png", "residuals.png", "coverage.png", "uncertainty.png"} <= {p.name for p in path.parent.iterdir()}
    assert page.sources, "the page shows no images"
    for source in page.sources:
        assert source.endswith(".png") and not Path(source).is_absolute(), source
        assert (path.parent / source).is_file(), source
    for png in path.parent.glob("*.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png


def test_noisy_camera_is_named_in_problems_and_highlighted(result, report) -> None:
    _, page = report
    views = result.observations.views
    noisy = views[NOISY_CAMERA]
    assert f"camera {noisy}: inlier RMS" in page.problems_text
    assert "bad-camera" in page.row_classes[f"camera-{noisy}"]
    summaries, _ = summarize(result)
    assert [s.view for s in summaries if s.high_rms] == [noisy]  # red bar and red panel titles for it alone
    for view in views:
        if view not in (noisy, views[CROPPED_CAMERA]):
            assert view not in page.problems_text, view
            assert "bad-camera" not in page.row_classes[f"camera-{view}"], view


def test_camera_that_saw_one_quadrant_is_reported_as_low_coverage(result, report) -> None:
    _, page = report
    cropped = result.observations.views[CROPPED_CAMERA]
    summaries = {s.view: s for s in summarize(result)[0]}
    # A quadrant is 12 of the 48 cells at most.
    assert summaries[cropped].coverage <= 0.25 and summaries[cropped].low_coverage
    assert f"camera {cropped}: board corners cover" in page.problems_text
    assert "bad-camera" in page.row_classes[f"camera-{cropped}"]
    assert all(s.coverage > 0.8 for view, s in summaries.items() if view != cropped)


def test_coverage_counts_cells() -> None:
    fraction, counts = coverage_fraction(np.array([[10.0, 10.0], [12.0, 11.0], [630.0, 470.0]]), (640, 480))
    assert counts.shape == (6, 8) and counts[0, 0] == 2 and counts[5, 7] == 1
    assert fraction == pytest.approx(2 / 48)


def test_projection_uncertainty_grows_towards_the_corners_and_with_the_covariance(result) -> None:
    view = result.observations.views[0]  # a well covered camera
    camera, covariance = result.cameras[view], result.intrinsic_covariance[view]
    _, _, sigma = projection_uncertainty_px(camera, covariance, grid=(9, 7))
    corners = sigma[[0, 0, -1, -1], [0, -1, 0, -1]]
    assert (corners > sigma[3, 4]).all(), sigma
    # The map is the standard deviation of a linear function of the intrinsics: it scales as sqrt of the covariance.
    _, _, smaller = projection_uncertainty_px(camera, covariance / 4, grid=(9, 7))
    np.testing.assert_allclose(smaller, sigma / 2, rtol=1e-6)
    # Only the principal point uncertain (variance 4 and 1 px^2): the projection shifts by it alone, everywhere.
    pinhole = CameraModel(camera.image_size, camera.K, np.zeros(5))
    _, _, shift = projection_uncertainty_px(pinhole, np.diag([0, 0, 4.0, 1.0, 0, 0, 0, 0, 0]), (5, 4))
    np.testing.assert_allclose(shift, np.sqrt((4 + 1) / 2), rtol=1e-6)


# --- with the calibration document -----------------------------------------------------------------------------------
_VOID = {"img", "br", "meta", "hr", "input", "link"}


class _Texts(HTMLParser):
    """The text and the class of every element that has an id, and the image sources."""

    def __init__(self) -> None:
        super().__init__()
        self.text: dict[str, str] = {}
        self.classes: dict[str, str] = {}
        self.sources: list[str] = []
        self._open: list[tuple[str, str | None]] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        attributes = dict(attrs)
        if tag == "img":
            self.sources.append(attributes.get("src") or "")
        for _, open_id in self._open:  # a new element (a table cell) separates words
            if open_id:
                self.text[open_id] += " "
        if tag in _VOID:
            return
        element = attributes.get("id")
        if element:
            self.text.setdefault(element, "")
            self.classes[element] = attributes.get("class") or ""
        self._open.append((tag, element))

    def handle_endtag(self, tag: str) -> None:
        while self._open:
            if self._open.pop()[0] == tag:
                break

    def handle_data(self, data: str) -> None:
        for _, element in self._open:
            if element:
                self.text[element] += data


def _parse(path: Path) -> _Texts:
    page = _Texts()
    page.feed(path.read_text(encoding="utf-8"))
    page.close()
    return page


def _words(text: str) -> str:
    return " ".join(text.split())


TILT_DEG = 3.0  # the turntable axis of the document: tilted towards the array about the rig x axis
PER_CAMERA_TRUTH = {  # two cameras above a target, the others within
    "r0c0": {"focal_error_percent": 0.010, "principal_point_error_px": 0.12, "rotation_error_deg": 0.010},
    "r0c1": {"focal_error_percent": 0.020, "principal_point_error_px": 0.45, "rotation_error_deg": 0.020},
    "r0c2": {"focal_error_percent": 0.030, "principal_point_error_px": 0.10, "rotation_error_deg": 0.030},
    "r1c0": {"focal_error_percent": 0.040, "principal_point_error_px": 0.20, "rotation_error_deg": 0.040},
    "r1c1": {"focal_error_percent": 0.080, "principal_point_error_px": 0.05, "rotation_error_deg": 0.005},
    "r1c2": {"focal_error_percent": 0.005, "principal_point_error_px": 0.25, "rotation_error_deg": 0.015},
}
for _i, _errors in enumerate(PER_CAMERA_TRUTH.values()):
    _errors["translation_error_mm"] = 0.1 * (_i + 1)
    _errors["focal_error_percent_sigmas"] = 0.5 * (_i + 1)


def _document(result) -> dict:
    views = list(result.observations.views)
    reference, uncorrected = views[1], views[4]
    cameras = {
        v: {"gain_bgr": [1.0 + 0.01 * i, 1.0, 0.98], "offset_bgr": [0.01, 0.0, -0.004]} for i, v in enumerate(views)
    }
    cameras[reference] = {"gain_bgr": [1.0, 1.0, 1.0], "offset_bgr": [0.0, 0.0, 0.0]}
    del cameras[uncorrected]
    tilt = math.radians(TILT_DEG)
    return {
        "color": {"reference": reference, "model": "gain_offset", "cameras": cameras, "uncorrected": [uncorrected]},
        "turntable": {"axis_rig": [0.0, -math.cos(tilt), math.sin(tilt)], "point_rig": [0.0, 0.02, 1.0]},
        "vs_ground_truth": {
            "max_focal_error_percent": 0.08,
            "max_principal_point_error_px": 0.45,
            "max_rotation_error_deg": 0.04,
            "max_translation_error_mm": 0.6,
            "worst_error_in_sigmas": 3.0,
            "turntable_axis_error_deg": 0.031,
            "turntable_axis_offset_mm": 0.4,
            "cameras": PER_CAMERA_TRUTH,
        },
        "warnings": [
            f"no colour correction for {uncorrected}: {uncorrected}: channel B has no black and white squares measured "
            f"in both it and the reference {reference} (24 squares; a level clips or the board was not seen); "
            f"{views[0]}: the calibration board was not detected (3 corners, at least 6 needed)"
        ],
        "plan_advice": [
            {
                "view": views[3],
                "needs": "the board in the lower-left corner; tilt the board up/down too",
                "views_more": 4,
                "sigma": {"focal_percent": 0.09, "principal_point_px": 0.2},
                "targets": {"focal_percent": 0.05, "principal_point_px": 0.3},
            }
        ],
    }


@pytest.fixture(scope="module")
def documented(result, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, _Texts, dict]:
    document = _document(result)
    path = write_report(result, tmp_path_factory.mktemp("documented"), document)
    return path, _parse(path), document


def test_every_section_of_the_document_is_shown_and_its_figures_exist(documented) -> None:
    path, page, _ = documented
    for section in ("problems", "plan-advice", "ground-truth", "scene", "turntable", "colour"):
        assert page.text.get(section, "").strip(), section
    assert {"scene.png", "colour.png"} <= set(page.sources)
    for source in page.sources:
        assert (path.parent / source).is_file(), source


def test_without_a_document_there_is_no_advice_truth_or_colour(report) -> None:
    path, _ = report
    page = _parse(path)
    for section in ("plan-advice", "ground-truth", "turntable", "colour"):
        assert section not in page.text, section
    assert "scene" in page.text and "scene.png" in page.sources  # the 3D plot needs only the solve


def test_uncertainty_panels_share_one_colour_scale_at_the_image_aspect(result, tmp_path: Path) -> None:
    summaries, maps = summarize(result)
    # One camera drawn as if its image were portrait 320 x 480: its panel must follow (2:3), the others stay 4:3.
    portrait = summaries[0].view
    summaries[0] = dataclasses.replace(summaries[0], image_size=(320, 480))
    plot = plot_uncertainty(summaries, maps, tmp_path / "uncertainty.png")
    everything = np.concatenate([m[2].ravel() for m in maps.values()])
    assert plot.vmin == pytest.approx(everything.min()) and plot.vmax == pytest.approx(everything.max())
    assert plot.vmax > plot.vmin
    assert set(plot.panel_clim) == set(maps)
    for view, clim in plot.panel_clim.items():
        assert clim == pytest.approx((plot.vmin, plot.vmax)), view
    assert plot.colorbars == 1
    for s in summaries:
        width, height = s.image_size
        assert plot.panel_aspect[s.view] == pytest.approx(width / height, rel=0.02), s.view
    assert plot.panel_aspect[portrait] == pytest.approx(2 / 3, rel=0.02)
    image = cv2.imread(str(tmp_path / "uncertainty.png"))
    assert image is not None and image.std() > 10


def test_the_report_states_the_one_uncertainty_scale(result, documented) -> None:
    _, page, _ = documented
    _, maps = summarize(result)
    low = min(float(m[2].min()) for m in maps.values())
    high = max(float(m[2].max()) for m in maps.values())
    assert f"{low:.3f} to {high:.3f} px" in _words(page.text["uncertainty-scale"])


def test_board_outline_is_the_printed_chessboard() -> None:
    spec = BoardSpec(squares_x=10, squares_y=7, square_m=0.04, marker_m=0.03)
    outline = board_outline(spec.chessboard_corners())
    np.testing.assert_allclose(
        outline, [[0, 0, 0], [0.4, 0, 0], [0.4, 0.28, 0], [0, 0.28, 0]], atol=1e-7
    )  # float32 corners


def test_scene_plot_draws_every_camera_and_board_at_equal_scale(result, tmp_path: Path) -> None:
    summaries, _ = summarize(result)
    turntable = {"axis_rig": [0.0, -1.0, 0.0], "point_rig": [0.0, 0.0, 1.0]}
    with_table = plot_scene(result, summaries, turntable, tmp_path / "table.png")
    without = plot_scene(result, summaries, None, tmp_path / "plain.png")
    assert with_table.cameras == len(result.cameras) == 6
    assert with_table.boards == len(result.board_poses) == 12
    assert with_table.turntable and not without.turntable
    assert with_table.labelled == [s.view for s in summaries]  # few cameras: every one is named
    # equal scale: the 3D box is proportional to the plotted extent, the projections draw a metre as long both ways
    np.testing.assert_allclose(
        np.array(with_table.box_aspect) / np.array(with_table.extent_m),
        with_table.box_aspect[0] / with_table.extent_m[0],
        rtol=1e-6,
    )
    np.testing.assert_allclose(with_table.projection_scale_ratio, 1.0, rtol=1e-3)
    # the extent holds the cameras (z ~ 0) and the boards (0.7 to 1.2 m in front): about a metre and a half deep
    assert 1.0 < with_table.extent_m[1] < 2.0
    table, plain = cv2.imread(str(tmp_path / "table.png")), cv2.imread(str(tmp_path / "plain.png"))
    assert table.shape[0] > 300 and table.shape[1] > 900
    drawn = (table < 200).any(axis=2).mean()
    assert drawn > 0.03, drawn  # lines and outlines, not an empty figure
    # the turntable is drawn in green: (44, 160, 44) BGR-ish pixels appear only with it
    green = (table[:, :, 1] > 120) & (table[:, :, 0] < 90) & (table[:, :, 2] < 90)
    green_plain = (plain[:, :, 1] > 120) & (plain[:, :, 0] < 90) & (plain[:, :, 2] < 90)
    assert green.sum() > 200 and green.sum() > 5 * max(1, green_plain.sum())


def test_camera_frustum_points_through_the_image_corners(result, tmp_path: Path) -> None:
    from calibrate.report import _frustum_rig

    camera = result.cameras[result.observations.views[2]]
    pinhole = CameraModel(camera.image_size, camera.K, np.zeros(5), camera.T_cam_rig)
    centre, corners = _frustum_rig(pinhole, 0.05)
    np.testing.assert_allclose(centre, camera.T_cam_rig.inverse().t, atol=1e-12)
    pixels, z = pinhole.project(corners)
    width, height = camera.image_size
    np.testing.assert_allclose(
        pixels, [[-0.5, -0.5], [width - 0.5, -0.5], [width - 0.5, height - 0.5], [-0.5, height - 0.5]], atol=1e-6
    )
    np.testing.assert_allclose(z, 0.05, atol=1e-12)


def test_turntable_tilt_from_the_vertical() -> None:
    tilt = math.radians(TILT_DEG)
    assert axis_tilt_deg([0.0, -math.cos(tilt), math.sin(tilt)]) == pytest.approx((TILT_DEG, True), abs=1e-9)
    assert axis_tilt_deg([math.sin(math.radians(10)), -math.cos(math.radians(10)), 0.0])[0] == pytest.approx(10.0)
    assert axis_tilt_deg([0.0, 2.0, 0.0]) == pytest.approx((0.0, False))  # pointing down: a line, tilt 0
    assert axis_tilt_deg([1.0, 0.0, 0.0])[0] == pytest.approx(90.0)
    # against another vertical
    assert axis_tilt_deg([0.0, -1.0, 0.0], up=[0.0, -1.0, 1.0])[0] == pytest.approx(45.0)


def test_turntable_section_shows_axis_tilt_and_its_truth_error(result, documented) -> None:
    _, page, document = documented
    assert float(page.text["turntable-tilt"]) == pytest.approx(TILT_DEG, abs=5e-4)
    expected = axis_tilt_deg(document["turntable"]["axis_rig"], array_up(result.cameras))[0]
    assert float(page.text["turntable-tilt-array"]) == pytest.approx(expected, abs=5e-4)
    text = _words(page.text["turntable"])
    tilt = math.radians(TILT_DEG)
    assert f"(+0.00000, {-math.cos(tilt):+.5f}, {math.sin(tilt):+.5f})" in text
    assert "(+0.0000, +0.0200, +1.0000)" in text
    assert "0.0310° (target 0.02°)" in text


def test_array_up_is_the_cameras_mean_vertical() -> None:
    def camera(pitch_deg: float) -> CameraModel:
        a = math.radians(pitch_deg)
        R = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
        return CameraModel(
            (64, 48), np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]]), np.zeros(5), Transform(R, np.zeros(3))
        )

    up = array_up({"a": camera(5.0), "b": camera(-5.0)})  # pitched up and down alike: the mean is -y
    np.testing.assert_allclose(up, [0.0, -1.0, 0.0], atol=1e-12)
    assert axis_tilt_deg([0.0, -1.0, 0.0], array_up({"a": camera(4.0)}))[0] == pytest.approx(4.0)


def test_truth_table_shows_each_cameras_errors_median_worst_and_highlights(documented) -> None:
    _, page, _ = documented
    summary = _words(page.text["ground-truth"])
    assert "focal length 0.0800 % 0.05 % above" in summary
    assert "rotation 0.0400 ° 0.05 ° met" in summary
    assert "turntable axis direction 0.0310 ° 0.02 ° above" in summary
    keys = ("focal_error_percent", "principal_point_error_px", "rotation_error_deg", "translation_error_mm")
    for view, errors in PER_CAMERA_TRUTH.items():
        row = _words(page.text[f"truth-{view}"])
        assert row.startswith(view)
        for key in keys:
            assert f"{errors[key]:.3f}" in row, (view, key)
        assert f"({errors['focal_error_percent_sigmas']:.1f} σ)" in row
        above = (
            errors["focal_error_percent"] > 0.05
            or errors["principal_point_error_px"] > 0.3
            or errors["translation_error_mm"] > 0.5
        )
        assert ("bad-camera" in page.classes[f"truth-{view}"]) == above, view
    table = np.array([[errors[k] for k in keys] for errors in PER_CAMERA_TRUTH.values()])
    for name, values in (("median", np.median(table, axis=0)), ("worst", table.max(axis=0))):
        assert _words(page.text[f"truth-{name}"]) == f"{name} " + " ".join(f"{v:.3f}" for v in values)
    # r0c1's principal point (0.45 px) and r1c1's focal length (0.08 %) are the ones above the targets
    assert {v for v in PER_CAMERA_TRUTH if "bad-camera" in page.classes[f"truth-{v}"]} >= {"r0c1", "r1c1"}


def test_plan_advice_lists_the_short_cameras_and_is_counted_in_problems(documented, result) -> None:
    _, page, document = documented
    advice = document["plan_advice"][0]
    row = _words(page.text[f"advice-{advice['view']}"])
    assert row.startswith(f"{advice['view']} 4 the board in the lower-left corner; tilt the board up/down too")
    assert "focal_percent 0.090 / 0.05" in row and "principal_point_px 0.200 / 0.3" in row
    problems = _words(page.text["problems"])
    assert f"plan: 1 of {len(result.cameras)} cameras short of the accuracy targets" in problems
    assert advice["view"] not in problems  # counted there, named in its own section


def test_an_empty_plan_advice_says_every_camera_meets_the_targets(result, tmp_path: Path) -> None:
    document = {"plan_advice": [], "warnings": ["no colour correction: no capture to take colours from (--images)"]}
    page = _parse(write_report(result, tmp_path, document))
    assert "every camera meets the σ targets" in page.text["plan-advice"].lower()
    assert "plan:" not in page.text["problems"]
    assert "No colour correction: no capture to take colours from (--images)" in _words(page.text["colour"])
    assert not (tmp_path / "colour.png").exists()


def test_colour_section_names_each_uncorrected_camera_and_its_own_reason(result, documented) -> None:
    path, page, document = documented
    uncorrected = document["color"]["uncorrected"][0]
    row = _words(page.text[f"colour-{uncorrected}"])
    assert row.startswith(f"{uncorrected} – – uncorrected: {uncorrected}: channel B has no black and white squares")
    assert row.endswith("(24 squares; a level clips or the board was not seen)")  # the whole sentence, not cut
    assert "the calibration board was not detected" not in row  # the other camera's sentence
    assert "bad-camera" in page.classes[f"colour-{uncorrected}"]
    colour = _words(page.text["colour"])
    assert (
        f"5 cameras mapped onto the reference {document['color']['reference']}; 1 uncorrected: {uncorrected}" in colour
    )
    assert "1.0500 1.0000 0.9800" in colour and "+2.55 +0.00 -1.02" in colour  # a camera's gains, offsets x 255
    image = cv2.imread(str(path.parent / "colour.png"))
    assert image is not None and (image < 200).any(axis=2).mean() > 0.02
    assert color_problems(document) == (None, {uncorrected: row.split("uncorrected: ", 1)[1]})


def test_the_reference_camera_is_never_drawn_as_uncorrected(result, tmp_path: Path) -> None:
    from calibrate.report import plot_color

    summaries, _ = summarize(result)
    views = list(result.observations.views)
    # the reference's identity correction not stored, the last camera not corrected
    color = {
        "reference": views[0],
        "cameras": {v: {"gain_bgr": [1.1] * 3, "offset_bgr": [0.0] * 3} for v in views[1:-1]},
    }
    assert plot_color(summaries, color, tmp_path / "colour.png") == [views[-1]]
    assert (tmp_path / "colour.png").is_file()


@needs_chromium
def test_the_report_opens_in_a_browser_with_every_figure(documented) -> None:
    path, _, _ = documented
    with chromium_page() as page:
        page.goto(path.as_uri())
        sizes = page.eval_on_selector_all(
            "img", "images => images.map(i => [i.complete, i.naturalWidth, i.naturalHeight])"
        )
        assert len(sizes) == 6  # rms, residuals, coverage, uncertainty, scene, colour
        for complete, width, height in sizes:
            assert complete and width > 200 and height > 100
        assert page.locator("#turntable-tilt").inner_text() == f"{TILT_DEG:.3f}"
