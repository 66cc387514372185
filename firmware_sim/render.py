"""CPU ray casting of the synthetic station: what a camera of the real station would see.

Why ray casting (open3d's Embree `RaycastingScene`) and not a rasteriser: every ray goes
through the exact inverse of the OpenCV distortion model of `station.camera_model`, so
calibration and reconstruction downstream meet precisely the lens model they estimate.

One frame:
1. primary rays through pixel centres: per-pixel ray coordinates are cached per
   intrinsics (they never change); the rigid parts and the swaying parts are two
   groups, each cast only inside its own pinhole bounding box (nearer hit wins), in
   tiles on a small thread pool; a group unchanged since an earlier frame (the rigid
   parts while the table stands still) keeps its hits and anti-aliasing samples;
   shading is deferred: both groups are cast, and only the winning hit of a pixel or
   sample is shaded (per hit in the compiled loops of `render_kernel`, which do numpy's
   arithmetic: the same images; where the time goes: docs/simulated-camera.md);
2. Lambert shading of every hit from the strip lights (each a few point samples,
   inverse-square falloff) plus a small ambient term, albedo from the part's procedural
   texture at the REST-frame hit point (barycentric interpolation with primitive_uvs),
   smooth normals from the posed vertices (face normals across sharp creases);
3. adaptive anti-aliasing: pixels whose 4-neighbours differ (another part, a depth jump
   or a brightness jump: chessboard squares, pot labels) are re-rendered with S x S
   jittered-stratified samples (jitter hashed from the pixel: deterministic and local)
   and box-filtered, so thin stems keep their sub-pixel width and board corners their
   sub-pixel position; the sample rays are kept per camera (a scan's cameras stand
   still). At 1280 x 916 these samples (~235 k) outnumber the primary hits (~105 k);
4. `sensor_image` turns linear radiance into 8-bit RGB with gain and seeded Gaussian
   read noise (same seed, same bytes).

No shadows or inter-reflections: the station's diffuse strips in a black box make both
weak, and the segmentation downstream keys on the black background, not on shading.
"""

from __future__ import annotations

import dataclasses
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import open3d as o3d

from firmware_sim import render_kernel as _kernel
from firmware_sim.heap import keep_freed_memory
from firmware_sim.world.mesh import LABEL_BACKGROUND, MeshPart
from station.camera_model import CameraModel, Intrinsics

MAX_WIDTH, MAX_HEIGHT = 3840, 2748
_MISS = np.float32(1e9)  # ray length of a miss while rendering (finite: cheap edge test)

keep_freed_memory()  # a frame's temporaries stay in the heap for the next frame (firmware_sim/heap.py)


class RenderError(ValueError):
    """The scene or the camera cannot be rendered as asked (says what and why)."""


@dataclass(frozen=True)
class Light:
    """A strip light: a segment of `samples` point emitters, switched by `channel`.

    `power` is the irradiance (in albedo units: a white Lambert patch facing the strip
    at `ref_distance_mm` reflects about `power`) that the whole strip delivers.
    """

    start: tuple[float, float, float]
    end: tuple[float, float, float]
    channel: int
    power: float = 0.5
    samples: int = 4
    ref_distance_mm: float = 400.0

    def points(self) -> np.ndarray:
        s = np.linspace(0.0, 1.0, self.samples + 2)[1:-1] if self.samples > 1 else np.array([0.5])
        a, b = np.asarray(self.start, float), np.asarray(self.end, float)
        return a[None, :] + s[:, None] * (b - a)[None, :]


@dataclass
class RenderSettings:
    supersample: int = 3  # S: S x S samples on edge pixels (1 = no anti-aliasing)
    ambient: float = 0.025  # fraction of the full light power reaching every surface
    background: tuple[float, float, float] = (0.012, 0.013, 0.016)  # the black box, lit
    depth_jump_rel: float = 0.03  # neighbouring depths differing by more -> edge
    colour_jump: float = 0.04  # neighbouring radiance differing by more -> edge
    tile_rays: int = 1 << 18  # rays cast per batch (bounds the shading temporaries)
    seed: int = 0  # jitter pattern of the anti-aliasing samples (hashed per pixel)
    threads: int = 0  # threads casting and shading (0: the machine's cores, at most 4; same image)


@dataclass
class Posed:
    """One part at one instant: world-frame vertices next to its rest pose."""

    part: MeshPart
    vertices_world: np.ndarray  # (N,3)


@dataclass
class RenderResult:
    radiance: np.ndarray  # (H,W,3) float32 linear, ~0..1 for a white patch under full light
    labels: np.ndarray  # (H,W) int8 organ/scene label, LABEL_BACKGROUND where nothing was hit
    depth: np.ndarray  # (H,W) float32 camera-frame z in mm, inf where nothing was hit
    part: np.ndarray  # (H,W) int16 index into the posed part list, -1 = background
    edge_fraction: float = 0.0  # share of pixels that were supersampled
    timings: dict = field(default_factory=dict)
    reused: tuple = ()  # part groups ("rigid", "sway") taken from an earlier frame, not cast again


class _FrameGeometry:
    """Posed parts (all, or those in `indices`) in one Embree scene, plus what shading needs
    per triangle; `tri_part` holds indices into the whole posed list."""

    def __init__(self, posed: Sequence[Posed], indices: Sequence[int] | None = None,
                 vertices: list[np.ndarray] | None = None) -> None:
        self.parts = [p.part for p in posed]
        idx = tuple(range(len(posed)) if indices is None else indices)
        # `vertices`: those of `idx`, already checked by `_checked_vertices`
        verts = vertices if vertices is not None else _checked_vertices([posed[i] for i in idx])
        self.scene = o3d.t.geometry.RaycastingScene()
        top = _topology(idx, [self.parts[i] for i in idx])
        if top is None:
            self.empty = True
            return
        self.empty = False
        self.rest, self.triangles, self.tri_part, self.tri_local, self.tri_rest, self.part_ids, tri_u32 = top
        self.vertices = np.concatenate(verts)
        self.scene.add_triangles(self.vertices.astype(np.float32), tri_u32)
        self.two_sided = np.array([p.two_sided for p in self.parts], bool)
        self.labels = np.array([p.label for p in self.parts], np.int8)
        # unit face normals, unit area-weighted vertex normals and the per-triangle corner
        # table of those (one gather per hit instead of four), float32
        self.face_normals, self.vertex_normals, self.tri_vn = _kernel.normals(self.vertices, self.triangles)

    def cast(self, origin: np.ndarray, dirs: np.ndarray) -> dict[str, np.ndarray]:
        n = len(dirs)
        if self.empty or n == 0:
            return {"idx": np.zeros(0, np.int64)}
        rays = _kernel.ray_rows(np.asarray(origin, np.float32), np.asarray(dirs, np.float32))
        r = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
        idx, t, prim, uv = _kernel.compact_hits(r["t_hit"].numpy(), r["primitive_ids"].numpy(),
                                                r["primitive_uvs"].numpy())
        return {"idx": idx, "t": t, "prim": prim, "uv": uv}


