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
    raise ConfigError(
        f"backend {backend!r} (rig.backend in {config.source}) has no driver in this release yet; "
        'use backend = "sim" (the simulated rig) for now'
    )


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
