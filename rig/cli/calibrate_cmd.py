"""`rig calibrate capture` and `rig calibrate solve`."""

from __future__ import annotations

import contextlib
import json
import secrets
from pathlib import Path
from typing import Any

import numpy as np

from rig.config import default_data_root, resolve_config
from rig.errors import CameraErrors, CaptureAborted, ConfigError, DeviceError, DeviceTimeout, RigError

CALIBRATION_BOARD = {"squares_x": 9, "squares_y": 6, "square_m": 0.035, "marker_m": 0.026}


def run_calibration_capture(
    data: Path | None,
    rig_file: Path | None,
    poses: int,
    board_file: Path | None,
    seed: int | None,
    sweep: str | None = None,
    guided: bool = False,
    interval_s: float | None = None,
    fov_deg: float | None = None,
) -> dict[str, Any]:
    """Sim: the board holder moves a ChArUco board through `poses` poses that every camera sees. Hardware (or
    `guided`): the operator guide, `run_guided_calibration_capture`."""
    from capture.plans import board_pose_plan
    from rig.boards import BoardSpec
    from rig.cli.backends import open_store_and_devices
    from rig.cli.capture_cmd import run_plan

    config = resolve_config(rig_file)
    if guided or config.rig.backend != "sim":
        if sweep:
            raise ConfigError("--sweep drives the sim's board holder and turntable; the guided capture takes no sweep")
        return run_guided_calibration_capture(data, rig_file, board_file, seed, interval_s, fov_deg)
    if interval_s is not None or fov_deg is not None:
        raise ConfigError("--interval and --fov apply to the guided capture (--guided, or any hardware backend)")
    if seed is not None:
        config = config.with_updates(sim={"seed": seed})
    spec = BoardSpec.load(board_file) if board_file else BoardSpec(**CALIBRATION_BOARD)
    from capture.plans import parse_sweep
    from sim.board import make_board_scene  # the composition root may pick the sim's scene

    plan = board_pose_plan(poses, parse_sweep(sweep) if sweep else None)
    store, devices = open_store_and_devices(config, data or default_data_root(), make_board_scene(spec))
    info = {"scene": devices.ground_truth.scene_info(), "board": spec.to_json()}
    summary = run_plan(config, store, devices, plan, None, info)
    return {"ok": True, **{k: v for k, v in summary.items() if k not in ("subject", "complete")}}


def run_calibration_solve(
    capture_dirs: list[Path],
    board_file: Path | None,
    distortion: int,
    out: Path | None,
    data: Path | None,
    images: Path | None = None,
    caliscope: Path | None = None,
) -> dict[str, Any]:
    """Detect, solve, write calibration.json (and compare with the sim's truth when the captures have it). With
    `images`, the frames come from a folder DIR/<camera-name>/<frame>.png|jpg instead of captures; with `caliscope`,
    from a caliscope project's extrinsic videos, solved with the moving-board model (free-running cameras)."""
    from calibrate.solver import calibrate_rig
    from capture.store import CaptureStore, now_iso

    spec, observations, counts, turntable, frame_times_s = _observations(capture_dirs, board_file, images, caliscope)
    result = calibrate_rig(
        observations, distortion=distortion, turntable_deg=turntable or None, frame_times_s=frame_times_s
    )
    created = now_iso()
    calibration_id = f"{created[:19].replace('-', '').replace(':', '')}-{secrets.token_hex(3)}"
    store = CaptureStore(data or default_data_root())
    directory = Path(out) if out else store.root / "calibrations" / calibration_id
    directory.mkdir(parents=True, exist_ok=False)
    document = {
        **result.to_json(),
        "calibration_id": calibration_id,
        "created": created,
        "captures": [str(d) for d in capture_dirs],
        **({"images": str(images)} if images is not None else {}),
        **({"caliscope": str(caliscope)} if caliscope is not None else {}),
        "board": spec.to_json(),
        **counts,
    }
    color, color_problem, truth = None, "no capture to take colours from (--images or --caliscope)", None
    if capture_dirs:
        color, color_problem = _color_correction(Path(capture_dirs[0]), spec, result.reference)
    if color is not None:
        document["color"] = color
        if color_problem:
            document["warnings"] = [
                *document["warnings"],
                f"no colour correction for {', '.join(color['uncorrected'])}: {color_problem}",
            ]
    else:
        document["warnings"] = [*document["warnings"], f"no colour correction: {color_problem}"]
    if capture_dirs:
        truth = _compare_with_truth(Path(capture_dirs[0]), result, color)
    if truth is not None:
        document["vs_ground_truth"] = truth
    (directory / "calibration.json").write_text(json.dumps(document, indent=1) + "\n")
    from calibrate.report import write_report

    report = str(write_report(result, directory))
    with store.catalog.transaction() as db:
        db.execute(
            "INSERT INTO calibrations (calib_id, path, created, rms_px, info) VALUES (?, ?, ?, ?, ?)",
            (calibration_id, str(directory), created, result.rms_px, json.dumps({"cameras": len(result.cameras)})),
        )
    store.close()
    return {
        "ok": True,
        "calibration_dir": str(directory),
        "calibration_id": calibration_id,
        "rms_px": round(result.rms_px, 4),
        "cameras": len(result.cameras),
        "observations": result.observations.count,
        "outliers": int((~result.inlier).sum()),
        "warnings": document["warnings"],
        "report": report,
        **counts,
        **({"vs_ground_truth": truth} if truth else {}),
    }


