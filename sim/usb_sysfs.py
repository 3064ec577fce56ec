"""A simulated sysfs and /dev tree of USB cameras, laid out as Linux lays them out, for tests of topology discovery,
identity resolution, bandwidth plans and `rig probe` without hardware.

    <root>/sys/devices/pci0000:00/<pci>/usb<bus>/<bus>-<chain>/<bus>-<chain>:1.0/video4linux/video<N>/{name,index}
    <root>/sys/devices/pci0000:00/<pci>/usb<bus>/<bus>-<chain>/descriptors (raw device + configuration descriptors)
    <root>/sys/class/video4linux/video<N> -> ../../devices/.../video4linux/video<N>, and its `device` link
    <root>/dev/video<N> (a plain file standing in for the device node)
    <root>/dev/v4l/by-path/pci-<pci>-usb-0:<chain>:1.0-video-index<i> -> ../../video<N>
    <root>/dev/v4l/by-id/usb-<manufacturer>_<product>_<serial>-video-index<i> -> ../../video<N>
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class FakeCamera:
    """One UVC camera: its capture node video<node> (and metadata node video<node+1> when `metadata_node`)."""

    node: int
    pci: str = "0000:00:14.0"
    bus: int = 1
    chain: str = "1"
    speed_mbps: float = 480.0
    bus_speed_mbps: float = 480.0
    serial: str = ""
    vendor_id: str = "32e4"
    product_id: str = "9230"
    manufacturer: str = "HD USB Camera"
    product: str = "HD USB Camera"
    metadata_node: bool = True
    descriptors: bytes = b""  # the raw `descriptors` file (device + configuration descriptors); none when empty
    controller_class: str = "0x0c0330"  # the host controller's PCI class: 0x0c0330 xHCI, 0x0c0320 EHCI


def _write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text + "\n")


def _link(link: Path, target: Path) -> None:
    link.parent.mkdir(parents=True, exist_ok=True)
    if link.is_symlink():
        link.unlink()
    link.symlink_to(os.path.relpath(target, link.parent))


def build_tree(root: str | os.PathLike[str], cameras: list[FakeCamera]) -> tuple[Path, Path]:
    """Lay out the cameras under `root`; returns (sysfs root, dev root)."""
    root = Path(root)
    sys_root, dev_root = root / "sys", root / "dev"
    for camera in cameras:
        controller = sys_root / "devices" / "pci0000:00" / camera.pci
        _write(controller / "class", camera.controller_class)
        hub = controller / f"usb{camera.bus}"
        _write(hub / "busnum", str(camera.bus))
        _write(hub / "speed", f"{camera.bus_speed_mbps:g}")
        _write(hub / "devpath", "0")
        device = hub
        for depth in range(1, len(camera.chain.split(".")) + 1):  # every hub on the way down
            device = device / f"{camera.bus}-{'.'.join(camera.chain.split('.')[:depth])}"
        facts = {
            "busnum": str(camera.bus),
            "devnum": str(camera.node + 2),
            "devpath": camera.chain,
            "speed": f"{camera.speed_mbps:g}",
            "idVendor": camera.vendor_id,
            "idProduct": camera.product_id,
            "manufacturer": camera.manufacturer,
            "product": camera.product,
        }
        if camera.serial:
            facts["serial"] = camera.serial
        for name, value in facts.items():
            _write(device / name, value)
        if camera.descriptors:
            (device / "descriptors").write_bytes(camera.descriptors)
        interface = device / f"{camera.bus}-{camera.chain}:1.0"
        nodes = [(camera.node, 0)] + ([(camera.node + 1, 1)] if camera.metadata_node else [])
        for number, index in nodes:
            entry = interface / "video4linux" / f"video{number}"
            _write(entry / "name", camera.product)
            _write(entry / "index", str(index))
            _link(entry / "device", interface)
            _link(sys_root / "class" / "video4linux" / f"video{number}", entry)
            node = dev_root / f"video{number}"
            _write(node, "")
            _link(dev_root / "v4l" / "by-path" / f"pci-{camera.pci}-usb-0:{camera.chain}:1.0-video-index{index}", node)
            by_id = f"usb-{camera.manufacturer}_{camera.product}_{camera.serial or 'none'}".replace(" ", "_")
            _link(dev_root / "v4l" / "by-id" / f"{by_id}-video-index{index}", node)
    return sys_root, dev_root
