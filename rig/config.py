"""The rig configuration (`rig.toml`): grid, per-view identity and settings, turntable port, backend, sim settings.

Resolution order (DESIGN.md): `--rig FILE`, else `$RIG_CONFIG`, else `./rig.toml` if present, else the built-in
simulated 6x8 rig. Every error names the file and the key.
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from rig.errors import ConfigError
from rig.types import CameraId, grid_ids

BACKENDS = ("sim", "v4l2", "oak")
BUILTIN = "<built-in simulated 6x8 rig>"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class RigSection(_Strict):
    name: str = "sim-6x8"
    backend: str = "sim"
    rows: int = Field(6, ge=1, le=32)
    cols: int = Field(8, ge=1, le=32)

    @field_validator("backend")
    @classmethod
    def _known_backend(cls, value: str) -> str:
        if value not in BACKENDS:
            raise ValueError(f"unknown backend {value!r}; choose one of {', '.join(BACKENDS)}")
        return value


class ViewSettings(_Strict):
    """Per-view identity and overrides of the camera defaults."""

    device: str | None = None  # e.g. /dev/v4l/by-path/pci-0000:00:14.0-usb-0:1.1:1.0-video-index0 (stable)
    serial: str | None = None
    exposure_us: float | None = Field(None, gt=0)
    gain: float | None = Field(None, ge=0)
    white_balance_k: float | None = Field(None, ge=1000, le=15000)


class CameraSection(_Strict):
    width: int = Field(640, ge=16, le=8192)
    height: int = Field(480, ge=16, le=8192)
    fps: float = Field(30.0, gt=0, le=1000)
    pixel_format: Literal["MJPG", "YUYV", "GREY"] = "MJPG"
    exposure_us: float = Field(10000.0, gt=0)
    gain: float = Field(1.0, ge=0)
    white_balance_k: float = Field(5000.0, ge=1000, le=15000)
    read_timeout_s: float = Field(5.0, gt=0)
    v4l2_api: Literal["linuxpy", "opencv"] = "linuxpy"  # how V4L2 devices are streamed (docs/drivers-cameras.md)
    # Autofocus is always turned off where a camera has it; focus_absolute sets the lens (the camera's own units,
    # its focus_absolute range), None keeps the position it has and records it.
    focus_absolute: int | None = Field(None, ge=0)
    fps_tolerance: float = Field(0.001, ge=0, le=0.5)  # relative: a camera running further off the fps is refused
    discard_frames: int = Field(0, ge=0, le=1000)  # frames each camera drops after every turntable move
    usb_payload_bytes: int | None = Field(None, gt=0, le=65536)  # measured dwMaxPayloadTransferSize (USB plan)
    views: dict[str, ViewSettings] = Field(default_factory=dict)

    @field_validator("views")
    @classmethod
    def _view_names(cls, value: dict[str, ViewSettings]) -> dict[str, ViewSettings]:
        for name in value:
            CameraId.parse(name)
        return value


class TurntableSection(_Strict):
    enabled: bool = True
    port: str = "sim://"  # a serial device (/dev/ttyUSB0), a pyserial URL, or sim:// for the simulated table
    baudrate: int = Field(115200, gt=0)
    # The rotary axis's letter on the GRBL controller, or auto: A when it reports four or more axes, else X (stock
    # GRBL 1.1 has X, Y, Z only; an A word there is error:20).
    axis: str = "auto"
    tolerance_deg: float = Field(0.05, gt=0)
    move_timeout_s: float = Field(60.0, gt=0)
    settle_s: float = Field(0.0, ge=0, le=60)  # wait after each move before the next frameset is exposed

    @field_validator("axis")
    @classmethod
    def _axis(cls, value: str) -> str:
        text = value.strip()
        if text.lower() == "auto":
            return "auto"
        if len(text) != 1 or text.upper() not in "XYZABC":
            raise ValueError(f"{value!r} is not a GRBL axis: use auto or one of X, Y, Z, A, B, C")
        return text.upper()


class TriggerSection(_Strict):
    """The hardware trigger board (LFTRIG/1, firmware/trigger/; docs/drivers-trigger.md) and which cameras take it."""

    enabled: bool = False
    port: str = ""  # a serial device (/dev/serial/by-id/usb-...), or a pyserial URL (trigger-emu:// for the emulator)
    baudrate: int = Field(115200, gt=0)
    rate_hz: float | None = Field(None, ge=0.1, le=1000)  # the pulse train's rate; None: cameras.fps
    width_us: int = Field(100, ge=100, le=100_000)  # pulse width (the board keeps 50 us low between pulses)
    # Views whose cameras take the pulse on a trigger input; the others free-run (most UVC webcams cannot be
    # triggered) and keep the software sync.
    views: list[str] = Field(default_factory=list)
    delay_us: float | None = Field(None, ge=0, le=1_000_000)  # pulse to frame timestamp; None: measured per capture
    tolerance_us: float | None = Field(None, gt=0)  # largest frame-to-pulse error matched; None: a quarter period

    @field_validator("views")
    @classmethod
    def _view_names(cls, value: list[str]) -> list[str]:
        for name in value:
            CameraId.parse(name)
        return value

    @model_validator(mode="after")
    def _usable(self) -> TriggerSection:
        if self.enabled and not self.port:
            raise ValueError("port: an enabled trigger board needs its serial port (e.g. /dev/serial/by-id/usb-...)")
        if self.rate_hz is not None and self.width_us + 50 > 1e6 / self.rate_hz:
            raise ValueError(
                f"width_us: {self.width_us} us leaves less than 50 us between pulses at {self.rate_hz:g} Hz"
            )
        return self


class SimTiming(_Strict):
    jitter_us: float = Field(200.0, ge=0)  # per-camera trigger-to-exposure jitter (1 sigma)
    drop_rate: float = Field(0.0, ge=0, le=0.5)  # probability that one trigger delivers no frame
    degrees_per_s: float = Field(0.0, ge=0)  # simulated table speed; 0 = moves complete at once


class SimFaults(_Strict):
    disconnect: list[str] = Field(default_factory=list)  # views that vanish ...
    disconnect_after: int = Field(0, ge=0)  # ... after this many triggers (retries and drops count)
    turntable_alarm_deg: float | None = None  # the table raises an alarm when a move crosses this angle
    disk_full_after_mb: float | None = Field(None, ge=0)  # the data root fills up after this many MB written
    loose: list[str] = Field(default_factory=list)  # views on a loose mount: each exposure turned at random ...
    loose_deg: float = Field(0.3, ge=0, le=10)  # ... by this much (1 sigma per axis) about the camera centre

    @field_validator("disconnect", "loose")
    @classmethod
    def _view_names(cls, value: list[str]) -> list[str]:
        for name in value:
            CameraId.parse(name)
        return value


class SimSection(_Strict):
    seed: int = 0
    column_spacing_m: float = Field(0.06, gt=0, le=1.0)
    row_spacing_m: float = Field(0.06, gt=0, le=1.0)
    distance_m: float = Field(1.0, gt=0.05, le=20.0)  # array plane to the turntable axis
    horizontal_fov_deg: float = Field(28.0, gt=1, lt=170)
    converge: bool = True  # cameras aimed at the turntable axis (False: all parallel)
    focal_jitter: float = Field(0.01, ge=0, le=0.2)  # relative, 1 sigma
    principal_point_jitter_px: float = Field(4.0, ge=0)
    distortion_k1: float = -0.06
    distortion_jitter: float = Field(0.02, ge=0)
    position_jitter_m: float = Field(0.002, ge=0)
    rotation_jitter_deg: float = Field(0.5, ge=0)
    color_gain_jitter: float = Field(0.04, ge=0, le=0.5)
    color_offset_jitter: float = Field(0.01, ge=0, le=0.2)
    noise_sigma: float = Field(1.5, ge=0)  # grey levels (of 255) of read noise; shot noise is added on top
    exposure: float = Field(1.0, gt=0)
    background_bgr: tuple[float, float, float] = (0.80, 0.78, 0.74)
    antialias: Literal["adaptive", "none", "2x2", "3x3", "4x4"] = "adaptive"
    depth: bool = False  # the sim cameras also deliver depth (like an OAK camera)
    timing: SimTiming = Field(default_factory=SimTiming)
    faults: SimFaults = Field(default_factory=SimFaults)


class RigConfig(_Strict):
    """The whole rig.toml. `source` is the file it came from (or BUILTIN)."""

    rig: RigSection = Field(default_factory=RigSection)
    cameras: CameraSection = Field(default_factory=CameraSection)
    turntable: TurntableSection = Field(default_factory=TurntableSection)
    trigger: TriggerSection = Field(default_factory=TriggerSection)
    sim: SimSection = Field(default_factory=SimSection)
    source: str = BUILTIN

    @model_validator(mode="after")
    def _views_on_grid(self) -> RigConfig:
        keys = [(f"cameras.views.{n}", n) for n in self.cameras.views]
        keys += [("sim.faults.disconnect", n) for n in self.sim.faults.disconnect]
        keys += [("sim.faults.loose", n) for n in self.sim.faults.loose]
        keys += [("trigger.views", n) for n in self.trigger.views]
        for key, name in keys:
            view = CameraId.parse(name)
            if view.row >= self.rig.rows or view.col >= self.rig.cols:
                raise ValueError(f"{key}: view {name} is outside the {self.rig.rows}x{self.rig.cols} grid")
        return self

    @property
    def views(self) -> list[CameraId]:
        """Every camera of the grid, row-major."""
        return grid_ids(self.rig.rows, self.rig.cols)

    def view_settings(self, view: CameraId) -> dict[str, Any]:
        """The effective settings of one view: the camera defaults with that view's overrides applied."""
        settings = self.cameras.model_dump(exclude={"views"})
        override = self.cameras.views.get(str(view))
        if override is not None:
            settings.update({k: v for k, v in override.model_dump().items() if v is not None})
        return settings

    def rig_info(self) -> dict[str, Any]:
        """The rig as a capture's manifest records it (`rig`): name, grid, config file, views, image size, turntable,
        the settle after each table move (`settle_s`, and `discard_frames` per camera; the runner applies them), and
        how the cameras are synchronized."""
        return {
            "name": self.rig.name,
            "backend": self.rig.backend,
            "rows": self.rig.rows,
            "cols": self.rig.cols,
            "config": self.source,
            "views": [str(v) for v in self.views],
            "image_size": [self.cameras.width, self.cameras.height],
            "turntable_enabled": self.turntable.enabled,
            "move_timeout_s": self.turntable.move_timeout_s,
            "settle_s": self.turntable.settle_s,
            "discard_frames": self.cameras.discard_frames,
            "sync": self._sync_kind(),
        }

    def _sync_kind(self) -> str:
        if self.rig.backend == "sim":
            return "simulated synchronous trigger"
        if self.trigger.enabled and self.trigger.views:
            return f"hardware trigger ({len(self.trigger.views)} views; the others software)"
        return "software trigger"

    def with_updates(self, **sections: dict[str, Any]) -> RigConfig:
        """A copy with some keys of some sections replaced, validated again (e.g. with_updates(sim={"seed": 3}))."""
        data = self.model_dump()
        for section, values in sections.items():
            data[section] = {**data[section], **values}
        return _validate(data, self.source)


