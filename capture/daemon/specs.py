"""Job requests as the daemon accepts them (validated with pydantic, unknown keys refused) and the capture plan of
each. Nothing in a request names a file: scenes are picked from a fixed list, so no path from a request ever reaches
the filesystem.

    {"kind": "capture", "subject": 12}                                    one light field (one frameset)
    {"kind": "sweep", "subject": 12, "start_deg": 0, "stop_deg": 360, "step_deg": 10}
    {"kind": "calibration", "poses": 40, "sweep": {"start_deg": -45, "stop_deg": 60, "step_deg": 15}}
    {"kind": "background"}                                                the empty rig (background plates)
    {"kind": "guided", "coverage": {"views": 6}, "sigma": {"focal_pct": 0.6}}   the operator guide: framesets on
        POST /api/jobs/{id}/take until the coverage and sigma targets are met or POST /api/jobs/{id}/stop

Processing jobs (run by the processors the composition root injects; they name inputs by id, never by path):

    {"kind": "solve", "captures": ["20240101T120000-abcdef"]}             rig calibrate solve
    {"kind": "model", "subjects": "1-3", "size": "64x48", "masks": "truth"}   rig model build
    {"kind": "match", "model": "m20240101-120000-s1-3", "upload": "0123456789abcdef"}   rig match (POST /api/uploads)
    {"kind": "morph", "source": "<capture id>", "target": "<capture id>", "stages": 5}   rig morph, and its video
    {"kind": "lumigraph", "capture": "<capture id>"}                      rig lumigraph build
"""

from __future__ import annotations

import math
import re
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, TypeAdapter, field_validator, model_validator

from capture.plans import CapturePlan, background_plan, board_pose_plan, light_field_plan, sweep_plan
from rig import values

MAX_SUBJECT = values.MAX_SUBJECT  # subjects/<NNNN>/: four digits
MAX_SWEEP_FRAMESETS = values.MAX_SWEEP_FRAMESETS  # the same bound as `rig capture --sweep`
MAX_BOARD_POSES = values.MAX_BOARD_POSES
SCENES = (
    "person",
    "person-b",
    "sphere",
    "torus",
    "chair",
)  # sim scenes a subject's capture may show (sim backend only)


def _checked(check: Any, name: str) -> AfterValidator:
    """rig.values' check as a pydantic validator: the CLI's range and message (ConfigError is a ValueError, which
    pydantic reports at the field as a 422)."""
    return AfterValidator(lambda value: check(value, name))


# Strict types: a JSON true is not subject 1, "12" is not 12, 12.0 is not an integer; NaN and Infinity are refused.
# The ranges are rig.values' (the schema states them too, for clients and the fuzz test).
Subject = Annotated[
    int,
    Field(
        strict=True,
        description="Subject number N (sim: synthetic person N).",
        json_schema_extra={"minimum": values.MIN_SUBJECT, "maximum": values.MAX_SUBJECT},
    ),
    _checked(values.check_subject, "subject"),
]
SweepDegrees = Annotated[
    float,
    Field(
        strict=True,
        allow_inf_nan=False,
        description="Degrees.",
        json_schema_extra={"minimum": -values.MAX_ABS_DEG, "maximum": values.MAX_ABS_DEG},
    ),
]
Degrees = Annotated[SweepDegrees, _checked(values.check_degrees, "turntable_deg")]
Seed = Annotated[
    int | None,
    Field(
        None,
        strict=True,
        description="Sim backend only: override sim.seed.",
        json_schema_extra={"minimum": 0, "maximum": values.MAX_SEED},
    ),
    AfterValidator(lambda value: None if value is None else values.check_seed(value, "seed")),
]
Poses = Annotated[
    int,
    Field(
        strict=True,
        description="Board poses (sim: the board as placed, then N-1 poses planned by uncertainty).",
        json_schema_extra={"minimum": values.MIN_BOARD_POSES, "maximum": values.MAX_BOARD_POSES},
    ),
    _checked(values.check_board_poses, "poses"),
]


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Sweep(_Request):
    """A turntable sweep START:STOP:STEP in degrees, STOP excluded (0:360:10 = 36 framesets)."""

    start_deg: SweepDegrees
    stop_deg: SweepDegrees
    step_deg: SweepDegrees

    @model_validator(mode="after")
    def _valid_sweep(self) -> Sweep:
        self.angles()  # raises ValueError (a 422) for a zero step, the wrong direction or too many framesets
        return self

    def angles(self) -> tuple[float, float, float]:
        # rig.values' check, as `rig capture --sweep` does it (ConfigError is a ValueError: a 422 at this field)
        return values.check_sweep(self.start_deg, self.stop_deg, self.step_deg, "sweep")


