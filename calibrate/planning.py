"""Board poses planned by uncertainty: which pose to take next so that the worst camera's calibration improves most,
and when to stop (pure: cameras and board poses in, standard deviations and poses out).

The information a board pose brings. Every corner a camera sees gives two residuals; their derivatives with respect
to that camera's parameters (fx, fy, cx, cy, the d distortion coefficients and, for every camera but the reference,
a small rotation w and shift s of its pose: R_cam_rig = exp(w) R, t_cam_rig = t + s) and to the board pose (a small
rotation and shift of T_rig_board in the rig frame) follow by the chain rule through the camera-frame point (exact
for the pose and K; the distortion's and the projection's own derivatives differenced, vectorised over every
corner). The board pose is a nuisance: its 6 unknowns are eliminated (Schur complement), so a pose adds
`D - B Hpp^-1 B^T` to the cameras' information, D block-diagonal (one block per camera that saw it) and the second
term of rank 6. Summed over the poses and inverted (times the corner noise sigma^2), it is the Gauss-Markov
covariance of the joint solve (`calibrate.solver`), which the solver's own standard deviations follow (tested). A weak
prior (`PRIOR_STD`) keeps it invertible before every camera has seen enough.

What is judged, per camera: the standard deviation of the focal length (relative), of the principal point (per axis,
sqrt(trace / 2)), of the rotation (sqrt(trace / 3), in degrees) and of the position t_cam_rig (sqrt(trace / 3), mm)
— the figures `calibrate.truth` compares with the sim's truth — each as a ratio to its target (`SigmaTargets`), and
the projection uncertainty over the image (as mrcal defines it: the spread of a pixel's projection through the lens
parameters, here the intrinsic block, at a grid of image points) reported beside. A camera is done when every ratio
is <= 1. The defaults are the issue's error targets over the 95 % quantile of the largest of 48 cameras' errors in
units of their standard deviations (`SigmaTargets`), so that the worst camera meets its error target with 95 %
confidence.

The planner (`plan_poses`) is greedy: at each step it scores candidate poses — 60 random reachable poses, and 110
aimed at the three worst cameras' image corners and edges at several distances and tilts — by the largest ratio over
all cameras after adding each (ties by the sum of squared ratios above 1): ranked by a per-camera update (a few ms a
candidate), the best 6 scored exactly (the whole matrix inverted again), the best of those kept. About 1.8 s a step
for 48 cameras on 2 cores.

Why the principal point is the hard part (measured on the 48-camera sim): a principal point shift and a small turn
of a narrow-lens camera move its image alike to first order, and their second-order difference (about (x / f)^2 at
the image's edge) is most of what the tangential coefficients p1, p2 also do. With p1, p2 held the principal point's
sigma falls 2.6x (0.69 -> 0.26 px worst, the present 40 poses at 0.12 px noise); fixing k1..k3 or fx, fy changes it
by under 1 %. So the principal point needs many corners near the image's edges and corners: that is what the aimed
candidates give.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.linalg import cho_factor, cho_solve

from calibrate.detect import EDGE_MARGIN_PX, MARKER_BORDER_PX, MIN_MARKER_SIDE_PX, SINGLE_MARKER_EDGE_PX
from calibrate.projection import project, projection_derivatives, skew
from rig.boards import AprilGridSpec
from rig.geometry.camera import CameraModel
from rig.geometry.transforms import Transform, rotation_about_axis

POSE = 6
# The prior (one standard deviation) that keeps the information invertible: far wider than any solve's result.
# A distortion coefficient's is what moves the image's corner by `dist_edge_px` (k3 multiplies r^7 there, so its
# prior is wide: a fixed 1.0 for every coefficient was measured to bind k1..k3 and the focal length with them).
PRIOR_STD = {"focal_rel": 0.2, "pp_px": 100.0, "dist_edge_px": 100.0, "rot_rad": 0.2, "pos_m": 0.2}
# the power of the normalised radius each distortion coefficient moves a point by (OpenCV's order)
DISTORTION_POWERS = (3, 5, 2, 2, 7, 3, 5, 7, 2, 4, 2, 4)


@dataclass(frozen=True)
class SigmaTargets:
    """Per-camera standard deviations a calibration must reach: each of the issue's error targets over the 95 %
    quantile of the largest of 48 cameras' errors in units of their sigma (a camera's error within its target with
    probability 0.95^(1/48) = 0.99893): 3.27 for a focal length (normal), 3.70 for a principal point (2 coordinates,
    chi 2), 4.02 for a rotation or a position (chi 3). With OpenCV's corners (0.055 px a coordinate) these targets
    ran the 48-camera plan into the 400-pose cap, and the targets were the error targets / 3 (a 58 % chance for the
    principal point); with the saddle fit's corners (0.023 px) the 48-camera plan meets them in 75 poses
    (docs/calibration.md)."""

    focal_rel: float = 0.05e-2 / 3.27  # fx, relative
    principal_point_px: float = 0.3 / 3.70  # per axis
    rotation_deg: float = 0.05 / 4.02  # per axis
    position_mm: float = 0.5 / 4.02  # per axis, of t_cam_rig

    def to_json(self) -> dict[str, float]:
        return _figures_json(self)


# each kind judged, and the field SigmaTargets and CameraSigmas keep it in
KINDS = {
    "focal": "focal_rel",
    "principal_point": "principal_point_px",
    "rotation": "rotation_deg",
    "position": "position_mm",
}


def _figures_json(figures: SigmaTargets | CameraSigmas) -> dict[str, float]:
    """The four figures as the documents write them (focal in percent)."""
    return {
        "focal_pct": 100 * figures.focal_rel,
        "principal_point_px": figures.principal_point_px,
        "rotation_deg": figures.rotation_deg,
        "position_mm": figures.position_mm,
    }


@dataclass(frozen=True)
class Reach:
    """Where the board can be put, in the rig frame (x right, y down, z from the array towards the subject): its
    centre's distance from the array, how far off the array's axis (as a fraction of the cameras' half field of
    view at that distance, beyond 1 the board reaches out of the middle cameras' views), its tilt from facing the
    array and its roll about its own normal."""

    distance_m: tuple[float, float] = (0.45, 1.5)
    lateral: float = 1.3
    tilt_deg: tuple[float, float] = (0.0, 50.0)
    roll_deg: tuple[float, float] = (-45.0, 45.0)


@dataclass
class CameraSigmas:
    """One camera's predicted standard deviations (see the module docstring)."""

    view: str
    focal_rel: float
    principal_point_px: float
    rotation_deg: float
    position_mm: float
    projection_px: float = float("nan")  # the worst over the image of the intrinsic projection uncertainty

    def ratios(self, targets: SigmaTargets) -> dict[str, float]:
        return {kind: getattr(self, name) / getattr(targets, name) for kind, name in KINDS.items()}

    def to_json(self) -> dict[str, float]:
        return {**_figures_json(self), "projection_px": self.projection_px}


@dataclass
class FrameInformation:
    """What one board pose adds to the cameras' information (before the noise scale): `cameras` that saw it, D
    blocks (p x p) and B blocks (p x 6) per camera, Hpp (6 x 6), and the corners each camera saw."""

    cameras: list[int]
    D: dict[int, np.ndarray]
    B: dict[int, np.ndarray]
    Hpp: np.ndarray
    corners: dict[int, np.ndarray] = field(default_factory=dict)


class InformationModel:
    """The cameras' information matrix over board poses (see the module docstring). cameras: the current estimate
    (or the rig's nominal design) in the rig frame of `reference`; board_points (M, 3) in the board frame."""

    def __init__(
        self,
        cameras: Sequence[CameraModel],
        views: Sequence[str],
        reference: int,
        board_points: np.ndarray,
        distortion: int = 5,
        sigma_px: float = 0.15,
        min_corners: int = 8,
        front: np.ndarray | None = None,
        markers: tuple[np.ndarray, np.ndarray] | None = None,
        edge_px: float = 2.0,
        lone_px: float = 2.0,
        min_marker_px: float = 0.0,
    ):
        self.cameras = list(cameras)
        # R_front_board: the board frame in the frame of its printed front (x along it, y down, z into the sheet):
        # identity for ChArUco, a half turn about x for an AprilGrid (Kalibr's z comes out of the sheet)
        self.front = np.eye(3) if front is None else np.asarray(front, dtype=np.float64)
        self.views = list(views)
        self.reference = reference
        self.board = np.asarray(board_points, dtype=np.float64)
        self.distortion = distortion
        self.sigma_px = sigma_px
        self.min_corners = min_corners
        # what the detector needs to return a corner (the spec's `corner_markers` and `detector_visibility`): its
        # adjacent markers readable, or one of two with the other cut by the edge (see visible, calibrate.detect)
        self.markers = None if markers is None else np.asarray(markers[0], dtype=np.float64).reshape(-1, 3)
        self.adjacent = None if markers is None else np.asarray(markers[1], dtype=np.int64)
        self.edge_px = edge_px
        self.lone_px = lone_px
        self.min_marker_px = min_marker_px
        self.n_intrinsic = 4 + distortion
        self.sizes = [self.n_intrinsic + (0 if c == reference else POSE) for c in range(len(self.cameras))]
        self.starts = np.concatenate([[0], np.cumsum(self.sizes)]).astype(int)
        self.size = int(self.starts[-1])
        self.K = np.array([[c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2]] for c in self.cameras])
        self.dist = np.zeros((len(self.cameras), distortion))
        for c, camera in enumerate(self.cameras):
            coefficients = np.asarray(camera.dist, dtype=np.float64).ravel()[:distortion]
            self.dist[c, : len(coefficients)] = coefficients
        self.image_sizes = np.array([c.image_size for c in self.cameras], dtype=np.float64)
        # (M, rows) and (M, columns) one-hot: the board row and column of each corner (visible's 3 x 3 rule)
        _, row_index = np.unique(np.round(self.board[:, 1], 6), return_inverse=True)
        _, col_index = np.unique(np.round(self.board[:, 0], 6), return_inverse=True)
        self._row_of = np.eye(row_index.max() + 1, dtype=np.int64)[row_index]
        self._col_of = np.eye(col_index.max() + 1, dtype=np.int64)[col_index]
        self.R = np.stack([c.T_cam_rig.R for c in self.cameras])
        self.t = np.stack([c.T_cam_rig.t for c in self.cameras])
        self.H = np.diag(self._prior())
        self.frames = 0
        self.view_counts: dict[int, int] = {}  # camera index -> the poses it saw

    def _prior(self) -> np.ndarray:
        values = []
        for c, camera in enumerate(self.cameras):
            fx, fy = self.K[c, :2]
            w, h = camera.image_size
            edge = np.hypot(w / 2 / fx, h / 2 / fy)  # the image corner's normalised radius
            p = [
                fx * PRIOR_STD["focal_rel"],
                fy * PRIOR_STD["focal_rel"],
                PRIOR_STD["pp_px"],
                PRIOR_STD["pp_px"],
                *(PRIOR_STD["dist_edge_px"] / (fx * edge**power) for power in DISTORTION_POWERS[: self.distortion]),
            ]
            if c != self.reference:
                p += [PRIOR_STD["rot_rad"]] * 3 + [PRIOR_STD["pos_m"]] * 3
            values += p
        # information in units of the corner noise: H = J^T J / sigma^2 is kept as J^T J, so the prior is scaled
        return (self.sigma_px / np.array(values)) ** 2

    # -- what a pose shows each camera -------------------------------------------------------------------------

    def visible(self, T_rig_board: Transform) -> dict[int, np.ndarray]:
        """Per camera index: the ids of the corners it would detect with the board at this pose: the board's printed
        side facing it, each corner `edge_px` inside the image and (with `markers`) its adjacent markers readable:
        wholly in the image by the detector's MARKER_BORDER_PX, their shortest side at least `min_marker_px` (or
        one of two, the corner then `lone_px` inside); at least `min_corners`, on 3 rows and 3 columns. Measured
        against the detector on sim renders in tests/calibrate/test_detect.py. Every camera at once: the planner
        asks this of ~170 poses a step, and one projection call per camera and point set took 3/4 of a step's
        time."""
        # into the sheet, in each camera: beyond ~73 deg from face-on a detector no longer reads the markers
        facing = np.flatnonzero((self.R @ (T_rig_board.R @ self.front.T[:, 2]))[:, 2] >= 0.3)
        if not len(facing):
            return {}
        corners = len(self.board)
        points = self.board if self.markers is None else np.concatenate([self.board, self.markers])
        pixel, z = self._project_all(facing, T_rig_board.apply(points))
        inside = self._inside_by(facing, pixel, z, self.edge_px)[:, :corners]
        if self.markers is not None:
            whole = self._inside_by(facing, pixel, z, MARKER_BORDER_PX)[:, corners:].reshape(len(facing), -1, 4)
            quads = pixel[:, corners:].reshape(len(facing), -1, 4, 2)
            with np.errstate(invalid="ignore"):  # NaN behind a camera: not whole anyway
                sides = np.linalg.norm(quads - np.roll(quads, 1, axis=2), axis=3).min(axis=2)
                whole_marker = whole.all(axis=2)
                readable = whole_marker & (sides >= self.min_marker_px)
            count = readable[:, self.adjacent].sum(axis=2)
            full = count == self.adjacent.shape[1]
            # one of two markers readable: only where the other is cut by the edge (a whole marker too small to read
            # takes its corners with it, as in the detector), and the corner must be further in
            whole_count = whole_marker[:, self.adjacent].sum(axis=2)
            lone = (count == 1) & (whole_count == 1) & (self.adjacent.shape[1] > 1)
            inside &= full | (lone & self._inside_by(facing, pixel[:, :corners], z[:, :corners], self.lone_px))
        rows = (inside.astype(np.int64) @ self._row_of).astype(bool).sum(axis=1)
        cols = (inside.astype(np.int64) @ self._col_of).astype(bool).sum(axis=1)
        ok = (inside.sum(axis=1) >= self.min_corners) & (rows >= 3) & (cols >= 3)
        return {int(facing[k]): np.flatnonzero(inside[k]) for k in np.flatnonzero(ok)}

    def _project_all(self, cams: np.ndarray, points_rig: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (C, N, 2) and depths (C, N) of rig points (N, 3) in cameras `cams` (C,), the model's K and
        distortion (NaN pixels behind a camera)."""
        p_cam = np.einsum("cij,nj->cni", self.R[cams], points_rig) + self.t[cams][:, None, :]
        n = len(points_rig)
        pixel = project(p_cam.reshape(-1, 3), np.repeat(self.K[cams], n, axis=0), np.repeat(self.dist[cams], n, axis=0))
        return pixel.reshape(len(cams), n, 2), p_cam[:, :, 2]

    def _inside_by(self, cams: np.ndarray, pixel: np.ndarray, z: np.ndarray, margin_px: float) -> np.ndarray:
        """(C, N) bool: the pixels in front of cameras `cams` and `margin_px` inside their images."""
        w, h = self.image_sizes[cams, 0, None], self.image_sizes[cams, 1, None]
        x, y = pixel[:, :, 0], pixel[:, :, 1]
        with np.errstate(invalid="ignore"):
            return (z > 0) & (x >= margin_px) & (y >= margin_px) & (x <= w - 1 - margin_px) & (y <= h - 1 - margin_px)

    # -- derivatives ------------------------------------------------------------------------------------------

    def _jacobians(self, cam: np.ndarray, p_rig: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Derivatives of the pixels of rig points p_rig (N, 3) seen by cameras cam (N,): (N, 2, n + 6) for the
        camera's intrinsics, rotation w and shift s; (N, 2, 6) for the board pose's rotation and shift in the rig
        frame. The chain rule through the camera point, whose pixel derivative and the distortion's are
        differenced (the distortion is cheap; the rest is exact)."""
        Rp = np.einsum("nij,nj->ni", self.R[cam], p_rig)
        d_point, d_intrinsic = projection_derivatives(Rp + self.t[cam], self.K[cam], self.dist[cam])
        ni = self.n_intrinsic
        J_cam = np.zeros((len(cam), 2, ni + POSE))
        J_cam[:, :, :ni] = d_intrinsic
        # exp(w) R p + t + s: d/dw_j = e_j x (R p), d/ds_j = e_j
        J_cam[:, :, ni : ni + 3] = -np.einsum("nij,njk->nik", d_point, skew(Rp))
        J_cam[:, :, ni + 3 :] = d_point
        # the board: exp(phi) p_rig + rho, in the camera R_cam (.)
        d_rig = np.einsum("nij,njk->nik", d_point, self.R[cam])
        J_pose = np.concatenate([-np.einsum("nij,njk->nik", d_rig, skew(p_rig)), d_rig], axis=2)
        return J_cam, J_pose

    def frame_information(self, T_rig_board: Transform, corners: dict[int, np.ndarray] | None = None):
        """The information of one pose (see FrameInformation); `corners` (camera index -> corner ids) as detected,
        else as `visible` predicts. None if no camera sees it."""
        corners = self.visible(T_rig_board) if corners is None else corners
        corners = {c: np.asarray(ids) for c, ids in corners.items() if len(ids)}
        if not corners:
            return None
        cams = sorted(corners)
        cam = np.concatenate([np.full(len(corners[c]), c) for c in cams])
        p_rig = T_rig_board.apply(self.board[np.concatenate([corners[c] for c in cams])])
        J_cam, J_pose = self._jacobians(cam, p_rig)
        ni = self.n_intrinsic
        D, B = {}, {}
        Hpp = np.zeros((POSE, POSE))
        offset = 0
        for c in cams:
            k = len(corners[c])
            Jc = J_cam[offset : offset + k].reshape(2 * k, -1)
            Jp = J_pose[offset : offset + k].reshape(2 * k, POSE)
            if c == self.reference:
                Jc = Jc[:, :ni]
            D[c] = Jc.T @ Jc
            B[c] = Jc.T @ Jp
            Hpp += Jp.T @ Jp
            offset += k
        return FrameInformation(cams, D, B, Hpp, corners)

    def contribution(self, info: FrameInformation) -> np.ndarray:
        """The frame's information as a full (size, size) matrix (pose eliminated)."""
        H = np.zeros((self.size, self.size))
        index = np.concatenate([np.arange(self.starts[c], self.starts[c + 1]) for c in info.cameras])
        Bs = np.concatenate([info.B[c] for c in info.cameras])
        block = -Bs @ np.linalg.solve(info.Hpp, Bs.T)
        H[np.ix_(index, index)] += block
        for c in info.cameras:
            s = slice(self.starts[c], self.starts[c + 1])
            H[s, s] += info.D[c]
        return H

    def add(self, info: FrameInformation | None) -> None:
        if info is not None:
            self.H += self.contribution(info)
            self.frames += 1
            for c in info.cameras:
                self.view_counts[c] = self.view_counts.get(c, 0) + 1

    # -- standard deviations ----------------------------------------------------------------------------------

    def sigmas(self, H: np.ndarray | None = None, projection: bool = False) -> list[CameraSigmas]:
        H = self.H if H is None else H
        covariance = cho_solve(cho_factor(H), np.eye(self.size)) * self.sigma_px**2
        return self._sigmas_from(covariance, projection)

    def _sigmas_from(self, covariance: np.ndarray, projection: bool = False) -> list[CameraSigmas]:
        out = self._sigmas_from_diagonal(np.diag(covariance))
        if projection:
            ni = self.n_intrinsic
            for c, sig in enumerate(out):
                s = self.starts[c]
                sig.projection_px = self.projection_uncertainty(c, covariance[s : s + ni, s : s + ni])
        return out

    def _sigmas_from_diagonal(self, diagonal: np.ndarray) -> list[CameraSigmas]:
        out = []
        ni = self.n_intrinsic
        for c, view in enumerate(self.views):
            s = self.starts[c]
            diag = diagonal[s : self.starts[c + 1]]
            focal = np.sqrt(diag[0]) / self.K[c, 0]
            pp = np.sqrt((diag[2] + diag[3]) / 2)
            if c == self.reference:
                rot = pos = 0.0
            else:
                rot = np.degrees(np.sqrt(diag[ni : ni + 3].sum() / 3))
                pos = 1000 * np.sqrt(diag[ni + 3 : ni + 6].sum() / 3)
            out.append(CameraSigmas(view, float(focal), float(pp), float(rot), float(pos)))
        return out

    def projection_uncertainty(self, c: int, intrinsic_covariance: np.ndarray, grid: int = 9) -> float:
        """The largest over a grid of image points of sqrt(trace(J C J^T) / 2): how far the projection of a fixed
        ray moves through the lens parameters' uncertainty (mrcal's projection uncertainty, without the pose)."""
        camera = self.cameras[c]
        w, h = camera.image_size
        u, v = np.meshgrid(np.linspace(0, w - 1, grid), np.linspace(0, h - 1, grid))
        pixels = np.stack([u.ravel(), v.ravel()], axis=1)
        rays = camera.undistort_points(pixels)  # normalised (x, y)
        p_cam = np.concatenate([rays, np.ones((len(rays), 1))], axis=1)
        cam = np.full(len(p_cam), c)
        _, J = projection_derivatives(p_cam, self.K[cam], self.dist[cam])
        spread = np.einsum("nij,jk,nik->n", J, intrinsic_covariance, J)
        return float(np.sqrt(spread.max() / 2))


def worst_ratio(sigmas: Sequence[CameraSigmas], targets: SigmaTargets) -> tuple[float, float]:
    """(largest ratio over cameras and kinds, sum of squared ratios above 1): the planner's score, lower is better."""
    ratios = np.array([list(s.ratios(targets).values()) for s in sigmas])
    return float(ratios.max()), float(np.sum(np.maximum(ratios, 1.0) ** 2 - 1.0))


# -- candidate poses ---------------------------------------------------------------------------------------------


def detector_visibility(spec: Any) -> dict[str, Any]:
    """The InformationModel keywords that make its `visible` predict what `calibrate.detect` finds of `spec`'s board:
    its printed front, the markers each corner needs, and how far inside the ChArUco corners must lie
    (EDGE_MARGIN_PX, SINGLE_MARKER_EDGE_PX with one marker; the AprilGrid's corners need only their whole tag)."""
    charuco = not isinstance(spec, AprilGridSpec)
    return {
        "front": front_of(spec),
        "markers": spec.corner_markers(),
        "edge_px": EDGE_MARGIN_PX if charuco else 0.0,
        "lone_px": SINGLE_MARKER_EDGE_PX if charuco else 0.0,
        "min_marker_px": MIN_MARKER_SIDE_PX,
    }


def front_of(spec: Any) -> np.ndarray:
    """R_front_board of a board spec (see InformationModel)."""
    return np.diag([1.0, -1.0, -1.0]) if isinstance(spec, AprilGridSpec) else np.eye(3)


def board_pose(
    centre_rig: np.ndarray,
    tilt_deg: float,
    tilt_azimuth_deg: float,
    roll_deg: float,
    board_centre,
    front: np.ndarray | None = None,
):
    """T_rig_board with the board's centre at centre_rig and its printed side facing the array (board z along rig
    z): rolled by roll_deg about its normal, then tilted by tilt_deg about the in-plane axis at tilt_azimuth_deg
    from rig x (0: about rig x, tipped up/down; 90: about rig y, turned left/right)."""
    azimuth = np.radians(tilt_azimuth_deg)
    R = rotation_about_axis(np.array([np.cos(azimuth), np.sin(azimuth), 0.0]), np.radians(tilt_deg)) @ (
        rotation_about_axis(np.array([0.0, 0.0, 1.0]), np.radians(roll_deg))
    )
    if front is not None:
        R = R @ front
    return Transform(R, np.asarray(centre_rig, dtype=np.float64) - R @ board_centre)


@dataclass
class Candidate:
    T_rig_board: Transform
    centre_rig: np.ndarray
    tilt_deg: float
    tilt_azimuth_deg: float
    roll_deg: float
    aimed_at: str | None = None

    @property
    def front_normal(self) -> np.ndarray:
        """The direction into the sheet from its printed side, in the rig frame."""
        azimuth = np.radians(self.tilt_azimuth_deg)
        axis = np.array([np.cos(azimuth), np.sin(azimuth), 0.0])
        return rotation_about_axis(axis, np.radians(self.tilt_deg)) @ np.array([0.0, 0.0, 1.0])

    def to_json(self) -> dict[str, Any]:
        return {
            "centre_rig_m": [round(float(v), 4) for v in self.centre_rig],
            "tilt_deg": round(self.tilt_deg, 2),
            "tilt_azimuth_deg": round(self.tilt_azimuth_deg, 2),
            "roll_deg": round(self.roll_deg, 2),
            "T_rig_board": self.T_rig_board.as_matrix().tolist(),
            **({"aimed_at": self.aimed_at} if self.aimed_at else {}),
        }


def random_candidates(
    model: InformationModel, count: int, rng: np.random.Generator, reach: Reach, half_fov: tuple[float, float]
) -> list[Candidate]:
    centre = model.board.mean(axis=0)
    out = []
    for _ in range(count):
        z = rng.uniform(*reach.distance_m)
        x = rng.uniform(-1, 1) * reach.lateral * z * np.tan(half_fov[0])
        y = rng.uniform(-1, 1) * reach.lateral * z * np.tan(half_fov[1])
        tilt = np.degrees(np.arccos(rng.uniform(np.cos(np.radians(reach.tilt_deg[1])), 1.0)))
        tilt = float(np.clip(tilt, *reach.tilt_deg))
        azimuth, roll = rng.uniform(0, 360), rng.uniform(*reach.roll_deg)
        p = np.array([x, y, z])
        out.append(Candidate(board_pose(p, tilt, azimuth, roll, centre, model.front), p, tilt, azimuth, roll))
    return out


def aimed_candidates(
    model: InformationModel, c: int, count: int, rng: np.random.Generator, reach: Reach
) -> list[Candidate]:
    """Poses that put the board over an edge or a corner of camera c's image (where a principal point shows),
    strongly tilted, at distances where the board fills a third to a whole of the image."""
    camera = model.cameras[c]
    w, h = camera.image_size
    centre = model.board.mean(axis=0)
    size = np.ptp(model.board[:, :2], axis=0).max()
    f = camera.K[0, 0]
    T_rig_cam = camera.T_cam_rig.inverse()
    out = []
    for _ in range(count):
        # a target pixel near the image's border: each coordinate at an edge with probability 0.7
        u = rng.choice([rng.uniform(0.0, 0.2), rng.uniform(0.8, 1.0)]) if rng.random() < 0.7 else rng.uniform()
        v = rng.choice([rng.uniform(0.0, 0.2), rng.uniform(0.8, 1.0)]) if rng.random() < 0.7 else rng.uniform()
        pixel = np.array([[u * (w - 1), v * (h - 1)]])
        ray = np.append(camera.undistort_points(pixel)[0], 1.0)
        fill = rng.uniform(0.4, 1.2)  # the board's size in the image as a fraction of the width
        depth = f * size / (fill * w)
        p_rig = T_rig_cam.apply((ray * depth)[None])[0]
        if not reach.distance_m[0] <= p_rig[2] <= reach.distance_m[1]:
            continue
        tilt = float(rng.uniform(max(reach.tilt_deg[0], 15.0), reach.tilt_deg[1]))
        azimuth, roll = rng.uniform(0, 360), rng.uniform(*reach.roll_deg)
        out.append(
            Candidate(
                board_pose(p_rig, tilt, azimuth, roll, centre, model.front), p_rig, tilt, azimuth, roll, model.views[c]
            )
        )
    return out


@dataclass
class PlanStep:
    candidate: Candidate
    worst_ratio: float
    worst_camera: str
    cameras_seeing: int


class _Scorer:
    """Scores candidates against the model's current covariance. Exactly (`exact`: the whole information matrix
    with the pose added, inverted: 0.25 s for 48 cameras here) or, to rank many candidates, per camera: each
    camera's current marginal information inv(Sigma_cc) plus what the pose adds to that camera with the board pose
    eliminated (D_c - B_c Hpp^-1 B_c^T), i.e. the other cameras' parameters held at their estimates for this one
    pose (a few ms). The planner ranks by the second and decides among the best few by the first."""

    def __init__(self, model: InformationModel):
        self.model = model
        self.covariance = cho_solve(cho_factor(model.H), np.eye(model.size))  # in units of sigma_px^2
        self.information = {}
        self.diagonal = np.diag(self.covariance).copy()
        for c in range(len(model.cameras)):
            s = slice(model.starts[c], model.starts[c + 1])
            self.information[c] = np.linalg.inv(self.covariance[s, s])

    def approximate(self, info: FrameInformation, targets: SigmaTargets) -> tuple[float, float]:
        model = self.model
        diagonal = self.diagonal.copy()
        Hpp_inv = np.linalg.inv(info.Hpp)
        for c in info.cameras:
            added = info.D[c] - info.B[c] @ Hpp_inv @ info.B[c].T
            diagonal[model.starts[c] : model.starts[c + 1]] = np.diag(np.linalg.inv(self.information[c] + added))
        return worst_ratio(model._sigmas_from_diagonal(diagonal * model.sigma_px**2), targets)

    def exact(self, info: FrameInformation, targets: SigmaTargets) -> tuple[float, float]:
        return worst_ratio(self.model.sigmas(self.model.H + self.model.contribution(info)), targets)


def next_pose(
    model: InformationModel,
    targets: SigmaTargets,
    rng: np.random.Generator,
    reach: Reach | None = None,
    random_count: int = 60,
    aimed_count: int = 60,
    exact_count: int = 6,
) -> tuple[Candidate, FrameInformation, tuple[float, float]] | None:
    """The candidate pose that lowers the planner's score most (see the module docstring), with its information
    and the score after it; None when no candidate is seen by any camera."""
    with _one_blas_thread():
        return _next_pose(model, targets, rng, reach or Reach(), random_count, aimed_count, exact_count)


def _one_blas_thread() -> Any:
    """The planner's linear algebra on one BLAS thread: its matrices are small (15 unknowns a camera), and with the
    cores busy (a capture rendering beside it) OpenBLAS's threads wait on each other: a 714 x 714 Cholesky took
    0.475 s on its 2 threads and 0.034 s on one, on this 2-core VM under load."""
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1, user_api="blas")


