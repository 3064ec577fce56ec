"""`rig probe` on the hardware backends: every camera with its device path, USB bus/port chain and host controller,
formats and controls, the cameras found but not configured, the bandwidth plan, and the turntable. Nothing streams;
problems (a missing camera, an over-budget bus, a bad identity) are listed, not raised one at a time."""

from __future__ import annotations

import os
from typing import Any

from rig.config import RigConfig
from rig.errors import RigError


def probe_hardware(config: RigConfig) -> dict[str, Any]:
    """The probe report of a v4l2 or oak rig (see the module docstring); `problems` lists what is wrong."""
    report: dict[str, Any] = {"backend": config.rig.backend, "cameras": {}, "problems": []}
    if config.rig.backend == "v4l2":
        _probe_v4l2(config, report)
    else:
        _probe_oak(config, report)
    report["turntable"] = _probe_turntable(config, report["problems"])
    return report


def _probe_v4l2(config: RigConfig, report: dict[str, Any]) -> None:
    from rig.cli.backends import hardware_roots
    from rig.drivers.usb import Stream, bandwidth_plan, match_pyusb, pyusb_devices, video_nodes
    from rig.drivers.v4l2 import describe_device, resolve_identities
    from rig.errors import ConfigError

    sysfs_root, dev_root = hardware_roots()
    nodes = video_nodes(sysfs_root, dev_root)
    libusb = pyusb_devices()
    problems = report["problems"]
    try:
        identities = resolve_identities(config, nodes)
    except ConfigError as exc:
        problems.append(str(exc))
        identities = {}
    by_real = {os.path.realpath(n.dev_path): n for n in nodes}
    configured = set()
    streams = []
    for view, identity in identities.items():
        settings = config.view_settings(view)
        entry: dict[str, Any] = {
            "device": identity.path,
            "identity": {"by": identity.by, "configured": identity.configured},
            "state": "present" if identity.exists else "missing",
            "recording": identity.recording,
            "requested": {k: settings[k] for k in ("pixel_format", "width", "height", "fps")},
        }
        node = by_real.get(os.path.realpath(identity.path)) if identity.exists else None
        if node is not None:
            configured.add(node.dev_path)
            entry["node"] = node.node
            entry["name"] = node.name
        location = node.usb if node is not None else None
        if location is not None:
            entry["usb"] = {**location.to_json(), "pyusb": match_pyusb(location, libusb)}
        if identity.exists and not identity.recording:
            entry.update(describe_device(identity.path))
        if not identity.exists:
            problems.append(
                f"camera {view} (grid row {view.row}, column {view.col}) is missing: {identity.path} is not there"
            )
        report["cameras"][str(view)] = entry
        streams.append(
            Stream(str(view), identity.path, settings["width"], settings["height"], settings["fps"],
                   settings["pixel_format"], location)
        )  # fmt: skip
    plan = bandwidth_plan(streams)
    report["bandwidth"] = [load.to_json() for load in plan]
    for load in plan:
        if load.over:
            problems.append(
                f"USB host controller {load.bus_name} is over budget: {load.load_bytes_per_s * 8e-6:.0f} of "
                f"{load.limit_bytes_per_s * 8e-6:.0f} Mbit/s [{', '.join(load.views)}]"
            )
    report["unconfigured"] = [
        {"device": n.dev_path, "name": n.name, **({"usb": n.usb.to_json()} if n.usb else {})}
        for n in nodes
        if n.index == 0 and n.dev_path not in configured
    ]
    report["roots"] = {"sysfs": str(sysfs_root), "dev": str(dev_root)}


def _probe_oak(config: RigConfig, report: dict[str, Any]) -> None:
    from rig.drivers.oak import available_devices, is_recording, resolve_oak_views
    from rig.errors import CameraErrors

    found = available_devices()
    report["oak_devices"] = found
    try:
        chosen = resolve_oak_views(config, found)
    except CameraErrors as exc:
        report["problems"] += [str(e) for e in exc.failures.values()]
        chosen = {}
    except RigError as exc:
        report["problems"].append(str(exc))
        chosen = {}
    for view in config.views:
        identity = chosen.get(view)
        settings = config.view_settings(view)
        recording = is_recording(settings.get("device"))
        report["cameras"][str(view)] = {
            "device": (identity or {}).get("device_id") or settings.get("device") or settings.get("serial"),
            "state": "present" if identity else "missing",
            "recording": recording,
            "oak": identity,
        }


def _probe_turntable(config: RigConfig, problems: list[str]) -> Any:
    if not config.turntable.enabled:
        return None
    from rig.cli.turntable_cmd import open_turntable

    try:
        table = open_turntable(config.turntable)
    except RigError as exc:
        problems.append(f"turntable on {config.turntable.port}: {exc}")
        return {"port": config.turntable.port, "state": "unavailable", "error": str(exc)}
    try:
        return {"name": table.name, **table.status()}
    finally:
        if hasattr(table, "close"):
            table.close()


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
