"""Benchmark: the light field morphable model on sim subjects. Prints one JSON object.

    python bench/lfmm.py [--data DIR] [--subjects 1-50] [--held-out 20] [--folds 4] [--size 320x240]
                         [--masks segment|truth] [--flow dis] [--interview average|prototypes] [--workers 2]
                         [--skip-full-build] [--models DIR]
                         [--only-folds 0,1]

1. Captures every subject that has no capture yet in the data root (the built-in default 6x8 sim rig, 640x480), and
   a background capture of the empty rig when --masks segment.
2. Full build: all subjects, all views, at the working size: wall time and peak memory (this process and the largest
   worker), bootstrap iterations.
3. Held-out evaluation: the first --held-out subjects are split into --folds folds; each fold's model is built
   without that fold's subjects ("build without subject k", with the other held-out subjects of the fold also left
   out, so 4 builds instead of 20). For held-out subject k the input is its view number (7 k mod V) (the poses cycle
   through the grid); the 47 other inferred views are compared with its true capture (masked PSNR and SSIM, inside
   the union of the true and inferred masks, subjects on black), with the per-view figures by grid distance from the
   input. Baselines in the same run (given the true pose and the true mask, which the model must find itself): the
   average light field, the nearest prototype by MSE at the input view (its captured views), the input copied to
   every view, the input warped along the average's inter-view flows, sampled the way the matcher samples (weighted
   by the mask, the frame's border continued; `views_from_input` without the model's colour gains). Pose:
   the estimated view against the true one (and the subject-only estimate, before the backdrop's candidates), with
   every miss named. Match time per input, by step, in the evaluation pass and in a second pass over the same inputs
   with the model warm.
4. Diagnostics beside the baselines (not baselines): the paper's synthesis L = (sum b_i T_i) o (sum c_i S_i) with the
   residuals carried (`synthesis="model"`), the same from b and c alone (`transfer_detail=False`: no input pixels),
   the views drawn from the input along the matched person's own correspondence (`correspondence="person"`, the
   shapes fitted over the grid), and baseline 4 with plain bilinear sampling (`warp_along_average`: the mask and
   the image warped separately, the black backdrop mixed into the edge), the issue's first reading of it.
5. The fold models' shape consistency (model.json's "shapes"): the median over neighbouring views of S_i at view k
   carried along the average's correspondence minus S_i at view l, for the per-view flows and the fitted shapes.
   Margins: the model (and the person's-correspondence variant) over the fair baseline (baseline 4) overall and at
   grid distance >= 4; the synthesis from b and c alone over the nearest prototype and the average at every
   distance.

--models DIR keeps the fold models in DIR/fold<k> and reuses one whose training subjects and settings match (for
reruns of the evaluation alone); without it they are built in DATA/bench-models and deleted.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import machine, peak_rss_mb


def ensure_captures(root: Path, subjects: list[int], background: bool, scene: str = "person") -> dict:
    """Capture every subject of `subjects` that has no capture in `root` yet (the sim's `scene`: person, or
    person-b for the second family of faces), and the empty rig's background when `background` and there is none."""
    from capture.store import CaptureStore
    from pipeline.model_store import latest_background, latest_captures

    store = CaptureStore(root)
    made = []
    try:
        for subject in subjects:
            try:
                latest_captures(store, [subject])
            except Exception:
                made.append(subject)
        needs_background = background and latest_background(store) is None
    finally:
        store.close()
    started = time.perf_counter()
    for subject in made:
        command = ["capture", "--subject", str(subject), "--sim-scene", scene, "--data", str(root), "--json"]
        subprocess.run(
            [sys.executable, "-m", "rigctl", *command],
            check=True,
            capture_output=True,
        )
    if needs_background:
        subprocess.run(
            [sys.executable, "-m", "rigctl", "capture", "--background", "--data", str(root), "--json"],
            check=True,
            capture_output=True,
        )
    return {"captured_now": made, "background_captured_now": needs_background, "s": time.perf_counter() - started}


def stats(values) -> dict:
    a = np.asarray([v for v in values if np.isfinite(v)], float)
    if a.size == 0:
        return {}
    return {"mean": round(float(a.mean()), 4), "min": round(float(a.min()), 4), "max": round(float(a.max()), 4)}


