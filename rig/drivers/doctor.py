"""The pure checks behind `rig doctor`: each returns a `Check` (what was checked, whether it passed, what was found,
and the fix), from facts passed in (group names, rule files, a sysfs tree), so they run on a simulated tree."""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

RULES_NAME = "70-rig.rules"
RULES_DIRS = ("/etc/udev/rules.d", "/run/udev/rules.d", "/lib/udev/rules.d", "/usr/lib/udev/rules.d")


@dataclass(frozen=True)
class Check:
    name: str
    ok: bool
    found: str
    fix: str = ""

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def check_groups(groups: Iterable[str], user: str, needed: tuple[str, ...] = ("video", "dialout")) -> Check:
    """The operator is in the groups that open cameras (video) and the turntable's serial port (dialout)."""
    have = set(groups)
    missing = [g for g in needed if g not in have]
    if not missing:
        return Check("groups", True, f"{user} is in {', '.join(needed)}")
    return Check(
        "groups",
        False,
        f"{user} is not in {', '.join(missing)}",
        f"sudo usermod -aG {','.join(missing)} {user}, then log out and in again",
    )


def check_udev_rules(rules_dirs: Iterable[str | os.PathLike[str]] = RULES_DIRS) -> Check:
    """The rig's udev rules are installed (OAK vendor 03e7, the video group, the turntable's serial name)."""
    for directory in rules_dirs:
        path = Path(directory) / RULES_NAME
        if path.is_file():
            text = path.read_text(errors="replace")
            lacking = [k for k in ('"03e7"', 'GROUP="video"', 'SUBSYSTEM=="tty"') if k not in text]
            if lacking:
                return Check("udev rules", False, f"{path} lacks {', '.join(lacking)}",
                             "rig doctor --install-udev (copies deploy/udev/70-rig.rules)")  # fmt: skip
            return Check("udev rules", True, f"{path}")
    return Check(
        "udev rules",
        False,
        f"no {RULES_NAME} in {', '.join(str(d) for d in rules_dirs)}",
        "rig doctor --install-udev (or: sudo cp deploy/udev/70-rig.rules /etc/udev/rules.d/ && "
        "sudo udevadm control --reload && sudo udevadm trigger)",
    )


def check_usb_bandwidth(streams: list[Any]) -> Check:
    """The USB plan (rig.drivers.usb.usb_plan) of the configured streams fits every root port and bus."""
    from rig.drivers.usb import usb_plan

    plan = usb_plan(streams)
    if not plan.problems:
        return Check("USB bandwidth", True, f"{len(plan.loads)} root port(s)/bus(es), every one within its budget")
    return Check(
        "USB bandwidth", False, "; ".join(plan.problems), "; ".join(plan.recable) or "see rig probe --bandwidth"
    )
