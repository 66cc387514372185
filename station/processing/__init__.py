"""Where the processing stages run: one queue interface, two back-ends.

- `sqlite://` (the embedded default): the data dir's SQLite queue (station/queue.py)
  and `station worker` on the station itself.
- `celery+redis://HOST:PORT/DB`: a farm. The daemon still queues into the local SQLite
  queue (the outbox), `station handover` hands each job to Celery, and
  `station worker --backend celery` on any machine runs the stages on scans read from
  shared storage (docs/processing-farm.md).

The daemon and `station status --queue` only see `open_queue()`: `enqueue`, `jobs`,
`counts`, `describe`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

from station.processing.urls import QueueURL, StorageURL, parse_queue_url, parse_storage_url


@runtime_checkable
class ProcessingQueue(Protocol):
    backend: str

    def enqueue(self, scan_path: Path, stages: list[str] | None = None) -> int: ...

    def jobs(self) -> list[dict]: ...

    def counts(self) -> dict[str, int]: ...

    def describe(self, timeout_s: float = 1.0) -> dict: ...


class SQLiteQueue:
    """The embedded default: the local JobQueue as it is."""

    backend = "sqlite"

    def __init__(self, data_dir: Path):
        from station.queue import JobQueue

        self.local = JobQueue(data_dir)

    def enqueue(self, scan_path, stages=None) -> int:
        return self.local.enqueue(scan_path, stages)

    def jobs(self) -> list[dict]:
        return self.local.jobs()

    def counts(self) -> dict[str, int]:
        return self.local.counts()

    def describe(self, timeout_s: float = 1.0) -> dict:
        return {"backend": "sqlite", "queue": str(self.local.path)}


class CeleryQueue(SQLiteQueue):
    """The farm: jobs are queued locally (so a broker outage never blocks a scan) and
    handed over by `station handover`; jobs() adds each one's state on the farm."""

    backend = "celery"

    def __init__(self, data_dir: Path, queue: QueueURL, storage: StorageURL):
        super().__init__(data_dir)
        self.queue_url, self.storage = queue, storage
        self._app = None

    @property
    def app(self):
        if self._app is None:
            from station.processing.celery_backend import make_app

            self._app = make_app(self.queue_url, [self.storage])
        return self._app

    def describe(self, timeout_s: float = 1.0) -> dict:
        from station.processing.celery_backend import farm_state, farm_tasks

        state = farm_state(self.app, timeout_s)
        if state.get("reachable"):
            state["tasks"] = farm_tasks(self.app)
        return {"backend": "celery", "queue": self.queue_url.url, "storage": self.storage.url,
                "outbox": str(self.local.path), **state}

    def jobs(self) -> list[dict]:
        jobs = self.local.jobs()
        try:
            tasks = self.describe().get("tasks", [])
        except Exception:
            tasks = []
        for j in jobs:
            prefix = f"/{j['scan_id']}/job{j['id']}-attempt{j['attempts']}-"
            mine = [t for t in tasks if prefix in t["task"]]
            if mine:
                j["farm"] = mine[-1]
            elif (j["worker_id"] or "").startswith("handover:") and j["status"] == "running":
                j["farm"] = {"state": "handed over"}
        return jobs


def open_queue(processing, data_dir: Path) -> ProcessingQueue:
    """The queue a station file's `processing:` section names (None: the SQLite default)."""
    url = getattr(processing, "queue", None) or "sqlite://"
    q = parse_queue_url(url)
    if q.backend == "sqlite":
        return SQLiteQueue(data_dir)
    return CeleryQueue(data_dir, q, parse_storage_url(processing.storage))


__all__ = ["ProcessingQueue", "SQLiteQueue", "CeleryQueue", "open_queue", "QueueURL", "StorageURL",
           "parse_queue_url", "parse_storage_url"]
