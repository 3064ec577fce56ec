"""The camera trigger board: its serial protocol (LFTRIG/1, defined here; docs/drivers-trigger.md) and a driver.

The board is an ATmega328p running firmware/trigger/trigger.c (an Arduino Uno or Nano). Byte level: 115200 8N1,
ASCII lines. The host ends lines with LF (CR LF accepted), the board with CR LF. After a reset (power-up, DTR when
the port opens, or `RESET`) the board sends the banner `LFTRIG 1.0`. Every command is answered, in order, by zero or
more data lines and then exactly one `OK` or `ERR <code> <text>`:

    ?            -> S <state> <rate_hz> <width_us> <next_id> <board_time_us>, OK   (state: idle | armed)
    RATE <hz>    -> OK          pulse-train rate, 0.1 .. 1000 Hz, at most 3 decimals (default 30); ERR 3 while armed
    WIDTH <us>   -> OK          pulse width, 100 .. 100000 us, at least 50 us shorter than the period (default 100);
                                ERR 3 while armed
    ARM          -> OK          start the train: pulses at t_arm + k / rate, k = 1, 2, ... (OK when already armed)
    PULSE        -> OK          one pulse 50 us after the command (ERR 3 while armed)
    STOP         -> OK          end the train; every pulse that fired is reported before the OK, none fires after it
    RESET        -> (banner)    restart: ids from 1, clock from 0, defaults restored

Pulses are reported, asynchronously between lines, as `P <id> <board_time_us>[ <dt_us> ...]`: the first pulse's id
and the board's microsecond clock at its rising edge, then for each next pulse (ids id+1, id+2, ...) the time since
the previous one. A line carries up to 8 pulses; the board sends one as soon as the serial line is idle, so at low
rates each pulse has its own line and at high rates reports batch themselves (at 1000 Hz, one or two pulses a line:
`P 9 2614990 1000`). id counts every pulse since reset from 1 (a gap means reports were lost, not pulses). Error
codes: 1 unknown command, 2 bad value, 3 busy (armed), 4 line too long (> 64).
"""

from __future__ import annotations

import logging
import math
import queue
import re
import threading
import time
from dataclasses import dataclass
from typing import Any

from rig.drivers.serial_line import LineLink
from rig.errors import ConfigError, DeviceError, DeviceTimeout

log = logging.getLogger(__name__)

BANNER_PREFIX = "LFTRIG "
LINE_MAX = 64
RATE_RANGE_HZ = (0.1, 1000.0)
WIDTH_RANGE_US = (100, 100_000)
BATCH_MAX = 8  # pulses per report line
BOARD_ERRORS = {1: "unknown command", 2: "bad value", 3: "busy (armed)", 4: "line too long"}


# --- the protocol (pure) ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Pulse:
    """One reported trigger pulse: id (1, 2, ... since the board's reset), the board's clock at its rising edge
    (microseconds), and the host's monotonic clock when the report was read (nanoseconds; includes the serial
    latency, ~1 ms)."""

    id: int
    board_time_us: int
    host_time_ns: int = 0


@dataclass(frozen=True)
class BoardStatus:
    state: str  # idle | armed
    rate_hz: float
    width_us: int
    next_id: int
    board_time_us: int


@dataclass(frozen=True)
class BoardOk:
    pass


@dataclass(frozen=True)
class BoardError:
    code: int
    text: str


@dataclass(frozen=True)
class BoardBanner:
    version: str


@dataclass(frozen=True)
class BoardUnparsed:
    raw: str


@dataclass(frozen=True)
class PulseBatch:
    """One report line of several pulses (consecutive ids), in order."""

    pulses: tuple[Pulse, ...]


BoardReply = Pulse | PulseBatch | BoardStatus | BoardOk | BoardError | BoardBanner | BoardUnparsed

_PULSE = re.compile(rf"^P (\d+) (\d+)((?: \d+){{0,{BATCH_MAX - 1}}})$")
_STATUS = re.compile(r"^S (idle|armed) (\d+(?:\.\d+)?) (\d+) (\d+) (\d+)$")
_ERROR = re.compile(r"^ERR (\d+)(?: (.*))?$")
_BANNER = re.compile(r"^LFTRIG (\d+\.\d+)$")


