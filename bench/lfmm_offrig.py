"""Matching photos that no rig camera took (docs/pipeline.md, "Photos from other cameras"): per held-out person and
case — the rig camera itself (on-grid), between two columns, between four cameras, 25 % farther, a 1.3x longer lens,
another plain backdrop, a textured wall, exposure 0.7 and 1.3 — the pose error in grid spacings against the photo's
truth, low_confidence and its reasons, the segmentation used, and the inferred views' masked PSNR against the
person's true rig views (every view but the base camera's), also relative to the on-grid input of the same person.

    python bench/lfmm_offrig.py --model /work/lfmm/models/offrig --data /work/lfmm/data --subjects 1-5

Prints one JSON object (the figures and the machine)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from machine import machine, peak_rss_mb

OTHER_BACKDROP = (0.55, 0.68, 0.82)  # the example
CASES = (
    "on_grid",
    "between_columns",
    "between_4",
    "farther",
    "longer_lens",
    "backdrop_colour",
    "backdrop_pattern",
    "exposure_0.7",
    "exposure_1.3",
)


def base_view(subject: int, grid: tuple[int, int]) -> tuple[int, int]:
    """The person's base camera (row, col): spread over the grid, half a spacing inside it on both axes."""
    rows, cols = grid
    return (subject * 2 + 1) % (rows - 1), (subject * 3 + 2) % (cols - 1)


def case_camera(case: str, row: int, col: int) -> tuple[object, dict]:
    """(camera, render_photo keyword arguments) of a case around base camera (row, col)."""
    from sim.offrig import GridPose, pattern_backdrop

    view = f"r{row}c{col}"
    return {
        "on_grid": (view, {}),
        "between_columns": (GridPose(row, col + 0.5), {}),
        "between_4": (GridPose(row + 0.5, col + 0.5), {}),
        "farther": (GridPose(row, col, distance_scale=1.25), {}),
        "longer_lens": (GridPose(row, col, focal_scale=1.3), {}),
        "backdrop_colour": (view, {"backdrop": OTHER_BACKDROP}),
        "backdrop_pattern": (view, {"backdrop": pattern_backdrop(1)}),
        "exposure_0.7": (view, {"exposure": 0.7}),
        "exposure_1.3": (view, {"exposure": 1.3}),
    }[case]


def pose_error(result_position: dict | None, view: str, truth: dict) -> float:
    """Grid spacings between the matched pose and the photo's true (row, col)."""
    from pipeline.lightfield import view_position

    if truth.get("grid_pose"):
        true_row, true_col = truth["grid_pose"]["row"], truth["grid_pose"]["col"]
    else:
        true_row, true_col = view_position(truth["view"])
    if result_position is not None:
        row, col = result_position["row"], result_position["col"]
    else:
        row, col = view_position(view)
    return float(np.hypot(row - true_row, col - true_col))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", required=True, type=Path)
    parser.add_argument("--data", required=True, type=Path, help="data root with the held-out people's captures")
    parser.add_argument("--subjects", default="1-5", help="the photos' people (not in the model)")
    parser.add_argument("--cases", default=",".join(CASES))
    args = parser.parse_args()

    from capture.store import CaptureStore
    from pipeline.evaluate import masked_psnr
    from pipeline.lightfield import load_view
    from pipeline.match import match_image
    from pipeline.model import LightFieldModel
    from pipeline.model_store import latest_captures
    from rig.config import RigConfig
    from rig.values import parse_subjects
    from sim.offrig import render_photo
    from sim.scenes import make_scene

    model = LightFieldModel(args.model)
    subjects = parse_subjects(args.subjects)
    overlap = sorted(set(subjects) & set(model.subjects))
    if overlap:
        raise SystemExit(f"subjects {overlap} are in the model; choose held-out people")
    cases = args.cases.split(",")
    config = RigConfig()
    store = CaptureStore(args.data)
    try:
        captures = dict(zip(subjects, latest_captures(store, subjects), strict=True))
    finally:
        store.close()
    rows: list[dict] = []
    for subject in subjects:
        scene = make_scene("person", subject)
        row, col = base_view(subject, model.grid)
        base = f"r{row}c{col}"
        truth_views = {v: load_view(captures[subject], v, model.size, mask_source="truth") for v in model.views}
        on_grid_psnr = None
        for case in cases:
            camera, options = case_camera(case, row, col)
            photo = render_photo(config, scene, camera, seed=subject, **options)
            started = time.perf_counter()
            result = match_image(model, photo.image)
            elapsed = time.perf_counter() - started
            scores = [
                masked_psnr(*truth_views[v], result.images[i], result.masks[i])
                for i, v in enumerate(model.views)
                if v != base
            ]
            psnr = float(np.mean(scores))
            if case == "on_grid":
                on_grid_psnr = psnr
            position = result.position
            rows.append(
                {
                    "subject": subject,
                    "case": case,
                    "base_view": base,
                    "truth": photo.truth["grid_pose"] or photo.truth["view"],
                    "view": result.view,
                    "row": None if position is None else position["row"],
                    "col": None if position is None else position["col"],
                    "scale": None if position is None else position.get("scale"),
                    "pose_error": round(pose_error(position, result.view, photo.truth), 3),
                    "low_confidence": result.low_confidence,
                    "reasons": result.reasons,
                    "segmentation": result.pose_info.get("segmentation"),
                    "backdrop": (result.pose_info.get("backdrop") or {}).get("kind"),
                    "psnr_db": round(psnr, 2),
                    "psnr_vs_on_grid_db": None if on_grid_psnr is None else round(psnr - on_grid_psnr, 2),
                    "match_s": round(elapsed, 2),
                }
            )
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    summary = {}
    for case in cases:
        chosen = [r for r in rows if r["case"] == case]
        errors = [r["pose_error"] for r in chosen]
        deltas = [r["psnr_vs_on_grid_db"] for r in chosen if r["psnr_vs_on_grid_db"] is not None]
        summary[case] = {
            "pose_error_mean": round(float(np.mean(errors)), 3),
            "pose_error_max": round(float(np.max(errors)), 3),
            "pose_within_0.25": sum(e <= 0.25 for e in errors),
            "low_confidence": sum(r["low_confidence"] for r in chosen),
            "wrong_and_confident": sum(
                e > 0.25 and not r["low_confidence"] for e, r in zip(errors, chosen, strict=True)
            ),
            "psnr_db_mean": round(float(np.mean([r["psnr_db"] for r in chosen])), 2),
            "psnr_vs_on_grid_db_mean": round(float(np.mean(deltas)), 2) if deltas else None,
            "segmentation": sorted({str(r["segmentation"]) for r in chosen}),
            "people": len(chosen),
        }
    print(
        json.dumps(
            {
                "benchmark": "lfmm_offrig",
                "machine": machine(),
                "model": str(args.model),
                "model_subjects": model.subjects,
                "size": list(model.size),
                "subjects": subjects,
                "summary": summary,
                "cases": rows,
                "peak_rss_mb": round(peak_rss_mb(), 1),
            }
        )
    )


if __name__ == "__main__":
    main()
