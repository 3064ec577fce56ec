"""The second family of faces (`sim.faces_b`, scene `person-b`): closed valid meshes, deterministic per subject, and
unlike sim.heads where docs/sim.md says so (no shared template, other proportions, texture mapped)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from rig.errors import ConfigError
from sim.faces_b import NECK_CUT_Z, SCENE_NAME, face_b_parameters, make_face_b
from sim.heads import make_head, skin_landmarks
from sim.scenes import make_scene

SUBJECTS = range(1, 7)


@pytest.fixture(scope="module")
def family_b() -> dict:
    return {n: make_face_b(n) for n in SUBJECTS}


@pytest.fixture(scope="module")
def family_a() -> dict:
    return {n: make_head(n) for n in SUBJECTS}


def surface(scene, name: str):
    return next(s for s in scene.surfaces if s.name == name)


def welded(mesh) -> trimesh.Trimesh:
    """The mesh with the texture seam's copied vertices merged back (they sit exactly where their originals do)."""
    vertices, inverse = np.unique(np.round(mesh.vertices, 9), axis=0, return_inverse=True)
    return trimesh.Trimesh(vertices, inverse.reshape(-1)[mesh.faces], process=False)


def breadth_length(skin) -> tuple[float, float]:
    """Head breadth and length (metres) of the skin between 3.5 and 7 cm above the eyes (above the ears)."""
    v = skin.vertices[(skin.vertices[:, 2] > 0.035) & (skin.vertices[:, 2] < 0.07)]
    return float(np.ptp(v[:, 0])), float(np.ptp(v[:, 1]))


def test_every_surface_is_closed_outward_and_whole(family_b: dict) -> None:
    for subject, scene in family_b.items():
        for s in scene.surfaces:
            mesh = welded(s.mesh)
            assert mesh.is_watertight and mesh.is_winding_consistent, (subject, s.name)
            assert mesh.volume > 0, (subject, s.name)  # outward normals (counter-clockwise seen from outside)
            assert len(mesh.split(only_watertight=False)) == 1, (subject, s.name)
            assert (np.linalg.norm(np.cross(*(mesh.triangles[:, 1:] - mesh.triangles[:, :1]).transpose(1, 0, 2)),
                                   axis=1) > 0).all(), (subject, s.name)  # fmt: skip
            expected_genus = 1 if s.name.startswith("earring") else 0  # a ring; everything else a sphere
            assert mesh.euler_number == 2 - 2 * expected_genus, (subject, s.name, mesh.euler_number)
        skin = surface(scene, "skin").mesh
        assert skin.vertices[:, 2].min() >= NECK_CUT_Z - 1e-3
        assert 0.3 < skin.vertices[:, 2].max() - skin.vertices[:, 2].min() < 0.45  # crown to the neck's cut


def test_same_subject_same_arrays_and_neighbours_differ(family_b: dict) -> None:
    assert face_b_parameters(4) == face_b_parameters(4)
    first, again = make_face_b.__wrapped__(4), family_b[4]
    assert first.name == again.name == f"{SCENE_NAME}-0004"
    for a, b in zip(first.surfaces, again.surfaces, strict=True):
        np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
        np.testing.assert_array_equal(a.mesh.faces, b.mesh.faces)
        if a.material.texture is not None:
            np.testing.assert_array_equal(a.material.texture, b.material.texture)
    assert make_face_b(4) is make_face_b(4)
    assert face_b_parameters(4) != face_b_parameters(5)
    skins = [surface(family_b[n], "skin") for n in (4, 5)]
    assert not np.array_equal(skins[0].material.texture, skins[1].material.texture)


