"""Board poses planned by uncertainty (calibrate.planning): the information model against the solver's own
covariance, the planner against random poses, and the advice a solve gives."""

from __future__ import annotations

import numpy as np
import pytest

from calibrate.observations import BoardObservations
from calibrate.planning import (
    InformationModel,
    Reach,
    SigmaTargets,
    advice,
    model_from_result,
    plan_poses,
    random_candidates,
    worst_ratio,
)
from calibrate.solver import calibrate_rig
from rig.boards import CALIBRATION_BOARD, BoardSpec
from rig.config import RigConfig
from rig.errors import ConfigError
from sim.array import build_array
from sim.board_views import observe_board

NOISE_PX = 0.2


def small_rig():
    config = RigConfig.model_validate({"rig": {"rows": 2, "cols": 3}})
    array = build_array(config)
    views = [str(v) for v in array.cameras]
    return views, [t.camera for t in array.cameras.values()]


def board_points() -> np.ndarray:
    return BoardSpec(**CALIBRATION_BOARD).chessboard_corners()


def random_poses(views, cameras, count: int, seed: int):
    model = InformationModel(cameras, views, 0, board_points())
    rng = np.random.default_rng(seed)
    camera = cameras[0]
    half_fov = tuple(np.arctan(np.array(camera.image_size) / 2 / camera.K[0, 0]))
    return [c.T_rig_board for c in random_candidates(model, count, rng, Reach(), half_fov)]


@pytest.fixture(scope="module")
def solved():
    """A 2x3 rig solved from 20 random poses of synthetic corners with 0.2 px noise."""
    views, cameras = small_rig()
    board = board_points()
    rng = np.random.default_rng(3)
    seen = []
    frames = []
    for T in random_poses(views, cameras, 60, seed=1):
        views_seen = observe_board(cameras, T, board, rng, NOISE_PX, facing_threshold=0.3)
        if len(views_seen) >= 2:
            f = len(frames)
            frames.append(f"{f:03d}")
            seen += [(c, f, ids, pixels) for c, ids, pixels in views_seen]
        if len(frames) == 20:
            break
    sizes = {v: tuple(c.image_size) for v, c in zip(views, cameras, strict=True)}
    observations = BoardObservations.from_corners(tuple(views), tuple(frames), sizes, board, seen)
    return calibrate_rig(observations), cameras


def test_information_model_is_the_solvers_covariance(solved):
    """Built from a solve's cameras, board poses and inlier corners, the model's standard deviations equal the
    solver's own (its Gauss-Markov covariance), parameter kind by kind, to 3 %."""
    result, _ = solved
    # the solver scales its covariance by the residual variance over the degrees of freedom
    cameras, frames = len(result.cameras), len(result.board_poses)
    unknowns = cameras * 9 + (cameras - 1) * 6 + frames * 6
    dof = 2 * int(result.inlier.sum()) - unknowns
    sigma = float(np.sqrt(np.sum(result.residuals_px[result.inlier] ** 2) / dof))
    model = model_from_result(result, sigma_px=sigma)
    for s in model.sigmas():
        intrinsic, extrinsic = result.intrinsic_std[s.view], result.extrinsic_std[s.view]
        fx = result.cameras[s.view].K[0, 0]
        assert s.focal_rel == pytest.approx(intrinsic[0] / fx, rel=0.03)
        assert s.principal_point_px == pytest.approx(np.sqrt((intrinsic[2] ** 2 + intrinsic[3] ** 2) / 2), rel=0.03)
        if s.view != result.reference:
            assert s.rotation_deg == pytest.approx(np.degrees(np.sqrt(np.sum(extrinsic[:3] ** 2) / 3)), rel=0.03)
            assert s.position_mm == pytest.approx(1000 * np.sqrt(np.sum(extrinsic[3:] ** 2) / 3), rel=0.03)
        else:
            assert s.rotation_deg == 0.0 and s.position_mm == 0.0


def test_the_errors_against_truth_follow_the_predicted_sigmas(solved):
    """The solve's principal point errors against the sim's truth, in units of the model's predicted sigma, are
    those of a normal variable (RMS near 1, none beyond 4.5)."""
    result, truth = solved
    model = model_from_result(result)
    ratios = []
    for s, true in zip(model.sigmas(), truth, strict=True):
        error = result.cameras[s.view].K[:2, 2] - true.K[:2, 2]
        ratios += list(error / s.principal_point_px)
    ratios = np.abs(ratios)
    assert ratios.max() < 4.5 and 0.3 < np.sqrt(np.mean(ratios**2)) < 2.0, ratios


