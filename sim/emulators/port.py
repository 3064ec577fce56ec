"""The serial-port side of every emulator: a pyserial `SerialBase` whose far end is an emulated device.

`EmulatedSerial` subclasses are pyserial URL handlers (`serial.serial_for_url("grbl-emu://...")` once
`sim.emulators.register()` has run). Bytes the host writes go to the device's `receive()`; bytes the device emits
queue up for `read()`. A vanished device makes every read and write raise `serial.SerialException`, as an unplugged
USB adapter does. A host baud rate other than the device's turns everything it sends into noise, and what the host
sends is lost, as on a real line.
"""

from __future__ import annotations

import random
import threading
import time
from collections.abc import Callable
from typing import Any, ClassVar
from urllib.parse import parse_qsl, urlsplit

import serial
from serial.serialutil import PortNotOpenError, SerialBase, SerialException

VANISHED = "device reports readiness to read but returned no data (device disconnected or multiple access on port?)"


class EmulatedDevice:
    """The device behind an EmulatedSerial. Subclasses implement `receive()` and emit bytes with `self.emit()`."""

    baudrate: int = 115200

    def __init__(self) -> None:
        self._emit: Callable[[bytes], None] | None = None
        self.vanished = False

    def attach(self, emit: Callable[[bytes], None]) -> None:
        """Called when the host opens the port: `emit(data)` sends bytes to the host."""
        self._emit = emit
        self.on_open()

    def emit(self, data: bytes) -> None:
        if self._emit is not None and not self.vanished:
            self._emit(data)

    def vanish(self) -> None:
        """The device disappears (cable pulled): from now on the port raises SerialException."""
        self.vanished = True

    def on_open(self) -> None:
        """The host opened the port (a real Arduino resets here)."""

    def receive(self, data: bytes) -> None:
        raise NotImplementedError

    def close(self) -> None:
        """The host closed the port; stop any threads."""


class LoopDevice(EmulatedDevice):
    """An EmulatedDevice with a loop thread and the line faults every emulator takes.

    One condition (`_cond`) guards the device's state; `start_loop(now)` (from `on_open`) runs the subclass's `_loop()`
    on a thread until `close()`. The faults, from the URL options (`pop_fault_options`): `lose_ok`, `garble` and
    `vanish` are line triggers (`line_trigger`) the subclass consults per line; `vanish_after_s` is kept by the loop
    with `_vanish_if_due(now)` and `_vanish_wait(now)`. `_send()` emits a line, garbled on request."""

    thread_name = "emulator"

    def __init__(
        self,
        *,
        seed: int = 0,
        lose_ok: str | None = None,
        garble: str | None = None,
        vanish: str | None = None,
        vanish_after_s: float | None = None,
    ) -> None:
        super().__init__()
        self._lose_ok, self._garble, self._vanish = line_trigger(lose_ok), line_trigger(garble), line_trigger(vanish)
        self._vanish_after_s = vanish_after_s
        self._rng = random.Random(seed)
        self._cond = threading.Condition()
        self._running = False
        self._thread: threading.Thread | None = None
        self._opened_at = 0.0

    def start_loop(self, now: float) -> None:
        """The port was opened at `now` (monotonic seconds): start the loop thread."""
        self._opened_at = now
        self._running = True
        self._thread = threading.Thread(target=self._loop, name=self.thread_name, daemon=True)
        self._thread.start()

    def close(self) -> None:
        with self._cond:
            self._running = False
            self._cond.notify_all()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)

    def _loop(self) -> None:
        raise NotImplementedError

    def _send(self, text: str | bytes, garble: bool = False) -> None:
        """One line to the host (CR LF added unless it already ends with LF); `garble`: as noise (CR/LF kept)."""
        data = text.encode("ascii") if isinstance(text, str) else text
        if not data.endswith(b"\n"):
            data += b"\r\n"
        if garble:
            data = bytes(self._rng.randrange(0x80, 0x100) if b not in b"\r\n" else b for b in data)
        self.emit(data)

    def _vanish_if_due(self, now: float) -> None:
        if self._vanish_after_s is not None and now - self._opened_at >= self._vanish_after_s:
            self.vanish()

    def _vanish_wait(self, now: float) -> float | None:
        """Seconds until the `vanish_after_s` fault, None when there is none (or it has happened)."""
        if self._vanish_after_s is None or self.vanished:
            return None
        return self._opened_at + self._vanish_after_s - now


FAULT_OPTIONS = "lose_ok, garble, vanish, vanish_after_s, seed"


def pop_fault_options(options: dict[str, str]) -> dict[str, Any]:
    """The LoopDevice keyword arguments among a URL's options (removed from `options`)."""
    kwargs: dict[str, Any] = {}
    for key in ("lose_ok", "garble", "vanish"):
        if key in options:
            kwargs[key] = options.pop(key)
    value = option_float(options, "vanish_after_s", None)
    if value is not None:
        kwargs["vanish_after_s"] = value
    if "seed" in options:
        kwargs["seed"] = int(options.pop("seed"))
    return kwargs


