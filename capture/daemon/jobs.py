"""The daemon's job queue, persisted in the catalog's `jobs` table (`<data>/catalog.sqlite`, WAL mode).

A job is one request (capture, sweep, calibration, background; or processing: solve, model, match, morph,
lumigraph) and its life:

    queued -> running -> succeeded | failed | cancelled | interrupted
    queued -> cancelled

Jobs run in the order they were submitted (by id). `interrupted` means the daemon stopped while the job ran: at
start, `recover()` turns every job still marked `running` (the daemon was killed, or the machine lost power) into
`interrupted`, and marks its capture's manifest `status: interrupted` (still `complete: false`), so the partial
capture stays visibly incomplete. Interrupted jobs are not run again; the queue continues with the next job.

The table keeps the catalog's original columns (id, kind, state, payload, created, updated, capture_id, error) and
gains progress, capture_dir, result, error_type, started and finished (added in place on first open).
"""

from __future__ import annotations

import json
import sqlite3
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from capture.catalog import Catalog, capture_row
from capture.daemon.specs import PROCESSING_KINDS
from capture.store import LocalSink, now_iso, read_manifest
from rig.errors import JobNotFound, StorageError

STATES = ("queued", "running", "succeeded", "failed", "interrupted", "cancelled")
FINAL_STATES = ("succeeded", "failed", "interrupted", "cancelled")
_ADDED_COLUMNS = {
    "progress": "TEXT",
    "capture_dir": "TEXT",
    "result": "TEXT",
    "error_type": "TEXT",
    "started": "TEXT",
    "finished": "TEXT",
}


@dataclass
class Job:
    """One row of the jobs table. `progress`: frames_done, frames_total, fraction (0..1), message."""

    id: int
    kind: str
    state: str
    request: dict[str, Any]
    created: str
    updated: str
    started: str | None = None
    finished: str | None = None
    capture_id: str | None = None
    capture_dir: str | None = None
    error: str | None = None
    error_type: str | None = None
    progress: dict[str, Any] = field(default_factory=dict)
    result: dict[str, Any] | None = None

    def to_json(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "kind": self.kind,
            "state": self.state,
            "request": self.request,
            "progress": self.progress,
            "capture_id": self.capture_id,
            "capture_dir": self.capture_dir,
            "error": self.error,
            "error_type": self.error_type,
            "result": self.result,
            "created": self.created,
            "updated": self.updated,
            "started": self.started,
            "finished": self.finished,
        }


def _job(row: sqlite3.Row) -> Job:
    return Job(
        id=row["id"],
        kind=row["kind"],
        state=row["state"],
        request=json.loads(row["payload"]),
        created=row["created"],
        updated=row["updated"],
        started=row["started"],
        finished=row["finished"],
        capture_id=row["capture_id"],
        capture_dir=row["capture_dir"],
        error=row["error"],
        error_type=row["error_type"],
        progress=json.loads(row["progress"]) if row["progress"] else {},
        result=json.loads(row["result"]) if row["result"] else None,
    )


