"""`station bench scan --sim`: adaptive settle against the fixed delay a batch would need.

A nursery's batch mixes short and tall, stiff and floppy seedlings. A station with a
fixed delay after each step must wait as long as its floppiest plant needs; the
adaptive settle waits as long as the plant in front of the camera needs. The bench
scans a spread of simulated seedlings (drawn from the population, picked across the
range of their true settle times) with the real daemon, drivers and simulators:

1. adaptive: the profile's settle check; each view's capture instant is recorded;
2. the fixed delay: for every view of every seedling, the delay after the move at which
   the sway model's true envelope is as small as it was at the adaptive capture
   (residual motion no larger); the batch's delay is the largest of these;
3. fixed: the same seedlings scanned again with that delay.

Physical limit: motion time + each view's true settle time (the sway model's envelope
of frame-to-frame motion falling below the profile's threshold) + one exposure.
Times are simulated-clock seconds (a VirtualClock), except "write", which is the real
time spent encoding and writing images.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from station.bench.report import emit

log = logging.getLogger("station.bench.scan")


def register(sub) -> None:
    from station.commands.scan_cmd import DEFAULT_PROFILE, DEFAULT_STATION

    p = sub.add_parser("scan", help="adaptive settle vs the batch's fixed delay (simulated seedlings)")
    p.add_argument("--sim", action="store_true", required=True, help="simulated station (the only mode)")
    p.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    p.add_argument("--seedlings", type=int, default=6, help="seedlings in the batch (default 6)")
    p.add_argument("--views", type=int, default=12, help="views per scan (default 12, at most 60)")
    p.add_argument("--size", default="320x229", help="camera resolution WxH (default 320x229)")
    p.add_argument("--population", type=int, default=40, help="population drawn to pick from (default 40)")
    p.add_argument("--settle-width", type=int, default=160,
                   help="settle frames at most this wide (default 160: half the bench cameras)")
    p.add_argument("--jobs", type=int, default=1,
                   help="seedlings scanned in parallel processes, each with its own simulated station "
                        "(default 1; the figures are the same as a serial run's)")
    p.add_argument("--station", type=Path, default=DEFAULT_STATION)
    p.add_argument("--profile", type=Path, default=DEFAULT_PROFILE)
    p.set_defaults(func=_run)


def pick_batch(n: int, population: int, species: str, thr_mm_s: float) -> list[int]:
    """Seeds spread over the population's true settle times (stiff ... floppy)."""
    from firmware_sim.motion import MotionPlan
    from firmware_sim.world.population import draw_spec
    from firmware_sim.world.seedling import build_seedling

    rows = []
    for seed in range(population):
        sm = build_seedling(draw_spec(seed, species)).sway_model
        mp = MotionPlan()
        m = mp.plan(0.0, 5.0, 45.0, 180.0)
        amp = sm.amplitude_mm(m.t_end, mp.accel_segments()) * sm.omega  # mm/s swing speed
        rows.append((max(math.log(max(amp, 1e-12) / thr_mm_s), 0.0) / sm.sigma, seed))
    rows.sort()
    idx = np.unique(np.round(np.linspace(0, len(rows) - 1, n)).astype(int))
    return [rows[i][1] for i in idx]


def _scan_one(st, prof, seed: int, views: int, size, settle_width: int, mode: str, delay_s: float | None,
              data_dir: Path) -> dict:
    from firmware_sim.station import SimulatedStation
    from station.clock import VirtualClock
    from station.daemon import Daemon

    clock = VirtualClock()
    sim = SimulatedStation(st, clock, seed=seed, camera_size=size, with_panel=False, data_dir=data_dir)
    sst = sim.start()
    devices = sim.devices(frame_interval_s=prof.settle.frame_interval_s)
    try:
        d = Daemon(sst, prof, devices, clock, data_dir=data_dir, views=views, settle_width=settle_width,
                   settle_mode=mode, fixed_delay_s=delay_s, queue_jobs=False)
        d.start_up()
        t0 = clock.now()
        out = d.scan(f"B{seed:03d}{mode[0]}", views)
        total = clock.now() - t0
        if out.status != "complete":
            raise RuntimeError(f"seedling {seed} ({mode}): scan {out.status}: {out.message}")
        recs = [r for r in out.folder.manifest() if r["camera"] == sst.cameras[0].name]
        segs = sim.turntable.motion.accel_segments()
        ends = sorted(s[1] for s in segs)
        sm = sim.seedling.sway_model
        per_view = []
        for r in sorted(recs, key=lambda r: r["view"]):
            t_cap = float(r["frame_time"])
            t_end = max((e for e in ends if e <= t_cap + 1e-9), default=t_cap)
            per_view.append({"t_end": t_end, "t_cap": t_cap, "residual_px": r["residual_motion_px"],
                             "amp_end": sm.amplitude_mm(t_end, segs), "amp_cap": sm.amplitude_mm(t_cap, segs)})
        move_s = sum(b - a for a, b, _ in segs if b > t0 and a >= t0)
        return {"seed": seed, "total_s": total, "move_s": move_s, "views": per_view, "sway": sm,
                "phases": {"rotate": d.timings["rotate"], **d.capturer.timings},
                "warnings": sum(1 for r in recs if r.get("settle_warning"))}
    finally:
        devices.close()
        sim.close()


