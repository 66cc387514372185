"""`station worker`: process queued scans (systemd station-worker.service)."""

from __future__ import annotations

import signal
import threading
from pathlib import Path

from station.registry import default_data_dir


def register(sub) -> None:
    p = sub.add_parser("worker", help="process queued scans (the processing stages that exist)")
    p.add_argument("--data-dir", type=Path, default=None,
                   help="data directory (default: $STATE_DIRECTORY under systemd, else ./station-data)")
    p.add_argument("--once", action="store_true", help="process the jobs that are ready, then exit")
    p.add_argument("--worker-id", default=None, help="name in the job records (default host:pid)")
    p.add_argument("--poll", type=float, default=1.0, metavar="S", help="queue poll interval")
    p.add_argument("--lease", type=float, default=60.0, metavar="S",
                   help="job lease; a worker silent this long is presumed dead")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from station.queue import JobQueue
    from station.worker import run_worker

    data_dir = args.data_dir or default_data_dir()
    stop = threading.Event()

    def on_term(signum, frame):
        stop.set()  # finish the current stage, give the job back, exit
    old = signal.signal(signal.SIGTERM, on_term)
    try:
        n = run_worker(data_dir, args.worker_id, once=args.once, poll_s=args.poll, stop_event=stop,
                       lease_s=args.lease)
    finally:
        signal.signal(signal.SIGTERM, old)
    counts = JobQueue(data_dir).counts()
    print(f"worker: took {n} job(s); queue: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    return 0
