"""The README's turntable commands against real GRBL 1.1h in simavr, with no rig config: `rig turntable setup`,
`rig turntable home`, then `rig turntable move 90` in a second process (the board stays homed across the opens)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.firmware.conftest import Board
from tests.rig_command import last_json, run_rig

pytestmark = pytest.mark.slow
STEPS_PER_DEGREE_TOLERANCE = 0.02  # one motor step is 0.019 deg


@pytest.mark.parametrize(
    ("variant", "yz_switches"),
    [("turntable", False), ("stock", True)],  # stock GRBL homes Z, then X and Y: it needs their switches
    ids=["turntable-build", "stock-build"],
)
def test_setup_home_then_move_90_in_separate_commands(board_factory, variant, yz_switches, tmp_path: Path) -> None:
    turntable_board: Board = board_factory(variant, yz_switches)
    port = turntable_board.port
    process = run_rig("turntable", "setup", "--port", port, "--json", cwd=tmp_path, timeout=120, check=False)
    setup = last_json(process)
    # The test boards keep $1=25 (simavr does not emulate the EEPROM's erase-only write that $1=255 needs, see
    # conftest.TABLE_SETTINGS): the check must find exactly that, and name its fix.
    assert process.returncode == 1 and setup["ok"] is False and setup["axis"] == "X"
    assert [p["number"] for p in setup["problems"]] == [1] and setup["fixes"] == ["$1=255"]
    home = last_json(run_rig("turntable", "home", "--port", port, "--json", cwd=tmp_path, timeout=120))
    assert home["homed"] is True and home["position_deg"] == pytest.approx(0.0, abs=0.001)
    homed_at = turntable_board.position_deg()
    moved = last_json(run_rig("turntable", "move", "90", "--port", port, "--json", cwd=tmp_path, timeout=120))
    assert moved["confirmed_deg"] == pytest.approx(90.0, abs=0.01)
    assert turntable_board.position_deg() - homed_at == pytest.approx(90.0, abs=STEPS_PER_DEGREE_TOLERANCE)
