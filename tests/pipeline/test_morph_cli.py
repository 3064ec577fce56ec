"""`rig morph` and `rig lumigraph` end to end on the sim rig: sweeps captured through `rig capture`, a sphere morphed
into a torus (genus 0 -> 1), every stage a complete lumigraph, the ends matching the true meshes."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from pipeline.lumigraph import load
from pipeline.mesh_metrics import chamfer, topology
from pipeline.morph_video import camera_path, orbit_keys
from rig.geometry.camera import CameraModel
from rig.geometry.mesh import TriangleMesh
from rig.geometry.transforms import Transform, look_at
from tests.rig_command import last_json, run_rig

RIG = """
[rig]
name = "morph-cli"
rows = 3
cols = 2
[cameras]
width = 200
height = 150
[sim]
column_spacing_m = 0.1
row_spacing_m = 0.36
"""


def rig(*args: str, cwd: Path, ok: bool = True) -> tuple[int, dict, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("RIG_")}
    env["RIG_DAEMON"] = "off"  # run in this process tree, never through a daemon someone left running
    process = run_rig(*args, "--json", cwd=cwd, env=env, check=ok, timeout=600)
    return process.returncode, last_json(process), process.stderr


def true_mesh(capture_dir: Path) -> TriangleMesh:
    import trimesh

    scene = json.loads((capture_dir / "ground_truth" / "scene.json").read_text())
    loaded = trimesh.load(capture_dir / "ground_truth" / "scene.ply", force="mesh", process=False)
    T_table_scene = Transform.from_matrix(np.array(next(iter(scene["framesets"].values()))["T_table_scene"]))
    return TriangleMesh(T_table_scene.apply(np.asarray(loaded.vertices)), np.asarray(loaded.faces))


def morph_sphere_into_torus(root: Path, captures: dict, out: str, *options: str) -> dict:
    """`rig morph` of the sphere capture into the torus capture with automatic pairs on 2 workers: its JSON."""
    command = ["morph", str(captures["sphere"]), str(captures["torus"]), "--correspondences", "auto"]
    _, result, _ = rig(*command, *options, "--workers", "2", "--out", out, cwd=root)
    return result


@pytest.fixture(scope="module")
def morphed(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("morph")
    (root / "rig.toml").write_text(RIG)
    captures = {}
    for scene in ("sphere", "torus"):
        _, result, _ = rig(
            "capture",
            "--rig",
            "rig.toml",
            "--data",
            "data",
            "--sim-scene",
            scene,
            "--subject",
            "1",
            "--sweep",
            "0:360:60",
            cwd=root,
        )
        captures[scene] = root / result["capture_dir"]
    result = morph_sphere_into_torus(
        root, captures, "morph", "--stages", "3", "--geometry", "views", "--poisson-depth", "7"
    )
    return {"root": root, "captures": captures, "result": result}


def test_every_stage_is_a_complete_lumigraph(morphed) -> None:
    root, result = morphed["root"], morphed["result"]
    assert result["stages"] == 3 and result["views"] == 36 and result["pairs"] >= 30
    document = json.loads((root / "morph" / "morph.json").read_text())
    assert document["alphas"] == [0.0, 0.5, 1.0]
    for stage in document["stages"]:
        lumigraph = load(root / "morph" / stage["dir"])
        assert len(lumigraph) == 36 and lumigraph.depths is not None
        assert len(lumigraph.proxy.faces) > 1000
        # the morphed views show the object: a fair share of every view has depth
        assert np.mean([np.mean(d > 0) for d in lumigraph.depths]) > 0.05
    assert (root / "morph" / "correspondences.json").is_file()


def test_the_ends_reproduce_the_targets_and_the_hole_opens(morphed) -> None:
    root, captures = morphed["root"], morphed["captures"]
    first, last = load(root / "morph" / "stages" / "00"), load(root / "morph" / "stages" / "02")
    # the bound: Chamfer distance within 1 % of the true bounding-box diagonal
    assert chamfer(first.proxy, true_mesh(captures["sphere"]))["relative"] <= 0.01
    assert chamfer(last.proxy, true_mesh(captures["torus"]))["relative"] <= 0.01
    end = topology(last.proxy)
    assert end["watertight"] and end["genus"] == 1
    start = topology(first.proxy)
    assert start["watertight"] and start["genus"] == 0, start


def test_lumigraph_render_holds_out_a_view_and_beats_equal_weights(morphed) -> None:
    root = morphed["root"]
    stage = root / "morph" / "stages" / "02"
    view = load(stage).names[7]
    _, result, _ = rig("lumigraph", "render", str(stage), "--view", view, "--hold-out", "--out", "held.png", cwd=root)
    assert (root / "held.png").is_file() and result["covered"] > 0.05
    assert result["held_out_psnr_db"] > result["equal_blend_psnr_db"]


def test_bad_inputs_are_named(morphed, tmp_path: Path) -> None:
    root, captures = morphed["root"], morphed["captures"]
    spec = tmp_path / "pairs.json"
    spec.write_text('{"version": 1, "pairs": [[1, 2]]}')
    code, result, _ = rig(
        "morph",
        str(captures["sphere"]),
        str(captures["torus"]),
        "--correspondences",
        str(spec),
        "--stages",
        "3",
        "--out",
        str(tmp_path / "m"),
        cwd=root,
        ok=False,
    )
    assert code == 1 and str(spec) in result["error"]
    code, result, _ = rig(
        "morph",
        str(captures["sphere"]),
        str(captures["torus"]),
        "--correspondences",
        "auto",
        "--stages",
        "3",
        "--out",
        "morph",
        cwd=root,
        ok=False,
    )
    assert code == 1 and "not empty" in result["error"]
    code, result, _ = rig(
        "morph",
        str(captures["sphere"]),
        str(captures["torus"]),
        "--correspondences",
        "auto",
        "--stages",
        "1",
        "--out",
        str(tmp_path / "m1"),
        cwd=root,
        ok=False,
    )
    assert code == 1 and "at least 2 stages" in result["error"]


def test_camera_path_moves_through_the_keys() -> None:
    K = np.array([[200.0, 0, 100], [0, 200.0, 75], [0, 0, 1]])
    keys = []
    for angle in np.radians([0, 90, 180, 270]):
        eye = np.array([np.cos(angle), np.sin(angle), 0.0])
        keys.append(CameraModel((200, 150), K, T_cam_rig=look_at(eye, np.zeros(3), np.array([0, 0, 1.0]))))
    order = orbit_keys(keys, np.zeros(3))
    assert sorted(order) == [0, 1, 2, 3]
    path = camera_path([keys[i] for i in order], 8)
    assert len(path) == 8
    assert np.allclose(path[0].center_rig, keys[order[0]].center_rig)
    # half-way between two keys the centre is the chord's midpoint and the camera still looks at the origin
    middle = path[1]
    expected = 0.5 * (keys[order[0]].center_rig + keys[order[1]].center_rig)
    assert np.allclose(middle.center_rig, expected, atol=1e-9)
    pixel, _ = middle.project(np.zeros((1, 3)))
    assert np.allclose(pixel, [[100, 75]], atol=1e-6)


@pytest.fixture(scope="module")
def morphed_volume(morphed) -> dict:
    root, captures = morphed["root"], morphed["captures"]
    result = morph_sphere_into_torus(root, captures, "morph-volume", "--stages", "5", "--volume-cells", "96")
    return {"root": root, "result": result, "document": json.loads((root / "morph-volume" / "morph.json").read_text())}


def test_a_volume_morph_opens_the_hole_once(morphed_volume, morphed) -> None:
    """`rig morph` (its default `--geometry volume`): every stage's mesh is one closed, coloured surface from the
    blend of the two proxies' signed distances; the sim sphere (radius 0.1) and torus (0.09, 0.035) blend open at
    α* = 0.1 / 0.155 = 0.645, so stages α = 0, 0.25, 0.5 are genus 0 and α = 0.75, 1 genus 1; the ends are the
    proxies re-meshed."""
    root, document = morphed_volume["root"], morphed_volume["document"]
    assert document["settings"]["geometry"] == "volume" and document["settings"]["volume_cells"] == 96
    assert document["volume"]["source"] == document["volume"]["target"] == "closed"
    assert max(document["volume"]["grid_shape"]) >= 96
    genus = []
    for stage in document["stages"]:
        assert stage["geometry"] == "volume"
        mesh = load(root / "morph-volume" / stage["dir"]).proxy
        shape = topology(mesh)
        assert shape["watertight"] and shape["components"] == 1, shape
        assert shape["genus"] == stage["genus"]
        import trimesh

        colours = trimesh.load(root / "morph-volume" / stage["dir"] / "mesh.ply", process=False).visual.vertex_colors
        assert len(colours) == len(mesh.vertices) and np.ptp(colours[:, :3]) > 25  # from the morphed views
        genus.append(shape["genus"])
    assert genus == [0, 0, 0, 1, 1]
    captures = morphed["captures"]
    first = load(root / "morph-volume" / "stages" / "00").proxy
    last = load(root / "morph-volume" / "stages" / "04").proxy
    assert chamfer(first, true_mesh(captures["sphere"]))["relative"] <= 0.01
    assert chamfer(last, true_mesh(captures["torus"]))["relative"] <= 0.01
