"""The durable job queue between the daemon and the worker (see docs/queue.md).

A job is one scan to process. A worker claims it with a lease and renews the lease
while it works; a worker that dies (SIGKILL, power loss) stops renewing, the lease runs
out and another worker claims the job again. Finished stages are recorded as they
finish, so the retry continues from the last finished stage. Every change is one SQLite
transaction (BEGIN IMMEDIATE), so two workers never hold the same job.
Lease times are wall-clock (station.clock.WallClock) so they stay comparable across processes.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from station.clock import WallClock
from station.registry import Database

JOB_STATUSES = ("queued", "running", "done", "failed")


class LeaseLost(RuntimeError):
    """This worker no longer holds the job (its lease ran out and another worker took it)."""


@dataclass
class Job:
    id: int
    scan_path: Path
    stages: list[str] | None  # None: every stage that exists
    attempts: int  # including this one
    worker_id: str
    lease_until: float
    finished_stages: list[str] = field(default_factory=list)
    timings: dict = field(default_factory=dict)


class JobQueue(Database):
    def __init__(self, path: str | os.PathLike, clock=None, max_attempts: int = 3,
                 retry_delay_s: float = 5.0):
        super().__init__(path)
        self.clock = clock or WallClock()
        self.max_attempts = max_attempts
        self.retry_delay_s = retry_delay_s

    # ---- producer side ----------------------------------------------------------------
    def enqueue(self, scan_path: Path, stages: list[str] | None = None) -> int:
        """Queue a scan once: enqueueing the same scan again returns the existing job id."""
        path = str(Path(scan_path).resolve())
        now = self.clock.now()
        c = self.conn
        c.execute("BEGIN IMMEDIATE")
        try:
            row = c.execute("SELECT id FROM jobs WHERE scan_path = ?", (path,)).fetchone()
            if row is None:
                cur = c.execute(
                    """INSERT INTO jobs (scan_path, scan_id, stages, status, max_attempts,
                                         created_at, updated_at, not_before)
                       VALUES (?, ?, ?, 'queued', ?, ?, ?, 0)""",
                    (path, Path(path).name, json.dumps(stages) if stages is not None else None,
                     self.max_attempts, now, now))
                job_id = cur.lastrowid
            else:
                job_id = row["id"]
            c.execute("COMMIT")
        except BaseException:
            c.execute("ROLLBACK")
            raise
        return int(job_id)

    def requeue(self, job_id: int, from_stage: str | None = None, stage_order: list[str] | None = None) -> None:
        """Run a job again (e.g. after a fix): from the start, or from `from_stage` (the stages
        before it, in `stage_order`, stay finished)."""
        keep: list[str] = []
        if from_stage is not None:
            if not stage_order or from_stage not in stage_order:
                raise ValueError(f"unknown stage {from_stage!r}")
            keep = stage_order[:stage_order.index(from_stage)]
        with self._tx() as c:
            row = self._row(c, job_id)
            done = [s for s in json.loads(row["finished_stages"]) if s in keep]
            c.execute("""UPDATE jobs SET status = 'queued', attempts = 0, worker_id = NULL,
                         lease_until = NULL, not_before = 0, finished_stages = ?, updated_at = ?,
                         finished_at = NULL WHERE id = ?""", (json.dumps(done), self.clock.now(), job_id))

    # ---- worker side ------------------------------------------------------------------
    def claim(self, worker_id: str, lease_s: float) -> Job | None:
        """Atomically take the oldest ready job, or one whose worker's lease ran out."""
        now = self.clock.now()
        with self._tx() as c:
            while True:
                row = c.execute(
                    """SELECT * FROM jobs
                       WHERE (status = 'queued' AND not_before <= ?)
                          OR (status = 'running' AND lease_until < ?)
                       ORDER BY id LIMIT 1""", (now, now)).fetchone()
                if row is None:
                    return None
                errors = json.loads(row["errors"])
                if row["status"] == "running":
                    errors.append({"attempt": row["attempts"], "worker": row["worker_id"], "time": now,
                                   "error": f"lease expired: worker {row['worker_id']} stopped "
                                            f"renewing (killed or hung)"})
                    if row["attempts"] >= row["max_attempts"]:
                        c.execute("""UPDATE jobs SET status = 'failed', errors = ?, worker_id = NULL,
                                     lease_until = NULL, updated_at = ?, finished_at = ? WHERE id = ?""",
                                  (json.dumps(errors), now, now, row["id"]))
                        continue
                attempts = row["attempts"] + 1
                c.execute("""UPDATE jobs SET status = 'running', attempts = ?, worker_id = ?,
                             lease_until = ?, errors = ?, updated_at = ?,
                             started_at = COALESCE(started_at, ?) WHERE id = ?""",
                          (attempts, worker_id, now + lease_s, json.dumps(errors), now, now, row["id"]))
                return Job(id=row["id"], scan_path=Path(row["scan_path"]),
                           stages=json.loads(row["stages"]) if row["stages"] else None,
                           attempts=attempts, worker_id=worker_id, lease_until=now + lease_s,
                           finished_stages=json.loads(row["finished_stages"]),
                           timings=json.loads(row["timings"]))

    def heartbeat(self, job_id: int, worker_id: str, lease_s: float) -> None:
        now = self.clock.now()
        with self._tx() as c:
            self._owned(c, job_id, worker_id)
            c.execute("UPDATE jobs SET lease_until = ?, updated_at = ? WHERE id = ?",
                      (now + lease_s, now, job_id))

    def finish_stage(self, job_id: int, stage: str, timings: dict, *, worker_id: str) -> None:
        """Record a finished stage; LeaseLost if `worker_id` no longer holds the job (a worker
        whose lease ran out must not mark stages of the job another worker now runs)."""
        with self._tx() as c:
            row = self._owned(c, job_id, worker_id)
            done = json.loads(row["finished_stages"])
            if stage not in done:
                done.append(stage)
            t = json.loads(row["timings"])
            t[stage] = timings
            c.execute("UPDATE jobs SET finished_stages = ?, timings = ?, updated_at = ? WHERE id = ?",
                      (json.dumps(done), json.dumps(t), self.clock.now(), job_id))

    def complete(self, job_id: int, worker_id: str) -> None:
        now = self.clock.now()
        with self._tx() as c:
            self._owned(c, job_id, worker_id)
            c.execute("""UPDATE jobs SET status = 'done', lease_until = NULL, updated_at = ?,
                         finished_at = ? WHERE id = ?""", (now, now, job_id))

    def fail(self, job_id: int, worker_id: str, error: str, retry: bool) -> None:
        """Record the error; with retry (and attempts left) the job is queued again after
        retry_delay_s, else it is failed for good."""
        now = self.clock.now()
        with self._tx() as c:
            row = self._owned(c, job_id, worker_id)
            errors = json.loads(row["errors"])
            errors.append({"attempt": row["attempts"], "worker": worker_id, "time": now, "error": error})
            again = retry and row["attempts"] < row["max_attempts"]
            c.execute("""UPDATE jobs SET status = ?, errors = ?, lease_until = NULL, not_before = ?,
                         updated_at = ?, finished_at = ? WHERE id = ?""",
                      ("queued" if again else "failed", json.dumps(errors),
                       now + self.retry_delay_s if again else 0, now, None if again else now, job_id))

    def release(self, job_id: int, worker_id: str) -> None:
        """Give a job back untouched (worker shutting down between stages): no attempt counted."""
        with self._tx() as c:
            row = self._owned(c, job_id, worker_id)
            c.execute("""UPDATE jobs SET status = 'queued', attempts = ?, worker_id = NULL,
                         lease_until = NULL, updated_at = ? WHERE id = ?""",
                      (max(0, row["attempts"] - 1), self.clock.now(), job_id))

    # ---- reading ----------------------------------------------------------------------
    def job(self, job_id: int) -> dict:
        return self._decode(self._row(self.conn, job_id))

    def jobs(self) -> list[dict]:
        return [self._decode(r) for r in self.conn.execute("SELECT * FROM jobs ORDER BY id")]

    def counts(self) -> dict[str, int]:
        out = {s: 0 for s in JOB_STATUSES}
        for r in self.conn.execute("SELECT status, COUNT(*) AS n FROM jobs GROUP BY status"):
            out[r["status"]] = r["n"]
        return out

    # ---- internals --------------------------------------------------------------------
    @staticmethod
    def _decode(row) -> dict:
        d = dict(row)
        d["stages"] = json.loads(d["stages"]) if d["stages"] else None
        for k in ("finished_stages", "timings", "errors"):
            d[k] = json.loads(d[k])
        d["last_error"] = d["errors"][-1]["error"] if d["errors"] else None
        return d

    def _row(self, c, job_id: int):
        row = c.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()
        if row is None:
            raise KeyError(f"no job {job_id} in {self.path}")
        return row

    def _owned(self, c, job_id: int, worker_id: str):
        row = self._row(c, job_id)
        if row["status"] != "running" or row["worker_id"] != worker_id:
            raise LeaseLost(f"job {job_id} is no longer held by worker {worker_id!r} "
                            f"(status {row['status']}, worker {row['worker_id']!r})")
        return row

    def _tx(self):
        return _Transaction(self.conn)


class _Transaction:
    def __init__(self, conn):
        self.conn = conn

    def __enter__(self):
        self.conn.execute("BEGIN IMMEDIATE")
        return self.conn

    def __exit__(self, exc_type, exc, tb):
        self.conn.execute("COMMIT" if exc_type is None else "ROLLBACK")
        return False
