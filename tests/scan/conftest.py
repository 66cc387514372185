"""Shared fixtures for the scan-folder tests: the real sim station and the massoniana profile."""

from __future__ import annotations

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
