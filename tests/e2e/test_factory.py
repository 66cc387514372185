"""The device factory builds real drivers from a station file: GenICam cameras over a
real GenTL stack (viky.cti), the turntable driver over the simulator's link."""

from __future__ import annotations

import dataclasses

import pytest

from firmware_sim.turntable import SimTurntable
from station.clock import VirtualClock
from station.config import load_station
from station.hardware.factory import DeviceConfigError, build_camera, build_devices
from station.hardware.genicam_camera import GenICamCamera, genicam_producer_path
from station.hardware.protocols import CameraSettings

from e2e_rig import STATION


def test_factory_builds_genicam_cameras_and_the_modbus_turntable():
    clock = VirtualClock()
    base = load_station(STATION)
    sim = SimTurntable(clock)
    url = sim.serve("socket")
    cti = genicam_producer_path()
    cams = tuple(dataclasses.replace(c, driver="genicam", cti=cti, device=str(i), width=400, height=400)
                 for i, c in enumerate(base.cameras))
    st = dataclasses.replace(base, cameras=cams, panel=None,
                             turntable=dataclasses.replace(base.turntable, url=url))
    devices = build_devices(st, clock)
    try:
        assert devices.panel is None
        assert all(isinstance(c, GenICamCamera) for c in devices.cameras.values())
        cam = devices.cameras["front"]
        cam.open()
        rep = cam.configure(CameraSettings(width=400, height=400, exposure_us=20000.0))
        assert "exposure_us" in rep.unsupported  # viky.cti has no exposure node, and says so
        frame = cam.grab(5.0)
        assert frame.image.shape == (400, 400, 3) and frame.image.std() > 0
        devices.turntable.home()
        assert devices.turntable.status().homed
        devices.turntable.set_lights({0: True})
        assert sim.lights[0]
    finally:
        devices.close()
        sim.close()


def test_sim_camera_without_the_simulator_is_a_clear_error():
    st = load_station(STATION)
    with pytest.raises(DeviceConfigError, match="driver 'sim' needs the simulator"):
        build_camera(st.cameras[0], VirtualClock())
