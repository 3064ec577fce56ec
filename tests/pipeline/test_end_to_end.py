"""capture -> calibrate -> model -> match on a small sim rig, through the `rig` command as an operator runs it."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from pipeline.evaluate import masked_psnr
from pipeline.lightfield import capture_views, load_view
from pipeline.model import LightFieldModel
from tests.rig_command import rig_json as rig

RIG = """
[rig]
name = "e2e"
rows = 2
cols = 3
[cameras]
width = 640
height = 480
[sim]
column_spacing_m = 0.08
row_spacing_m = 0.08
"""


def test_capture_calibrate_model_match(tmp_path: Path, clean_env) -> None:
    config = tmp_path / "rig.toml"
    config.write_text(RIG)
    common = ("--rig", str(config))
    board = rig("calibrate", "capture", *common, "--poses", "8", cwd=tmp_path)
    solved = rig("calibrate", "solve", board["capture_dir"], cwd=tmp_path)
    # recovered vs true: the cameras and the per-camera colour response
    assert solved["rms_px"] < 0.3 and solved["vs_ground_truth"]["max_focal_error_percent"] < 1.0, solved
    calibration = json.loads((Path(solved["calibration_dir"]) / "calibration.json").read_text())
    colors = calibration["color"]["cameras"]
    # at this exposure the blue of r0c1 clips on the board's white squares: that camera is named and left
    # uncorrected, the others are corrected
    assert len(colors) >= 5 and set(calibration["color"].get("uncorrected", [])) == {
        f"r{r}c{c}" for r in range(2) for c in range(3)
    } - set(colors)

    rig("capture", "--background", *common, cwd=tmp_path)
    captures = {s: rig("capture", "--subject", str(s), *common, cwd=tmp_path)["capture_dir"] for s in range(1, 6)}
    built = rig("model", "build", "--subjects", "1-4", "--size", "160x120", "--workers", "2", cwd=tmp_path)
    model = LightFieldModel(built["model_dir"])
    assert model.info["color_corrected"] and model.info["calibration_id"] == Path(solved["calibration_dir"]).name
    assert model.info["background_capture"] and model.info["bootstrap"]["all_converged"]

    # the colour correction makes the cameras agree: the held-out person's mean colour varies across the views
    # less than half as much once corrected
    person = capture_views(captures[5])

    def mean_colour(view: str, color: dict | None) -> np.ndarray:
        image, mask = load_view(person, view, (160, 120), color, mask_source="truth")
        return image[mask].mean(axis=0)

    raw = [mean_colour(v, None) for v in model.views if v in colors]
    corrected = [mean_colour(v, colors[v]) for v in model.views if v in colors]
    assert np.std(corrected, axis=0).max() < 0.5 * np.std(raw, axis=0).max(), (raw, corrected)

    out = tmp_path / "match"
    matched = rig("match", str(person.image["r0c1"]), "--model", built["model_dir"], "--out", str(out), cwd=tmp_path)
    assert matched["pose"]["view"] == "r0c1" and not matched["low_confidence"], matched
    gains = []
    for index, view in enumerate(model.views):
        if view == "r0c1":
            continue
        truth, mask = load_view(person, view, (160, 120), colors.get(view), mask_source="truth")
        inferred = cv2.imread(str(out / "views" / f"{view}.png")).astype(np.float32) / 255
        inferred_mask = cv2.imread(str(out / "views" / f"{view}.mask.png"), cv2.IMREAD_GRAYSCALE) > 127
        gains.append(
            masked_psnr(truth, mask, inferred, inferred_mask)
            - masked_psnr(truth, mask, model.average[index], model.average_mask[index])
        )
    assert min(gains) > 3, gains
