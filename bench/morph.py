"""Benchmark: 3D morphs of lumigraphs on the sim rig (issue 5). Prints one JSON object.

    python bench/morph.py [--out DIR] [--cases objects,subjects,speed] [--grid 3x4] [--size 320x240]
                          [--sweep 0:360:30] [--stages 15] [--poisson-depth 8] [--workers 2]
                          [--speed-views 110] [--speed-size 1170x1762] [--speed-stages 15]

Cases (each captured through the real `rig capture` on a small sim rig, lumigraphs built with the sim's true proxy,
morphed with `pipeline.morph.run_morph`, correspondences `auto`):
- objects: sphere -> torus (genus 0 -> 1) and sphere -> open-bottom chair (a target that is not watertight).
  Chamfer distance of the α = 0 and α = 1 meshes to the true meshes (relative to the true bounding-box diagonal;
  target ≤ 1 %), topology of every stage (Euler characteristic, genus, watertight), held-out-view PSNR of the ULR
  rendering of stages 0 and M−1 against true captures from cameras between the sweep's (the table turned by half a
  step).
- subjects: sim persons 20 and 22 (both bald, beardless, no glasses, so every surface has the same topology and the
  vertex-wise average of their meshes is the known intermediate shape), captured as mesh scenes (their combined meshes
  with vertex colours, so the intermediate is rendered the same way). Chamfer of the α = 0.5 mesh to the intermediate
  (target ≤ 2 %), and held-out PSNR at α = 0, 0.5, 1 of the ULR rendering against true captures, beside a plain
  cross-dissolve of the two end lumigraphs' renderings at the same camera; and the measure's ceiling
  (alpha_mid_perfect_morph): the intermediate's own lumigraph (its capture, its true proxy) against the dissolve of
  the two ends' own lumigraphs. PSNR is taken inside the held-out view's true silhouette (its true depth > 0).
- speed: a gnome-sized morph (the paper: 110 views, 1170×1762, ~390 pairs, 15 stages): the 2D morph per view-stage
  (colour + depth, before saving), saving, point clouds and screened Poisson per stage, the whole morph's wall time.
  Targets: ≤ 50 ms per view-stage, ≤ 15 min in all on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import machine, peak_rss_mb

RIG = """
[rig]
name = "bench-morph"
rows = {rows}
cols = {cols}
[cameras]
width = {width}
height = {height}
[sim]
column_spacing_m = {column_spacing}
row_spacing_m = {row_spacing}
horizontal_fov_deg = {fov}
"""


def write_rig(
    directory: Path, grid: tuple[int, int], size: tuple[int, int], fov: float = 28.0, rows_span_deg: float = 40.0
) -> Path:
    """A sim rig whose rows span `rows_span_deg` of elevation at the 1 m table distance, so the top of an object
    (the chair's seat) and, from below, its open bottom are seen; the built-in array spans only ±8.5°."""
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / "rig.toml"
    rows, cols = grid
    row_spacing = 2 * np.tan(np.radians(rows_span_deg / 2)) / max(rows - 1, 1)
    path.write_text(
        RIG.format(
            rows=rows, cols=cols, width=size[0], height=size[1], column_spacing=0.08, row_spacing=row_spacing, fov=fov
        )
    )
    return path


def capture(rig: Path, data: Path, scene: str, sweep: str) -> Path:
    """A sim sweep capture of `scene` (a name or a mesh file); returns its directory."""
    process = subprocess.run(
        [
            sys.executable,
            "-m",
            "rigctl",
            "capture",
            "--rig",
            str(rig),
            "--data",
            str(data),
            "--sim-scene",
            scene,
            "--subject",
            "1",
            "--sweep",
            sweep,
            "--json",
        ],
        capture_output=True,
        text=True,
    )
    if process.returncode != 0:
        raise RuntimeError(f"rig capture --sim-scene {scene} failed:\n{process.stderr}")
    return Path(json.loads(process.stdout.strip().splitlines()[-1])["capture_dir"])


def offset_sweep(sweep: str) -> str:
    start, stop, step = (float(v) for v in sweep.split(":"))
    return f"{start + step / 2:g}:{stop + step / 2:g}:{step:g}"


def true_mesh(capture_dir: Path):
    """The capture's true scene mesh in the table frame (the lumigraph's frame)."""
    import trimesh

    from rig.geometry.mesh import TriangleMesh
    from rig.geometry.transforms import Transform

    scene = json.loads((capture_dir / "ground_truth" / "scene.json").read_text())
    loaded = trimesh.load(capture_dir / "ground_truth" / "scene.ply", force="mesh", process=False)
    first = next(iter(scene["framesets"].values()))
    T_table_scene = Transform.from_matrix(np.array(first["T_table_scene"]))
    return TriangleMesh(T_table_scene.apply(np.asarray(loaded.vertices)), np.asarray(loaded.faces))


def stage_figures(document: dict) -> dict:
    """Per-stage lists from morph.json: points into Poisson, Poisson time, raw points, pixel stride, point-cloud,
    reconstruction and read times, genus and watertightness."""
    fields = {
        "points": "points",
        "poisson_s": "poisson_s",
        "points_raw": "points_raw",
        "pixel_stride": "pixel_stride",
        "point_cloud_s": "point_cloud_s",
        "reconstruct_s": "total_s",
        "read_s": "read_s",
        "genus": "genus",
        "watertight": "watertight",
        "surface_s": "surface_s",
    }
    return {f"stage_{name}": [stage.get(key) for stage in document["stages"]] for name, key in fields.items()}


def held_out_psnr(stage, truth_lumigraph, other=None, alpha: float | None = None) -> dict:
    """Mean PSNR over the held-out views: ULR of `stage`, and (with `other` and `alpha`) the cross-dissolve
    (1 − α) ULR(other[0]) + α ULR(other[1]), both inside the pixels every rendering and the true silhouette
    cover."""
    from pipeline.evaluate import region_psnr
    from pipeline.lumigraph import render_depth
    from pipeline.ulr import render

    # The true silhouette: where the held-out view's true depth (its capture's ground truth, else ray-cast from the
    # true proxy) has a surface. The sim's backdrop is a lit grey wall, so a brightness rule would count it all.
    if truth_lumigraph.depths is None:
        truth_lumigraph = render_depth(truth_lumigraph)
    ours, dissolve = [], []
    for camera, image, depth in zip(
        truth_lumigraph.cameras, truth_lumigraph.images, truth_lumigraph.depths, strict=True
    ):
        rendered, mask = render(stage, camera)
        truth_mask = depth > 0
        if other is None:
            value = region_psnr(rendered, image, mask & truth_mask)
            if value is not None:
                ours.append(value)
            continue
        source_image, source_mask = render(other[0], camera)
        target_image, target_mask = render(other[1], camera)
        blend = ((1 - alpha) * source_image.astype(np.float64) + alpha * target_image.astype(np.float64)).round()
        both = mask & source_mask & target_mask & truth_mask
        a, b = region_psnr(rendered, image, both), region_psnr(blend.astype(np.uint8), image, both)
        if a is not None and b is not None:
            ours.append(a)
            dissolve.append(b)
    result = {"ulr_psnr_db": float(np.mean(ours)) if ours else None, "views": len(ours)}
    if other is not None:
        result["cross_dissolve_psnr_db"] = float(np.mean(dissolve)) if dissolve else None
    return result


def morph_case(name: str, source_dir: Path, target_dir: Path, out: Path, args, truths: dict) -> dict:
    from pipeline.lumigraph import load
    from pipeline.lumigraph_build import from_capture
    from pipeline.mesh_metrics import chamfer, topology
    from pipeline.morph import MorphSettings, run_morph

    started = time.perf_counter()
    source = from_capture(source_dir, proxy="ground-truth")
    target = from_capture(target_dir, proxy="ground-truth")
    build_s = time.perf_counter() - started
    settings = MorphSettings(
        stages=args.stages,
        poisson_depth=args.poisson_depth,
        workers=args.workers,
        geometry=args.geometry,
        volume_cells=args.volume_cells,
    )
    document = run_morph(source, target, "auto", out / name, settings)
    stages = [load(out / name / s["dir"]) for s in document["stages"]]
    last = len(stages) - 1
    result = {
        "views": len(source),
        "pairs": document["correspondences"]["pairs"],
        "lumigraph_build_s": build_s,
        "timings": document["timings"],
        "volume": document.get("volume"),
        "fallback_views": len(document["fallback_views"]),
        **stage_figures(document),
        "topology": [topology(s.proxy) for s in stages],
        "chamfer_alpha0": chamfer(stages[0].proxy, truths["source"]),
        "chamfer_alpha1": chamfer(stages[last].proxy, truths["target"]),
    }
    if "middle" in truths:
        result["chamfer_alpha_mid"] = chamfer(stages[last // 2].proxy, truths["middle"])
        result["alpha_mid"] = document["alphas"][last // 2]
    held = {}
    for key, index in (("alpha0", 0), ("alpha1", last)):
        if key in truths.get("held_out", {}):
            held[key] = held_out_psnr(stages[index], from_capture(truths["held_out"][key], proxy="ground-truth"))
    if "middle" in truths.get("held_out", {}):
        held_middle = from_capture(truths["held_out"]["middle"], proxy="ground-truth")
        alpha = document["alphas"][last // 2]
        held["alpha_mid"] = held_out_psnr(stages[last // 2], held_middle, (stages[0], stages[last]), alpha)
        if "middle_capture" in truths:
            # The measure's ceiling: a perfect morph (the true intermediate's own lumigraph, its true proxy) against
            # the cross-dissolve of the two ends' own lumigraphs, at the same held-out cameras.
            perfect = from_capture(truths["middle_capture"], proxy="ground-truth")
            held["alpha_mid_perfect_morph"] = held_out_psnr(perfect, held_middle, (source, target), 0.5)
    result["held_out"] = held
    return result


def objects_case(args, root: Path) -> dict:
    rig = write_rig(root, args.grid, args.size)
    data = root / "data"
    sweep, held = args.sweep, offset_sweep(args.sweep)
    captures = {scene: capture(rig, data, scene, sweep) for scene in ("sphere", "torus", "chair")}
    held_out = {scene: capture(rig, data, scene, held) for scene in ("sphere", "torus", "chair")}
    results = {}
    for target in ("torus", "chair"):
        truths = {
            "source": true_mesh(captures["sphere"]),
            "target": true_mesh(captures[target]),
            "held_out": {"alpha0": held_out["sphere"], "alpha1": held_out[target]},
        }
        results[f"sphere_to_{target}"] = morph_case(
            f"sphere_to_{target}", captures["sphere"], captures[target], root / "morphs", args, truths
        )
    return results


def subject_meshes(root: Path, subjects: tuple[int, int]) -> dict[str, Path]:
    """PLY files of the two sim persons' combined meshes (vertex colours baked from the skin's colours and the
    other surfaces' material colours) and of their vertex-wise average."""
    import trimesh

    from sim.heads import make_head

    meshes = []
    for subject in subjects:
        scene = make_head(subject)
        parts = []
        for surface in scene.surfaces:
            mesh = surface.mesh
            colours = mesh.vertex_colors
            if colours is None:
                colours = np.tile(np.asarray(surface.material.color, dtype=np.float32), (len(mesh.vertices), 1))
            parts.append((np.asarray(mesh.vertices), np.asarray(mesh.faces), np.asarray(colours)))
        meshes.append(parts)
    for a, b in zip(meshes[0], meshes[1], strict=True):
        if a[1].shape != b[1].shape or not np.array_equal(a[1], b[1]):
            raise RuntimeError(f"subjects {subjects} do not share mesh topology; pick bald, beardless ones")
    paths = {}
    for name, weights in (("source", (1.0, 0.0)), ("target", (0.0, 1.0)), ("middle", (0.5, 0.5))):
        vertices, faces, colours, offset = [], [], [], 0
        for a, b in zip(meshes[0], meshes[1], strict=True):
            vertices.append(weights[0] * a[0] + weights[1] * b[0])
            colours.append(weights[0] * a[2] + weights[1] * b[2])
            faces.append(a[1] + offset)
            offset += len(a[0])
        rgba = np.concatenate(colours)[:, [2, 1, 0]]
        rgba = np.concatenate([np.clip(rgba * 255, 0, 255), np.full((len(rgba), 1), 255)], axis=1).astype(np.uint8)
        mesh = trimesh.Trimesh(np.concatenate(vertices), np.concatenate(faces), vertex_colors=rgba, process=False)
        paths[name] = root / f"person_{name}.ply"
        mesh.export(paths[name])
    return paths


def subjects_case(args, root: Path) -> dict:
    rig = write_rig(root, args.grid, args.size)
    data = root / "data"
    meshes = subject_meshes(root, (20, 22))
    captures = {name: capture(rig, data, str(path), args.sweep) for name, path in meshes.items() if name != "middle"}
    held = offset_sweep(args.sweep)
    held_out = {name: capture(rig, data, str(path), held) for name, path in meshes.items()}
    middle_capture = capture(rig, data, str(meshes["middle"]), args.sweep)
    truths = {
        "source": true_mesh(captures["source"]),
        "target": true_mesh(captures["target"]),
        "middle": true_mesh(middle_capture),
        "middle_capture": middle_capture,
        "held_out": {"alpha0": held_out["source"], "alpha1": held_out["target"], "middle": held_out["middle"]},
    }
    if args.stages % 2 == 0:
        print("note: an even --stages has no α = 0.5 stage; the middle stage is compared", file=sys.stderr)
    return {
        "person20_to_person22": morph_case(
            "persons", captures["source"], captures["target"], root / "morphs", args, truths
        )
    }


def speed_case(args, root: Path) -> dict:
    """The gnome-sized run: views = rows x cols x angles, one portrait camera size."""
    views = args.speed_views
    width, height = args.speed_size
    # 110 views: a 5 x 11 grid at two table angles
    grid = (5, 11) if views == 110 else (1, views)
    angles = max(1, views // (grid[0] * grid[1]))
    step = 360 / angles
    rig = write_rig(root / "speed", grid, (width, height), fov=40.0)
    data = root / "speed" / "data"
    started = time.perf_counter()
    meshes = subject_meshes(root / "speed", (20, 22))
    source_dir = capture(rig, data, str(meshes["source"]), f"0:360:{step:g}")
    target_dir = capture(rig, data, str(meshes["target"]), f"0:360:{step:g}")
    capture_s = time.perf_counter() - started

    from pipeline.lumigraph_build import from_capture
    from pipeline.morph import MorphSettings, run_morph

    tick = time.perf_counter()
    source = from_capture(source_dir, proxy="ground-truth")
    target = from_capture(target_dir, proxy="ground-truth")
    build_s = time.perf_counter() - tick
    settings = MorphSettings(
        stages=args.speed_stages,
        poisson_depth=10,
        workers=args.workers,
        max_pairs=400,
        geometry=args.geometry,
        volume_cells=args.volume_cells,
    )
    tick = time.perf_counter()
    document = run_morph(source, target, "auto", root / "speed" / "morph", settings)
    morph_s = time.perf_counter() - tick
    return {
        "views": len(source),
        "image_size": [width, height],
        "stages": args.speed_stages,
        "pairs": document["correspondences"]["pairs"],
        "capture_s": capture_s,
        "lumigraph_build_s": build_s,
        "morph_wall_s": morph_s,
        "timings": document["timings"],
        **stage_figures(document),
        "targets": {"per_view_stage_ms": 50, "whole_morph_s": 900},
    }


def parse_size(text: str) -> tuple[int, int]:
    width, height = (int(v) for v in text.lower().split("x"))
    return width, height


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("bench-data/morph"))
    parser.add_argument("--cases", default="objects,subjects,speed")
    parser.add_argument("--grid", type=parse_size, default=(3, 4), help="ROWSxCOLS")
    parser.add_argument("--size", type=parse_size, default=(320, 240))
    parser.add_argument("--sweep", default="0:360:30")
    parser.add_argument("--stages", type=int, default=15)
    parser.add_argument("--poisson-depth", type=int, default=8)
    parser.add_argument("--geometry", default="volume", choices=("views", "volume"), help="each stage's mesh")
    parser.add_argument("--volume-cells", type=int, default=256)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--speed-views", type=int, default=110)
    parser.add_argument("--speed-size", type=parse_size, default=(1170, 1762))
    parser.add_argument("--speed-stages", type=int, default=15)
    args = parser.parse_args()
    if args.out.exists():
        import shutil

        shutil.rmtree(args.out)
    args.out.mkdir(parents=True)
    started = time.perf_counter()
    report: dict = {"bench": "morph", "machine": machine(), "settings": {k: str(v) for k, v in vars(args).items()}}
    cases = {"objects": objects_case, "subjects": subjects_case, "speed": speed_case}
    for name in args.cases.split(","):
        tick = time.perf_counter()
        report[name] = cases[name](args, args.out / name)
        report[name]["case_s"] = time.perf_counter() - tick
    report["elapsed_s"] = time.perf_counter() - started
    report["peak_rss_mb"] = peak_rss_mb()
    print(json.dumps(report, default=float))


if __name__ == "__main__":
    main()
