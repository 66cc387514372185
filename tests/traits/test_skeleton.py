"""Stem skeleton, stem length and ground diameter on cylinders whose answers are known in
closed form: straight and bowed (a circular arc: arc length = the cylinder's length),
clean, noisy, unevenly sampled and holed."""

from __future__ import annotations

import numpy as np
import pytest
from shapes import cylinder

from station.traits.measure import TraitParams, measure
from station.traits.skeleton import (SkeletonError, geometric_median, nearest_neighbour_order,
                                     polyline_ply_bytes, skeletonise)

LENGTH, RADIUS = 100.0, 2.0
VARIANTS = {"clean": {}, "noisy": {"noise": 0.15}, "uneven": {"uneven": True}, "holed": {"hole": True}}


@pytest.mark.parametrize("bow", [None, 120.0], ids=["straight", "bowed"])
@pytest.mark.parametrize("variant", list(VARIANTS))
def test_cylinder_length_and_diameter(bow, variant):
    rng = np.random.default_rng(7)
    stem = cylinder(LENGTH, RADIUS, 2500, rng, bow_radius=bow, **VARIANTS[variant])
    m = measure(stem, np.ones(len(stem), np.uint8), TraitParams())
    v = m.values
    # the refined skeleton follows the arc: within 2 %, and closer than the raw one (the seed's Fig. 18)
    assert v["stem_length_mm"] == pytest.approx(LENGTH, rel=0.02)
    assert abs(v["stem_length_mm"] - LENGTH) < abs(v["stem_length_raw_mm"] - LENGTH)
    # diameter: the circle fit within 4 % (noise, a tenfold density change and a window in the wall)
    assert v["ground_diameter_mm"] == pytest.approx(2 * RADIUS, rel=0.04)
    u = m.methods["ground_diameter_mm"]["uncertainty_mm"]
    assert u is not None and 0 <= u < 0.3 and (u > 0 or variant != "noisy")  # exact surfaces fit exactly
    # the refined skeleton lies on the axis: within 0.35 mm, the two carried-out ends within 1 mm
    T = m.skeleton.refined
    if bow is None:
        off = np.hypot(T[:, 0], T[:, 2])
    else:
        off = np.abs(np.hypot(T[:, 0] - bow, T[:, 1]) - bow)
    assert off[2:-2].max() < 0.35 and off.max() < 1.0
    assert m.messages == ["no pot points: the cloud's frame cannot be checked against the pot (traits are "
                          "measured in the cloud's own frame, +y up)",
                          "no leaf points: plant height not measured (the seed's height is to the top leaf)",
                          "height-to-diameter ratio not measured (needs plant height and ground diameter)"]


def test_seed_formula_on_a_tilted_stem_overestimates_and_the_circle_fit_does_not():
    rng = np.random.default_rng(3)
    stem = cylinder(60.0, RADIUS, 2500, rng)
    a = np.radians(30)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    m = measure(stem @ R.T, np.ones(len(stem)), TraitParams())
    assert m.values["ground_diameter_mm"] == pytest.approx(4.0, rel=0.04)
    assert m.values["ground_diameter_seed_mm"] > 4.2  # x and z extents of a slanted slice


def test_ground_diameter_is_measured_on_the_stem_the_cameras_saw():
    """The reconstruction infers the stem below the rim as a staircase of cells (flagged
    hidden_stem): height and length count it, the ground diameter does not."""
    rng = np.random.default_rng(5)
    seen = cylinder(60.0, RADIUS, 2000, rng) + [0.0, 6.0, 0.0]
    base = cylinder(6.0, 0.8 * RADIUS, 300, rng)  # the inferred part, 20 % too thin
    pts = np.vstack([base, seen])
    inferred = np.r_[np.ones(len(base), bool), np.zeros(len(seen), bool)]
    labels = np.ones(len(pts), np.uint8)
    plain = measure(pts, labels, TraitParams())
    m = measure(pts, labels, TraitParams(), inferred=inferred)
    assert plain.values["ground_diameter_mm"] < 0.9 * 2 * RADIUS  # the thin base pulls it when not told
    assert m.values["ground_diameter_mm"] == pytest.approx(2 * RADIUS, rel=0.04)
    assert m.methods["ground_diameter_mm"]["slice_start_mm"] == pytest.approx(6.0, abs=1.0)
    assert m.values["stem_length_mm"] == pytest.approx(66.0, rel=0.03)  # from the inferred base
    with pytest.raises(ValueError, match="inferred"):
        measure(pts, labels, TraitParams(), inferred=inferred[:-1])


