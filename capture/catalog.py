"""The SQLite catalog (`<data>/catalog.sqlite`): an index of subjects, captures, calibrations, models and jobs.

The files on disk are the truth (each capture's manifest.json); the catalog is an index that can be rebuilt from
them (`Catalog.rebuild`). WAL mode, so readers (the daemon's status page) never block the writer.
"""

from __future__ import annotations

import json
import sqlite3
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

SCHEMA_VERSION = 1
_SCHEMA = """
CREATE TABLE IF NOT EXISTS subjects (
    id INTEGER PRIMARY KEY,
    created TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS captures (
    capture_id TEXT PRIMARY KEY,
    subject INTEGER REFERENCES subjects(id),
    kind TEXT NOT NULL,
    path TEXT NOT NULL,
    backend TEXT NOT NULL,
    scene TEXT,
    created TEXT NOT NULL,
    finished TEXT,
    status TEXT NOT NULL,
    complete INTEGER NOT NULL DEFAULT 0,
    framesets INTEGER NOT NULL DEFAULT 0,
    views INTEGER NOT NULL DEFAULT 0,
    error TEXT
);
CREATE INDEX IF NOT EXISTS captures_by_subject ON captures(subject, created);
CREATE TABLE IF NOT EXISTS calibrations (
    calib_id TEXT PRIMARY KEY,
    path TEXT NOT NULL,
    created TEXT NOT NULL,
    rms_px REAL,
    info TEXT
);
CREATE TABLE IF NOT EXISTS models (
    model_id TEXT PRIMARY KEY,
    path TEXT NOT NULL,
    created TEXT NOT NULL,
    info TEXT
);
CREATE TABLE IF NOT EXISTS jobs (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    kind TEXT NOT NULL,
    state TEXT NOT NULL,
    payload TEXT NOT NULL,
    created TEXT NOT NULL,
    updated TEXT NOT NULL,
    capture_id TEXT,
    error TEXT
);
"""

CAPTURE_COLUMNS = (
    "capture_id",
    "subject",
    "kind",
    "path",
    "backend",
    "scene",
    "created",
    "finished",
    "status",
    "complete",
    "framesets",
    "views",
    "error",
)


