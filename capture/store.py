"""The on-disk capture store of DESIGN.md.

    subjects/<NNNN>/captures/<capture-id>/manifest.json, frames/<kkk>/r<row>c<col>.png, ground_truth/...
    calibration-captures/<capture-id>/...
    background-captures/<capture-id>/...      the empty rig (background plates), kind "background"

A capture directory is created new (never reused or overwritten). Its manifest is written at once with
`complete: false`, rewritten atomically (temp file, fsync, rename, directory fsync) each time a frameset is whole
(every camera's frame stored), and a last time when the capture ends, so a capture on disk is either complete or
visibly incomplete, and a process killed at any point leaves a manifest that lists exactly the framesets that were
whole, each file with its sha256. Every file is written to a temp name and renamed. `journal.jsonl` records each
stored frame as it lands (for `capture.recovery.recover_capture` to restore a killed capture's partial frameset);
it is removed when the capture ends.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import hashlib
import json
import os
import re
import secrets
import shutil
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

import rig
from capture.catalog import Catalog, capture_row
from rig.atomic import write_atomic
from rig.errors import CaptureExists, CatalogCorrupt, ConfigError, DiskFull, StorageError
from rig.types import CameraId, Frame

MANIFEST_FORMAT = "rig-capture/1"
BACKGROUND_KIND = "background"  # manifest kind of an empty-rig capture (background plates for segmentation)
_CAPTURE_ID = re.compile(r"^\d{8}T\d{6}-[0-9a-f]{6}$")
MAX_SUBJECT = 9999  # subjects/<NNNN>/: four digits
JOURNAL = "journal.jsonl"
_PIECES, _FILES = "\x00framesets", "\x00files"  # placeholders in the JSON of a frameset-by-frameset manifest
DEPTH_SCALE_M = 1e-4  # uint16 depth PNGs: value * DEPTH_SCALE_M = metres (0.1 mm steps, up to 6.55 m)
# Fast PNG settings, measured on 640x480 sim frames of a person: colour with the Up filter and Huffman-only coding
# (17 ms, 444 KB; zlib level 1 with adaptive filters took 43 ms on noisy frames, no filter 18 ms at 621 KB); depth
# and masks are smooth, so the Up filter with RLE (1-3 ms).
_PNG_PARAMS = {
    "color": [
        cv2.IMWRITE_PNG_COMPRESSION,
        1,
        cv2.IMWRITE_PNG_STRATEGY,
        cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
        cv2.IMWRITE_PNG_FILTER,
        cv2.IMWRITE_PNG_FILTER_UP,
    ],
    "smooth": [
        cv2.IMWRITE_PNG_COMPRESSION,
        1,
        cv2.IMWRITE_PNG_STRATEGY,
        cv2.IMWRITE_PNG_STRATEGY_RLE,
        cv2.IMWRITE_PNG_FILTER,
        cv2.IMWRITE_PNG_FILTER_UP,
    ],
}


class FileSink(Protocol):
    """Where the store's bytes go. The default writes files; tests and the sim's disk-full fault wrap it."""

    def write(self, path: Path, data: bytes, durable: bool) -> None: ...


class LocalSink:
    """Write to a temp name beside the target, optionally fsync, then rename over it (atomic on POSIX)."""

    def write(self, path: Path, data: bytes, durable: bool) -> None:
        write_atomic(path, data, durable=durable)


def now_iso() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _storage_error(exc: OSError, where: Path, root: Path) -> StorageError:
    """Translate an OSError from writing under `root` into the project's error, with what to do."""
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        free = _free_mb(root)
        return DiskFull(
            f"the data root {root} is full (no space left writing {where}; {free} MB free); "
            "the capture is kept and marked incomplete. Free space or choose another --data directory."
        )
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return StorageError(f"cannot write {where}: {exc.strerror}; choose a writable --data directory or $RIG_DATA")
    return StorageError(f"cannot write {where}: {exc.strerror or exc}")


def _free_mb(root: Path) -> str:
    try:
        return f"{shutil.disk_usage(root).free / 1e6:.0f}"
    except OSError:
        return "?"


