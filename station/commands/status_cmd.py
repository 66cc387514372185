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


def _queue(data_dir: Path) -> dict:
    from station.queue import JobQueue
    from station.registry import Registry, db_path

    if not db_path(data_dir).exists():
        return {"error": f"no station database in {data_dir}"}
    reg, q = Registry(data_dir), JobQueue(data_dir)
    return {"counts": q.counts(),
            "scans": [{k: s[k] for k in ("scan_id", "status", "job_status")} for s in reg.scans()],
            "jobs": [{k: j[k] for k in ("id", "scan_id", "status", "attempts", "finished_stages", "last_error")}
                     for j in q.jobs()]}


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
        out["queue"] = _queue(data_dir)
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
                print("queue: " + ", ".join(f"{k} {v}" for k, v in qd["counts"].items()))
                for j in qd["jobs"]:
                    err = f"  ({j['last_error']})" if j["last_error"] else ""
                    print(f"  job {j['id']:>4} {j['scan_id']}: {j['status']}, attempt {j['attempts']}, "
                          f"done {','.join(j['finished_stages']) or '-'}{err}")
    return rc
