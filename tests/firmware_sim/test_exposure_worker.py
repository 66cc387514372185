"""Triggered exposures rendered in each camera's own process (firmware_sim/exposure_worker.py).

The worker is only worth having if its frames are the camera's own: the same bytes, the
same sub-instants, the same ground-truth maps, for a seedling that still sways and one
that stands still; and if anything goes wrong with it (a part it cannot be sent, a dead
process) the camera renders the frame itself, the same again.
"""

from __future__ import annotations

import numpy as np
import pytest

from firmware_sim.camera import SimCamera
from firmware_sim.motion import MotionPlan
from firmware_sim.world.mesh import MeshPart
from firmware_sim.world.population import draw_spec
from firmware_sim.world.scene import StationWorld, demo_cameras
from firmware_sim.world.seedling import build_seedling
from station.clock import VirtualClock
from station.hardware.protocols import CameraSettings, grab_together

W, H = 320, 229
SEED = 3


def _rig(parallel: bool, extra_part: MeshPart | None = None):
    clock = VirtualClock()
    world = StationWorld(seedling=build_seedling(draw_spec(SEED)), motion=MotionPlan(), clock=clock)
    if extra_part is not None:
        world.seedling.parts.append(extra_part)
    cams = [SimCamera(n, world, m.intrinsics, m.pose, clock, seed=i, parallel_exposures=parallel)
            for i, (n, m) in enumerate(demo_cameras(W, H).items())]
    for c in cams:
        c.open()
    return clock, world, cams


def _captures(parallel: bool, views: int = 3, extra_part=None, between=None):
    """Per view and camera: (image, sub-instants, labels, depth); and the frames the
    workers rendered."""
    clock, world, cams = _rig(parallel, extra_part)
    out = []
    try:
        for v in range(views):
            m = world.motion.plan(clock.now(), 5.0, 45.0, 180.0)
            # even views while the table still turns (three sub-instants), odd ones long after
            clock.sleep((m.t_end - clock.now()) * 0.5 if v % 2 == 0 else m.t_end - clock.now() + 30.0)
            if between is not None:
                between(v, cams)
            frames = grab_together(cams, 2.0)
            out.append([(f.image.copy(), f.meta["sim_sub_instants"], c.sim_last_result.labels.copy(),
                         c.sim_last_result.depth.copy()) for f, c in zip(frames, cams)])
        used = [c.sim_worker_frames for c in cams]
    finally:
        for c in cams:
            c.close()
    return out, used


def _same(a, b) -> bool:
    return all(np.array_equal(x[0], y[0]) and x[1] == y[1] and np.array_equal(x[2], y[2])
               and np.array_equal(x[3], y[3]) for va, vb in zip(a, b) for x, y in zip(va, vb))


@pytest.fixture(scope="module")
def serial():
    return _captures(False)


def test_the_workers_frames_are_the_cameras_own(serial):
    frames, used = serial
    assert used == [0, 0]
    assert {x[1] for v in frames for x in v} == {1, 3}  # swaying and still views are both covered
    par, used = _captures(True)
    assert used == [3, 3]  # every capture of both cameras came from their processes
    assert _same(frames, par)


def test_a_part_that_cannot_be_pickled_is_rendered_by_the_camera(serial):
    """A test's ad-hoc part with a lambda albedo cannot go to the worker: the camera renders."""
    frames, _ = serial
    tag = MeshPart("tag", 0, np.array([[0.0, 500.0, 0.0], [1.0, 500.0, 0.0], [0.0, 501.0, 0.0]]),
                   np.array([[0, 1, 2]]), lambda p, t: np.ones((len(p), 3)), None, True, True)
    par, used = _captures(True, extra_part=tag)
    assert used == [0, 0]
    ref, _ = _captures(False, extra_part=tag)
    assert _same(ref, par)


def test_a_dead_worker_leaves_the_camera_rendering_on_its_own(serial, caplog):
    frames, _ = serial

    def kill_front(v, cams):
        if v == 1:
            cams[0]._worker._proc.kill()
            cams[0]._worker._proc.join()

    par, used = _captures(True, between=kill_front)
    assert used == [1, 3]  # the front camera's worker rendered view 0 only
    assert _same(frames, par)
    assert "render process lost" in caplog.text


def test_settle_frames_rendered_ahead_are_the_ones_the_settle_sees():
    """The daemon's settle (two cameras taking turns, two back-to-back frames a sample):
    with each camera rendering the second frame of its pair in its process, the frames,
    motions and the decision are those of the cameras alone, and about half the frames
    came from the processes."""
    from station.settle import wait_settled

    def settle(parallel):
        clock, world, cams = _rig(parallel)
        frames = []
        try:
            for c in cams:
                c.configure(CameraSettings(width=160, height=115))
                grab = c.grab
                c.grab = lambda timeout_s, grab=grab: frames.append(grab(timeout_s)) or frames[-1]
            move = world.motion.plan(clock.now(), 5.0, 45.0, 180.0)
            clock.sleep(move.t_end - 0.15 - clock.now())  # from the end of the move: blurred frames first
            res = wait_settled(cams, clock, threshold_px=0.3, consecutive=3, frame_interval_s=0.05,
                               max_wait_s=3.0, full_width=[640, 640])
            used = sum(c.sim_worker_frames for c in cams)
        finally:
            for c in cams:
                c.close()
        return res, [f.image for f in frames], used

    one, one_frames, none = settle(False)
    par, par_frames, used = settle(True)
    assert none == 0 and one.frames >= 8 and max(one.motions_px) > 1.0  # it watched a real sway
    assert (par.settle_time_s, par.frames, par.settled, par.motions_px) == \
        (one.settle_time_s, one.frames, one.settled, one.motions_px)
    assert len(par_frames) == len(one_frames) and all(np.array_equal(a, b) for a, b in zip(par_frames, one_frames))
    assert used >= one.frames // 2 - 1
