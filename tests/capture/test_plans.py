"""Capture plans as data: one light field, turntable sweeps, and parsing --sweep START:STOP:STEP."""

from __future__ import annotations

import json

import numpy as np
import pytest

from capture.plans import Acquire, CapturePlan, Move, light_field_plan, parse_sweep, sweep_plan
from rig.errors import ConfigError, RigError

BAD_SPECS = ["", "0:360", "a:b:c", "0:360:0", "0:10:-1", "0:1e9:0.001", "nan:1:1", "0:inf:1", "1:2:3:4", "0::10"]
FORMAT_HINTS = ("START:STOP:STEP", "e.g. 0:360:10")


def test_light_field_plan_is_one_acquire_and_no_move() -> None:
    plan = light_field_plan()
    assert plan.kind == "lightfield"
    assert plan.steps == (Acquire(0),)
    assert not any(isinstance(step, Move) for step in plan.steps)
    assert plan.frameset_count == 1 and plan.needs_turntable is False
    assert plan.angles() == [None]
    assert plan.to_json() == {
        "kind": "lightfield",
        "description": "one light field",
        "framesets": 1,
        "angles_deg": [None],
    }


def test_light_field_plan_at_an_angle_moves_first() -> None:
    plan = light_field_plan(45.0)
    assert plan.steps == (Move(45.0), Acquire(0))
    assert plan.needs_turntable is True and plan.angles() == [45.0] and plan.frameset_count == 1


def test_a_full_turn_in_10_degree_steps() -> None:
    start, stop, step = parse_sweep("0:360:10")
    assert (start, stop, step) == (0.0, 360.0, 10.0)
    plan = sweep_plan(start, stop, step)
    assert plan.kind == "sweep" and plan.frameset_count == 36 and plan.needs_turntable
    assert plan.angles() == [float(a) for a in range(0, 360, 10)]
    assert plan.angles()[0] == 0.0 and plan.angles()[-1] == 350.0  # STOP excluded, like range
    # Each frameset is a move followed by its acquire, indices in order.
    assert plan.steps[:4] == (Move(0.0), Acquire(0), Move(10.0), Acquire(1))
    assert [s.index for s in plan.steps if isinstance(s, Acquire)] == list(range(36))


def test_negative_steps_sweep_downwards() -> None:
    plan = sweep_plan(*parse_sweep("90:0:-30"))
    assert plan.angles() == [90.0, 60.0, 30.0]
    assert plan.frameset_count == 3


@pytest.mark.parametrize(
    ("spec", "angles"),
    [
        ("0:0.3:0.1", [0.0, 0.1, 0.2]),  # 0.3 / 0.1 is 2.9999999999999996 in floating point
        ("10:40:15", [10.0, 25.0]),  # a STOP that is not a whole number of steps away
        ("-20:20:20", [-20.0, 0.0]),
        ("0:359:120", [0.0, 120.0, 240.0]),
        (" 0 : 30 : 10 ", [0.0, 10.0, 20.0]),
    ],
)
def test_sweeps_follow_range_semantics(spec: str, angles: list[float]) -> None:
    plan = sweep_plan(*parse_sweep(spec))
    assert plan.angles() == pytest.approx(angles, abs=1e-9)
    assert plan.frameset_count == len(angles)


def test_random_sweeps_match_numpy_arange() -> None:
    rng = np.random.default_rng(360)
    for _ in range(200):
        start = float(rng.integers(-180, 180))
        step = float(rng.choice([-1, 1]) * rng.integers(1, 90))
        count = int(rng.integers(1, 50))
        stop = start + step * count
        plan = sweep_plan(*parse_sweep(f"{start}:{stop}:{step}"))
        np.testing.assert_allclose(plan.angles(), np.arange(start, stop, step), atol=1e-9)
        assert plan.frameset_count == count


def test_the_3600_frameset_limit_is_inclusive() -> None:
    assert sweep_plan(*parse_sweep("0:360:0.1")).frameset_count == 3600
    with pytest.raises(ConfigError, match="3600"):
        parse_sweep("0:361:0.1")


@pytest.mark.parametrize("spec", BAD_SPECS)
def test_bad_sweep_specs_raise_config_error_naming_the_spec(spec: str) -> None:
    with pytest.raises(ConfigError) as caught:
        parse_sweep(spec)
    assert isinstance(caught.value, ValueError) and isinstance(caught.value, RigError)
    assert repr(spec) in str(caught.value)


@pytest.mark.parametrize("spec", BAD_SPECS)
def test_bad_sweep_specs_say_what_format_is_expected(spec: str) -> None:
    with pytest.raises(ConfigError) as caught:
        parse_sweep(spec)
    assert any(hint in str(caught.value) for hint in FORMAT_HINTS), str(caught.value)


def test_every_accepted_sweep_has_at_least_one_frameset() -> None:
    plan = sweep_plan(*parse_sweep("0:1e-10:1"))  # range(0, 1e-10, 1) semantics: the angle 0
    assert plan.frameset_count == 1 and plan.angles() == [0.0]


def test_sweep_to_json_has_framesets_angles_and_the_sweep() -> None:
    plan = sweep_plan(*parse_sweep("90:0:-30"))
    document = plan.to_json()
    assert document["kind"] == "sweep"
    assert document["framesets"] == 3
    assert document["angles_deg"] == [90.0, 60.0, 30.0]
    assert document["sweep"] == {"start_deg": 90.0, "stop_deg": 0.0, "step_deg": -30.0}
    assert document["description"] == "turntable sweep 90:0:-30"
    assert json.loads(json.dumps(document)) == document  # it goes into manifest.json as is


def test_plans_are_immutable_data() -> None:
    plan = CapturePlan("lightfield", (Acquire(0),))
    with pytest.raises(AttributeError):
        plan.kind = "sweep"  # type: ignore[misc]
    with pytest.raises(AttributeError):
        Move(1.0).turntable_deg = 2.0  # type: ignore[misc]
    assert Move(10.0) == Move(10.0) and Acquire(1) != Acquire(2)


def test_operator_plan_counts_only_what_it_kept() -> None:
    from capture.plans import Acquire, Kept, OperatorPlan

    plan = OperatorPlan("calibration", "guided", iter([Acquire(0), Acquire(0)]), lambda i, f: None, parameters={"g": 1})
    assert list(plan.steps) == [Acquire(0), Acquire(0)]
    assert plan.frameset_count == 0 and not plan.needs_turntable and plan.devices == set()
    plan.kept.append(Kept({"board_views": 3}, {"board": 0.5}))
    assert plan.frameset_count == 1 and plan.angles() == [None] and plan.settings() == [{"board": 0.5}]
    assert plan.to_json() == {"kind": "calibration", "description": "guided", "framesets": 1, "g": 1}