def parse_board_line(line: str | bytes, host_time_ns: int = 0) -> BoardReply:
    """One line from the board (CR LF optional) -> its reply type; anything else is BoardUnparsed."""
    if isinstance(line, bytes):
        try:
            line = line.decode("ascii")
        except UnicodeDecodeError:
            return BoardUnparsed(line.decode("ascii", "backslashreplace").strip("\r\n"))
    text = line.strip("\r\n")
    if text == "OK":
        return BoardOk()
    if match := _PULSE.match(text):
        first, board_time = int(match.group(1)), int(match.group(2))
        pulses = [Pulse(first, board_time, host_time_ns)]
        for step in match.group(3).split():
            board_time += int(step)
            pulses.append(Pulse(first + len(pulses), board_time, host_time_ns))
        return pulses[0] if len(pulses) == 1 else PulseBatch(tuple(pulses))
    if match := _STATUS.match(text):
        state, rate, width, next_id, clock = match.groups()
        return BoardStatus(state, float(rate), int(width), int(next_id), int(clock))
    if match := _ERROR.match(text):
        return BoardError(int(match.group(1)), match.group(2) or BOARD_ERRORS.get(int(match.group(1)), ""))
    if match := _BANNER.match(text):
        return BoardBanner(match.group(1))
    return BoardUnparsed(text)


def encode_command(command: str, value: float | None = None) -> bytes:
    """`ARM`, `STOP`, `PULSE`, `?`, `RESET`, `RATE <hz>`, `WIDTH <us>` -> the line's bytes. ValueError for anything
    else or a value out of range (the board would answer ERR 2)."""
    if command in ("ARM", "STOP", "PULSE", "?", "RESET"):
        if value is not None:
            raise ValueError(f"trigger board command {command} takes no value")
        return f"{command}\n".encode("ascii")
    if command == "RATE":
        if value is None or not math.isfinite(value) or not RATE_RANGE_HZ[0] <= value <= RATE_RANGE_HZ[1]:
            raise ValueError(f"trigger rate {value!r} Hz is outside {RATE_RANGE_HZ[0]:g}..{RATE_RANGE_HZ[1]:g} Hz")
        return f"RATE {value:.3f}\n".encode("ascii")
    if command == "WIDTH":
        if value is None or value != int(value) or not WIDTH_RANGE_US[0] <= value <= WIDTH_RANGE_US[1]:
            raise ValueError(
                f"trigger pulse width {value!r} us must be an integer in {WIDTH_RANGE_US[0]}..{WIDTH_RANGE_US[1]}"
            )
        return f"WIDTH {int(value)}\n".encode("ascii")
    raise ValueError(f"unknown trigger board command {command!r}")


def missing_ids(previous_id: int, pulse_id: int) -> list[int]:
    """The pulse ids skipped between two consecutive reports (their reports were lost)."""
    return list(range(previous_id + 1, pulse_id))


