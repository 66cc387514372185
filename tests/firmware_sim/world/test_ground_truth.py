"""Ground truth checked against the geometry independently (issue 3), and the labelled clouds."""

from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest
from scipy.integrate import quad

from firmware_sim.world.ground_truth import ground_truth, stem_slice_diameter, write_ground_truth
from firmware_sim.world.labelled_cloud import (CloudFormatError, read_cloud_ply, sample_labelled_cloud,
                                               sample_surface, write_cloud_npz, write_cloud_ply)
from firmware_sim.world.leaves import width_profile
from firmware_sim.world.mesh import LABEL_LEAF, LABEL_STEM, merge_parts
from firmware_sim.world.population import draw_spec
from firmware_sim.world.seedling import build_seedling
from firmware_sim.world.spec import template
from firmware_sim.world.stem import axis_derivative

SEEDS = [0, 3, 8, 21]


@pytest.fixture(scope="module", params=SEEDS)
def drawn(request):
    return build_seedling(draw_spec(request.param))


@pytest.fixture(scope="module")
def millet():
    return build_seedling(draw_spec(4, "millet"))


def test_stem_length_matches_integral_of_axis(drawn):
    st = drawn.spec.stem
    true_len, err = quad(lambda u: float(np.linalg.norm(axis_derivative(st, u)[0])), 0.0, 1.0, limit=200)
    assert err < 1e-6
    gt = ground_truth(drawn)
    assert gt["stem_length_mm"] == pytest.approx(true_len, rel=1e-4)
    assert gt["stem_length_mm"] >= st.height_mm


def test_bowed_stem_is_longer_than_tall():
    s = template("massoniana", seed=1)
    s.stem.bow_mm, s.stem.lean_mm = 25.0, 10.0
    gt = ground_truth(build_seedling(s))
    true_len = quad(lambda u: float(np.linalg.norm(axis_derivative(s.stem, u)[0])), 0.0, 1.0, limit=200)[0]
    assert gt["stem_length_mm"] > s.stem.height_mm + 5.0
    assert gt["stem_length_mm"] == pytest.approx(true_len, rel=1e-4)


def test_ground_diameter_matches_a_slice_of_the_stem_mesh(drawn):
    stem = drawn.part("stem")
    y0 = drawn.soil_y_mm
    w = stem_slice_diameter(stem.vertices, y0 - 1.0, y0 + 1.0)
    gt = ground_truth(drawn)
    assert w == pytest.approx(gt["ground_diameter_mm"], rel=0.04)
    assert gt["ground_diameter_mm"] == pytest.approx(drawn.spec.stem.ground_diameter_mm)


def test_plant_height_from_leaf_vertices(drawn):
    V, T, L, _ = merge_parts(drawn.parts)
    leaf_top = V[np.unique(T[L == LABEL_LEAF])][:, 1].max()
    stem_bottom = V[np.unique(T[L == LABEL_STEM])][:, 1].min()
    gt = ground_truth(drawn)
    assert gt["plant_height_mm"] == pytest.approx(leaf_top - stem_bottom, abs=0.3)
    # needles of the apical tuft reach above the apex, but by less than a needle's length
    h = drawn.spec.stem.height_mm
    assert h < gt["plant_height_mm"] < h + 2.0 * drawn.spec.needles.length_mm
    assert gt["height_diameter_ratio"] == pytest.approx(gt["plant_height_mm"] / gt["ground_diameter_mm"])


def test_leaf_area_against_open3d_and_width_integral(millet):
    gt = ground_truth(millet)
    leaves = millet.parts_with_label(LABEL_LEAF)
    o3d_area = 0.0
    for p in leaves:
        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(p.vertices), o3d.utility.Vector3iVector(p.triangles))
        o3d_area += m.get_surface_area()
    assert gt["leaf_area_mm2"] == pytest.approx(o3d_area, rel=1e-9)
    # analytic: one-sided area = width * length * integral of the width profile
    prof = quad(width_profile, 0.0, 1.0)[0]
    analytic = 0.0
    for p in leaves:
        mid = p.vertices[1::3]
        analytic += millet.spec.leaves.width_mm * np.linalg.norm(np.diff(mid, axis=0), axis=1).sum() * prof
    assert gt["leaf_area_mm2"] == pytest.approx(analytic, rel=0.01)
    assert 1000.0 < gt["leaf_area_mm2"] < 50000.0
    assert gt["plant_height_above_rim_mm"] > 0


