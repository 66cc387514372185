"""The stem inside the needle crown, from bark-coloured votes (photo-consistency inside the hull).

Why: the needles around the upper stem close its visual hull; no background ray passes
between them, so silhouettes never make the stem a surface there (on the demo scan the
cloud came within 2 mm of 90 % of the stem in the crown but within 1 mm of only 20 %).
The stem still shows through the gaps: on simulated seedlings a point of the stem inside
the crown is seen in 10-30 % of the views, and bark is redder than needles (red/green
about 0.75 against 0.45). So each of the hull's finest cells counts the views in which
it projects onto a bark-coloured foreground pixel (what any view sees there in front of
it is what it would need to be to be that surface: voxel colouring's test, with the
colour class standing in for the colour). Cells on the stem collect votes from every
view that sees the stem through the needles; cells beside it only from the views whose
ray grazes the stem. Cells whose share of such views reaches `min_score` are the
stem's volume; its boundary cells with a face towards a cell that is not bark but
lies inside the hull are the stem's hidden surface, at half the carving voxel. Faces
towards the outside of the hull are the hull's own surface, which the snapped
silhouette points already give (the stem below the crown, a brown pot's wall), and
points within `dedup_mm` of those are left out too.

Two passes keep the cost near the hull's surface: the carving's finest cells vote on a
bark mask dilated by half a cell (which bounds the sharp vote of each of its halves),
and only those that reach `min_score` are split into 8 and vote again, sharply, on
their centres.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import cv2
import numpy as np

_OFFSETS = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)], np.int64)
_FACES = np.array([(-1, 0, 0), (1, 0, 0), (0, -1, 0), (0, 1, 0), (0, 0, -1), (0, 0, 1)], np.int64)


@dataclass(frozen=True)
class BarkParams:
    # a foreground pixel is bark when red >= min_red_green * green, green >= blue +
    # min_green_blue and red >= min_red (bark of a pine seedling: brown at the base,
    # green-brown at the top; needles and leaves have red/green below 0.5)
    min_red_green: float = 0.62
    min_green_blue: int = 8
    min_red: int = 16
    min_score: float = 0.3  # share of the views in frame that see bark on the cell
    allowed_misses: int = 1  # the carving's: a half cell inside the hull may miss this many views
    dedup_mm: float = 0.7


def bark_mask(image: np.ndarray, foreground: np.ndarray, p: BarkParams) -> np.ndarray:
    """(H, W) bool: foreground pixels of bark colour (see BarkParams)."""
    im = np.asarray(image)
    r, g, b = (im[..., k].astype(np.int16) for k in range(3))
    return (foreground & (100 * r >= np.int16(round(100 * p.min_red_green)) * g)
            & (g >= b + np.int16(p.min_green_blue)) & (r >= np.int16(p.min_red)))


@dataclass
class _ViewMasks:
    """One view cropped to its foreground: projection, bark (sharp and dilated), foreground, colour."""

    P: np.ndarray  # 3x4 pinhole
    shape: tuple[int, int]  # the image's (height, width)
    r0: int
    c0: int
    bark: np.ndarray  # uint8 crop
    bark_wide: np.ndarray  # uint8 crop, dilated by half a cell
    fg: np.ndarray  # uint8 crop
    rgb: np.ndarray  # uint8 (h, w, 3) crop


def _votes(X: np.ndarray, views: list["_ViewMasks"], sharp: bool) -> tuple[np.ndarray, ...]:
    """Per world point over the views: (bark hits, views in frame); `sharp`: the sharp bark
    masks, and also (foreground hits, colour sums of the bark hits); else the dilated ones."""
    X = np.asarray(X, np.float32)
    hits = np.zeros(len(X), np.int32)
    seen = np.zeros(len(X), np.int32)
    fg = np.zeros(len(X), np.int32) if sharp else None
    csum = np.zeros((len(X), 3), np.float32) if sharp else None
    for vm in views:
        crop = vm.bark if sharp else vm.bark_wide
        H, W = vm.shape
        h, w = crop.shape
        P = vm.P.astype(np.float32)
        hc = X @ P[:, :3].T + P[:, 3]
        front = hc[:, 2] > 1e-6
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.floor(hc[:, 0] / hc[:, 2] + 0.5)
            v = np.floor(hc[:, 1] / hc[:, 2] + 0.5)
        seen += front & (u >= 0) & (v >= 0) & (u < W) & (v < H)
        u -= vm.c0
        v -= vm.r0
        idx = np.flatnonzero(front & (u >= 0) & (v >= 0) & (u < w) & (v < h))
        rr, cc = v[idx].astype(np.intp), u[idx].astype(np.intp)
        hit = crop[rr, cc] > 0
        hi = idx[hit]
        hits[hi] += 1
        if sharp:
            fg[idx[vm.fg[rr, cc] > 0]] += 1
            csum[hi] += vm.rgb[rr[hit], cc[hit]]
    return (hits, seen, fg, csum) if sharp else (hits, seen)


def _view_masks(model, image: np.ndarray, fg, voxel_mm: float, p: BarkParams) -> _ViewMasks:
    """`fg`: the view's (H, W) foreground mask, or its Silhouette (cropped already)."""
    i = model.intrinsics
    P = i.K @ np.hstack([model.pose.R, model.pose.t[:, None]])
    if hasattr(fg, "roi") and hasattr(fg, "_crop"):
        r0, r1, c0, c1 = fg.roi
        fgc = fg._crop.astype(bool)
    else:
        fg = np.asarray(fg, bool)
        rows, cols = np.flatnonzero(fg.any(axis=1)), np.flatnonzero(fg.any(axis=0))
        r0, r1, c0, c1 = (0, 0, 0, 0) if len(rows) == 0 else (rows[0], rows[-1] + 1, cols[0], cols[-1] + 1)
        fgc = fg[r0:r1, c0:c1]
    rgb = np.ascontiguousarray(np.asarray(image)[r0:r1, c0:c1])
    bark = bark_mask(rgb, fgc, p).astype(np.uint8)
    # the dilation: half a cell's diagonal at the scene's depth, in pixels
    depth = float(np.linalg.norm(model.pose.t))
    rad = max(1, int(math.ceil(0.87 * voxel_mm * 0.5 * (i.fx + i.fy) / depth)))
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * rad + 1, 2 * rad + 1))
    wide = cv2.dilate(bark, k) if bark.size else bark
    return _ViewMasks(P, (i.height, i.width), int(r0), int(c0), bark, wide, fgc.astype(np.uint8), rgb)