def test_an_unseen_base_gets_the_diameter_the_seen_taper_leads_to():
    """A stem tapering from 4.0 mm at the soil to 2.0 mm at 100 mm, seen only from 8 mm up
    (the lowest 8 mm inferred, too thin): the seen slice reads about 3.8 mm; carried down
    the taper of the seen stem, W is the diameter at the soil. A stem that does not taper
    is not extrapolated into a bulge either way."""
    rng = np.random.default_rng(11)
    stem = cylinder(100.0, 2.0, 6000, rng, radius_top=1.0, noise=0.05)
    inferred = stem[:, 1] < 8.0
    stem[inferred, 0] *= 0.8  # the staircase of the inferred part: it must not count
    stem[inferred, 2] *= 0.8
    m = measure(stem, np.ones(len(stem), np.uint8), TraitParams(), inferred=inferred)
    how = m.methods["ground_diameter_mm"]
    assert how["slice_start_mm"] == pytest.approx(8.0, abs=1.0)
    assert how["slice_circle_fit_mm"] < 3.9  # what the seen slice alone reads
    assert m.values["ground_diameter_mm"] == pytest.approx(4.0, rel=0.02)
    assert how["taper_mm_per_mm"] == pytest.approx(0.02, rel=0.25)
    straight = cylinder(100.0, 2.0, 6000, rng, noise=0.05)
    m = measure(straight, np.ones(len(straight), np.uint8), TraitParams(), inferred=straight[:, 1] < 8.0)
    assert m.values["ground_diameter_mm"] == pytest.approx(4.0, rel=0.02)
    # seen from the base: the slice itself, no extrapolation
    m = measure(stem, np.ones(len(stem), np.uint8), TraitParams())
    assert "taper_mm_per_mm" not in m.methods["ground_diameter_mm"]


def test_a_taper_through_leaf_bases_is_not_carried_down():
    """A 3 mm culm seen from 8 mm up, its foot hidden 10 mm below that, wrapped from 10.5 to
    20.5 mm by a leaf base flaring towards the bottom (labelled stem, as a model does): the
    slices over the taper's span are not one tube. The taper's uncertainty says so: the
    slice's own fit is used, within 4 %, and a message names why. (With the rule off, the
    slices' RANSAC circles still find the culm inside the sheaths: a least-squares circle
    per slice read it about 15 % wide there, carried down.)"""
    import math

    rng = np.random.default_rng(21)
    parts = [cylinder(100.0, 1.5, 5000, rng, noise=0.05)]
    for lo, r, n in ((10.5, 2.9, 40), (13.0, 2.7, 300), (15.5, 2.4, 300), (18.0, 2.1, 200)):
        sheath = cylinder(2.5, r, n, rng, noise=0.1)
        sheath[:, 1] += lo
        parts.append(sheath)
    stem = np.vstack(parts)
    inferred = stem[:, 1] < 8.0
    m = measure(stem, np.ones(len(stem), np.uint8), TraitParams(), inferred=inferred, ground_y=-10.0)
    assert m.values["ground_diameter_mm"] == pytest.approx(3.0, rel=0.04)
    assert "taper_mm_per_mm" not in m.methods["ground_diameter_mm"]
    assert any("taper above the ground slice is uncertain" in s for s in m.messages)
    carried = measure(stem, np.ones(len(stem), np.uint8), TraitParams(taper_max_rel_uncertainty=math.inf),
                      inferred=inferred, ground_y=-10.0)
    assert "taper_mm_per_mm" in carried.methods["ground_diameter_mm"]
    assert carried.values["ground_diameter_mm"] == pytest.approx(3.0, rel=0.05)


def _ring_with_a_leaf_base(rng, r=1.6, n_ring=60, n_leaf=45):
    """A culm's slice (noisy circle, 0.1 mm) and, beside it, a leaf base the segmentation
    called stem: a V-folded strip from the culm's side outwards (two noisy segments)."""
    a = rng.uniform(0, 2 * np.pi, n_ring)
    ring = np.stack([r * np.cos(a), r * np.sin(a)], 1) + rng.normal(0, 0.1, (n_ring, 2))
    s = rng.uniform(0, 4.0, n_leaf)
    side = np.where(rng.random(n_leaf) < 0.5, 1.0, -1.0)
    leaf = np.stack([r + 0.3 + s, side * (0.6 + 0.35 * s)], 1) + rng.normal(0, 0.1, (n_leaf, 2))
    return np.vstack([ring, leaf])


