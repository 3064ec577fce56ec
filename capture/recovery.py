"""Recovery of a capture whose process ended without finishing it (kill -9, power loss): its frames re-indexed from
disk, the whole ones hashed, the missing framesets and views marked, its manifest and catalog row rewritten
(`rig captures recover ID`). The daemon runs it on an interrupted job's capture when it starts."""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import sys
from pathlib import Path
from typing import Any

import rig
from capture.catalog import capture_row
from capture.store import (
    BACKGROUND_KIND,
    DEPTH_SCALE_M,
    JOURNAL,
    MANIFEST_FORMAT,
    MAX_SUBJECT,
    CaptureStore,
    _fsync_directory,
    _storage_error,
    now_iso,
    sha256_hex,
)
from rig.errors import StorageError
from rig.types import CameraId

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
