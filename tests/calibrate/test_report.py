"""The calibration report on a synthetic rig with one noisy camera and one camera that only saw one image quadrant."""

from __future__ import annotations

from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from calibrate.observations import BoardObservations
from calibrate.report import coverage_fraction, projection_uncertainty_px, summarize, write_report
from calibrate.solver import calibrate_rig
from rig.geometry.camera import CameraModel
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
        if tag == "a" and attributes.get("href"):
            self.sources.append(attributes["href"] or "")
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
