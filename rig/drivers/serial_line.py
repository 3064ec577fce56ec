"""A line-oriented serial link: a pyserial port (any `serial.serial_for_url` URL) with a reader thread.

The reader splits what arrives into lines (LF-terminated, CR stripped) and hands each to a callback with the
monotonic time it was read; writes are serialised by a lock, so realtime bytes and command lines from different
threads never interleave inside one write. A port that fails (unplugged: pyserial raises SerialException) is
reported once through `on_lost`, and every later write raises DeviceError naming the port.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from rig.errors import ConfigError, DeviceError

log = logging.getLogger(__name__)
_READ_TIMEOUT_S = 0.02
_SAMPLE_BYTES = 120


def open_serial(url: str, baudrate: int, what: str, *, keep_dtr: bool = False) -> Any:
    """Open `url` (a device path such as /dev/ttyUSB0, or a pyserial URL such as loop:// or grbl-emu://) at
    `baudrate`, 8N1, exclusively (a second program opening the port would reset an Arduino mid-move: it gets "busy").
    `keep_dtr`: clear the terminal's HUPCL flag, so that DTR stays up when the port is closed and the next open does
    not reset a board that resets on DTR (an Uno); the first open after plugging in still does.
    ConfigError for an unknown URL scheme, DeviceError (with what to do) when it cannot be opened."""
    import serial

    try:
        port = serial.serial_for_url(url, baudrate=baudrate, timeout=_READ_TIMEOUT_S, write_timeout=2.0, exclusive=True)
    except ValueError as exc:
        raise ConfigError(f"{what} port {url!r}: {exc}; use a device path (/dev/ttyUSB0) or a pyserial URL") from None
    except serial.SerialException as exc:
        text = str(exc)
        if "No such file" in text or "Errno 2" in text:
            hint = "is it plugged in and powered? `ls /dev/serial/by-id/` lists the serial devices"
        elif "Permission denied" in text or "Errno 13" in text:
            hint = "add your user to the dialout group (sudo usermod -aG dialout $USER, then log in again)"
        elif "busy" in text.lower() or "Errno 16" in text or "exclusively lock" in text or "Errno 11" in text:
            hint = "another program (another rig command, the rig daemon, a terminal) has the port open; close it"
        else:
            hint = "check the port name and the cable"
        raise DeviceError(f"{what} port {url!r} could not be opened ({text}); {hint}") from None
    if keep_dtr:
        _clear_hupcl(port)
    return port


def _clear_hupcl(port: Any) -> None:
    """Clear HUPCL on a real terminal device (a no-op for URL handlers, which have no file descriptor)."""
    fd = getattr(port, "fd", None)
    if not isinstance(fd, int):
        return
    import termios

    try:
        attributes = termios.tcgetattr(fd)
        if attributes[2] & termios.HUPCL:
            attributes[2] &= ~termios.HUPCL
            termios.tcsetattr(fd, termios.TCSANOW, attributes)
    except termios.error as exc:
        log.debug("clearing HUPCL on fd %d failed: %s", fd, exc)


class LineLink:
    """One open serial port with a reader thread. `on_line(line, host_time_ns)` runs on the reader thread for every
    complete line (bytes without CR/LF); `on_lost(error)` once when the port fails."""

    def __init__(
        self,
        url: str,
        baudrate: int,
        on_line: Callable[[bytes, int], None],
        on_lost: Callable[[Exception], None],
        what: str = "serial",
        keep_dtr: bool = False,
    ):
        self.url = url
        self.what = what
        self.serial = open_serial(url, baudrate, what, keep_dtr=keep_dtr)
        self._on_line = on_line
        self._on_lost = on_lost
        self._write_lock = threading.Lock()
        self._closing = threading.Event()
        self._partial = bytearray()
        self.received = bytearray()  # the first bytes that arrived, for "not the expected device" messages
        self.lost: Exception | None = None
        self._thread = threading.Thread(target=self._read_loop, name=f"{what}-reader", daemon=True)
        self._thread.start()

    def write(self, data: bytes) -> None:
        """Send `data` (all of it, in one piece). DeviceError when the port is gone."""
        import serial

        with self._write_lock:
            if self.lost is not None:
                raise DeviceError(self.lost_message())
            try:
                self.serial.write(data)
            except (serial.SerialException, OSError) as exc:
                self._lose(exc)
                raise DeviceError(self.lost_message()) from None

    def lost_message(self) -> str:
        return (
            f"{self.what} port {self.url!r} vanished ({self.lost}); check the USB cable and the controller's power, "
            "then reconnect"
        )

    def sample(self) -> str:
        """What the far end has sent so far (at most ~120 bytes), for error messages."""
        return repr(bytes(self.received)) if self.received else "nothing"

    def close(self) -> None:
        self._closing.set()
        with contextlib.suppress(Exception):  # not every port type has it; the read timeout ends the loop anyway
            self.serial.cancel_read()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)
        try:
            self.serial.close()
        except Exception:
            log.debug("closing %s failed", self.url, exc_info=True)

    def _lose(self, exc: Exception) -> None:
        if self.lost is None and not self._closing.is_set():
            self.lost = exc
            self._on_lost(exc)

    def _read_loop(self) -> None:
        import serial

        while not self._closing.is_set():
            try:
                data = self.serial.read(1)
                if data:
                    waiting = self.serial.in_waiting
                    if waiting:
                        data += self.serial.read(min(waiting, 4096))
            except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
                if self._closing.is_set():
                    return
                self._lose(exc)
                return
            if not data:
                continue
            stamp = time.monotonic_ns()
            if len(self.received) < _SAMPLE_BYTES:
                self.received += data[: _SAMPLE_BYTES - len(self.received)]
            self._partial += data
            while b"\n" in self._partial:
                line, _, rest = bytes(self._partial).partition(b"\n")
                self._partial = bytearray(rest)
                try:
                    self._on_line(line.rstrip(b"\r"), stamp)
                except Exception:  # a handler bug must not kill the reader (every later wait would time out)
                    log.exception("%s: handling line %r failed", self.url, line)
