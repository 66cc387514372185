"""The renderer as it was before the fast path (2026-12-12): one Embree scene of all
posed parts rebuilt per frame, every ray in the scene's box cast and shaded.

Why keep it: it is the reference that `tests/firmware_sim/test_render_fast.py` holds the
fast `Renderer` against (same bytes on settle-sized views), and `station bench render`
times it next to the fast one. It shares with `render.py` only the pieces that both use
unchanged (settings, the ray cache, the jitter hash, the sensor model).
Do not optimise it.
"""

from __future__ import annotations

import time
from typing import Sequence

import numpy as np
import open3d as o3d

from firmware_sim.render import (_MISS, _RAYS, MAX_HEIGHT, MAX_WIDTH, Light, Posed, RenderError, RenderResult,
                                 RenderSettings, _pixel_jitter, _unit, _world_dirs)
from firmware_sim.world.mesh import LABEL_BACKGROUND
from station.camera_model import CameraModel


def _edge_mask(part: np.ndarray, depth: np.ndarray, radiance: np.ndarray,
               st: RenderSettings, band: int = 256) -> np.ndarray:
    """Pixels that differ from a right/down neighbour in part, depth or brightness (both
    sides marked). Works in row bands so a 4K frame needs no full-size temporaries;
    `depth` holds a large finite value where nothing was hit."""
    H = part.shape[0]
    edge = np.zeros(part.shape, bool)
    rel, jump = np.float32(st.depth_jump_rel), np.float32(st.colour_jump)

    def differ(pa, pb, za, zb, la, lb):
        d = pa != pb
        d |= np.abs(za - zb) > rel * np.minimum(za, zb)
        d |= np.abs(la - lb) > jump
        return d

    for r0 in range(0, H, band):
        r1 = min(H, r0 + band + 1)  # one row of overlap for the vertical pairs
        p, z, lum = part[r0:r1], depth[r0:r1], radiance[r0:r1].mean(axis=-1)
        h = differ(p[:, :-1], p[:, 1:], z[:, :-1], z[:, 1:], lum[:, :-1], lum[:, 1:])
        e = edge[r0:r1]
        e[:, :-1] |= h
        e[:, 1:] |= h
        v = differ(p[:-1], p[1:], z[:-1], z[1:], lum[:-1], lum[1:])
        e[:-1] |= v
        e[1:] |= v
    return edge