def _worker_init(render_threads: int) -> None:
    from firmware_sim import render

    render.default_threads = render_threads  # the processes share the cores


def _scan_many(jobs: int, calls: list[tuple]) -> list[dict]:
    """`_scan_one(*c)` for every c, in order: serially, or in `jobs` processes (each scan has
    its own clock, simulator and seed, so the results are those of a serial run)."""
    if jobs <= 1 or len(calls) <= 1:
        return [_scan_one(*c) for c in calls]
    import multiprocessing
    import os
    from concurrent.futures import ProcessPoolExecutor

    jobs = min(jobs, len(calls))
    threads = max(1, (os.cpu_count() or 1) // jobs)
    with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn"), initializer=_worker_init,
                             initargs=(threads,)) as pool:
        return list(pool.map(_scan_one, *zip(*calls)))


def _run(args) -> int:
    from station.config import load_profile, load_station

    if args.jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {args.jobs}")
    st = load_station(args.station)
    prof = load_profile(args.profile)
    views = max(2, min(int(args.views), 60))  # the turntable sim keeps 64 moves of history
    w, h = (int(x) for x in args.size.lower().split("x"))
    front = st.cameras[0]
    # px per mm at the plant, at the bench resolution; frame-to-frame motion = speed * frame interval
    px_per_mm = front.nominal_intrinsics().scaled(w, h).fx / math.hypot(front.position_mm[0], front.position_mm[2])
    thr_mm_s = prof.settle.threshold_px / (px_per_mm * prof.settle.frame_interval_s)
    prof = dataclasses.replace(prof, scan=dataclasses.replace(prof.scan, views=views))
    seeds = pick_batch(args.seedlings, max(args.population, args.seedlings), prof.species, thr_mm_s)
    t_wall = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench-scan-") as tmp:
        adaptive = _scan_many(args.jobs, [(st, prof, s, views, (w, h), args.settle_width, "adaptive", None,
                                           Path(tmp) / f"a{s}") for s in seeds])
        # the batch's fixed delay: residual motion at every view no larger than adaptive's
        need = []
        for a in adaptive:
            sm = a["sway"]
            for v in a["views"]:
                need.append(max(math.log(max(v["amp_end"], 1e-12) / max(v["amp_cap"], 1e-12)) / sm.sigma, 0.0))
        delay = max(need)
        fixed = _scan_many(args.jobs, [(st, prof, s, views, (w, h), args.settle_width, "fixed", delay,
                                        Path(tmp) / f"f{s}") for s in seeds])
    exposure_s = prof.capture.exposure_us * 1e-6
    limit = 0.0
    per = []
    for a in adaptive:
        sm = a["sway"]
        true_settle = [max(math.log(max(v["amp_end"] * sm.omega, 1e-12) / thr_mm_s), 0.0) / sm.sigma
                       for v in a["views"]]
        limit += a["move_s"] + sum(true_settle) + exposure_s * len(a["views"])
        per.append({"seed": a["seed"], "natural_freq_hz": round(sm.natural_freq_hz, 3),
                    "damping_ratio": round(sm.damping_ratio, 4),
                    "true_settle_s_mean": round(float(np.mean(true_settle)), 3),
                    "adaptive_settle_s_mean": round(a["phases"]["settle"] / views, 3),
                    "settle_warnings": a["warnings"]})
    adaptive_s = sum(a["total_s"] for a in adaptive)
    fixed_s = sum(f["total_s"] for f in fixed)
    phases = {k: round(sum(a["phases"][k] for a in adaptive), 3) for k in ("rotate", "settle", "capture", "write")}
    figures = {
        "seedlings": len(seeds), "views": views, "clock": "simulated seconds (write: real seconds)",
        "camera_size": f"{w}x{h}", "adaptive_s": round(adaptive_s, 3), "fixed_s": round(fixed_s, 3),
        "speedup": round(fixed_s / adaptive_s, 3), "fixed_delay_s": round(delay, 3),
        "physical_limit_s": round(limit, 3), "adaptive_over_limit": round(adaptive_s / limit, 3),
        "phases_s": phases,
        "fixed_phases_s": {k: round(sum(f["phases"][k] for f in fixed), 3) for k in ("rotate", "settle", "capture", "write")},
        "per_seedling": per, "bench_wall_s": round(time.perf_counter() - t_wall, 1), "jobs": args.jobs,
    }
    emit(f"station bench scan --sim: {len(seeds)} seedlings x {views} views (simulated clock)", figures, args.json)
    return 0
