"""`station bench scan --sim`: settle modes and shaped moves against the physical limit.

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

4. predictive: the damped-oscillation fit of station.settle.wait_predictive (unshaped
   moves; settle frames at the profile's settle.sample_interval_s);
5. shaped: predictive settle, and every move after the first step shaped (ZV/ZVD/EI,
   `--shaper`) for the sway mode identified on that step; identified against true
   frequency per seedling, and the swing each shaped step starts relative to the same step
   unshaped (`shaped_step_swing_rel_*`; the sway model's truth, from rest: docs/settle.md).

Physical limit: motion time + each view's true settle time (the sway model's envelope
of frame-to-frame motion falling below the profile's threshold) + one exposure. The
unshaped modes share the limit of the adaptive run's moves; the shaped mode has its own
(motion of its shaped profile + its true settle time + exposure). Residual motion at
capture is the truth of the sway model at the capture instant: `worst_residual_px` as
the cameras see it (the stem tip's image motion over one settle frame interval, worst
camera: what blurs an image), `worst_residual_3d_px` the full swing at the same scale
(the limit's convention). Times are simulated-clock seconds (a VirtualClock), except
"write", which is the real time spent encoding and writing images.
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

MODES = ("fixed", "adaptive", "predictive", "shaped")


def register(sub) -> None:
    from station.config import DEFAULT_PROFILE, DEFAULT_STATION

    p = sub.add_parser("scan", help="adaptive settle vs the batch's fixed delay (simulated seedlings)")
    p.add_argument("--sim", action="store_true", required=True, help="simulated station (the only mode)")
    p.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    p.add_argument("--seedlings", type=int, default=6, help="seedlings in the batch (default 6)")
    p.add_argument("--views", type=int, default=12, help="views per scan (default 12, at most 60)")
    p.add_argument("--size", default="320x229", help="camera resolution WxH (default 320x229)")
    p.add_argument("--population", type=int, default=40, help="population drawn to pick from (default 40)")
    p.add_argument("--seed", type=int, default=0,
                   help="first seed of the population (default 0: seeds 0..population-1); another "
                        "--seed draws another batch, to check a change not tuned on the default one")
    p.add_argument("--settle-width", type=int, default=160,
                   help="settle frames at most this wide (default 160: half the bench cameras)")
    p.add_argument("--jobs", type=int, default=1,
                   help="seedlings scanned in parallel processes, each with its own simulated station "
                        "(default 1; the figures are the same as a serial run's)")
    p.add_argument("--modes", default=",".join(MODES),
                   help=f"settle modes to run (default {','.join(MODES)}; fixed needs adaptive)")
    p.add_argument("--shaper", choices=("zv", "zvd", "ei"), default=None,
                   help="shaper of the shaped mode (default: the profile's scan.shaper, else zv)")
    p.add_argument("--station", type=Path, default=DEFAULT_STATION)
    p.add_argument("--profile", type=Path, default=DEFAULT_PROFILE)
    p.set_defaults(func=_run)


def pick_batch(n: int, population: int, species: str, thr_mm_s: float, first_seed: int = 0) -> list[int]:
    """Seeds (from `first_seed` on) spread over the population's true settle times (stiff ... floppy)."""
    from firmware_sim.motion import MotionPlan
    from firmware_sim.world.population import draw_spec
    from firmware_sim.world.seedling import build_seedling

    rows = []
    for seed in range(first_seed, first_seed + population):
        sm = build_seedling(draw_spec(seed, species)).sway_model
        mp = MotionPlan()
        m = mp.plan(0.0, 5.0, 45.0, 180.0)
        amp = sm.amplitude_mm(m.t_end, mp.accel_segments()) * sm.omega  # mm/s swing speed
        rows.append((max(math.log(max(amp, 1e-12) / thr_mm_s), 0.0) / sm.sigma, seed))
    rows.sort()
    idx = np.unique(np.round(np.linspace(0, len(rows) - 1, n)).astype(int))
    return [rows[i][1] for i in idx]


