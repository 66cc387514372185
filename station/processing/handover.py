"""The station's side of the farm: hand queued scans over, bring the results back.

The daemon queues every finished scan in the local SQLite queue, whatever the back-end
(the queue is the outbox: a broker that is down never stops a scan). With the Celery
back-end, `station handover` takes the place of the local worker: it claims each
queued job like a worker does (so the lease, the attempts and `station status --queue`
work as before), puts the scan on the shared storage, sends a task naming the
location and the stages still to do, renews its lease while the farm works, and on the
result copies `stages/` back into the station's folder, records each stage on the job
and refreshes the registry. A broker that cannot be reached leaves the job queued
(released, no attempt counted) and it is handed over when the broker answers again.
"""

from __future__ import annotations

import inspect
import logging
import os
import secrets
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from station.processing.urls import QueueURL, StorageURL

log = logging.getLogger(__name__)


def task_id_for(station: str, scan_id: str, job_id: int, attempt: int) -> str:
    """Unique per hand-over; the prefix lets `station status --queue` match a task to its job."""
    return f"{station}/{scan_id}/job{job_id}-attempt{attempt}-{secrets.token_hex(3)}"


@dataclass
class _InFlight:
    job: object  # station.queue.Job
    task_id: str
    location: str
    stages: list[str]
    folder: Path
    sent_at: float
    unseen: int = 0          # consecutive broker checks that found no message for the task
    checked_at: float = 0.0  # when the broker was last asked about it


