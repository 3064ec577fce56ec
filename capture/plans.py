"""Capture plans as data: a sequence of steps (move the table, acquire a frameset) that a runner executes."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

from rig import values
from rig.errors import ConfigError
from rig.types import Frame


@dataclass(frozen=True)
class Move:
    """Rotate the turntable to an absolute angle (degrees) and wait until it has arrived."""

    turntable_deg: float


@dataclass(frozen=True)
class Set:
    """Move another device of the rig (by name, e.g. the sim's "board" holder) to a value and wait for it."""

    device: str
    value: float


@dataclass(frozen=True)
class Acquire:
    """Trigger every camera, read the frames and store them as frameset `index`."""

    index: int


Step = Move | Set | Acquire


@dataclass(frozen=True)
class CapturePlan:
    """What to capture. `kind` is "lightfield" (one frameset), "sweep" (one frameset per table angle),
    "calibration" (board poses) or "background" (the empty rig: background plates)."""

    kind: str
    steps: tuple[Step, ...]
    description: str = ""
    parameters: dict[str, Any] = field(default_factory=dict)

    @property
    def frameset_count(self) -> int:
        return sum(isinstance(step, Acquire) for step in self.steps)

    @property
    def needs_turntable(self) -> bool:
        return any(isinstance(step, Move) for step in self.steps)

    def angles(self) -> list[float | None]:
        """The commanded table angle of each frameset in order (None where the table is not moved)."""
        angles, current = [], None
        for step in self.steps:
            if isinstance(step, Move):
                current = step.turntable_deg
            elif isinstance(step, Acquire):
                angles.append(current)
        return angles

    @property
    def devices(self) -> set[str]:
        """Names of the devices (besides cameras and turntable) the plan sets."""
        return {step.device for step in self.steps if isinstance(step, Set)}

    def settings(self) -> list[dict[str, float]]:
        """Per frameset, the values of the named devices at its acquisition (empty dicts when the plan sets none)."""
        settings, current = [], {}
        for step in self.steps:
            if isinstance(step, Set):
                current = {**current, step.device: step.value}
            elif isinstance(step, Acquire):
                settings.append(dict(current))
        return settings

    def to_json(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "description": self.description,
            "framesets": self.frameset_count,
            "angles_deg": self.angles(),
            **self.parameters,
        }


@dataclass(frozen=True)
class Kept:
    """An operator plan's verdict on a frameset it keeps: `info` goes into the frameset's manifest entry, `settings`
    (device name -> value at the acquisition, e.g. where the board was) into its ground truth."""

    info: dict[str, Any] = field(default_factory=dict)
    settings: dict[str, float] = field(default_factory=dict)


@dataclass(eq=False)
class OperatorPlan:
    """A plan whose framesets are called for while it runs (an operator at the rig, the guided calibration capture).

    `source` yields the steps (Acquire(index) with the index the next kept frameset gets) until the operator is done;
    it may raise CaptureAborted (the operator's input ended, nothing was kept). Before anything is stored, each
    frameset's frames (by view name) go to `judge(index, frames)`: a Kept keeps it, None drops it. A frameset that a
    camera fails to deliver is reported (a "skipped" event) and dropped, not fatal. `manifest()` returns what the plan
    adds to the capture's manifest; it is merged in after every kept frameset and at the end."""

    kind: str
    description: str
    source: Iterable[Step]
    judge: Callable[[int, dict[str, Frame]], Kept | None]
    manifest: Callable[[], dict[str, Any]] = dict
    parameters: dict[str, Any] = field(default_factory=dict)
    kept: list[Kept] = field(default_factory=list)  # filled by the runner, in frameset order

    @property
    def steps(self) -> Iterator[Step]:
        return iter(self.source)

    @property
    def frameset_count(self) -> int:
        """The framesets kept so far."""
        return len(self.kept)

    @property
    def needs_turntable(self) -> bool:
        return False

    @property
    def devices(self) -> set[str]:
        return set()  # the operator moves what is moved; no Set steps

    def angles(self) -> list[float | None]:
        return [None] * len(self.kept)

    def settings(self) -> list[dict[str, float]]:
        return [dict(kept.settings) for kept in self.kept]

    def to_json(self) -> dict[str, Any]:
        return {"kind": self.kind, "description": self.description, "framesets": len(self.kept), **self.parameters}


def light_field_plan(turntable_deg: float | None = None) -> CapturePlan:
    """One light field: (optionally rotate to `turntable_deg`, then) one frameset of every camera."""
    steps: tuple[Step, ...] = (Acquire(0),) if turntable_deg is None else (Move(turntable_deg), Acquire(0))
    return CapturePlan("lightfield", steps, "one light field", {})


def background_plan(sweep: tuple[float, float, float] | None = None) -> CapturePlan:
    """Background plates of the empty rig: one frameset of every camera, or (with `sweep`, START, STOP, STEP
    degrees) one per table angle, the way a subject's sweep would be taken."""
    if sweep is None:
        return CapturePlan("background", (Acquire(0),), "background plates of the empty rig", {})
    swept = sweep_plan(*sweep)
    return CapturePlan(
        "background",
        swept.steps,
        f"background plates of the empty rig, {swept.description}",
        swept.parameters,
    )


def parse_sweep(spec: str) -> tuple[float, float, float]:
    """Parse START:STOP:STEP in degrees (STOP excluded, like Python's range: 0:360:10 gives 36 angles); the shared
    check of rig.values (finite, |deg| <= 3600, STEP towards STOP, at most 3600 framesets), ConfigError otherwise."""
    return values.parse_sweep(spec, "--sweep")


_sweep_count = values.sweep_count


def sweep_plan(start: float, stop: float, step: float) -> CapturePlan:
    """A turntable sweep: for each angle start, start+step, ... (stop excluded): move, then acquire."""
    count = _sweep_count(start, stop, step)
    if count < 1:
        raise ConfigError(f"sweep {start:g}:{stop:g}:{step:g} gives no frameset")
    steps: list[Step] = []
    for index in range(count):
        steps += [Move(round(start + index * step, 9)), Acquire(index)]
    return CapturePlan(
        "sweep",
        tuple(steps),
        f"turntable sweep {start:g}:{stop:g}:{step:g}",
        {"sweep": {"start_deg": start, "stop_deg": stop, "step_deg": step}},
    )


def board_pose_plan(poses: int, sweep: tuple[float, float, float] | None = None) -> CapturePlan:
    """A calibration capture: the board holder moves the board to pose k (0..poses-1), then a frameset is taken;
    then, with `sweep` (START, STOP, STEP degrees), the board goes back to pose 0 on the table and a frameset is taken
    at each table angle (for the turntable's axis)."""
    if poses < 3:
        raise ConfigError(f"--poses {poses}: a calibration needs at least 3 board poses (30-40 is typical)")
    steps: list[Step] = []
    for index in range(poses):
        steps += [Set("board", float(index)), Acquire(index)]
    parameters: dict[str, Any] = {"board_poses": poses}
    if sweep is not None:
        angles = sweep_plan(*sweep).angles()
        if len(angles) < 3:
            raise ConfigError("the turntable part of a calibration needs at least 3 angles")
        steps.append(Set("board", 0.0))
        for k, angle in enumerate(angles):
            steps += [Move(float(angle)), Acquire(poses + k)]
        parameters["sweep"] = {"start_deg": sweep[0], "stop_deg": sweep[1], "step_deg": sweep[2]}
    description = f"{poses} board poses" + (
        f" and a table sweep {sweep[0]:g}:{sweep[1]:g}:{sweep[2]:g}" if sweep else ""
    )
    return CapturePlan("calibration", tuple(steps), description, parameters)
