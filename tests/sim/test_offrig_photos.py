"""Off-rig photos (`sim.offrig`): at a grid position they are the rig camera's own render; between positions,
nearer, farther and at another focal length the subject lands where the geometry puts it; exposure scales the
values; another backdrop changes the background and not the subject."""

from __future__ import annotations

import numpy as np
import pytest

from rig.config import RigConfig
from rig.errors import ConfigError
from rig.types import CameraId
from sim.array import build_array
from sim.devices import SimCamera, SimWorld
from sim.offrig import GridPose, grid_camera, pattern_backdrop, render_photo
from sim.scenes import make_scene
from sim.sensor import SHOT_NOISE_GREY_LEVELS

CONFIG = RigConfig().with_updates(rig={"rows": 3, "cols": 4}, cameras={"width": 320, "height": 240})


@pytest.fixture(scope="module")
def person():
    return make_scene("person", 5)  # no glasses: every subject pixel is opaque


def test_subject_5_has_no_see_through_surfaces(person) -> None:
    assert all(s.material.opacity == 1.0 for s in person.surfaces)


def test_a_grid_position_is_the_rig_camera(person) -> None:
    world = SimWorld(CONFIG, build_array(CONFIG), person, workers=1)
    try:
        color, depth, mask = world.render(CameraId.parse("r1c2"), 0.0)
        for camera in ("r1c2", GridPose(1, 2)):
            photo = render_photo(CONFIG, person, camera, noise=False)
            np.testing.assert_array_equal(photo.color, color)
            np.testing.assert_array_equal(photo.mask, mask)
            np.testing.assert_array_equal(photo.depth, depth)
        # With noise, against the rig camera's own frame: they differ by two independent draws of the sensor noise.
        frame = SimCamera(world, CameraId.parse("r1c2"), 6).trigger().wait(30)
        photo = render_photo(CONFIG, person, "r1c2", seed=3)
    finally:
        world.close()
    difference = photo.image.astype(np.float64) - frame.image
    level = frame.image.astype(np.float64)
    sigma2 = CONFIG.sim.noise_sigma**2 + SHOT_NOISE_GREY_LEVELS**2 * level / 255.0  # per draw, grey levels^2
    inside = (level > 2) & (level < 253)  # not clipped
    ratio = np.mean(difference[inside] ** 2) / np.mean(2 * sigma2[inside] + 1 / 6)  # + the two roundings
    assert 0.9 < ratio < 1.1, ratio
    assert abs(difference[inside].mean()) < 0.05


