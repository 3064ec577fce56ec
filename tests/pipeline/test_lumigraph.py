"""Lumigraphs (import, depth, storage) and unstructured lumigraph rendering against ground truth: the real cube with a
held-out photo, and a sim sphere seen from a ring of cameras with a held-out in-between camera."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from capture.store import DEPTH_SCALE_M
from pipeline import ulr
from pipeline.evaluate import masked_psnr
from pipeline.lumigraph import Lumigraph, import_colmap, load, render_depth, resize, save
from pipeline.lumigraph_render import LumigraphRenderSettings, render_lumigraph
from rig.errors import ConfigError, StorageError
from rig.geometry.camera import CameraModel, intrinsics_from_fov
from rig.geometry.transforms import look_at
from sim.objects import make_sphere
from sim.render import SceneRenderer
from tests.conftest import TEST_DATA

CUBE_HELD_OUT = "2021-04-30_08.06.40"  # the middle of the 13 photos
RING_DEG = (-60, -40, -20, 0, 20, 40, 60)
HELD_OUT_DEG = 10.0  # between two ring cameras


def _ring_camera(angle_deg: float, size: tuple[int, int] = (128, 96)) -> CameraModel:
    angle = np.radians(angle_deg)
    eye = np.array([0.6 * np.sin(angle), -0.6 * np.cos(angle), 0.12])
    pose = look_at(eye, np.zeros(3), up=np.array([0.0, 0.0, 1.0]))
    return CameraModel(size, intrinsics_from_fov(size, 40.0), np.array([-0.05, 0.01, 0, 0, 0]), pose)


@pytest.fixture(scope="module")
def sphere() -> tuple[Lumigraph, SceneRenderer]:
    """The sim's textured sphere (specular, lit in the world) rendered from a ring of cameras, with true depth."""
    scene = make_sphere(0.1)
    renderer = SceneRenderer(scene)
    names, cameras, images, depths = [], [], [], []
    for angle in RING_DEG:
        camera = _ring_camera(angle)
        view = renderer.render(camera, camera.T_cam_rig, np.eye(3))
        names.append(f"a{angle + 90:03d}")
        cameras.append(camera)
        images.append(_to_uint8(view.color))
        depths.append(view.depth)
    return Lumigraph(scene.combined_mesh(), names, cameras, images, depths), renderer


def _to_uint8(color: np.ndarray) -> np.ndarray:
    return np.clip(color * 255 + 0.5, 0, 255).astype(np.uint8)


def _psnr(truth: np.ndarray, image: np.ndarray, region: np.ndarray) -> float:
    return masked_psnr(truth / np.float32(255), region, image / np.float32(255), region)


def _nearest_copy(lumigraph: Lumigraph, camera: CameraModel) -> np.ndarray:
    """Baseline: the photo of the source camera nearest to the novel one, as it is (resized to its size)."""
    distances = [np.linalg.norm(c.center_rig - camera.center_rig) for c in lumigraph.cameras]
    return cv2.resize(lumigraph.images[int(np.argmin(distances))], camera.image_size, interpolation=cv2.INTER_AREA)


# --- the real cube --------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cube() -> Lumigraph:
    return import_colmap(TEST_DATA / "lumigraph-cube")


def test_cube_imports(cube: Lumigraph) -> None:
    assert len(cube) == 13 and cube.depths is None
    assert len(cube.proxy.faces) == 25798
    for camera, image in zip(cube.cameras, cube.images, strict=True):
        # Photos are stored at width 1000 (748..750 rows) from a model solved at 1280x960.
        assert camera.width == 1000 and 748 <= camera.height <= 750
        assert image.shape == (camera.height, camera.width, 3)
        assert camera.K[0, 0] == pytest.approx(1040 * 1000 / 1280, rel=0.02)
        # COLMAP's principal point (640, 480) at pixel-corner origin is (499.5, 374.5) with centres at integers.
        assert camera.K[0, 2] == pytest.approx(640 * 1000 / 1280 - 0.5)
        pixels, z = camera.project(cube.proxy.vertices)
        inside = (z > 0) & np.all((pixels >= 0) & (pixels <= [camera.width - 1, camera.height - 1]), axis=1)
        assert inside.mean() > 0.85  # the proxy is the desk top and the cube; a rim of it leaves some views


