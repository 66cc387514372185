"""`station bench traits`: which seedlings it draws and how it scores them. The benchmark
itself (30 simulated 72-view scans) is run by hand; its plumbing was run with n = 2."""

from __future__ import annotations

import pytest

from station.bench.traits import SEED_R2, scores, seedlings, stage_map


def test_seedlings_come_from_the_benchmark_range_and_alternate_species():
    assert seedlings(4, 0, "both") == [("massoniana", 5000), ("millet", 5001), ("massoniana", 5002),
                                       ("millet", 5003)]
    assert seedlings(2, 3, "millet") == [("millet", 5300), ("millet", 5301)]
    with pytest.raises(ValueError, match="--n"):
        seedlings(0, 0, "both")


def test_scores_are_r2_rmse_mape_against_the_truth():
    s = scores([11.0, 19.0, 30.0, None], [10.0, 20.0, 30.0, 40.0])
    assert s["n"] == 3 and s["not_measured"] == 1 and s["rmse"] == pytest.approx((2 / 3) ** 0.5, abs=1e-4)
    assert s["r2"] == pytest.approx(1 - 2 / 200, abs=1e-4)
    assert s["mape"] == pytest.approx((10 + 5 + 0) / 3, abs=1e-3)
    assert scores([1.0], [1.0])["r2"] is None
    assert SEED_R2["stem_length_mm"] == 0.7191


def test_truth_segmentation_stands_in_until_a_model_exists():
    stages = stage_map("truth")
    assert [n for n in ("reconstruction", "segmentation", "traits") if n in stages] == [
        "reconstruction", "segmentation", "traits"]


def test_trait_scores_pool_the_plants_with_a_truth_and_split_by_species():
    from station.bench.traits import trait_scores

    def row(sp, h, th, la=None, tla=None):
        return {"species": sp, "pred": {"plant_height_mm": h, "leaf_area_mm2": la},
                "true": {"plant_height_mm": th, "leaf_area_mm2": tla}}

    rows = [row("massoniana", 100.0, 101.0), row("massoniana", None, 250.0), row("millet", 50.0, 49.0, 10.0, 11.0),
            row("millet", 60.0, 62.0, 20.0, 19.0)]
    t = trait_scores(rows)
    assert t["plant_height_mm"]["n"] == 3 and t["plant_height_mm"]["not_measured"] == 1
    assert t["plant_height_mm"]["seed_r2"] == SEED_R2["plant_height_mm"]
    assert t["leaf_area_mm2"]["n"] == 2 and "seed_r2" not in t["leaf_area_mm2"]  # massoniana has no truth for it
    assert "leaf_area_mm2" not in trait_scores(rows[:2])


def test_the_reconstructions_accuracy_is_summed_up_against_its_targets():
    from station.bench.traits import accuracy_summary

    rows = [{"accuracy": {"mean_dist_mm": 0.4, "stem_completeness_1mm": 0.95, "height_rel_err": -0.03}},
            {"accuracy": {"mean_dist_mm": 1.2, "stem_completeness_1mm": 0.85, "height_rel_err": 0.01}},
            {"accuracy": None}]
    a = accuracy_summary(rows)
    assert a["mean_dist_mm"] == {"n": 2, "median": 0.8, "worst": 1.2, "target": 1.0, "meet": 1}
    assert a["stem_completeness_1mm"]["worst"] == 0.85 and a["stem_completeness_1mm"]["meet"] == 1
    assert a["height_rel_err"]["worst"] == -0.03 and a["height_rel_err"]["meet"] == 1
    assert "scale_rel_err" not in a


def test_score_only_reads_what_the_kept_scans_hold(tmp_path):
    """--score-only runs nothing: a processed scan is scored from its stages/, a scan not yet
    processed counts as not processed, a seedling not scanned yet is left out."""
    import argparse
    import json

    from station.bench.traits import measure
    from station.stages import record_file

    def scan(species, seed, processed):
        d = tmp_path / species / "1280x916" / f"seed{seed}_v72" / "scans" / "20261217_P1_1"
        (d / "stages").mkdir(parents=True)
        (d / "scan.json").write_text(json.dumps({"status": "complete"}))
        (d / "ground_truth.json").write_text(json.dumps({"plant_height_mm": 100.0 + seed - 5000}))
        if processed:
            for name in ("reconstruction", "segmentation", "traits"):
                (d / "stages" / record_file(name)).write_text(json.dumps(
                    {"status": "ok", "wall_s": 2.0, "accuracy": {"mean_dist_mm": 0.5}}))
            (d / "stages/traits.json").write_text(json.dumps({"status": "ok", "wall_s": 2.0, "plant_height_mm": 101.0 + seed - 5000,
                                                               "messages": []}))

    scan("massoniana", 5000, True)
    scan("millet", 5001, False)
    scan("massoniana", 5002, True)
    args = argparse.Namespace(n=4, seed=0, species="both", work=tmp_path, views=72, size="1280x916",
                              segmentation="model", score_only=True, jobs=1)
    f = measure(args)
    assert f["score_only"] and f["seeds"] == [5000, 5001, 5002]  # 5003 was never scanned
    assert f["failed"] == ["millet 5001: not processed: no " + record_file("reconstruction")]
    h = f["traits"]["plant_height_mm"]
    assert h["n"] == 2 and h["not_measured"] == 1 and h["rmse"] == 1.0
    assert f["reconstruction"]["massoniana"]["mean_dist_mm"]["meet"] == 2
    assert f["stage_s"]["traits"] == 4.0 and (tmp_path / "traits_scatter_seed0_n4_interim.png").is_file()
