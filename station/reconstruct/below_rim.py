"""The stem between the soil and the pot's rim, from the views that look into the pot.

Why: the pot's wall hides the soil and the stem's foot from every silhouette, so the
visual hull closes the pot with a solid lid and the cleaning removes it (clean.lid_points):
the 5-15 mm of stem between the soil and the rim are then missing from the cloud. A camera
high enough looks over the rim into the pot (the station's oblique camera, about 37 deg
down) and sees the stem's foot standing on the soil. There the soil plays the black box's
part: against it the stem has its own silhouette, told apart by colour (bark is lighter
and yellower than potting soil), and the visual hull of those silhouettes, from every view
whose ray reaches the soil through the rim's opening, is the stem below the rim.

Two measurements, both from the images only:
1. the soil's surface: a plane sweep. Points on a ring around the stem, on a horizontal
   plane at a trial depth, are sampled in every view that sees them through the opening;
   at the soil's true depth each point shows the same grain in every view (the soil faces
   up, and turning the plant under the fixed lights does not change its shading), at a
   wrong depth it shows different grains. The depth of least colour spread wins.
2. the stem's hull below the rim: cells of a column around the stem's axis (as the
   silhouettes give it just above the lid) between that soil level and the lid's top are
   kept when (nearly) every view that sees them against the soil shows a bark pixel there.
   Bark and soil colours are learnt on this scan: the soil from the sweep's points at the
   found depth, the bark from the cloud's points on the stem just above the lid; a pixel
   is bark when it lies on the bark side of the two classes along Fisher's direction.
The kept cells' boundary (not the faces on the region's top or on the soil) is the stem's
surface there. What the views cannot see is not made: a stem hidden by needles or the
wall in too many views is not found, and nothing is placed below the found soil level.

What stands in front: a grass's leaves spread from just above the rim, and every view into
the pot looks past them at the cells below; their pixels (the culm's own green) counted as
bark there, and a millet seedling's 2.4 mm culm came out as a 17 mm cone. So a view counts
for a cell only where the ray to it is clear of the cloud above the lid (drawn into each
view as a depth buffer), the soil's colour is learnt where no leaf stands in front of it,
and the stem may not widen upwards by more than `widen_mm` over its foot on the soil (the
cells just under the fan lie within the fan's own depth, so occlusion alone keeps them).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

_FACES = np.array([(-1, 0, 0), (1, 0, 0), (0, -1, 0), (0, 1, 0), (0, 0, -1), (0, 0, 1)], np.int64)


@dataclass(frozen=True)
class BelowRimParams:
    voxel_mm: float = 0.25  # the stem's cells (a pixel is about 0.35 mm on the stem at 1280 x 916)
    depth_mm: float = 30.0  # how far below the rim the soil is looked for
    sweep_step_mm: float = 0.25
    wall_mm: float = 3.0  # the opening: the rim's radius less this
    margin_mm: float = 3.0  # the column's radius beyond the stem's (the silhouettes' above the lid)
    min_views: int = 8  # views that must see a cell against the soil
    max_miss_share: float = 0.1  # share of those that may show something else than bark on a kept cell
    band_mm: float = 10.0  # the stem above the lid whose colours are the bark's
    min_separation: float = 3.0  # bark and soil this many sds apart along Fisher's direction, or no stem
    occlusion_mm: float = 1.5  # a cell this much behind the cloud above the lid is hidden in that view
    min_rise_mm: float = 3.0  # a stem part not joined to the column's top must rise this far above the soil
    foot_mm: float = 3.0  # the stem's foot: its lowest this many mm, standing on the soil
    widen_mm: float = 1.0  # how much wider than its foot the stem may be up to the lid


_MIN_CLASS_SAMPLES = 20  # colours a class (bark, soil) needs before its covariance means anything


class _View:
    """One view's pinhole and the crop of its image (rows from r0, columns from c0)."""

    def __init__(self, P: np.ndarray, centre: np.ndarray, image: np.ndarray, r0: int = 0, c0: int = 0):
        self.P, self.C, self.image, self.r0, self.c0 = P, centre, image, r0, c0
        self.depth: np.ndarray | None = None  # the occluders' nearest depth per crop pixel (inf: none)

    def project(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(crop row, crop column, camera depth, in-crop mask) of the world points X."""
        h = X @ self.P[:, :3].T + self.P[:, 3]
        H, W = self.image.shape[:2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.floor(h[:, 0] / h[:, 2] + 0.5) - self.c0
            v = np.floor(h[:, 1] / h[:, 2] + 0.5) - self.r0
        ok = (h[:, 2] > 1e-6) & (u >= 0) & (v >= 0) & (u < W) & (v < H)
        vi = np.where(ok, v, 0).astype(np.intp)
        ui = np.where(ok, u, 0).astype(np.intp)
        return vi, ui, h[:, 2], ok

    def sample(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(colours (N,3) float, in-crop mask) at the pixels under the world points X."""
        vi, ui, _, ok = self.project(X)
        out = np.zeros((len(X), 3), np.float32)
        out[ok] = self.image[vi[ok], ui[ok]]
        return out, ok

    def draw_occluders(self, Xw: np.ndarray, spacing_mm: float) -> None:
        """The depth buffer of the occluding points (world): each point covers a square of
        its spacing's size in pixels, so that a surface sampled at that spacing has no holes."""
        vi, ui, z, ok = self.project(Xw)
        H, W = self.image.shape[:2]
        depth = np.full((H, W), np.inf, np.float32)
        np.minimum.at(depth, (vi[ok], ui[ok]), z[ok].astype(np.float32))
        if ok.any():
            f = float(np.sqrt(abs(np.linalg.det(self.P[:, :3]))))  # det(K R) = fx fy
            r = int(np.ceil(0.5 * spacing_mm * f / float(np.median(z[ok]))))
            if r > 0:
                import cv2

                depth = cv2.erode(depth, np.ones((2 * r + 1, 2 * r + 1), np.uint8), borderValue=np.inf)
        self.depth = depth

    def look(self, X: np.ndarray, margin_mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(colours (N,3) float, seen: in the crop with the ray clear of the occluders,
        hidden: in the crop but more than `margin_mm` behind them) for the world points X,
        from one projection."""
        vi, ui, z, ok = self.project(X)
        seen = ok if self.depth is None else ok & (self.depth[vi, ui] >= z - margin_mm)
        out = np.zeros((len(X), 3), np.float32)
        out[seen] = self.image[vi[seen], ui[seen]]
        return out, seen, ok & ~seen


def _through_opening(C: np.ndarray, X: np.ndarray, y_levels, radius: float, centre_xz) -> np.ndarray:
    """Per pot-frame point X: does the line from the camera centre C through X cross every
    plane y = level inside `radius` of the axis (the ray reaches the soil past the rim)?"""
    ok = np.ones(len(X), bool)
    d = X - C
    for y in y_levels:
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (y - C[1]) / d[:, 1]
        q = C[None, [0, 2]] + s[:, None] * d[:, [0, 2]] - np.asarray(centre_xz)[None]
        ok &= np.isfinite(s) & (s > 0) & (np.einsum("ij,ij->i", q, q) < radius * radius)
    return ok


def _features(rgb: np.ndarray) -> np.ndarray:
    """Chromaticity (r, g) and log brightness: shading moves the last, colour the first two."""
    c = np.asarray(rgb, np.float64) + 1.0
    s = c.sum(axis=1, keepdims=True)
    return np.hstack([c[:, :2] / s, np.log(s)])


def _sweep_cost(views: list[_View], xz: np.ndarray, y: float, opening: float, centre_xz, min_views: int) -> float:
    """Mean over the ring's points at height y of their colour spread across the views
    that see them (per point the median absolute deviation, summed over RGB, 0-255: robust
    to the few views where the stem or a needle stands in front of the point)."""
    n = len(xz)
    X = np.column_stack([xz[:, 0], np.full(n, y), xz[:, 1]])
    cols = np.full((n, len(views), 3), np.nan, np.float32)
    for j, v in enumerate(views):
        vis = _through_opening(v.C_pot, X, (0.0, y), opening, centre_xz)
        col, ok = v.sample(v.to_world(X[vis]))
        cols[np.flatnonzero(vis)[ok], j] = col[ok]
    use = np.isfinite(cols[:, :, 0]).sum(axis=1) >= min_views
    if use.sum() < 50:
        return float("inf")
    c = cols[use]
    mad = np.nanmedian(np.abs(c - np.nanmedian(c, axis=1, keepdims=True)), axis=1).sum(axis=1)
    # the mean of the lower 90 %: pixel values are integers, so their medians tie (a plain
    # median of the MADs gave the same cost 0.25 mm apart)
    return float(np.mean(np.sort(mad)[: max(1, int(0.9 * len(mad)))]))


def soil_level(views: list[_View], centre_xz, r_in: float, r_out: float, opening: float,
               p: BelowRimParams) -> tuple[float | None, dict]:
    """The soil's height (pot frame, mm; None when no depth shows consistent grain): a
    sweep at 1 mm over `depth_mm`, then at `sweep_step_mm` around its best depth."""
    rng = np.random.default_rng(0)
    n = 1200
    rho = np.sqrt(rng.uniform(r_in**2, r_out**2, n))
    th = rng.uniform(0, 2 * np.pi, n)
    xz = np.stack([centre_xz[0] + rho * np.cos(th), centre_xz[1] + rho * np.sin(th)], 1)
    sub = views[:: max(1, len(views) // 36)]
    coarse = -np.arange(1.0, p.depth_mm + 1e-9, 1.0)
    cost = np.array([_sweep_cost(sub, xz, y, opening, centre_xz, p.min_views) for y in coarse])
    info: dict = {"points": n, "views": len(sub)}
    if not np.isfinite(cost).any():
        return None, {**info, "reason": "no view sees the soil through the opening"}
    finite = cost[np.isfinite(cost)]
    k = int(np.argmin(cost))
    fine = coarse[k] + np.arange(-1.0, 1.0 + 1e-9, p.sweep_step_mm)
    fine = fine[(fine < 0) & (fine >= -p.depth_mm)]
    fcost = np.array([_sweep_cost(sub, xz, y, opening, centre_xz, p.min_views) for y in fine])
    j = int(np.argmin(fcost))
    info.update(soil_y_mm=float(fine[j]), spread=float(fcost[j]), spread_median=float(np.median(finite)))
    # a real minimum: clearly below the typical spread of wrong depths
    if fcost[j] > 0.7 * np.median(finite):
        return None, {**info, "reason": "no depth shows the same grain in every view"}
    return float(fine[j]), info


class _Lda:
    """Bark against soil along Fisher's direction (pooled covariance), split halfway between
    the two classes' projected medians; `separation` is that gap in pooled projected sds."""

    def __init__(self, bark: np.ndarray, soil: np.ndarray):
        cov = 0.5 * (np.cov(bark.T) + np.cov(soil.T)) + np.diag([1e-6, 1e-6, 1e-4])
        self.w = np.linalg.solve(cov, bark.mean(axis=0) - soil.mean(axis=0))
        pb, ps = bark @ self.w, soil @ self.w
        self.cut = 0.5 * (float(np.median(pb)) + float(np.median(ps)))
        self.separation = float((np.median(pb) - np.median(ps)) / np.sqrt(0.5 * (pb.var() + ps.var()) + 1e-12))
        self.soil_as_bark = float((ps > self.cut).mean())
        self.bark_as_soil = float((pb <= self.cut).mean())

    def is_bark(self, f: np.ndarray) -> np.ndarray:
        return f @ self.w > self.cut


def _connected_to_top(cells: np.ndarray, keep: np.ndarray, x0: int, gy: np.ndarray, z0: int,
                      rise_layers: int = 0) -> np.ndarray:
    """The kept cells joined (6-connected) to the column's top layer, where the stem goes on
    above the lid, or standing on the soil and rising `rise_layers` above it (a stem foot
    whose upper part the cloud above hides in too many views): a patch of soil whose grain
    happens to look like bark, photo-consistent as any soil is, lies flat and is dropped."""
    from scipy import ndimage

    idx = cells - np.array([int(x0), int(gy[0]), int(z0)], np.int64)
    grid = np.zeros(idx.max(axis=0) + 1, bool)
    grid[tuple(idx[keep].T)] = True
    lab, n = ndimage.label(grid)
    top = np.unique(lab[:, -1, :])
    good = set(int(t) for t in top[top > 0])
    if rise_layers > 0 and n:
        for k, sl in enumerate(ndimage.find_objects(lab), start=1):
            if sl is not None and sl[1].start <= 1 and sl[1].stop - 1 >= rise_layers:
                good.add(k)
    return np.isin(lab[tuple(idx.T)], sorted(good)) & keep


def _no_wider_than_the_foot(X: np.ndarray, keep: np.ndarray, soil_y: float, p: BelowRimParams):
    """Between the soil and the rim a stem does not widen upwards: cells farther from their
    layer's centre than the foot's radius (its lowest `foot_mm` on the soil) + `widen_mm`
    are not stem. They are the underside of leaves spreading from just above the lid (a
    grass's fan), seen from every view in front of its own cells. (keep, figures)."""
    foot = keep & (X[:, 1] <= soil_y + p.foot_mm + p.voxel_mm)
    if foot.sum() < 8:
        return keep, {"cells": int(foot.sum()), "reason": "no stem standing on the soil"}
    c = np.median(X[foot][:, [0, 2]], axis=0)
    r_foot = float(np.percentile(np.hypot(*(X[foot][:, [0, 2]] - c).T), 90)) + 0.5 * p.voxel_mm
    out = keep.copy()
    ki = np.flatnonzero(keep)
    layers = np.round(X[ki, 1] / p.voxel_mm).astype(np.int64)
    for layer in np.unique(layers):
        m = ki[layers == layer]
        cl = np.median(X[m][:, [0, 2]], axis=0)
        out[m] = np.hypot(*(X[m][:, [0, 2]] - cl).T) <= r_foot + p.widen_mm
    return out, {"cells": int(foot.sum()), "radius_mm": round(r_foot, 3), "cells_dropped": int((keep & ~out).sum())}


def stem_below_rim(views, T: np.ndarray, rim_radius: float, axis_xz, column_radius: float, top_y: float,
                   bark_colours: np.ndarray, p: BelowRimParams = BelowRimParams(),
                   occluders: np.ndarray | None = None):
    """Stem surface points between the soil and `top_y` (pot frame): (points (M,3) pot frame,
    colours uint8, normals, figures). `views`: (pinhole model world -> camera, undistorted
    RGB image or a callable that reads it) pairs; `T`: pot frame = T @ world; `bark_colours`: the cloud's colours on the
    stem just above the lid; `occluders`: the cloud (pot frame), of which the points above
    `top_y` hide what lies behind them. Only the crop of each image around the pot's
    opening is kept."""
    t0 = time.perf_counter()
    empty = (np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros((0, 3), np.float32))
    info: dict = {"axis_xz_mm": [float(a) for a in axis_xz], "column_radius_mm": float(column_radius)}
    T = np.asarray(T, np.float64)
    Ti = np.linalg.inv(T)
    opening = float(rim_radius) - p.wall_mm
    vs: list[_View] = []
    # the opening at the lid's top and at the deepest soil looked for: every pixel the step reads
    a = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    ring = np.stack([axis_xz[0] + opening * np.cos(a), np.zeros_like(a), axis_xz[1] + opening * np.sin(a)], 1)
    hull = np.concatenate([ring + [0.0, max(float(top_y), 0.0), 0.0], ring + [0.0, -p.depth_mm, 0.0]])
    hull_w = hull @ Ti[:3, :3].T + Ti[:3, 3]
    probe = np.array([[axis_xz[0], -5.0, axis_xz[1]]])
    occ_w, spacing = None, 0.0
    if occluders is not None and len(occluders):
        occ = np.asarray(occluders, np.float64)
        occ = occ[occ[:, 1] > float(top_y)]
        if len(occ) >= 2:
            from scipy.spatial import cKDTree

            d, _ = cKDTree(occ).query(occ, k=2)
            spacing = float(np.median(d[:, 1]))
            occ_w = occ @ Ti[:3, :3].T + Ti[:3, 3]
    info["occluders"] = {"points": 0 if occ_w is None else int(len(occ_w)), "spacing_mm": round(spacing, 3)}
    for model, image in views:
        C_pot = (T @ np.append(model.pose.center, 1.0))[:3]
        # only views that look into the pot at all: the ray to the axis 5 mm below the rim
        # passes over the rim (each cell's own test below decides the rest); the image is
        # read (`image` may be a callable) and kept only for those, cropped to the opening
        if not _through_opening(C_pot, probe, (0.0, -5.0), opening, axis_xz)[0]:
            continue
        image = image() if callable(image) else image
        if image is None:
            continue
        i = model.intrinsics
        P = i.K @ np.hstack([model.pose.R, model.pose.t[:, None]])
        h = hull_w @ P[:, :3].T + P[:, 3]
        uv = h[:, :2] / np.maximum(h[:, 2:], 1e-9)
        c0, r0 = (max(0, int(np.floor(x)) - 2) for x in uv.min(axis=0))
        c1, r1 = (int(np.ceil(x)) + 3 for x in uv.max(axis=0))
        crop = np.ascontiguousarray(np.asarray(image)[r0:max(r0, r1), c0:max(c0, c1)])
        v = _View(P, model.pose.center, crop, r0, c0)
        v.C_pot = C_pot
        v.to_world = lambda X, Ti=Ti: X @ Ti[:3, :3].T + Ti[:3, 3]
        if occ_w is not None:
            v.draw_occluders(occ_w, spacing)
        vs.append(v)
    info["views_into_pot"] = len(vs)
    if len(vs) < p.min_views:
        return (*empty, {**info, "points": 0, "reason": f"only {len(vs)} views look into the pot"})
    if len(bark_colours) < _MIN_CLASS_SAMPLES:
        return (*empty, {**info, "points": 0, "reason": "too few stem points above the lid for the bark's colour"})
    r_in = column_radius + p.margin_mm + 2.0
    soil_y, sinfo = soil_level(vs, axis_xz, r_in, max(r_in + 5.0, 0.6 * opening), opening, p)
    info["soil"] = sinfo
    if soil_y is None:
        return (*empty, {**info, "points": 0, "reason": sinfo.get("reason")})
    info["soil_y_mm"] = soil_y
    # colour classes: soil at the found depth, bark from the stem above the lid
    rng = np.random.default_rng(1)
    n = 1500
    rho = np.sqrt(rng.uniform(r_in**2, max(r_in + 5.0, 0.6 * opening) ** 2, n))
    th = rng.uniform(0, 2 * np.pi, n)
    Xs = np.column_stack([axis_xz[0] + rho * np.cos(th), np.full(n, soil_y), axis_xz[1] + rho * np.sin(th)])
    soil_px = []
    for v in vs[:: max(1, len(vs) // 24)]:
        vis = _through_opening(v.C_pot, Xs, (0.0, soil_y), opening, axis_xz)
        col, seen, _ = v.look(v.to_world(Xs[vis]), p.occlusion_mm)  # not a leaf in front of the soil
        soil_px.append(col[seen])
    soil_px = np.concatenate(soil_px)
    info["soil_colour_samples"] = int(len(soil_px))
    if len(soil_px) < _MIN_CLASS_SAMPLES:
        return (*empty, {**info, "points": 0,
                         "reason": "the soil is hidden behind the cloud above the lid in the views into the pot"})
    lda = _Lda(_features(bark_colours), _features(soil_px))
    info["colour"] = {"separation_sd": round(lda.separation, 2), "soil_as_bark": round(lda.soil_as_bark, 4),
                      "bark_as_soil": round(lda.bark_as_soil, 4)}
    if lda.separation < p.min_separation:
        return (*empty, {**info, "points": 0, "reason": "bark and soil colours too alike to tell apart"})
    # the column's cells
    vox = p.voxel_mm
    R = column_radius + p.margin_mm
    gx = np.arange(np.floor((axis_xz[0] - R) / vox), np.ceil((axis_xz[0] + R) / vox) + 1)
    gz = np.arange(np.floor((axis_xz[1] - R) / vox), np.ceil((axis_xz[1] + R) / vox) + 1)
    gy = np.arange(np.ceil(soil_y / vox), np.floor(top_y / vox) + 1)
    if len(gy) < 2:
        return (*empty, {**info, "points": 0, "reason": "the soil is at the lid's top"})
    I, J, K = np.meshgrid(gx, gy, gz, indexing="ij")
    cells = np.stack([I.ravel(), J.ravel(), K.ravel()], 1).astype(np.int64)
    X = cells * vox  # cell centres on the lattice points (pot frame)
    inside = np.hypot(X[:, 0] - axis_xz[0], X[:, 2] - axis_xz[1]) <= R
    cells, X = cells[inside], X[inside]
    seen = np.zeros(len(X), np.int32)
    miss = np.zeros(len(X), np.int32)
    hidden = np.zeros(len(X), np.int32)
    csum = np.zeros((len(X), 3), np.float64)
    Xw = X @ Ti[:3, :3].T + Ti[:3, 3]
    for v in vs:
        vis = _through_opening(v.C_pot, X, (0.0, soil_y), opening, axis_xz)
        idx = np.flatnonzero(vis)
        col, ok, behind = v.look(Xw[idx], p.occlusion_mm)
        hidden[idx[behind]] += 1
        idx, col = idx[ok], col[ok]
        f = _features(col)
        is_bark = lda.is_bark(f)
        seen[idx] += 1
        miss[idx[~is_bark]] += 1
        csum[idx[is_bark]] += col[is_bark]
    keep = (seen >= p.min_views) & (miss <= p.max_miss_share * seen)
    info["cells"] = int(len(cells))
    info["cells_bark"] = int(keep.sum())
    info["cell_views_occluded"] = round(float(hidden.sum()) / max(1, int(hidden.sum() + seen.sum())), 4)
    keep &= _connected_to_top(cells, keep, gx[0], gy, gz[0], int(round(p.min_rise_mm / vox)))
    keep, info["foot"] = _no_wider_than_the_foot(X, keep, soil_y, p)
    info["cells_stem"] = int(keep.sum())
    if not keep.any():
        return (*empty, {**info, "points": 0, "reason": "no cell shows bark in the views that see it"})
    kc = cells[keep]
    kx = X[keep]
    from station.reconstruct.carve import _keys, _member

    keys = np.sort(_keys(kc))
    y_lo, y_hi = gy[0], gy[-1]
    exposed = np.zeros(len(kc), np.uint8)
    for bit, d in enumerate(_FACES):
        nb = kc + d
        open_face = ~_member(_keys(nb), keys) & (nb[:, 1] >= y_lo) & (nb[:, 1] <= y_hi)
        exposed |= open_face.astype(np.uint8) << bit
    edge = exposed > 0
    bits = ((exposed[edge][:, None] >> np.arange(6, dtype=np.uint8)[None, :]) & 1).astype(np.float64)
    normals = bits @ _FACES.astype(np.float64)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    hits = (seen - miss)[keep][edge]
    colours = np.clip(np.round(csum[keep][edge] / np.maximum(hits, 1)[:, None]), 0, 255).astype(np.uint8)
    pts = kx[edge]
    info["points"] = int(len(pts))
    info["s"] = round(time.perf_counter() - t0, 3)
    return pts, colours, normals.astype(np.float32), info
