"""`station worker`: takes queued scans and runs the processing stages on them.

A separate process from the daemon (heavy work must not delay the e-stop). It holds a
lease on its job and renews it from a heartbeat thread while a stage runs; killed, it
simply stops renewing and another worker picks the job up after the lease runs out,
continuing after the last finished stage. A scan that is bad (a StageFailed) fails its
job for good; any other error is retried a few times. On stop (SIGTERM) the worker
finishes the stage it is in and gives the job back.
"""

from __future__ import annotations

import logging
import os
import socket
import sqlite3
import threading
import time
import traceback
from pathlib import Path
from typing import Mapping

from station.queue import Job, JobQueue, LeaseLost
from station.registry import Registry
from station.scan.folder import ScanFolder, ScanFolderError
from station.stages import STAGES, Stage, StageFailed, run_stage

log = logging.getLogger(__name__)


def default_worker_id() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


class _Heartbeat(threading.Thread):
    """Renews the job's lease every lease_s / 3 while the stage runs."""

    def __init__(self, queue: JobQueue, job: Job, lease_s: float):
        super().__init__(name=f"heartbeat-job-{job.id}", daemon=True)
        self.queue, self.job, self.lease_s = queue, job, lease_s
        self.done = threading.Event()
        self.lost: str | None = None

    def run(self) -> None:
        while not self.done.wait(self.lease_s / 3):
            try:
                self.queue.heartbeat(self.job.id, self.job.worker_id, self.lease_s)
            except LeaseLost as e:
                self.lost = str(e)
                return
            except Exception as e:  # a locked or vanished DB must not kill the stage; log and go on
                log.warning("job %d: lease renewal failed: %s", self.job.id, e)
        self.queue.close()

    def stop(self) -> None:
        self.done.set()
        self.join()


def process_job(queue: JobQueue, job: Job, lease_s: float, stages: Mapping[str, Stage] = STAGES,
                stop_event: threading.Event | None = None, registry: Registry | None = None) -> str:
    """Run a claimed job's remaining stages; returns its outcome: done, failed, retry, released, lost."""
    wid = job.worker_id
    try:
        folder = ScanFolder.open(job.scan_path)
    except ScanFolderError as e:
        queue.fail(job.id, wid, f"cannot open the scan: {e}", retry=False)
        return "failed"
    names = job.stages if job.stages is not None else list(stages)
    unknown = [n for n in names if n not in stages]
    if unknown:
        queue.fail(job.id, wid, f"unknown stage(s) {', '.join(unknown)}; this worker has {', '.join(stages)}",
                   retry=False)
        return "failed"
    todo = [n for n in names if n not in job.finished_stages]
    log.info("job %d (%s), attempt %d: stages %s%s", job.id, folder.path.name, job.attempts, todo,
             f" (already done: {job.finished_stages})" if job.finished_stages else "")
    beat = _Heartbeat(queue, job, lease_s)
    beat.start()
    try:
        for name in todo:
            if stop_event is not None and stop_event.is_set():
                queue.release(job.id, wid)
                return "released"
            try:
                record = run_stage(folder, stages[name], attempt={"job": job.id, "attempt": job.attempts,
                                                                  "worker": wid})
            except StageFailed as e:
                queue.fail(job.id, wid, f"stage {name}: {e}", retry=False)
                return "failed"
            except Exception as e:  # record any error on the job; the worker itself carries on
                tb = traceback.format_exc(limit=4)
                log.error("job %d stage %s: %s", job.id, name, tb)
                queue.fail(job.id, wid, f"stage {name}: {type(e).__name__}: {e}", retry=True)
                return "retry"
            if beat.lost:
                log.warning("job %d: %s; abandoning it", job.id, beat.lost)
                return "lost"
            queue.finish_stage(job.id, name, {"wall_s": record["wall_s"], "cpu_s": record["cpu_s"],
                                              "attempt": job.attempts, "worker": wid}, worker_id=wid)
        queue.complete(job.id, wid)
    except LeaseLost as e:
        log.warning("job %d: %s", job.id, e)
        return "lost"
    finally:
        beat.stop()
    if registry is not None:
        try:
            registry.register_scan(folder)
        except Exception as e:  # the index is a convenience: never fail a finished job over it
            log.warning("registry update for %s failed: %s", folder.path.name, e)
    return "done"


def run_worker(data_dir: Path, worker_id: str | None = None, once: bool = False, poll_s: float = 1.0,
               stop_event: threading.Event | None = None, lease_s: float = 60.0,
               stages: Mapping[str, Stage] = STAGES, retry_delay_s: float = 5.0) -> int:
    """Take and process jobs until stopped (or, with once, until no job is ready).

    Returns the number of jobs this worker took (whatever their outcome)."""
    worker_id = worker_id or default_worker_id()
    stop_event = stop_event or threading.Event()
    queue = JobQueue(data_dir, retry_delay_s=retry_delay_s)
    registry = Registry(data_dir)
    taken = 0
    log.info("worker %s on %s (lease %.0f s)", worker_id, queue.path, lease_s)
    while not stop_event.is_set():
        try:
            job = queue.claim(worker_id, lease_s)
        except sqlite3.OperationalError as e:  # locked past busy_timeout, disk full: wait and retry
            log.warning("cannot claim a job from %s: %s", queue.path, e)
            stop_event.wait(poll_s)
            continue
        if job is None:
            if once:
                break
            stop_event.wait(poll_s)
            continue
        taken += 1
        t0 = time.perf_counter()
        outcome = process_job(queue, job, lease_s, stages, stop_event, registry)
        log.info("job %d: %s after %.2f s", job.id, outcome, time.perf_counter() - t0)
    return taken
