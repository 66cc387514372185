"""SimCamera behaves like a camera: settings it cannot honour are reported, exposure sets
brightness and integrates motion, frames are deterministic per seed, faults are typed."""

import numpy as np
import pytest

from firmware_sim.camera import SimCamera
from firmware_sim.motion import MotionPlan
from firmware_sim.world.mesh import LABEL_BLOCK
from firmware_sim.world.scene import StationWorld, demo_cameras
from station.hardware.protocols import (Camera, CameraError, CameraLost, CameraSettings,
                                        CameraTimeout)
from station.clock import VirtualClock


def _rig(seed=0, noise=1.0, **kw):
    clock = VirtualClock()
    motion = MotionPlan()
    world = StationWorld(motion=motion, clock=clock)
    native = demo_cameras(3840, 2748)["oblique"]
    cam = SimCamera("oblique", world, native.intrinsics, native.pose, clock, noise_sigma=noise,
                    seed=seed, **kw)
    cam.open()
    cam.configure(CameraSettings(width=320, height=229))
    return cam, world, motion, clock


def test_is_a_camera_and_reports_what_it_cannot_do():
    cam, *_ = _rig()
    assert isinstance(cam, Camera)
    rep = cam.configure(CameraSettings(width=640, height=458, pixel_format="BayerRG12",
                                       exposure_us=5.0, gain_db=6.0, trigger=True))
    assert rep.applied == {"width": 640, "height": 458, "gain_db": 6.0, "trigger": True}
    assert "BayerRG12" in rep.unsupported["pixel_format"]
    assert "ExposureTime" in rep.unsupported["exposure_us"]
    assert cam.intrinsics.width == 640 and cam.intrinsics.fx == pytest.approx(cam.native.fx / 6)
    rep = cam.configure(CameraSettings(width=5000))
    assert "5000x458" in rep.unsupported["width"] and cam.intrinsics.width == 640
    f = cam.grab(1.0)
    assert f.image.shape == (458, 640, 3) and f.image.dtype == np.uint8


def test_grab_needs_open_and_advances_the_clock():
    cam, _, _, clock = _rig(frame_interval_s=0.25)
    t0 = clock.now()
    f = cam.grab(1.0)
    assert f.timestamp == t0 and clock.now() == pytest.approx(t0 + 0.25)
    assert f.camera == "oblique" and f.meta["index"] == 0
    cam.close()
    with pytest.raises(CameraError, match="not open"):
        cam.grab(1.0)


def test_exposure_sets_brightness():
    cam, world, _, _ = _rig(noise=0.0)
    block = world.render_result(cam.camera_model).labels == LABEL_BLOCK
    cam.configure(CameraSettings(exposure_us=5000.0))
    short = cam.grab(1.0).image[block].astype(float).mean()
    cam.configure(CameraSettings(exposure_us=10000.0))
    long = cam.grab(1.0).image[block].astype(float).mean()
    assert long / short == pytest.approx(2.0, rel=0.03)


def test_same_seed_same_frames_other_seed_other_frames():
    a, *_ = _rig(seed=11)
    b, *_ = _rig(seed=11)
    c, *_ = _rig(seed=12)
    fa = [a.grab(1.0).image for _ in range(2)]
    fb = [b.grab(1.0).image for _ in range(2)]
    fc = c.grab(1.0).image
    assert fa[0].tobytes() == fb[0].tobytes() and fa[1].tobytes() == fb[1].tobytes()
    assert fa[0].tobytes() != fa[1].tobytes()  # fresh noise per frame
    assert fa[0].tobytes() != fc.tobytes()


def test_frames_during_a_move_are_blurred_and_at_rest_are_sharp():
    cam, world, motion, clock = _rig(noise=0.0, ref_exposure_us=100_000.0)  # gain 1 at 100 ms
    cam.configure(CameraSettings(exposure_us=100_000.0))
    rest = cam.grab(1.0)
    assert rest.meta["sim_sub_instants"] == 1
    motion.plan(clock.now(), 90.0, 90.0, 300.0)
    clock.sleep(0.5)  # cruising at 90 deg/s: 9 deg across the exposure
    moving = cam.grab(1.0)
    assert moving.meta["sim_sub_instants"] == 3
    t = moving.timestamp
    mid = world.render(cam.camera_model, t + 0.05, gain=1.0)
    block_at = [world.render_result(cam.camera_model, t + dt).labels == LABEL_BLOCK
                for dt in (1 / 60, 0.05, 5 / 60)]
    ghost = (block_at[0] | block_at[2]) & ~block_at[1]  # where only the other instants see it
    assert ghost.sum() > 50
    lum = lambda img, m: img[m].astype(float).mean()
    assert lum(moving.image, ghost) > lum(mid, ghost) + 15  # ghosts of the block
    assert lum(moving.image, ghost) < lum(mid, block_at[1]) - 30  # fainter than the block
    clock.sleep(2.0)
    after = cam.grab(1.0)
    assert after.meta["sim_sub_instants"] == 1
    sharp = world.render(cam.camera_model, after.timestamp, gain=1.0)
    assert np.array_equal(after.image, sharp)
    assert after.meta["sim_turntable_deg"] == pytest.approx(90.0)


def test_timeouts_and_a_lost_device_are_typed():
    cam, _, _, clock = _rig()
    cam.configure(CameraSettings(exposure_us=200_000.0))
    t0 = clock.now()
    with pytest.raises(CameraTimeout, match="exceeds the grab timeout"):
        cam.grab(0.1)
    assert clock.now() == pytest.approx(t0 + 0.1)
    cam.configure(CameraSettings(exposure_us=10_000.0))
    cam.sim_fail_next(2)
    for _ in range(2):
        with pytest.raises(CameraTimeout):
            cam.grab(0.5)
    assert cam.grab(0.5).meta["index"] == 0
    cam.sim_unplug()
    with pytest.raises(CameraLost):
        cam.grab(0.5)
    with pytest.raises(CameraLost):
        cam.open()
    cam.sim_replug()
    cam.open()
    assert cam.grab(0.5).image.shape == (229, 320, 3)
