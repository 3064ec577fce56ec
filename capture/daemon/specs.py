"""Job requests as the daemon accepts them (validated with pydantic, unknown keys refused) and the capture plan of
each. Nothing in a request names a file: scenes are picked from a fixed list, so no path from a request ever reaches
the filesystem.

    {"kind": "capture", "subject": 12}                                    one light field (one frameset)
    {"kind": "sweep", "subject": 12, "start_deg": 0, "stop_deg": 360, "step_deg": 10}
    {"kind": "calibration", "poses": 40, "sweep": {"start_deg": -45, "stop_deg": 60, "step_deg": 15}}
    {"kind": "background"}                                                the empty rig (background plates)
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, TypeAdapter, field_validator, model_validator

from capture.plans import CapturePlan, background_plan, board_pose_plan, light_field_plan, sweep_plan
from rig import values

MAX_SUBJECT = values.MAX_SUBJECT  # subjects/<NNNN>/: four digits
MAX_SWEEP_FRAMESETS = values.MAX_SWEEP_FRAMESETS  # the same bound as `rig capture --sweep`
MAX_BOARD_POSES = values.MAX_BOARD_POSES  # the sim's board holder knows 64 poses
SCENES = ("person", "sphere", "torus", "chair")  # sim scenes a subject's capture may show (sim backend only)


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
Degrees = Annotated[
    float,
    Field(
        strict=True,
        allow_inf_nan=False,
        description="Degrees.",
        json_schema_extra={"minimum": -values.MAX_ABS_DEG, "maximum": values.MAX_ABS_DEG},
    ),
    _checked(values.check_degrees, "turntable_deg"),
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
        description="Board poses (sim: the board holder's poses 0..N-1).",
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


class BackgroundRequest(_Request):
    """Background plates of the empty rig (no subject), optionally at each angle of a sweep."""

    kind: Literal["background"]
    sweep: Sweep | None = None
    seed: Seed = None


JobRequest = Annotated[
    CaptureRequest | SweepRequest | CalibrationRequest | BackgroundRequest, Field(discriminator="kind")
]
KINDS = ("capture", "sweep", "calibration", "background")
_ADAPTER: TypeAdapter[Any] = TypeAdapter(JobRequest)


def parse_request(payload: dict[str, Any]) -> CaptureRequest | SweepRequest | CalibrationRequest | BackgroundRequest:
    """A stored payload back into its request (ValidationError if it no longer validates)."""
    return _ADAPTER.validate_python(payload)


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
    return "background plates of the empty rig"
