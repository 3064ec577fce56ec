"""`rig lumigraph crop`: an object cut out of its scene, on a scene whose parts are known (a floor, the object the
cameras look at, and a larger object beside it), and on a proxy with no floor."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import trimesh

from pipeline.lumigraph import Lumigraph, load, save
from pipeline.lumigraph_crop import CropSettings, crop_lumigraph
from rig.errors import ConfigError, StorageError
from rig.geometry.camera import CameraModel, intrinsics_from_fov
from rig.geometry.mesh import TriangleMesh
from rig.geometry.transforms import Transform, look_at
from tests.rig_command import rig_json, run_rig

SIZE = (160, 120)
OBJECT = 0.2  # the box the cameras look at, at the origin
BESIDE = (0.6, 0.35, 0.3)  # a larger box beside it: centre x, y and size


def _box(size: float, x: float = 0.0, y: float = 0.0) -> trimesh.Trimesh:
    """A closed box standing on z = 0, subdivided so that its sides have rows of vertices above the floor."""
    box = trimesh.creation.box(extents=(size, size, size))
    box.apply_translation((x, y, size / 2))
    for _ in range(3):
        box = box.subdivide()
    return box


def _floor(half: float = 1.0, steps: int = 40) -> trimesh.Trimesh:
    """A grid of triangles at z = 0, `2 half` across."""
    grid = np.linspace(-half, half, steps + 1)
    xs, ys = np.meshgrid(grid, grid)
    vertices = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)])
    index = np.arange(vertices.shape[0]).reshape(steps + 1, steps + 1)
    a, b, c, d = index[:-1, :-1].ravel(), index[:-1, 1:].ravel(), index[1:, 1:].ravel(), index[1:, :-1].ravel()
    return trimesh.Trimesh(vertices, np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])]))


def _cameras(count: int = 7) -> list[CameraModel]:
    """Cameras on a 90-degree arc 1.2 from the origin, 40 degrees up, all looking at the object."""
    cameras = []
    for azimuth in np.radians(np.linspace(-45, 45, count)):
        eye = 1.2 * np.array([np.sin(azimuth) * np.cos(0.7), -np.cos(azimuth) * np.cos(0.7), np.sin(0.7)])
        pose = look_at(eye, np.array([0.0, 0.0, OBJECT / 2]), up=np.array([0.0, 0.0, 1.0]))
        cameras.append(CameraModel(SIZE, intrinsics_from_fov(SIZE, 50.0), np.zeros(5), pose))
    return cameras


def _lumigraph(parts: list[trimesh.Trimesh], cameras: list[CameraModel] | None = None) -> Lumigraph:
    cameras = cameras or _cameras()
    scene = trimesh.util.concatenate(parts)
    images = [np.full((SIZE[1], SIZE[0], 3), 128, np.uint8)] * len(cameras)
    return Lumigraph(
        TriangleMesh(scene.vertices, scene.faces), [f"v{k}" for k in range(len(cameras))], cameras, images, None
    )


@pytest.fixture(scope="module")
def tabletop() -> Lumigraph:
    return _lumigraph([_floor(), _box(OBJECT), _box(BESIDE[2], BESIDE[0], BESIDE[1])])


def _inside(vertices: np.ndarray, size: float, x: float = 0.0, y: float = 0.0) -> np.ndarray:
    return (np.abs(vertices[:, 0] - x) <= size / 2 + 1e-6) & (np.abs(vertices[:, 1] - y) <= size / 2 + 1e-6)


def test_the_object_looked_at_is_cut_from_its_floor_and_neighbour(tabletop) -> None:
    cropped, info = crop_lumigraph(tabletop, CropSettings())
    plane = info["plane"]
    assert plane["found"] and plane["normal"][2] > 0.9999, plane  # the floor, its normal towards the cameras
    assert abs(plane["offset"]) < 1e-9
    assert plane["height"] == pytest.approx(2 * plane["band"])
    kept = cropped.proxy.vertices
    assert _inside(kept, OBJECT).all()  # nothing of the floor beyond the box, nothing of the other box
    assert kept[:, 2].min() > plane["height"] - 1e-9
    # every face of the object wholly above that height is kept, and nothing else
    box = _box(OBJECT)
    expected = int(np.count_nonzero((box.vertices[:, 2] > plane["height"])[box.faces].all(axis=1)))
    assert len(cropped.proxy.faces) == info["faces_out"] == expected
    assert [piece["kept"] for piece in info["pieces"]].count(True) == 1
    assert len(info["pieces"]) == 2  # the object and its neighbour: the floor went with the plane
    # depth is the cut proxy's: the box's top still seen, the floor in front of it not
    camera = cropped.cameras[3]
    (top, floor), z = camera.project(np.array([[0.0, 0.0, OBJECT], [0.0, -0.2, 0.0]]))
    depth = cropped.depths[3]
    assert depth[round(top[1]), round(top[0])] == pytest.approx(z[0], rel=0.01)
    assert depth[round(floor[1]), round(floor[0])] == 0
    assert tabletop.caster.render(camera, camera.T_cam_rig).depth[round(floor[1]), round(floor[0])] > 0
    assert info["views_seeing_the_object"] == len(cropped)


def test_keep_largest_and_all_and_a_radius(tabletop) -> None:
    largest, info = crop_lumigraph(tabletop, CropSettings(keep="largest"))
    assert _inside(largest.proxy.vertices, BESIDE[2], BESIDE[0], BESIDE[1]).all()
    both, _ = crop_lumigraph(tabletop, CropSettings(keep="all"))
    in_object, beside = _inside(both.proxy.vertices, OBJECT), _inside(both.proxy.vertices, *BESIDE[2:], *BESIDE[:2])
    assert (in_object | beside).all() and in_object.any() and beside.any()  # both boxes, nothing of the floor
    whole, _ = crop_lumigraph(tabletop, CropSettings(plane="none", keep="all"))
    assert len(whole.proxy.faces) == len(tabletop.proxy.faces)
    # a radius reaching only the object leaves the neighbour out before the pieces are chosen
    near, info = crop_lumigraph(tabletop, CropSettings(keep="largest", radius=0.3))
    assert _inside(near.proxy.vertices, OBJECT).all() and len(info["pieces"]) == 1


def test_upside_down_the_floor_normal_points_to_the_cameras() -> None:
    """The tabletop turned 180 degrees about x (cameras and all): the floor's normal is -z, towards the cameras,
    and the same faces are kept."""
    turn = np.diag([1.0, -1.0, -1.0])
    parts = [_floor(), _box(OBJECT), _box(BESIDE[2], BESIDE[0], BESIDE[1])]
    for part in parts:
        part.vertices = part.vertices @ turn.T
    cameras = [c.with_pose(Transform(c.T_cam_rig.R @ turn.T, c.T_cam_rig.t)) for c in _cameras()]
    cropped, info = crop_lumigraph(_lumigraph(parts, cameras), CropSettings())
    assert info["plane"]["found"] and info["plane"]["normal"][2] < -0.9999, info["plane"]
    assert _inside(cropped.proxy.vertices, OBJECT).all()
    box = _box(OBJECT)
    expected = int(np.count_nonzero((box.vertices[:, 2] > info["plane"]["height"])[box.faces].all(axis=1)))
    assert info["faces_out"] == expected


def test_a_wall_behind_the_object_is_passed_over_for_the_floor() -> None:
    """A wall that holds more of the proxy than the floor does is not level: the floor is the next plane."""
    wall = _floor(1.0, 40)
    wall.vertices = wall.vertices[:, [0, 2, 1]] + [0.0, 0.5, 1.0]  # the plane y = 0.5, 2 across, behind the box
    floor = _floor(0.45, 30)
    cropped, info = crop_lumigraph(_lumigraph([wall, floor, _box(OBJECT)]), CropSettings())
    plane = info["plane"]
    assert plane["found"] and plane["normal"][2] > 0.9999 and abs(plane["offset"]) < 1e-9, plane
    assert len(plane["passed_over"]) == 1 and "from level" in plane["passed_over"][0]["why"]
    assert plane["passed_over"][0]["share"] > plane["share"]  # the wall was the dominant plane
    assert _inside(cropped.proxy.vertices, OBJECT).all() and cropped.proxy.vertices[:, 1].max() < 0.5


def test_parts_that_touch_without_sharing_vertices_are_one_piece() -> None:
    """A seat and a leg that passes into it (two boxes, no vertex shared), written as a triangle soup (every face
    its own vertices, as some mesh writers do), with a box apart: the seat and leg are one piece, kept whole."""
    seat = _box(0.2)
    seat.apply_translation((0.0, 0.0, 0.15))
    leg = trimesh.creation.box(extents=(0.04, 0.04, 0.3))
    leg.apply_translation((0.05, 0.05, 0.15))
    apart = _box(0.1, 0.6, 0.4)
    scene = trimesh.util.concatenate([seat, leg, apart])
    soup = TriangleMesh(scene.vertices[scene.faces].reshape(-1, 3), np.arange(3 * len(scene.faces)).reshape(-1, 3))
    images = [np.full((SIZE[1], SIZE[0], 3), 128, np.uint8)] * 7
    lumigraph = Lumigraph(soup, [f"v{k}" for k in range(7)], _cameras(), images, None)
    cropped, info = crop_lumigraph(lumigraph, CropSettings(plane="none"))
    assert len(info["pieces"]) == 2, info["pieces"]
    assert len(cropped.proxy.faces) == len(seat.faces) + len(leg.faces)


def test_without_a_floor_nothing_is_cut_but_the_pieces() -> None:
    """A turntable capture's proxy is the object alone: no plane holds 20 % of it, and it is kept whole."""
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    sphere.apply_translation((0.0, 0.0, 0.1))
    lumigraph = _lumigraph([sphere])
    cropped, info = crop_lumigraph(lumigraph, CropSettings())
    assert not info["plane"]["found"] and "no plane holds" in info["plane"]["why"]
    assert len(cropped.proxy.faces) == len(sphere.faces)


