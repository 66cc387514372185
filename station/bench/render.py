"""`station bench render`: how fast the simulated camera makes images, and its memory.

Why it matters: every synthetic scan (72 views x cameras) and every settle check in the
simulator waits on the renderer, so its images per second bound how long tests, demos
and synthetic data sets take. Measured through `SimCamera.grab` (render, anti-aliasing,
sensor noise) on the default seedling, after one warm-up frame per resolution (that
frame builds the per-pixel ray cache; its time is reported apart). Every timed frame is
a fresh view, as in a scan: the table turns 5 degrees and the sway dies out before it,
and the renderer keeps nothing of the scene from the frame before (it keeps, as in a
scan, what depends on the still camera alone: the pixel grid and the sample rays). The previous renderer
(`firmware_sim.render_reference`) is timed on the same frames next to it, and a 72-view
two-camera scan (the README's demo: 1280 x 916, adaptive settle, 320 px settle frames)
gives the wall time that a newcomer waits.
"""

from __future__ import annotations

import resource
import statistics
import tempfile
import time
from pathlib import Path

from station.bench.report import emit

RESOLUTIONS = ((1280, 916), (3840, 2748))
# one camera's fresh 1280 frames spread 0.17-0.25 s, so 3 left the rate to chance
DEFAULT_FRAMES = 8


def register(sub) -> None:
    p = sub.add_parser("render", help="simulated camera: images per second and peak memory")
    p.add_argument("--frames", type=int, default=DEFAULT_FRAMES,
                   help=f"timed frames per resolution (default {DEFAULT_FRAMES})")
    p.add_argument("--seed", type=int, default=0, help="population seed of the seedling (default 0)")
    p.add_argument("--json", metavar="PATH", help="also write the figures as JSON here")
    p.add_argument("--no-reference", action="store_true", help="do not time the previous renderer")
    p.add_argument("--scan-views", type=int, default=72,
                   help="views of the timed two-camera scan (default 72; 0 skips it)")
    p.set_defaults(func=_run)


def _turn(world, clock) -> None:
    """Turn the table one 5 degree step and wait until the sway is long gone (one render per grab)."""
    m = world.motion.plan(clock.now(), 5.0, 45.0, 180.0)
    clock.sleep(m.t_end - clock.now() + 120.0)


def _grab_rate(cam, world, clock, frames: int) -> tuple[float, float, dict]:
    """(images per second over `frames` fresh views, seconds of the first one, the timed
    frames' seconds: min, median, max)."""
    def fresh_view():
        _turn(world, clock)
        clear = getattr(world.renderer, "clear_cache", None)
        if clear is not None:
            clear()  # nothing kept from the frame before (a scan's capture has nothing to reuse)

    fresh_view()
    t0 = time.perf_counter()
    cam.grab(5.0)
    first = time.perf_counter() - t0
    times = []
    for _ in range(frames):
        fresh_view()
        t0 = time.perf_counter()
        cam.grab(5.0)
        times.append(time.perf_counter() - t0)
    spread = {"min": round(min(times), 4), "median": round(statistics.median(times), 4), "max": round(max(times), 4)}
    return frames / sum(times), first, spread


