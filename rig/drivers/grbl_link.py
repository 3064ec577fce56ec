"""One GRBL 1.1 session on a serial port: the send-response half of the protocol, for the turntable driver.

Every line waits for its own `ok`/`error:N` (one line in flight), `?` is sent at most every `poll_interval_s` (GRBL's
guide: no more than 5 Hz) and its report kept; `ALARM:N`, `[MSG:...]` and the banner after a reset are tracked as
they arrive on the reader thread. Every wait has a timeout and names the port and the command. Thread-safe: the
condition `cond` guards the session state.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from rig.drivers import grbl
from rig.drivers.serial_line import LineLink
from rig.errors import ConfigError, DeviceError, DeviceTimeout, TurntableAlarm

log = logging.getLogger(__name__)
MIN_POLL_INTERVAL_S = 0.2  # GRBL's interface guide: query `?` at no more than 5 Hz


class _Pending:
    """The one command line in flight and what came back for it."""

    def __init__(self, line: str):
        self.line = line
        self.reply: grbl.Ok | grbl.Error | None = None
        self.data: list[grbl.Reply] = []  # feedback lines ([GC:...], $N=...) before the ok


class ControllerReset(Exception):
    """The controller printed its banner while a command was waiting (it was reset)."""


class GrblLink:
    """The session: `command()`, `query_status()`, `soft_reset()`, `write()` (realtime bytes), and what GRBL pushed
    (`report`, `alarm`, `critical`, `messages`, `version`). `homed` is what the host knows of the homing: cleared
    by an alarm that loses the position, the unlock reminder after a reset, or a lost port; set by the owner after
    `$H`. `held` (set by the owner) suspends the timeout of a `pausable` command."""

    def __init__(
        self,
        port: str,
        baudrate: int,
        axis_index: int,
        *,
        command_timeout_s: float,
        banner_timeout_s: float,
        poll_interval_s: float = MIN_POLL_INTERVAL_S,
    ):
        if poll_interval_s < MIN_POLL_INTERVAL_S:
            raise ConfigError(f"poll_interval_s={poll_interval_s:g}: GRBL is polled at most 5 Hz (>= 0.2 s)")
        self.port = port
        self.axis_index = axis_index
        self.command_timeout_s = command_timeout_s
        self.banner_timeout_s = banner_timeout_s
        self.poll_interval_s = poll_interval_s
        self.cond = threading.Condition()
        self._command_lock = threading.Lock()  # send-response: one line in flight
        self._status_lock = threading.Lock()  # one `?` in flight, spaced by poll_interval_s
        self._pending: _Pending | None = None
        self.report: grbl.StatusReport | None = None
        self._report_time = -math.inf
        self._reports = 0
        self._last_query = -math.inf
        self._wco: tuple[float, ...] | None = None
        self.alarm: grbl.Alarm | None = None
        self._alarms = 0
        self.critical = False
        self._resets = 0
        self._garbled: list[str] = []
        self.messages: deque[str] = deque(maxlen=8)
        self.lost: Exception | None = None
        self._closed = False
        self.homed = False
        self.held = False
        self.version = ""
        self.flavour = "Grbl"
        self.banner_seen = False  # connect() saw the banner: the board reset when the port opened
        self._line = LineLink(port, baudrate, self._on_line, self._on_lost, what="turntable", keep_dtr=True)

    @property
    def serial(self) -> Any:
        """The pyserial port (whatever class the URL picked)."""
        return self._line.serial

    def write(self, data: bytes) -> None:
        """Send bytes as they are (realtime commands)."""
        self._line.write(data)

    def lost_message(self) -> str:
        return self._line.lost_message()

    def close(self) -> None:
        """Release the port; waits in progress fail with DeviceError."""
        with self.cond:
            self._closed = True
            self.cond.notify_all()
        self._line.close()

    def connect(self, axis: str) -> grbl.StatusReport:
        """Wait for the banner (or, from a controller that does not reset on open, a status report) and check it is
        GRBL 1.1 with `axis` ("auto": A when the controller reports four or more axes, else X, which every GRBL has;
        `axis_index` is set to it); returns the first status report. DeviceError naming the port otherwise."""
        with self.cond:
            self.cond.wait_for(lambda: self._resets > 0 or self.lost is not None, self.banner_timeout_s)
            self.raise_if_lost()
            banner = self._resets > 0
            self.banner_seen = banner
        if banner and not self.version.startswith("1."):
            raise DeviceError(
                f"turntable port {self.port!r}: {self.flavour} {self.version} is not supported; flash GRBL 1.1 (its "
                "status report format is the one this driver reads)"
            )
        try:
            report = self.query_status(self.command_timeout_s)
        except DeviceTimeout:
            seen = (
                f"a 'Grbl {self.version}' banner but no readable answer to '?'"
                if banner
                else f"no 'Grbl 1.1' banner within {self.banner_timeout_s:g} s and no answer to '?'"
            )
            raise DeviceError(
                f"turntable port {self.port!r}: no GRBL controller there: {seen} (received {self._line.sample()}). "
                f"Check that it is the turntable's port (ls /dev/serial/by-id/), the baud rate (turntable.baudrate "
                f"= {self.serial.baudrate}) and that the controller runs GRBL 1.1"
            ) from None
        count = len(report.machine_position())
        if axis.strip().lower() == "auto":
            self.axis_index = grbl.AXES.index("A" if count >= 4 else "X")
        if count <= self.axis_index:
            axes = grbl.AXES[:count]
            raise ConfigError(
                f"turntable.axis = {axis!r}, but the controller on {self.port} reports only the axes {axes} "
                f"(status {report.raw}); set turntable.axis to the rotary axis or flash a build with that axis"
            )
        log.info("turntable on %s: %s %s, %s", self.port, self.flavour, self.version or "?", report.raw)
        return report

    @property
    def axis(self) -> str:
        return grbl.AXES[self.axis_index]

    @property
    def wco(self) -> tuple[float, ...] | None:
        """The last known work coordinate offset (MPos - WPos); None until a report or `$#` gave one."""
        return self._wco

    def set_wco(self, wco: tuple[float, ...]) -> None:
        """The work coordinate offset (MPos - WPos) as read from `$#`, until a report brings its own `WCO:`."""
        with self.cond:
            self._wco = wco

    # --- the reader thread --------------------------------------------------------------------------------------------
    def _on_line(self, raw: bytes, _stamp_ns: int) -> None:
        reply = grbl.parse_line(raw)
        with self.cond:
            pending = self._pending
            if isinstance(reply, grbl.Ok | grbl.Error):
                if pending is not None and pending.reply is None:
                    pending.reply = reply
                else:
                    log.warning("turntable on %s: %r with no command waiting", self.port, raw)
            elif isinstance(reply, grbl.StatusReport):
                self.report, self._report_time = reply, time.monotonic()
                self._reports += 1
                if reply.wco is not None:
                    self._wco = reply.wco
            elif isinstance(reply, grbl.Alarm):
                self.alarm = reply
                self._alarms += 1
                if reply.position_lost:
                    self.homed = False
                self.messages.append(f"ALARM:{reply.code}")
            elif isinstance(reply, grbl.Message):
                self.messages.append(reply.text)
                if reply.text == grbl.MSG_RESET_TO_CONTINUE:
                    self.critical = True
                elif reply.text == grbl.MSG_UNLOCK:
                    self.homed = False
            elif isinstance(reply, grbl.Banner):
                self.version, self.flavour = reply.version, reply.flavour
                self._resets += 1
                self.critical = False
                self._wco = None
                self._report_time = -math.inf  # the last report describes the controller before the reset
            elif isinstance(reply, grbl.Feedback | grbl.Setting | grbl.StartupLine):
                if pending is not None:
                    pending.data.append(reply)
            elif isinstance(reply, grbl.Unparsed) and reply.raw.strip():
                self._garbled.append(reply.raw)
                log.warning("turntable on %s: unreadable reply %r", self.port, raw)
            self.cond.notify_all()

    def _on_lost(self, error: Exception) -> None:
        with self.cond:
            self.lost = error
            self.homed = False
            self.cond.notify_all()

    def raise_if_lost(self) -> None:
        if self._closed:
            raise DeviceError(f"turntable on {self.port}: the connection was closed")
        if self.lost is not None:
            raise DeviceError(self._line.lost_message())

    # --- commands and status ---------------------------------------------------------------------------------------
    def command(self, line: str, timeout_s: float, pausable: bool = False, during: str = "") -> list[grbl.Reply]:
        """Send one line and wait for its ok; returns the feedback lines that came before it. DeviceError for
        error:N, TurntableAlarm for an alarm, ControllerReset for a reset, DeviceTimeout when nothing came back."""
        data = grbl.encode_line(line)
        with self._command_lock:
            with self.cond:
                self.raise_if_lost()
                if self.critical:
                    raise self.alarm_error(f"before {line!r}")
                pending = _Pending(line)
                self._pending = pending
                marks = (self._alarms, self._resets, len(self._garbled))
            try:
                self._line.write(data)
                with self.cond:
                    self._wait_reply(pending, marks, timeout_s, pausable, during)
            finally:
                with self.cond:
                    self._pending = None
        if isinstance(pending.reply, grbl.Error):
            code, text = pending.reply.code, pending.reply.text
            if code == 9:
                raise TurntableAlarm(
                    f"turntable on {self.port}: GRBL refused {line!r} with error:9 ({text}): the controller is in "
                    f"alarm. {self.recovery()}"
                )
            raise DeviceError(f"turntable on {self.port}: GRBL rejected {line!r} with error:{code} ({text})")
        return pending.data

    def _wait_reply(
        self, pending: _Pending, marks: tuple[int, int, int], timeout_s: float, pausable: bool, during: str
    ) -> None:
        alarms, resets, garbled = marks
        deadline = time.monotonic() + timeout_s
        last = time.monotonic()
        while pending.reply is None:
            self.raise_if_lost()
            if self._alarms != alarms:
                raise self.alarm_error(f"during {during}" if during else f"while waiting for {pending.line!r}")
            if self._resets != resets:
                raise ControllerReset(pending.line)
            if len(self._garbled) != garbled:
                raise DeviceError(
                    f"turntable on {self.port}: unreadable reply {self._garbled[-1]!r} to {pending.line!r} (line "
                    "noise or a wrong baud rate); the command may or may not have run: check the table, then home "
                    "it again (rig turntable home)"
                )
            now = time.monotonic()
            if pausable and self.held:
                deadline += now - last  # an operator's feed hold does not count against the move's time
            last = now
            if now >= deadline:
                raise DeviceTimeout(
                    f"turntable on {self.port}: no reply to {pending.line!r} within {timeout_s:g} s (GRBL answers "
                    "every line with ok or error:N); check the cable, then power-cycle the controller and home it"
                )
            self.cond.wait(min(deadline - now, 0.1))

    def query_status(self, timeout_s: float) -> grbl.StatusReport:
        """Send `?` (no sooner than poll_interval_s after the last one) and wait for the report. One unreadable
        report is retried; DeviceTimeout when none comes."""
        with self._status_lock:
            for _ in range(2):
                wait = self._last_query + self.poll_interval_s - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                with self.cond:
                    self.raise_if_lost()
                    if self.critical:
                        raise self.alarm_error("(GRBL sends no status until it is reset)")
                    reports, garbled, resets = self._reports, len(self._garbled), self._resets
                self._last_query = time.monotonic()
                self._line.write(grbl.STATUS_QUERY)
                with self.cond:
                    self.cond.wait_for(self._answered(reports, garbled, resets), timeout_s)
                    self.raise_if_lost()
                    if self._reports != reports:
                        assert self.report is not None
                        return self.report
                    if self.critical:
                        raise self.alarm_error("(GRBL sends no status until it is reset)")
                    if len(self._garbled) == garbled and self._resets == resets:
                        break  # nothing at all: no retry
            problem = f"unreadable reply {self._garbled[-1]!r}" if self._garbled else "no status report"
            raise DeviceTimeout(
                f"turntable on {self.port}: {problem} to '?' within {timeout_s:g} s; check the cable and the baud "
                "rate, then power-cycle the controller"
            )

    def _answered(self, reports: int, garbled: int, resets: int) -> Callable[[], bool]:
        """A wait predicate: a report, an unreadable line or a banner came after the marks, or the port failed."""
        return lambda: (
            self._reports != reports
            or len(self._garbled) != garbled
            or self._resets != resets
            or self.lost is not None
            or self._closed
            or self.critical
        )

    def fresh_report(self) -> grbl.StatusReport:
        with self.cond:
            if self.report is not None and time.monotonic() - self._report_time < self.poll_interval_s:
                return self.report
        return self.query_status(self.command_timeout_s)

    def forget_report(self) -> None:
        """The state just changed: the next status must come from a new `?` (still at most 5 Hz)."""
        with self.cond:
            self._report_time = -math.inf

    def axis_position(self, report: grbl.StatusReport) -> float:
        return report.work_position(self._wco)[self.axis_index]

    def soft_reset(self) -> None:
        """Send 0x18 and wait for the banner."""
        with self.cond:
            resets = self._resets
        self._line.write(grbl.SOFT_RESET)
        with self.cond:
            if not self.cond.wait_for(
                lambda: self._resets != resets or self.lost is not None or self._closed, self.command_timeout_s
            ):
                raise DeviceTimeout(
                    f"turntable on {self.port}: no banner within {self.command_timeout_s:g} s after a soft reset "
                    "(0x18); power-cycle the controller"
                )
            self.raise_if_lost()

    # --- messages ----------------------------------------------------------------------------------------------------
    def recovery(self) -> str:
        return (
            f"To recover: make sure nothing blocks the table, then home it again: rig turntable home --port "
            f"'{self.port}' (a soft reset, then $H). '$X' unlocks without homing, but the position may be wrong."
        )

    def alarm_error(self, when: str) -> TurntableAlarm:
        alarm = self.alarm
        if alarm is None:
            what = "is in alarm (GRBL starts locked until it is homed)"
        else:
            what = f"raised ALARM:{alarm.code} ({alarm.text})"
        where = ""
        if self.report is not None:
            where = f" Last reported position {self.axis_position(self.report):.3f} deg."
        when = f" {when}" if when else ""
        return TurntableAlarm(f"turntable on {self.port} {what}{when}.{where} {self.recovery()}")
