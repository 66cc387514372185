"""The renderer's compiled loops (firmware_sim/render_kernel.py) against the numpy code they
replace: bit for bit, so the images stay those of the reference renderer (whole images are
held against it in test_render_fast.py; these tests name the loop that breaks)."""

import numpy as np
import pytest

from firmware_sim import render_kernel as K
from firmware_sim.render import _unit, sensor_image
from firmware_sim.world import plant_texture as pt
from firmware_sim.world.population import draw_spec
from firmware_sim.world.seedling import build_seedling


@pytest.mark.parametrize("dim,scale,seed", [(2, 0.8, 21), (3, 3.0, 11), (3, 0.4, 2**31 - 2)])
def test_value_noise_is_the_numpy_definition(dim, scale, seed):
    rng = np.random.default_rng(dim)
    p = rng.normal(0.0, 60.0, (20000, dim))
    p[:50] = np.round(p[:50])  # points on lattice planes (f = 0 exactly)
    assert np.array_equal(pt.value_noise(p, scale, seed=seed), pt.value_noise_numpy(p, scale, seed=seed))


def test_hash_unit_is_the_numpy_definition():
    rng = np.random.default_rng(3)
    a = rng.integers(-(2**40), 2**40, (3, 5000))  # beyond 32 bits and negative: the low 32 bits count
    for k in (1, 2, 3):
        assert np.array_equal(pt.hash_unit(*a[:k], seed=2**31 - 5), pt.hash_unit_numpy(*a[:k], seed=2**31 - 5))
    row = rng.integers(0, 9, 400)  # broadcasting, as the pot label's glyphs call it
    assert np.array_equal(pt.hash_unit(row[:, None], np.arange(7)[None, :], seed=7),
                          pt.hash_unit_numpy(row[:, None], np.arange(7)[None, :], seed=7))


def _numpy_normals(v, tris):
    t = v[tris]
    fn = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    vn = np.zeros_like(v)
    for k in range(3):
        for c in range(3):
            vn[:, c] += np.bincount(tris[:, k], weights=fn[:, c], minlength=len(vn))
    return _unit(fn).astype(np.float32), _unit(vn).astype(np.float32)


def test_normals_are_the_numpy_ones():
    parts = build_seedling(draw_spec(0)).parts
    v = np.concatenate([p.vertices for p in parts])
    offs = np.cumsum([0] + [len(p.vertices) for p in parts])
    tris = np.concatenate([p.triangles.astype(np.int64) + o for p, o in zip(parts, offs)])
    rng = np.random.default_rng(0)
    v = v + rng.normal(0.0, 0.3, v.shape)  # a bent pose, not the rest one
    tris = np.concatenate([tris, [[0, 0, 1]]])  # a degenerate triangle: a zero normal stays zero
    face, vert, corner = K.normals(v, tris)
    f0, v0 = _numpy_normals(v, tris)
    assert np.array_equal(face, f0) and np.array_equal(vert, v0) and np.array_equal(corner, v0[tris])


@pytest.mark.parametrize("s2", [4, 9, 36])
def test_box_filter_is_numpy_mean(s2):
    rng = np.random.default_rng(s2)
    samples = rng.random((3000, s2, 3)).astype(np.float32)
    pix = rng.choice(60 * 80, 3000, replace=False)
    vs, us = pix // 80, pix % 80
    a, b = np.zeros((60, 80, 3), np.float32), np.zeros((60, 80, 3), np.float32)
    K.box_filter(samples, a, vs, us)
    b[vs, us] = samples.mean(axis=1)
    assert np.array_equal(a, b)


def _numpy_sensor(radiance, gain, sigma, rng):
    flat, out = radiance.reshape(-1), np.empty(radiance.size, np.uint8)
    step = 1 << 22
    for k in range(0, flat.size, step):
        dn = flat[k:k + step] * np.float32(255.0 * gain)
        if sigma > 0:
            dn += rng.standard_normal(dn.size, dtype=np.float32) * np.float32(sigma)
        np.rint(dn, out=dn)
        np.clip(dn, 0, 255, out=dn)
        out[k:k + step] = dn
    return out.reshape(radiance.shape)


@pytest.mark.parametrize("dtype,gain,sigma", [(np.float32, 1.0, 0.0), (np.float32, 0.7, 1.5), (np.float64, 1.0, 1.0)])
def test_sensor_image_is_the_numpy_arithmetic(dtype, gain, sigma):
    rng = np.random.default_rng(1)
    rad = (rng.random((300, 400, 3)) * 1.4 - 0.1).astype(dtype)
    rad.reshape(-1)[:512] = (np.arange(512) + 0.5) / np.float32(255.0 * gain)  # halves: round to even
    got = sensor_image(rad, gain, sigma, np.random.default_rng(9))
    assert np.array_equal(got, _numpy_sensor(rad, gain, sigma, np.random.default_rng(9)))


def test_edge_mask_is_the_reference_band_form():
    """The compiled edge test against render_reference's numpy one, on a strided window
    (the renderer passes the box's slice) with part, depth and brightness edges and ties
    at the thresholds' sides."""
    from firmware_sim.render import RenderSettings, _edge_mask
    from firmware_sim.render_reference import _edge_mask as numpy_edge_mask

    rng = np.random.default_rng(5)
    H, W = 700, 530  # over two of the numpy form's 256-row bands
    st = RenderSettings()
    part = np.full((H, W), -1, np.int16)
    part[100:600, 50:300] = 0
    part[250:450, 150:420] = 1
    part[rng.random((H, W)) < 0.002] = 2  # specks
    # depth and brightness steps scattered about their thresholds
    depth = (500.0 * (1.0 + st.depth_jump_rel * rng.choice([0.0, 0.9, 1.1], (H, W), p=[0.9, 0.05, 0.05]))
             ).astype(np.float32)
    depth[part < 0] = 1e9  # the finite miss value
    lum = 0.4 + st.colour_jump * rng.choice([0.0, 0.9, 1.1], (H, W), p=[0.9, 0.05, 0.05])
    radiance = (lum[:, :, None] * np.array([0.9, 1.0, 1.1])).astype(np.float32)
    for win in (np.s_[:, :], np.s_[37:651, 11:517]):
        got = _edge_mask(part[win], depth[win], radiance[win], st)
        want = numpy_edge_mask(part[win], depth[win], radiance[win], st)
        assert 0.01 < want.mean() < 0.99
        assert np.array_equal(got, want)


def test_ray_rows_and_hit_compaction_are_the_numpy_steps():
    rng = np.random.default_rng(8)
    origin = np.array([1.5, -2.0, 900.0], np.float32)
    dirs = rng.normal(size=(5000, 3)).astype(np.float32)
    rays = K.ray_rows(origin, dirs)
    want = np.empty((5000, 6), np.float32)
    want[:, :3], want[:, 3:] = origin, dirs
    assert np.array_equal(rays, want)

    t = rng.random(5000).astype(np.float32) * 500
    t[rng.random(5000) < 0.6] = np.inf  # misses, as Embree reports them
    prim = rng.integers(0, 2**32 - 1, 5000, dtype=np.uint32)  # beyond int32: widened, not wrapped
    uv = rng.random((5000, 2)).astype(np.float32)
    idx, th, ph, uvh = K.compact_hits(t, prim, uv)
    keep = np.flatnonzero(np.isfinite(t))
    assert np.array_equal(idx, keep) and np.array_equal(th, t[keep]) and np.array_equal(uvh, uv[keep])
    assert ph.dtype == np.int64 and np.array_equal(ph, prim[keep].astype(np.int64))
