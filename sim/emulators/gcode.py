"""The G-code subset the GRBL emulator runs, checked as GRBL 1.1's parser checks it: pure functions, no state.

Supported: G0 / G1 (rapid / feed motion), G4 P<s> (dwell), G21 (mm), G53 (machine coordinates), G90 / G91
(absolute / relative), F (feed, units per minute), P, and the configured axis words. Anything else is rejected
with the error code GRBL gives (1, 2, 20, 21, 25, 28, 31).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

SUPPORTED_G = (0.0, 1.0, 4.0, 21.0, 53.0, 90.0, 91.0)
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
    if any(g not in SUPPORTED_G for g in g_codes) or any(a not in axes and a not in "FP" for a in letters):
        return 20  # unsupported command
    values = dict(others)
    axis_words = {letter: value for letter, value in values.items() if letter in axes}
    dwell = 4.0 in g_codes
    if dwell and "P" not in values:
        return 28  # missing a required value word
    if dwell and axis_words:
        return 31  # axis words with no command that uses them
    return Block(
        motion=motion[0] if motion else None,
        distance=distance[0] if distance else None,
        dwell=dwell,
        machine=53.0 in g_codes,
        axes=axis_words,
        feed=values.get("F"),
        p=values.get("P"),
    )
