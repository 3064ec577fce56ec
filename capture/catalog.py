"""The SQLite catalog (`<data>/catalog.sqlite`): an index of subjects, captures, calibrations, models and jobs.

The files on disk are the truth (each capture's manifest.json); the catalog is an index that can be rebuilt from
them (`rebuild_catalog`, `Catalog.rebuild`). WAL mode, so readers (the daemon's status page) never block the writer.
A damaged catalog file is found when it is opened (SQLite's quick_check) or used, and reported as `CatalogCorrupt`,
which says to run `rig catalog rebuild`.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import sqlite3
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from rig.errors import CatalogCorrupt, StorageError

SCHEMA_VERSION = 2  # 2: captures.scene_kind (person / object / board / empty), filled in place for older catalogs
SQLITE_INTEGER_MAX = 2**63 - 1
SCENE_KINDS = ("person", "object", "board", "empty")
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
    scene_kind TEXT,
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
    "scene_kind",
    "created",
    "finished",
    "status",
    "complete",
    "framesets",
    "views",
    "error",
)


# Older catalogs get the scene kind from the scene name alone (rebuild_catalog refines it from the manifests).
_FILL_SCENE_KIND = """
UPDATE captures SET scene_kind = CASE
    WHEN kind = 'background' OR scene = 'empty' THEN 'empty'
    WHEN kind = 'calibration' OR scene = 'board' THEN 'board'
    WHEN scene IS NULL OR scene = 'person' OR scene LIKE 'person-%' THEN 'person'
    ELSE 'object' END