def mode_profile(prof, mode: str, shaper_name: str | None):
    """The profile a bench mode scans with: predictive and shaped switch the settle mode
    (and the shaper); fixed and adaptive keep the profile's settle parameters."""
    if mode in ("fixed", "adaptive"):
        return prof
    settle = dataclasses.replace(prof.settle, mode="predictive")
    shaper = "none" if mode == "predictive" else (shaper_name or
                                                  (prof.scan.shaper if prof.scan.shaper != "none" else "zv"))
    return dataclasses.replace(prof, settle=settle, scan=dataclasses.replace(prof.scan, shaper=shaper))


def binned(st, w: int, h: int):
    """The station with its cameras binned to w x h: the same field of view on fewer,
    larger pixels (pixel size and principal offset scaled). Replacing only the size would
    crop the sensor's centre, and the bench would watch part of the plant at 4x the
    scale its physical limit assumes."""
    cams = []
    for c in st.cameras:
        sx = c.width / w
        cams.append(dataclasses.replace(c, width=w, height=h, pixel_um=c.pixel_um * sx))
    sim = {n: dataclasses.replace(s, principal_offset_px=tuple(o * w / st.camera(n).width for o in s.principal_offset_px))
           for n, s in st.sim.cameras.items()}
    return dataclasses.replace(st, cameras=tuple(cams), sim=dataclasses.replace(st.sim, cameras=sim))


def _union_s(segs, since: float) -> float:
    """Seconds during which the table accelerates (segments of superposed moves overlap)."""
    iv = sorted((a, b) for a, b, _ in segs if b > since and a >= since)
    total, end = 0.0, -math.inf
    for a, b in iv:
        if a > end:
            total += b - a
            end = b
        elif b > end:
            total += b - end
            end = b
    return total


def _image_gain(station, size, sm, spec_top, angle_deg: float) -> float:
    """px (at the bench resolution) per mm of sway along the sway direction, at the stem
    tip, in the camera that sees it most (true cameras)."""
    from firmware_sim.station import true_intrinsics
    from station.camera_model import CameraModel, rotation_y

    rot = rotation_y(angle_deg)
    top = spec_top @ rot.T
    d = sm.direction @ rot.T
    worst = 0.0
    for cc in station.cameras:
        cam = CameraModel(true_intrinsics(station, cc.name).scaled(*size), cc.nominal_pose())
        uv = cam.project(np.stack([top - 0.5 * d, top + 0.5 * d]))
        worst = max(worst, float(np.linalg.norm(uv[1] - uv[0])))
    return worst


def _scan_one(st, prof, seed: int, views: int, size, settle_width: int, mode: str, delay_s: float | None,
              data_dir: Path) -> dict:
    from firmware_sim.station import SimulatedStation
    from station.clock import VirtualClock
    from station.daemon import Daemon

    clock = VirtualClock()
    sim = SimulatedStation(st, clock, seed=seed, with_panel=False, data_dir=data_dir)
    sst = sim.start()
    devices = sim.devices(frame_interval_s=prof.settle.camera_frame_interval_s())
    try:
        d = Daemon(sst, prof, devices, clock, data_dir=data_dir, views=views, settle_width=settle_width,
                   settle_mode=mode if mode in ("fixed", "adaptive") else None, fixed_delay_s=delay_s,
                   queue_jobs=False)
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
        stem = next(p for p in sim.seedling.parts if p.name == "stem")
        top = stem.vertices[int(np.argmax(stem.vertices[:, 1]))]
        per_view = []
        for r in sorted(recs, key=lambda r: r["view"]):
            t_cap = float(r["frame_time"])
            t_end = max((e for e in ends if e <= t_cap + 1e-9), default=t_cap)
            angle = sim.turntable.motion.angle_at(t_cap)
            per_view.append({"t_end": t_end, "t_cap": t_cap, "residual_px": r["residual_motion_px"],
                             "amp_end": sm.amplitude_mm(t_end, segs), "amp_cap": sm.amplitude_mm(t_cap, segs),
                             "img_px_per_mm": _image_gain(sst, size, sm, top, angle),
                             "img_px_per_mm_end": _image_gain(sst, size, sm, top,
                                                              sim.turntable.motion.angle_at(t_end))})
        move_s = _union_s(segs, t0)
        steps = _shaped_steps(sim.turntable.motion, sm, t0)
        first = d.capturer.identification  # the first step's fit: what the shaper was made for
        ident = first.fit.estimate() if first is not None and first.fit is not None else d.capturer.sway
        return {"seed": seed, "total_s": total, "move_s": move_s, "views": per_view, "sway": sm,
                "phases": {"rotate": d.timings["rotate"], **d.capturer.timings},
                "warnings": sum(1 for r in recs if r.get("settle_warning")),
                "identified": None if ident is None else (ident.freq_hz, ident.damping_ratio),
                "shaped": bool(getattr(devices.turntable, "shaper", ())), "shaped_steps": steps}
    finally:
        devices.close()
        sim.close()


