"""The scan registry: one SQLite file (the embedded default) that lists every scan.

The scan folders are the truth; the registry is an index over them that the daemon,
the worker and `station status` share. The same file holds the job queue
(station/queue.py). WAL mode lets the daemon write while the worker reads; each thread
gets its own connection. The schema is versioned with PRAGMA user_version and migrated
forward on open.
"""

from __future__ import annotations

import os
import sqlite3
import threading
import time
from pathlib import Path

DB_NAME = "station.sqlite3"
SCHEMA_VERSION = 2

_MIGRATIONS = {
    1: """
    CREATE TABLE IF NOT EXISTS scans (
        scan_id     TEXT PRIMARY KEY,
        path        TEXT NOT NULL,
        plant_id    TEXT NOT NULL,
        status      TEXT NOT NULL,
        profile     TEXT,
        station     TEXT,
        views       INTEGER,
        cameras     TEXT,
        started_at  REAL,
        ended_at    REAL,
        registered_at REAL NOT NULL,
        updated_at  REAL NOT NULL
    );
    CREATE INDEX IF NOT EXISTS scans_plant ON scans(plant_id);
    CREATE TABLE IF NOT EXISTS jobs (
        id          INTEGER PRIMARY KEY AUTOINCREMENT,
        scan_path   TEXT NOT NULL UNIQUE,
        scan_id     TEXT,
        stages      TEXT,
        status      TEXT NOT NULL CHECK (status IN ('queued', 'running', 'done', 'failed')),
        attempts    INTEGER NOT NULL DEFAULT 0,
        max_attempts INTEGER NOT NULL DEFAULT 3,
        worker_id   TEXT,
        lease_until REAL,
        not_before  REAL NOT NULL DEFAULT 0,
        finished_stages TEXT NOT NULL DEFAULT '[]',
        timings     TEXT NOT NULL DEFAULT '{}',
        errors      TEXT NOT NULL DEFAULT '[]',
        created_at  REAL NOT NULL,
        updated_at  REAL NOT NULL,
        started_at  REAL,
        finished_at REAL
    );
    CREATE INDEX IF NOT EXISTS jobs_ready ON jobs(status, not_before, id);
    """,
    # 2: the traits stage's summary of each scan (grade and traits, JSON) for the panel and status
    2: """
    ALTER TABLE scans ADD COLUMN result TEXT;
    ALTER TABLE scans ADD COLUMN result_at REAL;
    """,
}


class RegistryError(RuntimeError):
    """The database file cannot be opened or has a schema from a newer version."""


def default_data_dir() -> Path:
    """systemd's StateDirectory (/var/lib/station) when run as a service, else ./station-data."""
    state = os.environ.get("STATE_DIRECTORY")
    return Path(state.split(":")[0]) if state else Path("station-data")


def db_path(path: str | os.PathLike) -> Path:
    """The database file: `path` itself when it is a file or ends in .sqlite3/.sqlite/.db,
    else <path>/station.sqlite3 (`path` is the data directory, which may not exist yet)."""
    p = Path(path)
    if p.is_file() or p.suffix in (".sqlite3", ".sqlite", ".db"):
        return p
    return p / DB_NAME


def connect(path: str | os.PathLike) -> sqlite3.Connection:
    """A connection in autocommit mode (transactions are explicit), WAL, schema migrated."""
    p = db_path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        conn = sqlite3.connect(p, timeout=30.0, isolation_level=None)
        conn.row_factory = sqlite3.Row
        conn.execute("PRAGMA busy_timeout = 30000")
        conn.execute("PRAGMA journal_mode = WAL")
        conn.execute("PRAGMA synchronous = FULL")
        conn.execute("PRAGMA foreign_keys = ON")
        _migrate(conn, p)
    except sqlite3.DatabaseError as e:
        raise RegistryError(f"{p}: cannot open the station database: {e}") from None
    return conn


def _migrate(conn: sqlite3.Connection, p: Path) -> None:
    version = conn.execute("PRAGMA user_version").fetchone()[0]
    if version > SCHEMA_VERSION:
        raise RegistryError(f"{p}: schema version {version} is newer than this station software "
                            f"understands ({SCHEMA_VERSION}); upgrade the software")
    if version == SCHEMA_VERSION:
        return
    conn.execute("BEGIN IMMEDIATE")
    try:
        version = conn.execute("PRAGMA user_version").fetchone()[0]  # another process may have won
        for v in range(version + 1, SCHEMA_VERSION + 1):
            for stmt in _MIGRATIONS[v].split(";"):
                if stmt.strip():
                    conn.execute(stmt)
            conn.execute(f"PRAGMA user_version = {v}")
        conn.execute("COMMIT")
    except BaseException:
        conn.execute("ROLLBACK")
        raise


class Database:
    """One connection per thread to the same file (sqlite3 connections are not shared)."""

    def __init__(self, path: str | os.PathLike):
        self.path = db_path(path)
        self._local = threading.local()
        self.conn  # open now, so a bad file is reported at construction

    @property
    def conn(self) -> sqlite3.Connection:
        c = getattr(self._local, "conn", None)
        if c is None:
            c = self._local.conn = connect(self.path)
        return c

    def close(self) -> None:
        c = getattr(self._local, "conn", None)
        if c is not None:
            c.close()
            self._local.conn = None


