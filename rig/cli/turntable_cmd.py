"""`rig turntable home|move DEG|status|stop`: the turntable on its own, and `open_turntable` for the backends.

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

from rig.cli import JsonOption, RigOption, _emit, _run

if TYPE_CHECKING:
    from rig.config import RigConfig, TurntableSection
    from rig.protocols import Turntable

EMULATOR_SCHEMES = ("grbl-emu", "trigger-emu")

turntable_app = typer.Typer(
    help="Home, move, stop or query the turntable (GRBL 1.1 on a serial port, an emulator URL, or the sim table).",
    no_args_is_help=True,
)
PortOption = Annotated[
    str | None,
    typer.Option(
        "--port",
        help="Serial device or pyserial URL of the GRBL controller (/dev/ttyUSB0, grbl-emu://); default: "
        "turntable.port of the rig config (sim:// is the simulated table).",
        show_default=False,
    ),
]


# --- for the composition root ---------------------------------------------------------------------------------------
def register_emulators_if_needed(port: str) -> None:
    """Make pyserial accept the emulator URLs (grbl-emu://, trigger-emu://) when `port` is one; the emulators are
    simulated hardware in `sim`, which only the composition root may load."""
    if "://" in port and port.split("://", 1)[0].lower() in EMULATOR_SCHEMES:
        from sim.emulators import register

        register()


def open_turntable(section: TurntableSection) -> Turntable | None:
    """The hardware turntable of a `[turntable]` section: None when it is disabled, else a connected GrblTurntable
    on `section.port` (device path or pyserial URL, emulator URLs included) with its baudrate, axis,
    tolerance_deg and move_timeout_s. ConfigError for `sim://`: the simulated table exists only on the sim backend.
    DeviceError when the port is not a GRBL controller."""
    from rig.drivers.turntable import GrblTurntable
    from rig.errors import ConfigError

    if not section.enabled:
        return None
    if section.port.strip().lower().startswith("sim://"):
        raise ConfigError(
            "turntable.port = 'sim://' is the simulated table, which exists only with rig.backend = 'sim'; set "
            "turntable.port to the controller's serial device (e.g. /dev/serial/by-id/usb-...), or enabled = false"
        )
    register_emulators_if_needed(section.port)
    return GrblTurntable.from_section(section)


# --- the commands ---------------------------------------------------------------------------------------------------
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

    config = resolve_config(rig_file)
    section = _section(config, port)
    if section.port.strip().lower().startswith("sim://"):
        from sim.rig import build_sim_rig

        devices = build_sim_rig(config.with_updates(turntable={"enabled": True}), "empty")
        table, close = devices.turntable, devices.close
    else:
        table = open_turntable(section)
        close = table.close  # type: ignore[union-attr]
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


@turntable_app.command("home")
def home(rig_file: RigOption = None, port: PortOption = None, as_json: JsonOption = False) -> None:
    """Home the table ($H on GRBL; after a soft reset if an alarm needs one)."""

    def work(table: Any, section: Any) -> dict[str, Any]:
        started = time.monotonic()
        _wait(table, table.home(), section.move_timeout_s + 5.0)
        return {"command": "home", "elapsed_s": round(time.monotonic() - started, 3), **_summary(table)}

    def body() -> None:
        result = _with_turntable(rig_file, port, work)
        _emit(result, as_json, _text(result))

    _run(as_json, body)


@turntable_app.command("move", context_settings={"ignore_unknown_options": True})
def move(
    degrees: Annotated[float, typer.Argument(help="Target angle in degrees (absolute; negative values allowed).")],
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
        _emit(result, as_json, _text(result))

    _run(as_json, body)


@turntable_app.command("status")
def status(rig_file: RigOption = None, port: PortOption = None, as_json: JsonOption = False) -> None:
    """Report the table's state, angle, homing and (GRBL) alarm and firmware."""

    def body() -> None:
        result = _with_turntable(rig_file, port, lambda table, section: {"command": "status", **_summary(table)})
        _emit(result, as_json, _text(result))

    _run(as_json, body)


@turntable_app.command("stop")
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
        _emit(result, as_json, _text(result))

    _run(as_json, body)