def _reprojected(source, target) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels (N, 2) and depths (N,) in `target` of the subject's points seen by `source` (from its ground-truth
    depth), and whether each is the surface `target` sees there (its depth within 2 mm)."""
    ys, xs = np.nonzero(source.mask)
    pixels = np.stack([xs, ys], axis=1).astype(np.float64)
    points_cam = source.camera.unproject(pixels, source.depth[ys, xs])
    points_rig = source.camera.T_cam_rig.inverse().apply(points_cam)
    projected, z = target.camera.project(points_rig)
    column, row = np.round(projected).astype(int).T
    h, w = target.depth.shape
    inside = (column >= 0) & (column < w) & (row >= 0) & (row < h)
    seen = np.zeros(len(z), dtype=bool)
    seen[inside] = np.abs(target.depth[row[inside], column[inside]] - z[inside]) < 0.002
    return projected, z, seen


@pytest.mark.parametrize(
    "pose",
    [
        GridPose(1, 2.5),
        GridPose(0.5, 1.25),
        GridPose(1, 2, distance_scale=1.25),
        GridPose(1, 2, focal_scale=1.4),
        GridPose(1.5, 2.5, distance_scale=0.85, roll_deg=8.0),
    ],
    ids=["half-column", "between-four", "farther", "longer-lens", "nearer-rolled"],
)
def test_the_subject_lands_where_the_geometry_puts_it(person, pose: GridPose) -> None:
    """Every subject pixel's centre lies inside the projection, through the off-rig camera's reported model, of the
    triangle the renderer hit there; the rig camera r1c2's view, carried by its true depth into the off-rig camera,
    meets the surface that camera renders; and the subject moved in the image by more than a pixel."""
    source = render_photo(CONFIG, person, "r1c2", noise=False)
    target = render_photo(CONFIG, person, pose, noise=False)
    mesh = person.combined_mesh()
    corners, _ = target.camera.project(build_array(CONFIG).T_rig_table(0.0).apply(mesh.vertices))
    ys, xs = np.nonzero(target.mask)
    triangle = corners[mesh.faces[target.triangle[ys, xs]]]  # (N, 3, 2)
    pixel = np.stack([xs, ys], axis=1).astype(np.float64)
    edge1, edge2, offset = triangle[:, 1] - triangle[:, 0], triangle[:, 2] - triangle[:, 0], pixel - triangle[:, 0]
    det = edge1[:, 0] * edge2[:, 1] - edge1[:, 1] * edge2[:, 0]
    b1 = (offset[:, 0] * edge2[:, 1] - offset[:, 1] * edge2[:, 0]) / det
    b2 = (edge1[:, 0] * offset[:, 1] - edge1[:, 1] * offset[:, 0]) / det
    inside = (b1 >= -0.02) & (b2 >= -0.02) & (b1 + b2 <= 1.02)
    assert inside.mean() > 0.99, inside.mean()
    projected, _, seen = _reprojected(source, target)
    assert seen.mean() > 0.8  # the rest: hidden in the other view, off its frame, or on a depth edge
    start = np.stack(np.nonzero(source.mask)[::-1], axis=1)
    assert np.median(np.linalg.norm(projected[seen] - start[seen], axis=1)) > 1.0


def test_grid_camera_scales_and_rolls() -> None:
    array = build_array(CONFIG)
    base = grid_camera(array, GridPose(1, 2))
    aim = array.T_rig_world.t
    farther = grid_camera(array, GridPose(1, 2, distance_scale=1.25))
    np.testing.assert_allclose(farther.center_rig - aim, 1.25 * (base.center_rig - aim), atol=1e-12)
    longer = grid_camera(array, GridPose(1, 2, focal_scale=1.4))
    np.testing.assert_allclose(longer.K[0, 0], 1.4 * base.K[0, 0])
    rolled = grid_camera(array, GridPose(1, 2, roll_deg=90.0))
    np.testing.assert_allclose(rolled.T_cam_rig.R[2], base.T_cam_rig.R[2], atol=1e-12)  # same optical axis
    np.testing.assert_allclose(rolled.T_cam_rig.R[0], -base.T_cam_rig.R[1], atol=1e-12)  # image x -> y: clockwise
    half = grid_camera(array, GridPose(1, 2.5))
    ends = [array.cameras[CameraId.parse(v)].camera.center_rig for v in ("r1c2", "r1c3")]
    np.testing.assert_allclose(half.center_rig, 0.5 * (ends[0] + ends[1]), atol=1e-12)
    bigger = grid_camera(array, GridPose(1, 2), image_size=(640, 480))
    assert bigger.image_size == (640, 480)
    np.testing.assert_allclose(bigger.K[0, 0], 2 * base.K[0, 0])


def test_exposure_scales_the_values(person) -> None:
    plain = render_photo(CONFIG, person, GridPose(1, 1.5), seed=1)
    for factor in (0.7, 1.3):
        other = render_photo(CONFIG, person, GridPose(1, 1.5), exposure=factor, seed=1)
        ideal = plain.color * factor
        unclipped = plain.mask & (ideal.max(axis=2) < 0.98) & (plain.color.max(axis=2) < 0.98)
        ratio = other.image[unclipped].astype(np.float64).mean() / plain.image[unclipped].astype(np.float64).mean()
        # Neutral colour response (gain 1, offset 0): the 8-bit values scale with the light, within the noise's
        # averaging (a few grey levels over thousands of pixels) and the roundings.
        assert abs(ratio - factor) < 0.005, (factor, ratio)
    with pytest.raises(ConfigError, match="exposure"):
        render_photo(CONFIG, person, "r0c0", exposure=0.0)


def test_another_backdrop_changes_the_background_not_the_subject(person) -> None:
    pose = GridPose(0.5, 1.5, distance_scale=1.1)
    rig = render_photo(CONFIG, person, pose, noise=False)
    blue = render_photo(CONFIG, person, pose, backdrop=(0.82, 0.68, 0.55), noise=False)
    wall = render_photo(CONFIG, person, pose, backdrop=pattern_backdrop(2), noise=False)
    from scipy import ndimage

    core = ndimage.binary_erosion(rig.mask, iterations=2)  # away from the anti-aliased silhouette
    background = ~ndimage.binary_dilation(rig.mask, iterations=2)
    for other in (blue, wall):
        np.testing.assert_array_equal(other.mask, rig.mask)
        np.testing.assert_array_equal(other.depth, rig.depth)
        np.testing.assert_array_equal(other.color[core], rig.color[core])
        changed = np.abs(other.color[background] - rig.color[background]).max(axis=1) > 0.05
        assert changed.mean() > 0.9
    assert wall.truth["backdrop"]["kind"] == "textured" and blue.truth["backdrop"]["kind"] == "plain"
    # The wall stays in the world while the table turns: at another angle the background is the same.
    turned = render_photo(CONFIG, person, pose, backdrop=pattern_backdrop(2), noise=False, table_deg=30.0)
    still = background & ~ndimage.binary_dilation(turned.mask, iterations=2)
    # The wall's corners are rotated into the turned table frame and back (float rounding moves each ray's texture
    # coordinate a little), and OpenCV's remap samples the texture in 1/32-texel steps: a texel step of the
    # texture's largest contrast, times the brightest lighting (under 1.3), bounds the change a step makes.
    texture = pattern_backdrop(2).image
    contrast = max(np.abs(np.diff(texture, axis=a)).max() for a in (0, 1))
    np.testing.assert_allclose(turned.color[still], wall.color[still], atol=1.3 * contrast / 32)


def test_family_b_photo(person) -> None:
    face = make_scene("person-b", 2)
    photo = render_photo(CONFIG, face, GridPose(1, 1.5, focal_scale=1.2), backdrop=(0.5, 0.6, 0.7), seed=2)
    assert photo.mask.mean() > 0.1 and photo.truth["scene"] == "person-b-0002"
    assert photo.truth["grid_pose"] == {"row": 1.0, "col": 1.5, "distance_scale": 1.0, "focal_scale": 1.2,
                                        "roll_deg": 0.0}  # fmt: skip


@pytest.mark.parametrize(
    ("camera", "message"),
    [(GridPose(-1.5, 0), "row -1.5 is off the 3x4 grid"), (GridPose(0, 4.2), "col 4.2 is off"),
     (GridPose(0, 0, distance_scale=0.0), "distance_scale"), ("r5c0", "no such view"), ("front", "not a view name")],
)  # fmt: skip
def test_bad_cameras_are_named(person, camera, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        render_photo(CONFIG, person, camera)
