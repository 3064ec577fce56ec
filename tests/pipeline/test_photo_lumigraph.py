"""Lumigraphs from a folder of photos (pipeline.photo_lumigraph) on the real cube's 13 photos alone, checked against
its shipped COLMAP model and proxy; the error cases; and COLMAP models imported without a proxy
(pipeline.lumigraph.import_colmap building one from points3D.txt or from images.txt's tracks)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline import ulr
from pipeline.evaluate import region_psnr
from pipeline.lumigraph import Lumigraph, import_colmap, load, render_depth, resize
from pipeline.photo_lumigraph import (
    INFO_FILE,
    PhotoLumigraph,
    PhotoLumigraphSettings,
    build_lumigraph_from_photos,
    list_photos,
)
from pipeline.photogrammetry import SfMSettings, register
from pipeline.surface_distance import chamfer_distance
from rig.errors import ConfigError, StorageError
from rig.geometry.mesh import TriangleMesh
from tests.conftest import TEST_DATA

CUBE = TEST_DATA / "lumigraph-cube"
HELD_OUT = "2021-04-30_08.06.40"
# Features at 500 px on the longest side (the photos are 1000 wide) keep the build under ~20 s on 2 cores.
FAST = PhotoLumigraphSettings(sfm=SfMSettings(max_image_size=500))


@pytest.fixture(scope="module")
def reference() -> Lumigraph:
    return import_colmap(CUBE)


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> PhotoLumigraph:
    out = tmp_path_factory.mktemp("photo-lumigraph") / "cube"
    phases: list[tuple[str, int, int]] = []
    result = build_lumigraph_from_photos(CUBE / "images", out, FAST, lambda *event: phases.append(event))
    result.info["phases_heard"] = phases
    return result


def _similarity(built: PhotoLumigraph, reference: Lumigraph) -> tuple[float, object, float, float]:
    ours = built.lumigraph
    known = np.array([reference.cameras[reference.index(name)].center_rig for name in ours.names])
    s, T, rms = register(np.array([camera.center_rig for camera in ours.cameras]), known)
    spread = float(np.sqrt(np.mean(np.sum((known - known.mean(axis=0)) ** 2, axis=1))))
    return s, T, rms, spread


def test_cube_cameras_match_the_shipped_model(built: PhotoLumigraph, reference: Lumigraph) -> None:
    ours = built.lumigraph
    assert ours.names == reference.names and built.info["left_out"] == []
    for camera, image in zip(ours.cameras, ours.images, strict=True):
        assert camera.image_size == (image.shape[1], image.shape[0])  # the photos' own size (1000 x 748..750)
        assert camera.K[0, 0] == pytest.approx(1040 * 1000 / 1280, rel=0.03)  # the shipped model's focal length
    _, _, rms, spread = _similarity(built, reference)
    # measured 1.06 % of the spread at 500 px (0.73 % at 1000 px); a pixel of feature noise at 500 px moves a
    # centre by about 1 % of it, the issue asks for 2 %
    assert rms < 0.02 * spread, (rms, spread)


def test_cube_frame_is_upright_and_scaled(built: PhotoLumigraph) -> None:
    ours = built.lumigraph
    centres = np.array([camera.center_rig for camera in ours.cameras])
    spread = np.sqrt(np.mean(np.sum((centres - centres.mean(axis=0)) ** 2, axis=1)))
    assert spread == pytest.approx(FAST.camera_spread, rel=1e-9)
    assert built.info["frame"]["up_from"] == "plane"  # the desk under the cube
    # the desk's points (around the 10th percentile of height; the cube's top is ~0.8 spreads above it) lie on
    # z = const and the cameras above it: measured 36 % of the points within 0.05, their plane 0.08 deg from level
    heights = built.points[:, 2]
    desk = built.points[np.abs(heights - np.percentile(heights, 10)) < 0.05 * spread]
    normal = np.linalg.svd(desk - desk.mean(axis=0))[2][2]
    assert len(desk) > 0.25 * len(heights) and abs(normal[2]) > np.cos(np.radians(2.0)), (len(desk), normal)
    assert np.all(centres[:, 2] > desk[:, 2].mean() + 0.5 * spread)
    # the photos are taken upright: every camera's y (down in the image) points down
    assert all(camera.T_cam_rig.R[1] @ [0, 0, 1] < -0.5 for camera in ours.cameras)


def test_cube_proxy_matches_the_shipped_proxy(built: PhotoLumigraph, reference: Lumigraph) -> None:
    s, T, _, _ = _similarity(built, reference)
    proxy = built.lumigraph.proxy
    moved = TriangleMesh(s * proxy.vertices @ T.R.T + T.t, proxy.faces)
    chamfer = chamfer_distance(moved, reference.proxy, samples=5_000)
    # measured 2.96 % of the diagonal at 500 px (2.39 % at 1000 px, bench/photo_lumigraph.py): ~1000 sparse
    # points meshed at Poisson depth 7, where a cell is ~1 % of the diagonal
    assert chamfer["chamfer"] < 0.04 * chamfer["diagonal"], chamfer


def test_cube_held_out_view_within_a_db_of_the_shipped_proxy(built: PhotoLumigraph, reference: Lumigraph) -> None:
    ours, given = render_depth(resize(built.lumigraph, 0.25)), render_depth(resize(reference, 0.25))
    images, region = {}, given.depths[given.index(HELD_OUT)] > 0
    for label, lumigraph in (("ours", ours), ("given", given)):
        sources = lumigraph.subset([name for name in lumigraph.names if name != HELD_OUT])
        images[label], mask = ulr.render(sources, lumigraph.cameras[lumigraph.index(HELD_OUT)])
        region &= mask
    truth = given.images[given.index(HELD_OUT)]
    psnr = {label: region_psnr(image, truth, region) for label, image in images.items()}
    # measured at 250x187: ours 29.9 dB, the shipped cameras and proxy 26.9 dB (its cameras were solved at
    # 1280x960 and the photos are cropped copies); the issue asks for ours within 1 dB of it
    assert psnr["ours"] > psnr["given"] - 1.0, psnr


def test_cube_written_in_the_stage_layout(built: PhotoLumigraph) -> None:
    assert built.directory is not None
    loaded = load(built.directory)
    assert loaded.names == built.lumigraph.names and loaded.depths is not None
    for depth, camera in zip(loaded.depths, loaded.cameras, strict=True):
        assert depth.shape == (camera.height, camera.width) and (depth > 0).mean() > 0.5
    info = json.loads((built.directory / INFO_FILE).read_text())
    assert info["registered"] == 13 and info["photos"] == 13
    assert info["image_sizes"] == built.info["image_sizes"] and sum(info["image_sizes"].values()) == 13
    phases = {phase for phase, _, _ in built.info["phases_heard"]}
    assert {"reading", "features", "matching", "mapping", "proxy", "depth", "writing"} <= phases
    assert ("depth", 13, 13) in built.info["phases_heard"]


# --- errors --------------------------------------------------------------------------------------------------------
def _photos(tmp_path: Path, names: list[str], scale: float = 0.5) -> Path:
    folder = tmp_path / "photos"
    folder.mkdir(exist_ok=True)
    for name in names:
        image = cv2.imread(str(CUBE / "images" / f"{name}.jpg"))
        cv2.imwrite(
            str(folder / f"{name}.jpg"), cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        )
    return folder


def test_a_folder_with_one_photo_or_none(tmp_path: Path) -> None:
    with pytest.raises(StorageError, match=r"photos folder .*missing does not exist"):
        list_photos(tmp_path / "missing")
    folder = _photos(tmp_path, [HELD_OUT])
    (folder / "notes.txt").write_text("not a photo")
    with pytest.raises(ConfigError, match=r"has 1 photo\(s\) \(2021-04-30_08.06.40.jpg\); .* at least 3"):
        build_lumigraph_from_photos(folder, tmp_path / "out", FAST)
    assert not (tmp_path / "out").exists()


def test_unreadable_and_clashing_photos_are_named(tmp_path: Path) -> None:
    folder = _photos(tmp_path, ["2021-04-30_08.06.33", "2021-04-30_08.06.37", HELD_OUT])
    (folder / "broken.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    with pytest.raises(StorageError, match=r"broken\.jpg could not be decoded"):
        build_lumigraph_from_photos(folder, None, FAST)
    (folder / "broken.jpg").unlink()
    shutil.copy(folder / f"{HELD_OUT}.jpg", folder / f"{HELD_OUT}.png")
    with pytest.raises(ConfigError, match=rf"{HELD_OUT}\.jpg and {HELD_OUT}\.png .* would both be view"):
        build_lumigraph_from_photos(folder, None, FAST)


def test_output_must_be_new(tmp_path: Path) -> None:
    folder = _photos(tmp_path, ["2021-04-30_08.06.33", "2021-04-30_08.06.37", HELD_OUT])
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "old.txt").write_text("x")
    with pytest.raises(ConfigError, match="exists and is not an empty folder"):
        build_lumigraph_from_photos(folder, tmp_path / "out", FAST)


def test_mixed_sizes_register_and_strays_are_named(tmp_path: Path) -> None:
    names = ["2021-04-30_08.06.33", "2021-04-30_08.06.37", HELD_OUT, "2021-04-30_08.06.44"]
    folder = _photos(tmp_path, names)
    _photos(tmp_path, ["2021-04-30_08.06.48"], scale=0.35)  # another size: its own camera
    rng = np.random.default_rng(0)
    smooth = cv2.GaussianBlur(rng.integers(0, 255, (300, 400, 3), dtype=np.uint8), (0, 0), 25)
    cv2.imwrite(str(folder / "stray.png"), smooth)  # nothing in common with the cube
    settings = PhotoLumigraphSettings(sfm=SfMSettings(max_image_size=500, min_registered=3))
    result = build_lumigraph_from_photos(folder, None, settings)
    assert result.info["left_out"] == ["stray.png"] and result.info["registered"] == 5
    sizes: dict[str, int] = {}
    for photo in sorted(folder.iterdir()):
        height, width = cv2.imread(str(photo)).shape[:2]
        sizes[f"{width}x{height}"] = sizes.get(f"{width}x{height}", 0) + 1
    assert result.info["image_sizes"] == sizes and len(sizes) >= 3  # 500 x 374/375, 350 x 262, 400 x 300
    small = result.lumigraph.cameras[result.lumigraph.index("2021-04-30_08.06.48")]
    assert small.image_size == (350, 262)
    assert small.K[0, 0] == pytest.approx(1040 * 350 / 1280, rel=0.05)
    with pytest.raises(ConfigError, match=r"1 of 6 photos .* did not register: stray\.png"):
        build_lumigraph_from_photos(folder, None, PhotoLumigraphSettings(sfm=settings.sfm, require_all=True))


def test_too_few_registered_photos_are_named(tmp_path: Path) -> None:
    folder = tmp_path / "photos"
    folder.mkdir()
    rng = np.random.default_rng(1)
    for index in range(3):
        image = cv2.GaussianBlur(rng.integers(0, 255, (240, 320, 3), dtype=np.uint8), (0, 0), 30)
        cv2.imwrite(str(folder / f"blank{index}.png"), image)
    with pytest.raises(ConfigError, match="registered none of the 3 views"):
        build_lumigraph_from_photos(folder, None, FAST)


# --- COLMAP models without a proxy ---------------------------------------------------------------------------------
def _model_without_proxy(tmp_path: Path) -> Path:
    model = tmp_path / "model"
    model.mkdir()
    for name in ("cameras.txt", "images.txt"):
        shutil.copy(CUBE / name, model / name)
    (model / "images").symlink_to(CUBE / "images")
    return model


def test_import_without_proxy_triangulates_the_tracks(tmp_path: Path, reference: Lumigraph) -> None:
    imported = import_colmap(_model_without_proxy(tmp_path))
    assert imported.names == reference.names
    for a, b in zip(imported.cameras, reference.cameras, strict=True):
        assert np.allclose(a.K, b.K) and np.allclose(a.T_cam_rig.as_matrix(), b.T_cam_rig.as_matrix())
    chamfer = chamfer_distance(imported.proxy, reference.proxy, samples=5_000)
    # images.txt's ~2000 tracks per view triangulated with the shipped cameras: measured 2.0 % of the diagonal
    assert chamfer["chamfer"] < 0.03 * chamfer["diagonal"], chamfer


def test_import_without_proxy_uses_points3d(tmp_path: Path, reference: Lumigraph) -> None:
    """points3D.txt with points on the shipped proxy, each observed by two photos: the proxy is built through them."""
    model = _model_without_proxy(tmp_path)
    rng = np.random.default_rng(2)
    vertices = reference.proxy.vertices[rng.choice(len(reference.proxy.vertices), 4000, replace=False)]
    # each point takes free POINTS2D slots of two images (indices past every image's own points are not allowed,
    # so slots are the images' points without a 3D point; images.txt is rewritten without its POINT3D_IDs)
    lines = (model / "images.txt").read_text().splitlines()
    data = [line for line in lines if not line.startswith("#")]
    rewritten, slots = [], []
    for pose, points in zip(data[0::2], data[1::2], strict=True):
        values = points.split()
        count = len(values) // 3
        values[2::3] = ["-1"] * count
        rewritten += [pose, " ".join(values)]
        slots.append((int(pose.split()[0]), count))
    (model / "images.txt").write_text("\n".join(rewritten) + "\n")
    entries = []
    for index, vertex in enumerate(vertices):
        (a_id, a_count), (b_id, b_count) = slots[index % len(slots)], slots[(index + 5) % len(slots)]
        slot = 2 * (index // len(slots))  # "a" takes even slots, "b" odd ones: no slot is used twice
        assert slot + 1 < min(a_count, b_count)
        entries.append(
            f"{index + 1} {vertex[0]} {vertex[1]} {vertex[2]} 128 128 128 0.5 {a_id} {slot} {b_id} {slot + 1}"
        )
    (model / "points3D.txt").write_text("\n".join(entries) + "\n")
    imported = import_colmap(model)
    chamfer = chamfer_distance(imported.proxy, reference.proxy, samples=5_000)
    # 4000 of the proxy's own vertices meshed at depth 7 (a cell ~1 % of the diagonal)
    assert chamfer["chamfer"] < 0.015 * chamfer["diagonal"], chamfer


def test_photos_of_one_size_can_share_a_camera(tmp_path: Path) -> None:
    names = ["2021-04-30_08.06.33", "2021-04-30_08.06.37", HELD_OUT, "2021-04-30_08.06.44"]
    folder = _photos(tmp_path, names)
    with pytest.raises(ConfigError, match="cameras 'each': give one of photo, size"):
        build_lumigraph_from_photos(folder, None, PhotoLumigraphSettings(cameras="each"))
    with pytest.raises(ConfigError, match=r"scale 0: give a factor in \(0, 1\]"):
        build_lumigraph_from_photos(folder, None, PhotoLumigraphSettings(scale=0))
    sfm = SfMSettings(max_image_size=500, camera_model="SIMPLE_RADIAL")
    result = build_lumigraph_from_photos(folder, None, PhotoLumigraphSettings(sfm=sfm, cameras="size", scale=0.5))
    assert result.info["registered"] == 4
    views = result.lumigraph
    for camera, image, depth in zip(views.cameras, views.images, views.depths, strict=True):
        assert camera.image_size == (250, image.shape[0]) and depth.shape == image.shape[:2]
    by_size: dict[tuple[int, int], list] = {}
    for camera in result.lumigraph.cameras:
        by_size.setdefault(camera.image_size, []).append(camera)
    assert len(by_size) == 2  # 500 x 374 (3 photos) and 500 x 375 (08.06.37), resampled to 250 x 187 and 188
    for cameras in by_size.values():
        assert all(np.array_equal(c.K, cameras[0].K) and np.array_equal(c.dist, cameras[0].dist) for c in cameras)
