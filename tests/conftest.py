"""Shared fixtures: a virtual clock and the simulated turntable on each transport."""

from __future__ import annotations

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
