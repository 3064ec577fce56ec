"""GRBL 1.1 serial protocol: pure encode and parse functions, no I/O.

The host sends ASCII lines ending in a newline, each answered by exactly one `ok` or `error:N` (in order), and
single-byte realtime commands (`?` status, `!` feed hold, `~` resume, 0x18 soft reset) that are never answered with
`ok`. GRBL pushes, at any time: status reports `<Idle|MPos:...|...>` (only after `?`), `ALARM:N`, `[MSG:...]` and
other `[...]` feedback, `$N=value` settings, and the welcome banner `Grbl 1.1h ['$' for help]` after every reset
(grblHAL: `GrblHAL 1.1f ['$' or '$HELP' for help]`).
Reference: the GRBL 1.1 interface document (third_party/grbl-1.1h/doc/markdown/interface.md and doc/csv/*.csv).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

STATUS_QUERY = b"?"
FEED_HOLD = b"!"
CYCLE_START = b"~"
SOFT_RESET = b"\x18"
REALTIME = (STATUS_QUERY, FEED_HOLD, CYCLE_START, SOFT_RESET)

AXES = "XYZABC"  # GRBL reports positions in this order; a 4-axis build adds A after Z
LINE_MAX = 80  # GRBL's line buffer (LINE_BUFFER_SIZE); longer lines fail with error:11
STATES = ("Idle", "Run", "Hold", "Jog", "Alarm", "Door", "Check", "Home", "Sleep")

MSG_RESET_TO_CONTINUE = "Reset to continue"
MSG_UNLOCK = "'$H'|'$X' to unlock"
MSG_UNLOCKED = "Caution: Unlocked"

ERRORS: dict[int, str] = {
    1: "G-code words consist of a letter and a value. Letter was not found.",
    2: "Missing the expected G-code word value or numeric value format is not valid.",
    3: "Grbl '$' system command was not recognized or supported.",
    4: "Negative value received for an expected positive value.",
    5: "Homing cycle failure. Homing is not enabled via settings.",
    6: "Minimum step pulse time must be greater than 3usec.",
    7: "An EEPROM read failed. Auto-restoring affected EEPROM to default values.",
    8: "Grbl '$' command cannot be used unless Grbl is IDLE. Ensures smooth operation during a job.",
    9: "G-code commands are locked out during alarm or jog state.",
    10: "Soft limits cannot be enabled without homing also enabled.",
    11: "Max characters per line exceeded. Received command line was not executed.",
    12: "Grbl '$' setting value cause the step rate to exceed the maximum supported.",
    13: "Safety door detected as opened and door state initiated.",
    14: "Build info or startup line exceeded EEPROM line length limit. Line not stored.",
    15: "Jog target exceeds machine travel. Jog command has been ignored.",
    16: "Jog command has no '=' or contains prohibited g-code.",
    17: "Laser mode requires PWM output.",
    20: "Unsupported or invalid g-code command found in block.",
    21: "More than one g-code command from same modal group found in block.",
    22: "Feed rate has not yet been set or is undefined.",
    23: "G-code command in block requires an integer value.",
    24: "More than one g-code command that requires axis words found in block.",
    25: "Repeated g-code word found in block.",
    26: "No axis words found in block for g-code command or current modal state which requires them.",
    27: "Line number value is invalid.",
    28: "G-code command is missing a required value word.",
    29: "G59.x work coordinate systems are not supported.",
    30: "G53 only allowed with G0 and G1 motion modes.",
    31: "Axis words found in block when no command or current modal state uses them.",
    32: "G2 and G3 arcs require at least one in-plane axis word.",
    33: "Motion command target is invalid.",
    34: "Arc radius value is invalid.",
    35: "G2 and G3 arcs require at least one in-plane offset word.",
    36: "Unused value words found in block.",
    37: "G43.1 dynamic tool length offset is not assigned to configured tool length axis.",
    38: "Tool number greater than max supported value.",
}

ALARMS: dict[int, str] = {
    1: "Hard limit triggered. Machine position is likely lost due to sudden and immediate halt. "
    "Re-homing is highly recommended.",
    2: "Soft limit alarm. G-code motion target exceeds machine travel. Machine position retained. "
    "Alarm may be safely unlocked.",
    3: "Reset while in motion. Machine position is likely lost due to sudden halt. Re-homing is highly recommended.",
    4: "Probe fail. Probe is not in the expected initial state before starting probe cycle.",
    5: "Probe fail. Probe did not contact the workpiece within the programmed travel for G38.2 and G38.4.",
    6: "Homing fail. The active homing cycle was reset.",
    7: "Homing fail. Safety door was opened during homing cycle.",
    8: "Homing fail. Pull off travel failed to clear limit switch. Try increasing pull-off setting or check wiring.",
    9: "Homing fail. Could not find limit switch within search distances. Try increasing max travel, decreasing "
    "pull-off distance, or check wiring.",
}
ALARMS_POSITION_LOST = frozenset({1, 3, 6, 7, 8, 9})  # re-home; 2, 4, 5 keep the position ($X is safe)


# --- replies ----------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Ok:
    """`ok`: the line was parsed and executed (a motion: queued in the planner, not finished)."""


@dataclass(frozen=True)
class Error:
    """`error:N`: the line was rejected; nothing of it was executed."""

    code: int

    @property
    def text(self) -> str:
        return ERRORS.get(self.code, "unknown error code (not in GRBL 1.1)")


@dataclass(frozen=True)
class Alarm:
    """`ALARM:N`: motion stopped; G-code is locked until `$H` (home) or `$X` (unlock), after a reset if critical."""

    code: int

    @property
    def text(self) -> str:
        return ALARMS.get(self.code, "unknown alarm code (not in GRBL 1.1)")

    @property
    def position_lost(self) -> bool:
        return self.code in ALARMS_POSITION_LOST


@dataclass(frozen=True)
class Message:
    """`[MSG:text]`: a non-queried feedback message (e.g. `Reset to continue`, `'$H'|'$X' to unlock`)."""

    text: str


@dataclass(frozen=True)
class Feedback:
    """Another `[KIND:text]` message: `GC` (parser state), `VER`, `OPT` (build info), `HLP`, `G54`..`PRB`, `echo`."""

    kind: str
    text: str


@dataclass(frozen=True)
class Banner:
    """`Grbl 1.1h ['$' for help]` (or grblHAL's `GrblHAL 1.1f ['$' or '$HELP' for help]`): the controller has
    (re)initialised; the parser state is back to its defaults."""

    version: str
    flavour: str = "Grbl"  # "Grbl" or "GrblHAL"


@dataclass(frozen=True)
class Setting:
    """`$N=value` from a `$$` settings dump."""

    number: int
    value: str


@dataclass(frozen=True)
class StartupLine:
    """`>G54G20:ok`: a stored startup line was executed at initialisation (not a reply to a sent line)."""

    line: str
    result: str


@dataclass(frozen=True)
class StatusReport:
    """`<State[:sub]|MPos:...|...>` after a `?`. Positions are per axis in GRBL's order (X, Y, Z[, A, ...]), in the
    controller's units (degrees on a rotary axis configured in steps per degree); exactly one of mpos/wpos is set."""

    state: str
    substate: int | None = None
    mpos: tuple[float, ...] | None = None
    wpos: tuple[float, ...] | None = None
    wco: tuple[float, ...] | None = None
    feed: float | None = None
    spindle: float | None = None
    buffer: tuple[int, int] | None = None  # (free planner blocks, free RX bytes)
    line_number: int | None = None
    pins: str = ""
    overrides: tuple[int, int, int] | None = None
    fields: dict[str, str] = field(default_factory=dict)  # every field as received, by name
    raw: str = ""

    def machine_position(self, wco: tuple[float, ...] | None = None) -> tuple[float, ...]:
        """MPos, computed from WPos + WCO when the report gives the work position (WCO from this report, else `wco`,
        else zero)."""
        if self.mpos is not None:
            return self.mpos
        assert self.wpos is not None
        offset = self.wco or wco or (0.0,) * len(self.wpos)
        return tuple(w + o for w, o in zip(self.wpos, offset, strict=False))

    def work_position(self, wco: tuple[float, ...] | None = None) -> tuple[float, ...]:
        """WPos = MPos - WCO (WCO from this report, else `wco`, else zero): the coordinates G90 moves are in."""
        if self.wpos is not None:
            return self.wpos
        assert self.mpos is not None
        offset = self.wco or wco or (0.0,) * len(self.mpos)
        return tuple(m - o for m, o in zip(self.mpos, offset, strict=False))


@dataclass(frozen=True)
class Unparsed:
    """A line that is none of GRBL's replies: line noise, a wrong baud rate, or not a GRBL device."""

    raw: str


Reply = Ok | Error | Alarm | Message | Feedback | Banner | Setting | StartupLine | StatusReport | Unparsed

_BANNER = re.compile(r"^(Grbl|GrblHAL) (\d+\.\d+[a-z]?)\s+\['\$' (?:or '\$HELP' )?for help\]$")
_ERROR = re.compile(r"^error:(\d+)$")
_ALARM = re.compile(r"^ALARM:(\d+)$")
_FEEDBACK = re.compile(r"^\[([A-Za-z0-9.]+):(.*)\]$")
_SETTING = re.compile(r"^\$(\d+)=(\S*)$")
_STARTUP = re.compile(r"^>(.*):(ok|error:\d+)$")
_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)"
_VECTOR = re.compile(rf"^{_NUMBER}(?:,{_NUMBER})*$")


