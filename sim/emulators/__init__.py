"""Byte-level emulators of the rig's serial devices, reachable as pyserial URLs once `register()` has run:

- `grbl-emu://[NAME][?options]`: a GRBL 1.1 controller with a rotary axis (sim/emulators/grbl.py),
- `trigger-emu://[NAME][?options]`: the LFTRIG/1 camera trigger board (sim/emulators/trigger_board.py).

pyserial finds a URL handler by importing `<package>.protocol_<scheme>` from each package in
`serial.protocol_handler_packages` and using its `Serial` class. The schemes contain a hyphen, which no module file
name can, so the handler modules are entered in `sys.modules` under those names here; importing the package (which
pyserial does first) makes them resolvable.
"""

from __future__ import annotations

import sys

from sim.emulators import grbl, trigger_board

SCHEMES = {"grbl-emu": grbl, "trigger-emu": trigger_board}

for _scheme, _module in SCHEMES.items():
    sys.modules[f"{__name__}.protocol_{_scheme}"] = _module


def register() -> None:
    """Make `serial.serial_for_url` accept the emulator schemes (idempotent)."""
    import serial

    if __name__ not in serial.protocol_handler_packages:
        serial.protocol_handler_packages.append(__name__)


def is_emulator_url(url: str) -> bool:
    """True when `url` names one of these emulators (e.g. grbl-emu://?speed=90)."""
    return url.split("://", 1)[0].lower() in SCHEMES if "://" in url else False
