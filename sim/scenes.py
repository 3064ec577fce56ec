"""Scenes by name: `person` (synthetic subject N), `person-b` (subject N of the second family of faces,
`sim.faces_b`), `sphere`, `torus`, `chair`, `board`, `empty` (nothing on the turntable: a background plate), or a
mesh file path."""

from __future__ import annotations

from pathlib import Path

from rig.errors import ConfigError
from sim.scene import Scene

SCENE_NAMES = ("person", "person-b", "sphere", "torus", "chair", "board", "empty")
PERSON_SCENES = ("person", "person-b")  # the scenes that need a subject number
EMPTY_DESCRIPTION = "nothing on the turntable: the backdrop only (a background plate)"


def make_scene(name: str = "person", subject: int | None = None) -> Scene:
    """The scene `name` (a mesh file when it is a path); `person` and `person-b` need the subject number (N >= 1)."""
    if name in PERSON_SCENES:
        if subject is None:
            raise ConfigError(f"the {name} scene needs a subject number (--subject N, N >= 1)")
        if name == "person-b":
            from sim.faces_b import make_face_b

            return make_face_b(subject)
        from sim.heads import make_head

        return make_head(subject)
    if name == "sphere":
        from sim.objects import make_sphere

        return make_sphere()
    if name == "torus":
        from sim.objects import make_torus

        return make_torus()
    if name == "chair":
        from sim.objects import make_chair

        return make_chair()
    if name == "empty":
        return empty_scene()
    if name == "board":
        from sim.board import make_board_scene

        return make_board_scene()
    if Path(name).suffix:
        from sim.objects import load_mesh_scene

        return load_mesh_scene(name)
    raise ConfigError(f"--sim-scene {name!r}: unknown scene; choose one of {', '.join(SCENE_NAMES)} or a mesh file")


def empty_scene() -> Scene:
    """The empty rig: no surface at all, so every camera sees the backdrop (ground-truth masks all false)."""
    return Scene("empty", (), EMPTY_DESCRIPTION)
