"""The trigger board driver (rig.drivers.trigger) against the trigger firmware itself: firmware/trigger/ built with
avr-gcc for an atmega328p at 16 MHz and run in simavr on a pty (tests/firmware/trigger_board_harness.c), the trigger
pins watched as a logic analyser would (edges stamped with simavr's cycle counter)."""

from __future__ import annotations

import itertools
import time

import pytest
import serial

from rig.drivers.trigger import TriggerBoard
from rig.errors import ConfigError, DeviceError, DeviceTimeout
from tests.firmware.conftest import CYCLES_PER_US, TriggerHarness

pytestmark = pytest.mark.slow
# simavr runs its timer events at instruction boundaries: an edge the compare unit makes at an exact tick is seen up
# to one instruction late (at most 5 cycles, 0.31 us), where the real chip is exact.
EDGE_CYCLES = 5


def rises(edges: list[tuple[int, int, int]], pin: int = 0) -> list[int]:
    return [cycle for p, level, cycle in edges if p == pin and level == 1]


def falls(edges: list[tuple[int, int, int]], pin: int = 0) -> list[int]:
    return [cycle for p, level, cycle in edges if p == pin and level == 0]


def open_board(harness: TriggerHarness, **options) -> TriggerBoard:
    return TriggerBoard(harness.port, **{"timeout_s": 2.0, "banner_timeout_s": 3.0, **options})


def test_banner_status_and_single_pulses_on_the_trigger_pin(trigger_harness: TriggerHarness) -> None:
    with open_board(trigger_harness) as board:
        assert board.version == "1.0"
        status = board.status()
        assert (status.state, status.rate_hz, status.width_us, status.next_id) == ("idle", 30.0, 100, 1)
        trigger_harness.edges()
        first, second = board.pulse(), board.pulse()
        assert (first.id, second.id) == (1, 2) and second.board_time_us > first.board_time_us
        time.sleep(0.05)
        edges = trigger_harness.edges()
        assert len(rises(edges)) == 2 and len(falls(edges)) == 2  # on D9 (OC1A)
        assert [e for e in edges if e[0] == 1] == []  # D10 (OC1B's pin) stays low: compare B only keeps time
        widths_us = [(f - r) / CYCLES_PER_US for r, f in zip(rises(edges), falls(edges), strict=True)]
        assert widths_us == [pytest.approx(100.0, abs=EDGE_CYCLES / CYCLES_PER_US)] * 2  # the compare unit's
        # The reported board times are the edges' times on the board's clock: one offset for both pulses.
        offsets = [r / CYCLES_PER_US - p.board_time_us for r, p in zip(rises(edges), (first, second), strict=True)]
        assert abs(offsets[1] - offsets[0]) <= 1.0
        assert board.status().next_id == 3


def test_a_train_matches_the_pins_and_the_simulated_clock(trigger_harness: TriggerHarness) -> None:
    with open_board(trigger_harness) as board:
        board.set_width(250)
        trigger_harness.edges()
        board.arm(rate_hz=100.0)
        train = board.pulses(50)
        board.stop()
        leftover = board.drain()  # fired before STOP's OK: reported before it
        time.sleep(0.1)
        assert board.drain() == []
        status = board.status()
        assert status.state == "idle" and status.next_id == 51 + len(leftover)
        edges = trigger_harness.edges()
        pulses = train + leftover
        assert [p.id for p in pulses] == list(range(1, 51 + len(leftover))) and board.missing == []
        # Every pulse on the pins was reported, none fired after STOP's OK.
        assert len(rises(edges)) == len(pulses) == len(falls(edges))
        steps = [b.board_time_us - a.board_time_us for a, b in itertools.pairwise(pulses)]
        assert all(abs(step - 10_000) <= 1 for step in steps)
        # The pins' own spacing in simulated time: 10 ms exactly (20000 ticks), no drift.
        assert all(abs(b - a - 10_000 * CYCLES_PER_US) <= EDGE_CYCLES for a, b in itertools.pairwise(rises(edges)))
        widths = [(f - r) / CYCLES_PER_US for r, f in zip(rises(edges), falls(edges), strict=True)]
        assert max(abs(w - 250.0) for w in widths) <= EDGE_CYCLES / CYCLES_PER_US
        # Board time is simulated time: board_time_us minus the edge's microsecond is one constant (to 1 us).
        offsets = [r / CYCLES_PER_US - p.board_time_us for r, p in zip(rises(edges), pulses, strict=True)]
        assert max(offsets) - min(offsets) <= 1.0
        # ... and the status clock agrees with the simulated cycle counter over the whole run.
        cycle, reset_cycle, _ = trigger_harness.cycle()
        assert status.board_time_us <= (cycle - reset_cycle) / CYCLES_PER_US


def test_1000_hz_fits_the_link_batched_and_not_one_line_per_pulse(
    trigger_board_factory, trigger_harness: TriggerHarness
) -> None:
    with open_board(trigger_harness) as board:
        board.arm(rate_hz=1000.0)
        train = board.pulses(1500, timeout_s=2.0)
        board.stop()
        assert board.missing == [] and [p.id for p in train] == list(range(1, 1501))
        assert all(abs(b.board_time_us - a.board_time_us - 1000) <= 1 for a, b in itertools.pairwise(train))
        # No gap in 1500 reports: the board keeps 32 unreported pulses, so the backlog never exceeded 32 ms of pulses
        # (host-side delays are not asserted: simavr may run slower than real time on a loaded machine).
    unbatched = trigger_board_factory("unbatched")
    with open_board(unbatched) as board:
        board.arm(rate_hz=1000.0)
        deadline = time.monotonic() + 1.5
        while time.monotonic() < deadline and not board.missing:
            board.drain()
            time.sleep(0.05)
        board.stop()
        assert board.missing, "one line per pulse at 1000 Hz needs ~19 kB/s; 115200 baud carries 11.5 kB/s"