def parse_options(url: str, scheme: str) -> tuple[str, dict[str, str]]:
    """`scheme://NAME?key=value&...` -> (NAME, {key: value}). SerialException for another scheme."""
    parts = urlsplit(url)
    if parts.scheme.lower() != scheme:
        raise SerialException(f"expected a URL {scheme}://[NAME][?option=value&...], got {url!r}")
    name = (parts.netloc + parts.path).strip("/")
    return name, dict(parse_qsl(parts.query, keep_blank_values=True))


class EmulatedSerial(SerialBase):
    """A pyserial port connected to an EmulatedDevice (built by `make_device` from the URL's options)."""

    scheme: ClassVar[str] = ""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.device: EmulatedDevice | None = None
        self._buffer = bytearray()
        self._ready = threading.Condition()
        self._noise = random.Random(0)
        super().__init__(*args, **kwargs)

    # --- what subclasses provide ---------------------------------------------------------------------------------
    def make_device(self, name: str, options: dict[str, str]) -> EmulatedDevice:
        raise NotImplementedError

    # --- pyserial's SerialBase interface ---------------------------------------------------------------------------
    def open(self) -> None:
        if self.is_open:
            raise SerialException("Port is already open.")
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        name, options = parse_options(self.portstr, self.scheme)
        try:
            self.device = self.make_device(name, options)
        except (KeyError, ValueError) as exc:
            raise SerialException(f"{self.portstr}: bad emulator option: {exc}") from None
        self._buffer.clear()
        self.is_open = True
        self.device.attach(self._from_device)

    def close(self) -> None:
        if self.is_open:
            self.is_open = False
            if self.device is not None:
                self.device.close()
            with self._ready:
                self._ready.notify_all()
        super().close()

    def _reconfigure_port(self, *args: Any, **kwargs: Any) -> None:
        """Settings changes take effect at once; only the baud rate matters (a mismatch garbles the line)."""

    def _from_device(self, data: bytes) -> None:
        if self.device is not None and self._baudrate != self.device.baudrate:
            data = bytes(self._noise.choice(range(0x80, 0x100)) if b not in b"\r\n" else b for b in data)
        with self._ready:
            self._buffer += data
            self._ready.notify_all()

    def _check(self) -> EmulatedDevice:
        if not self.is_open or self.device is None:
            raise PortNotOpenError()
        if self.device.vanished:
            raise SerialException(VANISHED)
        return self.device

    @property
    def in_waiting(self) -> int:
        self._check()
        with self._ready:
            return len(self._buffer)

    def read(self, size: int = 1) -> bytes:
        """Up to `size` bytes: blocks until they arrived or the port's timeout passed (None: forever, 0: no wait)."""
        self._check()
        deadline = None if self._timeout is None else time.monotonic() + self._timeout
        with self._ready:
            while len(self._buffer) < size:
                self._check()
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    break
                self._ready.wait(remaining if remaining is not None else 0.1)
            self._check()
            data = bytes(self._buffer[:size])
            del self._buffer[:size]
        return data

    def write(self, data: bytes) -> int:
        device = self._check()
        data = serial.to_bytes(data)
        if self._baudrate == device.baudrate:
            device.receive(data)
        return len(data)

    def flush(self) -> None:
        if self.is_open:
            self._check()

    def reset_input_buffer(self) -> None:
        self._check()
        with self._ready:
            self._buffer.clear()

    def reset_output_buffer(self) -> None:
        self._check()

    def cancel_read(self) -> None:
        with self._ready:
            self._ready.notify_all()

    def _update_break_state(self) -> None:
        pass

    def _update_rts_state(self) -> None:
        pass

    def _update_dtr_state(self) -> None:
        pass

    @property
    def cts(self) -> bool:
        return True

    @property
    def dsr(self) -> bool:
        return True

    @property
    def ri(self) -> bool:
        return False

    @property
    def cd(self) -> bool:
        return True


def line_trigger(spec: str | None) -> Callable[[int, str], bool]:
    """A fault trigger from a URL option: an integer N fires on the N-th line received (1-based), any other text on
    the first line that starts with it (case-insensitive, spaces ignored). Each trigger fires once."""
    if spec is None or spec == "":
        return lambda index, line: False
    fired = [False]
    if spec.isdigit():
        number = int(spec)

        def by_index(index: int, line: str) -> bool:
            if fired[0] or index != number:
                return False
            fired[0] = True
            return True

        return by_index
    prefix = spec.replace(" ", "").upper()

    def by_prefix(index: int, line: str) -> bool:
        if fired[0] or not line.replace(" ", "").upper().startswith(prefix):
            return False
        fired[0] = True
        return True

    return by_prefix


def option_float(options: dict[str, str], key: str, default: float | None) -> float | None:
    value = options.pop(key, None)
    return default if value is None or value == "" else float(value)


def option_bool(options: dict[str, str], key: str, default: bool) -> bool:
    value = options.pop(key, None)
    if value is None:
        return default
    if value.lower() in ("1", "true", "yes", "on", ""):
        return True
    if value.lower() in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"{key}={value!r}: use 1 or 0")


def reject_unknown(options: dict[str, str], known: str) -> None:
    if options:
        raise ValueError(f"unknown option(s) {', '.join(sorted(options))}; known: {known}")
