"""2D morphs per view (pipeline.morph2d, pipeline.piecewise_affine) against ground truth: a textured plane under a
known affine warp (endpoints exact, mid-α against the analytically warped texture with a bound derived from the
interpolation error), the rasterized map against scikit-image's PiecewiseAffineTransform, the depth-test classes
and masking on constructed depth images, a fold resolved by depth order, and two ray-cast spheres."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import Delaunay

from pipeline.morph2d import BOTH, DISCARDED, SOURCE_ONLY, TARGET_ONLY, morph_view, prepare_view
from pipeline.morph_spec import MorphSpec
from pipeline.piecewise_affine import TriangleWarp, rasterize, warp_map
from rig.errors import ConfigError
from rig.geometry.camera import CameraModel
from rig.geometry.mesh import TriangleMesh
from rig.geometry.raycast import RayCaster
from rig.geometry.transforms import look_at

WIDTH, HEIGHT = 240, 180
K = np.array([[250.0, 0, (WIDTH - 1) / 2], [0, 250.0, (HEIGHT - 1) / 2], [0, 0, 1]])
CAMERA = CameraModel((WIDTH, HEIGHT), K)
# texture: per channel a sum of plane waves a sin(w . p + phase), p in pixels; (amplitude, wx, wy, phase)
WAVES = [
    [(0.20, 0.13, 0.05, 0.3), (0.12, -0.04, 0.11, 1.0), (0.08, 0.09, -0.10, 2.0)],
    [(0.18, 0.07, 0.12, 0.7), (0.10, 0.12, -0.03, 2.5), (0.09, -0.10, -0.08, 0.1)],
    [(0.16, -0.11, 0.06, 1.9), (0.14, 0.05, 0.09, 0.4), (0.07, 0.02, 0.14, 1.3)],
]


def texture(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(…, 3) float64 in [0, 1] at pixel positions x, y."""
    return np.stack([0.5 + sum(a * np.sin(wx * x + wy * y + p) for a, wx, wy, p in waves) for waves in WAVES], -1)


def texture_bounds(jacobian: np.ndarray) -> tuple[float, float]:
    """(max |f_xx| + max |f_yy|, max |grad f|) over the channels of texture(J p): the constants of the bilinear
    interpolation error bound (|f_xx| + |f_yy|) / 8 and of a sample-position error (|grad f| |dp|)."""
    second, first = 0.0, 0.0
    for waves in WAVES:
        w = np.array([[wx, wy] for _, wx, wy, _ in waves]) @ jacobian  # frequencies of f(J p)
        a = np.array([a for a, *_ in waves])
        second = max(second, float(np.sum(a * w[:, 0] ** 2) + np.sum(a * w[:, 1] ** 2)))
        first = max(first, float(np.sum(a * np.linalg.norm(w, axis=1))))
    return second, first


def to_image(values: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(values * 255), 0, 255).astype(np.uint8)


def pixel_grid() -> tuple[np.ndarray, np.ndarray]:
    y, x = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float64)
    return x, y


