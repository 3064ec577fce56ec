"""rig.toml loading: defaults, resolution order, and errors that name the file and the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from rig.config import BUILTIN, RigConfig, load_config, resolve_config
from rig.errors import ConfigError
from rig.types import CameraId


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "rig.toml"
    path.write_text(text)
    return path


def test_builtin_default_is_the_simulated_6x8_rig() -> None:
    config = RigConfig()
    assert config.rig.backend == "sim" and (config.rig.rows, config.rig.cols) == (6, 8)
    assert len(config.views) == 48 and str(config.views[0]) == "r0c0" and str(config.views[-1]) == "r5c7"
    assert config.source == BUILTIN


def test_per_view_identity_and_overrides(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        """
[rig]
backend = "v4l2"
[cameras]
exposure_us = 8000
[cameras.views.r1c2]
device = "/dev/v4l/by-path/pci-0000:00:14.0-usb-0:1.2:1.0-video-index0"
exposure_us = 12000
[turntable]
port = "/dev/ttyUSB0"
""",
    )
    config = load_config(path)
    assert config.rig.backend == "v4l2" and config.turntable.port == "/dev/ttyUSB0"
    assert config.view_settings(CameraId(1, 2))["exposure_us"] == 12000
    assert config.view_settings(CameraId(1, 2))["device"].endswith("video-index0")
    assert config.view_settings(CameraId(0, 0))["exposure_us"] == 8000


@pytest.mark.parametrize(
    ("text", "names"),
    [
        ('[rig]\nbackend = "webcam"\n', ["rig.backend", "webcam", "sim, v4l2, oak"]),
        ("[sim]\ncolumn_spacing_m = -1\n", ["sim.column_spacing_m"]),
        ('[sim]\ndistance_m = "far"\n', ["sim.distance_m", "far"]),
        ("[cameras]\nwidht = 640\n", ["cameras.widht", "unknown key"]),
        ("[cameras.views.r9c0]\nserial = 'x'\n", ["r9c0", "outside"]),
        ("[cameras.views.front]\nserial = 'x'\n", ["front", "camera id"]),
        ("[sim.faults]\ndisconnect = ['r0c0', 'x1']\n", ["x1"]),
        ("[rig\nbackend = 'sim'\n", ["not valid TOML"]),
    ],
)
def test_invalid_config_names_file_and_key(tmp_path: Path, text: str, names: list[str]) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as error:
        load_config(path)
    message = str(error.value)
    assert str(path) in message
    for name in names:
        assert name in message


def test_missing_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.toml")


def test_resolution_order(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("RIG_CONFIG", raising=False)
    assert resolve_config(None, cwd=tmp_path).source == BUILTIN
    local = write(tmp_path, "[rig]\nname = 'local'\n")
    assert resolve_config(None, cwd=tmp_path).rig.name == "local"
    env_file = tmp_path / "env.toml"
    env_file.write_text("[rig]\nname = 'from-env'\n")
    monkeypatch.setenv("RIG_CONFIG", str(env_file))
    assert resolve_config(None, cwd=tmp_path).rig.name == "from-env"
    explicit = tmp_path / "explicit.toml"
    explicit.write_text("[rig]\nname = 'explicit'\n")
    assert resolve_config(explicit, cwd=tmp_path).rig.name == "explicit"
    assert local.exists()


def test_with_updates_validates_again() -> None:
    assert RigConfig().with_updates(sim={"seed": 7}).sim.seed == 7
    with pytest.raises(ConfigError, match=r"sim\.seed"):
        RigConfig().with_updates(sim={"seed": "x"})
