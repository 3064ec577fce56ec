"""USB topology of the cameras (sysfs first, pyusb second) and the bandwidth plan checked before streaming.

Topology: `/sys/class/video4linux/videoN/device` is the camera's USB interface (`1-1.2:1.0`); its parent is the USB
device (`1-1.2`: bus 1, port chain 1.2, with `speed` in Mbit/s, ids and serial); its ancestors lead to the root hub
(`usb1`) and the host controller above it (a PCI address such as `0000:00:14.0`). An xHCI controller has two root
hubs (a USB 2.0 bus for high-speed devices and a USB 3 bus), each with its own bandwidth.

Bandwidth: a UVC camera streams isochronously and reserves, at STREAMON, the alternate setting uvcvideo picks for
its mode (the smallest whose endpoint covers the camera's dwMaxPayloadTransferSize). `usb_plan` reads each camera's
sysfs `descriptors`, takes that alternate setting (rig.drivers.usb_descriptors.reservation) and sums the reservations
per bandwidth domain: an xHCI root port (6000 B per microframe, USB 2.0 5.6.4), an EHCI bus (100 us per microframe by
Linux's HS_USECS_ISO) or a hub's transaction translator for full-speed cameras; it says what to re-cable. A camera
whose descriptors sysfs lacks falls back to the old estimate per bus (width x height x fps x bytes per pixel, MJPEG at
MJPEG_BYTES_PER_PIXEL), which is far too optimistic for MJPEG. A reservation that still does not fit shows up as
ENOSPC from VIDIOC_STREAMON ("No space left on device"): `translate_stream_error` turns that into the same bandwidth
error, never a disk-full one.
"""

from __future__ import annotations

import errno
import os
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from rig.errors import CameraDisconnected, ConfigError, DeviceError, DeviceTimeout, USBBandwidthError

# Bytes per pixel of a 640x480 MJPEG webcam frame at the usual quality (75-90): frames of 40-90 KB are 0.13-0.29 B/px;
# 0.3 is the conservative end (a busy, sharp scene). The bench's encoder at quality 90 on sim frames gives ~0.25.
MJPEG_BYTES_PER_PIXEL = 0.3
BYTES_PER_PIXEL = {"YUYV": 2.0, "GREY": 1.0}

# Link speed (sysfs `speed`, Mbit/s) -> (payload Mbit/s, periodic share usable by isochronous streams).
_BUS_BUDGETS = {
    1.5: (1.5, 0.90),  # low speed (no camera runs here)
    12.0: (12.0, 0.90),  # full speed: 90 % of each 1 ms frame may be periodic
    480.0: (480.0, 0.80),  # high speed: 80 % of each 125 us microframe
    5000.0: (4000.0, 0.90),  # SuperSpeed: 8b/10b coding leaves 4 Gbit/s; 90 % periodic
    10000.0: (9697.0, 0.90),  # SuperSpeed+ 10 Gbit/s, 128b/132b coding
    20000.0: (19394.0, 0.90),  # SuperSpeed+ 20 Gbit/s (2x2)
}


@dataclass(frozen=True)
class UsbLocation:
    """Where one video node sits on the USB tree. speed_mbps: the device's link speed; bus_speed_mbps: its root
    hub's. controller: the host controller (a PCI address, or the platform device name on boards without PCI)."""

    interface: str  # 1-1.2:1.0
    bus: int
    port_chain: str  # 1.2 (ports from the root hub down), "" for a device on the root hub itself
    device_number: int
    speed_mbps: float
    root_hub: str  # usb1
    bus_speed_mbps: float
    controller: str  # 0000:00:14.0
    vendor_id: str = ""
    product_id: str = ""
    serial: str = ""
    manufacturer: str = ""
    product: str = ""
    sysfs_path: str = ""  # the USB device's sysfs directory (its `descriptors` file is read for the plan)
    controller_class: str = ""  # the controller's PCI class: 0x0c0330 xHCI, 0x0c0320 EHCI ("" when unknown)

    @property
    def root_port(self) -> str:
        """The root hub port the device hangs from (the first number of its port chain)."""
        return self.port_chain.split(".")[0] if self.port_chain else ""

    @property
    def bus_port(self) -> str:
        """The kernel's name of the USB device: `<bus>-<port chain>` (1-1.2)."""
        return f"{self.bus}-{self.port_chain}" if self.port_chain else self.root_hub

    @property
    def bus_name(self) -> str:
        """The bandwidth domain, e.g. `0000:00:14.0 bus 1 (USB 2.0, 480 Mbit/s)`."""
        return (
            f"{self.controller} bus {self.bus} ({usb_generation(self.bus_speed_mbps)}, {self.bus_speed_mbps:g} Mbit/s)"
        )

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "bus_port": self.bus_port}


