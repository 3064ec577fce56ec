"""GrblTurntable against the byte-level GRBL emulator: homing first, confirmed moves, and every fault case."""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

from rig.drivers.turntable import GrblTurntable
from rig.errors import CaptureAborted, ConfigError, DeviceError, DeviceTimeout, TurntableAlarm
from rig.protocols import Turntable
from sim.emulators import register

register()
FAST = {"command_timeout_s": 0.5, "banner_timeout_s": 0.5, "move_timeout_s": 5.0}


@contextmanager
def table(url: str = "grbl-emu://", **options) -> Iterator[GrblTurntable]:
    turntable = GrblTurntable(url, **{**FAST, **options})
    try:
        yield turntable
    finally:
        turntable.close()


def record(turntable: GrblTurntable) -> list[tuple[float, bytes]]:
    """Every write the driver makes from now on, with its time, as the emulated controller receives it."""
    device = turntable.serial.device
    writes: list[tuple[float, bytes]] = []
    receive = device.receive

    def spy(data: bytes) -> None:
        writes.append((time.monotonic(), bytes(data)))
        receive(data)

    device.receive = spy
    return writes


def test_homing_is_required_then_moves_are_confirmed_byte_for_byte() -> None:
    with table() as turntable:
        assert isinstance(turntable, Turntable)
        assert turntable.version == "1.1h"
        assert turntable.status()["state"] == "alarm" and not turntable.homed
        writes = record(turntable)
        refused = turntable.set(30.0)
        assert refused.done and isinstance(refused.exception(), TurntableAlarm)
        assert "not homed" in str(refused.exception()) and "rig turntable home" in str(refused.exception())
        assert turntable.home().wait(5) == 0.0
        assert turntable.set(90.0).wait(5) == pytest.approx(90.0, abs=0.01)
        emulator = turntable.serial.device
        assert emulator.axis_position() == pytest.approx(90.0, abs=0.01) and emulator.state == "Idle"
        lines = [data for _, data in writes if data != b"?"]
        # Nothing was sent for the refused move; after $H (MPos = -$27) the homed spot becomes work zero, once.
        offsets = [b"$G\n", b"$#\n"]
        homing = [b"$H\n", *offsets, b"G10 L20 P1 A0\n", *offsets]
        assert lines == [*homing, b"G21 G90 G0 A90.000\n", b"G4 P0.001\n"]
        assert emulator.machine_position() == pytest.approx(89.0, abs=0.01)  # GRBL's MPos: 90 - the 1 deg pull-off
        assert all(data == b"?" for _, data in writes if not data.endswith(b"\n"))
        state = turntable.status()
        assert state["state"] == "idle" and state["homed"] and state["position_deg"] == pytest.approx(90.0, abs=0.01)
        assert state["firmware"] == "Grbl 1.1h" and state["port"] == "grbl-emu://"
        writes.clear()
        assert turntable.home().wait(5) == 0.0
        assert [data for _, data in writes if data != b"?"] == [b"$H\n", *offsets]  # the G54 offset is already right


def test_ok_only_means_queued_and_status_is_polled_at_most_5_hz() -> None:
    with table("grbl-emu://?speed=90") as turntable:  # 90 deg at 90 deg/s: one second of motion
        turntable.home().wait(5)
        writes = record(turntable)
        started = time.monotonic()
        move = turntable.set(90.0)
        time.sleep(0.3)
        assert not move.done  # G0's ok came at once; the move is not confirmed while the table turns
        assert 0.0 < turntable.serial.device.axis_position() < 89.0
        assert move.wait(5) == pytest.approx(90.0, abs=0.01)
        assert time.monotonic() - started >= 0.95
        assert turntable.serial.device.axis_position() == pytest.approx(90.0, abs=0.01)
        queries = [t for t, data in writes if data == b"?"]
        assert queries and all(b - a >= 0.199 for a, b in itertools.pairwise(queries))


