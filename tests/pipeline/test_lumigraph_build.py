"""Lumigraphs from sim turntable sweeps (cameras, proxies, masks, depth) checked against the sim's ground truth, and
photogrammetry on the real cube's photos checked against its shipped COLMAP model."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from capture.ground_truth import mesh_to_ply
from capture.plans import background_plan, sweep_plan
from capture.runner import Runner
from capture.store import CaptureStore
from pipeline.lumigraph import import_colmap, resize
from pipeline.lumigraph_build import build, from_capture, parse_view_name, sweep_views
from pipeline.photogrammetry import register, sparse_proxy, structure_from_motion
from pipeline.segment import iou
from pipeline.surface_distance import chamfer_distance
from pipeline.visual_hull import carve, visual_hull
from rig.errors import ConfigError, StorageError
from rig.geometry.camera import CameraModel
from rig.geometry.transforms import Transform, rotation_about_axis
from sim.objects import make_torus
from sim.rig import build_sim_rig
from tests.conftest import TEST_DATA, small_config

SIZE = (320, 240)
RADIUS_M = 0.1  # sim.objects.make_sphere


@pytest.fixture(scope="module")
def captures(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A 2x3 rig at 320x240: a sphere sweep every 45 deg, a torus every 90 deg, the empty rig, and a short sphere
    sweep with the sim's depth cameras."""
    store = CaptureStore(tmp_path_factory.mktemp("build") / "data", durable=False)
    config = small_config(width=SIZE[0], height=SIZE[1])
    made = {}
    try:
        for key, scene, plan, options in (
            ("sphere", "sphere", sweep_plan(0, 360, 45), {}),
            ("torus", "torus", sweep_plan(0, 360, 90), {}),
            ("depth", "sphere", sweep_plan(0, 60, 30), {"depth": True}),
        ):
            with build_sim_rig(config.with_updates(sim=options) if options else config, scene) as devices:
                made[key] = Runner(devices, store).run(plan, 3, {"scene": {"name": scene}}).capture_dir
        with build_sim_rig(config, "empty") as devices:
            made["background"] = Runner(devices, store).run(background_plan(), None).capture_dir
    finally:
        store.close()
    return made


@pytest.fixture(scope="module")
def sphere(captures) -> object:
    return build(captures["sphere"])


def truth_camera(capture_dir: Path, name: str) -> CameraModel:
    """The sim's true camera of view f<kkk>_r<row>c<col> in the table frame: T_cam_rig @ T_rig_table(frameset)."""
    frameset, camera_id = parse_view_name(name)
    cameras = json.loads((capture_dir / "ground_truth/cameras.json").read_text())["cameras"]
    scene = json.loads((capture_dir / "ground_truth/scene.json").read_text())
    T_rig_table = Transform.from_matrix(np.array(scene["framesets"][f"{frameset:03d}"]["T_rig_table"]))
    camera = CameraModel.from_json(cameras[camera_id])
    return camera.with_pose(camera.T_cam_rig @ T_rig_table)


def true_depth(capture_dir: Path, name: str) -> np.ndarray:
    frameset, camera_id = parse_view_name(name)
    values = cv2.imread(str(capture_dir / f"ground_truth/depth/{frameset:03d}/{camera_id}.png"), cv2.IMREAD_UNCHANGED)
    return values.astype(np.float32) * np.float32(1e-4)


def test_views_cameras_and_ground_truth_proxy(captures, sphere) -> None:
    lumigraph = sphere.lumigraph
    assert len(lumigraph) == 8 * 6 and lumigraph.names[:2] == ["f000_r0c0", "f000_r0c1"]
    assert lumigraph.names[-1] == "f007_r1c2" and sphere.info["proxy"] == "ground-truth"
    for name, camera in zip(lumigraph.names, lumigraph.cameras, strict=True):
        truth = truth_camera(captures["sphere"], name)
        # the calibration's turntable axis and the commanded angle give the sim's T_rig_table to rounding
        assert np.abs(camera.T_cam_rig.as_matrix() - truth.T_cam_rig.as_matrix()).max() < 1e-12, name
        assert np.array_equal(camera.K, truth.K) and np.array_equal(camera.dist, truth.dist)
    radii = np.linalg.norm(lumigraph.proxy.vertices, axis=1)
    assert np.allclose(radii, RADIUS_M, atol=1e-6)  # the scene mesh, in the table frame (float32 PLY)
    # depth rendered from the proxy through our cameras equals the sim's own depth wherever the mask is set
    for index in (0, 13, 47):
        name = lumigraph.names[index]
        truth, mask, depth = true_depth(captures["sphere"], name), sphere.masks[index], lumigraph.depths[index]
        assert np.all(depth[~mask] == 0)
        both = mask & (truth > 0)
        assert both.sum() > 5000 and np.abs(depth[both] - truth[both]).max() < 1.5e-4, name  # 0.1 mm PNG steps


