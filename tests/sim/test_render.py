"""The sim renderer against ground truth: geometry, the board's corners through the exact camera model, AA, shading."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from rig.boards import BoardSpec
from rig.geometry.transforms import rotation_about_axis
from rig.types import CameraId
from sim.array import TABLE_AXIS_WORLD, build_array
from sim.board import make_board_scene
from sim.objects import make_sphere
from sim.render import SceneRenderer
from sim.scenes import make_scene
from tests.conftest import small_config


def render(scene, config, view=CameraId(0, 0), table_deg=0.0, antialias="adaptive"):
    array = build_array(config)
    renderer = SceneRenderer(scene, config.sim.background_bgr, antialias)
    truth = array.cameras[view]
    T_rig_table = array.T_rig_table(table_deg)
    R_table_world = rotation_about_axis(TABLE_AXIS_WORLD, np.radians(table_deg)).T
    return renderer.render(truth.camera, truth.camera.T_cam_rig @ T_rig_table, R_table_world), truth, T_rig_table


def test_sphere_depth_matches_the_analytic_sphere_through_the_distorted_camera() -> None:
    config = small_config(width=320, height=240)
    view, truth, T_rig_table = render(make_sphere(0.1), config, CameraId(1, 2), table_deg=30.0)
    camera = truth.camera
    center_cam = (camera.T_cam_rig @ T_rig_table).t  # the sphere's centre is the table origin
    rays = camera.pixel_rays().reshape(-1, 3).astype(np.float64)
    b = rays @ center_cam
    disc = (b**2 - (center_cam @ center_cam - 0.1**2)).reshape(view.depth.shape)
    analytic = (b.reshape(disc.shape) - np.sqrt(np.maximum(disc, 0))) * rays[:, 2].reshape(disc.shape)
    inner = view.mask & (disc > 0.05 * 0.1**2)
    assert inner.sum() > 2000
    # The faceted sphere lies inside the true one by at most its sagitta (no face plane is closer to the centre than
    # radius - sagitta); along an oblique ray that grows by 1 / cos(incidence) = radius / sqrt(disc).
    mesh = make_sphere(0.1).surfaces[0].mesh
    sagitta = 0.1 - np.abs(np.sum(mesh.face_normals * mesh.triangles[:, 0], axis=1)).min()
    bound = sagitta * 0.1 / np.sqrt(disc[inner]) * rays[:, 2].reshape(disc.shape)[inner] + 2e-6
    assert (np.abs(view.depth[inner] - analytic[inner]) <= bound).all()
    assert (view.mask != (disc > 0)).mean() < 0.003


def test_board_corners_land_where_the_exact_camera_model_projects_them() -> None:
    """Detect the ChArUco corners in a rendered board and compare with the true corners projected through the true,
    distorted camera: this checks texture mapping, distortion and the pixel-centre convention end to end."""
    config = small_config(width=640, height=480)
    spec = BoardSpec()
    scene = make_board_scene(spec)
    view, truth, T_rig_table = render(scene, config, CameraId(0, 1), table_deg=15.0, antialias="3x3")
    image = (np.clip(view.color, 0, 1) * 255).astype(np.uint8)
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    detector = cv2.aruco.CharucoDetector(spec.opencv_board())
    corners, ids, _, _ = detector.detectBoard(gray)
    assert ids is not None and len(ids) >= 0.8 * len(spec.chessboard_corners())
    T_table_board = np.array(scene.metadata["T_table_board"])
    board_points = spec.chessboard_corners()[ids.ravel()]
    points_table = board_points @ T_table_board[:3, :3].T + T_table_board[:3, 3]
    expected, _ = truth.camera.project(T_rig_table.apply(points_table))
    error = np.linalg.norm(corners.reshape(-1, 2) - expected, axis=1)
    assert np.sqrt(np.mean(error**2)) < 0.15, error  # saddle-point refinement on a clean, supersampled render
    assert error.max() < 0.4


def test_adaptive_antialiasing_approaches_the_supersampled_image_on_silhouettes() -> None:
    config = small_config(width=320, height=240)
    plain, _, _ = render(make_sphere(0.1), config, antialias="none")
    adaptive, _, _ = render(make_sphere(0.1), config, antialias="adaptive")
    reference, _, _ = render(make_sphere(0.1), config, antialias="4x4")
    np.testing.assert_array_equal(plain.mask, adaptive.mask)  # masks and depth stay per pixel centre
    np.testing.assert_array_equal(plain.depth, adaptive.depth)
    kernel = np.ones((3, 3), np.uint8)
    mask = plain.mask.astype(np.uint8)
    rim = (cv2.dilate(mask, kernel) - cv2.erode(mask, kernel)).astype(bool)
    error_plain = np.abs(plain.color[rim] - reference.color[rim]).mean()
    error_adaptive = np.abs(adaptive.color[rim] - reference.color[rim]).mean()
    assert error_adaptive < 0.5 * error_plain
    interior = cv2.erode(mask, np.ones((5, 5), np.uint8)).astype(bool)
    np.testing.assert_allclose(adaptive.color[interior], plain.color[interior], atol=1e-6)  # only edges resampled


def test_lights_and_backdrop_stay_fixed_in_the_world_while_the_table_turns() -> None:
    config = small_config(width=320, height=240)
    a, _, _ = render(make_sphere(0.1), config, table_deg=0.0)
    b, _, _ = render(make_sphere(0.1), config, table_deg=90.0)
    near = cv2.dilate((a.mask | b.mask).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    background = ~near  # away from the silhouette, whose anti-aliased pixels carry some of the turning texture
    np.testing.assert_allclose(a.color[background], b.color[background], atol=1e-6)
    np.testing.assert_array_equal(a.mask, b.mask)  # a sphere on the axis looks the same outline
    assert not np.allclose(a.color[a.mask], b.color[b.mask], atol=0.02)  # but its texture turned


def test_the_empty_scene_renders_the_backdrop_only() -> None:
    """The empty rig (`--sim-scene empty`, background captures): nothing to hit, so no mask, no depth, and exactly
    the backdrop a scene shows around itself."""
    config = small_config(width=320, height=240)
    empty = make_scene("empty")
    assert empty.name == "empty" and empty.surfaces == () and len(empty.combined_mesh().faces) == 0
    plate, _, _ = render(empty, config, table_deg=30.0)
    assert not plate.mask.any() and not plate.depth.any() and (plate.triangle == -1).all()
    sphere, _, _ = render(make_sphere(0.1), config, table_deg=30.0)
    away = ~cv2.dilate(sphere.mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    np.testing.assert_array_equal(plate.color[away], sphere.color[away])
    assert plate.color.std(axis=(0, 1)).max() < 0.05  # a plain cloth, a little darker towards the floor


def test_specular_highlight_is_view_dependent() -> None:
    """The brightest point of a glossy sphere sits on different surface points for far-apart cameras."""
    config = small_config(rows=2, cols=3, width=320, height=240)
    left, _, _ = render(make_sphere(0.1), config, CameraId(0, 0), antialias="none")
    right, _, _ = render(make_sphere(0.1), config, CameraId(1, 2), antialias="none")
    renderer = SceneRenderer(make_sphere(0.1))
    positions = []
    for view in (left, right):
        brightness = np.where(view.mask, view.color.sum(axis=2), 0)
        y, x = np.unravel_index(np.argmax(brightness), brightness.shape)
        positions.append(renderer.mesh.triangles[view.triangle[y, x]].mean(axis=0))
    assert np.linalg.norm(positions[0] - positions[1]) > 0.01  # > 1 cm apart on a 10 cm sphere


@pytest.mark.parametrize("mode", ["2x2", "none"])
def test_supersampling_modes_render(mode: str) -> None:
    config = small_config(width=160, height=120)
    view, _, _ = render(make_sphere(0.1), config, antialias=mode)
    assert view.color.shape == (120, 160, 3) and view.color.dtype == np.float32
    assert 0 < view.mask.mean() < 1


def test_the_backdrop_cache_stays_bounded_when_the_scene_moves_and_renders_the_same() -> None:
    """A board holder gives the scene a new orientation at every pose, so every pose is a new world-up in the
    scene's frame: the cached backdrop images stay at BACKDROP_UPS orientations per camera (unbounded, a 48-camera
    calibration of 170 poses grew to 24 GB), and an image rendered again after its entry was dropped is the same."""
    from rig.geometry.transforms import rotation_from_rvec
    from sim.render import BACKDROP_UPS

    config = small_config(width=160, height=120)
    array = build_array(config)
    renderer = SceneRenderer(make_scene("empty"), config.sim.background_bgr)
    truth = array.cameras[CameraId(0, 0)]
    T_cam_table = truth.camera.T_cam_rig @ array.T_rig_table(0.0)
    tilts = [rotation_from_rvec(np.array([0.05 * k, 0.02 * k, 0.0])) for k in range(12)]
    first = renderer.render(truth.camera, T_cam_table, tilts[0]).color
    for R in tilts[1:]:
        renderer.render(truth.camera, T_cam_table, R)
        assert len(renderer._backdrops) <= BACKDROP_UPS
    assert sum(len(images) for images in renderer._backdrops.values()) <= BACKDROP_UPS
    again = renderer.render(truth.camera, T_cam_table, tilts[0]).color  # its entry was dropped long ago
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, renderer.render(truth.camera, T_cam_table, tilts[6]).color)  # up differs
