"""The G-code subset the GRBL emulator runs, checked as GRBL 1.1's parser checks it: pure functions, no state.

Supported: G0 / G1 (rapid / feed motion), G4 P<s> (dwell), G10 L2/L20 P<n> (set a work coordinate system),
G21 (mm), G53 (machine coordinates), G54..G59 (select a work system), G90 / G91 (absolute / relative), G92 / G92.1
(set / clear the G92 offset), F (feed, units per minute), L, P, and the configured axis words. Anything else is
rejected with the error code GRBL gives (1, 2, 20, 21, 24, 25, 26, 28, 31).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

SUPPORTED_G = (0.0, 1.0, 4.0, 10.0, 21.0, 53.0, 54.0, 55.0, 56.0, 57.0, 58.0, 59.0, 90.0, 91.0, 92.0, 92.1)
NON_MODAL = (4.0, 10.0, 92.0, 92.1)  # GRBL's group 0: at most one per block
_WORD = re.compile(r"([A-Z])([-+]?(?:\d+\.?\d*|\.\d+))")


@dataclass(frozen=True)
class Block:
    """One parsed line: the G-codes it names and its value words."""

    motion: float | None = None  # 0.0 or 1.0 when the block names a motion mode
    distance: float | None = None  # 90.0 or 91.0 when the block names a distance mode
    dwell: bool = False
    machine: bool = False  # G53
    axes: dict[str, float] = field(default_factory=dict)
    feed: float | None = None
    p: float | None = None
    l: float | None = None  # noqa: E741 (GRBL's L word)
    non_modal: float | None = None  # 10.0 (G10), 92.0 (G92), 92.1 (G92.1); G4 is `dwell`
    work_system: int | None = None  # 1..6 when the block selects G54..G59


def clean_line(raw: str) -> str:
    """What GRBL's parser sees of a line: comments `( )` and `;` removed, no spaces, upper case."""
    return re.sub(r"\([^)]*\)|;.*$", "", raw).replace(" ", "").upper()


def parse_block(line: str, axes: str) -> Block | int:
    """A cleaned line -> its Block, or the GRBL error code that rejects it. `axes`: the axis letters, e.g. "XYZA"."""
    words: list[tuple[str, float]] = []
    position = 0
    while position < len(line):
        if not line[position].isalpha():
            return 1  # expected a command letter
        match = _WORD.match(line, position)
        if match is None:
            return 2  # bad number format
        words.append((match.group(1), float(match.group(2))))
        position = match.end()
    g_codes = [value for letter, value in words if letter == "G"]
    others = [(letter, value) for letter, value in words if letter != "G"]
    letters = [letter for letter, _ in others]
    if len(set(letters)) != len(letters):
        return 25  # repeated word
    motion = [g for g in g_codes if g in (0.0, 1.0)]
    distance = [g for g in g_codes if g in (90.0, 91.0)]
    if len(motion) > 1 or len(distance) > 1:
        return 21  # modal group violation
    if any(g not in SUPPORTED_G for g in g_codes) or any(a not in axes and a not in "FLP" for a in letters):
        return 20  # unsupported command
    non_modal = [g for g in g_codes if g in NON_MODAL]
    systems = [g for g in g_codes if 54.0 <= g <= 59.0]
    if len(non_modal) > 1 or len(systems) > 1:
        return 21  # modal group violation
    values = dict(others)
    axis_words = {letter: value for letter, value in values.items() if letter in axes}
    dwell = 4.0 in g_codes
    command = non_modal[0] if non_modal and not dwell else None
    if dwell and "P" not in values:
        return 28  # missing a required value word
    if (dwell or command == 92.1) and axis_words:
        return 31  # axis words with no command that uses them
    if command in (10.0, 92.0) and motion and axis_words:
        return 24  # two commands that both want the axis words
    if command == 10.0:
        if "L" not in values or "P" not in values:
            return 28
        if values["L"] not in (2.0, 20.0) or values["P"] != int(values["P"]) or not 0 <= values["P"] <= 6:
            return 20
        if not axis_words:
            return 26  # no axis words for a command that needs them
    if command == 92.0 and not axis_words:
        return 26
    if "L" in values and command != 10.0:
        return 36  # unused value word
    return Block(
        motion=motion[0] if motion else None,
        distance=distance[0] if distance else None,
        dwell=dwell,
        machine=53.0 in g_codes,
        axes=axis_words,
        feed=values.get("F"),
        p=values.get("P"),
        l=values.get("L"),
        non_modal=command,
        work_system=int(systems[0]) - 53 if systems else None,
    )
