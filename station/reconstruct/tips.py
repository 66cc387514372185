"""Needle and leaf tips that point up, thinner than the carving's test, from a relaxed carving.

Why: the carving keeps a 1 mm cell only when its centre is foreground (within 0.7 px) in
all views but one. The last few millimetres of a needle narrow below that, so the hull
stops short of the plant's top: on tuning seedling 102 the cloud's top was 174.8 mm
against the needles' 179.8 mm, and plant height is measured to that top. The masks still
show those tips: a true tip point is foreground within a pixel in all but a few of the
144 views (the ones that see the flat needle edge-on or against its own shadow).

So the box over the cloud's top band is carved once more at half the cell, with a pixel
of tolerance and `miss_share` of the views allowed to disagree. That relaxed hull is too
fat to use as it is (around the crown it keeps cells up to a needle's width from the
needles), so only what grows *upwards* out of the original hull is kept: a relaxed cell
outside the hull joins when one of the nine cells below it (straight or diagonally below)
is in the hull or has joined, one layer at a time, and only in a patch of its layer no
wider than `max_width_mm` (a needle is thin; a skin over a flat top or the fattened
crown is not). A needle leaning up to 45 degrees is followed; nothing spreads sideways.
Points within `dedup_mm` of the cloud are left out. Up is the station frame's +y (the turntable axis), also for SfM poses, which are moved
into that frame before the dense step.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from station.reconstruct.carve import GridSpec, Silhouette, _keys, _member, carve


@dataclass(frozen=True)
class TipParams:
    band_mm: float = 12.0  # the cloud's top band: where tips are looked for
    reach_mm: float = 25.0  # how far above the cloud's top the box reaches
    margin_mm: float = 12.0  # horizontal margin of the box around the band's points
    voxel_mm: float = 0.5
    tolerance_px: float = 1.0
    miss_share: float = 0.1  # share of the views that may see background at a tip cell
    dedup_mm: float = 1.0  # a skin half a cell above a flat top is not a tip
    max_width_mm: float = 3.0  # a layer's patch wider than this is no tip


def upward_tips(silhouettes: list[Silhouette], T: np.ndarray, cloud_pot: np.ndarray, hull_cells: np.ndarray,
                hull_voxel_mm: float, p: TipParams = TipParams()) -> tuple[np.ndarray, np.ndarray, dict]:
    """Tip points above the cloud's top band: (world points (M,3), index of each one's
    nearest cloud point (for its colour), figures). `T`: world -> pot frame (4x4);
    `cloud_pot`: the cloud in the pot frame; `hull_cells`: the carving's finest kept cells
    (int indices of edge `hull_voxel_mm`, world frame)."""
    from scipy.spatial import cKDTree

    t0 = time.perf_counter()
    info: dict = {"points": 0}
    P = np.asarray(cloud_pot, np.float64)
    if len(P) == 0 or not silhouettes:
        return np.zeros((0, 3)), np.zeros(0, np.int64), info
    T = np.asarray(T, np.float64)
    Ti = np.linalg.inv(T)
    ytop = float(P[:, 1].max())
    band_idx = np.flatnonzero(P[:, 1] > ytop - p.band_mm)
    band = P[band_idx]
    lo = band.min(axis=0) - [p.margin_mm, 1.0, p.margin_mm]
    hi = band.max(axis=0) + [p.margin_mm, p.reach_mm, p.margin_mm]
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    cw = corners @ Ti[:3, :3].T + Ti[:3, 3]
    misses = min(len(silhouettes) - 1, max(1, int(math.floor(p.miss_share * len(silhouettes)))))
    cr = carve(silhouettes, GridSpec(tuple(cw.min(0)), tuple(cw.max(0)), p.voxel_mm), rule="centre",
               tolerance_px=p.tolerance_px, allowed_misses=misses, min_covering=max(1, len(silhouettes) // 2))
    cells = cr.cells
    info.update(relaxed_cells=int(len(cells)), allowed_misses=misses)
    if len(cells) == 0:
        info["s"] = round(time.perf_counter() - t0, 3)
        return np.zeros((0, 3)), np.zeros(0, np.int64), info
    X = cr.centres(cells)
    inside = _member(_keys(np.floor(X / hull_voxel_mm).astype(np.int64)), np.sort(_keys(np.asarray(hull_cells))))
    info["relaxed_inside_hull"] = int(inside.sum())
    # grow upwards, layer by layer along the grid's y, from the hull's cells
    grown = inside.copy()
    order = np.argsort(cells[:, 1], kind="stable")
    ys = cells[order, 1]
    bounds = np.flatnonzero(np.diff(ys)) + 1
    below = np.array([(dx, -1, dz) for dx in (-1, 0, 1) for dz in (-1, 0, 1)], np.int64)
    max_cells = max(1, int(round((p.max_width_mm / p.voxel_mm) ** 2)))
    wide = 0
    grown_keys = {}  # layer y -> sorted keys of its grown cells: a cell looks only one layer down
    for layer in np.split(order, bounds):
        y = int(cells[layer[0], 1])
        cand = layer[~grown[layer]]
        ok_keys = grown_keys.get(y - 1)
        if len(cand) == 0 or ok_keys is None or len(ok_keys) == 0:
            grown_keys[y] = np.sort(_keys(cells[layer[grown[layer]]]))
            continue
        nb = (cells[cand][:, None, :] + below[None]).reshape(-1, 3)
        hit = cand[_member(_keys(nb), ok_keys).reshape(len(cand), len(below)).any(axis=1)]
        if len(hit) == 0:
            grown_keys[y] = np.sort(_keys(cells[layer[grown[layer]]]))
            continue
        # a tip is thin: a patch of the layer wider than max_width_mm is a skin over a
        # flat top or a fattened crown, not a needle, and grows no further
        xz = cells[hit][:, [0, 2]]
        xz = xz - xz.min(axis=0)
        grid = np.zeros(xz.max(axis=0) + 1, np.int32)
        grid[xz[:, 0], xz[:, 1]] = 1
        lab, _ = ndimage.label(grid, np.ones((3, 3), int))
        comp = lab[xz[:, 0], xz[:, 1]]
        size = np.bincount(comp)
        thin = size[comp] <= max_cells
        wide += int((~thin).sum())
        grown[hit[thin]] = True
        grown_keys[y] = np.sort(_keys(cells[layer[grown[layer]]]))
    info["wide_cells"] = wide
    tip = grown & ~inside
    Xp = X[tip] @ T[:3, :3].T + T[:3, 3]
    up = Xp[:, 1] > ytop
    Xw, Xp = X[tip][up], Xp[up]
    info["grown_cells"] = int(len(Xw))
    if len(Xw) == 0:
        info["s"] = round(time.perf_counter() - t0, 3)
        return np.zeros((0, 3)), np.zeros(0, np.int64), info
    d, j = cKDTree(band).query(Xp)
    new = d > p.dedup_mm
    info.update(points=int(new.sum()), top_before_mm=round(ytop, 3),
                top_after_mm=round(float(max(ytop, Xp[new, 1].max() if new.any() else ytop)), 3),
                s=round(time.perf_counter() - t0, 3))
    return Xw[new], band_idx[j[new]], info
