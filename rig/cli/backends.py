"""Composition root: picks the device backend by name and wires the store. The only place that imports `sim`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from rig.config import RigConfig
from rig.errors import ConfigError
from rig.protocols import RigDevices


def open_devices(config: RigConfig, scene: Any = None, subject: int | None = None) -> RigDevices:
    """The devices of `config`'s backend. `scene` (sim only): person, sphere, torus, chair, board, empty or a mesh
    path; None for an empty table (probing)."""
    backend = config.rig.backend
    if backend == "sim":
        from sim.rig import build_sim_rig

        return build_sim_rig(config, scene if scene is not None else "empty", subject)
    if scene is not None and scene != "person":  # a name or a sim Scene object
        raise ConfigError(f"--sim-scene applies to the sim backend only; {config.source} selects backend {backend!r}")
    if backend == "v4l2":
        from rig.drivers.usb import video_nodes
        from rig.drivers.v4l2 import open_v4l2_cameras

        sysfs_root, dev_root = hardware_roots()
        cameras: dict = open_v4l2_cameras(config, video_nodes(sysfs_root, dev_root), sysfs_root)
        return _hardware_rig(config, cameras)
    if backend == "oak":
        from rig.drivers.oak import open_oak_cameras

        return _hardware_rig(config, open_oak_cameras(config))
    raise ConfigError(f"backend {backend!r} (rig.backend in {config.source}) has no driver; use sim, v4l2 or oak")


def hardware_roots() -> tuple[Path, Path]:
    """Where the kernel's sysfs and /dev are: /sys and /dev, or $RIG_SYSFS_ROOT and $RIG_DEV_ROOT (a container's
    bind mounts, or a simulated tree in tests)."""
    import os

    return Path(os.environ.get("RIG_SYSFS_ROOT") or "/sys"), Path(os.environ.get("RIG_DEV_ROOT") or "/dev")


def _hardware_rig(config: RigConfig, cameras: dict) -> RigDevices:
    """Free-running cameras plus the turntable of [turntable] (None when disabled); closing unstages the cameras
    and closes the table's port."""
    turntable = None
    if config.turntable.enabled:
        from rig.cli.turntable_cmd import open_turntable

        turntable = open_turntable(config.turntable)

    def close() -> None:
        for camera in cameras.values():
            camera.unstage()
        if turntable is not None and hasattr(turntable, "close"):
            turntable.close()

    return RigDevices(config.rig.backend, cameras, turntable, on_close=close)


def open_store(config: RigConfig, data_root: Path) -> Any:
    """The capture store at `data_root`, with the sim's disk-full fault wired in when the config asks for it."""
    from capture.store import CaptureStore, LocalSink

    sink: Any = LocalSink()
    limit_mb = config.sim.faults.disk_full_after_mb
    if config.rig.backend == "sim" and limit_mb is not None:
        from sim.faults import QuotaSink

        sink = QuotaSink(sink, int(limit_mb * 1e6))
    return CaptureStore(data_root, sink=sink)


def open_store_and_devices(config: RigConfig, data_root: Path, scene: Any = None, subject: int | None = None) -> tuple:
    """The store, then the devices (a bad data root fails before any device is opened); the store is closed again
    if the devices cannot be opened."""
    store = open_store(config, data_root)
    try:
        return store, open_devices(config, scene, subject)
    except BaseException:
        store.close()
        raise
