"""Shared fixtures for the scan-folder tests: the real sim station and the massoniana profile,
and a small simulated station with its daemon (tiny frames, few views) for the paths that
only the daemon takes (re-capture on resume, a full disk)."""

from __future__ import annotations

import dataclasses
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from station.config import load_profile, load_station
from station.scan.folder import ScanFolder

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def station_cfg():
    return load_station(ROOT / "profiles" / "station-sim.yaml")


@pytest.fixture(scope="session")
def profile_cfg():
    return load_profile(ROOT / "profiles" / "massoniana-1y.yaml")


def _view_image(camera: str, view: int, h: int = 24, w: int = 32) -> np.ndarray:
    """A small image that differs per (camera, view), so hashes tell views apart."""
    rng = np.random.default_rng([view, len(camera), ord(camera[0])])
    return rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)


@pytest.fixture
def view_image():
    return _view_image


@pytest.fixture
def make_scan(tmp_path, station_cfg, profile_cfg):
    def make(views: int = 6, cameras=("front", "oblique"), plant: str = "P-1", data_dir: Path | None = None):
        return ScanFolder.create(data_dir or tmp_path, plant, profile_cfg, station_cfg,
                                 {"cameras": {c: {"id": f"{c}-cal-1"} for c in cameras},
                                  "warnings": ["front: calibration is 100 days old"]},
                                 started_at=time.time(), views=views, cameras=list(cameras))
    return make


@pytest.fixture
def sim_daemon(station_cfg, profile_cfg):
    """make(data_dir, views, **Daemon kwargs): a Daemon over a simulated station (real
    drivers on pseudo-terminals, ray-cast cameras at 64 x 46, fixed settle) - cheap
    enough for a few views per test."""
    from firmware_sim.station import SimulatedStation
    from station.clock import VirtualClock
    from station.daemon import Daemon

    profile = dataclasses.replace(profile_cfg, settle=dataclasses.replace(
        profile_cfg.settle, mode="fixed", fixed_delay_s=0.2))
    made = []

    def make(data_dir: Path, views: int = 3, **kw):
        clock = VirtualClock()
        sim = SimulatedStation(station_cfg, clock, seed=3, camera_size=(64, 46), data_dir=data_dir,
                               with_panel=False)
        st = sim.start()
        devices = sim.devices()
        made.append((sim, devices))
        return Daemon(st, profile, devices, clock, data_dir=data_dir, views=views, settle_width=64, **kw)

    yield make
    for sim, devices in made:
        devices.close()
        sim.close()


@pytest.fixture
def tmpfs():
    """mount(path, size): a real tmpfs at `path` (the disk that fills up); needs root.
    Where mounting is refused the test is skipped, saying so - never faked."""
    mounted = []

    def mount(path: Path, size: str) -> Path:
        path.mkdir(parents=True, exist_ok=True)
        try:
            r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                               capture_output=True, text=True, timeout=30)
        except OSError as e:
            pytest.skip(f"cannot mount a tmpfs to fill up ({e}): the disk-full path was not tested")
        if r.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs to fill up (needs root): {r.stderr.strip()}")
        mounted.append(path)
        return path

    yield mount
    for path in reversed(mounted):
        subprocess.run(["umount", "-l", str(path)], check=False, timeout=30)
