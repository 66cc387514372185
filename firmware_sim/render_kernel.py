"""Compiled loops of the renderer (numba): shading geometry, lattice noise, the edge test,
and the ray rows and hit compaction around each Embree cast.

Why: a fresh 1280 x 916 view shades ~340 k hits (primary rays and anti-aliasing
samples); in numpy each hit cost ~1.3 us, nearly all of it in (n, 3) temporaries and
gathers. These loops do the same arithmetic per hit, in the same order and the same
float widths as the numpy code they replace (float32 where it was float32, every
constant of the width numpy gave it), so the images stay the same bit for bit; the
tests in tests/firmware_sim/test_render_kernel.py hold each loop against its numpy
form. Compiled once per checkout (`cache=True` keeps the machine code in __pycache__;
where that is not writable numba compiles in each process, ~2 s) and run without the
GIL (`nogil=True`): the renderer's thread pool shades its tiles side by side.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_M32 = np.uint64(0xFFFFFFFF)


@njit(cache=True, nogil=True, error_model="numpy")
def shade_geometry(origin, d, t, prim, uv, tri_vn, face_normals, tri_part, two_sided, tri_rest,
                   light_pts, light_w, ambient):
    """Per hit: the rest-frame point (n,3) float64, the irradiance (n,) float32 and the part
    (n,) int32 -- `render._Shader.hits` without the albedo, with its floats.

    Two passes: the hit points and normals first (per hit), then the lights one by one over
    all hits, so the compiler runs the light loop on several hits per instruction (each
    hit still adds its lights in the same order: the same sums). `error_model="numpy"`:
    a division by zero gives inf as numpy's does, and no check stops the vector loop."""
    n = len(t)
    rest = np.empty((n, 3), np.float64)
    irr = np.empty(n, np.float32)
    tpart = np.empty(n, np.int32)
    pos = np.empty((3, n), np.float32)  # hit points and normals by coordinate (contiguous rows)
    nrm = np.empty((3, n), np.float32)
    one = np.float32(1.0)
    tiny = np.float32(1e-20)
    crease_cos = np.float32(0.7)
    zero = np.float32(0.0)
    nl = len(light_w)
    for i in range(n):
        ti = t[i]
        dx, dy, dz = d[i, 0], d[i, 1], d[i, 2]
        pos[0, i] = dx * ti + origin[0]
        pos[1, i] = dy * ti + origin[1]
        pos[2, i] = dz * ti + origin[2]
        u, v = uv[i, 0], uv[i, 1]
        w0 = one - u - v
        p = prim[i]
        nx = tri_vn[p, 0, 0] * w0 + tri_vn[p, 1, 0] * u + tri_vn[p, 2, 0] * v
        ny = tri_vn[p, 0, 1] * w0 + tri_vn[p, 1, 1] * u + tri_vn[p, 2, 1] * v
        nz = tri_vn[p, 0, 2] * w0 + tri_vn[p, 1, 2] * u + tri_vn[p, 2, 2] * v
        nn = nx * nx + ny * ny + nz * nz
        if not nn >= tiny:  # np.maximum(nn, tiny) (a NaN stays NaN)
            if nn < tiny:
                nn = tiny
        s = one / np.float32(np.sqrt(nn))
        nx, ny, nz = nx * s, ny * s, nz * s
        fx, fy, fz = face_normals[p, 0], face_normals[p, 1], face_normals[p, 2]
        if nx * fx + ny * fy + nz * fz < crease_cos:
            nx, ny, nz = fx, fy, fz
        tp = tri_part[p]
        tpart[i] = tp
        if two_sided[tp] and nx * dx + ny * dy + nz * dz > zero:
            nx, ny, nz = -nx, -ny, -nz
        nrm[0, i], nrm[1, i], nrm[2, i] = nx, ny, nz
        w0d, ud, vd = np.float64(w0), np.float64(u), np.float64(v)
        for c in range(3):
            rest[i, c] = tri_rest[p, 0, c] * w0d + tri_rest[p, 1, c] * ud + tri_rest[p, 2, c] * vd
        irr[i] = ambient
    _add_lights(pos[0], pos[1], pos[2], nrm[0], nrm[1], nrm[2], light_pts, light_w, irr)
    return rest, irr, tpart


@njit(cache=True, nogil=True, error_model="numpy")
def _add_lights(px, py, pz, nx, ny, nz, light_pts, light_w, irr):
    """irr += w * max(0, n.L) / |L|^3 for each light point in turn (L = light - hit,
    unnormalised): the reference renderer's column form, one light over all hits."""
    zero = np.float32(0.0)
    for k in range(len(light_w)):
        lxk, lyk, lzk, wk = light_pts[k, 0], light_pts[k, 1], light_pts[k, 2], light_w[k]
        for i in range(len(irr)):
            lx = lxk - px[i]
            ly = lyk - py[i]
            lz = lzk - pz[i]
            c = lx * nx[i] + ly * ny[i] + lz * nz[i]
            r2 = lx * lx + ly * ly + lz * lz
            r2 = r2 * np.sqrt(r2)
            q = c / r2 * wk
            # numpy adds max(c, 0) / r2 * w: +0 where c <= 0 (irr stays as it is); NaN stays NaN
            irr[i] = irr[i] + (zero if c <= zero else q)


