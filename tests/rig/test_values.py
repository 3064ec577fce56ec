"""The shared checks of user-given values (rig.values): ranges, normalisation, and messages that name the value."""

from __future__ import annotations

import math

import pytest

from rig import values
from rig.errors import ConfigError, RigError


@pytest.mark.parametrize(("given", "expected"), [(1, 1), (9999, 9999), ("12", 12), (" 7 ", 7), ("+3", 3)])
def test_subject_numbers_in_range_are_taken(given, expected: int) -> None:
    assert values.check_subject(given) == expected


@pytest.mark.parametrize(
    ("given", "words"),
    [
        (0, ["--subject 0", "1..9999", "<NNNN>"]),
        (10000, ["--subject 10000", "1..9999", "four digits"]),
        (-1, ["--subject -1", "1..9999"]),
        (99999999999999999999, ["99999999999999999999", "1..9999"]),
        ("99999999999999999999", ["1..9999"]),
        (True, ["True", "whole number, not true/false"]),
        (1.5, ["1.5", "whole number"]),
        ("12a", ["'12a'", "whole number"]),
        ("", ["''", "whole number"]),
        (None, ["None", "whole number"]),
    ],
)
def test_bad_subjects_raise_config_error_naming_the_value(given, words: list[str]) -> None:
    with pytest.raises(ConfigError) as caught:
        values.check_subject(given)
    assert isinstance(caught.value, ValueError) and isinstance(caught.value, RigError)
    assert all(word in str(caught.value) for word in words), str(caught.value)


def test_the_name_is_the_option_or_the_field() -> None:
    with pytest.raises(ConfigError, match=r"^subject 10000: a subject number is 1\.\.9999"):
        values.check_subject(10000, "subject")
    with pytest.raises(ConfigError, match=r"^--subject 10000: a subject number is 1\.\.9999"):
        values.check_subject("10000")


def test_seeds() -> None:
    assert values.check_seed(0) == 0 and values.check_seed(2**32 - 1) == 2**32 - 1 and values.check_seed("7") == 7
    for bad in (-1, 2**32, True, 0.5, "x"):
        with pytest.raises(ConfigError, match="--seed"):
            values.check_seed(bad)


def test_degrees() -> None:
    assert values.check_degrees(90) == 90.0 and values.check_degrees("-36000") == -36000.0
    for bad in (math.nan, math.inf, -math.inf, 36000.5, 1e308, "nan", "ninety", None, True):
        with pytest.raises(ConfigError, match="--turntable-deg"):
            values.check_degrees(bad)


@pytest.mark.parametrize(
    ("spec", "expected"),
    [("0:360:10", (0.0, 360.0, 10.0)), ("90:0:-30", (90.0, 0.0, -30.0)), ("0:360:0.1", (0.0, 360.0, 0.1))],
)
def test_sweeps_in_range(spec: str, expected: tuple) -> None:
    assert values.parse_sweep(spec) == expected
    assert values.check_sweep(*expected) == expected


@pytest.mark.parametrize(
    ("spec", "words"),
    [
        ("-1e308:1e308:1e305", ["beyond", "36000"]),  # was an OverflowError traceback
        ("0:1e400:1", ["finite"]),
        ("nan:1:1", ["finite"]),
        ("0:360:0", ["STEP must be non-zero"]),
        ("0:360:-10", ["towards STOP"]),
        ("0:361:0.1", ["3610 framesets", "more than 3600"]),
        ("0:360", ["START:STOP:STEP"]),
        ("a:b:c", ["must be numbers"]),
    ],
)
def test_bad_sweeps_name_the_spec_and_the_format(spec: str, words: list[str]) -> None:
    with pytest.raises(ConfigError) as caught:
        values.parse_sweep(spec)
    message = str(caught.value)
    assert message.startswith(f"--sweep {spec!r}: ") and all(word in message for word in words), message
    assert "START:STOP:STEP" in message or "0:360:10" in message


def test_check_sweep_refuses_what_parse_sweep_refuses() -> None:
    for triple in [(0, math.nan, 1), (0, 360, 0), (0, 1e9, 1), (True, 360, 10), (0, 360, "ten")]:
        with pytest.raises(ConfigError, match=r"^sweep "):
            values.check_sweep(*triple, name="sweep")


def test_board_poses() -> None:
    assert values.check_board_poses(3) == 3 and values.check_board_poses(400) == 400
    for bad in (2, 401, -1, True):
        with pytest.raises(ConfigError, match="--poses"):
            values.check_board_poses(bad)


def test_subject_lists_are_bounded_before_a_range_is_expanded() -> None:
    from rig.values import parse_subjects

    assert parse_subjects("1,3,7-9") == [1, 3, 7, 8, 9]
    assert parse_subjects(" 2 , 2-3") == [2, 3]
    for bad, message in [
        ("1-3000000", "1..9999"),
        ("0", "1..9999"),
        ("5-2", "runs backwards"),
        ("1-x", "subject id or a range"),
        ("-1", "subject id or a range"),
        ("", "give subject numbers"),
    ]:
        with pytest.raises(ConfigError, match=message):
            parse_subjects(bad)
