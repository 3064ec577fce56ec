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
    HS_PERIODIC_BYTES,
    MJPEG_BYTES_PER_PIXEL,
    PortLoad,
    Stream,
    bandwidth_plan,
    check_bandwidth,
    ehci_iso_us,
    match_pyusb,
    periodic_limit_bytes_per_s,
    pyusb_devices,
    stream_bytes_per_s,
    translate_stream_error,
    usb_location,
    usb_plan,
    video_nodes,
)
from rig.drivers.usb_descriptors import parse_descriptors, read_hex_dump, reservation
from rig.errors import CameraDisconnected, DeviceError, DiskFull, USBBandwidthError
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


# --- the plan by reservation, on the descriptors of real webcams (tests/data/usb/README.md says where each is from) --
DATA = Path(__file__).parent.parent / "data" / "usb"


def dump(name: str) -> bytes:
    return read_hex_dump((DATA / name).read_text())


STREAMCAM = "logitech-streamcam-046d-0893.hex"
TRUST = "trust-webcam-0c45-6340.hex"
C980 = "logitech-c980-fullspeed.hex"


def test_the_descriptors_of_real_webcams_parse_into_alt_settings_and_formats() -> None:
    streamcam = parse_descriptors(dump(STREAMCAM))
    assert (streamcam.vendor_id, streamcam.product_id) == (0x046D, 0x0893)
    (video,) = streamcam.video_streams
    assert video.interface == 1 and video.endpoint_address == 0x81 and not video.uses_bulk
    sizes = [(alt, e.packet_bytes, e.transactions) for alt, e in video.isochronous_settings()]
    assert sizes[0] == (1, 192, 1) and sizes[-1] == (11, 1024, 3)  # wMaxPacketSize 0x1400: 3 x 1024 B
    assert (10, 896, 3) in sizes and len(sizes) == 11
    mjpeg = video.format("MJPG")
    assert mjpeg is not None and mjpeg.kind == "mjpeg"
    vga = mjpeg.frame(640, 480)
    assert vga is not None and vga.max_frame_bytes == 614400 and vga.intervals[0] == 333333
    assert vga.fps_offered()[:3] == [30.0, 24.0, 20.0]
    assert mjpeg.frame(1920, 1080) is not None
    trust = parse_descriptors(dump(TRUST))
    (trust_video,) = trust.video_streams
    assert [f.pixel_format for f in trust_video.formats] == ["YUYV"]  # an uncompressed-only camera
    assert [e.payload_per_interval(480) for _, e in trust_video.isochronous_settings()] == [128, 256, 800, 1600,
                                                                                           2400, 3072]  # fmt: skip
    c980 = parse_descriptors(dump(C980))  # a configuration read by a full-speed host: no device descriptor
    assert c980.vendor_id is None
    assert max(e.packet_bytes for _, e in c980.video_streams[0].isochronous_settings()) == 800
    with pytest.raises(DeviceError, match="malformed USB descriptors"):
        parse_descriptors(dump(STREAMCAM)[:200], "x")


def test_uvcvideo_rule_picks_the_smallest_alt_setting_that_covers_the_payload() -> None:
    streamcam = parse_descriptors(dump(STREAMCAM))
    vga = reservation(streamcam, "MJPG", 640, 480, 30, 480)
    # 614400 B (dwMaxVideoFrameBufferSize) x 30 fps / 8000 microframes + a 12 B header = 2317 B -> 3 x 896 B
    assert (vga.required_bytes, vga.alternate, vga.bytes_per_interval) == (2317, 10, 2688)
    assert reservation(streamcam, "MJPG", 640, 480, 24, 480).alternate == 9  # 1856 B -> 2 x 992 B
    measured = reservation(streamcam, "MJPG", 640, 480, 30, 480, payload_bytes=3072)
    assert (measured.alternate, measured.bytes_per_interval) == (11, 3072)
    assert measured.bytes_per_interval / HS_PERIODIC_BYTES == pytest.approx(0.512)  # about half a bus
    assert reservation(streamcam, "MJPG", 640, 480, 29, 480).fps == pytest.approx(30.0, abs=1e-3)  # UVC's nearest
    with pytest.raises(ValueError, match="needs 15565 B per microframe and its largest alternate setting moves 3072"):
        reservation(streamcam, "MJPG", 1920, 1080, 30, 480)
    with pytest.raises(ValueError, match="no MJPG format"):
        reservation(parse_descriptors(dump(TRUST)), "MJPG", 640, 480, 30, 480)
    with pytest.raises(ValueError, match="no 800x600 frame"):
        reservation(streamcam, "YUYV", 800, 600, 30, 480)


def _planned(tmp_path: Path, name: str, chains: list[str], fmt: str, size=(640, 480), fps=30.0, **camera):
    raw = dump(name)
    cameras = [FakeCamera(2 * i, chain=chain, descriptors=raw, **camera) for i, chain in enumerate(chains)]
    sys_root, _ = build_tree(tmp_path, cameras)
    return [
        Stream(f"r0c{i}", f"/dev/video{2 * i}", size[0], size[1], fps, fmt, usb_location(f"video{2 * i}", sys_root))
        for i in range(len(chains))
    ]