def encode_png(image: np.ndarray, content: str = "color") -> bytes:
    """PNG bytes of an (H, W, 3) uint8 BGR, (H, W) uint8 or (H, W) uint16 image; content "color" (camera images)
    or "smooth" (depth, masks) picks the fast settings for it. Lossless either way."""
    ok, buffer = cv2.imencode(".png", image, _PNG_PARAMS[content])
    if not ok:
        raise StorageError(f"could not encode a {image.shape} {image.dtype} image as PNG")
    return buffer.tobytes()


def depth_to_png(depth: np.ndarray) -> np.ndarray:
    """(H, W) float32 metres (0 or NaN = none) to uint16 units of DEPTH_SCALE_M (0 = none)."""
    scaled = np.multiply(depth, np.float32(1.0 / DEPTH_SCALE_M), dtype=np.float32)
    scaled += np.float32(0.5)  # round half up (depth is never negative)
    np.clip(scaled, 0, 65535, out=scaled)  # NaN stays NaN here ...
    scaled[np.isnan(scaled)] = 0  # ... and becomes "no surface"
    return scaled.astype(np.uint16)


def depth_from_png(values: np.ndarray) -> np.ndarray:
    """Inverse of depth_to_png: (H, W) uint16 to float32 metres."""
    return values.astype(np.float32) * np.float32(DEPTH_SCALE_M)


