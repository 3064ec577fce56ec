"""USB descriptors as the kernel keeps them (`/sys/bus/usb/devices/<dev>/descriptors`: the 18-byte device descriptor
followed by every configuration's full descriptor set, as read from the device), parsed into what the bandwidth plan
needs: each interface's alternate settings and endpoints, and the UVC VideoStreaming class descriptors (formats,
frames with their sizes, dwMaxVideoFrameBufferSize and frame intervals).

Layouts: USB 2.0 spec chapter 9.6 (device, configuration, interface, endpoint descriptors; wMaxPacketSize bits 10..0
are the packet size, bits 12..11 the additional transactions per microframe of a high-speed isochronous or interrupt
endpoint); USB 3.x 9.6.7 (the SuperSpeed endpoint companion, wBytesPerInterval); UVC 1.5 sections 3.9.2
(VS interface descriptors: uncompressed 0x04/0x05, MJPEG 0x06/0x07, frame-based 0x10/0x11).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

from rig.errors import DeviceError

DEVICE, CONFIGURATION, INTERFACE, ENDPOINT, SS_ENDPOINT_COMPANION, CS_INTERFACE = 0x01, 0x02, 0x04, 0x05, 0x30, 0x24
VIDEO_CLASS, VIDEO_STREAMING = 0x0E, 0x02
_TRANSFER_TYPES = ("control", "isochronous", "bulk", "interrupt")
# The VS format GUIDs' first four bytes (UVC's FourCC) -> V4L2's name for the same format.
_GUID_FOURCC = {"YUY2": "YUYV", "Y800": "GREY", "NV12": "NV12", "UYVY": "UYVY", "I420": "YU12", "M420": "M420"}


@dataclass(frozen=True)
class Endpoint:
    """One endpoint of an alternate setting. `max_packet_size` is wMaxPacketSize as sent (with its transaction bits);
    `bytes_per_interval` is wBytesPerInterval of a SuperSpeed companion when there is one."""

    address: int
    attributes: int
    max_packet_size: int
    interval: int
    bytes_per_interval: int | None = None

    @property
    def transfer_type(self) -> str:
        return _TRANSFER_TYPES[self.attributes & 0x03]

    @property
    def is_in(self) -> bool:
        return bool(self.address & 0x80)

    @property
    def packet_bytes(self) -> int:
        """Bits 10..0 of wMaxPacketSize: the bytes of one transaction."""
        return self.max_packet_size & 0x07FF

    @property
    def transactions(self) -> int:
        """Transactions per (micro)frame: 1 + bits 12..11 of wMaxPacketSize (high speed; 1 otherwise)."""
        return 1 + ((self.max_packet_size >> 11) & 0x03)

    def payload_per_interval(self, speed_mbps: float) -> int:
        """Bytes this endpoint moves per service interval at a link of `speed_mbps`: what uvcvideo's
        uvc_endpoint_max_bpi() calls its bandwidth (SuperSpeed: wBytesPerInterval; high speed: size x transactions;
        full speed: the size)."""
        if speed_mbps >= 5000 and self.bytes_per_interval is not None:
            return self.bytes_per_interval
        if speed_mbps >= 480:
            return self.packet_bytes * self.transactions
        return self.packet_bytes


@dataclass(frozen=True)
class AltSetting:
    interface: int
    alternate: int
    interface_class: int
    interface_subclass: int
    endpoints: tuple[Endpoint, ...]


@dataclass(frozen=True)
class VideoFrame:
    """One VS frame descriptor: size, the largest frame in bytes (dwMaxVideoFrameBufferSize; frame-based formats
    have none: 0) and the frame intervals it offers in 100 ns units (discrete list, or min/max/step when
    `continuous`)."""

    index: int
    width: int
    height: int
    max_frame_bytes: int
    max_bit_rate: int
    default_interval: int
    intervals: tuple[int, ...]
    continuous: bool = False

    def fps_offered(self) -> list[float]:
        return [round(1e7 / i, 3) for i in self.intervals if i > 0]

    def nearest_interval(self, fps: float) -> int:
        """The interval UVC would pick for `fps` (nearest offered; a continuous range is clamped and stepped)."""
        wanted = round(1e7 / fps)
        if self.continuous:
            low, high, step = self.intervals
            clamped = min(max(wanted, low), high)
            return low + round((clamped - low) / step) * step if step else clamped
        return min(self.intervals, key=lambda i: abs(i - wanted))


@dataclass(frozen=True)
class VideoFormat:
    index: int
    kind: str  # uncompressed | mjpeg | frame-based
    pixel_format: str  # V4L2 name: MJPG, YUYV, GREY, ...
    bits_per_pixel: int
    frames: tuple[VideoFrame, ...]

    def frame(self, width: int, height: int) -> VideoFrame | None:
        return next((f for f in self.frames if (f.width, f.height) == (width, height)), None)


@dataclass(frozen=True)
class VideoStreamingInterface:
    """A UVC VideoStreaming interface: its formats and alternate settings (alt 0 has no bandwidth; an interface
    whose alt 0 has the video endpoint streams by bulk and reserves none)."""

    interface: int
    endpoint_address: int
    formats: tuple[VideoFormat, ...]
    alt_settings: tuple[AltSetting, ...]

    def format(self, pixel_format: str) -> VideoFormat | None:
        return next((f for f in self.formats if f.pixel_format == pixel_format), None)

    @property
    def uses_bulk(self) -> bool:
        return any(
            e.address == self.endpoint_address and e.transfer_type == "bulk"
            for alt in self.alt_settings
            for e in alt.endpoints
        )

    def isochronous_settings(self) -> list[tuple[int, Endpoint]]:
        """(alternate setting, its video endpoint) for every alt with an isochronous video endpoint, in order."""
        found = []
        for alt in self.alt_settings:
            for endpoint in alt.endpoints:
                if endpoint.address == self.endpoint_address and endpoint.transfer_type == "isochronous":
                    found.append((alt.alternate, endpoint))
        return found


@dataclass(frozen=True)
class UsbDescriptors:
    vendor_id: int | None
    product_id: int | None
    bcd_usb: int | None
    alt_settings: tuple[AltSetting, ...]
    video_streams: tuple[VideoStreamingInterface, ...] = field(default_factory=tuple)


def _u16(data: bytes, at: int) -> int:
    return struct.unpack_from("<H", data, at)[0]


def _u32(data: bytes, at: int) -> int:
    return struct.unpack_from("<I", data, at)[0]


def _frame(d: bytes, frame_based: bool) -> VideoFrame:
    index, width, height = d[3], _u16(d, 5), _u16(d, 7)
    if frame_based:  # UVC 1.5 table 3-? (frame-based): no dwMaxVideoFrameBufferSize
        max_bit_rate, max_bytes, default, kind, first = _u32(d, 13), 0, _u32(d, 17), d[21], 26
    else:
        max_bit_rate, max_bytes, default, kind, first = _u32(d, 13), _u32(d, 17), _u32(d, 21), d[25], 26
    count = 3 if kind == 0 else kind
    if first + 4 * count > len(d):
        raise ValueError(f"frame descriptor {index} ({width}x{height}) is shorter than its {count} intervals")
    intervals = tuple(_u32(d, first + 4 * k) for k in range(count))
    return VideoFrame(index, width, height, max_bytes, max_bit_rate, default, intervals, continuous=kind == 0)


def parse_descriptors(data: bytes, where: str = "descriptors") -> UsbDescriptors:
    """Parse a device's raw descriptors (the sysfs `descriptors` file, or a configuration descriptor set alone).
    DeviceError naming `where` and the byte offset when the data is malformed."""
    try:
        return _parse(bytes(data))
    except (ValueError, IndexError, struct.error) as exc:
        raise DeviceError(f"{where}: malformed USB descriptors ({exc})") from None


def _parse(data: bytes) -> UsbDescriptors:
    vendor = product = bcd = None
    alts: list[AltSetting] = []
    current: dict | None = None
    streams: dict[int, dict] = {}
    offset = 0
    while offset < len(data):
        length = data[offset]
        if length < 2 or offset + length > len(data):
            raise ValueError(f"descriptor at byte {offset} has length {length} past the end ({len(data)} bytes)")
        d = data[offset : offset + length]
        kind = d[1]
        if kind == DEVICE and length >= 18:
            bcd, vendor, product = _u16(d, 2), _u16(d, 8), _u16(d, 10)
        elif kind == CONFIGURATION:
            total = _u16(d, 2)
            if offset + total > len(data):
                raise ValueError(f"configuration at byte {offset} says {total} bytes; {len(data) - offset} remain")
        elif kind == INTERFACE and length >= 9:
            if current is not None:
                alts.append(_alt(current))
            current = {"interface": d[2], "alternate": d[3], "class": d[5], "subclass": d[6], "endpoints": []}
            if d[5] == VIDEO_CLASS and d[6] == VIDEO_STREAMING:
                streams.setdefault(d[2], {"endpoint": None, "formats": [], "format": None})
        elif kind == ENDPOINT and length >= 7 and current is not None:
            current["endpoints"].append(Endpoint(d[2], d[3], _u16(d, 4), d[6]))
        elif kind == SS_ENDPOINT_COMPANION and length >= 6 and current is not None and current["endpoints"]:
            last = current["endpoints"].pop()
            current["endpoints"].append(
                Endpoint(last.address, last.attributes, last.max_packet_size, last.interval, _u16(d, 4))
            )
        elif kind == CS_INTERFACE and current is not None and current["interface"] in streams and length >= 3:
            _video_streaming(streams[current["interface"]], d)
        offset += length
    if current is not None:
        alts.append(_alt(current))
    video = []
    for number, stream in sorted(streams.items()):
        if stream["format"] is not None:
            stream["formats"].append(_close_format(stream["format"]))
        video.append(
            VideoStreamingInterface(
                number,
                stream["endpoint"] if stream["endpoint"] is not None else _first_in_endpoint(alts, number),
                tuple(stream["formats"]),
                tuple(a for a in alts if a.interface == number),
            )
        )
    return UsbDescriptors(vendor, product, bcd, tuple(alts), tuple(video))


def _alt(current: dict) -> AltSetting:
    return AltSetting(
        current["interface"], current["alternate"], current["class"], current["subclass"], tuple(current["endpoints"])
    )


def _first_in_endpoint(alts: list[AltSetting], interface: int) -> int:
    for alt in alts:
        if alt.interface == interface:
            for endpoint in alt.endpoints:
                if endpoint.is_in:
                    return endpoint.address
    return 0


def _video_streaming(stream: dict, d: bytes) -> None:
    subtype = d[2]
    if subtype == 0x01 and len(d) >= 7:  # VS_INPUT_HEADER: bEndpointAddress at byte 6
        stream["endpoint"] = d[6]
    elif subtype in (0x04, 0x06, 0x10):  # a format: uncompressed, MJPEG, frame-based
        if stream["format"] is not None:
            stream["formats"].append(_close_format(stream["format"]))
        if subtype == 0x06:
            stream["format"] = {"index": d[3], "kind": "mjpeg", "pixel_format": "MJPG", "bpp": 0, "frames": []}
        else:
            fourcc = d[5:9].decode("ascii", errors="replace")
            kind = "uncompressed" if subtype == 0x04 else "frame-based"
            name = _GUID_FOURCC.get(fourcc, fourcc.strip("\x00 "))
            if kind == "frame-based" and fourcc in ("H264", "HEVC", "MJPG"):
                name = fourcc
            stream["format"] = {"index": d[3], "kind": kind, "pixel_format": name, "bpp": d[21], "frames": []}
    elif subtype in (0x05, 0x07, 0x11) and stream["format"] is not None:
        stream["format"]["frames"].append(_frame(d, frame_based=subtype == 0x11))


def _close_format(open_format: dict) -> VideoFormat:
    return VideoFormat(
        open_format["index"],
        open_format["kind"],
        open_format["pixel_format"],
        open_format["bpp"],
        tuple(open_format["frames"]),
    )


def read_hex_dump(text: str) -> bytes:
    """Bytes from a hex dump (`12 01 00 02 ...`; `#` starts a comment), the form the test fixtures are kept in."""
    words = []
    for line in text.splitlines():
        words += line.split("#", 1)[0].split()
    return bytes(int(w, 16) for w in words)


# --- what a camera reserves -----------------------------------------------------------------------------------------
UVC_PAYLOAD_HEADER_BYTES = 12  # the largest UVC payload header (UVC 1.5 2.4.3.3): one per (micro)frame's payload


@dataclass(frozen=True)
class Reservation:
    """What one camera reserves at one mode: the alternate setting and its bytes per (micro)frame
    (`bytes_per_interval`, 0 for bulk streaming), the worst-case payload it was chosen for (`required_bytes`), the
    frame rate the camera will run at (UVC's nearest interval), and how it was decided (`basis`)."""

    alternate: int | None
    bytes_per_interval: int
    interval_us: int
    required_bytes: int
    fps: float
    basis: str  # "descriptors: worst case", "measured dwMaxPayloadTransferSize", "bulk"
    endpoint: Endpoint | None = None


def worst_case_payload(fmt: VideoFormat, frame: VideoFrame, fps: float, speed_mbps: float) -> int:
    """Bytes per service interval (125 us microframe at high speed and above, 1 ms frame at full speed) that carry
    the format's largest frame within one frame interval, plus one UVC payload header. The largest frame is
    dwMaxVideoFrameBufferSize (MJPEG frames never exceed it), width x height x bits per pixel for an uncompressed
    format without it, and dwMaxBitRate / fps for a frame-based format."""
    if frame.max_frame_bytes:
        frame_bytes = frame.max_frame_bytes
    elif fmt.kind == "uncompressed":
        frame_bytes = frame.width * frame.height * fmt.bits_per_pixel // 8
    else:
        frame_bytes = int(frame.max_bit_rate / 8 / fps)
    per_second = 8000 if speed_mbps >= 480 else 1000
    return -(-int(frame_bytes * fps) // per_second) + UVC_PAYLOAD_HEADER_BYTES


def reservation(
    descriptors: UsbDescriptors,
    pixel_format: str,
    width: int,
    height: int,
    fps: float,
    speed_mbps: float,
    payload_bytes: int | None = None,
) -> Reservation:
    """The alternate setting uvcvideo will choose for this mode and what it reserves.

    uvcvideo (drivers/media/usb/uvc/uvc_video.c, uvc_video_start_transfer) takes the camera's
    dwMaxPayloadTransferSize from the probe/commit negotiation and selects the alternate setting with the smallest
    endpoint bandwidth (uvc_endpoint_max_bpi) that is at least that; its FIX_BANDWIDTH quirk recomputes the figure
    for uncompressed formats only. The negotiated figure needs the camera to answer a probe (so, usually, streaming
    rights); without it (`payload_bytes` None) the rule here takes the worst case of the mode (`worst_case_payload`),
    which is the least any camera that delivers its largest frame on time can ask for. Cameras may ask for more (many
    ask the largest setting for MJPEG): give the measured figure (uvcvideo's "Device requested N B/frame bandwidth"
    with the module's `trace=0x400`) as `payload_bytes` where known. ValueError saying why when the mode does not
    exist or no setting is fast enough (uvcvideo: "No fast enough alt setting", EIO)."""
    stream = next((s for s in descriptors.video_streams if s.format(pixel_format) is not None), None)
    if stream is None:
        offered = sorted({f.pixel_format for s in descriptors.video_streams for f in s.formats})
        raise ValueError(f"it offers no {pixel_format} format (it has {', '.join(offered) or 'no UVC formats'})")
    fmt = stream.format(pixel_format)
    assert fmt is not None
    frame = fmt.frame(width, height)
    if frame is None:
        sizes = ", ".join(f"{f.width}x{f.height}" for f in fmt.frames)
        raise ValueError(f"its {pixel_format} format has no {width}x{height} frame (it has {sizes})")
    interval = frame.nearest_interval(fps)
    actual_fps = 1e7 / interval if interval else fps
    required = payload_bytes if payload_bytes is not None else worst_case_payload(fmt, frame, actual_fps, speed_mbps)
    basis = "measured dwMaxPayloadTransferSize" if payload_bytes is not None else "descriptors: worst case"
    interval_us = 125 if speed_mbps >= 480 else 1000
    if stream.uses_bulk:
        return Reservation(None, 0, interval_us, required, actual_fps, "bulk")
    best: tuple[int, Endpoint] | None = None
    for alternate, endpoint in stream.isochronous_settings():
        size = endpoint.payload_per_interval(speed_mbps)
        if size >= required and (best is None or size < best[1].payload_per_interval(speed_mbps)):
            best = (alternate, endpoint)
    if best is None:
        largest = max((e.payload_per_interval(speed_mbps) for _, e in stream.isochronous_settings()), default=0)
        raise ValueError(
            f"{pixel_format} {width}x{height} at {actual_fps:g} fps needs {required} B per "
            f"{'microframe' if interval_us == 125 else 'frame'} and its largest alternate setting moves {largest} B"
        )
    alternate, endpoint = best
    size = endpoint.payload_per_interval(speed_mbps)
    if speed_mbps >= 480 and endpoint.interval > 1:  # served every 2^(bInterval-1) microframes
        size = -(-size // (1 << (endpoint.interval - 1)))
    return Reservation(alternate, size, interval_us, required, actual_fps, basis, endpoint)