def test_cameras_on_both_sides_of_the_plane_do_not_make_it_a_floor() -> None:
    """A wall seen from both sides is not a floor: nothing of it is cut."""
    cameras = _cameras() + [
        CameraModel(SIZE, intrinsics_from_fov(SIZE, 50.0), np.zeros(5), look_at(eye, np.zeros(3), up=np.eye(3)[1]))
        for eye in ([0.1, 0.0, -1.0], [-0.1, 0.05, -1.0], [0.0, -0.1, -1.2])
    ]
    cropped, info = crop_lumigraph(_lumigraph([_floor(0.5, 20)], cameras), CropSettings())
    assert not info["plane"]["found"] and "both sides" in info["plane"]["why"], info["plane"]
    assert len(cropped.proxy.faces) == 2 * 20 * 20


@pytest.mark.parametrize(
    ("settings", "words"),
    [
        (CropSettings(height=5.0), "give a smaller --height"),
        (CropSettings(radius=0.01), "give a larger radius"),
        (CropSettings(keep="most"), "--keep 'most'"),
        (CropSettings(height=-1.0), "--height -1.0"),
        (CropSettings(radius=float("nan")), "--radius nan"),
        (CropSettings(plane="wall"), "--plane 'wall'"),
    ],
)
def test_what_leaves_nothing_or_is_malformed_is_named(tabletop, settings, words) -> None:
    with pytest.raises(ConfigError, match=words.replace("(", r"\(").replace(".", r"\.")):
        crop_lumigraph(tabletop, settings)


