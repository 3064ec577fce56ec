"""Light field rendering of the morphable model between the cameras, against the sim's true render of a camera placed
there; traversal videos (Figure 5) as mp4 and image sequences; bad input. One small model (3x3 rig, 160x120, five
sim people) is built from real sim captures for the whole module."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture.plans import light_field_plan
from capture.runner import Runner
from capture.store import CaptureStore
from pipeline import video
from pipeline.evaluate import masked_psnr
from pipeline.lightfield import CaptureViews, capture_views, load_view
from pipeline.match_output import MatchSettings, read_match, write_match
from pipeline.model import BuildSettings, LightFieldModel, build_model
from pipeline.render import (
    blend_view,
    cell_weights,
    render_view,
    texture_from_views,
    traversal,
    traversal_plan,
)
from pipeline.render_output import TraversalSettings, parse_camera_path, write_rendered_view, write_traversal
from pipeline.video import to_uint8, write_video
from rig.errors import ConfigError, StorageError
from rig.geometry.camera import CameraModel
from rig.geometry.transforms import Transform
from rig.types import CameraId
from sim.array import SimArray, SimCameraTruth, build_array
from sim.devices import SimWorld
from sim.rig import build_sim_rig
from sim.scenes import make_scene
from tests.conftest import small_config

SIZE = (160, 120)
SUBJECTS = [1, 2, 3, 4, 5]
CONFIG = small_config(rows=3, cols=3, width=SIZE[0], height=SIZE[1])
# a pure horizontal and a pure vertical midpoint, and two cell centres (four corner views each)
BETWEEN = [(1.0, 0.5), (0.5, 1.0), (0.5, 0.5), (1.5, 1.5)]


@pytest.fixture(scope="module")
def captures(tmp_path_factory: pytest.TempPathFactory) -> list[CaptureViews]:
    root = tmp_path_factory.mktemp("render") / "data"
    store = CaptureStore(root)
    directories = []
    try:
        for subject in SUBJECTS:
            with build_sim_rig(CONFIG, "person", subject) as devices:
                directories.append(Runner(devices, store).run(light_field_plan(), subject, {}).capture_dir)
    finally:
        store.close()
    return [capture_views(d) for d in directories]


@pytest.fixture(scope="module")
def model(captures: list[CaptureViews]) -> LightFieldModel:
    out = captures[0].capture_dir.parents[3] / "models" / "m1"
    return LightFieldModel(build_model(captures, out, BuildSettings(size=SIZE, mask_source="truth"), workers=1))


def unit(k: int, n: int = len(SUBJECTS)) -> np.ndarray:
    e = np.zeros(n, np.float32)
    e[k] = 1
    return e


def virtual_camera(array: SimArray, weights: dict[str, float], name: CameraId) -> SimCameraTruth:
    """A camera between the views: intrinsics, distortion, centre and colour response blended with the bilinear
    weights, the rotation the nearest rotation to the blended matrices."""
    truths = [(weights[view], array.cameras[CameraId.parse(view)]) for view in weights]

    def blend(value) -> np.ndarray:
        return sum(w * np.asarray(value(truth), np.float64) for w, truth in truths)

    u, _, vt = np.linalg.svd(blend(lambda t: t.camera.T_cam_rig.R))
    R = u @ vt
    centre = blend(lambda t: t.camera.T_cam_rig.inverse().t)
    camera = CameraModel(SIZE, blend(lambda t: t.camera.K), blend(lambda t: t.camera.dist), Transform(R, -R @ centre))
    return SimCameraTruth(name, camera, blend(lambda t: t.color_gain), blend(lambda t: t.color_offset))


@pytest.fixture(scope="module")
def true_views() -> dict[tuple[int, float, float], tuple[np.ndarray, np.ndarray]]:
    """(subject, row, col) -> the sim's noiseless image and mask of a camera at that grid position (the cells'
    corners too), through the camera's colour response (sim.sensor.expose without noise)."""
    array = build_array(CONFIG)
    corners = {(float(v[1]), float(v[3])) for p in BETWEEN for v in cell_weights((3, 3), *p)}
    positions = BETWEEN + sorted(corners)
    # the virtual cameras get names outside the grid
    cameras = {
        p: virtual_camera(array, cell_weights((3, 3), *p), CameraId(100 + i, 0)) for i, p in enumerate(positions)
    }
    virtual = SimArray({truth.view: truth for truth in cameras.values()}, array.T_rig_world)
    found = {}
    for subject in SUBJECTS:
        world = SimWorld(CONFIG, virtual, make_scene("person", subject), workers=1)
        try:
            for (row, col), truth in cameras.items():
                color, _, mask = world.render(truth.view, 0.0)
                image = truth.color_gain * np.minimum(color, 1) + truth.color_offset
                found[subject, row, col] = (np.clip(image, 0, 1).astype(np.float32), mask)
        finally:
            world.close()
    return found