@dataclass(frozen=True)
class VideoNode:
    """One /sys/class/video4linux entry: `video0`, its /dev path, its name, its node index (0 = the capture node of
    a UVC camera; 1 = its metadata node) and, for USB cameras, where it sits."""

    node: str
    dev_path: str
    name: str
    index: int
    usb: UsbLocation | None


def usb_generation(speed_mbps: float) -> str:
    return {1.5: "USB 1.0 low speed", 12.0: "USB 1.1 full speed", 480.0: "USB 2.0"}.get(
        float(speed_mbps), f"USB 3 ({speed_mbps / 1000:g} Gbit/s)" if speed_mbps >= 5000 else f"{speed_mbps:g} Mbit/s"
    )


def _read(path: Path, default: str = "") -> str:
    try:
        return path.read_text(errors="replace").strip()
    except OSError:
        return default


def _number(text: str, default: float = 0.0) -> float:
    try:
        return float(text)
    except ValueError:
        return default


def usb_location(video_node: str, sysfs_root: str | os.PathLike[str] = "/sys") -> UsbLocation | None:
    """The USB location of /sys/class/video4linux/<video_node> (None for a node that is not on USB)."""
    root = Path(sysfs_root)
    link = root / "class" / "video4linux" / video_node / "device"
    try:
        interface = Path(os.path.realpath(link))
    except OSError:
        return None
    if not interface.is_dir() or ":" not in interface.name:
        return None  # not a USB interface (a PCI capture card, vivid, a platform camera)
    device = interface.parent
    hub = device
    while hub != hub.parent and not hub.name.startswith("usb"):
        hub = hub.parent
    if not hub.name.startswith("usb") or not (device / "busnum").is_file():
        return None
    return UsbLocation(
        interface=interface.name,
        bus=int(_number(_read(device / "busnum"), -1)),
        port_chain=_read(device / "devpath") if device != hub else "",
        device_number=int(_number(_read(device / "devnum"), -1)),
        speed_mbps=_number(_read(device / "speed"), 0.0),
        root_hub=hub.name,
        bus_speed_mbps=_number(_read(hub / "speed"), 0.0),
        controller=hub.parent.name,
        vendor_id=_read(device / "idVendor"),
        product_id=_read(device / "idProduct"),
        serial=_read(device / "serial"),
        manufacturer=_read(device / "manufacturer"),
        product=_read(device / "product"),
        sysfs_path=str(device),
        controller_class=_read(hub.parent / "class"),
    )


def video_nodes(
    sysfs_root: str | os.PathLike[str] = "/sys", dev_root: str | os.PathLike[str] = "/dev"
) -> list[VideoNode]:
    """Every V4L2 node the kernel lists, in numeric order."""
    base = Path(sysfs_root) / "class" / "video4linux"
    if not base.is_dir():
        return []
    nodes = []
    for entry in sorted(base.iterdir(), key=lambda p: (len(p.name), p.name)):
        if not entry.name.startswith("video"):
            continue
        nodes.append(
            VideoNode(
                node=entry.name,
                dev_path=str(Path(dev_root) / entry.name),
                name=_read(entry / "name"),
                index=int(_number(_read(entry / "index", "0"))),
                usb=usb_location(entry.name, sysfs_root),
            )
        )
    return nodes


