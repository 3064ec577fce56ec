"""`rig calibrate capture` and `rig calibrate solve`: board captures (the sim's board holder, or the operator guide)
and the joint solve of every camera (calibrate.workflow), recorded in the catalog."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from rigctl.options import DataOption, JsonOption, RigOption, SeedOption, command_group, emit, run

app = command_group("Calibrate the camera array from board captures.")

# the table sweep of a sim calibration capture unless --sweep says otherwise: 7 angles over 90 deg (the axis)
DEFAULT_CALIBRATION_SWEEP = "-45:60:15"


@app.command("capture")
def calibrate_capture(
    data: DataOption = None,
    rig_file: RigOption = None,
    poses: Annotated[
        int | None,
        typer.Option(
            "--poses",
            metavar="N",
            help="Sim: at most N board poses (framesets): the board as placed, then poses planned by uncertainty "
            "until every camera meets the σ targets (docs/calibration.md). Default: until they are met (at most "
            "400; the 48-camera sim plans 75). The plan is cached per rig in DATA/cache.",
            show_default=False,
        ),
    ] = None,
    board: Annotated[
        Path | None,
        typer.Option(
            "--board", metavar="FILE", help="Board spec file (JSON/TOML); default 9x6 ChArUco, 35 mm squares."
        ),
    ] = None,
    seed: SeedOption = None,
    sweep: Annotated[
        str | None,
        typer.Option(
            "--sweep",
            metavar="START:STOP:STEP",
            help="Then turn the table START:STOP:STEP deg with the board on it, for the axis; 'none' skips it. "
            f"Default (sim with a turntable): {DEFAULT_CALIBRATION_SWEEP}.",
            show_default=False,
        ),
    ] = None,
    guided: Annotated[
        bool,
        typer.Option(
            "--guided",
            help="The operator guide with live coverage (always on hardware): Enter takes a frameset, q finishes.",
        ),
    ] = False,
    interval: Annotated[
        float | None,
        typer.Option(
            "--interval", metavar="SECONDS", help="Guided: take a frameset every SECONDS instead of on Enter."
        ),
    ] = None,
    fov: Annotated[
        float | None,
        typer.Option(
            "--fov", metavar="DEG", help="Guided: nominal horizontal field of view (deg) for the live tilt; default 60."
        ),
    ] = None,
    as_json: JsonOption = False,
) -> None:
    """Capture a ChArUco board in many poses that every camera sees (sim: a board holder moves it; hardware, or
    --guided: the operator moves it, guided by live coverage), into DATA/calibration-captures/<capture-id>/."""

    def body() -> None:
        result = run_calibration_capture(data, rig_file, poses, board, seed, sweep, guided, interval, fov)
        emit(result, as_json, f"calibration capture complete: {result['capture_dir']}")

    run(as_json, body)


@app.command("solve")
def calibrate_solve(
    captures: Annotated[
        list[Path] | None, typer.Argument(metavar="DIR...", help="Calibration capture directories.")
    ] = None,
    images: Annotated[
        Path | None,
        typer.Option(
            "--images", metavar="DIR", help="Instead of captures: a folder DIR/<camera-name>/<frame>.png|jpg (any rig)."
        ),
    ] = None,
    board: Annotated[
        Path | None,
        typer.Option("--board", metavar="FILE", help="Board spec file (default: the one a sim capture records)."),
    ] = None,
    distortion: Annotated[
        int, typer.Option("--distortion", metavar="5|8|12", help="Distortion coefficients: 5, 8 or 12.")
    ] = 5,
    out: Annotated[
        Path | None, typer.Option("--out", metavar="DIR", help="Output directory (default DATA/calibrations/<id>).")
    ] = None,
    caliscope: Annotated[
        Path | None,
        typer.Option(
            "--caliscope",
            metavar="DIR",
            help="Instead of captures: a caliscope project (free-running cameras; solved with the moving-board "
            "model from its frame times).",
            show_default=False,
        ),
    ] = None,
    data: DataOption = None,
    as_json: JsonOption = False,
) -> None:
    """Detect the board in every frame and solve all cameras jointly (and the turntable axis from frames taken on
    the turntable); writes calibration.json, a report and, from the board's squares, colour corrections."""

    def body() -> None:
        result = run_calibration_solve(captures or [], board, distortion, out, data, images, caliscope)
        emit(result, as_json, f"calibration: {result['calibration_dir']} (RMS {result['rms_px']:.3f} px)")

    run(as_json, body)