def _next_pose(
    model: InformationModel,
    targets: SigmaTargets,
    rng: np.random.Generator,
    reach: Reach,
    random_count: int,
    aimed_count: int,
    exact_count: int,
) -> tuple[Candidate, FrameInformation, tuple[float, float]] | None:
    scorer = _Scorer(model)
    sigmas = model._sigmas_from_diagonal(scorer.diagonal * model.sigma_px**2)
    ratios = [max(s.ratios(targets).values()) for s in sigmas]
    order = np.argsort(ratios)[::-1]
    camera = model.cameras[int(order[0])]
    half_fov = (
        np.arctan(camera.image_size[0] / 2 / camera.K[0, 0]),
        np.arctan(camera.image_size[1] / 2 / camera.K[1, 1]),
    )
    candidates = random_candidates(model, random_count, rng, reach, half_fov)
    for rank, c in enumerate(order[:3]):  # aimed at the three worst cameras, most at the worst
        candidates += aimed_candidates(model, int(c), aimed_count // (rank + 1), rng, reach)
    ranked = []
    for candidate in candidates:
        info = model.frame_information(candidate.T_rig_board)
        if info is not None:
            ranked.append((scorer.approximate(info, targets), candidate, info))
    if not ranked:
        return None
    ranked.sort(key=lambda item: item[0])
    best = None
    for _, candidate, info in ranked[:exact_count]:
        score = scorer.exact(info, targets)
        if best is None or score < best[2]:
            best = (candidate, info, score)
    return best


def plan_poses(
    model: InformationModel,
    targets: SigmaTargets | None = None,
    max_poses: int = 200,
    seed: int = 0,
    reach: Reach | None = None,
    on_step: Callable[[PlanStep], None] | None = None,
    stop_when_met: bool = True,
) -> list[PlanStep]:
    """Greedy poses added to `model` (changed in place) until every camera meets `targets` (unless not
    `stop_when_met`) or max_poses."""
    targets = targets or SigmaTargets()
    rng = np.random.default_rng(seed)
    steps: list[PlanStep] = []
    while len(steps) < max_poses:
        found = next_pose(model, targets, rng, reach)
        if found is None:
            break
        candidate, info, (worst, _) = found
        model.add(info)
        with _one_blas_thread():
            sigmas = model.sigmas()
        ratios = [max(s.ratios(targets).values()) for s in sigmas]
        step = PlanStep(candidate, worst, model.views[int(np.argmax(ratios))], len(info.cameras))
        steps.append(step)
        if on_step is not None:
            on_step(step)
        if worst <= 1.0 and stop_when_met:
            break
    return steps


# -- after a solve, and from a solve's observations ---------------------------------------------------------------


def model_from_result(result: Any, sigma_px: float | None = None, distortion: int | None = None) -> InformationModel:
    """The information of a solved calibration (calibrate.solver.CalibrationResult): its cameras, its board poses
    and the inlier corners each camera saw. sigma_px: the corner noise, by default the solve's inlier RMS per
    coordinate (rms / sqrt 2)."""
    obs = result.observations
    views = list(obs.views)
    cameras = [result.cameras[v] for v in views]
    d = distortion or len(np.asarray(cameras[0].dist).ravel())
    sigma = sigma_px if sigma_px is not None else max(float(result.rms_px) / np.sqrt(2), 1e-3)
    model = InformationModel(cameras, views, views.index(result.reference), obs.board_points, d, sigma)
    inlier = np.asarray(result.inlier, dtype=bool)
    for f, name in enumerate(obs.frames):
        mine = (obs.frame == f) & inlier
        if not mine.any():
            continue
        corners = {int(c): obs.corner[mine & (obs.camera == c)] for c in np.unique(obs.camera[mine])}
        model.add(model.frame_information(result.board_poses[name], corners))
    return model


NEEDS = {
    "principal_point": "views with the board over the edges and corners of its image, tilted 30-50 deg (a principal "
    "point shows only there: at the centre it moves the image as a small turn of the camera does)",
    "focal": "views with the board tilted 30-50 deg from facing it, at near and far distances",
    "rotation": "views shared with its neighbours: the board where its image and theirs overlap, tilted",
    "position": "views shared with its neighbours: the board where its image and theirs overlap, at several distances",
}


def advice(model: InformationModel, targets: SigmaTargets | None = None) -> list[dict[str, Any]]:
    """One entry per camera short of `targets`: its predicted sigmas and their targets, the kind it is shortest in,
    what views it needs (`needs`), and `views_more`: how many more views of the kind it has now would bring its
    worst ratio r to 1 (views x (r^2 - 1): a standard deviation falls as one over the square root of the views; the
    planner's aimed views need fewer)."""
    targets = targets or SigmaTargets()
    views_per_camera = np.zeros(len(model.cameras), dtype=int)
    for c, count in model.view_counts.items():
        views_per_camera[c] = count
    out = []
    for c, sig in enumerate(model.sigmas(projection=True)):
        ratios = sig.ratios(targets)
        kind = max(ratios, key=ratios.get)
        worst = ratios[kind]
        if worst <= 1.0:
            continue
        have = int(views_per_camera[c])
        out.append(
            {
                "view": sig.view,
                "short_in": [k for k in KINDS if ratios[k] > 1.0],
                "worst_kind": kind,
                "worst_ratio": round(worst, 3),
                "views": have,
                "views_more": int(np.ceil(max(have, 1) * (worst**2 - 1))),
                "needs": NEEDS[kind],
                "sigma": {k: round(v, 6) for k, v in sig.to_json().items()},
                "targets": targets.to_json(),
            }
        )
    return out


# -- the planner live, in a guided capture --------------------------------------------------------------------------


def describe_pose(candidate: Candidate) -> str:
    """The pose in words for an operator standing at the subject's place, facing the array (their left is the
    array's right): where the board's centre goes, how far from the array, and how it is turned."""
    x, y, z = candidate.centre_rig
    side = f"{abs(x):.2f} m to your {'left' if x > 0 else 'right'}" if abs(x) >= 0.01 else "centred left-right"
    height = f"{abs(y):.2f} m {'below' if y > 0 else 'above'} the array's centre" if abs(y) >= 0.01 else "at its height"
    normal = candidate.front_normal  # into the sheet: away from the array when it faces it
    turns = []
    if abs(normal[0]) > 0.05:
        turns.append(f"its {'left' if normal[0] > 0 else 'right'} edge (as you hold it) nearer the array")
    if abs(normal[1]) > 0.05:
        turns.append(f"its {'bottom' if normal[1] > 0 else 'top'} edge nearer the array")
    tilt = f"tilted {candidate.tilt_deg:.0f}°: " + " and ".join(turns) if turns else "facing the array"
    aimed = f" (for camera {candidate.aimed_at})" if candidate.aimed_at else ""
    return f"hold the board's centre {side}, {height}, {z:.2f} m from the array, {tilt}{aimed}"


class LivePlan:
    """The planner during a guided capture: each kept frameset's detections are added at the board pose its best
    camera's PnP gives (the rig's nominal cameras: no calibration exists yet), and the next pose is suggested.
    `met` when every camera meets the sigma targets."""

    def __init__(
        self,
        cameras: Sequence[CameraModel],
        views: Sequence[str],
        board_points: np.ndarray,
        targets: SigmaTargets | None = None,
        sigma_px: float = 0.15,
        reach: Reach | None = None,
        seed: int = 0,
        front: np.ndarray | None = None,
        markers: tuple[np.ndarray, np.ndarray] | None = None,
        edge_px: float = 2.0,
        lone_px: float = 2.0,
        min_marker_px: float = 0.0,
    ):
        """front, markers, edge_px, lone_px, min_marker_px: as InformationModel's (`detector_visibility(spec)`
        gives them)."""
        self.model = InformationModel(
            cameras,
            views,
            0,
            board_points,
            sigma_px=sigma_px,
            front=front,
            markers=markers,
            edge_px=edge_px,
            lone_px=lone_px,
            min_marker_px=min_marker_px,
        )
        self.targets = targets or SigmaTargets()
        self.reach = reach or Reach()
        self.rng = np.random.default_rng(seed)
        self.suggested: list[Candidate] = []
        self.worst = float("inf")
        self._sigmas: list[CameraSigmas] | None = None

    def add_frameset(self, detections: Mapping[str, Any]) -> bool:
        """Add a frameset's detections (view -> BoardDetection with ids, corners); False when no camera saw enough
        of the board to place it."""
        import cv2

        model = self.model
        index = {view: c for c, view in enumerate(model.views)}
        seen = {v: d for v, d in detections.items() if len(d.ids) >= model.min_corners and v in index}
        if not seen:
            return False
        best = max(seen, key=lambda v: len(seen[v].ids))
        camera = model.cameras[index[best]]
        ok, rvec, tvec = cv2.solvePnP(
            model.board[seen[best].ids], np.asarray(seen[best].corners, np.float64), camera.K, camera.dist
        )
        if not ok:
            return False
        T_rig_board = camera.T_cam_rig.inverse() @ Transform.from_rvec(rvec.ravel(), tvec.ravel())
        model.add(model.frame_information(T_rig_board, {index[v]: np.asarray(d.ids) for v, d in seen.items()}))
        self._sigmas = model.sigmas()  # kept: the manifest and the summary read them after every frameset
        self.worst = worst_ratio(self._sigmas, self.targets)[0]
        return True

    @property
    def met(self) -> bool:
        return self.worst <= 1.0

    def suggest(self) -> Candidate | None:
        """The next pose to take (also kept in `suggested`), None when the targets are met."""
        if self.met:
            return None
        found = next_pose(self.model, self.targets, self.rng, self.reach)
        if found is None:
            return None
        self.suggested.append(found[0])
        return found[0]

    def to_json(self) -> dict[str, Any]:
        sigmas = self._sigmas if self._sigmas is not None else self.model.sigmas()
        return {
            "targets": self.targets.to_json(),
            "corner_noise_px": self.model.sigma_px,
            "framesets": self.model.frames,
            "worst_ratio": None if not np.isfinite(self.worst) else round(self.worst, 3),
            "targets_met": self.met,
            "worst_sigma": {
                k: max(s.to_json()[k] for s in sigmas)
                for k in ("focal_pct", "principal_point_px", "rotation_deg", "position_mm")
            },
            "suggested": [c.to_json() for c in self.suggested],
        }
