"""OAK cameras through depthai 3 on the host: discovery before any pipeline, identities, and the host-side half of
the backend (ReplayVideo colour, the recorded depth of each colour frame, host Sync) behind OakCamera, the software
sync, the runner and the store. The device half (Camera + StereoDepth on an OAK) runs with RIG_HARDWARE=1."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from capture.plans import Acquire, CapturePlan
from capture.runner import Runner
from capture.store import CaptureStore, depth_from_png, verify_capture
from rig.config import RigConfig
from rig.drivers.oak import available_devices, open_oak_cameras, resolve_oak_views
from rig.errors import CameraErrors, CameraNotFound, ConfigError
from rig.protocols import RigDevices
from rig.types import CameraId

W, H, FPS, N = 160, 120, 30.0, 6
hardware = pytest.mark.skipif(os.environ.get("RIG_HARDWARE") != "1", reason="needs an OAK camera (RIG_HARDWARE=1)")


def oak_config(views: dict[str, dict], rows: int = 1, cols: int = 1) -> RigConfig:
    return RigConfig().with_updates(
        rig={"backend": "oak", "rows": rows, "cols": cols},
        cameras={"width": W, "height": H, "fps": FPS, "views": views},
        turntable={"enabled": False},
    )


def recording(folder: Path, offset: int = 0) -> Path:
    """color.mp4 (frame i is grey level 40 i) and depth.npy (frame i is 500 + 100 i + offset mm everywhere)."""
    folder.mkdir(parents=True)
    writer = cv2.VideoWriter(str(folder / "color.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (W, H))
    for i in range(N):
        writer.write(np.full((H, W, 3), 40 * i, np.uint8))
    writer.release()
    depth = np.stack([np.full((H, W), 500 + 100 * i + offset, np.uint16) for i in range(N)])
    depth[:, :10, :10] = 0  # no surface
    np.save(folder / "depth.npy", depth)
    return folder


DEVICES = [
    {"device_id": "14442C10D13EABCE00", "name": "1.3", "state": "X_LINK_UNBOOTED"},
    {"device_id": "18443010F1A2B3C400", "name": "192.168.1.44", "state": "X_LINK_BOOTLOADER"},
]


def test_views_are_matched_to_discovered_devices_by_id_or_name() -> None:
    config = oak_config({"r0c0": {"serial": "14442C10D13EABCE00"}, "r0c1": {"device": "192.168.1.44"}}, cols=2)
    chosen = resolve_oak_views(config, DEVICES)
    assert chosen[CameraId(0, 0)]["name"] == "1.3" and chosen[CameraId(0, 1)]["device_id"] == "18443010F1A2B3C400"
    assert resolve_oak_views(oak_config({}), DEVICES[:1])[CameraId(0, 0)]["device_id"] == DEVICES[0]["device_id"]


def test_missing_duplicate_and_unnamed_oak_views() -> None:
    with pytest.raises(CameraErrors) as caught:
        resolve_oak_views(oak_config({"r0c0": {"serial": "NOPE"}}), DEVICES)
    error = caught.value.failures["r0c0"]
    assert isinstance(error, CameraNotFound) and "grid row 0, column 0" in str(error) and "'NOPE'" in str(error)
    with pytest.raises(ConfigError, match="name the same OAK camera"):
        both = {"r0c0": {"serial": "1.3"}, "r0c1": {"serial": DEVICES[0]["device_id"]}}
        resolve_oak_views(oak_config(both, cols=2), DEVICES)
    with pytest.raises(ConfigError, match=r"have no serial \(device id\) \[r0c1\]"):
        resolve_oak_views(oak_config({"r0c0": {"serial": "1.3"}}, cols=2), DEVICES)


def test_no_device_means_no_pipeline() -> None:
    """Discovery first: with nothing found, the error names every view and no pipeline is ever made (depthai's
    implicit device search would stall for ~11 s)."""
    made = []
    fake_dai = SimpleNamespace(
        Device=SimpleNamespace(getAllAvailableDevices=lambda: []),
        Pipeline=lambda *a: made.append(a),
    )
    with pytest.raises(CameraErrors) as caught:
        open_oak_cameras(oak_config({}, cols=2), fake_dai)
    assert sorted(caught.value.failures) == ["r0c0", "r0c1"] and made == []
    assert "found no OAK device" in str(caught.value)


def test_discovery_on_this_machine_is_quick() -> None:
    started = time.monotonic()
    found = available_devices()
    assert isinstance(found, list)
    assert time.monotonic() - started < 8  # a listing, not a connection attempt


def _stage(cameras: dict) -> None:
    for camera in cameras.values():
        camera.stage()


def test_replayed_colour_and_aligned_depth_come_through_the_host_side_pipeline(tmp_path: Path) -> None:
    folder = recording(tmp_path / "r0c0")
    cameras = open_oak_cameras(oak_config({"r0c0": {"device": str(folder)}}))
    camera = cameras[CameraId(0, 0)]
    camera.stage()
    try:
        frames = [camera.trigger().wait(5) for _ in range(8)]
        settings = camera.read_configuration()
    finally:
        camera.unstage()
    for frame in frames:
        index = frame.sequence % N
        assert frame.image is not None and frame.image.shape == (H, W, 3) and frame.image.dtype == np.uint8
        assert abs(float(np.median(frame.image)) - 40 * index) < 12  # this colour frame ...
        assert frame.depth is not None and frame.depth.dtype == np.float32
        assert frame.depth[50, 50] == pytest.approx((500 + 100 * index) * 1e-3)  # ... with its own depth, in metres
        assert frame.depth[0, 0] == 0  # no surface stays 0
        assert frame.metadata["depth_offset_ns"] == 0  # paired by the host Sync at equal stamps
    stamps = [f.timestamp_ns for f in frames]
    assert stamps == sorted(stamps) and abs(stamps[-1] - time.monotonic_ns()) < 2e9  # the host monotonic clock
    assert settings["pipeline"]["recording"] == str(folder) and settings["sync"]["kind"] == "software grouping"


def test_a_capture_on_the_oak_backend_stores_colour_and_depth(tmp_path: Path) -> None:
    views = {f"r0c{c}": {"device": str(recording(tmp_path / f"r0c{c}", offset=c))} for c in range(2)}
    cameras = open_oak_cameras(oak_config(views, cols=2))
    store = CaptureStore(tmp_path / "data")
    plan = CapturePlan("lightfield", (Acquire(0), Acquire(1)), "two framesets")
    with RigDevices("oak", cameras, on_close=lambda: [c.unstage() for c in cameras.values()]) as devices:
        result = Runner(devices, store).run(plan, 5)
    manifest = json.loads((result.capture_dir / "manifest.json").read_text())
    assert manifest["complete"] and verify_capture(result.capture_dir) == []
    assert manifest["sync"]["kind"] == "software grouping"
    for frameset in manifest["framesets"]:
        for view, entry in frameset["views"].items():
            depth = depth_from_png(cv2.imread(str(result.capture_dir / entry["depth"]["path"]), cv2.IMREAD_UNCHANGED))
            index = entry["sequence"] % N
            assert depth[60, 80] == pytest.approx((500 + 100 * index + int(view[-1])) * 1e-3, abs=1e-4)
            assert "device_timestamp_ns" in entry
    store.close()


@pytest.mark.hardware
@hardware
def test_a_real_oak_gives_colour_and_aligned_depth() -> None:
    found = available_devices()
    assert found, "no OAK device found"
    config = oak_config({"r0c0": {"serial": found[0]["device_id"]}}).with_updates(cameras={"width": 640, "height": 400})
    camera = open_oak_cameras(config)[CameraId(0, 0)]
    camera.stage()
    try:
        frames = [camera.trigger().wait(10) for _ in range(5)]
    finally:
        camera.unstage()
    for frame in frames:
        assert frame.image.shape == (400, 640, 3) and frame.depth.shape == (400, 640)
        assert np.count_nonzero(frame.depth) > 0
    assert abs(frames[-1].timestamp_ns - time.monotonic_ns()) < 2e9
