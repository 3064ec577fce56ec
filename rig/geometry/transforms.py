"""Rigid transforms named by frames: `T_a_b` maps coordinates in frame b to frame a, x_a = R_a_b @ x_b + t_a_b."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class Transform:
    """A rigid transform. R: (3, 3) float64 rotation; t: (3,) float64 translation, metres."""

    R: np.ndarray
    t: np.ndarray

    def __post_init__(self) -> None:
        R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        t = np.asarray(self.t, dtype=np.float64).reshape(3)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)

    @classmethod
    def identity(cls) -> Transform:
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_matrix(cls, matrix: np.ndarray) -> Transform:
        """From a (4, 4) homogeneous matrix."""
        matrix = np.asarray(matrix, dtype=np.float64)
        return cls(matrix[:3, :3], matrix[:3, 3])

    @classmethod
    def from_rvec(cls, rvec: np.ndarray, tvec: np.ndarray) -> Transform:
        """From an axis-angle vector (radians) and a translation, as OpenCV's solvePnP returns them."""
        return cls(rotation_from_rvec(rvec), tvec)

    def as_matrix(self) -> np.ndarray:
        """(4, 4) float64 homogeneous matrix."""
        matrix = np.eye(4)
        matrix[:3, :3] = self.R
        matrix[:3, 3] = self.t
        return matrix

    def rvec(self) -> np.ndarray:
        """(3,) axis-angle vector, radians."""
        return rvec_from_rotation(self.R)

    def inverse(self) -> Transform:
        """T_b_a from T_a_b."""
        return Transform(self.R.T, -self.R.T @ self.t)

    def __matmul__(self, other: Transform) -> Transform:
        """T_a_b @ T_b_c = T_a_c."""
        return Transform(self.R @ other.R, self.R @ other.t + self.t)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Map points (..., 3) metres from frame b to frame a."""
        return np.asarray(points) @ self.R.T + self.t

    def rotate(self, vectors: np.ndarray) -> np.ndarray:
        """Map direction vectors (..., 3) from frame b to frame a (no translation)."""
        return np.asarray(vectors) @ self.R.T

    @property
    def origin_of_b_in_a(self) -> np.ndarray:
        """(3,) where frame b's origin lies in frame a (= t)."""
        return self.t.copy()


def rotation_about_axis(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """(3, 3) rotation by `angle_rad` about the unit direction `axis` (right-handed)."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    return rotation_from_rvec(axis * angle_rad)


def rotation_from_rvec(rvec: np.ndarray) -> np.ndarray:
    """(3, 3) rotation from an axis-angle vector (radians), Rodrigues' formula."""
    rvec = np.asarray(rvec, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(rvec))
    if theta < 1e-12:
        return np.eye(3)
    k = rvec / theta
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * Kx @ Kx


def rvec_from_rotation(R: np.ndarray) -> np.ndarray:
    """(3,) axis-angle vector (radians) of a rotation matrix."""
    R = np.asarray(R, dtype=np.float64)
    cos_theta = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    theta = np.arccos(cos_theta)
    if theta < 1e-12:
        return np.zeros(3)
    if np.pi - theta < 1e-6:
        # Near 180 degrees the antisymmetric part vanishes; take the axis from R + I.
        column = np.argmax(np.diag(R))
        axis = (R[:, column] + np.eye(3)[column]) / np.sqrt(2 * (1 + R[column, column]))
        return axis / np.linalg.norm(axis) * theta
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2 * np.sin(theta))
    return axis * theta


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> Transform:
    """T_cam_world of an OpenCV camera (x right, y down, z forward) at `eye` looking at `target`.

    eye, target, up: (3,) in the world frame, metres; `up` is the world direction that appears up in the image.
    """
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(-up, z)  # image x = down x forward (right-handed x, y, z)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: the view direction is parallel to `up`")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_world_cam = np.stack([x, y, z], axis=1)
    return Transform(R_world_cam, eye).inverse()


def angle_between_rotations_rad(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """The angle (radians) of the rotation taking R_b to R_a."""
    cos_theta = (np.trace(np.asarray(R_a) @ np.asarray(R_b).T) - 1) / 2
    return float(np.arccos(np.clip(cos_theta, -1.0, 1.0)))
