"""Voting coverage and the neighbourhood smoothing of segment_cloud; the epoch choice's prior correction."""

from __future__ import annotations

import numpy as np
import pytest

from station.segment.infer import pass_order, smooth_probs, turned


def test_coverage_sets_how_many_passes_each_point_is_in():
    rng = np.random.default_rng(0)
    order = pass_order(10_000, 2048, min_passes=4, max_passes=96, rng=rng, coverage=4.0)
    assert order.shape == (20, 2048)  # ceil(4 * 10000 / 2048)
    counts = np.bincount(order.ravel(), minlength=10_000)
    assert counts.min() >= 4 and counts.max() <= 5
    assert pass_order(10_000, 2048, 4, 12, rng, coverage=4.0).shape == (12, 2048)  # the cap holds


def test_a_turned_pass_is_the_same_cloud_about_the_pot_axis():
    rng = np.random.default_rng(3)
    xyz = rng.normal(size=(2, 50, 3))
    feats = np.concatenate([xyz, rng.uniform(-0.5, 0.5, (2, 50, 3)), np.hypot(xyz[:, :, :1], xyz[:, :, 2:3])], axis=2)
    angles = np.array([0.7, 2.9])
    t_xyz, t_feats = turned(xyz, feats, angles)
    # heights, distances to the axis and between points, colours: all unchanged
    assert np.array_equal(t_xyz[:, :, 1], xyz[:, :, 1])
    assert np.allclose(np.hypot(t_xyz[:, :, 0], t_xyz[:, :, 2]), feats[:, :, 6])
    for b in range(2):
        d0 = np.linalg.norm(xyz[b, :, None] - xyz[b, None], axis=-1)
        assert np.allclose(np.linalg.norm(t_xyz[b, :, None] - t_xyz[b, None], axis=-1), d0)
    assert np.array_equal(t_feats[:, :, 3:], feats[:, :, 3:]) and np.array_equal(t_feats[:, :, :3], t_xyz)
    # each pass by its own angle, and turned back by minus it
    assert not np.allclose(t_xyz[0, :, 0], xyz[0, :, 0])
    back, _ = turned(t_xyz, t_feats, -angles)
    assert np.allclose(back, xyz)
    assert np.allclose(turned(xyz[:1], feats[:1], angles[:1])[0], t_xyz[:1])
    assert np.array_equal(xyz, feats[:, :, :3])  # the inputs are not changed in place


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