# --- rendering -------------------------------------------------------------------------------------------------------


def test_cell_weights() -> None:
    assert cell_weights((3, 3), 1.0, 2.0) == {"r1c2": 1.0}
    assert cell_weights((3, 3), 2.0, 2.0) == {"r2c2": 1.0}
    assert cell_weights((3, 3), 0.5, 1.0) == {"r0c1": 0.5, "r1c1": 0.5}
    weights = cell_weights((6, 8), 2.25, 6.5)
    assert weights == pytest.approx({"r2c6": 0.375, "r2c7": 0.375, "r3c6": 0.125, "r3c7": 0.125})
    for row, col in ((-0.1, 0), (0, 7.01), (5.5, np.nan), (np.inf, 0)):
        with pytest.raises(ConfigError, match="outside the 6x8 grid"):
            cell_weights((6, 8), row, col)


def test_grid_positions_reproduce_synthesize_view(model: LightFieldModel) -> None:
    rng = np.random.default_rng(7)
    b, c = rng.dirichlet(np.ones(len(SUBJECTS))), rng.dirichlet(np.ones(len(SUBJECTS)))
    for index, view in enumerate(model.views):
        row, col = int(view[1]), int(view[3])
        image, mask = render_view(model, row, col, b, c)
        expected, expected_mask = model.synthesize_view(index, b, c)
        assert np.array_equal(image, expected) and np.array_equal(mask, expected_mask), view
    prototype, prototype_mask = render_view(model, 2, 0, unit(3), unit(3))
    expected, expected_mask = model.prototype_view(model.view_index("r2c0"), 3)
    assert np.array_equal(prototype, expected) and np.array_equal(prototype_mask, expected_mask)


def test_true_views_at_the_corners_are_the_captures(captures: list[CaptureViews], true_views) -> None:
    """The ground truth's camera blending gives back the real camera at a corner (so the in-between ones are right)."""
    for capture in captures:
        for view in ("r0c0", "r1c1", "r2c2"):
            image, mask = load_view(capture, view, SIZE, mask_source="truth")
            truth, true_mask = true_views[capture.subject, float(view[1]), float(view[3])]
            assert np.array_equal(mask, true_mask)
            # measured 41-44 dB: the sensor's noise (1.5 grey levels read noise plus shot noise) and 8 bits
            assert masked_psnr(truth, true_mask, image, mask) > 38


def test_between_the_cameras_correspondences_beat_blending(model: LightFieldModel, true_views) -> None:
    """Each prototype seen from a camera placed between the real ones, against the sim's render of that camera."""
    rendered, blended, ceilings = {}, {}, {}
    for k, subject in enumerate(SUBJECTS):
        for row, col in BETWEEN:
            truth, true_mask = true_views[subject, row, col]
            rendered[subject, row, col] = masked_psnr(truth, true_mask, *render_view(model, row, col, unit(k), unit(k)))
            blended[subject, row, col] = masked_psnr(truth, true_mask, *blend_view(model, row, col, unit(k), unit(k)))
            # the ceiling: the model's own re-synthesis of the prototype at the cell's real views
            ceilings[subject, row, col] = np.mean(
                [
                    masked_psnr(
                        *true_views[subject, float(v[1]), float(v[3])], *model.prototype_view(model.view_index(v), k)
                    )
                    for v in cell_weights(model.grid, row, col)
                ]
            )
    margins = np.array([rendered[key] - blended[key] for key in rendered])
    below_ceiling = np.array([ceilings[key] - rendered[key] for key in rendered])
    report = {str(key): (round(rendered[key], 2), round(blended[key], 2), round(ceilings[key], 2)) for key in rendered}
    # measured (2-core Xeon, this OpenCV build), over the 20 cases: correspondence render 21.1 dB, blend 17.5 dB,
    # the model's own re-synthesis at the cells' real views (the ceiling) 23.3 dB on average; the render beats the
    # blend in every case, by 1.5 dB at least and 3.5 dB on average, and stays 2.3 dB under the ceiling on average
    # (4.1 at most). Bounds: better in every case, and most of the measured margin on average.
    assert margins.min() > 0.75 and margins.mean() > 2.5, report
    assert below_ceiling.mean() < 3.5, report


