"""Voting coverage and the neighbourhood smoothing of segment_cloud; the epoch choice's prior correction."""

from __future__ import annotations

import numpy as np
import pytest

from station.segment.infer import pass_order, smooth_probs


def test_coverage_sets_how_many_passes_each_point_is_in():
    rng = np.random.default_rng(0)
    order = pass_order(10_000, 2048, min_passes=4, max_passes=96, rng=rng, coverage=4.0)
    assert order.shape == (20, 2048)  # ceil(4 * 10000 / 2048)
    counts = np.bincount(order.ravel(), minlength=10_000)
    assert counts.min() >= 4 and counts.max() <= 5
    assert pass_order(10_000, 2048, 4, 12, rng, coverage=4.0).shape == (12, 2048)  # the cap holds


def test_smoothing_removes_a_stray_label_but_keeps_a_thin_organ():
    # a dense sheet (leaf) with one stray "stem" point inside it, and a line of stem points
    # 0.02 away: the stray point turns leaf, the line stays stem
    g = np.stack(np.meshgrid(np.arange(20), np.arange(20)), -1).reshape(-1, 2) * 0.004
    sheet = np.c_[g[:, 0], g[:, 1], np.zeros(len(g))]
    line = np.c_[np.full(20, 0.1), np.arange(20) * 0.004, np.full(20, 0.02)]
    xyz = np.r_[sheet, line]
    probs = np.r_[np.tile([0.0, 0.1, 0.9], (len(sheet), 1)), np.tile([0.0, 0.8, 0.2], (20, 1))]
    stray = 210
    probs[stray] = [0.0, 0.9, 0.1]
    out = smooth_probs(xyz, probs, k=8, radius=0.01)
    labels = out.argmax(1)
    assert labels[stray] == 2 and (labels[:len(sheet)] == 2).all() and (labels[len(sheet):] == 1).all()
    assert np.allclose(out.sum(1), 1)


def test_the_epoch_is_judged_after_its_best_prior_correction():
    pytest.importorskip("torch")
    from station.train.segmentation import best_alpha

    # logits that over-call stem by log(w): the correction alpha = 1 undoes it exactly
    rng = np.random.default_rng(1)
    lab = rng.integers(0, 3, 3000)
    w = np.array([0.5, 10.0, 1.0])
    logits = np.eye(3)[lab] * 2.0 + np.log(w) + rng.normal(0, 0.3, (3000, 3))
    alpha, m, raw = best_alpha([(logits, lab)], w)
    assert alpha >= 0.8 and m["miou"] > raw["miou"] and m["miou"] > 0.95
