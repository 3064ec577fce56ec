"""ChArUco detection against the sim's exact projection, inverted boards, empty images, wrong specs, real data."""

from __future__ import annotations

import csv
from functools import lru_cache

import cv2
import numpy as np
import pytest

from calibrate.detect import BoardDetection, detect_board, detect_images, require_detections
from rig.boards import CALIBRATION_BOARD, AnyBoard, BoardSpec
from rig.errors import ConfigError
from rig.geometry.transforms import Transform, rotation_about_axis
from rig.types import CameraId
from sim.array import TABLE_AXIS_WORLD, build_array
from sim.board import T_table_board_default, board_centre_m, make_board_scene
from sim.render import SceneRenderer
from sim.sensor import expose
from tests.conftest import TEST_DATA, small_config

READ_NOISE_GREY_LEVELS = 3.0
# (tilt about the board's y axis, tilt about its x axis, turntable angle), degrees.
POSES = {(640, 480): [(25, 0, 10), (-20, 15, -15)], (1280, 960): [(10, -25, 20)]}
VIEWS = (CameraId(0, 0), CameraId(1, 2))


def board_pose(spec: AnyBoard, tilt_y_deg: float, tilt_x_deg: float) -> Transform:
    """The default upright board (ChArUco or AprilGrid) turned about its own centre."""
    base = T_table_board_default(spec)
    centre = board_centre_m(spec)
    R_turn = rotation_about_axis(np.array([0.0, 1.0, 0.0]), np.radians(tilt_y_deg)) @ rotation_about_axis(
        np.array([1.0, 0.0, 0.0]), np.radians(tilt_x_deg)
    )
    R = base.R @ R_turn
    return Transform(R, base.R @ centre + base.t - R @ centre)


@lru_cache(maxsize=16)
def sim_view(spec: AnyBoard, size: tuple[int, int], pose_index: int, view: CameraId) -> tuple[np.ndarray, np.ndarray]:
    """(image (H, W, 3) uint8 BGR with sensor noise, true corners (K, 2) float64 px by corner id) for POSES[size]."""
    config = small_config(width=size[0], height=size[1])
    array = build_array(config)
    tilt_y, tilt_x, table_deg = POSES[size][pose_index]
    pose = board_pose(spec, tilt_y, tilt_x)
    renderer = SceneRenderer(make_board_scene(spec, pose), config.sim.background_bgr, "3x3")
    T_rig_table = array.T_rig_table(table_deg)
    R_table_world = rotation_about_axis(TABLE_AXIS_WORLD, np.radians(table_deg)).T
    camera = array.cameras[view].camera
    rendered = renderer.render(camera, camera.T_cam_rig @ T_rig_table, R_table_world)
    rng = np.random.default_rng([7, pose_index, view.row, view.col])
    image = expose(np.clip(rendered.color, 0, 1), np.ones(3), np.zeros(3), 1.0, READ_NOISE_GREY_LEVELS, rng)
    expected, _ = camera.project(T_rig_table.apply(pose.apply(spec.chessboard_corners())))
    return image, expected


def sim_views(spec: BoardSpec, size: tuple[int, int]) -> list[tuple[np.ndarray, np.ndarray]]:
    """sim_view for every pose of POSES[size] and every view of VIEWS."""
    return [sim_view(spec, size, i, view) for i in range(len(POSES[size])) for view in VIEWS]


def corner_errors(spec: BoardSpec, size: tuple[int, int]) -> tuple[np.ndarray, int, int]:
    """(M, 2) detected - true corner offsets over all sim views, px; corners found; corners visible in total."""
    errors, found, total = [], 0, 0
    for image, expected in sim_views(spec, size):
        detection = detect_board(image, spec)
        assert detection.image_size == size and not detection.inverted
        assert (np.diff(detection.ids) > 0).all() and detection.corners.dtype == np.float64
        errors.append(detection.corners - expected[detection.ids])
        found, total = found + len(detection), total + len(expected)
    return np.concatenate(errors), found, total


