"""Foreground masks: the plant, pot and block against the station's black box.

The seed paper removes background points whose colour lies in (0,0,0)...(40,45,50);
the same box on the images gave the first silhouettes, but shaded needles and the stem
inside the crown are darker than that box (a third of the massoniana's needle pixels
are below (40, 45, 50)), so they read as background and the carving cut the crown away.
Two rules now make a pixel background:

- the box's black: every channel inside `reconstruct.background_min_rgb` ..
  `background_max_rgb` (default (0, 0, 0) .. (8, 8, 8): the box's noise, not the
  plant's shade);
- the platter's grey, told apart by geometry and colour: where a pixel's ray meets the
  platter (a disc of `platter_radius_mm` on the plane y = 0 of the plant frame, known
  from the turntable calibration, and its rim down to `platter_thickness_mm`), a pixel
  whose channels differ by at most `platter_max_chroma` and that is no brighter than the
  platter's grey level (found in each view, since lighting varies) + `platter_tolerance`
  is the dark neutral platter. Needles (green) and bark (brown) are not neutral, so
  they stay foreground even where they hide the platter.

docs/reconstruction.md ("Views and masks") and docs/config.md describe the keys.
"""

from __future__ import annotations

import cv2
import numpy as np

SEED_BACKGROUND_MIN = (0, 0, 0)
SEED_BACKGROUND_MAX = (40, 45, 50)  # the seed's cloud-cleaning box (its point colours)
BACKGROUND_MIN = (0, 0, 0)
BACKGROUND_MAX = (8, 8, 8)  # the black box's noise in the images (none of 10 M pixels above 8)
PLATTER_MAX_CHROMA = 6
PLATTER_TOLERANCE = 8


class MaskError(ValueError):
    """An image or threshold that cannot give a mask (says which and why)."""


def _check_range(lo, hi, what: str) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.asarray(lo), np.asarray(hi)
    if lo.shape != (3,) or hi.shape != (3,) or np.any(lo > hi):
        raise MaskError(f"foreground_mask: {what} must be two RGB triples with min <= max, "
                        f"got {lo.tolist()} .. {hi.tolist()}")
    return lo, hi


def _scalar(rgb) -> tuple[float, float, float, float]:
    return tuple(float(v) for v in rgb) + (0.0,)


def platter_grey(image: np.ndarray, region: np.ndarray, max_chroma: int = PLATTER_MAX_CHROMA,
                 above: int = 12, below: int = 80) -> int | None:
    """The platter's grey level in one view: the most common brightest-channel value of the
    neutral pixels (max - min <= `max_chroma`) in its region, between `above` (the black
    box) and `below` (the pot's grey); None when the region shows none."""
    sub = np.asarray(image)[::3, ::3][region[::3, ::3]]  # a mode: every third pixel is plenty
    if len(sub) == 0:
        return None
    mx, mn = sub.max(axis=1), sub.min(axis=1)
    v = mx[((mx.astype(np.int16) - mn) <= max_chroma) & (mx > above) & (mx < below)]
    if len(v) < 20:
        return None
    return int(np.argmax(np.bincount(v, minlength=256)))


def foreground_mask(image: np.ndarray, lo=BACKGROUND_MIN, hi=BACKGROUND_MAX, *, platter: np.ndarray | None = None,
                    platter_max=None, platter_max_chroma: int = PLATTER_MAX_CHROMA,
                    platter_tolerance: int = PLATTER_TOLERANCE) -> np.ndarray:
    """(H, W) bool, True where the RGB image is not background.

    `platter`: (H, W) bool, where the view's rays meet the platter (`platter_region`);
    there, dark neutral grey (every channel <= `platter_max`, max - min channel <=
    `platter_max_chroma`) is background too; `platter_max` None: the platter's grey level
    found in this view (`platter_grey`) + `platter_tolerance`. None: only the black box."""
    im = np.asarray(image)
    if im.ndim != 3 or im.shape[2] != 3:
        raise MaskError(f"foreground_mask: expected an (H, W, 3) RGB image, got shape {im.shape}")
    lo, hi = _check_range(lo, hi, "background range")
    im = np.ascontiguousarray(im, dtype=np.uint8)
    bg = cv2.inRange(im, _scalar(lo), _scalar(hi)) > 0
    if platter is not None:
        if platter.shape != im.shape[:2]:
            raise MaskError(f"foreground_mask: platter region is {platter.shape}, image is {im.shape[:2]}")
        if platter_max is None:
            g = platter_grey(im, platter, platter_max_chroma, int(np.max(hi)))
            platter_max = (0, 0, 0) if g is None else (g + int(platter_tolerance),) * 3
        pm = np.asarray(platter_max)
        if pm.shape != (3,):
            raise MaskError(f"foreground_mask: platter_max must be an RGB triple, got {pm.tolist()}")
        rows, cols = np.flatnonzero(platter.any(axis=1)), np.flatnonzero(platter.any(axis=0))
        if len(rows):
            r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
            sub = im[r0:r1, c0:c1]
            dark = cv2.inRange(sub, _scalar((0, 0, 0)), _scalar(pm)) > 0
            r, g, b = cv2.split(sub)
            chroma = cv2.subtract(cv2.max(cv2.max(r, g), b), cv2.min(cv2.min(r, g), b))
            grey = dark & (chroma <= int(platter_max_chroma)) & platter[r0:r1, c0:c1]
            bg[r0:r1, c0:c1] |= grey
    return ~bg


def platter_region(model, radius_mm: float, thickness_mm: float = 15.0) -> np.ndarray | None:
    """(H, W) bool: pixels whose ray meets the platter, a solid cylinder of `radius_mm`
    about the plant frame's y axis from y = -thickness_mm up to its top at y = 0, in a
    pinhole `CameraModel` (world = plant frame). The projection of a convex solid is the
    convex hull of its outline's projections, filled. None when the platter reaches
    behind the camera (the caller then applies the grey rule nowhere)."""
    i = model.intrinsics
    a = np.linspace(0.0, 2 * np.pi, 181)[:-1]
    ring = np.stack([radius_mm * np.cos(a), np.zeros_like(a), radius_mm * np.sin(a)], 1)
    pts = np.concatenate([ring, ring + np.array([0.0, -float(thickness_mm), 0.0])])
    pc = model.pose.to_camera(pts)
    if np.any(pc[:, 2] <= 1e-6):
        return None
    uv = np.stack([i.fx * pc[:, 0] / pc[:, 2] + i.cx, i.fy * pc[:, 1] / pc[:, 2] + i.cy], 1)
    hull = cv2.convexHull(np.round(uv * 16).astype(np.int32))
    out = np.zeros((i.height, i.width), np.uint8)
    cv2.fillConvexPoly(out, hull, 1, lineType=cv2.LINE_8, shift=4)
    return out.astype(bool)


def background_colour(colours: np.ndarray, lo=SEED_BACKGROUND_MIN, hi=SEED_BACKGROUND_MAX) -> np.ndarray:
    """(N,) bool, True for (N, 3) uint8 colours inside the background range (points to drop)."""
    c = np.asarray(colours)
    return np.all((c >= np.asarray(lo)) & (c <= np.asarray(hi)), axis=1)