class Catalog:
    """A connection to the catalog, usable from any thread (calls are serialised). Every write is one transaction."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._lock = threading.RLock()
        self._connection = sqlite3.connect(self.path, timeout=30.0, isolation_level=None, check_same_thread=False)
        self._connection.row_factory = sqlite3.Row
        self._connection.execute("PRAGMA journal_mode=WAL")
        self._connection.execute("PRAGMA foreign_keys=ON")
        with self.transaction() as db:
            for statement in _SCHEMA.split(";"):
                if statement.strip():
                    db.execute(statement)
            db.execute(f"PRAGMA user_version={SCHEMA_VERSION}")

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """BEGIN IMMEDIATE ... COMMIT (ROLLBACK on error)."""
        with self._lock:
            self._connection.execute("BEGIN IMMEDIATE")
            try:
                yield self._connection
            except BaseException:
                self._connection.execute("ROLLBACK")
                raise
            self._connection.execute("COMMIT")

    def close(self) -> None:
        with self._lock:
            self._connection.close()

    def record_capture(self, row: dict[str, Any]) -> None:
        """Insert or update one capture (and its subject) in one transaction."""
        values = {column: row.get(column) for column in CAPTURE_COLUMNS}
        values["complete"] = int(bool(values["complete"]))
        values["framesets"] = values["framesets"] or 0
        values["views"] = values["views"] or 0
        with self.transaction() as db:
            if values["subject"] is not None:
                db.execute(
                    "INSERT OR IGNORE INTO subjects (id, created) VALUES (?, ?)", (values["subject"], values["created"])
                )
            columns = ", ".join(CAPTURE_COLUMNS)
            marks = ", ".join("?" for _ in CAPTURE_COLUMNS)
            updates = ", ".join(f"{c}=excluded.{c}" for c in CAPTURE_COLUMNS if c != "capture_id")
            db.execute(
                f"INSERT INTO captures ({columns}) VALUES ({marks}) ON CONFLICT(capture_id) DO UPDATE SET {updates}",
                tuple(values[c] for c in CAPTURE_COLUMNS),
            )

    def captures(
        self,
        subject: int | None = None,
        limit: int | None = None,
        *,
        kind: str | None = None,
        complete: bool | None = None,
    ) -> list[dict[str, Any]]:
        """Captures, newest first (optionally of one subject, of one kind, complete or not)."""
        query = "SELECT * FROM captures"
        conditions, parameters = [], []
        for column, value in (("subject", subject), ("kind", kind)):
            if value is not None:
                conditions.append(f"{column} = ?")
                parameters.append(value)
        if complete is not None:
            conditions.append("complete = ?")
            parameters.append(int(complete))
        if conditions:
            query += " WHERE " + " AND ".join(conditions)
        query += " ORDER BY created DESC, capture_id DESC"
        if limit is not None:
            query += " LIMIT ?"
            parameters.append(int(limit))
        with self._lock:
            return [dict(row) for row in self._connection.execute(query, parameters)]

    def record_model(self, model_id: str, path: str, created: str, info: dict[str, Any]) -> None:
        """Insert or update one model (its model.json summary as `info`)."""
        with self.transaction() as db:
            db.execute(
                "INSERT INTO models (model_id, path, created, info) VALUES (?, ?, ?, ?) "
                "ON CONFLICT(model_id) DO UPDATE SET path=excluded.path, created=excluded.created, info=excluded.info",
                (model_id, path, created, json.dumps(info, default=str)),
            )

    def models(self) -> list[dict[str, Any]]:
        """Models, newest first, with `info` decoded."""
        with self._lock:
            rows = [dict(r) for r in self._connection.execute("SELECT * FROM models ORDER BY created DESC, model_id")]
        for row in rows:
            row["info"] = json.loads(row["info"]) if row["info"] else {}
        return rows

    def capture(self, capture_id: str) -> dict[str, Any] | None:
        with self._lock:
            row = self._connection.execute("SELECT * FROM captures WHERE capture_id = ?", (capture_id,)).fetchone()
        return dict(row) if row else None

    def rebuild(self, data_root: Path) -> int:
        """Re-index every capture manifest under `data_root`; returns how many were found."""
        count = 0
        for manifest_path in [
            *sorted(data_root.glob("*/*/captures/*/manifest.json")),
            *sorted(data_root.glob("calibration-captures/*/manifest.json")),
            *sorted(data_root.glob("background-captures/*/manifest.json")),
        ]:
            try:
                manifest = json.loads(manifest_path.read_bytes())
                row = capture_row(manifest, manifest_path.parent.relative_to(data_root))
            except (OSError, ValueError, KeyError, TypeError, AttributeError):
                continue  # not a readable capture manifest: leave it out of the index
            self.record_capture(row)
            count += 1
        return count


def capture_row(manifest: dict[str, Any], relative_path: Path) -> dict[str, Any]:
    """The catalog row of a capture manifest."""
    framesets = manifest.get("framesets", [])
    return {
        "capture_id": manifest["capture_id"],
        "subject": manifest.get("subject"),
        "kind": manifest.get("kind", "lightfield"),
        "path": str(relative_path),
        "backend": manifest.get("backend", "?"),
        "scene": (manifest.get("scene") or {}).get("name"),
        "created": manifest["created"],
        "finished": manifest.get("finished"),
        "status": manifest.get("status", "complete" if manifest.get("complete") else "incomplete"),
        "complete": manifest.get("complete", False),
        "framesets": len(framesets),
        "views": sum(len(f.get("views", {})) for f in framesets),
        "error": manifest.get("error"),
    }
