"""A turntable sweep capture on GRBL 1.1h in simavr: capture.runner.Runner with the sim cameras and the real driver on
the firmware's pty, as a lab runs it against an Uno on /dev/ttyUSB0; then a sweep that meets a tripped switch."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from capture.plans import sweep_plan
from capture.runner import Runner
from capture.store import CaptureStore, read_manifest, verify_capture
from rig.drivers.turntable import GrblTurntable
from rig.errors import TurntableAlarm
from rig.protocols import RigDevices
from sim.rig import build_sim_rig
from tests.capture.test_grbl_sweep import WorldFollowsTable
from tests.firmware.conftest import STEPS_PER_DEGREE, TABLE_SETTINGS

pytestmark = pytest.mark.slow


def test_a_sweep_on_the_firmware_lands_every_frameset_at_its_angle(board_factory, config, data_root) -> None:
    board = board_factory(settings={**TABLE_SETTINGS, 21: "0"})
    sim = build_sim_rig(config, "sphere")
    table = GrblTurntable(board.port, command_timeout_s=2.0, move_timeout_s=30.0)
    store = CaptureStore(data_root)
    try:
        table.home().wait(30)
        home_steps = board.steps()[0]
        turntable = WorldFollowsTable(table, sim.cameras[next(iter(sim.cameras))].world)
        devices = RigDevices("sim", sim.cameras, turntable)  # type: ignore[arg-type]
        result = Runner(devices, store).run(sweep_plan(0, 120, 30), 12)  # 0, 30, 60, 90
        manifest = result.manifest
        assert manifest["complete"] and verify_capture(result.capture_dir) == []
        assert [f["turntable_deg"] for f in manifest["framesets"]] == [0, 30, 60, 90]
        turned = (board.steps()[0] - home_steps) / STEPS_PER_DEGREE
        assert turned == pytest.approx(90.0, abs=1 / STEPS_PER_DEGREE)  # the motor made the steps of 90 degrees
        first = cv2.imread(str(result.capture_dir / "frames/000/r0c0.png")).astype(int)
        last = cv2.imread(str(result.capture_dir / "frames/003/r0c0.png")).astype(int)
        assert np.abs(first - last).mean() > 1.0

        # The switch trips mid-sweep (hard limits on): the capture keeps what it took and says how to recover.
        table.set(-10.0).wait(30)  # (from 90 to -10 passes the switch: the driver refuses that with $21=1)
        table.write_settings(["$21=1"])
        moves: list[float] = []
        move = turntable.set

        def trip_on_the_second_move(value: float):
            moves.append(value)
            status = move(value)
            if len(moves) == 2:
                time.sleep(0.1)
                board.trip("x")  # something presses the switch while the table turns to -40
            return status

        turntable.set = trip_on_the_second_move  # type: ignore[method-assign]
        with pytest.raises(TurntableAlarm) as error:
            Runner(devices, store).run(sweep_plan(-10, -100, -30), 12)
        assert "ALARM:1" in str(error.value) and "rig turntable home" in str(error.value)
        kept = read_manifest(error.value.capture_dir)
        assert kept["complete"] is False and "ALARM:1" in kept["error"]
        assert [f["turntable_deg"] for f in kept["framesets"]] == [-10]
    finally:
        table.close()
        sim.close()
        store.close()
