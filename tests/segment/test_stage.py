"""Stage `segmentation`: stages/cloud.ply -> segments.ply, segment.json, pictures."""

from __future__ import annotations

import json

import numpy as np
import pytest

from station.cloud_io import read_ply, write_ply
from station.scan.folder import ScanFolder
from station.stages import STAGES, StageFailed, run_stage, stage_order


def test_the_worker_runs_segmentation_right_after_reconstruction():
    order = stage_order()
    assert order.index("segmentation") == order.index("reconstruction") + 1


def test_stage_writes_labelled_coloured_cloud_record_and_pictures(tmp_path):
    from firmware_sim.world.surface_dataset import surface_cloud

    xyz, rgb, _ = surface_cloud("massoniana", 1004, 4000)
    (tmp_path / "stages").mkdir()
    write_ply(tmp_path / "stages" / "cloud.ply", xyz, rgb, np.zeros_like(xyz))
    rec = run_stage(ScanFolder(tmp_path), STAGES["segmentation"])
    out = tmp_path / "stages"
    assert json.loads((out / "segment.json").read_text()) == json.loads(json.dumps(rec))
    assert rec["status"] == "ok" and rec["model"]["name"] == "station" and rec["model"]["version"]
    assert sum(rec["counts"][c] for c in ("pot", "stem", "leaf")) == rec["counts"]["points"] == len(xyz)
    v = read_ply(out / "segments.ply")
    assert list(v) == ["x", "y", "z", "red", "green", "blue", "label"]
    assert v["label"].dtype == np.uint8 and np.allclose(v["x"], xyz[:, 0])
    colours = {(int(r), int(g), int(b)) for r, g, b in zip(v["red"], v["green"], v["blue"])}
    assert len(colours) <= 3
    for view in ("front", "side"):
        assert (out / f"segments_{view}.png").read_bytes()[:4] == b"\x89PNG"


def test_the_reconstructions_bark_flags_are_carried_not_applied(tmp_path):
    """cloud.ply's `hidden_stem` flags reach segments.ply unchanged beside the network's own
    labels (the traits stage adds them to the stem; station/segment/bark.py says why), and
    the record counts them and how many of them the network calls stem."""
    from firmware_sim.world.surface_dataset import surface_cloud
    from station.segment import segment_cloud

    xyz, rgb, lab = surface_cloud("massoniana", 1004, 4000)
    hidden = np.zeros(len(xyz), np.uint8)
    hidden[np.flatnonzero(lab == 2)[::4]] = 1  # flag points the network will call leaf
    (tmp_path / "stages").mkdir()
    write_ply(tmp_path / "stages" / "cloud.ply", xyz, rgb, np.zeros_like(xyz), fields={"hidden_stem": hidden})
    rec = run_stage(ScanFolder(tmp_path), STAGES["segmentation"])
    v = read_ply(tmp_path / "stages" / "segments.ply")
    net = segment_cloud(xyz, rgb).labels
    np.testing.assert_array_equal(v["label"], net)
    np.testing.assert_array_equal(v["hidden_stem"], hidden)
    assert rec["hidden_stem"]["points"] == int(hidden.sum())
    assert rec["hidden_stem"]["called_stem"] == int(np.count_nonzero((hidden == 1) & (net == 1))) < hidden.sum()
    assert rec["counts"]["stem"] == int(np.count_nonzero(v["label"] == 1))


def test_a_missing_or_degenerate_cloud_fails_the_stage_with_a_reason(tmp_path):
    (tmp_path / "stages").mkdir()
    with pytest.raises(StageFailed, match="cloud.ply: missing"):
        run_stage(ScanFolder(tmp_path), STAGES["segmentation"])
    write_ply(tmp_path / "stages" / "cloud.ply", np.zeros((500, 3), np.float32))
    with pytest.raises(StageFailed, match="0 mm across"):
        run_stage(ScanFolder(tmp_path), STAGES["segmentation"])
    assert json.loads((tmp_path / "stages" / "segment.json").read_text())["status"] == "failed"


def test_inference_does_not_import_torch():
    import subprocess
    import sys

    code = ("import sys, numpy as np; from station.segment import segment_cloud; "
            "r = segment_cloud(np.random.default_rng(0).uniform(0, 100, (3000, 3))); "
            "assert 'torch' not in sys.modules, 'torch imported'; print(r.labels.shape)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "(3000,)"