def test_xhci_root_port_takes_two_streamcams_at_vga_mjpeg_and_refuses_the_third(tmp_path: Path) -> None:
    """At 640x480 MJPEG 30 fps each StreamCam reserves alt 10 (2688 B per microframe): two on one root port use
    5376 of its 6000 B; the estimate (0.3 B/px) would have put 17 there."""
    (load,) = check_bandwidth(_planned(tmp_path / "two", STREAMCAM, ["1.1", "1.2"], "MJPG"))
    assert isinstance(load, PortLoad) and load.kind == "xhci root port" and load.load == 5376
    assert load.to_json()["share"] == pytest.approx(0.896)
    streams = _planned(tmp_path / "three", STREAMCAM, ["1.1", "1.2", "1.3"], "MJPG")
    plan = usb_plan(streams)
    assert "root port 1 (USB 2.0): 3 camera(s) reserve 8064 of its 6000 B/microframe" in plan.problems[0]
    assert plan.recable == [
        "0000:00:14.0 bus 1 root port 1 (USB 2.0): keep r0c0, r0c1 (5376 of 6000 B/microframe); move r0c2 "
        "(USB 1-1.3) to another root port or host controller"
    ]
    with pytest.raises(USBBandwidthError, match="rig probe --bandwidth"):
        check_bandwidth(streams)
    spread = check_bandwidth(_planned(tmp_path / "spread", STREAMCAM, ["1.1", "2.1", "3"], "MJPG"))
    assert [(load.domain.split("root port ")[1], load.load) for load in spread] == [
        ("1 (USB 2.0)", 2688), ("2 (USB 2.0)", 2688), ("3 (USB 2.0)", 2688)
    ]  # fmt: skip


def test_ehci_budgets_by_time_and_takes_one_camera_at_vga(tmp_path: Path) -> None:
    """Linux EHCI: 2688 B cost HS_USECS_ISO = 53 us of the 100 us per microframe, so a second camera is refused
    on the same bus although the bytes (5376 of 6000) would fit an xHCI root port."""
    assert ehci_iso_us(2688) == 53 and ehci_iso_us(3072) == 61
    (one,) = check_bandwidth(_planned(tmp_path / "one", STREAMCAM, ["1"], "MJPG", controller_class="0x0c0320"))
    assert one.kind == "ehci bus" and one.load == 53
    with pytest.raises(USBBandwidthError, match=r"\(EHCI, USB 2.0\): 2 camera\(s\) reserve 106 of its 100 us"):
        check_bandwidth(_planned(tmp_path / "two", STREAMCAM, ["1", "2"], "MJPG", controller_class="0x0c0320"))


def test_uncompressed_cameras_reserve_by_frame_size(tmp_path: Path) -> None:
    """The Trust webcam's YUYV 640x480 at 30 fps needs 2317 B per microframe: alt 5 (3 x 800 B); two per root port
    (4800 B) fit, three (7200 B) do not; at 320x240 alt 3 (800 B) seven fit."""
    check_bandwidth(_planned(tmp_path / "two", TRUST, ["1.1", "1.2"], "YUYV"))
    with pytest.raises(USBBandwidthError, match="reserve 7200 of its 6000"):
        check_bandwidth(_planned(tmp_path / "three", TRUST, ["1.1", "1.2", "1.3"], "YUYV"))
    chains = [f"1.{k}" for k in range(1, 8)]
    (small,) = check_bandwidth(_planned(tmp_path / "small", TRUST, chains, "YUYV", size=(320, 240)))
    assert small.load == 5600
    with pytest.raises(USBBandwidthError, match="reserve 6400 of its 6000"):
        check_bandwidth(_planned(tmp_path / "eight", TRUST, [*chains, "1.8"], "YUYV", size=(320, 240)))


def test_full_speed_cameras_behind_a_hub_share_its_transaction_translator(tmp_path: Path) -> None:
    low = {"size": (176, 144), "fps": 5.0, "speed_mbps": 12.0}
    # 50688 B x 5 fps / 1000 frames + 12 B = 266 B per 1 ms frame -> alt 2 (384 B); a TT carries 1157 B per frame
    (tt,) = check_bandwidth(_planned(tmp_path / "three", C980, ["1.1", "1.2", "1.3"], "MJPG", **low))
    assert tt.kind == "transaction translator" and tt.load == 1152
    with pytest.raises(USBBandwidthError, match=r"hub 1-1 \(full-speed TT\): 4 camera\(s\) reserve 1536 of its 1157"):
        check_bandwidth(_planned(tmp_path / "four", C980, ["1.1", "1.2", "1.3", "1.4"], "MJPG", **low))
    with pytest.raises(USBBandwidthError, match="cannot stream MJPG 640x480 at 30 fps"):
        check_bandwidth(_planned(tmp_path / "vga", C980, ["1.1"], "MJPG", speed_mbps=12.0))
