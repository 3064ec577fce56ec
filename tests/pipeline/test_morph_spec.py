"""The morph specification (pipeline.morph_spec): the file format round trip, curves, errors naming the file and
item, points far off the proxies, closest points, and the paper's bounding-sphere partner proposal on spheres,
ellipsoids and a torus where the answer is analytic."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.morph_spec import (
    MorphSpec,
    bounding_sphere,
    check_spec,
    closest_points,
    load_spec,
    propose_partner,
    propose_partners,
    sample_curve,
    save_spec,
)
from rig.errors import ConfigError, StorageError
from rig.geometry.mesh import TriangleMesh

N_LAT = 96  # the test spheres' latitude bands (2 N_LAT longitudes)


def uv_sphere(radius: float = 1.0, centre=(0.0, 0.0, 0.0), axes=(1.0, 1.0, 1.0), n: int = N_LAT) -> TriangleMesh:
    """A latitude-longitude sphere (or ellipsoid with semi-axes radius * axes), CCW outward."""
    theta = np.linspace(0, np.pi, n + 1)[1:-1]
    phi = np.linspace(0, 2 * np.pi, 2 * n, endpoint=False)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    ring = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    unit = np.concatenate([[[0, 0, 1.0]], ring, [[0, 0, -1.0]]])
    index = np.arange(len(ring)).reshape(n - 1, 2 * n) + 1
    nxt = np.roll(index, -1, axis=1)
    faces = [np.stack([np.zeros(2 * n, int), index[0], nxt[0]], 1)]
    faces += [np.stack([index[:-1], index[1:], nxt[:-1]], -1).reshape(-1, 3)]
    faces += [np.stack([nxt[:-1], index[1:], nxt[1:]], -1).reshape(-1, 3)]
    faces += [np.stack([np.full(2 * n, len(unit) - 1), nxt[-1], index[-1]], 1)]
    return TriangleMesh(unit * radius * np.asarray(axes) + np.asarray(centre), np.concatenate(faces))


def sphere_points(count: int, seed: int = 0) -> np.ndarray:
    directions = np.random.default_rng(seed).normal(size=(count, 3))
    return directions / np.linalg.norm(directions, axis=1, keepdims=True)


def write(path: Path, content) -> Path:
    path.write_text(json.dumps(content) if not isinstance(content, str) else content)
    return path


# --- curves and the file format -------------------------------------------------------------------------------------
def test_sample_curve_passes_its_control_points_and_reproduces_cubics() -> None:
    def cubic(t):
        return np.stack([1 + 2 * t - t**3, t**2 + 0.5 * t**3, -3 * t + 4 * t**2], axis=-1)

    control = cubic(np.array([0, 1 / 3, 2 / 3, 1.0]))
    samples = sample_curve(control, 13)  # 13 = 3 * 4 + 1: control points at samples 0, 4, 8, 12
    np.testing.assert_allclose(samples, cubic(np.linspace(0, 1, 13)), atol=1e-12)
    np.testing.assert_allclose(samples[[0, 4, 8, 12]], control, atol=1e-12)
    line = sample_curve(np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0.0]]), 7)
    np.testing.assert_allclose(line[:, 0], np.linspace(0, 3, 7), atol=1e-12)
    with pytest.raises(ValueError):
        sample_curve(control[:3], 5)


def test_round_trip_with_pairs_curves_and_units(tmp_path: Path) -> None:
    path = write(
        tmp_path / "spec.json",
        {
            "version": 1,
            "units": "mm",
            "frames": {"source": "person 1 proxy", "target": "person 2 proxy"},
            "pairs": [{"source": [10, 0, 0], "target": [0, 20, 0]}, {"source": [0, 0, 10], "target": [0, 0, 30]}],
            "curves": [
                {
                    "name": "lip",
                    "source": [[0, 0, 0], [1, 0, 0], [2, 1, 0], [3, 0, 0]],
                    "target": [[0, 0, 5], [1, 0, 5], [2, 2, 5], [3, 0, 5]],
                    "samples": 7,
                }
            ],
            "meta": {"author": "test"},
        },
    )
    spec = load_spec(path)
    assert len(spec) == 2 + 7
    assert spec.kinds == ["pair", "pair"] + ["curve:lip"] * 7
    np.testing.assert_allclose(spec.source_points[0], [0.01, 0, 0])  # mm -> m
    np.testing.assert_allclose(
        spec.target_points[2:][[0, 2, 4, 6]], np.array([[0, 0, 5], [1, 0, 5], [2, 2, 5], [3, 0, 5]]) * 1e-3
    )
    assert spec.items[3] == "curves[0] 'lip' sample 1" and spec.meta["author"] == "test"
    save_spec(spec, tmp_path / "again.json")
    again = load_spec(tmp_path / "again.json")
    assert again.kinds == spec.kinds and again.meta["units"] == "m"
    np.testing.assert_allclose(again.source_points, spec.source_points, atol=1e-15)
    np.testing.assert_allclose(again.target_points, spec.target_points, atol=1e-15)
    assert json.loads((tmp_path / "again.json").read_text())["curves"][0]["samples"] == 7
    assert again.meta["frames"]["source"] == "person 1 proxy"


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("{not json", r"not valid JSON \(line 1, column 2"),
        ([1, 2], "is a JSON object"),
        ({"units": "m", "pairs": []}, "'version' must be 1"),
        ({"version": 1, "units": "inch", "pairs": []}, "'units' must be one of"),
        ({"version": 1, "units": "m", "pairs": [], "pears": []}, r"unknown key\(s\) \['pears'\]"),
        ({"version": 1, "units": "m", "pairs": []}, "no pairs and no curves"),
        (
            {"version": 1, "units": "m", "pairs": [{"source": [0, 0, 0], "target": [0, 0, 0]}, {"source": [0, 0]}]},
            r"pairs\[1\]",
        ),
        (
            {"version": 1, "units": "m", "pairs": [{"source": [0, 0, "x"], "target": [0, 0, 0]}]},
            r"pairs\[0\]\.source: a point is \[x, y, z\]",
        ),
        (
            {"version": 1, "units": "m", "pairs": [{"source": [0, 0, float("nan")], "target": [0, 0, 0]}]},
            r"pairs\[0\]\.source",
        ),
        (
            {
                "version": 1,
                "units": "m",
                "curves": [{"name": "c", "source": [[0, 0, 0]] * 3, "target": [[0, 0, 0]] * 4, "samples": 5}],
            },
            r"curves\[0\]\.source must be a list of 4 points",
        ),
        (
            {
                "version": 1,
                "units": "m",
                "curves": [{"name": "c", "source": [[0, 0, 0]] * 4, "target": [[0, 0, 0]] * 4, "samples": 1}],
            },
            r"curves\[0\]\.samples must be an integer",
        ),
    ],
)
def test_malformed_files_are_named(tmp_path: Path, content, message: str) -> None:
    path = write(tmp_path / "bad.json", content if isinstance(content, str) else json.dumps(content))
    with pytest.raises(ConfigError, match=message) as error:
        load_spec(path)
    assert str(path) in str(error.value)


def test_missing_file_is_a_storage_error(tmp_path: Path) -> None:
    with pytest.raises(StorageError, match="no such correspondence file"):
        load_spec(tmp_path / "absent.json")


# --- surfaces -------------------------------------------------------------------------------------------------------
def test_closest_points_are_exact_against_brute_force() -> None:
    import trimesh.triangles

    mesh = uv_sphere(0.1, n=24)
    # a mesh with faces of very different sizes: one large triangle added far away
    big = TriangleMesh(np.array([[1.0, 0, 0], [3.0, 0, 0], [2.0, 2.0, 0.5]]), np.array([[0, 1, 2]]))
    mesh = TriangleMesh.concatenate([mesh, big])
    points = np.concatenate([sphere_points(50) * 0.13, np.random.default_rng(1).uniform(-1, 3, (50, 3))])
    closest, distance = closest_points(mesh, points)
    for point, found, d in zip(points, closest, distance, strict=True):
        candidates = trimesh.triangles.closest_point(mesh.triangles, np.repeat(point[None], len(mesh.faces), 0))
        truth = np.linalg.norm(candidates - point, axis=1).min()
        assert abs(d - truth) < 1e-12 and abs(np.linalg.norm(found - point) - d) < 1e-12


def test_check_spec_names_points_far_off_their_surface(tmp_path: Path) -> None:
    source, target = uv_sphere(0.10), uv_sphere(0.15, centre=(0.3, 0, 0))
    u = sphere_points(5)
    path = tmp_path / "spec.json"
    spec = MorphSpec(0.10 * u, 0.15 * u + [0.3, 0, 0], ["pair"] * 5, {"path": str(path)})
    check_spec(spec, source, target)  # on the surfaces (the tessellation is 0.01 mm inside)
    spec.source_points[1] *= 1.2  # 2 cm off: beyond 2 % of the 0.35 m diagonal (7 mm)
    spec.target_points[3] = [0.3, 0, 0]  # the target's centre
    with pytest.raises(ConfigError) as error:
        check_spec(spec, source, target)
    message = str(error.value)
    assert str(path) in message and "2 point(s)" in message
    assert "pairs[1]: source point 0.02001 m from the source proxy (tolerance 0.006928)" in message
    assert "pairs[3]: target point 0.15 m from the target proxy (tolerance 0.01039)" in message
    check_spec(spec, source, target, tolerance=0.2)  # a caller's tolerance
    with pytest.raises(ConfigError, match="'c' control point 2"):
        bad_curve = MorphSpec(np.zeros((0, 3)), np.zeros((0, 3)), [], {"path": "x.json"})
        from pipeline.morph_spec import Curve

        control = 0.10 * sphere_points(4, seed=2)
        control[2] *= 1.5
        bad_curve.curves.append(Curve("c", control, 0.15 * sphere_points(4, seed=2) + [0.3, 0, 0], 5))
        check_spec(bad_curve, source, target)


# --- the paper's partner proposal -----------------------------------------------------------------------------------
def tessellation_bound(radius: float, n: int = N_LAT, incidence_cos: float = 1.0) -> float:
    """How far inside the true surface the mesh may lie along a ray: the sagitta of a face whose diagonal spans
    sqrt(2) pi / n radians, r (1 - cos(sqrt(2) pi / (2 n))), divided by the cosine of the ray's incidence."""
    return radius * (1 - np.cos(np.sqrt(2) * np.pi / (2 * n))) / incidence_cos