WHERE scene_kind IS NULL
"""


def _corrupt(path: Path, detail: object) -> CatalogCorrupt:
    return CatalogCorrupt(
        f"the catalog {path} is damaged ({detail}); the captures on disk are not affected. Run `rig catalog "
        "rebuild` (it moves the damaged file aside and re-indexes every capture directory), then try again."
    )


def _is_corruption(exc: sqlite3.DatabaseError) -> bool:
    """A damaged file (SQLITE_CORRUPT, SQLITE_NOTADB), not a busy database, a constraint or a bad parameter."""
    code = getattr(exc, "sqlite_errorcode", None)
    if isinstance(code, int) and code & 0xFF in (11, 26):  # SQLITE_CORRUPT, SQLITE_NOTADB (extended codes too)
        return True
    text = str(exc).lower()
    return "malformed" in text or "not a database" in text


class Catalog:
    """A connection to the catalog, usable from any thread (calls are serialised). Every write is one transaction.

    CatalogCorrupt when the file is damaged, at open (quick_check) or at any later call."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._lock = threading.RLock()
        self._connection = sqlite3.connect(self.path, timeout=30.0, isolation_level=None, check_same_thread=False)
        try:
            with self._guard():
                self._connection.row_factory = sqlite3.Row
                self._connection.execute("PRAGMA journal_mode=WAL")
                self._connection.execute("PRAGMA foreign_keys=ON")
                problems = [row[0] for row in self._connection.execute("PRAGMA quick_check(5)")]
                if problems != ["ok"]:
                    raise _corrupt(self.path, "; ".join(str(p) for p in problems))
                with self.transaction() as db:
                    for statement in _SCHEMA.split(";"):
                        if statement.strip():
                            db.execute(statement)
                    present = {row["name"] for row in db.execute("PRAGMA table_info(captures)")}
                    if "scene_kind" not in present:  # a schema-1 catalog: migrate in place
                        db.execute("ALTER TABLE captures ADD COLUMN scene_kind TEXT")
                    db.execute(_FILL_SCENE_KIND)
                    db.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
        except BaseException:
            self._connection.close()
            raise

    @contextmanager
    def _guard(self) -> Iterator[None]:
        """SQLite's report of a damaged file as CatalogCorrupt (other SQLite errors pass unchanged)."""
        try:
            yield
        except sqlite3.DatabaseError as exc:
            if _is_corruption(exc):
                raise _corrupt(self.path, exc) from None
            raise

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """BEGIN IMMEDIATE ... COMMIT (ROLLBACK on error)."""
        with self._lock, self._guard():
            self._connection.execute("BEGIN IMMEDIATE")
            try:
                yield self._connection
            except BaseException:
                if self._connection.in_transaction:
                    self._connection.execute("ROLLBACK")
                raise
            self._connection.execute("COMMIT")

    def _query(self, query: str, parameters: tuple | list = ()) -> list[dict[str, Any]]:
        with self._lock, self._guard():
            return [dict(row) for row in self._connection.execute(query, parameters)]

    def close(self) -> None:
        with self._lock:
            self._connection.close()

    def record_capture(self, row: dict[str, Any]) -> None:
        """Insert or update one capture (and its subject) in one transaction."""
        values = {column: row.get(column) for column in CAPTURE_COLUMNS}
        subject = values["subject"]
        if subject is not None and (
            isinstance(subject, bool) or not isinstance(subject, int) or not 0 <= subject <= SQLITE_INTEGER_MAX
        ):
            raise StorageError(
                f"capture {values['capture_id']}: subject {subject!r} is not a subject number the catalog can hold "
                "(a whole number from 1 to 9999)"
            )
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
        scene: str | None = None,
    ) -> list[dict[str, Any]]:
        """Captures, newest first (optionally of one subject, of one kind, complete or not, of one scene).

        `scene`: "person" (a person: the sim's person-NNNN scenes and every capture with no sim scene, i.e. the
        hardware's), "object" (any other scene on the table: sphere, torus, chair, a mesh file), "board" or "empty"
        select by the scene kind (the `scene_kind` column); any other value is one scene name exactly ("torus")."""
        if subject is not None and not -SQLITE_INTEGER_MAX <= subject <= SQLITE_INTEGER_MAX:
            return []  # no such subject can be in the catalog
        query = "SELECT * FROM captures"
        conditions, parameters = [], []
        scene_column = "scene_kind" if scene in SCENE_KINDS else "scene"
        for column, value in (("subject", subject), ("kind", kind), (scene_column, scene)):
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
        return self._query(query, parameters)

    def record_calibration(self, calib_id: str, path: str, created: str, rms_px: float, info: dict[str, Any]) -> None:
        """Insert one calibration (its directory, creation time, reprojection RMS and a JSON summary)."""
        with self.transaction() as db:
            db.execute(
                "INSERT INTO calibrations (calib_id, path, created, rms_px, info) VALUES (?, ?, ?, ?, ?)",
                (calib_id, path, created, rms_px, json.dumps(info, default=str)),
            )

    def calibrations(self, limit: int | None = None) -> list[dict[str, Any]]:
        """Calibrations, newest first (calib_id, path, created, rms_px and `info` decoded): `rig calibrate list`."""
        query, parameters = "SELECT * FROM calibrations ORDER BY created DESC, calib_id DESC", []
        if limit is not None:
            query += " LIMIT ?"
            parameters.append(int(limit))
        rows = self._query(query, parameters)
        for row in rows:
            row["info"] = json.loads(row["info"]) if row["info"] else {}
        return rows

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
        rows = self._query("SELECT * FROM models ORDER BY created DESC, model_id")
        for row in rows:
            row["info"] = json.loads(row["info"]) if row["info"] else {}
        return rows

    def capture(self, capture_id: str) -> dict[str, Any] | None:
        rows = self._query("SELECT * FROM captures WHERE capture_id = ?", (capture_id,))
        return rows[0] if rows else None

    def rebuild(self, data_root: str | Path) -> int:
        """Re-index every capture directory under `data_root`; returns how many were indexed (see `reindex`)."""
        return len(self.reindex(data_root)["indexed"])

    def reindex(self, data_root: str | Path) -> dict[str, Any]:
        """Re-index every capture directory under `data_root` from its manifest, whatever the directories hold.

        Returns {"indexed": [capture ids], "skipped": [{"path", "reason"}], "removed": [{"capture_id", "path",
        "reason"}]}: a directory whose manifest is missing, not JSON, not an object, lacks its keys or holds values
        the catalog cannot (a subject out of range) is skipped with the reason; rows of captures not indexed this
        time (their directory is gone or was skipped) are removed from the index."""
        root = Path(data_root).absolute()
        indexed: list[str] = []
        skipped: list[dict[str, str]] = []
        for directory in capture_directories(root):
            relative = directory.relative_to(root)
            try:
                row = capture_row(_load_manifest(directory), relative)
                self.record_capture(row)
            except CatalogCorrupt:
                raise
            except sqlite3.Error as exc:  # a value of a type or range the catalog cannot hold
                skipped.append({"path": str(relative), "reason": f"the catalog cannot hold its values ({exc})"})
                continue
            except (StorageError, OSError, ValueError, KeyError, TypeError, AttributeError, OverflowError) as exc:
                skipped.append({"path": str(relative), "reason": str(exc) or type(exc).__name__})
                continue
            indexed.append(row["capture_id"])
        known = set(indexed)
        removed = []
        for row in self._query("SELECT capture_id, path FROM captures ORDER BY capture_id"):
            if row["capture_id"] in known:
                continue
            gone = not (root / row["path"]).is_dir()
            reason = "its directory is gone" if gone else "its directory was skipped (see skipped)"
            removed.append({"capture_id": row["capture_id"], "path": row["path"], "reason": reason})
        with self.transaction() as db:
            db.executemany("DELETE FROM captures WHERE capture_id = ?", [(r["capture_id"],) for r in removed])
        return {"indexed": indexed, "skipped": skipped, "removed": removed}


