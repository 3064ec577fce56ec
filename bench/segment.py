"""Benchmark: automatic segmentation (pipeline.segment) against the sim's ground-truth masks. Prints one JSON object.

    python bench/segment.py [--subjects 1-10] [--size 320x240] [--data DIR] [--workers 2] [--ablations]

Captures (into a temporary data root unless --data names one that already holds them) a background capture of the
empty default 6x8 rig and a light field of each subject, all at 640x480 with sim depth, then for every subject x view
measures the IoU of the segmentation with the ground-truth mask at the working size (masks: INTER_AREA, then > 0.5):

- `colour`: image and plate downsampled to the working size (INTER_AREA), segmented there;
- `colour_depth`: the same plus depth (INTER_NEAREST: a depth camera has no meaningful area average at silhouettes);
- `capture_res`: segmented at 640x480, the mask downsampled (what pipeline.lightfield does);
- baselines a user would otherwise reach for, at the working size: `otsu_absdiff` (Otsu's threshold on the summed
  absolute difference to the plate, the largest component, holes filled) and `mog2` (OpenCV's MOG2 subtractor taught
  the plate, shadow detection on, shadows counted as background);
- with --ablations, `colour` without the shadow test, without hole filling and without the border refinement.

Figures: mean, 5th percentile and minimum IoU per mode, the worst (subject, view), per-subject means, ms per view.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import cv2
import numpy as np
from machine import machine, peak_rss_mb

ABLATIONS = {
    "colour_no_shadow_test": {"shadows": False},
    "colour_no_hole_filling": {"fill_holes": False},
    "colour_no_border_refinement": {"refine_border": False},
}


def parse_subjects(spec: str) -> list[int]:
    subjects: list[int] = []
    for part in spec.split(","):
        first, _, last = part.partition("-")
        subjects += range(int(first), int(last or first) + 1)
    return subjects


def capture_all(data: Path, subjects: list[int]) -> None:
    """A background capture and one light field per subject on the default rig, with depth."""
    from capture.plans import background_plan, light_field_plan
    from capture.runner import Runner
    from capture.store import CaptureStore
    from rig.config import RigConfig
    from sim.rig import build_sim_rig

    config = RigConfig().with_updates(sim={"depth": True})
    store = CaptureStore(data, durable=False)
    if store.latest_background() is None:
        with build_sim_rig(config, "empty") as devices:
            Runner(devices, store).run(background_plan(), None, {"scene": {"name": "empty"}})
    for subject in subjects:
        if store.catalog.captures(subject, kind="lightfield", complete=True):
            continue
        with build_sim_rig(config, "person", subject) as devices:
            Runner(devices, store).run(light_field_plan(), subject, {"scene": {"name": "person"}})
    store.close()


def measure_subject(job: tuple[str, str, int, tuple[int, int], bool]) -> list[dict]:
    """Per view of one subject's capture: the IoU of every mode and the segmentation times."""
    from capture.store import depth_from_png, read_manifest
    from pipeline.segment import fill_enclosed, iou, keep_subject, load_plate_depths, load_plates, segment

    capture_dir, background_dir, subject, size, ablations = job
    directory = Path(capture_dir)
    plates, plate_depths = load_plates(background_dir), load_plate_depths(background_dir)
    views = read_manifest(directory)["framesets"][0]["views"]
    records = []
    for view, entry in views.items():
        image = cv2.imread(str(directory / entry["path"]))
        depth = depth_from_png(cv2.imread(str(directory / entry["depth"]["path"]), cv2.IMREAD_UNCHANGED))
        truth = cv2.imread(str(directory / f"ground_truth/masks/000/{view}.png"), cv2.IMREAD_GRAYSCALE) > 127
        truth_small = shrink_mask(truth, size)
        image_small, plate_small = shrink(image, size), shrink(plates[view], size)
        depth_small = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST)
        plate_depth_small = cv2.resize(plate_depths[view], size, interpolation=cv2.INTER_NEAREST)
        record: dict = {"subject": subject, "view": view, "ms": {}}

        def timed(name: str, function, *args, record=record, **kwargs) -> np.ndarray:
            started = time.perf_counter()
            mask = function(*args, **kwargs)
            record["ms"][name] = 1000 * (time.perf_counter() - started)
            return mask

        masks = {
            "colour": timed("colour", segment, image_small, plate_small),
            "colour_depth": timed(
                "colour_depth", segment, image_small, plate_small, depth_small, plate_depth=plate_depth_small
            ),
            "capture_res": shrink_mask(timed("capture_res", segment, image, plates[view]), size),
            "otsu_absdiff": otsu_absdiff(image_small, plate_small, fill_enclosed, keep_subject),
            "mog2": mog2(image_small, plate_small),
        }
        if ablations:
            for name, options in ABLATIONS.items():
                masks[name] = segment(image_small, plate_small, **options)
        record["iou"] = {name: iou(mask, truth_small) for name, mask in masks.items()}
        records.append(record)
    return records


