"""The light field morphable model end to end on real sim captures: build (bootstrap per view), model directory,
match a held-out person, infer every view; the dask path; bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture.store import CaptureStore
from pipeline.evaluate import masked_psnr, true_correspondence, warp_along_average
from pipeline.lightfield import capture_views, load_view
from pipeline.match import match_image, prepare_image
from pipeline.model import BuildSettings, LightFieldModel, build_model
from pipeline.model_store import latest_background, latest_captures
from pipeline.pose import camera_candidates
from pipeline.render import view_colour_gain, views_from_input
from rig.errors import ConfigError, ModelError, StorageError
from rig.values import parse_subjects
from rigctl.commands.capture import run_capture

SIZE = (160, 120)
RIG_TOML = """
[rig]
name = "model-test"
rows = 2
cols = 3
[cameras]
width = 160
height = 120
[sim]
column_spacing_m = 0.08
row_spacing_m = 0.08
"""
TRAINING = [1, 2, 3, 4, 5]
HELD_OUT = 6


@pytest.fixture(scope="module")
def sim_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("lfmm") / "data"
    rig = root.parent / "rig.toml"
    rig.write_text(RIG_TOML)
    for subject in [*TRAINING, HELD_OUT]:
        run_capture(subject, root, rig, None, "person", None)
    run_capture(None, root, rig, None, "person", None, background=True)
    return root


@pytest.fixture(scope="module")
def training(sim_root: Path) -> tuple[list, object]:
    store = CaptureStore(sim_root)
    try:
        return latest_captures(store, TRAINING), latest_background(store)
    finally:
        store.close()


@pytest.fixture(scope="module")
def model(sim_root: Path, training) -> LightFieldModel:
    captures, background = training
    directory = build_model(
        captures, sim_root / "models" / "m1", BuildSettings(size=SIZE), background=background, workers=2
    )
    return LightFieldModel(directory)


def held_out(sim_root: Path):
    store = CaptureStore(sim_root)
    try:
        return latest_captures(store, [HELD_OUT])[0]
    finally:
        store.close()


def test_model_directory(model: LightFieldModel) -> None:
    info = model.info
    assert info["format_version"] == 2 and info["subjects"] == TRAINING
    assert info["views"] == ["r0c0", "r0c1", "r0c2", "r1c0", "r1c1", "r1c2"] and info["grid"] == [2, 3]
    assert info["size"] == list(SIZE) and info["flow_method"] == "dis" and info["mask_source"] == "segment"
    assert info["software"]["version"]
    assert model.shapes.shape == (6, 5, 120, 160, 2) and model.textures.shape == (6, 5, 120, 160, 3)
    assert isinstance(model.shapes, np.memmap)  # loaded lazily
    # stored where precision allows: shapes to 0.016 px below 64 px, the unused coverage weight in bytes
    assert model.shapes.dtype == np.float16 and model.coverage.dtype == np.uint8
    assert 0 < float(np.abs(model.shapes).max()) < 64
    # Algorithm 1: every view converged under the paper's limit, the change logged per iteration
    bootstrap = info["bootstrap"]
    assert bootstrap["all_converged"]
    for log in bootstrap["views"].values():
        assert log["changes"][-1] < 0.01 <= max(log["changes"]) and len(log["changes"]) == log["iterations"]
    assert 1 <= info["pca"]["shape_components"] <= 4
    # the shapes are fitted over the grid (pipeline.grid_shapes): the per-view flows are gone, and neighbouring
    # views' shapes agree better than the per-view flows did
    assert info["shapes"]["model"] == "grid" and not (model.directory / "view_shapes.npy").exists()
    # the workers' scratch stacks of each view's images are gone with the build
    assert not list(model.directory.glob("scratch-*"))
    consistency = info["shapes"]["consistency"]
    assert consistency["grid"]["median_px"] < consistency["per_view_flows"]["median_px"]


def test_old_format_refused_naming_the_rebuild(model: LightFieldModel, tmp_path: Path) -> None:
    old = tmp_path / "old-model"
    old.mkdir()
    info = dict(model.info, format_version=1)
    (old / "model.json").write_text(json.dumps(info))
    with pytest.raises(StorageError, match=r"model format 1.*rig model build --subjects 1,2,3,4,5"):
        LightFieldModel(old)


def test_prototypes_are_reproduced(model: LightFieldModel, training) -> None:
    """The model's own subject, b = c = e_k, gives back its capture: shapes and textures are consistent."""
    captures, _ = training
    gaps = []
    for k in range(len(captures)):
        for index, view in enumerate(model.views):
            image, mask = model.prototype_view(index, k)
            true_image, true_mask = load_view(captures[k], view, SIZE, mask_source="truth")
            average = masked_psnr(true_image, true_mask, model.average[index], model.average_mask[index])
            gaps.append(masked_psnr(true_image, true_mask, image, mask) - average)
    # measured: every view of every prototype above the average light field, by 2.2 dB at least, 7.5 dB on average
    # (17-26 dB against 13-17 dB; the silhouette's edge pixels dominate what is left at 160x120)
    assert min(gaps) > 1.0 and np.mean(gaps) > 5.0, gaps


