"""`station bench farm`: N queued scans through the Celery farm, 1 worker vs W workers.

Why: the farm is worth having only if more workers finish a day's scans sooner. One
station (its SQLite queue and the hand-over), Redis started here (redis-server, the
append-only file on), workers as `station worker --backend celery` subprocesses, the
scans on a shared path. The scans are copies of one simulated scan (made once with
`station bench process`'s scan maker, or given with --scan), each with its own scan
id, so every scan costs the same real work: the stages that exist (verify, contact
sheet, reconstruction, and whatever is added later). The clock runs from the first
hand-over to the last result; the workers are started (and answer) before it starts.
`stage_runs` is counted from the stage JSONs (each names the attempts that wrote it
before), so a stage run twice shows. On a machine with fewer cores than workers, or
with other work running, the speed-up says so.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from station.bench.report import emit


def register(sub) -> None:
    from station.config import DEFAULT_PROFILE, DEFAULT_STATION

    p = sub.add_parser("farm", help="queued scans through the Celery farm: 1 worker vs several")
    p.add_argument("--scans", type=int, default=6, help="scans queued by the one station (default 6)")
    p.add_argument("--workers", type=int, default=2, help="workers of the farm run (default 2)")
    p.add_argument("--scan", type=Path, default=None,
                   help="a complete scan folder to copy (default: one made by the simulated station)")
    p.add_argument("--size", default="640x458", help="camera resolution of the made scan (default 640x458)")
    p.add_argument("--views", type=int, default=24, help="views of the made scan (default 24)")
    p.add_argument("--seed", type=int, default=0, help="seedling seed of the made scan (default 0)")
    p.add_argument("--stages", default=None, help="comma-separated stages (default: every stage, in order)")
    p.add_argument("--work", type=Path, default=Path("bench-farm"), help="work folder (default ./bench-farm)")
    p.add_argument("--station", type=Path, default=DEFAULT_STATION)
    p.add_argument("--profile", type=Path, default=DEFAULT_PROFILE)
    p.add_argument("--json", metavar="PATH", help="also write the figures as JSON here")
    p.set_defaults(func=_run)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _until(cond, timeout_s: float, what: str, poll_s: float = 0.1):
    end = time.monotonic() + timeout_s
    while not (v := cond()):
        if time.monotonic() > end:
            raise RuntimeError(f"bench farm: timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(poll_s)
    return v


class _Redis:
    def __init__(self, workdir: Path):
        exe = shutil.which("redis-server")
        if exe is None:
            raise RuntimeError("bench farm: redis-server is not installed (scripts/setup.sh installs it)")
        workdir.mkdir(parents=True, exist_ok=True)
        self.port = _free_port()
        self.proc = subprocess.Popen([exe, "--port", str(self.port), "--bind", "127.0.0.1", "--dir", str(workdir),
                                      "--appendonly", "yes", "--save", "", "--logfile", str(workdir / "redis.log")],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

        def up():
            import redis

            try:
                return redis.Redis(port=self.port, socket_timeout=0.5).ping()
            except redis.RedisError:
                return False
        _until(up, 30, "redis-server")

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(30)


def clone_scans(template: Path, n: int, data_dir: Path) -> list[Path]:
    """n copies of a complete scan under data_dir/scans, each with its own scan id and
    no stage outputs (images and meshes, which stages only read, are hard links where
    the file system allows)."""
    out = []
    for i in range(n):
        name = f"{template.name}-farm{i + 1}"
        dest = data_dir / "scans" / name
        shutil.copytree(template, dest, ignore=shutil.ignore_patterns("stages", ".*.tmp-*"),
                        copy_function=_link_or_copy)
        doc = json.loads((dest / "scan.json").read_text())
        doc["scan_id"] = name
        (dest / "scan.json").write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
        out.append(dest)
    return out


def _link_or_copy(src, dst):
    if Path(src).suffix in (".png", ".jpg", ".tif", ".tiff", ".npz"):  # images and meshes: read only
        try:
            return os.link(src, dst)
        except OSError:
            pass
    return shutil.copy2(src, dst)


def stage_runs(scans: list[Path], stages: list[str]) -> dict[str, int]:
    """How often each stage ran over all scans, from the stage JSONs (1 + earlier attempts)."""
    from station.stages import record_file

    runs = {s: 0 for s in stages}
    for scan in scans:
        for s in stages:
            try:
                rec = json.loads((scan / "stages" / record_file(s)).read_text())
            except (OSError, ValueError):
                continue
            att = rec.get("attempt") or {}
            runs[s] += 1 + len(att.get("earlier") or [])
    return runs


def run_farm(template: Path, n_scans: int, n_workers: int, stages: list[str], work: Path, redis: _Redis) -> dict:
    """One timed run: n_scans queued by one station, n_workers farm workers."""
    import redis as redis_py

    from station.processing.celery_backend import make_app
    from station.processing.handover import Handover
    from station.processing.urls import parse_queue_url, parse_storage_url
    from station.queue import JobQueue

    redis_py.Redis(port=redis.port).flushall()
    run_dir = work / f"run-{n_workers}w"
    shutil.rmtree(run_dir, ignore_errors=True)
    shared = run_dir / "shared"
    data = shared / "bench-station"
    scans = clone_scans(template, n_scans, data)
    q = JobQueue(data)
    for s in scans:
        q.enqueue(s, stages)
    qurl = f"celery+redis://127.0.0.1:{redis.port}/0"
    app = make_app(qurl)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    procs, names = [], [f"bench{n_workers}-{i + 1}@farm" for i in range(n_workers)]
    logs = []
    try:
        for name in names:
            fh = open(run_dir / f"{name.split('@')[0]}.log", "wb")
            logs.append(fh)
            procs.append(subprocess.Popen([sys.executable, "-m", "station.cli", "worker", "--backend", "celery",
                                           "--queue", qurl, "--storage", str(shared), "--worker-id", name],
                                          env=env, stdout=fh, stderr=subprocess.STDOUT))

        def ready():
            for p in procs:
                if p.poll() is not None:
                    raise RuntimeError(f"bench farm: a worker exited ({p.returncode}); see {run_dir}")
            try:
                seen = {n for r in app.control.ping(timeout=0.5) or [] for n in r}
            except Exception:
                return False
            return set(names) <= seen
        _until(ready, 120, f"{n_workers} worker(s) to answer")
        h = Handover(data, parse_queue_url(qurl), parse_storage_url(str(shared)), "bench-station", lease_s=120)
        stop = threading.Event()
        t0 = time.perf_counter()
        thread = threading.Thread(target=h.run, args=(stop,), kwargs={"poll_s": 0.1}, daemon=True)
        thread.start()

        def finished():
            c = q.counts()
            return c["done"] + c["failed"] == n_scans
        _until(finished, 6 * 3600, f"{n_scans} scans processed", poll_s=0.2)
        elapsed = time.perf_counter() - t0
        stop.set()
        thread.join(30)
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(60)
            except subprocess.TimeoutExpired:
                p.kill()
        for fh in logs:
            fh.close()
    jobs = q.jobs()
    failed = [(j["scan_id"], j["last_error"]) for j in jobs if j["status"] != "done"]
    return {"seconds": elapsed, "stage_runs": stage_runs(scans, stages), "failed": failed}


def measure(args) -> dict:
    from station.stages import STAGES, stage_order

    if args.scans < 1 or args.workers < 2:
        raise ValueError("--scans must be at least 1 and --workers at least 2 (compared with 1 worker)")
    stages = stage_order(args.stages.split(",") if args.stages else None)
    template = args.scan
    if template is None:
        from station.bench.process import make_scan, parse_sizes

        size = parse_sizes(args.size)[0]
        template, _ = make_scan(args.work / "scan", size, args)
    template = Path(template).resolve()
    if not (template / "scan.json").is_file():
        raise ValueError(f"--scan {template}: not a scan folder (no scan.json)")
    redis = _Redis(args.work / "redis")
    try:
        runs = {}
        for n in (1, args.workers):
            print(f"bench farm: {args.scans} scans, {n} worker(s), stages {', '.join(stages)}",
                  file=sys.stderr, flush=True)
            runs[n] = run_farm(template, args.scans, n, stages, args.work, redis)
            if runs[n]["failed"]:
                print(f"bench farm: not done with {n} worker(s): {runs[n]['failed']}", file=sys.stderr)
    finally:
        redis.stop()
    single, farm = runs[1]["seconds"], runs[args.workers]["seconds"]
    return {"scans": args.scans, "workers": args.workers, "single_worker_s": round(single, 3),
            "farm_s": round(farm, 3), "speedup": round(single / max(farm, 1e-9), 3),
            "stage_runs": runs[args.workers]["stage_runs"]}


def _run(args) -> int:
    try:
        figures = measure(args)
    except (RuntimeError, ValueError, KeyError) as e:
        print(e, file=sys.stderr)
        return 1
    emit(f"station bench farm ({figures['scans']} scans, 1 station, 1 vs {figures['workers']} workers, "
         f"{os.cpu_count()} cores)", figures, args.json)
    return 0
