"""The segmentation training-data generator (firmware_sim/training_data.py).

The label transfer is checked on a hand-made truth whose answer is known (labels, exact
distances, the reconstruction's transform applied to the truth); the generator end to end
on one tiny real simulated scan (320 x 229, 12 views, 2 mm carving voxels, calibrated
from the simulator's true cameras), including resume; and bad input gives errors that name
the file or the argument."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from firmware_sim.training_data import (ScanConfig, TrainingDataError, generate, import_scans, label_scan,
                                        load_truth_pot_frame, parse_seeds, parse_species, transfer_labels)

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests" / "reconstruct"))
from sim_scan import calibrate_from_truth  # noqa: E402


def _truth_scan(tmp: Path, rim_y: float = 30.0) -> Path:
    """A 'scan' holding only the truth: a pot floor square (label 0) at y = rim_y, a vertical
    stem quad (1) at x = 10, a needle triangle (2) at x = -10, a platter (4) and soil (3)
    far below, and a background board (7) that must not take part."""
    v, t, lab = [], [], []

    def quad(corners, label):
        i = len(v)
        v.extend(corners)
        t.extend([[i, i + 1, i + 2], [i, i + 2, i + 3]])
        lab.extend([label, label])

    quad([[-5, rim_y, -5], [5, rim_y, -5], [5, rim_y, 5], [-5, rim_y, 5]], 0)
    quad([[10, rim_y, -1], [10, rim_y + 50, -1], [10, rim_y + 50, 1], [10, rim_y, 1]], 1)
    i = len(v)
    v.extend([[-10, rim_y + 40, 0], [-10, rim_y + 60, 0], [-10, rim_y + 50, 5]])
    t.append([i, i + 1, i + 2])
    lab.append(2)
    quad([[-50, -100, -50], [50, -100, -50], [50, -100, 50], [-50, -100, 50]], 4)
    quad([[-5, -50, -5], [5, -50, -5], [5, -50, 5], [-5, -50, 5]], 3)
    quad([[-5, rim_y + 1, -5], [5, rim_y + 1, -5], [5, rim_y + 1, 5], [-5, rim_y + 1, 5]], 7)
    tmp.mkdir(parents=True, exist_ok=True)
    np.savez(tmp / "ground_truth_mesh.npz", vertices=np.array(v, np.float32), triangles=np.array(t, np.int32),
             labels=np.array(lab, np.uint8))
    (tmp / "ground_truth.json").write_text(json.dumps({"rim_y_mm": rim_y, "soil_y_mm": rim_y - 10}))
    return tmp


def test_labels_come_from_the_nearest_true_triangle_in_the_reconstructions_frame(tmp_path):
    scan = _truth_scan(tmp_path)
    # the reconstruction's transform: the true pot frame (truth - rim_y) turned 90 deg about y
    # and shifted 2 mm in x, as an estimated frame would be
    c, s = 0.0, 1.0
    T = np.array([[c, 0, s, 2.0], [0, 1, 0, -30.0], [-s, 0, c, 0], [0, 0, 0, 1]])
    mesh, offset = load_truth_pot_frame(scan, T)
    assert set(np.unique(mesh.labels)) == {0, 1, 2}  # board dropped; platter and soil are pot
    # the stem quad at x = 10 is at z = -10 (+2 mm in x) in the estimated frame
    pts = np.array([[2.0 + 0.0, 25.0, -10.0 - 0.5],  # 0.5 mm off the stem
                    [2.0, 0.3, 0.0],  # 0.3 mm above the pot floor
                    [2.0 + 2.0, 50.0, 10.0 + 0.2],  # on the needle's plane (x' = z + 2), 0.2 off
                    [2.0, -60.0, 0.0]])  # 20 mm above the soil square, 70 mm above the platter
    label, dist = transfer_labels(pts, mesh)
    assert label.tolist() == [1, 0, 2, 0]
    np.testing.assert_allclose(dist, [0.5, 0.3, 0.2, 20.0], atol=1e-4)
    assert offset == pytest.approx(102.0, abs=1e-3)  # the platter's corner (-50, 50) moved furthest
    assert transfer_labels(np.zeros((0, 3)), mesh)[0].shape == (0,)


def test_a_scan_without_ground_truth_is_a_clear_error(tmp_path):
    scan = tmp_path / "scan"
    (scan / "stages").mkdir(parents=True)
    with pytest.raises(TrainingDataError, match="reconstruction.json: missing"):
        label_scan(scan)
    (scan / "stages" / "reconstruction.json").write_text(json.dumps({"transform": np.eye(4).tolist()}))
    with pytest.raises(TrainingDataError, match=r"ground_truth_mesh.npz: missing: not a simulated scan"):
        label_scan(scan)
    _truth_scan(scan)
    np.savez(scan / "ground_truth_mesh.npz", vertices=np.zeros((3, 3)))
    with pytest.raises(TrainingDataError, match="ground_truth_mesh.npz: triangles, labels: missing array"):
        label_scan(scan)


def test_bad_arguments_are_named(tmp_path, capsys):
    from station.cli import main

    with pytest.raises(TrainingDataError, match="'5-3' is not a seed"):
        parse_seeds("1000,5-3")
    assert parse_seeds("3,1-2,3") == [3, 1, 2]
    with pytest.raises(TrainingDataError, match="oak"):
        parse_species("millet,oak")
    with pytest.raises(TrainingDataError, match="validation and test seedlings use the station's real"):
        generate(tmp_path, "val", ["millet"], [2000], ScanConfig(640, 458, 36, "fixed"))
    rc = main(["train", "data", "--data", str(tmp_path), "--split", "train", "--seeds", "1000",
               "--size", "640by458"])
    assert rc == 2 and "--size: '640by458' is not WxH" in capsys.readouterr().err
    (tmp_path / "dataset.json").write_text("{")
    with pytest.raises(TrainingDataError, match="dataset.json: not JSON"):
        generate(tmp_path, "train", ["millet"], [1000], ScanConfig(640, 458, 36, "fixed"))


def test_generator_end_to_end_and_resume(tmp_path):
    from station.config import load_station

    cal = tmp_path / "cal"
    calibrate_from_truth(cal, load_station(ROOT / "profiles/station-sim.yaml"))
    prof = yaml.safe_load((ROOT / "profiles/massoniana-1y.yaml").read_text())
    prof["profile"]["reconstruct"] = {"voxel_mm": 2.0}  # a cheaper carving: the subject is the generator
    (tmp_path / "profile.yaml").write_text(yaml.safe_dump(prof, sort_keys=False))
    data, cfg = tmp_path / "data", ScanConfig(320, 229, 12, "fixed")
    kw = dict(calibration=cal, profiles={"massoniana": tmp_path / "profile.yaml"})

    first = generate(data, "train", ["massoniana"], [5], cfg, keep_scans=True, **kw)
    doc = json.loads((data / "dataset.json").read_text())
    e = doc["seedlings"]["train/massoniana_5"]
    assert doc["format"] == 1 and first["ok"] + first["qc_failed"] == 1, e.get("reason")
    assert e["config"]["key"] == "320x229_v12_fixed" and e["scan_s"] > 0 and e["reconstruction_s"] > 0
    with np.load(data / e["file"], allow_pickle=False) as z:
        n = len(z["xyz"])
        assert n == e["points"] > 1000
        assert z["xyz"].dtype == np.float32 and z["rgb"].dtype == np.uint8 and z["normals"].shape == (n, 3)
        assert z["label"].dtype == np.uint8 and set(np.unique(z["label"])) <= {0, 1, 2}
        assert z["dist_mm"].dtype == np.float32 and (z["dist_mm"] >= 0).all()
        assert json.loads(str(z["meta"]))["seed"] == 5
        counts = np.bincount(z["label"], minlength=3)
    assert [e["label_counts"][c] for c in ("pot", "stem", "leaf")] == counts.tolist()
    assert counts[0] > 0 and counts[2] > 0  # the pot and the needles are there
    assert e["mean_dist_mm"] < 5.0 and e["frame_offset_mm"] < 3.0  # labels from the right surfaces

    # the kept scan, labelled into another folder from its own folder (`--from-scans`): the
    # same arrays, the reconstruction's bark flags carried; into this folder it would put
    # one seedling in two splits
    kept = data / "scratch" / "scans"
    imported = import_scans(tmp_path / "imported", "test", [kept])
    e3 = json.loads((tmp_path / "imported" / "dataset.json").read_text())["seedlings"]["test/massoniana_5"]
    assert imported["ok"] + imported["qc_failed"] == 1 and e3["config"]["key"] == "320x229_v12_fixed"
    with np.load(data / e["file"]) as z, np.load(tmp_path / "imported" / e3["file"]) as z3:
        for k in ("xyz", "rgb", "label", "hidden_stem"):
            np.testing.assert_array_equal(z[k], z3[k])
        assert z3["hidden_stem"].dtype == np.uint8 and e3["hidden_stem_points"] == np.count_nonzero(z3["hidden_stem"])
    assert import_scans(tmp_path / "imported", "test", [kept])["skipped"] == 1
    # made again with the other verdict on record (an earlier reconstruction that failed or
    # passed its check): the earlier file goes, so no folder holds the seedling twice
    other = "clouds" if e3["file"].startswith("rejected") else "rejected"
    stale = tmp_path / "imported" / other / "test" / "massoniana_5.npz"
    stale.parent.mkdir(parents=True, exist_ok=True)
    stale.write_bytes(b"an earlier verdict")
    assert import_scans(tmp_path / "imported", "test", [kept], redo=True)["skipped"] == 0
    assert not stale.exists() and (tmp_path / "imported" / e3["file"]).is_file()
    with pytest.raises(TrainingDataError, match="already in split 'train'"):
        import_scans(data, "test", [kept])

    # a second run makes nothing
    before = (data / "dataset.json").read_bytes(), (data / e["file"]).stat().st_mtime_ns
    again = generate(data, "train", ["massoniana"], [5], cfg, **kw)
    assert again["skipped"] == 1 and again["ok"] + again["qc_failed"] + again["error"] == 0
    assert ((data / "dataset.json").read_bytes(), (data / e["file"]).stat().st_mtime_ns) == before

    # a run stopped after the scan (no cloud, no record yet) continues from the kept scan
    (data / e["file"]).unlink()
    doc["seedlings"].pop("train/massoniana_5")
    (data / "dataset.json").write_text(json.dumps(doc))
    resumed = generate(data, "train", ["massoniana"], [5], cfg, **kw)
    e2 = json.loads((data / "dataset.json").read_text())["seedlings"]["train/massoniana_5"]
    assert resumed["ok"] + resumed["qc_failed"] == 1 and (data / e2["file"]).is_file()
    assert e2["scan_s"] < e["scan_s"] / 2  # not scanned again
    assert e2["points"] == e["points"]
    assert not list((data / "scratch" / "scans").iterdir())  # the scan is deleted after extraction
