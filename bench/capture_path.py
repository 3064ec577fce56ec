"""Benchmark: the capture path of a free-running MJPEG array. Prints one JSON object.

    python bench/capture_path.py [--cameras 48] [--seconds 8] [--fps 30] [--data DIR] [--durable] [--keep]

48 simulated MJPEG streams at 640x480 x 30 fps: pre-encoded JPEG frames are fed at the real rate, each camera at
its own random phase with 0.5 ms of jitter, by a ReplaySource per camera behind the real V4L2Camera (a reader thread
each, MJPEG validation), grouped by the shared SoftwareSync, and every complete frameset written as received through
the capture store (CaptureWriter.add_frame: temp file, rename, sha256 in the manifest) on `--writers` threads.

Figures: framesets formed and written per second, frames dropped (sequence gaps: a reader that fell behind), frames
skipped by the grouper and incomplete framesets, the writer backlog at the end, MB/s written, and the process's CPU
share (CPU seconds / wall seconds / cores). `--durable` fsyncs every frame (the store's default for captures);
without it the files are renamed into place unsynced and the manifest alone is fsynced, as the bench compares.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import shutil
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import machine, peak_rss_mb


def jpeg_frames(count: int, width: int, height: int, seed: int) -> list[bytes]:
    """Webcam-like JPEGs (a lit gradient, blurred texture and sensor noise) at quality 85."""
    import cv2
    import numpy as np

    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    base = 90 + 80 * np.exp(-(((x - width / 2) / (0.35 * width)) ** 2 + ((y - height / 2) / (0.45 * height)) ** 2))
    texture = cv2.GaussianBlur(rng.normal(0, 40, (height, width, 3)).astype(np.float32), (0, 0), 1.5)
    frames = []
    for k in range(count):
        noise = rng.normal(0, 4.0, (height, width, 3)).astype(np.float32)
        image = np.clip(base[..., None] + texture + noise + 3 * k, 0, 255).astype(np.uint8)
        frames.append(cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes())
    return frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cameras", type=int, default=48)
    parser.add_argument("--seconds", type=float, default=8.0, help="measured time after a 1 s warm-up")
    parser.add_argument("--fps", type=float, default=30.0)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--writers", type=int, default=2, help="writer threads (the runner's default)")
    parser.add_argument("--data", type=Path, default=Path("bench-data/capture_path"))
    parser.add_argument("--durable", action="store_true", help="fsync every frame file")
    parser.add_argument("--seed", type=int, default=0, help="seeds the cameras' phases")
    parser.add_argument("--keep", action="store_true", help="keep the capture written (default: deleted after)")
    args = parser.parse_args()

    import numpy as np

    from capture.store import CaptureStore
    from rig.drivers.sources import ReplaySource
    from rig.drivers.sync import SoftwareSync
    from rig.drivers.v4l2 import CameraIdentity, V4L2Camera
    from rig.types import CameraId

    cols = 8
    views = [CameraId(i // cols, i % cols) for i in range(args.cameras)]
    frames = {view: jpeg_frames(4, args.width, args.height, seed=i) for i, view in enumerate(views)}
    mean_bytes = sum(len(f) for fs in frames.values() for f in fs) / (4 * len(views))
    sync = SoftwareSync(views, args.fps)
    settings = {"width": args.width, "height": args.height, "fps": args.fps, "pixel_format": "MJPG",
                "read_timeout_s": 5.0, "exposure_us": 1e4, "gain": 1.0, "white_balance_k": 5000.0}  # fmt: skip
    period = 1 / args.fps
    phases = np.random.default_rng(args.seed).uniform(0, 1, len(views))  # free-running: each camera its own phase
    cameras = []
    for i, view in enumerate(views):
        path = f"replay://{view}"
        source = ReplaySource(frames[view], args.fps, width=args.width, height=args.height,
                              phase_s=float(phases[i]) * period, jitter_s=0.0005, seed=i, path=path)  # fmt: skip
        cameras.append(V4L2Camera(CameraIdentity(view, path, "device", path, True, True), settings, sync, source))
    for camera in cameras:
        camera._open = camera.source.open  # replay: no device node to look for; the rest of stage() is the real one

    store = CaptureStore(args.data, durable=args.durable)
    writer = store.begin(None, "bench", "v4l2", {"note": "bench/capture_path.py"})
    work: queue.Queue = queue.Queue()
    counts = {"formed": 0, "complete": 0, "written_framesets": 0, "written_frames": 0, "bytes": 0}
    backlog_max = [0]
    measuring = threading.Event()
    lock = threading.Lock()

    def on_frameset(frameset) -> None:  # a reader thread: only queue the work
        if not measuring.is_set():
            return
        with lock:
            counts["formed"] += 1
            if not frameset.complete:
                return
            counts["complete"] += 1
            index = counts["complete"] - 1
        for member in frameset.members.values():
            work.put((index, member.item))
        backlog_max[0] = max(backlog_max[0], work.qsize())

    def write_loop() -> None:
        while True:
            item = work.get()
            if item is None:
                return
            index, frame = item
            writer.add_frame(index, None, frame)
            with lock:
                counts["written_frames"] += 1
                counts["bytes"] += len(frame.encoded)

    sync.subscribe(on_frameset)
    threads = [threading.Thread(target=write_loop, daemon=True) for _ in range(args.writers)]
    for thread in threads:
        thread.start()
    for camera in cameras:
        camera.stage()
    time.sleep(1.0)  # warm-up: streams start, grouping locks on
    totals_before = dict(sync.grouper.totals)
    cpu_before, wall_before = time.process_time(), time.perf_counter()
    measuring.set()
    time.sleep(args.seconds)
    measuring.clear()
    wall = time.perf_counter() - wall_before
    cpu = time.process_time() - cpu_before
    written_in_time = counts["written_frames"]
    bytes_in_time = counts["bytes"]
    totals = {k: sync.grouper.totals[k] - totals_before.get(k, 0) for k in sync.grouper.totals}
    backlog_end = work.qsize()
    for camera in cameras:
        camera.unstage()
    drain_started = time.perf_counter()
    for _ in threads:
        work.put(None)
    for thread in threads:
        thread.join()
    drain_s = time.perf_counter() - drain_started
    writer.finish()
    store.close()
    unusable = sum(c.frames_unusable for c in cameras)
    cores = len(os.sched_getaffinity(0))
    result = {
        "benchmark": "capture_path",
        "cameras": args.cameras,
        "size": [args.width, args.height],
        "fps_target": args.fps,
        "seconds": round(wall, 2),
        "durable_fsync_per_frame": args.durable,
        "writer_threads": args.writers,
        "jpeg_mean_bytes": round(mean_bytes),
        "jpeg_bytes_per_pixel": round(mean_bytes / (args.width * args.height), 3),
        "framesets_formed_per_s": round(counts["formed"] / wall, 2),
        "complete_framesets_per_s": round(counts["complete"] / wall, 2),
        "framesets_written_per_s": round(written_in_time / len(views) / wall, 2),
        "frames_dropped": totals["drops"],
        "frames_skipped_by_grouper": totals["skipped"],
        "incomplete_framesets": totals["incomplete"],
        "corrupt_frames": unusable,
        "writer_backlog_frames_at_end": backlog_end,
        "writer_backlog_max_frames": backlog_max[0],
        "drain_s": round(drain_s, 3),
        "written_mb_per_s": round(bytes_in_time / 1e6 / wall, 1),
        "cpu_share_of_machine": round(cpu / wall / cores, 3),
        "cpu_cores_busy": round(cpu / wall, 2),
        "peak_rss_mb": round(peak_rss_mb(), 1),
        "machine": machine(),
    }
    if not args.keep:
        shutil.rmtree(writer.directory, ignore_errors=True)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
