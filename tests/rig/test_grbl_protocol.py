"""GRBL 1.1's replies and commands, byte for byte, against the examples of GRBL's interface document."""

from __future__ import annotations

import pytest

from rig.drivers import grbl


@pytest.mark.parametrize(
    ("line", "expected"),
    [
        (b"ok\r\n", grbl.Ok()),
        ("ok", grbl.Ok()),
        (b"error:9\r\n", grbl.Error(9)),
        (b"ALARM:1\r\n", grbl.Alarm(1)),
        (b"[MSG:Reset to continue]\r\n", grbl.Message("Reset to continue")),
        (b"[MSG:'$H'|'$X' to unlock]\r\n", grbl.Message("'$H'|'$X' to unlock")),
        (b"[MSG:Caution: Unlocked]", grbl.Message("Caution: Unlocked")),
        (
            b"[GC:G0 G54 G17 G21 G90 G94 M5 M9 T0 F0.0 S0]",
            grbl.Feedback("GC", "G0 G54 G17 G21 G90 G94 M5 M9 T0 F0.0 S0"),
        ),
        (b"[VER:1.1h.20190825:]", grbl.Feedback("VER", "1.1h.20190825:")),
        (b"[OPT:V,15,128]", grbl.Feedback("OPT", "V,15,128")),
        (b"Grbl 1.1h ['$' for help]\r\n", grbl.Banner("1.1h")),
        (b"Grbl 0.9j ['$' for help]", grbl.Banner("0.9j")),
        (b"GrblHAL 1.1f ['$' or '$HELP' for help]\r\n", grbl.Banner("1.1f", "GrblHAL")),
        (b"$103=53.333", grbl.Setting(103, "53.333")),
        (b">G54G20:ok", grbl.StartupLine("G54G20", "ok")),
        (b">G54G20:error:20", grbl.StartupLine("G54G20", "error:20")),
    ],
)
def test_replies_parse(line: bytes | str, expected: grbl.Reply) -> None:
    assert grbl.parse_line(line) == expected


def test_error_and_alarm_texts_are_grbls() -> None:
    assert grbl.Error(9).text == "G-code commands are locked out during alarm or jog state."
    assert grbl.Error(22).text == "Feed rate has not yet been set or is undefined."
    assert "Hard limit" in grbl.Alarm(1).text and grbl.Alarm(1).position_lost
    assert "Reset while in motion" in grbl.Alarm(3).text and grbl.Alarm(3).position_lost
    assert not grbl.Alarm(2).position_lost  # a soft limit keeps the position
    assert sorted(grbl.ERRORS) == [*range(1, 18), *range(20, 39)]
    assert sorted(grbl.ALARMS) == list(range(1, 10))
    assert "unknown" in grbl.Error(99).text and "unknown" in grbl.Alarm(42).text


def test_status_report_fields() -> None:
    report = grbl.parse_line(b"<Idle|MPos:0.000,0.000,0.000|FS:0.0,0>\r\n")
    assert isinstance(report, grbl.StatusReport)
    assert report.state == "Idle" and report.substate is None
    assert report.mpos == (0.0, 0.0, 0.0) and report.wpos is None and report.feed == 0.0 and report.spindle == 0.0

    full = grbl.parse_status(
        "<Hold:1|MPos:1.000,-2.500,3.000,45.125|Bf:15,128|Ln:99999|FS:500,8000|WCO:0.000,1.551,5.664,0.125"
        "|Pn:XZ|Ov:100,100,100|A:SFM>"
    )
    assert full is not None
    assert full.state == "Hold" and full.substate == 1
    assert full.mpos == (1.0, -2.5, 3.0, 45.125) and full.wco == (0.0, 1.551, 5.664, 0.125)
    assert full.buffer == (15, 128) and full.line_number == 99999 and full.pins == "XZ"
    assert full.feed == 500.0 and full.spindle == 8000.0 and full.overrides == (100, 100, 100)
    assert full.fields["A"] == "SFM"
    assert full.work_position() == pytest.approx((1.0, -4.051, -2.664, 45.0))  # WPos = MPos - WCO

    work = grbl.parse_status("<Run|WPos:-2.500,0.000,11.000|F:500>")
    assert work is not None and work.wpos == (-2.5, 0.0, 11.0) and work.feed == 500.0 and work.spindle is None
    assert work.machine_position((1.0, 1.0, 1.0)) == (-1.5, 1.0, 12.0)
    assert work.work_position() == (-2.5, 0.0, 11.0)


@pytest.mark.parametrize(
    "line",
    [
        "<Idle>",  # no position
        "<Idle|MPos:0,0,0|WPos:0,0,0>",  # both positions
        "<Walking|MPos:0.000,0.000,0.000>",  # not a GRBL state
        "<Idle|MPos:0.0x0,0.000,0.000>",  # a malformed number
        "<Idle|MPos:nan,0.000,0.000>",
        "<Hold:x|MPos:0.000,0.000,0.000>",
        "<Idle|MPos:0.000,0.000,0.000|garbage>",
        "<Idle,MPos:0.000,0.000,0.000,WPos:0.000,0.000,0.000>",  # GRBL 0.9's format
    ],
)
def test_malformed_status_reports_are_unparsed(line: str) -> None:
    assert grbl.parse_status(line) is None
    assert isinstance(grbl.parse_line(line), grbl.Unparsed)