def parse_line(line: str | bytes) -> Reply:
    """One line from GRBL (without or with its CR LF) -> its reply type. Anything else is `Unparsed`."""
    if isinstance(line, bytes):
        try:
            text = line.decode("ascii")
        except UnicodeDecodeError:
            return Unparsed(line.decode("ascii", "backslashreplace").strip("\r\n"))
    else:
        text = line
    text = text.strip("\r\n")
    if text == "ok":
        return Ok()
    if match := _ERROR.match(text):
        return Error(int(match.group(1)))
    if match := _ALARM.match(text):
        return Alarm(int(match.group(1)))
    if text.startswith("<") and text.endswith(">"):
        report = parse_status(text)
        return report if report is not None else Unparsed(text)
    if match := _FEEDBACK.match(text):
        kind, body = match.groups()
        return Message(body) if kind == "MSG" else Feedback(kind, body)
    if match := _BANNER.match(text):
        return Banner(match.group(2), match.group(1))
    if match := _SETTING.match(text):
        return Setting(int(match.group(1)), match.group(2))
    if match := _STARTUP.match(text):
        return StartupLine(match.group(1), match.group(2))
    return Unparsed(text)


def _vector(text: str) -> tuple[float, ...] | None:
    if not _VECTOR.match(text):
        return None
    values = tuple(float(v) for v in text.split(","))
    return values if all(math.isfinite(v) for v in values) else None


