"""Benchmark: capturing light fields on the simulated 6x8 rig. Prints one JSON object.

    python bench/capture_sim.py [--sweep-steps 36] [--subject 12]

Figures: a 48-view 640x480 light field (colour + ground-truth depth + mask) rendered and stored, cold (first capture
in a fresh process: scene build, ray tables) and warm; render-only time per view; the share of the capture spent
encoding and writing; a turntable sweep's time per frameset (linear scaling); peak RSS.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import machine, peak_rss_mb


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sweep-steps", type=int, default=36, help="framesets in the sweep (0 to skip)")
    parser.add_argument("--subject", type=int, default=12)
    parser.add_argument("--scene", default="person")
    args = parser.parse_args()

    started = time.perf_counter()
    from capture.plans import light_field_plan, sweep_plan
    from capture.runner import Runner
    from capture.store import CaptureStore, depth_to_png, encode_png
    from rig.config import RigConfig
    from sim.rig import build_sim_rig

    config = RigConfig()
    imports_s = time.perf_counter() - started
    results: dict = {
        "benchmark": "capture_sim",
        "machine": machine(),
        "views": len(config.views),
        "image_size": [config.cameras.width, config.cameras.height],
        "scene": args.scene,
        "imports_s": round(imports_s, 3),
    }
    with tempfile.TemporaryDirectory(prefix="bench-capture-") as tmp:
        store = CaptureStore(Path(tmp) / "data")
        t0 = time.perf_counter()
        devices = build_sim_rig(config, args.scene, args.subject)
        results["rig_build_s"] = round(time.perf_counter() - t0, 3)
        runner = Runner(devices, store)

        t0 = time.perf_counter()
        cold = runner.run(light_field_plan(), args.subject)
        results["lightfield_cold_s"] = round(time.perf_counter() - t0, 3)
        results["lightfield_cold_with_rig_build_s"] = round(results["lightfield_cold_s"] + results["rig_build_s"], 3)
        t0 = time.perf_counter()
        runner.run(light_field_plan(), args.subject)
        results["lightfield_warm_s"] = round(time.perf_counter() - t0, 3)
        results["bytes_per_lightfield"] = sum(p.stat().st_size for p in cold.capture_dir.rglob("*") if p.is_file())

        # Render only: trigger every camera and wait (the sim's parallel render pool), nothing stored.
        cameras = list(devices.cameras.values())
        t0 = time.perf_counter()
        frames = [status.wait(60) for status in [camera.trigger() for camera in cameras]]
        render_s = time.perf_counter() - t0
        results["render_only_s"] = round(render_s, 3)
        results["render_per_view_ms"] = round(1000 * render_s / len(cameras), 2)

        # Encode + write only (what the store does per frame), single thread, for the share of the work.
        out = Path(tmp) / "encode"
        out.mkdir()
        t0 = time.perf_counter()
        for frame in frames:
            (out / f"{frame.camera}.png").write_bytes(encode_png(frame.image))
            (out / f"{frame.camera}.depth.png").write_bytes(encode_png(depth_to_png(frame.truth["depth"]), "smooth"))
            (out / f"{frame.camera}.mask.png").write_bytes(
                encode_png(frame.truth["mask"].astype("uint8") * 255, "smooth")
            )
        encode_s = time.perf_counter() - t0
        results["encode_write_cpu_s"] = round(encode_s, 3)
        results["encode_write_per_view_ms"] = round(1000 * encode_s / len(frames), 2)
        results["encode_write_share_of_work"] = round(encode_s / (encode_s + render_s), 3)

        if args.sweep_steps:
            step = 360.0 / args.sweep_steps
            t0 = time.perf_counter()
            sweep = runner.run(sweep_plan(0.0, 360.0, step), args.subject)
            sweep_s = time.perf_counter() - t0
            results["sweep_framesets"] = sweep.framesets
            results["sweep_s"] = round(sweep_s, 3)
            results["sweep_per_frameset_s"] = round(sweep_s / sweep.framesets, 3)
            results["sweep_scaling_vs_warm_lightfield"] = round(
                sweep_s / sweep.framesets / results["lightfield_warm_s"], 3
            )
        devices.close()
        store.close()
    results["peak_rss_mb"] = round(peak_rss_mb(), 1)
    results["targets"] = {"lightfield_s": 3.0, "peak_rss_mb": 1500}
    print(json.dumps(results))


if __name__ == "__main__":
    main()
