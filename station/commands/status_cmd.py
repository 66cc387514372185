"""`station status`: ask the running daemon over its owner-only Unix socket; show the queue."""

from __future__ import annotations

import json
import sys
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("status", help="the running daemon's state (Unix socket) and the job queue")
    p.add_argument("--socket", type=Path, default=None,
                   help="status socket (default: $STATION_SOCKET, /run/station/station.sock, "
                        "else <data-dir>/station.sock)")
    p.add_argument("--data-dir", type=Path, default=None, help="data directory (for --queue)")
    p.add_argument("--queue", action="store_true", help="also list the scans and processing jobs")
    p.add_argument("--station", type=Path, default=None,
                   help="station file: its processing: back-end (a farm's broker too) for --queue")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--timeout", type=float, default=2.0, metavar="S")
    p.set_defaults(func=_run)


def _print_mapping(d: dict, indent: str = "") -> None:
    for k, v in d.items():
        if isinstance(v, dict):
            print(f"{indent}{k}:")
            _print_mapping(v, indent + "  ")
        else:
            print(f"{indent}{k}: {v}")


def _queue(data_dir: Path, processing=None) -> dict:
    from station.processing import open_queue
    from station.registry import Registry, db_path

    if not db_path(data_dir).exists():
        return {"error": f"no station database in {data_dir}"}
    reg, q = Registry(data_dir), open_queue(processing, data_dir)
    keys = ("id", "scan_id", "status", "attempts", "finished_stages", "last_error")
    return {"backend": q.describe(), "counts": q.counts(),
            "scans": [{k: s[k] for k in ("scan_id", "status", "job_status")} for s in reg.scans()],
            "jobs": [{k: j.get(k) for k in keys + (("farm",) if "farm" in j else ())} for j in q.jobs()]}


def _run(args) -> int:
    from station.control import ControlError, DaemonNotRunning, default_socket_path, query_status
    from station.registry import default_data_dir

    data_dir = args.data_dir or default_data_dir()
    sock = args.socket or default_socket_path(data_dir)
    out: dict = {}
    rc = 0
    try:
        out["daemon"] = query_status(sock, timeout_s=args.timeout)
    except DaemonNotRunning as e:
        out["daemon"], rc = {"running": False, "error": str(e)}, 3
    except ControlError as e:
        out["daemon"], rc = {"running": None, "error": str(e)}, 4
    if args.queue:
        processing = None
        if args.station is not None:
            from station.config import ConfigError, load_station

            try:
                processing = load_station(args.station).processing
            except ConfigError as e:
                print(e, file=sys.stderr)
                return 2
        out["queue"] = _queue(data_dir, processing)
    if args.json:
        print(json.dumps(out, indent=2, default=str))
    else:
        if "error" in out["daemon"]:
            print(f"daemon: {out['daemon']['error']}", file=sys.stderr)
        else:
            print("daemon:")
            _print_mapping(out["daemon"], "  ")
        if args.queue:
            qd = out["queue"]
            if "error" in qd:
                print(f"queue: {qd['error']}")
            else:
                b = qd["backend"]
                print("queue: " + ", ".join(f"{k} {v}" for k, v in qd["counts"].items())
                      + f"  [{b['backend']}: {b['queue']}]")
                if b["backend"] == "celery":
                    if b.get("reachable"):
                        print(f"  farm: broker reachable, {b.get('waiting', 0)} waiting, "
                              f"{b.get('unacked', 0)} delivered, workers: {', '.join(b.get('workers', [])) or 'none'}")
                    else:
                        print(f"  farm: broker NOT reachable ({b.get('error')}); scans queue here")
                for j in qd["jobs"]:
                    err = f"  ({j['last_error']})" if j["last_error"] else ""
                    farm = f", farm: {j['farm'].get('state')}" if j.get("farm") else ""
                    print(f"  job {j['id']:>4} {j['scan_id']}: {j['status']}, attempt {j['attempts']}, "
                          f"done {','.join(j['finished_stages']) or '-'}{farm}{err}")
    return rc
