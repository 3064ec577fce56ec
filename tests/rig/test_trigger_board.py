"""The LFTRIG/1 trigger board: the protocol's bytes, and TriggerBoard against the byte-level emulator with faults."""

from __future__ import annotations

import itertools
import time

import pytest

from rig.drivers.trigger import (
    BoardBanner,
    BoardError,
    BoardOk,
    BoardStatus,
    BoardUnparsed,
    Pulse,
    PulseBatch,
    TriggerBoard,
    encode_command,
    missing_ids,
    parse_board_line,
)
from rig.errors import ConfigError, DeviceError, DeviceTimeout
from sim.emulators import register

register()


@pytest.mark.parametrize(
    ("line", "expected"),
    [
        (b"OK\r\n", BoardOk()),
        (b"P 12 3456789\r\n", Pulse(12, 3456789, 7)),
        (b"S armed 30.000 100 5 1234\r\n", BoardStatus("armed", 30.0, 100, 5, 1234)),
        (b"S idle 0.100 1 1 0", BoardStatus("idle", 0.1, 1, 1, 0)),
        (b"ERR 3 busy (armed)", BoardError(3, "busy (armed)")),
        (b"ERR 1", BoardError(1, "unknown command")),
        (b"LFTRIG 1.0\r\n", BoardBanner("1.0")),
        (b"P 12", BoardUnparsed("P 12")),
        (b"P -1 5", BoardUnparsed("P -1 5")),
        (b"S running 30 100 5 1234", BoardUnparsed("S running 30 100 5 1234")),
        (b"\xfe\xa1\r\n", BoardUnparsed("\\xfe\\xa1")),
        (b"Grbl 1.1h ['$' for help]", BoardUnparsed("Grbl 1.1h ['$' for help]")),
    ],
)
def test_board_lines_parse(line: bytes, expected: object) -> None:
    assert parse_board_line(line, host_time_ns=7) == expected


def test_batched_pulse_reports_parse_to_consecutive_ids_and_times() -> None:
    batch = parse_board_line(b"P 9 2614990 1000 999\r\n", host_time_ns=5)
    assert batch == PulseBatch((Pulse(9, 2614990, 5), Pulse(10, 2615990, 5), Pulse(11, 2616989, 5)))
    assert parse_board_line(b"P 1 2 " + b"1 " * 7 + b"1") == BoardUnparsed("P 1 2 " + "1 " * 7 + "1")  # > 8 pulses
    assert isinstance(parse_board_line(b"P 1 2 " + b"1 " * 6 + b"1"), PulseBatch)  # 8 pulses: the most a line has
    assert parse_board_line(b"P 9 100 -5") == BoardUnparsed("P 9 100 -5")


def test_a_train_at_1000_hz_is_reported_in_batches_without_gaps() -> None:
    with TriggerBoard("trigger-emu://", timeout_s=0.5) as board:
        board.arm(rate_hz=1000.0)
        train = board.pulses(300)
        board.stop()
        assert [p.id for p in train] == list(range(1, 301)) and board.missing == []
        assert all(abs(b.board_time_us - a.board_time_us - 1000) <= 1 for a, b in itertools.pairwise(train))


def test_commands_encode_and_bad_values_are_refused() -> None:
    assert encode_command("ARM") == b"ARM\n" and encode_command("?") == b"?\n" and encode_command("STOP") == b"STOP\n"
    assert encode_command("RATE", 30) == b"RATE 30.000\n" and encode_command("WIDTH", 250) == b"WIDTH 250\n"
    for command, value in [("RATE", 5000.0), ("RATE", 0.01), ("RATE", float("nan")), ("WIDTH", 0), ("WIDTH", 2.5)]:
        with pytest.raises(ValueError):
            encode_command(command, value)
    with pytest.raises(ValueError, match="takes no value"):
        encode_command("ARM", 3)
    with pytest.raises(ValueError, match="unknown"):
        encode_command("FIRE")
    assert missing_ids(4, 5) == [] and missing_ids(4, 8) == [5, 6, 7]


def test_single_pulses_and_a_train_with_exact_board_times() -> None:
    with TriggerBoard("trigger-emu://", timeout_s=0.5) as board:
        assert board.version == "1.0"
        status = board.status()
        assert status.state == "idle" and status.rate_hz == 30.0 and status.width_us == 100 and status.next_id == 1
        first = board.pulse()
        second = board.pulse()
        assert (first.id, second.id) == (1, 2) and second.board_time_us > first.board_time_us
        assert second.host_time_ns > first.host_time_ns
        board.arm(rate_hz=100.0)
        assert board.status().state == "armed"
        with pytest.raises(DeviceError, match=r"rejected 'PULSE': ERR 3 busy"):
            board.pulse()
        train = board.pulses(20)
        board.stop()
        assert [p.id for p in train] == list(range(3, 23))
        steps = [b.board_time_us - a.board_time_us for a, b in itertools.pairwise(train)]
        assert all(abs(step - 10_000) <= 1 for step in steps)  # the board's crystal, not the host's serial latency
        assert all(b.host_time_ns >= a.host_time_ns for a, b in itertools.pairwise(train))
        time.sleep(0.05)
        leftover = board.drain()  # at most the pulses that fired before STOP was processed
        time.sleep(0.1)
        assert board.drain() == [] and len(leftover) <= 2  # none after STOP's OK
        assert board.missing == []
        emulator = board._link.serial.device
        assert [pulse_id for pulse_id, _ in emulator.fired] == list(range(1, 23 + len(leftover)))