def test_commands_the_firmware_refuses(trigger_harness: TriggerHarness) -> None:
    with open_board(trigger_harness) as board:
        board.set_rate(1000.0)
        with pytest.raises(DeviceError, match=r"rejected 'WIDTH 2000': ERR 2 bad value"):
            board.set_width(2000)  # longer than the 1 ms period
        with pytest.raises(DeviceError, match=r"rejected 'WIDTH 960': ERR 2 bad value"):
            board.set_width(960)  # leaves less than 50 us low
        board.set_width(950)
        with pytest.raises(ConfigError, match=r"outside 0.1..1000 Hz"):
            board.set_rate(5000.0)  # refused before it is sent
        board.set_width(500)
        board.arm()
        with pytest.raises(DeviceError, match=r"rejected 'PULSE': ERR 3 busy"):
            board.pulse()
        with pytest.raises(DeviceError, match=r"rejected 'RATE 30.000': ERR 3 busy"):
            board.set_rate(30.0)
        board.arm()  # already armed: OK
        board.stop()
        assert board.read_configuration()["width_us"] == 500
    with serial.Serial(trigger_harness.port, 115200, timeout=0.3) as raw:
        seen = b""
        deadline = time.monotonic() + 3
        while b"LFTRIG 1.0\r\n" not in seen and time.monotonic() < deadline:
            seen += raw.read(100)
        for line, answer in [
            (b"FIRE\n", b"ERR 1 unknown command\r\n"),
            (b"FIRE 3\n", b"ERR 1 unknown command\r\n"),
            (b"ARM 3\n", b"ERR 2 bad value\r\n"),
            (b"RATE\n", b"ERR 2 bad value\r\n"),
            (b"RATE 30.0001\n", b"ERR 2 bad value\r\n"),
            (b"RATE 0.05\n", b"ERR 2 bad value\r\n"),
            (b"WIDTH 99\n", b"ERR 2 bad value\r\n"),
            (b"WIDTH 12.5\n", b"ERR 2 bad value\r\n"),
            (b"X" * 65 + b"\n", b"ERR 4 line too long\r\n"),
            (b"RATE 0.100\r\n", b"OK\r\n"),
            (b"?\n", b"S idle 0.100 100 1 "),  # this open reset the board: defaults again
        ]:
            raw.write(line)
            reply = raw.read_until(b"\r\n")
            assert reply.startswith(answer), (line, reply)


def test_reset_restarts_ids_and_clock_and_an_open_resets_the_uno(trigger_harness: TriggerHarness) -> None:
    with open_board(trigger_harness) as board:
        board.pulse()
        board.pulse()
        before = board.status()
        assert before.next_id == 3 and before.board_time_us > 0
    _, _, resets = trigger_harness.cycle()
    with open_board(trigger_harness) as board:  # DTR: the board restarts, as an Uno does on every open
        assert trigger_harness.cycle()[2] == resets + 1
        status = board.status()
        assert status.next_id == 1 and status.board_time_us < before.board_time_us + 1_000_000
        assert board.pulse().id == 1


def test_a_silent_port_and_a_board_that_stops_answering(trigger_board_factory) -> None:
    harness = trigger_board_factory(boot_ms=4000)  # a bootloader that outlasts the banner wait
    with pytest.raises(DeviceError, match=r"no LFTRIG trigger board there"):
        TriggerBoard(harness.port, timeout_s=0.3, banner_timeout_s=0.5)
    harness = trigger_board_factory()
    with open_board(harness, timeout_s=0.5) as board:
        with pytest.raises(DeviceTimeout, match="is it armed"):
            board.next_pulse(0.2)
        harness.reset()  # the reset button mid-session: the board comes back with ids from 1
        time.sleep(0.6)
        assert board.pulse(timeout_s=1.0).id == 1 and board.missing == []


CONFORMANCE = [
    b"?",
    b"FIRE",
    b"FIRE 3",
    b"ARM 3",
    b"RATE",
    b"RATE 30.0001",
    b"RATE 0.05",
    b"RATE 1000.001",
    b"RATE .5",
    b"WIDTH 99",
    b"WIDTH 12.5",
    b"WIDTH 2000",
    b"RATE 1000",
    b"WIDTH 960",
    b"WIDTH 950",
    b"RATE 30",
    b"X" * 65,
    b"PULSE",
    b"ARM",
    b"RATE 10",
    b"WIDTH 200",
    b"PULSE",
    b"ARM",
    b"STOP",
    b"?",
]


def exchange(port: serial.Serial, lines: list[bytes]) -> list[str]:
    """Each line's final reply (OK / ERR n / S state rate width), pulse reports left out."""
    replies = []
    for line in lines:
        port.write(line + b"\n")
        while True:
            reply = port.read_until(b"\r\n").decode().strip()
            assert reply, f"no reply to {line!r}"
            if reply.startswith("S "):
                replies.append(" ".join(reply.split()[:4]))
            elif reply == "OK" or reply.startswith("ERR"):
                replies.append(reply)
                break
    return replies


def test_the_emulator_answers_as_the_firmware(trigger_harness: TriggerHarness) -> None:
    from sim.emulators import register

    register()
    answers = {}
    for name, url in (("firmware", trigger_harness.port), ("emulator", "trigger-emu://")):
        with serial.serial_for_url(url, 115200, timeout=2.0) as port:
            assert port.read_until(b"LFTRIG 1.0\r\n").endswith(b"LFTRIG 1.0\r\n")
            answers[name] = exchange(port, CONFORMANCE)
    assert answers["emulator"] == answers["firmware"]
