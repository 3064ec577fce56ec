"""The backends by name: the devices of a rig config (sim, v4l2, oak), its turntable, the store, and the daemon's
provider of opened rigs. The one runtime importer of `sim`."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from rig.config import RigConfig
from rig.errors import ConfigError
from rig.protocols import RigDevices

if TYPE_CHECKING:
    from rig.config import TurntableSection
    from rig.protocols import Turntable


def open_devices(config: RigConfig, scene: Any = None, subject: int | None = None) -> RigDevices:
    """The devices of `config`'s backend. `scene` (sim only): person, person-b, sphere, torus, chair, board, empty or
    a mesh path; None for an empty table (probing)."""
    backend = config.rig.backend
    if backend == "sim":
        from sim.rig import build_sim_rig

        return build_sim_rig(config, scene if scene is not None else "empty", subject)
    if scene is not None and scene != "person":  # a name or a sim Scene object
        raise ConfigError(f"--sim-scene applies to the sim backend only; {config.source} selects backend {backend!r}")
    if backend == "v4l2":
        from rig.drivers.probe import hardware_roots
        from rig.drivers.usb import video_nodes
        from rig.drivers.v4l2 import open_v4l2_cameras

        sysfs_root, dev_root = hardware_roots()
        cameras: dict = open_v4l2_cameras(config, video_nodes(sysfs_root, dev_root), sysfs_root)
        return _hardware_rig(config, cameras)
    if backend == "oak":
        from rig.drivers.oak import open_oak_cameras

        return _hardware_rig(config, open_oak_cameras(config))
    raise ConfigError(f"backend {backend!r} (rig.backend in {config.source}) has no driver; use sim, v4l2 or oak")


def _hardware_rig(config: RigConfig, cameras: dict) -> RigDevices:
    """Free-running cameras plus the turntable of [turntable] (None when disabled); with [trigger] enabled, the
    cameras of trigger.views wrapped on the trigger board (rig.drivers.triggered: armed while they are staged, each
    frame tagged with its pulse). Closing unstages the cameras and closes the board's and the table's ports."""
    turntable = None
    session = None
    try:
        if config.trigger.enabled:
            from rig.drivers.trigger import TriggerBoard
            from rig.drivers.triggered import wrap_triggered_cameras

            register_emulators_if_needed(config.trigger.port)
            board = TriggerBoard(config.trigger.port, baudrate=config.trigger.baudrate)
            try:
                cameras, session = wrap_triggered_cameras(cameras, board, config.trigger, config.cameras.fps)
            except BaseException:
                board.close()
                raise
        if config.turntable.enabled:
            turntable = open_turntable(config.turntable)
    except BaseException:
        for camera in cameras.values():
            camera.unstage()
        if session is not None:
            session.close()
        raise

    def close() -> None:
        for camera in cameras.values():
            camera.unstage()
        if session is not None:
            session.close()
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


EMULATOR_SCHEMES = ("grbl-emu", "trigger-emu")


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


class BackendRig:
    """The daemon's RigProvider for `config`'s backend: opens the devices of each job (the sim builds the subject's
    scene; a board for calibration jobs, the empty rig for background jobs)."""

    def __init__(self, config: RigConfig, data_root: Path | None = None):
        self.config = config
        self.data_root = data_root  # where calibration plans are cached (planned_board_scene)
        self.rig_info: dict[str, Any] = config.rig_info()

    def open(self, request: Any) -> Any:
        from capture.daemon.worker import OpenedRig

        config = self.config
        sim = config.rig.backend == "sim"
        seed = getattr(request, "seed", None)
        if seed is not None:
            if not sim:
                raise ConfigError(f"seed applies to the sim backend only ({config.source}: {config.rig.backend})")
            config = config.with_updates(sim={"seed": seed})
        info: dict[str, Any] = {}
        subject = getattr(request, "subject", None)
        if request.kind == "calibration":
            if not sim:
                raise ConfigError(
                    "calibration jobs drive the sim's board holder; for a hardware rig capture board images and use "
                    "rig calibrate solve --images"
                )
            from rig.boards import CALIBRATION_BOARD, BoardSpec

            spec = BoardSpec(**CALIBRATION_BOARD)
            scene = planned_board_scene(config, spec, request.poses, self.data_root, stop_when_met=False)
            devices = open_devices(config, scene)
            info["board"] = spec.to_json()
            scene_name = "board"
        else:
            scene_name = "empty" if request.kind == "background" else getattr(request, "scene", "person")
            if not sim and scene_name not in ("person", "empty"):
                raise ConfigError(f"scene {scene_name!r} applies to the sim backend only")
            devices = open_devices(config, scene_name if sim else None, subject)
        if devices.ground_truth is not None:
            info["scene"] = devices.ground_truth.scene_info()
        if sim:
            info["sim"] = {"seed": config.sim.seed, "scene": scene_name}
        return OpenedRig(devices, info)

    def open_guided(self, request: Any, control: Any) -> Any:
        """The devices and the guided loop (calibrate.guided.guided_plan) of a guided job request, around the
        daemon's GuidedControl `control` (its commands, display and live state): the default ChArUco board, the
        request's coverage and sigma targets, the uncertainty planner on the rig's nominal cameras. Sim backend:
        the board scene, and a simulated operator who holds the board where the planner last suggested (as placed
        before the first frameset)."""
        from calibrate.coverage import CoverageTargets
        from calibrate.guided import DEFAULT_FOV_DEG, GuidedSettings, guided_plan
        from calibrate.planning import SigmaTargets
        from capture.daemon.worker import OpenedRig
        from rig.boards import CALIBRATION_BOARD, BoardSpec

        config = self.config
        sim = config.rig.backend == "sim"
        if request.seed is not None:
            if not sim:
                raise ConfigError(f"seed applies to the sim backend only ({config.source}: {config.rig.backend})")
            config = config.with_updates(sim={"seed": request.seed})
        spec = BoardSpec(**CALIBRATION_BOARD)
        fov_deg = request.fov_deg or (config.sim.horizontal_fov_deg if sim else DEFAULT_FOV_DEG)
        coverage = request.coverage.model_dump(exclude_none=True) if request.coverage else {}
        sigma = request.sigma.model_dump(exclude_none=True) if request.sigma else {}
        if "focal_pct" in sigma:
            sigma["focal_rel"] = sigma.pop("focal_pct") / 100.0
        settings = GuidedSettings(
            fov_deg=fov_deg,
            targets=CoverageTargets(**coverage),
            max_framesets=request.max_framesets,
            controls="Take takes a frameset, Stop finishes (the capture complete), Cancel abandons it",
        )
        planner = guided_planner(config, spec, fov_deg, SigmaTargets(**sigma))
        scene = None
        suggestions: list[Any] = []
        operator = None
        if sim:
            from sim.board import make_board_scene

            scene = make_board_scene(spec)
            operator = _sim_operator_following(config, spec, suggestions)
        devices = open_devices(config, scene)
        try:
            guided = guided_plan(
                devices,
                spec,
                control,
                settings,
                control,
                operator,
                planner,
                on_suggestion=suggestions.append,
                on_state=control.update,
            )
        except BaseException:
            devices.close()
            raise
        info: dict[str, Any] = {"board": spec.to_json()}
        if devices.ground_truth is not None:
            info["scene"] = devices.ground_truth.scene_info()
        if sim:
            info["sim"] = {"seed": config.sim.seed, "scene": "board", "operator": "follows the planner"}
        return OpenedRig(devices, info, plan=guided.plan, on_event=guided.on_event, summary=guided.summary)


def _sim_operator_following(config: RigConfig, spec: Any, suggestions: list[Any]) -> Any:
    """The sim's operator of a guided job: before each frameset, the board holder holds the board where the
    planner last suggested (the suggestion's T_rig_board on the table at 0 deg), or as placed before the first."""
    from sim.board import T_table_board_default

    T_rig_table0 = nominal_array(config).T_rig_table(0.0)
    T_board_table = T_table_board_default(spec).inverse()

    def operator(devices: RigDevices, attempt: int) -> None:
        holder = devices.extras["board"]
        if not suggestions:
            holder.set(0).wait(5)
            return
        holder.poses.append(T_rig_table0.inverse() @ suggestions[-1].T_rig_board @ T_board_table)
        holder.set(len(holder.poses) - 1).wait(5)

    return operator


def processors(config: RigConfig, scheduler: str | None = None, workers: int | None = None) -> dict[str, Any]:
    """The daemon's processing jobs by kind, each `fn(task, progress, cancelled) -> dict` (capture.daemon.worker's
    Processor) calling the library functions the CLI calls: `rig calibrate solve`, `rig model build`, `rig match`,
    `rig morph` (and `rig lumigraph render` for its video), `rig lumigraph build`. `scheduler` (a dask address) or
    `workers` (local processes) run the per-view work of the model build and the morph. The libraries are imported
    when a job runs (the daemon starts without OpenCV's pipeline, SciPy or pycolmap loaded)."""
    del config  # the processing reads the captures' own manifests and calibrations, not the rig config

    def solve(task: Any, progress: Any, cancelled: Any) -> dict[str, Any]:
        from calibrate.workflow import CalibrationInputs, calibrate_into_store
        from capture.store import CaptureStore

        store = CaptureStore(task.data_root)
        try:
            result = calibrate_into_store(
                CalibrationInputs(tuple(task.inputs["captures"])), store, task.request.distortion, None, progress
            )
        finally:
            store.close()
        return {**result, "report": Path(result["report"]).name}  # the page links it inside the calibration

    def model(task: Any, progress: Any, cancelled: Any) -> dict[str, Any]:
        from capture.store import CaptureStore
        from pipeline.model import BuildSettings
        from pipeline.model_store import StoreBuild, build_model_from_store, parse_size
        from rig.values import parse_subjects

        request = task.request
        settings = BuildSettings(
            size=parse_size(request.size), method=request.flow, mask_source=request.masks, pca_variance=request.pca
        )
        build = StoreBuild(tuple(parse_subjects(request.subjects)), settings, None, None, None, workers, scheduler)
        store = CaptureStore(task.data_root)
        try:
            return build_model_from_store(store, build, progress)
        finally:
            store.close()

    def match(task: Any, progress: Any, cancelled: Any) -> dict[str, Any]:
        from pipeline.match_output import MatchSettings, write_match

        request = task.request
        progress("matching", 0, 1)
        result = write_match(
            task.inputs["image"],
            task.inputs["model"],
            task.out,
            None,
            MatchSettings(request.view, request.solver, request.synthesis),
        )
        progress("matching", 1, 1)
        return result

    def morph(task: Any, progress: Any, cancelled: Any) -> dict[str, Any]:
        from pipeline.lumigraph_jobs import LumigraphSource, morph_paths
        from pipeline.lumigraph_render import LumigraphRenderSettings, render_lumigraph
        from pipeline.morph import MorphSettings

        request = task.request
        settings = MorphSettings(
            stages=request.stages,
            poisson_depth=request.poisson_depth,
            max_pairs=request.max_pairs,
            geometry=request.geometry,
            volume_cells=request.volume_cells,
            scheduler=scheduler,
            workers=workers,
        )
        opening = LumigraphSource(None, request.proxy, request.scale)
        source, target = task.inputs["source"], task.inputs["target"]
        result = morph_paths(source, target, "auto", task.out, settings, opening, progress)
        if request.video and not cancelled():
            video_settings = LumigraphRenderSettings(frames=request.frames, fps=request.fps)
            video = render_lumigraph(task.out, task.out / "morph.mp4", video_settings, progress)
            result["video"] = {**video, "path": "morph.mp4"}
        return result

    def lumigraph(task: Any, progress: Any, cancelled: Any) -> dict[str, Any]:
        from pipeline.lumigraph_jobs import build_lumigraph

        request = task.request
        return build_lumigraph(task.inputs["capture"], task.out, None, request.proxy, request.scale, progress)

    return {"solve": solve, "model": model, "match": match, "morph": morph, "lumigraph": lumigraph}


def open_table(config: RigConfig, section: TurntableSection) -> tuple[Any, Any]:
    """(turntable, close) for `rig turntable`: the sim's table for `sim://` (on an empty sim rig), else the GRBL
    controller on `section.port`."""
    if section.port.strip().lower().startswith("sim://"):
        from sim.rig import build_sim_rig

        devices = build_sim_rig(config.with_updates(turntable={"enabled": True}), "empty")
        return devices.turntable, devices.close
    table = open_turntable(section)
    return table, table.close  # type: ignore[union-attr]


def nominal_array(config: RigConfig, fov_deg: float | None = None) -> Any:
    """The rig's design (a sim.array.SimArray): the array's layout of `config` (rows, columns, spacing, distance,
    aim) with every manufacturing jitter zero, and a horizontal field of view of `fov_deg` if given."""
    from sim.array import build_array

    jitters = ("focal_jitter", "principal_point_jitter_px", "distortion_jitter", "position_jitter_m")
    updates: dict[str, Any] = {**{k: 0.0 for k in jitters}, "rotation_jitter_deg": 0.0}
    if fov_deg is not None:
        updates["horizontal_fov_deg"] = fov_deg
    return build_array(config.with_updates(sim=updates))


def nominal_cameras(config: RigConfig, fov_deg: float | None = None) -> tuple[list[str], list[Any]]:
    """The views and CameraModels of `nominal_array`."""
    array = nominal_array(config, fov_deg)
    return [str(v) for v in array.cameras], [truth.camera for truth in array.cameras.values()]


def guided_planner(config: RigConfig, spec: Any, fov_deg: float, targets: Any) -> Any:
    """The uncertainty planner a guided capture follows (calibrate.planning.LivePlan): the rig's nominal cameras at
    `fov_deg`, the board's corners and what the detector needs of them, `targets` (SigmaTargets), the sim's seed."""
    from calibrate.planning import LivePlan, detector_visibility

    views, cameras = nominal_cameras(config, fov_deg)
    return LivePlan(
        cameras, views, spec.chessboard_corners(), targets, seed=config.sim.seed, **detector_visibility(spec)
    )


def planned_board_scene(
    config: RigConfig,
    spec: Any,
    poses: int,
    data_root: Path | None = None,
    progress: Any = None,
    stop_when_met: bool = True,
) -> Any:
    """The sim's board scene with its holder's poses planned by uncertainty (`calibrate.planning` on the rig's
    nominal design: the config with every manufacturing jitter zero): pose 0 the board as placed (facing the
    array, for the colour correction), then up to `poses - 1` planned poses, fewer when every camera meets the σ
    targets first. The plan is kept in DATA/cache/calibration-plans/ by a hash of what it depends on, so a second
    capture of the same rig starts at once. `progress(phase, done, total)` is called while planning.
    `stop_when_met=False` plans all `poses` (a daemon job's plan has its count fixed when it is accepted)."""
    import dataclasses
    import hashlib
    import json

    from calibrate.detect import MIN_MARKER_SIDE_PX
    from calibrate.planning import InformationModel, SigmaTargets, detector_visibility, plan_poses
    from rig.atomic import write_atomic
    from rig.geometry.transforms import Transform
    from sim.board import T_table_board_default, make_board_scene

    scene = make_board_scene(spec)
    targets = SigmaTargets()
    key = {
        "version": 6,  # 3: the detector's visibility; 4: markers too small to read; 5, 6: the saddle fit's noise
        "rig": config.rig_info(),
        "corner_noise_px": PLAN_CORNER_NOISE_PX,
        "visibility": {
            k: v for k, v in detector_visibility(spec).items() if k in ("edge_px", "lone_px", "min_marker_px")
        },
        "sim": config.sim.model_dump(exclude={"seed"}),
        "board": spec.to_json(),
        "poses": poses,
        "targets": targets.to_json(),
        "seed": config.sim.seed,
        "stop_when_met": stop_when_met,
    }
    digest = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:16]
    cache = Path(data_root) / "cache" / "calibration-plans" / f"{digest}.json" if data_root is not None else None
    plan = None
    if cache is not None and cache.is_file():
        try:
            plan = json.loads(cache.read_text())
            if not isinstance(plan, dict) or not plan.get("poses"):
                plan = None
        except (OSError, ValueError):
            plan = None  # unreadable: planned again and rewritten
    if plan is None:
        array = nominal_array(config)
        views = [str(v) for v in array.cameras]
        cameras = [truth.camera for truth in array.cameras.values()]
        T_rig_table0, T_table_board = array.T_rig_table(0.0), T_table_board_default(spec)
        board = spec.chessboard_corners()
        model = InformationModel(cameras, views, 0, board, sigma_px=PLAN_CORNER_NOISE_PX, **detector_visibility(spec))
        model.add(model.frame_information(T_rig_table0 @ T_table_board))

        def on_step(step: Any) -> None:
            if progress is not None:
                progress("planning the board poses", len(steps_done) + 2, poses)
            steps_done.append(step)

        steps_done: list[Any] = []
        steps = plan_poses(
            model, targets, max_poses=poses - 1, seed=config.sim.seed, on_step=on_step, stop_when_met=stop_when_met
        )
        if poses > 1 and not steps:
            w, h = cameras[0].image_size
            raise ConfigError(
                f"no reachable board pose shows {spec.describe()} to any camera of {config.source} with markers "
                f"it can read (at {w}x{h} a marker needs {MIN_MARKER_SIDE_PX:g} px a side): use a larger board or "
                "a higher resolution"
            )
        if progress is not None:
            progress("planning the board poses", poses, poses)
        sigmas = model.sigmas()
        worst = {
            kind: max(s.to_json()[kind] for s in sigmas) for kind in sigmas[0].to_json() if kind != "projection_px"
        }
        inverse_table, inverse_board = T_rig_table0.inverse(), T_table_board.inverse()
        plan = {
            "key": key,
            "corner_noise_px": PLAN_CORNER_NOISE_PX,
            "visibility": {
                k: v for k, v in detector_visibility(spec).items() if k in ("edge_px", "lone_px", "min_marker_px")
            },
            "predicted_worst_sigma": worst,
            "targets_met": bool(steps) and steps[-1].worst_ratio <= 1.0,
            "poses": [Transform.identity().as_matrix().tolist()]
            + [(inverse_table @ s.candidate.T_rig_board @ inverse_board).as_matrix().tolist() for s in steps],
        }
        if cache is not None:
            cache.parent.mkdir(parents=True, exist_ok=True)
            write_atomic(cache, json.dumps(plan).encode(), durable=False)
    metadata = {
        **scene.metadata,
        "holder_poses": plan["poses"],
        "pose_plan": {k: plan[k] for k in ("corner_noise_px", "predicted_worst_sigma", "targets_met")},
    }
    return dataclasses.replace(scene, metadata=metadata)


# The corner noise the sim's plan assumes, per coordinate, with the saddle fit (`calibrate.saddle`): the default
# 48-camera 640x480 sim capture planned at 0.021 px (what 20 planned poses and the table sweep solved to: 0.0296 px
# RMS, 2D) solved to 0.0323 px RMS over its 93 framesets (140,748 corners), 0.0228 px a coordinate: its planned
# poses put more corners near the image's edges and at steep tilts. OpenCV's corners gave 0.077-0.082 px RMS, 0.055
# a coordinate (docs/calibration.md).
PLAN_CORNER_NOISE_PX = 0.023
