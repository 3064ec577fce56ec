"""The simulated rig: the devices of a RigConfig rendering one scene, plus the ground truth to compare against."""

from __future__ import annotations

from typing import Any

import numpy as np

from rig.config import RigConfig
from rig.geometry.mesh import TriangleMesh
from rig.geometry.transforms import Transform, rotation_from_rvec
from rig.protocols import RigDevices
from sim.array import SimArray, build_array
from sim.devices import SimBoardHolder, SimCamera, SimTurntable, SimWorld
from sim.scene import Scene
from sim.scenes import make_scene


class SimGroundTruth:
    """The exact facts of the simulated world (implements rig.protocols.GroundTruthSource)."""

    def __init__(self, array: SimArray, scene: Scene, board_poses: list[Transform] | None = None):
        self.array = array
        self.scene = scene
        self.board_poses = board_poses or []

    def calibration_json(self) -> dict[str, Any]:
        return self.array.calibration_json()

    def scene_info(self) -> dict[str, Any]:
        facts = {k: v for k, v in self.scene.metadata.items() if k != "holder_poses"}  # each frameset records its own
        return {"name": self.scene.name, "description": self.scene.description, **facts}

    def scene_mesh(self) -> TriangleMesh:
        return self.scene.combined_mesh()

    def T_rig_table(self, turntable_deg: float) -> Transform:
        return self.array.T_rig_table(turntable_deg)

    def T_table_scene(self, settings: dict[str, float]) -> Transform:
        if "board" in settings and self.board_poses:
            return self.board_poses[int(settings["board"])]
        return Transform.identity()


def build_sim_rig(
    config: RigConfig, scene: str | Scene = "person", subject: int | None = None, workers: int | None = None
) -> RigDevices:
    """All devices of the simulated rig described by `config`, with `scene` on the table."""
    scene_object = scene if isinstance(scene, Scene) else make_scene(scene, subject)
    array = build_array(config)
    world = SimWorld(config, array, scene_object, workers)
    cameras = {view: SimCamera(world, view, index) for index, view in enumerate(config.views)}
    turntable = SimTurntable(world) if config.turntable.enabled else None
    extras = {}
    poses: list[Transform] = []
    if scene_object.name == "board":
        planned = scene_object.metadata.get("holder_poses")  # a plan's poses (T_table_scene), else the fixed set
        poses = (
            [Transform.from_matrix(np.array(m)) for m in planned] if planned else calibration_poses(config.sim.seed, 64)
        )
        extras["board"] = SimBoardHolder(world, poses)
    truth = SimGroundTruth(array, scene_object, poses)
    return RigDevices("sim", cameras, turntable, truth, on_close=world.close, extras=extras)


def calibration_poses(seed: int, count: int) -> list[Transform]:
    """Board poses (T_table_scene, about the board's centre) for a calibration capture, deterministic per seed: pose 0
    is the board as placed, the others tilted up to ~40 deg and moved across the volume every camera sees."""
    rng = np.random.default_rng([seed, 0xB0A2D])
    poses = [Transform.identity()]
    for _ in range(count - 1):
        tilt = rotation_from_rvec(np.array([rng.uniform(-0.7, 0.7), rng.uniform(-0.35, 0.35), rng.uniform(-0.7, 0.7)]))
        # Far enough sideways and up/down that the board reaches the edges of every camera's image.
        shift = np.array([rng.uniform(-0.22, 0.22), rng.uniform(-0.3, 0.15), rng.uniform(-0.16, 0.16)])
        poses.append(Transform(tilt, shift))  # rotation about the table origin (the board's centre), then a shift
    return poses
