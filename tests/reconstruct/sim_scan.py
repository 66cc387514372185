"""Simulated scans for reconstruction tests: a data dir whose calibration is the simulator's
true cameras (what a perfect technician would store), then a real daemon scan.

Why not `station calibrate --sim`: its three routines take minutes, which belong to the
calibration tests (tests/calibration); here the subject is what comes after. The scan
itself goes through the real daemon, drivers and simulator, as `station scan --sim`.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def calibrate_from_truth(data_dir: Path, station) -> None:
    from firmware_sim.station import true_cameras
    from station.calibration.store import save_calibration

    for name, cam in true_cameras(station).items():
        save_calibration(data_dir, name, "camera", {"intrinsics": cam.intrinsics.to_dict()}, station=station.name)
        save_calibration(data_dir, name, "turntable", {"turntable": {"pose_at_zero": cam.pose.to_dict()}},
                         station=station.name)


def station_at(size: tuple[int, int], station_file: Path = ROOT / "profiles/station-sim.yaml"):
    """The station file's cameras binned to `size` (same lens, bigger pixels)."""
    from firmware_sim.station import binned_station
    from station.config import load_station

    return binned_station(load_station(station_file), *size)


def sim_scan(data_dir: Path, *, seed: int = 0, views: int = 24, size=(640, 458), species: str = "massoniana",
             calibrated: bool = True, profile_file: Path | None = None, settle_width: int = 160):
    """One complete simulated scan in `data_dir`; returns its ScanFolder."""
    from firmware_sim.station import SimulatedStation
    from station.clock import VirtualClock
    from station.config import load_profile
    from station.daemon import Daemon

    data_dir = Path(data_dir)
    st = station_at(size)
    if calibrated:
        calibrate_from_truth(data_dir, st)
    prof = load_profile(profile_file or ROOT / ("profiles/millet.yaml" if species == "millet"
                                                else "profiles/massoniana-1y.yaml"))
    clock = VirtualClock(start=time.time())
    sim = SimulatedStation(st, clock, seed=seed, species=species, data_dir=data_dir)
    sst = sim.start()
    try:
        devices = sim.devices(frame_interval_s=prof.settle.camera_frame_interval_s())
        daemon = Daemon(sst, prof, devices, clock, data_dir=data_dir, views=views, settle_width=settle_width)
        try:
            daemon.start_up()
            assert daemon.machine.state == "idle", daemon.last_fault
            outcome = daemon.scan(f"R{seed}", views)
        finally:
            devices.close()
    finally:
        sim.close()
    assert outcome.status == "complete", outcome.message
    return outcome.folder
