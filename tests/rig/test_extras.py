"""Hardware stacks are optional extras (pyproject.toml): a backend that needs a missing one raises ConfigError naming
the package and the `pip install 'lightfield-rig[EXTRA]'` line. A missing module is simulated by sys.modules[name] =
None, which makes `import name` raise ImportError as if the package were not installed."""

from __future__ import annotations

import sys

import pytest

from rig.drivers import oak, usb, v4l2
from rig.errors import ConfigError, RigError
from rig.types import CameraId

SETTINGS = {"width": 640, "height": 480, "fps": 30.0, "pixel_format": "MJPG"}


def _missing(monkeypatch: pytest.MonkeyPatch, *names: str) -> None:
    for name in names:
        monkeypatch.setitem(sys.modules, name, None)


def test_oak_without_depthai_names_the_oak_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    _missing(monkeypatch, "depthai")
    with pytest.raises(ConfigError, match=r"needs depthai.*pip install 'lightfield-rig\[oak\]'") as info:
        oak.available_devices()
    assert isinstance(info.value, RigError) and info.value.__cause__ is None


def test_v4l2_device_without_linuxpy_names_the_v4l2_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    _missing(monkeypatch, "linuxpy", "linuxpy.video", "linuxpy.video.device")
    identity = v4l2.CameraIdentity(CameraId(0, 0), "/dev/video0", "device", "/dev/video0", True)
    with pytest.raises(ConfigError, match=r"needs linuxpy.*pip install 'lightfield-rig\[v4l2\]'"):
        v4l2.default_source(identity, SETTINGS, "linuxpy", 0)
    # probe's per-device description reports it instead of a traceback
    described = v4l2.describe_device("/dev/video0")
    assert "lightfield-rig[v4l2]" in described["error"]


def test_v4l2_recordings_and_the_opencv_api_need_no_linuxpy(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    _missing(monkeypatch, "linuxpy", "linuxpy.video", "linuxpy.video.device")
    recording = tmp_path / "cam.mp4"
    recording.write_bytes(b"")
    replay = v4l2.CameraIdentity(CameraId(0, 0), str(recording), "device", str(recording), True, recording=True)
    assert type(v4l2.default_source(replay, SETTINGS, "linuxpy", 0)).__name__ == "OpenCVSource"
    device = v4l2.CameraIdentity(CameraId(0, 1), "/dev/video0", "device", "/dev/video0", True)
    assert type(v4l2.default_source(device, SETTINGS, "opencv", 0)).__name__ == "OpenCVSource"


@pytest.mark.parametrize(("module", "package"), [("usb", "pyusb"), ("libusb_package", "libusb-package")])
def test_usb_listing_without_pyusb_names_the_extra(monkeypatch: pytest.MonkeyPatch, module: str, package: str) -> None:
    _missing(monkeypatch, module, *(["usb.core"] if module == "usb" else []))
    with pytest.raises(ConfigError, match=rf"needs {package}, which is not installed.*lightfield-rig\[v4l2\]"):
        usb.pyusb_devices()