def test_planned_poses_beat_as_many_random_ones():
    """Twelve planned poses leave every kind of uncertainty lower for the worst camera than twelve random
    reachable poses (three draws), and every planned pose is within reach and seen by a camera."""
    views, cameras = small_rig()
    targets = SigmaTargets()
    board = board_points()
    planned = InformationModel(cameras, views, 0, board, sigma_px=NOISE_PX)
    steps = plan_poses(planned, targets, max_poses=12, seed=0)
    assert len(steps) == 12
    reach = Reach()
    for step in steps:
        candidate = step.candidate
        assert reach.distance_m[0] <= candidate.centre_rig[2] <= reach.distance_m[1]
        assert reach.tilt_deg[0] <= candidate.tilt_deg <= reach.tilt_deg[1]
        assert step.cameras_seeing >= 1
    planned_worst = np.array([list(s.ratios(targets).values()) for s in planned.sigmas()]).max(axis=0)
    for seed in range(3):
        model = InformationModel(cameras, views, 0, board, sigma_px=NOISE_PX)
        added = 0
        for T in random_poses(views, cameras, 200, seed=10 + seed):
            info = model.frame_information(T)
            if info is not None:
                model.add(info)
                added += 1
            if added == 12:
                break
        random_worst = np.array([list(s.ratios(targets).values()) for s in model.sigmas()]).max(axis=0)
        assert np.all(planned_worst < random_worst), (planned_worst, random_worst)


def test_advice_counts_the_views_a_short_camera_needs(monkeypatch):
    """A camera's `views_more` is how many more views like the ones it has bring it to its targets: the same
    poses taken that many more times over meet them, and one time fewer does not (with the planner's weak prior
    made negligible: views_more counts what the views bring)."""
    import calibrate.planning

    monkeypatch.setattr(calibrate.planning, "PRIOR_STD", {k: 1e4 * v for k, v in calibrate.planning.PRIOR_STD.items()})
    views, cameras = small_rig()
    board = board_points()
    poses = random_poses(views, cameras, 40, seed=5)
    model = InformationModel(cameras, views, 0, board, sigma_px=NOISE_PX)
    infos = [info for info in (model.frame_information(T) for T in poses) if info is not None][:10]
    for info in infos:
        model.add(info)
    # targets this set of views is short of by a factor of about 2
    current = model.sigmas()
    worst_pp = max(s.principal_point_px for s in current)
    targets = SigmaTargets(focal_rel=1.0, principal_point_px=worst_pp / 2, rotation_deg=90.0, position_mm=1e4)
    found = advice(model, targets)
    worst = max(found, key=lambda a: a["worst_ratio"])
    assert worst["worst_kind"] == "principal_point" and "edges and corners" in worst["needs"]
    repeats = worst["views_more"] / worst["views"]
    assert 2.9 < repeats < 3.1  # ratio 2: (2^2 - 1) times the views it has

    def ratio_after(times: int) -> float:
        H = model.H.copy()
        for _ in range(times):
            for info in infos:
                H += model.contribution(info)
        sigmas = {s.view: s for s in model.sigmas(H)}
        return sigmas[worst["view"]].ratios(targets)["principal_point"]

    assert ratio_after(int(np.ceil(repeats))) <= 1.0 + 1e-3
    assert ratio_after(int(np.ceil(repeats)) - 1) > 1.0
    assert worst_ratio(model.sigmas(), targets)[0] == pytest.approx(worst["worst_ratio"], rel=1e-3)


