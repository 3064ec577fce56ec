"""The on-disk capture store of DESIGN.md.

    subjects/<NNNN>/captures/<capture-id>/manifest.json, frames/<kkk>/r<row>c<col>.png, ground_truth/...
    calibration-captures/<capture-id>/...
    background-captures/<capture-id>/...      the empty rig (background plates), kind "background"

A capture directory is created new (never reused or overwritten). Its manifest is written at once with
`complete: false`, rewritten atomically (temp file, fsync, rename, directory fsync) each time a frameset is whole
(every camera's frame stored), and a last time when the capture ends, so a capture on disk is either complete or
visibly incomplete, and a process killed at any point leaves a manifest that lists exactly the framesets that were
whole, each file with its sha256. Every file is written to a temp name and renamed. `journal.jsonl` records each
stored frame as it lands (for `recover_capture` to restore a killed capture's partial frameset); it is removed when
the capture ends.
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


# --- recovery of a capture whose process ended without finishing it -------------------------------------------------
_VIEW_NAME = re.compile(r"^r\d+c\d+$")
_FRAME_FILE = re.compile(r"^(r\d+c\d+)\.(png|jpg)$")
_DEPTH_FILE = re.compile(r"^(r\d+c\d+)\.depth\.png$")
_PNG_HEAD, _PNG_TAIL = b"\x89PNG\r\n\x1a\n", b"IEND\xaeB`\x82"


def _is_whole(data: bytes, name: str) -> bool:
    """Does a stored image end where its format says it ends (a PNG's IEND chunk, a JPEG's EOI marker)?"""
    if name.endswith(".png"):
        return data.startswith(_PNG_HEAD) and data.endswith(_PNG_TAIL)
    if name.endswith(".jpg"):  # cameras may pad after the EOI marker
        return data.startswith(b"\xff\xd8") and b"\xff\xd9" in data[-4096:]
    return True


def recover_capture(store: CaptureStore, capture: str | Path, *, force: bool = False) -> dict[str, Any]:
    """Re-index a capture from what is on disk and rewrite its manifest; a report of what was found.

    `capture`: a capture id or directory. Every frame file that is whole is hashed (a frame the manifest or the
    journal recorded keeps its timestamp_ns and sequence; one with no record gets timestamp_ns null and
    `recovered: "no record"`); a listed file that is missing, damaged or changed is dropped; temp files are removed.
    Each frameset says `whole` and its `missing_views`; the manifest's `recovery` says which framesets are whole,
    partial or missing. `complete` becomes true only when every planned frameset has every camera (and a sim capture
    its ground truth); otherwise an `in_progress` capture becomes `interrupted` (aborted and failed ones keep their
    status). The catalog row is updated. StorageError when the capture's writer is still running (unless `force`).

    Report: {capture_id, capture_dir, status, complete, framesets_planned, framesets_whole, framesets_partial
    {index: [views]}, framesets_missing, damaged [{path, reason}], removed_temporary, views_from_disk,
    ground_truth_missing, manifest (null, or why it had to be rebuilt), catalog ("updated" or why not)}."""
    directory = Path(capture) if Path(capture).is_dir() else store.find(str(capture))
    directory = directory.absolute()
    manifest, manifest_problem = _recoverable_manifest(directory)
    _refuse_live_writer(manifest, directory, force)
    removed = [str(p.relative_to(directory)) for p in sorted(directory.rglob(".*.tmp")) if p.is_file()]
    for relative in removed:
        (directory / relative).unlink(missing_ok=True)
    journal_frames, journal_info = _read_journal(directory / JOURNAL)
    settings = manifest.get("camera_settings") if isinstance(manifest.get("camera_settings"), dict) else {}
    cameras = sorted((v for v in settings if _VIEW_NAME.match(str(v))), key=CameraId.parse)
    plan = manifest.get("plan") if isinstance(manifest.get("plan"), dict) else {}
    planned = plan.get("framesets") if isinstance(plan.get("framesets"), int) else None
    angles = plan.get("angles_deg") if isinstance(plan.get("angles_deg"), list) else []
    listed: dict[int, dict[str, Any]] = {}
    for frameset in manifest.get("framesets") if isinstance(manifest.get("framesets"), list) else []:
        if isinstance(frameset, dict) and isinstance(frameset.get("index"), int):
            listed[frameset["index"]] = frameset
    on_disk: dict[int, dict[str, str]] = {}
    for path in sorted((directory / "frames").glob("[0-9][0-9][0-9]/*")):
        match = _FRAME_FILE.match(path.name)
        if match and path.is_file():
            on_disk.setdefault(int(path.parent.name), {})[match.group(1)] = path.name
    damaged: list[dict[str, str]] = []
    framesets: list[dict[str, Any]] = []
    views_from_disk = 0
    indices = sorted(set(listed) | set(on_disk) | set(range(planned or 0)))
    for index in indices:
        old = listed.get(index, {})
        info = {k: v for k, v in old.items() if k not in ("views", "whole", "missing_views")}
        if not info:
            angle = angles[index] if index < len(angles) else None
            info = {"index": index, "turntable_deg": angle, **journal_info.get(index, {})}
        old_views = old.get("views") if isinstance(old.get("views"), dict) else {}
        old_views = {view: entry for view, entry in old_views.items() if _VIEW_NAME.match(str(view))}
        views: dict[str, Any] = {}
        for view in sorted(set(on_disk.get(index, {})) | set(old_views), key=CameraId.parse):
            entry, problem = _recover_view(
                directory, index, view, on_disk.get(index, {}).get(view), old_views, journal_frames
            )
            if problem is not None:
                damaged.append(problem)
            if entry is not None:
                views[view] = entry
                views_from_disk += view not in old_views
        if not views:
            continue
        expected = cameras or sorted(views, key=CameraId.parse)
        missing = [v for v in expected if v not in views]
        framesets.append(
            {
                **info,
                "index": index,
                "views": views,
                "whole": not missing,
                **({"missing_views": missing} if missing else {}),
            }
        )
    truth, truth_missing = _recover_ground_truth(directory, manifest, framesets, damaged)
    whole = [f["index"] for f in framesets if f["whole"]]
    partial = {f["index"]: f["missing_views"] for f in framesets if not f["whole"]}
    present = {f["index"] for f in framesets}
    missing_framesets = [i for i in range(planned or 0) if i not in present]
    complete = bool(cameras) and planned is not None and whole == list(range(planned)) and not partial
    complete = complete and len(framesets) == planned and not truth_missing
    was = {"status": manifest.get("status"), "complete": manifest.get("complete")}
    if complete:
        status, error = "complete", None
    elif was["status"] in ("aborted", "failed", "interrupted"):
        status, error = was["status"], manifest.get("error")
    else:
        status = "interrupted"
        error = (
            f"the capture ended before it finished (its process was killed or crashed); {len(whole)} of "
            f"{planned if planned is not None else '?'} framesets are whole. Capture it again for a complete one."
        )
    recovery = {
        "at": now_iso(),
        "software": rig.__version__,
        "was": was,
        "framesets_whole": whole,
        "framesets_partial": {f"{i:03d}": views for i, views in partial.items()},
        "framesets_missing": missing_framesets,
        "damaged": damaged,
        "removed_temporary": removed,
        "views_from_disk": views_from_disk,
        "ground_truth_missing": truth_missing,
        "manifest": manifest_problem,
    }
    manifest.update({"framesets": framesets, "complete": complete, "status": status, "error": error})
    manifest["finished"] = manifest.get("finished") or recovery["at"]
    if truth is not None:
        manifest["ground_truth"] = truth
    manifest["recovery"] = recovery
    _write_recovered(store, directory, manifest, manifest_problem is not None)
    catalog_state = "updated"
    try:
        store.catalog.record_capture(capture_row(manifest, directory.relative_to(store.root)))
    except ValueError:
        catalog_state = f"not updated: {directory} is outside the data root {store.root}"
    except StorageError as exc:
        catalog_state = f"not updated: {exc}"
    return {
        "capture_id": manifest.get("capture_id"),
        "capture_dir": str(directory),
        "status": status,
        "complete": complete,
        "framesets_planned": planned,
        **{k: v for k, v in recovery.items() if k not in ("at", "software", "was")},
        "catalog": catalog_state,
    }


def _recover_view(
    directory: Path,
    index: int,
    view: str,
    name: str | None,
    listed: dict[str, Any],
    journal: dict[tuple[int, str], dict[str, Any]],
) -> tuple[dict[str, Any] | None, dict[str, str] | None]:
    """The manifest entry of one stored frame, from its file (and the record of it, when one matches), or why not."""
    old = listed.get(view) if isinstance(listed.get(view), dict) else None
    if name is None:
        where = old.get("path") if old and isinstance(old.get("path"), str) else f"frames/{index:03d}/{view}"
        return None, {"path": str(where), "reason": "listed in the manifest but not on disk"}
    relative = f"frames/{index:03d}/{name}"
    problem = _unwhole(directory, relative)
    if problem:
        return None, {"path": relative, "reason": problem}
    data = (directory / relative).read_bytes()
    digest = sha256_hex(data)
    if old is not None and (old.get("sha256") != digest or old.get("path") != relative):
        return None, {"path": relative, "reason": "differs from the sha256 the manifest recorded for it"}
    record = journal.get((index, view))
    if old is not None:
        entry = dict(old)
    elif record is not None and record.get("sha256") == digest and record.get("path") == relative:
        entry = dict(record)
    else:
        entry = {"path": relative, "sha256": digest, "bytes": len(data), "timestamp_ns": None, "sequence": None}
        entry["recovered"] = "no record of this frame survived: its timestamp and sequence are unknown"
    depth_relative = f"frames/{index:03d}/{view}.depth.png"
    if (directory / depth_relative).is_file() or "depth" in entry:
        problem = _unwhole(directory, depth_relative)
        if problem:
            return None, {"path": depth_relative, "reason": problem}
        depth_digest = sha256_hex((directory / depth_relative).read_bytes())
        if isinstance(entry.get("depth"), dict) and entry["depth"].get("sha256") not in (None, depth_digest):
            return None, {"path": depth_relative, "reason": "differs from the sha256 recorded for it"}
        entry["depth"] = {"path": depth_relative, "sha256": depth_digest}
    return entry, None


def _unwhole(directory: Path, relative: str) -> str | None:
    """Why the file is not a whole stored file (None when it is)."""
    path = directory / relative
    if not path.is_file():
        return "not on disk"
    try:
        data = path.read_bytes()
    except OSError as exc:
        return f"unreadable ({exc.strerror or exc})"
    return None if _is_whole(data, path.name) else "cut short (no end marker): not a whole image"


def _recover_ground_truth(
    directory: Path, manifest: dict[str, Any], framesets: list[dict[str, Any]], damaged: list[dict[str, str]]
) -> tuple[dict[str, Any] | None, list[str]]:
    """The manifest's ground_truth (every whole file under ground_truth/, hashed) and the files a complete capture
    would have that are not there: a runner's sim capture has cameras.json, scene.json and scene.ply, and a mask and
    a depth image per stored view where any frameset has them."""
    root = directory / "ground_truth"
    files: dict[str, str] = {}
    for path in sorted(root.rglob("*")) if root.is_dir() else []:
        if path.is_file() and not path.name.endswith(".tmp"):
            relative = str(path.relative_to(directory))
            problem = _unwhole(directory, relative)
            if problem:
                damaged.append({"path": relative, "reason": problem})
            else:
                files[relative] = sha256_hex(path.read_bytes())
    expected: list[str] = []
    if manifest.get("backend") == "sim" and isinstance(manifest.get("plan"), dict):
        expected += [f"ground_truth/{name}" for name in ("cameras.json", "scene.json", "scene.ply")]
    for kind in ("masks", "depth"):
        if any(p.startswith(f"ground_truth/{kind}/") for p in files):
            expected += [f"ground_truth/{kind}/{f['index']:03d}/{view}.png" for f in framesets for view in f["views"]]
    missing = [path for path in expected if path not in files]
    if not files and not expected:
        return None, missing
    truth = manifest.get("ground_truth") if isinstance(manifest.get("ground_truth"), dict) else {}
    truth = {key: value for key, value in truth.items() if key != "files"}
    for key, name in (("cameras", "cameras.json"), ("scene", "scene.json"), ("mesh", "scene.ply")):
        if f"ground_truth/{name}" in files:
            truth[key] = f"ground_truth/{name}"
    return {**truth, "files": files}, missing


def _recoverable_manifest(directory: Path) -> tuple[dict[str, Any], str | None]:
    """The capture's manifest, or (when it is missing or unreadable) one rebuilt from the directory's place and
    name, with the reason."""
    try:
        manifest = json.loads((directory / "manifest.json").read_bytes())
        problem = None if isinstance(manifest, dict) else f"it held a JSON {type(manifest).__name__}, not an object"
        if problem is None and not isinstance(manifest.get("capture_id"), str):
            problem = "it had no capture_id"
    except FileNotFoundError:
        problem = "there was no manifest.json"
    except (OSError, ValueError) as exc:
        problem = f"it was not readable JSON ({exc})"
    if problem is None:
        return manifest, None
    parent = directory.parent
    subject = int(parent.parent.name) if parent.name == "captures" and parent.parent.name.isdigit() else None
    if subject is not None and not 1 <= subject <= MAX_SUBJECT:
        subject = None
    kind = {"background-captures": BACKGROUND_KIND, "calibration-captures": "calibration"}.get(parent.name)
    if kind is None:
        kind = "sweep" if len(list((directory / "frames").glob("[0-9][0-9][0-9]"))) > 1 else "lightfield"
    stamp = re.match(r"^(\d{4})(\d\d)(\d\d)T(\d\d)(\d\d)(\d\d)-", directory.name)
    created = f"{'-'.join(stamp.groups()[:3])}T{':'.join(stamp.groups()[3:])}.000Z" if stamp else now_iso()
    rebuilt = {
        "format": MANIFEST_FORMAT,
        "subject": subject,
        "capture_id": directory.name,
        "kind": kind,
        "backend": "unknown",
        "created": created,
        "finished": None,
        "complete": False,
        "status": "in_progress",
        "error": None,
        "calibration_id": None,
        "software": {"name": "rig", "version": rig.__version__, "python": sys.version.split()[0]},
        "depth_scale_m": DEPTH_SCALE_M,
        "framesets": [],
    }
    return rebuilt, f"rebuilt from the directory: {problem}"


def _refuse_live_writer(manifest: dict[str, Any], directory: Path, force: bool) -> None:
    writer = manifest.get("writer")
    if force or manifest.get("status") != "in_progress" or not isinstance(writer, dict):
        return
    pid = writer.get("pid")
    if writer.get("host") != socket.gethostname() or not isinstance(pid, int) or pid in (os.getpid(), 0):
        return
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return
    except PermissionError:
        pass  # alive, another user's
    try:
        if Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] in ("Z", "X"):
            return  # a dead process not yet reaped
    except (OSError, IndexError):
        pass
    raise StorageError(
        f"capture {directory} is still being written by process {pid} on this host; wait for it to end or stop it "
        "first (recover only captures whose process has ended; force=True overrides)"
    )


def _read_journal(path: Path) -> tuple[dict[tuple[int, str], dict[str, Any]], dict[int, dict[str, Any]]]:
    """The frame entries and frameset facts a writer's journal recorded (lines that do not parse are ignored: the
    last one may be cut short)."""
    frames: dict[tuple[int, str], dict[str, Any]] = {}
    info: dict[int, dict[str, Any]] = {}
    try:
        lines = path.read_bytes().splitlines()
    except OSError:
        return frames, info
    for line in lines:
        try:
            record = json.loads(line)
            if isinstance(record.get("frame"), int) and isinstance(record.get("entry"), dict):
                frames[(record["frame"], str(record["view"]))] = record["entry"]
                info.setdefault(record["frame"], {"turntable_deg": record.get("turntable_deg")})
            elif isinstance(record.get("frameset"), int) and isinstance(record.get("info"), dict):
                info[record["frameset"]] = {"turntable_deg": record.get("turntable_deg"), **record["info"]}
        except (ValueError, AttributeError, KeyError, TypeError):
            continue
    return frames, info


def _write_recovered(store: CaptureStore, directory: Path, manifest: dict[str, Any], keep_old: bool) -> None:
    path = directory / "manifest.json"
    try:
        if keep_old and path.is_file():  # the unreadable manifest is kept beside, for whoever wants to look
            shutil.copyfile(path, directory / f"manifest.json.unreadable-{now_iso()[:19].replace(':', '')}")
        store.sink.write(path, (json.dumps(manifest, indent=1) + "\n").encode(), durable=True)
        _fsync_directory(directory)
        (directory / JOURNAL).unlink(missing_ok=True)  # the manifest now holds what the journal did
    except OSError as exc:
        if isinstance(exc, StorageError):
            raise
        raise _storage_error(exc, path, store.root) from None
