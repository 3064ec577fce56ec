"""The ground-truth PLY writer, read back by an independent reader (trimesh)."""

from __future__ import annotations

import io

import numpy as np
import trimesh

from capture.ground_truth import mesh_to_ply


def test_ply_round_trips_through_trimesh() -> None:
    rng = np.random.default_rng(0)
    vertices = rng.normal(size=(50, 3))
    faces = rng.integers(0, 50, size=(80, 3))
    colors_bgr = rng.uniform(size=(50, 3))
    mesh = trimesh.load(io.BytesIO(mesh_to_ply(vertices, faces, colors_bgr)), file_type="ply", process=False)
    np.testing.assert_allclose(mesh.vertices, vertices, atol=1e-6)  # stored as float32
    np.testing.assert_array_equal(mesh.faces, faces)
    rgb = np.clip(colors_bgr[:, ::-1] * 255 + 0.5, 0, 255).astype(np.uint8)
    np.testing.assert_array_equal(mesh.visual.vertex_colors[:, :3], rgb)
    plain = trimesh.load(io.BytesIO(mesh_to_ply(vertices, faces, None)), file_type="ply", process=False)
    assert len(plain.vertices) == 50 and len(plain.faces) == 80


def test_an_empty_scene_is_a_valid_ply_with_no_elements() -> None:
    """The empty rig (a background capture) has no surface: its scene.ply still parses, with nothing in it."""
    data = mesh_to_ply(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int32), None)
    assert b"element vertex 0\n" in data and b"element face 0\n" in data and data.endswith(b"end_header\n")
    loaded = trimesh.load(io.BytesIO(data), file_type="ply", process=False)
    assert len(getattr(loaded, "vertices", [])) == 0 and len(getattr(loaded, "faces", [])) == 0
