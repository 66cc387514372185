"""A shaped scan through the real daemon, drivers and simulators (the bench's own path):
the first step identifies the sway, every later move is MOVE_SHAPED, and the swing it
leaves is measured on the simulated plant."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from firmware_sim.motion import MotionPlan
from station.bench.scan import _scan_one, binned, mode_profile
from station.config import ConfigError, load_profile, load_station

ROOT = Path(__file__).resolve().parents[1]


def test_shaped_scan_identifies_the_sway_and_shapes_later_moves(tmp_path):
    st = binned(load_station(ROOT / "profiles" / "station-sim.yaml"), 160, 115)
    prof = load_profile(ROOT / "profiles" / "massoniana-1y.yaml")
    prof = mode_profile(dataclasses.replace(prof, scan=dataclasses.replace(prof.scan, views=2)), "shaped", "zv")
    # seed 0: 1.56 Hz, a real swing, identified within 0.3 %. `station bench scan` reports the
    # identification of every seedling of a batch and the swing its shaped steps start
    run = _scan_one(st, prof, 0, 2, (160, 115), 96, "shaped", None, tmp_path)
    sm = run["sway"]
    f, _ = run["identified"]
    assert f == pytest.approx(sm.natural_freq_hz, rel=0.10)
    assert run["shaped"]
    # the first move (homing, before view 0) identifies; every 5 deg step after it is shaped
    plan = MotionPlan()
    step = plan.plan(0.0, 5.0, prof.scan.speed_dps, prof.scan.accel_dps2)
    plain = sm.amplitude_mm(step.t_end, plan.accel_segments())  # what a plain step leaves
    for v in run["views"][1:]:
        # measured on the simulated plant (seed 0: 32 % of plain): most of it is the swing the
        # previous view left at its capture (at the threshold), which runs on through the move
        assert v["amp_end"] < 0.5 * plain
    # what the shaped steps themselves start, against the same steps unshaped (from rest)
    assert run["shaped_steps"] and max(run["shaped_steps"]) < 0.05
    folder = next((tmp_path / "scans").iterdir())
    events = [line for line in (folder / "events.jsonl").read_text().splitlines() if "sway_identified" in line]
    assert len(events) == 1 and '"impulses": [[0.0' in events[0]


def test_a_shaper_needs_the_predictive_settle(tmp_path):
    bad = tmp_path / "p.yaml"
    bad.write_text("profile:\n  name: x\n  species: massoniana\n  scan:\n    shaper: zv\n  settle:\n    mode: adaptive\n")
    with pytest.raises(ConfigError, match="shaper.*predictive"):
        load_profile(bad)
