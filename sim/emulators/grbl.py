"""A byte-level GRBL 1.1 controller with a rotary axis, behind a pyserial URL: `grbl-emu://[NAME][?option=value&...]`.

It behaves as GRBL 1.1h does on an Arduino with homing enabled ($22=1): the welcome banner on open (the board resets
when the port opens) and after a soft reset, starting in Alarm with `[MSG:'$H'|'$X' to unlock]`; `$H` homes (its `ok`
comes when homing is done; the axis is then at MPos = -pull-off, $27, as on the firmware), `$X` unlocks; work
coordinates as GRBL keeps them: G54..G59 (set by `G10 L2/L20`, kept across resets like GRBL's EEPROM) plus G92 (`G92`,
`G92.1`; cleared by a reset), shown by `$#` and as `WCO:` in the reports (the first after a reset or a change, then
every 10th); G-code is locked (error:9) in Alarm; `ok` for a motion means queued (a
16-block planner), moves run at a finite speed with positions quantised to whole steps; `G4 P<s>` answers only after
every queued motion has finished; `?` reports `<State|MPos:...|FS:...>` (WCO every 10th report); `!` holds (Hold:1
while decelerating, then Hold:0), `~` resumes; 0x18 resets (ALARM:3 when it interrupts motion, position kept when
idle or in Hold:0). A hard-limit alarm is critical: `ALARM:1`, `[MSG:Reset to continue]`, then nothing (not even status
reports) until a soft reset. The same bytes as the firmware, written independently of rig.drivers.grbl, so tests
exercise the driver's parser against an independent encoder.

URL options (all optional):
    axes=XYZA            axes in the position reports          axis=A      the rotary axis the faults refer to
    speed=360            rapid rate, degrees (units) per second steps=53.333 steps per degree ($103)
    home_s=0.1           homing duration                        hold_s=0.05 feed-hold deceleration time
    pulloff=1            homing pull-off ($27): MPos after $H
    boot_s=0             bootloader delay before the banner     reset_on_open=1  0: no banner on open (no DTR reset)
    homing=1             0: homing disabled ($22=0, $H gives error:5; starts Idle)
    baud=115200          the controller's baud rate (another host rate turns the line into noise)
    mute=1               not a GRBL at all: never answers
Fault injection (each fires once; LINE is a 1-based line count or a prefix such as G4):
    alarm_at=DEG         hard limit (ALARM:1) when a move of the axis crosses DEG (work coordinates)
    lose_ok=LINE         the ok (or error) for that line is never sent
    garble=LINE          the reply to that line arrives as noise
    garble_status=N      the N-th status report arrives as noise
    vanish=LINE          the port vanishes when that line arrives (reads and writes raise SerialException)
    vanish_after_s=S     the port vanishes S seconds after it was opened
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass
from typing import Any

from sim.emulators.gcode import clean_line, parse_block
from sim.emulators.port import (
    EmulatedSerial,
    LoopDevice,
    option_bool,
    option_float,
    pop_fault_options,
    reject_unknown,
)

BANNER = b"\r\nGrbl 1.1h ['$' for help]\r\n"
UNLOCK_MESSAGE = b"[MSG:'$H'|'$X' to unlock]\r\n"
PLANNER_BLOCKS = 16
LINE_LIMIT = 80
OPTIONS = (
    "axes, axis, speed, steps, home_s, hold_s, pulloff, boot_s, reset_on_open, homing, baud, mute, seed, alarm_at, "
    "lose_ok, garble, garble_status, vanish, vanish_after_s"
)


@dataclass
class _Segment:
    """One planned straight move, in steps per axis; progress is a fraction of `duration` seconds."""

    start: list[int]
    end: list[int]
    duration: float
    done: float = 0.0  # fraction completed before `resumed`
    resumed: float = 0.0  # monotonic time the current run began (while running)

    def at(self, fraction: float) -> list[int]:
        fraction = min(max(fraction, 0.0), 1.0)
        return [round(s + (e - s) * fraction) for s, e in zip(self.start, self.end, strict=True)]


@dataclass
class _Reply:
    """How the reply to one line goes out (the fault flags of that line)."""

    lose: bool = False
    garble: bool = False


class GrblEmulator(LoopDevice):
    """The emulated controller. All state is guarded by one condition; a loop thread runs lines and timed events,
    realtime bytes act at once in `receive()` (as GRBL picks them out of the serial interrupt)."""

    thread_name = "grbl-emulator"

    def __init__(
        self,
        *,
        axes: str = "XYZA",
        axis: str = "A",
        speed: float = 360.0,
        steps: float = 200 * 16 * 6 / 360,  # 1.8 deg motor, 1/16 microsteps, 6:1 belt: 53.3 steps per table degree
        home_s: float = 0.1,
        hold_s: float = 0.05,
        pulloff: float = 1.0,
        boot_s: float = 0.0,
        reset_on_open: bool = True,
        homing: bool = True,
        baudrate: int = 115200,
        mute: bool = False,
        seed: int = 0,
        alarm_at: float | None = None,
        lose_ok: str | None = None,
        garble: str | None = None,
        garble_status: int | None = None,
        vanish: str | None = None,
        vanish_after_s: float | None = None,
    ):
        super().__init__(seed=seed, lose_ok=lose_ok, garble=garble, vanish=vanish, vanish_after_s=vanish_after_s)
        if axis not in axes or not axes.isalpha() or len(set(axes)) != len(axes):
            raise ValueError(f"axis {axis!r} must be one of the axes {axes!r} (distinct letters)")
        if speed <= 0 or steps <= 0:
            raise ValueError("speed and steps must be positive")
        self.axes = axes.upper()
        self.axis = self.axes.index(axis.upper())
        self.speed, self.steps_per_unit = speed, steps
        self.home_s, self.hold_s, self.boot_s = home_s, hold_s, boot_s
        self.pulloff = pulloff
        self._stored: dict[int, str] = {}  # other $N=value settings written by the host
        self.reset_on_open, self.homing_enabled, self.mute = reset_on_open, homing, mute
        self.baudrate = baudrate
        self.alarm_at = alarm_at
        self._garble_status = garble_status
        # controller state
        self.state = "Alarm" if homing else "Idle"
        self.hold_sub = 0
        self.critical = False
        self.position = [0] * len(self.axes)  # steps, machine coordinates, when no segment is active
        self.absolute = True  # G90 (G91: relative)
        self.motion_mode = 0.0  # G0 (G1: feed motion)
        self.feed: float | None = None
        self.work_offsets = [[0.0] * len(self.axes) for _ in range(6)]  # G54..G59, units (EEPROM: survive resets)
        self.g92 = [0.0] * len(self.axes)
        self.work_system = 0  # G54
        self._wco_due = True  # the next report carries WCO (after a reset or an offset change)
        self._segment: _Segment | None = None
        self._hold_end = 0.0
        self._hold_stop = 0.0  # fraction where a hold comes to rest
        self._planner: deque[tuple[list[int], float]] = deque()
        self._blocked: tuple[str, float, _Reply] | None = None  # ("sync"|"dwell"|"home"|"planner", value, reply)
        self._blocked_target: tuple[list[int], float] | None = None
        self._blocked_block: Any = None  # the G10/G92 block waiting for the motion to finish
        self._rx = bytearray()
        self._lines: deque[str] = deque()
        self._booted_at = 0.0
        self.lines_received = 0
        self.reports_sent = 0
        self.log: list[str] = []  # every line received, for tests

    # --- host side ----------------------------------------------------------------------------------------------
    def on_open(self) -> None:
        now = time.monotonic()
        self._booted_at = now + (self.boot_s if self.reset_on_open else 0.0)
        self.start_loop(now)
        if self.reset_on_open and not self.mute and self.boot_s <= 0:
            with self._cond:
                self._boot()

    def receive(self, data: bytes) -> None:
        with self._cond:
            now = time.monotonic()
            if self.mute or self.vanished or now < self._booted_at:
                return  # nothing listens (or the bootloader is still running)
            self._advance(now)
            for byte in data:
                char = bytes([byte])
                if char == b"?":
                    self._report(now)
                elif char == b"!":
                    self._feed_hold(now)
                elif char == b"~":
                    self._cycle_start(now)
                elif char == b"\x18":
                    self._soft_reset(now)
                elif byte >= 0x80:
                    continue  # override commands: not emulated
                elif char in b"\r\n":
                    line = self._rx.decode("ascii", "replace")
                    self._rx.clear()
                    self._lines.append(line)
                else:
                    self._rx += char
            self._cond.notify_all()

    # --- output -------------------------------------------------------------------------------------------------
    def _reply(self, text: str, reply: _Reply) -> None:
        if not reply.lose:
            self._send(text, reply.garble)

    def _boot(self) -> None:
        self._send(BANNER)
        if self.state == "Alarm":
            self._send(UNLOCK_MESSAGE)

    # --- time ----------------------------------------------------------------------------------------------------
    def _loop(self) -> None:
        with self._cond:
            booted = self.boot_s <= 0 or not self.reset_on_open or self.mute
            while self._running:
                now = time.monotonic()
                self._vanish_if_due(now)
                if not booted and now >= self._booted_at:
                    booted = True
                    self._boot()
                self._advance(now)
                if self._can_take_line():
                    self._handle_line(self._lines.popleft(), now)
                    continue
                waits = [t - now for t in self._event_times(now)]
                if not booted:
                    waits.append(self._booted_at - now)
                vanish_wait = self._vanish_wait(now)
                if vanish_wait is not None:
                    waits.append(vanish_wait)
                self._cond.wait(max(min(waits), 0.0005) if waits else None)

    def _can_take_line(self) -> bool:
        return bool(self._lines) and self._blocked is None and not self.critical and self.state != "Home"

    def _fraction(self, now: float) -> float:
        segment = self._segment
        assert segment is not None
        if self.state == "Run":
            return segment.done + (now - segment.resumed) / segment.duration if segment.duration else 1.0
        if self.state == "Hold" and self.hold_sub == 1:  # decelerating: moves on to where the hold comes to rest
            span = self._hold_stop - segment.done
            left = max(self._hold_end - now, 0.0)
            return self._hold_stop - span * (left / self.hold_s if self.hold_s else 0.0)
        return segment.done

    def _crossing(self) -> float | None:
        """Fraction of the active segment where it crosses the alarm angle (None: it does not, or already fired)."""
        if self.alarm_at is None or self._segment is None:
            return None
        a, b = self._segment.start[self.axis], self._segment.end[self.axis]
        limit = (self.alarm_at + self._wco()[self.axis]) * self.steps_per_unit
        if a == b or not min(a, b) <= limit <= max(a, b) or limit == a:
            return None
        return (limit - a) / (b - a)

    def _event_times(self, now: float) -> list[float]:
        times = []
        segment = self._segment
        if segment is not None and self.state == "Run" and segment.duration:
            times.append(segment.resumed + (1.0 - segment.done) * segment.duration)
            crossing = self._crossing()
            if crossing is not None:
                times.append(segment.resumed + (crossing - segment.done) * segment.duration)
        if self.state == "Hold" and self.hold_sub == 1:
            times.append(self._hold_end)
        if self._blocked is not None and self._blocked[0] in ("dwell", "home"):
            times.append(self._blocked[1])
        return times

    def _advance(self, now: float) -> None:
        """Apply everything that happened up to `now`: finished segments, the alarm crossing, holds, dwells, homing."""
        for _ in range(PLANNER_BLOCKS + 4):
            if not self._step(now):
                break

    def _step(self, now: float) -> bool:
        segment = self._segment
        if self.state == "Home" and self._blocked is not None and now >= self._blocked[1]:
            reply = self._blocked[2]
            self._blocked = None
            self.position[self.axis] = round(-self.pulloff * self.steps_per_unit)  # MPos = -$27, GRBL's homed spot
            self.state = "Idle"
            self._reply("ok", reply)
            return True
        if segment is not None and self.state in ("Run", "Hold"):
            fraction = self._fraction(now)
            crossing = self._crossing()
            if crossing is not None and fraction >= crossing:
                self._hard_limit(segment.at(crossing))
                return True
            if self.state == "Hold" and self.hold_sub == 1 and now >= self._hold_end:
                self.hold_sub = 0
                segment.done = self._hold_stop
                return True
            if self.state == "Run" and fraction >= 1.0:
                ended = segment.resumed + (1.0 - segment.done) * segment.duration
                self.position = list(segment.end)
                self._segment = None
                self._start_next(ended)
                return True
        if self._segment is None and self.state == "Run" and not self._planner:
            self.state = "Idle"
            return True
        if self._blocked is not None:
            kind, value, reply = self._blocked
            if kind == "sync" and self._segment is None and not self._planner and self.state == "Idle":
                self._blocked = ("dwell", now + value, reply)
                return True
            if kind == "offset" and self._segment is None and not self._planner and self.state == "Idle":
                self._blocked = None
                self._apply_offsets(self._blocked_block)
                self._reply("ok", reply)
                return True
            if kind == "dwell" and now >= value:
                self._blocked = None
                self._reply("ok", reply)
                return True
            if kind == "planner" and len(self._planner) < PLANNER_BLOCKS - 1 and self._blocked_target is not None:
                self._planner.append(self._blocked_target)
                self._blocked_target, self._blocked = None, None
                self._start_next(now)
                self._reply("ok", reply)
                return True
        return False

    def _start_next(self, now: float) -> None:
        """Begin the next planned block (if the machine may move)."""
        if self._segment is not None or self.state not in ("Idle", "Run"):
            return
        if not self._planner:
            self.state = "Idle"
            return
        target, rate = self._planner.popleft()
        distance = max(abs(e - s) for s, e in zip(self.position, target, strict=True)) / self.steps_per_unit
        self._segment = _Segment(list(self.position), target, distance / rate, 0.0, now)
        self.state = "Run"

    # --- realtime commands -------------------------------------------------------------------------------------------
    def _current_steps(self, now: float) -> list[int]:
        if self._segment is not None and self.state in ("Run", "Hold"):
            return self._segment.at(self._fraction(now))
        return list(self.position)

    def _report(self, now: float) -> None:
        if self.critical or self.state == "Home":
            return  # GRBL sends no status during a critical alarm or a homing cycle
        self.reports_sent += 1
        steps = self._current_steps(now)
        state = f"Hold:{self.hold_sub}" if self.state == "Hold" else self.state
        position = ",".join(f"{s / self.steps_per_unit:.3f}" for s in steps)
        feed = self.speed * 60 if self.state == "Run" else 0.0
        text = f"<{state}|MPos:{position}|FS:{feed:.0f},0"
        if self._wco_due or self.reports_sent % 10 == 1:
            self._wco_due = False
            text += "|WCO:" + ",".join(f"{v:.3f}" for v in self._wco())
        garble = self._garble_status is not None and self.reports_sent == self._garble_status
        self._send(text + ">", garble)

    def _wco(self) -> list[float]:
        """MPos - WPos: the active work system's offset plus G92's, units."""
        return [a + b for a, b in zip(self.work_offsets[self.work_system], self.g92, strict=True)]

    def _feed_hold(self, now: float) -> None:
        if self.state == "Run" and self._segment is not None:
            fraction = self._fraction(now)
            segment = self._segment
            length = max(abs(e - s) for s, e in zip(segment.start, segment.end, strict=True)) / self.steps_per_unit
            coast = self.speed * self.hold_s / 2 / length if length else 0.0  # constant deceleration to rest
            segment.done = fraction
            self._hold_stop = min(fraction + coast, 1.0)
            self._hold_end = now + self.hold_s
            self.state, self.hold_sub = "Hold", 1 if self.hold_s > 0 else 0
            if self.hold_sub == 0:
                segment.done = self._hold_stop
        elif self.state == "Idle":
            self.state, self.hold_sub = "Hold", 0

    def _cycle_start(self, now: float) -> None:
        if self.state != "Hold" or self.hold_sub != 0:
            return  # only a completed hold resumes
        segment = self._segment
        if segment is not None and segment.done < 1.0:
            segment.resumed = now
            self.state = "Run"
            return
        if segment is not None:
            self.position = list(segment.end)
            self._segment = None
        self.state = "Idle"
        self._start_next(now)

    def _soft_reset(self, now: float) -> None:
        moving = self.state in ("Run", "Home") or (self.state == "Hold" and self.hold_sub == 1)
        alarm = 6 if self.state == "Home" else 3 if moving else None
        self.position = self._current_steps(now)
        self._segment = None
        self._planner.clear()
        self._blocked, self._blocked_target = None, None
        self._lines.clear()
        self._rx.clear()
        self.absolute, self.motion_mode, self.feed = True, 0.0, None
        self.g92, self.work_system, self._wco_due = [0.0] * len(self.axes), 0, True
        self.hold_sub = 0
        self.critical = False
        if alarm is not None:
            self._send(f"ALARM:{alarm}")
            self.state = "Alarm"
        elif self.state != "Alarm":
            self.state = "Idle"
        self.reports_sent = 0
        self._boot()

    def _hard_limit(self, steps: list[int]) -> None:
        self.alarm_at = None  # the fault fires once (a stall, cleared by re-homing)
        self.position = steps
        self._segment = None
        self._planner.clear()
        self._blocked, self._blocked_target = None, None
        self.state, self.hold_sub, self.critical = "Alarm", 0, True
        self._send("ALARM:1")
        self._send("[MSG:Reset to continue]")

    # --- lines ---------------------------------------------------------------------------------------------------
    def _handle_line(self, raw: str, now: float) -> None:
        self.lines_received += 1
        self.log.append(raw)
        index = self.lines_received
        if self._vanish(index, raw):
            self.vanish()
            return
        reply = _Reply(lose=self._lose_ok(index, raw), garble=self._garble(index, raw))
        line = clean_line(raw)
        if len(raw) > LINE_LIMIT:
            self._reply("error:11", reply)
        elif not line:
            self._reply("ok", reply)
        elif line.startswith("$"):
            self._system(line, reply, now)
        else:
            self._gcode(line, reply, now)

    def _system(self, line: str, reply: _Reply, now: float) -> None:
        idle = self.state in ("Idle", "Alarm")
        if line == "$H":
            if not self.homing_enabled:
                return self._reply("error:5", reply)
            if not idle:
                return self._reply("error:8", reply)
            self.state = "Home"
            self._blocked = ("home", now + self.home_s, reply)
            return None
        if line == "$X":
            if self.state == "Alarm":
                self.state = "Idle"
                self._send("[MSG:Caution: Unlocked]")
            return self._reply("ok", reply)
        if line == "$I":
            self._send("[VER:1.1h.20190825:]")
            self._send("[OPT:V,15,128]")
            return self._reply("ok", reply)
        if line == "$#":
            if self.state not in ("Idle", "Alarm"):
                return self._reply("error:8", reply)
            zeros = ",".join("0.000" for _ in self.axes)
            for number, offsets in enumerate(self.work_offsets):
                self._send(f"[G{54 + number}:" + ",".join(f"{v:.3f}" for v in offsets) + "]")
            self._send(f"[G28:{zeros}]")
            self._send(f"[G30:{zeros}]")
            self._send("[G92:" + ",".join(f"{v:.3f}" for v in self.g92) + "]")
            self._send("[TLO:0.000]")
            self._send(f"[PRB:{zeros}:0]")
            return self._reply("ok", reply)
        if line == "$G":
            distance = "G90" if self.absolute else "G91"
            self._send(f"[GC:G0 G{54 + self.work_system} G17 G21 {distance} G94 M5 M9 T0 F0 S0]")
            return self._reply("ok", reply)
        if line == "$$":
            if not idle:
                return self._reply("error:8", reply)
            for number, value in self._settings():
                self._send(f"${number}={value}")
            return self._reply("ok", reply)
        if line == "$":
            self._send("[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x]")
            return self._reply("ok", reply)
        if "=" in line and line[1:].split("=", 1)[0].isdigit():
            return self._store_setting(line, reply)
        return self._reply("error:3", reply)

    def _store_setting(self, line: str, reply: _Reply) -> None:
        """`$N=value` as GRBL 1.1h's settings_store_global_setting takes it (kept for this emulator's life, its
        EEPROM): error:8 unless Idle or Alarm, error:2 for a bad number, error:4 for a negative one, error:3 for a
        setting GRBL does not have."""
        if self.state not in ("Idle", "Alarm"):
            return self._reply("error:8", reply)
        number_text, value_text = line[1:].split("=", 1)
        number = int(number_text)
        try:
            value = float(value_text)
        except ValueError:
            return self._reply("error:2", reply)
        if value < 0:
            return self._reply("error:4", reply)
        per_axis = {100 + i for i in range(len(self.axes))} | {110 + i for i in range(len(self.axes))}
        per_axis |= {120 + i for i in range(len(self.axes))} | {130 + i for i in range(len(self.axes))}
        if number not in {*range(0, 7), *range(10, 14), *range(20, 28), *range(30, 33)} | per_axis:
            return self._reply("error:3", reply)
        if number == 22:
            self.homing_enabled = bool(int(value))
        elif number == 27:
            self.pulloff = value
        elif number == 100 + self.axis:
            self.steps_per_unit = value
        elif number == 110 + self.axis:
            self.speed = value / 60.0
        else:
            self._stored[number] = (
                f"{value:.3f}" if number >= 100 or number in (11, 12, 24, 25, 26, 27) else f"{value:g}"
            )
        return self._reply("ok", reply)

    def _settings(self) -> list[tuple[int, str]]:
        rate = f"{self.speed * 60:.3f}"
        rows = [(1, "255"), (10, "1"), (13, "0"), (20, "0"), (21, "0"), (22, "1" if self.homing_enabled else "0")]
        rows += [(23, "0"), (27, f"{self.pulloff:.3f}")]
        for index in range(len(self.axes)):
            rows += [(100 + index, f"{self.steps_per_unit:.3f}"), (110 + index, rate), (130 + index, "360.000")]
        stored = dict(rows) | self._stored
        return sorted(stored.items())

    def _gcode(self, line: str, reply: _Reply, now: float) -> None:
        if self.state == "Alarm":
            return self._reply("error:9", reply)
        block = parse_block(line, self.axes)
        if isinstance(block, int):
            return self._reply(f"error:{block}", reply)
        feed = block.feed if block.feed is not None else self.feed
        motion = block.motion if block.motion is not None else self.motion_mode
        absolute = block.distance == 90.0 if block.distance is not None else self.absolute
        if block.axes and not block.dwell and motion == 1.0 and feed is None:
            return self._reply("error:22", reply)  # a rejected block changes no modal state
        rate = self.speed if motion == 0.0 else min((feed or 0.0) / 60.0, self.speed)
        if block.axes and not block.dwell and rate <= 0:
            return self._reply("error:33", reply)
        self.feed, self.motion_mode, self.absolute = feed, motion, absolute
        if block.work_system is not None:
            self.work_system, self._wco_due = block.work_system - 1, True
        if block.non_modal is not None:
            return self._offsets(block, reply, now)
        if block.dwell:
            self._blocked = ("sync", max(block.p or 0.0, 0.0), reply)
            return None
        if not block.axes:
            return self._reply("ok", reply)
        base = self._planner[-1][0] if self._planner else (self._segment.end if self._segment else self.position)
        target = list(base)
        wco = self._wco()
        for letter, value in block.axes.items():
            index = self.axes.index(letter)
            if block.machine:
                units = value
            elif self.absolute:
                units = value + wco[index]
            else:
                units = base[index] / self.steps_per_unit + value
            target[index] = round(units * self.steps_per_unit)
        if len(self._planner) >= PLANNER_BLOCKS - 1:
            self._blocked_target = (target, rate)
            self._blocked = ("planner", 0.0, reply)
            return None
        self._planner.append((target, rate))
        self._start_next(now)
        return self._reply("ok", reply)

    def _offsets(self, block: Any, reply: _Reply, now: float) -> None:
        """G10 L2/L20 (a work system's offset), G92 (the G92 offset), G92.1 (clear it): GRBL waits for the planner
        to empty first (they change where the queued moves end)."""
        self._advance(now)
        if self._segment is not None or self._planner:
            self._blocked, self._blocked_block = ("offset", 0.0, reply), block  # once the motion has finished
            return None
        self._apply_offsets(block)
        return self._reply("ok", reply)

    def _apply_offsets(self, block: Any) -> None:
        position = [s / self.steps_per_unit for s in self.position]
        if block.non_modal == 10.0:
            system = int(block.p) - 1 if block.p else self.work_system
            for letter, value in block.axes.items():
                index = self.axes.index(letter)
                if block.l == 2.0:
                    self.work_offsets[system][index] = value
                else:  # L20: the current position becomes `value`
                    self.work_offsets[system][index] = position[index] - self.g92[index] - value
        elif block.non_modal == 92.0:
            for letter, value in block.axes.items():
                index = self.axes.index(letter)
                self.g92[index] = position[index] - self.work_offsets[self.work_system][index] - value
        else:
            self.g92 = [0.0] * len(self.axes)
        self._wco_due = True

    # --- for tests ---------------------------------------------------------------------------------------------------
    def axis_position(self) -> float:
        """The rotary axis's true position now, in degrees, in the work coordinates the driver confirms (MPos - WCO)."""
        with self._cond:
            now = time.monotonic()
            self._advance(now)
            return self._current_steps(now)[self.axis] / self.steps_per_unit - self._wco()[self.axis]

    def machine_position(self) -> float:
        """The rotary axis's true machine position now (MPos), degrees."""
        with self._cond:
            now = time.monotonic()
            self._advance(now)
            return self._current_steps(now)[self.axis] / self.steps_per_unit


class GrblEmulatorSerial(EmulatedSerial):
    """pyserial URL handler for `grbl-emu://`: a fresh emulated controller behind every opened port."""

    scheme = "grbl-emu"

    def make_device(self, name: str, options: dict[str, str]) -> GrblEmulator:
        kwargs: dict[str, Any] = pop_fault_options(options)
        for key in ("axes", "axis"):
            if key in options:
                kwargs[key] = options.pop(key).upper()
        for key in ("speed", "steps", "home_s", "hold_s", "pulloff", "boot_s", "alarm_at"):
            value = option_float(options, key, None)
            if value is not None:
                kwargs[key] = value
        for key in ("reset_on_open", "homing", "mute"):
            if key in options:
                kwargs[key] = option_bool(options, key, True)
        if "baud" in options:
            kwargs["baudrate"] = int(options.pop("baud"))
        if "garble_status" in options:
            kwargs["garble_status"] = int(options.pop("garble_status"))
        reject_unknown(options, OPTIONS)
        return GrblEmulator(**kwargs)


Serial = GrblEmulatorSerial  # the name pyserial's URL mechanism looks up
