"""The automatic quality check against masks rendered by the simulator's own renderer,
and the pictures of the cloud."""

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from synth_clouds import block_samples, seedling  # noqa: E402

from firmware_sim.world.labelled_cloud import sample_surface  # noqa: E402
from firmware_sim.world.mesh import LABEL_BACKGROUND, LABEL_PLATTER  # noqa: E402
from firmware_sim.world.scene import BlockSpec, StationWorld  # noqa: E402
from station.camera_model import CameraModel  # noqa: E402
from station.config import load_profile, load_station  # noqa: E402
from station.reconstruct.qc import run_qc, stem_density  # noqa: E402
from station.reconstruct.render_png import render_png, render_view  # noqa: E402


@pytest.fixture(scope="module")
def rig():
    """Masks of seedling 3 and the block from both station-sim cameras at three table
    angles (320 x 229), and its true surfaces as the cloud (world frame)."""
    st = load_station("profiles/station-sim.yaml")
    s = seedling(3)
    world = StationWorld(s, block=BlockSpec((40.0, 60.0, 30.0), (95.0, 0.0), 0.0))
    views = []
    for c in st.cameras:
        intr = c.nominal_intrinsics().scaled(320, 229)
        for angle in (0.0, 120.0, 240.0):
            cam = CameraModel(intr, c.nominal_pose().compose_turntable(angle))
            lab = world.render_result(cam).labels
            views.append((cam, (lab != LABEL_PLATTER) & (lab != LABEL_BACKGROUND)))
    rng = np.random.default_rng(0)
    ss = sample_surface(s, 60_000, rng)
    pts = np.concatenate([ss.points, block_samples(8_000, rng)])
    labels = np.concatenate([ss.labels, np.full(8_000, 3, np.uint8)])
    cols = np.concatenate([np.clip(ss.colours * 255, 0, 255), np.full((8_000, 3), 200)]).astype(np.uint8)
    return views, pts, labels, cols, s


def _pot_frame(pts, s):
    return pts - [0.0, s.rim_y_mm, 0.0]


def test_good_cloud_passes(rig):
    views, pts, labels, _, s = rig
    thr = load_profile("profiles/massoniana-1y.yaml").reconstruct.qc
    block = {"measured_mm": [40.1, 59.9, 30.0], "true_mm": [40.0, 60.0, 30.0], "rel_err": [0.0025, -0.0017, 0.0],
             "max_abs_rel_err": 0.0025, "height_rel_err": -0.0017}
    q = run_qc(views=views, points_world=pts, points_aligned=_pot_frame(pts, s), pose_residuals_px=[0.3, 0.5],
               block_check=block, thresholds=thr, iou_scale=1.0)
    assert q["passed"], q["reasons"]
    assert q["mask_iou_min"] >= thr.mask_iou_min and q["views_checked"] == 6
    assert q["stem_points_per_mm_min"] > thr.stem_points_per_mm_min
    assert q["skipped"] == [] and q["reasons"] == []


def test_misaligned_cloud_fails_with_a_reason(rig):
    views, pts, _, _, s = rig
    q = run_qc(views=views, points_world=pts + [10.0, 0.0, 0.0], points_aligned=_pot_frame(pts, s), iou_scale=1.0)
    assert not q["passed"]
    assert q["mask_iou_min"] < 0.75
    assert any("does not match the masks" in r for r in q["reasons"])
    assert set(q["skipped"]) == {"pose_residuals", "block"}


def test_sparse_stem_bad_poses_and_block_fail(rig):
    views, pts, labels, _, s = rig
    keep = (labels != 1) | (np.arange(len(labels)) % 20 == 0)  # 95 % of the stem gone
    d = stem_density(_pot_frame(pts[keep], s))
    assert d["min"] < 10
    q = run_qc(points_aligned=_pot_frame(pts[keep], s), pose_residuals_px={"front/000": 0.4, "front/001": 3.5},
               block_error="calibration block not found: ...")
    assert not q["passed"] and q["pose_flagged"] == ["front/001"]
    assert len(q["reasons"]) == 3 and q["mask_iou_min"] is None and "mask_iou" in q["skipped"]
    good = stem_density(_pot_frame(pts, s))
    with_labels = stem_density(_pot_frame(pts, s), labels)
    assert good["min"] > 10 and with_labels["from"] == "labels" and with_labels["min"] > 10


def test_the_stem_density_window_is_the_profiles(rig):
    """A stem cut off 20 mm above the rim (a short millet culm): the default window, up to
    45 mm, finds its top's empty slices and fails; the millet profile's, up to 15 mm, checks
    only where every culm is and passes. A window under one slice is refused."""
    import dataclasses

    _, pts, labels, _, s = rig
    P = _pot_frame(pts, s)
    short = P[(labels != 1) | (P[:, 1] < 20.0)]
    default = load_profile("profiles/massoniana-1y.yaml").reconstruct.qc
    millet_qc = load_profile("profiles/millet.yaml").reconstruct.qc
    q = run_qc(points_aligned=short, thresholds=default)
    assert any("stem too sparse" in r and "between 5 and 45 mm" in r for r in q["reasons"])
    q = run_qc(points_aligned=short, thresholds=millet_qc)
    assert q["stem_density"]["range_mm"] == [5.0, 15.0] and len(q["stem_density"]["per_slice"]) == 2
    assert not any("stem too sparse" in r for r in q["reasons"])
    with pytest.raises(ValueError, match="stem_density_to_mm: 8 must be at least one 5 mm slice"):
        dataclasses.replace(millet_qc, stem_density_to_mm=8.0)


def test_pictures_front_and_side(rig):
    _, pts, _, cols, s = rig
    P = _pot_frame(pts, s)
    front, side = render_view(P, cols, "front", 300), render_view(P, cols, "side", 300)
    assert front.shape == (300, 300, 3) and not np.array_equal(front, side)
    # the block stands at +x: left half of the front picture (image right is world -x), centred in the side one
    lit = np.argwhere((front.astype(int) - [24, 24, 28]).any(axis=2))
    assert lit[:, 1].min() < 100
    png = render_png(P, cols, "side", 200)
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (200, 200, 3)
    with pytest.raises(ValueError, match="view: expected one of front, side"):
        render_view(P, cols, "top")