def reusable(directory: Path, training: list, settings) -> bool:
    """Whether `directory` holds a finished model of exactly these captures built with these settings."""
    path = directory / "model.json"
    if not path.exists():
        return False
    info = json.loads(path.read_text())
    return (
        info.get("captures") == [c.capture_id for c in training]
        and info.get("size") == list(settings.size)
        and info.get("flow_method") == settings.method
        and info.get("mask_source") == settings.mask_source
        and info.get("interview", "average") == settings.interview
    )


METHODS = ("model", "average", "nearest_prototype", "input_copied", "input_warped")
DIAGNOSTICS = (
    "model_paper_synthesis",
    "model_synthesis_bc_only",
    "model_person_correspondence",
    "input_warped_plain_sampling",
)


def score_input(model, capture, source: str, training: list, size, solver: str, masks: str) -> dict:
    """Match `capture`'s view `source` to `model` and score every other view against the capture's truth, for the
    model, the baselines (METHODS[1:], given the true pose and mask) and the diagnostics (DIAGNOSTICS); the nearest
    prototype is searched among `training` (the model's captures). Returns the match result, its time, the input
    (image, given mask) and rows (method, grid distance from the input, masked PSNR, masked SSIM)."""
    from pipeline.evaluate import masked_psnr, masked_ssim, warp_along_average
    from pipeline.lightfield import load_view, read_image, view_position
    from pipeline.match import match_image
    from pipeline.render import views_from_input

    views = model.views
    mask_source = "truth"  # the truth to compare against; the input itself is segmented by the matcher
    truth = [load_view(capture, v, size, mask_source=mask_source) for v in views]
    raw = read_image(capture.image[source])
    started = time.perf_counter()
    given_mask = None
    if masks == "truth":
        import cv2

        given_mask = cv2.imread(str(capture.truth_mask[source]), cv2.IMREAD_GRAYSCALE) > 127
    result = match_image(model, raw, given_mask, solver=solver)
    match_s = time.perf_counter() - started
    paper = match_image(model, raw, given_mask, solver=solver, synthesis="model")
    bc_only = match_image(model, raw, given_mask, solver=solver, synthesis="model", transfer_detail=False)
    person = match_image(model, raw, given_mask, solver=solver, correspondence="person")
    s_index = views.index(source)
    input_image, input_mask = truth[s_index]
    # nearest prototype by MSE at the input view: its own captured views
    errors = []
    for p in training:
        image_p, mask_p = load_view(p, source, size, mask_source=mask_source)
        errors.append(np.mean((image_p * mask_p[..., None] - input_image * input_mask[..., None]) ** 2))
    nearest = training[int(np.argmin(errors))]
    nearest_views = [load_view(nearest, v, size, mask_source=mask_source) for v in views]
    warped_images, warped_masks = warp_along_average(model, input_image, input_mask, source)
    drawn_images, drawn_masks = views_from_input(model, s_index, input_image, input_mask, result.b, False)
    sr, sc = view_position(source)
    rows = []
    for i, view in enumerate(views):
        if view == source:
            continue
        t_image, t_mask = truth[i]
        candidates = {
            "model": (result.images[i], result.masks[i]),
            "average": (np.asarray(model.average[i]), np.asarray(model.average_mask[i])),
            "nearest_prototype": nearest_views[i],
            "input_copied": (input_image, input_mask),
            "input_warped": (drawn_images[i], drawn_masks[i]),
            "model_paper_synthesis": (paper.images[i], paper.masks[i]),
            "model_synthesis_bc_only": (bc_only.images[i], bc_only.masks[i]),
            "model_person_correspondence": (person.images[i], person.masks[i]),
            "input_warped_plain_sampling": (warped_images[i], warped_masks[i]),
        }
        r, c = view_position(view)
        distance = max(abs(r - sr), abs(c - sc))
        for name, (image, mask) in candidates.items():
            rows.append(
                (name, distance, masked_psnr(t_image, t_mask, image, mask), masked_ssim(t_image, t_mask, image, mask))
            )
    return {"result": result, "match_s": match_s, "raw": raw, "given_mask": given_mask, "rows": rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path("bench-data/lfmm"))
    parser.add_argument("--subjects", default="1-50")
    parser.add_argument("--held-out", type=int, default=20)
    parser.add_argument("--folds", type=int, default=4)
    parser.add_argument("--size", default="320x240")
    parser.add_argument("--masks", default="segment", choices=["segment", "truth"])
    parser.add_argument("--flow", default="dis")
    parser.add_argument("--interview", default="prototypes", choices=["average", "prototypes"])
    parser.add_argument("--solver", default="lm")
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--skip-full-build", action="store_true")
    parser.add_argument("--models", type=Path, default=None, help="keep and reuse fold models here")
    parser.add_argument(
        "--only-folds", default=None, help="evaluate only these folds (e.g. 0,1; reported as held_out.folds_run)"
    )
    args = parser.parse_args()

    from capture.store import CaptureStore
    from pipeline.match import match_image
    from pipeline.model import BuildSettings, LightFieldModel, build_model
    from pipeline.model_store import latest_background, latest_captures, parse_size
    from rig.values import parse_subjects

    subjects = parse_subjects(args.subjects)
    size = parse_size(args.size)
    root = args.data.resolve()
    results: dict = {"benchmark": "lfmm", "machine": machine(), "subjects": len(subjects), "size": list(size)}
    results["captures"] = ensure_captures(root, subjects, args.masks == "segment")
    store = CaptureStore(root)
    captures = latest_captures(store, subjects)
    background = latest_background(store) if args.masks == "segment" else None
    store.close()
    settings = BuildSettings(size=size, method=args.flow, mask_source=args.masks, interview=args.interview)
    keep_models = args.models is not None
    models_dir = args.models.resolve() if keep_models else root / "bench-models"
    if not keep_models:
        shutil.rmtree(models_dir, ignore_errors=True)
    models_dir.mkdir(parents=True, exist_ok=True)

    if not args.skip_full_build:
        t0 = time.perf_counter()
        shutil.rmtree(models_dir / "full", ignore_errors=True)
        full = build_model(captures, models_dir / "full", settings, background=background, workers=args.workers)
        info = LightFieldModel(full).info
        results["full_build"] = {
            "subjects": len(captures),
            "views": len(info["views"]),
            "wall_s": round(time.perf_counter() - t0, 1),
            "target_s": 600,
            "peak_rss_mb_main": round(peak_rss_mb(), 1),
            "peak_rss_mb_largest_worker": round(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024, 1),
            "target_rss_mb": 4096,
            "bootstrap_iterations": stats([v["iterations"] for v in info["bootstrap"]["views"].values()]),
            "bootstrap_all_converged": info["bootstrap"]["all_converged"],
            "pca": info["pca"],
            "timings_s": info["timings_s"],
            "model_bytes": sum(p.stat().st_size for p in full.iterdir()),
        }
        shutil.rmtree(full)

    held = captures[: args.held_out]
    folds = [held[k :: args.folds] for k in range(args.folds)]
    methods, diagnostics = METHODS, DIAGNOSTICS
    consistency = []
    per_method = {m: {"psnr": [], "ssim": []} for m in methods + diagnostics}
    by_distance: dict[int, dict[str, list[float]]] = {}
    poses, poses_by_subject, pose_misses, match_s, low_confidence, build_s = [], [], [], [], 0, []
    match_parts: dict[str, list[float]] = {}
    match_parts_warm: dict[str, list[float]] = {}
    only = None if args.only_folds is None else {int(k) for k in args.only_folds.split(",")}
    for fold_index, fold in enumerate(folds):
        if not fold or (only is not None and fold_index not in only):
            continue
        ids = {c.capture_id for c in fold}
        training = [c for c in captures if c.capture_id not in ids]
        t0 = time.perf_counter()
        directory = models_dir / f"fold{fold_index}"
        if not reusable(directory, training, settings):
            shutil.rmtree(directory, ignore_errors=True)
            build_model(training, directory, settings, background=background, workers=args.workers)
            build_s.append(time.perf_counter() - t0)
        model = LightFieldModel(directory)
        consistency.append(model.info["shapes"]["consistency"])
        views = model.views
        fold_inputs = []
        for capture in fold:
            k = captures.index(capture)
            source = views[(7 * k) % len(views)]
            scored = score_input(model, capture, source, training, size, args.solver, args.masks)
            result = scored["result"]
            match_s.append(scored["match_s"])
            fold_inputs.append((scored["raw"], scored["given_mask"]))
            for key, value in result.timings_s.items():
                match_parts.setdefault(key, []).append(value)
            match_parts.setdefault("pose+flow+solve", []).append(
                result.timings_s["total"] - result.timings_s["synthesis"]
            )
            poses.append(result.view == source)
            by_subject = result.pose_info.get("view_by_subject", result.view)
            poses_by_subject.append(by_subject == source)
            if result.view != source or by_subject != source:
                pose_misses.append(
                    {"subject": capture.subject, "view": source, "estimated": result.view, "by_subject": by_subject}
                )
            low_confidence += int(result.low_confidence)
            for name, distance, psnr, ssim in scored["rows"]:
                per_method[name]["psnr"].append(psnr)
                per_method[name]["ssim"].append(ssim)
                by_distance.setdefault(distance, {m: [] for m in methods + diagnostics})[name].append(psnr)
        # the same matches again, the model now warm (page cache, pose features, plates): what a long-running matcher
        # (the daemon, a batch) sees; the first pass includes reading the model cold
        for raw, given_mask in fold_inputs:
            result = match_image(model, raw, given_mask, solver=args.solver)
            for key, value in result.timings_s.items():
                match_parts_warm.setdefault(key, []).append(value)
            match_parts_warm.setdefault("pose+flow+solve", []).append(
                result.timings_s["total"] - result.timings_s["synthesis"]
            )
        if not keep_models:
            shutil.rmtree(directory)

    summary = {m: {"psnr_db": stats(v["psnr"]), "ssim": stats(v["ssim"])} for m, v in per_method.items()}
    table = {
        str(d): {m: round(float(np.nanmean(v)), 3) for m, v in row.items()} for d, row in sorted(by_distance.items())
    }

    def far(name: str) -> float:
        values = [x for d, row in by_distance.items() if d >= 4 for x in row[name]]
        return round(float(np.nanmean(values)), 3)

    def mean(name: str) -> float:
        return summary[name]["psnr_db"]["mean"]

    targets = {
        "shape_consistency_median_px": {
            "per_view_flows": [c["per_view_flows"]["median_px"] if c else None for c in consistency],
            "fitted": [c["grid"]["median_px"] if c else None for c in consistency],
            "target": 0.3,
        },
        "over_fair_baseline_db": {
            name: {
                "all": round(mean(name) - mean("input_warped"), 3),
                "distance_ge_4": round(far(name) - far("input_warped"), 3),
            }
            for name in ("model", "model_person_correspondence")
        },
        "over_fair_baseline_target_db": {"all": 1.0, "distance_ge_4": 1.5},
        "bc_only_synthesis": {
            "over_nearest_prototype_db": round(mean("model_synthesis_bc_only") - mean("nearest_prototype"), 3),
            "over_nearest_prototype_target_db": 1.0,
            "ahead_of_nearest_and_average_at_every_distance": all(
                row["model_synthesis_bc_only"] > max(row["nearest_prototype"], row["average"]) for row in table.values()
            ),
            "input_drawn_over_bc_only_db": round(mean("model") - mean("model_synthesis_bc_only"), 3),
        },
    }
    model_psnr = summary["model"]["psnr_db"]["mean"]
    model_ssim = summary["model"]["ssim"]["mean"]
    results["held_out"] = {
        "subjects": len(held) if only is None else sum(len(folds[k]) for k in sorted(only)),
        "folds": args.folds,
        "folds_run": sorted(only) if only is not None else list(range(args.folds)),
        "training_subjects_per_model": len(captures) - len(folds[0]),
        "solver": args.solver,
        "masks": args.masks,
        "fold_build_s": [round(s, 1) for s in build_s],
        "methods": {m: summary[m] for m in methods},
        "diagnostics": {m: summary[m] for m in diagnostics},
        "margin_over_best_baseline": {
            "psnr_db": round(model_psnr - max(summary[m]["psnr_db"]["mean"] for m in methods[1:]), 3),
            "ssim": round(model_ssim - max(summary[m]["ssim"]["mean"] for m in methods[1:]), 4),
        },
        "psnr_db_by_grid_distance": table,
        "psnr_db_at_grid_distance_ge_4": {m: far(m) for m in methods + diagnostics},
        "targets": targets,
        "shape_consistency": consistency,
        "pose_correct": round(float(np.mean(poses)), 3),
        "pose_correct_subject_only": round(float(np.mean(poses_by_subject)), 3),
        "pose_misses": pose_misses,
        "pose_target": 0.95,
        "low_confidence_matches": low_confidence,
        "match_s": stats(match_s),
        "match_s_by_step": {k: stats(v) for k, v in match_parts.items()},
        "match_s_by_step_warm": {k: stats(v) for k, v in match_parts_warm.items()},
        "match_target_s": 1.0,
    }
    results["peak_rss_mb"] = round(peak_rss_mb(), 1)
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