def test_write_ground_truth(tmp_path, millet):
    p = tmp_path / "gt" / "truth.json"
    gt = write_ground_truth(p, millet)
    back = json.loads(p.read_text())
    assert back == json.loads(json.dumps(gt))
    for key in ("plant_height_mm", "ground_diameter_mm", "stem_length_mm", "height_diameter_ratio",
                "leaf_area_mm2", "species", "seed"):
        assert key in back
    assert back["species"] == "millet" and back["seed"] == 4
    assert not list(p.parent.glob(".*tmp*"))


def test_labelled_cloud_is_on_the_surfaces_and_area_weighted(drawn):
    n = 20_000
    pts, lab = sample_labelled_cloud(drawn, n, np.random.default_rng(0))
    assert pts.shape == (n, 3) and lab.shape == (n,) and set(np.unique(lab)) == {0, 1, 2}
    V, T, L, _ = merge_parts(drawn.parts)
    cloud_label = np.select([L == LABEL_STEM, L == LABEL_LEAF], [1, 2], 0)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(T.astype(np.uint32)))
    q = scene.compute_closest_points(o3d.core.Tensor(pts.astype(np.float32)))
    dist = np.linalg.norm(q["points"].numpy() - pts, axis=1)
    assert np.percentile(dist, 99.9) < 1e-3
    agree = cloud_label[q["primitive_ids"].numpy()] == lab
    assert agree.mean() > 0.99
    v = V[T]
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    for k in (0, 1, 2):
        p = area[cloud_label == k].sum() / area.sum()
        assert abs((lab == k).mean() - p) < 4 * np.sqrt(p * (1 - p) / n) + 1e-4


def test_swayed_cloud_moves_top_only():
    s = build_seedling(template("massoniana", seed=2))
    vec = np.array([3.0, 0.0, 0.0])
    a = sample_surface(s, 5000, np.random.default_rng(1))
    b = sample_surface(s, 5000, np.random.default_rng(1), sway_vector=vec)
    d = b.points - a.points
    assert np.allclose(d[a.labels == 0], 0.0)
    top = (a.labels == 1) & (a.points[:, 1] > s.soil_y_mm + 0.95 * s.spec.stem.height_mm)
    assert top.sum() > 3 and d[top, 0].min() > 2.6 and np.allclose(d[:, 1:], 0.0)
    np.testing.assert_array_equal(a.colours, b.colours)


@pytest.mark.parametrize("binary", [True, False])
def test_ply_round_trip_and_open3d_reads_it(tmp_path, binary):
    s = build_seedling(template("millet", seed=3))
    smp = sample_surface(s, 3000, np.random.default_rng(2))
    path = tmp_path / "c.ply"
    write_cloud_ply(path, smp.points, smp.labels, smp.colours, binary=binary)
    pts, lab, col = read_cloud_ply(path)
    np.testing.assert_allclose(pts, smp.points, atol=1e-3)
    np.testing.assert_array_equal(lab, smp.labels)
    np.testing.assert_allclose(col, smp.colours, atol=0.5 / 255 + 1e-9)
    pc = o3d.io.read_point_cloud(str(path))
    np.testing.assert_allclose(np.asarray(pc.points), smp.points, atol=1e-3)


def test_npz_round_trip(tmp_path):
    s = build_seedling(template("massoniana", seed=3))
    smp = sample_surface(s, 1000, np.random.default_rng(3))
    path = tmp_path / "c.npz"
    write_cloud_npz(path, smp.points, smp.labels, smp.colours)
    with np.load(path) as z:
        np.testing.assert_array_equal(z["points"], smp.points)
        np.testing.assert_array_equal(z["labels"], smp.labels)


@pytest.mark.parametrize("data, what", [
    (b"\x00\x01garbage", "not a PLY"),  # the PLY reader's own errors (tests/test_cloud_io.py), typed here
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n", "x, y, z"),
])
def test_bad_ply_is_a_typed_error_naming_the_file(tmp_path, data, what):
    p = tmp_path / "bad.ply"
    p.write_bytes(data)
    with pytest.raises(CloudFormatError) as e:
        read_cloud_ply(p)
    assert str(p) in str(e.value) and what in str(e.value)
