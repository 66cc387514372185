"""station.segment.prep: input checks, density-independent normalisation, sampling and grouping."""

from __future__ import annotations

import numpy as np
import pytest

from station.segment import prep
from station.segment.prep import SegmentationInputError, check_cloud


def _cloud(n=500, size=200.0, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-size / 2, size / 2, (n, 3))


@pytest.mark.parametrize("points, units, match", [
    (np.zeros((0, 3)), 1.0, "no points"),
    (np.zeros((10, 2)), 1.0, r"\(N, 3\)"),
    (np.vstack([_cloud(), [[np.nan, 0, 0]]]), 1.0, "1 of 501 points have NaN"),
    (np.vstack([_cloud(), [[np.inf, 0, 0]]]), 1.0, "NaN or infinite"),
    (_cloud(50), 1.0, "50 points is too few"),
    (_cloud(size=0.2), 1.0, "units_mm"),  # metres passed as mm
    (_cloud(size=200.0), 1000.0, r"e\+05 mm across"),  # mm declared as metres
    (_cloud(), -1.0, "positive number"),
])
def test_bad_clouds_are_refused_with_a_reason(points, units, match):
    with pytest.raises(SegmentationInputError, match=match):
        check_cloud(points, None, units)


def test_units_scale_the_cloud_to_mm_and_float_colours_to_bytes():
    P, C = check_cloud(_cloud(size=0.2), np.full((500, 3), 0.5), units_mm=1000.0)
    assert 150 < np.ptp(P, axis=0).max() <= 200
    assert C.dtype == np.uint8 and (C == 128).all()
    with pytest.raises(SegmentationInputError, match="colours: expected shape"):
        check_cloud(_cloud(), np.zeros((3, 3), np.uint8))


def test_normalisation_does_not_depend_on_density():
    """Adding many points inside the cloud (denser there) leaves the frame unchanged."""
    P = _cloud(2000)
    denser = np.vstack([P, np.random.default_rng(1).uniform(-20, 20, (20000, 3))])
    a, b = prep.frame_of(P), prep.frame_of(denser)
    assert np.allclose(a.origin, b.origin) and a.scale == b.scale
    n = (P - a.origin) / a.scale
    assert n[:, 1].min() == 0 and np.abs(n).max(axis=0)[[0, 2]].max() <= 2.0


def test_the_axis_comes_from_the_base_not_from_leaves_to_one_side():
    rng = np.random.default_rng(5)
    pot = rng.uniform([-40, 0, -40], [40, 80, 40], (3000, 3)) + [10, 0, -5]
    leaves = rng.uniform([0, 150, -10], [150, 250, 10], (3000, 3)) + [10, 0, -5]
    f = prep.frame_of(np.vstack([pot, leaves]))
    assert np.allclose(f.origin[[0, 2]], [10, -5], atol=1.0) and np.isclose(f.scale, 125, atol=1)


def test_farthest_point_sampling_matches_its_definition_and_batches():
    rng = np.random.default_rng(2)
    X = rng.uniform(size=(3, 200, 3))
    got = prep.farthest_point_sample(X, 20, start=np.array([0, 5, 7]))
    for b, s in enumerate([0, 5, 7]):
        idx, d = [s], np.linalg.norm(X[b] - X[b, s], axis=1)
        for _ in range(19):
            idx.append(int(d.argmax()))
            d = np.minimum(d, np.linalg.norm(X[b] - X[b, idx[-1]], axis=1))
        assert got[b].tolist() == idx
        assert prep.farthest_point_sample(X[b], 20, s).tolist() == idx


def test_ball_group_stays_inside_the_radius_and_its_own_pass():
    rng = np.random.default_rng(3)
    src = rng.uniform(-1, 1, (2, 300, 3))
    cen = src[:, :40]
    grp = prep.ball_group(src, cen, 16, 0.3)
    assert grp.shape == (2, 40, 16) and grp.min() >= 0 and grp.max() < 300
    for b in range(2):
        d = np.linalg.norm(src[b][grp[b]] - cen[b][:, None], axis=2)
        assert (d <= 0.3 + 1e-9).all()
        assert (grp[b][:, 0] == np.arange(40)).all()  # each centre's nearest is itself


def test_interpolation_weights_are_inverse_distance_and_sum_to_one():
    rng = np.random.default_rng(4)
    src, dst = rng.uniform(size=(2, 50, 3)), rng.uniform(size=(2, 80, 3))
    idx, w = prep.interp3(src, dst)
    assert idx.shape == w.shape == (2, 80, 3) and np.allclose(w.sum(-1), 1, atol=1e-6)
    one_idx, one_w = prep.interp3(src[1], dst[1])
    assert (one_idx == idx[1]).all() and np.allclose(one_w, w[1])