def test_match_held_out_person(model: LightFieldModel, sim_root: Path) -> None:
    person = held_out(sim_root)
    raw = cv2.imread(str(person.image["r1c1"]))
    result = match_image(model, raw)
    assert result.view == "r1c1"  # pose by least MSE
    assert not result.low_confidence, result.reasons
    assert result.images.shape == (6, 120, 160, 3) and result.synthesis == "input"
    assert abs(result.b.sum() - 1) < 1e-6 and abs(result.c.sum() - 1) < 1e-6
    paper = match_image(model, raw, synthesis="model")
    assert np.array_equal(paper.b, result.b) and np.array_equal(paper.c, result.c)
    source = model.view_index("r1c1")
    true_source = load_view(person, "r1c1", SIZE, mask_source="truth")
    warped_images, warped_masks = warp_along_average(model, *true_source, "r1c1")
    gains, paper_gains, over_warped = [], [], []
    for index, view in enumerate(model.views):
        if index == source:
            continue
        truth, true_mask = load_view(person, view, SIZE, mask_source="truth")
        ours = masked_psnr(truth, true_mask, result.images[index], result.masks[index])
        average = masked_psnr(truth, true_mask, model.average[index], model.average_mask[index])
        gains.append(ours - average)
        paper_gains.append(masked_psnr(truth, true_mask, paper.images[index], paper.masks[index]) - average)
        over_warped.append(ours - masked_psnr(truth, true_mask, warped_images[index], warped_masks[index]))
    # the paper's synthesis beats the average light field by several dB (measured 5.2-7.4 dB); the views drawn from
    # the input by more (measured 8.0-9.1 dB), and they beat the input warped along the average's correspondences
    # (baseline 4, fed the true mask) in every view (measured +0.2 to +1.6 dB, +0.8 on average)
    assert min(paper_gains) > 3, paper_gains
    assert min(gains) > 6 and np.mean(gains) > np.mean(paper_gains) + 1, (gains, paper_gains)
    assert min(over_warped) > 0 and np.mean(over_warped) > 0.5, over_warped
    with pytest.raises(ModelError, match="synthesis must be one of"):
        match_image(model, raw, synthesis="blend")


def test_pose_by_the_backdrop(model: LightFieldModel, sim_root: Path) -> None:
    """Every camera of the held-out person: the backdrop pins the camera, the subject's gradients agree; an image
    whose backdrop fits no plate (brightened by 4 grey levels) leaves every view a candidate and the subject decides
    alone (with the pose refined between the views)."""
    person = held_out(sim_root)
    for view in model.views:
        raw = cv2.imread(str(person.image[view]))
        result = match_image(model, raw, synthesize=False)
        assert result.view == view and result.pose_info["backdrop_views"] == [view], (view, result.pose_info)
        assert result.pose_info["view_by_subject"] == view and result.position["refined"] is False
        assert not result.low_confidence, result.reasons
    raw = cv2.imread(str(person.image["r0c1"]))
    brighter = np.clip(raw.astype(np.int16) + 4, 0, 255).astype(np.uint8)
    assert camera_candidates(model, prepare_image(model, brighter)) is None
    assert camera_candidates(model, prepare_image(model, raw)) == [model.view_index("r0c1")]
    result = match_image(model, brighter, cv2.imread(str(person.truth_mask["r0c1"]), 0) > 127, synthesize=False)
    assert result.view == "r0c1" and result.pose_info["backdrop_views"] is None
    assert set(result.position) == {"row", "col", "mse", "refined"}