def test_concurrent_status_reads_during_a_move() -> None:
    with table("grbl-emu://?speed=180") as turntable:
        turntable.home().wait(5)
        seen: list[float] = []
        errors: list[BaseException] = []
        move = turntable.set(120.0)

        def watch() -> None:
            try:
                while not move.done:
                    seen.append(turntable.locate())
            except BaseException as exc:
                errors.append(exc)

        watcher = threading.Thread(target=watch)
        watcher.start()
        assert move.wait(5) == pytest.approx(120.0, abs=0.01)
        watcher.join(2)
        assert not errors and seen and seen == sorted(seen)


def test_alarm_mid_move_says_how_to_recover_and_rehoming_recovers() -> None:
    with table("grbl-emu://?speed=360&alarm_at=45") as turntable:
        turntable.home().wait(5)
        with pytest.raises(TurntableAlarm) as error:
            turntable.set(90.0).wait(5)
        message = str(error.value)
        assert "ALARM:1" in message and "Hard limit" in message and "grbl-emu://" in message
        assert "rig turntable home" in message and "$X" in message
        assert turntable.serial.device.axis_position() == pytest.approx(45.0, abs=0.02)
        state = turntable.status()
        assert state["state"] == "alarm" and not state["homed"] and state["alarm"].startswith("ALARM:1")
        again = turntable.set(10.0)
        assert again.done and isinstance(again.exception(), TurntableAlarm)
        assert turntable.home().wait(5) == 0.0  # a soft reset (critical alarm), then $H
        assert turntable.set(90.0).wait(5) == pytest.approx(90.0, abs=0.01)


def test_a_lost_ok_times_out_naming_the_port_and_the_command() -> None:
    with table("grbl-emu://?lose_ok=G21G90") as turntable:
        turntable.home().wait(5)
        with pytest.raises(DeviceTimeout) as error:
            turntable.set(10.0).wait(5)
        assert "grbl-emu://" in str(error.value) and "'G21 G90 G0 A10.000'" in str(error.value)
        assert "0.5 s" in str(error.value)


def test_a_garbled_reply_is_a_clear_error_and_a_garbled_status_is_retried() -> None:
    with table("grbl-emu://?garble=G21G90") as turntable:
        turntable.home().wait(5)
        with pytest.raises(DeviceError, match=r"unreadable reply .* to 'G21 G90 G0 A10.000'.*baud rate"):
            turntable.set(10.0).wait(5)
    with table("grbl-emu://?garble_status=3") as turntable:
        turntable.home().wait(5)
        assert turntable.set(20.0).wait(5) == pytest.approx(20.0, abs=0.01)
        assert turntable.serial.device.reports_sent >= 4


def test_the_port_vanishing_mid_move_fails_the_move_and_everything_after() -> None:
    with table("grbl-emu://?speed=90&vanish=G4") as turntable:
        turntable.home().wait(5)
        with pytest.raises(DeviceError, match=r"turntable port 'grbl-emu://\?speed=90&vanish=G4' vanished"):
            turntable.set(90.0).wait(5)
        after = turntable.set(0.0)
        assert after.done and "vanished" in str(after.exception())
        assert turntable.status()["state"] == "disconnected"
    with table("grbl-emu://?speed=90&vanish_after_s=0.5") as turntable:
        turntable.home().wait(5)
        with pytest.raises(DeviceError, match="vanished"):
            turntable.set(90.0).wait(5)


@pytest.mark.parametrize(
    ("url", "received"),
    [
        ("loop://", "b'?'"),  # an echo: whatever is sent comes back
        ("grbl-emu://?mute=1", "nothing"),  # nothing answers
        ("grbl-emu://?baud=9600", "b'\\r\\n\\x"),  # a GRBL at another baud rate: noise
        ("trigger-emu://", "LFTRIG"),  # another device
    ],
)
def test_a_port_that_is_not_a_grbl_device_is_a_clear_error(url: str, received: str) -> None:
    with pytest.raises(DeviceError) as error:
        GrblTurntable(url, command_timeout_s=0.3, banner_timeout_s=0.3)
    message = str(error.value)
    assert f"turntable port {url!r}: no GRBL controller there" in message
    assert received in message and "baud rate" in message


