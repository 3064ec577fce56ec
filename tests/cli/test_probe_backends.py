"""`rig probe` and `rig capture` on the hardware backends, as an operator runs them (real subprocesses): a simulated
sysfs//dev tree of USB cameras stands in for the kernel's, and recorded videos for the cameras' streams."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from rig.config import load_config
from rig.drivers.usb import MJPEG_BYTES_PER_PIXEL
from rig.drivers.usb_descriptors import read_hex_dump
from sim.usb_sysfs import FakeCamera, build_tree


def rig(*args: str, cwd: Path, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "rigctl", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=120
    )


def last_json(process: subprocess.CompletedProcess) -> dict:
    return json.loads(process.stdout.strip().splitlines()[-1])


@pytest.fixture
def tree(tmp_path: Path, clean_env: dict) -> tuple[Path, Path, dict]:
    cameras = [
        FakeCamera(0, chain="1.1", serial="CAM0"),
        FakeCamera(2, chain="1.2", serial="CAM1"),
        FakeCamera(4, pci="0000:05:00.0", bus=3, chain="4"),  # on another controller, not in the config
    ]
    sys_root, dev_root = build_tree(tmp_path / "host", cameras)
    env = {**clean_env, "RIG_SYSFS_ROOT": str(sys_root), "RIG_DEV_ROOT": str(dev_root)}
    return sys_root, dev_root, env


def v4l2_toml(path: Path, views: dict[str, str], cols: int, fmt: str = "MJPG") -> Path:
    lines = [
        "[rig]",
        'backend = "v4l2"',
        "rows = 1",
        f"cols = {cols}",
        "[cameras]",
        "width = 160",
        "height = 120",
        f'pixel_format = "{fmt}"',
        "[turntable]",
        "enabled = false",
    ]
    for view, device in views.items():
        lines += [f"[cameras.views.{view}]", f'device = "{device}"']
    path.write_text("\n".join(lines) + "\n")
    return path


def test_probe_lists_each_camera_with_path_usb_chain_and_controller(tree, tmp_path: Path) -> None:
    _, dev_root, env = tree
    by_path = sorted((dev_root / "v4l" / "by-path").glob("pci-0000:00:14.0-*index0"))
    config = v4l2_toml(tmp_path / "rig.toml", {"r0c0": str(by_path[0]), "r0c1": str(by_path[1])}, cols=2)
    process = rig("probe", "--rig", str(config), "--json", cwd=tmp_path, env=env)
    assert process.returncode == 0, process.stderr
    report = last_json(process)
    assert report["ok"] is True and report["backend"] == "v4l2"
    first = report["cameras"]["r0c0"]
    assert first["state"] == "present" and first["device"] == str(by_path[0]) and first["node"] == "video0"
    assert first["usb"]["bus_port"] == "1-1.1" and first["usb"]["controller"] == "0000:00:14.0"
    assert first["usb"]["serial"] == "CAM0" and first["usb"]["speed_mbps"] == 480
    assert "cannot query" in first["error"]  # the simulated node answers no ioctl: formats and controls need a device
    (load,) = report["bandwidth"]
    assert load["views"] == ["r0c0", "r0c1"] and load["over"] is False
    assert load["load_mbit_s"] == pytest.approx(2 * 160 * 120 * MJPEG_BYTES_PER_PIXEL * 30 * 8e-6, abs=0.1)
    assert [n["device"] for n in report["unconfigured"]] == [str(dev_root / "video4")]
    text = rig("probe", "--rig", str(config), cwd=tmp_path, env=env).stdout
    assert "r0c1   present" in text and "USB 1-1.2 on 0000:00:14.0" in text and "not configured" in text


def test_probe_names_a_missing_camera_and_an_over_budget_bus_and_fails(tree, tmp_path: Path) -> None:
    _, dev_root, env = tree
    gone = "/dev/v4l/by-path/pci-0000:00:14.0-usb-0:1.7:1.0-video-index0"
    config = v4l2_toml(
        tmp_path / "rig.toml", {"r0c0": str(dev_root / "video0"), "r0c1": str(dev_root / "video2"), "r0c2": gone},
        cols=3, fmt="YUYV",
    )  # fmt: skip
    config.write_text(config.read_text().replace("width = 160\nheight = 120", "width = 1280\nheight = 720"))
    process = rig("probe", "--rig", str(config), "--json", cwd=tmp_path, env=env)
    assert process.returncode == 1
    report = last_json(process)
    assert report["cameras"]["r0c2"]["state"] == "missing"
    problems = " | ".join(report["problems"])
    assert "camera r0c2 (grid row 0, column 2) is missing" in problems and gone in problems
    assert "0000:00:14.0 bus 1 (USB 2.0, 480 Mbit/s) is over budget" in problems
    assert "error: rig probe found 2 problem(s)" in process.stderr


def test_probe_reports_bad_identities_instead_of_a_traceback(tree, tmp_path: Path) -> None:
    _, dev_root, env = tree
    config = v4l2_toml(tmp_path / "rig.toml", {"r0c0": str(dev_root / "video0"), "r0c1": str(dev_root / "video0")}, 2)
    process = rig("probe", "--rig", str(config), "--json", cwd=tmp_path, env=env)
    assert process.returncode == 1 and "Traceback" not in process.stderr
    assert "name the same camera" in last_json(process)["problems"][0]


def jpeg(seed: int) -> bytes:
    image = np.random.default_rng(seed).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    return cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes()


def test_rig_capture_on_the_v4l2_backend_from_recordings(tmp_path: Path, clean_env: dict) -> None:
    recordings = {}
    for view in ("r0c0", "r0c1"):
        frames = [jpeg(100 * int(view[-1]) + k) for k in range(8)]
        path = tmp_path / f"{view}.avi"
        writer = cv2.VideoWriter(str(path), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (160, 120),
                                 [cv2.VIDEOWRITER_PROP_RAW_VIDEO, 1])  # fmt: skip
        for data in frames:
            writer.write(np.frombuffer(data, np.uint8).reshape(1, -1))
        writer.release()
        recordings[view] = (path, frames)
    config = v4l2_toml(tmp_path / "rig.toml", {v: str(p) for v, (p, _) in recordings.items()}, cols=2)
    assert load_config(config).rig.backend == "v4l2"
    process = rig("capture", "--subject", "4", "--rig", str(config), "--data", str(tmp_path / "data"), "--json",
                  cwd=tmp_path, env=clean_env)  # fmt: skip
    assert process.returncode == 0, process.stderr
    summary = last_json(process)
    assert summary["complete"] is True and summary["backend"] == "v4l2"
    manifest = json.loads((Path(summary["capture_dir"]) / "manifest.json").read_text())
    assert manifest["sync"]["kind"] == "software grouping"
    for view, entry in manifest["framesets"][0]["views"].items():
        assert (Path(summary["capture_dir"]) / entry["path"]).read_bytes() in recordings[view][1]
    assert manifest["camera_settings"]["r0c0"]["recording"] is True


def test_rig_probe_on_the_oak_backend_without_devices(tmp_path: Path, clean_env: dict) -> None:
    config = tmp_path / "oak.toml"
    config.write_text('[rig]\nbackend = "oak"\nrows = 1\ncols = 1\n[turntable]\nenabled = false\n')
    process = rig("probe", "--rig", str(config), "--json", cwd=tmp_path, env=clean_env)
    assert process.returncode == 1 and "Traceback" not in process.stderr
    report = last_json(process)
    assert report["oak_devices"] == [] and report["cameras"]["r0c0"]["state"] == "missing"


def test_probe_bandwidth_prints_the_plan_by_reservation_and_what_to_recable(tmp_path: Path, clean_env: dict) -> None:
    """Three StreamCams (their real descriptors) on one xHCI root port at 640x480 MJPEG 30 fps: each reserves
    alt 10 (2688 B per microframe), the third does not fit the port's 6000 B and is named to move."""
    raw = read_hex_dump(
        (Path(__file__).parent.parent / "data" / "usb" / "logitech-streamcam-046d-0893.hex").read_text()
    )
    cameras = [FakeCamera(2 * i, chain=f"2.{i + 1}", serial=f"S{i}", descriptors=raw) for i in range(3)]
    sys_root, dev_root = build_tree(tmp_path / "host", cameras)
    env = {**clean_env, "RIG_SYSFS_ROOT": str(sys_root), "RIG_DEV_ROOT": str(dev_root)}
    config = v4l2_toml(tmp_path / "rig.toml", {f"r0c{i}": str(dev_root / f"video{2 * i}") for i in range(3)}, cols=3)
    config.write_text(config.read_text().replace("width = 160\nheight = 120", "width = 640\nheight = 480"))
    process = rig("probe", "--bandwidth", "--rig", str(config), "--json", cwd=tmp_path, env=env)
    assert process.returncode == 1
    report = last_json(process)
    (load,) = report["bandwidth"]
    assert load["kind"] == "xhci root port" and load["load"] == 8064 and load["limit"] == 6000 and load["over"]
    assert {c["alternate"] for c in load["cameras"].values()} == {10}
    assert report["recable"] == [
        "0000:00:14.0 bus 1 root port 2 (USB 2.0): keep r0c0, r0c1 (5376 of 6000 B/microframe); move r0c2 "
        "(USB 1-2.3) to another root port or host controller"
    ]
    text = rig("probe", "--bandwidth", "--rig", str(config), cwd=tmp_path, env=env).stdout
    assert "root port 2 (USB 2.0): 8064 of 6000 B/microframe (134 %)  OVER BUDGET" in text
    assert "r0c2   USB 1-2.3" in text and "alt 10 2688 B (needs 2317 B" in text and "re-cable: " in text