def shrink(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def shrink_mask(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    return cv2.resize(mask.astype(np.float32), size, interpolation=cv2.INTER_AREA) > 0.5


def otsu_absdiff(image: np.ndarray, plate: np.ndarray, fill_enclosed, keep_subject) -> np.ndarray:
    """Baseline: Otsu's threshold on the absolute difference summed over channels, largest component, holes filled."""
    difference = cv2.absdiff(image, plate).astype(np.float32).sum(axis=2)
    scaled = np.clip(difference, 0, 255).astype(np.uint8)
    _, mask = cv2.threshold(scaled, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)) > 0
    return fill_enclosed(keep_subject(mask, 1.0))


def mog2(image: np.ndarray, plate: np.ndarray) -> np.ndarray:
    """Baseline: OpenCV's MOG2 background subtractor taught the plate (learning rate 1), then applied frozen."""
    subtractor = cv2.createBackgroundSubtractorMOG2(history=1, detectShadows=True)
    subtractor.apply(plate, learningRate=1.0)
    return subtractor.apply(image, learningRate=0.0) == 255  # 127 = shadow


def summarise(records: list[dict]) -> dict:
    modes = list(records[0]["iou"])
    summary = {}
    for mode in modes:
        values = np.array([r["iou"][mode] for r in records])
        worst = records[int(np.argmin(values))]
        summary[mode] = {
            "mean": round(float(values.mean()), 4),
            "p5": round(float(np.percentile(values, 5)), 4),
            "min": round(float(values.min()), 4),
            "worst": {"subject": worst["subject"], "view": worst["view"]},
        }
    per_subject = {}
    for subject in sorted({r["subject"] for r in records}):
        mine = [r for r in records if r["subject"] == subject]
        per_subject[str(subject)] = {
            mode: {
                "mean": round(float(np.mean([r["iou"][mode] for r in mine])), 4),
                "min": round(float(np.min([r["iou"][mode] for r in mine])), 4),
            }
            for mode in ("colour", "colour_depth", "capture_res")
        }
    timing = {
        f"{name}_ms_per_view": round(float(np.median([r["ms"][name] for r in records])), 1) for name in records[0]["ms"]
    }
    return {"iou": summary, "per_subject": per_subject, "timing_median": timing}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--subjects", default="1-10", help="e.g. 1-10 or 1,4,7")
    parser.add_argument("--size", default="320x240", help="working size WxH")
    parser.add_argument("--data", type=Path, help="a data root to capture into and reuse (default: a temp dir)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--ablations", action="store_true", help="also measure each step switched off")
    args = parser.parse_args()
    subjects = parse_subjects(args.subjects)
    size = tuple(int(v) for v in args.size.lower().split("x"))

    results: dict = {"benchmark": "segment", "machine": machine(), "subjects": subjects, "size": list(size)}
    with tempfile.TemporaryDirectory(prefix="bench-segment-") as tmp:
        data = args.data or Path(tmp) / "data"
        started = time.perf_counter()
        capture_all(data, subjects)
        results["capture_s"] = round(time.perf_counter() - started, 1)

        from capture.store import CaptureStore

        store = CaptureStore(data)
        background = store.latest_background()
        jobs = [
            (
                str(data / store.catalog.captures(subject, kind="lightfield", complete=True)[0]["path"]),
                str(background),
                subject,
                size,
                args.ablations,
            )
            for subject in subjects
        ]
        store.close()
        started = time.perf_counter()
        with ProcessPoolExecutor(args.workers) as pool:
            records = [r for subject_records in pool.map(measure_subject, jobs) for r in subject_records]
        results["measure_s"] = round(time.perf_counter() - started, 1)
    results["views_measured"] = len(records)
    results.update(summarise(records))
    results["peak_rss_mb"] = round(peak_rss_mb(), 1)
    print(json.dumps(results))


if __name__ == "__main__":
    main()