class _TwoViewModel:
    """The parts of a LightFieldModel that views_from_input reads, for two views one column apart whose average
    light field corresponds by a known shift; view 1's textures are view 0's through known BGR gains."""

    views = ("r0c0", "r0c1")
    size = (80, 60)
    prototypes = 3
    shift = (2.0, 3.0)  # (dx, dy) px: view 1's pixel x is view 0's x + shift

    def __init__(self, gains: np.ndarray) -> None:
        rng = np.random.default_rng(5)
        h, w = 60, 80
        mask = np.zeros((h, w), bool)
        mask[8:, 16:60] = True  # a "neck" through the bottom edge
        texture0 = rng.uniform(0.1, 0.8, (self.prototypes, h, w, 3)).astype(np.float32)
        flow = np.zeros((h, w, 2), np.float32)
        flow[..., 0], flow[..., 1] = self.shift
        self.flows = {1: flow, 0: np.zeros_like(flow)}
        from pipeline.warp import flow_map, sample

        texture1 = np.stack([sample(t, flow_map(flow)) for t in texture0]) * gains
        self.textures = np.stack([texture0, texture1]).astype(np.float16)
        self.average_mask = np.stack([mask, mask])

    def view_texture(self, index: int, b: np.ndarray) -> np.ndarray:
        return np.tensordot(np.asarray(b, np.float32), self.textures[index].astype(np.float32), axes=1)

    def path_flows_to(self, target: str) -> list[np.ndarray]:
        assert target == "r0c0"
        return [self.flows[0], self.flows[1]]


def test_views_from_input_against_known_correspondence_and_colour() -> None:
    gains = np.array([1.12, 0.9, 1.05], np.float32)  # BGR: view 1's camera response relative to view 0's
    stub = _TwoViewModel(gains)
    b = np.array([0.2, 0.5, 0.3], np.float32)
    # exact up to the float16 storage of the textures (~4e-4 relative)
    np.testing.assert_allclose(view_colour_gain(stub, 0, 1, b, stub.flows[1]), gains, rtol=2e-3)
    assert np.array_equal(view_colour_gain(stub, 0, 0, b, stub.flows[0]), np.ones(3, np.float32))
    h, w = 60, 80
    image = np.zeros((h, w, 3), np.float32)
    image[:] = (0.3, 0.5, 0.7)
    person = np.zeros((h, w), bool)
    person[12:, 20:56] = True  # the person, cut by the frame's bottom edge
    images, masks = views_from_input(stub, 0, image, person, b)
    assert np.array_equal(masks[0], person) and np.allclose(images[0][person], image[person])
    # view 1 sees the image 3 rows lower: the person still reaches the bottom edge (the frame continues it)
    expected = np.zeros_like(person)
    expected[9:, 18:54] = True
    assert np.array_equal(masks[1], expected), np.argwhere(masks[1] != expected)
    # every pixel of the person, its edge included, has the person's colour through view 1's response (no black
    # mixed in from outside the mask)
    wanted = np.array([0.3, 0.5, 0.7], np.float32) * gains
    np.testing.assert_allclose(images[1][masks[1]], np.broadcast_to(wanted, (masks[1].sum(), 3)), rtol=2e-3)
    plain, _ = views_from_input(stub, 0, image, person, b, colour=False)
    np.testing.assert_allclose(plain[1][masks[1]], np.broadcast_to(image[0, 0], (masks[1].sum(), 3)), atol=1e-5)


def test_no_person_is_flagged(model: LightFieldModel, training) -> None:
    _, background = training
    plate = cv2.imread(str(background.image["r0c1"]))
    result = match_image(model, plate, synthesize=False)
    assert result.low_confidence and "no subject" in " ".join(result.reasons)