def test_ports_that_cannot_be_opened_and_bad_axes() -> None:
    with pytest.raises(DeviceError, match=r"'/dev/ttyNO-SUCH-PORT' could not be opened .*plugged in"):
        GrblTurntable("/dev/ttyNO-SUCH-PORT")
    with pytest.raises(ConfigError, match="protocol 'nope' not known"):
        GrblTurntable("nope://x")
    with pytest.raises(ConfigError, match="reports only the axes XYZ"):
        GrblTurntable("grbl-emu://?axes=XYZ&axis=X", axis="A", **FAST)
    with pytest.raises(ConfigError, match="5 Hz"):
        GrblTurntable("grbl-emu://", poll_interval_s=0.05)


def test_a_controller_that_does_not_reset_on_open_answers_status_instead_of_a_banner() -> None:
    with table("grbl-emu://?reset_on_open=0", banner_timeout_s=0.2) as turntable:
        assert turntable.version == "" and turntable.status()["state"] == "alarm" and not turntable.homed
        turntable.home().wait(5)
        assert turntable.set(-30.0).wait(5) == pytest.approx(-30.0, abs=0.01)


def test_homing_disabled_and_an_off_target_idle_are_errors() -> None:
    with table("grbl-emu://?homing=0") as turntable, pytest.raises(DeviceError, match=r"\$22=0"):
        turntable.home().wait(5)
    with table("grbl-emu://?steps=2", tolerance_deg=0.05) as turntable:  # half-degree steps
        turntable.home().wait(5)
        with pytest.raises(DeviceError, match=r"idle at 10.500 deg after a move to 10.3 deg, outside the tolerance"):
            turntable.set(10.3).wait(5)


def test_feed_hold_pauses_without_using_up_the_move_timeout_and_resume_finishes() -> None:
    with table("grbl-emu://?speed=90", move_timeout_s=1.6) as turntable:
        turntable.home().wait(5)
        move = turntable.set(90.0)  # 1.0 s of motion, 1.6 s allowed, held for 1.0 s
        time.sleep(0.3)
        held = turntable.hold()
        assert held["state"] == "hold" and held["grbl_state"] == "Hold:0"
        frozen = turntable.serial.device.axis_position()
        time.sleep(1.0)
        assert turntable.serial.device.axis_position() == frozen and not move.done
        turntable.resume()
        assert move.wait(5) == pytest.approx(90.0, abs=0.01)


def test_stop_keeps_the_position_and_emergency_stop_needs_rehoming() -> None:
    with table("grbl-emu://?speed=90") as turntable:
        turntable.home().wait(5)
        move = turntable.set(90.0)
        time.sleep(0.3)
        turntable.stop()
        with pytest.raises(CaptureAborted, match="stopped"):
            move.wait(5)
        state = turntable.status()
        assert state["state"] == "idle" and state["homed"]  # feed hold, then reset: GRBL keeps its position
        assert 0.0 < state["position_deg"] < 89.0
        assert state["position_deg"] == pytest.approx(turntable.serial.device.axis_position(), abs=0.01)
        assert turntable.set(0.0).wait(5) == pytest.approx(0.0, abs=0.01)

        move = turntable.set(90.0)
        time.sleep(0.3)
        turntable.stop(emergency=True)
        with pytest.raises(CaptureAborted):
            move.wait(5)
        state = turntable.status()
        assert state["state"] == "alarm" and not state["homed"] and state["alarm"].startswith("ALARM:3")
        refused = turntable.set(0.0)
        assert refused.done and isinstance(refused.exception(), TurntableAlarm)
        turntable.home().wait(5)
        assert turntable.set(45.0).wait(5) == pytest.approx(45.0, abs=0.01)


