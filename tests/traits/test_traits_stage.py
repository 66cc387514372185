"""The `traits` stage on a scan folder: segments.ply written from a simulated seedling's
truth-labelled surface samples (seed 3, the tests' range), the reports it writes, the
results CSV row, the registry's result and the panel's Ready screen; and the clouds
that cannot give every trait (no stem, no pot, no segments) give messages, not crashes."""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import numpy as np
import pytest

from firmware_sim.world.ground_truth import ground_truth
from firmware_sim.world.labelled_cloud import sample_surface
from firmware_sim.world.population import draw_spec
from firmware_sim.world.seedling import build_seedling
from station.cloud_io import write_ply
from station.config import load_profile, load_station
from station.panel_ui import PanelUI
from station.registry import Registry
from station.scan.folder import ScanFolder
from station.stages import StageFailed, run_stage
from station.stages import traits as traits_stage
from station.traits.report import CSV_COLUMNS, label_colours

ROOT = Path(__file__).resolve().parents[2]


def _scan(data_dir: Path, profile: str, plant: str = "P7") -> ScanFolder:
    st = load_station(ROOT / "profiles/station-sim.yaml")
    pr = load_profile(ROOT / "profiles" / profile)
    f = ScanFolder.create(data_dir, plant, pr, st, {}, time.time(), 2, ["front"])
    (f.path / "stages").mkdir(exist_ok=True)
    return f


def _segments(folder: ScanFolder, points, labels) -> None:
    lab = np.asarray(labels, np.uint8)
    write_ply(folder.path / "stages/segments.ply", points, label_colours(lab), fields={"label": lab})


def test_millet_seedling_end_to_end(tmp_path):
    seedling = build_seedling(draw_spec(3, "millet"))
    gt = ground_truth(seedling)
    s = sample_surface(seedling, 40000, np.random.default_rng(3))
    folder = _scan(tmp_path, "millet.yaml")
    _segments(folder, s.points - [0, gt["rim_y_mm"], 0], s.labels)  # the pot frame: rim at y = 0
    rec = run_stage(folder, traits_stage.STAGE)
    doc = json.loads((folder.path / "stages/traits.json").read_text())
    assert doc["schema"] == "station.traits/1" and doc["status"] == "ok"
    for k, tol in (("plant_height_mm", 0.03), ("ground_diameter_mm", 0.08), ("stem_length_mm", 0.08),
                   ("height_diameter_ratio", 0.10), ("leaf_area_mm2", 0.08)):
        assert doc[k] == pytest.approx(gt[k], rel=tol), k
        assert "method" in doc["methods"][k]
    assert doc["leaves"] and all(set(lf) >= {"label", "area_mm2"} for lf in doc["leaves"])
    assert sum(lf["area_mm2"] for lf in doc["leaves"]) == pytest.approx(doc["leaf_area_mm2"], rel=1e-3)
    assert doc["grade"]["graded"] and doc["grade"]["example"]
    for f in ("skeleton_raw.ply", "skeleton_refined.ply", "traits.png"):
        assert (folder.path / "stages" / f).stat().st_size > 100
    rows = list(csv.DictReader((tmp_path / "results.csv").open()))
    assert len(rows) == 1 and tuple(rows[0]) == CSV_COLUMNS and rows[0]["plant_id"] == "P7"
    run_stage(folder, traits_stage.STAGE)  # a rerun replaces the scan's row
    assert len(list(csv.DictReader((tmp_path / "results.csv").open()))) == 1
    last = Registry(tmp_path).last_result()
    assert last["plant_id"] == "P7" and last["text"] == rec["grade"]["text"]
    ui = PanelUI(None)
    ui.show_idle()
    ui.poll_last_result(lambda: Registry(tmp_path), now=100.0)
    lines = ui.render()
    assert lines[0] == "Ready" and lines[2].startswith("Last P7: grade")


def test_no_stem_no_pot_and_no_segments_give_messages(tmp_path):
    rng = np.random.default_rng(0)
    leaf = rng.uniform([-20, 10, -20], [20, 60, 20], (800, 3))
    folder = _scan(tmp_path, "massoniana-1y.yaml", "P8")
    _segments(folder, leaf, np.full(len(leaf), 2))
    doc = run_stage(folder, traits_stage.STAGE)
    assert doc["status"] == "ok"
    for k in ("plant_height_mm", "ground_diameter_mm", "stem_length_mm", "height_diameter_ratio"):
        assert doc[k] is None
    assert any("no stem points" in m for m in doc["messages"])
    assert any("no pot points" in m for m in doc["messages"])
    assert doc["crown_width_mm"] > 30  # what can be measured is
    assert doc["grade"]["graded"] is False and doc["grade"]["text"].startswith("not graded: ")
    ui = PanelUI(None)
    ui.show_idle()
    ui.poll_last_result(lambda: Registry(tmp_path), now=0.0)
    assert "not graded" in " ".join(ui.render())
    empty = _scan(tmp_path, "massoniana-1y.yaml", "P9")
    with pytest.raises(StageFailed, match="segments.ply not found"):
        run_stage(empty, traits_stage.STAGE)
    assert json.loads((empty.path / "stages/traits.json").read_text())["status"] == "failed"


