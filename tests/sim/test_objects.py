"""Simple objects, boards and mesh files as scenes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from rig.boards import BoardSpec
from rig.errors import ConfigError
from rig.geometry.mesh import TriangleMesh
from sim.board import board_texture, make_board_scene
from sim.objects import load_mesh_scene, make_chair, make_sphere, make_torus
from sim.scenes import make_scene


def boundary_edges(mesh: TriangleMesh) -> int:
    t = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)  # merges the duplicated corners of flat parts
    edges = np.sort(t.edges, axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return int((counts == 1).sum())


def outward_fraction(mesh: TriangleMesh) -> float:
    centres = mesh.triangles.mean(axis=1)
    return float(np.mean(np.sum(mesh.face_normals * (centres - mesh.vertices.mean(axis=0)), axis=1) > 0))


def test_sphere_and_torus_are_closed_textured_and_outward() -> None:
    for scene in (make_sphere(0.1), make_torus()):
        mesh = scene.surfaces[0].mesh
        assert boundary_edges(mesh) == 0
        assert mesh.vertex_colors is not None and mesh.vertex_colors.std(axis=0).min() > 0.02  # a pattern to track
    assert outward_fraction(make_sphere(0.1).surfaces[0].mesh) == 1.0
    torus = trimesh.Trimesh(make_torus().surfaces[0].mesh.vertices, make_torus().surfaces[0].mesh.faces)
    assert torus.is_watertight and torus.volume > 0  # positive volume = outward winding
    assert np.linalg.norm(make_sphere(0.1).surfaces[0].mesh.vertices, axis=1) == pytest.approx(0.1)


def test_chair_is_open_underneath() -> None:
    mesh = make_chair().surfaces[0].mesh
    assert boundary_edges(mesh) > 0  # the open bottoms
    lowest = mesh.vertices[:, 2].min()
    bottom_faces = np.all(np.abs(mesh.triangles[:, :, 2] - lowest) < 1e-9, axis=1)
    assert not bottom_faces.any()  # nothing closes the legs at the floor


def test_board_scene_carries_its_spec_and_pose() -> None:
    spec = BoardSpec(squares_x=5, squares_y=4, square_m=0.04, marker_m=0.03)
    scene = make_board_scene(spec)
    assert scene.metadata["board"]["squares_x"] == 5
    T = np.array(scene.metadata["T_table_board"])
    corners_table = spec.chessboard_corners() @ T[:3, :3].T + T[:3, 3]
    assert np.abs(corners_table[:, 1]).max() < 1e-12  # the board stands in the plane y = 0, facing the array
    assert np.ptp(corners_table[:, 0]) == pytest.approx(3 * 0.04)
    texture = board_texture(spec)
    assert texture.min() == pytest.approx(0.04) and texture.max() == pytest.approx(0.9)
    inverted = board_texture(BoardSpec(squares_x=5, squares_y=4, square_m=0.04, marker_m=0.03, inverted=True))
    np.testing.assert_allclose(inverted + texture, 0.94, atol=1e-6)  # white-on-black: every texel swapped


def test_mesh_files_keep_colours_and_reject_wrong_units(tmp_path: Path) -> None:
    box = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    box.visual.vertex_colors = np.tile([255, 0, 0, 255], (len(box.vertices), 1))
    path = tmp_path / "red-box.ply"
    box.export(path)
    scene = load_mesh_scene(path)
    assert scene.name == "red-box"
    np.testing.assert_allclose(scene.surfaces[0].mesh.vertex_colors[0], [0, 0, 1.0])  # RGB red = BGR (0, 0, 1)
    big = trimesh.creation.box(extents=(100.0, 100.0, 100.0))
    big.export(tmp_path / "millimetres.stl")
    with pytest.raises(ConfigError, match="metres"):
        load_mesh_scene(tmp_path / "millimetres.stl")
    with pytest.raises(ConfigError, match="no such mesh file"):
        make_scene(str(tmp_path / "missing.obj"))
    (tmp_path / "garbage.obj").write_text("this is not a mesh\n")
    with pytest.raises(ConfigError, match=r"garbage\.obj"):
        make_scene(str(tmp_path / "garbage.obj"))


def test_scene_names() -> None:
    with pytest.raises(ConfigError, match="unknown scene"):
        make_scene("teapot")
    with pytest.raises(ConfigError, match="subject"):
        make_scene("person", None)
    assert make_scene("person", 12).name == "person-0012"


def test_a_textured_obj_keeps_its_texture_the_right_way_up(tmp_path: Path) -> None:
    """An OBJ with a texture (map_Kd) renders with it: a 0.2 m square facing the array whose image is red in its
    top half and blue in its bottom half is photographed red above the centre and blue below (OBJ's v runs up the
    image, the renderer's down)."""
    import cv2

    from sim.offrig import render_photo
    from tests.conftest import small_config

    image = np.zeros((64, 64, 3), np.uint8)
    image[:32] = (0, 0, 255)  # BGR red on top
    image[32:] = (255, 0, 0)  # blue below
    cv2.imwrite(str(tmp_path / "halves.png"), image)
    (tmp_path / "square.mtl").write_text("newmtl halves\nKd 1 1 1\nmap_Kd halves.png\n")
    corners = "v -0.1 0 -0.1\nv 0.1 0 -0.1\nv 0.1 0 0.1\nv -0.1 0 0.1\n"
    uv = "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
    faces = "f 1/1 2/2 3/3\nf 1/1 3/3 4/4\nf 3/3 2/2 1/1\nf 4/4 3/3 1/1\n"  # both sides
    (tmp_path / "square.obj").write_text(f"mtllib square.mtl\n{corners}{uv}usemtl halves\n{faces}")
    scene = load_mesh_scene(tmp_path / "square.obj")
    surface = scene.surfaces[0]
    assert surface.material.texture is not None and surface.mesh.uv is not None
    photo = render_photo(small_config(width=160, height=120), scene, "r0c0", noise=False)
    rows, cols = np.nonzero(photo.mask)
    top = photo.image[rows.min() + 3 : (rows.min() + rows.max()) // 2 - 3, cols.min() + 3 : cols.max() - 3]
    bottom = photo.image[(rows.min() + rows.max()) // 2 + 3 : rows.max() - 3, cols.min() + 3 : cols.max() - 3]
    assert top.size and bottom.size
    assert (top[..., 2].astype(int) - top[..., 0] > 40).all(), "the top half is not red"
    assert (bottom[..., 0].astype(int) - bottom[..., 2] > 40).all(), "the bottom half is not blue"


def test_a_tiled_texture_is_refused_by_name(tmp_path: Path) -> None:
    import cv2

    cv2.imwrite(str(tmp_path / "tile.png"), np.full((8, 8, 3), 128, np.uint8))
    (tmp_path / "tiled.mtl").write_text("newmtl tile\nmap_Kd tile.png\n")
    (tmp_path / "tiled.obj").write_text(
        "mtllib tiled.mtl\nv 0 0 0\nv 0.1 0 0\nv 0 0 0.1\nvt 0 0\nvt 3 0\nvt 0 3\nusemtl tile\nf 1/1 2/2 3/3\n"
    )
    with pytest.raises(ConfigError, match=r"tiled\.obj.*outside \[0, 1\]"):
        load_mesh_scene(tmp_path / "tiled.obj")