@pytest.mark.parametrize(
    "line",
    [b"\x9f\xe3\r\n", b"okk", b"error:", b"ALARM:x", b"Grbl ['$' for help]", b"LFTRIG 1.0", b"$$", b"garbage"],
)
def test_noise_and_other_devices_are_unparsed(line: bytes) -> None:
    assert isinstance(grbl.parse_line(line), grbl.Unparsed)


def test_commands_encode() -> None:
    assert grbl.move_command("a", 90) == "G21 G90 G0 A90.000"  # G21: a G20 left by another program would scale
    assert grbl.move_command("X", -12.3456) == "G21 G90 G0 X-12.346"
    assert grbl.move_command("A", -0.0001) == "G21 G90 G0 A0.000"
    assert grbl.set_work_zero_command("x") == "G10 L20 P1 X0"
    assert grbl.dwell_command() == "G4 P0.001"
    assert grbl.encode_line(grbl.move_command("A", 10)) == b"G21 G90 G0 A10.000\n"
    assert grbl.encode_line(grbl.HOME) == b"$H\n"
    assert grbl.STATUS_QUERY == b"?" and grbl.FEED_HOLD == b"!" and grbl.CYCLE_START == b"~"
    assert grbl.SOFT_RESET == b"\x18"
    assert grbl.axis_index("X") == 0 and grbl.axis_index("a") == 3


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: grbl.encode_line("G0 A1\nG0 A2"), "one line"),
        (lambda: grbl.encode_line("G0 A1 ?"), "realtime"),
        (lambda: grbl.encode_line("G0 A" + "1" * 90), "at most 80"),
        (lambda: grbl.encode_line("G0 A1°"), "ASCII"),
        (lambda: grbl.move_command("A", float("nan")), "finite"),
        (lambda: grbl.dwell_command(-1), ">= 0"),
        (lambda: grbl.axis_index("Q"), "GRBL axes"),
    ],
)
def test_bad_commands_are_refused(call, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        call()


def test_settings_and_parameters_dumps_parse() -> None:
    """`$$` and `$#` as GRBL 1.1h prints them (doc/markdown/commands.md), and `$G`'s active work system."""
    dump = [grbl.parse_line(line) for line in (b"$0=10", b"$22=1", b"$130=360.000", b"ok")]
    assert grbl.parse_settings(dump) == {0: "10", 22: "1", 130: "360.000"}
    lines = [b"[G54:4.000,0.000,-1.000]", b"[G55:4.000,6.000,7.000]", b"[G92:0.000,0.000,2.500]", b"[TLO:0.000]"]
    parameters = grbl.parse_parameters([grbl.parse_line(line) for line in [*lines, b"[PRB:0.000,0.000,1.492:1]"]])
    assert parameters["G54"] == (4.0, 0.0, -1.0) and parameters["G92"] == (0.0, 0.0, 2.5)
    assert parameters["TLO"] == (0.0,) and parameters["PRB"] == (0.0, 0.0, 1.492)
    state = [grbl.parse_line(b"[GC:G0 G55 G17 G21 G90 G94 M5 M9 T0 F0 S0]")]
    assert grbl.active_work_system(state) == "G55" and grbl.active_work_system([]) == "G54"


def test_rotary_setup_check_of_a_stock_dump_and_of_a_good_one() -> None:
    from rig.drivers.grbl_setup import check_rotary_settings

    stock = {1: "25", 13: "0", 20: "0", 21: "0", 22: "0", 27: "1.000", 100: "250.000", 130: "200.000"}
    check = check_rotary_settings(stock, "x")
    assert not check.ok and check.axis == "X"
    assert {p.number for p in check.problems} == {1, 22, 100, 130}
    assert check.fixes == ["$22=1", "$130=360", "$1=255"]  # $100: only the lab knows its steps per degree
    assert "steps per degree" in str(next(p for p in check.problems if p.number == 100))
    fixed = check_rotary_settings(stock, "X", steps_per_degree=53.3333)
    assert "$100=53.333" in fixed.fixes
    good = {**stock, 1: "255", 22: "1", 100: "53.332", 130: "360.000"}  # 53.332: GRBL's float read back
    assert check_rotary_settings(good, "X", steps_per_degree=200 * 16 * 6 / 360).ok
    limits = check_rotary_settings({**good, 20: "1", 21: "1", 103: "53.333", 133: "360"}, "A")
    assert limits.fixes == ["$20=0", "$21=0"]
    with pytest.raises(ValueError, match="GRBL axes"):
        check_rotary_settings(good, "Q")
