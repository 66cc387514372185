"""`station analyze`: clouds from other scanners (PLY, PCD, XYZ/TXT, units, up axis,
labels in a field) give the same reports. Real scans: subsamples in tests/data/real/ of
the public clouds in ../shared/data/real/ (sources and licences in
tests/data/real/README.md). They carry no labels; the ROMI Arabidopsis cloud is a main
stem, so it is labelled all-stem here to skeletonise a real stem; the tomato and maize
clouds are labelled all-leaf to show that a cloud without a stem gives messages."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from station.cli import main
from station.traits.cloud_read import CloudReadError, read_cloud

REAL = Path(__file__).resolve().parents[1] / "data" / "real"


def _with_label(src: Path, dst: Path, value: int) -> Path:
    c = read_cloud(src)
    np.savetxt(dst, np.c_[c.points, np.full(len(c.points), value)], header="x y z label", comments="")
    return dst


def test_real_arabidopsis_stem_in_metres_z_up(tmp_path, capsys):
    cloud = _with_label(REAL / "arabi_normals_4k.ply", tmp_path / "arabi.txt", 1)
    assert main(["analyze", str(cloud), "--units", "m", "--up", "z", "--labels", "label",
                 "--out", str(tmp_path / "out")]) == 0
    doc = json.loads((tmp_path / "out/traits.json").read_text())
    # the stem rises 345 mm (the authors' skeleton's extent): the refined length is at least that
    assert 340 < doc["stem_length_mm"] < 700
    assert doc["ground_diameter_mm"] > 0 and doc["plant_height_mm"] is None
    assert {"segments.ply", "skeleton_refined.ply", "traits.png", "results.csv"} <= {
        p.name for p in (tmp_path / "out").iterdir()}
    assert "stem_length_mm" in capsys.readouterr().out


@pytest.mark.parametrize("name,fmt", [("tomato_03-05_every8.xyz", "xyz"), ("maize_03-13_4k.ply", "ply")])
def test_real_tomato_and_maize_load_and_give_messages(tmp_path, name, fmt):
    c = read_cloud(REAL / name)
    assert len(c.points) > 3000 and np.isfinite(c.points).all()
    cloud = _with_label(REAL / name, tmp_path / "c.txt", 2)
    assert main(["analyze", str(cloud), "--units", "mm", "--up", "z", "--labels", "label",
                 "--out", str(tmp_path / "o")]) == 0
    doc = json.loads((tmp_path / "o/traits.json").read_text())
    assert doc["stem_length_mm"] is None and any("no stem points" in m for m in doc["messages"])
    assert doc["crown_height_mm"] > 20


def test_pcd_ascii_and_binary_keep_their_label_field(tmp_path):
    pts = np.random.default_rng(0).uniform(0, 10, (50, 3)).astype(np.float32)
    lab = np.arange(50) % 4
    head = ("VERSION .7\nFIELDS x y z label\nSIZE 4 4 4 4\nTYPE F F F U\nCOUNT 1 1 1 1\nWIDTH 50\n"
            "HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 50\n")
    (tmp_path / "a.pcd").write_text(head + "DATA ascii\n" + "\n".join(
        f"{x} {y} {z} {v}" for (x, y, z), v in zip(pts, lab)) + "\n")
    rec = np.empty(50, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("label", "<u4")])
    rec["x"], rec["y"], rec["z"], rec["label"] = pts[:, 0], pts[:, 1], pts[:, 2], lab
    (tmp_path / "b.pcd").write_bytes((head + "DATA binary\n").encode() + rec.tobytes())
    for f in ("a.pcd", "b.pcd"):
        c = read_cloud(tmp_path / f)
        assert np.allclose(c.points, pts, atol=1e-5) and c.fields["label"].astype(int).tolist() == lab.tolist()


def test_bad_input_is_named(tmp_path, capsys):
    (tmp_path / "c.xyz").write_text("1 2 3\n4 5 6\n")
    assert main(["analyze", str(tmp_path / "c.xyz"), "--units", "mm", "--labels", "label"]) == 2
    assert "no per-point field 'label'" in capsys.readouterr().err
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 10\n"
                                       b"property float x\nproperty float y\nproperty float z\nend_header\n\0\0")
    with pytest.raises(CloudReadError, match="truncated"):
        read_cloud(tmp_path / "bad.ply")
    (tmp_path / "neg.txt").write_text("x y z label\n0 0 0 -1\n1 1 1 1\n")
    assert main(["analyze", str(tmp_path / "neg.txt"), "--units", "cm", "--labels", "label"]) == 2
    assert "whole numbers >= 0" in capsys.readouterr().err


def test_real_maize_without_labels_goes_through_the_shipped_model(tmp_path):
    """No --labels: the shipped ONNX model labels the cloud, then the same reports follow."""
    out = tmp_path / "o"
    assert main(["analyze", str(REAL / "maize_03-13_4k.ply"), "--units", "mm", "--up", "z", "--out", str(out)]) == 0
    doc = json.loads((out / "traits.json").read_text())
    labels = read_cloud(out / "segments.ply").fields["label"]
    assert len(labels) > 3000 and set(np.unique(labels)) <= {0, 1, 2}
    # a maize plant is mostly leaf, whatever the model makes of its stem
    assert (labels == 2).mean() > 0.5
    assert isinstance(doc["messages"], list) and doc["crown_height_mm"] > 20
