"""The reconstruction stage on a real (small) simulated scan: outputs, record, bad input.

One scan is made per module (24 views x 2 cameras at 480 x 344, fixed settle, calibrated
from the simulator's true cameras, seed 23: not a seed the reconstruction was tuned on); each bad
input case works on a copy of it, and the copy's own files must come out untouched. The
stage's one full run is on a copy with a missing and a corrupt view.
Accuracy is measured for real by `station bench process` on full scans; here the bounds
only catch a pipeline that has gone wrong (a wrong frame, a wrong scale, a lost stem).
"""

from __future__ import annotations

import hashlib
import json
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

sys.path.insert(0, str(Path(__file__).parent))
from sim_scan import ROOT, sim_scan  # noqa: E402

from station.scan.folder import ScanFolder  # noqa: E402
from station.stages import STAGES, StageFailed, run_stage  # noqa: E402

STAGE = STAGES["reconstruction"]


def _hashes(path: Path) -> dict[str, str]:
    return {str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(path.rglob("*")) if p.is_file() and "stages" not in p.parts}


@pytest.fixture(scope="module")
def scan(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("recon")
    # at 480 px a pixel is about 1 mm at the axis, 1.7 % of the block's 60 mm height: the
    # quality check's block tolerance is set for that, as a station with such cameras would
    prof = yaml.safe_load((ROOT / "profiles/massoniana-1y.yaml").read_text())
    prof["profile"]["reconstruct"] = {"qc": {"block_tolerance_rel": 0.06}}
    # a fixed settle delay as long as the adaptive settle's longest wait (the sway is then down
    # to about its 0.3 px threshold): the adaptive settle's frames cost twice this scan's views,
    # and the subject here is what comes after the capture (settle: tests/test_settle.py)
    settle = prof["profile"]["settle"]
    settle.update(mode="fixed", fixed_delay_s=settle["max_wait_s"])
    (tmp / "profile.yaml").write_text(yaml.safe_dump(prof, sort_keys=False))
    folder = sim_scan(tmp / "data", seed=23, views=24, size=(480, 344), profile_file=tmp / "profile.yaml")
    return folder.path


@pytest.fixture(scope="module")
def processed(scan, tmp_path_factory):
    """The stage run once, on a copy of the scan with one view missing and one corrupt: the
    outputs and the record of a real run, and how bad views are left out (one
    reconstruction serves both: it is the slow part of this module)."""
    bad = _copy(scan, tmp_path_factory.mktemp("processed"))
    (bad / "images/front/view_003.png").unlink()
    (bad / "images/oblique/view_010.png").write_bytes(b"\x89PNG\r\n\x1a\n not an image")
    before = _hashes(bad)
    rec = run_stage(ScanFolder.open(bad), STAGE)
    return bad, rec, before


def _copy(scan: Path, tmp_path: Path) -> Path:
    dst = tmp_path / scan.name
    shutil.copytree(scan, dst, ignore=shutil.ignore_patterns("stages"))
    return dst


def test_stage_writes_the_cloud_its_pictures_and_record(processed):
    import open3d as o3d

    scan, rec, before = processed
    out = scan / "stages"
    assert _hashes(scan) == before  # the stage writes under stages/ only
    on_disk = json.loads((out / "reconstruction.json").read_text())
    assert on_disk["status"] == "ok" and on_disk["qc"]["passed"] is True, on_disk["qc"]["reasons"]
    for key in ("stages_s", "total_s", "points", "scale", "scale_source", "qc"):
        assert key in on_disk
    assert on_disk["scale"] == 1.0 and on_disk["scale_source"] == "calibration"
    assert on_disk["poses"]["source"] == "calibrated"
    assert on_disk["qc"]["mask_iou_min"] > 0.75 and on_disk["qc"]["views_checked"] == 46  # 48 less the 2 bad
    cloud = o3d.io.read_point_cloud(str(out / "cloud.ply"))
    raw = o3d.io.read_point_cloud(str(out / "cloud_raw.ply"))
    assert cloud.has_colors() and cloud.has_normals() and len(cloud.points) == on_disk["points"]["clean"]
    # the cleaned cloud: the raw one less what cleaning removed, plus the inferred points
    # (the stem hidden in the crown, the tips above the hull, the stem below the rim)
    assert len(raw.points) == on_disk["points"]["raw"]
    added = sum(on_disk["points"].get(k, 0) for k in ("hidden_stem", "tips", "stem_below_rim"))
    assert on_disk["tips"]["points"] == on_disk["points"]["tips"]
    assert on_disk["points"]["raw"] + added >= len(cloud.points) > 10_000
    from station.cloud_io import read_ply

    # 1: bark voted through the crown, 2: the stem below the rim seen against the soil
    flag = read_ply(out / "cloud.ply")["hidden_stem"]
    assert flag.dtype == np.uint8 and set(np.unique(flag)) <= {0, 1, 2}
    assert int((flag == 1).sum()) == on_disk["points"].get("hidden_stem", 0)
    assert int((flag == 2).sum()) == on_disk["points"].get("stem_below_rim", 0)
    P = np.asarray(cloud.points)
    # the pot frame: the rim at y = 0 (most points there at the rim's radius: the lid inside it
    # is removed, and the needles that now hang over the rim are few), the plant above it,
    # the pot below
    assert np.percentile(P[:, 1], 99.5) > 50 and P[:, 1].min() < -40
    rim = on_disk["alignment"]["rim"]
    ring = P[np.abs(P[:, 1]) < 1.0]
    hist, edges = np.histogram(np.hypot(ring[:, 0], ring[:, 2]), bins=np.arange(0.0, 200.0, 1.0))
    assert abs(edges[np.argmax(hist)] + 0.5 - rim["radius"]) < 2.0
    assert rim["inliers"] >= 0.8 * rim["samples"]
    for view in ("front", "side"):
        img = cv2.imread(str(out / f"cloud_{view}.png"))
        assert img is not None and img.std() > 5
    acc = on_disk["accuracy"]  # the simulator's truth travels with the scan
    # -11 % height on this seedling: it leaves both cameras' frames at the top (frame_top,
    # below), and at 480 px needle tips under a pixel are carved away
    assert abs(acc["scale_rel_err"]) < 0.01 and abs(acc["height_rel_err"]) < 0.15
    assert acc["stem_completeness_1mm"] > 0.3 and acc["median_dist_mm"] < 3.0


def test_a_missing_and_a_corrupt_view_are_left_out_and_reported(processed):
    bad, rec, before = processed
    left = {(p["camera"], p["view"]): p["reason"] for p in rec["dense"]["views_left_out"]}
    assert set(left) == {("front", 3), ("oblique", 10)}
    assert "view_003.png" in left[("front", 3)] and "view_010.png" in left[("oblique", 10)]
    assert any("front/3" in m for m in rec["messages"]) and any("oblique/10" in m for m in rec["messages"])
    assert rec["dense"]["views_used"] == 46
    assert _hashes(bad) == before


def test_an_empty_scene_is_a_clear_failure(scan, tmp_path):
    bad = _copy(scan, tmp_path)
    for img in (bad / "images").rglob("*.png"):
        blank = np.zeros_like(cv2.imread(str(img)))
        cv2.imwrite(str(img), blank)
    with pytest.raises(StageFailed, match="empty scene"):
        run_stage(ScanFolder.open(bad), STAGE)
    rec = json.loads((bad / "stages/reconstruction.json").read_text())
    assert rec["status"] == "failed" and rec["qc"]["passed"] is False


def test_no_calibration_and_no_sfm_is_refused_with_what_to_do(scan, tmp_path):
    bad = _copy(scan, tmp_path)
    doc = json.loads((bad / "calibration.json").read_text())
    for cam in doc["cameras"].values():
        cam["id"] = None  # as a scan made before any calibration records it
        cam.pop("file", None)
        cam.pop("sha256", None)
    (bad / "calibration.json").write_text(json.dumps(doc))
    prof = yaml.safe_load((bad / "profile.yaml").read_text())
    prof["profile"].setdefault("reconstruct", {})["sfm"] = "never"
    (bad / "profile.yaml").write_text(yaml.safe_dump(prof, sort_keys=False))
    with pytest.raises(StageFailed, match="station calibrate"):
        run_stage(ScanFolder.open(bad), STAGE)


def test_the_record_says_whether_the_plants_top_is_in_the_frame(processed):
    """frame_top counts, per camera, the views whose foreground reaches the image's top row;
    the counts agree with the images themselves (a lit plant against the dark box), and the
    plant's top is in view when some camera frames it in most of its views. Seedling 23
    leaves both cameras' frames in every view: the record says so and warns."""
    scan, rec, _ = processed
    on_disk = json.loads((scan / "stages/reconstruction.json").read_text())
    ft = on_disk["frame_top"]
    used = {(p["camera"], p["view"]) for p in rec["dense"]["views_left_out"]}
    for cam in ("front", "oblique"):
        imgs = sorted((scan / "images" / cam).glob("view_*.png"))
        tops = [int((g[0] > 40).any()) for f in imgs if (cam, int(f.stem.split("_")[1])) not in used
                for g in [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)]]
        cut, n = ft["views_cut"][cam]
        assert n == len(tops) == 23
        assert abs(cut - sum(tops)) <= 2, (cam, cut, sum(tops))
    assert ft["plant_top_in_view"] == any(t <= 0.5 * n for t, n in ft["views_cut"].values())
    assert ft["plant_top_in_view"] is False
    assert any("taller than the field of view" in m for m in on_disk["messages"])


def test_a_frame_top_record_from_silhouettes():
    from station.reconstruct.carve import Silhouette
    from station.reconstruct.pipeline import frame_top_record

    def sil(name, top_row):
        m = np.zeros((20, 30), bool)
        m[top_row:15, 10:12] = True
        return Silhouette(m, project=None, name=name)

    # the oblique camera cuts the crown in every view, the front one frames it: in view
    r = frame_top_record([sil(f"front/{i}", 3) for i in range(4)] + [sil(f"oblique/{i}", 0) for i in range(4)])
    assert r["views_cut"] == {"front": [0, 4], "oblique": [4, 4]} and r["plant_top_in_view"] is True
    # both cameras cut it in 3 of 4 views: the cloud's top is the frame's
    r = frame_top_record([sil(f"{c}/{i}", 0 if i else 2) for c in ("front", "oblique") for i in range(4)])
    assert r["views_cut"] == {"front": [3, 4], "oblique": [3, 4]} and r["plant_top_in_view"] is False
