"""Leaf area on rectangles whose area is known in closed form (width x length): flat and
curled onto a cylinder, clean, noisy, unevenly sampled and holed (holes are missing
data: the true area is the whole rectangle's). A convex hull is the comparison that
fails on the curled leaf."""

from __future__ import annotations

import numpy as np
import pytest
from shapes import rectangle

from station.traits.leaf_area import leaf_area, separate_leaves

VARIANTS = {"clean": ({}, 0.03), "noisy": ({"noise": 0.15}, 0.03), "uneven": ({"uneven": True}, 0.04),
            "holed": ({"hole": True}, 0.08)}


@pytest.mark.parametrize("curl", [None, 6.0], ids=["flat", "curled"])
@pytest.mark.parametrize("variant", list(VARIANTS))
def test_rectangle_area(curl, variant):
    kw, tol = VARIANTS[variant]
    pts, area = rectangle(12.0, 80.0, 3000, np.random.default_rng(11), curl_radius=curl, **kw)
    la = leaf_area(pts)
    assert la.area == pytest.approx(area, rel=tol)
    assert la.area_uncorrected < la.area  # the edge strip is what the correction adds
    assert 0 < la.uncertainty < 0.1 * area


def test_a_convex_hull_misses_a_rolled_leaf_and_we_do_not():
    from scipy.spatial import ConvexHull

    pts, area = rectangle(12.0, 80.0, 3000, np.random.default_rng(1), curl_radius=3.0)  # rolled most of a turn
    hull = ConvexHull(pts).area / 2  # half the hull's surface: a "one-sided" hull area
    assert abs(hull - area) > 0.2 * area  # the hull wraps the roll: its skin is not the leaf
    assert leaf_area(pts).area == pytest.approx(area, rel=0.04)


def test_leaves_meeting_at_the_stem_are_told_apart():
    rng = np.random.default_rng(4)
    leaves = []
    for k, turn in enumerate((0.0, 120.0)):  # two strap leaves leaving the stem 120 degrees apart
        p, _ = rectangle(6.0, 50.0, 1500, rng)  # x across (width), y along
        p = np.stack([1.0 + p[:, 1], p[:, 0], p[:, 2]], 1)  # out along +x from 1 mm off the axis
        c, s = np.cos(np.radians(turn)), np.sin(np.radians(turn))
        leaves.append(p @ np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]]).T)
    stem = np.stack([np.zeros(300), np.linspace(-10, 10, 300), np.zeros(300)], 1)
    pts = np.vstack(leaves)
    assert len(np.unique(separate_leaves(pts, 2.0))) == 1  # without the collar they are one
    lab = separate_leaves(pts, 2.0, stem=stem)
    assert (lab[:1500] == lab[0]).all() and (lab[1500:] == lab[1500]).all() and lab[0] != lab[1500]