def parse_status(text: str) -> StatusReport | None:
    """`<Idle|MPos:0.000,0.000,0.000,90.000|FS:0,0|WCO:...>` -> StatusReport; None if it is not a valid GRBL 1.1
    report (wrong state word, no position, a malformed number)."""
    text = text.strip("\r\n")
    if not (text.startswith("<") and text.endswith(">")):
        return None
    parts = text[1:-1].split("|")
    state, _, sub = parts[0].partition(":")
    if state not in STATES or (sub and not sub.isdigit()):
        return None
    fields: dict[str, str] = {}
    for part in parts[1:]:
        name, colon, value = part.partition(":")
        if not colon or not name.isalpha():
            return None
        fields[name] = value
    values: dict[str, tuple[float, ...] | None] = {}
    for name in ("MPos", "WPos", "WCO", "FS", "F", "Bf", "Ov"):
        if name in fields:
            values[name] = _vector(fields[name])
            if values[name] is None:
                return None
    mpos, wpos = values.get("MPos"), values.get("WPos")
    if (mpos is None) == (wpos is None):  # exactly one position vector, always present
        return None
    feed = spindle = None
    if values.get("FS") is not None:
        feed, spindle = (values["FS"] + (0.0,))[:2]  # type: ignore[operator]
    elif values.get("F") is not None:
        feed = values["F"][0]  # type: ignore[index]
    buffer = values.get("Bf")
    overrides = values.get("Ov")
    line_number = fields.get("Ln")
    if line_number is not None and not line_number.isdigit():
        return None
    return StatusReport(
        state=state,
        substate=int(sub) if sub else None,
        mpos=mpos,
        wpos=wpos,
        wco=values.get("WCO"),
        feed=feed,
        spindle=spindle,
        buffer=(int(buffer[0]), int(buffer[1])) if buffer is not None and len(buffer) == 2 else None,
        line_number=int(line_number) if line_number is not None else None,
        pins=fields.get("Pn", ""),
        overrides=tuple(int(v) for v in overrides[:3]) if overrides is not None and len(overrides) >= 3 else None,  # type: ignore[arg-type]
        fields=fields,
        raw=text,
    )


