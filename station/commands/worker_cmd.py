"""`station worker`: process queued scans (systemd station-worker.service), or, with
`--backend celery`, be one of a farm's workers (systemd station-farm-worker@.service)."""

from __future__ import annotations

import signal
import threading
from pathlib import Path

from station.registry import default_data_dir


def register(sub) -> None:
    p = sub.add_parser("worker", help="process queued scans (the processing stages that exist)")
    p.add_argument("--backend", choices=("sqlite", "celery"), default="sqlite",
                   help="sqlite: this station's queue (default); celery: a farm worker (docs/processing-farm.md)")
    p.add_argument("--data-dir", type=Path, default=None,
                   help="data directory (default: $STATE_DIRECTORY under systemd, else ./station-data)")
    p.add_argument("--once", action="store_true", help="process the jobs that are ready, then exit (sqlite)")
    p.add_argument("--worker-id", default=None, help="name in the job records (default host:pid)")
    p.add_argument("--poll", type=float, default=1.0, metavar="S", help="queue poll interval (sqlite)")
    p.add_argument("--lease", type=float, default=60.0, metavar="S",
                   help="job lease; a worker silent this long is presumed dead (sqlite)")
    farm = p.add_argument_group("farm worker (--backend celery)")
    farm.add_argument("--station", type=Path, default=None,
                      help="a station file whose processing: section names the queue and storage")
    farm.add_argument("--queue", default=None, metavar="URL", help="celery+redis://HOST:PORT/DB (overrides --station)")
    farm.add_argument("--storage", action="append", default=[], metavar="ROOT",
                      help="a storage root scans may be read from (path or s3:// URL); repeat for several")
    farm.add_argument("--stages", default=None, metavar="MODULE:NAME",
                      help="the stage registry to run (default station.stages:STAGES)")
    p.set_defaults(func=_run)


def _farm(args) -> int:
    import importlib
    import sys

    from station.processing.celery_backend import make_app, run_worker
    from station.processing.urls import parse_queue_url, parse_storage_url

    queue, storage = args.queue, list(args.storage)
    if args.station is not None:
        from station.config import ConfigError, load_station

        try:
            proc = load_station(args.station).processing
        except ConfigError as e:
            print(e, file=sys.stderr)
            return 2
        queue = queue or proc.queue
        if proc.storage and not storage:
            storage = [proc.storage]
    if not queue or not storage:
        print("station worker --backend celery: needs --queue URL and --storage ROOT (or --station FILE "
              "with processing.queue and processing.storage)", file=sys.stderr)
        return 2
    try:
        q, roots = parse_queue_url(queue), [parse_storage_url(s) for s in storage]
    except ValueError as e:
        print(e, file=sys.stderr)
        return 2
    if q.backend != "celery":
        print(f"station worker --backend celery: {queue!r} is not a celery+redis:// URL", file=sys.stderr)
        return 2
    registry = None
    if args.stages:
        mod, _, name = args.stages.partition(":")
        registry = getattr(importlib.import_module(mod), name or "STAGES")
    return run_worker(make_app(q, roots, registry, worker=True), args.worker_id)


def _run(args) -> int:
    if args.backend == "celery":
        return _farm(args)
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