@pytest.mark.parametrize("size", list(POSES))
def test_corners_match_the_exact_projection_in_our_pixel_convention(size: tuple[int, int]) -> None:
    """Measured (seeded) on these views, with the saddle fit (calibrate.saddle): RMS 0.048 px at 640x480 (2 poses x 2
    views, max 0.090) and 0.013 px at 1280x960 (1 pose x 2 views, max 0.031); OpenCV's own corners gave 0.114 and
    0.079 px. At 640x480 the floor is the 3x3 supersampling's steps (with the renderer's adaptive anti-aliasing the
    fit gives 0.029 px over 8 poses x 4 cameras); 0.08 px leaves room for seeds and poses and fails OpenCV's corners.
    A 0.5 px convention error would show as a mean offset of 0.5: it is < 0.01."""
    spec = BoardSpec()
    errors, found, total = corner_errors(spec, size)
    rms = float(np.sqrt(np.mean(np.sum(errors**2, axis=1))))
    mean = errors.mean(axis=0)
    assert found == total, f"{found} of {total} corners found"
    assert rms < 0.08, f"corner RMS {rms:.3f} px at {size}"
    assert np.abs(mean).max() < 0.05, f"mean offset {mean} px at {size}: a pixel-convention shift?"
    worst = np.linalg.norm(errors, axis=1).max()
    print(f"{size}: corner RMS {rms:.3f} px, mean offset {mean.round(3)} px, max {worst:.3f} px")


# board shifts (x, z in the table frame, metres) that push the default board over the image's edges (640x480: the
# board spans most of the image), so that corners lie within a square of the border
EDGE_SHIFTS = [
    (0.16, 0.0),
    (-0.15, 0.08),
    (0.0, -0.12),
    (0.13, 0.10),
    (-0.16, 0.0),
    (0.0, 0.11),
    (-0.12, -0.09),
    (0.15, -0.05),
]


def test_corners_near_the_edge_are_found_and_the_planner_predicts_which() -> None:
    """A corner whose second marker is cut by the image's edge is found (CHARUCO_MIN_MARKERS = 1; OpenCV's default
    of two finds none of these views' corners within 40 px of the border), and the planner's visibility model
    (`detector_visibility`) names the corners the detector returns. Measured on these 16 views: 548 corners found,
    550 predicted, 548 in common; 78 corners 10-40 px from the border, RMS 0.036 px (with OpenCV's corners, lone
    corners kept 30 px inside: 491 / 493 / 491, 21 corners 10-40 px inside, RMS 0.122 px)."""
    from calibrate.detect import EDGE_MARGIN_PX
    from calibrate.planning import InformationModel, detector_visibility

    spec = BoardSpec(**CALIBRATION_BOARD)
    config = small_config(width=640, height=480)
    array = build_array(config)
    found, predicted, both, edge_errors = 0, 0, 0, []
    for k, (dx, dz) in enumerate(EDGE_SHIFTS):
        base = T_table_board_default(spec)
        pose = Transform(base.R, base.t + np.array([dx, 0.0, dz]))
        renderer = SceneRenderer(make_board_scene(spec, pose), config.sim.background_bgr, "3x3")
        T_rig_board = array.T_rig_table(0.0) @ pose
        for view in VIEWS:
            camera = array.cameras[view].camera
            rendered = renderer.render(camera, camera.T_cam_rig @ array.T_rig_table(0.0), np.eye(3))
            rng = np.random.default_rng([11, k, view.row, view.col])
            image = expose(np.clip(rendered.color, 0, 1), np.ones(3), np.zeros(3), 1.0, READ_NOISE_GREY_LEVELS, rng)
            detection = detect_board(image, spec)
            model = InformationModel([camera], [str(view)], 0, spec.chessboard_corners(), **detector_visibility(spec))
            expected = set(model.visible(T_rig_board).get(0, np.zeros(0, int)).tolist())
            ids = set(detection.ids.tolist())
            found, predicted, both = found + len(ids), predicted + len(expected), both + len(ids & expected)
            true, _ = camera.project(T_rig_board.apply(spec.chessboard_corners()))
            x, y = true[detection.ids].T
            border = np.minimum.reduce([x, y, 639 - x, 479 - y])
            near = (border >= EDGE_MARGIN_PX) & (border < 40)
            edge_errors.append(detection.corners[near] - true[detection.ids][near])
    errors = np.concatenate(edge_errors)
    rms = float(np.sqrt(np.mean(np.sum(errors**2, axis=1))))
    print(f"found {found}, predicted {predicted}, both {both}; {len(errors)} edge corners, RMS {rms:.3f} px")
    assert len(errors) >= 15, f"only {len(errors)} corners found within 40 px of the border"
    assert both >= 0.98 * max(found, predicted), f"found {found}, predicted {predicted}, in common {both}"
    assert rms < 0.1, f"corners 10-40 px from the border: RMS {rms:.3f} px"