def affine_apply(G: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return G[0, 0] * x + G[0, 1] * y + G[0, 2], G[1, 0] * x + G[1, 1] * y + G[1, 2]


def interior(pairs, alpha: float) -> np.ndarray:
    """(H, W) bool: pixels that both meshes cover with triangles of pair vertices only (no border point), where
    the morph of a globally affine correspondence is itself exactly affine."""
    region = np.ones((HEIGHT, WIDTH), bool)
    for mesh in (pairs.source_mesh, pairs.target_mesh):
        warp = mesh.warp(alpha)
        tid = rasterize(warp, (0, 0, WIDTH, HEIGHT))
        inner = np.append((mesh.pairs[mesh.triangles] >= 0).all(axis=1), False)
        region &= inner[tid]
    return region


@pytest.fixture(scope="module")
def affine_plane():
    """A plane at 1.0 m seen with texture(p); the target is the plane at 1.3 m with texture(G^-1 p)."""
    G = np.array([[1.04 * np.cos(0.07), -1.04 * np.sin(0.07), 7.0], [1.04 * np.sin(0.07), 1.04 * np.cos(0.07), -5.0]])
    G_inv = np.linalg.inv(np.vstack([G, [0, 0, 1]]))[:2]
    x, y = pixel_grid()
    source = to_image(texture(x, y))
    target = to_image(texture(*affine_apply(G_inv, x, y)))
    rng = np.random.default_rng(3)
    p = rng.uniform([4, 4], [WIDTH - 5, HEIGHT - 5], (150, 2))
    q = np.stack(affine_apply(G, p[:, 0], p[:, 1]), axis=1)
    spec = MorphSpec(
        CAMERA.unproject(p, np.full(len(p), 1.0)), CAMERA.unproject(q, np.full(len(q), 1.3)), ["pair"] * 150
    )
    depths = (np.full((HEIGHT, WIDTH), 1.0, np.float32), np.full((HEIGHT, WIDTH), 1.3, np.float32))
    pairs = prepare_view(spec, CAMERA, *depths, name="plane")
    return {"G": G, "source": source, "target": target, "depths": depths, "pairs": pairs, "p": p, "q": q}


def test_affine_plane_endpoints_reproduce_the_targets(affine_plane) -> None:
    pairs, (source_depth, target_depth) = affine_plane["pairs"], affine_plane["depths"]
    # pairs projecting outside the target image are not visible there; they are source-only
    assert pairs.counts["both"] + pairs.counts["source-only"] == 150 and pairs.counts["both"] > 120
    for alpha, image, depth in ((0.0, affine_plane["source"], 1.0), (1.0, affine_plane["target"], 1.3)):
        result = morph_view(pairs, affine_plane["source"], source_depth, affine_plane["target"], target_depth, alpha)
        mask = result.mask
        region = interior(pairs, alpha)
        assert (mask | ~region).all()  # both targets contribute everywhere inside the pairs' triangles
        assert mask.sum() > 0.8 * WIDTH * HEIGHT
        # identity sampling at integer positions with weight 1: the endpoint is the target itself, bit for bit
        np.testing.assert_array_equal(result.image[mask], image[mask])
        np.testing.assert_array_equal(result.depth[mask], np.float32(depth))
        assert (result.image[~mask] == 0).all() and (result.depth[~mask] == 0).all()


def test_affine_plane_mid_alpha_matches_the_analytic_warp(affine_plane) -> None:
    G, pairs = affine_plane["G"], affine_plane["pairs"]
    alpha = 0.5
    result = morph_view(
        pairs,
        affine_plane["source"],
        *affine_plane["depths"][:1],
        affine_plane["target"],
        affine_plane["depths"][1],
        alpha,
    )
    G_alpha = (1 - alpha) * np.vstack([np.eye(2, 3), [0, 0, 1]]) + alpha * np.vstack([G, [0, 0, 1]])
    to_source = np.linalg.inv(G_alpha)[:2]
    x, y = pixel_grid()
    # both targets show the same texture point: texture(G_alpha^-1 y) (the target image is texture(G^-1 .))
    expected = 255 * texture(*affine_apply(to_source, x, y))
    region = interior(pairs, alpha) & result.mask
    assert region.sum() > 0.6 * WIDTH * HEIGHT
    # Error bound per pixel (8-bit levels): the input images' rounding 0.5; bilinear interpolation
    # 255 (|f_xx| + |f_yy|) / 8 with f either target's texture in its own pixels; cv2.remap's sample positions
    # rounded to 1/32 px (|dp| <= sqrt(2)/64 px) times 255 |grad f|; remap's and addWeighted's rounding 0.5 each.
    bounds = [texture_bounds(np.eye(2)), texture_bounds(np.linalg.inv(G[:, :2]))]
    second, first = max(b[0] for b in bounds), max(b[1] for b in bounds)
    bound = 0.5 + 255 * second / 8 + 255 * first * np.sqrt(2) / 64 + 0.5 + 0.5
    error = np.abs(result.image.astype(np.float64) - expected)[region]
    assert error.max() <= bound, (error.max(), bound)
    # the bound sees a wrong warp: against the texture half a pixel off, the same image fails it
    sx, sy = affine_apply(to_source, x, y)
    shifted = np.abs(result.image.astype(np.float64) - 255 * texture(sx + 0.5, sy))[region]
    assert shifted.max() > 2 * bound
    np.testing.assert_allclose(result.depth[result.mask], 1.15, rtol=1e-6)


def test_rasterized_map_matches_scikit_image() -> None:
    """The dense map of a random mesh against skimage's PiecewiseAffineTransform on the same triangulation."""
    from skimage.transform import PiecewiseAffineTransform

    rng = np.random.default_rng(5)
    width, height = 160, 120
    positions = np.concatenate(
        [rng.uniform([0, 0], [width - 1, height - 1], (60, 2)), [[-1, -1], [width, -1], [width, height], [-1, height]]]
    )
    samples = positions + rng.normal(0, 3.0, positions.shape)
    triangles = Delaunay(positions).simplices
    warp = TriangleWarp(positions, samples, triangles)
    assert not warp.folded().any()
    result = warp_map(warp, (0, 0, width, height))
    assert result.stats["uncovered"] == 0
    transform = PiecewiseAffineTransform.from_estimate(positions, samples)
    y, x = np.mgrid[0:height, 0:width]
    points = np.stack([x.ravel(), y.ravel()], axis=1).astype(np.float64)
    truth = transform(points).reshape(height, width, 2)
    difference = np.linalg.norm(result.map - truth, axis=2)
    # Pixels at least 0.75 px inside their triangle get that triangle (OpenCV's fill reaches <= 0.5 px past an
    # edge, plus the 1/16 px fixed point): float32-exact there. A pixel nearer an edge may take the neighbour
    # across it: the map is continuous, so it is off by <= 0.5 px x the jump in slope between the two.
    triangulation = Delaunay(positions)
    owner = triangulation.find_simplex(points)
    L, det = warp.barycentric
    lam = np.einsum("nkj,nj->nk", L[owner], np.c_[points, np.ones(len(points))])
    corners = positions[triangles[owner]]
    edge = np.stack([np.linalg.norm(corners[:, (k + 1) % 3] - corners[:, (k + 2) % 3], axis=1) for k in range(3)], 1)
    distance_to_edges = lam * np.abs(det[owner])[:, None] / edge  # distance to the edge opposite vertex k
    inner = (distance_to_edges >= 0.75).all(axis=1).reshape(height, width)
    assert inner.mean() > 0.6
    assert difference[inner].max() < 1e-3
    slopes = warp.affine[:, :, :2]
    neighbours = triangulation.neighbors
    jump = max(
        float(np.linalg.norm(slopes[t] - slopes[n], ord=2))
        for t in range(len(triangles))
        for n in neighbours[t]
        if n >= 0
    )
    assert difference.max() <= (0.5 + 1 / 16) * np.sqrt(2) * jump + 1e-3, (difference.max(), jump)


def _plane_spec(points_px: np.ndarray, depth: float | np.ndarray) -> np.ndarray:
    return CAMERA.unproject(points_px, np.broadcast_to(np.asarray(depth, float), (len(points_px),)))


def test_depth_test_classes_and_partial_occlusion() -> None:
    """Far plane at 1 m in both; a near box (0.5 m) top-left in the source, top-right in the target."""
    source_depth = np.full((HEIGHT, WIDTH), 1.0, np.float32)
    target_depth = source_depth.copy()
    source_depth[:80, :100] = 0.5
    target_depth[:80, 140:] = 0.5
    both = np.array([[30.0, 120.0], [120.0, 150.0], [200.0, 130.0], [60.0, 170.0]])
    behind_source_box = np.array([[20.0, 20.0], [60.0, 40.0], [90.0, 70.0]])  # far plane there: target sees it
    behind_target_box = np.array([[160.0, 30.0], [220.0, 60.0]])
    points_px = np.concatenate([both, behind_source_box, behind_target_box])
    points = _plane_spec(points_px, 1.0)
    far_behind = _plane_spec(np.array([[120.0, 100.0]]), 2.0)  # behind the plane in both: discarded
    behind_camera = np.array([[0.0, 0.0, -1.0]])
    points = np.concatenate([points, far_behind, behind_camera])
    spec = MorphSpec(points, points, ["pair"] * len(points))
    pairs = prepare_view(spec, CAMERA, source_depth, target_depth)
    expected = [BOTH] * 4 + [TARGET_ONLY] * 3 + [SOURCE_ONLY] * 2 + [DISCARDED, DISCARDED]
    np.testing.assert_array_equal(pairs.classes, expected)
    assert pairs.counts == {"both": 4, "source-only": 2, "target-only": 3, "discarded": 2, "pairs": 11}
    # partially occluded pairs are kept in the target that sees them only
    assert sorted(p for p in pairs.source_mesh.pairs if p >= 0) == [0, 1, 2, 3, 7, 8]
    assert sorted(p for p in pairs.target_mesh.pairs if p >= 0) == [0, 1, 2, 3, 4, 5, 6]
    assert pairs.fallback is None


def test_a_pixel_seen_by_one_target_only_is_masked() -> None:
    source_depth = np.full((HEIGHT, WIDTH), 1.0, np.float32)
    target_depth = source_depth.copy()
    source_depth[:, 150:] = 0.0  # no surface on the right in the source
    rng = np.random.default_rng(1)
    points_px = rng.uniform([5, 5], [140, HEIGHT - 5], (40, 2))
    points = _plane_spec(points_px, 1.0)
    spec = MorphSpec(points, points, ["pair"] * len(points))
    pairs = prepare_view(spec, CAMERA, source_depth, target_depth)
    image = np.full((HEIGHT, WIDTH, 3), 100, np.uint8)
    result = morph_view(pairs, image, source_depth, image, target_depth, 0.5)
    # identity pairs: the warp is the identity, so the mask is exactly where both have surface
    np.testing.assert_array_equal(result.mask, (source_depth > 0) & (target_depth > 0))
    x0, y0, x1, y1 = result.info["roi"]  # the work is limited to where both surfaces can land
    assert x1 < WIDTH and result.info["contributing"]["target"] == (x1 - x0) * (y1 - y0)
    assert result.info["contributing"]["source"] == 150 * HEIGHT


def test_overlapping_regions_resolved_by_depth() -> None:
    """A near red patch (0.5 m) slides 80 px right over a far blue plane (1 m): halfway, the mesh folds where the
    patch's vertices pass the plane's, and the patch (nearer) must cover the plane there."""
    source_depth = np.full((HEIGHT, WIDTH), 1.0, np.float32)
    target_depth = source_depth.copy()
    source_image = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    source_image[:] = (200, 40, 40)  # blue (BGR)
    target_image = source_image.copy()
    source_depth[60:120, 40:80] = 0.5
    source_image[60:120, 40:80] = (40, 40, 200)  # red
    target_depth[60:120, 120:160] = 0.5
    target_image[60:120, 120:160] = (40, 40, 200)
    patch = np.array([[x, y] for x in np.linspace(41, 78, 5) for y in np.linspace(61, 118, 5)])
    plane = np.array([[x, y] for x in np.arange(10, 231, 20.0) for y in np.arange(10, 171, 20.0)])
    plane = plane[
        ~(
            ((plane[:, 0] > 36) & (plane[:, 0] < 84))
            | ((plane[:, 0] > 116) & (plane[:, 0] < 164)) & (plane[:, 1] > 56) & (plane[:, 1] < 124)
        )
    ]
    source = np.concatenate([_plane_spec(patch, 0.5), _plane_spec(plane, 1.0)])
    target = np.concatenate([_plane_spec(patch + np.array([80.0, 0.0]), 0.5), _plane_spec(plane, 1.0)])
    spec = MorphSpec(source, target, ["pair"] * len(source))
    pairs = prepare_view(spec, CAMERA, source_depth, target_depth)
    result = morph_view(pairs, source_image, source_depth, target_image, target_depth, 0.5)
    assert result.info["folded_triangles"]["source"] > 0 and result.info["folded_triangles"]["target"] > 0
    centre = result.image[75:105, 90:110].reshape(-1, 3)
    assert (np.abs(centre.astype(int) - (40, 40, 200)).max(axis=1) <= 2).mean() > 0.95
    np.testing.assert_allclose(result.depth[75:105, 90:110], 0.5, atol=1e-4)


def test_too_few_pairs_fall_back_and_bad_sizes_are_named() -> None:
    depth = np.full((HEIGHT, WIDTH), 1.0, np.float32)
    points = _plane_spec(np.array([[50.0, 50.0], [100.0, 80.0]]), 1.0)
    spec = MorphSpec(points, points + np.array([0.01, 0.0, 0.0]), ["pair"] * 2)
    pairs = prepare_view(spec, CAMERA, depth, depth, name="r1c2")
    assert pairs.fallback is not None and "2 pair(s) visible" in pairs.fallback
    a = np.full((HEIGHT, WIDTH, 3), 100, np.uint8)
    b = np.full((HEIGHT, WIDTH, 3), 200, np.uint8)
    result = morph_view(pairs, a, depth, b, depth, 0.25)
    assert result.info["fallback"] == pairs.fallback
    assert result.mask.all() and (result.image == 125).all()  # unwarped cross-dissolve
    with pytest.raises(ConfigError, match=r"view r1c2: target depth image is \(90, 120\)"):
        prepare_view(spec, CAMERA, depth, depth[::2, ::2], name="r1c2")
    with pytest.raises(ConfigError, match="view r1c2: source image is"):
        morph_view(pairs, a[:, :100], depth, b, depth, 0.5)
    with pytest.raises(ConfigError, match="view r1c2: source depth image"):
        morph_view(pairs, a, depth[:10], b, depth, 0.5)


def _uv_sphere(radius: float, n: int = 64) -> TriangleMesh:
    theta = np.linspace(0, np.pi, n + 1)[1:-1]
    phi = np.linspace(0, 2 * np.pi, 2 * n, endpoint=False)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    ring = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    vertices = np.concatenate([[[0, 0, 1.0]], ring, [[0, 0, -1.0]]]) * radius
    index = np.arange(len(ring)).reshape(n - 1, 2 * n) + 1
    nxt = np.roll(index, -1, axis=1)
    faces = [np.stack([np.zeros(2 * n, int), index[0], nxt[0]], 1)]
    faces += [np.stack([index[:-1], index[1:], nxt[:-1]], -1).reshape(-1, 3)]
    faces += [np.stack([nxt[:-1], index[1:], nxt[1:]], -1).reshape(-1, 3)]
    faces += [np.stack([np.full(2 * n, len(vertices) - 1), nxt[-1], index[-1]], 1)]
    return TriangleMesh(vertices, np.concatenate(faces))


def test_two_ray_cast_spheres_morph_between_radii() -> None:
    """Spheres of 0.10 m and 0.14 m about one centre, 0.6 m from the camera; pair i is the same direction u_i on
    both (r u_i), and the colour is a function of the direction, so both show the same texture point there."""
    size = (200, 150)
    camera = CameraModel(
        size,
        np.array([[260.0, 0, 99.5], [0, 260.0, 74.5], [0, 0, 1]]),
        np.zeros(5),
        look_at(np.array([0.0, -0.6, 0.0]), np.zeros(3), np.array([0.0, 0.0, 1.0])),
    )
    radii = (0.10, 0.14)
    views = []
    for radius in radii:
        geometry = RayCaster(_uv_sphere(radius)).render(camera, camera.T_cam_rig)
        rays = camera.pixel_rays().reshape(-1, 3).astype(np.float64)
        distance = np.where(geometry.mask, geometry.distance, 1.0).reshape(-1, 1)
        points = camera.T_cam_rig.inverse().apply(rays * distance)
        u = points / radius
        colour = texture(40 * np.arctan2(u[:, 1], u[:, 0]), 40 * u[:, 2]).reshape(size[1], size[0], 3)
        image = np.where(geometry.mask[..., None], to_image(colour), 0).astype(np.uint8)
        views.append((image, geometry.depth))
    golden = np.pi * (3 - np.sqrt(5))
    k = np.arange(300)
    z = 1 - 2 * (k + 0.5) / 300
    u = np.stack([np.sqrt(1 - z**2) * np.cos(golden * k), np.sqrt(1 - z**2) * np.sin(golden * k), z], 1)
    spec = MorphSpec(radii[0] * u, radii[1] * u, ["pair"] * 300)
    pairs = prepare_view(spec, camera, views[0][1], views[1][1])
    # r u is visible from the camera centre C where C . u > r (minus grazing points at the rim)
    facing = u @ camera.center_rig
    in_both, in_small_only = int(np.sum(facing > radii[1])), int(np.sum((facing > radii[0]) & (facing <= radii[1])))
    assert in_both - 6 <= pairs.counts["both"] <= in_both
    assert in_small_only - 6 <= pairs.counts["source-only"] <= in_small_only + 6
    assert pairs.counts["target-only"] <= 3
    for alpha, (image, depth) in ((0.0, views[0]), (1.0, views[1])):
        result = morph_view(pairs, views[0][0], views[0][1], views[1][0], views[1][1], alpha)
        np.testing.assert_array_equal(result.image[result.mask], image[result.mask])
        np.testing.assert_array_equal(result.depth[result.mask], depth[result.mask])
        assert result.mask.sum() > 0.9 * (depth > 0).sum()
    result = morph_view(pairs, views[0][0], views[0][1], views[1][0], views[1][1], 0.5)
    rays = camera.pixel_rays()[result.mask].astype(np.float64)
    points = camera.T_cam_rig.inverse().apply(rays / rays[:, 2:3] * result.depth[result.mask][:, None])
    radius = np.linalg.norm(points, axis=1)
    # Ideal: the sphere of 0.12 m. Under orthographic projection the morph of radial pairs is exact; perspective
    # bends it by about (r2 - r1)^2 / (8 d) = 0.33 mm (d = 0.6 m), outwards; linear interpolation over the pairs'
    # triangles (edges ~0.2 rad of the sphere) by up to r (1 - cos 0.1) = 0.6 mm. Measured: median +0.2 mm,
    # 95 % within 0.3 mm.
    assert np.abs(np.median(radius) - 0.12) < 0.4e-3
    assert np.quantile(np.abs(radius - 0.12), 0.95) < 0.33e-3 + 0.6e-3


def test_single_target_pixels_by_policy() -> None:
    """The source has surface everywhere, the target only on the left: under "endpoints" the source is kept
    whole at α = 0, the paper's "discard" drops its right half at every α, "dominant" keeps it while α < 0.5."""
    source_depth = np.full((HEIGHT, WIDTH), 1.0, np.float32)
    target_depth = source_depth.copy()
    target_depth[:, 150:] = 0.0
    points = _plane_spec(np.random.default_rng(2).uniform([5, 5], [140, HEIGHT - 5], (40, 2)), 1.0)
    pairs = prepare_view(MorphSpec(points, points, ["pair"] * 40), CAMERA, source_depth, target_depth)
    source = np.full((HEIGHT, WIDTH, 3), 60, np.uint8)
    target = np.full((HEIGHT, WIDTH, 3), 160, np.uint8)
    both = (source_depth > 0) & (target_depth > 0)

    def run(alpha: float, policy: str):
        return morph_view(pairs, source, source_depth, target, target_depth, alpha, single_target=policy)

    whole = run(0.0, "endpoints")
    assert whole.mask.all() and (whole.image == 60).all() and (whole.depth == 1.0).all()
    np.testing.assert_array_equal(run(1.0, "endpoints").mask, both)  # the target has no right half
    np.testing.assert_array_equal(run(0.5, "endpoints").mask, both)
    np.testing.assert_array_equal(run(0.0, "discard").mask, both)
    dominant = run(0.25, "dominant")
    assert dominant.mask.all()
    assert (dominant.image[:, 160:] == 60).all() and (dominant.image[:, :140] == 85).all()  # 0.75 * 60 + 0.25 * 160
    np.testing.assert_array_equal(run(0.75, "dominant").mask, both)
    with pytest.raises(ConfigError, match="single_target must be one of"):
        run(0.5, "keep")


def test_samples_that_are_not_partners_are_discarded() -> None:
    """Far plane at 1 m in both, identity pairs on a grid. The target has a near box (0.5 m) in front of some pairs
    (their partners are hidden: source-only) and a window onto a plane at 2 m where no pair lies. At α = 0.5 the
    target's samples there are the box and the far plane, not the pairs' surface: a blend would put points at
    0.75 m and 1.5 m, on neither target. They are discarded (the sample lies more than 3 % outside the depth range
    of its triangle's pairs, and of the partners of the other mesh's triangle there); the endpoints stay whole."""
    source_depth = np.full((HEIGHT, WIDTH), 1.0, np.float32)
    target_depth = source_depth.copy()
    target_depth[40:90, 40:100] = 0.5  # occluder
    target_depth[100:150, 150:210] = 2.0  # seen through a window
    grid = np.array([[x, y] for x in np.arange(6.0, WIDTH, 16) for y in np.arange(6.0, HEIGHT, 16)])
    in_window = (grid[:, 0] > 140) & (grid[:, 0] < 220) & (grid[:, 1] > 90) & (grid[:, 1] < 160)
    points = _plane_spec(grid[~in_window], 1.0)
    spec = MorphSpec(points, points, ["pair"] * len(points))
    pairs = prepare_view(spec, CAMERA, source_depth, target_depth)
    assert pairs.counts["source-only"] > 0
    image = np.full((HEIGHT, WIDTH, 3), 100, np.uint8)
    result = morph_view(pairs, image, source_depth, image, target_depth, 0.5)
    assert result.info["range_rejected"] > 0.9 * (40 * 60 + 50 * 60)
    kept = result.depth[result.mask]
    np.testing.assert_allclose(kept, 1.0, atol=1e-4)  # only the surface both targets share is left
    assert not result.mask[45:85, 45:95].any() and not result.mask[105:145, 155:205].any()
    assert result.mask.sum() >= (target_depth == 1.0).sum() - 6 * (HEIGHT + WIDTH)  # and nearly all of it
    literal = morph_view(pairs, image, source_depth, image, target_depth, 0.5, surface_tolerance=None)
    assert np.isclose(literal.depth[60, 70], 0.75) and np.isclose(literal.depth[125, 180], 1.5)
    start = morph_view(pairs, image, source_depth, image, target_depth, 0.0)
    end = morph_view(pairs, image, source_depth, image, target_depth, 1.0)
    assert start.mask.all() and (start.depth == source_depth).all()
    assert end.mask.all() and (end.depth == target_depth).all()