def test_a_lost_pulse_report_shows_up_as_a_gap() -> None:
    with TriggerBoard("trigger-emu://?drop=3,4", timeout_s=0.5) as board:
        board.arm(rate_hz=200.0)
        pulses = board.pulses(4)
        board.stop()
        assert [p.id for p in pulses] == [1, 2, 5, 6]
        assert board.missing == [3, 4]


def test_rate_and_width_the_board_rejects() -> None:
    with TriggerBoard("trigger-emu://", timeout_s=0.5) as board:
        board.set_rate(1000.0)
        with pytest.raises(DeviceError, match=r"rejected 'WIDTH 2000': ERR 2 bad value"):
            board.set_width(2000)  # longer than the 1 ms period
        with pytest.raises(ConfigError, match=r"outside 0.1..1000 Hz"):
            board.set_rate(5000.0)  # refused before it is sent
        board.set_width(500)
        assert board.read_configuration()["width_us"] == 500


def test_board_clock_drift_is_the_boards_own() -> None:
    with TriggerBoard("trigger-emu://?drift_ppm=200000", timeout_s=0.5) as board:  # a clock running 20 % fast
        start, host_start = board.status().board_time_us, time.monotonic()
        time.sleep(0.4)
        elapsed_us = board.status().board_time_us - start
        host_us = (time.monotonic() - host_start) * 1e6
        assert elapsed_us / host_us == pytest.approx(1.2, abs=0.05)


@pytest.mark.parametrize(
    ("url", "error", "message"),
    [
        ("trigger-emu://?lose_ok=ARM", DeviceTimeout, r"no OK/ERR for 'ARM' within 0.3 s"),
        ("trigger-emu://?garble=ARM", DeviceError, r"unreadable reply .* to 'ARM'"),
        ("trigger-emu://?vanish=ARM", DeviceError, r"trigger board port 'trigger-emu://\?vanish=ARM' vanished"),
    ],
)
def test_faults_are_clear_errors(url: str, error: type, message: str) -> None:
    with TriggerBoard(url, timeout_s=0.3) as board:
        with pytest.raises(error, match=message):
            board.arm()
        if "vanish" in url:
            with pytest.raises(DeviceError, match="vanished"):
                board.next_pulse(0.2)
            with pytest.raises(DeviceError, match="vanished"):
                board.status()


def test_no_pulse_in_time_and_a_port_that_is_not_a_trigger_board() -> None:
    with TriggerBoard("trigger-emu://", timeout_s=0.3) as board, pytest.raises(DeviceTimeout, match="is it armed"):
        board.next_pulse(0.1)
    for url in ("grbl-emu://", "trigger-emu://?mute=1", "trigger-emu://?baud=9600"):
        with pytest.raises(DeviceError, match=rf"'{url.replace('?', '.')}': no LFTRIG trigger board there"):
            TriggerBoard(url, timeout_s=0.2, banner_timeout_s=0.2)


def test_the_rig_config_trigger_section(tmp_path) -> None:
    from rig.config import RigConfig, load_config

    assert RigConfig().trigger.enabled is False and RigConfig().rig_info()["sync"] == "simulated synchronous trigger"
    path = tmp_path / "rig.toml"
    path.write_text(
        '[rig]\nbackend = "v4l2"\nrows = 2\ncols = 2\n'
        '[trigger]\nenabled = true\nport = "trigger-emu://"\nrate_hz = 30\nviews = ["r0c0", "r1c1"]\n'
    )
    config = load_config(path)
    assert config.trigger.views == ["r0c0", "r1c1"] and config.trigger.width_us == 100
    assert config.rig_info()["sync"] == "hardware trigger (2 views; the others software)"
    for body, message in [
        ("enabled = true", r"trigger: port: an enabled trigger board needs its serial port"),
        ('views = ["r2c0"]', r"trigger.views: view r2c0 is outside the 2x2 grid"),
        ("rate_hz = 1000\nwidth_us = 960", r"width_us: 960 us leaves less than 50 us between pulses at 1000 Hz"),
        ("width_us = 50", r"trigger.width_us: Input should be greater than or equal to 100"),
        ("rate = 30", r"trigger.rate: unknown key"),
    ]:
        path.write_text(f"[rig]\nrows = 2\ncols = 2\n[trigger]\n{body}\n")
        with pytest.raises(ConfigError, match=message):
            load_config(path)
