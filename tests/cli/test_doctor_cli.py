"""`rig doctor` as an operator runs it (real subprocesses) on a simulated sysfs and /dev tree of USB cameras with
real webcam descriptors, the GRBL emulator as the turntable and the trigger board's emulator; and
`rig doctor --install-udev` into a folder, with and without udevadm on PATH."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

from rig.drivers.doctor import packaged_rules
from rig.drivers.usb_descriptors import read_hex_dump
from sim.usb_sysfs import FakeCamera, build_tree
from tests.rig_command import last_json, run_rig

STREAMCAM = read_hex_dump((Path(__file__).parents[1] / "data" / "usb" / "logitech-streamcam-046d-0893.hex").read_text())


def rig_toml(path: Path, devices: dict[str, str], *, fps: float = 15.0, turntable: str = "grbl-emu://") -> Path:
    lines = ["[rig]", 'backend = "v4l2"', "rows = 1", f"cols = {len(devices)}", "[cameras]", "width = 640"]
    lines += ["height = 480", f"fps = {fps}", 'pixel_format = "MJPG"', "[turntable]", f'port = "{turntable}"']
    for view, device in devices.items():
        lines += [f"[cameras.views.{view}]", f'device = "{device}"']
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture
def host(tmp_path: Path, clean_env: dict) -> tuple[Path, dict, Path]:
    """Three StreamCams on root port 2 of one xHCI controller; the rig's udev rules installed in a folder."""
    cameras = [FakeCamera(2 * i, chain=f"2.{i + 1}", serial=f"S{i}", descriptors=STREAMCAM) for i in range(3)]
    sys_root, dev_root = build_tree(tmp_path / "host", cameras)
    env = {**clean_env, "RIG_SYSFS_ROOT": str(sys_root), "RIG_DEV_ROOT": str(dev_root)}
    rules = tmp_path / "rules.d"
    rules.mkdir()
    (rules / "70-rig.rules").write_bytes(packaged_rules())
    return dev_root, env, rules


def by_path(dev_root: Path, chain: str) -> str:
    return str(dev_root / "v4l" / "by-path" / f"pci-0000:00:14.0-usb-0:{chain}:1.0-video-index0")


def test_doctor_passes_every_check_of_a_rig_that_is_ready(host, tmp_path: Path) -> None:
    dev_root, env, rules = host
    config = rig_toml(tmp_path / "rig.toml", {f"r0c{i}": by_path(dev_root, f"2.{i + 1}") for i in range(3)})
    process = run_rig("doctor", "--rig", str(config), "--udev-dir", str(rules), "--user", "root",
                      "--trigger-port", "trigger-emu://", "--json", cwd=tmp_path, env=env, check=False)  # fmt: skip
    result = last_json(process)
    assert process.returncode == 0, process.stdout + process.stderr
    checks = {c["name"]: c for c in result["checks"]}
    assert list(checks) == ["groups", "udev rules", "camera identities", "USB topology", "USB bandwidth",
                            "turntable (GRBL)", "trigger link"]  # fmt: skip
    assert result["ok"] is True and all(c["ok"] and set(c) == {"name", "ok", "detail", "fix"} for c in checks.values())
    assert checks["udev rules"]["detail"] == str(rules / "70-rig.rules")
    assert checks["camera identities"]["detail"] == "all 3 camera(s) found (3 by device)"
    assert checks["USB topology"]["detail"].startswith(
        "3 camera(s) on 1 root port(s) of 1 host controller(s) [0000:00:14.0 bus 1 root port 2: 3]"
    )
    # 640x480 MJPEG at 15 fps: alt 7 (1280 B) each, 3840 of the root port's 6000 B
    assert checks["USB bandwidth"]["detail"] == "1 root port(s)/bus(es), every one within its budget"
    assert checks["turntable (GRBL)"]["detail"].startswith("Grbl 1.1h on grbl-emu://, axis ")
    assert checks["trigger link"]["detail"].startswith("LFTRIG 1.0 on trigger-emu://: idle, 30 Hz, answered a ping")
    text = run_rig("doctor", "--rig", str(config), "--udev-dir", str(rules), "--user", "root", cwd=tmp_path, env=env)
    assert "7 of 7 checks passed" in text.stdout and "FAIL" not in text.stdout


