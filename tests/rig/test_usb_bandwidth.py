"""USB topology from a sysfs tree laid out as Linux does it, pyusb through its real API on a scripted backend, and the
bandwidth plan: per-bus sums against the periodic limits, refusals naming the controller and its cameras, ENOSPC
translated into the bandwidth error."""

from __future__ import annotations

import errno
from pathlib import Path
from types import SimpleNamespace

import pytest
import usb.backend

from rig.drivers.usb import (
    MJPEG_BYTES_PER_PIXEL,
    Stream,
    bandwidth_plan,
    check_bandwidth,
    match_pyusb,
    periodic_limit_bytes_per_s,
    pyusb_devices,
    stream_bytes_per_s,
    translate_stream_error,
    usb_location,
    video_nodes,
)
from rig.errors import CameraDisconnected, DiskFull, USBBandwidthError
from sim.usb_sysfs import FakeCamera, build_tree


def test_topology_from_sysfs(tmp_path: Path) -> None:
    cameras = [
        FakeCamera(0, chain="1.2", serial="SN01"),
        FakeCamera(2, chain="1.3.4", serial="SN02"),  # behind a second hub
        FakeCamera(4, pci="0000:03:00.0", bus=3, chain="2", speed_mbps=5000, bus_speed_mbps=5000),
    ]
    sys_root, dev_root = build_tree(tmp_path, cameras)
    nodes = video_nodes(sys_root, dev_root)
    assert [n.node for n in nodes] == ["video0", "video1", "video2", "video3", "video4", "video5"]
    assert [n.index for n in nodes] == [0, 1, 0, 1, 0, 1]  # capture nodes and UVC metadata nodes
    first = usb_location("video0", sys_root)
    assert first is not None
    assert (first.bus, first.port_chain, first.bus_port, first.speed_mbps) == (1, "1.2", "1-1.2", 480.0)
    assert (first.controller, first.root_hub, first.interface, first.serial) == (
        "0000:00:14.0",
        "usb1",
        "1-1.2:1.0",
        "SN01",
    )
    assert first.bus_name == "0000:00:14.0 bus 1 (USB 2.0, 480 Mbit/s)"
    deep = usb_location("video2", sys_root)
    assert deep is not None and deep.bus_port == "1-1.3.4" and deep.controller == "0000:00:14.0"
    fast = usb_location("video5", sys_root)
    assert fast is not None and fast.controller == "0000:03:00.0" and fast.bus_speed_mbps == 5000
    assert "USB 3" in fast.bus_name
    assert usb_location("video9", sys_root) is None
    assert video_nodes(tmp_path / "nowhere") == []


def test_a_node_that_is_not_on_usb_has_no_location(tmp_path: Path) -> None:
    platform = tmp_path / "sys" / "devices" / "platform" / "vivid.0" / "video4linux" / "video0"
    platform.mkdir(parents=True)
    (platform / "name").write_text("vivid\n")
    (platform / "device").symlink_to("../..")
    link = tmp_path / "sys" / "class" / "video4linux" / "video0"
    link.parent.mkdir(parents=True)
    link.symlink_to(platform)
    (node,) = video_nodes(tmp_path / "sys", tmp_path / "dev")
    assert node.name == "vivid" and node.usb is None


class ScriptedBackend(usb.backend.IBackend):
    """A libusb stand-in behind pyusb's real `usb.core.find` and `usb.core.Device`: it enumerates descriptors."""

    def __init__(self, devices: list[dict]):
        self.devices = devices

    def enumerate_devices(self):
        return iter(range(len(self.devices)))

    def get_device_descriptor(self, dev):
        d = self.devices[dev]
        return SimpleNamespace(
            bLength=18, bDescriptorType=1, bcdUSB=0x0200, bDeviceClass=0xEF, bDeviceSubClass=2, bDeviceProtocol=1,
            bMaxPacketSize0=64, idVendor=d["vid"], idProduct=d["pid"], bcdDevice=0x0100, iManufacturer=1, iProduct=2,
            iSerialNumber=0, bNumConfigurations=1, address=d["address"], bus=d["bus"],
            port_number=d["ports"][-1], port_numbers=d["ports"], speed=d["speed"],
        )  # fmt: skip


def test_pyusb_second_source_matches_sysfs_by_bus_and_port_chain(tmp_path: Path) -> None:
    sys_root, _ = build_tree(tmp_path, [FakeCamera(0, chain="1.2")])
    backend = ScriptedBackend(
        [
            {"vid": 0x32E4, "pid": 0x9230, "address": 2, "bus": 1, "ports": (1, 2), "speed": 3},
            {"vid": 0x1D6B, "pid": 0x0002, "address": 1, "bus": 1, "ports": (1,), "speed": 3},
        ]
    )
    devices = pyusb_devices(backend)
    assert devices[0] == {
        "bus": 1, "port_chain": "1.2", "address": 2, "speed_mbps": 480.0, "vendor_id": "32e4", "product_id": "9230"
    }  # fmt: skip
    location = usb_location("video0", sys_root)
    assert location is not None
    match = match_pyusb(location, devices)
    assert match is not None and match["vendor_id"] == location.vendor_id and match["speed_mbps"] == location.speed_mbps
    assert match_pyusb(location, devices[1:]) is None
    assert isinstance(pyusb_devices(), list)  # the bundled libusb: empty where /dev/bus/usb is not visible


