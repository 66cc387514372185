"""Time an earlier firmware_sim/render.py against the current one, side by side.

    git show 7bca0b7~1:firmware_sim/render.py > old_render.py
    .venv/bin/python scripts/render_ab.py old_render.py [FRAMES]

Both render the same fresh frames of the default seedling (front camera, the table
turned one step and long still before each), alternating which goes first, in one
process, at 1280 x 916 and 3840 x 2748; prints the median seconds per
`Renderer.render` and the ratio. A machine whose speed drifts between runs of
`station bench render` affects both sides of this comparison alike.
"""

from __future__ import annotations

import importlib.util
import statistics
import sys
import time

import firmware_sim.render as current
from firmware_sim.motion import MotionPlan
from firmware_sim.world.population import draw_spec
from firmware_sim.world.scene import StationWorld, demo_cameras
from firmware_sim.world.seedling import build_seedling
from station.clock import VirtualClock


def main(old_path: str, frames: int = 6) -> None:
    spec = importlib.util.spec_from_file_location("render_old", old_path)
    old = importlib.util.module_from_spec(spec)
    sys.modules["render_old"] = old  # dataclasses look their module up while it loads
    spec.loader.exec_module(old)
    clock = VirtualClock()
    world = StationWorld(seedling=build_seedling(draw_spec(0)), motion=MotionPlan(), clock=clock)
    for w, h in ((1280, 916), (3840, 2748)):
        cam = demo_cameras(w, h)["front"]
        r_old, r_new = old.Renderer(world.renderer.settings), current.Renderer(world.renderer.settings)
        t_old: list[float] = []
        t_new: list[float] = []
        for i in range(frames + 1):  # the first frame of each warms up and is not counted
            move = world.motion.plan(clock.now(), 5.0, 45.0, 180.0)
            clock.sleep(move.t_end - clock.now() + 120.0)
            posed, lights, on = world.scene_at(clock.now())
            pairs = ((r_old, t_old), (r_new, t_new))
            for renderer, times in (pairs if i % 2 else pairs[::-1]):
                renderer.clear_cache()
                t0 = time.perf_counter()
                renderer.render(posed, cam, lights, on)
                if i:
                    times.append(time.perf_counter() - t0)
        a, b = statistics.median(t_old), statistics.median(t_new)
        print(f"{w}x{h}: old {a:.3f} s, new {b:.3f} s per render (median of {frames}), ratio {a / b:.3f}")


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 6)
