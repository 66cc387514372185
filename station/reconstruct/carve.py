"""Coarse-to-fine silhouette carving (shape from silhouette) on an implicit octree.

Why this shape: a voxel is kept when every view sees foreground where it projects, so
thin structures (a stem of a few pixels) survive that stereo matching loses, and the
cost follows the object's surface, not the box: a cell whose footprint is entirely
foreground in every view is inside the hull and is never split, a cell whose footprint
holds no foreground in some view is dropped with all its children, and only the cells
that straddle a silhouette edge go down to the finest level.

Projections are plain callables `(N, 3) world mm -> (N, 2) pixels` (u column, v row,
OpenCV convention: pixel centres at integers), so the same code carves the station's
cameras (`station.camera_model.CameraModel`) and a foreign cabin's calibration.

The grid: finest voxels of edge `voxel_mm` have centres at odd multiples of
`voxel_mm / 2` on every axis (cell k spans [k v, (k+1) v]), as OpenAlea Phenomenal's
octree does, so both carve the same lattice. The test of a cell in one view counts
foreground pixels in the pixel rectangle that covers the bounding box of its eight
projected corners (`rule="footprint"`; Phenomenal's rule), or, at the finest level,
around its projected centre (`rule="centre"`); `tolerance_px` widens either rectangle
(the anti-aliased edge of a thin stem loses a fraction of a pixel to the colour
threshold). Counting uses a summed-area table of the mask cropped to its foreground's
bounding box, computed per view and level and let go, so memory stays near one mask per
view.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Literal, Sequence

import cv2
import numpy as np

Projection = Callable[[np.ndarray], np.ndarray]
_CHUNK = 1 << 20  # voxels per batch: bounds the projection temporaries (~200 MB at 8 corners)
_KEY_OFF = 1 << 20  # packs (i, j, k) with |i| < 2^20 into one int64
_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)


class CarveError(ValueError):
    """The carving cannot run as asked (says which input and why)."""


@dataclass
class Silhouette:
    """One view: a foreground mask and how world points reach its pixels.

    `outside` says what a voxel that projects wholly outside the image (or behind the
    camera) gets: "carve" (the default: the view saw the whole scene) or "keep" (the
    view's field does not cover that part of the box)."""

    mask: np.ndarray
    project: Projection
    name: str = ""
    outside: Literal["carve", "keep"] = "carve"
    in_front: Callable[[np.ndarray], np.ndarray] | None = None  # (N,3) -> bool, None: all in front
    # optional pinhole matrix (3x4, pixel ~ P @ [X, 1], third row > 0 in front): lets the
    # carving project cell corners linearly instead of through `project`
    P: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.P is not None:
            self.P = np.asarray(self.P, np.float64).reshape(3, 4)
        m = np.asarray(self.mask)
        if m.ndim != 2 or m.size == 0:
            raise CarveError(f"silhouette {self.name!r}: mask must be a non-empty 2-D array, got shape {m.shape}")
        if self.outside not in ("carve", "keep"):
            raise CarveError(f"silhouette {self.name!r}: outside must be 'carve' or 'keep', got {self.outside!r}")
        m = m.astype(bool, copy=False)
        self.height, self.width = m.shape
        rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
        if len(rows) == 0:
            self.roi = (0, 0, 0, 0)
            self._crop = np.zeros((0, 0), np.uint8)
        else:
            self.roi = (int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1)  # r0, r1, c0, c1
            r0, r1, c0, c1 = self.roi
            self._crop = np.ascontiguousarray(m[r0:r1, c0:c1]).view(np.uint8)
        self.foreground_px = int(self._crop.sum())
        self.mask = None  # only the crop is kept: one full-size mask per view would not fit at 3840 x 2748

    @property
    def reaches_top(self) -> bool:
        """Whether the foreground touches the image's top row (the scene leaves the frame there)."""
        return self.foreground_px > 0 and self.roi[0] == 0

    def full_mask(self) -> np.ndarray:
        m = np.zeros((self.height, self.width), bool)
        r0, r1, c0, c1 = self.roi
        m[r0:r1, c0:c1] = self._crop.view(bool)
        return m

    @classmethod
    def from_camera(cls, camera, mask: np.ndarray, name: str = "", outside: str = "carve") -> "Silhouette":
        """A `CameraModel` (world -> camera pose, intrinsics at the mask's size)."""
        intr = camera.intrinsics
        h, w = np.asarray(mask).shape[:2]
        if (intr.width, intr.height) != (w, h):
            raise CarveError(f"silhouette {name!r}: camera is {intr.width}x{intr.height}, mask is {w}x{h}")
        R = np.asarray(camera.pose.R, float)
        t = np.asarray(camera.pose.t, float)
        distorted = any(abs(d) > 0 for d in intr.dist)
        P = None if distorted else intr.K @ np.hstack([R, t[:, None]])

        def project(p: np.ndarray) -> np.ndarray:
            pc = p @ R.T + t
            if distorted:
                return intr.project_camera_points(pc)
            z = pc[:, 2]
            return np.stack([intr.fx * pc[:, 0] / z + intr.cx, intr.fy * pc[:, 1] / z + intr.cy], axis=1)

        def in_front(p: np.ndarray) -> np.ndarray:
            return p @ R[2] + t[2] > 1e-6

        return cls(mask, project, name, outside, in_front, P)

    @classmethod
    def from_matrix(cls, P: np.ndarray, mask: np.ndarray, name: str = "", outside: str = "carve") -> "Silhouette":
        """A pinhole 3x4 matrix (pixel centres at integers, third row positive in front)."""
        P = np.asarray(P, np.float64).reshape(3, 4)

        def project(p: np.ndarray) -> np.ndarray:
            h = p @ P[:, :3].T + P[:, 3]
            return h[:, :2] / h[:, 2:3]

        def in_front(p: np.ndarray) -> np.ndarray:
            return p @ P[2, :3] + P[2, 3] > 1e-6

        return cls(mask, project, name, outside, in_front, P)

    def integral(self) -> np.ndarray:
        """Summed-area table of the cropped mask, (h+1, w+1) int32 (cv2 convention)."""
        if self._crop.size == 0:
            return np.zeros((1, 1), np.int32)
        return cv2.integral(self._crop, sdepth=cv2.CV_32S)

    def count(self, sat: np.ndarray, u0: np.ndarray, u1: np.ndarray, v0: np.ndarray, v1: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Foreground pixels whose squares meet [u0,u1] x [v0,v1] (continuous pixel
        coordinates, centres at integers). Returns (count, area of the rectangle within
        the image, rectangle wholly outside the image)."""
        c0 = np.floor(u0 + 0.5).astype(np.int64)
        c1 = np.floor(u1 + 0.5).astype(np.int64)
        r0 = np.floor(v0 + 0.5).astype(np.int64)
        r1 = np.floor(v1 + 0.5).astype(np.int64)
        outside = (c1 < 0) | (r1 < 0) | (c0 >= self.width) | (r0 >= self.height)
        area = ((np.minimum(c1, self.width - 1) - np.maximum(c0, 0) + 1).clip(0)
                * (np.minimum(r1, self.height - 1) - np.maximum(r0, 0) + 1).clip(0))
        R0, R1, C0, C1 = self.roi
        h, w = R1 - R0, C1 - C0
        if h == 0:
            return np.zeros(len(u0), np.int64), area, outside
        a0 = np.clip(c0 - C0, 0, w)
        a1 = np.clip(c1 - C0 + 1, 0, w)
        b0 = np.clip(r0 - R0, 0, h)
        b1 = np.clip(r1 - R0 + 1, 0, h)
        cnt = (sat[b1, a1].astype(np.int64) - sat[b0, a1] - sat[b1, a0] + sat[b0, a0])
        cnt[(a1 <= a0) | (b1 <= b0)] = 0
        return cnt, area, outside


@dataclass(frozen=True)
class GridSpec:
    """The box to carve (world mm, min and max corners) and the finest voxel edge."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    voxel_mm: float

    def __post_init__(self) -> None:
        if not (self.voxel_mm > 0 and math.isfinite(self.voxel_mm)):
            raise CarveError(f"grid: voxel_mm must be a positive number, got {self.voxel_mm}")
        if any(not (h > l) for l, h in zip(self.lo, self.hi)):
            raise CarveError(f"grid: hi {self.hi} must exceed lo {self.lo} on every axis")
        n = max((h - l) / self.voxel_mm for l, h in zip(self.lo, self.hi))
        if n >= _KEY_OFF:
            raise CarveError(f"grid: {n:.0f} voxels along an axis exceeds {_KEY_OFF}")

    def finest_range(self) -> tuple[np.ndarray, np.ndarray]:
        """Finest cell indices [k0, k1) whose centres lie in [lo, hi]."""
        v = self.voxel_mm
        lo, hi = np.asarray(self.lo, float), np.asarray(self.hi, float)
        return np.ceil(lo / v - 0.5).astype(np.int64), np.floor(hi / v - 0.5).astype(np.int64) + 1


@dataclass
class CarveResult:
    """Finest kept cells (`cells`, int64 (N,3) indices), plus cells found wholly inside
    at coarser levels (`interior[level]`: indices at that level, edge voxel_mm * 2^level)."""

    grid: GridSpec
    cells: np.ndarray
    interior: dict[int, np.ndarray]
    info: dict = field(default_factory=dict)

    @property
    def voxel_mm(self) -> float:
        return self.grid.voxel_mm

    def centres(self, cells: np.ndarray | None = None) -> np.ndarray:
        c = self.cells if cells is None else cells
        return (c.astype(np.float64) + 0.5) * self.grid.voxel_mm

    def count(self) -> int:
        """Finest voxels in the carved volume (interior cells counted at full size)."""
        return int(len(self.cells) + sum(len(c) * 8 ** lv for lv, c in self.interior.items()))

    def all_cells(self) -> np.ndarray:
        """Every finest voxel of the volume (interior cells expanded): for comparisons
        with other carvers; can be large."""
        out = [self.cells]
        for lv, c in self.interior.items():
            s = 1 << lv
            off = np.stack(np.meshgrid(*([np.arange(s)] * 3), indexing="ij"), -1).reshape(-1, 3)
            out.append((c[:, None, :] * s + off[None]).reshape(-1, 3))
        return np.concatenate(out) if out else np.zeros((0, 3), np.int64)

    def occupied(self, cells: np.ndarray) -> np.ndarray:
        """Whether each finest cell lies in the carved volume."""
        occ = _member(_keys(cells), np.sort(_keys(self.cells)))
        for lv, c in self.interior.items():
            if len(c) == 0:
                continue
            occ |= _member(_keys(np.floor_divide(cells, 1 << lv)), np.sort(_keys(c)))
        return occ

    def surface(self) -> tuple[np.ndarray, np.ndarray]:
        """(surface cells, their 6-bit masks of exposed faces -x +x -y +y -z +z): the
        finest kept cells with at least one face-neighbour outside the volume."""
        exposed = np.zeros(len(self.cells), np.uint8)
        for bit, d in enumerate(((-1, 0, 0), (1, 0, 0), (0, -1, 0), (0, 1, 0), (0, 0, -1), (0, 0, 1))):
            for s in range(0, len(self.cells), _CHUNK):
                part = self.cells[s:s + _CHUNK]
                free = ~self.occupied(part + np.asarray(d, np.int64))
                exposed[s:s + _CHUNK] |= free.astype(np.uint8) << bit
        keep = exposed > 0
        return self.cells[keep], exposed[keep]


def _keys(cells: np.ndarray) -> np.ndarray:
    c = cells.astype(np.int64) + _KEY_OFF
    return (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]


def _member(keys: np.ndarray, sorted_keys: np.ndarray) -> np.ndarray:
    if len(sorted_keys) == 0:
        return np.zeros(len(keys), bool)
    i = np.searchsorted(sorted_keys, keys).clip(0, len(sorted_keys) - 1)
    return sorted_keys[i] == keys


def _children(cells: np.ndarray) -> np.ndarray:
    off = _CORNERS.astype(np.int64).clip(0)  # the 8 (0|1, 0|1, 0|1) offsets
    return (cells[:, None, :] * 2 + off[None]).reshape(-1, 3)


def _test_view(sil: Silhouette, sat: np.ndarray, centres: np.ndarray, half: float, rule: str,
               tol: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(hit, full, outside) of cells of half-edge `half` in one view (outside: the cell
    projects wholly outside the image)."""
    n = len(centres)
    if rule == "centre" and sil.P is not None:
        hc = centres @ sil.P[:, :3].T + sil.P[:, 3]
        front = hc[:, 2] > 1e-6
        with np.errstate(divide="ignore", invalid="ignore"):
            uc, vc = hc[:, 0] / hc[:, 2], hc[:, 1] / hc[:, 2]
        u0, u1, v0, v1 = uc - tol, uc + tol, vc - tol, vc + tol
    elif rule == "centre":
        uv = sil.project(centres)
        u0, u1 = uv[:, 0] - tol, uv[:, 0] + tol
        v0, v1 = uv[:, 1] - tol, uv[:, 1] + tol
        front = sil.in_front(centres) if sil.in_front is not None else np.ones(n, bool)
    elif sil.P is not None:
        P = sil.P
        A = P[:, :3]
        hc = centres @ A.T + P[:, 3]
        w = hc[:, 2]
        dw = half * np.abs(A[2]).sum()  # the most the cube's corners move w
        if dw > 1e-3 * float(np.min(np.abs(w))):
            # large cells: the exact box of the eight projected corners
            d = half * _CORNERS @ A.T  # (8, 3)
            wk = w[:, None] + d[None, :, 2]
            front = (wk > 1e-6).all(axis=1)
            u = (hc[:, 0:1] + d[None, :, 0]) / wk
            vv = (hc[:, 1:2] + d[None, :, 1]) / wk
            u0, u1 = u.min(axis=1) - tol, u.max(axis=1) + tol
            v0, v1 = vv.min(axis=1) - tol, vv.max(axis=1) + tol
        else:
            # small cells: |u_k - u| <= half * sum_i |A0i - u A2i| / (w - dw) bounds every
            # corner (exact to first order, never smaller than the exact box)
            den = w - dw
            front = den > 1e-6
            uc, vc = hc[:, 0] / w, hc[:, 1] / w
            du = half * (np.abs(A[0, 0] - uc * A[2, 0]) + np.abs(A[0, 1] - uc * A[2, 1])
                         + np.abs(A[0, 2] - uc * A[2, 2])) / den + tol
            dv = half * (np.abs(A[1, 0] - vc * A[2, 0]) + np.abs(A[1, 1] - vc * A[2, 1])
                         + np.abs(A[1, 2] - vc * A[2, 2])) / den + tol
            u0, u1, v0, v1 = uc - du, uc + du, vc - dv, vc + dv
    else:
        corners = (centres[:, None, :] + half * _CORNERS[None]).reshape(-1, 3)
        uv = sil.project(corners)
        u, vv = uv[:, 0].reshape(n, 8), uv[:, 1].reshape(n, 8)
        u0, u1 = u.min(axis=1) - tol, u.max(axis=1) + tol
        v0, v1 = vv.min(axis=1) - tol, vv.max(axis=1) + tol
        if sil.in_front is not None:
            front = sil.in_front(corners).reshape(n, 8).all(axis=1)
        else:
            front = np.ones(n, bool)
    # a cell reaching behind the camera (or a projection that failed) cannot be judged
    # by this view: it is kept but never counted as wholly inside
    unsure = ~front | ~np.isfinite(u0) | ~np.isfinite(u1) | ~np.isfinite(v0) | ~np.isfinite(v1)
    if unsure.any():
        u0, u1, v0, v1 = (np.where(unsure, -1e9, a) for a in (u0, u1, v0, v1))
    cnt, area, outside = sil.count(sat, u0, u1, v0, v1)
    gone = outside & ~unsure
    hit = cnt > 0
    full = (cnt == area) & (area > 0)
    if sil.outside == "keep":
        hit = hit | gone
        full = full | gone
    else:
        hit &= ~gone
        full &= ~gone
    # a rectangle that sticks out of the image is never "wholly foreground"
    whole = ((np.floor(u0 + 0.5) >= 0) & (np.floor(v0 + 0.5) >= 0)
             & (np.floor(u1 + 0.5) < sil.width) & (np.floor(v1 + 0.5) < sil.height))
    full &= whole | gone
    hit |= unsure
    full &= ~unsure
    return hit, full, gone


def carve(silhouettes: Sequence[Silhouette], grid: GridSpec, *, rule: Literal["footprint", "centre"] = "footprint",
          tolerance_px: float = 0.0, allowed_misses: int = 0, coarse_cells: int = 8,
          min_covering: int = 0, progress: Callable[[str, float], None] | None = None) -> CarveResult:
    """Carve `grid` with every silhouette; `rule` is the finest level's test (coarser
    levels always use the footprint, which bounds every finer test, so nothing that the
    finest test keeps is lost on the way down). A cell survives up to `allowed_misses`
    views that see no foreground there (a hole in one mask then does not cut the plant;
    Phenomenal's `error_tolerance`).

    `min_covering`: a cell that projects wholly outside the image of a silhouette with
    `outside="keep"` is not judged by that view, and is carved when fewer than this many
    views have it in their image at all. A camera that sees only part of the box (the
    front camera misses the platter's near edge) then neither carves what lies beyond
    its frame nor leaves the parts no camera sees standing."""
    if not silhouettes:
        raise CarveError("carve: no silhouettes")
    if rule not in ("footprint", "centre"):
        raise CarveError(f"carve: rule must be 'footprint' or 'centre', got {rule!r}")
    if allowed_misses < 0 or allowed_misses >= len(silhouettes):
        raise CarveError(f"carve: allowed_misses must be in 0..{len(silhouettes) - 1}, got {allowed_misses}")
    if not (tolerance_px >= 0):
        raise CarveError(f"carve: tolerance_px must be >= 0, got {tolerance_px}")
    t_start = time.perf_counter()
    v = grid.voxel_mm
    k0, k1 = grid.finest_range()
    span = int((k1 - k0).max())
    levels = max(0, math.ceil(math.log2(max(span / max(coarse_cells, 1), 1.0))))
    s = 1 << levels
    r0, r1 = np.floor_divide(k0, s), np.floor_divide(k1 - 1, s)
    axes = [np.arange(a, b + 1) for a, b in zip(r0, r1)]
    cells = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).astype(np.int64)
    interior: dict[int, np.ndarray] = {}
    per_level = []
    n_views = len(silhouettes)
    # inside[c, view]: the cell's footprint is wholly foreground in that view (bit-packed);
    # its children inherit it and are not tested in that view again
    inside = np.zeros((len(cells), (n_views + 7) // 8), np.uint8)
    # decided[c, view]: inside, or a miss already counted in `misses` (children inherit both)
    decided = np.zeros_like(inside)
    misses = np.zeros(len(cells), np.int16)
    outs = np.zeros(len(cells), np.int16)  # keep-views in whose image the cell does not lie
    max_outs = n_views - int(min_covering) if min_covering else n_views
    # order views so the emptiest silhouettes come first: they drop the most cells early
    order = sorted(range(n_views), key=lambda i: silhouettes[i].foreground_px)
    tests = 0
    for lv in range(levels, -1, -1):
        t0 = time.perf_counter()
        size = v * (1 << lv)
        if lv == 0:
            # the finest level holds only cells whose centres lie in the box
            keep = np.all((cells >= k0) & (cells < k1), axis=1)
            cells, inside, decided, misses = cells[keep], inside[keep], decided[keep], misses[keep]
            outs = outs[keep]
        n_in = len(cells)
        alive = misses <= allowed_misses
        final_rule = rule if lv == 0 else "footprint"
        for vi in order:
            sil = silhouettes[vi]
            byte, bit = vi >> 3, np.uint8(1 << (vi & 7))
            idx = np.flatnonzero(alive & ((decided[:, byte] & bit) == 0))
            if len(idx) == 0:
                continue
            tests += len(idx)
            sat = sil.integral()
            for a in range(0, len(idx), _CHUNK):
                sub = idx[a:a + _CHUNK]
                centres = (cells[sub].astype(np.float64) + 0.5) * size
                hit, f, gone = _test_view(sil, sat, centres, size / 2, final_rule, tolerance_px)
                miss = sub[~hit]
                misses[miss] += 1
                alive[miss] = misses[miss] <= allowed_misses
                if sil.outside == "keep" and min_covering:
                    out = sub[gone]  # wholly outside: so are the children, decided below
                    outs[out] += 1
                    alive[out] &= outs[out] <= max_outs
                inside[sub[f], byte] |= bit
                decided[sub[f | ~hit], byte] |= bit
            del sat
        kept = int(alive.sum())
        full = np.unpackbits(decided, axis=1, count=n_views, bitorder="little").all(axis=1)
        if lv > 0:
            inner = alive & full
            interior[lv] = cells[inner]
            split = alive & ~full
            cells = _children(cells[split])
            inside = np.repeat(inside[split], 8, axis=0)
            decided = np.repeat(decided[split], 8, axis=0)
            misses = np.repeat(misses[split], 8)
            outs = np.repeat(outs[split], 8)
        else:
            cells = cells[alive]
        per_level.append({"level": lv, "edge_mm": size, "tested": n_in, "kept": kept,
                          "interior": int(len(interior.get(lv, ()))), "s": round(time.perf_counter() - t0, 3)})
        if progress is not None:
            progress(f"carve level {lv} ({size:g} mm): {kept}/{n_in} kept", (levels - lv + 1) / (levels + 1))
    interior = {lv: c for lv, c in interior.items() if len(c)}
    res = CarveResult(grid, cells, interior)
    res.info = {"levels": per_level, "views": len(silhouettes), "rule": rule, "tolerance_px": tolerance_px,
                "allowed_misses": allowed_misses,
                "voxel_mm": v, "finest_cells": int(len(cells)), "voxels": res.count(), "view_tests": int(tests),
                "s": round(time.perf_counter() - t_start, 3)}
    return res