def test_cube_held_out_view_beats_baselines(cube: Lumigraph) -> None:
    small = render_depth(resize(cube, 0.25))
    held = small.index(CUBE_HELD_OUT)
    sources = small.subset([n for n in small.names if n != CUBE_HELD_OUT])
    camera, truth = small.cameras[held], small.images[held].astype(np.float32)
    image, mask = ulr.render(sources, camera)
    equal, equal_mask = ulr.blend_equal(sources, camera)
    silhouette = small.depths[held] > 0
    assert mask[silhouette].mean() > 0.99
    region = silhouette & mask & equal_mask
    psnr_ulr = _psnr(truth, image.astype(np.float32), region)
    psnr_equal = _psnr(truth, equal.astype(np.float32), region)
    psnr_nearest = _psnr(truth, _nearest_copy(sources, camera).astype(np.float32), region)
    # Measured at 250x187 (deterministic): ULR (k=4) 26.93 dB, equal weights 24.39 dB, nearest photo copied
    # 20.86 dB. Bounds keep the measured margins (2.5 dB, 6.1 dB) less about a dB for library differences.
    assert psnr_ulr > 26.0
    assert psnr_ulr > psnr_equal + 1.5
    assert psnr_ulr > psnr_nearest + 5.0


# --- a sim sphere from a ring of cameras ----------------------------------------------------------------------------
def test_sphere_held_out_camera_against_true_render(sphere: tuple[Lumigraph, SceneRenderer]) -> None:
    lumigraph, renderer = sphere
    camera = _ring_camera(HELD_OUT_DEG)
    true_view = renderer.render(camera, camera.T_cam_rig, np.eye(3))
    truth = _to_uint8(true_view.color).astype(np.float32)
    image, mask = ulr.render(lumigraph, camera)
    equal, _ = ulr.blend_equal(lumigraph, camera)
    assert (mask == true_view.mask).mean() > 0.995
    region = true_view.mask & mask
    psnr_ulr = _psnr(truth, image.astype(np.float32), region)
    psnr_equal = _psnr(truth, equal.astype(np.float32), region)
    psnr_nearest = _psnr(truth, _nearest_copy(lumigraph, camera).astype(np.float32), region)
    # Measured (deterministic): ULR (k=4) 30.22 dB, equal weights 28.33 dB, nearest render copied 25.45 dB; the
    # rest is view-dependent highlights and bilinear resampling of the texture at 128x96. Bounds: the measured
    # margins (1.9 dB, 4.8 dB) less a little for library differences.
    assert psnr_ulr > 29.5
    assert psnr_ulr > psnr_equal + 1.4
    assert psnr_ulr > psnr_nearest + 4.0


def test_weights_reproduce_a_source_camera(sphere: tuple[Lumigraph, SceneRenderer]) -> None:
    lumigraph, _ = sphere
    index = lumigraph.index("a090")
    weights, mask = ulr.blending_weights(lumigraph, lumigraph.cameras[index])
    assert np.allclose(weights.sum(axis=0)[mask], 1.0, atol=1e-5)
    # At a source camera its penalty is 0, so it gets w = 1 before normalising and the largest share; the neighbours
    # 20 degrees away keep 1 - p/p_thresh (the paper's weights are not epipole-consistent in this sense).
    assert (np.argmax(weights, axis=0)[mask] == index).all()
    image, _ = ulr.render(lumigraph, lumigraph.cameras[index])
    region = mask & (lumigraph.depths[index] > 0)
    assert (
        _psnr(lumigraph.images[index].astype(np.float32), image.astype(np.float32), region) > 33.0
    )  # measured 33.73 dB


def test_rendered_depth_matches_true_depth(sphere: tuple[Lumigraph, SceneRenderer]) -> None:
    lumigraph, _ = sphere
    rendered = render_depth(lumigraph.with_depths([np.zeros_like(d) for d in lumigraph.depths]))
    for true_depth, depth in zip(lumigraph.depths, rendered.depths, strict=True):
        both = (true_depth > 0) & (depth > 0)
        assert ((true_depth > 0) == (depth > 0)).mean() > 0.999
        assert np.abs(true_depth - depth)[both].max() < 1e-5


