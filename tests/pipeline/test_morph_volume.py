"""The volume morph's stage geometry (`pipeline.morph_volume`): signed distances against analytic ones, a union of
closed parts, open surfaces made solid, and the blend's topology against where the analytic blend opens a hole."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.mesh_metrics import chamfer, topology
from pipeline.morph_volume import (
    blended_field,
    grid_around,
    load_fields,
    save_fields,
    signed_distance,
    surface,
)
from rig.errors import ConfigError
from rig.geometry.mesh import TriangleMesh
from sim.objects import make_chair, make_sphere, make_torus

SPHERE_R = 0.1
TORUS_A, TORUS_B = 0.09, 0.035  # sim.objects' torus: major and minor radius, its hole along y


def mesh_of(scene) -> TriangleMesh:
    return scene.surfaces[0].mesh


def box(lo, hi) -> TriangleMesh:
    """A closed axis-aligned box, outward normals."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    faces = [
        [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5],  # x = lo, x = hi
        [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],  # y = lo, y = hi
        [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3],  # z = lo, z = hi
    ]  # fmt: skip
    mesh = TriangleMesh(corners, np.array(faces))
    outward = np.sum(mesh.face_normals * (mesh.triangles.mean(axis=1) - corners.mean(axis=0)), axis=1)
    assert np.all(outward > 0)
    return mesh


def centre_value(field: np.ndarray, grid, point) -> float:
    index = np.round((np.asarray(point) - grid.origin) / grid.cell).astype(int)
    return float(field[tuple(index)])


def test_the_distance_to_a_sphere_is_the_analytic_one() -> None:
    sphere = mesh_of(make_sphere(SPHERE_R))
    grid = grid_around([sphere], 64)
    distance, kind = signed_distance(sphere, grid)
    assert kind == "closed"
    centres = np.stack(np.meshgrid(*grid.axes(), indexing="ij"), axis=-1)
    truth = np.linalg.norm(centres, axis=-1) - SPHERE_R
    error = np.abs(distance - truth) / grid.cell
    surface_band = np.abs(truth) < 0.5 * grid.cell  # where the zero set is decided
    print(
        f"error in cells: everywhere median {np.median(error):.3f}, 99 % {np.quantile(error, 0.99):.3f}; within "
        f"half a cell of the surface median {np.median(error[surface_band]):.4f}, max {error[surface_band].max():.3f}"
    )
    assert np.all(np.sign(distance[np.abs(truth) > grid.cell]) == np.sign(truth[np.abs(truth) > grid.cell]))
    # the EDT alone is within half a cell; the grid lines' crossings make the surface band exact to a few hundredths
    assert np.quantile(error, 0.99) < 0.6
    assert np.median(error[surface_band]) < 0.02 and error[surface_band].max() < 0.1
    mesh = surface(distance, grid)
    shape = topology(mesh)
    assert shape["watertight"] and shape["genus"] == 0 and shape["components"] == 1
    radii = np.linalg.norm(mesh.vertices, axis=1)
    assert abs(np.median(radii) - SPHERE_R) < 0.05 * grid.cell, np.median(radii)
    # outward normals: the faces' normals point away from the centre
    assert np.mean(np.sum(mesh.face_normals * mesh.triangles.mean(axis=1), axis=1) > 0) > 0.999


def test_overlapping_closed_parts_are_one_solid() -> None:
    """Two boxes that overlap (the sim chair's parts, a welded-free union): inside the overlap is inside once, and
    the surface is their union's (genus 0, one component)."""
    union = TriangleMesh.concatenate(
        [box((-0.1, -0.03, -0.03), (0.05, 0.03, 0.03)), box((-0.02, -0.1, -0.03), (0.03, 0.1, 0.03))]
    )
    grid = grid_around([union], 64)
    distance, kind = signed_distance(union, grid)
    assert kind == "closed"
    assert centre_value(distance, grid, (0.0, 0.0, 0.0)) < -0.02  # in both boxes
    assert centre_value(distance, grid, (-0.08, 0.0, 0.0)) < 0  # in one
    assert centre_value(distance, grid, (-0.08, 0.08, 0.0)) > 0  # in neither
    shape = topology(surface(distance, grid))
    assert shape["watertight"] and shape["genus"] == 0 and shape["components"] == 1, shape


