"""Where each unknown of the joint adjustment lives in its parameter vector, and which columns of the Jacobian can be
differenced together (see `calibrate.solver`)."""

from __future__ import annotations

import numpy as np

from calibrate.motion import FrameTiming, time_colours
from calibrate.projection import rotations_from_rvecs
from rig.geometry.transforms import rvec_from_rotation

POSE = 6  # rvec (3), tvec (3)
TURNTABLE = 10  # axis (2), point (2), board pose at 0 deg (6)


class ParameterLayout:
    """Where each unknown lives in the parameter vector.

    Frames on the turntable (`turntable_deg`: frame index -> commanded angle) share one board pose T0 (the board at
    0 deg) and the axis: T_rig_board(θ) = Rot(axis, point, θ) T0. The axis is a unit vector a = normalise(a0 + u e1 +
    v e2) and the point p = p0 + s e1 + t e2 (e1, e2 perpendicular to the starting axis a0): 10 unknowns in all.

    With `timing` (the moving-board model, `calibrate.motion`) the views in `offset_views` ((camera, frame) pairs)
    each have one exposure time offset (s) after everything else, and `centre_board` (3,) is the board centre the
    board turns about.
    """

    def __init__(
        self,
        cameras: int,
        frames: int,
        reference: int,
        distortion: int,
        turntable_deg: dict[int, float] | None = None,
        timing: FrameTiming | None = None,
        offset_views: list[tuple[int, int]] | None = None,
        centre_board: np.ndarray | None = None,
    ):
        self.cameras, self.frames, self.reference, self.distortion = cameras, frames, reference, distortion
        self.intrinsic_size = 4 + distortion
        self.intrinsics_start = 0
        self.extrinsics_start = cameras * self.intrinsic_size
        self.moving = [c for c in range(cameras) if c != reference]
        self.extrinsic_slot = {c: i for i, c in enumerate(self.moving)}
        self.frames_start = self.extrinsics_start + len(self.moving) * POSE
        self.turntable_rad = {f: np.radians(d) for f, d in (turntable_deg or {}).items()}
        self.free_frames = [f for f in range(frames) if f not in self.turntable_rad]
        self.frame_slot = np.full(frames, -1)
        self.frame_slot[self.free_frames] = np.arange(len(self.free_frames))
        self.turntable_start = self.frames_start + len(self.free_frames) * POSE
        self.offsets_start = self.turntable_start + (TURNTABLE if self.turntable_rad else 0)
        # moving-board model: offset_slot[c, f] is the column of view (c, f)'s time offset minus offsets_start
        self.timing = timing
        self.offset_slot = np.full((cameras, frames), -1)
        for slot, (c, f) in enumerate(offset_views or []):
            self.offset_slot[c, f] = slot
        self.colour = time_colours(timing) if timing is not None else np.zeros(frames, dtype=np.int64)
        self.centre_board = np.zeros(3) if centre_board is None else centre_board
        self.size = self.offsets_start + len(offset_views or [])
        self.axis0 = np.array([0.0, -1.0, 0.0])
        self.point0 = np.zeros(3)
        self.basis = np.eye(3)[:2]

    def set_axis_start(self, axis: np.ndarray, point: np.ndarray) -> None:
        self.axis0 = axis / np.linalg.norm(axis)
        helper = np.eye(3)[np.argmin(np.abs(self.axis0))]
        e1 = np.cross(self.axis0, helper)
        e1 /= np.linalg.norm(e1)
        self.basis = np.stack([e1, np.cross(self.axis0, e1)])
        self.point0 = point - (point @ self.axis0) * self.axis0

    def axis_and_point(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u, v, s, t = x[self.turntable_start : self.turntable_start + 4]
        axis = self.axis0 + u * self.basis[0] + v * self.basis[1]
        return axis / np.linalg.norm(axis), self.point0 + s * self.basis[0] + t * self.basis[1]

    def offsets(self, x: np.ndarray) -> np.ndarray:
        """(C, F) exposure time offsets, seconds (zero for clock views and without the moving-board model)."""
        values = np.concatenate([[0.0], x[self.offsets_start :]])
        return values[self.offset_slot + 1]

    def prior(self) -> np.ndarray | None:
        """(P,) diagonal of the weak prior's information (px^2 / unit^2), or None when there is no prior."""
        if self.timing is None or self.size == self.offsets_start:
            return None
        prior = np.zeros(self.size)
        prior[self.offsets_start :] = self.timing.prior_weight**2
        return prior

    def unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """intrinsics (C, 4 + d), camera rvec/tvec (C, 6) (reference zero), frame rvec/tvec (F, 6)."""
        intrinsics = x[: self.extrinsics_start].reshape(self.cameras, self.intrinsic_size)
        extrinsics = np.zeros((self.cameras, POSE))
        extrinsics[self.moving] = x[self.extrinsics_start : self.frames_start].reshape(-1, POSE)
        frames = np.zeros((self.frames, POSE))
        frames[self.free_frames] = x[self.frames_start : self.turntable_start].reshape(-1, POSE)
        if self.turntable_rad:
            axis, point = self.axis_and_point(x)
            base = x[self.turntable_start + 4 : self.turntable_start + TURNTABLE]
            R0, t0 = rotations_from_rvecs(base[:3])[0], base[3:]
            for f, theta in self.turntable_rad.items():
                R_axis = rotations_from_rvecs(axis * theta)[0]
                frames[f, :3] = rvec_from_rotation(R_axis @ R0)
                frames[f, 3:] = R_axis @ (t0 - point) + point
        return intrinsics, extrinsics[:, :3], extrinsics[:, 3:], frames

    def groups(self) -> list[np.ndarray]:
        """Column groups that share no residual: each camera parameter of all cameras, each parameter of all free
        frames, and each turntable unknown alone."""
        groups = []
        for k in range(self.intrinsic_size):
            groups.append(self.intrinsics_start + np.arange(self.cameras) * self.intrinsic_size + k)
        slots = np.arange(len(self.free_frames))
        colours = self.colour[self.free_frames]
        for k in range(POSE):
            groups.append(self.extrinsics_start + np.arange(len(self.moving)) * POSE + k)
            if self.timing is None:
                groups.append(self.frames_start + slots * POSE + k)
            else:
                groups += [self.frames_start + slots[colours == colour] * POSE + k for colour in range(3)]
        groups += [np.array([self.turntable_start + k]) for k in range(self.offsets_start - self.turntable_start)]
        groups.append(np.arange(self.offsets_start, self.size))
        return [g for g in groups if len(g)]

    def owner_columns(self, camera: np.ndarray, frame: np.ndarray, group: np.ndarray) -> np.ndarray:
        """For each observation, the column of `group` it depends on (-1 if none)."""
        first = int(group[0])
        if first >= self.offsets_start:
            slot = self.offset_slot[camera, frame]
            return np.where(slot >= 0, self.offsets_start + slot, -1)
        if first < self.extrinsics_start:
            return camera * self.intrinsic_size + first % self.intrinsic_size
        if first < self.frames_start:
            k = (first - self.extrinsics_start) % POSE
            slots = np.array([self.extrinsic_slot.get(int(c), -1) for c in range(self.cameras)])[camera]
            return np.where(slots >= 0, self.extrinsics_start + slots * POSE + k, -1)
        if first < self.turntable_start:
            k = (first - self.frames_start) % POSE
            if self.timing is not None:  # the one of frame, previous and following that has the group's colour
                colour = self.colour[self.free_frames[(first - self.frames_start) // POSE]]
                owner = np.full(len(frame), -1)
                for candidates in (self.timing.previous[frame], frame, self.timing.following[frame]):
                    owner = np.where((owner < 0) & (self.colour[candidates] == colour), candidates, owner)
                slots = np.where(owner >= 0, self.frame_slot[np.maximum(owner, 0)], -1)
            else:
                slots = self.frame_slot[frame]
            return np.where(slots >= 0, self.frames_start + slots * POSE + k, -1)
        on_table = self.frame_slot[frame] < 0
        return np.where(on_table, first, -1)