def _format_error(error: dict[str, Any]) -> str:
    location = ".".join(str(part) for part in error["loc"])
    message = error["msg"].removeprefix("Value error, ")
    if error["type"] == "extra_forbidden":
        message = "unknown key (check the spelling; see docs/rig-toml.md for the keys)"
    elif "input" in error and not isinstance(error["input"], dict):
        message += f" (got {error['input']!r})"
    return f"{location}: {message}" if location else message


def _validate(data: dict[str, Any], source: str) -> RigConfig:
    try:
        return RigConfig.model_validate({**data, "source": source})
    except ValidationError as exc:
        problems = "; ".join(_format_error(e) for e in exc.errors())
        raise ConfigError(f"invalid rig config {source}: {problems}") from None
    except ConfigError as exc:
        raise ConfigError(f"invalid rig config {source}: {exc}") from None


def load_config(path: str | os.PathLike[str]) -> RigConfig:
    """Read and validate a rig.toml file; ConfigError names the file and every bad key."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"rig config {path} does not exist") from None
    except OSError as exc:
        raise ConfigError(f"cannot read rig config {path}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"rig config {path} is not a text file (a rig.toml is UTF-8 TOML)") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"rig config {path} is not valid TOML: {exc}") from None
    if "source" in data:
        raise ConfigError(f"invalid rig config {path}: source: unknown key")
    return _validate(data, str(path))


def resolve_config(path: str | os.PathLike[str] | None = None, cwd: Path | None = None) -> RigConfig:
    """The rig config by DESIGN.md's order: `path`, $RIG_CONFIG, ./rig.toml, the built-in sim rig."""
    if path:
        return load_config(path)
    if os.environ.get("RIG_CONFIG"):
        return load_config(os.environ["RIG_CONFIG"])
    local = (cwd or Path.cwd()) / "rig.toml"
    if local.is_file():
        return load_config(local)
    return RigConfig()


def default_data_root() -> Path:
    """$RIG_DATA, else ./rig-data."""
    return Path(os.environ.get("RIG_DATA") or "rig-data")
