"""`rig probe`: the configured devices and their state (hardware: every camera, its USB place, the bandwidth plan
and the turntable, with the problems found; the sim: its devices)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, Any

import typer

from rigctl.options import JsonOption, RigOption, emit, run

BandwidthOption = Annotated[
    bool, typer.Option("--bandwidth", help="Print the USB bandwidth plan per root port / bus and what to re-cable.")
]

if TYPE_CHECKING:
    from rig.config import RigConfig


def probe(rig_file: RigOption = None, bandwidth: BandwidthOption = False, as_json: JsonOption = False) -> None:
    """List the configured devices and their state."""

    def body() -> None:
        from rig.config import resolve_config
        from rigctl.backends import open_devices

        config = resolve_config(rig_file)
        if config.rig.backend != "sim":  # hardware: report every camera and problem without streaming
            from rig.drivers.probe import probe_hardware
            from rigctl.backends import open_turntable

            report = probe_hardware(config, open_turntable)
            payload = {"config": config.source, "rig": config.rig.model_dump(), "ok": not report["problems"], **report}
            lines = bandwidth_lines(report) if bandwidth else probe_lines(config, report)
            emit(payload, as_json, "\n".join(lines))
            if report["problems"]:  # the report above is the JSON line; the exit code says it found problems
                problems = report["problems"]
                typer.echo(f"error: rig probe found {len(problems)} problem(s): {problems[0]}", err=True)
                raise typer.Exit(1)
            return
        with open_devices(config) as devices:
            description = devices.describe()
        payload = {"ok": True, "config": config.source, "rig": config.rig.model_dump(), **description}
        if as_json:
            emit(payload, True)
            return
        typer.echo(
            f"rig {config.rig.name!r}: backend {config.rig.backend}, {config.rig.rows}x{config.rig.cols} "
            f"cameras, config {config.source}"
        )
        for view, settings in description["cameras"].items():
            typer.echo(
                f"  {view:6s} {settings.get('device', '?'):28s} {settings.get('width')}x{settings.get('height')}"
                f" @ {settings.get('fps')} fps  {settings.get('state', '')}"
            )
        table = description["turntable"]
        typer.echo(f"  turntable: {'none' if table is None else table}")

    run(as_json, body)


def probe_lines(config: RigConfig, report: dict[str, Any]) -> list[str]:
    """The human-readable probe report."""
    lines = [
        f"rig {config.rig.name!r}: backend {config.rig.backend}, {config.rig.rows}x{config.rig.cols} cameras, "
        f"config {config.source}"
    ]
    for view, entry in report["cameras"].items():
        usb = entry.get("usb")
        where = f"USB {usb['bus_port']} on {usb['controller']} ({usb['speed_mbps']:g} Mbit/s)" if usb else ""
        lines.append(f"  {view:6s} {entry['state']:8s} {entry.get('device') or '?'}  {where}")
        if entry.get("formats"):
            lines.append(
                "         formats: " + "; ".join(f"{k} {', '.join(v[:4])}" for k, v in entry["formats"].items())
            )
        if entry.get("controls"):
            shown = [f"{k}={c['value']}" for k, c in entry["controls"].items()]
            lines.append("         controls: " + ", ".join(shown))
        if entry.get("error"):
            lines.append(f"         {entry['error']}")
    for load in report.get("bandwidth", []):
        flag = "  OVER BUDGET" if load["over"] else ""
        lines.append(
            f"  {load['bus']}: {load['load_mbit_s']:g} of {load['limit_mbit_s']:g} Mbit/s "
            f"({len(load['views'])} cameras){flag}"
        )
    for node in report.get("unconfigured", []):
        lines.append(f"  not configured: {node['device']} {node['name']}")
    for device in report.get("oak_devices", []):
        lines.append(f"  OAK found: {device['device_id']} ({device['name']}, {device['state']})")
    lines.append(f"  turntable: {report['turntable'] if report['turntable'] is not None else 'none'}")
    lines += [f"  problem: {p}" for p in report["problems"]]
    return lines


def bandwidth_lines(report: dict[str, Any]) -> list[str]:
    """`rig probe --bandwidth`: each domain's load against its limit with every camera's alternate setting, then
    what to re-cable."""
    lines = ["USB bandwidth plan (reservations by alternate setting; estimates where sysfs has no descriptors):"]
    for load in report.get("bandwidth", []):
        flag = "  OVER BUDGET" if load["over"] else ""
        if load.get("unit"):
            lines.append(f"  {load['bus']}: {load['load']:g} of {load['limit']:g} {load['unit']} "
                         f"({100 * (load['share'] or 0):.0f} %){flag}")  # fmt: skip
            for view, camera in load["cameras"].items():
                lines.append(
                    f"    {view:6s} USB {camera['port']:10s} alt {camera['alternate']} {camera['bytes_per_interval']} B"
                    f" (needs {camera['required_bytes']} B, {camera['basis']}) at {camera['fps']:g} fps"
                )
        else:
            lines.append(f"  {load['bus']}: {load['load_mbit_s']:g} of {load['limit_mbit_s']:g} Mbit/s "
                         f"(estimate, no descriptors) [{', '.join(load['views'])}]{flag}")  # fmt: skip
    lines += [f"  re-cable: {advice}" for advice in report.get("recable", [])]
    lines += [f"  problem: {p}" for p in report["problems"]]
    return lines


def register(app: typer.Typer) -> None:
    app.command("probe")(probe)
