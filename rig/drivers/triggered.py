"""Cameras on the trigger board: each frame of a camera that takes the board's pulse tagged with that pulse.

`TriggerSession` owns the board (rig.drivers.trigger.TriggerBoard) during captures: it is armed (WIDTH, RATE, ARM)
when the first wrapped camera is staged and stopped when the last one is unstaged (the runner unstages in every
outcome: done, failed, aborted). While armed, a thread collects the board's pulse reports, fits the board's clock to
the host's (`trigger_sync.fit_board_clock`, on the last `HISTORY` reports) and decides each delivered frame:

- matched: the pulse whose rising edge, on the host's clock, lies `delay` before the frame's timestamp within the
  tolerance (`trigger_sync.match_frames`); each pulse tags at most one frame of a view. The frame's metadata (which
  the store copies into the view's manifest entry) gets `trigger_pulse_id`, `trigger_board_time_us`,
  `trigger_host_time_ns` (the edge on the host's monotonic clock), `trigger_error_ns` (frame - delay - edge),
  `trigger_delay_ns`, and `sync: "hardware trigger"`. A pulse whose report was lost (a gap in the ids) still tags its
  frame: its board time is interpolated from its neighbours (the train's pulses are exact on the board's clock) and
  `trigger_pulse_inferred: true` says so.
- unmatched: no pulse within the tolerance once the reports have passed the frame's window (or `REPORT_WAIT_S`
  after it): `trigger_unmatched: true` and `trigger_reason`.

The delay from pulse to frame timestamp is `[trigger] delay_us`, or, when that is unset, measured once per session
from its first frames (`trigger_sync.estimate_delay_ns`, pooled over the triggered views: it is found modulo the
pulse period, so set `delay_us` for cameras whose delay exceeds a period). `TriggeredCamera` wraps one camera and
implements rig.protocols.Camera; cameras not in `[trigger] views` are not wrapped (they free-run on the software
sync).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from rig.drivers.trigger import WIDTH_RANGE_US, Pulse, TriggerBoard
from rig.drivers.trigger_sync import (
    BoardClockFit,
    estimate_delay_ns,
    fit_board_clock,
    frame_trigger_metadata,
    match_frames,
    pulse_host_times_ns,
)
from rig.errors import ConfigError, DeviceError, RigError
from rig.protocols import Camera, Status
from rig.types import CameraId, Frame

log = logging.getLogger(__name__)

HARDWARE_TRIGGER = "hardware trigger"
HISTORY = 512  # pulse reports kept for the clock fit and the matching (17 s at 30 Hz)
REPORT_WAIT_S = 0.25  # how long after a frame's window closes its pulse's report may still arrive
ESTIMATE_FRAMES = 8  # frames pooled to measure the delay when delay_us is unset ...
ESTIMATE_WAIT_S = 0.3  # ... or what arrived this long after the first of them
FIT_WINDOWS, FIT_REPORTS, FIT_WINDOW_US = 8, 10, 250_000  # at most 8 windows, each >= 10 reports and >= 0.25 s
_POLL_S = 0.005


@dataclass(frozen=True)
class TriggerSettings:
    """What the session arms the board with: rate_hz, width_us; delay_ns None: measured; tolerance_ns under half the
    period."""

    rate_hz: float
    width_us: int
    delay_ns: int | None
    tolerance_ns: int

    @property
    def period_ns(self) -> int:
        return round(1e9 / self.rate_hz)

    @classmethod
    def from_section(cls, section: Any, fps: float) -> TriggerSettings:
        """From a `[trigger]` section (rig.config.TriggerSection) and `cameras.fps` (the rate when rate_hz is unset).
        ConfigError when the tolerance is not under half the period (a frame could match its neighbour's pulse)."""
        rate = float(section.rate_hz if section.rate_hz is not None else fps)
        if not 0.1 <= rate <= 1000.0:
            raise ConfigError(
                f"trigger rate {rate:g} Hz (trigger.rate_hz, else cameras.fps) is outside the board's 0.1..1000 Hz; "
                "set trigger.rate_hz"
            )
        period_ns = 1e9 / rate
        tolerance = period_ns / 4 if section.tolerance_us is None else float(section.tolerance_us) * 1000.0
        if tolerance >= period_ns / 2:
            raise ConfigError(
                f"trigger.tolerance_us = {tolerance / 1000:g} us is not under half the pulse period "
                f"({period_ns / 2000:g} us at {rate:g} Hz): a frame could match its neighbour's pulse; lower it"
            )
        delay = None if section.delay_us is None else round(float(section.delay_us) * 1000.0)
        return cls(rate, int(section.width_us), delay, round(tolerance))


@dataclass
class _Pending:
    view: CameraId
    frame: Frame
    status: Status
    arrived_ns: int


class TriggerSession:
    """The board shared by the wrapped cameras of one rig (thread-safe). `acquire()` / `release()` count the staged
    cameras: the first arms the board, the last stops it. `close()` stops it if armed and closes the port."""

    def __init__(self, board: TriggerBoard, settings: TriggerSettings, views: Iterable[CameraId] = ()):
        self.board = board
        self.settings = settings
        self.views = frozenset(views)  # the wrapped cameras' views (how many frames to pool for the delay)
        self._lock = threading.Condition()
        self._staged = 0
        self._armed = False
        self._thread: threading.Thread | None = None
        self._running = False
        self._pulses: list[Pulse] = []  # reported (host_time_ns > 0) and inferred (host_time_ns == 0), by id
        self._inferred: set[int] = set()
        self._fit: BoardClockFit | None = None
        self._fit_times: np.ndarray = np.zeros(0, dtype=np.int64)
        self._pending: list[_Pending] = []
        self._taken: dict[CameraId, set[int]] = {}
        self._delay_ns: int | None = settings.delay_ns
        self.frames_matched = 0
        self.frames_unmatched = 0

    # --- staging ----------------------------------------------------------------------------------------------------
    def acquire(self) -> None:
        """One more camera staged; the first arms the board (stopping a train left running first)."""
        with self._lock:
            self._staged += 1
            if self._armed:
                return
            try:
                if self.board.status().state == "armed":
                    self.board.stop()
                self.board.drain()
                # The board checks the width against the rate it has: the shortest width first, so both orders pass.
                self.board.set_width(WIDTH_RANGE_US[0])
                self.board.set_rate(self.settings.rate_hz)
                self.board.set_width(self.settings.width_us)
                self.board.arm()
            except BaseException:
                self._staged -= 1
                raise
            self._armed = True
            self._pulses, self._inferred, self._fit, self._taken = [], set(), None, {}
            self._delay_ns = self.settings.delay_ns
            self._running = True
            self._thread = threading.Thread(target=self._collect, name="trigger-session", daemon=True)
            self._thread.start()
            log.info("trigger board on %s armed at %g Hz", self.board.port, self.settings.rate_hz)

    def release(self) -> None:
        """One camera unstaged; the last stops the board (every pulse that fired is then reported) and decides the
        frames still waiting. DeviceError when the board does not confirm the stop (the frames are decided anyway)."""
        with self._lock:
            self._staged = max(self._staged - 1, 0)
            if self._staged or not self._armed:
                return
        self._stop_train()

    def _stop_train(self) -> None:
        with self._lock:
            self._armed = False
            self._running = False
            self._lock.notify_all()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=2.0)
        try:
            self.board.stop()
        finally:
            with self._lock:
                self._take(self.board.drain())
                self._decide(final=True)
            log.info("trigger board on %s stopped", self.board.port)

    @property
    def armed(self) -> bool:
        return self._armed

    def close(self) -> None:
        """Stop the board if a session is still armed, and close its port."""
        try:
            if self._armed:
                self._staged = 0
                self._stop_train()
        except RigError as exc:
            log.warning("stopping the trigger board on %s failed: %s", self.board.port, exc)
        finally:
            self.board.close()

    def describe(self) -> dict[str, Any]:
        """The camera settings' `sync` entry of a triggered view (no board I/O)."""
        delay = self.settings.delay_ns
        return {
            "kind": HARDWARE_TRIGGER,
            "board": self.board.port,
            "firmware": f"LFTRIG {self.board.version}",
            "rate_hz": self.settings.rate_hz,
            "width_us": self.settings.width_us,
            "delay_us": "measured per capture" if delay is None else delay / 1000.0,
            "tolerance_us": self.settings.tolerance_ns / 1000.0,
        }

    # --- frames -----------------------------------------------------------------------------------------------------
    def submit(self, view: CameraId, frame: Frame, status: Status) -> None:
        """A wrapped camera delivered `frame`: `status` completes with it tagged (or flagged unmatched)."""
        with self._lock:
            if not self._armed:
                status.set_finished(_unmatched(frame, "the trigger board was not armed when the frame arrived"))
                self.frames_unmatched += 1
                return
            self._pending.append(_Pending(view, frame, status, time.monotonic_ns()))
            self._lock.notify_all()

    def _collect(self) -> None:
        while True:
            with self._lock:
                if not self._running:
                    return
                try:
                    self._take(self.board.drain())
                    self._decide(final=False)
                except Exception:  # a bug here must not leave frames waiting forever
                    log.exception("the trigger session failed; frames are flagged unmatched")
                    self._fail_pending("the trigger session failed (see the log)")
                self._lock.wait(_POLL_S)

    def _take(self, reports: Iterable[Pulse]) -> None:
        """Add reported pulses (under the lock): ids restarted (a board reset) start the history again; a gap is
        filled with interpolated pulses."""
        changed = False
        for pulse in reports:
            if self._pulses and pulse.id <= self._pulses[-1].id:
                log.warning("trigger board on %s restarted its pulse ids (reset?)", self.board.port)
                self._pulses, self._inferred, self._taken = [], set(), {}
            if self._pulses and pulse.id > self._pulses[-1].id + 1:
                last = self._pulses[-1]
                step = (pulse.board_time_us - last.board_time_us) / (pulse.id - last.id)
                for missing in range(last.id + 1, pulse.id):
                    self._pulses.append(Pulse(missing, round(last.board_time_us + step * (missing - last.id)), 0))
                    self._inferred.add(missing)
            self._pulses.append(pulse)
            changed = True
        if len(self._pulses) > HISTORY:
            del self._pulses[: len(self._pulses) - HISTORY]
        if changed:
            reported = [p for p in self._pulses if p.id not in self._inferred]
            span_us = reported[-1].board_time_us - reported[0].board_time_us if reported else 0
            if len(reported) >= 2 and span_us > 0:
                # Each window's fastest report must be a fast one: a few windows while the history is short (a line
                # through late minima extrapolates to the newest pulse milliseconds off), one while it is shorter
                # than half a second (the drift then taken as zero: 50 ppm is 25 us there).
                windows = max(1, min(FIT_WINDOWS, len(reported) // FIT_REPORTS, span_us // FIT_WINDOW_US))
                self._fit = fit_board_clock(reported, windows=windows)
                self._fit_times = pulse_host_times_ns(self._fit, self._pulses)
            else:  # too few reports since the (re)start: no clock yet
                self._fit, self._fit_times = None, np.zeros(0, dtype=np.int64)

    def _decide(self, final: bool) -> None:
        """Complete the pending frames that can be decided (all of them when `final`), under the lock."""
        if not self._pending:
            return
        now = time.monotonic_ns()
        if self._fit is None:
            if final or now - self._pending[0].arrived_ns > (ESTIMATE_WAIT_S + REPORT_WAIT_S) * 1e9:
                self._fail_pending("fewer than two pulses were reported: the board's clock could not be fitted")
            return
        if self._delay_ns is None and not self._measure_delay(now, final):
            return
        assert self._delay_ns is not None
        tolerance = self.settings.tolerance_ns
        latest = int(self._fit_times[-1])
        still: list[_Pending] = []
        for item in self._pending:
            expected = int(item.frame.timestamp_ns) - self._delay_ns
            found = match_frames(
                [item.frame.timestamp_ns], self._fit_times, tolerance_ns=tolerance, delay_ns=self._delay_ns
            )
            if found.matches:
                match = found.matches[0]
                pulse = self._pulses[match.pulse]
                taken = self._taken.setdefault(item.view, set())
                if pulse.id in taken:
                    self._finish(item, _unmatched(item.frame, f"pulse {pulse.id} already tagged a frame of this view"))
                else:
                    taken.add(pulse.id)
                    self._finish(
                        item, self._tagged(item.frame, pulse, match.error_ns, int(self._fit_times[match.pulse]))
                    )
                continue
            window_closed = latest >= expected + tolerance  # a later pulse is reported: none will come for this one
            if final or window_closed or now > max(item.arrived_ns, expected + tolerance) + REPORT_WAIT_S * 1e9:
                self._finish(item, _unmatched(item.frame, f"no trigger pulse within {tolerance / 1e6:g} ms"))
                continue
            still.append(item)
        self._pending = still

    def _measure_delay(self, now: int, final: bool) -> bool:
        """Measure the delay from the pending frames once enough arrived (or waited long enough); True when known."""
        enough = min(max(len(self.views), 1), ESTIMATE_FRAMES)
        waited = now - self._pending[0].arrived_ns > ESTIMATE_WAIT_S * 1e9
        if len(self._pending) < enough and not waited and not final:
            return False
        frames = [p.frame.timestamp_ns for p in self._pending[:ESTIMATE_FRAMES]]
        self._delay_ns = estimate_delay_ns(frames, self._fit_times, self.settings.period_ns)
        log.info(
            "trigger delay measured from %d frame(s): %.3f ms (set trigger.delay_us to fix it)",
            len(frames),
            self._delay_ns / 1e6,
        )
        return True

    def _tagged(self, frame: Frame, pulse: Pulse, error_ns: int, host_ns: int) -> Frame:
        metadata = {
            **frame.metadata,
            **frame_trigger_metadata(pulse, error_ns),
            "trigger_host_time_ns": host_ns,
            "trigger_delay_ns": self._delay_ns,
            "sync": HARDWARE_TRIGGER,
        }
        if pulse.id in self._inferred:
            metadata["trigger_pulse_inferred"] = True
        self.frames_matched += 1
        return replace(frame, metadata=metadata)

    def _finish(self, item: _Pending, frame: Frame) -> None:
        if frame.metadata.get("trigger_unmatched"):
            self.frames_unmatched += 1
            log.warning("camera %s frame %d: %s", item.view, frame.sequence, frame.metadata["trigger_reason"])
        item.status.set_finished(frame)

    def _fail_pending(self, reason: str) -> None:
        pending, self._pending = self._pending, []
        for item in pending:
            self._finish(item, _unmatched(item.frame, reason))


def _unmatched(frame: Frame, reason: str) -> Frame:
    return replace(frame, metadata={**frame.metadata, "trigger_unmatched": True, "trigger_reason": reason})


class TriggeredCamera:
    """A camera whose trigger input takes the board's pulse (rig.protocols.Camera): staging it arms the session's
    board, unstaging it stops it (the last one), and every frame it delivers is tagged with its pulse."""

    def __init__(self, camera: Camera, session: TriggerSession):
        self.camera = camera
        self.session = session
        self._last: Frame | None = None

    @property
    def name(self) -> str:
        return self.camera.name

    @property
    def camera_id(self) -> CameraId:
        return self.camera.camera_id

    def stage(self) -> None:
        self.camera.stage()
        try:
            self.session.acquire()
        except BaseException:
            self.camera.unstage()
            raise

    def unstage(self) -> None:
        try:
            self.session.release()
        finally:
            self.camera.unstage()

    def trigger(self) -> Status:
        inner = self.camera.trigger()
        status = Status(f"camera {self.camera_id} frame tagged with its trigger pulse", on_cancel=inner.cancel)

        def delivered(done: Status) -> None:
            if done.success:
                self.session.submit(self.camera_id, done.wait(0), status)
            else:
                status.set_exception(done.exception() or DeviceError(f"camera {self.camera_id}: trigger failed"))

        inner.add_callback(delivered)
        status.add_callback(self._remember)
        return status

    def read(self) -> Frame:
        if self._last is None:
            raise DeviceError(f"camera {self.camera_id}: read() before any frame was delivered")
        return self._last

    def read_configuration(self) -> dict[str, Any]:
        return {**self.camera.read_configuration(), "sync": self.session.describe()}

    def _remember(self, status: Status) -> None:
        if status.success:
            self._last = status.wait(0)


def wrap_triggered_cameras(
    cameras: Mapping[CameraId, Camera], board: TriggerBoard, section: Any, fps: float
) -> tuple[dict[CameraId, Camera], TriggerSession]:
    """The rig's cameras with those of `section.views` (a rig.config.TriggerSection) wrapped on one TriggerSession of
    `board`; the others unchanged. ConfigError naming a trigger view that has no camera."""
    views = [CameraId.parse(name) for name in section.views]
    absent = [str(view) for view in views if view not in cameras]
    if absent:
        raise ConfigError(
            f"trigger.views names {', '.join(absent)}, which the rig has no camera for; remove them from "
            "trigger.views or connect those cameras"
        )
    session = TriggerSession(board, TriggerSettings.from_section(section, fps), views)
    wrapped: dict[CameraId, Camera] = dict(cameras)
    for view in views:
        wrapped[view] = TriggeredCamera(cameras[view], session)
    return wrapped, session