def test_texture_at_carries_per_view_textures(model: LightFieldModel, tmp_path: Path) -> None:
    """A match's written views come back as textures (texture_from_views): rendering at a grid position gives the
    written view again, and between views the render follows those textures, not sum b_i T_i."""
    b, c = unit(0), unit(0)
    folder = tmp_path / "views"
    folder.mkdir()
    images = {}
    for index, view in enumerate(model.views):
        image, mask = model.synthesize_view(index, b, c)
        image = image.copy()
        image[mask] = 1 - image[mask]  # a texture the model cannot make, so the test sees it travel
        images[view] = (image, mask)
        cv2.imwrite(str(folder / f"{view}.png"), to_uint8(image))
        cv2.imwrite(str(folder / f"{view}.mask.png"), mask.astype(np.uint8) * 255)
    texture_at = texture_from_views(model, folder, b, c)
    assert texture_at is not None and texture_from_views(model, tmp_path / "none", b, c) is None
    image, mask = images["r1c1"]
    again, again_mask = render_view(model, 1, 1, b, c, texture_at)
    assert np.array_equal(again_mask, mask)
    # measured 43 dB inside (8-bit PNG, a forward and a backward warp); the silhouette's edge blends with sum b_i T_i
    assert interior_psnr(image, again, mask) > 35
    between, between_mask = render_view(model, 1.0, 0.5, b, c, texture_at)
    plain, plain_mask = render_view(model, 1.0, 0.5, b, c)
    both = between_mask & plain_mask
    # measured: the render with the written textures is 35 dB from the inverted plain render, 2 dB from the plain
    assert interior_psnr(1 - plain, between, both) > interior_psnr(plain, between, both) + 10


def interior_psnr(truth: np.ndarray, image: np.ndarray, mask: np.ndarray) -> float:
    """PSNR (dB) inside `mask` shrunk by 2 px (away from the silhouette's edge)."""
    inner = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8), borderValue=0) > 0
    return float(10 * np.log10(1 / np.mean((truth[inner] - image[inner]) ** 2)))


# --- traversal and video -------------------------------------------------------------------------------------------


def test_traversal_plan_moves_along_the_manifold_and_the_path(model: LightFieldModel) -> None:
    plan = traversal_plan(model, [0, 1, (unit(2), unit(3))], [(0, 0), (0, 2), (2, 2)], 5)
    assert len(plan) == 5
    # keyframes at t = 0, 0.5, 1; the camera at constant speed along the 4-unit path
    expected = [
        (unit(0), unit(0), 0.0, 0.0),
        (0.5 * unit(0) + 0.5 * unit(1), 0.5 * unit(0) + 0.5 * unit(1), 0.0, 1.0),
        (unit(1), unit(1), 0.0, 2.0),
        (0.5 * unit(1) + 0.5 * unit(2), 0.5 * unit(1) + 0.5 * unit(3), 1.0, 2.0),
        (unit(2), unit(3), 2.0, 2.0),
    ]
    for (b, c, row, col), (eb, ec, erow, ecol) in zip(plan, expected, strict=True):
        assert np.allclose(b, eb) and np.allclose(c, ec) and (row, col) == pytest.approx((erow, ecol))
    (still,) = traversal_plan(model, [4], [(1, 1)], 1)
    assert np.array_equal(still[0], unit(4)) and still[2:] == (1.0, 1.0)