class CaptureStore:
    """The data root: creates captures and keeps the catalog."""

    def __init__(self, root: str | Path, sink: FileSink | None = None, durable: bool = True):
        self.root = Path(root).absolute()
        self.sink = sink or LocalSink()
        self.durable = durable
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except FileExistsError:
            raise StorageError(f"the data root {self.root} exists and is not a directory") from None
        except OSError as exc:
            raise _storage_error(exc, self.root, self.root) from None
        if not self.root.is_dir():
            raise StorageError(f"the data root {self.root} is not a directory")
        if not os.access(self.root, os.W_OK | os.X_OK):
            raise StorageError(f"the data root {self.root} is not writable; choose another with --data or $RIG_DATA")
        self._catalog: Catalog | None = None
        self._catalog_lock = threading.Lock()

    @property
    def catalog(self) -> Catalog:
        with self._catalog_lock:
            if self._catalog is None:
                try:
                    self._catalog = Catalog(self.root / "catalog.sqlite")
                except CatalogCorrupt:
                    raise
                except Exception as exc:
                    raise StorageError(f"cannot open the catalog {self.root / 'catalog.sqlite'}: {exc}") from None
            return self._catalog

    def close(self) -> None:
        if self._catalog is not None:
            self._catalog.close()
            self._catalog = None

    def check_space(self, needed_bytes: int) -> None:
        """DiskFull before starting when the data root has less free space than a capture needs."""
        free = shutil.disk_usage(self.root).free
        if free < needed_bytes:
            raise DiskFull(
                f"the data root {self.root} has {free / 1e6:.0f} MB free but this capture needs about "
                f"{needed_bytes / 1e6:.0f} MB; free space or choose another --data directory"
            )

    def capture_parent(self, subject: int | None, kind: str | None = None) -> Path:
        """Where captures of `subject` go: a background capture (kind "background", no subject) under
        background-captures/, any other capture without a subject under calibration-captures/."""
        if kind == BACKGROUND_KIND:
            if subject is not None:
                raise StorageError(f"a background capture is of the empty rig; it has no subject (got {subject})")
            return self.root / "background-captures"
        if subject is None:
            return self.root / "calibration-captures"
        return self.root / "subjects" / f"{subject:04d}" / "captures"

    def begin(self, subject: int | None, kind: str, backend: str, info: dict[str, Any]) -> CaptureWriter:
        """Create a new capture directory and its incomplete manifest. subject None = a calibration capture, or a
        background capture when `kind` is "background".

        `info` adds keys to the manifest (rig, scene, plan, camera_settings, ...); it cannot override the ones the
        store owns (ids, status, timestamps). ConfigError for a subject outside 1..9999; StorageError (CatalogCorrupt)
        before anything is created when the catalog cannot record the capture."""
        if subject is not None and (isinstance(subject, bool) or not isinstance(subject, int)):
            raise ConfigError(f"subject {subject!r} is not a whole number; subjects are 1 to {MAX_SUBJECT}")
        if subject is not None and not 1 <= subject <= MAX_SUBJECT:
            raise ConfigError(
                f"subject {subject} is out of range: subjects are 1 to {MAX_SUBJECT} (subjects/<NNNN>/, four digits)"
            )
        catalog = self.catalog  # opened (and checked) before the directory exists: never an orphan directory
        info = dict(info)
        created = now_iso()
        capture_id = f"{created[:19].replace('-', '').replace(':', '')}-{secrets.token_hex(3)}"
        directory = self.capture_parent(subject, kind) / capture_id
        try:
            directory.parent.mkdir(parents=True, exist_ok=True)
            directory.mkdir()
        except FileExistsError:
            raise CaptureExists(
                f"capture directory {directory} already exists; captures are never overwritten"
            ) from None
        except OSError as exc:
            raise _storage_error(exc, directory, self.root) from None
        manifest: dict[str, Any] = {
            "format": MANIFEST_FORMAT,
            "subject": subject,
            "capture_id": capture_id,
            "kind": kind,
            "backend": backend,
            "created": created,
            "finished": None,
            "complete": False,
            "status": "in_progress",
            "error": None,
            "calibration_id": info.pop("calibration_id", None),
            "software": {"name": "rig", "version": rig.__version__, "python": sys.version.split()[0]},
            "depth_scale_m": DEPTH_SCALE_M,
            "writer": {"host": socket.gethostname(), "pid": os.getpid()},  # recover_capture leaves a live one alone
        }
        manifest.update({key: value for key, value in info.items() if key not in manifest and key != "framesets"})
        manifest["framesets"] = []
        writer = CaptureWriter(self, directory, manifest)
        try:
            writer.write_manifest()
            catalog.record_capture(capture_row(manifest, directory.relative_to(self.root)))
        except BaseException:
            shutil.rmtree(directory, ignore_errors=True)  # it holds only the first manifest: nothing is lost
            raise
        return writer

    def find(self, capture_id: str) -> Path:
        """The directory of a capture by id (searching subjects, calibration and background captures)."""
        if not _CAPTURE_ID.match(capture_id):
            raise StorageError(
                f"{capture_id!r} is not a capture id (like 20261214T211347-a00361) nor a capture directory"
            )
        row = self.catalog.capture(capture_id)
        if row is not None and (self.root / row["path"]).is_dir():
            return self.root / row["path"]
        matches = [
            *self.root.glob(f"subjects/*/captures/{capture_id}"),
            *self.root.glob(f"calibration-captures/{capture_id}"),
            *self.root.glob(f"background-captures/{capture_id}"),
        ]
        if not matches:
            raise StorageError(f"no capture {capture_id!r} under {self.root} (see: rig captures list)")
        return matches[0]

    def latest_background(self) -> Path | None:
        """The directory of the newest complete background capture (the empty rig), or None when there is none.

        The catalog says which are newest; the manifest on disk has the last word (a capture the catalog calls
        complete but whose directory is gone or whose manifest says otherwise is skipped). Captures the catalog does
        not know yet are found after `self.catalog.rebuild(self.root)`."""
        for row in self.catalog.captures(kind=BACKGROUND_KIND, complete=True):
            directory = self.root / row["path"]
            try:
                if read_manifest(directory).get("complete") is True:
                    return directory
            except StorageError:
                continue
        return None


