"""The turntable driver against GRBL 1.1h itself: the firmware built with avr-gcc for an atmega328p at 16 MHz, run in
simavr with a stepper and home-switch model, on a pty, as against an Uno on /dev/ttyUSB0 (see conftest.py)."""

from __future__ import annotations

import time

import pytest
import serial

from rig.drivers.turntable import GrblTurntable
from rig.errors import CaptureAborted, ConfigError, DeviceError, TurntableAlarm
from tests.firmware.conftest import FLAG_START_DEG, STEPS_PER_DEGREE, TABLE_SETTINGS, Board

pytestmark = pytest.mark.slow
STEP_DEG = 1 / STEPS_PER_DEGREE  # one motor step: 0.019 deg
CONFIRMED = STEP_DEG / 2 + 0.0005  # GRBL moves to the nearest whole step and prints 3 decimals
TIMEOUTS = {"command_timeout_s": 2.0, "banner_timeout_s": 3.0, "move_timeout_s": 30.0}


def open_table(board: Board, **options) -> GrblTurntable:
    return GrblTurntable(board.port, **{**TIMEOUTS, **options})


def homed_spot(table: GrblTurntable, board: Board) -> float:
    """Home the table; returns the board's true angle there."""
    assert table.home().wait(30) == pytest.approx(0.0, abs=0.0005)
    return board.position_deg()


def raw(port: serial.Serial, data: bytes, until: bytes = b"ok\r\n", timeout_s: float = 30.0) -> bytes:
    """Send bytes to GRBL and collect what comes back up to `until`."""
    port.write(data)
    seen = b""
    deadline = time.monotonic() + timeout_s
    while until not in seen:
        assert time.monotonic() < deadline, f"no {until!r} after {data!r}: {seen!r}"
        seen += port.read(200)
    return seen


def test_connect_reads_the_banner_settings_and_picks_x_on_a_three_axis_grbl(turntable_board: Board) -> None:
    with open_table(turntable_board) as table:
        assert table.version == "1.1h" and table.axis == "X"  # axis auto: stock GRBL 1.1 has X, Y, Z only
        state = table.status()
        assert state["state"] == "alarm" and not state["homed"] and state["firmware"] == "Grbl 1.1h"
        assert table.settings[22] == "1" and table.settings[27] == "1.000"
        assert table.settings[100] == "53.332"  # $100=53.333 as GRBL's float reads back (printed truncated)
        check = table.check_setup(steps_per_degree=STEPS_PER_DEGREE)
        assert check.fixes == ["$1=255"]  # the only thing left (see TABLE_SETTINGS)
        refused = table.set(10.0)
        assert refused.done and "not homed" in str(refused.exception())


def test_homing_then_moves_confirmed_against_the_steps_the_motor_made(turntable_board: Board) -> None:
    with open_table(turntable_board) as table:
        home = homed_spot(table, turntable_board)
        # GRBL found the flag's edge and pulled off $27 = 1 deg: the table's true angle is one degree short of it.
        assert home == pytest.approx(FLAG_START_DEG - 1.0, abs=0.1)
        assert table.status()["position_deg"] == pytest.approx(0.0, abs=0.0005)  # work zero at the homed spot
        for target in (90.0, 45.5, -30.0, 0.0):
            confirmed = table.set(target).wait(30)
            assert confirmed == pytest.approx(target, abs=CONFIRMED)
            assert turntable_board.position_deg() - home == pytest.approx(target, abs=STEP_DEG)
        # A full turn and more: the flag passes the switch, which with $21=0 is no alarm.
        assert table.set(400.0).wait(30) == pytest.approx(400.0, abs=CONFIRMED)
        assert turntable_board.position_deg() - home == pytest.approx(400.0, abs=STEP_DEG)
        assert table.status()["state"] == "idle"