def run_calibration_capture(
    data: Path | None,
    rig_file: Path | None,
    poses: int | None,
    board_file: Path | None,
    seed: int | None,
    sweep: str | None = None,
    guided: bool = False,
    interval_s: float | None = None,
    fov_deg: float | None = None,
) -> dict[str, Any]:
    """Sim: the board holder moves a ChArUco board through `poses` poses that every camera sees. Hardware (or
    `guided`): the operator guide, `run_guided_calibration_capture`."""
    from capture.plans import board_pose_plan, parse_sweep
    from rig.boards import CALIBRATION_BOARD, BoardSpec
    from rig.config import default_data_root, resolve_config
    from rig.errors import ConfigError
    from rig.values import MAX_BOARD_POSES, check_board_poses, check_seed
    from rigctl.backends import open_store_and_devices, planned_board_scene
    from rigctl.commands.capture import capture_plan
    from rigctl.display import phase_progress

    seed = None if seed is None else check_seed(seed)
    config = resolve_config(rig_file)
    if guided or config.rig.backend != "sim":
        if sweep and sweep.lower() != "none":
            raise ConfigError("--sweep drives the sim's board holder and turntable; the guided capture takes no sweep")
        if poses is not None:
            raise ConfigError("--poses is the sim's board holder's plan; in the guided capture the operator moves it")
        return run_guided_calibration_capture(data, rig_file, board_file, seed, interval_s, fov_deg)
    if interval_s is not None or fov_deg is not None:
        raise ConfigError("--interval and --fov apply to the guided capture (--guided, or any hardware backend)")
    if seed is not None:
        config = config.with_updates(sim={"seed": seed})
    spec = BoardSpec.load(board_file) if board_file else BoardSpec(**CALIBRATION_BOARD)
    limit = MAX_BOARD_POSES if poses is None else check_board_poses(poses)
    if sweep is None and config.turntable.enabled:
        sweep = DEFAULT_CALIBRATION_SWEEP
    sweep_range = parse_sweep(sweep) if sweep and sweep.lower() != "none" else None
    data_root = data or default_data_root()
    scene = planned_board_scene(config, spec, limit, data_root, phase_progress())
    plan = board_pose_plan(len(scene.metadata["holder_poses"]), sweep_range)
    store, devices = open_store_and_devices(config, data_root, scene)
    info = {"scene": devices.ground_truth.scene_info(), "board": spec.to_json()}
    summary = capture_plan(config, store, devices, plan, None, info)
    return {"ok": True, **{k: v for k, v in summary.items() if k not in ("subject", "complete")}}