class CaptureRequest(_Request):
    """One light field of a subject: one frameset of every camera."""

    kind: Literal["capture"]
    subject: Subject
    scene: Literal[SCENES] = Field("person", description="Sim backend only: what stands on the turntable.")
    seed: Seed = None
    turntable_deg: Degrees | None = Field(None, description="Turn the table to this angle first.")


class SweepRequest(_Request):
    """A turntable sweep of a subject: one frameset per table angle."""

    kind: Literal["sweep"]
    subject: Subject
    start_deg: SweepDegrees = 0.0
    stop_deg: SweepDegrees = 360.0
    step_deg: SweepDegrees = 10.0
    scene: Literal[SCENES] = Field("person", description="Sim backend only: what stands on the turntable.")
    seed: Seed = None

    @model_validator(mode="after")
    def _valid_sweep(self) -> SweepRequest:
        Sweep(start_deg=self.start_deg, stop_deg=self.stop_deg, step_deg=self.step_deg)
        return self


class CalibrationRequest(_Request):
    """A calibration capture: the board in `poses` poses (sim: the board holder moves it), then optionally on the
    turntable through a sweep (for the table's axis)."""

    kind: Literal["calibration"]
    poses: Poses = 40
    sweep: Sweep | None = None
    seed: Seed = None

    @field_validator("sweep")
    @classmethod
    def _three_angles(cls, value: Sweep | None) -> Sweep | None:
        if value is not None and _count(value) < 3:
            raise ValueError("the turntable part of a calibration needs at least 3 angles")
        return value


Positive = Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0.0)]


class CoverageTargetsSpec(_Request):
    """When a camera has seen enough of the board (calibrate.coverage.CoverageTargets; a field left out keeps the
    guided capture's default, docs/calibration.md)."""

    views: int | None = Field(None, strict=True, ge=1, le=values.MAX_BOARD_POSES, description="Views per camera.")
    corners_per_cell: int | None = Field(None, strict=True, ge=1, le=10_000, description="In each of 4 x 3 cells.")
    tilted_views: int | None = Field(None, strict=True, ge=0, le=values.MAX_BOARD_POSES)
    tilt_deg: float | None = Field(None, strict=True, allow_inf_nan=False, gt=0.0, lt=90.0)
    both_tilt_directions: bool | None = Field(None, strict=True)


class SigmaTargetsSpec(_Request):
    """The per-camera standard deviations the uncertainty planner aims for (calibrate.planning.SigmaTargets, in
    the units its JSON writes: focal in percent); a field left out keeps the default."""

    focal_pct: Annotated[Positive, Field(le=100.0)] | None = None
    principal_point_px: Annotated[Positive, Field(le=1000.0)] | None = None
    rotation_deg: Annotated[Positive, Field(le=90.0)] | None = None
    position_mm: Annotated[Positive, Field(le=10_000.0)] | None = None


class GuidedRequest(_Request):
    """A guided calibration capture (`rig calibrate capture --guided`): the operator holds the board in front of
    the cameras; each take (POST /api/jobs/{id}/take, the terminal's Enter) takes a frameset, the board is
    detected and the planner suggests the next pose; the job ends when the coverage and sigma targets are met, at
    `max_framesets`, or at a stop (POST /api/jobs/{id}/stop, the terminal's q). Sim backend: the simulated
    operator puts the board where the planner suggests before each take."""

    kind: Literal["guided"]
    coverage: CoverageTargetsSpec | None = None
    sigma: SigmaTargetsSpec | None = None
    max_framesets: int = Field(
        values.MAX_BOARD_POSES, strict=True, ge=1, le=values.MAX_BOARD_POSES, description="The most kept."
    )
    fov_deg: float | None = Field(
        None,
        strict=True,
        allow_inf_nan=False,
        gt=1.0,
        lt=179.0,
        description="The lenses' nominal horizontal field of view for the live tilt (default: the sim's, or 60).",
    )
    seed: Seed = None


