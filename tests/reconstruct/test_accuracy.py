"""Accuracy figures against the true surfaces: near zero for the truth itself, and each
figure moves when the cloud is wrong in the way it measures."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from synth_clouds import seedling  # noqa: E402

from firmware_sim.world.labelled_cloud import sample_surface  # noqa: E402
from station.reconstruct.accuracy import accuracy, box_surface_samples  # noqa: E402

KEYS = {"mean_dist_mm", "stem_mean_dist_mm", "stem_completeness_1mm", "stem_width_rel_err", "height_rel_err",
        "scale_rel_err"}


@pytest.fixture(scope="module")
def truth():
    s = seedling(3)
    rng = np.random.default_rng(7)
    ts = sample_surface(s, 200_000, rng)
    blk = box_surface_samples((40, 60, 30), (95.0, 0.0), 0.0, 0.0, 20_000, rng)
    T = np.concatenate([ts.points, blk]) - [0.0, s.rim_y_mm, 0.0]  # the pot frame
    L = np.concatenate([ts.labels, np.full(len(blk), 3, np.uint8)])
    cloud_rng = np.random.default_rng(8)
    cs = sample_surface(s, 30_000, cloud_rng)
    cb = box_surface_samples((40, 60, 30), (95.0, 0.0), 0.0, 0.0, 3_000, cloud_rng)
    C = np.concatenate([cs.points, cb]) - [0.0, s.rim_y_mm, 0.0]
    C = C + cloud_rng.normal(0, 0.2, C.shape)
    CL = np.concatenate([cs.labels, np.full(len(cb), 3, np.uint8)])
    return T, L, C, CL, s.soil_y_mm - s.rim_y_mm


@pytest.fixture(scope="module")
def good(truth):
    T, L, C, _, soil = truth
    return accuracy(C, T, L, soil_y_mm=soil)


def test_a_good_cloud_scores_well(good):
    a = good
    assert KEYS <= set(a)
    assert a["mean_dist_mm"] < 0.35 and a["stem_mean_dist_mm"] < 0.35
    assert a["stem_completeness_1mm"] > 0.9  # a sparse test cloud (1.3 stem points per mm^2)
    assert abs(a["stem_width_rel_err"]) < 0.03
    assert abs(a["height_rel_err"]) < 0.01
    assert abs(a["scale_rel_err"]) < 0.001 and a["frame_fit"]["rot_deg"] < 0.05


def test_scaled_cloud_shows_its_scale_and_height(truth, good):
    T, L, C, _, soil = truth
    a = accuracy(C * 1.01, T, L, soil_y_mm=soil)  # 1 % too large about the rim centre
    assert a["scale_rel_err"] == pytest.approx(0.01, abs=0.001)
    assert a["height_rel_err"] > 0.005
    assert a["mean_dist_mm"] > good["mean_dist_mm"]


def test_thick_or_missing_stem_shows(truth):
    T, L, C, CL, soil = truth
    stem = CL == 1
    fat = C.copy()
    # push the stem points 0.3 mm outwards from the stem's local centre: 0.6 mm wider
    y = fat[stem, 1]
    for y0 in np.arange(y.min(), y.max(), 2.0):
        m = stem & (C[:, 1] >= y0) & (C[:, 1] < y0 + 2.0)
        if m.sum() < 5:
            continue
        c = C[m][:, [0, 2]].mean(axis=0)
        d = C[m][:, [0, 2]] - c
        grow = 1 + 0.3 / np.maximum(np.linalg.norm(d, axis=1), 0.3)
        fat[np.flatnonzero(m)[:, None], [0, 2]] = c + d * grow[:, None]
    a = accuracy(fat, T, L, soil_y_mm=soil)
    assert a["stem_width_rel_err"] > 0.1
    low = stem & (C[:, 1] < soil + 60)
    b = accuracy(C[~low], T, L, soil_y_mm=soil)
    assert b["stem_completeness_1mm"] < 0.8 and b["stem_width_rel_err"] is None


def test_block_samples_lie_on_its_faces():
    P = box_surface_samples((40, 60, 30), (95.0, 0.0), 0.0, -80.0, 5000, np.random.default_rng(0))
    local = P - [95.0, -80.0, 0.0]
    on_face = (np.isclose(np.abs(local[:, 0]), 20) | np.isclose(local[:, 1], 60) | np.isclose(np.abs(local[:, 2]), 15))
    assert on_face.all() and local[:, 1].min() >= 0
