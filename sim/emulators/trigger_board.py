"""A byte-level LFTRIG/1 trigger board behind a pyserial URL: `trigger-emu://[NAME][?option=value&...]`.

The protocol is defined in rig/drivers/trigger.py (and docs/drivers-trigger.md) and implemented by the firmware in
firmware/trigger/; this emulator writes the same bytes independently and answers as the firmware does (checked by
tests/firmware/test_trigger_firmware.py). Pulses of an armed train fire at t_arm + k / rate on the board's clock
(microseconds since reset, running `drift_ppm` fast against the host's monotonic clock); the pulses due at one moment
are reported together, as the firmware batches them: `P <id> <board_time_us>[ <dt_us> ...]` (up to 8 a line).

URL options: baud=115200, boot_s=0 (delay before the banner), drift_ppm=0, mute=1 (never answers), seed=0,
hold_s=S (the link holds the pulse reports for S seconds after each ARM, then delivers them at once, in order: what
a busy host, or simavr's UART under load, does to the first reports of a train), and the faults (each fires once;
LINE is a 1-based line count or a prefix such as ARM): drop=N (the report of pulse N is lost; the pulse itself
fired), lose_ok=LINE, garble=LINE, vanish=LINE, vanish_after_s=S.
"""

from __future__ import annotations

import itertools
import time
from typing import Any

from sim.emulators.port import (
    EmulatedSerial,
    LoopDevice,
    option_bool,
    option_float,
    pop_fault_options,
    reject_unknown,
)

OPTIONS = "baud, boot_s, drift_ppm, mute, seed, hold_s, drop, lose_ok, garble, vanish, vanish_after_s"
BATCH_MAX = 8  # pulses per report line, as the firmware
WIDTH_RANGE_US = (100, 100_000)
GAP_MIN_US = 50  # the low time a train keeps between pulses: width <= period - this
PULSE_DELAY_US = 50  # from a PULSE command to its rising edge


