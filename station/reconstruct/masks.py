"""Foreground masks: the plant, pot and block against the station's black box.

The seed paper removes background points whose colour lies in (0,0,0)...(40,45,50);
the same box on the images gives the silhouettes that carving needs. A pixel is
background when every channel lies inside the profile's range (`reconstruct.
background_min_rgb` .. `background_max_rgb`, docs/config.md).
"""

from __future__ import annotations

import numpy as np

SEED_BACKGROUND_MIN = (0, 0, 0)
SEED_BACKGROUND_MAX = (40, 45, 50)


class MaskError(ValueError):
    """An image or threshold that cannot give a mask (says which and why)."""


def foreground_mask(image: np.ndarray, lo=SEED_BACKGROUND_MIN, hi=SEED_BACKGROUND_MAX) -> np.ndarray:
    """(H, W) bool, True where the RGB image is not background."""
    im = np.asarray(image)
    if im.ndim != 3 or im.shape[2] != 3:
        raise MaskError(f"foreground_mask: expected an (H, W, 3) RGB image, got shape {im.shape}")
    lo, hi = np.asarray(lo), np.asarray(hi)
    if lo.shape != (3,) or hi.shape != (3,) or np.any(lo > hi):
        raise MaskError(f"foreground_mask: background range must be two RGB triples with min <= max, "
                        f"got {lo.tolist()} .. {hi.tolist()}")
    bg = np.ones(im.shape[:2], bool)
    for c in range(3):
        ch = im[:, :, c]
        bg &= (ch >= lo[c]) & (ch <= hi[c])
    return ~bg


def background_colour(colours: np.ndarray, lo=SEED_BACKGROUND_MIN, hi=SEED_BACKGROUND_MAX) -> np.ndarray:
    """(N,) bool, True for (N, 3) uint8 colours inside the background range (points to drop)."""
    c = np.asarray(colours)
    return np.all((c >= np.asarray(lo)) & (c <= np.asarray(hi)), axis=1)