def test_a_calibration_file_and_its_errors(captures, tmp_path: Path) -> None:
    source = captures["sphere"]
    document = json.loads((source / "ground_truth/cameras.json").read_text())
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(document))
    lumigraph = from_capture(source, calibration=path, views=["r0c1"])
    assert lumigraph.names == [f"f{k:03d}_r0c1" for k in range(8)]
    assert np.allclose(lumigraph.cameras[3].T_cam_rig.t, truth_camera(source, "f003_r0c1").T_cam_rig.t, atol=1e-12)
    del document["turntable"]
    path.write_text(json.dumps(document))
    with pytest.raises(ConfigError, match=f"capture {source}.*turntable"):
        from_capture(source, calibration=path)
    document = json.loads((source / "ground_truth/cameras.json").read_text())
    del document["cameras"]["r1c2"]
    path.write_text(json.dumps(document))
    with pytest.raises(ConfigError, match=f"no camera for r1c2 of capture {source}"):
        from_capture(source, calibration=path)
    with pytest.raises(ConfigError, match=r"no view.*f009_r0c0"):
        from_capture(source, views=["f009_r0c0"])


def test_a_capture_without_ground_truth_needs_a_calibration(captures, tmp_path: Path) -> None:
    copy = tmp_path / "hardware-like"
    shutil.copytree(captures["depth"], copy)
    shutil.rmtree(copy / "ground_truth")
    with pytest.raises(ConfigError, match=r"has no calibration.*calibration="):
        from_capture(copy, proxy="hull")
    # without a calibration "auto" means photogrammetry, which the sim's smooth textures defeat (docs/lumigraph.md)
    with pytest.raises(ConfigError, match=f"capture {copy}: structure from motion registered"):
        from_capture(copy)
    calibration = tmp_path / "calibration.json"
    shutil.copyfile(captures["depth"] / "ground_truth/cameras.json", calibration)
    with pytest.raises(ConfigError, match=r"a visual hull needs masks.*background"):
        from_capture(copy, calibration=calibration, proxy="hull")
    with pytest.raises(ConfigError, match="no ground-truth scene"):
        from_capture(copy, calibration=calibration, proxy="ground-truth")
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["complete"] = False
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(StorageError, match="incomplete"):
        from_capture(copy, calibration=calibration)


def test_captured_depth_is_used_and_a_proxy_file(captures, tmp_path: Path) -> None:
    mesh_file = tmp_path / "proxy.ply"
    mesh_file.write_bytes((captures["depth"] / "ground_truth/scene.ply").read_bytes())
    result = build(captures["depth"], proxy=mesh_file)
    assert result.info["depth"] == "captured" and result.info["proxy"] == str(mesh_file)
    for name, depth in zip(result.lumigraph.names, result.lumigraph.depths, strict=True):
        truth = true_depth(captures["depth"], name)
        assert np.abs(depth - truth).max() < 1.5e-4, name  # the sim's depth camera sees the true depth


def test_scale_resamples_views_and_cameras(captures, sphere) -> None:
    half = from_capture(captures["sphere"], scale=0.5, views=["f002_r1c1"])
    camera, full = half.cameras[0], sphere.lumigraph.cameras[sphere.lumigraph.index("f002_r1c1")]
    assert camera.image_size == (160, 120) and half.images[0].shape == (120, 160, 3)
    assert np.isclose(camera.K[0, 0], full.K[0, 0] / 2) and np.isclose(camera.K[0, 2], (full.K[0, 2] + 0.5) / 2 - 0.5)
    full_depth = sphere.lumigraph.depths[sphere.lumigraph.index("f002_r1c1")]
    assert abs((half.depths[0] > 0).sum() * 4 - (full_depth > 0).sum()) < 0.02 * (full_depth > 0).sum()


def test_segmented_masks_match_the_truth(captures) -> None:
    views = sweep_views(captures["sphere"], views=["r0c1"], masks="segment", background=captures["background"])
    truth = sweep_views(captures["sphere"], views=["r0c1"], masks="truth")
    scores = [iou(a, b) for a, b in zip(views.masks, truth.masks, strict=True)]
    # as pipeline.segment measures on subjects (>= 0.990): the silhouette to about a pixel
    assert min(scores) >= 0.98, scores
    with pytest.raises(ConfigError, match="needs a background capture"):
        sweep_views(captures["sphere"], masks="segment")


def tangent_gap_excess(cameras: list[CameraModel], radius: float) -> float:
    """How far outside a circle of `radius` (centred on the table axis) the intersection of the silhouette wedges
    reaches in the plane z = 0: r / cos(g / 2) - r for g the largest gap between the tangent lines' normal
    directions (each camera centre at distance D gives two tangents, at its azimuth +- (90 deg - asin(r / D)))."""
    normals = []
    for camera in cameras:
        centre = camera.center_rig[:2]
        azimuth, half = np.arctan2(centre[1], centre[0]), np.arcsin(radius / np.linalg.norm(centre))
        normals += [azimuth + np.pi / 2 - half, azimuth - np.pi / 2 + half]
    ordered = np.sort(np.mod(normals, 2 * np.pi))
    gap = np.max(np.diff(np.concatenate([ordered, ordered[:1] + 2 * np.pi])))
    return radius / np.cos(gap / 2) - radius