def test_ring_fit_finds_the_culm_among_leaf_base_points_a_least_squares_circle_does_not():
    from station.traits.measure import circle_fit, ring_fit

    errs_ring, errs_lsq = [], []
    for seed in range(10):
        xy = _ring_with_a_leaf_base(np.random.default_rng(seed))
        r, se, c, on, arc = ring_fit(xy, max_radius=6.0)
        errs_ring.append(abs(r / 1.6 - 1))
        errs_lsq.append(abs(circle_fit(xy)[0] / 1.6 - 1))
        assert 55 <= on <= 75 and arc > 300  # the ring's own points, seen all round
        assert np.hypot(*c) < 0.15
    assert max(errs_ring) < 0.04
    assert min(errs_lsq) > 0.10  # pulled out towards the leaf base
    # deterministic: the same points give the same circle
    xy = _ring_with_a_leaf_base(np.random.default_rng(0))
    first, again = ring_fit(xy, 6.0), ring_fit(xy, 6.0)
    assert first[:2] == again[:2] and np.array_equal(first[2], again[2]) and first[3:] == again[3:]


def test_ring_fit_reports_a_fragment_and_measure_falls_back_to_the_seed_formula():
    from station.traits.measure import ring_fit

    rng = np.random.default_rng(4)
    a = rng.uniform(0, np.radians(120), 80)  # a third of a stem's round, as a fragment
    xy = np.stack([2.0 * np.cos(a), 2.0 * np.sin(a)], 1) + rng.normal(0, 0.05, (80, 2))
    assert ring_fit(xy, 6.0)[4] < 130
    # the same fragment as a stem: a half-pipe 30 mm long, open on one side
    t = rng.uniform(0, 30.0, 3000)
    b = rng.uniform(0, np.radians(120), 3000)
    pipe = np.stack([2.0 * np.cos(b), t, 2.0 * np.sin(b)], 1)
    m = measure(pipe, np.ones(len(pipe), np.uint8), TraitParams())
    assert m.methods["ground_diameter_mm"]["method"].startswith("seed eq. 9")
    assert any("ground slice is not a ring" in s for s in m.messages)


def test_a_stem_whose_foot_is_hidden_is_measured_down_to_the_measured_soil():
    """The same cone, its lowest point 5 mm above the soil the reconstruction measured
    (the foot hidden by the pot's wall): height from the soil, length with a straight
    foot, the diameter read on the taper at the soil (4.1 mm there)."""
    rng = np.random.default_rng(12)
    stem = cylinder(100.0, 2.0, 6000, rng, radius_top=1.0, noise=0.05)
    inferred = stem[:, 1] < 8.0
    leaf = rng.uniform([-10, 95, -10], [10, 110, 10], (300, 3))
    pts = np.vstack([stem, leaf])
    labels = np.r_[np.ones(len(stem), np.uint8), np.full(len(leaf), 2, np.uint8)]
    flags = np.r_[inferred, np.zeros(len(leaf), bool)]
    seen_foot = measure(pts, labels, TraitParams(), inferred=flags)
    m = measure(pts, labels, TraitParams(), inferred=flags, ground_y=-5.0)
    top = leaf[:, 1].max()
    assert seen_foot.values["plant_height_mm"] == pytest.approx(top - stem[:, 1].min(), abs=1e-9)
    assert m.values["plant_height_mm"] == pytest.approx(top + 5.0, abs=1e-9)
    assert m.values["stem_length_mm"] == pytest.approx(seen_foot.values["stem_length_mm"] + 5.0, abs=0.3)
    assert m.methods["stem_length_mm"]["foot_mm"] == pytest.approx(5.0, abs=0.3)
    assert m.values["ground_diameter_mm"] == pytest.approx(4.1, rel=0.02)
    assert any("above the measured soil" in s for s in m.messages)
    # a soil level above the stem's foot, or far below it, is not the foot
    for g in (3.0, -60.0):
        other = measure(pts, labels, TraitParams(), inferred=flags, ground_y=g)
        assert other.values["plant_height_mm"] == pytest.approx(seen_foot.values["plant_height_mm"], abs=1e-9)


def test_a_branch_does_not_pull_the_main_stem():
    rng = np.random.default_rng(5)
    main = cylinder(100.0, RADIUS, 3000, rng)
    # a 40 mm branch leaving at 45 degrees from y = 40
    br = cylinder(40.0, 1.0, 800, rng)
    a = np.radians(-45)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    br = br @ R.T + [0, 40.0, 0]
    sk = skeletonise(np.vstack([main, br]))
    assert sk.refined_length == pytest.approx(100.0, rel=0.03)
    assert np.abs(sk.refined[:, 0]).max() < 0.6  # it stays on the main stem's axis


