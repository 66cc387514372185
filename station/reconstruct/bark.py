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


# bits of `_ViewMasks.flags`
_BARK, _BARK_WIDE, _FOREGROUND = 1, 2, 4


@dataclass
class _ViewMasks:
    """One view cropped to where the voting cells can project: its bark (sharp and dilated)
    and foreground as bits of one byte per pixel, and the colours of its bark pixels only
    (at 3840 x 2748 a crop's RGB and three masks were 30 MB a view, 4.3 GB for a scan)."""

    P: np.ndarray  # 3x4 pinhole
    shape: tuple[int, int]  # the image's (height, width)
    r0: int
    c0: int
    flags: np.ndarray  # uint8 crop: _BARK | _BARK_WIDE | _FOREGROUND
    bark_at: np.ndarray  # int64 sorted flat indices into `flags` of the sharp bark pixels
    bark_rgb: np.ndarray  # uint8 (len(bark_at), 3): their colours


def _votes(X: np.ndarray, views: list["_ViewMasks"], sharp: bool) -> tuple[np.ndarray, ...]:
    """Per world point over the views: (bark hits, views in frame); `sharp`: the sharp bark
    masks, and also (foreground hits, colour sums of the bark hits); else the dilated ones."""
    X = np.asarray(X, np.float32)
    hits = np.zeros(len(X), np.int32)
    seen = np.zeros(len(X), np.int32)
    fg = np.zeros(len(X), np.int32) if sharp else None
    csum = np.zeros((len(X), 3), np.float32) if sharp else None
    bit = _BARK if sharp else _BARK_WIDE
    for vm in views:
        H, W = vm.shape
        h, w = vm.flags.shape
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
        f = vm.flags[rr, cc]
        hit = (f & bit) > 0
        hi = idx[hit]
        hits[hi] += 1
        if sharp:
            fg[idx[(f & _FOREGROUND) > 0]] += 1
            csum[hi] += vm.bark_rgb[np.searchsorted(vm.bark_at, rr[hit] * w + cc[hit])]
    return (hits, seen, fg, csum) if sharp else (hits, seen)


def _cells_box(P: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[int, int, int, int] | None:
    """(r0, r1, c0, c1): the pixels that points of the world box [lo, hi] can round to in
    the view of pinhole `P`; None when a corner is not in front of the camera."""
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    hc = corners @ P[:, :3].T + P[:, 3]
    if (hc[:, 2] <= 1e-6).any():
        return None
    u, v = hc[:, 0] / hc[:, 2], hc[:, 1] / hc[:, 2]
    # a projected box lies inside its corners' hull; the rounding and float32 add a pixel
    return (int(math.floor(v.min())) - 1, int(math.ceil(v.max())) + 2,
            int(math.floor(u.min())) - 1, int(math.ceil(u.max())) + 2)


def _view_masks(model, image: np.ndarray, fg, voxel_mm: float, p: BarkParams,
                box: tuple[np.ndarray, np.ndarray] | None = None) -> _ViewMasks:
    """`fg`: the view's (H, W) foreground mask, or its Silhouette (cropped already); `box`:
    the world box (lo, hi) of every point that will vote: the view is kept only where it projects."""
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
    rgb = np.asarray(image)[r0:r1, c0:c1]
    bark = bark_mask(rgb, fgc, p).astype(np.uint8)
    # the dilation: half a cell's diagonal at the scene's depth, in pixels (on the whole
    # foreground crop, so that the cut below does not change it at the cut's edges)
    depth = float(np.linalg.norm(model.pose.t))
    rad = max(1, int(math.ceil(0.87 * voxel_mm * 0.5 * (i.fx + i.fy) / depth)))
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * rad + 1, 2 * rad + 1))
    wide = cv2.dilate(bark, k) if bark.size else bark
    flags = (bark * np.uint8(_BARK)) | ((wide > 0).astype(np.uint8) * np.uint8(_BARK_WIDE)) \
        | (fgc.astype(np.uint8) * np.uint8(_FOREGROUND))
    cut = _cells_box(P, *box) if box is not None else None
    if cut is not None:
        a0, a1 = min(max(cut[0] - r0, 0), flags.shape[0]), min(max(cut[1] - r0, 0), flags.shape[0])
        b0, b1 = min(max(cut[2] - c0, 0), flags.shape[1]), min(max(cut[3] - c0, 0), flags.shape[1])
        flags, rgb = flags[a0:a1, b0:b1], rgb[a0:a1, b0:b1]
        r0, c0 = r0 + a0, c0 + b0
    flags = np.ascontiguousarray(flags)
    bark_at = np.flatnonzero(flags & _BARK)
    bark_rgb = np.ascontiguousarray(rgb.reshape(-1, rgb.shape[-1])[bark_at]) if rgb.size else np.zeros((0, 3), np.uint8)
    return _ViewMasks(P, (i.height, i.width), int(r0), int(c0), flags, bark_at, bark_rgb)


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
    box = (cells.min(axis=0) * voxel_mm, (cells.max(axis=0) + 1) * voxel_mm)  # every voting point's
    masks = [_view_masks(m, im, fg, voxel_mm, p, box) for m, im, fg in views]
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
