"""The checks behind `rig doctor`: each returns a `Check` (what was checked, whether it passed, what was found,
and the fix). The checks take their facts as arguments (group names, rule files, video nodes from a sysfs tree, an
opener for the turntable and the trigger board), so they run on a simulated tree and on emulators; `run_checks`
gathers the host's facts and runs them all for one rig config. `install_udev_rules` installs the rules file that
ships in the package (rig/drivers/data/70-rig.rules; deploy/udev/ holds the same file)."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import subprocess
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rig.errors import RigError, StorageError

if TYPE_CHECKING:
    from rig.config import RigConfig
    from rig.drivers.usb import Stream, VideoNode
    from rig.drivers.v4l2 import CameraIdentity
    from rig.types import CameraId

RULES_NAME = "70-rig.rules"
RULES_DIRS = ("/etc/udev/rules.d", "/run/udev/rules.d", "/lib/udev/rules.d", "/usr/lib/udev/rules.d")
INSTALL_DIR = "/etc/udev/rules.d"
NEEDED_GROUPS = ("video", "dialout")  # cameras (/dev/video*), the turntable's and trigger board's serial ports


@dataclass(frozen=True)
class Check:
    """One check's verdict: `found` is what was found (JSON `detail`), `fix` what to do when it failed."""

    name: str
    ok: bool
    found: str
    fix: str = ""

    @property
    def detail(self) -> str:
        return self.found

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "ok": self.ok, "detail": self.found, "fix": self.fix}


def packaged_rules() -> bytes:
    """The udev rules file shipped in the package (rig/drivers/data/70-rig.rules)."""
    return resources.files("rig.drivers").joinpath("data", RULES_NAME).read_bytes()


def check_groups(
    groups: Iterable[str],
    user: str,
    needed: tuple[str, ...] = NEEDED_GROUPS,
    *,
    active: Iterable[str] | None = None,
    root: bool = False,
) -> Check:
    """The operator is in the groups that open cameras (video) and the turntable's serial port (dialout).
    `groups`: the account's groups as the group database lists them; `active`: the groups of the running login
    session (None: not known), which lack a group added since the login; `root`: the account is root (uid 0)."""
    if root:
        return Check("groups", True, f"{user} (uid 0) opens every device (an operator's account needs "
                     f"{', '.join(needed)}: rig doctor --user NAME checks one)")  # fmt: skip
    have = set(groups)
    missing = [g for g in needed if g not in have]
    if missing:
        return Check(
            "groups",
            False,
            f"{user} is not in {', '.join(missing)}",
            f"sudo usermod -aG {','.join(missing)} {user}, then log out and in again",
        )
    stale = [g for g in needed if active is not None and g not in set(active)]
    if stale:
        return Check(
            "groups",
            False,
            f"{user} was added to {', '.join(stale)}, but this login session started before that",
            "log out and in again (or reboot) so that the session has the new groups",
        )
    return Check("groups", True, f"{user} is in {', '.join(needed)}")


def account_groups(user: str | None = None) -> tuple[str, list[str], list[str] | None, bool]:
    """(user, its groups from the group database, the running session's groups or None, is root) for `user`, by
    default the one running this (under sudo: the one who ran sudo). ConfigError for an account that does not exist."""
    import grp
    import pwd

    session = user is None
    if user is None:
        user = os.environ.get("SUDO_USER") or pwd.getpwuid(os.getuid()).pw_name
        session = "SUDO_USER" not in os.environ
    try:
        entry = pwd.getpwnam(user)
    except KeyError:
        from rig.errors import ConfigError

        raise ConfigError(f"--user {user}: no such account on this machine (getent passwd lists them)") from None
    names = {g.gr_name for g in grp.getgrall() if user in g.gr_mem}
    with contextlib.suppress(KeyError):  # a primary group missing from the database
        names.add(grp.getgrgid(entry.pw_gid).gr_name)
    active = None
    if session:
        active = []
        for gid in os.getgroups():
            try:
                active.append(grp.getgrgid(gid).gr_name)
            except KeyError:
                continue
    return user, sorted(names), active, entry.pw_uid == 0


