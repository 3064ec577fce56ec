"""The SQLite catalog: WAL mode, upserts, queries newest first, and rebuilding the index from the manifests on disk."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from capture.catalog import CAPTURE_COLUMNS, SCHEMA_VERSION, Catalog, capture_row
from capture.store import CaptureStore
from rig.types import CameraId, Frame


def row(capture_id: str, subject: int | None, created: str, **fields: object) -> dict:
    base = {
        "capture_id": capture_id,
        "subject": subject,
        "kind": "lightfield",
        "backend": "sim",
        "created": created,
        "path": f"subjects/{subject:04d}/captures/{capture_id}" if subject is not None else capture_id,
        "status": "in_progress",
        "complete": False,
        "framesets": 0,
        "views": 0,
    }
    return {**base, **fields}


@pytest.fixture
def catalog(tmp_path: Path) -> Catalog:
    result = Catalog(tmp_path / "catalog.sqlite")
    yield result
    result.close()


def test_the_catalog_is_in_wal_mode_with_its_schema_version(catalog: Catalog) -> None:
    other = sqlite3.connect(catalog.path)  # a second reader sees the persistent settings
    try:
        assert other.execute("PRAGMA journal_mode").fetchone()[0].lower() == "wal"
        assert other.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
        tables = {name for (name,) in other.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        assert {"subjects", "captures", "calibrations", "models", "jobs"} <= tables
    finally:
        other.close()


def test_reopening_an_existing_catalog_keeps_its_rows(tmp_path: Path) -> None:
    first = Catalog(tmp_path / "catalog.sqlite")
    first.record_capture(row("a", 1, "2030-01-01T00:00:00.000Z"))
    first.close()
    again = Catalog(tmp_path / "catalog.sqlite")
    assert [r["capture_id"] for r in again.captures()] == ["a"]
    again.close()


def test_record_capture_inserts_then_updates_the_same_id(catalog: Catalog) -> None:
    catalog.record_capture(row("c1", 12, "2030-01-01T00:00:00.000Z"))
    inserted = catalog.capture("c1")
    assert inserted["status"] == "in_progress" and inserted["complete"] == 0 and inserted["finished"] is None

    catalog.record_capture(
        row(
            "c1",
            12,
            "2030-01-01T00:00:00.000Z",
            status="complete",
            complete=True,
            finished="2030-01-01T00:01:00.000Z",
            framesets=2,
            views=96,
        )
    )
    assert len(catalog.captures()) == 1
    updated = catalog.capture("c1")
    assert updated["status"] == "complete" and updated["complete"] == 1
    assert updated["finished"] == "2030-01-01T00:01:00.000Z" and updated["framesets"] == 2 and updated["views"] == 96
    assert set(updated) == set(CAPTURE_COLUMNS)
    assert catalog.capture("missing") is None


def test_record_capture_registers_the_subject_once(catalog: Catalog) -> None:
    catalog.record_capture(row("a", 5, "2030-01-01T00:00:00.000Z"))
    catalog.record_capture(row("b", 5, "2030-02-01T00:00:00.000Z"))
    catalog.record_capture(row("cal", None, "2030-03-01T00:00:00.000Z", kind="calibration"))
    subjects = catalog._connection.execute("SELECT id, created FROM subjects").fetchall()
    assert [tuple(s) for s in subjects] == [(5, "2030-01-01T00:00:00.000Z")]  # first sighting; None is no subject


def test_captures_filters_by_subject_and_orders_newest_first(catalog: Catalog) -> None:
    rng = np.random.default_rng(7)
    entries = [
        ("old-12", 12, "2030-01-01T00:00:00.000Z"),
        ("new-12", 12, "2030-03-01T00:00:00.000Z"),
        ("mid-12", 12, "2030-02-01T00:00:00.000Z"),
        ("only-3", 3, "2030-04-01T00:00:00.000Z"),
        ("calib", None, "2030-05-01T00:00:00.000Z"),
    ]
    for index in rng.permutation(len(entries)):  # insertion order must not matter
        catalog.record_capture(row(*entries[index]))

    assert [r["capture_id"] for r in catalog.captures(subject=12)] == ["new-12", "mid-12", "old-12"]
    assert [r["capture_id"] for r in catalog.captures(subject=3)] == ["only-3"]
    assert catalog.captures(subject=99) == []
    assert [r["capture_id"] for r in catalog.captures()] == ["calib", "only-3", "new-12", "mid-12", "old-12"]
    assert [r["capture_id"] for r in catalog.captures(subject=12, limit=2)] == ["new-12", "mid-12"]


def test_a_failed_transaction_rolls_back(catalog: Catalog) -> None:
    with pytest.raises(RuntimeError), catalog.transaction() as db:
        db.execute("INSERT INTO subjects (id, created) VALUES (1, 'x')")
        raise RuntimeError("boom")
    assert catalog._connection.execute("SELECT COUNT(*) FROM subjects").fetchone()[0] == 0
    catalog.record_capture(row("after", 1, "2030-01-01T00:00:00.000Z"))  # the connection is usable again
    assert catalog.capture("after") is not None


def test_capture_row_from_a_manifest() -> None:
    manifest = {
        "capture_id": "x",
        "subject": 2,
        "kind": "sweep",
        "backend": "sim",
        "created": "c",
        "finished": "f",
        "complete": True,
        "scene": {"name": "torus"},
        "framesets": [{"index": 0, "views": {"r0c0": {}, "r0c1": {}}}, {"index": 1, "views": {"r0c0": {}}}],
    }
    result = capture_row(manifest, Path("subjects/0002/captures/x"))
    assert result == {
        "capture_id": "x",
        "subject": 2,
        "kind": "sweep",
        "path": "subjects/0002/captures/x",
        "backend": "sim",
        "scene": "torus",
        "scene_kind": "object",
        "created": "c",
        "finished": "f",
        "status": "complete",
        "complete": True,
        "framesets": 2,
        "views": 3,
        "error": None,
    }
    bare = capture_row({"capture_id": "y", "created": "c"}, Path("calibration-captures/y"))
    assert bare["status"] == "incomplete" and bare["complete"] is False and bare["scene"] is None
    assert bare["scene_kind"] == "person"  # no sim scene: a hardware capture of a subject is of a person
    assert bare["framesets"] == 0 and bare["views"] == 0


def _populate(data_root: Path) -> dict[str, dict]:
    """Three captures written through the store: complete, aborted, and a calibration capture."""
    rng = np.random.default_rng(42)
    store = CaptureStore(data_root, durable=False)
    done = store.begin(12, "lightfield", "sim", {"scene": {"name": "person"}})
    done.add_frame(0, None, Frame(CameraId(0, 0), rng.integers(0, 256, (8, 8, 3), dtype=np.uint8), 1))
    done.add_frame(0, None, Frame(CameraId(0, 1), rng.integers(0, 256, (8, 8, 3), dtype=np.uint8), 2))
    done.finish()
    stopped = store.begin(12, "sweep", "sim", {})
    stopped.fail("aborted", "operator stop")
    calibration = store.begin(None, "calibration", "sim", {})
    calibration.finish()
    rows = {r["capture_id"]: r for r in store.catalog.captures()}
    store.close()
    return rows


def test_rebuild_reindexes_the_manifests_into_a_fresh_catalog(data_root: Path, tmp_path: Path) -> None:
    original = _populate(data_root)
    assert len(original) == 3
    fresh = Catalog(tmp_path / "rebuilt.sqlite")
    assert fresh.captures() == []
    assert fresh.rebuild(data_root) == 3
    rebuilt = {r["capture_id"]: r for r in fresh.captures()}
    assert rebuilt == original
    statuses = sorted((r["kind"], r["status"], r["complete"]) for r in rebuilt.values())
    assert statuses == [("calibration", "complete", 1), ("lightfield", "complete", 1), ("sweep", "aborted", 0)]
    lightfield = next(r for r in rebuilt.values() if r["kind"] == "lightfield")
    assert lightfield["views"] == 2 and lightfield["scene"] == "person"
    assert fresh.rebuild(data_root) == 3 and len(fresh.captures()) == 3  # idempotent
    fresh.close()


def test_rebuild_indexes_background_captures_and_queries_filter_by_kind(data_root: Path, tmp_path: Path) -> None:
    _populate(data_root)
    store = CaptureStore(data_root, durable=False)
    background = store.begin(None, "background", "sim", {})
    background.finish()
    store.begin(None, "background", "sim", {})  # left in progress
    store.close()
    fresh = Catalog(tmp_path / "rebuilt.sqlite")
    assert fresh.rebuild(data_root) == 5
    kinds = sorted((r["kind"], r["complete"]) for r in fresh.captures(kind="background"))
    assert kinds == [("background", 0), ("background", 1)]
    (done,) = fresh.captures(kind="background", complete=True)
    assert done["capture_id"] == background.manifest["capture_id"] and done["path"].startswith("background-captures/")
    assert [r["kind"] for r in fresh.captures(12, kind="sweep", complete=False)] == ["sweep"]
    assert fresh.captures(12, kind="background") == []
    fresh.close()


def test_rebuild_skips_manifests_that_are_not_json(data_root: Path, tmp_path: Path) -> None:
    original = _populate(data_root)
    broken = data_root / "subjects" / "0012" / "captures" / "20300101T000000-000000"
    broken.mkdir(parents=True)
    (broken / "manifest.json").write_text('{"capture_id": "trunc')
    fresh = Catalog(tmp_path / "rebuilt.sqlite")
    assert fresh.rebuild(data_root) == 3
    assert set(r["capture_id"] for r in fresh.captures()) == set(original)
    fresh.close()


def test_rebuild_skips_manifests_that_are_not_text(data_root: Path, tmp_path: Path) -> None:
    original = _populate(data_root)
    broken = data_root / "subjects" / "0012" / "captures" / "20300101T000000-000000"
    broken.mkdir(parents=True)
    (broken / "manifest.json").write_bytes(b"\xff\xfe\x00\x01 corrupted")
    fresh = Catalog(tmp_path / "rebuilt.sqlite")
    try:
        assert fresh.rebuild(data_root) == 3
        assert set(r["capture_id"] for r in fresh.captures()) == set(original)
    finally:
        fresh.close()


def test_the_manifest_on_disk_is_the_truth_for_rebuild(data_root: Path, tmp_path: Path) -> None:
    original = _populate(data_root)
    capture_id = next(i for i, r in original.items() if r["status"] == "aborted")
    manifest_path = data_root / original[capture_id]["path"] / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["error"] = "edited on disk"
    manifest_path.write_text(json.dumps(manifest))
    catalog = Catalog(data_root / "catalog.sqlite")  # the existing catalog: rebuild updates in place
    assert catalog.capture(capture_id)["error"] == "operator stop"
    catalog.rebuild(data_root)
    assert catalog.capture(capture_id)["error"] == "edited on disk"
    catalog.close()