def test_the_sims_plan_is_cached_and_a_broken_cache_is_planned_again(tmp_path) -> None:
    """rigctl.backends.planned_board_scene: the same plan twice (deterministic per seed), read back from
    DATA/cache/calibration-plans/ the second time, planned again when that file is broken; pose 0 is the board as
    placed; the poses are T_table_scene matrices the sim's board holder takes. A rig whose cameras cannot read the
    board's markers anywhere is refused with the reason."""
    from rigctl.backends import planned_board_scene

    spec = BoardSpec(**CALIBRATION_BOARD)
    tiny = RigConfig.model_validate({"rig": {"rows": 2, "cols": 2}, "cameras": {"width": 96, "height": 72}})
    with pytest.raises(ConfigError, match=r"no reachable board pose .* markers it can read .* 96x72"):
        planned_board_scene(tiny, spec, 5, tmp_path)  # its markers are ~5 px: nothing can be planned
    config = RigConfig.model_validate({"rig": {"rows": 2, "cols": 2}, "cameras": {"width": 320, "height": 240}})
    first = planned_board_scene(config, spec, 5, tmp_path)
    poses = first.metadata["holder_poses"]
    assert len(poses) == 5 and np.allclose(poses[0], np.eye(4))
    (cached,) = (tmp_path / "cache" / "calibration-plans").iterdir()
    assert planned_board_scene(config, spec, 5, tmp_path).metadata["holder_poses"] == poses
    cached.write_text("{broken")
    assert planned_board_scene(config, spec, 5, tmp_path).metadata["holder_poses"] == poses
    assert np.allclose(planned_board_scene(config, spec, 5, None).metadata["holder_poses"], poses)  # no cache at all
    other = planned_board_scene(config.with_updates(sim={"seed": 9}), spec, 5, tmp_path)
    assert other.metadata["holder_poses"] != poses


def test_visible_is_the_detector_rule_camera_by_camera() -> None:
    """`visible` works on every camera at once; here the same rule one camera at a time through CameraModel.project
    (a corner: edge_px inside; both its markers wholly inside by MARKER_BORDER_PX with sides of min_marker_px, or
    one such and the other cut by the edge, the corner lone_px inside; at least min_corners on 3 rows and 3
    columns), on a jittered rig and poses that cut the board."""
    from calibrate.detect import MARKER_BORDER_PX
    from calibrate.planning import aimed_candidates, detector_visibility

    config = RigConfig.model_validate({"rig": {"rows": 2, "cols": 3}})
    array = build_array(config)
    views, cameras = [str(v) for v in array.cameras], [t.camera for t in array.cameras.values()]
    spec = BoardSpec(**CALIBRATION_BOARD)
    model = InformationModel(cameras, views, 0, spec.chessboard_corners(), **detector_visibility(spec))
    markers, adjacent = spec.corner_markers()
    rng = np.random.default_rng(5)
    half_fov = tuple(np.arctan(np.array(cameras[0].image_size) / 2 / cameras[0].K[0, 0]))
    poses = random_candidates(model, 40, rng, Reach(), half_fov) + aimed_candidates(model, 2, 40, rng, Reach())

    def inside(camera, points, margin):
        pixel, z = camera.project(points)
        w, h = camera.image_size
        with np.errstate(invalid="ignore"):
            return (
                (z > 0)
                & (pixel >= margin).all(axis=1)
                & (pixel[:, 0] <= w - 1 - margin)
                & (pixel[:, 1] <= h - 1 - margin)
            )

    seen_by_some, cut = 0, 0
    for pose in poses:
        T = pose.T_rig_board
        got = model.visible(T)
        for c, camera in enumerate(cameras):
            facing = (camera.T_cam_rig.R @ T.R @ np.array([0.0, 0.0, 1.0]))[2] >= 0.3
            corners = T.apply(spec.chessboard_corners())
            quads, _ = camera.project(T.apply(markers.reshape(-1, 3)))
            quads = quads.reshape(-1, 4, 2)
            with np.errstate(invalid="ignore"):
                sides = np.linalg.norm(quads - np.roll(quads, 1, axis=1), axis=2).min(axis=1)
                whole = inside(camera, T.apply(markers.reshape(-1, 3)), MARKER_BORDER_PX).reshape(-1, 4).all(axis=1)
                readable = whole & (sides >= model.min_marker_px)
            count, cut_off = readable[adjacent].sum(axis=1), (~whole[adjacent]).sum(axis=1)
            rule = inside(camera, corners, model.edge_px) & (
                (count == 2) | ((count == 1) & (cut_off == 1) & inside(camera, corners, model.lone_px))
            )
            ids = np.flatnonzero(rule)
            rows = len(np.unique(np.round(spec.chessboard_corners()[ids, 1], 6)))
            cols = len(np.unique(np.round(spec.chessboard_corners()[ids, 0], 6)))
            expected = ids if facing and len(ids) >= model.min_corners and min(rows, cols) >= 3 else None
            if expected is None:
                assert c not in got
            else:
                np.testing.assert_array_equal(got[c], expected)
                seen_by_some += 1
                cut += len(ids) < len(corners)
    assert seen_by_some > 50 and cut > 10, (seen_by_some, cut)  # the poses exercise both the whole and the cut board