def test_no_shared_template(family_a: dict, family_b: dict) -> None:
    """sim.heads' skins all have one vertex count and one face list; family B's differ per subject and from it."""
    a_counts = {len(surface(s, "skin").mesh.vertices) for s in family_a.values()}
    b_counts = [len(surface(s, "skin").mesh.vertices) for s in family_b.values()]
    assert len(a_counts) == 1
    assert len(set(b_counts)) == len(b_counts) and not a_counts & set(b_counts)
    # Marching cubes: irregular valences (a latitude-longitude grid's are 6 but at the poles).
    valence = np.bincount(surface(family_b[1], "skin").mesh.faces.ravel())
    assert np.std(valence) > 0.5 and np.mean(valence == 6) < 0.6


def test_other_proportions(family_a: dict, family_b: dict) -> None:
    """Measured on the meshes: family B's heads are rounder (cephalic index), their eyes spaced otherwise and their
    ears part of the skin (sim.heads: separate surfaces)."""
    index_a = [np.divide(*breadth_length(surface(s, "skin").mesh)) for s in family_a.values()]
    index_b = [np.divide(*breadth_length(surface(s, "skin").mesh)) for s in family_b.values()]
    assert min(index_b) > np.mean(index_a) and np.mean(index_b) - np.mean(index_a) > 0.05, (index_a, index_b)
    landmarks = skin_landmarks()
    spacing_a = [np.ptp(surface(s, "skin").mesh.vertices[[landmarks["right_eye"], landmarks["left_eye"]], 0])
                 for s in family_a.values()]  # fmt: skip
    spacing_b = [np.ptp(np.array([s.metadata["landmarks"][k] for k in ("right_eye", "left_eye")])[:, 0])
                 for s in family_b.values()]  # fmt: skip
    assert min(spacing_b) > max(spacing_a)  # measured on subjects 1-20: A 49-55 mm, B 58-71 mm (docs/sim.md)
    for scene in family_a.values():
        assert {"ear-left", "ear-right"} <= {s.name for s in scene.surfaces}
    for scene in family_b.values():
        assert not any(s.name.startswith("ear-") for s in scene.surfaces)
        skin = surface(scene, "skin").mesh.vertices
        for side in ("left_ear", "right_ear"):  # the ear is skin: skin vertices reach out there
            ear = np.asarray(scene.metadata["landmarks"][side])
            assert np.linalg.norm(skin - ear, axis=1).min() < 0.01


def test_texture_mapped_skin_and_landmarks_on_it(family_b: dict) -> None:
    for scene in family_b.values():
        skin = surface(scene, "skin")
        assert skin.mesh.vertex_colors is None and skin.material.texture is not None
        assert skin.material.texture.shape == (768, 1024, 3) and skin.material.texture.dtype == np.float32
        assert skin.mesh.uv.min() >= 0.0 and skin.mesh.uv.max() <= 1.0
        # Seam faces were split: no face spans more than a tenth of the texture's width, but at the cylindrical
        # map's poles (the crown and the neck's cap, where the z axis leaves the skin: every azimuth meets there).
        u = skin.mesh.uv[skin.mesh.faces, 0]
        axis_distance = np.hypot(*skin.mesh.vertices[skin.mesh.faces][..., :2].transpose(2, 0, 1)).min(axis=1)
        assert (u.max(axis=1) - u.min(axis=1))[axis_distance > 0.01].max() < 0.1
        vertices = skin.mesh.vertices
        for name in ("nose_tip", "mouth", "chin", "nasion"):
            point = np.asarray(scene.metadata["landmarks"][name])
            assert np.linalg.norm(vertices - point, axis=1).min() < 0.004, (scene.name, name)


def test_reachable_by_scene_name() -> None:
    assert make_scene("person-b", 3) is make_face_b(3)
    with pytest.raises(ConfigError, match="person-b scene needs a subject number"):
        make_scene("person-b")
    with pytest.raises(ConfigError, match=r"person-c.*person-b"):
        make_scene("person-c", 3)


@pytest.mark.parametrize("bad", [0, -3, 2.5, "12", True, None])
def test_invalid_subject_ids_are_refused(bad: object) -> None:
    with pytest.raises(ValueError, match="subject"):
        face_b_parameters(bad)  # type: ignore[arg-type]
