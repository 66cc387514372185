"""`station bench segment`: the issue's JSON keys, from both shipped models."""

from __future__ import annotations

import json

from station.cli import main


def test_bench_writes_the_issue_keys_for_both_models(tiny_data, tmp_path):
    out = tmp_path / "bench.json"
    assert main(["bench", "segment", "--data", str(tiny_data), "--split", "val", "--json", str(out)]) == 0
    figs = json.loads(out.read_text())
    assert figs["test_seedlings"] == 2
    for model in ("station", "pointnet2"):
        m = figs["models"][model]
        assert set(m["iou"]) == {"pot", "stem", "leaf"} and 0 <= m["miou"] <= 1 and 0 <= m["oa"] <= 1
        assert m["infer_s_per_seedling"] > 0
    assert figs["seed_paper"]["station"] == {"oa": 0.9430, "miou": 0.7872}