def capture_directories(data_root: Path) -> list[Path]:
    """Every directory where a capture may live: subjects/*/captures/*, calibration-captures/*,
    background-captures/* (sorted; whatever they hold)."""
    patterns = ("subjects/*/captures/*", "calibration-captures/*", "background-captures/*")
    return [path for pattern in patterns for path in sorted(data_root.glob(pattern)) if path.is_dir()]


def _load_manifest(directory: Path) -> dict[str, Any]:
    """A capture directory's manifest, checked enough to index; ValueError (the reason) when it cannot be."""
    path = directory / "manifest.json"
    if not path.is_file():
        raise ValueError("no manifest.json")
    try:
        manifest = json.loads(path.read_bytes())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"manifest.json is not valid JSON ({exc})") from None
    if not isinstance(manifest, dict):
        raise ValueError(f"manifest.json holds a JSON {type(manifest).__name__}, not an object")
    for key in ("capture_id", "created"):
        if not isinstance(manifest.get(key), str):
            raise ValueError(f"manifest.json has no {key} string")
    if manifest["capture_id"] != directory.name:
        raise ValueError(f"manifest.json names capture {manifest['capture_id']!r}, not its directory's name")
    subject = manifest.get("subject")
    if subject is not None and (isinstance(subject, bool) or not isinstance(subject, int) or not 1 <= subject <= 9999):
        raise ValueError(f"manifest.json has subject {subject!r}; subjects are whole numbers from 1 to 9999")
    return manifest


def scene_kind(manifest: dict[str, Any]) -> str:
    """What a capture shows: "person", "object", "board" (calibration) or "empty" (background plates).

    A manifest's own `scene_kind` wins; else the sim's scene (`sim.scene`, else `scene.name`): person and
    person-NNNN are persons, empty and board themselves, any other scene an object; a capture with no sim scene (the
    hardware's) of a subject is a person."""
    explicit = manifest.get("scene_kind")
    if explicit in SCENE_KINDS:
        return explicit
    if manifest.get("kind") == "background":
        return "empty"
    if manifest.get("kind") == "calibration":
        return "board"
    sim, scene = manifest.get("sim"), manifest.get("scene")
    name = sim.get("scene") if isinstance(sim, dict) else None
    if not isinstance(name, str):
        name = scene.get("name") if isinstance(scene, dict) else None
    if not isinstance(name, str) or name == "person" or name.startswith("person-"):
        return "person"
    return name if name in ("empty", "board") else "object"