def test_doctor_names_each_problem_with_its_fix_and_exits_1(host, tmp_path: Path) -> None:
    dev_root, env, _ = host
    devices = {"r0c0": str(dev_root / "video0"), "r0c1": by_path(dev_root, "2.2"), "r0c2": by_path(dev_root, "2.3"),
               "r0c3": by_path(dev_root, "2.7")}  # fmt: skip
    config = rig_toml(tmp_path / "rig.toml", devices, fps=30.0, turntable="grbl-emu://?homing=0&axes=XYZ&axis=X")
    empty = tmp_path / "no-rules"
    empty.mkdir()
    options = ["--udev-dir", str(empty), "--user", "root", "--trigger-port", str(tmp_path / "no-such-tty")]
    process = run_rig("doctor", "--rig", str(config), *options, "--json", cwd=tmp_path, env=env, check=False)
    assert process.returncode == 1 and "Traceback" not in process.stderr
    checks = {c["name"]: c for c in last_json(process)["checks"]}
    assert checks["groups"]["ok"] and last_json(process)["ok"] is False
    assert not checks["udev rules"]["ok"] and "rig doctor --install-udev" in checks["udev rules"]["fix"]
    identities = checks["camera identities"]
    assert not identities["ok"] and "1 of 4 camera(s) missing: r0c3 (" in identities["detail"]
    assert "r0c0 is named " in identities["detail"] and "renumbers at every boot" in identities["detail"]
    assert f'cameras.views.r0c0.device = "{by_path(dev_root, "2.1")}"' in identities["fix"]
    # at 30 fps each StreamCam reserves alt 10 (2688 B): three do not fit one root port's 6000 B
    bandwidth = checks["USB bandwidth"]
    assert not bandwidth["ok"] and "reserve 8064 of its 6000 B/microframe" in bandwidth["detail"]
    assert "move r0c2 (USB 1-2.3) to another root port or host controller" in bandwidth["fix"]
    turntable = checks["turntable (GRBL)"]
    assert not turntable["ok"] and "$22=0 -> $22=1: homing must be enabled" in turntable["detail"]
    assert turntable["fix"] == "rig turntable setup --apply (writes $22=1)"
    trigger = checks["trigger link"]
    assert not trigger["ok"] and "no-such-tty" in trigger["detail"] and "LFTRIG firmware" in trigger["fix"]
    failed = "udev rules, camera identities, USB bandwidth, turntable (GRBL), trigger link"
    assert f"error: rig doctor: 5 check(s) failed: {failed}" in process.stderr


def test_doctor_refuses_a_full_speed_camera_and_an_unreachable_turntable(tmp_path: Path, clean_env: dict) -> None:
    cameras = [FakeCamera(0, chain="1", speed_mbps=12.0, descriptors=STREAMCAM)]
    sys_root, dev_root = build_tree(tmp_path / "host", cameras)
    env = {**clean_env, "RIG_SYSFS_ROOT": str(sys_root), "RIG_DEV_ROOT": str(dev_root)}
    config = rig_toml(tmp_path / "rig.toml", {"r0c0": by_path(dev_root, "1")}, turntable="grbl-emu://?mute=1")
    process = run_rig("doctor", "--rig", str(config), "--json", cwd=tmp_path, env=env, check=False)
    checks = {c["name"]: c for c in last_json(process)["checks"]}
    assert process.returncode == 1
    topology = checks["USB topology"]
    assert not topology["ok"] and topology["detail"].startswith("full-speed links: r0c0 (USB 1-1) at 12 Mbit/s")
    assert "USB 2.0 or 3 port" in topology["fix"]
    turntable = checks["turntable (GRBL)"]
    assert not turntable["ok"] and "grbl-emu://?mute=1" in turntable["detail"] and "GRBL 1.1" in turntable["fix"]
    assert checks["trigger link"] == {"name": "trigger link", "ok": True, "fix": "",
                                      "detail": "not configured (the cameras are grouped in software)"}  # fmt: skip


