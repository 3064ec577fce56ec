"""rig.geometry against independent ground truth: OpenCV's own projection, analytic spheres, exact inverses."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from rig.geometry import CameraModel, RayCaster, Transform, TriangleMesh, intrinsics_from_fov, look_at
from rig.geometry.transforms import angle_between_rotations_rad, rotation_about_axis, rvec_from_rotation

STRONG_DISTORTION = [-0.30, 0.12, 1.5e-3, -1e-3, -0.02]


def random_transform(rng: np.random.Generator) -> Transform:
    return Transform.from_rvec(rng.normal(0, 1.0, 3), rng.normal(0, 0.5, 3))


def test_transform_inverse_and_composition() -> None:
    rng = np.random.default_rng(1)
    T_a_b, T_b_c = random_transform(rng), random_transform(rng)
    points_c = rng.normal(size=(20, 3))
    np.testing.assert_allclose((T_a_b @ T_b_c).apply(points_c), T_a_b.apply(T_b_c.apply(points_c)), atol=1e-12)
    np.testing.assert_allclose(T_a_b.inverse().apply(T_a_b.apply(points_c)), points_c, atol=1e-12)
    np.testing.assert_allclose(Transform.from_matrix(T_a_b.as_matrix()).R, T_a_b.R)


def test_rvec_round_trip_matches_opencv() -> None:
    rng = np.random.default_rng(2)
    for angle in [1e-9, 0.3, 2.0, np.pi - 1e-8, np.pi]:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R = rotation_about_axis(axis, angle)
        np.testing.assert_allclose(R, cv2.Rodrigues(axis * angle)[0], atol=1e-9)
        back = rotation_about_axis(rvec_from_rotation(R), np.linalg.norm(rvec_from_rotation(R))) if angle > 1e-6 else R
        assert angle_between_rotations_rad(back, R) < 1e-6


def test_look_at_is_opencv_convention() -> None:
    T_cam_world = look_at(eye=[0, -1, 0], target=[0, 0, 0], up=[0, 0, 1])
    right, up, ahead = T_cam_world.apply(np.array([[0.1, 0, 0], [0, 0, 0.1], [0, 0, 0]]))
    assert right[0] > 0 and abs(right[1]) < 1e-12  # world +x is image right
    assert up[1] < 0  # world up is image up (y down)
    assert ahead[2] == pytest.approx(1.0)  # the target is 1 m ahead


def camera(dist: list[float] = STRONG_DISTORTION, size: tuple[int, int] = (640, 480)) -> CameraModel:
    K = intrinsics_from_fov(size, 60.0)
    K[0, 2] += 7.3
    K[1, 2] -= 4.1
    return CameraModel(size, K, np.array(dist), Transform.from_rvec([0.05, -0.1, 0.02], [0.01, -0.02, 0.3]))


def test_project_matches_opencv_and_unproject_inverts_it() -> None:
    cam = camera()
    rng = np.random.default_rng(3)
    points_rig = rng.uniform([-0.4, -0.3, 0.8], [0.4, 0.3, 1.6], (200, 3))
    pixels, z = cam.project(points_rig)
    expected, _ = cv2.projectPoints(points_rig, cam.T_cam_rig.rvec(), cam.T_cam_rig.t, cam.K, cam.dist)
    np.testing.assert_allclose(pixels, expected.reshape(-1, 2), atol=1e-9)
    back_cam = cam.unproject(pixels, z)
    np.testing.assert_allclose(cam.T_cam_rig.inverse().apply(back_cam), points_rig, atol=1e-7)


@pytest.mark.parametrize("count", [0, 4, 5, 8, 12, 14])
def test_projection_matches_opencv_for_every_distortion_model(count: int) -> None:
    """The numpy projection equals cv2.projectPoints for each coefficient count OpenCV accepts (rational, thin
    prism; the tilted model with a non-zero tilt is OpenCV's own)."""
    rng = np.random.default_rng(count)
    dist = rng.normal(0, 0.05, count)
    K = np.array([[800.0, 0.0, 330.0], [0.0, 780.0, 250.0], [0.0, 0.0, 1.0]])
    cam = CameraModel((640, 480), K, dist if count else np.zeros(5))
    points = rng.uniform([-0.5, -0.4, 0.6], [0.5, 0.4, 2.0], (5000, 3))
    expected, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), K, cam.dist)
    np.testing.assert_allclose(cam.project_cam(points), expected.reshape(-1, 2), atol=1e-9)
    u, v = cam.project_rows(*points.T)  # the (3, N) form the cross-view vote uses
    np.testing.assert_allclose(np.stack([u, v], axis=1), expected.reshape(-1, 2), atol=1e-9)


def test_points_behind_the_camera_project_to_nan() -> None:
    pixels = camera().project_cam(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]))
    assert np.isnan(pixels[0]).all() and np.isfinite(pixels[1]).all()


@pytest.mark.parametrize("dist", [STRONG_DISTORTION, [0.0] * 5, [-0.1, 0.02, 0, 0, 0, 0.01, 0.002, 0.001]])
def test_pixel_rays_reproject_to_their_pixels(dist: list[float]) -> None:
    """Every pixel-centre ray of the (spline-interpolated) undistortion lands back on its pixel within 1e-3 px."""
    cam = camera(dist)
    rays = cam.pixel_rays().reshape(-1, 3).astype(np.float64)
    reprojected = cam.project_cam(rays)
    ys, xs = np.mgrid[0 : cam.height, 0 : cam.width]
    error = np.abs(reprojected - np.stack([xs.ravel(), ys.ravel()], axis=1)).max()
    assert error < 1e-3
    sub = np.random.default_rng(4).uniform([0, 0], [cam.width - 1, cam.height - 1], (500, 2))
    assert np.abs(cam.project_cam(cam.rays_at(sub).astype(np.float64)) - sub).max() < 1e-3