def test_visual_hull_of_the_sphere(captures) -> None:
    result = build(captures["sphere"], proxy="hull", hull_resolution=96)
    hull, cameras = result.lumigraph.proxy, result.lumigraph.cameras
    voxel = result.info["hull_voxel_m"]
    assert voxel < 0.004  # 96 voxels across the box fitted around the first, coarse carving
    footprint = 1.0 / cameras[0].K[0, 0]  # one pixel at the 1 m working distance
    radii = np.linalg.norm(hull.vertices, axis=1)
    # contains the sphere, up to the half-pixel quantisation of the true masks and half a voxel of interpolation,
    # and exceeds it at most by the wedge polygon of the finitely many views (1.5 mm here) plus the same
    slack = 0.5 * footprint + 0.5 * voxel
    assert radii.min() >= RADIUS_M - slack, (radii.min(), slack)
    assert radii.max() <= RADIUS_M + tangent_gap_excess(cameras, RADIUS_M) + slack, (radii.max(), slack)
    assert result.info["proxy"] == "hull" and result.info["depth"] == "rendered from the proxy"


def test_visual_hull_of_the_torus_contains_it(captures) -> None:
    views = sweep_views(captures["torus"])
    truth = make_torus().surfaces[0].mesh
    bounds = np.stack([truth.vertices.min(axis=0) - 0.02, truth.vertices.max(axis=0) + 0.02])
    volume, origin, voxel = carve(views.masks, views.cameras, bounds, 80)
    inside = map_coordinates(volume, ((truth.vertices - origin) / voxel).T, order=1)
    assert inside.min() >= -(0.5 / views.cameras[0].K[0, 0] + 0.5 * voxel), inside.min()
    # the views at 0 and 180 deg look through the hole, so the hull keeps it: genus 1
    mesh = visual_hull(views.masks, views.cameras, bounds, 80)
    from pipeline.mesh_metrics import topology

    assert topology(mesh)["genus"] == 1
    # a wrong table angle (the frames rotated by 10 deg) carves away true surface
    turned = [
        c.with_pose(c.T_cam_rig @ Transform(rotation_about_axis(np.array([0, 0, 1.0]), 0.17), np.zeros(3)))
        if i >= 6
        else c
        for i, c in enumerate(views.cameras)
    ]
    volume, origin, voxel = carve(views.masks, turned, bounds, 80)
    assert map_coordinates(volume, ((truth.vertices - origin) / voxel).T, order=1).min() < -0.005


@pytest.fixture(scope="module")
def cube() -> object:
    return resize(import_colmap(TEST_DATA / "lumigraph-cube"), 0.5)


def test_structure_from_motion_recovers_the_cube_cameras(cube) -> None:
    result = structure_from_motion(cube.images, cube.names)
    assert len(result.names) == len(cube.names), result.info
    known = np.array([cube.cameras[cube.index(name)].center_rig for name in result.names])
    s, T, residual = register(np.array([c.center_rig for c in result.cameras]), known)
    spread = np.sqrt(np.mean(np.sum((known - known.mean(axis=0)) ** 2, axis=1)))
    # 13 hand-held photos at 500x375 against the shipped model (solved at 1280x960): measured 1.8 % of the
    # cameras' spread; a pixel of feature noise at this size moves a centre by about 1 % of it
    assert residual < 0.03 * spread, (residual, spread)
    mesh, _ = sparse_proxy(result)
    moved = type(mesh)(s * mesh.vertices @ T.R.T + T.t, mesh.faces)
    chamfer = chamfer_distance(moved, cube.proxy, samples=5_000)
    # ~900 sparse points meshed at depth 7 and trimmed: a coarse proxy of the cube and the table top around it
    # (measured 2.8 % of the diagonal, the shipped proxy 1.5 % of its diagonal from ours on average)
    assert chamfer["chamfer"] < 0.05 * chamfer["diagonal"], chamfer


def test_register_recovers_a_known_similarity() -> None:
    rng = np.random.default_rng(1)
    source = rng.normal(size=(12, 3))
    R = rotation_about_axis(np.array([1.0, 2.0, 3.0]), 0.7)
    target = 2.5 * source @ R.T + np.array([1.0, -2.0, 0.5])
    s, T, residual = register(source, target)
    assert np.isclose(s, 2.5) and np.allclose(T.R, R) and np.allclose(T.t, [1.0, -2.0, 0.5]) and residual < 1e-12
    with pytest.raises(ConfigError, match="on a line"):
        register(np.outer(np.arange(4.0), [1, 0, 0]), np.outer(np.arange(4.0), [0, 1, 0]))


def test_mesh_to_ply_round_trip_keeps_colours(tmp_path: Path) -> None:
    torus = make_torus().surfaces[0].mesh
    path = tmp_path / "t.ply"
    path.write_bytes(mesh_to_ply(torus.vertices, torus.faces, torus.vertex_colors))
    from pipeline.lumigraph_build import _read_mesh

    mesh = _read_mesh(path, tmp_path)
    assert np.abs(mesh.vertex_colors - torus.vertex_colors).max() <= 0.5 / 255 + 1e-6
