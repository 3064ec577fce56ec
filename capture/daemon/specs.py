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

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, field_validator, model_validator

from capture.plans import CapturePlan, background_plan, board_pose_plan, light_field_plan, parse_sweep, sweep_plan

MAX_SUBJECT = 9999  # subjects/<NNNN>/: four digits
MAX_SWEEP_FRAMESETS = 3600  # the same bound as `rig capture --sweep`
MAX_BOARD_POSES = 64  # the sim's board holder knows 64 poses
SCENES = ("person", "sphere", "torus", "chair")  # sim scenes a subject's capture may show (sim backend only)

Subject = Annotated[int, Field(ge=1, le=MAX_SUBJECT, description="Subject number N (sim: synthetic person N).")]
Degrees = Annotated[float, Field(ge=-3600.0, le=3600.0, allow_inf_nan=False, description="Degrees.")]
Seed = Annotated[int | None, Field(None, ge=0, le=2**31 - 1, description="Sim backend only: override sim.seed.")]


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Sweep(_Request):
    """A turntable sweep START:STOP:STEP in degrees, STOP excluded (0:360:10 = 36 framesets)."""

    start_deg: Degrees
    stop_deg: Degrees
    step_deg: Degrees

    @model_validator(mode="after")
    def _valid_sweep(self) -> Sweep:
        self.angles()  # raises ValueError (a 422) for a zero step, the wrong direction or too many framesets
        return self

    def angles(self) -> tuple[float, float, float]:
        spec = f"{self.start_deg!r}:{self.stop_deg!r}:{self.step_deg!r}"  # repr: no digit lost
        try:
            return parse_sweep(spec)
        except ValueError as exc:  # ConfigError is a ValueError: pydantic reports it at this field
            raise ValueError(str(exc).replace("--sweep ", "sweep ")) from None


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
    start_deg: Degrees = 0.0
    stop_deg: Degrees = 360.0
    step_deg: Degrees = 10.0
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
    poses: int = Field(40, ge=3, le=MAX_BOARD_POSES)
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
