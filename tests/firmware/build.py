"""Build GRBL 1.1h (third_party/grbl-1.1h, unchanged) for an atmega328p at 16 MHz, and the simavr board harness.

The vendored tree is never edited: each build copies `grbl/` into a build directory and, for a build with options,
puts a `config.h` there that includes GRBL's own (renamed `grbl_config.h`, byte for byte the vendored file) and then
re-defines the options (the only way to change GRBL's `#define`s, which config.h sets unconditionally). Builds are
cached under BUILD_ROOT by a hash of the sources, the options and the compiler flags.

    python tests/firmware/build.py      # builds everything and prints the paths
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import hashlib
import shutil
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
GRBL = ROOT / "third_party" / "grbl-1.1h" / "grbl"
HARNESS = Path(__file__).resolve().parent / "grbl_board.c"
BUILD_ROOT = ROOT / "build" / "firmware"
APT_PACKAGES = "gcc-avr avr-libc simavr libsimavr-dev libelf-dev"

# The firmware's compile flags, as GRBL's Makefile has them (avr-gcc 5 takes -flto without warnings).
AVR_FLAGS = ["-Wall", "-Os", "-DF_CPU=16000000", "-mmcu=atmega328p", "-ffunction-sections", "-flto"]

# Build options by name. "stock": GRBL 1.1h as released. "turntable": one home switch, on X: homing cycle 0 homes X
# alone and there is no cycle 1 (stock homes Z, then X and Y: ALARM:9 on a board without those switches).
VARIANTS: dict[str, str] = {
    "stock": "",
    "turntable": "#undef HOMING_CYCLE_0\n#undef HOMING_CYCLE_1\n#define HOMING_CYCLE_0 (1<<X_AXIS)\n",
}


class ToolchainMissing(Exception):
    """A Debian package the firmware tests need is not installed."""


def missing_tools() -> str | None:
    """None when avr-gcc, avr-libc, a host C compiler and simavr's headers and libraries are all there; else which
    Debian package is missing and the apt-get line that installs them."""
    checks = [
        ("gcc-avr", shutil.which("avr-gcc") is not None),
        ("avr-libc", Path("/usr/lib/avr/include/avr/io.h").is_file()),
        ("libsimavr-dev", Path("/usr/include/simavr/sim_avr.h").is_file()),
        ("libsimavr-dev (simavr's parts: uart_pty)", Path("/usr/include/simavr/parts/uart_pty.h").is_file()),
        ("libelf-dev", Path("/usr/include/libelf.h").is_file() or Path("/usr/include/libelf/libelf.h").is_file()),
        ("gcc", shutil.which("cc") is not None or shutil.which("gcc") is not None),
    ]
    absent = [name for name, present in checks if not present]
    if not absent:
        return None
    return f"Debian package(s) {', '.join(absent)} not installed: apt-get install -y {APT_PACKAGES}"


def _digest(*parts: bytes) -> str:
    digest = hashlib.sha256()
    for part in parts:
        digest.update(hashlib.sha256(part).digest())
    return digest.hexdigest()[:16]


@contextlib.contextmanager
def _build_lock() -> Iterator[None]:
    """One build at a time across processes (pytest-xdist's workers share BUILD_ROOT): each build function checks
    its cached output again once it holds the lock, so the second worker finds the first one's build."""
    BUILD_ROOT.mkdir(parents=True, exist_ok=True)
    with open(BUILD_ROOT / ".lock", "w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _locked(build: Callable[..., Path]) -> Callable[..., Path]:
    @functools.wraps(build)
    def run(*args: Any, **kwargs: Any) -> Path:
        with _build_lock():
            return build(*args, **kwargs)

    return run


def _run(command: list[str], cwd: Path) -> None:
    result = subprocess.run(command, cwd=cwd, capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed in {cwd}:\n{result.stdout}{result.stderr}")


@_locked
def build_firmware(variant: str = "turntable") -> Path:
    """The firmware ELF of one VARIANTS entry (built once, then cached)."""
    overlay = VARIANTS[variant]
    sources = sorted(GRBL.glob("*.[ch]"))
    key = _digest(*(p.name.encode() + p.read_bytes() for p in sources), overlay.encode(), " ".join(AVR_FLAGS).encode())
    out = BUILD_ROOT / f"grbl-1.1h-{variant}-{key}"
    elf = out / "grbl.elf"
    if elf.is_file():
        return elf
    source_dir = out / "src"
    if out.exists():
        shutil.rmtree(out)
    source_dir.mkdir(parents=True)
    for path in sources:
        shutil.copyfile(path, source_dir / path.name)
    if overlay:
        (source_dir / "config.h").rename(source_dir / "grbl_config.h")
        (source_dir / "config.h").write_text(
            "/* Build options of the tests' turntable board: GRBL 1.1h's config.h unchanged, then overridden. */\n"
            "#ifndef turntable_config_h\n#define turntable_config_h\n"
            '#include "grbl_config.h"\n' + overlay + "#endif\n"
        )
    c_files = sorted(p.name for p in source_dir.glob("*.c"))
    _run(["avr-gcc", *AVR_FLAGS, "-I.", "-o", str(elf.with_suffix(".tmp")), *c_files], source_dir)
    elf.with_suffix(".tmp").rename(elf)
    return elf


@_locked
def build_board() -> Path:
    """The simavr harness executable (tests/firmware/grbl_board.c)."""
    flags = ["-O2", "-Wall", "-Wno-unused-parameter", "-I/usr/include/simavr"]
    libs = ["-lsimavrparts", "-lsimavr", "-lelf", "-lpthread", "-lutil"]
    key = _digest(HARNESS.read_bytes(), " ".join(flags + libs).encode())
    out = BUILD_ROOT / f"grbl_board-{key}"
    if out.is_file():
        return out
    BUILD_ROOT.mkdir(parents=True, exist_ok=True)
    temporary = out.with_suffix(".tmp")
    _run(["cc", *flags, "-o", str(temporary), str(HARNESS), *libs], BUILD_ROOT)
    temporary.rename(out)
    return out


# --- the trigger board (firmware/trigger/, ours) -------------------------------------------------------------------
TRIGGER = ROOT / "firmware" / "trigger"
TRIGGER_HARNESS = Path(__file__).resolve().parent / "trigger_board_harness.c"
# Build options of the trigger firmware by name: "batched" as a lab flashes it; "unbatched" reports every pulse on its
# own line (BATCH_MAX=1), what the link carried before batching, to measure what it loses at high rates.
TRIGGER_VARIANTS: dict[str, str] = {"batched": "", "unbatched": "-DBATCH_MAX=1"}


def missing_trigger_tools() -> str | None:
    """As missing_tools(), and make (the trigger firmware is built by its own Makefile)."""
    problem = missing_tools()
    if problem is None and shutil.which("make") is None:
        return "make is not installed: apt-get install -y make"
    return problem


@_locked
def build_trigger_firmware(variant: str = "batched") -> Path:
    """The trigger firmware's ELF, built by its own Makefile (firmware/trigger/Makefile) into the build cache."""
    extra = TRIGGER_VARIANTS[variant]
    makefile = TRIGGER / "Makefile"
    key = _digest((TRIGGER / "trigger.c").read_bytes(), makefile.read_bytes(), extra.encode())
    out = BUILD_ROOT / f"trigger-{variant}-{key}"
    elf = out / "trigger.elf"
    if elf.is_file():
        return elf
    staging = BUILD_ROOT / f"trigger-{variant}-{key}.tmp"
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir(parents=True)
    _run(["make", "--no-print-directory", f"BUILD={staging}", f"EXTRA={extra}", f"{staging}/trigger.elf"], TRIGGER)
    if out.exists():
        shutil.rmtree(out)
    staging.rename(out)
    return elf


@_locked
def build_trigger_harness() -> Path:
    """The simavr harness of the trigger board (tests/firmware/trigger_board_harness.c)."""
    flags = ["-O2", "-Wall", "-Wno-unused-parameter", "-I/usr/include/simavr"]
    libs = ["-lsimavrparts", "-lsimavr", "-lelf", "-lpthread", "-lutil"]
    key = _digest(TRIGGER_HARNESS.read_bytes(), " ".join(flags + libs).encode())
    out = BUILD_ROOT / f"trigger_board_harness-{key}"
    if out.is_file():
        return out
    BUILD_ROOT.mkdir(parents=True, exist_ok=True)
    temporary = out.with_suffix(".tmp")
    _run(["cc", *flags, "-o", str(temporary), str(TRIGGER_HARNESS), *libs], BUILD_ROOT)
    temporary.rename(out)
    return out


if __name__ == "__main__":
    problem = missing_tools()
    if problem:
        sys.exit(problem)
    print(build_board())
    for name in VARIANTS:
        print(build_firmware(name))
    print(build_trigger_harness())
    for name in TRIGGER_VARIANTS:
        print(build_trigger_firmware(name))
