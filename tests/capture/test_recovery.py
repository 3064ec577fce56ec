"""Captures that survive kill -9: a real `rig capture` killed at several points of a sweep leaves a manifest that
lists exactly the whole framesets (re-hashed here); recover_capture restores the rest; rebuild_catalog survives any
directory; a damaged catalog is reported, never leaves an orphan capture directory, and is rebuilt."""

from __future__ import annotations

import hashlib
import json
import shutil
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from capture.catalog import Catalog, rebuild_catalog
from capture.daemon.jobs import JobQueue
from capture.daemon.worker import Daemon
from capture.recovery import recover_capture
from capture.store import JOURNAL, CaptureStore, read_manifest, verify_capture
from rig.errors import CatalogCorrupt, ConfigError, StorageError
from rig.types import CameraId, Frame, grid_ids

RIG_TOML = """
[rig]
name = "recovery-test"
rows = 3
cols = 4
[cameras]
width = 320
height = 240
[sim]
column_spacing_m = 0.12
row_spacing_m = 0.12
[sim.timing]
degrees_per_s = 120.0
"""
CAMERAS = [str(view) for view in grid_ids(3, 4)]
PLANNED = 12  # --sweep 0:360:30


def rig_command() -> list[str]:
    """The `rig` console script of this environment (python -m rigctl where it is not installed)."""
    script = Path(sys.executable).with_name("rig")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "rigctl"]