def test_traversal_as_mp4_and_image_sequence(model: LightFieldModel, tmp_path: Path) -> None:
    frames = list(traversal(model, [0, 2], [(0, 0), (2, 2), (0, 2)], 12))
    assert len(frames) == 12 and all(f.shape == (120, 160, 3) and f.dtype == np.float32 for f in frames)
    first, _ = model.prototype_view(model.view_index("r0c0"), 0)
    last, _ = model.prototype_view(model.view_index("r0c2"), 2)
    assert np.array_equal(frames[0], first) and np.array_equal(frames[-1], last)

    summary = write_video(frames, tmp_path / "walk.mp4", fps=12)
    assert summary == {
        "path": str(tmp_path / "walk.mp4"),
        "format": "mp4",
        "frames": 12,
        "size": [160, 120],
        "fps": 12.0,
    }
    capture = cv2.VideoCapture(str(tmp_path / "walk.mp4"))
    decoded = []
    while True:
        ok, image = capture.read()
        if not ok:
            break
        decoded.append(image)
    capture.release()
    assert len(decoded) == 12 and decoded[0].shape == (120, 160, 3)
    errors = [np.abs(d.astype(np.float32) - to_uint8(f)).mean() for d, f in zip(decoded, frames, strict=True)]
    # H.264 at crf 18 is lossy: measured at most 0.84 grey levels mean absolute error (decoded here by OpenCV)
    assert max(errors) < 3.0, errors

    summary = write_video(iter(frames), tmp_path / "walk", fps=12)
    assert summary["format"] == "png-sequence" and summary["frames"] == 12
    names = sorted(p.name for p in (tmp_path / "walk").iterdir())
    assert names == [f"frame_{i:05d}.png" for i in range(12)]
    assert np.array_equal(cv2.imread(str(tmp_path / "walk" / "frame_00005.png")), to_uint8(frames[5]))
    assert not list(tmp_path.glob("*.partial*"))


def test_odd_sized_video_is_padded_to_even(tmp_path: Path) -> None:
    frames = [np.full((121, 161, 3), 40 * i, np.uint8) for i in range(4)]
    assert write_video(frames, tmp_path / "odd.mp4")["size"] == [162, 122]
    capture = cv2.VideoCapture(str(tmp_path / "odd.mp4"))
    ok, image = capture.read()
    capture.release()
    assert ok and image.shape == (122, 162, 3)


def test_write_video_refuses_bad_output(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    frame = np.zeros((120, 160, 3), np.float32)
    with pytest.raises(ConfigError, match=r"\.mp4"):
        write_video([frame], tmp_path / "walk.avi")
    with pytest.raises(ConfigError, match="fps"):
        write_video([frame], tmp_path / "walk.mp4", fps=0)
    with pytest.raises(ConfigError, match="no frames"):
        write_video([], tmp_path / "walk.mp4")
    with pytest.raises(ConfigError, match="frame 1 is 80x60, the first was 160x120"):
        write_video([frame, np.zeros((60, 80, 3), np.float32)], tmp_path / "seq")
    with pytest.raises(ConfigError, match=r"\(H, W, 3\)"):
        write_video([np.zeros((120, 160), np.float32)], tmp_path / "grey.mp4")
    assert list(tmp_path.iterdir()) == []  # nothing half-written is left behind
    (tmp_path / "taken.mp4").write_bytes(b"x")
    with pytest.raises(StorageError, match="already exists"):
        write_video([frame], tmp_path / "taken.mp4")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "frame_00000.png").write_bytes(b"x")
    with pytest.raises(StorageError, match="already exists"):
        write_video([frame], tmp_path / "full")
    with pytest.raises(StorageError, match="cannot create"):
        write_video([frame], tmp_path / "taken.mp4" / "inside.mp4")
    monkeypatch.setattr(video, "VIDEO_CODEC", "no-such-encoder")  # what a PyAV without libx264 does
    with pytest.raises(StorageError, match="give a folder instead"):
        write_video([frame], tmp_path / "nocodec.mp4")
    assert not (tmp_path / "nocodec.mp4").exists() and not list(tmp_path.glob("*.partial*"))


def test_render_rejects_bad_input(model: LightFieldModel) -> None:
    e = unit(0)
    with pytest.raises(ConfigError, match="outside the 3x3 grid"):
        render_view(model, 2.5, 0, e, e)
    with pytest.raises(ConfigError, match="outside the 3x3 grid"):
        blend_view(model, 0, -1, e, e)
    with pytest.raises(ConfigError, match="one weight per prototype of the model \\(5\\)"):
        render_view(model, 1, 1, e[:3], e)
    with pytest.raises(ConfigError, match="at least one frame"):
        traversal_plan(model, [0, 1], [(0, 0)], 0)
    with pytest.raises(ConfigError, match="prototype index 5"):
        traversal_plan(model, [0, 5], [(0, 0)], 3)
    with pytest.raises(ConfigError, match="outside the 3x3 grid"):
        traversal_plan(model, [0, 1], [(0, 0), (3, 0)], 3)


