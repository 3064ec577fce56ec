"""Chamfer distance and topology on meshes whose answers are known analytically."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.mesh_metrics import chamfer, face_components, is_closed, sample_surface, topology, unique_edges
from rig.geometry.mesh import TriangleMesh
from sim.objects import make_chair, make_sphere, make_torus


def _mesh(scene) -> TriangleMesh:
    return scene.surfaces[0].mesh


def test_samples_lie_on_the_sphere() -> None:
    points = sample_surface(_mesh(make_sphere(0.1)), 5000)
    radii = np.linalg.norm(points, axis=1)
    assert radii.max() <= 0.1 + 1e-9
    # the uv sphere's flat facets lie inside the sphere by at most r (1 - cos(pi / 96)) ~ 5.4e-5 m
    assert radii.min() > 0.1 - 6e-5
    # area-uniform: the mean height is 0 and the share above z = 0.05 is (1 - 0.5) / 2 = 25 % (Archimedes)
    assert abs(points[:, 2].mean()) < 0.003
    assert abs(np.mean(points[:, 2] > 0.05) - 0.25) < 0.02


def test_chamfer_of_concentric_spheres_is_their_gap() -> None:
    small, large = _mesh(make_sphere(0.1)), _mesh(make_sphere(0.11))
    result = chamfer(small, large, count=20000)
    assert result["mean"] == pytest.approx(0.01, abs=2e-4)
    assert result["relative"] == pytest.approx(0.01 / (2 * 0.11 * np.sqrt(3)), rel=0.03)
    same = chamfer(small, small, count=20000)
    # two independent samplings of one surface: the mean nearest-neighbour gap of 20k points on 0.126 m^2
    assert same["mean"] < 2e-3


def test_topology_of_sphere_torus_and_open_chair() -> None:
    sphere, torus, chair = topology(_mesh(make_sphere())), topology(_mesh(make_torus())), topology(_mesh(make_chair()))
    assert torus["watertight"] and torus["euler"] == 0 and torus["genus"] == 1 and torus["components"] == 1
    assert not chair["watertight"] and chair["genus"] is None
    assert sphere["watertight"] and sphere["euler"] == 2 and sphere["genus"] == 0


def test_edges_closedness_and_components_of_two_tetrahedra() -> None:
    """A closed tetrahedron and, beside it, one with a face missing (vertices 4..7), plus an unused vertex 8."""
    tetrahedron = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    faces = np.concatenate([tetrahedron, tetrahedron[:3] + 4])
    edges, counts = unique_edges(faces)
    assert edges.tolist() == [
        [0, 1],
        [0, 2],
        [0, 3],
        [1, 2],
        [1, 3],
        [2, 3],
        [4, 5],
        [4, 6],
        [4, 7],
        [5, 6],
        [5, 7],
        [6, 7],
    ]
    assert counts.tolist() == [2] * 6 + [2, 1, 1, 2, 2, 1]  # the missing face 4-7-6 leaves 4-6, 4-7, 6-7 open
    assert is_closed(tetrahedron) and not is_closed(faces) and not is_closed(np.zeros((0, 3), int))
    labels = face_components(faces, 9)
    assert len(set(labels[:4].tolist())) == 1 and len(set(labels[4:].tolist())) == 1 and labels[0] != labels[4]
    shape = topology(TriangleMesh(np.zeros((9, 3)), faces))
    assert shape["components"] == 2 and shape["edges"] == 12 and not shape["watertight"] and shape["genus"] is None