def test_home_then_move_in_two_commands_keeps_the_board_homed(turntable_board: Board) -> None:
    """README's `rig turntable home` then `rig turntable move 90`: two opens of the port. HUPCL is cleared, so DTR
    stays up and the second open does not reset the Uno; GRBL is Idle with $22=1, which the driver trusts."""
    with open_table(turntable_board) as table:
        home = homed_spot(table, turntable_board)
    resets = turntable_board.resets()
    with open_table(turntable_board, banner_timeout_s=1.0) as table:
        assert table.version == "" and table.homed and table.status()["state"] == "idle"
        assert table.set(90.0).wait(30) == pytest.approx(90.0, abs=CONFIRMED)
        assert turntable_board.position_deg() - home == pytest.approx(90.0, abs=STEP_DEG)
        with pytest.raises(DeviceError, match="another program"):  # exclusive: a second opener cannot reset it
            open_table(turntable_board)
    assert turntable_board.resets() == resets


def test_a_port_closed_with_hupcl_resets_the_uno_and_the_table_must_be_homed_again(turntable_board: Board) -> None:
    import termios

    with open_table(turntable_board) as table:
        homed_spot(table, turntable_board)
    resets = turntable_board.resets()
    with serial.Serial(turntable_board.port, 115200) as port:  # a terminal program that leaves HUPCL set
        attributes = termios.tcgetattr(port.fd)
        attributes[2] |= termios.HUPCL
        termios.tcsetattr(port.fd, termios.TCSANOW, attributes)
        time.sleep(0.1)  # it stays open a while (the board's model samples the flag, the kernel acts at close)
    with open_table(turntable_board) as table:  # DTR dropped at that close: this open resets the board
        assert turntable_board.resets() == resets + 1 and table.version == "1.1h"
        assert not table.homed and table.status()["state"] == "alarm"
        homed_spot(table, turntable_board)
        assert table.set(30.0).wait(30) == pytest.approx(30.0, abs=CONFIRMED)


def test_feed_hold_resume_stop_and_emergency_stop(turntable_board: Board) -> None:
    with open_table(turntable_board, move_timeout_s=4.0) as table:
        home = homed_spot(table, turntable_board)
        move = table.set(180.0)  # 2 s at 90 deg/s
        time.sleep(0.6)
        held = table.hold()
        assert held["state"] == "hold" and held["grbl_state"] == "Hold:0"
        frozen = turntable_board.position_deg()
        time.sleep(2.5)  # longer than the time left of the move's timeout would allow
        assert turntable_board.position_deg() == frozen and not move.done
        table.resume()
        assert move.wait(10) == pytest.approx(180.0, abs=CONFIRMED)

        move = table.set(0.0)
        time.sleep(0.6)
        table.stop()  # feed hold, then reset: GRBL keeps the position, the table stays homed
        with pytest.raises(CaptureAborted):
            move.wait(10)
        state = table.status()
        assert state["state"] == "idle" and state["homed"] and 10.0 < state["position_deg"] < 170.0
        assert turntable_board.position_deg() - home == pytest.approx(state["position_deg"], abs=STEP_DEG)
        assert table.set(10.0).wait(30) == pytest.approx(10.0, abs=CONFIRMED)
        assert turntable_board.position_deg() - home == pytest.approx(10.0, abs=STEP_DEG)

        move = table.set(170.0)
        time.sleep(0.6)
        table.stop(emergency=True)  # reset while moving: ALARM:3, position lost
        with pytest.raises(CaptureAborted):
            move.wait(10)
        state = table.status()
        assert state["state"] == "alarm" and not state["homed"] and state["alarm"].startswith("ALARM:3")
    with open_table(turntable_board) as table:  # no reset on this open: GRBL is still in ALARM:3's lock
        assert table.status()["state"] == "alarm" and not table.homed
        home = homed_spot(table, turntable_board)
        assert table.set(45.0).wait(30) == pytest.approx(45.0, abs=CONFIRMED)
        assert turntable_board.position_deg() - home == pytest.approx(45.0, abs=STEP_DEG)


