"""Stage reconstruction (seed 001, section 4.3) against ground truth: depth rendered from the sim's sphere, torus and
open-bottom chair through a ring of cameras, unprojected, filtered, normals and screened Poisson, then compared with
the true meshes (Chamfer distance, topology, colour)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.consistency import consistent_points
from pipeline.mesh_metrics import topology
from pipeline.reconstruct import reconstruct, reconstruct_views
from pipeline.reconstruct_settings import ReconstructSettings
from pipeline.stage_points import point_cloud, point_cloud_views
from pipeline.surface_distance import chamfer_distance, point_mesh_distance
from rig.errors import ConfigError
from rig.geometry.camera import CameraModel, intrinsics_from_fov
from rig.geometry.mesh import TriangleMesh
from rig.geometry.raycast import RayCaster, interpolate_vertex_attribute
from rig.geometry.transforms import look_at
from sim.objects import make_chair, make_sphere, make_torus

SIZE = (320, 240)
# Depth 6 keeps the file fast: a Poisson cell is 1.3 x 0.2 m / 64 = 4 mm on the sphere, 6.5 mm on the chair. The
# measured Chamfer distances are inside the 1 % of the bounding-box diagonal: sphere 0.077 mm (0.02 %), torus
# 0.17 mm (0.05 %), chair 2.35 mm (0.57 %; 1.2 mm at depth 7).
SETTINGS = ReconstructSettings(poisson_depth=6)


def ring_cameras(elevations_deg=(-30.0, 0.0, 30.0), azimuths: int = 8, distance_m: float = 1.0) -> list[CameraModel]:
    """Cameras on a sphere around the origin looking at it (a turntable sweep seen by three rows of an array), with
    the sim's barrel distortion so the unprojection goes through the distorted model."""
    K = intrinsics_from_fov(SIZE, 28.0)
    dist = np.array([-0.06, 0.01, 0.0005, -0.0003, 0.0])
    cameras = []
    for elevation in np.radians(elevations_deg):
        for azimuth in np.radians(np.arange(azimuths) * 360.0 / azimuths + 10.0):
            eye = distance_m * np.array(
                [np.cos(elevation) * np.sin(azimuth), -np.cos(elevation) * np.cos(azimuth), np.sin(elevation)]
            )
            cameras.append(CameraModel(SIZE, K, dist, look_at(eye, np.zeros(3), np.array([0.0, 0.0, 1.0]))))
    return cameras