def test_broken_and_short_stems_say_so():
    rng = np.random.default_rng(2)
    lower = cylinder(40.0, RADIUS, 1500, rng)
    upper = cylinder(40.0, RADIUS, 1500, rng) + [0, 70.0, 0]  # a 30 mm gap
    m = measure(np.vstack([lower, upper]), np.ones(3000), TraitParams())
    assert m.values.get("stem_length_mm") is None
    assert any("stem part(s) not connected" in s or "stem broken" in s for s in m.messages)
    assert m.values["ground_diameter_mm"] == pytest.approx(4.0, rel=0.05)  # what can be measured still is
    with pytest.raises(SkeletonError, match="too short"):
        skeletonise(cylinder(6.0, RADIUS, 500, rng))
    with pytest.raises(SkeletonError, match="too small"):
        skeletonise(cylinder(50.0, RADIUS, 10, rng))


def test_a_fragment_above_the_top_shorter_than_its_gap_is_left_out():
    """A small stem-labelled clump above the stem's top (in a pine's crown, bark-coloured
    votes of the needle tuft above the tip) is not the stem going on: the stem below is
    measured and the clump reported as left out; a part as long as its gap is a break."""
    rng = np.random.default_rng(4)
    stem = cylinder(100.0, RADIUS, 3000, rng)
    clump = cylinder(6.0, RADIUS, 200, rng) + [0, 125.0, 0]  # 6 mm of "stem", 25 mm above the top
    m = measure(np.vstack([stem, clump]), np.ones(3200), TraitParams())
    assert m.values["stem_length_mm"] == pytest.approx(100.0, rel=0.03)
    assert any("stem part(s) not connected" in s for s in m.messages)
    assert not any("stem broken" in s for s in m.messages)
    sk = skeletonise(np.vstack([stem, clump]))
    assert sk.gaps == [] and sk.info["detached_fragments_above_top"] == 1
    upper = cylinder(40.0, RADIUS, 1200, rng) + [0, 125.0, 0]  # 40 mm of stem above a 25 mm gap
    sk = skeletonise(np.vstack([stem, upper]))
    assert len(sk.gaps) == 1 and sk.info["detached_fragments_above_top"] == 0


def test_the_walk_stops_below_a_gap_only_where_less_lies_above_it():
    """The walk up the guide (_walk_end): a stretch without stem points of over the limit
    is a break where as much guide or more lies above it, and the end of the stem where
    less does (what lies above is left out)."""
    from station.traits.skeleton import _walk_end

    def segs(pattern):  # one 3 mm step per character: '#' has stem points, '.' none
        pts = np.zeros((1, 3))
        return [(np.array([0.0, 3.0 * i, 0.0]), np.array([0.0, 1.0, 0.0]), 3.0, pts if c == "#" else None)
                for i, c in enumerate(pattern)]

    assert _walk_end(segs("#" * 30 + "...." + "#" * 30), 12.0) is None  # 12 mm: not over the limit
    frag = _walk_end(segs("#" * 30 + "....." + "###"), 12.0)
    assert frag["kind"] == "fragment" and frag["stop"] == 30 and frag["length"] == 15.0 and frag["rest"] == 9.0
    brk = _walk_end(segs("#" * 30 + "....." + "#" * 6), 12.0)
    assert brk["kind"] == "gap" and brk["length"] == 15.0


def test_seed_ordering_and_geometric_median():
    pts = np.array([[0, 5.0, 0], [0, 0.0, 0], [0, 2.0, 0], [0, 9.0, 0]])
    assert nearest_neighbour_order(pts).tolist() == [1, 2, 0, 3]
    ring = np.stack([np.cos(np.linspace(0, 2 * np.pi, 50, endpoint=False)),
                     np.zeros(50), np.sin(np.linspace(0, 2 * np.pi, 50, endpoint=False))], 1)
    outlier = np.array([[30.0, 0, 0]])
    assert np.abs(geometric_median(np.vstack([ring, outlier]))).max() < 0.05  # the mean would move 0.6


def test_polyline_ply_has_vertices_and_edges():
    b = polyline_ply_bytes(np.array([[0, 0, 0], [0, 1, 0], [0, 2, 0.0]]), "test")
    head, body = b.split(b"end_header\n")
    assert b"element vertex 3" in head and b"element edge 2" in head
    assert len(body) == 3 * 12 + 2 * 8
    assert np.frombuffer(body[36:], "<i4").tolist() == [0, 1, 1, 2]
