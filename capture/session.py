"""One capture session: a plan run by the `Runner` on opened devices into the store, under the rig lock.

The front ends (the CLI, the guided calibration capture) open the devices and the store and hand them here; the
session takes the rig lock (unless the caller already holds it), runs the plan with the caller's event handler, and
closes the devices, the store and the lock whatever happens.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from capture.daemon.lock import RigLock
from capture.plans import CapturePlan
from capture.runner import CaptureEvent, CaptureResult, Runner
from capture.store import CaptureStore
from rig.protocols import RigDevices

IN_PROCESS_HOLDER = "rig capture (in-process)"


def run_session(
    store: CaptureStore,
    devices: RigDevices,
    plan: CapturePlan,
    subject: int | None,
    info: dict[str, Any],
    rig_info: dict[str, Any],
    on_event: Callable[[CaptureEvent], None] | None = None,
    lock: RigLock | None = None,
) -> CaptureResult:
    """Run `plan` for `subject` (None: a board or background capture) on `devices` into `store`; closes the devices,
    the store and the rig lock. Takes the rig lock (RigBusy while a daemon or another capture has it) unless `lock`
    is one already held."""
    try:
        if lock is None:
            lock = RigLock(store.root, holder=IN_PROCESS_HOLDER).acquire()
        runner = Runner(devices, store, on_event=on_event, rig_info=rig_info)
        return runner.run(plan, subject, info)
    finally:
        devices.close()
        store.close()
        if lock is not None:
            lock.release()
