"""station/stages/__init__.py: running stages on a scan folder, with stages made here."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from station.config import load_profile, load_station
from station.scan.folder import ScanFolder
from station.stages import Stage, StageFailed, run_stages

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def folder(tmp_path):
    st = load_station(ROOT / "profiles" / "station-sim.yaml")
    prof = load_profile(ROOT / "profiles" / "massoniana-1y.yaml")
    return ScanFolder.create(tmp_path, "P-1", prof, st, {"cameras": {}, "warnings": []},
                             started_at=time.time(), views=2, cameras=["front", "oblique"])


def _stages(fail: str | None = None) -> dict[str, Stage]:
    def make(name):
        def run(ctx):
            if name == fail:
                raise StageFailed(f"{name}: the scan is unusable", {"counts": {"bad": 1}})
            return {"counts": {"n": len(name)}, "messages": [f"{name} done"]}
        return Stage(name, run)
    return {n: make(n) for n in ("a", "bb", "ccc")}


def test_stages_run_in_order_and_each_writes_its_record(folder):
    seen = []
    recs = run_stages(folder, stages=_stages(), on_stage=lambda n, r: seen.append((n, r is None)))
    assert [r["stage"] for r in recs] == ["a", "bb", "ccc"]
    assert seen == [("a", True), ("a", False), ("bb", True), ("bb", False), ("ccc", True), ("ccc", False)]
    rec = json.loads((folder.path / "stages" / "bb.json").read_text())
    assert rec["status"] == "ok" and rec["counts"] == {"n": 2} and rec["wall_s"] >= 0


def test_from_and_only_pick_the_stages(folder):
    assert [r["stage"] for r in run_stages(folder, from_stage="bb", stages=_stages())] == ["bb", "ccc"]
    assert [r["stage"] for r in run_stages(folder, only=["ccc", "a"], stages=_stages())] == ["ccc", "a"]
    with pytest.raises(KeyError, match="unknown stage"):
        run_stages(folder, from_stage="zz", stages=_stages())


def test_a_failing_stage_stops_the_run_and_its_record_says_why(folder):
    seen = []
    with pytest.raises(StageFailed, match="unusable"):
        run_stages(folder, stages=_stages(fail="bb"), on_stage=lambda n, r: seen.append(n))
    assert seen == ["a", "a", "bb"] and not (folder.path / "stages" / "ccc.json").exists()
    rec = json.loads((folder.path / "stages" / "bb.json").read_text())
    assert rec["status"] == "failed" and rec["error"] == "bb: the scan is unusable" and rec["counts"] == {"bad": 1}


def test_each_record_holds_its_own_stages_peak_memory(folder):
    """A stage's `peak_rss_mb` is the process's high-water mark while that stage ran: a big
    stage before a small one does not lend the small one its peak (which is how the 4K
    benchmark's 6.7 GB was traced to one step)."""
    import numpy as np

    def big(ctx):
        a = np.ones(300_000_000 // 8)  # 300 MB, touched
        return {"counts": {"n": int(a[-1])}}

    stages = {"big": Stage("big", big), "small": Stage("small", lambda ctx: {"counts": {}})}
    recs = {r["stage"]: r for r in run_stages(folder, stages=stages)}
    assert recs["big"]["peak_rss_mb"] > recs["small"]["peak_rss_mb"] + 250
    assert recs["small"]["peak_rss_mb"] > 10  # the process's own memory is still in it
