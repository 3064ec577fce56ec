"""One validation of every value a user gives (on the command line or in a daemon request): the same ranges and the
same messages everywhere. Each check returns the value (normalised) or raises ConfigError saying what was wrong,
where (`name`: the CLI option, e.g. "--subject", or the request field, e.g. "subject"), and what is allowed.

- subject number: 1..9999 (its folder is subjects/<NNNN>/: four digits);
- seed: 0..2**32-1 (what numpy's generators take as a 32-bit seed);
- table angle: finite degrees, |deg| <= 36000 (a hundred turns);
- sweep START:STOP:STEP: three such angles, STEP moving from START towards STOP, at most 3600 framesets;
- board poses of a calibration capture: 3..400.
"""

from __future__ import annotations

import math
import operator
from typing import Any

from rig.errors import ConfigError

MIN_SUBJECT, MAX_SUBJECT = 1, 9999
MAX_SEED = 2**32 - 1
MAX_ABS_DEG = 36000.0  # a hundred turns: beyond any sweep, far from float overflow
MAX_SWEEP_FRAMESETS = 3600
MIN_BOARD_POSES, MAX_BOARD_POSES = 3, 400
SWEEP_FORMAT = "expected START:STOP:STEP in degrees, e.g. 0:360:10"


def _integer(value: Any, name: str, what: str) -> int:
    """`value` as an int: an int (not a bool), or a string of decimal digits."""
    if isinstance(value, bool):
        raise ConfigError(f"{name} {value!r}: {what} is a whole number, not true/false")
    if isinstance(value, str):
        text = value.strip()
        if not text.lstrip("+-").isdigit() or len(text) > 40:
            raise ConfigError(f"{name} {value!r}: {what} is a whole number")
        return int(text)
    try:
        return operator.index(value)
    except TypeError:
        raise ConfigError(f"{name} {value!r}: {what} is a whole number") from None


def check_subject(value: Any, name: str = "--subject") -> int:
    """A subject number: a positive integer, 1..9999."""
    try:
        number = _integer(value, name, "a subject number")
    except ConfigError as exc:
        raise ConfigError(f"{exc} (a positive integer, {MIN_SUBJECT}..{MAX_SUBJECT})") from None
    if not MIN_SUBJECT <= number <= MAX_SUBJECT:
        raise ConfigError(
            f"{name} {number}: a subject number is {MIN_SUBJECT}..{MAX_SUBJECT}, a positive integer (its folder is "
            "subjects/<NNNN>/, four digits)"
        )
    return number


def check_seed(value: Any, name: str = "--seed") -> int:
    """A random seed, 0..2**32-1."""
    number = _integer(value, name, "a seed")
    if not 0 <= number <= MAX_SEED:
        raise ConfigError(f"{name} {number}: a seed is 0..{MAX_SEED} (2**32-1)")
    return number


def _angle(value: Any, name: str, spec: str | None = None) -> float:
    where = f"{name} {spec!r}" if spec is not None else f"{name} {value!r}"
    if isinstance(value, bool):
        raise ConfigError(f"{where}: an angle is a number of degrees, not true/false")
    try:
        degrees = float(value)
    except (TypeError, ValueError, OverflowError):
        tail = f" ({SWEEP_FORMAT})" if spec is not None else ""
        raise ConfigError(f"{where}: an angle is a number of degrees{tail}") from None
    if not math.isfinite(degrees):
        tail = f" ({SWEEP_FORMAT})" if spec is not None else ""
        raise ConfigError(f"{where}: angles must be finite{tail}")
    if abs(degrees) > MAX_ABS_DEG:
        tail = f" ({SWEEP_FORMAT})" if spec is not None else ""
        raise ConfigError(f"{where}: {degrees:g} degrees is beyond ±{MAX_ABS_DEG:g} (a hundred turns){tail}")
    return degrees


def check_degrees(value: Any, name: str = "--turntable-deg") -> float:
    """A turntable angle in degrees: finite, |deg| <= 36000."""
    return _angle(value, name)


def sweep_count(start: float, stop: float, step: float) -> int:
    """How many angles start + i * step lie before stop (Python's range rule, with a little float tolerance so that
    0:360:10 stops at 350); a non-empty span always holds its start."""
    span = (stop - start) / step
    return max(1, math.ceil(span - 1e-9)) if span > 0 else 0


def check_sweep(start: Any, stop: Any, step: Any, name: str = "--sweep") -> tuple[float, float, float]:
    """A sweep from its three numbers (STOP excluded, like Python's range: 0, 360, 10 gives 36 angles)."""
    spec = f"{start!r}:{stop!r}:{step!r}"
    return _sweep(spec, name, (start, stop, step))


def parse_sweep(spec: Any, name: str = "--sweep") -> tuple[float, float, float]:
    """A sweep START:STOP:STEP in degrees (STOP excluded, like Python's range: 0:360:10 gives 36 angles)."""
    parts = str(spec).split(":")
    if len(parts) != 3:
        raise ConfigError(f"{name} {spec!r}: {SWEEP_FORMAT}")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise ConfigError(f"{name} {spec!r}: START, STOP and STEP must be numbers (degrees), e.g. 0:360:10") from None
    return _sweep(str(spec), name, values)


def _sweep(spec: str, name: str, values: tuple[Any, Any, Any]) -> tuple[float, float, float]:
    start, stop, step = (_angle(v, name, spec) for v in values)
    if step == 0 or (stop - start) / step <= 0:
        raise ConfigError(f"{name} {spec!r}: STEP must be non-zero and move from START towards STOP ({SWEEP_FORMAT})")
    count = sweep_count(start, stop, step)
    if count > MAX_SWEEP_FRAMESETS:
        raise ConfigError(
            f"{name} {spec!r}: {count} framesets is more than {MAX_SWEEP_FRAMESETS}; use a larger STEP ({SWEEP_FORMAT})"
        )
    return start, stop, step


def check_board_poses(value: Any, name: str = "--poses") -> int:
    """The board poses of a calibration capture, 3..400 (the planner stops earlier when the σ targets are met)."""
    number = _integer(value, name, "a number of board poses")
    if not MIN_BOARD_POSES <= number <= MAX_BOARD_POSES:
        raise ConfigError(f"{name} {number}: a calibration takes {MIN_BOARD_POSES}..{MAX_BOARD_POSES} board poses")
    return number


def parse_subjects(text: str, name: str = "--subjects") -> list[int]:
    """'1-50', '1,3,7-9' -> sorted unique subject numbers, each 1..9999 (checked before a range is expanded).
    ConfigError naming the bad part."""
    subjects: set[int] = set()
    for part in str(text).replace(" ", "").split(","):
        if not part:
            continue
        low_text, dash, high_text = part.partition("-")
        if not low_text.isdigit() or (dash and not high_text.isdigit()):
            raise ConfigError(f"{name} {text!r}: {part!r} is not a subject id or a range like 1-50")
        low = check_subject(low_text, name)
        high = check_subject(high_text, name) if dash else low
        if low > high:
            raise ConfigError(f"{name} {text!r}: the range {part!r} runs backwards; write it as {high}-{low}")
        subjects.update(range(low, high + 1))
    if not subjects:
        raise ConfigError(f"{name} {text!r}: give subject numbers, e.g. 1-50 or 1,3,7-9")
    return sorted(subjects)