def _observations(
    capture_dirs: list[Path], board_file: Path | None, images: Path | None, caliscope: Path | None
) -> tuple[Any, Any, dict[str, Any], dict[str, float], dict[str, float] | None]:
    """(board spec, observations, counts, turntable angles per frame, frame times or None) from calibration captures,
    an image folder (--images) or a caliscope project (--caliscope: frame times for the moving-board model)."""
    from calibrate.from_captures import board_spec_of, observations_from_captures
    from rig.boards import BoardSpec

    given = sum([bool(capture_dirs), images is not None, caliscope is not None])
    if given > 1:
        raise ConfigError("give calibration capture directories, --images DIR or --caliscope PROJECT: one of them")
    if given == 0:
        raise ConfigError("name at least one calibration capture directory (or --images DIR --board FILE)")
    if caliscope is not None:
        from calibrate.caliscope import caliscope_board, caliscope_recording

        spec = BoardSpec.load(board_file) if board_file is not None else caliscope_board(Path(caliscope))
        recording = caliscope_recording(Path(caliscope), spec)
        counts = {"images": recording.images, "images_with_board": recording.images_with_board}
        return spec, recording.observations, counts, {}, recording.frame_times_s
    if board_file is not None:
        spec = BoardSpec.load(board_file)
    elif images is not None:
        raise ConfigError("--images needs the board's spec: --board FILE (JSON or TOML, see docs/calibration.md)")
    else:
        spec = board_spec_of(capture_dirs[0])
        if spec is None:
            raise ConfigError(f"{capture_dirs[0]} does not say which board it shows; give its spec with --board FILE")
    if images is not None:
        from calibrate.from_images import observations_from_image_folder

        observations, counts = observations_from_image_folder(Path(images), spec)
        return spec, observations, {k: v for k, v in counts.items() if k != "cameras"}, {}, None
    observations, counts = observations_from_captures([Path(d) for d in capture_dirs], spec)
    turntable = counts.pop("turntable_deg")
    return spec, observations, counts, turntable, None