# --- commands ---------------------------------------------------------------------------------------------------------
def encode_line(text: str) -> bytes:
    """A command line as GRBL receives it: ASCII, newline-terminated, at most LINE_MAX characters, and free of the
    realtime characters (GRBL would pick `?`, `!`, `~` out of the line and act on them). ValueError otherwise."""
    if "\n" in text or "\r" in text:
        raise ValueError(f"GRBL command {text!r}: one line per command (no CR/LF inside)")
    if not text.isascii():
        raise ValueError(f"GRBL command {text!r}: GRBL lines are ASCII")
    if any(ch in text for ch in "?!~\x18"):
        raise ValueError(f"GRBL command {text!r} contains a realtime character (? ! ~ ^X); send those on their own")
    if len(text) > LINE_MAX:
        raise ValueError(f"GRBL command {text!r} is {len(text)} characters; GRBL takes at most {LINE_MAX}")
    return text.encode("ascii") + b"\n"


def axis_index(axis: str) -> int:
    """Position of `axis` (X, Y, Z, A, B, C) in GRBL's position vectors. ValueError for another letter."""
    letter = axis.strip().upper()
    if len(letter) != 1 or letter not in AXES:
        raise ValueError(f"axis {axis!r}: GRBL axes are {', '.join(AXES)}")
    return AXES.index(letter)


def format_number(value: float) -> str:
    """A G-code number: fixed point, 3 decimals (GRBL's own precision in mm mode), no exponent."""
    if not math.isfinite(value):
        raise ValueError(f"G-code value {value!r} is not a finite number")
    text = f"{value:.3f}"
    return "0.000" if text == "-0.000" else text


def move_command(axis: str, degrees: float) -> str:
    """An absolute rapid move of one axis: `G21 G90 G0 X<deg>`. The rotary axis is configured in steps per degree,
    which GRBL calls millimetres: G21 makes sure a G20 (inches) left by another program does not scale it by 25.4."""
    return f"G21 G90 G0 {axis.strip().upper()}{format_number(degrees)}"


def set_work_zero_command(axis: str) -> str:
    """`G10 L20 P1 X0`: make the current position 0 of the G54 work coordinates (kept in GRBL's EEPROM)."""
    return f"G10 L20 P1 {axis.strip().upper()}0"


def parse_settings(replies: list[Reply]) -> dict[int, str]:
    """The `$N=value` lines of a `$$` dump -> {N: value}."""
    return {reply.number: reply.value for reply in replies if isinstance(reply, Setting)}


WORK_SYSTEMS = ("G54", "G55", "G56", "G57", "G58", "G59")


def parse_parameters(replies: list[Reply]) -> dict[str, tuple[float, ...]]:
    """The `[G54:0.000,0.000,0.000]` ... `[G92:...]`, `[TLO:0.000]` lines of a `$#` dump -> {"G54": (x, y, z),
    ...}. The probe line `[PRB:x,y,z:1]` keeps its position only."""
    parameters: dict[str, tuple[float, ...]] = {}
    for reply in replies:
        if isinstance(reply, Feedback) and reply.kind in (*WORK_SYSTEMS, "G28", "G30", "G92", "TLO", "PRB"):
            vector = _vector(reply.text.split(":", 1)[0])
            if vector is not None:
                parameters[reply.kind] = vector
    return parameters


def active_work_system(replies: list[Reply]) -> str:
    """The active work coordinate system (G54..G59) from a `$G` reply's `[GC:...]` line; G54 if it names none."""
    for reply in replies:
        if isinstance(reply, Feedback) and reply.kind == "GC":
            for word in reply.text.split():
                if word in WORK_SYSTEMS:
                    return word
    return "G54"


def dwell_command(seconds: float = 0.001) -> str:
    """`G4 P<s>`: GRBL answers its `ok` only after every queued motion has finished (and the dwell elapsed)."""
    if not seconds >= 0:
        raise ValueError(f"dwell of {seconds!r} s: must be >= 0")
    return f"G4 P{seconds:.3f}"


HOME = "$H"
UNLOCK = "$X"
BUILD_INFO = "$I"
PARSER_STATE = "$G"
SETTINGS = "$$"
PARAMETERS = "$#"
