"""Shared fixtures: a virtual clock, the simulated turntable on each transport, and the
shipped station and profile made small for the fake-device tests."""

from __future__ import annotations

import dataclasses

import pytest

from firmware_sim.turntable import SimTurntable
from station.clock import VirtualClock


@pytest.fixture
def vclock() -> VirtualClock:
    return VirtualClock()


@pytest.fixture(params=["pty", "socket"])
def sim_turntable(request, vclock):
    """The simulated controller serving on a pty null-modem link or a socket:// port."""
    sim = SimTurntable(vclock, start_deg=123.4, speed_dps=45.0, accel_dps2=180.0,
                       homing_speed_dps=90.0)
    sim.serve(request.param)
    yield sim
    sim.close()


@pytest.fixture
def small_station_profile():
    """make(width, height, fixed_delay_s) -> (station, profile): the shipped sim station
    with every camera at width x height and the massoniana profile with a fixed settle
    delay (tests/test_capture.py, tests/test_scan_run.py: the logic, not the images)."""
    from station.config import DEFAULT_PROFILE, DEFAULT_STATION, load_profile, load_station

    def make(width: int, height: int, fixed_delay_s: float):
        st = load_station(DEFAULT_STATION)
        st = dataclasses.replace(st, cameras=tuple(dataclasses.replace(c, width=width, height=height)
                                                   for c in st.cameras))
        base = load_profile(DEFAULT_PROFILE)
        return st, dataclasses.replace(base, settle=dataclasses.replace(base.settle, mode="fixed",
                                                                          fixed_delay_s=fixed_delay_s))
    return make