def _color_correction(capture_dir: Path, spec: Any, reference: str) -> tuple[dict | None, str | None]:
    """Gain/offset per camera onto the reference camera from the board's squares in the first frameset (where the
    board faces the whole array); (None, why) when that is not possible (board not seen by all, clipped whites)."""
    import cv2

    from calibrate.color import ColorCalibrationError, color_json, fit_gain_offset, square_samples
    from calibrate.detect import detect_board
    from capture.store import read_manifest

    frameset = read_manifest(capture_dir)["framesets"][0]
    samples = {}
    problems = []
    for view, entry in frameset["views"].items():
        image = cv2.imread(str(capture_dir / entry["path"]), cv2.IMREAD_COLOR)
        try:
            samples[view] = square_samples(image, detect_board(image, spec), spec, view)
        except ColorCalibrationError as exc:
            problems.append(str(exc))
    if reference not in samples:
        return None, "; ".join(problems) or f"the reference camera {reference} has no colour samples"
    # camera by camera, so one camera whose whites clip (or that missed the board) leaves the others corrected
    corrections = {}
    for view in samples:
        try:
            corrections.update(fit_gain_offset({view: samples[view], reference: samples[reference]}, reference))
        except ColorCalibrationError as exc:
            problems.append(str(exc))
    document = color_json({v: corrections[v] for v in samples if v in corrections}, reference)
    if problems:
        document["uncorrected"] = sorted(set(frameset["views"]) - set(document["cameras"]))
        return document, "; ".join(problems)
    return document, None


def _compare_with_truth(capture_dir: Path, result: Any, color_document: dict | None = None) -> dict[str, float] | None:
    """Errors against a sim capture's true cameras, in the estimated rig frame (the reference camera's)."""
    path = capture_dir / "ground_truth" / "cameras.json"
    if not path.is_file():
        return None
    from rig.geometry.camera import CameraModel
    from rig.geometry.transforms import angle_between_rotations_rad

    document = json.loads(path.read_text())
    truth = {v: CameraModel.from_json(e) for v, e in document["cameras"].items()}
    reference = truth[result.reference]
    focal, principal, rotation, translation, sigmas = [], [], [], [], []
    for view, camera in result.cameras.items():
        true = truth[view]
        std_intrinsic, std_pose = result.intrinsic_std[view], result.extrinsic_std[view]
        focal.append(abs(camera.K[0, 0] / true.K[0, 0] - 1))
        pp_error = np.abs(camera.K[:2, 2] - true.K[:2, 2])
        principal.append(float(pp_error.max()))
        T = true.T_cam_rig @ reference.T_cam_rig.inverse()
        angle = angle_between_rotations_rad(camera.T_cam_rig.R, T.R)
        rotation.append(np.degrees(angle))
        translation.append(float(np.linalg.norm(camera.T_cam_rig.t - T.t)))
        # The same errors in units of the solver's own standard deviations (is its uncertainty honest?).
        sigmas.append(abs(camera.K[0, 0] - true.K[0, 0]) / std_intrinsic[0])
        sigmas += list(pp_error / std_intrinsic[2:4])
        if view != result.reference:
            sigmas += [angle / np.linalg.norm(std_pose[:3]), translation[-1] / np.linalg.norm(std_pose[3:])]
    return {
        "max_focal_error_percent": 100 * max(focal),
        "max_principal_point_error_px": max(principal),
        "max_rotation_error_deg": max(rotation),
        "max_translation_error_mm": 1000 * max(translation),
        "worst_error_in_sigmas": float(max(sigmas)),
        **_turntable_errors(result, reference, document.get("turntable")),
        **_color_errors(color_document, document.get("color")),
    }


def _color_errors(estimated: dict | None, true_color: dict | None) -> dict[str, float]:
    """The largest error of the estimated camera-to-reference gain (relative) and offset (grey levels)."""
    if not estimated or not true_color:
        return {}
    reference = true_color[estimated["reference"]]
    g_r, o_r = np.array(reference["gain_bgr"]), np.array(reference["offset_bgr"])
    gain_errors, offset_errors = [], []
    for view, fitted in estimated["cameras"].items():
        g_c, o_c = np.array(true_color[view]["gain_bgr"]), np.array(true_color[view]["offset_bgr"])
        gain, offset = g_r / g_c, o_r - g_r / g_c * o_c
        gain_errors.append(np.abs(np.array(fitted["gain_bgr"]) / gain - 1).max())
        offset_errors.append(255 * np.abs(np.array(fitted["offset_bgr"]) - offset).max())
    return {
        "color_gain_error_percent": 100 * float(max(gain_errors)),
        "color_offset_error_grey_levels": float(max(offset_errors)),
    }