def test_partner_between_spheres_is_the_same_direction() -> None:
    source = uv_sphere(0.10, centre=(0.02, -0.01, 0.03))
    target = uv_sphere(0.16, centre=(0.5, 0.2, -0.1))
    centre, radius = bounding_sphere(target)
    np.testing.assert_allclose(centre, [0.5, 0.2, -0.1], atol=1e-12)  # symmetric mesh: centroid exact
    assert radius == pytest.approx(0.16, rel=1e-12)  # the poles are vertices
    u = sphere_points(200)
    partners, hit = propose_partners(0.10 * u + [0.02, -0.01, 0.03], source, target)
    assert hit.all()
    expected = 0.16 * u + [0.5, 0.2, -0.1]
    # source points off the mesh by the tessellation bend the direction by <= bound / r; the target mesh lies
    # inside its sphere by <= bound: both add up
    bound = 0.16 * tessellation_bound(0.10) / 0.10 + tessellation_bound(0.16) + 1e-6
    assert np.linalg.norm(partners - expected, axis=1).max() <= bound
    np.testing.assert_allclose(propose_partner(0.10 * u[0] + [0.02, -0.01, 0.03], source, target), partners[0])


def test_partner_on_an_ellipsoid_is_the_analytic_ray_hit() -> None:
    source = uv_sphere(0.10)
    axes = np.array([1.6, 1.0, 0.7])
    target = uv_sphere(0.10, centre=(0.0, 0.3, 0.0), axes=axes)
    u = sphere_points(200, seed=4)
    partners, hit = propose_partners(0.10 * u, source, target)
    assert hit.all()
    # the ray c + s u meets the ellipsoid sum((s u_i / a_i)^2) = 1 at s = 1 / sqrt(sum(u_i^2 / a_i^2))
    axes_m = 0.10 * axes
    s = 1 / np.sqrt(np.sum(u**2 / axes_m**2, axis=1))
    expected = s[:, None] * u + [0.0, 0.3, 0.0]
    # incidence: cos between the ray and the ellipsoid normal, at the worst point
    normal = expected - [0.0, 0.3, 0.0]
    normal = normal / axes_m**2
    cos = np.abs(np.sum(normal * u, axis=1)) / np.linalg.norm(normal, axis=1)
    bound = 0.16 * tessellation_bound(0.10) / 0.10 + tessellation_bound(0.16, incidence_cos=cos.min()) + 1e-6
    error = np.linalg.norm(partners - expected, axis=1)
    assert error.max() <= bound, (error.max(), bound)


