"""The light field morphable model on faces it was not designed on (issue 19, item 5). Prints one JSON object.

    python bench/lfmm_family_b.py --data DIR --model DIR [--b-data DIR] [--b-subjects 1-10] [--a-subjects 51-60]

The model (built from `sim.heads` people, the `person` scene, e.g. bench/lfmm_scale.py's DATA/scale-models/50) is
matched, in one run, to
- family A: held-out `person` subjects the model was not built from (--a-subjects, captured in --data), and
- family B: `person-b` subjects (`sim.faces_b`: no shared template, an implicit skin meshed by marching cubes,
  texture-mapped skin, volumetric hair, earrings; captured in --b-data with the same rig and backdrop),
each input being its view (7 k mod 48), scored as bench/lfmm.py scores its held-out people (`score_input`): the
model against the average light field, the nearest prototype (among the model's own captures), the input copied and
the input warped along the average's flows (the fair baseline), given the true pose and mask; the model finds both
itself. Per family: mean masked PSNR / SSIM per method, the PSNR by grid distance, the model's margin over each
baseline overall and at distance >= 4, the pose found, the low-confidence flags.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from lfmm import DIAGNOSTICS, METHODS, ensure_captures, score_input, stats  # noqa: E402
from machine import machine  # noqa: E402


def evaluate(model, captures: list, training: list, size, solver: str) -> dict:
    views = model.views
    names = METHODS + DIAGNOSTICS
    psnr: dict[str, list[float]] = {m: [] for m in names}
    ssim: dict[str, list[float]] = {m: [] for m in names}
    by_distance: dict[int, dict[str, list[float]]] = {}
    poses, misses, low, match_s = [], [], 0, []
    for capture in captures:
        source = views[(7 * capture.subject) % len(views)]
        scored = score_input(model, capture, source, training, size, solver, "segment")
        result = scored["result"]
        match_s.append(scored["match_s"])
        poses.append(result.view == source)
        if result.view != source:
            misses.append({"subject": capture.subject, "view": source, "estimated": result.view})
        low += int(result.low_confidence)
        for name, distance, p, s in scored["rows"]:
            psnr[name].append(p)
            ssim[name].append(s)
            by_distance.setdefault(distance, {m: [] for m in names})[name].append(p)
        print(
            json.dumps({"subject": capture.subject, "view": source, "found": result.view}),
            file=sys.stderr,
            flush=True,
        )

    def mean(values: list[float]) -> float:
        return round(float(np.nanmean(values)), 3)

    far = {m: mean([x for d, row in by_distance.items() if d >= 4 for x in row[m]]) for m in names}
    means = {m: mean(psnr[m]) for m in names}
    return {
        "subjects": [c.subject for c in captures],
        "methods": {m: {"psnr_db": stats(psnr[m]), "ssim": stats(ssim[m])} for m in METHODS},
        "diagnostics": {m: {"psnr_db": stats(psnr[m]), "ssim": stats(ssim[m])} for m in DIAGNOSTICS},
        "psnr_db_by_grid_distance": {
            str(d): {m: mean(v) for m, v in row.items()} for d, row in sorted(by_distance.items())
        },
        "model_over_baseline_db": {
            m: {"all": round(means["model"] - means[m], 3), "distance_ge_4": round(far["model"] - far[m], 3)}
            for m in METHODS[1:]
        },
        "model_beats_every_baseline": all(means["model"] > means[m] for m in METHODS[1:]),
        "model_beats_every_baseline_at_every_distance": all(
            mean(row["model"]) > max(mean(row[m]) for m in METHODS[1:]) for row in by_distance.values()
        ),
        "pose_correct": round(float(np.mean(poses)), 3),
        "pose_misses": misses,
        "low_confidence_matches": low,
        "match_s": stats(match_s),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path("bench-data/lfmm"), help="family A's data root")
    parser.add_argument("--model", type=Path, required=True, help="a model built from family A (person) subjects")
    parser.add_argument("--b-data", type=Path, default=None, help="family B's data root (default DATA-b)")
    parser.add_argument("--b-subjects", default="1-10")
    parser.add_argument("--a-subjects", default="51-60", help="held-out family-A subjects (not in the model)")
    parser.add_argument("--solver", default="lm")
    args = parser.parse_args()

    from capture.store import CaptureStore
    from pipeline.model import LightFieldModel
    from pipeline.model_store import latest_captures
    from rig.values import parse_subjects

    root = args.data.resolve()
    b_root = (args.b_data or root.with_name(root.name + "-b")).resolve()
    model = LightFieldModel(args.model.resolve())
    size = tuple(model.info["size"])
    a_subjects, b_subjects = parse_subjects(args.a_subjects), parse_subjects(args.b_subjects)
    trained = model.info["subjects"]
    if set(a_subjects) & set(trained):
        raise SystemExit(f"--a-subjects {args.a_subjects}: {sorted(set(a_subjects) & set(trained))} are in the model")
    results: dict = {"benchmark": "lfmm_family_b", "machine": machine(), "model": str(args.model), "size": size}
    started = time.perf_counter()
    results["captured_now"] = {
        "a": ensure_captures(root, a_subjects, True)["captured_now"],
        "b": ensure_captures(b_root, b_subjects, True, scene="person-b")["captured_now"],
    }
    store = CaptureStore(root)
    try:
        training = latest_captures(store, trained)
        family_a = latest_captures(store, a_subjects)
    finally:
        store.close()
    if [c.capture_id for c in training] != model.info["captures"]:
        raise SystemExit(f"{args.model}: its captures are not the newest of subjects {trained} in {root}")
    store = CaptureStore(b_root)
    try:
        family_b = latest_captures(store, b_subjects)
    finally:
        store.close()
    results["family_a_held_out"] = evaluate(model, family_a, training, size, args.solver)
    results["family_b"] = evaluate(model, family_b, training, size, args.solver)
    results["wall_s"] = round(time.perf_counter() - started, 1)
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
