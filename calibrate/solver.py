"""Joint calibration of every camera of the rig and every board pose in one sparse bundle adjustment.

Unknowns: per camera fx, fy, cx, cy, the distortion (5, 8 or 12 coefficients, OpenCV order) and T_cam_rig (the
reference camera defines the rig frame and stays fixed); per frame the board pose T_rig_board. Residuals: reprojected
minus detected corner, px.

The solver is Levenberg-Marquardt on the normal equations. A residual depends on one camera and one frame only, so
the Jacobian is sparse and is differenced in 4 + d + 12 groups (one parameter of every camera at once, one of every
frame at once); J^T J (a few hundred unknowns per side) is factorised densely. `scipy.optimize.least_squares`
(TRF with lsmr on the sparse Jacobian) was measured first: 12 cameras x 24 poses still unconverged after 200
evaluations and 75 s, while this converges in about 10 iterations. The robust loss (soft-L1, `loss_scale_px`) is
applied by iterative reweighting; then corners beyond `outlier_sigma` robust standard deviations are rejected and
the inliers solved again without a robust loss.

With `frame_times_s` (free-running cameras filming a moving board, see `calibrate.motion`) every view but one per
frame also gets an exposure time offset, with a weak prior, and the board moves at the velocity its neighbouring
frames give; frame columns are then differenced in three interleaved groups (a residual depends on its frame and
both neighbours) and the offsets in one more group.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import cho_factor, cho_solve
from scipy.sparse import csr_matrix

from calibrate.initialize import InitialGuess, initial_guess
from calibrate.layout import POSE, TURNTABLE, ParameterLayout
from calibrate.motion import frame_timing, moved_points
from calibrate.observations import BoardObservations
from calibrate.projection import DISTORTION_SIZES, project, projection_derivatives, rotations_from_rvecs, skew
from rig.errors import ConfigError
from rig.geometry.camera import CameraModel
from rig.geometry.transforms import Transform, rotation_from_rvec, rvec_from_rotation

log = logging.getLogger(__name__)


@dataclass
class CalibrationResult:
    """The solved rig. cameras: per view, T_cam_rig in the rig frame of `reference`; board_poses: T_rig_board per
    frame name; residuals_px: (N, 2) of every observation (inliers and outliers); inlier: (N,) bool."""

    cameras: dict[str, CameraModel]
    board_poses: dict[str, Transform]
    reference: str
    observations: BoardObservations
    residuals_px: np.ndarray
    inlier: np.ndarray
    rms_px: float
    per_camera_rms_px: dict[str, float]
    initial_per_camera_rms_px: dict[str, float]
    iterations: int
    warnings: list[str] = field(default_factory=list)
    intrinsic_std: dict[str, np.ndarray] = field(default_factory=dict)  # per view: std of fx, fy, cx, cy, dist...
    extrinsic_std: dict[str, np.ndarray] = field(default_factory=dict)  # per view: std of rvec (rad), tvec (m)
    # per view: (4 + d, 4 + d) covariance of fx, fy, cx, cy, dist... (for projection uncertainty maps)
    intrinsic_covariance: dict[str, np.ndarray] = field(default_factory=dict)
    turntable: dict | None = None  # {axis_rig, point_rig} when turntable frames were given
    # moving-board model only: per view name, per frame name, the exposure time offset (s) from the frame's clock
    time_offsets_s: dict[str, dict[str, float]] = field(default_factory=dict)

    def to_json(self) -> dict:
        """The calibration.json document (DESIGN.md schema) plus solve statistics."""
        return {
            "cameras": {view: camera.to_json() for view, camera in self.cameras.items()},
            "rms_px": self.rms_px,
            "reference_camera": self.reference,
            "per_camera_rms_px": self.per_camera_rms_px,
            "observations": int(self.observations.count),
            "outliers": int((~self.inlier).sum()),
            "warnings": self.warnings,
            **({"turntable": self.turntable} if self.turntable else {}),
            **({"time_offsets": self.time_offset_summary()} if self.time_offsets_s else {}),
        }

    def time_offset_summary(self) -> dict:
        """Per camera: how many views got an offset and their median, min and max, milliseconds."""
        cameras = {}
        for view, offsets in self.time_offsets_s.items():
            values = 1000 * np.array(list(offsets.values()))
            if len(values):
                cameras[view] = {
                    "views": len(values),
                    "median_ms": float(np.median(values)),
                    "min_ms": float(values.min()),
                    "max_ms": float(values.max()),
                }
        return {"model": "per_view_time_offset", "cameras": cameras}


def _residuals(x: np.ndarray, layout: ParameterLayout, obs: BoardObservations) -> np.ndarray:
    intrinsics, camera_rvecs, camera_tvecs, frame_poses = layout.unpack(x)
    R_cam = rotations_from_rvecs(camera_rvecs)
    R_frame = rotations_from_rvecs(frame_poses[:, :3])
    points = obs.board_points[obs.corner]
    if layout.timing is None:
        p_rig = np.einsum("nij,nj->ni", R_frame[obs.frame], points) + frame_poses[obs.frame, 3:]
    else:
        offset = layout.offsets(x)[obs.camera, obs.frame]
        p_rig = moved_points(points, obs.frame, offset, R_frame, frame_poses[:, 3:], layout.centre_board, layout.timing)
    p_cam = np.einsum("nij,nj->ni", R_cam[obs.camera], p_rig) + camera_tvecs[obs.camera]
    per_observation = intrinsics[obs.camera]
    predicted = project(p_cam, per_observation[:, :4], per_observation[:, 4:])
    residual = predicted - obs.pixel
    return np.nan_to_num(residual, nan=1e3).ravel()  # a point behind a camera is a large, finite residual


def _jacobian(x: np.ndarray, base: np.ndarray, layout: ParameterLayout, obs: BoardObservations) -> csr_matrix:
    """(2N, P) sparse: by the chain rule (`_jacobian_chain`) without the moving-board model, else by differences."""
    if layout.timing is None:
        return _jacobian_chain(x, layout, obs)
    return _jacobian_differenced(x, base, layout, obs)


def _left_jacobians(rvecs: np.ndarray) -> np.ndarray:
    """(K, 3, 3) left Jacobians of SO(3) at axis-angle vectors (K, 3): R(r + d) = exp([J_l(r) d]x) R(r) to first
    order, so d(R(r) p) / dr = -[R(r) p]x J_l(r)."""
    theta = np.linalg.norm(rvecs, axis=1)
    K = skew(rvecs)
    small = theta < 1e-5
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta**2 / 24, (1 - np.cos(safe)) / safe**2)
    b = np.where(small, 1 / 6 - theta**2 / 120, (safe - np.sin(safe)) / safe**3)
    return np.eye(3)[None] + a[:, None, None] * K + b[:, None, None] * (K @ K)


def _jacobian_chain(x: np.ndarray, layout: ParameterLayout, obs: BoardObservations) -> csr_matrix:
    """The Jacobian by the chain rule through the camera-frame point: exact for K, the camera and free-frame poses
    (rotation vectors through SO(3)'s left Jacobian); the distortion's and the projection's own derivatives and the
    turntable unknowns (only their frames' observations) differenced. Equal to `_jacobian_differenced` to its
    differencing error (tested); one pass instead of 4 + d + 12 evaluations of every residual (+10 on a turntable)."""
    intrinsics, camera_rvecs, camera_tvecs, frame_poses = layout.unpack(x)
    R_cam = rotations_from_rvecs(camera_rvecs)
    R_frame = rotations_from_rvecs(frame_poses[:, :3])
    cam, frame = obs.camera, obs.frame
    n = obs.count
    Rf_X = np.einsum("nij,nj->ni", R_frame[frame], obs.board_points[obs.corner])
    p_rig = Rf_X + frame_poses[frame, 3:]
    Rc_p = np.einsum("nij,nj->ni", R_cam[cam], p_rig)
    p_cam = Rc_p + camera_tvecs[cam]
    valid = p_cam[:, 2] > 0
    p_cam = np.where(valid[:, None], p_cam, np.array([0.0, 0.0, 1.0]))
    d_point, d_intrinsic = projection_derivatives(p_cam, intrinsics[cam, :4], intrinsics[cam, 4:])
    d_rig = np.einsum("nij,njk->nik", d_point, R_cam[cam])  # d pixel / d p_rig
    d_camera = np.concatenate(
        [-np.einsum("nij,njk->nik", d_point, skew(Rc_p) @ _left_jacobians(camera_rvecs)[cam]), d_point], axis=2
    )
    d_frame = np.concatenate(
        [-np.einsum("nij,njk->nik", d_rig, skew(Rf_X) @ _left_jacobians(frame_poses[:, :3])[frame]), d_rig], axis=2
    )
    # CSR built directly (COO's conversion was 12 of 60 s of a 228-pose solve): every observation's two rows have the
    # same columns, in the layout's order (intrinsics, camera pose, frame pose, turntable), so sorted already.
    ni = layout.intrinsic_size
    table_width = layout.offsets_start - layout.turntable_start
    width = ni + 2 * POSE + table_width
    columns = np.full((n, width), -1, dtype=np.int64)
    values = np.zeros((n, 2, width))
    columns[:, :ni] = cam[:, None] * ni + np.arange(ni)
    values[:, :, :ni] = d_intrinsic
    slots = np.array([layout.extrinsic_slot.get(c, -1) for c in range(layout.cameras)])[cam]
    moving = slots >= 0
    columns[moving, ni : ni + POSE] = layout.extrinsics_start + slots[moving, None] * POSE + np.arange(POSE)
    values[:, :, ni : ni + POSE] = d_camera
    frame_slots = layout.frame_slot[frame]
    free = frame_slots >= 0
    columns[free, ni + POSE : ni + 2 * POSE] = layout.frames_start + frame_slots[free, None] * POSE + np.arange(POSE)
    values[:, :, ni + POSE : ni + 2 * POSE] = d_frame
    on_table = ~free
    if layout.turntable_rad and on_table.any():
        table_obs = obs.select(on_table)
        table_base = _residuals(x, layout, table_obs)
        columns[on_table, ni + 2 * POSE :] = layout.turntable_start + np.arange(table_width)
        for k, column in enumerate(range(layout.turntable_start, layout.offsets_start)):
            step = 1e-6 * max(abs(x[column]), 1e-2)
            shifted = x.copy()
            shifted[column] += step
            delta = ((_residuals(shifted, layout, table_obs) - table_base) / step).reshape(-1, 2)
            values[on_table, :, ni + 2 * POSE + k] = delta
    columns[~valid] = -1  # a point behind its camera: a constant residual
    used = np.repeat(columns >= 0, 2, axis=0)
    indices = np.repeat(columns, 2, axis=0)[used]
    data = values.reshape(2 * n, width)[used]
    indptr = np.concatenate([[0], np.cumsum(used.sum(axis=1))])
    return csr_matrix((data, indices, indptr), shape=(2 * n, len(x)))


def _jacobian_differenced(
    x: np.ndarray, base: np.ndarray, layout: ParameterLayout, obs: BoardObservations
) -> csr_matrix:
    """Forward differences, one evaluation per column group; (2N, P) sparse."""
    rows, cols, values = [], [], []
    observation_rows = np.arange(obs.count)
    for group in layout.groups():
        step = 1e-6 * np.maximum(np.abs(x[group]), 1e-2)
        shifted = x.copy()
        shifted[group] += step
        delta = (_residuals(shifted, layout, obs) - base).reshape(-1, 2)
        owner = layout.owner_columns(obs.camera, obs.frame, group)
        used = owner >= 0
        scale = np.zeros(len(x))
        scale[group] = 1.0 / step
        for axis in (0, 1):
            rows.append(2 * observation_rows[used] + axis)
            cols.append(owner[used])
            values.append(delta[used, axis] * scale[owner[used]])
    return csr_matrix(
        (np.concatenate(values), (np.concatenate(rows), np.concatenate(cols))), shape=(2 * obs.count, len(x))
    )


def _levenberg_marquardt(
    x: np.ndarray, layout: ParameterLayout, obs: BoardObservations, loss_scale_px: float | None, iterations: int
) -> tuple[np.ndarray, int]:
    """Minimise the (optionally soft-L1 reweighted) reprojection error from x, plus the layout's prior if it has
    one; returns x and the iterations used."""
    damping = 1e-3
    residual = _residuals(x, layout, obs)
    prior = layout.prior()

    def weights(r: np.ndarray) -> np.ndarray:
        if loss_scale_px is None:
            return np.ones(len(r))
        norm = np.linalg.norm(r.reshape(-1, 2), axis=1)
        return np.repeat(1.0 / np.sqrt(1.0 + (norm / loss_scale_px) ** 2), 2)

    def cost(r: np.ndarray, at: np.ndarray) -> float:
        if loss_scale_px is None:
            value = float(r @ r)
        else:
            norm2 = np.sum(r.reshape(-1, 2) ** 2, axis=1)
            value = float(np.sum(2 * loss_scale_px**2 * (np.sqrt(1 + norm2 / loss_scale_px**2) - 1)))
        return value if prior is None else value + float(np.sum(prior * at**2))

    current = cost(residual, x)
    for iteration in range(1, iterations + 1):
        J = _jacobian(x, residual, layout, obs)
        w = weights(residual)
        Jw = J.multiply(w[:, None]).tocsr()
        JTJ = (J.T @ Jw).toarray()
        gradient = Jw.T @ residual
        if prior is not None:
            JTJ[np.diag_indices_from(JTJ)] += prior
            gradient = gradient + prior * x
        diagonal = np.maximum(np.diag(JTJ), 1e-12)
        improved = False
        for _ in range(12):
            try:
                step = -cho_solve(cho_factor(JTJ + damping * np.diag(diagonal)), gradient)
            except np.linalg.LinAlgError:
                damping *= 10
                continue
            candidate = x + step
            candidate_residual = _residuals(candidate, layout, obs)
            candidate_cost = cost(candidate_residual, candidate)
            if candidate_cost < current:
                improved = True
                relative = (current - candidate_cost) / max(current, 1e-300)
                x, residual, current = candidate, candidate_residual, candidate_cost
                damping = max(damping / 10, 1e-9)
                break
            damping *= 10
        if not improved or relative < 1e-10:
            return x, iteration
    return x, iterations


def _parameter_std(
    x: np.ndarray, layout: ParameterLayout, obs: BoardObservations
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Standard deviations from the inverse of J^T J scaled by the residual variance (the Gauss-Markov covariance at
    the solution): intrinsics (C, 4 + d), camera rvec/tvec (C, 6) (zero for the reference camera), and the intrinsic
    covariance blocks (C, 4 + d, 4 + d)."""
    residual = _residuals(x, layout, obs)
    J = _jacobian(x, residual, layout, obs)
    JTJ = (J.T @ J).toarray()
    prior = layout.prior()
    if prior is not None:
        JTJ[np.diag_indices_from(JTJ)] += prior
    dof = max(len(residual) - len(x), 1)
    variance = float(residual @ residual) / dof
    try:  # the gauge is fixed (the reference camera), so J^T J is positive definite: Cholesky, 5x faster than pinv
        covariance = cho_solve(cho_factor(JTJ), np.eye(len(JTJ))) * variance
    except np.linalg.LinAlgError:
        covariance = np.linalg.pinv(JTJ) * variance
    std = np.sqrt(np.maximum(np.diag(covariance), 0))
    extrinsic = np.zeros((layout.cameras, POSE))
    extrinsic[layout.moving] = std[layout.extrinsics_start : layout.frames_start].reshape(-1, POSE)
    n = layout.intrinsic_size
    blocks = np.stack([covariance[c * n : (c + 1) * n, c * n : (c + 1) * n] for c in range(layout.cameras)])
    return std[: layout.extrinsics_start].reshape(layout.cameras, n), extrinsic, blocks


def _pack(guess: InitialGuess, layout: ParameterLayout) -> np.ndarray:
    x = np.zeros(layout.size)
    for c in range(layout.cameras):
        K = guess.K[c]
        dist = np.zeros(layout.distortion)
        dist[:5] = guess.dist[c]
        x[c * layout.intrinsic_size : (c + 1) * layout.intrinsic_size] = [K[0, 0], K[1, 1], K[0, 2], K[1, 2], *dist]
    for c, slot in layout.extrinsic_slot.items():
        T = guess.T_cam_ref[c]
        x[layout.extrinsics_start + slot * POSE : layout.extrinsics_start + (slot + 1) * POSE] = [*T.rvec(), *T.t]
    for f in layout.free_frames:
        T = guess.T_ref_board[f]
        start = layout.frames_start + layout.frame_slot[f] * POSE
        x[start : start + POSE] = [*T.rvec(), *T.t]
    if layout.turntable_rad:
        axis, point, T0 = _turntable_start(guess, layout.turntable_rad)
        layout.set_axis_start(axis, point)
        x[layout.turntable_start + 4 : layout.turntable_start + TURNTABLE] = [*T0.rvec(), *T0.t]
    return x


def _turntable_start(guess: InitialGuess, angles: dict[int, float]) -> tuple[np.ndarray, np.ndarray, Transform]:
    """Axis, a point on it and the board pose at 0 deg from the per-frame board poses of the turntable frames."""
    frames = sorted(angles, key=lambda f: abs(angles[f]))
    first = frames[0]
    T_first = guess.T_ref_board[first]
    axis_sum, rows, rhs = np.zeros(3), [], []
    for f in frames[1:]:
        T = guess.T_ref_board[f]
        R_rel = T.R @ T_first.R.T
        rvec = rvec_from_rotation(R_rel)
        if np.linalg.norm(rvec) > 1e-6:
            axis_sum += np.sign(angles[f] - angles[first]) * rvec / np.linalg.norm(rvec)
        rows.append(np.eye(3) - R_rel)
        rhs.append(T.t - R_rel @ T_first.t)
    if len(rows) < 2 or np.linalg.norm(axis_sum) < 1e-9:
        raise ConfigError("the turntable frames need at least 3 distinct angles to find the axis")
    axis = axis_sum / np.linalg.norm(axis_sum)
    point = np.linalg.lstsq(np.concatenate(rows), np.concatenate(rhs), rcond=None)[0]
    R_back = rotation_from_rvec(-axis * angles[first])
    T0 = Transform(R_back @ T_first.R, R_back @ (T_first.t - point) + point)
    return axis, point, T0


def calibrate_rig(
    observations: BoardObservations,
    distortion: int = 5,
    loss: str = "soft_l1",  # or "linear"
    loss_scale_px: float = 1.0,
    outlier_sigma: float = 4.5,
    reference: str | None = None,
    max_evaluations: int = 100,
    turntable_deg: dict[str, float] | None = None,
    frame_times_s: Mapping[str, float] | None = None,
) -> CalibrationResult:
    """Solve every camera and board pose jointly (see the module docstring). `turntable_deg` names the frames where
    the board stood still on the turntable at a commanded angle (degrees); they also give the table's axis.
    `frame_times_s` (frame name -> seconds) switches on the moving-board model for free-running cameras
    (`calibrate.motion`): one exposure time offset per view, in `time_offsets_s` of the result."""
    if distortion not in DISTORTION_SIZES:
        raise ConfigError(f"distortion model must have one of {DISTORTION_SIZES} coefficients, got {distortion}")
    if frame_times_s is not None and turntable_deg:
        raise ConfigError(
            "the moving-board model (frame times) and turntable frames cannot be combined: turntable frames are "
            "triggered with the board at rest; solve them without frame times"
        )
    unseen = set(range(len(observations.frames))) - set(observations.frame.tolist())
    if unseen:
        log.info("%d frames have no detections and are left out", len(unseen))
        observations = observations.without_frames(unseen)
    reference_index = None if reference is None else observations.views.index(reference)
    guess = initial_guess(observations, reference_index)
    weak = set(range(len(observations.frames))) - set(guess.T_ref_board)
    if weak:
        # No camera saw enough of the board in these frames to place it: leave them out and start again.
        log.info("%d frames have too few corners in every camera and are left out", len(weak))
        observations = observations.without_frames(weak)
        guess = initial_guess(observations, reference_index)
    angles = {
        observations.frames.index(name): float(deg)
        for name, deg in (turntable_deg or {}).items()
        if name in observations.frames
    }
    timing, offset_views = None, None
    if frame_times_s is not None:
        timing = frame_timing(observations.frames, frame_times_s)
        offset_views = _offset_views(observations, guess.reference)
    layout = ParameterLayout(
        len(observations.views),
        len(observations.frames),
        guess.reference,
        distortion,
        angles,
        timing,
        offset_views,
        observations.board_points.mean(axis=0),
    )
    x0 = _pack(guess, layout)
    robust_x, robust_iterations = _levenberg_marquardt(
        x0, layout, observations, loss_scale_px if loss == "soft_l1" else None, max_evaluations
    )
    residual = _residuals(robust_x, layout, observations).reshape(-1, 2)
    sigma = 1.4826 * np.median(np.abs(residual))  # robust per-coordinate standard deviation
    inlier = np.linalg.norm(residual, axis=1) <= outlier_sigma * sigma * np.sqrt(2)
    log.info("robust solve: %d iterations, sigma %.3f px, %d outliers", robust_iterations, sigma, (~inlier).sum())
    final_x, final_iterations = _levenberg_marquardt(
        robust_x, layout, observations.select(inlier), None, max_evaluations
    )
    all_residuals = _residuals(final_x, layout, observations).reshape(-1, 2)
    intrinsic_std, extrinsic_std, intrinsic_covariance = _parameter_std(final_x, layout, observations.select(inlier))
    result = _result(final_x, layout, observations, all_residuals, inlier, guess, robust_iterations + final_iterations)
    result.intrinsic_std = {view: intrinsic_std[c] for c, view in enumerate(observations.views)}
    result.extrinsic_std = {view: extrinsic_std[c] for c, view in enumerate(observations.views)}
    result.intrinsic_covariance = {view: intrinsic_covariance[c] for c, view in enumerate(observations.views)}
    if layout.turntable_rad:
        axis, point = layout.axis_and_point(final_x)
        result.turntable = {"axis_rig": axis.tolist(), "point_rig": (point - (point @ axis) * axis).tolist()}
    if offset_views:
        offsets = layout.offsets(final_x)
        result.time_offsets_s = {view: {} for view in observations.views}
        for c, f in offset_views:
            result.time_offsets_s[observations.views[c]][observations.frames[f]] = float(offsets[c, f])
    return result


def _offset_views(observations: BoardObservations, reference: int) -> list[tuple[int, int]]:
    """The views (camera, frame) that get a time offset: all but each frame's clock camera (the reference camera
    if it saw the frame, else the lowest-numbered camera that did)."""
    seen = sorted(set(zip(observations.camera.tolist(), observations.frame.tolist(), strict=True)))
    cameras_of: dict[int, list[int]] = {}
    for c, f in seen:
        cameras_of.setdefault(f, []).append(c)
    clock = {f: reference if reference in cameras else min(cameras) for f, cameras in cameras_of.items()}
    return [(c, f) for c, f in seen if c != clock[f]]


def _result(
    x: np.ndarray,
    layout: ParameterLayout,
    obs: BoardObservations,
    residuals: np.ndarray,
    inlier: np.ndarray,
    guess: InitialGuess,
    iterations: int,
) -> CalibrationResult:
    intrinsics, camera_rvecs, camera_tvecs, frame_poses = layout.unpack(x)
    cameras = {}
    per_camera = {}
    for c, view in enumerate(obs.views):
        fx, fy, cx, cy = intrinsics[c, :4]
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        cameras[view] = CameraModel(
            tuple(obs.image_sizes[view]), K, intrinsics[c, 4:], Transform.from_rvec(camera_rvecs[c], camera_tvecs[c])
        )
        mine = (obs.camera == c) & inlier
        per_camera[view] = float(np.sqrt(np.mean(np.sum(residuals[mine] ** 2, axis=1)))) if mine.any() else float("nan")
    board_poses = {
        obs.frames[f]: Transform.from_rvec(frame_poses[f, :3], frame_poses[f, 3:]) for f in range(layout.frames)
    }
    rms = float(np.sqrt(np.mean(np.sum(residuals[inlier] ** 2, axis=1))))
    return CalibrationResult(
        cameras=cameras,
        board_poses=board_poses,
        reference=obs.views[layout.reference],
        observations=obs,
        residuals_px=residuals,
        inlier=inlier,
        rms_px=rms,
        per_camera_rms_px=per_camera,
        initial_per_camera_rms_px={obs.views[c]: r for c, r in guess.per_camera_rms_px.items()},
        iterations=iterations,
        warnings=_conditioning_warnings(cameras, board_poses, obs),
    )


def _conditioning_warnings(
    cameras: dict[str, CameraModel], board_poses: dict[str, Transform], obs: BoardObservations
) -> list[str]:
    """Cameras that only saw the board nearly face-on: their focal length is poorly determined."""
    warnings = []
    for c, view in enumerate(obs.views):
        frames = np.unique(obs.frame[obs.camera == c])
        tilts = []
        for f in frames:
            R_cam_board = cameras[view].T_cam_rig.R @ board_poses[obs.frames[f]].R
            tilts.append(np.degrees(np.arccos(np.clip(abs(R_cam_board[2, 2]), 0, 1))))
        if tilts and max(tilts) < 10.0:
            warnings.append(
                f"camera {view}: every board pose it saw is within {max(tilts):.1f} deg of face-on; its focal length "
                "is poorly conditioned — tilt the board (20-45 deg) in some poses"
            )
    return warnings
