"""The daemon's fault table: fault -> panel text, state, scan status, resumable.

One row per way a scan can go wrong mid-way, through the real daemon, drivers and
simulators (turntable slave on a pty, ray-cast cameras at 64 x 46, fixed settle): the
turntable's faults, the simulated cameras' faults, the operator's stop and e-stop.
Each fault is armed after the first view is captured; the row says what the operator
then sees (the panel's first line and a phrase of the message), which state the
station is in, what the scan folder says, and whether start-up would offer to resume it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pytest

from firmware_sim.faults import ALWAYS, Fault
from firmware_sim.station import SimulatedStation
from station.clock import VirtualClock
from station.config import load_profile, load_station
from station.daemon import Daemon
from station.panel_ui import Command
from station.scan.folder import ScanFolder, find_interrupted
from station.scan_run import ScanHost

ROOT = Path(__file__).resolve().parents[1]
VIEWS = 3


@dataclass(frozen=True)
class Row:
    name: str
    arm: Callable[[SimulatedStation, Daemon], None]  # after view 1 is captured
    head: str  # the panel's first line
    says: str  # a phrase of the panel's text (lower case)
    state: str
    scan_status: str
    resumable: bool


def _cam(sim, d, name="oblique"):
    return d.devices.cameras[name]


ROWS = [
    Row("turntable stall", lambda sim, d: sim.turntable.faults.arm(Fault.STALL, value=2.0),
        "FAULT", "stalled", "fault", "scanning", True),
    Row("lost steps beyond corrections", lambda sim, d: sim.turntable.faults.arm(Fault.LOSE_STEPS, times=ALWAYS,
                                                                                 value=1.0),
        "FAULT", "did not arrive", "fault", "scanning", True),
    Row("turntable silent", lambda sim, d: sim.turntable.faults.arm(Fault.SILENT, times=ALWAYS),
        "FAULT", "turntable: no answer", "fault", "scanning", True),
    Row("camera timeouts", lambda sim, d: _cam(sim, d).sim_fail_next(1000),
        "FAULT", "camera oblique", "fault", "scanning", True),
    Row("camera unplugged", lambda sim, d: _cam(sim, d).sim_unplug(),
        "FAULT", "camera oblique", "fault", "scanning", True),
    Row("operator stop", lambda sim, d: d.request(Command("stop")),
        "Scan stopped", "marked incomplete", "idle", "incomplete", False),
    Row("operator e-stop", lambda sim, d: d.request(Command("estop")),
        "E-STOP", "e-stop pressed", "estop", "scanning", True),
]


@pytest.fixture(scope="module")
def configs():
    station = load_station(ROOT / "profiles" / "station-sim.yaml")
    station = dataclasses.replace(station, turntable=dataclasses.replace(station.turntable, timeout_s=1.0,
                                                                         retries=1))
    base = load_profile(ROOT / "profiles" / "massoniana-1y.yaml")
    profile = dataclasses.replace(base, settle=dataclasses.replace(base.settle, mode="fixed", fixed_delay_s=0.2))
    return station, profile


@pytest.mark.parametrize("row", ROWS, ids=lambda r: r.name)
def test_fault_table(row, configs, tmp_path):
    station, profile = configs
    clock = VirtualClock()
    sim = SimulatedStation(station, clock, seed=3, camera_size=(64, 46), data_dir=tmp_path, with_panel=False)
    st = sim.start()
    devices = sim.devices()
    armed = []

    def on_progress(done: int, views: int, phase: str) -> None:
        if phase == "captured" and done == 1 and not armed:
            armed.append(True)
            row.arm(sim, d)

    d = Daemon(st, profile, devices, clock, data_dir=tmp_path, views=VIEWS, settle_width=64,
               on_progress=on_progress, queue_jobs=False)
    try:
        assert isinstance(d, ScanHost)
        d.start_up()
        out = d.scan("P-1")
        assert armed, "the fault was never armed (the scan ended before view 2)"
        screen = d.ui.render()
        assert screen[0] == row.head, screen
        assert row.says in " ".join(screen).lower(), screen
        assert d.machine.state == row.state
        folder = ScanFolder.open(out.folder.path)
        assert folder.status()["status"] == row.scan_status
        assert (folder.path in [f.path for f in find_interrupted(tmp_path)]) == row.resumable
        assert {v for _, v in folder.captured()} >= {0}  # what was captured before stays
        assert not any(sim.turntable.lights) or row.name == "turntable silent"  # lights off (if reachable)
    finally:
        sim.turntable.faults.clear()
        devices.close()
        sim.close()


def test_a_refused_homing_at_start_up_is_a_fault_before_any_scan(configs, tmp_path):
    station, profile = configs
    clock = VirtualClock()
    sim = SimulatedStation(station, clock, seed=3, camera_size=(64, 46), data_dir=tmp_path, with_panel=False)
    st = sim.start()
    devices = sim.devices()
    try:
        sim.turntable.faults.arm(Fault.REFUSE_HOME)
        d = Daemon(st, profile, devices, clock, data_dir=tmp_path, views=VIEWS, settle_width=64, queue_jobs=False)
        d.start_up()
        screen = d.ui.render()
        assert screen[0] == "FAULT" and "no index mark" in " ".join(screen).lower()
        assert d.machine.state == "fault" and not (tmp_path / "scans").exists()
    finally:
        devices.close()
        sim.close()
