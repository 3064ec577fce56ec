"""`rig turntable home|move DEG|status|stop`: the turntable on its own.

With `--port` (a serial device, a pyserial URL, or an emulator URL such as `grbl-emu://`) the command talks GRBL;
otherwise it uses the rig config's `[turntable]` section, where `port = "sim://"` is the simulated table. Each run is
a new connection: a GRBL board resets when its port opens (and so is unhomed again), as is a new sim table, so `move`
takes `--home` to home first in the same run.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from rigctl.options import JsonOption, RigOption, command_group, emit, run

if TYPE_CHECKING:
    from rig.config import RigConfig, TurntableSection


app = command_group(
    "Home, move, stop or query the turntable (GRBL 1.1 on a serial port, an emulator URL, or the sim table)."
)
PortOption = Annotated[
    str | None,
    typer.Option(
        "--port",
        metavar="URL",
        help="Serial device or pyserial URL of the GRBL controller (/dev/ttyUSB0, grbl-emu://); default: "
        "turntable.port of the rig config (sim:// is the simulated table).",
        show_default=False,
    ),
]


# --- for the composition root ---------------------------------------------------------------------------------------
def _section(config: RigConfig, port: str | None) -> TurntableSection:
    from rig.errors import ConfigError

    section = config.turntable
    if port is not None:
        return section.model_copy(update={"port": port, "enabled": True})
    if not section.enabled:
        raise ConfigError(
            f"the rig has no turntable ([turntable] enabled = false in {config.source}); give --port URL to talk to "
            "a controller directly"
        )
    return section


def _with_turntable(rig_file: Path | None, port: str | None, work: Callable[[Any, Any], dict[str, Any]]) -> dict:
    """Open the table (sim or GRBL), run `work(turntable, section)`, close it; returns work's JSON fields."""
    from rig.config import resolve_config
    from rigctl.backends import open_table

    config = resolve_config(rig_file)
    section = _section(config, port)
    table, close = open_table(config, section)
    try:
        return {"ok": True, "port": section.port, **work(table, section)}
    finally:
        close()


def _wait(table: Any, status: Any, timeout_s: float) -> Any:
    """Wait for a move or homing; Ctrl-C stops the table before it propagates."""
    try:
        return status.wait(timeout_s)
    except KeyboardInterrupt:
        table.stop()
        raise


def _summary(table: Any) -> dict[str, Any]:
    state = table.status()
    return {
        "position_deg": state.get("position_deg"),
        "homed": state.get("homed"),
        "state": state.get("state"),
        "status": state,
    }


def _text(result: dict[str, Any]) -> str:
    position = result.get("position_deg")
    where = "at an unknown angle" if position is None else f"at {position:.3f} deg"
    homed = "homed" if result.get("homed") else "not homed"
    return f"turntable {where} ({result.get('state')}, {homed}) on {result['port']}"


@app.command("home")
def home(rig_file: RigOption = None, port: PortOption = None, as_json: JsonOption = False) -> None:
    """Home the table ($H on GRBL; after a soft reset if an alarm needs one)."""

    def work(table: Any, section: Any) -> dict[str, Any]:
        started = time.monotonic()
        _wait(table, table.home(), section.move_timeout_s + 5.0)
        return {"command": "home", "elapsed_s": round(time.monotonic() - started, 3), **_summary(table)}

    def body() -> None:
        result = _with_turntable(rig_file, port, work)
        emit(result, as_json, _text(result))

    run(as_json, body)


@app.command("move", context_settings={"ignore_unknown_options": True})
def move(
    degrees: Annotated[
        float, typer.Argument(metavar="DEG", help="Target angle in degrees (absolute; negative values allowed).")
    ],
    home_first: Annotated[bool, typer.Option("--home", help="Home the table first (in this same run).")] = False,
    rig_file: RigOption = None,
    port: PortOption = None,
    as_json: JsonOption = False,
) -> None:
    """Move to an absolute angle and wait until the controller confirms it there. An unhomed table is refused
    (GRBL boards reset, and so lose their homing, whenever the port opens: use --home)."""

    def work(table: Any, section: Any) -> dict[str, Any]:
        started = time.monotonic()
        if home_first:
            _wait(table, table.home(), section.move_timeout_s + 5.0)
        position = _wait(table, table.set(degrees), section.move_timeout_s + 5.0)
        return {
            "command": "move",
            "target_deg": degrees,
            "confirmed_deg": position,
            "elapsed_s": round(time.monotonic() - started, 3),
            **_summary(table),
        }

    def body() -> None:
        result = _with_turntable(rig_file, port, work)
        emit(result, as_json, _text(result))

    run(as_json, body)


