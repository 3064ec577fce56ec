"""rig doctor's pure checks on facts passed in and on the simulated sysfs tree; the example rig.toml of a real 6x8 rig
loads and its USB plan fits."""

from __future__ import annotations

import tomllib
from fnmatch import fnmatch
from pathlib import Path

from rig.config import RigConfig, TurntableSection, load_config
from rig.drivers.doctor import (
    RULES_NAME,
    check_camera_identities,
    check_groups,
    check_trigger,
    check_turntable,
    check_udev_rules,
    check_usb_bandwidth,
    check_usb_topology,
    packaged_rules,
)
from rig.drivers.usb import Stream, usb_location, video_nodes
from rig.drivers.usb_descriptors import read_hex_dump
from sim.usb_sysfs import FakeCamera, build_tree

ROOT = Path(__file__).resolve().parents[2]
STREAMCAM = read_hex_dump((ROOT / "tests" / "data" / "usb" / "logitech-streamcam-046d-0893.hex").read_text())


def test_the_example_rig_toml_of_a_6x8_rig_loads_with_a_camera_per_position() -> None:
    config = load_config(ROOT / "deploy" / "rig.example.toml")
    assert (config.rig.backend, config.rig.rows, config.rig.cols) == ("v4l2", 6, 8)
    devices = [config.view_settings(v)["device"] for v in config.views]
    assert len(set(devices)) == 48 and all(d.startswith("/dev/v4l/by-path/") for d in devices)
    assert config.turntable.port.startswith("/dev/serial/by-id/") and config.turntable.settle_s > 0


def test_the_example_layout_fits_by_reservation(tmp_path: Path) -> None:
    """The example's cabling (four cameras per root port through a hub, 640x480 MJPEG at 15 fps) on StreamCam
    descriptors: alt 7 (1280 B) each, 5120 of 6000 B per root port."""
    config = load_config(ROOT / "deploy" / "rig.example.toml")
    cameras, streams = [], []
    for k, view in enumerate(config.views):
        device = config.view_settings(view)["device"]
        pci, chain = device.split("pci-")[1].split("-usb-0:")[0], device.split("-usb-0:")[1].split(":1.0")[0]
        cameras.append(FakeCamera(2 * k, pci=pci, bus=10 + k // 12, chain=chain, descriptors=STREAMCAM))
    sys_root, _ = build_tree(tmp_path, cameras)
    settings = config.view_settings(config.views[0])
    for k, view in enumerate(config.views):
        location = usb_location(f"video{2 * k}", sys_root)
        streams.append(Stream(str(view), f"/dev/video{2 * k}", settings["width"], settings["height"],
                              settings["fps"], settings["pixel_format"], location))  # fmt: skip
    check = check_usb_bandwidth(streams)
    assert check.ok, check.found
    at_30 = [Stream(s.view, s.path, s.width, s.height, 30.0, s.pixel_format, s.location) for s in streams]
    refused = check_usb_bandwidth(at_30)
    assert not refused.ok and "reserve 10752 of its 6000 B/microframe" in refused.found and "move" in refused.fix


def test_groups_and_udev_rules_are_checked_with_their_fix(tmp_path: Path) -> None:
    assert check_groups(["users", "video", "dialout"], "ana").ok
    missing = check_groups(["users", "video"], "ana")
    assert not missing.ok and missing.fix.startswith("sudo usermod -aG dialout ana")
    none = check_udev_rules([tmp_path])
    assert not none.ok and "rig doctor --install-udev" in none.fix
    (tmp_path / "70-rig.rules").write_text((ROOT / "deploy" / "udev" / "70-rig.rules").read_text())
    assert check_udev_rules([tmp_path]).ok
    (tmp_path / "70-rig.rules").write_text('SUBSYSTEM=="video4linux", GROUP="video"\n')
    partial = check_udev_rules([tmp_path])
    assert not partial.ok and '"03e7"' in partial.found


def test_the_packaged_udev_rules_are_the_deploy_copy_and_ship_in_the_wheel() -> None:
    assert packaged_rules() == (ROOT / "deploy" / "udev" / "70-rig.rules").read_bytes()
    package_data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    assert any(fnmatch(f"data/{RULES_NAME}", pattern) for pattern in package_data["rig.drivers"])


def test_groups_added_after_login_and_root_are_told_apart() -> None:
    stale = check_groups(["video", "dialout"], "ana", active=["users", "video"])
    assert not stale.ok and "dialout" in stale.found and "log out and in again" in stale.fix
    assert check_groups(["video", "dialout"], "ana", active=["video", "dialout"]).ok
    root = check_groups([], "root", root=True)
    assert root.ok and "uid 0" in root.found
    assert check_groups([], "root").to_json() == {
        "name": "groups",
        "ok": False,
        "detail": "root is not in video, dialout",
        "fix": "sudo usermod -aG video,dialout root, then log out and in again",
    }


def test_an_identity_by_video_number_is_refused_with_its_by_path_link(tmp_path: Path) -> None:
    sys_root, dev_root = build_tree(tmp_path, [FakeCamera(0, chain="3"), FakeCamera(2, chain="4")])
    config = RigConfig().with_updates(
        rig={"backend": "v4l2", "rows": 1, "cols": 2},
        cameras={"views": {"r0c0": {"device": str(dev_root / "video2")}, "r0c1": {"device": str(dev_root / "v4l"
                 / "by-path" / "pci-0000:00:14.0-usb-0:3:1.0-video-index0")}}},
    )  # fmt: skip
    nodes = video_nodes(sys_root, dev_root)
    check, identities = check_camera_identities(config, nodes, dev_root)
    assert not check.ok and len(identities) == 2 and f"r0c0 is named {dev_root / 'video2'}" in check.found
    link = dev_root / "v4l" / "by-path" / "pci-0000:00:14.0-usb-0:4:1.0-video-index0"
    assert check.fix == f'name cameras by their port: cameras.views.r0c0.device = "{link}"'
    topology = check_usb_topology(identities, nodes)
    assert topology.ok and topology.found.startswith("2 camera(s) on 2 root port(s) of 1 host controller(s)")
    assert "no descriptors in sysfs for r0c0, r0c1" in topology.found


def test_turntable_and_trigger_checks_on_the_emulators() -> None:
    from rig.drivers.trigger import TriggerBoard
    from rig.drivers.turntable import GrblTurntable
    from sim.emulators import register

    register()
    open_turntable = GrblTurntable.from_section
    assert check_trigger(None, TriggerBoard).found == "not configured (the cameras are grouped in software)"
    ping = check_trigger("trigger-emu://", TriggerBoard)
    assert ping.ok and ping.found.startswith("LFTRIG 1.0 on trigger-emu://: idle, 30 Hz")
    good = check_turntable(TurntableSection(port="grbl-emu://"), open_turntable)
    assert good.ok and good.found == "Grbl 1.1h on grbl-emu://, axis A: the $ settings suit a rotary table"
    off = check_turntable(TurntableSection(enabled=False), open_turntable)
    assert off.ok and off.found == "not configured ([turntable] enabled = false)"
    assert check_turntable(TurntableSection(), open_turntable, backend="sim").found.startswith("the sim's table")
    unknown = check_turntable(TurntableSection(port="grbl-emu://"), open_turntable, steps_per_degree=10.0)
    assert not unknown.ok and "$103=53.333 -> $103=10.000" in unknown.found and "$103=10.000" in unknown.fix