# --- renders and matches written to files ----------------------------------------------------------------------------


def test_write_rendered_view_of_a_subject_a_match_and_the_average(model: LightFieldModel, tmp_path: Path) -> None:
    summary = write_rendered_view(model.directory, tmp_path / "s3.png", 0.5, 1.5, subject=3)
    assert (
        summary["ok"]
        and summary["subject"] == 3
        and summary["views"] == {"r0c1": 0.25, "r0c2": 0.25, "r1c1": 0.25, "r1c2": 0.25}
    )
    image = cv2.imread(str(tmp_path / "s3.png"))
    expected, mask = render_view(model, 0.5, 1.5, unit(2), unit(2))
    assert np.array_equal(image, to_uint8(expected))
    assert np.array_equal(cv2.imread(summary["mask"], cv2.IMREAD_GRAYSCALE) > 127, mask)
    assert summary["subject_pixels"] == int(mask.sum()) > 1000
    json.dumps(summary)

    match = tmp_path / "match"
    match.mkdir()
    b = [0.1, 0.2, 0.3, 0.2, 0.2]
    (match / "match.json").write_text(json.dumps({"b": b, "c": b[::-1]}))
    summary = write_rendered_view(model.directory, tmp_path / "match.png", 1, 1, match_dir=match)
    expected, _ = model.synthesize_view(model.view_index("r1c1"), b, b[::-1])
    assert summary["match"] == str(match)
    assert np.array_equal(cv2.imread(str(tmp_path / "match.png")), to_uint8(expected))
    average = write_rendered_view(model.directory, tmp_path / "avg.png", 2, 2)
    assert average["average"] is True and Path(average["out"]).is_file()


def test_write_traversal(model: LightFieldModel, tmp_path: Path) -> None:
    summary = write_traversal(model.directory, tmp_path / "loop", TraversalSettings([5, 1], 6, 12))
    assert summary["format"] == "png-sequence" and summary["frames"] == 6 and summary["subjects"] == [5, 1]
    assert summary["camera_path"] == [[0, 0], [0, 2], [2, 2], [2, 0], [0, 0]]
    assert len(list((tmp_path / "loop").glob("frame_*.png"))) == 6
    summary = write_traversal(
        model.directory, tmp_path / "all.mp4", TraversalSettings([], 3, 24, parse_camera_path("0,0; 1.5,1.5"))
    )
    assert summary["subjects"] == SUBJECTS and summary["camera_path"] == [[0, 0], [1.5, 1.5]]
    assert summary["format"] == "mp4" and (tmp_path / "all.mp4").stat().st_size > 0
    json.dumps(summary)


def test_file_writers_reject_bad_input(model: LightFieldModel, tmp_path: Path) -> None:
    directory = model.directory
    with pytest.raises(ConfigError, match=r"subject 9 is not in the model .*\(its subjects: 1, 2, 3, 4, 5\)"):
        write_rendered_view(directory, tmp_path / "x.png", 1, 1, subject=9)
    with pytest.raises(ConfigError, match="outside the 3x3 grid"):
        write_rendered_view(directory, tmp_path / "x.png", 1, 3.5, subject=1)
    with pytest.raises(ConfigError, match="not both"):
        write_rendered_view(directory, tmp_path / "x.png", 1, 1, subject=1, match_dir=tmp_path)
    with pytest.raises(ConfigError, match="must end in"):
        write_rendered_view(directory, tmp_path / "x.gif", 1, 1)
    (tmp_path / "file").write_text("")
    with pytest.raises(StorageError, match="cannot create"):
        write_rendered_view(directory, tmp_path / "file" / "x.png", 1, 1, subject=1)
    (tmp_path / "taken.png").write_text("")
    with pytest.raises(StorageError, match="already exists"):
        write_rendered_view(directory, tmp_path / "taken.png", 1, 1)
    with pytest.raises(StorageError, match=r"no match\.json"):
        write_rendered_view(directory, tmp_path / "x.png", 1, 1, match_dir=tmp_path)
    (tmp_path / "match.json").write_text(json.dumps({"b": [1, 0], "c": [1, 0]}))
    with pytest.raises(ConfigError, match="another model"):
        write_rendered_view(directory, tmp_path / "x.png", 1, 1, match_dir=tmp_path)
    with pytest.raises(StorageError, match="not a model directory"):
        write_rendered_view(tmp_path, tmp_path / "x.png", 1, 1)
    with pytest.raises(ConfigError, match="subject 7 is not in the model"):
        write_traversal(directory, tmp_path / "t", TraversalSettings([1, 7], 4, 24))
    with pytest.raises(ConfigError, match="'x' is not a grid position"):
        parse_camera_path("0,0;x")
    with pytest.raises(ConfigError, match="outside the 3x3 grid"):
        write_traversal(directory, tmp_path / "t", TraversalSettings([1, 2], 4, 24, parse_camera_path("0,0;4,0")))
    with pytest.raises(ConfigError, match="at least one frame"):
        write_traversal(directory, tmp_path / "t", TraversalSettings([1, 2], 0, 24))
    (tmp_path / "taken.mp4").write_text("")
    with pytest.raises(StorageError, match="already exists"):
        write_traversal(directory, tmp_path / "taken.mp4", TraversalSettings([1], 2, 24))
    assert not (tmp_path / "t").exists() and not (tmp_path / "x.png").exists()