def test_an_open_surface_is_made_solid_where_a_ball_cannot_enter() -> None:
    """The sim chair is boxes open underneath (no inside): its legs (2 cm wide tubes) and its back rest are filled,
    a ball of 0.03 of its diagonal (12 mm) cannot enter them; the wide space under the seat and between the legs,
    which the ball reaches, stays free, and the solid lies on the chair's outer surface."""
    chair = mesh_of(make_chair())
    grid = grid_around([chair], 96)
    distance, kind = signed_distance(chair, grid)
    assert kind == "open"
    assert centre_value(distance, grid, (-0.075, -0.075, -0.09)) < 0  # inside a leg
    assert centre_value(distance, grid, (0.0, 0.08, 0.08)) < 0  # inside the back rest
    assert centre_value(distance, grid, (0.0, 0.0, -0.09)) > 0  # between the legs
    assert centre_value(distance, grid, (0.0, 0.0, -0.015)) > 0  # under the middle of the seat
    mesh = surface(distance, grid)
    shape = topology(mesh)
    assert shape["watertight"] and shape["genus"] == 0 and shape["components"] == 1, shape
    # the solid's surface is the chair's outside, 2 cells out (its walls), and where it spans an opening narrower
    # than the ball (a leg's open end), at most the ball's radius from the chair
    from scipy.spatial import cKDTree

    from pipeline.mesh_metrics import sample_surface
    from pipeline.morph_volume import FILL_SHARE

    gap, _ = cKDTree(sample_surface(chair, 200_000, 0)).query(mesh.vertices)
    vertices = np.asarray(chair.vertices)
    radius = FILL_SHARE * np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0))
    print(f"gap in cells: median {np.median(gap) / grid.cell:.2f}, max {gap.max() / grid.cell:.2f}")
    assert np.median(gap) < 2.5 * grid.cell and gap.max() < radius + 2.5 * grid.cell


def ring_of_cameras(count: int, distance: float, height: float) -> list:
    """`count` 160x120 cameras on a circle around the z axis, `height` above the origin, looking at it (z up)."""
    from rig.geometry.camera import CameraModel
    from rig.geometry.transforms import look_at

    K = np.array([[220.0, 0, 80], [0, 220.0, 60], [0, 0, 1]])
    cameras = []
    for angle in np.linspace(0, 2 * np.pi, count, endpoint=False):
        eye = np.array([distance * np.cos(angle), distance * np.sin(angle), height])
        cameras.append(CameraModel((160, 120), K, np.zeros(5), look_at(eye, np.zeros(3), np.array([0, 0, 1.0]))))
    return cameras


def test_a_photographed_shell_with_holes_is_carved_solid_by_its_views() -> None:
    """A proxy from photos is a shell with holes: here the sphere without its underside (which cameras above never
    see) and with a hole of 3 cm facing one camera from above. The ball of the open path goes in through the
    underside and leaves the shell hollow; carved by a ring of 12 cameras, the solid is the ball: its centre and the
    space just behind the hole (the camera that looks into the hole sees the shell's inner, back faces: no tunnel),
    one genus-0 surface on the sphere where the cameras see it."""
    sphere = mesh_of(make_sphere(SPHERE_R))
    HOLE = SPHERE_R * np.array([np.sqrt(0.5), 0, np.sqrt(0.5)])  # facing the camera at azimuth 0, 45 degrees up
    centroids = sphere.triangles.mean(axis=1)
    keep = (centroids[:, 2] > -0.07) & (np.linalg.norm(centroids - HOLE, axis=1) > 0.03)
    shell = TriangleMesh(sphere.vertices, sphere.faces[keep])
    assert topology(shell)["watertight"] is False
    cameras = ring_of_cameras(12, 0.6, 0.25)
    grid = grid_around([shell], 64)

    hollow, kind = signed_distance(shell, grid)
    assert kind == "open"
    assert centre_value(hollow, grid, (0.0, 0.0, 0.0)) > 0  # the failure the carving mends

    distance, kind = signed_distance(shell, grid, cameras)
    assert kind == "carved"
    assert centre_value(distance, grid, (0.0, 0.0, 0.0)) < -0.05
    assert centre_value(distance, grid, 0.8 * HOLE) < 0  # just behind the hole
    assert centre_value(distance, grid, (0.0, 0.0, 0.106)) > 0  # just above the sphere
    mesh = surface(distance, grid)
    shape = topology(mesh)
    assert shape["watertight"] and shape["genus"] == 0 and shape["components"] == 1, shape
    radii = np.linalg.norm(mesh.vertices, axis=1)
    upper = mesh.vertices[:, 2] > 0.02  # seen from the ring
    error = np.abs(radii[upper] - SPHERE_R) / grid.cell
    inward = np.median(SPHERE_R - radii[upper]) / grid.cell
    print(
        f"carved surface off the sphere, cells: median {np.median(error):.2f} ({inward:.2f} inward), 95 % "
        f"{np.quantile(error, 0.95):.2f}"
    )
    assert np.median(error) < 0.2 and np.quantile(error, 0.95) < 0.5  # without the margins 0.29 and 0.42
    # the outward normals
    assert np.mean(np.sum(mesh.face_normals * mesh.triangles.mean(axis=1), axis=1) > 0) > 0.99


