"""The whole calibration from its inputs: the board found in every frame, all cameras solved jointly (and the
turntable axis), colour corrections from the board's squares, the comparison with a sim capture's truth, and the
calibration directory written (calibration.json, report.html, figures) so that a failed solve leaves none.

Inputs are one of: calibration capture directories, an image folder `DIR/<camera-name>/<frame>.png|jpg` (any rig;
the board's spec is given), or a caliscope project (free-running cameras: solved with the moving-board model from its
frame times).
"""

from __future__ import annotations

import contextlib
import secrets
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from calibrate.detect import BoardDetection
from calibrate.observations import BoardObservations
from rig.boards import BoardSpec
from rig.errors import ConfigError
from rig.geometry.calibration import write_calibration_file

Progress = Callable[[str, int, int], None]  # (phase, done, total)


@dataclass(frozen=True)
class CalibrationInputs:
    """What to calibrate from: `captures` (calibration capture directories), or `images` (an image folder), or
    `caliscope` (a caliscope project); `board_file` the board's spec (default: the one a sim capture records, or the
    caliscope project's)."""

    captures: tuple[Path, ...] = ()
    images: Path | None = None
    caliscope: Path | None = None
    board_file: Path | None = None

    def check(self) -> None:
        """ConfigError unless exactly one kind of input is given, and it exists."""
        given = sum([bool(self.captures), self.images is not None, self.caliscope is not None])
        if given > 1:
            raise ConfigError("give calibration capture directories, --images DIR or --caliscope PROJECT: one of them")
        if given == 0:
            raise ConfigError("name at least one calibration capture directory (or --images DIR --board FILE)")
        for directory in self.captures:
            if not Path(directory).is_dir():
                raise ConfigError(f"{directory}: no such calibration capture directory")
            if not (Path(directory) / "manifest.json").is_file():
                raise ConfigError(f"{directory}: not a capture (it has no manifest.json)")
        for name, path in (("--images", self.images), ("--caliscope", self.caliscope), ("--board", self.board_file)):
            if path is not None and not Path(path).exists():
                raise ConfigError(f"{name} {path}: no such file or directory")


@dataclass
class Gathered:
    """The board observations of the inputs, with their counts, the turntable angle of each frame taken on the
    table, the frame times (caliscope) and the detections of the first capture's first frameset by view."""

    spec: BoardSpec
    observations: BoardObservations
    counts: dict[str, Any]
    turntable_deg: dict[str, float] = field(default_factory=dict)
    frame_times_s: dict[str, float] | None = None
    first_frameset: dict[str, BoardDetection] = field(default_factory=dict)


def gather_observations(inputs: CalibrationInputs, on_image: Callable[[int, int], None] | None = None) -> Gathered:
    """Detect the board in every frame of `inputs` (on_image(done, total) after each image)."""
    from calibrate.from_captures import board_spec_of, observations_from_captures
    from rig.boards import load_board  # either kind: ChArUco, or an AprilGrid (ours or Kalibr's target.yaml)

    inputs.check()
    if inputs.caliscope is not None:
        from calibrate.caliscope import caliscope_board, caliscope_recording

        project = Path(inputs.caliscope)
        spec = load_board(inputs.board_file) if inputs.board_file is not None else caliscope_board(project)
        recording = caliscope_recording(project, spec)
        counts = {"images": recording.images, "images_with_board": recording.images_with_board}
        return Gathered(spec, recording.observations, counts, frame_times_s=recording.frame_times_s)
    if inputs.board_file is not None:
        spec = load_board(inputs.board_file)
    elif inputs.images is not None:
        raise ConfigError(
            "--images needs the board's spec: --board FILE (JSON, TOML or Kalibr's target.yaml; docs/calibration.md)"
        )
    else:
        found = board_spec_of(inputs.captures[0])
        if found is None:
            raise ConfigError(
                f"{inputs.captures[0]} does not say which board it shows (it has no ground_truth/scene.json with a "
                "board); give its spec with --board FILE"
            )
        spec = found
    if inputs.images is not None:
        from calibrate.from_images import observations_from_image_folder

        observations, counts = observations_from_image_folder(Path(inputs.images), spec, on_image)
        return Gathered(spec, observations, {k: v for k, v in counts.items() if k != "cameras"})
    first: dict[str, BoardDetection] = {}
    observations, counts = observations_from_captures(
        [Path(d) for d in inputs.captures], spec, on_image, first_frameset=first
    )
    turntable = counts.pop("turntable_deg")
    return Gathered(spec, observations, counts, turntable, None, first)


def color_correction(
    capture_dir: Path, spec: BoardSpec, reference: str, detections: dict[str, BoardDetection]
) -> tuple[dict | None, str | None]:
    """Gain/offset per camera onto the reference camera from the board's squares in the first frameset (where the
    board faces the whole array), from that frameset's `detections` by view; (None, why) when that is not possible
    (board not seen by all, clipped whites)."""
    import cv2

    from calibrate.color import color_json, fit_gain_offset, square_samples
    from capture.store import read_manifest
    from rig.boards import AprilGridSpec
    from rig.errors import ColorCalibrationError

    if isinstance(spec, AprilGridSpec):
        return None, "the colour correction samples a ChArUco board's squares; an AprilGrid has none"

    frameset = read_manifest(capture_dir)["framesets"][0]
    samples = {}
    problems = []
    for view, entry in frameset["views"].items():
        image = cv2.imread(str(capture_dir / entry["path"]), cv2.IMREAD_COLOR)
        try:
            samples[view] = square_samples(image, detections[view], spec, view)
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


