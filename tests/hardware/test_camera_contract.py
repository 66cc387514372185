"""One contract, every camera: the `Camera` protocol as the station relies on it, run over
the GenICam driver on the real GenTL stack (viky.cti) and over the simulated camera.

What the daemon and the capture code assume of any camera (station/capture.py,
station/scan_run.py): it is a `Camera`; it refuses to grab until opened and after being
closed, with a CameraError; `configure` never raises for a setting the device cannot
honour but reports it (with a reason) and applies the rest; a grab returns an RGB8
frame of the configured size, named after the camera, stamped on the station's clock;
it can be opened again after a close. Each implementation's own tests cover the rest.
"""

from __future__ import annotations

import numpy as np
import pytest

from station.clock import VirtualClock
from station.hardware.protocols import Camera, CameraError, CameraSettings, ConfigureReport, Frame

W, H = 320, 240  # a size both can deliver (viky: 400 x 400 at most; the sim: its binned sensor)


def _genicam(clock):
    from station.hardware.genicam_camera import GenICamCamera, genicam_producer_path

    return GenICamCamera("front", str(genicam_producer_path()), 0, clock)


def _sim(clock):
    from firmware_sim.camera import SimCamera
    from firmware_sim.motion import MotionPlan
    from firmware_sim.world.scene import StationWorld, demo_cameras

    world = StationWorld(motion=MotionPlan(), clock=clock)
    native = demo_cameras(1280, 960)["front"]
    return SimCamera("front", world, native.intrinsics, native.pose, clock)


@pytest.fixture(params=["genicam", "sim"])
def camera(request):
    clock = VirtualClock()
    cam = {"genicam": _genicam, "sim": _sim}[request.param](clock)
    yield cam, clock
    cam.close()


def test_is_a_camera(camera):
    cam, _ = camera
    assert isinstance(cam, Camera) and cam.name == "front"


def test_grab_before_open_is_a_camera_error(camera):
    cam, _ = camera
    with pytest.raises(CameraError):
        cam.grab(1.0)


def test_configure_applies_what_it_can_and_reports_the_rest(camera):
    cam, _ = camera
    cam.open()
    rep = cam.configure(CameraSettings(width=W, height=H, exposure_us=20_000.0, gain_db=0.0, trigger=True))
    assert isinstance(rep, ConfigureReport)
    assert rep.applied.get("width") == W and rep.applied.get("height") == H
    for key in ("exposure_us", "gain_db", "trigger"):  # each either applied or said why not
        assert (key in rep.applied) != (key in rep.unsupported), key
        if key in rep.unsupported:
            assert isinstance(rep.unsupported[key], str) and rep.unsupported[key]
    bad = cam.configure(CameraSettings(width=100_000))  # no sensor is that wide: reported, not raised
    assert "width" in bad.unsupported and "width" not in bad.applied


def test_a_grab_is_an_rgb8_frame_of_the_configured_size_on_the_station_clock(camera):
    cam, clock = camera
    cam.open()
    cam.configure(CameraSettings(width=W, height=H))
    t = clock.now()
    frame = cam.grab(3.0)
    assert isinstance(frame, Frame) and frame.camera == "front"
    assert frame.image.shape == (H, W, 3) and frame.image.dtype == np.uint8
    assert frame.timestamp >= t and frame.timestamp <= clock.now()
    assert isinstance(frame.meta, dict)
    second = cam.grab(3.0)
    assert second.timestamp >= frame.timestamp


def test_closed_refuses_and_opens_again(camera):
    cam, _ = camera
    cam.open()
    cam.configure(CameraSettings(width=W, height=H))
    cam.grab(3.0)
    cam.close()
    with pytest.raises(CameraError):
        cam.grab(1.0)
    cam.open()
    cam.configure(CameraSettings(width=W, height=H))
    assert cam.grab(3.0).image.shape == (H, W, 3)


def test_a_triggered_exposure_is_collected_stamped_at_its_trigger(camera):
    from station.hardware.protocols import TriggeredCamera

    cam, clock = camera
    assert isinstance(cam, TriggeredCamera)
    cam.open()
    cam.configure(CameraSettings(width=W, height=H, trigger=True))
    t = clock.now()
    cam.trigger_exposure()
    clock.sleep(0.005)  # another camera's trigger, a register write...
    frame = cam.collect(3.0)
    assert frame.timestamp == pytest.approx(t) and frame.image.shape == (H, W, 3)
    assert clock.now() >= t
    # nothing pending: collect is a grab
    later = cam.collect(3.0)
    assert later.image.shape == (H, W, 3) and later.timestamp > frame.timestamp


def test_two_simulated_cameras_triggered_together_cost_one_frame_period():
    """The capture's cameras expose at one instant: one frame period on the clock, both
    frames stamped at the trigger (one after the other they cost two)."""
    from firmware_sim.camera import SimCamera
    from firmware_sim.motion import MotionPlan
    from firmware_sim.world.scene import StationWorld, demo_cameras
    from station.hardware.protocols import grab_together

    clock = VirtualClock()
    world = StationWorld(motion=MotionPlan(), clock=clock)
    cams = []
    for name, native in demo_cameras(320, 240).items():
        cam = SimCamera(name, world, native.intrinsics, native.pose, clock, exposure_us=20_000.0,
                        frame_interval_s=0.01)
        cam.open()
        cams.append(cam)
    t = clock.now()
    frames = grab_together(cams, 3.0)
    assert [f.camera for f in frames] == [c.name for c in cams]
    assert all(f.timestamp == pytest.approx(t) for f in frames)
    assert clock.now() - t == pytest.approx(0.02)  # one exposure
    t = clock.now()
    for c in cams:
        c.grab(3.0)
    assert clock.now() - t == pytest.approx(0.04)