def _turntable_errors(result: Any, reference: Any, true_turntable: dict | None) -> dict[str, float]:
    """Axis direction and position errors, both in the estimated rig frame (the reference camera's)."""
    if not result.turntable or not true_turntable:
        return {}
    axis_true = reference.T_cam_rig.R @ np.array(true_turntable["axis_rig"])
    point_true = reference.T_cam_rig.apply(np.array(true_turntable["point_rig"]))
    axis = np.array(result.turntable["axis_rig"])
    offset = np.array(result.turntable["point_rig"]) - point_true
    offset -= (offset @ axis_true) * axis_true
    return {
        "turntable_axis_error_deg": float(np.degrees(np.arccos(np.clip(axis @ axis_true, -1.0, 1.0)))),
        "turntable_axis_offset_mm": float(1000 * np.linalg.norm(offset)),
    }


# --- the guided capture (hardware; the sim with --guided) ----------------------------------------------------------
GUIDED_DEFAULT_FOV_DEG = 60.0  # nominal lens for the live tilt estimate when the rig config does not say (hardware)
GUIDED_MAX_FRAMESETS = 400
_EOF = object()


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
    max_framesets: int = GUIDED_MAX_FRAMESETS,
) -> dict[str, Any]:
    """The operator guide: take a frameset on Enter (or every `interval_s` seconds), detect the board in every
    camera, keep the framesets that show it, show each camera's coverage, and stop when every camera meets `targets`
    (calibrate.coverage.CoverageTargets) or the operator types q (the capture is then complete, with the targets not
    met named in its manifest). Ctrl-C, the end of the input or an error leave it incomplete.

    commands: a text stream of operator lines (default stdin); operator(devices, attempt): called before each
    frameset (tests: a scripted operator moving the sim board holder); console: a rich Console (default stderr).
    """
    import math

    from calibrate.coverage import Coverage, CoverageTargets
    from capture.daemon.lock import RigLock
    from rig.boards import BoardSpec
    from rig.cli.backends import open_store_and_devices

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
        from sim.board import make_board_scene  # the composition root may pick the sim's scene

        scene = make_board_scene(spec)
    fov = fov_deg or (config.sim.horizontal_fov_deg if sim else GUIDED_DEFAULT_FOV_DEG)
    root = data or default_data_root()
    lock = RigLock(root, holder="rig calibrate capture --guided").acquire()  # before any device
    try:
        store, devices = open_store_and_devices(config, root, scene)
    except BaseException:
        lock.release()
        raise
    console = console or _stderr_console()
    targets = targets or CoverageTargets()
    settings = {str(v): c.read_configuration() for v, c in devices.cameras.items()}
    sizes = {v: (int(s.get("width", 640)), int(s.get("height", 480))) for v, s in settings.items()}
    focal = {v: size[0] / 2 / math.tan(math.radians(fov) / 2) for v, size in sizes.items()}
    coverage = Coverage(list(settings), sizes, spec.chessboard_corners(), focal, targets)
    info: dict[str, Any] = {
        "rig": {"name": config.rig.name, "rows": config.rig.rows, "cols": config.rig.cols, "config": config.source},
        "plan": {"kind": "calibration", "description": "guided board capture", "guided": True},
        "camera_settings": settings,
        "sync": "simulated synchronous trigger" if sim else "software trigger",
        "board": spec.to_json(),
    }
    if devices.ground_truth is not None:
        info["scene"] = devices.ground_truth.scene_info()
    writer = store.begin(None, "calibration", devices.backend, info)
    holder = devices.extras.get("board")
    board_settings: list[dict[str, float]] = []
    staged: list[Any] = []
    ended = "operator"
    inbox = _command_inbox(commands)
    view = _CoverageView(console)
    console.print(
        f"guided calibration capture into {writer.directory}: hold the {spec.squares_x}x{spec.squares_y} board in "
        "front of the cameras; "
        + (f"a frameset every {interval_s:g} s" if interval_s else "Enter takes a frameset")
        + ", q then Enter finishes, Ctrl-C abandons"
    )
    try:
        for camera in devices.cameras.values():
            camera.stage()
            staged.append(camera)
        attempt = 0
        while coverage.framesets < max_framesets:
            command = _next_command(inbox, interval_s)
            if command is _EOF:
                raise CaptureAborted("the operator's input ended before the capture was finished")
            if command.strip().lower() in ("q", "quit", "done"):
                break
            if operator is not None:
                operator(devices, attempt)
            attempt += 1
            try:
                frames = _acquire_all(devices)
            except (CameraErrors, DeviceTimeout) as exc:
                console.print(f"[red]frameset not taken: {exc}[/red]")
                continue
            detections = _detect_all(frames, spec)
            index = coverage.framesets
            seen = coverage.add_frameset(detections)
            if not seen:
                console.print("no camera saw the board: frameset not kept")
                continue
            for frame in frames.values():
                writer.add_frame(index, None, frame)
            stamps = [f.timestamp_ns for f in frames.values()]
            writer.set_frameset_info(index, None, spread_ns=int(max(stamps) - min(stamps)), board_views=len(seen))
            if holder is not None:
                board_settings.append({"board": float(holder.locate())})
            writer.manifest["guided"] = coverage.to_json()
            writer.write_manifest()
            view.show(coverage_table(coverage, index, len(seen)))
            if coverage.complete:
                ended = "targets met"
                break
        else:
            ended = f"{max_framesets} framesets (the most a guided capture takes)"
        if coverage.framesets == 0:
            raise CaptureAborted("no frameset showed the board")
        if devices.ground_truth is not None:
            from capture.ground_truth import write_ground_truth

            write_ground_truth(writer, devices.ground_truth, [None] * coverage.framesets, board_settings or None)
        writer.manifest["plan"]["framesets"] = coverage.framesets
        writer.manifest["guided"] = {**coverage.to_json(), "ended": ended}
        manifest = writer.finish()
    except KeyboardInterrupt:
        writer.fail("aborted", "interrupted (Ctrl-C)")
        raise CaptureAborted(
            f"capture interrupted; the partial capture is kept at {writer.directory} (complete: false)"
        ) from None
    except CaptureAborted as exc:
        writer.fail("aborted", str(exc))
        raise CaptureAborted(f"{exc}; the partial capture is kept at {writer.directory} (complete: false)") from None
    except BaseException as exc:
        writer.fail("failed", f"{type(exc).__name__}: {exc}")
        if isinstance(exc, RigError):
            exc.capture_dir = writer.directory  # type: ignore[attr-defined]
        raise
    finally:
        view.close()
        for camera in staged:
            with contextlib.suppress(Exception):  # releasing must not hide the capture's own error
                camera.unstage()
        devices.close()
        store.close()
        lock.release()
    pending = coverage.needs()
    if pending:
        console.print(f"[yellow]finished with {len(pending)} camera(s) short of the targets[/yellow]")
    return {
        "ok": True,
        "capture_dir": str(writer.directory),
        "capture_id": manifest["capture_id"],
        "framesets": coverage.framesets,
        "complete": manifest["complete"],
        "kind": manifest["kind"],
        "guided": True,
        "ended": ended,
        "targets_met": coverage.complete,
        "cameras_short": {view: hints for view, hints in pending.items()},
    }