class BackgroundRequest(_Request):
    """Background plates of the empty rig (no subject), optionally at each angle of a sweep."""

    kind: Literal["background"]
    sweep: Sweep | None = None
    seed: Seed = None


# --- processing jobs: results are named by ids from fixed patterns, resolved by the daemon inside the data root ----
CAPTURE_ID_PATTERN = r"^\d{8}T\d{6}-[0-9a-f]{6}$"
MODEL_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,79}$"
UPLOAD_ID_PATTERN = r"^[0-9a-f]{16}$"
VIEW_NAME_PATTERN = r"^r\d{1,2}c\d{1,2}$"
FLOWS = ("dis", "deepflow", "lk", "farneback")  # pipeline.flow.FLOW_METHODS (checked again there)
SOLVERS = ("linear", "pca", "lm")  # pipeline.match.SOLVERS
SYNTHESES = ("input", "model")  # pipeline.match.SYNTHESES
PROXIES = ("auto", "ground-truth", "hull")  # pipeline.lumigraph_jobs.PROXIES without files and COLMAP runs
GEOMETRIES = ("volume", "views")  # pipeline.morph.GEOMETRIES
MAX_WORKING_SIDE = 4096  # px, as `rig model build --size`
CaptureId = Annotated[str, Field(strict=True, pattern=CAPTURE_ID_PATTERN, description="A capture id.")]


def _size(text: str) -> str:
    match = re.fullmatch(r"(\d{1,5})x(\d{1,5})", text)
    if match is None:
        raise ValueError(f"size {text!r}: expected WIDTHxHEIGHT such as 320x240")
    width, height = int(match[1]), int(match[2])
    if min(width, height) < 16 or max(width, height) > MAX_WORKING_SIDE:
        raise ValueError(f"size {text!r}: each side is 16..{MAX_WORKING_SIDE} px (the model is kept in memory)")
    return f"{width}x{height}"


def _subjects(text: str) -> str:
    values.parse_subjects(text, "subjects")  # ConfigError (a ValueError): the CLI's message
    return text


def _distortion(count: int) -> int:
    if count not in (5, 8, 12):
        raise ValueError(f"distortion {count}: 5, 8 or 12 coefficients (OpenCV's models)")
    return count


Fraction = Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0.0, le=1.0)]


class SolveRequest(_Request):
    """Solve a calibration from calibration captures (`rig calibrate solve CAPTURE_DIR...`)."""

    kind: Literal["solve"]
    captures: list[CaptureId] = Field(min_length=1, max_length=64, description="Calibration capture ids.")
    distortion: Annotated[int, Field(strict=True), AfterValidator(_distortion)] = Field(
        5, description="Distortion coefficients: 5, 8 or 12."
    )


class ModelRequest(_Request):
    """Build a light field morphable model from subjects' newest light fields (`rig model build`)."""

    kind: Literal["model"]
    subjects: Annotated[str, Field(strict=True, max_length=200), AfterValidator(_subjects)] = Field(
        description="Subjects, e.g. 1-50 or 1,3,7-9."
    )
    size: Annotated[str, Field(strict=True, max_length=16), AfterValidator(_size)] = "320x240"
    flow: Literal[FLOWS] = "dis"
    masks: Literal["segment", "truth"] = "segment"
    pca: Fraction = 0.98


class MatchRequest(_Request):
    """Match an uploaded photo (POST /api/uploads) to a model and infer every view (`rig match`)."""

    kind: Literal["match"]
    model: str = Field(strict=True, pattern=MODEL_ID_PATTERN, description="A model id (GET /api/models).")
    upload: str = Field(strict=True, pattern=UPLOAD_ID_PATTERN, description="The photo's upload id.")
    view: str = Field("auto", strict=True, pattern=r"^(auto|r\d{1,2}c\d{1,2})$", description="The photo's view.")
    solver: Literal[SOLVERS] = "lm"
    synthesis: Literal[SYNTHESES] = "input"