class CaptureWriter:
    """One capture being written. `add_frame` is thread-safe; `finish`/`fail` end it."""

    def __init__(self, store: CaptureStore, directory: Path, manifest: dict[str, Any]):
        self.store = store
        self.directory = directory
        self.manifest = manifest
        self._lock = threading.Lock()
        self._manifest_lock = threading.Lock()  # one manifest write at a time, the newest snapshot last
        self._framesets: dict[int, dict[str, Any]] = {}
        self._truth_files: dict[str, str] = {}
        self._truth_of: dict[int, dict[str, str]] = {}  # per frameset: its masks and depth (a subset of the above)
        self._encoded: dict[int, tuple[str, list[str]]] = {}  # whole framesets' JSON, encoded once
        self._made_dirs: set[Path] = set()
        self.bytes_written = 0
        # A frameset is whole once every camera of camera_settings has a stored frame and its info is set; without
        # camera_settings the cameras are unknown and only the end of the capture writes the manifest.
        self._cameras = set(manifest.get("camera_settings") or {})
        self._info_set: set[int] = set()
        self._whole: set[int] = set()
        self._ended = False
        self._journal: int | None = None
        self.checkpoint_s = 0.0  # time spent rewriting the manifest after framesets (for the benchmark)

    # --- files ------------------------------------------------------------------------------------------------------
    def _write(self, relative: str, data: bytes) -> str:
        path = self.directory / relative
        try:
            if path.parent not in self._made_dirs:
                path.parent.mkdir(parents=True, exist_ok=True)
                self._made_dirs.add(path.parent)
            self.store.sink.write(path, data, self.store.durable)
        except OSError as exc:
            if isinstance(exc, StorageError):
                raise
            raise _storage_error(exc, path, self.store.root) from None
        with self._lock:
            self.bytes_written += len(data)
        return sha256_hex(data)

    def add_frame(self, index: int, turntable_deg: float | None, frame: Frame) -> dict[str, Any]:
        """Encode (PNG, unless the frame arrived encoded: then as received) and store one frame of frameset `index`."""
        view = str(frame.camera)
        if frame.encoded is not None:
            data, extension = frame.encoded, frame.encoding
        else:
            data, extension = encode_png(frame.image), "png"
        relative = f"frames/{index:03d}/{view}.{extension}"
        # The colour frame is written last: where it is on disk, its depth and ground truth are too, and the journal
        # line follows at once (what recover_capture relies on).
        depth: dict[str, str] | None = None
        if frame.depth is not None:
            depth_relative = f"frames/{index:03d}/{view}.depth.png"
            depth_data = encode_png(depth_to_png(frame.depth), "smooth")
            depth = {"path": depth_relative, "sha256": self._write(depth_relative, depth_data)}
        if frame.truth is not None:
            self._add_truth(index, view, frame.truth)
        entry: dict[str, Any] = {
            "path": relative,
            "sha256": self._write(relative, data),
            "bytes": len(data),
            "timestamp_ns": int(frame.timestamp_ns),
            "sequence": int(frame.sequence),
        }
        if depth is not None:
            entry["depth"] = depth
        entry.update({k: v for k, v in frame.metadata.items() if k not in entry and k != "turntable_deg"})
        with self._lock:
            frameset = self._framesets.setdefault(index, {"index": index, "turntable_deg": turntable_deg, "views": {}})
            frameset["views"][view] = entry
            self._append_journal({"frame": index, "turntable_deg": turntable_deg, "view": view, "entry": entry})
        self._record_if_whole(index)
        return entry

    def _add_truth(self, index: int, view: str, truth: dict[str, np.ndarray]) -> None:
        files = {}
        if "mask" in truth:
            mask = truth["mask"].astype(np.uint8) * 255
            files[f"ground_truth/masks/{index:03d}/{view}.png"] = encode_png(mask, "smooth")
        if "depth" in truth:
            files[f"ground_truth/depth/{index:03d}/{view}.png"] = encode_png(depth_to_png(truth["depth"]), "smooth")
        for relative, data in files.items():
            digest = self._write(relative, data)
            with self._lock:
                self._truth_files[relative] = digest
                self._truth_of.setdefault(index, {})[relative] = digest

    def write_json(self, relative: str, content: Any) -> str:
        """Store a JSON file inside the capture; returns its sha256."""
        digest = self._write(relative, (json.dumps(content, indent=1) + "\n").encode())
        if relative.startswith("ground_truth/"):
            with self._lock:
                self._truth_files[relative] = digest
        return digest

    def write_bytes(self, relative: str, data: bytes) -> str:
        digest = self._write(relative, data)
        if relative.startswith("ground_truth/"):
            with self._lock:
                self._truth_files[relative] = digest
        return digest

    def set_frameset_info(self, index: int, turntable_deg: float | None, **info: Any) -> None:
        """Facts of frameset `index` as a whole (spread_ns, retries, sync, ...), set once its frames are exposed."""
        with self._lock:
            frameset = self._framesets.setdefault(index, {"index": index, "turntable_deg": turntable_deg, "views": {}})
            frameset.update(info)
            self._info_set.add(index)
            self._append_journal({"frameset": index, "turntable_deg": turntable_deg, "info": info})
        self._record_if_whole(index)

    def update_manifest(self, **fields: Any) -> None:
        """Set top-level manifest fields (an operator plan's coverage, ...); the next manifest write has them."""
        with self._lock:
            self.manifest.update(fields)

    # --- recording each whole frameset ------------------------------------------------------------------------------
    def _append_journal(self, record: dict[str, Any]) -> None:
        """One line of journal.jsonl (under self._lock). Best effort: the manifest is the record, the journal only
        lets recover_capture restore the timestamps of a frameset the process did not finish."""
        try:
            if self._journal is None:
                self._journal = os.open(self.directory / JOURNAL, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            os.write(self._journal, (json.dumps(record, separators=(",", ":"), default=str) + "\n").encode())
        except (OSError, TypeError, ValueError):
            pass

    def _close_journal(self, remove: bool) -> None:
        with self._lock:
            if self._journal is not None:
                os.close(self._journal)
                self._journal = None
        if remove:
            with contextlib.suppress(OSError):
                (self.directory / JOURNAL).unlink(missing_ok=True)

    def _record_if_whole(self, index: int) -> None:
        """Rewrite the manifest once frameset `index` is whole, so that a killed process leaves it listed."""
        with self._lock:
            views = self._framesets.get(index, {}).get("views", {})
            ready = index in self._info_set and self._cameras and self._cameras <= views.keys()
            if index in self._whole or not ready:
                return
            self._whole.add(index)
        started = time.perf_counter()
        with self._manifest_lock:
            if self._ended:
                return
            if self.store.durable:  # the frames' directory entries on disk before the manifest names them
                for folder in ("frames", "ground_truth/masks", "ground_truth/depth"):
                    _fsync_directory(self.directory / folder / f"{index:03d}")
            self._write_manifest_locked(whole_only=True)
        self.checkpoint_s += time.perf_counter() - started

    def missing_frames(self, framesets: int, views: list[str]) -> list[str]:
        """`kkk/view` of every expected frame that has not been stored."""
        with self._lock:
            return [
                f"{index:03d}/{view}"
                for index in range(framesets)
                for view in views
                if view not in self._framesets.get(index, {}).get("views", {})
            ]

    # --- manifest ---------------------------------------------------------------------------------------------------
    def _frameset(self, index: int) -> dict[str, Any]:
        """Frameset `index` as the manifest lists it (views row-major; `whole` and `missing_views` when the cameras
        are known). Under self._lock."""
        frameset = dict(self._framesets[index])
        frameset["views"] = {v: frameset["views"][v] for v in sorted(frameset["views"], key=CameraId.parse)}
        if self._cameras:
            missing = sorted(self._cameras - frameset["views"].keys(), key=CameraId.parse)
            frameset["whole"] = not missing
            if missing:
                frameset["missing_views"] = missing
        return frameset

    def _snapshot(self, whole_only: bool = False) -> dict[str, Any]:
        """The manifest as known now: every frameset, or (whole_only) only those recorded whole."""
        with self._lock:
            framesets = [self._frameset(i) for i in sorted(self._framesets) if not whole_only or i in self._whole]
            manifest = {**self.manifest, "framesets": framesets}
            truth = self._truth_files
            if whole_only:  # the ground truth of framesets not yet whole is left out with them
                partial = {path for i, files in self._truth_of.items() if i not in self._whole for path in files}
                truth = {path: digest for path, digest in truth.items() if path not in partial}
            if self._truth_files:
                manifest["ground_truth"] = {
                    **self.manifest.get("ground_truth", {}),
                    "files": dict(sorted(truth.items())),
                }
        return manifest

    def write_manifest(self) -> None:
        """Atomically (re)write manifest.json with what is known now (always durable)."""
        with self._manifest_lock:
            self._write_manifest_locked()

    def _checkpoint_bytes(self) -> bytes:
        """manifest.json listing the whole framesets (the content of `_snapshot(whole_only=True)`), built from pieces:
        each whole frameset and its ground-truth files are encoded once, so recording the 300th frameset of a sweep
        costs what the first did."""
        with self._lock:
            for index in sorted(self._whole - self._encoded.keys()):
                truth = self._truth_of.get(index, {})
                self._encoded[index] = (
                    json.dumps(self._frameset(index), indent=1).replace("\n", "\n  "),
                    [f"{json.dumps(path)}: {json.dumps(digest)}" for path, digest in truth.items()],
                )
            pieces = [self._encoded[index] for index in sorted(self._whole)]
            in_framesets = {path for files in self._truth_of.values() for path in files}
            others = [
                f"{json.dumps(p)}: {json.dumps(d)}" for p, d in self._truth_files.items() if p not in in_framesets
            ]
            header = {**self.manifest, "framesets": _PIECES}
            if self._truth_files:
                header["ground_truth"] = {**self.manifest.get("ground_truth", {}), "files": _FILES}
        framesets = "[\n  " + ",\n  ".join(frameset for frameset, _ in pieces) + "\n ]" if pieces else "[]"
        files = [line for _, lines in pieces for line in lines] + others
        text = json.dumps(header, indent=1).replace(json.dumps(_PIECES), framesets, 1)
        text = text.replace(json.dumps(_FILES), "{\n   " + ",\n   ".join(files) + "\n  }" if files else "{}", 1)
        return (text + "\n").encode()

    def _write_manifest_locked(self, whole_only: bool = False) -> None:
        path = self.directory / "manifest.json"
        if whole_only:
            data = self._checkpoint_bytes()
        else:
            data = (json.dumps(self._snapshot(), indent=1) + "\n").encode()
        try:
            self.store.sink.write(path, data, durable=True)
            if self.store.durable:
                _fsync_directory(self.directory)
        except OSError as exc:
            if isinstance(exc, StorageError):
                raise
            raise _storage_error(exc, path, self.store.root) from None

    def _end(self, status: str, error: str | None) -> dict[str, Any]:
        with self._manifest_lock:
            self.manifest.update(
                {"status": status, "complete": status == "complete", "finished": now_iso(), "error": error}
            )
            self._write_manifest_locked()
            self._ended = True
        self._close_journal(remove=True)  # the final manifest holds everything the journal did
        snapshot = self._snapshot()
        self.store.catalog.record_capture(capture_row(snapshot, self.directory.relative_to(self.store.root)))
        return snapshot

    def finish(self) -> dict[str, Any]:
        """Mark the capture complete: the final manifest is the last file written."""
        return self._end("complete", None)

    def fail(self, status: str, error: str) -> dict[str, Any] | None:
        """End an unsuccessful capture (status "aborted" or "failed"); keeps what was written, marked incomplete.

        Best effort: when even the manifest cannot be written (a full disk), the earlier incomplete manifest stays.
        """
        try:
            return self._end(status, error)
        except Exception:
            self._close_journal(remove=False)  # the manifest could not be written: the journal is still needed
            row = capture_row(self._snapshot(), self.directory.relative_to(self.store.root))
            with contextlib.suppress(Exception):  # the catalog is an index; the manifest on disk is the truth
                self.store.catalog.record_capture(
                    {**row, "status": status, "complete": False, "error": error, "finished": now_iso()}
                )
            return None


def _fsync_directory(directory: Path) -> None:
    try:
        descriptor = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def read_manifest(capture_dir: str | Path) -> dict[str, Any]:
    """Load a capture's manifest.json; StorageError naming the file when it is missing, unreadable or not shaped like
    a manifest (a JSON object whose `framesets`, when present, is a list of objects, each with a `views` object of
    objects)."""
    path = Path(capture_dir) / "manifest.json"
    try:
        manifest = json.loads(path.read_bytes())
    except FileNotFoundError:
        raise StorageError(f"{path} does not exist: {Path(capture_dir)} is not a capture directory") from None
    except (OSError, ValueError) as exc:  # ValueError: not JSON, or not UTF-8
        raise StorageError(f"cannot read {path}: {exc}") from None
    problem = _manifest_shape_problem(manifest)
    if problem is not None:
        raise StorageError(
            f"{path} is not a capture manifest: {problem}; rebuild it from the files with rig captures recover "
            f"{Path(capture_dir)}"
        )
    return manifest


def _manifest_shape_problem(manifest: Any) -> str | None:
    """What keeps `manifest` (parsed JSON) from being read as a manifest, or None."""
    if not isinstance(manifest, dict):
        return f"it holds a JSON {_json_kind(manifest)}, not an object"
    framesets = manifest.get("framesets", [])
    if not isinstance(framesets, list):
        return f"'framesets' is a JSON {_json_kind(framesets)}, not a list"
    for number, frameset in enumerate(framesets):
        if not isinstance(frameset, dict):
            return f"framesets[{number}] is a JSON {_json_kind(frameset)}, not an object"
        views = frameset.get("views", {})
        if not isinstance(views, dict):
            return f"framesets[{number}].views is a JSON {_json_kind(views)}, not an object"
        for view, entry in views.items():
            if not isinstance(entry, dict):
                return f"framesets[{number}].views.{view} is a JSON {_json_kind(entry)}, not an object"
    for key in ("ground_truth", "plan", "camera_settings"):
        if manifest.get(key) is not None and not isinstance(manifest[key], dict):
            return f"'{key}' is a JSON {_json_kind(manifest[key])}, not an object"
    return None


def _json_kind(value: Any) -> str:
    names = {dict: "object", list: "array", str: "string", bool: "boolean", int: "number", float: "number"}
    return "null" if value is None else names.get(type(value), type(value).__name__)


def verify_capture(capture_dir: str | Path) -> list[str]:
    """Problems found re-hashing every file the manifest lists (empty list = intact): files missing, changed or
    outside the capture, entries without a path or a sha256, framesets missing a camera or missing from the plan.
    StorageError (read_manifest) when the manifest itself cannot be read."""
    directory = Path(capture_dir)
    manifest = read_manifest(directory)
    problems: list[str] = []
    expected: dict[str, str] = {}

    def expect(entry: Any, where: str) -> None:
        if not isinstance(entry, dict):
            problems.append(f"{where}: not an object in the manifest")
            return
        relative, digest = entry.get("path"), entry.get("sha256")
        if not isinstance(relative, str) or not relative:
            problems.append(f"{where}: no path in the manifest")
        elif not isinstance(digest, str) or not re.fullmatch(r"[0-9a-f]{64}", digest):
            problems.append(f"{where} ({relative}): no sha256 in the manifest, cannot be verified")
        else:
            expected[relative] = digest

    truth_files = (manifest.get("ground_truth") or {}).get("files") or {}
    if not isinstance(truth_files, dict):
        problems.append("ground_truth.files: not an object in the manifest")
        truth_files = {}
    for relative, digest in truth_files.items():
        expect({"path": relative, "sha256": digest}, f"ground_truth {relative}")
    framesets = manifest.get("framesets", [])
    for number, frameset in enumerate(framesets):
        for view, entry in frameset.get("views", {}).items():
            expect(entry, f"frameset {frameset.get('index', number)} {view}")
            if "depth" in entry:
                expect(entry["depth"], f"frameset {frameset.get('index', number)} {view} depth")
    planned = (manifest.get("plan") or {}).get("framesets")
    if isinstance(planned, int) and not isinstance(planned, bool) and len(framesets) != planned:
        problems.append(f"manifest: {len(framesets)} framesets, the plan had {planned}")
    cameras = set(manifest.get("camera_settings") or {})
    for number, frameset in enumerate(framesets):
        absent = sorted(cameras - set(frameset.get("views", {})))
        if absent:
            problems.append(f"frameset {frameset.get('index', number)}: no frame from {', '.join(absent)}")
    inside = directory.resolve()
    for relative, digest in sorted(expected.items()):
        path = directory / relative
        if not path.resolve().is_relative_to(inside):
            problems.append(f"{relative}: outside the capture directory (not read)")
        elif not path.is_file():
            problems.append(f"{relative}: missing")
        elif sha256_hex(path.read_bytes()) != digest:
            problems.append(f"{relative}: sha256 mismatch")
    return problems
