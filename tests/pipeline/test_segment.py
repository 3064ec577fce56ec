"""Automatic segmentation against a background plate, measured on real sim captures against their ground-truth masks."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from capture.plans import background_plan, light_field_plan
from capture.runner import Runner
from capture.store import CaptureStore, depth_from_png, read_manifest
from pipeline.segment import estimate_noise, iou, load_plate_depths, load_plates, segment
from rig.errors import ConfigError, StorageError
from sim.rig import build_sim_rig
from tests.conftest import small_config

# Dark hair and glasses (1), pale skin and no hair against the pale backdrop (2), grey hair: the backdrop's colour
# darkened, which the shadow test must not take for a shadow (9).
SUBJECTS = (1, 2, 9)
SIZE = (320, 240)  # the model's working resolution, captured directly


@pytest.fixture(scope="module")
def captures(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Two background captures of the empty rig (independent noise) and a light field of each subject, with depth."""
    config = small_config(width=SIZE[0], height=SIZE[1], sim={"depth": True})
    store = CaptureStore(tmp_path_factory.mktemp("segment") / "data", durable=False)
    with build_sim_rig(config, "empty") as devices:
        runner = Runner(devices, store)
        backgrounds = [runner.run(background_plan(), None).capture_dir for _ in range(2)]
    subjects = {}
    for subject in SUBJECTS:
        with build_sim_rig(config, "person", subject) as devices:
            subjects[subject] = Runner(devices, store).run(light_field_plan(), subject).capture_dir
    store.close()
    return {"backgrounds": backgrounds, "subjects": subjects, "views": [str(v) for v in config.views]}