def test_partner_through_a_hole_falls_back_to_the_closest_surface_point() -> None:
    from sim.objects import make_torus

    torus = make_torus().combined_mesh()  # ring in the x-z plane, hole along y, major 0.09 m, minor 0.035 m
    sphere = uv_sphere(0.10)
    through_hole = np.array([0.3, -1.0, 0.1]) / np.linalg.norm([0.3, -1.0, 0.1])  # steep: passes the hole
    partners, hit = propose_partners(np.array([0.10 * through_hole, [0.10, 0.0, 0.0]]), sphere, torus)
    assert not hit[0] and hit[1]
    _, distance = closest_points(torus, partners)
    assert distance.max() < 1e-7  # on the surface (the ray hit is single precision: ~1e-7 of the scene)
    # outer equator along +x: the ray from outside meets the outer rim at x = 0.09 + 0.035 (the mesh's 192 x 64
    # grid lies inside the true torus by < 0.125 (1 - cos(pi / 192)) + 0.035 (1 - cos(pi / 64)) = 0.05 mm)
    np.testing.assert_allclose(partners[1], [0.125, 0, 0], atol=1e-4)
    # through the hole: the torus point closest to the direction scaled onto the torus's bounding sphere
    centre, radius = bounding_sphere(torus)
    truth, _ = closest_points(torus, (centre + through_hole * radius)[None])
    np.testing.assert_allclose(partners[0], truth[0], atol=1e-12)


