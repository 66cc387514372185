"""The built seedling: placement on the platter, triangle budget, sway weights, textures, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_sim.world.mesh import LABEL_LEAF, LABEL_POT, LABEL_SOIL, LABEL_STEM, merge_parts
from firmware_sim.world.population import draw_spec
from firmware_sim.world.seedling import build_seedling
from firmware_sim.world.spec import template


@pytest.fixture(scope="module")
def pine():
    return build_seedling(template("massoniana", seed=5))


@pytest.fixture(scope="module")
def millet():
    return build_seedling(template("millet", seed=5))


def test_default_seedling_triangle_budget(pine):
    assert 10_000 <= pine.triangle_count <= 30_000
    V, T, L, P = merge_parts(pine.parts)
    assert len(T) == pine.triangle_count and T.max() < len(V)
    assert set(np.unique(L)) == {LABEL_POT, LABEL_SOIL, LABEL_STEM, LABEL_LEAF}


def test_placed_on_platter(pine):
    pot = pine.part("pot")
    assert pot.vertices[:, 1].min() == pytest.approx(0.0, abs=1e-9)
    assert pot.vertices[:, 1].max() == pytest.approx(pine.spec.pot.height_mm)
    r = np.hypot(pot.vertices[:, 0], pot.vertices[:, 2])
    assert np.abs(pot.vertices[:, [0, 2]].mean(axis=0)).max() < 1e-6  # centred on the axis
    assert r.max() == pytest.approx(pine.spec.pot.top_diameter_mm / 2)
    soil = pine.part("soil")
    assert np.ptp(soil.vertices[:, 1]) == 0 and soil.vertices[0, 1] == pytest.approx(pine.soil_y_mm)
    assert pine.soil_y_mm == pytest.approx(pine.spec.pot.height_mm - pine.spec.pot.soil_depth_mm)
    np.testing.assert_allclose(pine.stem_base, [0.0, pine.soil_y_mm, 0.0])
    np.testing.assert_allclose(pine.stem_axis.centres[0], pine.stem_base)
    # the apex stands `height_mm` above the base, stem along +y
    assert pine.stem_axis.centres[-1, 1] - pine.soil_y_mm == pytest.approx(pine.spec.stem.height_mm)


def test_sway_weights(pine):
    assert pine.part("pot").sway_weight is None and pine.part("soil").sway_weight is None
    stem = pine.part("stem")
    sides = pine.spec.stem.sides
    ring_w = stem.sway_weight[:-1].reshape(-1, sides)
    assert np.all(ring_w == ring_w[:, :1])  # a ring moves as one
    assert ring_w[0, 0] == 0.0 and ring_w[-1, 0] == pytest.approx(1.0)
    assert np.all(np.diff(ring_w[:, 0]) > 0)
    h = (pine.stem_axis.centres[:, 1] - pine.soil_y_mm) / pine.spec.stem.height_mm
    np.testing.assert_allclose(ring_w[:, 0], h**2)
    # every needle's vertices share the weight of its attachment height
    nd = pine.part("needles")
    per = 4 * (pine.spec.needles.segments + 1)
    w = nd.sway_weight.reshape(-1, per)
    assert np.all(w == w[:, :1])
    attach_y = nd.vertices.reshape(-1, per, 3)[:, :2, 1].mean(axis=1)  # base section of the first strip
    expect = np.clip((attach_y - pine.soil_y_mm) / pine.spec.stem.height_mm, 0, 1) ** 2
    main = slice(0, pine.spec.needles.fascicles * pine.spec.needles.per_fascicle)
    np.testing.assert_allclose(w[main, 0], expect[main], atol=0.02)


def test_displacement_bends_top_not_base(pine):
    stem = pine.part("stem")
    vec = np.array([2.0, 0.0, -1.0])
    moved = pine.displaced_vertices(stem, vec)
    d = moved - stem.vertices
    assert np.allclose(d[: pine.spec.stem.sides], 0.0)
    np.testing.assert_allclose(d[-1], vec)
    assert pine.displaced_vertices(pine.part("pot"), vec) is pine.part("pot").vertices


def test_deterministic_and_seed_dependent():
    a = build_seedling(draw_spec(11))
    b = build_seedling(draw_spec(11))
    c = build_seedling(draw_spec(12))
    assert [p.name for p in a.parts] == [p.name for p in b.parts]
    for pa, pb in zip(a.parts, b.parts):
        assert np.array_equal(pa.vertices, pb.vertices) and np.array_equal(pa.triangles, pb.triangles)
        pts = pa.vertices[pa.triangles[:, 0]]
        ids = np.arange(len(pa.triangles))
        assert np.array_equal(pa.albedo(pts, ids), pb.albedo(pts, ids))
    assert not np.array_equal(a.part("stem").vertices, c.part("stem").vertices)


def test_albedos_in_range_and_textured(pine, millet):
    rng = np.random.default_rng(0)
    for s in (pine, millet):
        for p in s.parts:
            ids = rng.integers(0, len(p.triangles), 2000)
            bary = rng.dirichlet([1, 1, 1], 2000)
            pts = (p.vertices[p.triangles[ids]] * bary[:, :, None]).sum(axis=1)
            c = p.albedo(pts, ids)
            assert c.shape == (2000, 3) and c.min() >= 0 and c.max() <= 1, p.name
    # a paper label carries sharp print: dark ink and bright paper inside its rectangle
    lab = pine.spec.pot.labels[0]
    pot = pine.part("pot")
    a = np.radians(lab.azimuth_deg + np.linspace(-8, 8, 200))
    y = np.full_like(a, lab.centre_height_mm)
    r = pot.albedo.outer_radius(y)
    c = pot.albedo(np.stack([r * np.cos(a), y, r * np.sin(a)], 1), np.zeros(200, int)).mean(axis=1)
    assert c.max() > 0.8 and c.min() < 0.15
    # the soil has grain contrast
    xz = rng.uniform(-20, 20, (4000, 2))
    soil = pine.part("soil").albedo(np.stack([xz[:, 0], np.full(4000, pine.soil_y_mm), xz[:, 1]], 1),
                                    np.zeros(4000, int))
    assert soil.mean(axis=1).std() > 0.03


def test_millet_leaves(millet):
    leaves = millet.parts_with_label(LABEL_LEAF)
    assert len(leaves) == millet.spec.leaves.count
    assert all(p.name.startswith("leaf-") for p in leaves)
    assert millet.part("stem").label == LABEL_STEM
    for p in leaves:  # leaves spring from the culm, above the soil
        assert p.vertices[:, 1].min() >= millet.soil_y_mm - 1.0