def capture_row(manifest: dict[str, Any], relative_path: Path) -> dict[str, Any]:
    """The catalog row of a capture manifest (framesets and views counted from whatever the lists hold)."""
    framesets = manifest.get("framesets")
    framesets = [f for f in framesets if isinstance(f, dict)] if isinstance(framesets, list) else []
    scene = manifest.get("scene")
    return {
        "capture_id": manifest["capture_id"],
        "subject": manifest.get("subject"),
        "kind": manifest.get("kind", "lightfield"),
        "path": str(relative_path),
        "backend": manifest.get("backend", "?"),
        "scene": scene.get("name") if isinstance(scene, dict) else None,
        "scene_kind": scene_kind(manifest),
        "created": manifest["created"],
        "finished": manifest.get("finished"),
        "status": manifest.get("status", "complete" if manifest.get("complete") else "incomplete"),
        "complete": manifest.get("complete", False) is True,
        "framesets": len(framesets),
        "views": sum(len(f["views"]) for f in framesets if isinstance(f.get("views"), dict)),
        "error": manifest.get("error"),
    }


def rebuild_catalog(data_root: str | Path) -> dict[str, Any]:
    """Rebuild `<data_root>/catalog.sqlite` from the capture directories; a report of what was done.

    A damaged catalog file (with its -wal and -shm) is moved aside as `catalog.sqlite.damaged-<UTC time>` and a new
    one made; its jobs, models and calibrations rows are copied over where they can still be read. Report:
    {"catalog", "damaged": null or what SQLite said, "moved_aside": null or the path, "salvaged": {table: rows or
    "lost: why"}, "indexed", "skipped", "removed" (as Catalog.reindex)}. Run it with no capture or daemon using the
    data root."""
    root = Path(data_root).absolute()
    path = root / "catalog.sqlite"
    report: dict[str, Any] = {"catalog": str(path), "damaged": None, "moved_aside": None, "salvaged": {}}
    for attempt in range(2):
        catalog: Catalog | None = None
        try:
            catalog = Catalog(path)
            result = catalog.reindex(root)
        except CatalogCorrupt as exc:
            if attempt:
                raise
            report["damaged"] = str(exc).split(" is damaged (", 1)[-1].split("); ", 1)[0]
            aside = _move_aside(path)
            report["moved_aside"] = str(aside)
            fresh = Catalog(path)
            try:
                report["salvaged"] = _salvage(aside, fresh)
            finally:
                fresh.close()
            continue
        finally:
            if catalog is not None:
                catalog.close()
        return {**report, **result}
    raise AssertionError("unreachable")


def _move_aside(path: Path) -> Path:
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%S")
    aside = path.with_name(f"{path.name}.damaged-{stamp}")
    for suffix in ("", "-wal", "-shm"):
        source = Path(f"{path}{suffix}")
        if source.exists():
            os.replace(source, Path(f"{aside}{suffix}"))
    return aside


def _salvage(damaged: Path, catalog: Catalog) -> dict[str, Any]:
    """Copy the jobs, models and calibrations rows that can still be read from a damaged catalog file."""
    salvaged: dict[str, Any] = {}
    try:
        old = sqlite3.connect(f"{damaged.as_uri()}?mode=ro", uri=True)
    except sqlite3.Error as exc:
        return dict.fromkeys(("jobs", "models", "calibrations"), f"lost: {exc}")
    try:
        for table in ("jobs", "models", "calibrations"):
            try:
                cursor = old.execute(f"SELECT * FROM {table}")
                columns = [d[0] for d in cursor.description]
                rows = cursor.fetchall()
                types = {r[1]: r[2] for r in old.execute(f"PRAGMA table_info({table})")}
                with catalog.transaction() as db:
                    present = {r["name"] for r in db.execute(f"PRAGMA table_info({table})")}
                    for column in columns:
                        if column not in present:  # e.g. the columns the job queue adds
                            db.execute(f'ALTER TABLE {table} ADD COLUMN "{column}" {types.get(column) or ""}')
                    names = ", ".join(f'"{c}"' for c in columns)
                    marks = ", ".join("?" for _ in columns)
                    db.executemany(f"INSERT OR IGNORE INTO {table} ({names}) VALUES ({marks})", rows)
                salvaged[table] = len(rows)
            except sqlite3.Error as exc:
                salvaged[table] = f"lost: {exc}"
    finally:
        old.close()
    return salvaged