def test_bgr_and_gray_give_the_same_detection() -> None:
    spec = BoardSpec()
    image, _ = sim_view(spec, (640, 480), 0, VIEWS[0])
    a = detect_board(image, spec)
    b = detect_board(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), spec)
    np.testing.assert_array_equal(a.ids, b.ids)
    np.testing.assert_array_equal(a.corners, b.corners)
    assert a.marker_count >= 10


def test_inverted_sim_board_is_detected_and_flagged() -> None:
    inverted = BoardSpec(inverted=True)
    plain = BoardSpec()
    image, expected = sim_view(inverted, (640, 480), 0, VIEWS[0])
    for spec in (inverted, plain):  # the plain spec finds nothing and retries on the inverted image
        detection = detect_board(image, spec)
        assert detection.inverted
        assert len(detection) == len(expected)
        assert np.sqrt(np.mean(np.sum((detection.corners - expected[detection.ids]) ** 2, axis=1))) < 0.15


def test_an_image_without_a_board_gives_an_empty_detection() -> None:
    detection = detect_board(np.full((120, 160, 3), 128, np.uint8), BoardSpec())
    assert isinstance(detection, BoardDetection)
    assert detection.ids.shape == (0,) and detection.ids.dtype == np.int32
    assert detection.corners.shape == (0, 2) and detection.marker_count == 0
    assert detection.image_size == (160, 120)


def test_the_wrong_spec_over_a_whole_set_is_a_config_error() -> None:
    filmed = BoardSpec()
    images = {f"r0c{i}": image for i, (image, _) in enumerate(sim_views(filmed, (640, 480)))}
    detections = detect_images(images, filmed)
    assert list(detections) == list(images)
    require_detections(detections, filmed)  # fine
    wrong = BoardSpec(dictionary="4x4_1000")
    with pytest.raises(ConfigError, match=r"found in 0 of 4 images.*4x4_1000") as info:
        require_detections(detect_images(images, wrong), wrong)
    assert "7x5" in str(info.value) and "--board" in str(info.value)
    with pytest.raises(ConfigError):
        require_detections({}, filmed)


DATA = TEST_DATA / "caliscope-4cam-charuco"
EXTRINSIC = DATA / "calibration" / "extrinsic"


def caliscope_spec() -> BoardSpec:
    import tomllib

    config = tomllib.loads((DATA / "charuco.toml").read_text())
    square_m = config["square_size_override_cm"] / 100
    assert config["dictionary"] == "DICT_4X4_1000"
    # Their obj_loc for keypoints 0, 1, 2 runs along x: "columns" counts squares along x (OpenCV's squares_x).
    return BoardSpec(
        squares_x=config["columns"],
        squares_y=config["rows"],
        square_m=square_m,
        marker_m=square_m * config["aruco_scale"],
        dictionary="4x4_1000",
        inverted=config["inverted"],
    )