class TriggerBoardEmulator(LoopDevice):
    """The emulated board: a loop thread fires the train's pulses; lines are answered as they arrive."""

    thread_name = "trigger-emulator"

    def __init__(
        self,
        *,
        baudrate: int = 115200,
        boot_s: float = 0.0,
        drift_ppm: float = 0.0,
        mute: bool = False,
        seed: int = 0,
        hold_s: float = 0.0,
        drop: set[int] | None = None,
        lose_ok: str | None = None,
        garble: str | None = None,
        vanish: str | None = None,
        vanish_after_s: float | None = None,
    ):
        super().__init__(seed=seed, lose_ok=lose_ok, garble=garble, vanish=vanish, vanish_after_s=vanish_after_s)
        self.baudrate = baudrate
        self.boot_s, self.drift_ppm, self.mute = boot_s, drift_ppm, mute
        self.drop = set(drop or ())
        self.hold_s = hold_s
        self._held: list[str] = []  # report lines the link holds until _hold_until
        self._hold_until = 0.0
        self._rx = bytearray()
        self.lines_received = 0
        self.fired: list[tuple[int, int]] = []  # (id, board_time_us) of every pulse that fired, for tests
        self._reset_state(time.monotonic())

    def _reset_state(self, now: float) -> None:
        self._epoch = now  # board clock zero (host monotonic seconds)
        self.rate_hz = 30.0
        self.width_us = 100
        self.armed = False
        self._armed_at_us = 0
        self._train_k = 0
        self.next_id = 1

    def board_us(self, now: float) -> int:
        return int((now - self._epoch) * 1e6 * (1.0 + self.drift_ppm * 1e-6))

    def _host_time(self, board_us: float) -> float:
        return self._epoch + board_us / 1e6 / (1.0 + self.drift_ppm * 1e-6)

    # --- host side ---------------------------------------------------------------------------------------------
    def on_open(self) -> None:
        now = time.monotonic()
        self._booted_at = now + self.boot_s
        self._booted = False
        self.start_loop(now)

    def receive(self, data: bytes) -> None:
        with self._cond:
            now = time.monotonic()
            if self.mute or self.vanished or not self._booted:
                return
            self._fire_due(now)
            for byte in data:
                if byte in b"\r\n":
                    if self._rx:
                        line = self._rx.decode("ascii", "replace")
                        self._rx.clear()
                        self._handle(line, now)
                else:
                    self._rx.append(byte)
            self._cond.notify_all()

    # --- output ------------------------------------------------------------------------------------------------
    def _boot(self, now: float) -> None:
        self._reset_state(now)
        self._send("LFTRIG 1.0")

    # --- time ----------------------------------------------------------------------------------------------------
    def _loop(self) -> None:
        with self._cond:
            while self._running:
                now = time.monotonic()
                self._vanish_if_due(now)
                if not self._booted and now >= self._booted_at and not self.mute:
                    self._booted = True
                    self._boot(now)
                self._fire_due(now)
                self._release_held(now)
                waits = []
                if self._held:
                    waits.append(self._hold_until - now)
                if self.armed:
                    waits.append(self._host_time(self._next_train_us()) - now)
                if not self._booted and not self.mute:
                    waits.append(self._booted_at - now)
                vanish_wait = self._vanish_wait(now)
                if vanish_wait is not None:
                    waits.append(vanish_wait)
                self._cond.wait(max(min(waits), 0.0002) if waits else None)

    def _next_train_us(self) -> float:
        return self._armed_at_us + (self._train_k + 1) * 1e6 / self.rate_hz

    def _fire_due(self, now: float) -> None:
        due = []
        while self.armed and self._host_time(self._next_train_us()) <= now:
            self._train_k += 1
            due.append(int(self._next_train_us() - 1e6 / self.rate_hz))  # the firmware's floor of its ticks
        self._fire(due)

    def _fire(self, board_times_us: list[int]) -> None:
        """Pulses at these board times: recorded, and reported in batches (a dropped report ends a batch)."""
        batch: list[tuple[int, int]] = []
        for board_time_us in board_times_us:
            pulse_id = self.next_id
            self.next_id += 1
            self.fired.append((pulse_id, board_time_us))
            if pulse_id in self.drop:
                self._report(batch)
                batch = []
                continue
            batch.append((pulse_id, board_time_us))
            if len(batch) == BATCH_MAX:
                self._report(batch)
                batch = []
        self._report(batch)

    def _report(self, batch: list[tuple[int, int]]) -> None:
        if batch:
            steps = [f" {b - a}" for (_, a), (_, b) in itertools.pairwise(batch)]
            line = f"P {batch[0][0]} {batch[0][1]}{''.join(steps)}"
            if time.monotonic() < self._hold_until:
                self._held.append(line)
            else:
                self._release_held(time.monotonic())
                self._send(line)

    def _release_held(self, now: float) -> None:
        if self._held and now >= self._hold_until:
            held, self._held = self._held, []
            for line in held:
                self._send(line)

    # --- lines ---------------------------------------------------------------------------------------------------
    def _handle(self, raw: str, now: float) -> None:
        self.lines_received += 1
        index = self.lines_received
        if self._vanish(index, raw):
            self.vanish()
            return
        lose, garble = self._lose_ok(index, raw), self._garble(index, raw)

        def answer(text: str) -> None:
            if not lose:
                self._send(text, garble)

        words = raw.strip().split()
        command, args = (words[0], words[1:]) if words else ("", [])
        if len(raw) > 64:
            return answer("ERR 4 line too long")
        if command not in ("?", "RATE", "WIDTH", "ARM", "STOP", "PULSE", "RESET"):
            return answer("ERR 1 unknown command")
        if command in ("RATE", "WIDTH"):
            value = _thousandths(args[0]) if len(args) == 1 else None
            if self.armed:
                return answer("ERR 3 busy (armed)")
            if value is None:
                return answer("ERR 2 bad value")
            if command == "RATE":
                if not 100 <= value <= 1_000_000 or self.width_us + GAP_MIN_US > 1e9 // value:
                    return answer("ERR 2 bad value")
                self.rate_hz = value / 1000
            else:
                width, fraction = divmod(value, 1000)
                low, high = WIDTH_RANGE_US
                if fraction or not low <= width <= high or width + GAP_MIN_US > 1e9 // round(self.rate_hz * 1000):
                    return answer("ERR 2 bad value")
                self.width_us = width
            return answer("OK")
        if args:
            return answer("ERR 2 bad value")
        if command == "?":
            state = "armed" if self.armed else "idle"
            self._send(f"S {state} {self.rate_hz:.3f} {self.width_us} {self.next_id} {self.board_us(now)}")
            return answer("OK")
        if command == "ARM":
            if not self.armed:
                self.armed, self._armed_at_us, self._train_k = True, self.board_us(now), 0
                self._hold_until = now + self.hold_s
            return answer("OK")
        if command == "STOP":
            self.armed = False
            return answer("OK")
        if command == "PULSE":
            if self.armed:
                return answer("ERR 3 busy (armed)")
            answer("OK")
            self._fire([self.board_us(now) + PULSE_DELAY_US])
            return None
        self._boot(now)  # RESET
        return None


def _thousandths(text: str) -> int | None:
    """ "30", "0.5", "30.000" -> the value in thousandths, as the firmware parses it (at most 3 decimals); else None."""
    whole, _, decimals = text.partition(".")
    if not (whole + decimals).isdigit() or not whole + decimals or len(decimals) > 3:
        return None
    return int(whole or "0") * 1000 + int((decimals + "000")[:3])


class TriggerBoardSerial(EmulatedSerial):
    """pyserial URL handler for `trigger-emu://`: a fresh emulated board behind every opened port."""

    scheme = "trigger-emu"

    def make_device(self, name: str, options: dict[str, str]) -> TriggerBoardEmulator:
        kwargs: dict[str, Any] = pop_fault_options(options)
        for key in ("boot_s", "drift_ppm", "hold_s"):
            value = option_float(options, key, None)
            if value is not None:
                kwargs[key] = value
        if "mute" in options:
            kwargs["mute"] = option_bool(options, "mute", True)
        if "baud" in options:
            kwargs["baudrate"] = int(options.pop("baud"))
        if "drop" in options:
            kwargs["drop"] = {int(v) for v in options.pop("drop").split(",") if v}
        reject_unknown(options, OPTIONS)
        return TriggerBoardEmulator(**kwargs)


Serial = TriggerBoardSerial  # the name pyserial's URL mechanism looks up