def test_a_tripped_switch_mid_move_is_alarm_1_and_rehoming_recovers(board_factory) -> None:
    board = board_factory(settings={**TABLE_SETTINGS, 21: "1"})  # hard limits on: the switch stops the table
    with open_table(board) as table:
        homed_spot(table, board)
        refused = table.set(90.0)  # its path passes the home switch: GRBL would stop with ALARM:1
        assert refused.done and isinstance(refused.exception(), ConfigError)
        assert "$21=0" in str(refused.exception()) and "rig turntable setup" in str(refused.exception())
        move = table.set(-90.0)  # away from the switch: allowed
        time.sleep(0.5)
        board.trip("x")  # something presses the switch mid-move
        with pytest.raises(TurntableAlarm) as error:
            move.wait(10)
        message = str(error.value)
        assert "ALARM:1" in message and "Hard limit" in message and board.port in message
        assert "rig turntable home" in message
        assert table.status()["state"] == "alarm" and not table.homed
        board.trip("x", False)
        home = homed_spot(table, board)  # soft reset (critical alarm), then $H
        assert table.set(-30.0).wait(30) == pytest.approx(-30.0, abs=CONFIRMED)
        assert board.position_deg() - home == pytest.approx(-30.0, abs=STEP_DEG)


def test_what_stock_grbl_does_that_the_driver_relies_on(board_factory) -> None:
    """Raw GRBL 1.1h, no driver: MPos after homing is -$27; soft limits make any positive target ALARM:2; with hard
    limits the one switch trips ALARM:1 when the flag comes round; both are critical (`Reset to continue`)."""
    board = board_factory(settings={**TABLE_SETTINGS, 20: "1"})
    with serial.Serial(board.port, 115200, timeout=0.05) as port:
        assert b"Grbl 1.1h ['$' for help]" in raw(port, b"", until=b"to unlock]\r\n", timeout_s=5)
        raw(port, b"$H\n")
        # MPos = -$27 in whole steps: -lround(1 x 53.332) / 53.332 = -0.994
        assert b"<Idle|MPos:-0.994,0.000,0.000" in raw(port, b"?", until=b">\r\n")
        alarm = raw(port, b"G0 X10\n", until=b"[MSG:Reset to continue]\r\n", timeout_s=5)
        assert b"ALARM:2" in alarm  # soft limits: machine space is [-$130, 0]
        assert b"to unlock]" in raw(port, b"\x18", until=b"to unlock]\r\n", timeout_s=5)
        raw(port, b"$20=0\n")
        raw(port, b"$21=1\n")
        raw(port, b"$H\n")
        alarm = raw(port, b"G0 X20\n", until=b"[MSG:Reset to continue]\r\n", timeout_s=5)
        assert b"ALARM:1" in alarm  # the switch is 1 deg ahead of the homed spot


def test_stock_homing_needs_z_and_y_switches(board_factory) -> None:
    """Stock GRBL 1.1h homes Z, then X and Y: on a board with only the table's switch that is ALARM:9; with Y and Z
    switches wired (modelled here) it homes, and the driver runs the table on X."""
    board = board_factory("stock", settings={**TABLE_SETTINGS, 132: "10"})  # Z searches 15 mm, not 300
    with open_table(board) as table, pytest.raises(TurntableAlarm, match="ALARM:9"):
        table.home().wait(60)
    board = board_factory("stock", yz_switches=True)
    with open_table(board) as table:
        home = homed_spot(table, board)
        assert table.set(90.0).wait(30) == pytest.approx(90.0, abs=CONFIRMED)
        assert board.position_deg() - home == pytest.approx(90.0, abs=STEP_DEG)


def test_setup_check_finds_a_stock_boards_settings_and_its_fixes_work(board_factory) -> None:
    board = board_factory(settings={})  # GRBL's defaults, as flashed
    with open_table(board) as table:
        check = table.check_setup(steps_per_degree=STEPS_PER_DEGREE)
        assert {p.number for p in check.problems} == {1, 22, 100, 130}
        assert "$22=1" in check.fixes and "$100=53.333" in check.fixes and "$130=360" in check.fixes
        table.write_settings(check.fixes)
        assert table.check_setup(steps_per_degree=STEPS_PER_DEGREE).ok
        assert table.home().wait(30) == pytest.approx(0.0, abs=0.0005)  # homing now enabled, on the switch