class JobQueue:
    """The jobs of one data root. Thread-safe; a connection of its own to the catalog file (WAL: the API's readers
    never wait for the runner's writes to the captures table)."""

    def __init__(self, catalog: Catalog):
        self.catalog = catalog  # the store's catalog: creates the schema, and records captures on recovery
        self._lock = threading.RLock()
        self._db = sqlite3.connect(catalog.path, timeout=30.0, isolation_level=None, check_same_thread=False)
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA journal_mode=WAL")
        with self._write() as db:
            present = {row["name"] for row in db.execute("PRAGMA table_info(jobs)")}
            for column, kind in _ADDED_COLUMNS.items():
                if column not in present:
                    db.execute(f"ALTER TABLE jobs ADD COLUMN {column} {kind}")
            db.execute("CREATE INDEX IF NOT EXISTS jobs_by_state ON jobs(state, id)")

    def close(self) -> None:
        with self._lock:
            self._db.close()

    class _Transaction:
        def __init__(self, queue: JobQueue):
            self.queue = queue

        def __enter__(self) -> sqlite3.Connection:
            self.queue._lock.acquire()
            try:
                self.queue._db.execute("BEGIN IMMEDIATE")
            except BaseException:
                self.queue._lock.release()
                raise
            return self.queue._db

        def __exit__(self, kind: type | None, *exc: object) -> None:
            try:
                self.queue._db.execute("COMMIT" if kind is None else "ROLLBACK")
            finally:
                self.queue._lock.release()

    def _write(self) -> JobQueue._Transaction:
        return JobQueue._Transaction(self)

    # --- reading ----------------------------------------------------------------------------------------------------
    def get(self, job_id: int) -> Job:
        with self._lock:
            row = self._db.execute("SELECT * FROM jobs WHERE id = ?", (int(job_id),)).fetchone()
        if row is None:
            raise JobNotFound(f"no job {job_id} (see GET /api/jobs)")
        return _job(row)

    def list(self, state: str | None = None, limit: int = 200, newest_first: bool = False) -> list[Job]:
        """Jobs in queue order (oldest first), or newest first; optionally of one state."""
        query = "SELECT * FROM jobs"
        parameters: list[Any] = []
        if state is not None:
            query += " WHERE state = ?"
            parameters.append(state)
        query += f" ORDER BY id {'DESC' if newest_first else 'ASC'} LIMIT ?"
        parameters.append(int(limit))
        with self._lock:
            return [_job(row) for row in self._db.execute(query, parameters)]

    def counts(self) -> dict[str, int]:
        with self._lock:
            rows = self._db.execute("SELECT state, COUNT(*) AS n FROM jobs GROUP BY state").fetchall()
        return {state: 0 for state in STATES} | {row["state"]: row["n"] for row in rows}

    def next_queued(self, kinds: tuple[str, ...] | None = None) -> Job | None:
        """The oldest queued job (of one of `kinds`, when given)."""
        query, parameters = "SELECT * FROM jobs WHERE state = 'queued'", []
        if kinds is not None:
            query += f" AND kind IN ({', '.join('?' * len(kinds))})"
            parameters = list(kinds)
        with self._lock:
            row = self._db.execute(query + " ORDER BY id LIMIT 1", parameters).fetchone()
        return None if row is None else _job(row)

    def next_ready(self, kinds: tuple[str, ...], after: tuple[str, ...]) -> Job | None:
        """The oldest queued job of `kinds` that no queued or running job of `after` precedes (a processing job
        waits for the captures queued before it, whose files it may need; captures queued after it do not wait)."""
        kind_marks, after_marks = ", ".join("?" * len(kinds)), ", ".join("?" * len(after))
        query = (
            f"SELECT * FROM jobs AS j WHERE j.state = 'queued' AND j.kind IN ({kind_marks}) AND NOT EXISTS "
            f"(SELECT 1 FROM jobs AS c WHERE c.id < j.id AND c.state IN ('queued', 'running') "
            f"AND c.kind IN ({after_marks})) ORDER BY j.id LIMIT 1"
        )
        with self._lock:
            row = self._db.execute(query, [*kinds, *after]).fetchone()
        return None if row is None else _job(row)

    # --- writing ----------------------------------------------------------------------------------------------------
    def submit(self, kind: str, request: dict[str, Any]) -> Job:
        now = now_iso()
        with self._write() as db:
            cursor = db.execute(
                "INSERT INTO jobs (kind, state, payload, created, updated, progress) VALUES (?, 'queued', ?, ?, ?, ?)",
                (kind, json.dumps(request), now, now, json.dumps({})),
            )
            job_id = cursor.lastrowid
        return self.get(int(job_id))

    def claim(self, job_id: int) -> Job | None:
        """queued -> running; None when the job is no longer queued (cancelled meanwhile)."""
        now = now_iso()
        with self._write() as db:
            changed = db.execute(
                "UPDATE jobs SET state = 'running', started = ?, updated = ? WHERE id = ? AND state = 'queued'",
                (now, now, int(job_id)),
            ).rowcount
        return self.get(job_id) if changed else None

    def update(self, job_id: int, **values: Any) -> None:
        """Set columns of a job: progress / result (dicts), capture_id, capture_dir, error, error_type."""
        allowed = {"progress", "result", "capture_id", "capture_dir", "error", "error_type"}
        unknown = set(values) - allowed
        if unknown:
            raise ValueError(f"not job columns: {sorted(unknown)}")
        encoded = {k: json.dumps(v) if k in ("progress", "result") else v for k, v in values.items()}
        assignments = ", ".join(f"{column} = ?" for column in encoded)
        with self._write() as db:
            db.execute(
                f"UPDATE jobs SET {assignments}, updated = ? WHERE id = ?",
                (*encoded.values(), now_iso(), int(job_id)),
            )

    def finish(
        self, job_id: int, state: str, error: str | None = None, error_type: str | None = None, **values: Any
    ) -> None:
        """End a job in a final state (and set the other columns given, as `update`)."""
        if state not in FINAL_STATES:
            raise ValueError(f"{state!r} is not a final job state ({', '.join(FINAL_STATES)})")
        if values:
            self.update(job_id, **values)
        now = now_iso()
        with self._write() as db:
            db.execute(
                "UPDATE jobs SET state = ?, error = ?, error_type = ?, finished = ?, updated = ? WHERE id = ?",
                (state, error, error_type, now, now, int(job_id)),
            )

    def cancel_queued(self, job_id: int) -> bool:
        """queued -> cancelled; False when the job is not queued (JobNotFound when there is no such job)."""
        self.get(job_id)
        now = now_iso()
        with self._write() as db:
            changed = db.execute(
                "UPDATE jobs SET state = 'cancelled', error = 'cancelled by the operator before it ran', "
                "finished = ?, updated = ? WHERE id = ? AND state = 'queued'",
                (now, now, int(job_id)),
            ).rowcount
        return bool(changed)

    # --- restart ----------------------------------------------------------------------------------------------------
    def recover(self, data_root: Path) -> list[Job]:
        """Every job still `running` (the daemon died under it) becomes `interrupted`; its capture's manifest is
        marked interrupted (complete stays false). Returns the jobs recovered."""
        recovered = []
        for job in self.list(state="running", limit=1_000_000):
            message = (
                "the daemon stopped (killed or crashed) while this job ran; the partial capture is kept and marked "
                "incomplete. Submit the job again to capture it."
            )
            if job.kind in PROCESSING_KINDS:
                message = (
                    "the daemon stopped (killed or crashed) while this job ran; its output is incomplete (never "
                    "recorded in the catalog). Submit the job again to run it."
                )
            if job.capture_dir:
                message = message.replace("the partial capture", f"the partial capture {job.capture_dir}")
                _mark_interrupted(Path(job.capture_dir), data_root, self.catalog, message)
            self.finish(job.id, "interrupted", message, "Interrupted")
            recovered.append(self.get(job.id))
        return recovered


def _mark_interrupted(directory: Path, data_root: Path, catalog: Catalog, message: str) -> None:
    """Rewrite an unfinished capture's manifest as interrupted (best effort: the manifest on disk already says
    complete: false, and that is what matters)."""
    try:
        manifest = read_manifest(directory)
    except StorageError:
        return
    if manifest.get("complete") is True:
        return  # it finished after all (killed between the manifest and the job update): leave it complete
    manifest.update({"status": "interrupted", "complete": False, "error": message, "finished": now_iso()})
    try:
        LocalSink().write(directory / "manifest.json", (json.dumps(manifest, indent=1) + "\n").encode(), True)
        catalog.record_capture(capture_row(manifest, directory.relative_to(data_root)))
    except (OSError, ValueError):
        pass  # a full disk or a capture outside the data root: the incomplete manifest stays as it was
