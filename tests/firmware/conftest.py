"""Fixtures of the firmware tests: GRBL 1.1h built with avr-gcc and run in simavr on a pseudo-terminal.

`firmware` builds the firmware variants and the board harness once per session (cached under build/firmware/);
`board_factory` starts boards (one simavr process and one pty per board, stopped after the test); `turntable_board`
is a running turntable build configured as a rotary table (TABLE_SETTINGS), its port as an Uno's /dev/ttyUSB0 would
be. `trigger_firmware`, `trigger_board_factory` and `trigger_harness` do the same for the trigger board (our
firmware/trigger/ in trigger_board_harness.c). Everything skips, naming the Debian packages, where the toolchain is
missing.
"""

from __future__ import annotations

import queue
import shutil
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from tests.firmware import build

STEPS_PER_DEGREE = 200 * 16 * 6 / 360  # 1.8 deg motor, 1/16 microsteps, 6:1 belt: 53.333 steps per table degree
STEPS_PER_REV = 200 * 16 * 6
# The home flag closes the switch over 2 degrees; the table is switched on 20 degrees short of it.
FLAG_START_DEG, FLAG_WIDTH_DEG, START_DEG = 354.0, 2.0, 334.0

# A rotary table on X, one unit = one degree (what `rig turntable setup` asks for, see docs/drivers-turntable.md):
# ($1=255, keep the motor energised, is what a table wants, but a 0xFF byte needs GRBL's erase-only EEPROM write,
# which simavr 1.6 does not emulate: the value would not survive the next reset. These boards keep GRBL's $1=25.)
TABLE_SETTINGS = {  # in this order: GRBL refuses $20=1 while homing is off (error:10)
    22: "1",  # homing on
    20: "0",  # no soft limits (machine space is [-$130, 0] from the switch)
    21: "0",  # no hard limits (the one switch is passed on every turn)
    24: "300",  # homing locate feed, deg/min (5 deg/s)
    25: "1800",  # homing seek, deg/min (30 deg/s)
    26: "25",  # switch debounce, ms
    27: "1",  # pull-off, deg
    100: f"{STEPS_PER_DEGREE:.3f}",
    110: "5400",  # 90 deg/s
    120: "360",  # deg/s^2
    130: "360",
}


@pytest.fixture(scope="session")
def firmware() -> dict[str, Path]:
    """{"board": the harness, "stock": GRBL 1.1h as released, "turntable": homing X only}."""
    problem = build.missing_tools()
    if problem:
        pytest.skip(f"firmware tests need avr-gcc and simavr: {problem}")
    paths = {"board": build.build_board()}
    for variant in build.VARIANTS:
        paths[variant] = build.build_firmware(variant)
    return paths


class Board:
    """One simulated Uno running a GRBL ELF; `port` is its pty. `position_deg()` is the table's true angle (steps
    counted from the step/direction pins), `trip()` forces a switch closed, `reset()` presses the reset button."""

    def __init__(self, executable: Path, elf: Path, *args: str):
        self.process = subprocess.Popen(
            [str(executable), str(elf), *args],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            bufsize=1,
        )
        self._lines: queue.Queue[str] = queue.Queue()
        self.port = ""
        deadline = time.monotonic() + 10
        while not self.port:
            line = self.process.stdout.readline()  # type: ignore[union-attr]
            if not line:
                raise RuntimeError(f"grbl_board exited: {self.process.stderr.read()}")  # type: ignore[union-attr]
            if line.startswith("pty "):
                self.port = line.split()[1]
            if time.monotonic() > deadline:
                raise RuntimeError("grbl_board printed no pty within 10 s")
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.process.stdout:  # type: ignore[union-attr]
            self._lines.put(line.strip())

    def _ask(self, command: str, answer: str) -> list[str]:
        self.process.stdin.write(command + "\n")  # type: ignore[union-attr]
        self.process.stdin.flush()  # type: ignore[union-attr]
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            try:
                line = self._lines.get(timeout=0.1)
            except queue.Empty:
                continue
            if line.startswith(answer):
                return line.split()
        raise RuntimeError(f"grbl_board did not answer {command!r}")

    def steps(self) -> tuple[int, int, int, int]:
        """(x, y, z steps, resets so far)."""
        x, y, z, resets = (int(v) for v in self._ask("pos", "pos ")[1:])
        return x, y, z, resets

    def position_deg(self) -> float:
        """The table's true angle, degrees from where it was switched on (+ START_DEG: from the step counter's 0)."""
        return self.steps()[0] / STEPS_PER_DEGREE

    def save_eeprom(self) -> None:
        """Write the EEPROM to the board's --eeprom file."""
        self._ask("save", "saved ")

    def resets(self) -> int:
        return self.steps()[3]

    def trip(self, axis: str, closed: bool = True) -> None:
        self._ask(f"trip {axis} {int(closed)}", "trip ")

    def reset(self) -> None:
        self._ask("reset", "reset ")

    def close(self) -> None:
        if self.process.poll() is None:
            try:
                self.process.stdin.write("quit\n")  # type: ignore[union-attr]
                self.process.stdin.flush()  # type: ignore[union-attr]
                self.process.wait(timeout=3)
            except (OSError, subprocess.TimeoutExpired):
                self.process.kill()
                self.process.wait(timeout=3)