def pyusb_devices(backend: Any = None) -> list[dict[str, Any]]:
    """The USB devices libusb sees (through pyusb and libusb-package's bundled libusb unless `backend` is given):
    bus, port chain, address, speed and ids. Empty when libusb cannot enumerate (no /dev/bus/usb in a container)."""
    try:
        import usb.core

        if backend is None:
            import libusb_package
    except ImportError as exc:
        package = "pyusb" if (exc.name or "").startswith("usb") else "libusb-package"
        raise ConfigError(
            f"listing the USB devices needs {package}, which is not installed; install the extra: "
            "pip install 'lightfield-rig[v4l2]' (or 'lightfield-rig[hardware]')"
        ) from None
    if backend is None:
        backend = libusb_package.get_libusb1_backend()
        if backend is None:
            return []
    speeds = {1: 1.5, 2: 12.0, 3: 480.0, 4: 5000.0, 5: 10000.0}
    try:
        devices = list(usb.core.find(find_all=True, backend=backend))
    except (usb.core.USBError, usb.core.NoBackendError, OSError):
        return []
    found = []
    for device in devices:
        ports = tuple(device.port_numbers or ())
        found.append(
            {
                "bus": device.bus,
                "port_chain": ".".join(str(p) for p in ports),
                "address": device.address,
                "speed_mbps": speeds.get(device.speed or 0),
                "vendor_id": f"{device.idVendor:04x}",
                "product_id": f"{device.idProduct:04x}",
            }
        )
    return found


def match_pyusb(location: UsbLocation, devices: Iterable[dict[str, Any]]) -> dict[str, Any] | None:
    """The pyusb entry of the device at `location` (same bus and port chain), or None."""
    for device in devices:
        if device["bus"] == location.bus and device["port_chain"] == location.port_chain:
            return device
    return None


# --- the bandwidth plan ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Stream:
    """One planned camera stream."""

    view: str
    path: str
    width: int
    height: int
    fps: float
    pixel_format: str
    location: UsbLocation | None
    payload_bytes: int | None = None  # the camera's measured dwMaxPayloadTransferSize at this mode, when known

    @property
    def bytes_per_s(self) -> float:
        return stream_bytes_per_s(self.pixel_format, self.width, self.height, self.fps)


@dataclass
class BusLoad:
    """The planned load of one bus (bandwidth domain) against its periodic limit, bytes per second."""

    bus_name: str
    controller: str
    bus: int
    speed_mbps: float
    limit_bytes_per_s: float
    load_bytes_per_s: float = 0.0
    views: list[str] = field(default_factory=list)

    @property
    def over(self) -> bool:
        return self.load_bytes_per_s > self.limit_bytes_per_s

    def to_json(self) -> dict[str, Any]:
        return {
            "bus": self.bus_name,
            "controller": self.controller,
            "load_mbit_s": round(self.load_bytes_per_s * 8e-6, 1),
            "limit_mbit_s": round(self.limit_bytes_per_s * 8e-6, 1),
            "share": round(self.load_bytes_per_s / self.limit_bytes_per_s, 3) if self.limit_bytes_per_s else None,
            "views": list(self.views),
            "over": self.over,
            "basis": "estimate (no descriptors)",
        }


def stream_bytes_per_s(pixel_format: str, width: int, height: int, fps: float) -> float:
    """Estimated bytes per second of one stream (MJPEG at MJPEG_BYTES_PER_PIXEL, YUYV 2 B/px, GREY 1 B/px)."""
    per_pixel = MJPEG_BYTES_PER_PIXEL if pixel_format == "MJPG" else BYTES_PER_PIXEL.get(pixel_format, 2.0)
    return width * height * per_pixel * fps


def periodic_limit_bytes_per_s(speed_mbps: float) -> float:
    """The isochronous budget of a link or bus of `speed_mbps` (sysfs `speed`), bytes per second."""
    payload, share = _BUS_BUDGETS.get(float(speed_mbps), (float(speed_mbps), 0.80))
    return payload * 1e6 / 8 * share


def bandwidth_plan(streams: Iterable[Stream]) -> list[BusLoad]:
    """Every bus's planned load (streams not on USB, e.g. recordings, are left out), sorted by bus name."""
    loads: dict[tuple[str, int], BusLoad] = {}
    for stream in streams:
        location = stream.location
        if location is None:
            continue
        key = (location.controller, location.bus)
        if key not in loads:
            loads[key] = BusLoad(
                location.bus_name,
                location.controller,
                location.bus,
                location.bus_speed_mbps,
                periodic_limit_bytes_per_s(location.bus_speed_mbps),
            )
        loads[key].load_bytes_per_s += stream.bytes_per_s
        loads[key].views.append(stream.view)
    return sorted(loads.values(), key=lambda load: (load.controller, load.bus))


