"""`rig capture`: resolve the config, open the devices and the store, run the plan with a progress display."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from capture.plans import CapturePlan, background_plan, light_field_plan, parse_sweep, sweep_plan
from capture.runner import CaptureEvent, Runner
from capture.store import CaptureStore
from rig.cli.backends import open_store_and_devices
from rig.config import RigConfig, default_data_root, resolve_config
from rig.errors import ConfigError
from rig.protocols import RigDevices


def run_capture(
    subject: int | None,
    data: Path | None,
    rig_file: Path | None,
    sweep: str | None,
    sim_scene: str,
    seed: int | None,
    as_json: bool,
    background: bool = False,
) -> dict[str, Any]:
    """Capture and return the JSON summary (capture_dir, subject, framesets, elapsed_s, ...). `background`: the
    empty rig (background plates) into DATA/background-captures/ instead of a subject."""
    config = resolve_config(rig_file)
    if config.rig.backend != "sim" and (sim_scene != "person" or seed is not None):
        raise ConfigError(
            f"--sim-scene and --seed apply to the sim backend only ({config.source}: {config.rig.backend})"
        )
    if seed is not None:
        config = config.with_updates(sim={"seed": seed})
    if background:
        if subject is not None:
            raise ConfigError(
                f"--background captures the empty rig and takes no --subject (got {subject}); clear the turntable "
                "and run rig capture --background"
            )
        if sim_scene not in ("person", "empty"):
            raise ConfigError(
                f"--background captures the empty rig; --sim-scene {sim_scene!r} would put something on the table"
            )
        sim_scene = "empty"
    elif subject is None and not (config.rig.backend == "sim" and sim_scene == "board"):
        raise ConfigError(
            "--subject N is required (N >= 1); only a board capture (--sim-scene board) or a background capture "
            "(--background) may omit it"
        )
    sweep_spec = parse_sweep(sweep) if sweep else None
    if background:
        plan = background_plan(sweep_spec)
    else:
        plan = sweep_plan(*sweep_spec) if sweep_spec else light_field_plan()
    from rig.cli.daemon_cmd import capture_through_daemon

    remote = capture_through_daemon(config, data, subject, sweep_spec, sim_scene, seed, background, as_json)
    if remote is not None:  # a rig daemon runs at the configured address: it owns the rig, so it captures
        return remote
    scene = sim_scene if config.rig.backend == "sim" or not background else None
    from capture.daemon.lock import RigLock

    lock = RigLock(data or default_data_root(), holder="rig capture (in-process)").acquire()  # before any device
    try:
        store, devices = open_store_and_devices(config, data or default_data_root(), scene, subject)
    except BaseException:
        lock.release()
        raise
    info: dict[str, Any] = {}
    if devices.ground_truth is not None:
        info["scene"] = devices.ground_truth.scene_info()
    if config.rig.backend == "sim":
        info["sim"] = {"seed": config.sim.seed, "scene": sim_scene}
    summary = run_plan(config, store, devices, plan, subject, info, lock)
    return {"ok": True, **summary, "backend": config.rig.backend}


def run_plan(
    config: RigConfig,
    store: CaptureStore,
    devices: RigDevices,
    plan: CapturePlan,
    subject: int | None,
    info: dict,
    lock: Any = None,
) -> dict[str, Any]:
    """Run `plan` on `devices` into `store` with a progress display; closes the devices, the store and the rig lock.
    Takes the rig lock (capture.daemon.lock.RigLock) unless `lock` is one already held. Returns the JSON summary
    every capturing command prints."""
    progress = ProgressDisplay(plan.frameset_count * len(devices.cameras))
    from capture.daemon.lock import RigLock

    try:
        if lock is None:  # two processes never drive the same rig: RigBusy while a daemon or a capture has it
            lock = RigLock(store.root, holder="rig capture (in-process)").acquire()
        runner = Runner(
            devices,
            store,
            on_event=progress.on_event,
            rig_info={
                "name": config.rig.name,
                "rows": config.rig.rows,
                "cols": config.rig.cols,
                "config": config.source,
                "move_timeout_s": config.turntable.move_timeout_s,
                "sync": "simulated synchronous trigger" if config.rig.backend == "sim" else "software trigger",
            },
        )
        with progress:
            result = runner.run(plan, subject, info)
    finally:
        devices.close()
        store.close()
        if lock is not None:
            lock.release()
    return result.summary()


class ProgressDisplay:
    """A rich progress bar on a terminal; plain lines (start, moves, retries, framesets) otherwise. Always stderr."""

    def __init__(self, total: int):
        self.total = total
        self.interactive = sys.stderr.isatty()
        self._progress: Any = None
        self._task: Any = None

    def __enter__(self) -> ProgressDisplay:
        if self.interactive:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._progress = Progress(
                TextColumn("{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                console=Console(stderr=True),
                transient=False,
            )
            self._progress.start()
            self._task = self._progress.add_task("capturing", total=self.total)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._progress is not None:
            self._progress.stop()

    def on_event(self, event: CaptureEvent) -> None:
        if self._progress is not None:
            if event.kind == "frame":
                self._progress.update(self._task, completed=event.frames_done)
            elif event.kind in ("move", "retry", "start"):
                self._progress.console.print(event.message)
                if event.kind == "move":
                    self._progress.update(self._task, description=event.message)
            return
        if event.kind in ("start", "move", "retry", "frameset", "done"):
            print(f"[{event.frames_done}/{event.frames_total}] {event.message}", file=sys.stderr, flush=True)
