"""The error hierarchy: one base `RigError`; each subclass also inherits the builtin it means."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any


class RigError(Exception):
    """Base of every error this project raises on purpose. `str(error)` is a complete user-facing message."""


class ConfigError(RigError, ValueError):
    """A configuration (rig.toml, a CLI argument, a spec string) is invalid; the message names the key and the file."""


class DeviceError(RigError, OSError):
    """A device misbehaved."""


class DeviceTimeout(RigError, TimeoutError):
    """A device did not answer or finish within its time limit."""


class CameraDisconnected(DeviceError, ConnectionError):
    """A camera vanished (unplugged, USB reset)."""


class FrameDropped(DeviceError):
    """A camera delivered no frame for a trigger; a retry may succeed."""


class CameraNotFound(DeviceError, FileNotFoundError):
    """A configured camera is not there (no such device path, serial or OAK device id); the message names the grid
    position and the path."""


class USBBandwidthError(DeviceError):
    """A USB host controller cannot carry the streams planned on it (refused before streaming, or VIDIOC_STREAMON
    failed with ENOSPC, "No space left on device", which is this and not a full disk)."""


class TurntableAlarm(DeviceError):
    """The turntable controller raised an alarm (limit, stall); it must be homed or reset before moving again."""


class StorageError(RigError, OSError):
    """The capture store could not write (unwritable data root, failed rename)."""


class DiskFull(StorageError):
    """The data root ran out of space; the capture in progress is left marked incomplete."""


class CaptureAborted(RigError):
    """A capture was stopped on request (Ctrl-C, abort); what was written is kept and marked incomplete."""


class CaptureExists(StorageError, FileExistsError):
    """A capture directory already exists; captures are never overwritten."""


class CameraErrors(DeviceError):
    """Several cameras failed in one operation; `failures` maps each failing view to its error."""

    def __init__(self, what: str, failures: Mapping[str, BaseException]):
        self.failures = dict(sorted(failures.items()))
        lines = "; ".join(f"{view}: {error}" for view, error in self.failures.items())
        super().__init__(f"{what} failed on {len(self.failures)} camera(s) [{', '.join(self.failures)}]: {lines}")


class DaemonAddressInUse(RigError, OSError):
    """The daemon's address is taken."""


class ExportError(RigError, ValueError):
    """A capture cannot be exported as asked (incomplete, unrepresentable distortion, an occupied output directory)."""


class RigBusy(RigError, BlockingIOError):
    """Another process holds the rig lock (the daemon, or another capture); the message names it."""


class DaemonError(RigError, ConnectionError):
    """The daemon could not be reached, or answered with an error (the message has its answer)."""

    def __init__(self, message: str, status: int | None = None, body: dict[str, Any] | None = None):
        super().__init__(message)
        self.status = status
        self.body = body or {}


class DaemonNotProven(DaemonError):
    """The server did not prove that it holds the token (an impostor on the port, a stale daemon.json, or the daemon
    of another data root); the token was not sent."""


class JobNotFound(RigError, LookupError):
    """No job has this id."""


class JobConflict(RigError, ValueError):
    """The job is in a state that does not allow the operation (e.g. cancelling a finished job)."""


class CatalogCorrupt(StorageError):
    """The catalog file is damaged (not a database, a malformed page); `rig catalog rebuild` replaces it."""


class ColorCalibrationError(ConfigError):
    """Colour calibration cannot be done from the given images (no board, too few samples)."""


class ModelError(RigError, ValueError):
    """A model cannot be built or used as asked."""


class JobCancelled(CaptureAborted):
    """A daemon job was cancelled (or the daemon stopped) while it ran; what it had written is kept, marked so."""
