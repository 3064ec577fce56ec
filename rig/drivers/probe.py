"""`rig probe` on the hardware backends: every camera with its device path, USB bus/port chain and host controller,
formats and controls, the cameras found but not configured, the bandwidth plan, and the turntable. Nothing streams;
problems (a missing camera, an over-budget bus, a bad identity) are listed, not raised one at a time."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rig.config import RigConfig
from rig.errors import RigError


def hardware_roots() -> tuple[Path, Path]:
    """Where the kernel's sysfs and /dev are: /sys and /dev, or $RIG_SYSFS_ROOT and $RIG_DEV_ROOT (a container's
    bind mounts, or a simulated tree in tests)."""
    return Path(os.environ.get("RIG_SYSFS_ROOT") or "/sys"), Path(os.environ.get("RIG_DEV_ROOT") or "/dev")


def probe_hardware(config: RigConfig, open_turntable: Callable[[Any], Any]) -> dict[str, Any]:
    """The probe report of a v4l2 or oak rig (see the module docstring); `problems` lists what is wrong.
    `open_turntable(section)`: the connected turntable of a `[turntable]` section (the composition root's, which
    knows the emulator URLs)."""
    report: dict[str, Any] = {"backend": config.rig.backend, "cameras": {}, "problems": []}
    if config.rig.backend == "v4l2":
        _probe_v4l2(config, report)
    else:
        _probe_oak(config, report)
    report["turntable"] = _probe_turntable(config, report["problems"], open_turntable)
    return report


def _probe_v4l2(config: RigConfig, report: dict[str, Any]) -> None:
    from rig.drivers.usb import BusLoad, Stream, match_pyusb, pyusb_devices, usb_plan, video_nodes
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
                   settings["pixel_format"], location, settings.get("usb_payload_bytes"))
        )  # fmt: skip
    plan = usb_plan(streams)
    report["bandwidth"] = [load.to_json() for load in plan.loads]
    report["recable"] = plan.recable
    problems += plan.reservation_problems
    for load in plan.loads:
        if isinstance(load, BusLoad) and load.over:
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


def _probe_turntable(config: RigConfig, problems: list[str], open_turntable: Callable[[Any], Any]) -> Any:
    if not config.turntable.enabled:
        return None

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