def test_undistort_image_straightens_lines() -> None:
    """A straight 3D line rendered through the distorted camera is straight again after undistort_image."""
    cam = camera([-0.25, 0.05, 0, 0, 0])
    points = np.stack([np.linspace(-0.5, 0.5, 400), np.full(400, -0.3), np.full(400, 1.0)], axis=1)
    pixels = cam.project_cam(points)
    image = np.zeros((cam.height, cam.width), np.uint8)
    inside = (pixels[:, 0] >= 0) & (pixels[:, 0] < cam.width) & (pixels[:, 1] >= 0) & (pixels[:, 1] < cam.height)
    image[np.round(pixels[inside, 1]).astype(int), np.round(pixels[inside, 0]).astype(int)] = 255
    ys, xs = np.nonzero(image)
    assert np.ptp(ys) > 5  # distorted: the line bends
    straight = cam.undistort_image(image, cv2.INTER_NEAREST)
    ys, xs = np.nonzero(straight > 0)
    residual = ys - np.polyval(np.polyfit(xs, ys, 1), xs)
    assert np.abs(residual).max() <= 1.5


def test_json_round_trip() -> None:
    cam = camera()
    back = CameraModel.from_json(cam.to_json())
    np.testing.assert_array_equal(back.K, cam.K)
    np.testing.assert_array_equal(back.dist, cam.dist)
    np.testing.assert_array_equal(back.T_cam_rig.R, cam.T_cam_rig.R)
    assert back.image_size == cam.image_size


def test_invalid_camera_inputs() -> None:
    with pytest.raises(ValueError, match="distortion"):
        CameraModel((640, 480), np.eye(3), np.zeros(6))
    with pytest.raises(ValueError, match="image_size"):
        CameraModel((0, 480), np.eye(3))


def icosphere(radius: float, subdivisions: int = 4) -> TriangleMesh:
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return TriangleMesh(sphere.vertices, sphere.faces)


def sagitta(mesh: TriangleMesh, radius: float, center: np.ndarray) -> float:
    """How far the faceted sphere lies inside the true one at most (no face plane is nearer the centre than
    radius - sagitta), plus float32 rounding."""
    plane_distance = np.abs(np.sum(mesh.face_normals * (mesh.triangles[:, 0] - center), axis=1))
    return float(radius - plane_distance.min()) + 2e-6


def test_ray_cast_hits_a_sphere_where_geometry_says() -> None:
    mesh = icosphere(0.5, 5)
    caster = RayCaster(mesh)
    rng = np.random.default_rng(5)
    directions = rng.normal(size=(1000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    hits = caster.cast(np.zeros(3), directions)  # from the centre, every ray hits at ~radius
    assert hits.hit.all()
    assert np.abs(hits.distance - 0.5).max() <= sagitta(mesh, 0.5, np.zeros(3))
    # barycentrics reproduce the hit point; normals point outwards (away from the centre).
    corners = mesh.triangles[hits.triangle]
    u, v = hits.barycentric[:, :1], hits.barycentric[:, 1:]
    points = (1 - u - v) * corners[:, 0] + u * corners[:, 1] + v * corners[:, 2]
    np.testing.assert_allclose(points, directions * hits.distance[:, None], atol=1e-5)
    assert (np.sum(hits.normal * directions, axis=1) > 0.99).all()
    misses = caster.cast(np.array([0, 0, 5.0]), np.tile([0, 0, 1.0], (4, 1)))
    assert not misses.hit.any() and np.isinf(misses.distance).all()


def test_render_depth_of_a_sphere_matches_analytic_depth() -> None:
    """Depth rendered through a strongly distorted camera equals the analytic ray-sphere intersection."""
    cam = camera().with_pose(Transform.identity())
    radius, center = 0.2, np.array([0.03, -0.02, 1.0])
    mesh = icosphere(radius, 6).transformed(np.eye(3), center)
    image = RayCaster(mesh).render(cam, Transform.identity())
    rays = cam.pixel_rays().reshape(-1, 3).astype(np.float64)
    b = rays @ center
    disc = b**2 - (center @ center - radius**2)
    analytic = np.where(disc > 0, (b - np.sqrt(np.maximum(disc, 0))) * rays[:, 2], 0).reshape(image.depth.shape)
    disc = disc.reshape(image.depth.shape)
    both = image.mask & (disc > 0.01 * radius**2)  # away from the grazing rim
    assert both.sum() > 10000
    # A radial facet error grows along an oblique ray by 1/cos(incidence); cos(incidence) = sqrt(disc) / radius.
    bound = sagitta(mesh, radius, center) * radius / np.sqrt(disc[both]) * rays[:, 2].reshape(disc.shape)[both]
    assert (np.abs(image.depth[both] - analytic[both]) <= bound + 1e-6).all()
    mask_analytic = disc > 0
    assert (image.mask != mask_analytic).mean() < 0.002  # only rim pixels may differ