def test_real_frames_match_caliscopes_detections() -> None:
    if not (EXTRINSIC / "cam_0.mp4").is_file():
        pytest.skip(f"real data absent: {EXTRINSIC / 'cam_0.mp4'}")
    spec = caliscope_spec()
    # The mp4 holds cam 0's frames in the order of its rows in timestamps.csv (sync indices 35..91).
    with (EXTRINSIC / "timestamps.csv").open() as f:
        syncs = [int(row["sync_index"]) for row in csv.DictReader(f) if row["cam_id"] == "0"]
    reference: dict[int, dict[int, tuple[float, float]]] = {}
    with (EXTRINSIC / "CHARUCO" / "xy_CHARUCO.csv").open() as f:
        for row in csv.DictReader(f):
            if row["cam_id"] == "0":
                point = (float(row["img_loc_x"]), float(row["img_loc_y"]))
                reference.setdefault(int(row["sync_index"]), {})[int(row["keypoint_id"])] = point
    wanted = {syncs.index(s): s for s in sorted(reference)[::6]}
    capture = cv2.VideoCapture(str(EXTRINSIC / "cam_0.mp4"))
    frames = {}
    for index in range(max(wanted) + 1):
        ok, frame = capture.read()
        if not ok:
            break
        if index in wanted:
            frames[wanted[index]] = frame
    capture.release()
    if not frames:
        pytest.skip("this OpenCV build cannot decode cam_0.mp4")
    offsets, theirs, ours, shared = [], 0, 0, 0
    for sync, frame in frames.items():
        detection = detect_board(frame, spec)
        assert detection.inverted
        mine = dict(zip(detection.ids.tolist(), detection.corners, strict=True))
        common = sorted(set(mine) & set(reference[sync]))
        theirs, ours, shared = theirs + len(reference[sync]), ours + len(mine), shared + len(common)
        offsets += [mine[i] - np.array(reference[sync][i]) for i in common]
    offsets = np.array(offsets)
    distance = np.linalg.norm(offsets, axis=1)
    summary = (
        f"{len(frames)} frames: {shared} shared of their {theirs} / our {ours} corners, median distance "
        f"{np.median(distance):.3f} px, mean offset {offsets.mean(axis=0).round(3)} px"
    )
    print(summary)
    assert shared >= 0.95 * theirs and shared >= 0.9 * ours, summary
    assert np.median(distance) < 0.4, summary  # same convention (no 0.5 px shift), different video decode/refinement
    assert np.abs(offsets.mean(axis=0)).max() < 0.25, summary


def test_a_corner_the_saddle_fit_cannot_refine_is_dropped_and_the_rest_keep_their_ids(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """calibrate.detect drops the corners the fit refuses (ok False) and keeps every other id with its own corner."""
    import calibrate.detect as detect

    spec = BoardSpec()
    image, expected = sim_view(spec, (640, 480), 0, VIEWS[0])
    whole = detect_board(image, spec)
    refuse = int(whole.ids[len(whole.ids) // 2])
    real = detect.refine_saddles

    def refusing(gray, corners, halves, *args, **kwargs):  # the fit, with the corner nearest `refuse`'s refused
        refined, ok = real(gray, corners, halves, *args, **kwargs)
        ok[np.argmin(np.linalg.norm(corners - expected[refuse], axis=1))] = False
        return refined, ok

    monkeypatch.setattr(detect, "refine_saddles", refusing)
    dropped = detect_board(image, spec)
    assert dropped.ids.tolist() == [i for i in whole.ids.tolist() if i != refuse]
    np.testing.assert_array_equal(dropped.corners, whole.corners[whole.ids != refuse])
    assert np.abs(dropped.corners - expected[dropped.ids]).max() < 0.2