def fake_udevadm(folder: Path, status: int = 0) -> Path:
    """A udevadm on PATH that records its arguments (and exits `status`)."""
    folder.mkdir()
    log = folder / "calls.txt"
    script = folder / "udevadm"
    script.write_text(f'#!/bin/sh\necho "$@" >> {log}\necho "udevadm: said no" >&2\nexit {status}\n')
    script.chmod(0o755)
    return log


def test_install_udev_copies_the_packaged_rules_and_reloads_udev(tmp_path: Path, clean_env: dict) -> None:
    target = tmp_path / "etc" / "udev" / "rules.d"
    log = fake_udevadm(tmp_path / "bin")
    env = {**clean_env, "PATH": f"{tmp_path / 'bin'}{os.pathsep}{os.path.dirname(sys.executable)}"}
    result = last_json(run_rig("doctor", "--install-udev", "--udev-dir", str(target), "--json", cwd=tmp_path, env=env))
    installed = target / "70-rig.rules"
    assert result["ok"] is True and result["rules"] == str(installed)
    assert installed.read_bytes() == packaged_rules() and oct(installed.stat().st_mode & 0o777) == "0o644"
    assert log.read_text().splitlines() == ["control --reload", "trigger"]
    names = ["install udev rules", "udevadm control --reload", "udevadm trigger"]
    assert [c["name"] for c in result["checks"]] == names
    # the installed rules satisfy the doctor's udev check
    checked = run_rig("doctor", "--udev-dir", str(target), "--json", cwd=tmp_path, env=env, check=False)
    assert {c["name"]: c for c in last_json(checked)["checks"]}["udev rules"]["ok"] is True


def test_install_udev_without_udevadm_notes_it_and_a_failing_udevadm_fails(tmp_path: Path, clean_env: dict) -> None:
    target = tmp_path / "rules.d"
    env = {**clean_env, "PATH": os.path.dirname(sys.executable)}  # no udevadm here
    result = last_json(run_rig("doctor", "--install-udev", "--udev-dir", str(target), "--json", cwd=tmp_path, env=env))
    assert result["ok"] is True and (target / "70-rig.rules").read_bytes() == packaged_rules()
    assert all("skipped: udevadm is not on PATH" in c["detail"] for c in result["checks"][1:])
    fake_udevadm(tmp_path / "bin", status=1)
    env["PATH"] = f"{tmp_path / 'bin'}{os.pathsep}{env['PATH']}"
    install = ["doctor", "--install-udev", "--udev-dir", str(target), "--json"]
    failed = run_rig(*install, cwd=tmp_path, env=env, check=False)
    steps = last_json(failed)["checks"]
    assert failed.returncode == 1 and steps[1]["detail"] == "udevadm control --reload exited 1: udevadm: said no"
    assert steps[1]["fix"].startswith("run it by hand as root: sudo udevadm control --reload")
    blocked = tmp_path / "file"
    blocked.write_text("")
    refused = run_rig("doctor", "--install-udev", "--udev-dir", str(blocked), "--json", cwd=tmp_path, env=env,
                      check=False)  # fmt: skip
    assert refused.returncode == 1 and "Traceback" not in refused.stderr
    assert last_json(refused)["error"].startswith(f"cannot write {blocked / '70-rig.rules'}")


def test_doctor_refuses_an_account_that_does_not_exist(tmp_path: Path, clean_env: dict) -> None:
    process = run_rig("doctor", "--user", "no-such-operator-x", "--json", cwd=tmp_path, env=clean_env, check=False)
    assert process.returncode == 1 and "Traceback" not in process.stderr
    assert last_json(process)["error"].startswith("--user no-such-operator-x: no such account on this machine")