@njit(cache=True, nogil=True)
def ray_rows(origin, dirs):
    """(n, 6) float32 rows (origin, direction) as Embree takes them (numpy's two strided
    column copies cost ~8 ns a ray)."""
    n = dirs.shape[0]
    rays = np.empty((n, 6), np.float32)
    for i in range(n):
        for c in range(3):
            rays[i, c] = origin[c]
            rays[i, 3 + c] = dirs[i, c]
    return rays


@njit(cache=True, nogil=True)
def compact_hits(t, prim, uv):
    """The rays that hit (t finite): their indices, t, triangle ids (int64) and
    barycentrics, in ray order, as `np.flatnonzero(np.isfinite(t))` and its gathers."""
    n = t.shape[0]
    m = 0
    for i in range(n):
        if np.isfinite(t[i]):
            m += 1
    idx = np.empty(m, np.int64)
    th = np.empty(m, np.float32)
    ph = np.empty(m, np.int64)
    uvh = np.empty((m, 2), np.float32)
    j = 0
    for i in range(n):
        if np.isfinite(t[i]):
            idx[j] = i
            th[j] = t[i]
            ph[j] = prim[i]
            uvh[j, 0] = uv[i, 0]
            uvh[j, 1] = uv[i, 1]
            j += 1
    return idx, th, ph, uvh


@njit(cache=True, nogil=True)
def apply_irradiance(albedo, irr):
    """albedo = clip(albedo, 0, 1) * irr per row, in place (float32)."""
    zero, one = np.float32(0.0), np.float32(1.0)
    for i in range(albedo.shape[0]):
        e = irr[i]
        for c in range(3):
            a = albedo[i, c]
            if a < zero:
                a = zero
            elif a > one:
                a = one
            albedo[i, c] = a * e
    return albedo


@njit(cache=True, nogil=True, inline="always")
def _mix(h, a, k):
    """One round of plant_texture._hash_mix on a uint64 holding a uint32 state."""
    m = np.uint64(0xFFFFFFFF)
    x = np.uint64(a & 0xFFFFFFFF)
    kk = np.uint64((0x27D4EB2F + 0x1000193 * k) & 0xFFFFFFFF)
    h = h ^ ((x * kk) & m)
    h = (h * np.uint64(0x85EBCA6B)) & m
    h = h ^ (h >> np.uint64(13))
    h = (h * np.uint64(0xC2B2AE35)) & m
    h = h ^ (h >> np.uint64(16))
    return h


@njit(cache=True, nogil=True)
def value_noise(p, scale, seed):
    """plant_texture.value_noise for (n, dim) float64 points (dim 1..3), the same values.

    The corners' hashes share their leading rounds as in value_noise_numpy (corner bit k
    is the offset along axis k, so each axis doubles the states: 14 rounds in 3-D, not
    24); each corner's weight is the same product in the same order, and the corners are
    summed in the same order, so the floats are those of hashing every corner alone."""
    n, dim = p.shape
    out = np.empty(n, np.float64)
    h0 = np.uint64((seed * 0x9E3779B1 + 0x85EBCA6B) & 0xFFFFFFFF)
    i0 = np.empty(3, np.int64)
    f = np.empty(3, np.float64)
    hs = np.empty(8, np.uint64)
    ws = np.empty(8, np.float64)
    for i in range(n):
        for k in range(dim):
            q = p[i, k] / scale
            fl = np.floor(q)
            fr = q - fl
            f[k] = fr * fr * (3 - 2 * fr)
            i0[k] = np.int64(fl)
        hs[0] = h0
        ws[0] = 1.0
        m = 1
        for k in range(dim):
            for j in range(m):  # corner j + m has offset 1 along k, corner j offset 0
                hs[j + m] = _mix(hs[j], i0[k] + 1, k)
                ws[j + m] = ws[j] * f[k]
                hs[j] = _mix(hs[j], i0[k] + 0, k)
                ws[j] = ws[j] * (1 - f[k])
            m *= 2
        acc = 0.0
        for corner in range(m):
            acc = acc + ws[corner] * (np.float64(hs[corner]) / 4294967296.0)
        out[i] = acc
    return out


@njit(cache=True, nogil=True)
def hash_unit(ints, seed):
    """plant_texture.hash_unit over the columns of an (n, k) int64 array, the same values."""
    n, m = ints.shape
    out = np.empty(n, np.float64)
    h0 = np.uint64((seed * 0x9E3779B1 + 0x85EBCA6B) & 0xFFFFFFFF)
    for i in range(n):
        h = h0
        for k in range(m):
            h = _mix(h, ints[i, k], k)
        out[i] = np.float64(h) / 4294967296.0
    return out