def test_render_lumigraph_writes_a_held_out_view_a_camera_and_a_video(
    sphere: tuple[Lumigraph, SceneRenderer], tmp_path: Path
) -> None:
    """`render_lumigraph` writes what ULR renders from the stored lumigraph: a view held out (and compared against
    with the equal-weights baseline), a camera from a JSON file, an orbit video; and names what it refuses."""
    directory = save(sphere[0], tmp_path / "stage")
    stored = load(directory)
    view = "a090"
    result = render_lumigraph(directory, tmp_path / "held.png", LumigraphRenderSettings(view=view, hold_out=True))
    sources = stored.subset([n for n in stored.names if n != view])
    camera = stored.cameras[stored.index(view)]
    image, mask = ulr.render(sources, camera, k=4)
    assert np.array_equal(cv2.imread(str(tmp_path / "held.png")), np.where(mask[..., None], image, 0))
    assert np.array_equal(cv2.imread(str(tmp_path / "held.mask.png"), cv2.IMREAD_GRAYSCALE) > 127, mask)
    assert result["ok"] and result["view"] == view and result["covered"] == pytest.approx(mask.mean())
    # ULR's weights beat equal ones on the held-out view as on the in-between camera above
    assert result["held_out_psnr_db"] > result["equal_blend_psnr_db"], result
    json.dumps(result)

    novel = _ring_camera(HELD_OUT_DEG)
    (tmp_path / "camera.json").write_text(json.dumps(novel.to_json()))
    settings = LumigraphRenderSettings(camera_file=tmp_path / "camera.json", k=3)
    result = render_lumigraph(directory, tmp_path / "novel.png", settings)
    image, mask = ulr.render(stored, novel, k=3)
    assert np.array_equal(cv2.imread(str(tmp_path / "novel.png")), np.where(mask[..., None], image, 0))
    assert "held_out_psnr_db" not in result and result["view"] is None

    result = render_lumigraph(directory, tmp_path / "orbit", LumigraphRenderSettings(frames=3, fps=12))
    assert result["format"] == "png-sequence" and result["frames"] == 3 and result["size"] == [128, 96]
    assert len(list((tmp_path / "orbit").glob("frame_*.png"))) == 3

    with pytest.raises(ConfigError, match="not both"):
        render_lumigraph(directory, tmp_path / "x.png", LumigraphRenderSettings(view=view, camera_file=tmp_path))
    with pytest.raises(StorageError, match="no such file"):
        render_lumigraph(directory, tmp_path / "x.png", LumigraphRenderSettings(camera_file=tmp_path / "none.json"))
    (tmp_path / "bad.json").write_text(json.dumps({"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}))
    with pytest.raises(ConfigError, match="not a camera"):
        render_lumigraph(directory, tmp_path / "x.png", LumigraphRenderSettings(camera_file=tmp_path / "bad.json"))
    (tmp_path / "morph").mkdir()
    (tmp_path / "morph" / "morph.json").write_text("{}")
    with pytest.raises(ConfigError, match="is a morph"):
        render_lumigraph(tmp_path / "morph", tmp_path / "x.png", LumigraphRenderSettings(view=view))
    assert not (tmp_path / "x.png").exists()


# --- storage and COLMAP import --------------------------------------------------------------------------------------
def test_save_load_round_trip(sphere: tuple[Lumigraph, SceneRenderer], tmp_path: Path) -> None:
    lumigraph, _ = sphere
    save(lumigraph, tmp_path / "stage")
    assert sorted(p.name for p in (tmp_path / "stage").iterdir()) == ["cameras.json", "depth", "mesh.ply", "views"]
    loaded = load(tmp_path / "stage")
    assert loaded.names == lumigraph.names
    assert np.allclose(loaded.proxy.vertices, lumigraph.proxy.vertices, atol=1e-7)
    assert np.array_equal(loaded.proxy.faces, lumigraph.proxy.faces)
    for a, b in zip(loaded.cameras, lumigraph.cameras, strict=True):
        assert a.image_size == b.image_size and np.allclose(a.K, b.K) and np.allclose(a.dist, b.dist)
        assert np.allclose(a.T_cam_rig.as_matrix(), b.T_cam_rig.as_matrix())
    for a, b in zip(loaded.images, lumigraph.images, strict=True):
        assert np.array_equal(a, b)
    for a, b in zip(loaded.depths, lumigraph.depths, strict=True):
        assert np.abs(a - b).max() <= DEPTH_SCALE_M / 2 + 1e-6


def _write_colmap(lumigraph: Lumigraph, directory: Path) -> None:
    """A COLMAP text model of the lumigraph (OPENCV cameras, pixel-corner origin), photos and proxy.obj."""
    (directory / "images").mkdir(parents=True)
    cameras = ["# Camera list"]
    images = ["# Image list"]
    views = zip(lumigraph.names, lumigraph.cameras, lumigraph.images, strict=True)
    for index, (name, camera, image) in enumerate(views, 1):
        fx, fy, cx, cy = camera.K[0, 0], camera.K[1, 1], camera.K[0, 2] + 0.5, camera.K[1, 2] + 0.5
        k1, k2, p1, p2 = camera.dist[:4]
        cameras.append(f"{index} OPENCV {camera.width} {camera.height} {fx} {fy} {cx} {cy} {k1} {k2} {p1} {p2}")
        qx, qy, qz, qw = Rotation.from_matrix(camera.T_cam_rig.R).as_quat()
        t = camera.T_cam_rig.t
        images.append(f"{index} {qw} {qx} {qy} {qz} {t[0]} {t[1]} {t[2]} {index} {name}.png")
        images.append("")
        cv2.imwrite(str(directory / "images" / f"{name}.png"), image)
    (directory / "cameras.txt").write_text("\n".join(cameras) + "\n")
    (directory / "images.txt").write_text("\n".join(images) + "\n")
    mesh = lumigraph.proxy
    obj = [f"v {x} {y} {z}" for x, y, z in mesh.vertices] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in mesh.faces]
    (directory / "proxy.obj").write_text("\n".join(obj) + "\n")


@pytest.fixture(scope="module")
def colmap_dir(sphere: tuple[Lumigraph, SceneRenderer], tmp_path_factory: pytest.TempPathFactory) -> Path:
    directory = tmp_path_factory.mktemp("colmap") / "model"
    _write_colmap(sphere[0], directory)
    return directory


def test_colmap_import_matches_the_cameras(sphere: tuple[Lumigraph, SceneRenderer], colmap_dir: Path) -> None:
    lumigraph, _ = sphere
    imported = import_colmap(colmap_dir)
    assert imported.names == sorted(lumigraph.names)
    for name in lumigraph.names:
        a, b = imported.cameras[imported.index(name)], lumigraph.cameras[lumigraph.index(name)]
        assert np.allclose(a.K, b.K, atol=1e-9)  # the +0.5 of COLMAP's pixel convention undone
        assert np.allclose(a.dist[:4], b.dist[:4]) and not a.dist[4:].any()
        assert np.allclose(a.T_cam_rig.as_matrix(), b.T_cam_rig.as_matrix(), atol=1e-9)
        assert np.array_equal(imported.images[imported.index(name)], lumigraph.images[lumigraph.index(name)])
    assert len(imported.proxy.faces) == len(lumigraph.proxy.faces)


def _copy(colmap_dir: Path, tmp_path: Path) -> Path:
    target = tmp_path / "model"
    shutil.copytree(colmap_dir, target)
    return target


def test_malformed_camera_line_is_named(colmap_dir: Path, tmp_path: Path) -> None:
    model = _copy(colmap_dir, tmp_path)
    lines = (model / "cameras.txt").read_text().splitlines()
    lines[2] = lines[2].replace("OPENCV 128 96", "OPENCV 128 ninety-six")
    (model / "cameras.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(ConfigError, match=r"cameras\.txt:3: camera id, width and height must be integers"):
        import_colmap(model)
    lines[2] = "2 THIN_PRISM_FISHEYE 128 96 1 2 3"
    (model / "cameras.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(ConfigError, match=r"cameras\.txt:3: camera model THIN_PRISM_FISHEYE is not supported"):
        import_colmap(model)


def test_malformed_image_line_is_named(colmap_dir: Path, tmp_path: Path) -> None:
    model = _copy(colmap_dir, tmp_path)
    lines = (model / "images.txt").read_text().splitlines()
    lines[3] = lines[3].rsplit(" ", 2)[0]  # drop CAMERA_ID and NAME of the second image
    (model / "images.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(ConfigError, match=r"images\.txt:4: expected 'IMAGE_ID"):
        import_colmap(model)


def test_missing_image_and_proxy_are_named(colmap_dir: Path, tmp_path: Path) -> None:
    model = _copy(colmap_dir, tmp_path)
    (model / "images" / "a070.png").unlink()
    with pytest.raises(StorageError, match=r"images\.txt:\d+: image .*a070\.png does not exist"):
        import_colmap(model)
    (model / "proxy.obj").unlink()
    with pytest.raises(StorageError, match="no proxy mesh"):
        import_colmap(model)


def test_depth_of_the_wrong_size(sphere: tuple[Lumigraph, SceneRenderer], tmp_path: Path) -> None:
    lumigraph, _ = sphere
    depths = list(lumigraph.depths)
    depths[1] = depths[1][:-1]
    with pytest.raises(ConfigError, match=r"view a050: depth image is \(95, 128\), expected \(96, 128\)"):
        lumigraph.with_depths(depths)
    save(lumigraph, tmp_path / "stage")
    small = cv2.imread(str(tmp_path / "stage" / "depth" / "a050.png"), cv2.IMREAD_UNCHANGED)[:-1]
    cv2.imwrite(str(tmp_path / "stage" / "depth" / "a050.png"), small)
    with pytest.raises(ConfigError, match="view a050: depth image"):
        load(tmp_path / "stage")
