"""Benchmark: a lumigraph from the real cube's 13 photos alone, measured against its shipped COLMAP model and proxy.
Prints one JSON object.

    python bench/photo_lumigraph.py [--photos DIR] [--reference DIR] [--max-image-size 1000] [--scale 0.25]

`pipeline.photo_lumigraph.build_lumigraph_from_photos` on the photos (the shipped cameras.txt, images.txt and
proxy.obj are read only as the reference), then:
- cameras: Umeyama's similarity (`pipeline.photogrammetry.register`) of our camera centres onto the shipped ones;
  the RMS and largest residual as a share of the shipped cameras' spread (RMS distance from their mean);
- proxy: our proxy moved by that similarity against the shipped proxy: symmetric Chamfer distance
  (`pipeline.surface_distance.chamfer_distance`, exact point-to-triangle) as a share of the shipped proxy's bounding-box
  diagonal;
- held-out views: each photo left out in turn and rendered by ULR (`pipeline.ulr.render`, k = 4) from the other 12
  at `--scale` (250x187 by default), PSNR (`pipeline.evaluate.region_psnr`) against the photo over one region for all
  variants (the shipped proxy's silhouette in the shipped camera, where every variant's render has colour). Variants:
  `reference` (shipped cameras and proxy), `ours` (our cameras and proxy), `ours_cameras_given_proxy` (our cameras
  with the shipped proxy moved into our frame: the proxy's share alone), `given_cameras_triangulated_proxy` (the
  shipped cameras with the proxy `import_colmap` builds from images.txt's tracks when proxy.obj is absent), and our
  cameras with proxies from the same sparse points at other settings (Poisson depth, closed instead of trimmed).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np
from machine import machine, peak_rss_mb

ROOT = Path(__file__).resolve().parents[1]
CUBE = ROOT / "tests" / "data" / "lumigraph-cube"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--photos", type=Path, default=CUBE / "images", help="the folder of photos")
    parser.add_argument("--reference", type=Path, default=CUBE, help="the COLMAP model with proxy.obj to compare to")
    parser.add_argument("--max-image-size", type=int, default=1000, help="longest side for SIFT features (px)")
    parser.add_argument("--cameras", default="photo", help="photo: one camera per photo; size: one per image size")
    parser.add_argument("--scale", type=float, default=0.25, help="resampling of the views for the held-out ULR")
    parser.add_argument("--no-variants", action="store_true", help="only reference and ours in the held-out test")
    args = parser.parse_args()

    from pipeline.lumigraph import Lumigraph, import_colmap, render_depth, resize
    from pipeline.photo_lumigraph import PhotoLumigraphSettings, build_lumigraph_from_photos
    from pipeline.photogrammetry import SfMSettings, register
    from pipeline.point_proxy import POINT_PROXY_SETTINGS, proxy_from_points
    from pipeline.surface_distance import chamfer_distance
    from rig.geometry.mesh import TriangleMesh

    report: dict = {
        "photos": str(args.photos),
        "max_image_size": args.max_image_size,
        "cameras": args.cameras,
        "scale": args.scale,
    }
    reference = import_colmap(args.reference)
    sfm = SfMSettings(max_image_size=args.max_image_size, camera_model="SIMPLE_RADIAL")
    settings = PhotoLumigraphSettings(sfm=sfm, cameras=args.cameras)
    started = time.perf_counter()
    built = build_lumigraph_from_photos(args.photos, None, settings)
    report["build_s"] = round(time.perf_counter() - started, 2)
    report["build"] = {key: built.info[key] for key in ("photos", "registered", "left_out", "image_sizes", "frame")}
    report["build"]["sfm"] = built.info["sfm"]
    report["build"]["proxy"] = {k: built.info["proxy"][k] for k in ("points", "vertices", "faces", "genus")}
    ours = built.lumigraph

    known = np.array([reference.cameras[reference.index(name)].center_rig for name in ours.names])
    found = np.array([camera.center_rig for camera in ours.cameras])
    s, T, rms = register(found, known)
    spread = float(np.sqrt(np.mean(np.sum((known - known.mean(axis=0)) ** 2, axis=1))))
    largest = float(np.max(np.linalg.norm(s * found @ T.R.T + T.t - known, axis=1)))
    report["cameras"] = {
        "rms_of_spread": round(rms / spread, 5),
        "max_of_spread": round(largest / spread, 5),
        "similarity_scale": s,
    }

    moved = TriangleMesh(s * ours.proxy.vertices @ T.R.T + T.t, ours.proxy.faces)
    chamfer = chamfer_distance(moved, reference.proxy)
    report["proxy"] = {
        "chamfer_of_diagonal": round(chamfer["chamfer"] / chamfer["diagonal"], 5),
        "ours_to_given_of_diagonal": round(chamfer["a_to_b"] / chamfer["diagonal"], 5),
        "given_to_ours_of_diagonal": round(chamfer["b_to_a"] / chamfer["diagonal"], 5),
        "diagonal": chamfer["diagonal"],
    }

    # the shipped proxy in our frame: x_ours = R^T (x_given - t) / s
    given_in_ours = TriangleMesh((reference.proxy.vertices - T.t) @ T.R / s, reference.proxy.faces)
    variants = {"reference": reference, "ours": ours, "ours_cameras_given_proxy": _with_proxy(ours, given_in_ours)}
    with tempfile.TemporaryDirectory(prefix="bench-photo-lumigraph-") as scratch:
        for name in ("cameras.txt", "images.txt", "points3D.txt", "images"):
            if (args.reference / name).exists():
                (Path(scratch) / name).symlink_to((args.reference / name).resolve())
        variants["given_cameras_triangulated_proxy"] = import_colmap(scratch)
    if not args.no_variants:
        for label, proxy_settings in (
            ("ours_depth6", replace(POINT_PROXY_SETTINGS, poisson_depth=6)),
            ("ours_depth8", replace(POINT_PROXY_SETTINGS, poisson_depth=8)),
            ("ours_closed", replace(POINT_PROXY_SETTINGS, trim="components")),
        ):
            mesh, _ = proxy_from_points(built.points, built.colours, built.viewpoints, proxy_settings)
            variants[label] = _with_proxy(ours, mesh)
    report["held_out"] = _held_out(variants, args.scale, render_depth, resize, Lumigraph)
    report["machine"] = machine()
    report["load_average_1min"] = os.getloadavg()[0]  # other jobs on the machine inflate every time
    report["peak_rss_mb"] = round(peak_rss_mb(), 1)
    print(json.dumps(report))


def _with_proxy(lumigraph, proxy):
    from pipeline.lumigraph import Lumigraph

    return Lumigraph(proxy, lumigraph.names, lumigraph.cameras, lumigraph.images)


def _held_out(variants: dict, scale: float, render_depth, resize, Lumigraph) -> dict:
    """Leave-one-out ULR PSNR per variant (dB: mean, min, per view) over one region shared by all variants."""
    from pipeline import ulr
    from pipeline.evaluate import region_psnr

    small = {label: render_depth(resize(lumigraph, scale)) for label, lumigraph in variants.items()}
    reference = small["reference"]
    per_view: dict[str, dict[str, float]] = {label: {} for label in small}
    started = time.perf_counter()
    for name in reference.names:
        renders, region = {}, reference.depths[reference.index(name)] > 0
        for label, lumigraph in small.items():
            held = lumigraph.index(name)
            sources = lumigraph.subset([n for n in lumigraph.names if n != name])
            image, mask = ulr.render(sources, lumigraph.cameras[held])
            renders[label] = image
            region &= mask
        truth = reference.images[reference.index(name)]
        for label, image in renders.items():
            per_view[label][name] = round(region_psnr(image, truth, region), 3)
    summary = {
        label: {
            "mean_db": round(float(np.mean(list(values.values()))), 3),
            "min_db": round(float(np.min(list(values.values()))), 3),
            "views": values,
        }
        for label, values in per_view.items()
    }
    summary["ours_minus_reference_db"] = {
        "mean": round(summary["ours"]["mean_db"] - summary["reference"]["mean_db"], 3),
        "min_per_view": round(min(per_view["ours"][n] - per_view["reference"][n] for n in reference.names), 3),
    }
    summary["size"] = list(reference.cameras[0].image_size)
    summary["render_s"] = round(time.perf_counter() - started, 2)
    return summary


if __name__ == "__main__":
    main()