class MorphRequest(_Request):
    """Morph one turntable capture into another (`rig morph ... --correspondences auto`), and its video."""

    kind: Literal["morph"]
    source: CaptureId
    target: CaptureId
    stages: int = Field(5, strict=True, ge=2, le=60)
    proxy: Literal[PROXIES] = "auto"
    scale: Fraction = 1.0
    geometry: Literal[GEOMETRIES] = Field("volume", description="Each stage's mesh, as `rig morph --geometry`.")
    volume_cells: int = Field(256, strict=True, ge=32, le=1024)
    poisson_depth: int = Field(8, strict=True, ge=4, le=12)
    max_pairs: int = Field(400, strict=True, ge=3, le=5000)
    video: bool = Field(True, strict=True, description="Also render the morph video (morph.mp4).")
    frames: int = Field(48, strict=True, ge=2, le=1200)
    fps: int = Field(24, strict=True, ge=1, le=120)


class LumigraphRequest(_Request):
    """A lumigraph from a turntable capture (`rig lumigraph build`)."""

    kind: Literal["lumigraph"]
    capture: CaptureId
    proxy: Literal[PROXIES] = "auto"
    scale: Fraction = 1.0


JobRequest = Annotated[
    CaptureRequest
    | SweepRequest
    | CalibrationRequest
    | BackgroundRequest
    | GuidedRequest
    | SolveRequest
    | ModelRequest
    | MatchRequest
    | MorphRequest
    | LumigraphRequest,
    Field(discriminator="kind"),
]
CAPTURE_KINDS = ("capture", "sweep", "calibration", "background", "guided")  # need the rig (and its lock)
PROCESSING_KINDS = ("solve", "model", "match", "morph", "lumigraph")  # need only the data root
KINDS = CAPTURE_KINDS + PROCESSING_KINDS
_ADAPTER: TypeAdapter[Any] = TypeAdapter(JobRequest)


def parse_request(payload: dict[str, Any]) -> Any:
    """A stored payload back into its request (ValidationError if it no longer validates)."""
    return _ADAPTER.validate_python(payload)


def is_processing(kind: str) -> bool:
    return kind in PROCESSING_KINDS


def _count(sweep: Sweep) -> int:
    start, stop, step = sweep.angles()
    return max(1, math.ceil((stop - start) / step - 1e-9))


def plan_for(request: Any) -> CapturePlan:
    """The capture plan a request asks for."""
    if isinstance(request, CaptureRequest):
        return light_field_plan(request.turntable_deg)
    if isinstance(request, SweepRequest):
        return sweep_plan(
            *Sweep(start_deg=request.start_deg, stop_deg=request.stop_deg, step_deg=request.step_deg).angles()
        )
    if isinstance(request, CalibrationRequest):
        return board_pose_plan(request.poses, request.sweep.angles() if request.sweep else None)
    if isinstance(request, BackgroundRequest):
        return background_plan(request.sweep.angles() if request.sweep else None)
    if isinstance(request, GuidedRequest):
        raise TypeError("a guided job's plan is the operator's loop (the provider's open_guided), not a fixed plan")
    raise TypeError(f"not a job request: {request!r}")


def subject_of(request: Any) -> int | None:
    return getattr(request, "subject", None)


def describe(request: Any) -> str:
    """A one-line description for logs and the status page."""
    if isinstance(request, CaptureRequest):
        return f"light field of subject {request.subject}"
    if isinstance(request, SweepRequest):
        return f"sweep {request.start_deg:g}:{request.stop_deg:g}:{request.step_deg:g} of subject {request.subject}"
    if isinstance(request, CalibrationRequest):
        return f"calibration capture, {request.poses} board poses" + (" and a table sweep" if request.sweep else "")
    if isinstance(request, GuidedRequest):
        return "guided calibration capture (the operator holds the board; framesets on take)"
    if isinstance(request, SolveRequest):
        return f"calibration solve of {len(request.captures)} capture(s)"
    if isinstance(request, ModelRequest):
        return f"model build of subjects {request.subjects} at {request.size}"
    if isinstance(request, MatchRequest):
        return f"match of upload {request.upload} to model {request.model}"
    if isinstance(request, MorphRequest):
        return f"morph {request.source} -> {request.target}, {request.stages} stages"
    if isinstance(request, LumigraphRequest):
        return f"lumigraph of capture {request.capture}"
    return "background plates of the empty rig"