def new_calibration_id(created: str) -> str:
    """`YYYYMMDDTHHMMSS-xxxxxx` from an ISO time: sortable by time, unique by its random suffix."""
    return f"{created[:19].replace('-', '').replace(':', '')}-{secrets.token_hex(3)}"


def solve_calibration(
    inputs: CalibrationInputs, distortion: int = 5, progress: Progress | None = None
) -> tuple[dict[str, Any], Any]:
    """The calibration document (calibration.json's content: cameras, turntable, rms_px, board, counts, colour,
    warnings and, for sim captures, vs_ground_truth) and the solver's CalibrationResult."""
    from calibrate.planning import SigmaTargets, advice, model_from_result
    from calibrate.solver import calibrate_rig
    from calibrate.truth import compare_with_truth
    from capture.store import now_iso

    def on_image(done: int, total: int) -> None:
        if progress is not None:
            progress("detecting the board", done, total)

    gathered = gather_observations(inputs, on_image)
    if progress is not None:
        progress("solving", 0, 1)
    result = calibrate_rig(
        gathered.observations,
        distortion=distortion,
        turntable_deg=gathered.turntable_deg or None,
        frame_times_s=gathered.frame_times_s,
    )
    if progress is not None:
        progress("solving", 1, 1)
    created = now_iso()
    document = {
        **result.to_json(),
        "calibration_id": new_calibration_id(created),
        "created": created,
        "captures": [str(d) for d in inputs.captures],
        **({"images": str(inputs.images)} if inputs.images is not None else {}),
        **({"caliscope": str(inputs.caliscope)} if inputs.caliscope is not None else {}),
        "board": gathered.spec.to_json(),
        **gathered.counts,
    }
    color, color_problem = None, "no capture to take colours from (--images or --caliscope)"
    if inputs.captures:
        color, color_problem = color_correction(
            Path(inputs.captures[0]), gathered.spec, result.reference, gathered.first_frameset
        )
    if color is not None:
        document["color"] = color
        if color_problem:
            document["warnings"] = [
                *document["warnings"],
                f"no colour correction for {', '.join(color['uncorrected'])}: {color_problem}",
            ]
    else:
        document["warnings"] = [*document["warnings"], f"no colour correction: {color_problem}"]
    truth = compare_with_truth(Path(inputs.captures[0]), result, color) if inputs.captures else None
    if truth is not None:
        document["vs_ground_truth"] = truth
    document["plan_targets"] = SigmaTargets().to_json()
    document["plan_advice"] = advice(model_from_result(result))
    return document, result


def write_calibration(document: dict[str, Any], result: Any, directory: Path) -> Path:
    """Write calibration.json, report.html and its figures into `directory` (new, or an empty one): everything goes
    into a hidden sibling first and is renamed into place at the end, so a failure leaves no directory that looks
    like a calibration. Returns the report's path."""
    from calibrate.report import write_report

    directory = Path(directory)
    if directory.exists() and (not directory.is_dir() or any(directory.iterdir())):
        raise ConfigError(f"--out {directory} exists and is not an empty directory; calibrations are never overwritten")
    directory.parent.mkdir(parents=True, exist_ok=True)
    partial = directory.with_name(f".{directory.name}.partial-{secrets.token_hex(3)}")
    partial.mkdir()
    try:
        write_calibration_file(partial / "calibration.json", document)
        report = write_report(result, partial, document)
        if directory.exists():
            directory.rmdir()
        partial.rename(directory)
    except BaseException:
        with contextlib.suppress(OSError):
            shutil.rmtree(partial)
        raise
    return directory / Path(report).name


def calibrate_into_store(
    inputs: CalibrationInputs,
    store: Any,
    distortion: int = 5,
    out: Path | None = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Solve, write the calibration directory (`out`, default DATA/calibrations/<id>) and record it in `store`'s
    catalog (capture.store.CaptureStore): the JSON summary `rig calibrate solve` and the daemon's solve jobs print."""
    inputs.check()
    document, result = solve_calibration(inputs, distortion, progress)
    calibration_id = document["calibration_id"]
    directory = Path(out) if out else store.root / "calibrations" / calibration_id
    if progress is not None:
        progress("writing the report", 0, 1)
    report = write_calibration(document, result, directory)
    if progress is not None:
        progress("writing the report", 1, 1)
    info = {"cameras": len(result.cameras)}
    store.catalog.record_calibration(calibration_id, str(directory), document["created"], result.rms_px, info)
    counts = {key: document[key] for key in ("images", "images_with_board") if key in document}
    # the worst of each kind; every camera's errors are in calibration.json
    truth = {key: value for key, value in document.get("vs_ground_truth", {}).items() if key != "cameras"}
    return {
        "ok": True,
        "calibration_dir": str(directory),
        "calibration_id": calibration_id,
        "rms_px": round(result.rms_px, 4),
        "cameras": len(result.cameras),
        "observations": result.observations.count,
        "outliers": int((~result.inlier).sum()),
        "warnings": document["warnings"],
        "report": str(report),
        **counts,
        **({"vs_ground_truth": truth} if truth else {}),
        # cameras short of the sigma targets (calibrate.planning), with the views each needs
        "cameras_short": {a["view"]: f"{a['views_more']} more views: {a['needs']}" for a in document["plan_advice"]},
    }