def test_bad_inputs(model: LightFieldModel, sim_root: Path, training, tmp_path: Path) -> None:
    captures, background = training
    with pytest.raises(ModelError, match="at least 3 subjects"):
        build_model(captures[:2], tmp_path / "m", BuildSettings(size=SIZE), background=background)
    with pytest.raises(ModelError, match="aspect ratio"):
        match_image(model, np.zeros((100, 100, 3), np.uint8))
    with pytest.raises(ModelError, match="background capture"):
        build_model(captures, tmp_path / "m", BuildSettings(size=SIZE), background=None)
    with pytest.raises(StorageError, match="never overwritten"):
        build_model(captures, model.directory, BuildSettings(size=SIZE), background=background)
    # unknown settings are refused before anything is written (a partial build left behind blocked the next one)
    for bad in (BuildSettings(size=SIZE, interview="proto"), BuildSettings(size=SIZE, shape_model="mesh")):
        with pytest.raises(ConfigError, match="must be one of"):
            build_model(captures, tmp_path / "unknown", bad, background=background)
        assert not list(tmp_path.glob("unknown*"))
    # a capture with a view missing from its frameset: named
    broken = tmp_path / "broken"
    shutil.copytree(captures[0].capture_dir, broken)
    manifest = json.loads((broken / "manifest.json").read_text())
    del manifest["framesets"][0]["views"]["r0c2"]
    (broken / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(StorageError, match="r0c2"):
        capture_views(broken)
    with pytest.raises(ConfigError, match="subject id or a range"):
        parse_subjects("1-x")


def test_other_rig_layout_refused(sim_root: Path, training, tmp_path: Path) -> None:
    captures, background = training
    rig = tmp_path / "rig.toml"
    rig.write_text(RIG_TOML.replace("cols = 3", "cols = 2"))
    other = run_capture(7, sim_root, rig, None, "person", None)
    with pytest.raises(ModelError, match="views differ"):
        build_model(
            [*captures, capture_views(other["capture_dir"])],
            tmp_path / "m",
            BuildSettings(size=SIZE),
            background=background,
        )


def test_dask_build_equals_local(model: LightFieldModel, training, tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    captures, background = training
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        directory = build_model(
            captures,
            tmp_path / "dask",
            BuildSettings(size=SIZE),
            background=background,
            scheduler=cluster.scheduler_address,
        )
    remote = LightFieldModel(directory)
    assert remote.info["scheduler"] == cluster.scheduler_address
    for name in ("average", "average_mask", "shapes", "textures", "coverage", "interview", "plates"):
        assert np.array_equal(getattr(remote, name), getattr(model, name)), name
    assert remote.info["bootstrap"]["views"] == model.info["bootstrap"]["views"]


def test_cli_build_and_match(sim_root: Path, tmp_path: Path) -> None:
    """`rig model build` then `rig match` as an operator runs them (real subprocesses)."""
    from tests.rig_command import rig_json, run_rig

    def rig(*args: str) -> dict:
        return rig_json(*args, cwd=tmp_path)

    built = rig("model", "build", "--subjects", "1-5", "--data", str(sim_root), "--size", "160x120", "--workers", "2")
    model_dir = Path(built["model_dir"])
    assert built["ok"] and model_dir.parent == sim_root / "models" and built["subjects"] == TRAINING
    assert built["all_converged"]
    person = held_out(sim_root)
    out = tmp_path / "match"
    matched = rig("match", str(person.image["r0c2"]), "--model", str(model_dir), "--out", str(out))
    assert matched["pose"]["view"] == "r0c2" and not matched["low_confidence"]
    written = sorted(p.name for p in (out / "views").glob("r*c*.png") if not p.name.endswith(".mask.png"))
    assert written == [f"{v}.png" for v in ["r0c0", "r0c1", "r0c2", "r1c0", "r1c1", "r1c2"]]
    document = json.loads((out / "match.json").read_text())
    assert len(document["b"]) == len(document["c"]) == 5 and document["timings_s"]["total"] > 0
    assert document["synthesis"] == "input" and document["pose"]["view_by_subject"] == "r0c2"
    # the paper's synthesis on request: the same pose and coefficients, other views
    paper_out = tmp_path / "match-model"
    rig("match", str(person.image["r0c2"]), "--model", str(model_dir), "--out", str(paper_out), "--synthesis", "model")
    paper = json.loads((paper_out / "match.json").read_text())
    assert paper["synthesis"] == "model" and paper["b"] == document["b"] and paper["c"] == document["c"]
    drawn, modelled = (cv2.imread(str(d / "views" / "r1c0.png")) for d in (out, paper_out))
    assert np.abs(drawn.astype(int) - modelled.astype(int)).max() > 20
    refused = run_rig(
        "match",
        str(person.image["r0c2"]),
        "--model",
        str(model_dir),
        "--out",
        str(tmp_path / "bad"),
        "--synthesis",
        "paper",
        cwd=tmp_path,
        check=False,
        timeout=120,
    )
    assert refused.returncode != 0 and "synthesis must be one of input, model" in refused.stderr
    assert not (tmp_path / "bad").exists()
    # render the match from between the views, and a traversal between two subjects
    view = rig(
        "render",
        "view",
        "--model",
        str(model_dir),
        "--out",
        str(tmp_path / "v.png"),
        "--row",
        "0.5",
        "--col",
        "1.5",
        "--match",
        str(out),
    )
    rendered = cv2.imread(view["out"])
    assert rendered.shape == (120, 160, 3) and rendered.max() > 50
    video = rig(
        "render",
        "traversal",
        "--model",
        str(model_dir),
        "--out",
        str(tmp_path / "t.mp4"),
        "--subjects",
        "1,3",
        "--frames",
        "12",
    )
    capture = cv2.VideoCapture(video["out"])
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 12
    capture.release()
    # a subject without a capture: one clear line, exit 1
    process = run_rig("model", "build", "--subjects", "1-5,40", "--data", str(sim_root), cwd=tmp_path, check=False)
    assert process.returncode == 1 and "subject(s) 40" in process.stderr and "Traceback" not in process.stderr


def test_mixed_resolutions_refused(sim_root: Path, training, tmp_path: Path) -> None:
    captures, background = training
    rig = tmp_path / "rig.toml"
    rig.write_text(RIG_TOML.replace("width = 160", "width = 200").replace("height = 120", "height = 150"))
    other = run_capture(8, sim_root, rig, None, "person", None)
    with pytest.raises(ModelError, match=r"mixed resolutions \(160x120: .*; 200x150: "):
        build_model(
            [*captures, capture_views(other["capture_dir"])],
            tmp_path / "m",
            BuildSettings(size=SIZE),
            background=background,
        )


def test_fitted_shapes_against_the_truth(model: LightFieldModel, training, tmp_path: Path) -> None:
    """Against the sim's true geometry: each prototype's correspondence between the views, as its own shapes
    give it (b = c = e_k, S_novel = its S_k: `person_flows`), is closer to the true correspondence with the shapes
    fitted over the grid than with the per-view flows (shape_model "view", the format-1 shapes); and the fitted
    shapes agree between neighbouring views better."""
    from pipeline.grid_shapes import shape_consistency
    from pipeline.person_views import person_flows
    from pipeline.warp import flow_map

    captures, background = training
    per_view = LightFieldModel(
        build_model(
            captures,
            tmp_path / "per-view",
            BuildSettings(size=SIZE, shape_model="view"),
            background=background,
            workers=1,
        )
    )
    assert per_view.info["shapes"]["consistency"] is None
    errors: dict[str, list[float]] = {"grid": [], "view": []}
    for k, capture in enumerate(captures):
        for source_index, source in enumerate(model.views):
            for target_index, target in enumerate(model.views):
                if target == source:
                    continue
                truth, seen = true_correspondence(capture, target, source)
                _, true_mask = load_view(capture, target, SIZE, mask_source="truth")
                region = seen & true_mask
                for name, m in (("grid", model), ("view", per_view)):
                    c = np.zeros(m.prototypes, np.float32)
                    c[k] = 1
                    own = np.asarray(m.shapes[source_index, k], np.float32)
                    flows = person_flows(m, source_index, c, own, np.asarray(m.average_mask[source_index]))
                    error = np.linalg.norm(flow_map(flows[target_index]) - truth, axis=-1)[region]
                    errors[name].append(float(np.median(error)))
    grid, view = float(np.mean(errors["grid"])), float(np.mean(errors["view"]))
    # measured: 1.18 px with the fitted shapes, 1.44 with the per-view flows (on the default 6x8 rig 1.50 against
    # 2.90 between neighbours: with 6 views a point's fit averages far fewer flows than with 48)
    assert grid < 0.9 * view, (grid, view)
    consistency = shape_consistency(model.shapes, model.interview, model.average_mask, model.views)
    raw = shape_consistency(per_view.shapes, per_view.interview, per_view.average_mask, per_view.views)
    print("consistency", consistency["median_px"], raw["median_px"])
    assert consistency["median_px"] < 0.8 * raw["median_px"], (consistency, raw)


def resident_file_kb() -> int:
    with open("/proc/self/status") as handle:
        return next(int(line.split()[1]) for line in handle if line.startswith("RssFile:"))


def test_release_pages_drops_what_a_build_wrote_from_the_resident_set(tmp_path: Path) -> None:
    """pipeline.model.release_pages: the pages a build wrote through a memory map leave this process's resident set
    (they stayed there, so the build's memory grew with the model), and the data is still in the file."""
    from pipeline.model import release_pages

    array = np.lib.format.open_memmap(tmp_path / "a.npy", "w+", np.float32, (64, 1024, 1024))  # 256 MiB
    before = resident_file_kb()
    for k in range(64):
        array[k] = k
    written = resident_file_kb()
    assert written - before > 200_000  # the written pages are resident (KiB)
    release_pages(array)
    assert resident_file_kb() - before < 20_000
    del array
    again = np.load(tmp_path / "a.npy", mmap_mode="r")
    assert [float(again[k, 5, 7]) for k in (0, 31, 63)] == [0.0, 31.0, 63.0]


def test_interview_from_the_prototypes_is_nearer_the_truth(model: LightFieldModel, training, tmp_path: Path) -> None:
    """The default BuildSettings(interview="prototypes"): the average's correspondence between neighbouring views as
    the mean of the prototypes' own flows carried by their shapes is nearer the prototypes' mean true motion (the
    sim's depth) than the flow between the average's views (interview="average"), which the average's blend blurs."""
    from pipeline.grid_shapes import NEIGHBOURS
    from pipeline.warp import pixel_grid2

    captures, background = training
    settings = BuildSettings(size=SIZE, interview="average")
    other = LightFieldModel(build_model(captures, tmp_path / "a", settings, background=background, workers=2))
    assert other.info["interview"] == "average" and model.info["interview"] == "prototypes"
    assert not (model.directory / "greys.npy").exists()  # the subjects' grey views A was made from are gone
    # the bootstrap is the same; only A (and the shapes fitted along it) differ
    assert np.array_equal(np.asarray(other.average), np.asarray(model.average))
    grid = pixel_grid2(SIZE[1], SIZE[0])
    index = {v: i for i, v in enumerate(model.views)}
    errors: dict[str, list[float]] = {"average": [], "prototypes": []}
    for k, view in enumerate(model.views):
        r, c = int(view[1]), int(view[3])
        for step, (dr, dc) in enumerate(NEIGHBOURS):
            target = f"r{r + dr}c{c + dc}"
            if target not in index:
                continue
            motions = []
            for i, capture in enumerate(captures):
                points = grid + np.asarray(other.shapes[k, i], np.float32)  # i in view k (the average-A shapes)
                # for every pixel of `view`: where its surface point is in `target`, and whether `target` sees it
                forward, seen_forward = true_correspondence(capture, view, target)
                there = cv2.remap(forward, points, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                ok = cv2.remap(seen_forward.astype(np.float32), points, None, cv2.INTER_NEAREST) > 0.5
                motions.append(np.where(ok[..., None], there - points, np.nan))
            stacked = np.stack(motions)
            valid = ~np.isnan(stacked[..., 0]).any(axis=0) & np.asarray(model.average_mask[k])
            mean = stacked.mean(axis=0)
            for name, m in (("average", other), ("prototypes", model)):
                a = np.asarray(m.interview[k, step])
                errors[name].append(float(np.median(np.linalg.norm(a[valid] - mean[valid], axis=-1))))
    average, prototypes = float(np.mean(errors["average"])), float(np.mean(errors["prototypes"]))
    # measured: 0.72 px from the average's views, 0.48 from the prototypes' (the default 6x8 rig at 320x240 with 50
    # subjects: 0.56-0.93 against 0.21-0.41 on five neighbour pairs, bench/lfmm_interview.py)
    assert prototypes < 0.7 * average, (prototypes, average)