class Registry(Database):
    """Every scan the station has made, with its status (mirrors each scan.json)."""

    def register_scan(self, folder) -> None:
        import json

        doc = folder.status()
        now = time.time()
        self.conn.execute(
            """INSERT INTO scans (scan_id, path, plant_id, status, profile, station, views, cameras,
                                  started_at, ended_at, registered_at, updated_at)
               VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)
               ON CONFLICT(scan_id) DO UPDATE SET path = excluded.path, status = excluded.status,
                   ended_at = excluded.ended_at, updated_at = excluded.updated_at""",
            (doc["scan_id"], str(Path(folder.path).resolve()), doc["plant_id"], doc["status"],
             doc.get("profile"), doc.get("station"), doc.get("views"), json.dumps(doc.get("cameras")),
             doc.get("started_at"), doc.get("ended_at"), now, now))

    def update_scan(self, scan_id: str, status: str, ended_at: float | None = None) -> None:
        cur = self.conn.execute(
            "UPDATE scans SET status = ?, ended_at = COALESCE(?, ended_at), updated_at = ? WHERE scan_id = ?",
            (status, ended_at, time.time(), scan_id))
        if cur.rowcount == 0:
            raise KeyError(f"scan {scan_id!r} is not registered in {self.path}")

    def scan(self, scan_id: str) -> dict | None:
        rows = [s for s in self.scans() if s["scan_id"] == scan_id]
        return rows[0] if rows else None

    def scans(self) -> list[dict]:
        """All scans, oldest first, with the status of their processing job (or None)."""
        import json

        rows = self.conn.execute(
            """SELECT s.*, j.id AS job_id, j.status AS job_status FROM scans s
               LEFT JOIN jobs j ON j.scan_path = s.path ORDER BY s.started_at, s.scan_id""").fetchall()
        out = []
        for r in rows:
            d = dict(r)
            d["cameras"] = json.loads(d["cameras"]) if d["cameras"] else []
            out.append(d)
        return out

    def record_result(self, folder, result: dict) -> None:
        """Store the traits stage's summary ({"text", "grade", "traits"...}) on the scan's row."""
        import json

        doc = folder.status()
        if self.scan(doc["scan_id"]) is None:
            self.register_scan(folder)
        self.conn.execute("UPDATE scans SET result = ?, result_at = ?, updated_at = ? WHERE scan_id = ?",
                          (json.dumps(result), time.time(), time.time(), doc["scan_id"]))

    def last_result(self) -> dict | None:
        """The most recent scan's outcome for the panel: {"plant_id", "text", "result"}; the
        text is the grade line in the panel's few words (the traits' `panel`, else their
        `text`), "not graded: <why>" when processing failed, or "processing"."""
        import json

        r = self.conn.execute(
            """SELECT s.plant_id, s.status, s.result, j.status AS job_status, j.errors FROM scans s
               LEFT JOIN jobs j ON j.scan_path = s.path
               ORDER BY COALESCE(s.ended_at, s.started_at) DESC, s.registered_at DESC LIMIT 1""").fetchone()
        if r is None:
            return None
        result = json.loads(r["result"]) if r["result"] else None
        if result is not None:
            text = result.get("panel") or result.get("text", "")
        elif r["job_status"] == "failed":
            errs = json.loads(r["errors"] or "[]")
            text = "not graded: " + panel_reason(errs[-1].get("error", "processing failed") if errs else
                                                 "processing failed")
        elif r["job_status"] in ("queued", "running"):
            text = "processing"
        else:
            text = f"scan {r['status']}"
        return {"plant_id": r["plant_id"], "text": text, "result": result}

    def sync(self, data_dir: Path) -> int:
        """Register (or refresh) every readable scan folder under data_dir/scans; returns the count."""
        from station.scan.folder import ScanFolder, ScanFolderError

        n = 0
        scans = Path(data_dir) / "scans"
        for d in sorted(scans.iterdir()) if scans.is_dir() else []:
            if d.name.startswith(".") or not d.is_dir():
                continue
            try:
                self.register_scan(ScanFolder.open(d))
                n += 1
            except ScanFolderError:
                continue
        return n


def panel_reason(error: str) -> str:
    """A job's error in the front panel's few words: the failing stage's name and the
    reason's details go (the queue and the report keep them), a failed quality check
    becomes "QC: <its first reason>". "stage reconstruction: quality check failed: stem
    too sparse: 0.8 points/mm < 3.0 ..." -> "QC: stem too sparse"."""
    import re

    e = re.sub(r"^stage [\w-]+: ", "", str(error).strip())
    qc = e.startswith("quality check failed: ")
    if qc:
        e = e[len("quality check failed: "):].split("; ")[0]
    e = e.split(": ")[0].strip() or "processing failed"
    return f"QC: {e}" if qc else e
