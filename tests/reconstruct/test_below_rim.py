"""The stem between the soil and the rim, seen against the soil (station.reconstruct.below_rim).

The scene is analytic, so the test knows where the soil and the stem are: a pot (rim at
y = 0, radius 15 mm, blue walls) filled with mottled brown soil to 6 mm below the rim, a
yellow-brown vertical cylinder (r = 1.5 mm) standing on it, ray-cast into an oblique ring
of 24 views that look over the rim (slope 0.75, the station's oblique camera) and a low
ring of 24 that cannot see into the pot (the front camera's).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from raycast import pixel_rays, vertical_cylinder_roots

from station.camera_model import CameraModel, Intrinsics, Pose
from station.reconstruct.below_rim import BelowRimParams, stem_below_rim

RIM_R, WALL, SOIL_Y, POT_H = 15.0, 1.5, -6.0, 30.0
STEM_R, STEM_XZ, STEM_TOP = 1.5, (0.6, -0.4), 15.0
STEM = np.array([104.0, 80.0, 30.0])  # bark near the base in the simulator's renders
SOIL = np.array([56.0, 38.0, 27.0])
POT = np.array([40.0, 60.0, 140.0])


def _hash(k: np.ndarray) -> np.ndarray:
    return (((k[..., 0] * 73856093) ^ (k[..., 1] * 19349663)) % 1000) / 1000.0


def _noise(xz: np.ndarray, cell: float) -> np.ndarray:
    """Smooth value noise in [0, 1) on a `cell` mm grid (the soil's grain), fixed by position."""
    g = xz / cell
    k = np.floor(g).astype(np.int64)
    f = g - k
    f = f * f * (3 - 2 * f)
    v00, v10 = _hash(k), _hash(k + [1, 0])
    v01, v11 = _hash(k + [0, 1]), _hash(k + [1, 1])
    a = v00 + (v10 - v00) * f[:, 0]
    b = v01 + (v11 - v01) * f[:, 0]
    return a + (b - a) * f[:, 1]


def _render(model: CameraModel, stem_colour) -> np.ndarray:
    i = model.intrinsics
    o, d = pixel_rays(model)
    best = np.full(len(d), np.inf)
    col = np.zeros((len(d), 3))

    def take(t, ok, colour):
        hit = ok & (t > 0) & (t < best)
        best[hit] = t[hit]
        col[hit] = colour[hit] if np.ndim(colour) == 2 else colour

    ok, t0, _ = vertical_cylinder_roots(o, d, STEM_XZ, STEM_R)
    y = o[1] + t0 * d[:, 1]
    take(t0, ok & (y >= SOIL_Y) & (y <= STEM_TOP), np.asarray(stem_colour, float))
    ok, t0, _ = vertical_cylinder_roots(o, d, (0.0, 0.0), RIM_R)  # the pot's outside
    y = o[1] + t0 * d[:, 1]
    take(t0, ok & (y >= -POT_H) & (y <= 0), POT)
    ok, _, t1 = vertical_cylinder_roots(o, d, (0.0, 0.0), RIM_R - WALL)  # its inside, seen over the rim
    y = o[1] + t1 * d[:, 1]
    take(t1, ok & (y >= SOIL_Y) & (y <= 0), POT)
    ts = (SOIL_Y - o[1]) / d[:, 1]
    p = o + ts[:, None] * d
    inside = np.hypot(p[:, 0], p[:, 2]) < RIM_R - WALL
    grain = 0.55 + 0.9 * _noise(p[:, [0, 2]], 1.2)
    take(ts, inside, SOIL[None] * grain[:, None])
    return np.clip(col, 0, 255).reshape(i.height, i.width, 3).astype(np.uint8)


def _views(stem_colour):
    intr = Intrinsics(160, 160, 400.0, 400.0, 79.5, 79.5)
    out = []
    for cam, look in (((0.0, 60.0, -80.0), (0.0, -3.0, 0.0)), ((0.0, 3.0, -100.0), (0.0, 0.0, 0.0))):
        base = Pose.look_at(cam, look)
        for k in range(24):
            m = CameraModel(intr, base.compose_turntable(15.0 * k))
            out.append((m, _render(m, stem_colour)))
    return out


def _bark_samples(colour, n=300):
    rng = np.random.default_rng(3)
    return np.clip(np.asarray(colour) * rng.uniform(0.85, 1.1, (n, 1)) + rng.normal(0, 3, (n, 3)), 0, 255)


@pytest.fixture(scope="module")
def found():
    views = _views(STEM)
    # what the lid step gives: the stem's column just above the lid, and the lid's top
    return stem_below_rim(views, np.eye(4), RIM_R, STEM_XZ, STEM_R + 0.5, 3.0, _bark_samples(STEM),
                          BelowRimParams())


def test_soil_level_and_the_views_that_see_it(found):
    _, _, _, info = found
    assert info["views_into_pot"] == 24  # the low ring never sees the soil past the rim
    assert abs(info["soil_y_mm"] - SOIL_Y) <= 0.4


def test_stem_below_the_rim_is_found_on_its_surface(found):
    pts, col, nrm, info = found
    assert len(pts) > 100, info
    r = np.hypot(pts[:, 0] - STEM_XZ[0], pts[:, 2] - STEM_XZ[1])
    err = np.abs(r - STEM_R)
    assert np.median(err) < 0.2 and np.percentile(err, 95) < 0.45
    assert pts[:, 1].min() >= SOIL_Y - 0.4  # nothing under the soil
    # the cylinder's surface between the soil and the lid's top is covered
    a = np.linspace(0, 2 * np.pi, 90, endpoint=False)
    ys = np.arange(SOIL_Y + 0.5, 2.5, 0.5)
    A, Y = np.meshgrid(a, ys)
    S = np.stack([STEM_XZ[0] + STEM_R * np.cos(A.ravel()), Y.ravel(), STEM_XZ[1] + STEM_R * np.sin(A.ravel())], 1)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(pts).query(S)
    assert (d < 0.5).mean() > 0.95
    # outward normals, colours from the views
    out = np.stack([pts[:, 0] - STEM_XZ[0], pts[:, 2] - STEM_XZ[1]], 1) / np.maximum(r, 1e-9)[:, None]
    assert np.median(np.einsum("ij,ij->i", out, nrm[:, [0, 2]])) > 0.7
    assert np.abs(np.median(col.astype(float), axis=0) - STEM).max() < 15


def test_a_stem_of_the_soils_colour_is_not_made_up():
    views = _views(SOIL * 1.0)
    pts, _, _, info = stem_below_rim(views, np.eye(4), RIM_R, STEM_XZ, STEM_R + 0.5, 3.0, _bark_samples(SOIL),
                                     BelowRimParams())
    assert len(pts) == 0
    assert "alike" in info["reason"]


# a grass's leaf fan: a flat ring of the stem's own colour just above the rim, spreading
# from the stem; from the oblique views it hides the stem's upper part and a cone below it
FAN_Y, FAN_R = 4.0, 6.0


def _render_with_fan(model: CameraModel) -> np.ndarray:
    img = _render(model, STEM).reshape(-1, 3).astype(float)
    o, d = pixel_rays(model)
    t = (FAN_Y - o[1]) / d[:, 1]
    p = o + t[:, None] * d
    r = np.hypot(p[:, 0] - STEM_XZ[0], p[:, 2] - STEM_XZ[1])
    hit = (t > 0) & (r > STEM_R) & (r < FAN_R)  # nearer than anything below the rim
    img[hit] = STEM
    i = model.intrinsics
    return img.reshape(i.height, i.width, 3).astype(np.uint8)


def _fan_cloud(spacing: float = 0.4) -> np.ndarray:
    """What the cloud above the lid holds: the fan's surface and the stem's column above it."""
    g = np.arange(-FAN_R, FAN_R + 1e-9, spacing)
    X, Z = np.meshgrid(g, g)
    r = np.hypot(X, Z)
    ring = (r > STEM_R) & (r < FAN_R)
    fan = np.stack([X[ring] + STEM_XZ[0], np.full(ring.sum(), FAN_Y), Z[ring] + STEM_XZ[1]], 1)
    a = np.arange(0, 2 * np.pi, spacing / STEM_R)
    ys = np.arange(3.0 + spacing, STEM_TOP, spacing)
    A, Y = np.meshgrid(a, ys)
    col = np.stack([STEM_XZ[0] + STEM_R * np.cos(A.ravel()), Y.ravel(), STEM_XZ[1] + STEM_R * np.sin(A.ravel())], 1)
    return np.concatenate([fan, col])


@pytest.fixture(scope="module")
def fan_views():
    intr = Intrinsics(160, 160, 400.0, 400.0, 79.5, 79.5)
    base = Pose.look_at((0.0, 60.0, -80.0), (0.0, -3.0, 0.0))
    out = []
    for k in range(24):
        m = CameraModel(intr, base.compose_turntable(15.0 * k))
        out.append((m, _render_with_fan(m)))
    return out


def _radial_err(pts):
    return np.abs(np.hypot(pts[:, 0] - STEM_XZ[0], pts[:, 2] - STEM_XZ[1]) - STEM_R)


def test_a_leaf_fan_above_the_rim_hides_what_is_behind_it(fan_views):
    args = (np.eye(4), RIM_R, STEM_XZ, STEM_R + 0.5, 3.0, _bark_samples(STEM))
    loose = BelowRimParams(widen_mm=np.inf)
    # neither rule: the fan's pixels count as the stem's wherever it hides a cell, a cone
    pts0, _, _, info0 = stem_below_rim(fan_views, *args, loose)
    assert len(pts0) and (_radial_err(pts0) > 1.5).mean() > 0.25
    # the cloud above as occluders: only clear views count, and the soil's colour is learnt
    # where no leaf stands in front of it
    pts1, _, _, info1 = stem_below_rim(fan_views, *args, loose, occluders=_fan_cloud())
    assert info1["occluders"]["points"] > 0 and info1["cell_views_occluded"] > 0.1, info1
    assert info1["colour"]["separation_sd"] > 2 * info0["colour"]["separation_sd"]
    # a stem no wider than its foot: the fan's underside goes without the occluders too
    pts2, _, _, info2 = stem_below_rim(fan_views, *args, BelowRimParams())
    assert info2["foot"]["cells_dropped"] > 0
    # (alone it leaves the cells within `widen_mm` of the foot's radius under the fan)
    for pts, p95 in ((pts1, 0.7), (pts2, BelowRimParams().widen_mm + 0.3)):
        assert len(pts) > 50
        err = _radial_err(pts)
        assert np.median(err) < 0.3 and np.percentile(err, 95) < p95
        assert pts[:, 1].min() >= SOIL_Y - 0.4
        assert pts[:, 1].max() - SOIL_Y >= BelowRimParams().min_rise_mm  # the foot, seen up to under the fan


def test_a_soil_hidden_in_every_view_is_said_not_guessed():
    """A cloud above the lid that covers the whole opening leaves no soil pixel to learn
    the soil's colour from: the stage says so instead of splitting on an empty class."""
    views = _views(STEM)
    g = np.arange(-RIM_R - 5.0, RIM_R + 5.0, 0.3)
    X, Z = np.meshgrid(g, g)
    lid = np.stack([X.ravel(), np.full(X.size, FAN_Y), Z.ravel()], 1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no empty-class covariance (numpy's RuntimeWarning)
        pts, _, _, info = stem_below_rim(views, np.eye(4), RIM_R, STEM_XZ, STEM_R + 0.5, 3.0, _bark_samples(STEM),
                                         BelowRimParams(), occluders=lid)
    assert len(pts) == 0
    assert info["soil_colour_samples"] < 20 and "soil is hidden" in info["reason"], info