def _checked_vertices(posed: Sequence[Posed]) -> list[np.ndarray]:
    """The posed vertices as float64 arrays, each of its part's rest shape and all finite
    (one finiteness pass over all of them; the part at fault is named)."""
    verts = []
    for p in posed:
        vw = np.asarray(p.vertices_world, dtype=np.float64)
        if vw.shape != p.part.vertices.shape:
            raise RenderError(f"part {p.part.name!r}: posed vertices {vw.shape} do not match the "
                              f"rest vertices {p.part.vertices.shape}")
        verts.append(vw)
    if verts and not np.isfinite(np.concatenate(verts)).all():
        bad = next(p for p, v in zip(posed, verts) if not np.isfinite(v).all())
        raise RenderError(f"part {bad.part.name!r}: posed vertices contain NaN/inf")
    return verts


_TOPOLOGY: OrderedDict = OrderedDict()
_TOPOLOGY_LOCK = threading.Lock()


def _topology(idx: tuple, parts: list):
    """What a group's scene needs that does not move (rest vertices, triangles, their part
    and local ids, rest corners, part ids): kept for the last few part sets, so the swaying
    group, rebuilt every settle frame, only re-poses its vertices. None if no triangles."""
    key = idx + tuple(id(p) for p in parts)
    with _TOPOLOGY_LOCK:
        hit = _TOPOLOGY.get(key)
        if hit is not None and all(a is b for a, b in zip(hit[0], parts)):
            _TOPOLOGY.move_to_end(key)
            return hit[1]
    rest, tris, tri_part, tri_local = [], [], [], []
    offset = 0
    for i, part in zip(idx, parts):
        rest.append(part.vertices)
        tris.append(part.triangles.astype(np.int64) + offset)
        tri_part.append(np.full(len(part.triangles), i, np.int32))
        tri_local.append(np.arange(len(part.triangles), dtype=np.int32))
        offset += len(part.vertices)
    top = None
    if offset and sum(len(t) for t in tris):
        rest, tris = np.concatenate(rest), np.concatenate(tris)
        tri_part, tri_local = np.concatenate(tri_part), np.concatenate(tri_local)
        top = (rest, tris, tri_part, tri_local, rest[tris], np.unique(tri_part), tris.astype(np.uint32))
    with _TOPOLOGY_LOCK:
        _TOPOLOGY[key] = (tuple(parts), top)  # the parts held: their ids stay theirs
        while len(_TOPOLOGY) > 8:
            _TOPOLOGY.popitem(last=False)
    return top


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


class _RayCache:
    """Normalised undistorted ray coordinates (x/z, y/z) on the pixel grid, padded by one
    pixel so sub-pixel samples can be interpolated; keyed by intrinsics."""

    def __init__(self, size: int = 4, coarse_step: int = 8) -> None:
        self._cache: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self._size = size
        self._lock = threading.Lock()
        self.coarse_step = coarse_step

    def grid(self, intr: Intrinsics) -> np.ndarray:
        key = (intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy, tuple(intr.dist))
        with self._lock:  # cameras may render from their own threads
            g = self._cache.get(key)
            if g is not None:
                self._cache.move_to_end(key)
                return g
            g = self._build(intr)
            self._cache[key] = g
            while len(self._cache) > self._size:
                self._cache.popitem(last=False)
            return g

    def _build(self, intr: Intrinsics) -> np.ndarray:
        W, H = intr.width, intr.height
        g = np.empty((H + 2, W + 2, 2), np.float32)
        # exact undistortion on a coarse lattice, bilinear in between, then one Newton
        # step per pixel (the lens map is smooth: the result matches `project` to ~1e-6 px)
        step = self.coarse_step
        cu = np.arange(-1.0, W + 1 + step, step)
        cv = np.arange(-1.0, H + 1 + step, step)
        cuu, cvv = np.meshgrid(cu, cv)
        coarse = intr.undistort_pixels(np.stack([cuu.ravel(), cvv.ravel()], 1)).reshape(len(cv), len(cu), 2)
        us = np.arange(-1, W + 1)
        iu, fu = (us + 1) // step, ((us + 1) % step / step)[None, :, None]
        rows = max(1, (1 << 18) // (W + 2))
        for v0 in range(-1, H + 1, rows):
            vs = np.arange(v0, min(v0 + rows, H + 1))
            iv, fv = (vs + 1) // step, ((vs + 1) % step / step)[:, None, None]
            a, b = coarse[iv][:, iu], coarse[iv][:, iu + 1]
            c, d = coarse[iv + 1][:, iu], coarse[iv + 1][:, iu + 1]
            xy = (a * (1 - fu) + b * fu) * (1 - fv) + (c * (1 - fu) + d * fu) * fv
            xd = ((us - intr.cx) / intr.fx)[None, :]
            yd = ((vs - intr.cy) / intr.fy)[:, None]
            x, y = _newton_undistort(intr, xy[..., 0], xy[..., 1], xd, yd)
            g[v0 + 1:v0 + 1 + len(vs), :, 0] = x
            g[v0 + 1:v0 + 1 + len(vs), :, 1] = y
        return g


_RAYS = _RayCache()


def _pixel_jitter(u: np.ndarray, v: np.ndarray, samples: int, seed: int) -> np.ndarray:
    """(n, samples, 2) offsets in [0, 1) hashed from the pixel and sample index alone, so a
    pixel's anti-aliasing never depends on which other pixels were supersampled."""
    k = np.arange(samples * 2, dtype=np.uint64)[None, :]
    h = (u.astype(np.uint64)[:, None] * np.uint64(0x9E3779B1) + v.astype(np.uint64)[:, None]
         * np.uint64(0x85EBCA77) + k * np.uint64(0xC2B2AE3D) + np.uint64(seed & 0xFFFFFFFF) * np.uint64(0x27D4EB2F))
    h ^= h >> np.uint64(15)
    h *= np.uint64(0x2C1B3C6D)
    h ^= h >> np.uint64(12)
    h *= np.uint64(0x297A2D39)
    h ^= h >> np.uint64(15)
    return ((h & np.uint64(0xFFFFFF)).astype(np.float64) / float(1 << 24)).reshape(len(u), samples, 2)


def _newton_undistort(intr: Intrinsics, x, y, xd, yd, steps: int = 1):
    """Refine normalised (x, y) so that distort(x, y) = (xd, yd): Newton steps with the
    analytic Jacobian of OpenCV's k1, k2, p1, p2, k3 model (quadratic convergence, where
    the plain fixed point crawls in the corners of a strong lens)."""
    k1, k2, p1, p2, k3 = (tuple(intr.dist) + (0.0,) * 5)[:5]
    for _ in range(steps):
        xx, yy, xy2 = x * x, y * y, 2.0 * x * y
        r2 = xx + yy
        rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        drad = 2.0 * (k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2))  # d rad / d r, over r
        ex = x * rad + p1 * xy2 + p2 * (r2 + 2.0 * xx) - xd
        ey = y * rad + p1 * (r2 + 2.0 * yy) + p2 * xy2 - yd
        a = rad + drad * xx + 2.0 * p1 * y + 6.0 * p2 * x  # d xd / dx
        b = drad * x * y + 2.0 * p1 * x + 2.0 * p2 * y  # d xd / dy (= d yd / dx)
        d = rad + drad * yy + 6.0 * p1 * y + 2.0 * p2 * x  # d yd / dy
        det = a * d - b * b
        det = np.where(np.abs(det) > 1e-12, det, 1e-12)
        x = x - (d * ex - b * ey) / det
        y = y - (a * ey - b * ex) / det
    return x, y