class _CoverageView:
    """The coverage display: redrawn in place (rich Live) on a terminal, printed after each frameset otherwise."""

    def __init__(self, console: Any):
        self.console = console
        self.live: Any = None

    def show(self, renderable: Any) -> None:
        if not self.console.is_terminal:
            self.console.print(renderable)
            return
        if self.live is None:
            from rich.live import Live

            self.live = Live(renderable, console=self.console, auto_refresh=False)
            self.live.start()
        self.live.update(renderable, refresh=True)

    def close(self) -> None:
        if self.live is not None:
            self.live.stop()


def _stderr_console() -> Any:
    from rich.console import Console

    return Console(stderr=True)


def _command_inbox(commands: Any) -> Any:
    """A queue that a daemon thread fills with the operator's lines (then _EOF)."""
    import queue
    import sys
    import threading

    stream = commands if commands is not None else sys.stdin
    inbox: queue.Queue = queue.Queue()

    def read() -> None:
        for line in stream:
            inbox.put(line)
        inbox.put(_EOF)

    threading.Thread(target=read, name="guided-input", daemon=True).start()
    return inbox


def _next_command(inbox: Any, interval_s: float | None) -> Any:
    """The operator's next line; with an interval, "" (take a frameset) when none comes within it."""
    import queue

    if interval_s is None:
        return inbox.get()
    try:
        return inbox.get(timeout=interval_s)
    except queue.Empty:
        return ""


