"""`station handover`: the station's side of a processing farm (systemd station-handover.service).

Takes the place of `station worker` on a station whose station file names a celery
queue: hands each queued scan to the farm and brings the results back.
"""

from __future__ import annotations

import signal
import sys
import threading
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("handover", help="hand queued scans to the processing farm, bring results back")
    p.add_argument("--station", type=Path, required=True, help="station file (its processing: section)")
    p.add_argument("--data-dir", type=Path, default=None, help="data directory (default: the station file's)")
    p.add_argument("--lease", type=float, default=60.0, metavar="S", help="lease on each handed-over job")
    p.add_argument("--poll", type=float, default=0.5, metavar="S", help="seconds between rounds")
    p.add_argument("--once", action="store_true", help="stop when nothing is queued or on the farm")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from station.config import ConfigError, load_station
    from station.processing.handover import Handover
    from station.processing.urls import parse_queue_url, parse_storage_url

    try:
        st = load_station(args.station)
    except ConfigError as e:
        print(e, file=sys.stderr)
        return 2
    q = parse_queue_url(st.processing.queue)
    if q.backend != "celery":
        print(f"{args.station}: processing.queue is {q.url}: the station's own `station worker` "
              f"processes it; there is nothing to hand over", file=sys.stderr)
        return 2
    h = Handover(args.data_dir or st.data_dir, q, parse_storage_url(st.processing.storage), st.name,
                 lease_s=args.lease)
    stop = threading.Event()
    old = signal.signal(signal.SIGTERM, lambda *a: stop.set())
    try:
        stats = h.run(stop, poll_s=args.poll, once=args.once)
    finally:
        signal.signal(signal.SIGTERM, old)
    print("handover: " + ", ".join(f"{k} {v}" for k, v in stats.items()))
    return 0
