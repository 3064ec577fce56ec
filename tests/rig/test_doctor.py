"""rig doctor's pure checks on facts passed in and on the simulated sysfs tree; the example rig.toml of a real 6x8 rig
loads and its USB plan fits."""

from __future__ import annotations

from pathlib import Path

from rig.config import load_config
from rig.drivers.doctor import check_groups, check_udev_rules, check_usb_bandwidth
from rig.drivers.usb import Stream, usb_location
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
