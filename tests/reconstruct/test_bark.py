"""The stem hidden inside a crown, found by bark-coloured votes (station.reconstruct.bark).

The scene is analytic, so the test knows exactly where the stem is: a brown vertical
cylinder (r = 1.5 mm) inside a cage of green bars (r = 0.8 mm) on two rings (4 and 7 mm),
ray-cast into 2 x 24 pinhole views on black. No ray passes through both rings twice, so
the visual hull is a drum around the stem and the silhouettes never show the stem;
through the gaps of the rings it shows in colour.
"""

from __future__ import annotations

import numpy as np
import pytest

from raycast import pixel_rays, vertical_cylinder_roots

from station.camera_model import CameraModel, Intrinsics, Pose, rotation_y
from station.reconstruct.bark import BarkParams, bark_mask, hidden_stem_points
from station.reconstruct.carve import GridSpec, Silhouette, carve

STEM_R, BAR_R = 1.5, 0.8
RINGS = ((4.0, 8, 0.0), (7.0, 12, 0.5))  # (radius, bars, angular offset in bar steps)
Y0, Y1 = 0.0, 20.0
BARK, NEEDLE = np.array([110, 120, 50]), np.array([45, 100, 35])  # bark top: red/green 0.9; needle 0.45


def _bars():
    out = []
    for radius, n, off in RINGS:
        a = (np.arange(n) + off) * 2 * np.pi / n
        out.append(np.stack([radius * np.cos(a), radius * np.sin(a)], 1))
    return np.concatenate(out)


def _render(model: CameraModel, stem_colour) -> tuple[np.ndarray, np.ndarray]:
    """(image, foreground) of the stem and the bars (vertical cylinders, y in [Y0, Y1])."""
    i = model.intrinsics
    o, d = pixel_rays(model)
    best = np.full(len(d), np.inf)
    colour = np.zeros((len(d), 3))
    circles = [((0.0, 0.0), STEM_R, stem_colour)] + [(tuple(c), BAR_R, NEEDLE) for c in _bars()]
    for centre, r, col in circles:
        ok, t, _ = vertical_cylinder_roots(o, d, centre, r)
        y = o[1] + t * d[:, 1]
        hit = ok & (t > 0) & (y >= Y0) & (y <= Y1) & (t < best)
        best[hit] = t[hit]
        colour[hit] = col
    img = colour.reshape(i.height, i.width, 3).astype(np.uint8)
    return img, np.isfinite(best).reshape(i.height, i.width)


def _scene(stem_colour):
    intr = Intrinsics(128, 128, 800.0, 800.0, 63.5, 63.5)
    views = []
    for cam_y in (10.0, 60.0):  # a front ring and an oblique ring
        base = Pose.look_at((0.0, cam_y, -150.0), (0.0, 10.0, 0.0))
        for k in range(24):
            pose = base.compose_turntable(15.0 * k)
            m = CameraModel(intr, pose)
            img, fg = _render(m, stem_colour)
            views.append((m, img, fg))
    grid = GridSpec((-10.0, Y0 + 0.5, -10.0), (10.0, Y1 - 0.5, 10.0), 1.0)
    cr = carve([Silhouette.from_camera(m, fg) for m, _, fg in views], grid, rule="centre", tolerance_px=0.4,
               allowed_misses=1)
    surface = cr.centres(cr.surface()[0])
    return views, cr, surface


@pytest.fixture(scope="module")
def brown():
    return _scene(BARK)


def test_bark_mask_tells_bark_from_needles_and_black():
    img = np.array([[BARK, NEEDLE, [100, 70, 40], [6, 6, 6], [200, 200, 200]]], np.uint8)
    got = bark_mask(img, np.ones((1, 5), bool), BarkParams())
    assert got.tolist() == [[True, False, True, False, False]]  # grey/white: green not above blue


def test_silhouettes_alone_do_not_reach_the_stem(brown):
    _, _, surface = brown
    side = surface[(surface[:, 1] > Y0 + 3) & (surface[:, 1] < Y1 - 3)]  # not the drum's ends
    r = np.hypot(side[:, 0], side[:, 2])
    assert len(side) > 100 and r.min() > STEM_R + 1.5  # the hull's surface is the cage's drum


def test_hidden_stem_is_found_where_it_is(brown):
    views, cr, surface = brown
    pts, col, nrm, info = hidden_stem_points(iter(views), cr.cells, 1.0, surface)
    assert len(pts) > 100, info
    r = np.hypot(pts[:, 0], pts[:, 2])
    assert np.mean(np.abs(r - STEM_R)) < 0.5, info
    assert np.percentile(np.abs(r - STEM_R), 95) < 1.0
    # the stem's surface is covered: 1 mm of every true sample
    a, y = np.meshgrid(np.linspace(0, 2 * np.pi, 60, endpoint=False), np.linspace(Y0 + 1, Y1 - 1, 30))
    true = np.stack([STEM_R * np.cos(a.ravel()), y.ravel(), STEM_R * np.sin(a.ravel())], 1)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(pts).query(true)
    assert (d < 1.0).mean() > 0.9
    # coloured from bark pixels, unit normals
    assert (col[:, 0] > 0.7 * col[:, 1]).all()
    assert np.allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-5)


def test_a_green_stem_gives_no_points():
    views, cr, surface = _scene(NEEDLE)
    pts, _, _, info = hidden_stem_points(iter(views), cr.cells, 1.0, surface)
    assert len(pts) == 0, info


def test_a_view_is_kept_only_where_the_voting_cells_project(brown):
    """At 3840 x 2748 the views' crops did not fit in 4 GiB: each view keeps only the pixels
    that the voting cells can project to, and the votes are the same as on the whole crop."""
    from station.reconstruct.bark import _OFFSETS, _view_masks, _votes

    views, cr, _ = brown
    centre = (cr.cells + 0.5) * 1.0
    cells = cr.cells[(np.abs(centre[:, 0]) < 3) & (np.abs(centre[:, 2]) < 3) & (centre[:, 1] < 12)]
    box = (cells.min(axis=0) * 1.0, (cells.max(axis=0) + 1) * 1.0)
    p = BarkParams()
    whole = [_view_masks(m, im, fg, 1.0, p) for m, im, fg in views]
    cut = [_view_masks(m, im, fg, 1.0, p, box) for m, im, fg in views]
    assert all(c.flags.size < 0.6 * w.flags.size for c, w in zip(cut, whole))
    X1 = (cells + 0.5) * 1.0
    X2 = ((cells[:, None, :] * 2 + _OFFSETS[None]).reshape(-1, 3) + 0.5) * 0.5
    for a, b in zip(_votes(X1, whole, sharp=False), _votes(X1, cut, sharp=False)):
        assert np.array_equal(a, b)
    for a, b in zip(_votes(X2, whole, sharp=True), _votes(X2, cut, sharp=True)):
        assert np.array_equal(a, b)
    assert _votes(X2, cut, sharp=True)[0].sum() > 0  # the stem is among them: a real comparison