def test_the_documented_example_loads(tmp_path: Path) -> None:
    """docs/morph.md's spec file example is a valid spec (the doc and the reader agree)."""
    doc = (Path(__file__).resolve().parents[2] / "docs" / "morph.md").read_text()
    example = doc.split("```json", 1)[1].split("```", 1)[0]
    spec = load_spec(write(tmp_path / "example.json", example))
    assert spec.kinds == ["pair", "pair"] + ["curve:upper lip"] * 10
    assert spec.meta["origin"][:2] == ["file", "feature"] and spec.meta["frames"]["target"] == "person 2 proxy"


@pytest.mark.parametrize("automatic", [True, False], ids=["auto", "file"])
def test_a_stage_without_surface_names_what_to_check(tmp_path, automatic: bool) -> None:
    """A stage whose morphed depth is empty in every view stops with the cause for the correspondences used:
    automatic ones are not told to use --correspondences auto (what the issue found a new user was told)."""
    import cv2

    from pipeline.morph import _reconstruct_stage_task, _StageTask

    stage = tmp_path / "stage_01"
    (stage / "views").mkdir(parents=True)
    (stage / "depth").mkdir()
    (stage / "cameras.json").write_text('{"depth_scale_m": 0.0001}')
    for name in ("a", "b"):
        cv2.imwrite(str(stage / "views" / f"{name}.png"), np.zeros((16, 16, 3), np.uint8))
        cv2.imwrite(str(stage / "depth" / f"{name}.png"), np.zeros((16, 16), np.uint16))
    task = _StageTask(1, 0.25, str(stage), ["a", "b"], [], 6, automatic)
    with pytest.raises(ConfigError, match=r"stage 01 \(α = 0.250\): almost no surface") as raised:
        _reconstruct_stage_task(task)
    message = str(raised.value)
    if automatic:
        assert "automatic correspondences" in message and "--correspondences auto" not in message
        assert "--correspondences FILE" in message
    else:
        assert "--correspondences auto" in message