def configure(port: str, settings: dict[int, str]) -> None:
    """Write `$N=value` settings as a lab would once from a terminal (raw pyserial: no driver involved)."""
    import serial

    with serial.Serial(port, 115200, timeout=0.2) as link:
        deadline = time.monotonic() + 5
        seen = b""
        while b"for help]\r\n" not in seen and time.monotonic() < deadline:
            seen += link.read(200)
        for number, value in settings.items():
            link.write(f"${number}={value}\n".encode())
            reply = b""
            while time.monotonic() < deadline + 10:
                reply = link.readline().strip()
                if reply == b"ok" or reply.startswith(b"error"):
                    break
            assert reply == b"ok", (number, value, reply)


@pytest.fixture(scope="session")
def factory_eeprom(firmware: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The EEPROM of a 328p after GRBL 1.1h's first power-up (its defaults written; ~2 s of EEPROM writes), so that
    each board starts as a flashed board that has been powered once, not as a blank chip."""
    image = tmp_path_factory.mktemp("eeprom") / "factory.bin"
    board = Board(firmware["board"], firmware["turntable"], "--eeprom", str(image), "--boot-ms", "0")
    try:
        previous = b""
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            time.sleep(0.5)
            board.save_eeprom()
            content = image.read_bytes()
            if content == previous and content.count(0xFF) < len(content) - 64:
                return image  # nothing written for half a second: the defaults are in
            previous = content
        raise RuntimeError("GRBL did not finish writing its default settings to the EEPROM within 30 s")
    finally:
        board.close()


@pytest.fixture
def board_factory(firmware: dict[str, Path], factory_eeprom: Path, tmp_path: Path) -> Iterator[Callable[..., Board]]:
    """`make(variant="turntable", yz_switches=False, settings=TABLE_SETTINGS)` -> a running, configured Board."""
    boards: list[Board] = []

    def make(variant: str = "turntable", yz_switches: bool = False, settings: dict[int, str] | None = None) -> Board:
        args = [
            "--x-rev",
            str(STEPS_PER_REV),
            "--x-flag",
            f"{round(FLAG_START_DEG * STEPS_PER_DEGREE)}:{round(FLAG_WIDTH_DEG * STEPS_PER_DEGREE)}",
            "--x-start",
            str(round(START_DEG * STEPS_PER_DEGREE)),
            "--boot-ms",
            "300",
            "--eeprom",
            str(tmp_path / f"eeprom-{len(boards)}.bin"),
        ]
        shutil.copyfile(factory_eeprom, args[-1])
        if yz_switches:
            args += ["--yz-switch", str(20 * 250)]  # Y and Z: a switch 20 mm away at GRBL's 250 steps/mm
        board = Board(firmware["board"], firmware[variant], *args)
        boards.append(board)
        if settings is None:
            settings = TABLE_SETTINGS
        if settings:
            configure(board.port, settings)
        return board

    yield make
    for board in boards:
        board.close()


@pytest.fixture
def turntable_board(board_factory: Callable[..., Board]) -> Board:
    """The turntable build configured as a rotary table on X."""
    return board_factory()


# --- the trigger board: firmware/trigger/ in simavr (trigger_board_harness.c) ---------------------------------------
CYCLES_PER_US = 16  # the 328p at 16 MHz: the harness stamps pin edges with simavr's cycle counter


@pytest.fixture(scope="session")
def trigger_firmware() -> dict[str, Path]:
    """{"board": the trigger harness, "batched": the firmware as flashed, "unbatched": one report line per pulse}."""
    problem = build.missing_trigger_tools()
    if problem:
        pytest.skip(f"trigger firmware tests need avr-gcc and simavr: {problem}")
    paths = {"board": build.build_trigger_harness()}
    for variant in build.TRIGGER_VARIANTS:
        paths[variant] = build.build_trigger_firmware(variant)
    return paths


class TriggerHarness:
    """One simulated Uno running the trigger firmware; `port` is its pty. `edges()` are the trigger pins' level
    changes since the last call: (pin 0 = D9 / 1 = D10, level, simulated cycle)."""

    def __init__(self, executable: Path, elf: Path, *args: str):
        self.process = subprocess.Popen(
            [str(executable), str(elf), *args],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            bufsize=1,
        )
        self._lines: queue.Queue[str] = queue.Queue()
        self.port = ""
        deadline = time.monotonic() + 10
        while not self.port:
            line = self.process.stdout.readline()  # type: ignore[union-attr]
            if not line:
                raise RuntimeError(f"trigger_board_harness exited: {self.process.stderr.read()}")  # type: ignore[union-attr]
            if line.startswith("pty "):
                self.port = line.split()[1]
            if time.monotonic() > deadline:
                raise RuntimeError("trigger_board_harness printed no pty within 10 s")
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.process.stdout:  # type: ignore[union-attr]
            self._lines.put(line.strip())

    def _ask(self, command: str, answer: str, collect: str | None = None) -> tuple[list[str], list[str]]:
        """Send a command; returns (the answer line's words, the `collect`-prefixed lines before it)."""
        self.process.stdin.write(command + "\n")  # type: ignore[union-attr]
        self.process.stdin.flush()  # type: ignore[union-attr]
        collected: list[str] = []
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                line = self._lines.get(timeout=0.1)
            except queue.Empty:
                continue
            if collect and line.startswith(collect):
                collected.append(line)
            elif line.startswith(answer):
                return line.split(), collected
        raise RuntimeError(f"trigger_board_harness did not answer {command!r}")

    def edges(self) -> list[tuple[int, int, int]]:
        words, lines = self._ask("edges", "edges ", collect="edge ")
        edges = [tuple(int(v) for v in line.split()[1:]) for line in lines]
        assert len(edges) == int(words[1]), "the harness's edge list was cut short"
        return edges  # type: ignore[return-value]

    def cycle(self) -> tuple[int, int, int]:
        """(the simulated cycle now, the cycle of the last reset, resets so far)."""
        words, _ = self._ask("cycle", "cycle ")
        return int(words[1]), int(words[2]), int(words[3])

    def reset(self) -> None:
        self._ask("reset", "reset ")

    def close(self) -> None:
        if self.process.poll() is None:
            try:
                self.process.stdin.write("quit\n")  # type: ignore[union-attr]
                self.process.stdin.flush()  # type: ignore[union-attr]
                self.process.wait(timeout=3)
            except (OSError, subprocess.TimeoutExpired):
                self.process.kill()
                self.process.wait(timeout=3)


@pytest.fixture
def trigger_board_factory(trigger_firmware: dict[str, Path]) -> Iterator[Callable[..., TriggerHarness]]:
    """`make(variant="batched", boot_ms=300)` -> a running trigger board on its own pty."""
    boards: list[TriggerHarness] = []

    def make(variant: str = "batched", boot_ms: int = 300) -> TriggerHarness:
        board = TriggerHarness(trigger_firmware["board"], trigger_firmware[variant], "--boot-ms", str(boot_ms))
        boards.append(board)
        return board

    yield make
    for board in boards:
        board.close()


@pytest.fixture
def trigger_harness(trigger_board_factory: Callable[..., TriggerHarness]) -> TriggerHarness:
    """The trigger firmware as a lab flashes it, on a simulated Uno."""
    return trigger_board_factory()
