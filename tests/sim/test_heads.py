"""Synthetic people: deterministic, distinct, human-sized, one shared skin topology, outward and unfolded."""

from __future__ import annotations

import numpy as np
import pytest

from sim.heads import NECK_CUT_Z, head_parameters, make_head, skin_landmarks
from sim.scene import Scene

SUBJECTS = range(1, 51)


@pytest.fixture(scope="module")
def people() -> dict[int, Scene]:
    return {subject: make_head(subject) for subject in SUBJECTS}


def surface(scene: Scene, name: str):
    return next(s for s in scene.surfaces if s.name == name)


def skin_of(scene: Scene) -> np.ndarray:
    return surface(scene, "skin").mesh.vertices


@pytest.mark.parametrize("bad", [0, -3, 2.5, "12", True, None])
def test_invalid_subject_ids_are_refused(bad: object) -> None:
    with pytest.raises(ValueError, match="subject"):
        head_parameters(bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="subject"):
        make_head(bad)  # type: ignore[arg-type]


def test_same_subject_gives_identical_arrays() -> None:
    assert head_parameters(7) == head_parameters(7)
    first, second = make_head.__wrapped__(7), make_head.__wrapped__(7)
    assert first.name == second.name == "person-0007"
    assert [s.name for s in first.surfaces] == [s.name for s in second.surfaces]
    for a, b in zip(first.surfaces, second.surfaces, strict=True):
        np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
        np.testing.assert_array_equal(a.mesh.faces, b.mesh.faces)
        np.testing.assert_array_equal(a.mesh.vertex_colors, b.mesh.vertex_colors)
    assert make_head(7) is make_head(7)  # cached


def test_neighbouring_subjects_differ_in_shape_and_colour(people: dict[int, Scene]) -> None:
    assert head_parameters(12) != head_parameters(13)
    a, b = surface(people[12], "skin").mesh, surface(people[13], "skin").mesh
    assert np.linalg.norm(a.vertices - b.vertices, axis=1).max() > 0.004
    assert np.abs(a.vertex_colors - b.vertex_colors).mean() > 0.01


def test_heads_have_human_proportions(people: dict[int, Scene]) -> None:
    for subject, scene in people.items():
        skin = skin_of(scene)
        width = np.ptp(skin[skin[:, 2] > -0.05, 0])  # ears are separate surfaces
        cranium = skin[skin[:, 2] > 0.01]  # above the eyes: glabella to the back of the head, no nose
        length = np.ptp(cranium[:, 1])
        face = skin[(skin[:, 1] < -0.06) & (np.abs(skin[:, 0]) < 0.03)]
        height = skin[:, 2].max() - face[:, 2].min()  # crown to chin
        assert 0.14 <= width <= 0.16, (subject, width)
        assert 0.18 <= length <= 0.21, (subject, length)
        assert 0.21 <= height <= 0.24, (subject, height)
        assert np.abs(skin[:, :2].mean(axis=0)).max() < 0.03  # the head's centre is near the origin
        assert skin[:, 2].min() == pytest.approx(NECK_CUT_Z, abs=2e-3)


def test_all_skins_share_the_template_topology(people: dict[int, Scene]) -> None:
    reference = surface(people[1], "skin").mesh
    assert 40_000 <= len(reference.faces) <= 80_000
    for scene in people.values():
        mesh = surface(scene, "skin").mesh
        assert mesh.vertices.shape == reference.vertices.shape
        np.testing.assert_array_equal(mesh.faces, reference.faces)
        assert mesh.vertex_colors is not None and mesh.vertex_colors.dtype == np.float32
        assert mesh.vertex_colors.min() >= 0.0 and mesh.vertex_colors.max() <= 1.0


def test_skin_is_outward_and_unfolded(people: dict[int, Scene]) -> None:
    for subject, scene in people.items():
        mesh = surface(scene, "skin").mesh
        tri = mesh.triangles
        # Every face, seen from the head's centre, winds the same way: a star-shaped surface without folds.
        volumes = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))
        assert (volumes > 0).all(), subject
        if subject % 5:
            continue
        outward = np.einsum("ij,ij->i", mesh.vertex_normals, mesh.vertices - mesh.vertices.mean(axis=0))
        assert outward.mean() > 0 and (outward > 0).mean() > 0.95, subject