class Handover:
    def __init__(self, data_dir: Path, queue: QueueURL, storage: StorageURL, station: str,
                 lease_s: float = 60.0, max_in_flight: int = 64, app=None, retry_delay_s: float = 5.0,
                 worker_id: str | None = None, default_stages: list[str] | None = None,
                 lost_check_s: float = 15.0):
        from station.processing.celery_backend import make_app
        from station.queue import JobQueue
        from station.registry import Registry

        self.data_dir, self.storage, self.station = Path(data_dir), storage, station
        self.app = app or make_app(queue, [storage])
        self.queue = JobQueue(self.data_dir, retry_delay_s=retry_delay_s)
        self.registry = Registry(self.data_dir)
        self.lease_s, self.max_in_flight = lease_s, max_in_flight
        self.worker_id = worker_id or f"handover:{socket.gethostname()}:{os.getpid()}"
        self.default_stages = default_stages  # for jobs that name none (None: every stage, in order)
        self.in_flight: dict[int, _InFlight] = {}
        self.broker_down_since: float | None = None
        # a task without a result is asked for in the broker this often; missing there
        # twice in a row (neither waiting nor delivered), it was lost and is sent again
        self.lost_check_s = lost_check_s
        self.stats = {"sent": 0, "done": 0, "failed": 0, "retry": 0, "send_errors": 0, "lost": 0,
                      "broker_checks": 0}

    # ---- one round ----------------------------------------------------------------------
    def pump(self) -> None:
        self._renew()
        self._collect()
        self._send()

    def run(self, stop: threading.Event, poll_s: float = 0.5, once: bool = False) -> dict:
        """Rounds until stopped (or, with once, until nothing is queued or in flight)."""
        while not stop.is_set():
            self.pump()
            if once and not self.in_flight and not self.queue.counts()["queued"]:
                break
            stop.wait(poll_s)
        for f in list(self.in_flight.values()):  # stopping: give the jobs back; the farm may finish them
            self._release(f.job)
        self.in_flight.clear()
        return self.stats

    # ---- internals ----------------------------------------------------------------------
    def _renew(self) -> None:
        from station.queue import LeaseLost

        for jid, f in list(self.in_flight.items()):
            try:
                self.queue.heartbeat(jid, self.worker_id, self.lease_s)
            except LeaseLost as e:
                log.warning("job %d: %s; no longer waiting for task %s", jid, e, f.task_id)
                self.in_flight.pop(jid)

    def _collect(self) -> None:
        from station.processing.celery_backend import task_state

        now = time.time()
        held = self._broker_tasks_if_due(now)  # read before the states: a task that ends in between is seen done
        for jid, f in list(self.in_flight.items()):
            try:
                state, result = task_state(self.app, f.task_id)
            except Exception as e:  # result backend unreachable: ask again next round
                log.debug("task %s: state unknown: %s", f.task_id, e)
                continue
            if held is not None and state not in ("SUCCESS", "FAILURE") and self._due(f, now):
                self._check_lost(jid, f, f.task_id in held, now)
                continue
            if state == "SUCCESS":
                self._finished(f, result if isinstance(result, dict) else {"status": "refused",
                                                                          "error": f"bad result {result!r}"})
            elif state == "FAILURE":
                self.in_flight.pop(jid)
                self.stats["retry"] += 1
                self._call(self.queue.fail, jid, self.worker_id, f"farm task {f.task_id}: {result!r}", retry=True)

    def _due(self, f: _InFlight, now: float) -> bool:
        """Whether a task in flight is due a look into the broker (two looks are lost_check_s apart)."""
        return now - f.sent_at >= self.lost_check_s and now - f.checked_at >= self.lost_check_s

    def _broker_tasks_if_due(self, now: float) -> set[str] | None:
        """The task ids the broker holds if some task is due a look, else None."""
        from station.processing.celery_backend import broker_task_ids

        if not any(self._due(f, now) for f in self.in_flight.values()):
            return None
        try:
            held = broker_task_ids(self.app)
            self.stats["broker_checks"] += 1
            return held
        except Exception as e:  # broker unreachable: that is an outage, not a lost task
            log.debug("cannot list the broker's tasks: %s", e)
            return None

    def _check_lost(self, jid: int, f: _InFlight, held: bool, at: float) -> None:
        """A task the broker no longer holds and that has no result will never finish
        (a Redis without its append-only file restarted, a worker killed between taking
        the message and recording it): after two such checks, the job is failed with a
        retry, and handed over again as a new attempt."""
        f.checked_at = at
        f.unseen = 0 if held else f.unseen + 1
        if f.unseen < 2:
            return
        self.in_flight.pop(jid)
        self.stats["lost"] += 1
        log.warning("job %d: task %s has no result and the broker holds no message for it; sent again",
                    jid, f.task_id)
        self._call(self.queue.fail, jid, self.worker_id,
                   f"farm lost task {f.task_id} (no result, not in the broker)", retry=True)

    def _finished(self, f: _InFlight, result: dict) -> None:
        from station.processing.storage import fetch_stages

        jid = f.job.id
        try:
            fetch_stages(f.location, self.storage, f.folder)
        except Exception as e:  # storage hiccup: keep the job, try again next round
            log.warning("job %d: cannot fetch stages from %s: %s", jid, f.location, e)
            return
        self.in_flight.pop(jid)
        for name, rec in (result.get("stages") or {}).items():
            if rec.get("status") == "ok":
                att = rec.get("attempt") or {}
                self._finish_stage(f.job, name, {"wall_s": rec.get("wall_s"), "cpu_s": rec.get("cpu_s"),
                                                 "attempt": f.job.attempts, "worker": att.get("worker"),
                                                 "task": f.task_id, "delivery": att.get("delivery")})
        status = result.get("status")
        if status == "done":
            self._call(self.queue.complete, jid, self.worker_id)
            self.stats["done"] += 1
        else:
            self._call(self.queue.fail, jid, self.worker_id, f"farm: {result.get('error')}", retry=False)
            self.stats["failed"] += 1
        try:
            from station.scan.folder import ScanFolder

            self.registry.register_scan(ScanFolder.open(f.folder))
        except Exception as e:  # the index is a convenience: never fail a finished job over it
            log.warning("registry update for %s failed: %s", f.folder.name, e)
        log.info("job %d (%s): %s on the farm (task %s)", jid, f.folder.name, status, f.task_id)

    def _send(self) -> None:
        from station.processing.celery_backend import send
        from station.processing.storage import publish
        from station.scan.folder import ScanFolder, ScanFolderError
        from station.stages import STAGES

        while len(self.in_flight) < self.max_in_flight:
            job = self.queue.claim(self.worker_id, self.lease_s)
            if job is None:
                return
            try:
                folder = ScanFolder.open(job.scan_path)
            except ScanFolderError as e:
                self._call(self.queue.fail, job.id, self.worker_id, f"cannot open the scan: {e}", retry=False)
                continue
            names = job.stages if job.stages is not None else list(self.default_stages or STAGES)
            todo = [n for n in names if n not in job.finished_stages]
            if not todo:
                self._call(self.queue.complete, job.id, self.worker_id)
                continue
            tid = task_id_for(self.station, folder.path.name, job.id, job.attempts)
            try:
                location = publish(folder.path, self.storage, self.station)
                send(self.app, tid, location, todo)
            except Exception as e:  # broker or storage unreachable: the job waits here, no attempt counted
                self._release(job)
                self.stats["send_errors"] += 1
                if self.broker_down_since is None:
                    self.broker_down_since = time.time()
                    log.warning("cannot hand job %d over (%s: %s); it stays queued here",
                                job.id, type(e).__name__, e)
                return
            if self.broker_down_since is not None:
                log.info("farm reachable again after %.1f s", time.time() - self.broker_down_since)
                self.broker_down_since = None
            self.in_flight[job.id] = _InFlight(job, tid, location, todo, folder.path, time.time())
            self.stats["sent"] += 1
            log.info("job %d (%s): handed over as task %s, stages %s", job.id, folder.path.name, tid, todo)

    def _release(self, job) -> None:
        try:
            self.queue.release(job.id, self.worker_id)
        except Exception as e:
            log.warning("job %d: cannot give it back: %s", job.id, e)

    def _finish_stage(self, job, stage: str, timings: dict) -> None:
        # the queue's finish_stage may check the lease (worker_id): pass it where it is asked for
        params = inspect.signature(self.queue.finish_stage).parameters
        if "worker_id" in params:
            self.queue.finish_stage(job.id, stage, timings, worker_id=self.worker_id)
        else:
            self.queue.finish_stage(job.id, stage, timings)

    def _call(self, fn, *args, **kw) -> None:
        from station.queue import LeaseLost

        try:
            fn(*args, **kw)
        except LeaseLost as e:
            log.warning("%s", e)