def _streams(tmp_path: Path, count: int, fmt: str, fps: float = 30.0, **camera) -> list[Stream]:
    cameras = [FakeCamera(2 * i, chain=f"1.{i + 1}", **camera) for i in range(count)]
    sys_root, _ = build_tree(tmp_path, cameras)
    return [
        Stream(f"r0c{i}", f"/dev/video{2 * i}", 640, 480, fps, fmt, usb_location(f"video{2 * i}", sys_root))
        for i in range(count)
    ]


def test_stream_estimates_and_limits() -> None:
    assert stream_bytes_per_s("YUYV", 640, 480, 30) == 640 * 480 * 2 * 30
    assert stream_bytes_per_s("MJPG", 640, 480, 30) == pytest.approx(640 * 480 * MJPEG_BYTES_PER_PIXEL * 30)
    assert periodic_limit_bytes_per_s(480) == pytest.approx(0.8 * 480e6 / 8)  # 80 % of a high-speed bus
    assert periodic_limit_bytes_per_s(5000) == pytest.approx(0.9 * 4e9 / 8)  # 90 % of SuperSpeed's 4 Gbit/s payload


def test_two_yuyv_cameras_fit_a_usb2_bus_and_three_do_not(tmp_path: Path) -> None:
    """640x480 YUYV at 30 fps is 147 Mbit/s: two fit the 384 Mbit/s periodic budget of one bus, three do not."""
    plan = check_bandwidth(_streams(tmp_path / "two", 2, "YUYV"))
    assert len(plan) == 1 and plan[0].views == ["r0c0", "r0c1"]
    assert plan[0].to_json()["load_mbit_s"] == pytest.approx(294.9, abs=0.1)
    with pytest.raises(USBBandwidthError) as caught:
        check_bandwidth(_streams(tmp_path / "three", 3, "YUYV"))
    message = str(caught.value)
    assert "0000:00:14.0 bus 1 (USB 2.0, 480 Mbit/s)" in message
    assert "[r0c0, r0c1, r0c2]" in message and "442 Mbit/s of its 384 Mbit/s" in message
    assert "MJPG" in message  # says what to do


def test_mjpeg_cameras_per_bus_follow_the_estimate(tmp_path: Path) -> None:
    per_camera = stream_bytes_per_s("MJPG", 640, 480, 30)
    fits = int(periodic_limit_bytes_per_s(480) // per_camera)
    assert fits == 17
    check_bandwidth(_streams(tmp_path / "fit", fits, "MJPG"))
    with pytest.raises(USBBandwidthError, match=f"{fits + 1} camera"):
        check_bandwidth(_streams(tmp_path / "over", fits + 1, "MJPG"))


def test_buses_are_summed_separately_and_streams_off_usb_are_ignored(tmp_path: Path) -> None:
    cameras = [FakeCamera(0, chain="1"), FakeCamera(2, chain="2"), FakeCamera(4, pci="0000:05:00.0", bus=5, chain="1")]
    sys_root, _ = build_tree(tmp_path, cameras)
    streams = [
        Stream(v, f"/dev/video{n}", 640, 480, 30, "YUYV", usb_location(f"video{n}", sys_root))
        for v, n in (("r0c0", 0), ("r0c1", 2), ("r0c2", 4))
    ] + [Stream("r0c3", "recording.avi", 640, 480, 30, "MJPG", None)]
    plan = bandwidth_plan(streams)
    assert [(load.controller, load.views) for load in plan] == [
        ("0000:00:14.0", ["r0c0", "r0c1"]),
        ("0000:05:00.0", ["r0c2"]),
    ]
    assert not any(load.over for load in plan)


def test_a_camera_on_a_full_speed_link_is_refused_by_name(tmp_path: Path) -> None:
    streams = _streams(tmp_path, 1, "MJPG", speed_mbps=12)
    with pytest.raises(USBBandwidthError, match=r"camera r0c0 \(/dev/video0\) is connected at 12 Mbit/s"):
        check_bandwidth(streams)


def test_enospc_from_streamon_is_usb_bandwidth_not_a_full_disk(tmp_path: Path) -> None:
    (stream,) = _streams(tmp_path, 1, "MJPG")
    error = translate_stream_error(
        OSError(errno.ENOSPC, "No space left on device"), "r2c3", "/dev/v4l/by-path/x", stream.location
    )
    assert isinstance(error, USBBandwidthError) and not isinstance(error, DiskFull)
    text = str(error)
    assert "camera r2c3" in text and "0000:00:14.0 bus 1" in text and "not a full disk" in text
    gone = translate_stream_error(OSError(errno.ENODEV, "No such device"), "r2c3", "/dev/video0", None)
    assert isinstance(gone, CameraDisconnected) and "r2c3" in str(gone)