def hidden_stem_points(views, cells: np.ndarray, voxel_mm: float, surface_pts: np.ndarray,
                       p: BarkParams = BarkParams()) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Stem surface points inside the hull: (points (M,3), colours uint8, normals, figures).

    `views`: (pinhole model, undistorted RGB image, foreground mask or its Silhouette)
    triples (an iterable: each image is needed once); `cells`: the carving's finest kept
    cells (int indices, edge `voxel_mm`); `surface_pts`: the silhouette surface already in
    the cloud."""
    info: dict = {"cells": int(len(cells))}
    empty = (np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros((0, 3), np.float32))
    if len(cells) == 0:
        return (*empty, {**info, "points": 0})
    t0 = time.perf_counter()
    masks = [_view_masks(m, im, fg, voxel_mm, p) for m, im, fg in views]
    info["masks_s"] = round(time.perf_counter() - t0, 3)
    if not masks:
        return (*empty, {**info, "points": 0})
    # pass 1: whole cells
    X1 = (cells.astype(np.float64) + 0.5) * voxel_mm
    h1, n1 = _votes(X1, masks, sharp=False)
    s1 = h1 / np.maximum(n1, 1)
    # the dilated mask bounds the sharp test of every half cell: lossless
    cand = cells[s1 >= p.min_score]
    info["pass1_s"] = round(time.perf_counter() - t0 - info["masks_s"], 3)
    info["cells_pass1"] = int(len(cand))
    if len(cand) == 0:
        return (*empty, {**info, "points": 0})
    # pass 2: half cells, sharp
    ch = (cand[:, None, :] * 2 + _OFFSETS[None]).reshape(-1, 3)
    half = voxel_mm / 2
    X2 = (ch.astype(np.float64) + 0.5) * half
    h2, n2, f2, c2 = _votes(X2, masks, sharp=True)
    s2 = h2 / np.maximum(n2, 1)
    sel = s2 >= p.min_score
    info["half_cells_bark"] = int(sel.sum())
    if not sel.any():
        return (*empty, {**info, "points": 0})
    bark_cells = ch[sel]
    bark_rgb = np.clip(np.round(c2[sel] / np.maximum(h2[sel], 1)[:, None]), 0, 255).astype(np.uint8)
    from station.reconstruct.carve import _keys, _member

    # which voted half cells lie inside the silhouette hull themselves (foreground in all
    # views but `allowed_misses`): a bark face towards one of them is hidden from every
    # silhouette (the crown's inside); a face towards a half cell outside the hull is on
    # the hull's own surface, which the snapped silhouette points already give
    in_hull_half = (n2 - f2) <= p.allowed_misses
    bark_keys = np.sort(_keys(bark_cells))
    voted_keys = _keys(ch)
    order = np.argsort(voted_keys)
    voted_sorted = voted_keys[order]
    cell_keys = np.sort(_keys(cells))
    exposed = np.zeros(len(bark_cells), np.uint8)
    hidden = np.zeros(len(bark_cells), bool)
    for bit, d in enumerate(_FACES):
        nb = bark_cells + d
        k = _keys(nb)
        is_bark = _member(k, bark_keys)
        j = np.searchsorted(voted_sorted, k).clip(0, len(voted_sorted) - 1)
        voted = voted_sorted[j] == k
        nb_in_hull = np.where(voted, in_hull_half[order[j]],
                              _member(_keys(np.floor_divide(nb, 2)), cell_keys))
        open_face = ~is_bark & (voted | ~nb_in_hull)
        exposed |= open_face.astype(np.uint8) << bit
        hidden |= open_face & nb_in_hull
    edge = (exposed > 0) & hidden
    info["boundary_on_hull_surface"] = int(((exposed > 0) & ~hidden).sum())
    pts = (bark_cells[edge].astype(np.float64) + 0.5) * half
    colours = bark_rgb[edge]
    bits = ((exposed[edge][:, None] >> np.arange(6, dtype=np.uint8)[None, :]) & 1).astype(np.float64)
    normals = bits @ _FACES.astype(np.float64)
    flat = np.linalg.norm(normals, axis=1) < 1e-9  # open on opposite faces (a one-cell-thin part)
    if flat.any():
        normals[flat] = _FACES[np.argmax(bits[flat] > 0, axis=1)]
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    info["boundary"] = int(len(pts))
    if len(surface_pts) and len(pts):
        from scipy.spatial import cKDTree

        dist, _ = cKDTree(np.asarray(surface_pts, np.float64)).query(pts, distance_upper_bound=p.dedup_mm)
        new = ~np.isfinite(dist)
        info["near_surface"] = int((~new).sum())
        pts, normals, colours = pts[new], normals[new], colours[new]
    info["points"] = int(len(pts))
    info["s"] = round(time.perf_counter() - t0, 3)
    return pts, colours, normals.astype(np.float32), info