# --- the driver -------------------------------------------------------------------------------------------------------
class TriggerBoard:
    """The trigger board on a serial port (a device path or a pyserial URL such as trigger-emu://).

    `arm()` starts the pulse train, `pulse()` fires one pulse and returns its report, `next_pulse()` / `pulses()`
    yield the reported pulses in order; `missing` lists pulse ids whose reports never arrived. Every wait has a
    timeout (DeviceTimeout naming the port and the command)."""

    def __init__(self, port: str, *, baudrate: int = 115200, timeout_s: float = 1.0, banner_timeout_s: float = 3.0):
        self.port = port
        self.timeout_s = timeout_s
        self._cond = threading.Condition()
        self._command_lock = threading.Lock()
        self._replies: list[BoardReply] = []  # data lines and the final OK/ERR of the command in flight
        self._waiting = False
        self._pulses: queue.Queue[Pulse] = queue.Queue()
        self._last_id = 0
        self.missing: list[int] = []
        self._garbled: list[str] = []
        self._banners = 0
        self._lost: Exception | None = None
        self.version = ""
        self._link = LineLink(port, baudrate, self._on_line, self._on_lost, what="trigger board")
        try:
            with self._cond:
                self._cond.wait_for(lambda: self._banners > 0 or self._lost is not None, banner_timeout_s)
            try:
                self.status()
            except (DeviceError, DeviceTimeout):
                raise DeviceError(
                    f"trigger board port {port!r}: no LFTRIG trigger board there (no 'LFTRIG 1.x' banner within "
                    f"{banner_timeout_s:g} s and no answer to '?'; received {self._link.sample()}). Check the port "
                    "and the baud rate"
                ) from None
        except BaseException:
            self._link.close()
            raise

    # --- commands ------------------------------------------------------------------------------------------------
    def status(self) -> BoardStatus:
        for reply in self._command("?"):
            if isinstance(reply, BoardStatus):
                return reply
        raise DeviceError(f"trigger board on {self.port}: '?' was answered without a status line")

    def set_rate(self, rate_hz: float) -> None:
        self._command("RATE", rate_hz)

    def set_width(self, width_us: int) -> None:
        self._command("WIDTH", width_us)

    def arm(self, rate_hz: float | None = None) -> None:
        """Start the pulse train (at `rate_hz` if given)."""
        if rate_hz is not None:
            self.set_rate(rate_hz)
        self._command("ARM")

    def stop(self) -> None:
        """End the pulse train; no pulse fires after this returns."""
        self._command("STOP")

    def pulse(self, timeout_s: float | None = None) -> Pulse:
        """Fire one pulse and return its report (the pulses queue must hold no older reports: `drain()` first)."""
        self._command("PULSE")
        return self.next_pulse(timeout_s)

    def next_pulse(self, timeout_s: float | None = None) -> Pulse:
        """The next reported pulse, in order. DeviceTimeout when none arrives in time."""
        timeout = self.timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout
        while True:
            try:
                return self._pulses.get(timeout=min(max(deadline - time.monotonic(), 0.0), 0.05))
            except queue.Empty:
                if self._lost is not None:
                    raise DeviceError(self._link.lost_message()) from None
                if time.monotonic() >= deadline:
                    raise DeviceTimeout(
                        f"trigger board on {self.port}: no pulse reported within {timeout:g} s (is it armed?)"
                    ) from None

    def pulses(self, count: int, timeout_s: float | None = None) -> list[Pulse]:
        """The next `count` reported pulses."""
        return [self.next_pulse(timeout_s) for _ in range(count)]

    def drain(self) -> list[Pulse]:
        """Every pulse reported so far and not yet taken."""
        taken = []
        while True:
            try:
                taken.append(self._pulses.get_nowait())
            except queue.Empty:
                return taken

    def close(self) -> None:
        self._link.close()

    def __enter__(self) -> TriggerBoard:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def read_configuration(self) -> dict[str, Any]:
        status = self.status()
        return {
            "port": self.port,
            "firmware": f"LFTRIG {self.version}",
            "rate_hz": status.rate_hz,
            "width_us": status.width_us,
            "state": status.state,
        }

    # --- plumbing ------------------------------------------------------------------------------------------------
    def _command(self, command: str, value: float | None = None) -> list[BoardReply]:
        try:
            data = encode_command(command, value)
        except ValueError as exc:
            raise ConfigError(f"trigger board on {self.port}: {exc}") from None
        line = data.decode().strip()
        with self._command_lock:
            with self._cond:
                if self._lost is not None:
                    raise DeviceError(self._link.lost_message())
                self._replies, self._waiting = [], True
                garbled = len(self._garbled)
            try:
                self._link.write(data)
                with self._cond:
                    ended = self._cond.wait_for(
                        lambda: self._final() is not None or self._lost is not None or len(self._garbled) != garbled,
                        self.timeout_s,
                    )
                    if self._lost is not None:
                        raise DeviceError(self._link.lost_message())
                    if len(self._garbled) != garbled:
                        raise DeviceError(
                            f"trigger board on {self.port}: unreadable reply {self._garbled[-1]!r} to {line!r} (line "
                            "noise or a wrong baud rate)"
                        )
                    if not ended:
                        raise DeviceTimeout(
                            f"trigger board on {self.port}: no OK/ERR for {line!r} within {self.timeout_s:g} s; "
                            "check the cable and power"
                        )
                    replies = list(self._replies)
            finally:
                with self._cond:
                    self._waiting = False
        final = replies[-1]
        if isinstance(final, BoardError):
            raise DeviceError(f"trigger board on {self.port} rejected {line!r}: ERR {final.code} {final.text}")
        return replies[:-1]

    def _final(self) -> BoardReply | None:
        if self._replies and isinstance(self._replies[-1], BoardOk | BoardError):
            return self._replies[-1]
        return None

    def _on_line(self, raw: bytes, stamp_ns: int) -> None:
        reply = parse_board_line(raw, stamp_ns)
        with self._cond:
            if isinstance(reply, Pulse | PulseBatch):
                for pulse in reply.pulses if isinstance(reply, PulseBatch) else (reply,):
                    self._take_pulse(pulse)
            elif isinstance(reply, BoardBanner):
                self.version = reply.version
                self._banners += 1
                self._last_id = 0
            elif isinstance(reply, BoardUnparsed):
                if reply.raw.strip():
                    self._garbled.append(reply.raw)
            elif self._waiting:
                self._replies.append(reply)
            self._cond.notify_all()

    def _take_pulse(self, pulse: Pulse) -> None:
        if pulse.id <= self._last_id:  # the board was reset: ids start again
            self._last_id = 0
        gap = missing_ids(self._last_id, pulse.id)
        if gap:
            self.missing += gap
            log.warning("trigger board on %s: reports of pulse(s) %s were lost", self.port, gap)
        self._last_id = pulse.id
        self._pulses.put(pulse)

    def _on_lost(self, error: Exception) -> None:
        with self._cond:
            self._lost = error
            self._cond.notify_all()