def _shaped_steps(motion, sm, since: float) -> list[float]:
    """For every shaped move of the scan: the swing it leaves on a plant at rest, relative
    to the same move unshaped (the sway model's truth, each from rest: the shaper's own
    effect, without the swing the previous view left, which a capture at the threshold
    carries into the next move)."""
    from firmware_sim.motion import Move, ShapedMove

    out = []
    for m in motion.moves():
        if not isinstance(m, ShapedMove) or m.t0 < since:
            continue
        plain = Move(m.t0, m.start_deg, m.delta_deg, m.v_max, m.a_max)
        a_plain = sm.amplitude_mm(plain.t_end, plain.accel_segments())
        out.append(sm.amplitude_mm(m.t_end, m.accel_segments()) / a_plain if a_plain > 0 else 0.0)
    return out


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


def _scan_batch(st, prof, seeds, views: int, size, settle_width: int, mode: str, delay_s: float | None,
                tmp: Path, jobs: int = 1) -> list[dict]:
    """Every seedling of the batch in one mode (the one place a batch is scanned)."""
    return _scan_many(jobs, [(st, prof, s, views, size, settle_width, mode, delay_s, tmp / f"{mode}{s}")
                             for s in seeds])


def _summary(runs: list[dict], thr_mm_s: float, exposure_s: float, interval_s: float, px_per_mm: float,
             thr_px: float, limit_runs: list[dict] | None = None) -> dict:
    """total_s, the physical limit (of `limit_runs`' moves, default the mode's own), over_limit,
    worst residual at capture (image and 3-D), phases."""
    limit = 0.0
    for a in (limit_runs or runs):
        sm = a["sway"]
        true_settle = [max(math.log(max(v["amp_end"] * sm.omega, 1e-12) / thr_mm_s), 0.0) / sm.sigma
                       for v in a["views"]]
        limit += a["move_s"] + sum(true_settle) + exposure_s * len(a["views"])
    limit_img = 0.0
    for a in (limit_runs or runs):
        sm = a["sway"]
        limit_img += a["move_s"] + exposure_s * len(a["views"]) + sum(
            max(math.log(max(v["amp_end"] * sm.omega * interval_s * v["img_px_per_mm_end"], 1e-12) / thr_px), 0.0)
            / sm.sigma for v in a["views"])
    total = sum(r["total_s"] for r in runs)
    res_img = [v["amp_cap"] * r["sway"].omega * interval_s * v["img_px_per_mm"] for r in runs for v in r["views"]]
    res_3d = [v["amp_cap"] * r["sway"].omega * interval_s * px_per_mm for r in runs for v in r["views"]]
    return {"total_s": round(total, 3), "limit_s": round(limit, 3), "over_limit": round(total / limit, 3),
            "limit_image_s": round(limit_img, 3), "over_limit_image": round(total / limit_img, 3),
            "worst_residual_px": round(max(res_img), 4), "worst_residual_3d_px": round(max(res_3d), 4),
            "views_over_threshold": sum(1 for x in res_img if x > thr_px),
            "settle_warnings": sum(r["warnings"] for r in runs),
            "phases_s": {k: round(sum(r["phases"][k] for r in runs), 3) for k in ("rotate", "settle", "capture", "write")}}