def _acquire_all(devices: Any, retries: int = 1) -> dict[str, Any]:
    """Trigger every camera at once and wait for the frames (by view name); a camera that fails is triggered again
    up to `retries` times, then CameraErrors names every camera that failed."""
    frames, failures = {}, {}
    statuses = {view: camera.trigger() for view, camera in devices.cameras.items()}
    for view, camera in devices.cameras.items():
        timeout = float(camera.read_configuration().get("read_timeout_s", 5.0))
        status = statuses[view]
        for attempt in range(retries + 1):
            try:
                frames[str(view)] = status.wait(timeout)
                break
            except (DeviceError, DeviceTimeout) as exc:
                if attempt == retries:
                    failures[str(view)] = exc
                else:
                    status = camera.trigger()
    if failures:
        raise CameraErrors("guided frameset", failures)
    return frames


def _detect_all(frames: dict[str, Any], spec: Any) -> dict[str, Any]:
    """The board in every frame (decoding frames that arrived encoded), on two threads."""
    from concurrent.futures import ThreadPoolExecutor

    import cv2

    from calibrate.detect import detect_board

    def detect(frame: Any) -> Any:
        image = frame.image
        if image is None:
            image = cv2.imdecode(np.frombuffer(frame.encoded, np.uint8), cv2.IMREAD_GRAYSCALE)
        return detect_board(image, spec)

    with ThreadPoolExecutor(max_workers=2) as pool:
        return dict(zip(frames, pool.map(detect, frames.values()), strict=True))


def coverage_table(coverage: Any, index: int, seen: int) -> Any:
    """A rich renderable of the coverage after frameset `index`: the cameras in their grid, each with its views, its
    4x3 map of the image (calibrate.coverage.Coverage.cell_map) and largest tilt; then the tilts seen and what the
    cameras that are not done still need."""
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    from rig.types import CameraId

    pending = coverage.needs()
    positions = {view: CameraId.parse(view) for view in coverage.cameras}
    grid = Table(show_header=False, show_lines=True, padding=(0, 1))
    for _ in range(max(p.col for p in positions.values()) + 1):
        grid.add_column(no_wrap=True)
    cells: dict[tuple[int, int], Text] = {}
    styles = {"█": "green", "▒": "yellow", "·": "red"}
    for view, camera in coverage.cameras.items():
        text = Text(f"{view} {camera.views}v\n", style="bold" if view in pending else "bold green")
        for line in coverage.cell_map(view):
            text.append_text(Text.assemble(*((mark, styles[mark]) for mark in line), "\n"))
        text.append(f"tilt ≤{max((t[0] for t in camera.tilts if t), default=0.0):.0f}°")
        cells[(positions[view].row, positions[view].col)] = text
    for r in range(max(p.row for p in positions.values()) + 1):
        grid.add_row(*(cells.get((r, c), Text("")) for c in range(len(grid.columns))))
    histogram = ", ".join(f"{name}: {n}" for name, n in coverage.tilt_histogram().items())
    lines = [
        Text(f"frameset {index} kept: the board in {seen} of {len(coverage.cameras)} cameras", style="bold"),
        Text(f"tilts seen (all views): {histogram}"),
    ]
    if not pending:
        lines.append(Text("every camera meets the coverage targets", style="bold green"))
    else:
        lines.append(Text(f"{len(pending)} camera(s) still need the board:", style="yellow"))
        lines += [Text(f"  {view}: " + "; ".join(hints)) for view, hints in list(pending.items())[:12]]
        if len(pending) > 12:
            lines.append(Text(f"  ... and {len(pending) - 12} more"))
    return Group(grid, *lines)
