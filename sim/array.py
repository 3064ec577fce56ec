"""The simulated camera array: a planar rows x cols grid looking at the turntable, with per-camera ground truth.

Frames: the rig frame is the array's (x right, y down, z towards the subject, origin at the grid centre); the world
frame is the table frame at angle 0 (x right as seen from the array, y away from the array, z up, origin on the table
axis at the array's height, `distance_m` in front of it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rig.config import RigConfig
from rig.geometry.camera import CameraModel, intrinsics_from_fov
from rig.geometry.transforms import Transform, look_at, rotation_about_axis, rotation_from_rvec
from rig.types import CameraId

# Rig axes expressed in world axes: rig x = world x, rig y (down) = -world z, rig z (forward) = world y.
R_RIG_WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
TABLE_AXIS_WORLD = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True, eq=False)
class SimCameraTruth:
    """Ground truth of one simulated camera.

    camera: the exact model images are rendered through (K, distortion, T_cam_rig).
    color_gain: (3,) BGR multiplicative gain; color_offset: (3,) BGR offset in [0, 1] units:
        pixel = color_gain * ideal + color_offset (before noise and quantisation).
    """

    view: CameraId
    camera: CameraModel
    color_gain: np.ndarray
    color_offset: np.ndarray


@dataclass(frozen=True, eq=False)
class SimArray:
    """All cameras' ground truth plus where the table stands."""

    cameras: dict[CameraId, SimCameraTruth]
    T_rig_world: Transform

    def T_rig_table(self, turntable_deg: float) -> Transform:
        """Pose of the table frame at a table angle (degrees, counter-clockwise seen from above)."""
        T_world_table = Transform(rotation_about_axis(TABLE_AXIS_WORLD, np.radians(turntable_deg)), np.zeros(3))
        return self.T_rig_world @ T_world_table

    def turntable_json(self) -> dict[str, list[float]]:
        """The calibration.json `turntable` entry: axis direction and a point on the axis, rig frame."""
        return {
            "axis_rig": (self.T_rig_world.R @ TABLE_AXIS_WORLD).tolist(),
            "point_rig": self.T_rig_world.t.tolist(),
        }

    def calibration_json(self) -> dict:
        """The ground truth in calibration.json's schema (plus the colour truth, which calibration estimates)."""
        return {
            "cameras": {str(v): truth.camera.to_json() for v, truth in self.cameras.items()},
            "turntable": self.turntable_json(),
            "color": {
                str(v): {"gain_bgr": truth.color_gain.tolist(), "offset_bgr": truth.color_offset.tolist()}
                for v, truth in self.cameras.items()
            },
            "rms_px": 0.0,
            "source": "sim ground truth",
        }


def build_array(config: RigConfig) -> SimArray:
    """The deterministic array of `config` (seeded by config.sim.seed)."""
    sim = config.sim
    rows, cols = config.rig.rows, config.rig.cols
    size = (config.cameras.width, config.cameras.height)
    T_rig_world = Transform(R_RIG_WORLD, np.array([0.0, 0.0, sim.distance_m]))
    aim_rig = T_rig_world.t
    cameras: dict[CameraId, SimCameraTruth] = {}
    for view in config.views:
        rng = np.random.default_rng([sim.seed, 0xCA3E, view.row, view.col])
        nominal = np.array(
            [(view.col - (cols - 1) / 2) * sim.column_spacing_m, (view.row - (rows - 1) / 2) * sim.row_spacing_m, 0.0]
        )
        target = aim_rig if sim.converge else nominal + np.array([0.0, 0.0, 1.0])
        T_cam_rig = look_at(nominal, target, up=np.array([0.0, -1.0, 0.0]))
        # Mounting errors: the camera sits a little off its nominal place and turned a little.
        rotation_error = rotation_from_rvec(rng.normal(0.0, np.radians(sim.rotation_jitter_deg), 3))
        position_error = rng.normal(0.0, sim.position_jitter_m, 3)
        center = nominal + position_error
        R_cam_rig = rotation_error @ T_cam_rig.R
        T_cam_rig = Transform(R_cam_rig, -R_cam_rig @ center)

        K = intrinsics_from_fov(size, sim.horizontal_fov_deg)
        K[0, 0] *= 1 + rng.normal(0.0, sim.focal_jitter)
        K[1, 1] = K[0, 0] * (1 + rng.normal(0.0, sim.focal_jitter / 10))
        K[:2, 2] += rng.normal(0.0, sim.principal_point_jitter_px, 2)
        dist = np.array(
            [
                sim.distortion_k1 + rng.normal(0.0, sim.distortion_jitter),
                rng.normal(0.0, sim.distortion_jitter / 2),
                rng.normal(0.0, 2e-4),
                rng.normal(0.0, 2e-4),
                0.0,
            ]
        )
        cameras[view] = SimCameraTruth(
            view=view,
            camera=CameraModel(size, K, dist, T_cam_rig),
            color_gain=np.clip(1 + rng.normal(0.0, sim.color_gain_jitter, 3), 0.5, 1.5),
            color_offset=rng.normal(0.0, sim.color_offset_jitter, 3),
        )
    return SimArray(cameras, T_rig_world)