def _run(args) -> int:
    from station.config import load_profile, load_station

    if args.jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {args.jobs}")
    st = load_station(args.station)
    prof = load_profile(args.profile)
    views = max(2, min(int(args.views), 60))  # the turntable sim keeps 64 moves of history
    w, h = (int(x) for x in args.size.lower().split("x"))
    st = binned(st, w, h)
    front = st.cameras[0]
    # px per mm at the plant, at the bench resolution; frame-to-frame motion = speed * frame interval
    px_per_mm = front.nominal_intrinsics().scaled(w, h).fx / math.hypot(front.position_mm[0], front.position_mm[2])
    thr_mm_s = prof.settle.threshold_px / (px_per_mm * prof.settle.frame_interval_s)
    prof = dataclasses.replace(prof, scan=dataclasses.replace(prof.scan, views=views))
    if args.seed < 0:
        raise SystemExit(f"--seed must be >= 0, got {args.seed}")
    seeds = pick_batch(args.seedlings, max(args.population, args.seedlings), prof.species, thr_mm_s, args.seed)
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        raise SystemExit(f"--modes: unknown mode(s) {', '.join(bad) or '(none)'} (expected {', '.join(MODES)})")
    if "fixed" in modes and "adaptive" not in modes:
        raise SystemExit("--modes: fixed needs adaptive (the batch's fixed delay comes from the adaptive run)")
    t_wall = time.perf_counter()
    runs: dict[str, list[dict]] = {}
    delay = None
    with tempfile.TemporaryDirectory(prefix="bench-scan-") as tmp:
        for mode in ("adaptive", "fixed", "predictive", "shaped"):
            if mode not in modes:
                continue
            if mode == "fixed":
                # the batch's fixed delay: residual motion at every view no larger than adaptive's
                need = []
                for a in runs["adaptive"]:
                    sm = a["sway"]
                    for v in a["views"]:
                        need.append(max(math.log(max(v["amp_end"], 1e-12) / max(v["amp_cap"], 1e-12)) / sm.sigma, 0.0))
                delay = max(need)
            mprof = mode_profile(prof, mode, args.shaper)
            runs[mode] = _scan_batch(st, mprof, seeds, views, (w, h), args.settle_width, mode, delay, Path(tmp),
                                     args.jobs)
    exposure_s = prof.capture.exposure_us * 1e-6
    interval = prof.settle.frame_interval_s
    base = runs.get("adaptive") or runs.get("predictive") or next(iter(runs.values()))
    summaries = {m: _summary(runs[m], thr_mm_s, exposure_s, interval, px_per_mm, prof.settle.threshold_px,
                             None if m == "shaped" else base) for m in MODES if m in runs}
    limit = summaries[next(m for m in ("adaptive", "predictive", "fixed") if m in summaries)]["limit_s"] \
        if any(m in summaries for m in ("adaptive", "predictive", "fixed")) else None
    per = []
    for i, a in enumerate(base):
        sm = a["sway"]
        true_settle = [max(math.log(max(v["amp_end"] * sm.omega, 1e-12) / thr_mm_s), 0.0) / sm.sigma
                       for v in a["views"]]
        row = {"seed": a["seed"], "natural_freq_hz": round(sm.natural_freq_hz, 3),
               "damping_ratio": round(sm.damping_ratio, 4),
               "true_settle_s_mean": round(float(np.mean(true_settle)), 3),
               "settle_warnings": a["warnings"]}
        if "adaptive" in runs:
            row["adaptive_settle_s_mean"] = round(runs["adaptive"][i]["phases"]["settle"] / views, 3)
        for m in ("predictive", "shaped"):
            if m in runs:
                r = runs[m][i]
                row[f"{m}_settle_s_mean"] = round(r["phases"]["settle"] / views, 3)
                if r["identified"] is not None:
                    f, z = r["identified"]
                    row[f"{m}_identified_freq_hz"] = round(f, 3)
                    row[f"{m}_identified_damping"] = round(z, 4)
                    row[f"{m}_freq_rel_err"] = round(abs(f - sm.natural_freq_hz) / sm.natural_freq_hz, 4)
                if m == "shaped":
                    row["shaped_moves"] = r["shaped"]
                    if r["shaped_steps"]:
                        row["shaped_step_swing_rel_max"] = round(max(r["shaped_steps"]), 4)
        per.append(row)
    if "shaped" in runs:
        errs = [abs(r["identified"][0] - r["sway"].natural_freq_hz) / r["sway"].natural_freq_hz
                if r["identified"] is not None else math.inf for r in runs["shaped"]]
        summaries["shaped"]["identified_freq_rel_err_max"] = round(max(errs), 4) if errs else None
        summaries["shaped"]["shaper"] = mode_profile(prof, "shaped", args.shaper).scan.shaper
        summaries["shaped"]["shaped_seedlings"] = sum(1 for r in runs["shaped"] if r["shaped"])
        steps = [x for r in runs["shaped"] for x in r["shaped_steps"]]
        # the swing a shaped step leaves, relative to the same step unshaped (truth, from rest)
        summaries["shaped"]["shaped_step_swing_rel_max"] = round(max(steps), 4) if steps else None
        summaries["shaped"]["shaped_step_swing_rel_mean"] = round(float(np.mean(steps)), 4) if steps else None
    figures = {"seedlings": len(seeds), "views": views, "clock": "simulated seconds (write: real seconds)",
               "camera_size": f"{w}x{h}", "first_seed": args.seed, "seeds": list(seeds)}
    if "adaptive" in runs:
        adaptive_s = summaries["adaptive"]["total_s"]
        figures["adaptive_s"] = adaptive_s
        if "fixed" in runs:
            fixed_s = summaries["fixed"]["total_s"]
            figures.update({"fixed_s": fixed_s, "speedup": round(fixed_s / adaptive_s, 3),
                            "fixed_delay_s": round(delay, 3)})
        figures.update({"physical_limit_s": limit, "adaptive_over_limit": round(adaptive_s / limit, 3),
                        "phases_s": summaries["adaptive"]["phases_s"]})
        if "fixed" in runs:
            figures["fixed_phases_s"] = summaries["fixed"]["phases_s"]
    elif limit is not None:
        figures["physical_limit_s"] = limit
    if "shaped" in runs:
        figures["physical_limit_shaped_s"] = summaries["shaped"]["limit_s"]
    figures["per_seedling"] = per
    figures["modes"] = summaries
    figures["bench_wall_s"] = round(time.perf_counter() - t_wall, 1)
    figures["jobs"] = args.jobs
    emit(f"station bench scan --sim: {len(seeds)} seedlings x {views} views (simulated clock)", figures, args.json)
    print()
    print(modes_table(summaries, prof.settle.threshold_px))
    return 0


def modes_table(summaries: dict, threshold_px: float) -> str:
    """The per-mode figures the issue asks for, one row per mode (the same numbers as the JSON)."""
    head = f"| mode | total s | limit s | over limit | worst residual px | views over {threshold_px:g} px |"
    lines = [head, "|---|---|---|---|---|---|"]
    for m in MODES:
        if m not in summaries:
            continue
        s = summaries[m]
        lines.append(f"| {m} | {s['total_s']:.1f} | {s['limit_s']:.1f} | {s['over_limit']:.2f} | "
                     f"{s['worst_residual_px']:.3f} | {s['views_over_threshold']} |")
    if "shaped" in summaries and summaries["shaped"].get("identified_freq_rel_err_max") is not None:
        lines.append(f"shaped: identified frequency within {100 * summaries['shaped']['identified_freq_rel_err_max']:.1f} % "
                     f"of the truth for every seedling")
    return "\n".join(lines)
