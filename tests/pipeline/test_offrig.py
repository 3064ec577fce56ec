"""Matching photos that no rig camera took (`rig match` on `sim.offrig` photos): a camera between the grid positions,
farther, another lens, another backdrop (a colour, a textured wall), another exposure; the pose against the photo's
truth, the segmentation match.json names, the low-confidence flag, the inferred views against the person's true
views. A 2x3 sim rig at 160x120 with five people in the model and a sixth as the photos' person."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture.store import CaptureStore
from pipeline.backdrop import fit_plain_backdrop, unclipped_noise
from pipeline.evaluate import masked_psnr
from pipeline.lightfield import load_view, resize_mask
from pipeline.model import BuildSettings, LightFieldModel, build_model
from pipeline.model_store import latest_background, latest_captures
from pipeline.segment import iou, segment
from rig.config import load_config
from rigctl.commands.capture import run_capture
from sim.offrig import GridPose, pattern_backdrop, render_photo, write_photo
from sim.scenes import make_scene
from tests.pipeline.test_model import RIG_TOML, SIZE, TRAINING  # the same 2x3 rig at 160x120, five people

PERSON = 6
OTHER_BACKDROP = (0.55, 0.68, 0.82)  # the example: the same camera gave r1c0, confidently, at 14.5 dB


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> dict:
    root = tmp_path_factory.mktemp("offrig")
    data = root / "data"
    rig_file = root / "rig.toml"
    rig_file.write_text(RIG_TOML)
    for subject in [*TRAINING, PERSON]:
        run_capture(subject, data, rig_file, None, "person", None)
    run_capture(None, data, rig_file, None, "person", None, background=True)
    store = CaptureStore(data)
    try:
        captures, person = latest_captures(store, TRAINING), latest_captures(store, [PERSON])[0]
        background = latest_background(store)
    finally:
        store.close()
    directory = build_model(captures, data / "models" / "m", BuildSettings(size=SIZE), background=background, workers=2)
    return {"root": root, "config": load_config(rig_file), "model": LightFieldModel(directory), "person": person}


def photo_file(rig: dict, name: str, camera, **options) -> tuple[Path, dict]:
    photo = render_photo(rig["config"], make_scene("person", PERSON), camera, seed=PERSON, **options)
    path = rig["root"] / "photos" / f"{name}.png"
    write_photo(photo, path)
    return path, photo.truth


def rig_match(rig: dict, path: Path, name: str) -> dict:
    from tests.rig_command import rig_json

    out = rig["root"] / "matches" / name
    summary = rig_json("match", str(path), "--model", str(rig["model"].directory), "--out", str(out), cwd=rig["root"])
    document = json.loads((out / "match.json").read_text())
    assert summary["low_confidence"] == document["low_confidence"]
    document["out"] = out
    return document


def pose_error(document: dict, truth: dict) -> float:
    if truth["grid_pose"]:
        row, col = truth["grid_pose"]["row"], truth["grid_pose"]["col"]
    else:
        row, col = (int(v) for v in truth["view"][1:].split("c"))
    return float(np.hypot(document["pose"]["row"] - row, document["pose"]["col"] - col))


def views_psnr(rig: dict, document: dict, skip: str) -> float:
    """Mean masked PSNR of the written views against the person's true views (all but `skip`)."""
    scores = []
    for view in rig["model"].views:
        if view == skip:
            continue
        image = cv2.imread(str(document["out"] / "views" / f"{view}.png")).astype(np.float32) / 255
        mask = cv2.imread(str(document["out"] / "views" / f"{view}.mask.png"), cv2.IMREAD_GRAYSCALE) > 127
        truth, true_mask = load_view(rig["person"], view, SIZE, mask_source="truth")
        scores.append(masked_psnr(truth, true_mask, image, mask))
    return float(np.mean(scores))


def test_a_plain_backdrop_is_fitted_and_a_textured_one_is_not(rig: dict) -> None:
    """The fitted surface of a plain backdrop explains the free border to the noise and segments like the plate."""
    model = rig["model"]
    union = np.asarray(model.average_mask).any(axis=0)
    for backdrop, exposure in ((None, 1.0), (OTHER_BACKDROP, 1.0), (None, 0.7)):
        photo = render_photo(rig["config"], make_scene("person", PERSON), "r1c1", backdrop=backdrop, exposure=exposure)
        free = ~cv2.resize(cv2.dilate(union.astype(np.uint8), np.ones((25, 25), np.uint8)), (160, 120)).astype(bool)
        fitted = fit_plain_backdrop(photo.image, free)
        assert fitted.plain and fitted.explained > 0.97, (backdrop, exposure, fitted.explained)
        mask = segment(photo.image, fitted.plate, image_noise=unclipped_noise(photo.image))
        # measured 0.985-0.99 at 160x120 (the silhouette's band of mixed pixels is most of what is left)
        assert iou(resize_mask(mask, SIZE), resize_mask(photo.mask, SIZE)) > 0.97
    textured = render_photo(rig["config"], make_scene("person", PERSON), "r1c1", backdrop=pattern_backdrop(1))
    assert not fit_plain_backdrop(textured.image, free).plain


CASES = {
    "on_grid": ("r1c1", {}),
    "between_columns": (GridPose(0, 1.5), {}),
    "between_4": (GridPose(0.5, 0.5), {}),
    "farther": (GridPose(1, 1, distance_scale=1.25), {}),
    "longer_lens": (GridPose(1, 1, focal_scale=1.3), {}),
    "backdrop_colour": ("r1c1", {"backdrop": OTHER_BACKDROP}),
    "backdrop_pattern": ("r1c1", {"backdrop": pattern_backdrop(1)}),
    "exposure_0.7": ("r1c1", {"exposure": 0.7}),
    "exposure_1.3": ("r1c1", {"exposure": 1.3}),
}
# pose error within the target (grid spacings); measured 0.02-0.17 on this rig for every case but the
# textured wall (whose GrabCut outline leads the pose astray: 1.2, flagged)
POSE_TARGET = 0.25


