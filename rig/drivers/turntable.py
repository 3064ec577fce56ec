"""The turntable on a GRBL 1.1 controller (implements rig.protocols.Turntable) over pyserial.

Connecting waits for GRBL's banner (the board resets when the port opens) or, from a controller that does not reset,
an answer to `?`; anything else is "not a GRBL device". It then reads the settings (`$$`) and the work offsets
(`$#`). The port is opened exclusively and with HUPCL cleared, so DTR stays up between commands: an Uno resets on the
first open only, and a later command finds it as the last one left it. The table moves only once it is homed: by `$H`
in this session, or, on a board that did not reset when the port opened, when GRBL is Idle with homing enabled
(`$22=1`: after any reset GRBL is locked in Alarm until it is homed, so Idle means homed, or unlocked on purpose with
`$X`). After `$H` the driver makes the homed position 0 of the work coordinates (`G10 L20 P1 X0`, kept in GRBL's
EEPROM; GRBL itself leaves MPos at -$27, the pull-off). With soft limits (`$20=1`) a target outside GRBL's machine
travel, and with hard limits (`$21=1`) a move whose path passes the home switch again, are refused before anything is
sent (GRBL would raise ALARM:2 / ALARM:1): `rig turntable setup` gives the settings a rotary table needs.
A move is `G21 G90 G0 <axis><deg>` then `G4 P0.001`: the first `ok` only means queued, the dwell's `ok` comes once the
motion has finished, and the driver then polls `?` (at most 5 Hz) until the controller is Idle with the axis within
`tolerance_deg` of the target. Every line waits for its `ok`/`error:N`, every wait has a timeout, `ALARM:N` and
`[MSG:Reset to continue]` become TurntableAlarm with how to recover. `hold()` (`!`) and `resume()` (`~`) pause and
continue a move; `stop()` is feed hold then soft reset (position kept); `stop(emergency=True)` is an immediate soft
reset (0x18; GRBL raises ALARM:3 if the table was moving, and it must be homed again).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any

from rig.drivers import grbl
from rig.drivers.grbl_link import MIN_POLL_INTERVAL_S, ControllerReset, GrblLink
from rig.drivers.grbl_setup import SetupCheck, check_rotary_settings
from rig.errors import CaptureAborted, ConfigError, DeviceError, DeviceTimeout, RigError, TurntableAlarm
from rig.protocols import Status

log = logging.getLogger(__name__)


class GrblTurntable:
    """The rotary stage on a GRBL controller, in degrees (the axis configured so that one unit is one degree).

    port: a device (/dev/ttyUSB0, /dev/serial/by-id/...) or a pyserial URL (grbl-emu://, socket://host:port, ...).
    axis: the rotary axis's letter, or "auto": A on a controller that reports four or more axes, else X.
    The constructor connects (DeviceError naming the port when it is not a GRBL 1.1 controller); close() releases.
    """

    def __init__(
        self,
        port: str,
        *,
        baudrate: int = 115200,
        axis: str = "auto",
        tolerance_deg: float = 0.05,
        move_timeout_s: float = 60.0,
        command_timeout_s: float = 2.0,
        banner_timeout_s: float = 3.0,
        poll_interval_s: float = MIN_POLL_INTERVAL_S,
        stop_timeout_s: float = 5.0,
    ):
        auto = axis.strip().lower() == "auto"
        try:
            axis_index = 0 if auto else grbl.axis_index(axis)
        except ValueError as exc:
            raise ConfigError(f"turntable.axis: {exc} (or auto)") from None
        self.port = port
        self.axis = "auto" if auto else axis.strip().upper()
        self.tolerance_deg = tolerance_deg
        self.move_timeout_s = move_timeout_s
        self.command_timeout_s = command_timeout_s
        self.stop_timeout_s = stop_timeout_s
        self._motion_lock = threading.Lock()  # one move or homing worker at a time
        self._homing = False
        self._stops = 0
        self._moving: Status | None = None
        self._link = GrblLink(
            port,
            baudrate,
            axis_index,
            command_timeout_s=command_timeout_s,
            banner_timeout_s=banner_timeout_s,
            poll_interval_s=poll_interval_s,
        )
        self._cond = self._link.cond
        self.settings: dict[int, str] = {}
        try:
            report = self._link.connect(self.axis)
            self.axis = self._link.axis
            self.settings = self._read_settings()
            self._read_offsets()
            if not self._link.banner_seen and report.state == "Idle" and self.settings.get(22) == "1":
                # No reset on this open, homing enabled, and Idle: GRBL is homed (or was unlocked with $X on purpose).
                self._link.homed = True
        except BaseException:
            self._link.close()
            raise

    @classmethod
    def from_section(cls, section: Any) -> GrblTurntable:
        """From rig.config.TurntableSection (port, baudrate, axis, tolerance_deg, move_timeout_s)."""
        return cls(
            section.port,
            baudrate=section.baudrate,
            axis=section.axis,
            tolerance_deg=section.tolerance_deg,
            move_timeout_s=section.move_timeout_s,
        )

    # --- settings and offsets ----------------------------------------------------------------------------------
    def _read_settings(self) -> dict[int, str]:
        """`$$` -> {N: value}; {} when GRBL refuses it (error:8: only while it is moving)."""
        try:
            return grbl.parse_settings(self._link.command(grbl.SETTINGS, self.command_timeout_s))
        except DeviceError as exc:
            if "error:8" not in str(exc):
                raise
            log.warning("turntable on %s: settings not readable now: %s", self.port, exc)
            return {}

    def _read_offsets(self) -> dict[str, tuple[float, ...]]:
        """`$G` and `$#`: the active work system's offset plus G92's, given to the link as the WCO."""
        system = grbl.active_work_system(self._link.command(grbl.PARSER_STATE, self.command_timeout_s))
        parameters = grbl.parse_parameters(self._link.command(grbl.PARAMETERS, self.command_timeout_s))
        if system in parameters:
            g92 = parameters.get("G92", (0.0,) * len(parameters[system]))
            wco = [a + b for a, b in zip(parameters[system], g92, strict=False)]
            if len(wco) > 2 and "TLO" in parameters:
                wco[2] += parameters["TLO"][0]  # GRBL's tool length offset applies to Z
            self._link.set_wco(tuple(wco))
        parameters["active"] = (float(grbl.WORK_SYSTEMS.index(system) + 1),)
        return parameters

    def check_setup(self, steps_per_degree: float | None = None) -> SetupCheck:
        """The board's `$$` settings checked for a rotary table on this axis (rig turntable setup)."""
        self.settings = self._read_settings() or self.settings
        return check_rotary_settings(self.settings, self.axis, steps_per_degree=steps_per_degree)

    def write_settings(self, lines: list[str]) -> dict[int, str]:
        """Send `$N=value` lines (GRBL stores each in EEPROM; only while Idle or in Alarm), then read the settings
        back. DeviceError naming the line GRBL rejected."""
        for line in lines:
            if not line.startswith("$") or "=" not in line:
                raise ConfigError(f"{line!r} is not a GRBL setting line ($N=value)")
            self._link.command(line, self.command_timeout_s)
        self.settings = self._read_settings()
        return self.settings

    def _limit_refusal(self, target: float) -> RigError | None:
        """Why GRBL would alarm on a move to `target` with this board's limits (None: it would not)."""
        index = self._link.axis_index
        settings = self.settings
        with self._cond:
            wco = self._link.wco
            report = self._link.report
        offset = wco[index] if wco is not None and len(wco) > index else 0.0
        try:
            travel = abs(float(settings.get(130 + index, "nan")))
            pull_off = float(settings.get(27, "nan"))
            homing_negative = bool(int(settings.get(23, "0")) & (1 << min(index, 7)))
        except ValueError:
            return None
        setup = "run rig turntable setup to see the settings a rotary table needs"
        if settings.get(20) == "1" and math.isfinite(travel):
            low, high = -travel - offset, 0.0 - offset  # GRBL's machine travel [-$13x, 0] in work coordinates
            if not low - 1e-6 <= target <= high + 1e-6:
                return ConfigError(
                    f"turntable on {self.port}: {target:g} deg is outside GRBL's soft limits on this board "
                    f"($20=1: machine travel -${130 + index}..0, which is {low:.3f}..{high:.3f} deg here); GRBL would "
                    f"stop with ALARM:2. A rotary table needs soft limits off ($20=0): {setup}"
                )
        if settings.get(21) == "1" and report is not None and math.isfinite(travel) and math.isfinite(pull_off):
            here = self._link.axis_position(report)
            switch = (-travel if homing_negative else 0.0) - offset  # where homing found the switch, work coordinates
            low, high = min(here, target), max(here, target)
            k = math.ceil((low - switch) / 360.0)
            if switch + 360.0 * k <= high:
                return ConfigError(
                    f"turntable on {self.port}: the move from {here:.3f} to {target:g} deg passes the home switch "
                    f"(at {switch + 360.0 * k:.3f} deg) with hard limits on ($21=1); GRBL would stop with ALARM:1. A "
                    f"table with one switch needs hard limits off ($21=0): {setup}"
                )
        return None

    # --- rig.protocols.Turntable -------------------------------------------------------------------------------
    @property
    def name(self) -> str:
        return "grbl-turntable"

    @property
    def serial(self) -> Any:
        """The pyserial port object (diagnostics; an emulated port's `.device` is the emulator)."""
        return self._link.serial

    @property
    def homed(self) -> bool:
        return self._link.homed

    def locate(self) -> float:
        """The axis position now, degrees (work coordinates: MPos - WCO); the last known one while GRBL sends no
        status (homing, critical alarm). DeviceError when there is none."""
        position = self.status()["position_deg"]
        if position is None:
            raise DeviceError(f"turntable on {self.port}: no position reported yet")
        return float(position)

    def status(self) -> dict[str, Any]:
        """State (idle, moving, hold, homing, alarm, ...), homed, position_deg, the raw GRBL state, port, firmware,
        the active alarm and recent messages. Reuses a report younger than the poll interval."""
        report: grbl.StatusReport | None = None
        with self._cond:
            quiet = self._link.critical or self._homing or self._link.lost is not None  # GRBL would not answer `?`
        if not quiet:
            try:
                report = self._link.fresh_report()
            except RigError as exc:
                log.warning("turntable status: %s", exc)
        with self._cond:
            report = report or self._link.report
            if self._homing:
                state = "homing"
            elif self._link.critical or (report is not None and report.state == "Alarm"):
                state = "alarm"
            elif self._link.lost is not None:
                state = "disconnected"
            else:
                state = _STATES.get(report.state, report.state.lower()) if report is not None else "unknown"
            return {
                "state": state,
                "homed": self._link.homed,
                "position_deg": None if report is None else self._link.axis_position(report),
                "grbl_state": None if report is None else report.raw[1:].split("|", 1)[0],
                "port": self.port,
                "axis": self.axis,
                "firmware": f"{self._link.flavour} {self._link.version}" if self._link.version else None,
                "alarm": None
                if self._link.alarm is None
                else f"ALARM:{self._link.alarm.code} ({self._link.alarm.text})",
                "messages": list(self._link.messages),
            }

    def home(self) -> Status:
        """Home with `$H` (after a soft reset if a critical alarm needs one); the status completes at 0 deg."""
        status = Status(f"turntable homing on {self.port}", on_cancel=self.stop)
        self._start_worker(status, self._home_worker)
        return status

    def set(self, value: float) -> Status:
        """Move to `value` degrees (absolute). The status completes once the controller is Idle at the target; it
        fails at once with TurntableAlarm if the table is not homed or is in alarm."""
        target = float(value)
        if not math.isfinite(target):
            return _failed(ConfigError(f"turntable target {value!r} is not a finite angle"))
        refusal = self._refusal() or self._limit_refusal(target)
        if refusal is not None:
            return _failed(refusal)
        status = Status(f"turntable move to {target:g} deg", on_cancel=self.stop)
        self._start_worker(status, lambda s: self._move_worker(s, target))
        return status

    def stop(self, emergency: bool = False) -> None:
        """Stop now. Controlled: feed hold `!`, wait for Hold:0, then soft reset (the planner is flushed, the
        position kept, the table stays homed). Emergency: soft reset 0x18 at once (ALARM:3 if it was moving: home
        again)."""
        with self._cond:
            self._stops += 1
            if self._link.lost is not None:
                return
            quiet = self._link.critical or self._homing  # GRBL answers no `?` then, and ignores a feed hold
        if not emergency and not quiet:
            try:
                self._link.write(grbl.FEED_HOLD)
                deadline = time.monotonic() + self.stop_timeout_s
                while time.monotonic() < deadline:
                    report = self._link.query_status(self.command_timeout_s)
                    if report.state in ("Idle", "Alarm") or (report.state == "Hold" and report.substate == 0):
                        break
            except RigError as exc:  # the reset below still stops the table
                log.warning("turntable feed hold on %s: %s", self.port, exc)
        try:
            self._link.soft_reset()
        except RigError as exc:
            log.warning("turntable soft reset on %s: %s", self.port, exc)
        finally:
            self._link.held = False

    # --- feed hold ---------------------------------------------------------------------------------------------------
    def hold(self) -> dict[str, Any]:
        """Feed hold (`!`): decelerate and pause the move in progress; returns the status once it is Hold:0. The move's
        timeout does not run while it is held."""
        self._link.held = True
        self._link.write(grbl.FEED_HOLD)
        deadline = time.monotonic() + self.stop_timeout_s
        while True:
            report = self._link.query_status(self.command_timeout_s)
            if report.state in ("Idle", "Alarm") or (report.state == "Hold" and report.substate == 0):
                return self.status()
            if time.monotonic() > deadline:
                raise DeviceTimeout(
                    f"turntable on {self.port}: feed hold not complete within {self.stop_timeout_s:g} s "
                    f"(last status {report.raw}); use rig turntable stop"
                )

    def resume(self) -> dict[str, Any]:
        """Cycle start (`~`): continue a held move."""
        self._link.write(grbl.CYCLE_START)
        self._link.held = False
        self._link.forget_report()  # the next status must be a fresh report
        return self.status()

    # --- connection --------------------------------------------------------------------------------------------------
    @property
    def version(self) -> str:
        """GRBL's version from its banner ("1.1h"), empty when it connected without one."""
        return self._link.version

    def close(self) -> None:
        """Release the port; waits in progress fail with DeviceError."""
        self._link.close()

    def __enter__(self) -> GrblTurntable:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- workers -----------------------------------------------------------------------------------------------------
    def _refusal(self) -> RigError | None:
        with self._cond:
            if self._link.lost is not None:
                return DeviceError(self._link.lost_message())
            if self._link.critical or (self._link.alarm is not None and not self._link.homed):
                return self._link.alarm_error("")
            if not self._link.homed:
                return TurntableAlarm(
                    f"turntable on {self.port} is not homed; it only moves after homing ($H) in this session: "
                    "home it first (rig turntable home, or rig turntable move DEG --home)"
                )
        return None

    def _start_worker(self, status: Status, work: Any) -> None:
        previous = self._moving
        if previous is not None and not previous.done:
            previous.cancel()  # a new set point replaces the move in progress (cancel stops the table)
        self._moving = status
        with self._cond:
            stops = self._stops

        def run() -> None:
            with self._motion_lock:
                try:
                    if status.done:
                        return
                    work(status)
                except ControllerReset as exc:
                    with self._cond:
                        stopped = self._stops != stops
                    if stopped:
                        status.set_exception(CaptureAborted(f"{status.description} was stopped"))
                    else:
                        self._link.homed = False
                        status.set_exception(
                            DeviceError(
                                f"turntable controller on {self.port} reset unexpectedly during {exc} (power glitch, "
                                "or another program opened the port); home it again (rig turntable home)"
                            )
                        )
                except RigError as exc:
                    with self._cond:  # our own stop: a reset mid-move raises ALARM:3, which is no fault of the table
                        reset_alarm = self._link.alarm is not None and self._link.alarm.code == 3
                        ours = not isinstance(exc, TurntableAlarm) or reset_alarm
                        stopped = self._stops != stops and ours
                    if stopped and not self._link.homed:
                        status.set_exception(
                            CaptureAborted(f"{status.description} was stopped (emergency stop: home the table again)")
                        )
                    elif stopped:
                        status.set_exception(CaptureAborted(f"{status.description} was stopped"))
                    else:
                        status.set_exception(exc)
                except Exception as exc:  # a driver bug: still complete the status so no caller hangs
                    log.exception("turntable worker failed")
                    status.set_exception(DeviceError(f"turntable on {self.port}: {type(exc).__name__}: {exc}"))

        threading.Thread(target=run, name="grbl-turntable", daemon=True).start()

    def _home_worker(self, status: Status) -> None:
        if self._link.critical:
            self._link.soft_reset()
        with self._cond:
            self._homing = True
        try:
            self._link.command(grbl.HOME, self.move_timeout_s, during="homing")
        except DeviceError as exc:
            if "error:5" in str(exc):
                raise DeviceError(
                    f"turntable on {self.port}: homing is disabled on the controller ($22=0); this driver only "
                    "moves a homed table: wire the home switch and enable homing ($22=1)"
                ) from None
            raise
        finally:
            with self._cond:
                self._homing = False
        with self._cond:
            self._link.alarm = None
        self._zero_at_home()
        with self._cond:
            self._link.homed = True
        self._link.forget_report()
        report = self._link.query_status(self.command_timeout_s)
        status.set_finished(self._link.axis_position(report))

    def _zero_at_home(self) -> None:
        """Make the homed position 0 deg of the work coordinates. GRBL leaves MPos at -$27 (the pull-off) after homing
        (0 only in a HOMING_FORCE_SET_ORIGIN build); the G54 offset is kept in EEPROM, so this writes only when the
        offset is not already right (the first homing of a board, or after someone changed it)."""
        parameters = self._read_offsets()
        self._link.forget_report()
        report = self._link.query_status(self.command_timeout_s)
        if abs(self._link.axis_position(report)) <= 0.0005:
            return
        index = self._link.axis_index
        if any(abs(v) > 0 for v in parameters.get("G92", ())) and len(parameters["G92"]) > index:
            self._link.command("G92.1", self.command_timeout_s)  # a G92 offset would hide the work zero
        system = int(parameters["active"][0])
        self._link.command(f"G10 L20 P{system} {self.axis}0", self.command_timeout_s)
        self._read_offsets()

    def _move_worker(self, status: Status, target: float) -> None:
        refusal = self._refusal()
        if refusal is not None:
            raise refusal
        started = time.monotonic()
        during = f"the move to {target:g} deg"
        refusal = self._limit_refusal(target)
        if refusal is not None:
            raise refusal
        self._link.command(grbl.move_command(self.axis, target), self.command_timeout_s, during=during)  # ok: queued
        self._link.command(grbl.dwell_command(), self.move_timeout_s, pausable=True, during=during)  # ok: arrived
        idle_off_target = 0
        while True:
            report = self._link.query_status(self.command_timeout_s)
            position = self._link.axis_position(report)
            if report.state == "Idle" and abs(position - target) <= self.tolerance_deg:
                status.set_finished(position)
                return
            if report.state == "Alarm":
                raise self._link.alarm_error(f"during the move to {target:g} deg")
            if report.state == "Idle":
                idle_off_target += 1
                if idle_off_target >= 3:
                    raise DeviceError(
                        f"turntable on {self.port}: idle at {position:.3f} deg after a move to {target:g} deg, "
                        f"outside the tolerance of {self.tolerance_deg:g} deg; check the axis resolution "
                        f"(${100 + self._link.axis_index} steps per degree) against turntable.tolerance_deg and any "
                        "work offset (G10/G92)"
                    )
            if time.monotonic() - started > self.move_timeout_s and not self._link.held:
                raise DeviceTimeout(
                    f"turntable on {self.port}: move to {target:g} deg not confirmed within "
                    f"{self.move_timeout_s:g} s (last status {report.raw})"
                )


_STATES = {"Idle": "idle", "Run": "moving", "Jog": "moving", "Hold": "hold", "Home": "homing", "Alarm": "alarm"}


def _failed(error: Exception) -> Status:
    status = Status()
    status.set_exception(error)
    return status