@app.command("status")
def status(rig_file: RigOption = None, port: PortOption = None, as_json: JsonOption = False) -> None:
    """Report the table's state, angle, homing and (GRBL) alarm and firmware."""

    def body() -> None:
        result = _with_turntable(rig_file, port, lambda table, section: {"command": "status", **_summary(table)})
        emit(result, as_json, _text(result))

    run(as_json, body)


@app.command("stop")
def stop(
    emergency: Annotated[
        bool,
        typer.Option("--emergency", help="Soft reset at once (GRBL 0x18; ALARM:3 if moving: home again)."),
    ] = False,
    rig_file: RigOption = None,
    port: PortOption = None,
    as_json: JsonOption = False,
) -> None:
    """Stop the table: feed hold then soft reset (position kept), or --emergency: an immediate soft reset."""

    def work(table: Any, section: Any) -> dict[str, Any]:
        table.stop(emergency=emergency)
        return {"command": "stop", "emergency": emergency, **_summary(table)}

    def body() -> None:
        result = _with_turntable(rig_file, port, work)
        emit(result, as_json, _text(result))

    run(as_json, body)


@app.command("setup")
def setup(
    steps_per_degree: Annotated[
        float | None,
        typer.Option(
            "--steps-per-degree",
            help="Motor steps x microsteps x gear ratio / 360, when you know it (checked against $100..$103).",
            show_default=False,
            metavar="N",
        ),
    ] = None,
    apply: Annotated[bool, typer.Option("--apply", help="Write the fixes to the board (EEPROM), then check again.")] = (
        False
    ),
    rig_file: RigOption = None,
    port: PortOption = None,
    as_json: JsonOption = False,
) -> None:
    """Check a GRBL board's $ settings for a rotary table (homing, limits, units, steps per degree) and show the
    $N=value lines that fix them; --apply writes them. See docs/drivers-turntable.md."""

    def work(table: Any, section: Any) -> dict[str, Any]:
        if not hasattr(table, "check_setup"):
            from rig.errors import ConfigError

            raise ConfigError("rig turntable setup checks a GRBL controller; the sim's table has no settings")
        check = table.check_setup(steps_per_degree)
        applied: list[str] = []
        if apply and check.fixes:
            applied = list(check.fixes)
            table.write_settings(applied)
            check = table.check_setup(steps_per_degree)
        problems = [
            {"number": p.number, "current": p.current, "wanted": p.wanted, "reason": p.reason} for p in check.problems
        ]
        return {
            "ok": check.ok,  # the command's verdict: the board suits a rotary table (exit 1 otherwise)
            "command": "setup",
            "axis": check.axis,
            "setup_ok": check.ok,
            "problems": problems,
            "fixes": check.fixes,
            "applied": applied,
            "_lines": [str(p) for p in check.problems],
        }

    def body() -> None:
        result = _with_turntable(rig_file, port, work)
        lines = result.pop("_lines")
        if result["setup_ok"]:
            text = f"GRBL on {result['port']}: the settings suit a rotary table on axis {result['axis']}"
        else:
            fix = "rig turntable setup --apply" if result["fixes"] else "set them by hand"
            text = "\n".join(
                [f"GRBL on {result['port']}: {len(lines)} setting(s) to change for axis {result['axis']}:"]
                + [f"  {line}" for line in lines]
                + [f"fix: {fix}"]
            )
        emit(result, as_json, text)
        if not result["setup_ok"]:
            raise typer.Exit(1)

    run(as_json, body)


def register(root: typer.Typer) -> None:
    root.add_typer(app, name="turntable")