def run_guided_calibration_capture(
    data: Path | None,
    rig_file: Path | None,
    board_file: Path | None,
    seed: int | None = None,
    interval_s: float | None = None,
    fov_deg: float | None = None,
    targets: Any = None,
    commands: Any = None,
    operator: Any = None,
    console: Any = None,
    sigma_targets: Any = "default",
    on_suggestion: Any = None,
) -> dict[str, Any]:
    """The operator guide (calibrate.guided) on the configured rig, under the rig lock; `console`: a rich Console
    for the display (default stderr). `sigma_targets` (calibrate.planning.SigmaTargets; the default ones unless
    given; None: no planner) are what the uncertainty planner suggests poses for, on the rig's nominal cameras."""
    from calibrate.coverage import CoverageTargets
    from calibrate.guided import DEFAULT_FOV_DEG, GuidedSettings, guided_capture
    from capture.daemon.lock import RigLock
    from rig.boards import CALIBRATION_BOARD, BoardSpec
    from rig.config import default_data_root, resolve_config
    from rig.errors import ConfigError
    from rigctl.backends import open_store_and_devices
    from rigctl.display import GuidedConsole

    config = resolve_config(rig_file)
    sim = config.rig.backend == "sim"
    if seed is not None:
        if not sim:
            raise ConfigError(f"--seed applies to the sim backend only ({config.source}: {config.rig.backend})")
        config = config.with_updates(sim={"seed": seed})
    if interval_s is not None and interval_s <= 0:
        raise ConfigError(f"--interval {interval_s:g}: give a positive number of seconds between framesets")
    spec = BoardSpec.load(board_file) if board_file else BoardSpec(**CALIBRATION_BOARD)
    scene = None
    if sim:
        from sim.board import make_board_scene

        scene = make_board_scene(spec)
    settings = GuidedSettings(
        interval_s=interval_s,
        fov_deg=fov_deg or (config.sim.horizontal_fov_deg if sim else DEFAULT_FOV_DEG),
        targets=targets or CoverageTargets(),
    )
    root = data or default_data_root()
    lock = RigLock(root, holder="rig calibrate capture --guided").acquire()  # before any device
    try:
        store, devices = open_store_and_devices(config, root, scene)
    except BaseException:
        lock.release()
        raise
    rig_info = config.rig_info()
    info: dict[str, Any] = {
        "rig": {key: rig_info[key] for key in ("name", "rows", "cols", "config")},
        "sync": rig_info["sync"],
    }
    try:
        if devices.ground_truth is not None:
            info["scene"] = devices.ground_truth.scene_info()
        planner = None
        if sigma_targets is not None:
            from calibrate.planning import SigmaTargets
            from rigctl.backends import guided_planner

            targets = SigmaTargets() if sigma_targets == "default" else sigma_targets
            planner = guided_planner(config, spec, settings.fov_deg, targets)
        display = GuidedConsole(console)
        return guided_capture(store, devices, spec, info, display, settings, commands, operator, planner, on_suggestion)
    finally:
        devices.close()
        store.close()
        lock.release()


def run_calibration_solve(
    capture_dirs: list[Path],
    board_file: Path | None,
    distortion: int,
    out: Path | None,
    data: Path | None,
    images: Path | None = None,
    caliscope: Path | None = None,
) -> dict[str, Any]:
    """Solve (calibrate.workflow.calibrate_into_store): the calibration directory written and recorded; its summary."""
    from calibrate.workflow import CalibrationInputs, calibrate_into_store
    from capture.store import CaptureStore
    from rig.config import default_data_root
    from rigctl.display import phase_progress

    inputs = CalibrationInputs(tuple(Path(d) for d in capture_dirs), images, caliscope, board_file)
    inputs.check()
    store = CaptureStore(data or default_data_root())
    try:
        return calibrate_into_store(inputs, store, distortion, out, phase_progress())
    finally:
        store.close()


CalibrationArgument = Annotated[
    str, typer.Argument(help="A calibration: its calibration.json, its directory or its id.", metavar="CALIB")
]


def _calibration_path(given: str, data: Path | None) -> Path:
    """A calibration.json path from a file, a directory or an id under DATA/calibrations."""
    from rig.config import default_data_root
    from rig.errors import ConfigError

    path = Path(given)
    if path.is_dir():
        path = path / "calibration.json"
    elif not path.exists():
        path = Path(data or default_data_root()) / "calibrations" / given / "calibration.json"
    if not path.is_file():
        raise ConfigError(f"{given!r}: no calibration.json there, nor a calibration of that id in the data root")
    return path