def check_udev_rules(rules_dirs: Iterable[str | os.PathLike[str]] = RULES_DIRS) -> Check:
    """The rig's udev rules are installed (OAK vendor 03e7, the video group, the turntable's serial name)."""
    for directory in rules_dirs:
        path = Path(directory) / RULES_NAME
        if path.is_file():
            text = path.read_text(errors="replace")
            lacking = [k for k in ('"03e7"', 'GROUP="video"', 'SUBSYSTEM=="tty"') if k not in text]
            if lacking:
                return Check("udev rules", False, f"{path} lacks {', '.join(lacking)}",
                             "sudo rig doctor --install-udev (installs the rules the package ships)")  # fmt: skip
            return Check("udev rules", True, f"{path}")
    return Check(
        "udev rules",
        False,
        f"no {RULES_NAME} in {', '.join(str(d) for d in rules_dirs)}",
        "sudo rig doctor --install-udev (or: sudo cp deploy/udev/70-rig.rules /etc/udev/rules.d/ && "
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


def install_udev_rules(
    target_dir: str | os.PathLike[str] = INSTALL_DIR,
    run: Callable[..., subprocess.CompletedProcess[str]] = subprocess.run,
) -> list[Check]:
    """Install the packaged rules as `target_dir`/70-rig.rules, then `udevadm control --reload` and `udevadm trigger`
    (skipped with a note when udevadm is not on PATH). One Check per step; StorageError when the file cannot be
    written (the fix: run it with sudo)."""
    from rig.atomic import write_atomic

    target = Path(target_dir) / RULES_NAME
    try:
        Path(target_dir).mkdir(parents=True, exist_ok=True)
        write_atomic(target, packaged_rules(), mode=0o644)
    except PermissionError:
        raise StorageError(
            f"cannot write {target}: permission denied; udev rules are installed as root: "
            "sudo $(command -v rig) doctor --install-udev"
        ) from None
    except OSError as exc:
        raise StorageError(f"cannot write {target}: {exc.strerror or exc}") from None
    steps = [Check("install udev rules", True, f"wrote {target}")]
    udevadm = shutil.which("udevadm")
    for arguments in (["control", "--reload"], ["trigger"]):
        name = f"udevadm {' '.join(arguments)}"
        if udevadm is None:
            steps.append(Check(name, True, "skipped: udevadm is not on PATH (no udev here, e.g. a container); the "
                               "rules apply once udev runs and reloads them (or after a reboot)"))  # fmt: skip
            continue
        try:
            done = run([udevadm, *arguments], capture_output=True, text=True, timeout=60)
        except (OSError, subprocess.TimeoutExpired) as exc:
            steps.append(Check(name, False, f"{name} did not run: {exc}", f"run it by hand: sudo {name}"))
            continue
        if done.returncode != 0:
            said = (done.stderr or done.stdout or "").strip().splitlines()
            steps.append(Check(name, False, f"{name} exited {done.returncode}: {said[-1] if said else 'no output'}",
                               f"run it by hand as root: sudo {name} (or reboot)"))  # fmt: skip
        else:
            steps.append(Check(name, True, f"{name}: done"))
    return steps


# --- cameras -----------------------------------------------------------------------------------------------------
def _by_path_link(device: str, dev_root: Path) -> str | None:
    """The /dev/v4l/by-path link (under `dev_root`) that reaches the same node as `device`, or None."""
    real = os.path.realpath(device)
    folder = dev_root / "v4l" / "by-path"
    if not folder.is_dir():
        return None
    for link in sorted(folder.iterdir()):
        if os.path.realpath(link) == real:
            return str(link)
    return None


def check_camera_identities(
    config: RigConfig, nodes: list[VideoNode], dev_root: str | os.PathLike[str] = "/dev"
) -> tuple[Check, dict[CameraId, CameraIdentity]]:
    """Every grid position's `device` (by-path) or `serial` in the rig config names one camera that is there, by a
    name that survives a reboot (not /dev/videoN). Returns the check and the identities (empty when they do not
    resolve)."""
    from rig.drivers.v4l2 import resolve_identities
    from rig.errors import ConfigError

    name = "camera identities"
    try:
        identities = resolve_identities(config, nodes)
    except ConfigError as exc:
        return Check(name, False, str(exc), "give every grid position its own camera: cameras.views.<view>.device = "
                     '"/dev/v4l/by-path/..." (rig probe lists the cameras found and their paths)'), {}  # fmt: skip
    missing = [i for i in identities.values() if not i.exists]
    renumbered = [
        i for i in identities.values()
        if i.exists and i.by == "device" and not i.recording and re.fullmatch(r"video\d+", Path(i.configured).name)
    ]  # fmt: skip
    found, fixes = [], []
    if missing:
        shown = ", ".join(f"{i.view} ({i.configured})" for i in missing[:6]) + (", ..." if len(missing) > 6 else "")
        found.append(f"{len(missing)} of {len(identities)} camera(s) missing: {shown}")
        fixes.append("plug each missing camera into the port its by-path name says, or correct "
                     "cameras.views.<view>.device (rig probe lists the cameras found and their paths)")  # fmt: skip
    if renumbered:
        found.append(", ".join(f"{i.view} is named {i.configured}" for i in renumbered[:6])
                     + ", which the kernel renumbers at every boot and replug")  # fmt: skip
        links = [(i.view, _by_path_link(i.path, Path(dev_root))) for i in renumbered]
        fixes.append("name cameras by their port: " + "; ".join(
            f'cameras.views.{view}.device = "{link}"' if link else f"cameras.views.{view}.device = its by-path link"
            for view, link in links[:6]))  # fmt: skip
    if found:
        return Check(name, False, "; ".join(found), "; ".join(fixes)), identities
    kinds: dict[str, int] = {}
    for identity in identities.values():
        kind = "recording" if identity.recording else identity.by
        kinds[kind] = kinds.get(kind, 0) + 1
    how = ", ".join(f"{count} by {kind}" if kind != "recording" else f"{count} recording(s)" for kind, count in
                    sorted(kinds.items()))  # fmt: skip
    return Check(name, True, f"all {len(identities)} camera(s) found ({how})"), identities


def _located(identities: dict[CameraId, CameraIdentity], nodes: list[VideoNode]) -> dict[CameraId, Any]:
    """The video node of every present, live (not recorded) camera, by view."""
    by_real = {os.path.realpath(n.dev_path): n for n in nodes}
    return {
        view: by_real.get(os.path.realpath(identity.path))
        for view, identity in identities.items()
        if identity.exists and not identity.recording
    }


def check_usb_topology(identities: dict[CameraId, CameraIdentity], nodes: list[VideoNode]) -> Check:
    """Every present camera hangs on USB at high speed or faster (a 12 Mbit/s link means a USB 1.1 hub or port, or
    a bad cable); says how the cameras spread over host controllers and root ports, and notes cameras whose sysfs has
    no descriptors (their bandwidth is only estimated) and cameras found but not configured."""
    name = "USB topology"
    located = _located(identities, nodes)
    if not located:
        if identities and all(i.recording for i in identities.values()):
            return Check(name, True, "every view is a recording: no USB cameras to place")
        return Check(name, False, "no configured camera is present", "connect the cameras (see camera identities)")
    ports: dict[tuple[str, int, str], list[str]] = {}
    slow, off_usb, estimated = [], [], []
    for view, node in located.items():
        location = node.usb if node is not None else None
        if location is None:
            off_usb.append(str(view))
            continue
        ports.setdefault((location.controller, location.bus, location.root_port or "0"), []).append(str(view))
        if location.speed_mbps < 480:
            slow.append(f"{view} (USB {location.bus_port}) at {location.speed_mbps:g} Mbit/s")
        if not location.sysfs_path or not (Path(location.sysfs_path) / "descriptors").is_file():
            estimated.append(str(view))
    controllers = sorted({key[0] for key in ports})
    spread = "; ".join(f"{c} bus {b} root port {p}: {len(v)}" for (c, b, p), v in sorted(ports.items()))
    found = [f"{sum(len(v) for v in ports.values())} camera(s) on {len(ports)} root port(s) of "
             f"{len(controllers)} host controller(s) [{spread}]"]  # fmt: skip
    if off_usb:
        found.append(f"not on USB: {', '.join(off_usb)}")
    if estimated:
        found.append(f"no descriptors in sysfs for {', '.join(estimated[:6])}{', ...' if len(estimated) > 6 else ''}:"
                     " their bandwidth is estimated, not planned by reservation")  # fmt: skip
    configured = {os.path.realpath(n.dev_path) for n in located.values() if n is not None}
    others = [n.dev_path for n in nodes if n.index == 0 and os.path.realpath(n.dev_path) not in configured]
    if others:
        found.append(f"found but not configured: {', '.join(others[:6])}{', ...' if len(others) > 6 else ''}")
    if slow:
        found.insert(0, "full-speed links: " + ", ".join(slow))
        return Check(name, False, "; ".join(found), "plug those cameras into a USB 2.0 or 3 port or hub and check the "
                     "cable: a full-speed link carries at most 1157 B per 1 ms frame")  # fmt: skip
    return Check(name, True, "; ".join(found))


def camera_streams(config: RigConfig, identities: dict[CameraId, CameraIdentity], nodes: list[VideoNode]) -> list:
    """The planned stream of every present, live camera (rig.drivers.usb.Stream), as `rig probe` plans them."""
    from rig.drivers.usb import Stream

    streams: list[Stream] = []
    for view, node in _located(identities, nodes).items():
        settings = config.view_settings(view)
        streams.append(
            Stream(str(view), identities[view].path, settings["width"], settings["height"], settings["fps"],
                   settings["pixel_format"], node.usb if node is not None else None, settings.get("usb_payload_bytes"))
        )  # fmt: skip
    return streams


# --- the turntable and the trigger board ---------------------------------------------------------------------------
def check_turntable(
    section: Any,
    open_turntable: Callable[[Any], Any],
    *,
    steps_per_degree: float | None = None,
    backend: str = "v4l2",
) -> Check:
    """The `[turntable]` section's GRBL board answers on its port and its `$` settings suit a rotary table
    (rig.drivers.grbl_setup). `open_turntable(section)`: the connected turntable (the composition root's opener)."""
    name = "turntable (GRBL)"
    if not section.enabled:
        return Check(name, True, "not configured ([turntable] enabled = false)")
    if backend == "sim" and section.port.strip().lower().startswith("sim://"):
        return Check(name, True, "the sim's table (sim://): no GRBL board to check")
    try:
        table = open_turntable(section)
    except RigError as exc:
        return Check(name, False, f"turntable.port = {section.port!r}: {exc}",
                     "check turntable.port (ls -l /dev/serial/by-id/ /dev/rig-turntable), the cable, that the board "
                     "runs GRBL 1.1 and that no other program holds the port (docs/drivers-turntable.md)")  # fmt: skip
    try:
        if not hasattr(table, "check_setup"):
            return Check(name, True, f"{table.name} on {section.port}: no GRBL settings to check")
        setup = table.check_setup(steps_per_degree)
        firmware = table.status().get("firmware") or "GRBL"
    except RigError as exc:
        return Check(name, False, f"{section.port}: {exc}", "rig turntable status shows the board's state")
    finally:
        if hasattr(table, "close"):
            table.close()
    where = f"{firmware} on {section.port}, axis {setup.axis}"
    if setup.ok:
        return Check(name, True, f"{where}: the $ settings suit a rotary table")
    lines = "; ".join(str(p) for p in setup.problems)
    fix = f"rig turntable setup --apply (writes {', '.join(setup.fixes)})" if setup.fixes else ""
    unfixed = [p for p in setup.problems if p.fix is None]
    if unfixed:
        by_hand = "set " + ", ".join(f"${p.number}" for p in unfixed) + " by hand (docs/drivers-turntable.md)"
        fix = f"{fix}; {by_hand}" if fix else by_hand
    return Check(name, False, f"{where}: {len(setup.problems)} setting(s) to change: {lines}", fix)


def configured_trigger_port(config: RigConfig) -> str | None:
    """The trigger board's port from the rig config's `[trigger]` section (`port`, `enabled`), None when the config
    has none."""
    section = getattr(config, "trigger", None)
    if section is None or not getattr(section, "enabled", True):
        return None
    return getattr(section, "port", None) or None


def check_trigger(port: str | None, open_trigger: Callable[[str], Any]) -> Check:
    """The trigger board on `port` answers a ping (`?`, LFTRIG/1); "not configured" when there is none.
    `open_trigger(port)`: the connected rig.drivers.trigger.TriggerBoard (the composition root's opener)."""
    name = "trigger link"
    if not port:
        return Check(name, True, "not configured (the cameras are grouped in software)")
    fix = ("check the trigger board's port (ls -l /dev/serial/by-id/), its USB cable, and that it runs the LFTRIG "
           "firmware at 115200 baud")  # fmt: skip
    try:
        board = open_trigger(port)
    except RigError as exc:
        return Check(name, False, f"{port}: {exc}", fix)
    try:
        started = time.perf_counter()
        status = board.status()
        round_trip_ms = (time.perf_counter() - started) * 1e3
    except RigError as exc:
        return Check(name, False, f"{port}: no answer to a ping: {exc}", fix)
    finally:
        board.close()
    return Check(name, True, f"LFTRIG {board.version} on {port}: {status.state}, {status.rate_hz:g} Hz, answered "
                 f"a ping in {round_trip_ms:.1f} ms")  # fmt: skip


# --- everything, for one rig --------------------------------------------------------------------------------------
def run_checks(
    config: RigConfig,
    *,
    open_turntable: Callable[[Any], Any],
    open_trigger: Callable[[str], Any],
    udev_dirs: Iterable[str | os.PathLike[str]] = RULES_DIRS,
    user: str | None = None,
    steps_per_degree: float | None = None,
    trigger_port: str | None = None,
) -> list[Check]:
    """Every check for `config`'s rig, in bring-up order: groups, udev rules, camera identities, USB topology and
    bandwidth (v4l2), the turntable's GRBL settings, the trigger link (`trigger_port`, else the config's). The host's
    sysfs and /dev are rig.drivers.probe.hardware_roots() ($RIG_SYSFS_ROOT, $RIG_DEV_ROOT)."""
    account, groups, active, root = account_groups(user)
    checks = [check_groups(groups, account, active=active, root=root), check_udev_rules(udev_dirs)]
    backend = config.rig.backend
    if backend == "v4l2":
        from rig.drivers.probe import hardware_roots
        from rig.drivers.usb import video_nodes

        sysfs_root, dev_root = hardware_roots()
        nodes = video_nodes(sysfs_root, dev_root)
        identity_check, identities = check_camera_identities(config, nodes, dev_root)
        checks += [identity_check, check_usb_topology(identities, nodes)]
        checks.append(check_usb_bandwidth(camera_streams(config, identities, nodes)))
    elif backend == "oak":
        checks.append(_check_oak_identities(config))
    else:
        checks.append(Check("cameras", True, f"the {backend} backend simulates its cameras: nothing to check"))
    checks.append(check_turntable(config.turntable, open_turntable, steps_per_degree=steps_per_degree,
                                  backend=backend))  # fmt: skip
    checks.append(check_trigger(trigger_port or configured_trigger_port(config), open_trigger))
    return checks


def _check_oak_identities(config: RigConfig) -> Check:
    """The OAK backend's identities: every grid position's device among those depthai finds."""
    from rig.drivers.oak import available_devices, resolve_oak_views
    from rig.errors import CameraErrors

    name = "camera identities"
    fix = "connect the OAK cameras (USB 3 ports) and set cameras.views.<view>.serial to each device id (rig probe)"
    try:
        chosen = resolve_oak_views(config, available_devices())
    except CameraErrors as exc:
        return Check(name, False, "; ".join(str(e) for e in exc.failures.values()), fix)
    except RigError as exc:
        return Check(name, False, str(exc), fix)
    return Check(name, True, f"all {len(chosen)} OAK camera(s) found")