def test_cameras_whose_up_cancels_out_need_plane_none(tabletop) -> None:
    """Half the cameras upside down: no level up, so no floor can be told from a wall; --plane none still cuts."""
    flipped = [
        c.with_pose(Transform(np.diag([-1.0, -1.0, 1.0]) @ c.T_cam_rig.R, np.diag([-1.0, -1.0, 1.0]) @ c.T_cam_rig.t))
        for c in tabletop.cameras[:2]
    ]
    both = Lumigraph(tabletop.proxy, ["a", "b", "c", "d"], [*tabletop.cameras[:2], *flipped], tabletop.images[:4])
    with pytest.raises(ConfigError, match=r"cancel out.*--plane none"):
        crop_lumigraph(both, CropSettings())
    cropped, info = crop_lumigraph(both, CropSettings(plane="none", keep="all"))
    assert not info["plane"]["found"] and len(cropped.proxy.faces) == len(tabletop.proxy.faces)


def test_an_empty_proxy_is_named() -> None:
    from pipeline.lumigraph_crop import crop_faces

    empty = TriangleMesh(np.zeros((3, 3)), np.zeros((0, 3), np.int64))
    with pytest.raises(ConfigError, match="has no faces"):
        crop_faces(empty, np.ones((2, 3)), np.array([0.0, 0.0, 1.0]), np.zeros(3), CropSettings())


def test_a_failed_write_leaves_nothing(tabletop, tmp_path, monkeypatch) -> None:
    import pipeline.lumigraph as lumigraph_io

    def broken(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(lumigraph_io, "write_cameras", broken)
    with pytest.raises(StorageError, match="No space left"):
        lumigraph_io.save_new(tabletop, tmp_path / "out")
    assert list(tmp_path.iterdir()) == []


def test_rig_lumigraph_crop(tabletop, tmp_path) -> None:
    """Through the real CLI: the new lumigraph holds the object, its crop description and the source's photo
    description (marked as cut), is readable as any folder, and an occupied --out is refused."""
    save(tabletop.with_depths([np.zeros((SIZE[1], SIZE[0]), np.float32)] * len(tabletop)), tmp_path / "scene")
    (tmp_path / "scene" / "photo_lumigraph.json").write_text(json.dumps({"photos": 7, "frame": {"scale": 1.0}}))
    result = rig_json("lumigraph", "crop", str(tmp_path / "scene"), "--out", str(tmp_path / "object"), cwd=tmp_path)
    assert result["ok"] and result["crop"]["faces_out"] == result["proxy_faces"] < result["crop"]["faces_in"]
    cropped = load(tmp_path / "object")
    assert _inside(cropped.proxy.vertices, OBJECT).all()
    assert cropped.depths is not None and max(float(d.max()) for d in cropped.depths) > 0
    described = json.loads((tmp_path / "object" / "lumigraph_crop.json").read_text())
    assert described["faces_out"] == len(cropped.proxy.faces) and described["source"] == str(tmp_path / "scene")
    photos = json.loads((tmp_path / "object" / "photo_lumigraph.json").read_text())
    assert photos["photos"] == 7 and "lumigraph_crop.json" in photos["cropped"]
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "object").stat().st_mode & 0o777 == 0o777 & ~umask  # not mkdtemp's owner-only 0700
    assert not list(tmp_path.glob(".object.partial-*"))
    again = run_rig(
        "lumigraph", "crop", str(tmp_path / "scene"), "--out", str(tmp_path / "object"), cwd=tmp_path, check=False
    )
    assert again.returncode != 0 and "already exists and is not empty" in again.stderr
    assert "Traceback" not in again.stderr