def true_views(mesh, cameras) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per camera the true colour (the mesh's vertex colours, no shading) as uint8 BGR and the true depth."""
    caster = RayCaster(mesh)
    images, depths = [], []
    for camera in cameras:
        geometry = caster.render(camera, camera.T_cam_rig)
        image = np.zeros((camera.height, camera.width, 3), np.uint8)
        hit = geometry.mask
        colours = interpolate_vertex_attribute(
            mesh, mesh.vertex_colors, geometry.triangle[hit], geometry.barycentric[hit]
        )
        image[hit] = np.clip(colours * 255 + 0.5, 0, 255).astype(np.uint8)
        images.append(image)
        depths.append(geometry.depth)
    return images, depths


@pytest.fixture(scope="module")
def cameras() -> list[CameraModel]:
    return ring_cameras()


@pytest.fixture(scope="module")
def sphere(cameras) -> dict:
    mesh = make_sphere().surfaces[0].mesh
    images, depths = true_views(mesh, cameras)
    reconstructed, stats = reconstruct_views(cameras, images, depths, None, SETTINGS)
    return {"truth": mesh, "images": images, "depths": depths, "mesh": reconstructed, "stats": stats}


def test_unprojected_depth_lies_on_the_true_surface(cameras, sphere) -> None:
    points, colours = point_cloud(cameras, sphere["images"], sphere["depths"], None, SETTINGS)
    assert len(points) == len(colours) > 100_000 and colours.dtype == np.uint8
    # Embree's float32 hit distance and the float32 pixel rays, about 1e-7 of the 1 m range each: the points lie on
    # the (faceted) true mesh to a few tenths of a micrometre (measured 0.46 um at most)
    distance = point_mesh_distance(points[::20], sphere["truth"])
    assert distance.max() < 2e-6, distance.max()


def test_sphere_reconstruction_meets_the_chamfer_figure(sphere) -> None:
    chamfer = chamfer_distance(sphere["mesh"], sphere["truth"])
    assert chamfer["chamfer"] <= 0.01 * chamfer["diagonal"], chamfer
    stats = sphere["stats"]
    assert stats["watertight"] and stats["euler"] == 2 and stats["components"] == 1, stats
    assert stats["points"] > 10_000 and stats["poisson_s"] > 0 and stats["two_sided"] == 0, stats


def test_colour_is_carried_to_the_mesh(sphere) -> None:
    mesh, truth = sphere["mesh"], sphere["truth"]
    caster = RayCaster(truth)
    directions = mesh.vertices / np.linalg.norm(mesh.vertices, axis=1, keepdims=True)
    hits = caster.cast(np.zeros((len(directions), 3)), directions)  # from the centre out to the true surface
    assert hits.hit.all()
    expected = interpolate_vertex_attribute(truth, truth.vertex_colors, hits.triangle, hits.barycentric)
    error = np.abs(mesh.vertex_colors - expected).mean(axis=0) * 255
    # the pattern varies over ~15 cm; merging over 2 mm voxels and blending 4 neighbours blurs it by a fraction of
    # a grey level (measured 0.16-0.32 per channel), 8-bit rounding of the images adds up to 0.5
    assert error.max() < 1.0, error


def test_torus_keeps_its_hole(cameras) -> None:
    truth = make_torus().surfaces[0].mesh
    images, depths = true_views(truth, cameras)
    mesh, stats = reconstruct_views(cameras, images, depths, None, SETTINGS)
    chamfer = chamfer_distance(mesh, truth)
    assert chamfer["chamfer"] <= 0.01 * chamfer["diagonal"], chamfer
    assert stats["watertight"] and stats["euler"] == 0 and stats["genus"] == 1, stats


def test_open_bottom_chair_becomes_watertight(cameras) -> None:
    truth = make_chair().surfaces[0].mesh
    images, depths = true_views(truth, cameras)
    cloud = point_cloud_views(cameras, images, depths, None, SETTINGS)
    mesh, stats = reconstruct(cloud.points, cloud.colours, SETTINGS, viewpoints=cloud.viewpoints)
    assert stats["watertight"] and stats["components"] == 1 and stats["genus"] == 0, stats
    # the lower cameras look into the open seat and legs: those walls are seen from both sides and thickened
    assert stats["two_sided"] > 1000, stats
    chamfer = chamfer_distance(mesh, truth)
    assert chamfer["chamfer"] <= 0.01 * chamfer["diagonal"], chamfer


def test_trimming_faces_opens_an_unseen_cap_that_components_keep_closed() -> None:
    rng = np.random.default_rng(3)
    directions = rng.normal(size=(40_000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    directions = directions[directions[:, 2] > -0.5]  # no samples below 30 deg south: a hole to close
    points = 0.1 * directions
    colours = np.full((len(points), 3), 128, np.uint8)
    viewpoints = 10 * points
    closed, closed_stats = reconstruct(points, colours, SETTINGS, viewpoints=viewpoints)
    opened, opened_stats = reconstruct(
        points, colours, ReconstructSettings(poisson_depth=6, trim="faces"), viewpoints=viewpoints
    )
    assert closed_stats["watertight"] and closed_stats["trimmed_faces"] == 0, closed_stats
    # the cap over the unseen 30 deg bulged out of the first Poisson box and was solved again in a larger one
    assert closed_stats["poisson_scale"] > SETTINGS.poisson_scale, closed_stats
    assert not opened_stats["watertight"] and opened_stats["trimmed_faces"] > 0, opened_stats
    # the samples end at z = -0.05; the closed cap reaches below -0.07, the trimmed surface stops short of that
    assert opened.vertices[:, 2].min() > closed.vertices[:, 2].min() + 0.005
    assert topology(opened)["components"] == 1


def test_outliers_and_depth_edges_are_rejected(cameras, sphere) -> None:
    depth = sphere["depths"][0].copy()
    rows, cols = np.nonzero(depth > 0)
    step = depth.copy()
    step[rows.min() : (rows.min() + rows.max()) // 2] *= 1.2  # the upper half 20 % farther: a depth edge
    kept, _ = point_cloud(cameras[:1], sphere["images"][:1], [step], None, SETTINGS)
    plain, _ = point_cloud(cameras[:1], sphere["images"][:1], [depth], None, SETTINGS)
    width = cols.max() - cols.min()
    assert len(plain) - len(kept) >= width  # at least the row of pixels on each side of the step, across the object
    points, colours = point_cloud(cameras, sphere["images"], sphere["depths"], None, SETTINGS)
    far = np.random.default_rng(0).uniform(-0.5, 0.5, size=(200, 3))
    far = far[np.linalg.norm(far, axis=1) > 0.2]
    _, stats = reconstruct(
        np.concatenate([points[::4], far]), np.concatenate([colours[::4], np.zeros((len(far), 3), np.uint8)]), SETTINGS
    )
    assert stats["outliers"] >= len(far) and stats["watertight"] and stats["euler"] == 2, stats


def test_bad_input_is_named(cameras, sphere) -> None:
    small = np.zeros((10, 10), np.float32)
    with pytest.raises(ConfigError, match="view 0: the depth image is"):
        point_cloud(cameras[:1], sphere["images"][:1], [small], None)
    with pytest.raises(ConfigError, match="give one of each per view"):
        point_cloud(cameras[:2], sphere["images"][:1], sphere["depths"][:1], None)
    with pytest.raises(ConfigError, match="points left"):
        reconstruct(np.zeros((5, 3)), np.zeros((5, 3), np.uint8))
    with pytest.raises(ConfigError, match="trim must be one of"):
        ReconstructSettings(trim="everything")


def test_consistency_filter_tolerates_small_disagreement_and_drops_floaters(cameras, sphere) -> None:
    """A morph stage's views disagree by a few millimetres (each 2D morph is made alone): a point 3 mm off the
    surface along its normal is up to several centimetres off it along a grazing ray and a few pixels outside
    the silhouettes of the views that see it at their rim, so a view votes only against what it contradicts
    everywhere within 4 px. Points: the true sphere (0.1 m) grown by 3 mm, and floaters 2.5 cm out."""
    rng = np.random.default_rng(5)
    directions = rng.normal(size=(3000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    near, floaters = 0.103 * directions, 0.125 * directions
    depths = sphere["depths"]
    kept = consistent_points(np.concatenate([near, floaters]), cameras, depths, 0.01, 0.1, True, 4.0)
    assert kept[: len(near)].mean() > 0.99 and not kept[len(near) :].any()
    # judged at the projected pixel and its 8 neighbours only, most of the near shell is voted out (measured 9 %
    # kept); the true surface is kept either way
    assert consistent_points(near, cameras, depths, 0.01, 0.1, True, 0.0).mean() < 0.3
    assert consistent_points(0.1 * directions, cameras, depths, 0.01, 0.1, True, 0.0).all()


def _reference_votes(points, cameras, depths, tolerance, max_share, silhouette, margin_px):
    """consistent_points written point by point from its definition: the views a point projects into (in front,
    nearest pixel inside the image) and those that contradict it everywhere within margin_px (OpenCV's digital
    disc for the depth, the Euclidean distance for the silhouette; the 3x3 square at 0) of that pixel."""
    reach = int(np.ceil(margin_px)) if margin_px > 0 else 1
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * reach + 1, 2 * reach + 1))  # OpenCV's digital disc
    offsets = [
        (dy, dx)
        for dy in range(-reach, reach + 1)
        for dx in range(-reach, reach + 1)
        if margin_px <= 0 or disc[dy + reach, dx + reach]
    ]
    keep = []
    for point in points:
        seen = votes = 0
        for camera, depth in zip(cameras, depths, strict=True):
            pixel, z = camera.project(point[None])
            if not (z[0] > 0 and np.isfinite(pixel).all()):
                continue
            u, v = int(np.rint(pixel[0, 0])), int(np.rint(pixel[0, 1]))
            if not (0 <= u < camera.width and 0 <= v < camera.height):
                continue
            seen += 1
            window = [
                depth[v + dy, u + dx]
                for dy, dx in offsets
                if 0 <= v + dy < camera.height and 0 <= u + dx < camera.width
            ]
            surface = [d for d in window if d > 0]
            if margin_px > 0:
                rows, cols = np.nonzero(depth > 0)
                covered = len(rows) and np.min(np.hypot(rows - v, cols - u)) <= margin_px
            else:
                covered = bool(surface)
            in_front = z[0] < (min(surface) if surface else np.inf) * np.float32(1 - tolerance)
            votes += bool(in_front or (silhouette and not covered))
        keep.append(votes <= max(1, np.floor(max_share * seen)))
    return np.array(keep)


@pytest.mark.parametrize(("silhouette", "margin_px"), [(True, 4.0), (True, 0.0), (False, 2.0)])
def test_consistency_votes_match_their_definition(silhouette, margin_px) -> None:
    """The vote (per-view verdict images worked out around each view's surface, points in chunks) against a
    point-by-point reading of its definition: points on, in front of, behind and beside a small sphere's depth,
    behind a camera and outside its image, with NaN in one depth image."""
    size = (64, 48)
    K = intrinsics_from_fov(size, 50.0)
    cameras = [
        CameraModel(size, K, np.array([0.05, -0.01, 0.001, 0.0, 0.0]), look_at(np.array(eye), np.zeros(3), up))
        for eye, up in (
            ([0.6, 0.0, 0.1], [0, 0, 1.0]),
            ([0.0, 0.6, -0.1], [0, 0, 1.0]),
            ([-0.6, 0.1, 0.0], [0, 0, 1.0]),
            ([0.1, -0.6, 0.2], [0, 0, 1.0]),
            ([0.0, 0.05, 0.6], [0, 1.0, 0]),
        )
    ]
    caster = RayCaster(make_sphere(0.1).surfaces[0].mesh)
    depths = [caster.render(camera, camera.T_cam_rig).depth.copy() for camera in cameras]
    depths[1][10:20, 30:40] = np.nan
    rng = np.random.default_rng(3)
    directions = rng.normal(size=(400, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    radii = rng.choice([0.1, 0.098, 0.103, 0.115, 0.14, 0.3, 0.7], size=len(directions))
    points = directions * radii[:, None]
    kept = consistent_points(points, cameras, depths, 0.01, 0.25, silhouette, margin_px)
    expected = _reference_votes(points, cameras, depths, 0.01, 0.25, silhouette, margin_px)
    assert 0.1 < expected.mean() < 0.95  # both verdicts occur
    np.testing.assert_array_equal(kept, expected)


def _plate_with_hole(hole_cells: float, cell: float) -> TriangleMesh:
    """A closed mesh (marching cubes of an analytic signed distance, 0.5-cell samples): a square plate 40 cells wide
    and 4 cells thick, its edges rounded, with a round hole of `hole_cells` radius through its middle (genus 1)."""
    from skimage.measure import marching_cubes

    step = 0.5 * cell
    axis = np.arange(-24 * cell, 24 * cell + step, step) + 0.13 * step  # no sample exactly on the surface
    x, y, z = np.meshgrid(axis, axis, axis, indexing="ij")
    # a box's signed distance (> 0 outside), rounded by a cell: no sharp edges
    q = np.stack([np.abs(x) - 19 * cell, np.abs(y) - 19 * cell, np.abs(z) - 1 * cell])
    box = np.linalg.norm(np.maximum(q, 0), axis=0) + np.minimum(q.max(axis=0), 0)
    field = np.maximum(box - cell, hole_cells * cell - np.hypot(x, y))
    vertices, faces, _, _ = marching_cubes(-field, 0.0, spacing=(step, step, step))
    return TriangleMesh(vertices + axis[0], faces[:, ::-1].astype(np.int32))


@pytest.mark.parametrize(("hole_cells", "genus"), [(1.0, 0), (6.0, 1)])
def test_closing_fills_tunnels_thinner_than_its_radius_only(hole_cells, genus) -> None:
    """A morph stage's thin membranes get pin-hole tunnels from Poisson; the closing (radius 1.5 cells) fills a
    1-cell hole through a 4-cell plate and keeps a 6-cell one, and the rest of the surface stays within a tenth of a
    cell of where it was."""
    from pipeline.mesh_repair import close_handles

    cell = 0.001
    mesh = _plate_with_hole(hole_cells, cell)
    assert topology(mesh)["genus"] == 1
    stats: dict = {}
    vertices, faces = close_handles(mesh.vertices, mesh.faces, cell, ReconstructSettings(close_radius_cells=1.5), stats)
    closed = TriangleMesh(vertices, faces)
    shape = topology(closed)
    assert shape["watertight"] and shape["components"] == 1 and shape["genus"] == genus, (shape, stats)
    # away from the hole the surface has not moved
    far = vertices[np.hypot(vertices[:, 0], vertices[:, 1]) > hole_cells * cell + 4 * cell]
    assert np.percentile(point_mesh_distance(far, mesh), 99) < 0.1 * cell


def test_closing_leaves_a_mesh_without_thin_tunnels_as_it_is(cameras, sphere) -> None:
    from pipeline.mesh_repair import close_handles

    mesh = sphere["mesh"]
    stats: dict = {}
    vertices, faces = close_handles(
        mesh.vertices, mesh.faces, 0.004, ReconstructSettings(close_radius_cells=1.5), stats
    )
    assert stats["closed_voxels"] == 0 and vertices is mesh.vertices and faces is mesh.faces
    # finer than 320 cells along the sphere's 0.2 m: not sampled on a coarser grid, skipped
    skipped: dict = {}
    vertices, faces = close_handles(
        mesh.vertices, mesh.faces, 0.0005, ReconstructSettings(close_radius_cells=1.5), skipped
    )
    assert "close_skipped" in skipped and vertices is mesh.vertices and faces is mesh.faces