def _sample_xy(grid: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of the padded ray grid at pixel coordinates (u, v)."""
    gu, gv = u + 1.0, v + 1.0
    H2, W2 = grid.shape[:2]
    u0 = np.clip(np.floor(gu).astype(np.int64), 0, W2 - 2)
    v0 = np.clip(np.floor(gv).astype(np.int64), 0, H2 - 2)
    fu = (gu - u0).astype(np.float32)[:, None]
    fv = (gv - v0).astype(np.float32)[:, None]
    a, b = grid[v0, u0], grid[v0, u0 + 1]
    c, d = grid[v0 + 1, u0], grid[v0 + 1, u0 + 1]
    return (a * (1 - fu) + b * fu) * (1 - fv) + (c * (1 - fu) + d * fu) * fv


class _FrameGeometry:
    """The posed parts merged into one Embree scene, plus what shading needs per triangle."""

    def __init__(self, posed: Sequence[Posed]) -> None:
        self.parts = [p.part for p in posed]
        verts, rest, tris, tri_part, tri_local = [], [], [], [], []
        offset = 0
        for i, p in enumerate(posed):
            vw = np.asarray(p.vertices_world, dtype=np.float64)
            if vw.shape != p.part.vertices.shape:
                raise RenderError(f"part {p.part.name!r}: posed vertices {vw.shape} do not match the "
                                  f"rest vertices {p.part.vertices.shape}")
            if not np.all(np.isfinite(vw)):
                raise RenderError(f"part {p.part.name!r}: posed vertices contain NaN/inf")
            verts.append(vw)
            rest.append(p.part.vertices)
            tris.append(p.part.triangles.astype(np.int64) + offset)
            tri_part.append(np.full(len(p.part.triangles), i, np.int32))
            tri_local.append(np.arange(len(p.part.triangles), dtype=np.int32))
            offset += len(vw)
        self.scene = o3d.t.geometry.RaycastingScene()
        if offset == 0:
            self.empty = True
            return
        self.empty = False
        self.vertices = np.concatenate(verts)
        self.rest = np.concatenate(rest)
        self.triangles = np.concatenate(tris)
        self.tri_part = np.concatenate(tri_part)
        self.tri_local = np.concatenate(tri_local)
        if len(self.triangles):
            self.scene.add_triangles(self.vertices.astype(np.float32), self.triangles.astype(np.uint32))
        else:
            self.empty = True
            return
        self.two_sided = np.array([p.two_sided for p in self.parts], bool)
        self.labels = np.array([p.label for p in self.parts], np.int8)
        v = self.vertices[self.triangles]
        fn = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])  # area-weighted face normals
        vn = np.zeros_like(self.vertices)
        for k in range(3):
            for c in range(3):
                vn[:, c] += np.bincount(self.triangles[:, k], weights=fn[:, c], minlength=len(vn))
        self.face_normals = _unit(fn).astype(np.float32)
        self.vertex_normals = _unit(vn).astype(np.float32)

    def normalized_box(self, camera: CameraModel, margin: float) -> tuple[float, float, float, float] | None:
        """(x0, x1, y0, y1) bounding the scene in undistorted normalised image coordinates
        (a pinhole projection maps each triangle into the hull of its vertices, so no ray
        outside can hit); the whole plane if something lies behind the camera; None if
        the scene is empty."""
        if self.empty:
            return None
        pc = camera.pose.to_camera(self.vertices)
        if pc[:, 2].min() <= 1e-6:
            return (-np.inf, np.inf, -np.inf, np.inf)
        x, y = pc[:, 0] / pc[:, 2], pc[:, 1] / pc[:, 2]
        return (x.min() - margin, x.max() + margin, y.min() - margin, y.max() + margin)

    def cast(self, origin: np.ndarray, dirs: np.ndarray) -> dict[str, np.ndarray]:
        n = len(dirs)
        if self.empty or n == 0:
            return {"idx": np.zeros(0, np.int64)}
        rays = np.empty((n, 6), np.float32)
        rays[:, :3] = origin
        rays[:, 3:] = dirs
        r = self.scene.cast_rays(o3d.core.Tensor(rays))
        t = r["t_hit"].numpy()
        idx = np.flatnonzero(np.isfinite(t))
        return {"idx": idx, "t": t[idx], "prim": r["primitive_ids"].numpy()[idx].astype(np.int64),
                "uv": r["primitive_uvs"].numpy()[idx]}



class ReferenceRenderer:
    """The previous renderer (see the module docstring); same interface as `Renderer`."""

    def __init__(self, settings: RenderSettings | None = None) -> None:
        self.settings = settings or RenderSettings()

    def render(self, posed: Sequence[Posed], camera: CameraModel, lights: Sequence[Light],
               light_on: dict[int, bool] | None = None) -> RenderResult:
        st = self.settings
        intr = camera.intrinsics
        W, H = int(intr.width), int(intr.height)
        if not (1 <= W <= MAX_WIDTH and 1 <= H <= MAX_HEIGHT):
            raise RenderError(f"resolution {W}x{H} outside 1x1..{MAX_WIDTH}x{MAX_HEIGHT}")
        if st.supersample < 1:
            raise RenderError(f"supersample must be >= 1, got {st.supersample}")
        t_start = time.perf_counter()
        geom = _FrameGeometry(posed)
        on = light_on or {}
        active = [lt for lt in lights if on.get(lt.channel, True)]
        shade = _Shader(geom, active, st, total_power=sum(lt.power for lt in lights))
        grid = _RAYS.grid(intr)
        origin = camera.pose.center.astype(np.float32)
        R = camera.pose.R
        t_setup = time.perf_counter()

        radiance = np.empty((H, W, 3), np.float32)
        radiance[:] = shade.background
        part = np.full((H, W), -1, np.int16)
        depth = np.full((H, W), _MISS, np.float32)
        box = geom.normalized_box(camera, margin=2.0 / min(intr.fx, intr.fy))
        rows = max(1, st.tile_rays // W)
        for v0 in range(0, H, rows) if box is not None else ():
            v1 = min(H, v0 + rows)
            xy = grid[v0 + 1:v1 + 1, 1:W + 1].reshape(-1, 2)
            # only rays inside the scene's pinhole bounding box can hit anything
            sel = np.flatnonzero((xy[:, 0] >= box[0]) & (xy[:, 0] <= box[1])
                                 & (xy[:, 1] >= box[2]) & (xy[:, 1] <= box[3]))
            if len(sel) == 0:
                continue
            dirs, inv = _world_dirs(xy[sel], R)
            col, pid, t = shade(origin, dirs)
            rr, cc = np.divmod(sel, W)
            rr += v0
            radiance[rr, cc] = col
            part[rr, cc] = pid
            depth[rr, cc] = t * inv
        t_primary = time.perf_counter()

        n_edge = 0
        S = st.supersample
        if S > 1 and not geom.empty:
            edge = _edge_mask(part, depth, radiance, st)
            vs, us = np.nonzero(edge)
            n_edge = len(vs)
            per_batch = max(1, st.tile_rays // (S * S))
            cells = (np.arange(S * S) % S, np.arange(S * S) // S)
            for k0 in range(0, n_edge, per_batch):
                ku, kv = us[k0:k0 + per_batch], vs[k0:k0 + per_batch]
                n = len(ku)
                jit = _pixel_jitter(ku, kv, S * S, st.seed)
                ou = (cells[0][None, :] + jit[:, :, 0]) / S - 0.5
                ov = (cells[1][None, :] + jit[:, :, 1]) / S - 0.5
                su = (ku[:, None] + ou).ravel()
                sv = (kv[:, None] + ov).ravel()
                dirs, _ = _world_dirs(_sample_xy(grid, su, sv), R)
                col, _, _ = shade(origin, dirs)
                radiance[kv, ku] = col.reshape(n, S * S, 3).mean(axis=1)
        t_aa = time.perf_counter()

        labels = np.full((H, W), LABEL_BACKGROUND, np.int8)
        hitmask = part >= 0
        if not geom.empty:
            labels[hitmask] = geom.labels[part[hitmask]]
        depth[~hitmask] = np.inf  # misses were _MISS (finite) for the edge test
        return RenderResult(radiance, labels, depth, part, n_edge / float(W * H), {
            "setup_s": t_setup - t_start, "primary_s": t_primary - t_setup,
            "antialias_s": t_aa - t_primary, "total_s": t_aa - t_start})


class _Shader:
    """Cast a batch of rays and shade the hits: (colour (n,3), part index (n,), t (n,))."""

    def __init__(self, geom: _FrameGeometry, lights: Sequence[Light], st: RenderSettings,
                 total_power: float) -> None:
        self.geom = geom
        self.st = st
        pts, w = [], []
        for lt in lights:
            p = lt.points()
            pts.append(p)
            w.append(np.full(len(p), lt.power * lt.ref_distance_mm ** 2 / len(p)))
        self.light_pts = np.concatenate(pts).astype(np.float32) if pts else np.zeros((0, 3), np.float32)
        self.light_w = np.concatenate(w).astype(np.float32) if w else np.zeros(0, np.float32)
        lit = sum(lt.power for lt in lights)
        frac = lit / total_power if total_power > 0 else 0.0
        self.ambient = np.float32(st.ambient * lit)
        self.background = np.asarray(st.background, np.float32) * np.float32(frac)

    def __call__(self, origin: np.ndarray, dirs: np.ndarray):
        n = len(dirs)
        col = np.empty((n, 3), np.float32)
        col[:] = self.background
        pid = np.full(n, -1, np.int16)
        t_out = np.full(n, _MISS, np.float32)
        r = self.geom.cast(origin, dirs)
        idx = r["idx"]
        if len(idx) == 0:
            return col, pid, t_out
        g = self.geom
        t, prim, uv = r["t"], r["prim"], r["uv"]
        d = dirs[idx]
        t_out[idx] = t
        pos = d * t[:, None]
        pos += origin[None, :]
        tri = g.triangles[prim]
        w0 = (1.0 - uv[:, 0] - uv[:, 1])[:, None]
        w1, w2 = uv[:, 0:1], uv[:, 1:2]
        vn = g.vertex_normals
        nrm = vn[tri[:, 0]] * w0
        nrm += vn[tri[:, 1]] * w1
        nrm += vn[tri[:, 2]] * w2
        nrm *= (np.float32(1.0) / np.sqrt(np.maximum((nrm * nrm).sum(axis=1), np.float32(1e-20))))[:, None]
        fn = g.face_normals[prim]
        crease = (nrm * fn).sum(axis=1) < 0.7  # sharp edge: keep the facet normal
        nrm[crease] = fn[crease]
        tpart = g.tri_part[prim]
        flip = ((nrm * d).sum(axis=1) > 0) & g.two_sided[tpart]  # back face of a two-sided part
        nrm[flip] *= np.float32(-1.0)
        rv = g.rest
        rest = rv[tri[:, 0]] * w0
        rest += rv[tri[:, 1]] * w1
        rest += rv[tri[:, 2]] * w2
        albedo = np.empty((len(t), 3), np.float32)
        order = np.argsort(tpart, kind="stable")
        bounds = np.flatnonzero(np.diff(tpart[order])) + 1
        for sel in np.split(order, bounds):
            pi = int(tpart[sel[0]])
            a = np.asarray(g.parts[pi].albedo(rest[sel], g.tri_local[prim[sel]]), dtype=np.float32)
            if a.shape != (len(sel), 3):
                raise RenderError(f"part {g.parts[pi].name!r}: albedo returned shape {a.shape}, "
                                  f"expected ({len(sel)}, 3)")
            albedo[sel] = a
        np.clip(albedo, 0.0, 1.0, out=albedo)
        albedo *= self._irradiance(pos, nrm)[:, None]
        col[idx] = albedo
        pid[idx] = tpart
        return col, pid, t_out

    def _irradiance(self, pos: np.ndarray, nrm: np.ndarray) -> np.ndarray:
        """Ambient + sum over light samples of w * max(0, n.L) / |L|^3 (L unnormalised),
        in column form (several times faster in numpy than row-wise einsums)."""
        px, py, pz = (np.ascontiguousarray(pos[:, k]) for k in range(3))
        nx, ny, nz = (np.ascontiguousarray(nrm[:, k]) for k in range(3))
        irr = np.full(len(pos), self.ambient, np.float32)
        for (lx, ly, lz), w in zip(self.light_pts, self.light_w):
            dx, dy, dz = lx - px, ly - py, lz - pz
            r2 = dx * dx
            r2 += dy * dy
            r2 += dz * dz
            c = dx * nx
            c += dy * ny
            c += dz * nz
            np.maximum(c, 0.0, out=c)
            r2 *= np.sqrt(r2)
            c /= r2
            c *= w
            irr += c
        return irr