def _sample_xy(grid: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of the padded ray grid at pixel coordinates (u, v)."""
    gu, gv = u + 1.0, v + 1.0
    H2, W2 = grid.shape[:2]
    u0 = np.clip(np.floor(gu).astype(np.int64), 0, W2 - 2)
    v0 = np.clip(np.floor(gv).astype(np.int64), 0, H2 - 2)
    fu = (gu - u0).astype(np.float32)[:, None]
    fv = (gv - v0).astype(np.float32)[:, None]
    flat = grid.reshape(-1, 2)
    i = v0 * W2 + u0  # one flat index for the four corners (same values, fewer index passes)
    a, b = flat[i], flat[i + 1]
    i += W2
    c, d = flat[i], flat[i + 1]
    return (a * (1 - fu) + b * fu) * (1 - fv) + (c * (1 - fu) + d * fu) * fv


def _world_dirs(xy: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit world directions of camera rays (x/z, y/z, 1) -- R^T d written out per column
    (a (n,3) @ (3,3) matmul is several times slower in numpy) -- and 1/|(x, y, 1)|, the
    camera-z component of the unit ray (depth = t * that)."""
    x, y = xy[:, 0], xy[:, 1]
    inv = np.float32(1.0) / np.sqrt(x * x + y * y + np.float32(1.0))
    Rf = R.astype(np.float32)
    d = np.empty((len(xy), 3), np.float32)
    for c in range(3):
        d[:, c] = (Rf[0, c] * x + Rf[1, c] * y + Rf[2, c]) * inv
    return d, inv


def _box_of(pc: np.ndarray, margin: float) -> tuple[float, float, float, float]:
    """(x0, x1, y0, y1) bounding camera-frame points in undistorted normalised image
    coordinates (a pinhole projection maps each triangle into the hull of its vertices, so
    no ray outside can hit); the whole plane if a point lies behind the camera."""
    if pc[:, 2].min() <= 1e-6:
        return (-np.inf, np.inf, -np.inf, np.inf)
    x, y = pc[:, 0] / pc[:, 2], pc[:, 1] / pc[:, 2]
    return (x.min() - margin, x.max() + margin, y.min() - margin, y.max() + margin)


def _in_box(xy: np.ndarray, box) -> np.ndarray:
    return np.flatnonzero((xy[:, 0] >= box[0]) & (xy[:, 0] <= box[1]) & (xy[:, 1] >= box[2]) & (xy[:, 1] <= box[3]))


def _inv_len(xy: np.ndarray) -> np.ndarray:
    """1/|(x, y, 1)| in float32, the same arithmetic as `_world_dirs` (depth = t * that)."""
    x, y = xy[:, 0], xy[:, 1]
    return np.float32(1.0) / np.sqrt(x * x + y * y + np.float32(1.0))


def _box_span(W: int, H: int, box, extents=None) -> tuple[int, int, int, int] | None:
    """(r0, r1, c0, c1): the rows and columns that can hold a pixel whose centre ray lies
    inside `box`, from the grid's per-row y and per-column x extents (the whole frame
    without them or for an unbounded box); None when none can."""
    if extents is None or not all(np.isfinite(box)):
        return 0, H, 0, W
    ylo, yhi, xlo, xhi = extents
    rows = np.flatnonzero((yhi >= box[2]) & (ylo <= box[3]))
    cols = np.flatnonzero((xhi >= box[0]) & (xlo <= box[1]))
    if len(rows) == 0 or len(cols) == 0:
        return None
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


def _box_window(grid: np.ndarray, W: int, H: int, box, extents=None):
    """((r0, r1, c0, c1), mask): `_box_span`'s window and which of its pixels' centre rays
    lie inside `box`; None when none can. The same pixels as `_select_in_box`, as a 2D
    mask: whole-frame arrays are then filled by slices, not by fancy indexing."""
    span = _box_span(W, H, box, extents)
    if span is None:
        return None
    r0, r1, c0, c1 = span
    xy = grid[r0 + 1:r1 + 1, c0 + 1:c1 + 1]
    x, y = xy[..., 0], xy[..., 1]
    return span, (x >= box[0]) & (x <= box[1]) & (y >= box[2]) & (y <= box[3])


def _filled(shape: tuple[int, int], value: np.ndarray) -> np.ndarray:
    """An (H, W, C) float32 array of `value` at every (row, column): one row broadcast down
    the rows (five times faster than broadcasting the C-vector over every pixel at 4K)."""
    H, W = shape
    row = np.empty((W, len(value)), np.float32)
    row[:] = value
    out = np.empty((H, W, len(value)), np.float32)
    out[:] = row
    return out


def _select_in_box(grid: np.ndarray, W: int, H: int, box, tile: int, extents=None) -> np.ndarray:
    """Flat indices (row-major) of the pixels whose centre ray lies inside `box`; with the
    grid's per-row y and per-column x extents, only the rows and columns that can hold
    such a pixel are looked at."""
    span = _box_span(W, H, box, extents)
    if span is None:
        return np.zeros(0, np.int64)
    r0, r1, c0, c1 = span
    cw = c1 - c0
    step = max(1, tile // cw)
    out = []
    for v0 in range(r0, r1, step):
        v1 = min(r1, v0 + step)
        sel = _in_box(grid[v0 + 1:v1 + 1, c0 + 1:c1 + 1].reshape(-1, 2), box)
        if len(sel):
            rr, cc = np.divmod(sel, cw)
            out.append((rr + v0) * W + cc + c0)
    return np.concatenate(out) if out else np.zeros(0, np.int64)


_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def _forget_pool() -> None:
    """In a forked child the pool's threads do not exist: start a new pool there."""
    global _POOL, _POOL_LOCK
    _POOL, _POOL_LOCK = None, threading.Lock()


os.register_at_fork(after_in_child=_forget_pool)


default_threads: int | None = None  # RenderSettings.threads = 0 means this (None: the cores, at most 4)


def _threads(setting: int) -> int:
    if setting > 0:
        return setting
    return max(1, default_threads if default_threads else min(os.cpu_count() or 1, 4))


def _map(fn, items: list, threads: int) -> list:
    """fn over items, in order; on a shared thread pool when there is more than one item
    (numpy's loops and Embree release the GIL, so both cores work)."""
    global _POOL
    if threads <= 1 or len(items) <= 1:
        return [fn(i) for i in items]
    with _POOL_LOCK:
        if _POOL is None or _POOL._max_workers < threads:
            _POOL = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="render")
    return list(_POOL.map(fn, items))


def _chunks(a: np.ndarray, tile: int, threads: int, min_chunk: int = 16384) -> list[np.ndarray]:
    """`a` cut into pieces of at most `tile`, at least `threads` of them when it is large."""
    n = len(a)
    if n == 0:
        return []
    k = max(-(-n // max(tile, 1)), min(threads, max(1, n // min_chunk)))
    return np.array_split(a, k)


class _InvCache:
    """Per intrinsics: 1/|(x, y, 1)| of every pixel-centre ray (the camera-z of the unit
    ray), and the grid's y range per row and x range per column (to skip rows and
    columns outside a box)."""

    def __init__(self, size: int = 3) -> None:
        self._cache: OrderedDict[tuple, tuple] = OrderedDict()
        self._size = size
        self._lock = threading.Lock()

    def get(self, intr: Intrinsics, grid: np.ndarray) -> tuple:
        key = (intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy, tuple(intr.dist))
        with self._lock:
            g = self._cache.get(key)
            if g is None:
                W, H = intr.width, intr.height
                px = grid[1:H + 1, 1:W + 1]
                inv = _inv_len(px.reshape(-1, 2)).reshape(H, W)
                ext = (px[:, :, 1].min(axis=1), px[:, :, 1].max(axis=1),
                       px[:, :, 0].min(axis=0), px[:, :, 0].max(axis=0))
                g = (inv, ext)
                self._cache[key] = g
                while len(self._cache) > self._size:
                    self._cache.popitem(last=False)
            self._cache.move_to_end(key)
            return g


_INV = _InvCache()


class _Group:
    """Some of the posed parts (the rigid ones, or the swaying ones) seen by one camera under
    one set of lights: their primary hits over the frame and the anti-aliasing samples
    cast so far, per pixel. Reused while the parts' posed vertices are equal: between
    settle frames the table stands still, so only the swaying parts are cast again.

    Hits are cast first and shaded later, only where they win the depth test against the
    other group (deferred shading: a needle in front of the pot leaves the pot's hit
    behind it unshaded); a kept group shades a hit the first time it wins and keeps the
    colour. A hit's colour depends on its ray and hit alone, so the image is the same."""

    def __init__(self, posed: Sequence[Posed], indices: list[int], vertices: list[np.ndarray], box,
                 lights: Sequence[Light], st: RenderSettings, total_power: float, store: bool) -> None:
        self.vertices = [v.copy() for v in vertices] if store else vertices
        self.box = box
        self.wide_box = box  # set by each render: the box widened by 2 px more
        self.ready = threading.Event()  # set when the primary cast has ended
        self.broken = False  # the primary cast failed: not to be used
        self.geom = _FrameGeometry(posed, indices, vertices)
        self.shade = _Shader(self.geom, lights, st, total_power)
        self.store = store
        self.lock = threading.Lock()
        self._slot: np.ndarray | None = None  # pixel -> row of the sample store, -1 = not cast yet
        self._cap = 0
        self._n = 0

    def same(self, vertices: list[np.ndarray]) -> bool:
        return len(vertices) == len(self.vertices) and all(
            a.shape == b.shape and np.array_equal(a, b) for a, b in zip(vertices, self.vertices))

    def commit(self) -> None:
        """Build the Embree BVH now (open3d builds it on the first cast), before threads share it."""
        if not self.geom.empty:
            self.geom.cast(np.zeros(3, np.float32), np.array([[0.0, 0.0, 1.0]], np.float32))

    def primary(self, grid: np.ndarray, origin: np.ndarray, R: np.ndarray, W: int, H: int, tile: int,
                threads: int, extents=None) -> None:
        """Cast the pixel-centre rays inside this group's box; keep the hits (flat pixel, t,
        part, and what shading them needs), unshaded."""
        self.commit()
        sel = _select_in_box(grid, W, H, self.box, tile, extents)

        def run(chunk):
            xy = grid[chunk // W + 1, chunk % W + 1]
            dirs, _ = _world_dirs(xy, R)
            r = self.geom.cast(origin, dirs)
            i = r["idx"]
            return chunk[i], r["t"], r["prim"], r["uv"], dirs[i]

        out = _map(run, _chunks(sel, tile, threads), threads)
        cat = (lambda k, dt, shape: np.concatenate([o[k] for o in out]) if out else np.zeros(shape, dt))
        self.hit_pix = cat(0, np.int64, (0,))
        self.hit_t = cat(1, np.float32, (0,))
        self.hit_prim = cat(2, np.int64, (0,))
        self.hit_uv = cat(3, np.float32, (0, 2))
        self.hit_dir = cat(4, np.float32, (0, 3))
        self.hit_pid = self.geom.tri_part[self.hit_prim].astype(np.int16) if len(self.hit_prim) else \
            np.zeros(0, np.int16)
        self.hit_col = np.empty((len(self.hit_pix), 3), np.float32)
        self.hit_done = np.zeros(len(self.hit_pix), bool)

    def colours(self, rows: np.ndarray, origin: np.ndarray, tile: int, threads: int) -> np.ndarray:
        """Colours of the primary hits `rows` (distinct), shading those not shaded yet."""
        with self.lock:
            todo = rows[~self.hit_done[rows]]
            if len(todo):
                self.hit_col[todo] = self._shade(origin, self.hit_dir[todo], self.hit_t[todo],
                                                 self.hit_prim[todo], self.hit_uv[todo], tile, threads)
                self.hit_done[todo] = True
            return self.hit_col[rows]

    def _shade(self, origin, dirs, t, prim, uv, tile, threads) -> np.ndarray:
        parts = _chunks(np.arange(len(t)), tile, threads)
        out = _map(lambda j: self.shade.hits(origin, dirs[j], t[j], prim[j], uv[j])[0], parts, threads)
        return np.concatenate(out) if len(out) > 1 else out[0]

    def samples(self, pix: np.ndarray, rays_of, origin: np.ndarray, S2: int, npix: int, tile: int,
                threads: int) -> tuple[np.ndarray, np.ndarray]:
        """(t (n, S2), store rows (n,)) of the anti-aliasing samples of the pixels `pix`;
        `rays_of(k)` gives the sample rays (xy, dirs; S2 per pixel in a row) of pix[k].
        Misses read _MISS. Kept per pixel when the group is stored; colours come from
        `sample_colours` for the samples that win the depth test."""
        with self.lock:
            if self.store:
                if self._slot is None:
                    self._slot = np.full(npix, -1, np.int32)
                slot = self._slot[pix]
                new = np.flatnonzero(slot < 0)
            else:  # nothing is kept: the store holds this call's pixels only
                self._n = 0
                slot = np.full(len(pix), -1, np.int32)
                new = np.arange(len(pix))
            if len(new):
                self._grow(self._n + len(new), S2)
                rows = np.arange(self._n, self._n + len(new), dtype=np.int32)
                self._fill(new, rows, rays_of, origin, S2, tile, threads)
                if self.store:
                    self._slot[pix[new]] = rows
                slot[new] = rows
                self._n += len(new)
            return self._st[slot], slot

    def sample_colours(self, rows: np.ndarray, s: np.ndarray, origin: np.ndarray, tile: int,
                       threads: int) -> np.ndarray:
        """Colours of the hit samples (store row, sample index) = (rows, s), distinct pairs,
        shading those not shaded yet."""
        with self.lock:
            S2 = self._st.shape[1]
            f = rows.astype(np.int64) * S2 + s  # flat (row, sample): one index pass, not two
            done, sc = self._sdone.reshape(-1), self._sc.reshape(-1, 3)
            todo = f[~done[f]]
            if len(todo):
                sc[todo] = self._shade(origin, self._sdir.reshape(-1, 3)[todo], self._st.reshape(-1)[todo],
                                       self._sprim.reshape(-1)[todo], self._suv.reshape(-1, 2)[todo], tile, threads)
                done[todo] = True
            return sc[f]

    def _grow(self, need: int, S2: int) -> None:
        if need <= self._cap:
            return
        cap = max(2 * self._cap, need, 1024) if self.store else need
        old = (self._st, self._sprim, self._suv, self._sdir, self._sc, self._sdone) if self._n else None
        self._st = np.empty((cap, S2), np.float32)
        self._sprim = np.empty((cap, S2), np.int64)
        self._suv = np.empty((cap, S2, 2), np.float32)
        self._sdir = np.empty((cap, S2, 3), np.float32)
        self._sc = np.empty((cap, S2, 3), np.float32)
        self._sdone = np.empty((cap, S2), bool)
        if old is not None:
            n = self._n
            for a, b in zip((self._st, self._sprim, self._suv, self._sdir, self._sc, self._sdone), old):
                a[:n] = b[:n]
        self._cap = cap

    def _fill(self, k: np.ndarray, rows: np.ndarray, rays_of, origin, S2, tile, threads) -> None:
        """Cast the samples of pixels k into the store's `rows`, in chunks on the pool."""
        parts = _chunks(np.arange(len(k)), max(1, tile // S2), threads, min_chunk=max(1, 16384 // S2))

        def run(j):
            xy, dirs = rays_of(k[j])
            n = len(j) * S2
            t = np.full(n, _MISS, np.float32)
            prim = np.full(n, -1, np.int64)
            uv = np.zeros((n, 2), np.float32)
            sel = _in_box(xy, self.box)
            if len(sel):
                r = self.geom.cast(origin, dirs[sel])
                h = sel[r["idx"]]
                t[h], prim[h], uv[h] = r["t"], r["prim"], r["uv"]
            rr = rows[j]
            self._st[rr] = t.reshape(-1, S2)
            self._sprim[rr] = prim.reshape(-1, S2)
            self._suv[rr] = uv.reshape(-1, S2, 2)
            self._sdir[rr] = dirs.reshape(-1, S2, 3)
            self._sdone[rr] = False

        _map(run, parts, threads)


class _SampleRays:
    """The anti-aliasing sample rays (normalised xy and world directions, S x S per pixel)
    of one camera: they depend only on the pixel, the intrinsics, the camera's rotation
    and the jitter seed, so a kept table serves every later frame of that camera (a
    scan's cameras stand still while the table turns)."""

    def __init__(self, npix: int, S: int, keep: bool) -> None:
        self.S = S
        self.keep = keep
        self.slot = np.full(npix, -1, np.int32) if keep else None
        self.xy = np.zeros((0, S * S, 2), np.float32)
        self.dirs = np.zeros((0, S * S, 3), np.float32)
        self.n = 0
        self.lock = threading.Lock()

    def rows(self, pix, us, vs, grid, R, seed: int, threads: int, tile: int) -> np.ndarray:
        """Rows of `xy`/`dirs` holding the samples of the pixels pix = vs * W + us, made now
        for those not in the table yet."""
        S, S2 = self.S, self.S * self.S
        with self.lock:
            if self.keep:
                rows = self.slot[pix]
                new = np.flatnonzero(rows < 0)
            else:
                self.n = 0
                rows = np.full(len(pix), -1, np.int32)
                new = np.arange(len(pix))
            if len(new):
                need = self.n + len(new)
                if need > len(self.xy):
                    cap = max(2 * len(self.xy), need, 1024) if self.keep else need
                    xy, dirs = np.empty((cap, S2, 2), np.float32), np.empty((cap, S2, 3), np.float32)
                    xy[:self.n], dirs[:self.n] = self.xy[:self.n], self.dirs[:self.n]
                    self.xy, self.dirs = xy, dirs
                made = np.arange(self.n, need, dtype=np.int32)
                cells = (np.arange(S2) % S, np.arange(S2) // S)

                def run(j):
                    k = new[j]
                    jit = _pixel_jitter(us[k], vs[k], S2, seed)
                    ou = (cells[0][None, :] + jit[:, :, 0]) / S - 0.5
                    ov = (cells[1][None, :] + jit[:, :, 1]) / S - 0.5
                    xy = _sample_xy(grid, (us[k][:, None] + ou).ravel(), (vs[k][:, None] + ov).ravel())
                    self.xy[made[j]] = xy.reshape(-1, S2, 2)
                    self.dirs[made[j]] = _world_dirs(xy, R)[0].reshape(-1, S2, 3)

                _map(run, _chunks(np.arange(len(new)), max(1, tile // S2), threads, min_chunk=max(1, 16384 // S2)),
                     threads)
                if self.keep:
                    self.slot[pix[new]] = made
                rows[new] = made
                self.n = need
            return rows


class Renderer:
    """Renders posed parts through a camera.

    Same images as `render_reference.ReferenceRenderer` (bit for bit: every ray meets the
    same triangles with the same floats, but for a ray hitting two triangles at exactly
    the same distance, which either BVH may resolve either way), faster: the parts are cast as two groups (rigid
    and swaying), each only inside its own projected box, and a group whose posed
    vertices, camera, lights and settings are unchanged since an earlier frame is not cast
    again (its hits and anti-aliasing samples are kept, per pixel; a still table during a
    settle leaves only the swaying parts to cast). The depth test takes the nearer hit.
    Frames above `cache_max_pixels` are rendered the same way without keeping anything.
    """

    cache_entries = 8  # groups kept (rigid + swaying, per camera and resolution)
    ray_tables = 4  # per-camera sample-ray tables kept (a scan's cameras never move)
    cache_max_pixels = 1_500_000  # frames larger than this keep no groups (a 4K group is ~200 MB)

    def __init__(self, settings: RenderSettings | None = None) -> None:
        self.settings = settings or RenderSettings()
        self._groups: OrderedDict[tuple, _Group] = OrderedDict()
        self._rays: OrderedDict[tuple, _SampleRays] = OrderedDict()
        self._lock = threading.Lock()

    def clear_cache(self) -> None:
        """Forget every part group (the scene); the per-camera sample-ray tables stay, like
        the per-intrinsics pixel grid: they depend on the camera alone."""
        with self._lock:
            self._groups.clear()

    def _sample_rays(self, key, npix: int, S: int, store: bool) -> "_SampleRays":
        if not store:
            return _SampleRays(npix, S, keep=False)
        key = key + (S, self.settings.seed)
        with self._lock:
            r = self._rays.get(key)
            if r is None:
                r = self._rays[key] = _SampleRays(npix, S, keep=True)
                while len(self._rays) > self.ray_tables:
                    self._rays.popitem(last=False)
            self._rays.move_to_end(key)
            return r

    def _group(self, kind, key, posed, indices, vertices, box, active, total_power, store,
               primary_args) -> tuple[_Group, bool]:
        """The group for these parts, kept from an earlier frame or built and cast now. A
        group is in the cache before its primary cast ends (a render on another thread,
        e.g. another sub-instant of the same exposure, waits for it rather than casting
        it again)."""
        with self._lock:
            g = self._groups.get((kind, key))
            if g is not None and g.same(vertices) and g.box == box:
                self._groups.move_to_end((kind, key))
            else:
                g = None
        if g is not None:
            g.ready.wait()
            if not g.broken:
                return g, True
        g = _Group(posed, indices, vertices, box, active, self.settings, total_power, store)
        if store:
            with self._lock:
                self._groups[(kind, key)] = g
                self._groups.move_to_end((kind, key))
                while len(self._groups) > self.cache_entries:
                    self._groups.popitem(last=False)
        try:
            g.primary(*primary_args)
        except BaseException:
            g.broken = True
            with self._lock:
                if self._groups.get((kind, key)) is g:
                    del self._groups[(kind, key)]
            raise
        finally:
            g.ready.set()
        return g, False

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
        threads = _threads(st.threads)
        verts = _checked_vertices(posed)
        on = light_on or {}
        active = [lt for lt in lights if on.get(lt.channel, True)]
        total_power = sum(lt.power for lt in lights)
        grid = _RAYS.grid(intr)
        inv_grid, extents = _INV.get(intr, grid)
        origin = camera.pose.center.astype(np.float32)
        R = camera.pose.R
        margin = 2.0 / min(intr.fx, intr.fy)
        # the scene's box as one array (as the reference has it): inside it a miss has the
        # depth _MISS * inv of its ray, outside _MISS, which the edge test can tell apart
        n_tri = sum(len(p.part.triangles) for p in posed)
        nv = [len(v) for v in verts]
        box = None
        groups: list[_Group] = []
        reused = []
        if n_tri and sum(nv):
            pc = camera.pose.to_camera(np.concatenate(verts))
            box = _box_of(pc, margin)
            starts = np.concatenate([[0], np.cumsum(nv)])
            store = W * H <= self.cache_max_pixels
            key_cam = (W, H, intr.fx, intr.fy, intr.cx, intr.cy, tuple(intr.dist), R.tobytes(), camera.pose.t.tobytes())
            key = key_cam + (tuple(active), total_power, dataclasses.astuple(st))
            rigid = [i for i, p in enumerate(posed) if p.part.sway_weight is None and len(p.part.triangles)]
            sway = [i for i, p in enumerate(posed) if p.part.sway_weight is not None and len(p.part.triangles)]
            for kind, idx in (("rigid", rigid), ("sway", sway)):
                if not idx:
                    continue
                rows = np.concatenate([np.arange(starts[i], starts[i + 1]) for i in idx])
                gkey = key + (tuple(idx), tuple(id(posed[i].part) for i in idx))
                g, hit = self._group(kind, gkey, posed, idx, [verts[i] for i in idx], _box_of(pc[rows], margin),
                                     active, total_power, store,
                                     (grid, origin, R, W, H, st.tile_rays, threads, extents))
                g.wide_box = _box_of(pc[rows], 2.0 * margin)
                groups.append(g)
                reused.append(kind if hit else None)
        shade_bg = _Shader.background_of(active, st, total_power)
        t_setup = time.perf_counter()

        npx = W * H
        radiance = _filled((H, W), shade_bg)
        part = np.full((H, W), -1, np.int16)
        depth = np.full((H, W), _MISS, np.float32)
        rad_f, part_f = radiance.reshape(npx, 3), part.reshape(npx)
        t_ray = np.full(npx, _MISS, np.float32)
        win = np.full(npx, -1, np.int8)  # which group's hit a pixel shows
        for gi, g in enumerate(groups):  # the nearer hit wins
            if len(g.hit_pix) == 0:
                continue
            near = np.flatnonzero(g.hit_t < t_ray[g.hit_pix])
            p = g.hit_pix[near]
            t_ray[p] = g.hit_t[near]
            win[p] = gi
            part_f[p] = g.hit_pid[near]
        for gi, g in enumerate(groups):  # shade the winners only
            if len(g.hit_pix) == 0:
                continue
            rows = np.flatnonzero(win[g.hit_pix] == gi)
            if len(rows):
                rad_f[g.hit_pix[rows]] = g.colours(rows, origin, st.tile_rays, threads)
        rect = None
        window = _box_window(grid, W, H, box, extents) if box is not None else None
        rows_in = np.flatnonzero(window[1].any(axis=1)) if window is not None else ()
        if len(rows_in):
            (r0, r1, c0, c1), inside = window
            sl = np.s_[r0:r1, c0:c1]
            depth[sl] = np.where(inside, t_ray.reshape(H, W)[sl] * inv_grid[sl], depth[sl])
            rr, cc = rows_in, np.flatnonzero(inside.any(axis=0))
            # the box's pixels and one ring around: outside it nothing differs
            rect = (max(0, r0 + int(rr[0]) - 1), min(H, r0 + int(rr[-1]) + 2), max(0, c0 + int(cc[0]) - 1),
                    min(W, c0 + int(cc[-1]) + 2))
        t_primary = time.perf_counter()

        n_edge = 0
        S = st.supersample
        if S > 1 and rect is not None:
            a, b, c, d = rect
            sub = _edge_mask(part[a:b, c:d], depth[a:b, c:d], radiance[a:b, c:d], st)
            vs, us = np.nonzero(sub)
            vs, us = vs + a, us + c
            n_edge = len(vs)
            S2 = S * S
            pix = vs.astype(np.int64) * W + us
            centre = grid[vs + 1, us + 1]  # the pixel-centre rays

            rays = self._sample_rays(key_cam, npx, S, store)
            ray_rows = rays.rows(pix, us, vs, grid, R, st.seed, threads, st.tile_rays)

            def rays_of(k):
                """The sample rays of edge pixels k (S2 per pixel in a row)."""
                r = ray_rows[k]
                return rays.xy[r].reshape(-1, 2), rays.dirs[r].reshape(-1, 3)

            best_t = np.full((n_edge, S2), _MISS, np.float32)
            best_g = np.full((n_edge, S2), -1, np.int8)
            found = []
            for gi, g in enumerate(groups):
                # a sample lies within ~0.5 px of its pixel centre: pixels whose centre is
                # outside the group's box widened by 2 px more cannot reach it
                cand = _in_box(centre, g.wide_box)
                if len(cand) == 0:
                    continue
                t, rows = g.samples(pix[cand], lambda k, cand=cand: rays_of(cand[k]), origin, S2, npx,
                                    st.tile_rays, threads)
                bt, bg = best_t[cand], best_g[cand]
                near = t < bt
                bt[near] = t[near]
                bg[near] = gi
                best_t[cand], best_g[cand] = bt, bg
                found.append((gi, g, cand, rows))
            best_c = _filled((n_edge, S2), shade_bg)
            for gi, g, cand, rows in found:  # shade the winning samples only
                k, s = np.nonzero(best_g[cand] == gi)
                if len(k):
                    best_c.reshape(-1, 3)[cand[k] * S2 + s] = g.sample_colours(rows[k], s, origin, st.tile_rays,
                                                                                threads)
            _kernel.box_filter(best_c, radiance, vs, us)  # = best_c.mean(axis=1), the same floats
        t_aa = time.perf_counter()

        # misses were _MISS (finite) for the edge test, and read inf from here on; every hit
        # lies inside rect, so outside it the frame is background by slices
        labels = np.full((H, W), LABEL_BACKGROUND, np.int8)
        if rect is None:
            depth[:] = np.inf
        else:
            a, b, c, d = rect
            depth[:a], depth[b:], depth[a:b, :c], depth[a:b, d:] = np.inf, np.inf, np.inf, np.inf
            sub = part[a:b, c:d]
            hitmask = sub >= 0
            if groups:
                labels[a:b, c:d][hitmask] = np.array([p.part.label for p in posed], np.int8)[sub[hitmask]]
            depth[a:b, c:d][~hitmask] = np.inf
        return RenderResult(radiance, labels, depth, part, n_edge / float(W * H), {
            "setup_s": t_setup - t_start, "primary_s": t_primary - t_setup,
            "antialias_s": t_aa - t_primary, "total_s": t_aa - t_start}, tuple(k for k in reused if k))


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
        self.ambient = np.float32(st.ambient * lit)
        self.background = _Shader.background_of(lights, st, total_power)

    @staticmethod
    def background_of(lights: Sequence[Light], st: RenderSettings, total_power: float) -> np.ndarray:
        """The black box's radiance with these lights on (a miss reads this)."""
        lit = sum(lt.power for lt in lights)
        frac = lit / total_power if total_power > 0 else 0.0
        return np.asarray(st.background, np.float32) * np.float32(frac)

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
        t_out[idx] = r["t"]
        col[idx], pid[idx] = self.hits(origin, dirs[idx], r["t"], r["prim"], r["uv"])
        return col, pid, t_out

    def hits(self, origin: np.ndarray, d: np.ndarray, t: np.ndarray, prim: np.ndarray, uv: np.ndarray):
        """(colour (n,3), part index (n,)) of n hits: ray directions d, distances t, triangles
        prim and barycentrics uv (per hit alone: a hit's colour never depends on the others)."""
        g = self.geom
        if len(t) == 0:
            return np.zeros((0, 3), np.float32), np.zeros(0, np.int16)
        prim = np.ascontiguousarray(prim, dtype=np.int64)
        rest, irr, tpart = _kernel.shade_geometry(
            origin.astype(np.float32), np.ascontiguousarray(d, np.float32), np.ascontiguousarray(t, np.float32),
            prim, np.ascontiguousarray(uv, np.float32), g.tri_vn, g.face_normals, g.tri_part, g.two_sided,
            g.tri_rest, self.light_pts, self.light_w, self.ambient)
        albedo = np.empty((len(t), 3), np.float32)
        for pi in g.part_ids:
            sel = np.flatnonzero(tpart == pi) if len(g.part_ids) > 1 else np.arange(len(t))
            if len(sel) == 0:
                continue
            pi = int(pi)
            a = np.asarray(g.parts[pi].albedo(rest[sel], g.tri_local[prim[sel]]), dtype=np.float32)
            if a.shape != (len(sel), 3):
                raise RenderError(f"part {g.parts[pi].name!r}: albedo returned shape {a.shape}, "
                                  f"expected ({len(sel)}, 3)")
            albedo[sel] = a
        _kernel.apply_irradiance(albedo, irr)
        return albedo, tpart.astype(np.int16)


def _edge_mask(part: np.ndarray, depth: np.ndarray, radiance: np.ndarray, st: RenderSettings) -> np.ndarray:
    """Pixels that differ from a right/down neighbour in part, depth or brightness (both
    sides marked; compiled: `render_reference._edge_mask` is the numpy form). `depth`
    holds a large finite value where nothing was hit."""
    return _kernel.edge_mask(part, depth, radiance, np.float32(st.depth_jump_rel), np.float32(st.colour_jump))


_NOISE_STEP = 1 << 22  # noise is drawn in slices of this many values (part of the byte stream)


def render_exposure(renderer, camera: CameraModel, scenes) -> tuple[np.ndarray, RenderResult, int]:
    """An exposure's radiance averaged over its instants, each a scene (posed parts, lights,
    light_on); (radiance, the middle instant's result, the count). Used by the camera and
    by its render process (firmware_sim/exposure_worker.py), so both make the same floats."""
    n = len(scenes)
    acc = mid = None
    # one after the other: rendered side by side on two threads they cost ~30 % more CPU
    # and ~40 % more wall time in a scan on a loaded 2-core machine (2026-12-16)
    for k, (posed, lights, on) in enumerate(scenes):
        res = renderer.render(posed, camera, lights, on)
        if n == 1:
            return res.radiance, res, 1
        acc = res.radiance.copy() if acc is None else acc + res.radiance
        if k == n // 2:
            mid = res
    return acc / np.float32(n), mid, n


def draw_noise(rng: np.random.Generator, size: int) -> list[np.ndarray]:
    """The read-noise draws `sensor_image` makes for a frame of `size` values (unit normal,
    float32, in its slices): drawn ahead, e.g. on another thread while the frame renders."""
    return [rng.standard_normal(min(_NOISE_STEP, size - k), dtype=np.float32) for k in range(0, size, _NOISE_STEP)]


def sensor_image(radiance: np.ndarray, gain: float = 1.0, noise_sigma_dn: float = 0.0,
                 rng: np.random.Generator | None = None, noise: list[np.ndarray] | None = None) -> np.ndarray:
    """Linear radiance -> 8-bit RGB: scale by gain (exposure x analogue gain), add Gaussian
    read noise of `noise_sigma_dn` digital numbers from `rng` (seeded: same bytes), clip.
    `noise` = `draw_noise(rng, radiance.size)` made beforehand gives the same bytes."""
    scale = np.float32(255.0 * gain)
    if noise_sigma_dn > 0 and noise is None:
        if rng is None:
            raise RenderError("sensor noise needs a seeded numpy Generator (rng)")
    flat = radiance.reshape(-1)
    out = np.empty(flat.size, np.uint8)
    sigma = np.float32(noise_sigma_dn)
    none = np.zeros(0, np.float32)
    for j, k in enumerate(range(0, flat.size, _NOISE_STEP)):  # the noise comes in slices
        part = flat[k:k + _NOISE_STEP]
        z = none
        if noise_sigma_dn > 0:
            z = noise[j] if noise is not None else rng.standard_normal(part.size, dtype=np.float32)
        # compiled: the numpy form dn = part * scale; dn += z * sigma; rint; clip; to uint8
        _kernel.sensor_dn(part, scale, z, sigma, noise_sigma_dn > 0, out[k:k + _NOISE_STEP])
    return out.reshape(radiance.shape)