@njit(cache=True, nogil=True)
def _unit_rows(v, out):
    """render._unit (v / |v|, rows of zero length kept) into float32 `out`, numpy's floats:
    |v| = sqrt((x*x + y*y) + z*z), the order np.linalg.norm's reduction adds a row of three."""
    for i in range(v.shape[0]):
        x, y, z = v[i, 0], v[i, 1], v[i, 2]
        n = np.sqrt((x * x + y * y) + z * z)
        if not n > 0:
            n = 1.0
        out[i, 0] = np.float32(x / n)
        out[i, 1] = np.float32(y / n)
        out[i, 2] = np.float32(z / n)


@njit(cache=True, nogil=True)
def normals(vertices, triangles):
    """(unit face normals (M,3), unit area-weighted vertex normals (N,3), corner table
    (M,3,3)), float32: `_FrameGeometry`'s np.cross / np.bincount / _unit, the same floats
    (each corner's bincount sums in triangle order, then the three are added)."""
    m, nv = triangles.shape[0], vertices.shape[0]
    fn = np.empty((m, 3), np.float64)
    for j in range(m):
        a, b, c = triangles[j, 0], triangles[j, 1], triangles[j, 2]
        e1x = vertices[b, 0] - vertices[a, 0]
        e1y = vertices[b, 1] - vertices[a, 1]
        e1z = vertices[b, 2] - vertices[a, 2]
        e2x = vertices[c, 0] - vertices[a, 0]
        e2y = vertices[c, 1] - vertices[a, 1]
        e2z = vertices[c, 2] - vertices[a, 2]
        fn[j, 0] = e1y * e2z - e1z * e2y
        fn[j, 1] = e1z * e2x - e1x * e2z
        fn[j, 2] = e1x * e2y - e1y * e2x
    vn = np.zeros((nv, 3), np.float64)
    acc = np.empty((nv, 3), np.float64)
    for k in range(3):
        acc[:] = 0.0
        for j in range(m):
            t = triangles[j, k]
            for c in range(3):
                acc[t, c] += fn[j, c]
        for i in range(nv):
            for c in range(3):
                vn[i, c] += acc[i, c]
    face = np.empty((m, 3), np.float32)
    vert = np.empty((nv, 3), np.float32)
    _unit_rows(fn, face)
    _unit_rows(vn, vert)
    corner = np.empty((m, 3, 3), np.float32)
    for j in range(m):
        for k in range(3):
            for c in range(3):
                corner[j, k, c] = vert[triangles[j, k], c]
    return face, vert, corner


@njit(cache=True, nogil=True, inline="always")
def _differ(pa, pb, za, zb, la, lb, rel, jump):
    return pa != pb or abs(za - zb) > rel * min(za, zb) or abs(la - lb) > jump


@njit(cache=True, nogil=True)
def edge_mask(part, depth, radiance, rel, jump):
    """Pixels that differ from a right or lower neighbour in part, depth (relative jump
    `rel`) or brightness (the mean of R, G, B: jump `jump`), both sides marked; the band
    form in render_reference.py is its definition. One pass, no temporaries: numpy's
    mean over the colour axis alone was three quarters of that form's time. Brightness
    is numpy's float32 mean: (r + g) + b, divided by 3."""
    H, W = part.shape
    lum = np.empty((H, W), np.float32)
    three = np.float32(3.0)
    for r in range(H):
        for c in range(W):
            lum[r, c] = (radiance[r, c, 0] + radiance[r, c, 1] + radiance[r, c, 2]) / three
    edge = np.zeros((H, W), np.bool_)
    for r in range(H):
        for c in range(W):
            if c + 1 < W and _differ(part[r, c], part[r, c + 1], depth[r, c], depth[r, c + 1],
                                     lum[r, c], lum[r, c + 1], rel, jump):
                edge[r, c] = True
                edge[r, c + 1] = True
            if r + 1 < H and _differ(part[r, c], part[r + 1, c], depth[r, c], depth[r + 1, c],
                                     lum[r, c], lum[r + 1, c], rel, jump):
                edge[r, c] = True
                edge[r + 1, c] = True
    return edge


@njit(cache=True, nogil=True)
def box_filter(samples, radiance, vs, us):
    """radiance[vs[i], us[i]] = samples[i].mean(axis=0) for (n, S2, 3) float32 samples:
    numpy's mean over that axis adds the samples in order, then divides by S2 in float32."""
    n, s2 = samples.shape[0], samples.shape[1]
    div = np.float32(s2)
    for i in range(n):
        for c in range(3):
            acc = samples[i, 0, c]
            for k in range(1, s2):
                acc = acc + samples[i, k, c]
            radiance[vs[i], us[i], c] = acc / div


@njit(cache=True, nogil=True)
def sensor_dn(radiance, scale, noise, sigma, use_noise, out):
    """out = clip(rint(radiance * scale [+ noise * sigma]), 0, 255) as uint8: sensor_image's
    numpy arithmetic per value (the product in the radiance's width, noise * sigma in float32)."""
    lo, hi = radiance.dtype.type(0), radiance.dtype.type(255)
    for i in range(radiance.shape[0]):
        dn = radiance[i] * scale
        if use_noise:
            dn = dn + noise[i] * sigma
        dn = np.rint(dn)
        if dn < lo:
            dn = lo
        elif dn > hi:
            dn = hi
        out[i] = np.uint8(dn)
