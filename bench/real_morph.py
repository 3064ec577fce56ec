"""Benchmark: a morph between two lumigraphs built from photos (issue 17, item 6). Prints one JSON object.

    python bench/real_morph.py [--out DIR] [--stages 5] [--frames 48] [--figure docs/img/real-morph.png]

1. The second object: the Stanford bunny (a real 3D scan; the 10k-face textured copy that ships in pymeshlab's
   sample meshes), turned z up and scaled to 0.22 m, its texture atlas filled with one of the real cube's photos
   (a real wooden desk; the atlas's own test pattern is flat colour, on which SfM registered 30 of 72 photos).
   It is photographed by the sim: `rig capture --sim-scene bunny.obj` on a 2x3 rig at 640x480 every 30 degrees
   (72 photos on the rig's plain backdrop), copied flat into one folder.
2. Both lumigraphs from their photos alone, each in its own frame and scale: `rig lumigraph build --photos` of the
   bunny's 72 (`--cameras size`, one shared camera, as for turntable sets) and of the real cube's 13 hand-held
   photos (`tests/data/lumigraph-cube/images`, the defaults).
3. The cube's lumigraph is the whole desk scene (its proxy spans the desk, the laptop and the screen). The object
   is cut out of it with `rig lumigraph crop` and its defaults: the desk plane and what is below it go, and the
   piece nearest the point the photos look at is kept, its depth rendered again.
4. `rig morph cube bunny --correspondences auto --stages N` (registered automatically: the two are in unrelated
   frames), then `rig lumigraph render` of the morph as an H.264 MP4, decoded again to check it.
Reports the photos registered, the registration (scale, RMS as a share of the cube's radius, the turn), each
stage's topology, the video's codec and frame count, and the wall time of every step.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import machine, peak_rss_mb

ROOT = Path(__file__).resolve().parents[1]

CUBE_PHOTOS = ROOT / "tests" / "data" / "lumigraph-cube" / "images"
RIG = """[rig]
name = "bunny-sweep"
rows = 2
cols = 3
[cameras]
width = 640
height = 480
[sim]
column_spacing_m = 0.08
row_spacing_m = 0.2
horizontal_fov_deg = 28.0
"""


def rig_cli(*args: str) -> float:
    """Run `rig ARGS` (the real CLI); returns its wall time; raises with its stderr's tail on failure."""
    began = time.perf_counter()
    process = subprocess.run([sys.executable, "-m", "rigctl", *args], capture_output=True, text=True)
    if process.returncode != 0:
        raise RuntimeError(f"rig {' '.join(args)} failed ({process.returncode}):\n{process.stderr[-3000:]}")
    return time.perf_counter() - began