def test_panel_poll_survives_a_broken_registry():
    ui = PanelUI(None)
    ui.show_idle()

    def broken():
        raise OSError("disk gone")

    ui.poll_last_result(broken, now=0.0)
    assert ui.render()[2] == "START=scan BACK=del"


def test_a_plant_taller_than_the_frame_gets_no_height_but_the_rest(tmp_path):
    """When the reconstruction found the plant's top outside every camera's frame
    (reconstruction.json frame_top), the cloud's top is the frame's: the height, the crown's
    height and the ratio are null with the reason, the diameter and the length are still
    measured, and the plant is not graded."""
    seedling = build_seedling(draw_spec(5, "massoniana"))
    gt = ground_truth(seedling)
    s = sample_surface(seedling, 40000, np.random.default_rng(5))
    folder = _scan(tmp_path, "massoniana-1y.yaml", "P10")
    _segments(folder, s.points - [0, gt["rim_y_mm"], 0], s.labels)
    seen = run_stage(folder, traits_stage.STAGE)
    assert seen["plant_height_mm"] == pytest.approx(gt["plant_height_mm"], rel=0.03)
    record = {"frame_top": {"views_cut": {"front": [70, 72], "oblique": [72, 72]}, "plant_top_in_view": False}}
    (folder.path / "stages/reconstruction.json").write_text(json.dumps(record))
    doc = run_stage(folder, traits_stage.STAGE)
    for k in ("plant_height_mm", "height_diameter_ratio", "crown_height_mm"):
        assert doc[k] is None, k
    assert any("taller than the cameras' field of view" in m and "front 70 of 72" in m for m in doc["messages"])
    for k in ("ground_diameter_mm", "stem_length_mm", "crown_width_mm"):
        assert doc[k] == seen[k], k
    assert doc["grade"]["graded"] is False and "field of view" in doc["grade"]["text"]
    assert doc["grade"]["panel"] == "not graded: no height"
    ui = PanelUI(None)
    ui.show_idle()
    ui.poll_last_result(lambda: Registry(tmp_path), now=0.0)
    assert ui.render()[2:4] == ["Last P10: not", "graded: no height"]
    # the front camera framing the top in most views is enough
    record["frame_top"] = {"views_cut": {"front": [10, 72], "oblique": [72, 72]}, "plant_top_in_view": True}
    (folder.path / "stages/reconstruction.json").write_text(json.dumps(record))
    assert run_stage(folder, traits_stage.STAGE)["plant_height_mm"] == seen["plant_height_mm"]


def test_bark_flagged_points_join_the_stem_for_the_skeleton(tmp_path):
    """segments.ply's `hidden_stem` flags (the reconstruction's bark in the crown) say where
    the stem runs: the traits stage adds them to the stem, so a stem the network called
    leaf above 40 mm is still measured to its top when those points carry the flag."""
    seedling = build_seedling(draw_spec(3, "massoniana"))
    gt = ground_truth(seedling)
    s = sample_surface(seedling, 40000, np.random.default_rng(3))
    pts = s.points - [0, gt["rim_y_mm"], 0]
    upper_stem = (s.labels == 1) & (pts[:, 1] > 40.0)
    labels = np.where(upper_stem, 2, s.labels).astype(np.uint8)  # the network's miss
    flags = upper_stem.astype(np.uint8)
    length = {}
    for name, fields in (("unflagged", {"label": labels}), ("flagged", {"label": labels, "hidden_stem": flags})):
        folder = _scan(tmp_path / name, "massoniana-1y.yaml")
        write_ply(folder.path / "stages/segments.ply", pts, label_colours(labels), fields=fields)
        run_stage(folder, traits_stage.STAGE)
        doc = json.loads((folder.path / "stages/traits.json").read_text())
        length[name] = doc["stem_length_mm"]
    assert doc["bark_flagged_stem_points"] == {"points": int(flags.sum()), "added_to_stem": int(flags.sum())}
    assert length["flagged"] == pytest.approx(gt["stem_length_mm"], rel=0.08)
    assert length["unflagged"] is None or length["unflagged"] < 0.5 * gt["stem_length_mm"]