@pytest.fixture(scope="module")
def matched(rig: dict) -> dict:
    """Every case through `rig match` (real subprocesses): case -> (match.json, the photo's truth, views PSNR,
    the average light field's PSNR on the same views)."""
    model = rig["model"]
    average = []
    for index, view in enumerate(model.views):
        if view != "r1c1":
            truth, true_mask = load_view(rig["person"], view, SIZE, mask_source="truth")
            average.append(masked_psnr(truth, true_mask, model.average[index], model.average_mask[index]))
    out = {}
    for name, (camera, options) in CASES.items():
        path, truth = photo_file(rig, name, camera, **options)
        document = rig_match(rig, path, name)
        out[name] = (document, truth, views_psnr(rig, document, "r1c1"), float(np.mean(average)))
    return out


def test_a_rig_camera_is_pinned_by_its_plate(matched: dict) -> None:
    document = matched["on_grid"][0]
    assert document["pose"]["view"] == "r1c1" and document["pose"]["segmentation"] == "plate"
    assert document["pose"]["backdrop_views"] == ["r1c1"] and not document["low_confidence"], document["reasons"]


@pytest.mark.parametrize(
    "case",
    ["between_columns", "between_4", "farther", "longer_lens", "backdrop_colour", "exposure_0.7", "exposure_1.3"],
)
def test_an_off_rig_photo_gets_a_continuous_pose_and_is_flagged(matched: dict, case: str) -> None:
    document, truth, _, _ = matched[case]
    pose = document["pose"]
    assert pose["backdrop_views"] is None and pose["refined"]
    assert pose_error(document, truth) <= POSE_TARGET, (case, pose)
    # no plate pins it: never a silent guess
    assert document["low_confidence"] and any("no background plate fits" in r for r in document["reasons"])


@pytest.mark.parametrize(
    "case",
    [
        "between_columns",
        "between_4",
        "farther",
        "longer_lens",
        "backdrop_colour",
        "exposure_0.7",
        pytest.param(
            "exposure_1.3",
            marks=pytest.mark.xfail(
                strict=True,
                reason="measured 17.8 dB, 1.6 above the average: at 160x120 the +30 % photo's backdrop is clipped "
                "in one channel, the polynomial backdrop explains 0.88 of the border (< 0.9), GrabCut takes over "
                "and its outline is wide; at 640x480 the same fit explains 0.996+ (docs/pipeline.md)",
            ),
        ),
    ],
)
def test_the_inferred_views_beat_the_average_light_field(matched: dict, case: str) -> None:
    """Measured 5.0-8.6 dB above the average light field's views on this rig (the issue's report for the other
    backdrop: 14.5 dB, 2 dB below them); the on-grid input of the same person gives 24.6 dB."""
    _, _, psnr, average = matched[case]
    assert psnr > average + 4, (case, psnr, average)


def test_the_segmentation_and_exposure_are_named(matched: dict) -> None:
    pose = {case: matched[case][0]["pose"] for case in CASES}
    for case in ("between_columns", "between_4", "farther", "longer_lens", "exposure_0.7"):
        assert pose[case]["segmentation"] == "fitted backdrop" and pose[case]["backdrop"]["kind"] == "rig", case
    assert pose["backdrop_colour"]["segmentation"] == "fitted backdrop"
    assert pose["backdrop_colour"]["backdrop"]["kind"] == "plain" and pose["backdrop_colour"]["exposure"] is None
    assert pose["backdrop_pattern"]["segmentation"] == "grabcut"
    assert pose["backdrop_pattern"]["backdrop"]["kind"] == "textured"
    assert abs(pose["exposure_0.7"]["exposure"] - 0.7) < 0.02


@pytest.mark.parametrize(
    ("case", "focal"),
    [
        pytest.param(
            "farther",
            1.0,
            marks=pytest.mark.xfail(
                strict=True,
                reason="measured 0.840 against 0.780-0.793: 25 % farther, the neck's cut end and more of the "
                "shoulders' absence enter the frame, and the one similarity fits the outline there, not the face",
            ),
        ),
        ("longer_lens", 1.3),
    ],
)
def test_the_scale_is_the_subjects_size_in_the_photo(rig: dict, matched: dict, case: str, focal: float) -> None:
    """The subject's size against the rig's view. A point at depth Z from the rig camera is Z + shift from a
    camera moved back by `shift` along its axis, so its image is focal_scale x Z / (Z + shift) as large: over the
    face's depths (5th to 95th percentile of the sim's true depth) a range the similarity's one scale must fall in,
    to a pixel of the 60 px wide head at 160x120 (1.7 %)."""
    scene = make_scene("person", PERSON)
    depth = render_photo(rig["config"], scene, "r1c1", noise=False).depth
    near, far = np.percentile(depth[depth > 0], [5, 95])
    photo = render_photo(rig["config"], scene, CASES[case][0], noise=False)
    shift = np.median(photo.depth[photo.depth > 0]) - np.median(depth[depth > 0])
    low, high = sorted((focal * near / (near + shift), focal * far / (far + shift)))
    scale = matched[case][0]["pose"]["scale"]
    assert low * 0.983 <= scale <= high * 1.017, (case, scale, low, high)
