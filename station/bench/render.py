"""`station bench render`: how fast the simulated camera makes images, and its memory.

Why it matters: every synthetic scan (72 views x cameras) and every settle check in the
simulator waits on the renderer, so its images per second bound how long tests, demos
and synthetic data sets take. Measured through `SimCamera.grab` (render, anti-aliasing,
sensor noise) on the default seedling, after one warm-up frame per resolution (that
frame builds the per-pixel ray cache; its time is reported apart).
"""

from __future__ import annotations

import resource
import time

from station.bench.report import emit

RESOLUTIONS = ((1280, 916), (3840, 2748))


def register(sub) -> None:
    p = sub.add_parser("render", help="simulated camera: images per second and peak memory")
    p.add_argument("--frames", type=int, default=3, help="timed frames per resolution (default 3)")
    p.add_argument("--seed", type=int, default=0, help="population seed of the seedling (default 0)")
    p.add_argument("--json", metavar="PATH", help="also write the figures as JSON here")
    p.set_defaults(func=_run)


def measure(frames: int = 3, seed: int = 0, resolutions=RESOLUTIONS) -> dict:
    """The figures: {"images_per_s": {"WxH": ...}, "peak_rss_mb": ..., ...}."""
    from firmware_sim.camera import SimCamera
    from firmware_sim.motion import MotionPlan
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
    native = demo_cameras(3840, 2748)["front"]
    cam = SimCamera("front", world, native.intrinsics, native.pose, clock, noise_sigma=1.0, seed=seed)
    cam.open()
    ips, first, edge = {}, {}, {}
    for w, h in resolutions:
        key = f"{w}x{h}"
        cam.configure(CameraSettings(width=w, height=h))
        t0 = time.perf_counter()
        cam.grab(5.0)
        first[key] = time.perf_counter() - t0
        t0 = time.perf_counter()
        for _ in range(frames):
            cam.grab(5.0)
        ips[key] = frames / (time.perf_counter() - t0)
        edge[key] = cam.sim_last_result.edge_fraction
    return {
        "images_per_s": ips,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "first_image_s": first,
        "antialiased_pixel_fraction": edge,
        "triangles": int(sum(len(p.triangles) for p in world.parts())),
        "supersample": world.renderer.settings.supersample,
        "frames": frames,
    }


def _run(args) -> int:
    emit("station bench render (SimCamera.grab, default seedling)", measure(args.frames, args.seed),
         args.json)
    return 0