def sha256_of(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def wait_for(condition, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(0.005)
    raise AssertionError(f"timed out waiting for {what}")


def manifest_or_none(directory: Path) -> dict | None:
    try:
        return json.loads((directory / "manifest.json").read_bytes())
    except (OSError, ValueError):
        return None


def assert_lists_only_whole_hashed_framesets(directory: Path, manifest: dict) -> None:
    """Every listed frameset has a frame from every camera, and every listed file re-hashes to its sha256."""
    for frameset in manifest["framesets"]:
        assert frameset["whole"] is True and list(frameset["views"]) == CAMERAS, frameset["index"]
        for entry in frameset["views"].values():
            assert sha256_of(directory / entry["path"]) == entry["sha256"], entry["path"]
            assert isinstance(entry["timestamp_ns"], int)
    for relative, digest in manifest.get("ground_truth", {}).get("files", {}).items():
        assert sha256_of(directory / relative) == digest, relative


@pytest.fixture
def sweep(tmp_path: Path, clean_env):
    """Start `rig capture --sweep 0:360:30` of subject 7 on a 3x4 sim rig; returns (process, captures folder)."""
    (tmp_path / "rig.toml").write_text(RIG_TOML)
    started: list[subprocess.Popen] = []

    def start() -> tuple[subprocess.Popen, Path]:
        process = subprocess.Popen(
            [*rig_command(), "capture", "--subject", "7", "--rig", "rig.toml", "--sweep", "0:360:30"],
            cwd=tmp_path,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        started.append(process)
        return process, tmp_path / "rig-data" / "subjects" / "0007" / "captures"

    yield start
    for process in started:
        if process.poll() is None:
            process.kill()
            process.wait(30)


def kill_9(process: subprocess.Popen) -> None:
    process.send_signal(signal.SIGKILL)
    assert process.wait(30) == -signal.SIGKILL, "the capture ended before it was killed: the test proves nothing"


def only_capture(captures: Path) -> Path:
    found = [p for p in captures.iterdir() if p.is_dir()] if captures.is_dir() else []
    return found[0] if len(found) == 1 else Path("/nonexistent")


@pytest.mark.parametrize("framesets_before_kill", [1, 4])
def test_kill_9_after_whole_framesets_leaves_them_listed_and_recover_restores_the_rest(
    sweep, tmp_path: Path, framesets_before_kill: int
) -> None:
    process, captures = sweep()

    def listed_enough() -> bool:
        manifest = manifest_or_none(only_capture(captures))
        return manifest is not None and len(manifest["framesets"]) >= framesets_before_kill

    wait_for(listed_enough, 120, f"{framesets_before_kill} frameset(s) to be listed")
    kill_9(process)
    directory = only_capture(captures)
    manifest = read_manifest(directory)
    assert manifest["complete"] is False and manifest["status"] == "in_progress"
    assert len(manifest["framesets"]) >= framesets_before_kill
    assert_lists_only_whole_hashed_framesets(directory, manifest)
    listed = [f["index"] for f in manifest["framesets"]]
    assert listed == list(range(len(listed)))  # whole in order: the sweep runs framesets one after the other
    on_disk = sorted(int(p.name) for p in (directory / "frames").iterdir() if any(p.glob("r*c*.png")))
    assert set(listed) <= set(on_disk)

    store = CaptureStore(tmp_path / "rig-data")
    try:
        report = recover_capture(store, manifest["capture_id"])
        row = store.catalog.capture(manifest["capture_id"])
    finally:
        store.close()
    recovered = read_manifest(directory)
    assert report["status"] == recovered["status"] == "interrupted"
    assert report["complete"] is recovered["complete"] is False
    assert set(listed) <= set(report["framesets_whole"])
    assert report["framesets_planned"] == PLANNED
    present = set(report["framesets_whole"]) | {int(i) for i in report["framesets_partial"]}
    assert present == set(on_disk) and sorted(present | set(report["framesets_missing"])) == list(range(PLANNED))
    assert report["damaged"] == [] and report["catalog"] == "updated"
    for frameset in recovered["framesets"]:
        missing = [v for v in CAMERAS if v not in frameset["views"]]
        assert frameset["whole"] is (not missing) and frameset.get("missing_views", []) == missing
        for view, entry in frameset["views"].items():
            assert sha256_of(directory / entry["path"]) == entry["sha256"]
            assert entry["path"] == f"frames/{frameset['index']:03d}/{view}.png"
    problems = verify_capture(directory)
    assert problems[0] == f"manifest: {len(recovered['framesets'])} framesets, the plan had {PLANNED}"
    assert not any("sha256" in p or "missing" in p for p in problems)
    assert not (directory / JOURNAL).exists() and not list(directory.rglob("*.tmp"))
    assert row["status"] == "interrupted" and row["framesets"] == len(recovered["framesets"]) and row["complete"] == 0


def test_kill_9_in_the_middle_of_a_frameset_lists_none_of_it_and_recover_restores_its_stored_views(
    sweep, tmp_path: Path
) -> None:
    """Killed while a frameset's frames are being written: some of its views are on disk, none listed."""
    state: dict = {}

    def mid_frameset() -> bool:
        directory = only_capture(state["captures"])
        manifest = manifest_or_none(directory)
        if manifest is None or len(manifest["framesets"]) < 2:
            return False
        index = len(manifest["framesets"])
        stored = list((directory / "frames" / f"{index:03d}").glob("r*c*.png"))
        state.update(index=index, directory=directory)
        return 0 < len(stored) < len(CAMERAS)

    for _attempt in range(3):  # the frameset being written may complete between the look and the kill
        process, state["captures"] = sweep()
        wait_for(mid_frameset, 120, "a frameset half written")
        kill_9(process)
        directory, index = state["directory"], state["index"]
        manifest = read_manifest(directory)
        assert_lists_only_whole_hashed_framesets(directory, manifest)
        stored = sorted(p.stem for p in (directory / "frames" / f"{index:03d}").glob("r*c*.png"))
        if index not in [f["index"] for f in manifest["framesets"]] and len(stored) < len(CAMERAS):
            break
        shutil.rmtree(tmp_path / "rig-data")
    else:
        pytest.fail("three sweeps never stopped in the middle of a frameset")
    assert [f["index"] for f in manifest["framesets"]] == list(range(index))

    store = CaptureStore(tmp_path / "rig-data")
    try:
        report = recover_capture(store, directory)
    finally:
        store.close()
    recovered = {f["index"]: f for f in read_manifest(directory)["framesets"]}
    partial = recovered[index]
    assert sorted(partial["views"]) == stored and partial["whole"] is False
    assert partial["missing_views"] == [v for v in CAMERAS if v not in stored]
    assert report["framesets_partial"][f"{index:03d}"] == partial["missing_views"]
    assert report["views_from_disk"] == len(stored)
    # The journal kept what the killed process knew of each frame, except for a frame whose file was renamed in the
    # instant before its journal line: at most one per writer thread (the runner has 2).
    unrecorded = [e for e in partial["views"].values() if e["timestamp_ns"] is None]
    assert len(unrecorded) <= 2 and all("no record" in e["recovered"] for e in unrecorded)
    for entry in partial["views"].values():
        assert entry["sha256"] == sha256_of(directory / entry["path"])
        assert entry in unrecorded or (isinstance(entry["timestamp_ns"], int) and "recovered" not in entry)
    assert partial["turntable_deg"] == 30.0 * index


# --- a kill during one file's write, exactly (a subprocess whose sink stops half way through a frame) ---------------
_HALF_WRITE = textwrap.dedent(
    """
    import os, sys, time
    import numpy as np
    from pathlib import Path
    from capture.store import CaptureStore, LocalSink
    from rig.types import Frame, grid_ids

    class StopHalfway(LocalSink):
        def __init__(self):
            self.frames = 0
        def write(self, path, data, durable):
            if path.suffix == ".png":
                self.frames += 1
                if self.frames == int(sys.argv[2]):
                    temporary = path.with_name(f".{path.name}.cut.tmp")
                    temporary.write_bytes(data[: len(data) // 2])
                    print("HALFWAY", flush=True)
                    time.sleep(600)
            super().write(path, data, durable)

    views = grid_ids(2, 3)
    store = CaptureStore(sys.argv[1], sink=StopHalfway())
    settings = {str(v): {"width": 16, "height": 12} for v in views}
    writer = store.begin(3, "sweep", "sim", {"camera_settings": settings, "plan": {"framesets": 4}})
    print(writer.directory, flush=True)
    rng = np.random.default_rng(5)
    for index in range(4):
        for view in views:
            image = rng.integers(0, 256, (12, 16, 3), dtype=np.uint8)
            writer.add_frame(index, 90.0 * index, Frame(view, image, timestamp_ns=1000 * index + 1, sequence=index))
        writer.set_frameset_info(index, 90.0 * index, spread_ns=0, retries=0)
    writer.finish()
    """
)


def test_kill_9_during_a_file_write_leaves_the_earlier_framesets_listed_and_recover_removes_the_half_file(
    tmp_path: Path,
) -> None:
    data = tmp_path / "rig-data"
    process = subprocess.Popen(
        [sys.executable, "-c", _HALF_WRITE, str(data), "15"],  # frame 15 = frameset 2, its third view
        stdout=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).resolve().parents[2],
    )
    try:
        directory = Path(process.stdout.readline().strip())
        assert process.stdout.readline().strip() == "HALFWAY"
    finally:
        process.kill()
        process.wait(30)
    manifest = read_manifest(directory)
    assert [f["index"] for f in manifest["framesets"]] == [0, 1] and manifest["status"] == "in_progress"
    for frameset in manifest["framesets"]:
        assert len(frameset["views"]) == 6 and frameset["whole"] is True
        for entry in frameset["views"].values():
            assert sha256_of(directory / entry["path"]) == entry["sha256"]
    assert [p.name for p in directory.rglob("*.tmp")] == [".r0c2.png.cut.tmp"]

    store = CaptureStore(data)
    try:
        report = recover_capture(store, directory)
    finally:
        store.close()
    assert report["removed_temporary"] == ["frames/002/.r0c2.png.cut.tmp"] and not list(directory.rglob("*.tmp"))
    assert report["framesets_whole"] == [0, 1] and report["framesets_partial"] == {
        "002": ["r0c2", "r1c0", "r1c1", "r1c2"]
    }
    assert report["framesets_missing"] == [3] and report["complete"] is False
    recovered = read_manifest(directory)
    assert [sorted(f["views"]) for f in recovered["framesets"]][2] == ["r0c0", "r0c1"]
    assert recovered["framesets"][2]["turntable_deg"] == 180.0


# --- recover: in-process cases ---------------------------------------------------------------------------------------
def _unfinished(store: CaptureStore, framesets: int, stored: int, truth: bool = True):
    """A capture whose writer stored `stored` framesets of 2x2 views (with ground truth) and was never ended."""
    views = grid_ids(2, 2)
    settings = {str(v): {} for v in views}
    writer = store.begin(4, "sweep", "sim", {"camera_settings": settings, "plan": {"framesets": framesets}})
    rng = np.random.default_rng(3)
    for index in range(stored):
        for view in views:
            image = rng.integers(0, 256, (8, 8, 3), dtype=np.uint8)
            extra = {"truth": {"mask": image[..., 0] > 90, "depth": image[..., 1] / np.float32(100)}} if truth else {}
            writer.add_frame(index, 10.0 * index, Frame(view, image, timestamp_ns=7 + index, sequence=index, **extra))
        writer.set_frameset_info(index, 10.0 * index, spread_ns=3)
    return writer


def test_recover_marks_a_capture_complete_only_when_everything_is_there(data_root: Path) -> None:
    store = CaptureStore(data_root, durable=False)
    writer = _unfinished(store, 2, 2)
    for name in ("cameras.json", "scene.json"):
        writer.write_json(f"ground_truth/{name}", {"x": 1})
    report = recover_capture(store, writer.directory)  # scene.ply never written: the run died before the end
    assert report["complete"] is False and report["ground_truth_missing"] == ["ground_truth/scene.ply"]
    assert report["framesets_whole"] == [0, 1] and report["status"] == "interrupted"
    writer.write_bytes("ground_truth/scene.ply", b"ply\n")
    report = recover_capture(store, writer.directory)
    manifest = read_manifest(writer.directory)
    assert report["complete"] is True and manifest["complete"] is True and manifest["status"] == "complete"
    assert manifest["recovery"]["was"] == {"status": "interrupted", "complete": False}
    assert manifest["ground_truth"]["mesh"] == "ground_truth/scene.ply"
    assert verify_capture(writer.directory) == []
    assert store.catalog.capture(manifest["capture_id"])["complete"] == 1
    store.close()


def test_recover_drops_damaged_and_changed_frames_and_keeps_an_aborted_status(data_root: Path) -> None:
    store = CaptureStore(data_root, durable=False)
    writer = _unfinished(store, 2, 2, truth=False)
    writer.fail("aborted", "operator stop")
    cut = writer.directory / "frames/001/r0c1.png"
    cut.write_bytes(cut.read_bytes()[:-20])  # cut short
    changed = writer.directory / "frames/000/r1c1.png"
    data = bytearray(changed.read_bytes())
    data[len(data) // 2] ^= 0xFF
    changed.write_bytes(bytes(data))  # whole, but not what was recorded
    (writer.directory / "frames/000/r0c0.png").unlink()
    report = recover_capture(store, writer.manifest["capture_id"])
    reasons = {d["path"]: d["reason"] for d in report["damaged"]}
    assert set(reasons) == {"frames/001/r0c1.png", "frames/000/r1c1.png", "frames/000/r0c0.png"}
    assert "cut short" in reasons["frames/001/r0c1.png"] and "sha256" in reasons["frames/000/r1c1.png"]
    assert report["status"] == "aborted" and report["framesets_partial"] == {"000": ["r0c0", "r1c1"], "001": ["r0c1"]}
    assert read_manifest(writer.directory)["error"] == "operator stop"
    assert verify_capture(writer.directory) == [
        "frameset 0: no frame from r0c0, r1c1",
        "frameset 1: no frame from r0c1",
    ]
    store.close()


@pytest.mark.parametrize("content", [b"[]", b"null", b'{"capture_id": "trunc', b"\xff\xfe"])
def test_recover_rebuilds_an_unreadable_manifest_from_the_directory(data_root: Path, content: bytes) -> None:
    store = CaptureStore(data_root, durable=False)
    writer = _unfinished(store, 3, 1, truth=False)
    (writer.directory / "manifest.json").write_bytes(content)
    report = recover_capture(store, writer.directory)
    manifest = read_manifest(writer.directory)
    assert report["manifest"].startswith("rebuilt from the directory")
    assert manifest["capture_id"] == writer.manifest["capture_id"] and manifest["subject"] == 4
    assert manifest["created"][:10] == writer.manifest["created"][:10] and manifest["complete"] is False
    assert sorted(manifest["framesets"][0]["views"]) == ["r0c0", "r0c1", "r1c0", "r1c1"]
    assert [p.read_bytes() for p in writer.directory.glob("manifest.json.unreadable-*")] == [content]
    assert store.catalog.capture(manifest["capture_id"])["status"] == "interrupted"
    store.close()


def test_recover_refuses_a_capture_whose_process_is_still_writing(data_root: Path) -> None:
    store = CaptureStore(data_root, durable=False)
    writer = _unfinished(store, 2, 1, truth=False)
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        manifest = read_manifest(writer.directory)
        manifest["writer"]["pid"] = sleeper.pid
        (writer.directory / "manifest.json").write_text(json.dumps(manifest))
        with pytest.raises(StorageError, match=f"still being written by process {sleeper.pid}"):
            recover_capture(store, writer.directory)
        assert recover_capture(store, writer.directory, force=True)["framesets_whole"] == [0]
    finally:
        sleeper.kill()
        sleeper.wait()
    store.close()


# --- the store never leaves a directory the catalog does not know ---------------------------------------------------
@pytest.mark.parametrize("subject", [99999999999999999999, 10000, 0, -3, True])
def test_a_subject_outside_1_to_9999_is_refused_before_anything_is_created(data_root: Path, subject: int) -> None:
    store = CaptureStore(data_root, durable=False)
    with pytest.raises(ConfigError, match="subject"):
        store.begin(subject, "lightfield", "sim", {})
    assert not (data_root / "subjects").exists()
    assert store.catalog.captures(subject=subject if subject is not True else 1) == []
    store.close()


def _damage_one_page(path: Path) -> None:
    """Overwrite one page in the middle of the captures table's b-tree with garbage."""
    with sqlite3.connect(path) as db:
        db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        page_size = db.execute("PRAGMA page_size").fetchone()[0]
        pages = db.execute("PRAGMA page_count").fetchone()[0]
    assert pages >= 6
    with open(path, "r+b") as handle:
        handle.seek(page_size * (pages // 2))
        handle.write(np.random.default_rng(1).integers(0, 256, page_size, dtype=np.uint8).tobytes())


def _populated(data_root: Path, count: int = 60) -> list[str]:
    store = CaptureStore(data_root, durable=False)
    ids = []
    for index in range(count):
        writer = store.begin(1 + index % 5, "lightfield", "sim", {"note": "x" * 300})
        writer.finish()
        ids.append(writer.manifest["capture_id"])
    queue = JobQueue(store.catalog)
    queue.submit("capture", {"kind": "capture", "subject": 1})
    queue.close()
    store.close()
    return ids


def _capture_dirs(data_root: Path) -> set[Path]:
    return set(data_root.glob("subjects/*/captures/*"))


def test_a_damaged_catalog_is_reported_with_what_to_do_and_leaves_no_orphan_directory(data_root: Path) -> None:
    ids = _populated(data_root)
    _damage_one_page(data_root / "catalog.sqlite")
    before = _capture_dirs(data_root)
    store = CaptureStore(data_root, durable=False)
    with pytest.raises(CatalogCorrupt, match="rig catalog rebuild") as caught:
        store.begin(2, "lightfield", "sim", {})
    assert isinstance(caught.value, StorageError) and "damaged" in str(caught.value)
    assert _capture_dirs(data_root) == before
    store.close()

    report = rebuild_catalog(data_root)
    assert report["damaged"] and Path(report["moved_aside"]).is_file()
    assert sorted(report["indexed"]) == sorted(ids) and report["skipped"] == [] and report["removed"] == []
    assert report["salvaged"]["jobs"] == 1
    store = CaptureStore(data_root, durable=False)
    assert len(store.catalog.captures()) == len(ids)
    store.begin(2, "lightfield", "sim", {}).finish()
    assert len(store.catalog.captures(subject=2)) == len(ids) // 5 + 1
    store.close()


def test_a_catalog_file_that_is_not_a_database_is_reported_and_rebuilt(data_root: Path) -> None:
    ids = _populated(data_root, 3)
    for suffix in ("", "-wal", "-shm"):
        Path(f"{data_root / 'catalog.sqlite'}{suffix}").unlink(missing_ok=True)
    (data_root / "catalog.sqlite").write_bytes(b"this is not a database" * 500)
    with pytest.raises(CatalogCorrupt, match="rig catalog rebuild"):
        Catalog(data_root / "catalog.sqlite")
    report = rebuild_catalog(data_root)
    assert sorted(report["indexed"]) == sorted(ids)
    assert report["salvaged"] == {t: report["salvaged"][t] for t in ("jobs", "models", "calibrations")}
    assert all(str(v).startswith("lost: ") for v in report["salvaged"].values())


def test_rig_capture_on_a_damaged_catalog_says_to_rebuild_it_and_leaves_no_directory(tmp_path: Path, clean_env) -> None:
    data = tmp_path / "rig-data"
    _populated(data)
    _damage_one_page(data / "catalog.sqlite")
    before = _capture_dirs(data)
    (tmp_path / "rig.toml").write_text(RIG_TOML)
    process = subprocess.run(
        [*rig_command(), "capture", "--subject", "3", "--rig", "rig.toml"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert process.returncode == 1, process.stderr
    assert "rig catalog rebuild" in process.stderr and "Traceback" not in process.stderr
    assert _capture_dirs(data) == before


# --- rebuild over whatever directories it finds ---------------------------------------------------------------------
BAD_MANIFESTS = {
    "20300101T000001-00000a": (b"[]", "JSON list"),
    "20300101T000002-00000b": (b"null", "JSON NoneType"),
    "20300101T000003-00000c": (b'{"capture_id": "trunc', "not valid JSON"),
    "20300101T000004-00000d": (b'{"subject": 3}', "no capture_id"),
    "20300101T000005-00000e": (
        b'{"capture_id": "20300101T000005-00000e", "created": "2030-01-01", "subject": 99999999999999999999}',
        "subject 99999999999999999999",
    ),
    "20300101T000006-00000f": (None, "no manifest.json"),
    "20300101T000007-000010": (b'{"capture_id": "20300101T000099-ffffff", "created": "c"}', "not its directory"),
    "20300101T000009-000012": (
        b'{"capture_id": "20300101T000009-000012", "created": "c", "status": {"a": 1}}',
        "cannot hold its values",
    ),
    "20300101T000010-000013": (b'{"capture_id": "20300101T000010-000013", "created": "c", "kind": null}', "NOT NULL"),
}


def test_rebuild_survives_any_directory_and_says_what_it_skipped_and_why(data_root: Path) -> None:
    ids = _populated(data_root, 2)
    for name, (content, _) in BAD_MANIFESTS.items():
        directory = data_root / "subjects" / "0003" / "captures" / name
        directory.mkdir(parents=True)
        if content is not None:
            (directory / "manifest.json").write_bytes(content)
    big = data_root / "subjects" / "99999999999999999999" / "captures" / "20300101T000008-000011"
    big.mkdir(parents=True)  # what `rig capture --subject 99999999999999999999` used to leave
    (big / "manifest.json").write_text(
        json.dumps({"capture_id": big.name, "created": "2030", "subject": 99999999999999999999, "status": "x"})
    )
    gone = data_root / "subjects/0003/captures/20300101T000006-00000f"
    catalog = Catalog(data_root / "catalog.sqlite")
    catalog.record_capture(
        {
            "capture_id": gone.name,
            "subject": 3,
            "kind": "lightfield",
            "path": str(gone.relative_to(data_root)),
            "backend": "sim",
            "created": "c",
            "status": "in_progress",
        }
    )
    report = catalog.reindex(data_root)
    catalog.close()
    assert sorted(report["indexed"]) == sorted(ids)
    reasons = {Path(s["path"]).name: s["reason"] for s in report["skipped"]}
    assert set(reasons) == set(BAD_MANIFESTS) | {big.name}
    for name, (_, expected) in BAD_MANIFESTS.items():
        assert expected in reasons[name], (name, reasons[name])
    assert "99999999999999999999" in reasons[big.name]
    assert report["removed"] == [
        {
            "capture_id": gone.name,
            "path": str(gone.relative_to(data_root)),
            "reason": "its directory was skipped (see skipped)",
        }
    ]
    again = rebuild_catalog(data_root)
    assert sorted(again["indexed"]) == sorted(ids) and len(again["skipped"]) == len(reasons)
    assert again["moved_aside"] is None and again["removed"] == []


# --- persons and objects --------------------------------------------------------------------------------------------
def test_the_catalog_tells_persons_from_objects(data_root: Path) -> None:
    store = CaptureStore(data_root, durable=False)
    person = store.begin(3, "lightfield", "sim", {"scene": {"name": "person-0003"}, "sim": {"scene": "person"}})
    torus = store.begin(3, "lightfield", "sim", {"scene": {"name": "torus"}, "sim": {"scene": "torus"}})
    hardware = store.begin(3, "lightfield", "v4l2", {})
    mesh = store.begin(3, "lightfield", "sim", {"scene": {"name": "cube"}, "sim": {"scene": "/x/cube.ply"}})
    for writer in (person, torus, hardware, mesh):
        writer.finish()
    ids = lambda rows: sorted(r["capture_id"] for r in rows)  # noqa: E731
    persons = store.catalog.captures(subject=3, kind="lightfield", complete=True, scene="person")
    objects = store.catalog.captures(subject=3, kind="lightfield", complete=True, scene="object")
    assert ids(persons) == sorted([person.manifest["capture_id"], hardware.manifest["capture_id"]])
    assert ids(objects) == sorted([torus.manifest["capture_id"], mesh.manifest["capture_id"]])
    assert ids(store.catalog.captures(scene="torus")) == [torus.manifest["capture_id"]]
    assert persons[0]["capture_id"] == hardware.manifest["capture_id"]  # newest first
    store.close()
    rebuilt = Catalog(data_root / "elsewhere.sqlite")
    rebuilt.rebuild(data_root)
    assert {r["capture_id"]: r["scene_kind"] for r in rebuilt.captures()} == {
        person.manifest["capture_id"]: "person",
        torus.manifest["capture_id"]: "object",
        hardware.manifest["capture_id"]: "person",
        mesh.manifest["capture_id"]: "object",
    }
    rebuilt.close()


def test_a_schema_1_catalog_gains_the_scene_kind_in_place(tmp_path: Path) -> None:
    path = tmp_path / "catalog.sqlite"
    with sqlite3.connect(path) as db:  # the schema-1 captures table (no scene_kind)
        db.execute(
            "CREATE TABLE captures (capture_id TEXT PRIMARY KEY, subject INTEGER, kind TEXT NOT NULL, path TEXT NOT "
            "NULL, backend TEXT NOT NULL, scene TEXT, created TEXT NOT NULL, finished TEXT, status TEXT NOT NULL, "
            "complete INTEGER NOT NULL DEFAULT 0, framesets INTEGER NOT NULL DEFAULT 0, views INTEGER NOT NULL "
            "DEFAULT 0, error TEXT)"
        )
        for capture_id, scene, kind in [
            ("a", "person-0001", "lightfield"),
            ("b", "torus", "lightfield"),
            ("c", None, "lightfield"),
            ("d", "board", "calibration"),
            ("e", "empty", "background"),
        ]:
            db.execute(
                "INSERT INTO captures (capture_id, subject, kind, path, backend, scene, created, status, complete) "
                "VALUES (?, 1, ?, 'p', 'sim', ?, 'c', 'complete', 1)",
                (capture_id, kind, scene),
            )
        db.execute("PRAGMA user_version=1")
    catalog = Catalog(path)
    assert {r["capture_id"]: r["scene_kind"] for r in catalog.captures()} == {
        "a": "person",
        "b": "object",
        "c": "person",
        "d": "board",
        "e": "empty",
    }
    assert [r["capture_id"] for r in catalog.captures(scene="person")] == ["c", "a"]
    catalog.close()


# --- the daemon's recovery at start ----------------------------------------------------------------------------------
class _NoRig:
    def __init__(self) -> None:
        self.rig_info = {"name": "none", "backend": "sim"}

    def open(self, request):  # pragma: no cover - no job runs in this test
        raise AssertionError("no job should run")


def test_the_daemon_recovers_an_interrupted_jobs_capture_from_what_is_on_disk(data_root: Path) -> None:
    store = CaptureStore(data_root, durable=False)
    writer = _unfinished(store, 5, 3, truth=False)
    rng = np.random.default_rng(9)
    for view in ("r0c0", "r1c1"):  # the frameset the daemon was writing when it was killed
        image = rng.integers(0, 256, (8, 8, 3), dtype=np.uint8)
        writer.add_frame(3, 30.0, Frame(CameraId.parse(view), image, timestamp_ns=99, sequence=3))
    queue = JobQueue(store.catalog)
    job = queue.submit("sweep", {"kind": "sweep", "subject": 4})
    queue.claim(job.id)
    queue.update(job.id, capture_id=writer.manifest["capture_id"], capture_dir=str(writer.directory))
    queue.close()
    store.close()
    assert [f["index"] for f in read_manifest(writer.directory)["framesets"]] == [0, 1, 2]

    restarted = CaptureStore(data_root, durable=False)
    daemon = Daemon(restarted, _NoRig())
    daemon.start()
    try:
        (recovered,) = daemon.recovered
        assert recovered.id == job.id and daemon.job(job.id).state == "interrupted"
        manifest = read_manifest(writer.directory)
        assert manifest["status"] == "interrupted" and manifest["complete"] is False
        assert "the daemon stopped" in manifest["error"]
        assert [f["index"] for f in manifest["framesets"]] == [0, 1, 2, 3]
        assert sorted(manifest["framesets"][3]["views"]) == ["r0c0", "r1c1"]
        assert manifest["framesets"][3]["views"]["r1c1"]["timestamp_ns"] == 99  # from the journal
        report = daemon.job(job.id).result["recovery"]
        assert report["framesets_whole"] == [0, 1, 2] and report["framesets_missing"] == [4]
        row = restarted.catalog.capture(writer.manifest["capture_id"])
        assert row["status"] == "interrupted" and row["framesets"] == 4 and row["views"] == 14
    finally:
        daemon.stop()
        restarted.close()
