"""Which GRBL `$` settings a rotary table needs: a pure check of a `$$` dump, returning the problems and the fixes.

GRBL's settings are made for a milling machine: machine space runs from the home switch into negative coordinates,
soft limits bound every target to it, hard limits stop on any limit switch. On a turntable whose one home switch sits
on the turning axis those defaults fail: after homing GRBL is at MPos = -$27 (the pull-off), so with soft limits on
every target beyond the pull-off is ALARM:2, and with hard limits on the home flag passing the switch again (a full
turn, or any move past the pull-off towards the switch) is ALARM:1. `check_rotary_settings` says which settings to
change and to what; `rig turntable setup` shows them for a connected board and can send the fixes (`$N=value`).
"""

from __future__ import annotations

from dataclasses import dataclass

from rig.drivers.grbl import AXES

GRBL_DEFAULT_STEPS = 250.0  # $100-$102 of GRBL's DEFAULTS_GENERIC: steps per mm of a leadscrew, not a table


@dataclass(frozen=True)
class SettingProblem:
    """One setting that does not suit a rotary table: its number, what it is, what it should be (None when only the
    lab can say, e.g. the steps per degree of an unknown drive train) and why."""

    number: int
    current: str | None
    wanted: str | None
    reason: str

    @property
    def fix(self) -> str | None:
        """The line that fixes it (`$21=0`), or None."""
        return None if self.wanted is None else f"${self.number}={self.wanted}"

    def __str__(self) -> str:
        now = "missing" if self.current is None else f"${self.number}={self.current}"
        want = f" -> {self.fix}" if self.fix else ""
        return f"{now}{want}: {self.reason}"


@dataclass(frozen=True)
class SetupCheck:
    """The result: the problems (empty when the board suits a rotary table) and the `$N=value` lines that fix them."""

    axis: str
    problems: tuple[SettingProblem, ...]

    @property
    def ok(self) -> bool:
        return not self.problems

    @property
    def fixes(self) -> list[str]:
        return [p.fix for p in self.problems if p.fix is not None]


def _number(settings: dict[int, str], key: int) -> float | None:
    try:
        return float(settings[key])
    except (KeyError, ValueError):
        return None


def check_rotary_settings(
    settings: dict[int, str], axis: str = "X", *, steps_per_degree: float | None = None
) -> SetupCheck:
    """Check a `$$` dump ({number: value as GRBL printed it}) for a rotary table on `axis` (X, Y, Z, A, B, C) whose
    one unit is one degree. `steps_per_degree`, when the lab knows it (motor steps x microsteps x gear ratio / 360),
    is checked against `$10x` too. ValueError for an axis GRBL does not have."""
    letter = axis.strip().upper()
    if len(letter) != 1 or letter not in AXES:
        raise ValueError(f"axis {axis!r}: GRBL axes are {', '.join(AXES)}")
    index = AXES.index(letter)
    problems: list[SettingProblem] = []

    def want(number: int, wanted: str, reason: str, *, ok: bool | None = None) -> None:
        current = settings.get(number)
        value = _number(settings, number)
        good = ok if ok is not None else value is not None and value == float(wanted)
        if not good:
            problems.append(SettingProblem(number, current, wanted, reason))

    want(22, "1", "homing must be enabled: the driver only moves a table homed on its switch")
    want(20, "0", "soft limits bound targets to [-$130, 0] from the switch: any angle past the pull-off is ALARM:2")
    want(21, "0", "hard limits on the home switch: the flag passing the switch again (a full turn) is ALARM:1")
    want(13, "0", "positions must be reported in the axis's own units (degrees), not inches")
    steps_key, travel_key = 100 + index, 130 + index
    steps = _number(settings, steps_key)
    if steps_per_degree is not None:
        want(
            steps_key,
            f"{steps_per_degree:.3f}",
            "one unit of the axis must be one degree (motor steps x microsteps x gear ratio / 360)",
            # GRBL keeps a 32-bit float and prints it truncated to 3 decimals: 53.333 reads back as 53.332
            ok=steps is not None and abs(steps - steps_per_degree) <= 0.0015,
        )
    elif steps is None or steps <= 0 or steps == GRBL_DEFAULT_STEPS:
        problems.append(
            SettingProblem(
                steps_key,
                settings.get(steps_key),
                None,
                f"${steps_key} is GRBL's default (steps per mm of a leadscrew); set it to the table's steps per degree "
                "(motor steps x microsteps x gear ratio / 360, e.g. 200 x 16 x 6 / 360 = 53.333)",
            )
        )
    travel = _number(settings, travel_key)
    want(
        travel_key,
        "360",
        "homing searches 1.5 x max travel for the switch: less than 240 degrees may not find it in one turn",
        ok=travel is not None and travel >= 240,
    )
    pull_off = _number(settings, 27)
    want(
        27,
        "1",
        "the pull-off must move the flag off the switch (more than 0, a few degrees at most)",
        ok=pull_off is not None and 0 < pull_off <= 10,
    )
    want(1, "255", "the motor must hold the table between moves ($1=255 keeps it energised)")
    return SetupCheck(letter, tuple(problems))