def test_cancelling_a_move_status_stops_the_table() -> None:
    with table("grbl-emu://?speed=90") as turntable:
        turntable.home().wait(5)
        move = turntable.set(90.0)
        time.sleep(0.2)
        move.cancel()
        with pytest.raises(CaptureAborted):
            move.wait(1)
        time.sleep(0.3)
        assert turntable.serial.device.state == "Idle" and turntable.serial.device.axis_position() < 89.0


def test_the_emulator_speaks_grbl_at_the_byte_level() -> None:
    """The emulator itself, through a raw pyserial port: what a terminal connected to GRBL 1.1h would show."""
    import serial

    port = serial.serial_for_url("grbl-emu://raw", baudrate=115200, timeout=0.5)
    try:

        def ask(data: bytes, lines: int = 1) -> list[bytes]:
            port.write(data)
            return [port.readline() for _ in range(lines)]

        assert port.readline() == b"\r\n" and port.readline() == b"Grbl 1.1h ['$' for help]\r\n"
        assert port.readline() == b"[MSG:'$H'|'$X' to unlock]\r\n"
        assert ask(b"G0 A10\n") == [b"error:9\r\n"]  # G-code is locked in alarm
        assert ask(b"$X\n", 2) == [b"[MSG:Caution: Unlocked]\r\n", b"ok\r\n"]
        for line, reply in [
            (b"G1 A10\n", b"error:22\r\n"),  # no feed rate yet
            (b"A10\n", b"ok\r\n"),  # ... and the rejected G1 left the motion mode at G0
            (b"G0 G1 A1\n", b"error:21\r\n"),
            (b"A1 A2\n", b"error:25\r\n"),
            (b"M3 S100\n", b"error:20\r\n"),
            (b"G0 B5\n", b"error:20\r\n"),  # no B axis
            (b"G4\n", b"error:28\r\n"),
            (b"G0 A\n", b"error:2\r\n"),
            (b"1G0\n", b"error:1\r\n"),
            (b"$Q\n", b"error:3\r\n"),
            (b"(a comment) ; and another\n", b"ok\r\n"),
        ]:
            assert ask(line) == [reply], line
        assert ask(b"G0 A1\r\n", 2) == [b"ok\r\n", b"ok\r\n"]  # CR LF is two line ends: GRBL answers both
        assert ask(b"G4 P0\n") == [b"ok\r\n"]  # after the motion: $$ needs Idle (error:8 while it runs)
        assert ask(b"$I\n", 3) == [b"[VER:1.1h.20190825:]\r\n", b"[OPT:V,15,128]\r\n", b"ok\r\n"]
        settings = ask(b"$$\n", 21)
        assert b"$22=1\r\n" in settings and b"$103=53.333\r\n" in settings and settings[-1] == b"ok\r\n"
        assert b"$27=1.000\r\n" in settings and b"$133=360.000\r\n" in settings
        parameters = ask(b"$#\n", 12)
        assert parameters[0] == b"[G54:0.000,0.000,0.000,0.000]\r\n" and parameters[-1] == b"ok\r\n"
        assert ask(b"G10 L20 P1 A0\n") == [b"ok\r\n"]  # A is at 0.994: G54's A offset becomes 0.994
        assert ask(b"$#\n", 12)[0] == b"[G54:0.000,0.000,0.000,0.994]\r\n"
        assert ask(b"?")[0].endswith(b"|WCO:0.000,0.000,0.000,0.994>\r\n")  # the first report after a change
        assert ask(b"G10 L2 P1 A0\n") == [b"ok\r\n"]
        assert ask(b"G10 L20 A0\n") == [b"error:28\r\n"]  # no P word
        report = ask(b"?")[0]
        assert report.startswith(b"<Idle|MPos:0.000,0.000,0.000,0.994|FS:0,0") and report.endswith(b">\r\n")
        assert ask(b"\x18", 2) == [b"\r\n", b"Grbl 1.1h ['$' for help]\r\n"]  # idle: no alarm, no unlock reminder
    finally:
        port.close()
