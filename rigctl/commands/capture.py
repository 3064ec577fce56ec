"""`rig capture`: resolve the config, then capture through a running daemon or in-process on the opened devices."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from rigctl.options import DataOption, JsonOption, RigOption, SeedOption, emit, parse_subject, run


def capture(
    subject: Annotated[
        str | None,
        typer.Option(
            "--subject", "-s", help="Subject number N >= 1 (sim: synthetic person N).", show_default=False, metavar="N"
        ),
    ] = None,
    data: DataOption = None,
    rig_file: RigOption = None,
    sweep: Annotated[
        str | None,
        typer.Option(
            "--sweep",
            help="Turntable sweep START:STOP:STEP in degrees, STOP excluded (0:360:10 = 36 framesets).",
            show_default=False,
            metavar="START:STOP:STEP",
        ),
    ] = None,
    sim_scene: Annotated[
        str,
        typer.Option(
            "--sim-scene",
            help=(
                "Sim backend only: person, person-b (the second family of faces, docs/sim.md), sphere, torus, "
                "chair, board, empty, or a mesh file path."
            ),
            metavar="NAME|PATH",
        ),
    ] = "person",
    seed: SeedOption = None,
    background: Annotated[
        bool,
        typer.Option(
            "--background",
            metavar="DIR",
            help="Capture the empty rig (background plates for segmentation; no --subject) into "
            "DATA/background-captures/. Sim: the empty scene.",
        ),
    ] = False,
    as_json: JsonOption = False,
) -> None:
    """Capture subject N's light field (one frameset of all views), or a turntable sweep.

    The capture lands in DATA/subjects/<NNNN>/captures/<capture-id>/ (a board without --subject goes to
    DATA/calibration-captures/, the empty rig with --background to DATA/background-captures/). Its manifest says
    complete: true only once every file is on disk.
    """

    def body() -> None:
        result = run_capture(parse_subject(subject), data, rig_file, sweep, sim_scene, seed, background)
        emit(result, as_json, f"capture complete: {result['capture_dir']}")

    run(as_json, body)


def run_capture(
    subject: int | None,
    data: Path | None,
    rig_file: Path | None,
    sweep: str | None,
    sim_scene: str,
    seed: int | None,
    background: bool = False,
) -> dict[str, Any]:
    """Capture and return the JSON summary (capture_dir, subject, framesets, elapsed_s, ...). `background`: the
    empty rig (background plates) into DATA/background-captures/ instead of a subject."""
    from capture.daemon.lock import RigLock
    from capture.daemon.remote import capture_through_daemon
    from capture.plans import background_plan, light_field_plan, parse_sweep, sweep_plan
    from capture.session import IN_PROCESS_HOLDER
    from rig.config import default_data_root, resolve_config
    from rig.errors import ConfigError
    from rig.values import check_seed
    from rigctl.backends import open_store_and_devices
    from rigctl.display import ProgressDisplay

    seed = None if seed is None else check_seed(seed)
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
    remote = capture_through_daemon(config, data, subject, sweep_spec, sim_scene, seed, background, ProgressDisplay)
    if remote is not None:  # a rig daemon runs at the configured address: it owns the rig, so it captures
        return remote
    scene = sim_scene if config.rig.backend == "sim" or not background else None
    root = data or default_data_root()
    lock = RigLock(root, holder=IN_PROCESS_HOLDER).acquire()  # before any device
    try:
        store, devices = open_store_and_devices(config, root, scene, subject)
    except BaseException:
        lock.release()
        raise
    info: dict[str, Any] = {}
    if devices.ground_truth is not None:
        info["scene"] = devices.ground_truth.scene_info()
    if config.rig.backend == "sim":
        info["sim"] = {"seed": config.sim.seed, "scene": sim_scene}
    summary = capture_plan(config, store, devices, plan, subject, info, lock)
    return {"ok": True, **summary, "backend": config.rig.backend}


def capture_plan(
    config: Any, store: Any, devices: Any, plan: Any, subject: int | None, info: dict, lock: Any = None
) -> dict[str, Any]:
    """Run `plan` in a capture session with the progress display; the JSON summary every capturing command prints."""
    from capture.session import run_session
    from rigctl.display import ProgressDisplay

    progress = ProgressDisplay(plan.frameset_count * len(devices.cameras))
    with progress:
        result = run_session(store, devices, plan, subject, info, config.rig_info(), progress.on_event, lock)
    return result.summary()


def register(app: typer.Typer) -> None:
    app.command("capture")(capture)
