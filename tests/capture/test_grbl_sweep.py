"""A sim-camera sweep on the GRBL-emulated turntable (the real driver over the byte protocol), with an alarm
mid-sweep: the capture is kept and marked incomplete, the framesets taken before the alarm are intact, the error
says how to recover, and recovering as it says works."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from capture.plans import sweep_plan
from capture.runner import Runner
from capture.store import CaptureStore, read_manifest, verify_capture
from rig.drivers.turntable import GrblTurntable
from rig.errors import TurntableAlarm
from rig.protocols import RigDevices, Status
from sim.emulators import register
from sim.rig import build_sim_rig

register()


class WorldFollowsTable:
    """The GRBL table, with the sim world's table angle set to each confirmed position (what the cameras see)."""

    def __init__(self, table: GrblTurntable, world):
        self.table, self.world = table, world
        self.name = table.name

    def _follow(self, status: Status) -> Status:
        status.add_callback(lambda done: setattr(self.world, "table_deg", done.wait(0)) if done.success else None)
        return status

    def set(self, value: float) -> Status:
        return self._follow(self.table.set(value))

    def home(self) -> Status:
        return self._follow(self.table.home())

    def locate(self) -> float:
        return self.table.locate()

    def stop(self, emergency: bool = False) -> None:
        self.table.stop(emergency)

    def status(self) -> dict:
        return self.table.status()


def test_alarm_mid_sweep_keeps_the_captured_framesets_and_says_how_to_recover(config, data_root) -> None:
    sim = build_sim_rig(config, "sphere")
    table = GrblTurntable("grbl-emu://?speed=360&alarm_at=45", command_timeout_s=1.0, move_timeout_s=10.0)
    turntable = WorldFollowsTable(table, sim.cameras[next(iter(sim.cameras))].world)
    store = CaptureStore(data_root)
    try:
        devices = RigDevices("sim", sim.cameras, turntable)  # type: ignore[arg-type]
        with pytest.raises(TurntableAlarm) as error:
            Runner(devices, store).run(sweep_plan(0, 90, 30), 12)  # 0, 30, then 60 crosses the limit at 45
        message = str(error.value)
        assert "ALARM:1" in message and "rig turntable home" in message and "grbl-emu://" in message
        capture_dir = error.value.capture_dir
        manifest = read_manifest(capture_dir)
        assert manifest["complete"] is False and manifest["status"] == "failed" and "ALARM:1" in manifest["error"]
        assert [f["index"] for f in manifest["framesets"]] == [0, 1]
        assert [f["turntable_deg"] for f in manifest["framesets"]] == [0, 30]
        assert verify_capture(capture_dir) == ["manifest: 2 framesets, the plan had 3"]  # every kept file intact
        first = cv2.imread(str(capture_dir / "frames/000/r0c0.png")).astype(int)
        second = cv2.imread(str(capture_dir / "frames/001/r0c0.png")).astype(int)
        assert np.abs(first - second).mean() > 1.0  # the table really turned between them
        assert table.serial.device.axis_position() == pytest.approx(45.0, abs=0.02)

        # Recover as the message says: home again, then the same sweep runs to completion.
        table.home().wait(10)
        result = Runner(devices, store).run(sweep_plan(0, 90, 30), 12)
        assert result.manifest["complete"] and verify_capture(result.capture_dir) == []
        assert table.serial.device.axis_position() == pytest.approx(60.0, abs=0.02)
    finally:
        table.close()
        sim.close()
        store.close()