def check_bandwidth(streams: Iterable[Stream]) -> list[BusLoad | PortLoad]:
    """The plan (`usb_plan`), or USBBandwidthError naming every over-budget root port or bus with its cameras, every
    camera whose mode needs more than any of its alternate settings, and any camera whose own link is too slow."""
    plan = usb_plan(streams)
    if plan.problems:
        raise USBBandwidthError(
            "the USB bandwidth plan is over budget: "
            + "; ".join(plan.problems)
            + '. Lower cameras.fps or the size, use pixel_format = "MJPG", or move cameras to another root port or '
            "host controller (a PCIe USB card); `rig probe --bandwidth` shows the plan and what to re-cable"
        )
    return plan.loads


def _estimate_problems(streams: list[Stream]) -> tuple[list[BusLoad], list[str]]:
    problems = []
    for stream in streams:
        location = stream.location
        if location is not None and stream.bytes_per_s > periodic_limit_bytes_per_s(location.speed_mbps):
            problems.append(
                f"camera {stream.view} ({stream.path}) is connected at {location.speed_mbps:g} Mbit/s "
                f"({usb_generation(location.speed_mbps)}) on port {location.bus_port}, too slow for "
                f"{_describe(stream)}"
            )
    plan = bandwidth_plan(streams)
    for load in plan:
        if load.over:
            problems.append(
                f"USB host controller {load.bus_name}: {len(load.views)} camera(s) need about "
                f"{load.load_bytes_per_s * 8e-6:.0f} Mbit/s of its {load.limit_bytes_per_s * 8e-6:.0f} Mbit/s "
                f"isochronous budget [{', '.join(load.views)}]"
            )
    return plan, problems


# --- the plan by reservation ----------------------------------------------------------------------------------------
# USB 2.0 5.6.4: at most 80 % of a high-speed microframe for periodic transfers: 0.8 x 7500 B (125 us at 480 Mbit/s).
HS_PERIODIC_BYTES = 6000
# Linux EHCI schedules in software by time: 100 us of each 125 us microframe (ehci-hcd.c, uframe_periodic_max = 100,
# "standard 80% (== 100 usec/uframe) max periodic bandwidth as required by USB 2.0"), an isochronous transaction of
# N bytes costing HS_USECS_ISO(N) (include/linux/usb/hcd.h, from USB 2.0 5.11.3).
EHCI_PERIODIC_US = 100
# Full-speed devices behind a high-speed hub share its transaction translator: at most 1157 B of full-speed payload
# per 1 ms frame (USB 2.0 11.18.1; drivers/usb/host/xhci-mtk-sch.c FS_BW_BOUNDARY).
FS_TT_BYTES = 1157
FS_FRAME_BYTES = 1350  # a full-speed root port: 90 % of the 1500 B of a 1 ms frame at 12 Mbit/s (USB 2.0 5.6.4)
SS_PERIODIC_BYTES = 56250  # SuperSpeed: 90 % of 4 Gbit/s per 125 us bus interval (USB 3.2 8.12.6)


