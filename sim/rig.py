"""The simulated rig: the devices of a RigConfig rendering one scene, plus the ground truth to compare against."""

from __future__ import annotations

from typing import Any

from rig.config import RigConfig
from rig.geometry.mesh import TriangleMesh
from rig.geometry.transforms import Transform
from rig.protocols import RigDevices
from sim.array import SimArray, build_array
from sim.devices import SimCamera, SimTurntable, SimWorld
from sim.scene import Scene
from sim.scenes import make_scene


class SimGroundTruth:
    """The exact facts of the simulated world (implements rig.protocols.GroundTruthSource)."""

    def __init__(self, array: SimArray, scene: Scene):
        self.array = array
        self.scene = scene

    def calibration_json(self) -> dict[str, Any]:
        return self.array.calibration_json()

    def scene_info(self) -> dict[str, Any]:
        return {"name": self.scene.name, "description": self.scene.description, **self.scene.metadata}

    def scene_mesh(self) -> TriangleMesh:
        return self.scene.combined_mesh()

    def T_rig_table(self, turntable_deg: float) -> Transform:
        return self.array.T_rig_table(turntable_deg)


def build_sim_rig(
    config: RigConfig, scene: str | Scene = "person", subject: int | None = None, workers: int | None = None
) -> RigDevices:
    """All devices of the simulated rig described by `config`, with `scene` on the table."""
    scene_object = scene if isinstance(scene, Scene) else make_scene(scene, subject)
    array = build_array(config)
    world = SimWorld(config, array, scene_object, workers)
    cameras = {view: SimCamera(world, view, index) for index, view in enumerate(config.views)}
    turntable = SimTurntable(world) if config.turntable.enabled else None
    return RigDevices("sim", cameras, turntable, SimGroundTruth(array, scene_object), on_close=world.close)