def test_closed_parts_wind_outwards(people: dict[int, Scene]) -> None:
    for scene in list(people.values())[:10]:
        for part in scene.surfaces:
            if part.name.startswith(("eye", "ear", "glasses-frame")):
                tri = part.mesh.triangles
                centre = part.mesh.vertices.mean(axis=0)
                volume = np.einsum("ij,ij->i", tri[:, 0] - centre, np.cross(tri[:, 1] - centre, tri[:, 2] - centre))
                assert volume.sum() > 0, (scene.name, part.name)


def test_faces_look_towards_minus_y(people: dict[int, Scene]) -> None:
    tip = skin_landmarks()["nose_tip"]
    for subject, scene in people.items():
        skin = skin_of(scene)
        face = skin[(skin[:, 2] > -0.13) & (skin[:, 2] < 0.06) & (skin[:, 1] < 0)]
        foremost = face[np.argmin(face[:, 1])]
        assert abs(foremost[0]) < 0.01 and -0.06 < foremost[2] < -0.015, (subject, foremost)
        assert np.linalg.norm(skin[tip] - foremost) < 0.004, subject  # the landmark is the tip on everyone
        eyes = [surface(scene, f"eye-{side}").mesh.vertices.mean(axis=0) for side in ("right", "left")]
        assert eyes[0][0] < 0 < eyes[1][0] and abs(eyes[0][2]) < 0.02
        assert 0.055 <= eyes[1][0] - eyes[0][0] <= 0.072, subject  # interpupillary distance


def test_about_a_third_wear_glasses_with_see_through_lenses(people: dict[int, Scene]) -> None:
    wearing = [s for s in people.values() if any(p.name == "glasses-frame" for p in s.surfaces)]
    assert 0.15 <= len(wearing) / len(people) <= 0.50
    for scene in wearing:
        lenses = [p for p in scene.surfaces if p.name.startswith("lens-")]
        assert len(lenses) == 2
        for lens in lenses:
            assert lens.material.opacity < 0.5 and lens.material.specular >= 0.8
            assert lens.mesh.face_normals[:, 1].mean() < -0.9  # facing the array
        eye_front = min(surface(scene, f"eye-{side}").mesh.vertices[:, 1].min() for side in ("right", "left"))
        lens_centres = np.array([lens.mesh.vertices[0] for lens in lenses])
        assert np.all(eye_front - lens_centres[:, 1] > 0.01)
        assert surface(scene, "glasses-frame").material.specular >= 0.4


def test_glasses_stay_outside_the_head(people: dict[int, Scene]) -> None:
    embree = pytest.importorskip("embreex.rtcore_scene")
    from embreex.mesh_construction import TriangleMesh as EmbreeMesh

    wearing = [s for s in people.values() if any(p.name == "glasses-frame" for p in s.surfaces)][:4]
    for scene in wearing:
        caster = embree.EmbreeScene()
        EmbreeMesh(caster, surface(scene, "skin").mesh.triangles.astype(np.float32))
        points = np.concatenate([p.mesh.vertices for p in scene.surfaces if p.name.startswith(("glasses", "lens"))])
        distance = np.linalg.norm(points, axis=1)
        directions = (points / distance[:, None]).astype(np.float32)
        hits = caster.run(np.zeros_like(directions), directions, output=1)
        # The skin is star-shaped about the origin: a point is outside where the ray meets the skin before it.
        assert (hits["primID"] >= 0).all() and (hits["tfar"] < distance).all(), scene.name


def test_appearance_varies_over_the_population(people: dict[int, Scene]) -> None:
    parameters = [head_parameters(s) for s in SUBJECTS]
    luminance = [np.mean(p.skin_bgr) for p in parameters]
    assert min(luminance) < 0.35 and max(luminance) > 0.65  # dark to pale skin
    assert {p.hair_style for p in parameters} >= {"bald", "short", "long"}
    assert len({p.hair_bgr for p in parameters}) > 10
    assert any(p.beard != "none" for p in parameters)
    with_hair = [s for s in people.values() if any(p.name == "hair" for p in s.surfaces)]
    assert len(with_hair) > len(people) / 2


def test_triangle_budget(people: dict[int, Scene]) -> None:
    for scene in people.values():
        total = sum(len(s.mesh.faces) for s in scene.surfaces)
        assert 40_000 <= total <= 120_000, (scene.name, total)
