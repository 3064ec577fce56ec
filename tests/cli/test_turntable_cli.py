"""`rig turntable home|move|status|stop` as an operator runs it: real subprocesses against the GRBL emulator URL,
the simulated table of the built-in rig, a rig.toml naming a port, and ports that are not a GRBL controller."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from rig.config import TurntableSection
from rig.errors import ConfigError
from rigctl.backends import open_turntable
from tests.rig_command import last_json, run_rig


def turntable(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "rigctl", "turntable", *args], cwd=cwd, capture_output=True, text=True, timeout=120
    )


def test_help_lists_the_subcommands(tmp_path: Path, clean_env) -> None:
    out = turntable("--help", cwd=tmp_path).stdout
    for command in ("home", "move", "status", "stop"):
        assert command in out
    assert "--json" in turntable("move", "--help", cwd=tmp_path).stdout


def test_status_home_and_move_on_the_emulated_grbl(tmp_path: Path, clean_env) -> None:
    status = turntable("status", "--port", "grbl-emu://", "--json", cwd=tmp_path)
    assert status.returncode == 0, status.stderr
    state = last_json(status)
    assert state["ok"] and state["state"] == "alarm" and state["homed"] is False
    assert state["status"]["firmware"] == "Grbl 1.1h" and state["port"] == "grbl-emu://"

    homed = last_json(turntable("home", "--port", "grbl-emu://", "--json", cwd=tmp_path))
    assert homed["ok"] and homed["homed"] and homed["position_deg"] == 0.0

    moved = turntable("move", "-30", "--home", "--port", "grbl-emu://?speed=720", "--json", cwd=tmp_path)
    assert moved.returncode == 0, moved.stderr
    result = last_json(moved)
    assert result["target_deg"] == -30.0 and result["confirmed_deg"] == pytest.approx(-30.0, abs=0.02)
    assert result["state"] == "idle" and result["homed"]

    stopped = last_json(turntable("stop", "--emergency", "--port", "grbl-emu://", "--json", cwd=tmp_path))
    assert stopped["ok"] and stopped["emergency"] is True

    text = turntable("move", "15", "--home", "--port", "grbl-emu://", cwd=tmp_path)
    assert text.returncode == 0 and text.stdout.strip() == "turntable at 15.000 deg (idle, homed) on grbl-emu://"


def test_an_unhomed_table_is_refused_and_an_alarm_says_how_to_recover(tmp_path: Path, clean_env) -> None:
    refused = turntable("move", "90", "--port", "grbl-emu://", "--json", cwd=tmp_path)
    assert refused.returncode == 1
    error = last_json(refused)
    assert error["ok"] is False and error["error_type"] == "TurntableAlarm" and "not homed" in error["error"]
    assert "--home" in refused.stderr and "Traceback" not in refused.stderr

    alarm = turntable("move", "90", "--home", "--port", "grbl-emu://?alarm_at=45", "--json", cwd=tmp_path)
    assert alarm.returncode == 1 and "Traceback" not in alarm.stderr
    error = last_json(alarm)
    assert error["error_type"] == "TurntableAlarm"
    assert "ALARM:1" in error["error"] and "Hard limit" in error["error"] and "rig turntable home" in error["error"]


def test_a_port_that_is_not_a_grbl_controller(tmp_path: Path, clean_env) -> None:
    process = turntable("status", "--port", "loop://", cwd=tmp_path)
    assert process.returncode == 1 and "Traceback" not in process.stderr
    assert "error: turntable port 'loop://': no GRBL controller there" in process.stderr
    missing = turntable("status", "--port", "/dev/ttyNO-SUCH-PORT", "--json", cwd=tmp_path)
    assert missing.returncode == 1 and "could not be opened" in last_json(missing)["error"]


def test_the_config_picks_the_sim_table_or_a_serial_port(tmp_path: Path, clean_env) -> None:
    sim = turntable("move", "45", "--home", "--json", cwd=tmp_path)  # the built-in rig: turntable.port = sim://
    assert sim.returncode == 0, sim.stderr
    result = last_json(sim)
    assert result["port"] == "sim://" and result["confirmed_deg"] == 45.0 and result["homed"]

    rig_file = tmp_path / "rig.toml"
    rig_file.write_text('[turntable]\nport = "grbl-emu://?speed=720"\ntolerance_deg = 0.02\n')
    grbl = last_json(turntable("move", "120", "--home", "--rig", str(rig_file), "--json", cwd=tmp_path))
    assert grbl["port"] == "grbl-emu://?speed=720" and grbl["status"]["firmware"] == "Grbl 1.1h"
    assert grbl["confirmed_deg"] == pytest.approx(120.0, abs=0.02)

    rig_file.write_text("[turntable]\nenabled = false\n")
    disabled = turntable("status", "--rig", str(rig_file), cwd=tmp_path)
    assert disabled.returncode == 1 and "enabled = false" in disabled.stderr and "--port" in disabled.stderr


def test_open_turntable_for_the_backends() -> None:
    assert open_turntable(TurntableSection(enabled=False)) is None
    with pytest.raises(ConfigError, match="sim://"):
        open_turntable(TurntableSection())
    table = open_turntable(TurntableSection(port="grbl-emu://?speed=720", tolerance_deg=0.02, move_timeout_s=5))
    try:
        assert table is not None and table.tolerance_deg == 0.02 and table.move_timeout_s == 5
        table.home().wait(5)
        assert table.set(33.0).wait(5) == pytest.approx(33.0, abs=0.02)
    finally:
        table.close()


def test_setup_finds_what_a_rotary_table_needs_and_applies_the_fix(tmp_path: Path) -> None:
    port = "grbl-emu://?homing=0&axes=XYZ&axis=X"
    found = run_rig("turntable", "setup", "--port", port, "--json", cwd=tmp_path, check=False)
    result = last_json(found)
    assert found.returncode == 1 and result["ok"] is False and result["axis"] == "X"
    assert [p["number"] for p in result["problems"]] == [22] and result["fixes"] == ["$22=1"]
    assert "homing must be enabled" in found.stdout or "homing must be enabled" in json.dumps(result)
    # the emulator keeps no EEPROM across opens, so --apply is checked within one run: fixed, then checked again
    applied = last_json(run_rig("turntable", "setup", "--port", port, "--apply", "--json", cwd=tmp_path))
    assert applied["ok"] is True and applied["applied"] == ["$22=1"] and applied["problems"] == []
