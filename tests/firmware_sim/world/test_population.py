"""The nursery population: deterministic per seed, spread and correlated like real seedlings."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from firmware_sim.world.population import DIAMETER_RANGE_MM, HEIGHT_RANGE_MM, draw_spec
from firmware_sim.world.seedling import build_seedling
from firmware_sim.world.spec import SpecError, dump_spec, load_spec, parse_spec
from station.commands.sim_seedling import register_seedling


@pytest.mark.parametrize("species", ["massoniana", "millet"])
def test_same_seed_same_bytes_and_mesh(species):
    a, b = draw_spec(17, species), draw_spec(17, species)
    assert dump_spec(a) == dump_spec(b)
    assert dump_spec(parse_spec(dump_spec(a))) == dump_spec(a)
    assert dump_spec(draw_spec(18, species)) != dump_spec(a)
    ma, mb = build_seedling(a), build_seedling(parse_spec(dump_spec(b)))
    for pa, pb in zip(ma.parts, mb.parts):
        assert np.array_equal(pa.vertices, pb.vertices) and np.array_equal(pa.triangles, pb.triangles)


def test_massoniana_population_spread():
    specs = [draw_spec(s) for s in range(50)]
    h = np.array([s.stem.height_mm for s in specs])
    d = np.array([s.stem.ground_diameter_mm for s in specs])
    (h0, h1), (d0, d1) = HEIGHT_RANGE_MM["massoniana"], DIAMETER_RANGE_MM["massoniana"]
    assert h.min() >= h0 and h.max() <= h1 and d.min() >= d0 and d.max() <= d1
    assert h.min() < h0 + 0.2 * (h1 - h0) and h.max() > h1 - 0.25 * (h1 - h0)
    assert d.min() < d0 + 0.25 * (d1 - d0) and d.max() > d1 - 0.25 * (d1 - d0)
    assert np.corrcoef(h, d)[0, 1] > 0.4
    bows = np.array([s.stem.bow_mm for s in specs])
    assert bows.min() < 2.0 and bows.max() > 10.0
    e = np.array([s.stem.stiffness_mpa for s in specs])
    assert e.max() / e.min() > 4
    nb = [len(s.branches) for s in specs]
    assert 0 in nb and max(nb) >= 2
    freqs = np.array([build_seedling(s).sway_model.natural_freq_hz for s in specs[:20]])
    assert freqs.min() < 2.5 and freqs.max() > 5.0  # floppy and stiff individuals


def test_millet_population_spread():
    specs = [draw_spec(s, "millet") for s in range(30)]
    counts = {s.leaves.count for s in specs}
    assert len(counts) >= 3
    lengths = np.array([s.leaves.length_mm for s in specs])
    assert lengths.max() / lengths.min() > 1.4


def test_bad_draws():
    with pytest.raises(SpecError, match="species"):
        draw_spec(1, "oak")
    with pytest.raises(SpecError, match="seed"):
        draw_spec(-3)


def test_cli_writes_spec_truth_and_cloud(tmp_path):
    parser = argparse.ArgumentParser(prog="station sim")
    register_seedling(parser.add_subparsers(dest="sim_command", required=True))
    out, gt, cloud = tmp_path / "s.yaml", tmp_path / "gt.json", tmp_path / "c.ply"
    args = parser.parse_args(["seedling", "--seed", "9", "--species", "millet", "--out", str(out),
                              "--ground-truth", str(gt), "--cloud", str(cloud), "--points", "500"])
    assert args.func(args) == 0
    assert out.read_text() == dump_spec(draw_spec(9, "millet"))
    assert load_spec(out).species == "millet"
    assert '"leaf_area_mm2"' in gt.read_text()
    from firmware_sim.world.labelled_cloud import read_cloud_ply
    pts, lab, col = read_cloud_ply(cloud)
    assert pts.shape == (500, 3) and set(np.unique(lab)) <= {0, 1, 2}


@pytest.mark.parametrize("species", ["massoniana", "millet"])
def test_every_drawn_seedling_builds_a_sane_mesh(species):
    for seed in range(25):
        s = build_seedling(draw_spec(seed, species))
        assert s.triangle_count <= 30_000
        for p in s.parts:
            assert np.isfinite(p.vertices).all(), (seed, p.name)
            assert p.triangles.min() >= 0 and p.triangles.max() < len(p.vertices)
            if p.sway_weight is not None:
                assert p.sway_weight.min() >= 0.0 and p.sway_weight.max() <= 1.0 + 1e-12
        r_pot = s.spec.pot.top_diameter_mm / 2
        plant = np.vstack([p.vertices for p in s.parts if p.name not in ("pot", "soil")])
        inside = np.hypot(plant[:, 0], plant[:, 2]) < r_pot - s.spec.pot.wall_mm
        assert (plant[inside, 1] >= s.soil_y_mm - 1.0).all(), seed  # nothing grows into the soil
