"""`station bench process`: its sizes and the station file it scans each size with.

The benchmark itself (a 72-view scan per size, minutes each) is run by hand; these pin
down what its figures rest on: every size is the same lens on a re-binned sensor (the
same field of view), and a bad --sizes is a clear error."""

from __future__ import annotations

from pathlib import Path

import pytest

from station.bench.process import parse_sizes, station_file_for
from station.config import load_station

ROOT = Path(__file__).resolve().parents[2]


def test_sizes_parse_and_bad_ones_are_named():
    assert parse_sizes("1280x916,3840x2748") == [(1280, 916), (3840, 2748)]
    with pytest.raises(ValueError, match="'12x' is not WxH"):
        parse_sizes("1280x916,12x")
    with pytest.raises(ValueError, match="too small"):
        parse_sizes("32x32")


def test_each_size_is_the_same_lens_on_a_rebinned_sensor(tmp_path):
    base = ROOT / "profiles/station-sim.yaml"
    st0 = load_station(base)
    st = load_station(station_file_for(base, (3840, 2748), tmp_path / "s.yaml"))
    for a, b in zip(st0.cameras, st.cameras):
        assert (b.width, b.height) == (3840, 2748)
        assert b.width * b.pixel_um == pytest.approx(a.width * a.pixel_um, rel=1e-6)  # same sensor size
        fa, fb = a.nominal_intrinsics(), b.nominal_intrinsics()
        assert fb.fx / fb.width == pytest.approx(fa.fx / fa.width, rel=1e-6)  # same field of view
        assert b.position_mm == a.position_mm and b.focal_mm == a.focal_mm


def test_a_scan_being_made_is_not_made_twice(tmp_path):
    """Two runs sharing a work folder (or one beside the scan a stopped run left running):
    the second is refused at once with the folder named; a kept complete scan is reused
    without the lock."""
    import argparse
    import json

    from station.bench.process import make_scan, scan_lock

    args = argparse.Namespace(seed=7, views=72, station=None, profile=None)
    data_dir = tmp_path / "1280x916" / "seed7_v72"
    with scan_lock(data_dir):
        with pytest.raises(RuntimeError, match=r"a scan is already being made in .*seed7_v72"):
            make_scan(tmp_path, (1280, 916), args)
        done = data_dir / "scans" / "20261217_P1_1"
        done.mkdir(parents=True)
        (done / "scan.json").write_text(json.dumps({"status": "complete"}))
        assert make_scan(tmp_path, (1280, 916), args) == (done, None)
    with scan_lock(data_dir):  # released
        pass