def ehci_iso_us(payload_bytes: int) -> int:
    """Linux's HS_USECS_ISO: the microseconds EHCI budgets for one isochronous transaction of `payload_bytes`."""
    bit_time = 7 * 8 * payload_bytes // 6
    nanoseconds = (38 * 8 * 2083 + 2083 * (3 + bit_time)) // 1000 + 5
    return -(-nanoseconds // 1000)


@dataclass
class PortLoad:
    """One bandwidth domain's planned reservations: an xHCI root port (xHCI budgets per root port), an EHCI bus, or
    a hub's transaction translator for full-speed cameras. `load` and `limit` are in `unit`."""

    domain: str
    controller: str
    bus: int
    kind: str  # "xhci root port", "ehci bus", "transaction translator", "root port"
    unit: str
    limit: float
    load: float = 0.0
    views: list[str] = field(default_factory=list)
    cameras: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def over(self) -> bool:
        return self.load > self.limit

    def to_json(self) -> dict[str, Any]:
        payload = sum(
            c["bytes_per_interval"] * (8000 if c["interval_us"] == 125 else 1000) for c in self.cameras.values()
        )
        return {
            "bus": self.domain,
            "controller": self.controller,
            "kind": self.kind,
            "unit": self.unit,
            "load": round(self.load, 1),
            "limit": self.limit,
            "share": round(self.load / self.limit, 3) if self.limit else None,
            "load_mbit_s": round(payload * 8e-6, 1),
            "views": list(self.views),
            "cameras": self.cameras,
            "over": self.over,
            "basis": "reservation (descriptors)",
        }


@dataclass
class UsbPlan:
    """The whole plan: `loads` (reservation domains for cameras with descriptors, estimated buses for the rest),
    `problems` (each a sentence), `recable` (what to move where, per over-budget domain)."""

    loads: list[BusLoad | PortLoad]
    problems: list[str]
    recable: list[str]
    reservation_problems: list[str] = field(default_factory=list)  # the problems of cameras planned by descriptors

    def to_json(self) -> dict[str, Any]:
        return {"loads": [load.to_json() for load in self.loads], "problems": self.problems, "recable": self.recable}


def read_device_descriptors(location: UsbLocation) -> Any:
    """The parsed `descriptors` file of the device at `location` (rig.drivers.usb_descriptors.UsbDescriptors), or
    None when sysfs has none."""
    from rig.drivers.usb_descriptors import parse_descriptors

    path = Path(location.sysfs_path) / "descriptors" if location.sysfs_path else None
    if path is None or not path.is_file():
        return None
    try:
        data = path.read_bytes()
    except OSError:
        return None
    return parse_descriptors(data, str(path)) if data else None


def _domain(location: UsbLocation) -> tuple[tuple[Any, ...], str, str, str, float]:
    """(key, name, kind, unit, limit) of the bandwidth domain a camera at `location` reserves in."""
    where = f"{location.controller} bus {location.bus}"
    if location.speed_mbps < 480 and location.bus_speed_mbps >= 480 and "." in location.port_chain:
        hub = location.port_chain.rsplit(".", 1)[0]
        return (location.controller, location.bus, "tt", hub), f"{where} hub {location.bus}-{hub} (full-speed TT)", \
            "transaction translator", "B/frame", FS_TT_BYTES  # fmt: skip
    if location.controller_class == "0x0c0320":  # EHCI: one schedule per bus, budgeted by time
        return (location.controller, location.bus), f"{where} (EHCI, USB 2.0)", "ehci bus", "us/microframe", \
            EHCI_PERIODIC_US  # fmt: skip
    limit, unit = (HS_PERIODIC_BYTES, "B/microframe") if location.speed_mbps >= 480 else (FS_FRAME_BYTES, "B/frame")
    if location.speed_mbps >= 5000:
        limit = SS_PERIODIC_BYTES
    port = location.root_port or "0"
    generation = usb_generation(location.bus_speed_mbps)
    return (location.controller, location.bus, port), f"{where} root port {port} ({generation})", "xhci root port", \
        unit, limit  # fmt: skip


def usb_plan(streams: Iterable[Stream]) -> UsbPlan:
    """Plan every stream: a camera whose descriptors sysfs has is planned by the alternate setting it will reserve
    (rig.drivers.usb_descriptors.reservation) in its domain (`_domain`); the others by the estimate per bus."""
    from rig.drivers.usb_descriptors import reservation

    streams = list(streams)
    estimated, problems, recable = [], [], []
    domains: dict[tuple[Any, ...], PortLoad] = {}
    for stream in streams:
        location = stream.location
        descriptors = read_device_descriptors(location) if location is not None else None
        if location is None or descriptors is None:
            estimated.append(stream)
            continue
        try:
            reserved = reservation(descriptors, stream.pixel_format, stream.width, stream.height, stream.fps,
                                   location.speed_mbps, stream.payload_bytes)  # fmt: skip
        except ValueError as exc:
            problems.append(f"camera {stream.view} ({stream.path}, USB {location.bus_port}) cannot stream "
                            f"{_describe(stream)}: {exc}")  # fmt: skip
            continue
        key, name, kind, unit, limit = _domain(location)
        load = domains.setdefault(key, PortLoad(name, location.controller, location.bus, kind, unit, limit))
        cost = float(reserved.bytes_per_interval)
        if kind == "ehci bus" and reserved.bytes_per_interval:
            cost = float(ehci_iso_us(reserved.bytes_per_interval))
        load.load += cost
        load.views.append(stream.view)
        load.cameras[stream.view] = {
            "alternate": reserved.alternate,
            "bytes_per_interval": reserved.bytes_per_interval,
            "interval_us": reserved.interval_us,
            "required_bytes": reserved.required_bytes,
            "cost": cost,
            "fps": round(reserved.fps, 3),
            "basis": reserved.basis,
            "port": location.bus_port,
        }
    loads: list[BusLoad | PortLoad] = sorted(domains.values(), key=lambda d: d.domain)
    for load in loads:
        if isinstance(load, PortLoad) and load.over:
            each = ", ".join(
                f"{view} alt {c['alternate']} {c['bytes_per_interval']} B" for view, c in load.cameras.items()
            )
            problems.append(
                f"{load.domain}: {len(load.views)} camera(s) reserve {load.load:g} of its {load.limit:g} {load.unit} "
                f"[{each}]"
            )
            recable.append(_recable(load))
    estimate_loads, estimate_problems = _estimate_problems(estimated)
    return UsbPlan(loads + estimate_loads, problems + estimate_problems, recable, list(problems))


def _recable(load: PortLoad) -> str:
    """Which cameras to move off an over-budget domain: the first ones that fit stay, the rest move."""
    kept, used = [], 0.0
    for view in load.views:
        cost = load.cameras[view]["cost"]
        if used + cost <= load.limit:
            kept.append(view)
            used += cost
    moved = [v for v in load.views if v not in kept]
    target = "another root port or host controller" if load.kind == "xhci root port" else "another host controller"
    if load.kind == "transaction translator":
        target = "a multi-TT hub, another hub or a high-speed camera"
    return (
        f"{load.domain}: keep {', '.join(kept) or 'none'} ({used:g} of {load.limit:g} {load.unit}); move "
        + ", ".join(f"{view} (USB {load.cameras[view]['port']})" for view in moved)
        + f" to {target}"
    )


def _describe(stream: Stream) -> str:
    return (
        f"{stream.pixel_format} {stream.width}x{stream.height} at {stream.fps:g} fps "
        f"(~{stream.bytes_per_s * 8e-6:.0f} Mbit/s)"
    )


def translate_stream_error(
    exc: OSError, view: str, path: str, location: UsbLocation | None, stream: str = ""
) -> Exception:
    """The project's error for an OSError from a camera's ioctl or read: ENOSPC (from VIDIOC_STREAMON) is USB
    bandwidth, ENODEV/ENXIO/EIO/ESHUTDOWN a vanished camera, ETIMEDOUT a timeout; anything else a DeviceError."""
    where = f"camera {view} ({path}"
    where += f", USB {location.bus_port} on {location.bus_name})" if location is not None else ")"
    code = exc.errno
    if code == errno.ENOSPC:
        on = f"host controller {location.bus_name}" if location is not None else "its USB host controller"
        return USBBandwidthError(
            f"{where} could not start streaming{' ' + stream if stream else ''}: {on} has no isochronous bandwidth "
            "left (VIDIOC_STREAMON: No space left on device, which is USB bandwidth, not a full disk). Lower the fps "
            "or size, use MJPG, or move some cameras to another controller; `rig probe` shows which cameras share it"
        )
    if code in (errno.ENODEV, errno.ENXIO, errno.EIO, errno.ESHUTDOWN, errno.ENOENT):
        return CameraDisconnected(f"{where} disconnected ({exc.strerror or exc}); check its USB cable and hub")
    if code == errno.ETIMEDOUT:
        return DeviceTimeout(f"{where} timed out ({exc.strerror or exc})")
    return DeviceError(f"{where}: {exc.strerror or exc}")