def test_match_refines_the_pose_between_the_views(model: LightFieldModel, true_views) -> None:
    """An image from a camera half-way between r1c0 and r1c1 (the sim's own render there): the matcher finds one of
    the two views and refines the pose to between them."""
    from pipeline.match import match_image

    image, mask = true_views[SUBJECTS[1], 1.0, 0.5]
    result = match_image(model, (image * 255 + 0.5).astype(np.uint8), mask, synthesize=False)
    assert result.view in ("r1c0", "r1c1")
    position = result.position
    assert position["refined"] and abs(position["row"] - 1.0) <= 0.25 and abs(position["col"] - 0.5) <= 0.25, position


def test_write_match_writes_every_view_and_match_json_atomically(
    model: LightFieldModel, true_views, tmp_path: Path
) -> None:
    """`write_match` writes what `match_image` infers (the same pixels), match.json as `read_match` reads it, and
    nothing where it refuses."""
    from pipeline.match import match_image

    image, mask = true_views[SUBJECTS[2], 1.0, 1.0]
    pixels = (image * 255 + 0.5).astype(np.uint8)
    image_path, mask_path = tmp_path / "input.png", tmp_path / "input.mask.png"
    cv2.imwrite(str(image_path), pixels)
    cv2.imwrite(str(mask_path), mask.astype(np.uint8) * 255)
    out = tmp_path / "match"
    summary = write_match(image_path, model.directory, out, mask_path, MatchSettings(solver="pca"))
    assert summary["ok"] and summary["out"] == str(out) and summary["pose"]["view"] in model.views
    assert set(summary) == {"ok", "out", "pose", "low_confidence", "reasons", "timings_s"}
    json.dumps(summary)
    assert not out.with_name("match.partial").exists()
    expected = match_image(model, pixels, mask, None, "pca")
    for k, view in enumerate(model.views):
        written = cv2.imread(str(out / "views" / f"{view}.png"))
        assert np.array_equal(written, (np.clip(expected.images[k], 0, 1) * 255 + 0.5).astype(np.uint8)), view
        written_mask = cv2.imread(str(out / "views" / f"{view}.mask.png"), cv2.IMREAD_GRAYSCALE)
        assert np.array_equal(written_mask > 127, expected.masks[k]), view
    document = json.loads((out / "match.json").read_text())
    assert document["input"] == str(image_path) and document["solver"] == "pca"
    assert document["pose"]["view"] == expected.view == summary["pose"]["view"]
    b, c, texture_at = read_match(model, out)
    assert b == document["b"] and c == document["c"] and len(b) == model.prototypes and texture_at is not None
    with pytest.raises(StorageError, match="exists and is not empty"):
        write_match(image_path, model.directory, out, mask_path)
    small = tmp_path / "small.mask.png"
    cv2.imwrite(str(small), np.zeros((60, 80), np.uint8))
    with pytest.raises(ConfigError, match=r"--mask .*\(80, 60\) but the image is \(160, 120\)"):
        write_match(image_path, model.directory, tmp_path / "refused", small)
    assert not (tmp_path / "refused").exists() and not (tmp_path / "refused.partial").exists()