@app.command("export")
def calibrate_export(
    calibration: CalibrationArgument,
    format_name: Annotated[
        str,
        typer.Option(
            "--format",
            metavar="mrcal|opencv|caliscope",
            help="mrcal (.cameramodel), opencv (YAML) or caliscope (camera_array.toml).",
        ),
    ],
    out: Annotated[Path, typer.Option("--out", help="Output directory (files are never overwritten).", metavar="DIR")],
    data: DataOption = None,
    as_json: JsonOption = False,
) -> None:
    """Write a calibration in another tool's format: one mrcal .cameramodel or OpenCV YAML file per camera, or
    caliscope's camera_array.toml."""

    def body() -> None:
        from calibrate.exports import export_calibration

        result = export_calibration(_calibration_path(calibration, data), format_name, out)
        emit({"ok": True, **result}, as_json, f"{format_name}: {len(result['files'])} file(s) in {out}")

    run(as_json, body)


@app.command("diff")
def calibrate_diff(
    a: CalibrationArgument,
    b: CalibrationArgument,
    out: Annotated[
        Path | None, typer.Option("--out", help="A heatmap PNG of the difference per camera.", metavar="PNG")
    ] = None,
    mode: Annotated[
        str,
        typer.Option(
            "--mode",
            help="rotation: the lenses only, after the best rotation between the cameras (as mrcal); rig: through "
            "both poses in the shared rig frame.",
            metavar="rotation|rig",
        ),
    ] = "rotation",
    distance: Annotated[
        float | None,
        typer.Option("--distance", help="rig mode: range of the compared points, metres.", metavar="M"),
    ] = None,
    grid: Annotated[str, typer.Option("--grid", help="Pixels compared per image, NXxNY.", metavar="NXxNY")] = "60x40",
    data: DataOption = None,
    as_json: JsonOption = False,
) -> None:
    """How far two calibrations' projections differ over each camera's image (pixels), as mrcal-show-projection-diff
    does."""

    def body() -> None:
        from calibrate.diff import diff_calibrations
        from rig.errors import ConfigError

        try:
            nx, ny = (int(v) for v in grid.lower().split("x"))
        except ValueError:
            raise ConfigError(f"--grid {grid!r}: expected NXxNY, e.g. 60x40") from None
        result = diff_calibrations(
            _calibration_path(a, data), _calibration_path(b, data), out, mode, (nx, ny), distance
        )
        worst = result.get("worst") or {}
        text = (
            f"median {result['median_px']:.3f} px over {len(result['cameras'])} camera(s); worst "
            f"{worst.get('view')} {worst.get('max_px', float('nan')):.3f} px"
            + (f"; heatmap {result['heatmap']}" if result.get("heatmap") else "")
        )
        emit({"ok": True, **result}, as_json, text)

    run(as_json, body)


@app.command("list")
def calibrate_list(
    data: DataOption = None,
    limit: Annotated[
        int,
        typer.Option("--limit", metavar="N", help="At most this many, newest first (1..100000).", min=1, max=100_000),
    ] = 50,
    as_json: JsonOption = False,
) -> None:
    """The calibrations in the data root, newest first."""

    def body() -> None:
        from capture.store import CaptureStore
        from rig.config import default_data_root

        store = CaptureStore(data or default_data_root())
        try:
            rows = store.catalog.calibrations(limit)
        finally:
            store.close()
        if as_json:
            emit({"ok": True, "calibrations": rows}, True)
            return
        if not rows:
            typer.echo(f"no calibrations in {store.root}")
        for row in rows:
            rms = row.get("rms_px")
            typer.echo(
                f"{row['calib_id']}  {row['created']}  RMS {rms:.3f} px  {row['path']}"
                if rms is not None
                else f"{row['calib_id']}  {row['created']}  {row['path']}"
            )

    run(as_json, body)


def register(root: typer.Typer) -> None:
    from rigctl.commands.calibrate_board import register as register_board

    register_board(app)
    root.add_typer(app, name="calibrate")