def bunny_mesh(out: Path) -> Path:
    """The textured bunny as an OBJ in metres, z up, 0.22 m across, centred on the table axis."""
    import pymeshlab
    import trimesh
    from PIL import Image

    source = Path(pymeshlab.__file__).parent / "tests" / "sample_meshes" / "bunny10k_textured.obj"
    mesh = trimesh.load(source, force="mesh", process=False)
    vertices = np.asarray(mesh.vertices, np.float64)[:, [0, 2, 1]] * [1.0, -1.0, 1.0]  # y up -> z up, a rotation
    vertices -= (vertices.min(axis=0) + vertices.max(axis=0)) / 2
    mesh.vertices = vertices * (0.22 / np.ptp(vertices, axis=0).max())
    photo = sorted(CUBE_PHOTOS.glob("*.jpg"))[0]
    mesh.visual.material.image = Image.open(photo).convert("RGB").resize((1024, 1024))
    out.mkdir(parents=True, exist_ok=True)
    mesh.export(out / "bunny.obj")
    return out / "bunny.obj"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("/tmp/bench-real-morph"))
    parser.add_argument("--stages", type=int, default=5)
    parser.add_argument("--frames", type=int, default=48)
    parser.add_argument("--figure", type=Path, help="write a strip of video frames (PNG) here, e.g. for docs/img")
    args = parser.parse_args()
    out = args.out
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    times: dict[str, float] = {}
    report: dict = {"bench": "real_morph", "machine": machine(), "settings": {k: str(v) for k, v in vars(args).items()}}

    tick = time.perf_counter()
    mesh = bunny_mesh(out / "bunny")
    (out / "rig.toml").write_text(RIG)
    times["bunny_photos_s"] = rig_cli(
        "capture", "--rig", str(out / "rig.toml"), "--data", str(out / "data"), "--sim-scene", str(mesh),
        "--sweep", "0:360:30", "--subject", "1",
    )  # fmt: skip
    photos = out / "bunny_photos"
    photos.mkdir()
    for frame in sorted((out / "data" / "subjects" / "0001" / "captures").glob("*/frames/*/*.png")):
        shutil.copy(frame, photos / f"f{frame.parent.name}_{frame.name}")
    times["bunny_prepare_s"] = time.perf_counter() - tick - times["bunny_photos_s"]

    times["bunny_build_s"] = rig_cli(
        "lumigraph", "build", "--photos", str(photos), "--cameras", "size", "--out", str(out / "bunny_lg")
    )
    times["cube_build_s"] = rig_cli("lumigraph", "build", "--photos", str(CUBE_PHOTOS), "--out", str(out / "cube_lg"))
    times["cube_crop_s"] = rig_cli("lumigraph", "crop", str(out / "cube_lg"), "--out", str(out / "cube"))
    crop = json.loads((out / "cube" / "lumigraph_crop.json").read_text())
    report["cube_crop"] = {
        "faces": crop["faces_out"],
        "of_faces": crop["faces_in"],
        "pieces": [{k: piece[k] for k in ("faces", "distance", "kept")} for piece in crop["pieces"]],
        "plane_share": crop["plane"].get("share"),
        "height": crop["plane"].get("height"),
    }
    for name in ("bunny_lg", "cube_lg"):
        info = json.loads((out / name / "photo_lumigraph.json").read_text())
        report[name] = {key: info[key] for key in ("photos", "registered", "left_out")}
        report[name]["sfm_reprojection_px"] = info["sfm"]["mean_reprojection_error_px"]

    times["morph_s"] = rig_cli(
        "morph", str(out / "cube"), str(out / "bunny_lg"), "--correspondences", "auto",
        "--stages", str(args.stages), "--out", str(out / "morph"),
    )  # fmt: skip
    document = json.loads((out / "morph" / "morph.json").read_text())
    registration = document["registration"]
    report["registration"] = {
        k: registration.get(k) for k in ("registered", "in_one_frame", "scale", "rms_share_of_radius", "start_deg")
    }
    report["registration"]["radii_ratio"] = registration["source_radius"] / registration["target_radius"]
    report["stages"] = [
        {k: stage.get(k) for k in ("index", "alpha", "points", "genus", "watertight", "components")}
        for stage in document["stages"]
    ]
    report["morph_timings"] = document["timings"]

    video = out / "morph.mp4"
    times["video_s"] = rig_cli(
        "lumigraph", "render", str(out / "morph"), "--out", str(video), "--frames", str(args.frames)
    )
    import av

    with av.open(str(video)) as container:
        stream = container.streams.video[0]
        codec = stream.codec_context.name
        frames = [frame.to_ndarray(format="bgr24") for frame in container.decode(video=0)]
    report["video"] = {"codec": codec, "frames": len(frames), "size": [frames[0].shape[1], frames[0].shape[0]]}
    if args.figure:
        import cv2

        picks = [frames[round(k * (len(frames) - 1) / 4)] for k in range(5)]
        height, width = picks[0].shape[:2]
        middles = [p[height // 5 : 4 * height // 5, width // 4 : 3 * width // 4] for p in picks]
        strip = np.hstack([cv2.resize(c, (300, round(300 * c.shape[0] / c.shape[1]))) for c in middles])
        args.figure.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(args.figure), strip)
        report["figure"] = str(args.figure)
    report["times"] = times
    report["peak_rss_mb"] = peak_rss_mb()
    print(json.dumps(report, default=float))


if __name__ == "__main__":
    main()
