"""Waiting out sway, measured on the simulated camera's frames of a swaying seedling."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from firmware_sim.camera import SimCamera
from firmware_sim.motion import MotionPlan
from firmware_sim.world.population import draw_spec
from firmware_sim.world.scene import StationWorld
from firmware_sim.world.seedling import build_seedling
from station.clock import VirtualClock
from station.config import load_station
from station.hardware.protocols import CameraSettings
from station.settle import MotionMeter, foreground_mask, wait_fixed, wait_settled

from pathlib import Path

STATION = Path(__file__).resolve().parents[1] / "profiles" / "station-sim.yaml"

FULL = (320, 229)  # the "full" resolution of these tests; settle frames at half of it
STEP = (5.0, 45.0, 180.0)


@pytest.fixture(scope="module")
def seedling():
    return build_seedling(draw_spec(0))  # a floppy one: f 1.6 Hz, damping 0.05


def _rig(seedling, settle_res=(160, 115)):
    cc = load_station(STATION).camera("front")
    clock = VirtualClock()
    motion = MotionPlan()
    world = StationWorld(seedling, motion, clock)
    cam = SimCamera("front", world, cc.sim_true_intrinsics().scaled(*FULL), cc.nominal_pose(), clock,
                    frame_interval_s=0.05, seed=1)
    cam.open()
    cam.configure(CameraSettings(width=settle_res[0], height=settle_res[1]))
    px_per_mm = cam.native.fx / np.linalg.norm(cc.position_mm) * 1.0  # at FULL resolution, ~ at the axis
    return clock, motion, cam, px_per_mm


def _step(clock, motion):
    m = motion.plan(clock.now(), *STEP)
    clock.advance(m.duration)
    return m.t_end


def test_meter_reads_known_shifts_and_ignores_noise(seedling):
    clock, motion, cam, _ = _rig(seedling, FULL)
    a = cam.grab(1.0).image
    b = cam.grab(1.0).image  # same still scene, fresh sensor noise
    meter = MotionMeter()
    meter.feed(a)
    assert meter.feed(b) < 0.1
    for shift in (0.5, 1.5, 3.0):
        moved = cv2.warpAffine(a, np.float32([[1, 0, shift], [0, 1, 0]]), (a.shape[1], a.shape[0]),
                               flags=cv2.INTER_LINEAR)
        meter.reset()
        meter.feed(a)
        assert meter.feed(moved) == pytest.approx(shift, rel=0.15, abs=0.05)
    assert foreground_mask(np.zeros((8, 8, 3), np.uint8)).sum() == 0


def test_adaptive_settle_waits_until_the_swing_has_decayed(seedling):
    clock, motion, cam, px_per_mm = _rig(seedling, FULL)  # settle frames 320 wide, as the daemon's
    t_end = _step(clock, motion)
    sm = seedling.sway_model
    thr = 0.15  # px at 320 x 229 (0.6 px at the station's 1280 x 916)
    res = wait_settled(cam, clock, thr, 3, 0.05, 8.0, full_width=FULL[0])
    assert res.settled and res.warning is None and res.residual_motion_px < thr
    t_dec = t_end + res.settle_time_s

    # the swing's frame-to-frame motion envelope at the top of the stem, from the sway model
    segs = motion.accel_segments()

    def envelope_px(t):
        return sm.amplitude_mm(t, segs) * 2 * math.pi * sm.natural_freq_hz * 0.05 * px_per_mm

    assert envelope_px(t_end) > 3 * thr  # there was a real swing to wait out
    assert envelope_px(t_dec) < 2.0 * thr  # ... it had decayed when the wait ended
    t_quiet = t_end + next(dt for dt in np.arange(0, 8, 0.05) if envelope_px(t_end + dt) < 0.5 * thr)
    assert t_dec <= t_quiet + 1.0  # and the wait did not go on much longer than needed
    assert res.frames < 40  # sparse sampling while the swing is large


def test_max_wait_ends_in_a_warning_not_a_silent_capture(seedling):
    clock, motion, cam, _ = _rig(seedling)
    _step(clock, motion)
    t0 = clock.now()
    res = wait_settled(cam, clock, 0.3, 3, 0.05, 0.4, full_width=FULL[0])
    assert not res.settled
    assert "still moving" in res.warning and "captured anyway" in res.warning
    assert res.residual_motion_px > 0.3
    assert 0.4 <= clock.now() - t0 < 0.7
    assert res.meta()["settle_warning"] == res.warning


def test_abort_and_fixed_delay(seedling):
    clock, motion, cam, _ = _rig(seedling)
    _step(clock, motion)
    calls = []
    res = wait_settled(cam, clock, 0.3, 3, 0.05, 8.0, full_width=FULL[0],
                       should_abort=lambda: calls.append(1) or len(calls) >= 2)
    assert res.warning == "aborted" and not res.settled and res.frames == 4

    _step(clock, motion)
    t0 = clock.now()
    fixed = wait_fixed(clock, 1.5, cam, 0.15, full_width=FULL[0])
    assert fixed.mode == "fixed" and fixed.frames == 2
    assert 1.5 <= clock.now() - t0 <= 1.5 + 0.06  # the delay, plus the last frame's readout
    assert math.isfinite(fixed.residual_motion_px)
    assert fixed.settled == (fixed.residual_motion_px < 0.15) == (fixed.warning is None)
    _step(clock, motion)
    long = wait_fixed(clock, 9.0, cam, 0.15, full_width=FULL[0])
    assert long.settled and long.residual_motion_px < 0.15  # 9 s: the swing is gone
    blind = wait_fixed(clock, 0.5)
    assert blind.settle_time_s == pytest.approx(0.5) and math.isnan(blind.residual_motion_px)