def view_files(capture_dir: Path, view: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(image uint8, depth float32 metres, ground-truth mask bool) of one view of frameset 0."""
    entry = read_manifest(capture_dir)["framesets"][0]["views"][view]
    image = cv2.imread(str(capture_dir / entry["path"]))
    depth = depth_from_png(cv2.imread(str(capture_dir / entry["depth"]["path"]), cv2.IMREAD_UNCHANGED))
    truth = cv2.imread(str(capture_dir / f"ground_truth/masks/000/{view}.png"), cv2.IMREAD_GRAYSCALE) > 127
    return image, depth, truth


def measured_ious(captures: dict, with_depth: bool, **options: object) -> dict[tuple[int, str], float]:
    plates = load_plates(captures["backgrounds"][0])
    plate_depths = load_plate_depths(captures["backgrounds"][0]) if with_depth else {}
    result = {}
    for subject, directory in captures["subjects"].items():
        for view in captures["views"]:
            image, depth, truth = view_files(directory, view)
            if with_depth:
                mask = segment(image, plates[view], depth, plate_depth=plate_depths[view], **options)
            else:
                mask = segment(image, plates[view], **options)
            result[subject, view] = iou(mask, truth)
    return result


# Measured on this rig (3 subjects x 6 views, 320x240, seed 0): colour only min 0.9938, mean 0.9951; with depth the
# same (the sim's depth is exact, and at the silhouette colour decides). The bounds leave 0.004: ~65 pixels of a view,
# a ninth of the silhouette's ~580 boundary pixels (~16000 inside).
def test_segmentation_against_the_plate_matches_the_ground_truth_masks(captures: dict) -> None:
    ious = measured_ious(captures, with_depth=False)
    assert min(ious.values()) >= 0.990, sorted(ious.items(), key=lambda item: item[1])[:3]
    assert np.mean(list(ious.values())) >= 0.991


def test_segmentation_with_depth_matches_the_ground_truth_masks(captures: dict) -> None:
    ious = measured_ious(captures, with_depth=True)
    assert min(ious.values()) >= 0.990, sorted(ious.items(), key=lambda item: item[1])[:3]
    assert np.mean(list(ious.values())) >= 0.991


def test_depth_decides_where_colour_cannot(captures: dict) -> None:
    """A part of the subject that looks exactly like the backdrop (camouflage touching the silhouette, so no hole
    filling can save it) is found with depth; a change on the backdrop itself (brighter: no shadow) that colour takes
    for the subject is background when depth puts it at the plate's distance."""
    view = captures["views"][4]
    image, depth, truth = view_files(captures["subjects"][1], view)
    plate = load_plates(captures["backgrounds"][0])[view]
    ys, xs = np.nonzero(truth)
    camouflage = np.zeros_like(truth)
    camouflage[int(ys.mean()) : int(ys.mean()) + 30, int(xs.max()) - 25 :] = True
    camouflage &= truth
    hidden = image.copy()
    hidden[camouflage] = plate[camouflage]
    assert camouflage.sum() > 300
    assert iou(segment(hidden, plate), truth) < 0.98  # measured 0.971
    assert iou(segment(hidden, plate, depth), truth) > 0.985  # measured 0.992 (the plain view: 0.996)

    backdrop_m = np.full(truth.shape, 1.6, np.float32)  # a backdrop the depth camera sees, 1.6 m away
    changed = ~truth & (np.arange(truth.shape[1])[None, :] > int(xs.max()) + 10)
    brighter = image.copy()
    brighter[changed] = np.clip(image[changed] * 1.15, 0, 255).astype(np.uint8)
    seen = np.where(truth, depth, backdrop_m)
    assert iou(segment(brighter, plate), truth) < 0.9  # measured 0.398
    assert iou(segment(brighter, plate, seen, plate_depth=backdrop_m), truth) > 0.99  # measured 0.995


def test_the_empty_rig_against_another_plate_gives_an_empty_mask(captures: dict) -> None:
    """Two exposures of the empty rig differ by sensor noise only: nothing is foreground, with or without depth."""
    first, second = (load_plates(directory) for directory in captures["backgrounds"])
    depths = load_plate_depths(captures["backgrounds"][1])
    for view in captures["views"]:
        assert not np.array_equal(first[view], second[view])  # independent noise, not the same frame twice
        assert not segment(second[view], first[view]).any()
        assert not segment(second[view], first[view], depths[view]).any()


def test_a_shadow_on_the_backdrop_is_not_the_subject(captures: dict) -> None:
    """A soft shadow (the backdrop at 55 %, no change of chroma) beside the subject stays background; without the
    shadow test it would be taken for part of the subject."""
    view = captures["views"][0]
    image, _, truth = view_files(captures["subjects"][2], view)
    plate = load_plates(captures["backgrounds"][0])[view]
    h, w = truth.shape
    shadow = np.zeros((h, w), np.float32)
    ys, xs = np.nonzero(truth)
    cv2.ellipse(shadow, (int(xs.max()), int(ys.mean())), (w // 6, h // 3), 0, 0, 360, 1.0, -1)
    shadow = cv2.GaussianBlur(shadow, (0, 0), 4.0) * ~truth  # on the backdrop only, touching the silhouette
    assert shadow.sum() > 0.3 * truth.sum()
    shaded = np.clip(image * (1.0 - 0.45 * shadow[:, :, None]) + 0.5, 0, 255).astype(np.uint8)
    # Measured: 0.9955 without the shadow, 0.9921 with it (the subject's shaded edge next to the shadow is the one
    # place the two look alike), 0.617 with the shadow test off.
    assert iou(segment(image, plate), truth) - iou(segment(shaded, plate), truth) < 0.006
    assert iou(segment(shaded, plate, shadows=False), truth) < 0.9


def test_a_faint_subject_below_the_per_pixel_noise_is_found() -> None:
    """A disc 1.5 sigma (of the difference's noise) from the backdrop in each channel: invisible pixel by pixel
    (its chi-square rarely exceeds the threshold), found by the blurred test, whose noise is 0.28 of a pixel's."""
    rng = np.random.default_rng(7)
    h, w, noise = 240, 320, 2.0 / 255  # per image, so the difference has sqrt(2) * noise
    backdrop = np.full((h, w, 3), (0.8, 0.78, 0.74), np.float32)
    truth = np.zeros((h, w), np.uint8)
    cv2.circle(truth, (160, 120), 50, 1, -1)
    truth = truth.astype(bool)
    offset = 1.5 * np.sqrt(2) * noise
    image = backdrop + truth[:, :, None] * np.float32(offset) + rng.normal(0, noise, (h, w, 3)).astype(np.float32)
    plate = backdrop + rng.normal(0, noise, (h, w, 3)).astype(np.float32)
    assert iou(segment(image, plate), truth) > 0.9
    assert not segment(plate + rng.normal(0, noise, (h, w, 3)).astype(np.float32), plate).any()


def test_uint8_and_float_inputs_give_the_same_mask(captures: dict) -> None:
    view = captures["views"][1]
    image, _, _ = view_files(captures["subjects"][1], view)
    plate = load_plates(captures["backgrounds"][0])[view]
    as_float = segment(image.astype(np.float32) / 255, plate.astype(np.float32) / 255)
    np.testing.assert_array_equal(segment(image, plate), as_float)


def test_the_noise_estimate_is_robust_to_edges() -> None:
    """Immerkaer's operator with a median: on a smooth ramp the noise within 3 % (the estimate's standard error here
    is ~1 %); with a tenth of the pixels on sharp oblique edges, only as much too high as a median of a mixture with
    that many outliers must be (~13 %), within 5 % — a mean of |response| would be off many times over."""
    from scipy.stats import norm

    from pipeline.segment import _NOISE_KERNEL

    rng = np.random.default_rng(3)
    h, w, sigma = 240, 320, np.array([0.010, 0.015, 0.020])
    ramp = np.broadcast_to(np.linspace(0.2, 0.8, w, dtype=np.float32)[None, :, None], (h, w, 3))
    noise = rng.normal(0, sigma, (h, w, 3)).astype(np.float32)
    np.testing.assert_allclose(estimate_noise(ramp + noise), sigma, rtol=0.03)
    ys, xs = np.mgrid[0:h, 0:w]
    stripes = (((ys + xs) // 8) % 2).astype(np.float32) * np.float32(0.3) * (xs < w // 5)  # diagonal, left fifth
    edges = ramp + stripes[:, :, None]
    response = cv2.filter2D(edges[:, :, 0], cv2.CV_32F, _NOISE_KERNEL)[1:-1, 1:-1]
    outliers = float(np.mean(np.abs(response) > 1e-4))
    assert 0.08 < outliers < 0.12
    # The median of |noise| then sits at the clean distribution's 0.5 / (1 - outliers) quantile.
    expected = norm.ppf((1 + 0.5 / (1 - outliers)) / 2) / norm.ppf(0.75)
    np.testing.assert_allclose(estimate_noise(edges + noise) / sigma, expected, rtol=0.05)


def test_a_size_mismatch_names_both_sizes() -> None:
    with pytest.raises(ConfigError, match=r"320x240.*160x120"):
        segment(np.zeros((240, 320, 3), np.uint8), np.zeros((120, 160, 3), np.uint8))
    with pytest.raises(ConfigError, match=r"depth image is 160x120.*320x240"):
        segment(np.zeros((240, 320, 3), np.uint8), np.zeros((240, 320, 3), np.uint8), np.zeros((120, 160), np.float32))
    with pytest.raises(ConfigError, match="BGR"):
        segment(np.zeros((240, 320), np.uint8), np.zeros((240, 320), np.uint8))


def test_iou() -> None:
    a = np.zeros((10, 10), bool)
    b = a.copy()
    assert iou(a, b) == 1.0  # both empty: they agree
    a[:5] = True
    b[:, :5] = True
    assert iou(a, a) == 1.0 and iou(a, b) == pytest.approx(25 / 75) and iou(a, ~a) == 0.0
    with pytest.raises(ConfigError, match=r"\(10, 10\) and \(5, 5\)"):
        iou(a, np.zeros((5, 5), bool))


def test_load_plates_reads_a_complete_background_capture_only(captures: dict, tmp_path: Path) -> None:
    plates = load_plates(captures["backgrounds"][0])
    assert sorted(plates) == sorted(captures["views"])
    assert all(p.shape == (SIZE[1], SIZE[0], 3) and p.dtype == np.uint8 for p in plates.values())
    depths = load_plate_depths(captures["backgrounds"][0])
    assert sorted(depths) == sorted(captures["views"]) and all(not d.any() for d in depths.values())  # no surface
    with pytest.raises(ConfigError, match="not a background capture"):
        load_plates(captures["subjects"][1])
    with pytest.raises(ConfigError, match=r"no frameset 3 \(it has \[0\]\)"):
        load_plates(captures["backgrounds"][0], frameset=3)
    store = CaptureStore(tmp_path / "data", durable=False)
    unfinished = store.begin(None, "background", "sim", {})
    with pytest.raises(StorageError, match="incomplete"):
        load_plates(unfinished.directory)
    store.close()


@pytest.mark.parametrize("dof", [1, 2, 3, 4, 5])
def test_chi2_quantile_equals_scipys(dof: int) -> None:
    """pipeline.segment's own chi-square quantile (importing scipy.stats cost a `rig match` up to 1.3 s) against
    scipy.stats.chi2.isf, and the median threshold against scipy's binomial tail solved by brentq."""
    from scipy.optimize import brentq
    from scipy.stats import binom, chi2

    from pipeline.segment import _median_chi2_quantile, chi2_quantile

    for p in (1e-12, 1e-6, 1e-3, 0.05, 0.5, 0.99):
        assert chi2_quantile(p, dof) == pytest.approx(chi2.isf(p, dof), rel=1e-11)
    q = brentq(lambda x: binom.sf(12, 25, x) - 1e-4, 1e-12, 0.5)
    assert _median_chi2_quantile(1e-4, dof, 25) == pytest.approx(chi2.isf(q, dof), rel=1e-9)
    with pytest.raises(ValueError, match="0 < false_alarm < 1"):
        chi2_quantile(0.0, dof)