def measure(frames: int = DEFAULT_FRAMES, seed: int = 0, resolutions=RESOLUTIONS, reference: bool = True,
            scan_views: int = 0) -> dict:
    """The figures: {"images_per_s": {"WxH": ...}, "peak_rss_mb": ..., ...}; with
    `reference` also the previous renderer's rate, with `scan_views` > 0 the wall seconds
    of a scan of that many views with both cameras ("scan_72x2_wall_s" for 72)."""
    from firmware_sim.camera import SimCamera
    from firmware_sim.motion import MotionPlan
    from firmware_sim.render_reference import ReferenceRenderer
    from firmware_sim.world.population import draw_spec
    from firmware_sim.world.scene import StationWorld, demo_cameras
    from firmware_sim.world.seedling import build_seedling
    from station.clock import VirtualClock
    from station.hardware.protocols import CameraSettings

    if frames < 1:
        raise ValueError(f"--frames must be >= 1, got {frames}")
    clock = VirtualClock()
    seedling = build_seedling(draw_spec(seed))
    world = StationWorld(seedling=seedling, motion=MotionPlan(), clock=clock)
    fast = world.renderer
    native = demo_cameras(3840, 2748)["front"]
    cam = SimCamera("front", world, native.intrinsics, native.pose, clock, noise_sigma=1.0, seed=seed)
    cam.open()
    ips, first, spread, edge, ref_ips = {}, {}, {}, {}, {}
    for w, h in resolutions:
        key = f"{w}x{h}"
        cam.configure(CameraSettings(width=w, height=h))
        world.renderer = fast
        ips[key], first[key], spread[key] = _grab_rate(cam, world, clock, frames)
        edge[key] = cam.sim_last_result.edge_fraction
        if reference:
            world.renderer = ReferenceRenderer(fast.settings)
            ref_ips[key] = _grab_rate(cam, world, clock, frames)[0]
            world.renderer = fast
    fast.clear_cache()
    capture_ips = _capture_rates(world, clock, resolutions, frames, seed, parallel=True)
    capture_one = _capture_rates(world, clock, resolutions, frames, seed, parallel=False)
    out = {
        "images_per_s": ips,
        # both cameras of a capture, each rendering in its own process (as a scan's captures)
        "capture_images_per_s": capture_ips,
        "capture_one_process_images_per_s": capture_one,  # the same captures, rendered one after the other
        "capture_render_processes_speedup": {k: round(capture_ips[k] / capture_one[k], 3) for k in capture_ips},
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "first_image_s": first,
        # one camera's timed frames, each a fresh view: how far the rate's frames spread
        "frame_s": spread,
        "antialiased_pixel_fraction": edge,
        "triangles": int(sum(len(p.triangles) for p in world.parts())),
        "supersample": fast.settings.supersample,
        "frames": frames,
    }
    if reference:
        out["reference_images_per_s"] = ref_ips
        out["speedup"] = {k: round(ips[k] / ref_ips[k], 2) for k in ips}
    if scan_views > 0:
        # as `station scan --sim` makes it (each camera's captures in a process of its own),
        # and beside it with every render in the scan's process, as before
        out[f"scan_{scan_views}x2_wall_s"] = round(scan_wall_s(scan_views, seed), 1)
        out[f"scan_{scan_views}x2_one_process_wall_s"] = round(scan_wall_s(scan_views, seed, parallel=False), 1)
        out["scan_render_processes_speedup"] = round(out[f"scan_{scan_views}x2_one_process_wall_s"]
                                                     / max(out[f"scan_{scan_views}x2_wall_s"], 1e-9), 3)
    return out


def _capture_rates(world, clock, resolutions, frames: int, seed: int, parallel: bool) -> dict:
    """Images per second of two-camera captures (front and oblique triggered together, each
    camera rendering in its own process when `parallel`, else one after the other in this
    one), over `frames` fresh views per resolution."""
    from firmware_sim.camera import SimCamera
    from firmware_sim.world.scene import demo_cameras
    from station.hardware.protocols import CameraSettings, grab_together

    models = demo_cameras(3840, 2748)
    cams = [SimCamera(n, world, m.intrinsics, m.pose, clock, noise_sigma=1.0, seed=seed + i,
                      parallel_exposures=parallel) for i, (n, m) in enumerate(models.items())]
    out = {}
    try:
        for c in cams:
            c.open()
        for w, h in resolutions:
            for c in cams:
                c.configure(CameraSettings(width=w, height=h))
            spent = 0.0
            for k in range(frames + 1):  # the first capture starts the processes and their caches
                _turn(world, clock)
                t0 = time.perf_counter()
                grab_together(cams, 5.0)
                if k:
                    spent += time.perf_counter() - t0
            out[f"{w}x{h}"] = 2 * frames / spent
    finally:
        for c in cams:
            c.close()
    return out


def scan_wall_s(views: int = 72, seed: int = 0, parallel: bool = True) -> float:
    """Wall seconds of a simulated scan as `station scan --sim` makes it (the default
    station's two cameras at 1280 x 916, adaptive settle, 320 px settle frames, each
    camera's captures rendered in its own process unless `parallel` is False)."""
    from firmware_sim.station import SimulatedStation
    from station.clock import VirtualClock
    from station.config import DEFAULT_PROFILE, DEFAULT_STATION
    from station.config import load_profile, load_station
    from station.daemon import Daemon

    st, prof = load_station(DEFAULT_STATION), load_profile(DEFAULT_PROFILE)
    with tempfile.TemporaryDirectory(prefix="bench-render-scan-") as tmp:
        clock = VirtualClock(start=time.time())
        t0 = time.perf_counter()
        sim = SimulatedStation(st, clock, seed=seed, data_dir=Path(tmp))
        sst = sim.start()
        devices = sim.devices(frame_interval_s=prof.settle.camera_frame_interval_s(),
                              parallel_exposures=parallel)
        try:
            d = Daemon(sst, prof, devices, clock, data_dir=Path(tmp), views=views, settle_width=320,
                       queue_jobs=False)
            d.start_up()
            out = d.scan("BENCH", views)
            if out.status != "complete":
                raise RuntimeError(f"bench render: the timed scan ended {out.status}: {out.message}")
        finally:
            devices.close()
            sim.close()
        return time.perf_counter() - t0


def _run(args) -> int:
    emit("station bench render (SimCamera.grab, default seedling)",
         measure(args.frames, args.seed, reference=not args.no_reference, scan_views=args.scan_views), args.json)
    return 0