def test_the_open_chair_carved_by_its_views_blends_from_a_sphere_without_handles() -> None:
    """The sim chair (boxes open underneath) carved by two rings of 12 cameras, one above it and one at the height
    of its legs: the legs' and seat's hollows, which the cameras below see into only from behind (the boxes' inner
    faces), stay solid; the space between the legs and under the seat, which the low ring sees through, is free.
    Blended from the sphere, every stage is one genus-0 surface."""
    sphere, chair = mesh_of(make_sphere(SPHERE_R)), mesh_of(make_chair())
    cameras = ring_of_cameras(12, 0.7, 0.25) + ring_of_cameras(12, 0.7, -0.05)
    grid = grid_around([sphere, chair], 96)
    target, kind = signed_distance(chair, grid, cameras)
    assert kind == "carved"
    assert centre_value(target, grid, (-0.075, -0.075, -0.09)) < 0  # inside a leg
    assert centre_value(target, grid, (0.0, 0.0, -0.01)) < 0  # inside the seat's box
    assert centre_value(target, grid, (0.0, 0.08, 0.08)) < 0  # inside the back rest
    assert centre_value(target, grid, (0.0, 0.0, -0.09)) > 0  # between the legs
    assert centre_value(target, grid, (0.0, 0.0, -0.03)) > 0  # under the middle of the seat
    source = signed_distance(sphere, grid)[0]
    for alpha in np.linspace(0, 1, 11):
        shape = topology(surface(blended_field(source, target, float(alpha)), grid))
        assert shape["watertight"] and shape["components"] == 1 and shape["genus"] == 0, (alpha, shape)


@pytest.fixture(scope="module")
def sphere_torus():
    sphere, torus = mesh_of(make_sphere(SPHERE_R)), mesh_of(make_torus(TORUS_A, TORUS_B))
    grid = grid_around([sphere, torus], 96)
    return grid, signed_distance(sphere, grid)[0], signed_distance(torus, grid)[0], sphere, torus


def test_the_hole_opens_where_the_analytic_blend_opens_it(sphere_torus) -> None:
    """D_α at the torus's centre is (1 − α)(−R) + α (A − B): the hole opens at α* = R / (R + A − B) (0.645), and the
    centre is the last point of the axis to open (along the axis both distances grow). So every stage is genus 0
    before α* and 1 after, each one closed surface."""
    grid, source, target, sphere, torus = sphere_torus
    critical = SPHERE_R / (SPHERE_R + TORUS_A - TORUS_B)
    for alpha in (0.0, 0.2, 0.4, 0.55, critical - 0.03, critical + 0.03, 0.75, 0.9, 1.0):
        shape = topology(surface(blended_field(source, target, alpha), grid))
        expected = 0 if alpha < critical else 1
        assert shape["watertight"] and shape["components"] == 1 and shape["genus"] == expected, (alpha, shape)
    # the ends are the proxies, re-meshed
    assert chamfer(surface(blended_field(source, target, 0.0), grid), sphere)["relative"] < 0.004
    assert chamfer(surface(blended_field(source, target, 1.0), grid), torus)["relative"] < 0.004


def test_a_sphere_into_the_open_chair_stays_genus_zero() -> None:
    """The views' path gave the sphere -> chair genus 7 and 10 in its last intermediates (docs/morph.md); the blend
    of the sphere's distance with the chair's solid stays one genus-0 surface at every stage."""
    sphere, chair = mesh_of(make_sphere(SPHERE_R)), mesh_of(make_chair())
    grid = grid_around([sphere, chair], 96)
    source, target = signed_distance(sphere, grid)[0], signed_distance(chair, grid)[0]
    for alpha in np.linspace(0, 1, 21):
        shape = topology(surface(blended_field(source, target, float(alpha)), grid))
        assert shape["watertight"] and shape["components"] == 1 and shape["genus"] == 0, (alpha, shape)


def test_fields_round_trip_and_bad_inputs_are_named(tmp_path) -> None:
    sphere = mesh_of(make_sphere(SPHERE_R))
    cube = box((-0.05, -0.05, -0.05), (0.05, 0.05, 0.05))
    info = save_fields(sphere, cube, 48, tmp_path / "volume")
    assert info["source"] == info["target"] == "closed" and max(info["grid_shape"]) >= 48
    grid, source, target = load_fields(tmp_path / "volume")
    assert source.shape == target.shape == grid.shape
    assert centre_value(np.asarray(target), grid, (0.0, 0.0, 0.0)) == pytest.approx(-0.05, abs=grid.cell)
    with pytest.raises(ConfigError, match="needs both lumigraphs' proxies"):
        save_fields(sphere, None, 48, tmp_path / "none")
    with pytest.raises(ConfigError, match="the target proxy: a proxy with no faces"):
        save_fields(sphere, TriangleMesh(np.zeros((3, 3)), np.zeros((0, 3), int)), 48, tmp_path / "empty")
    with pytest.raises(ConfigError, match="at least 8 cells"):
        grid_around([sphere], 4)
    with pytest.raises(ConfigError, match="no surface"):
        surface(np.ones(grid.shape, np.float32), grid)
    with pytest.raises(ConfigError, match="α must lie in"):
        blended_field(np.asarray(source), np.asarray(target), 1.5)


def test_the_settings_name_a_bad_geometry() -> None:
    from pipeline.morph import MorphSettings

    with pytest.raises(ConfigError, match="--geometry 'mesh': choose one of views, volume"):
        MorphSettings(geometry="mesh").check()
    with pytest.raises(ConfigError, match="--volume-cells 8"):
        MorphSettings(volume_cells=8).check()
    MorphSettings(geometry="views").check()
