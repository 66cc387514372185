"""Pictures of a coloured cloud from the front and the side, for people (issue 8, item 10).

Orthographic numpy splatting with a z-buffer: fast, headless, deterministic (open3d's
offscreen renderer needs a display or EGL, which a station may lack). The front view
looks along +z as the front camera does (image right is world -x), the side view along
+x (image right is world +z); y is up in both.
"""

from __future__ import annotations

import numpy as np

VIEWS = {"front": (np.array([-1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])),
         "side": (np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))}


def render_view(points: np.ndarray, colours: np.ndarray | None, view: str = "front", size: int = 800,
                point_px: int = 2, background=(24, 24, 28), margin: float = 0.05,
                max_points: int = 400_000) -> np.ndarray:
    """(size, size, 3) uint8 RGB image of the cloud seen orthographically from `view`
    (every k-th point beyond `max_points`: a picture needs no more)."""
    if view not in VIEWS:
        raise ValueError(f"view: expected one of {', '.join(VIEWS)}, got {view!r}")
    step = max(1, -(-len(points) // max_points))
    P = np.asarray(points, dtype=np.float64)[::step]
    colours = None if colours is None else np.asarray(colours)[::step]
    img = np.empty((size, size, 3), np.uint8)
    img[:] = background
    if len(P) == 0:
        return img
    right, forward = VIEWS[view]
    u, v, depth = P @ right, P[:, 1], P @ forward
    lo_u, hi_u, lo_v, hi_v = u.min(), u.max(), v.min(), v.max()
    span = max(hi_u - lo_u, hi_v - lo_v, 1e-9) * (1 + 2 * margin)
    cu, cv = (lo_u + hi_u) / 2, (lo_v + hi_v) / 2
    px = np.floor((u - cu) / span * size + size / 2).astype(np.int64)
    py = np.floor((cv - v) / span * size + size / 2).astype(np.int64)
    col = (np.tile(np.array([[200, 200, 200]], np.uint8), (len(P), 1)) if colours is None
           else np.asarray(colours, dtype=np.uint8))
    offs = [(dx, dy) for dy in range(point_px) for dx in range(point_px)]
    x = np.concatenate([px + dx for dx, _ in offs])
    y = np.concatenate([py + dy for _, dy in offs])
    z = np.tile(depth, len(offs))
    c = np.tile(col, (len(offs), 1))
    ok = (x >= 0) & (x < size) & (y >= 0) & (y < size)
    flat, z, c = y[ok] * size + x[ok], z[ok], c[ok]
    near_first = np.lexsort((z, flat))  # by pixel, nearest first: the z-buffer
    flat, c = flat[near_first], c[near_first]
    first = np.r_[True, flat[1:] != flat[:-1]]
    img.reshape(-1, 3)[flat[first]] = c[first]
    return img


def render_png(points: np.ndarray, colours: np.ndarray | None, view: str = "front", size: int = 800) -> bytes:
    """The view as PNG bytes (write them with station.atomic)."""
    import cv2

    img = render_view(points, colours, view, size)
    ok, buf = cv2.imencode(".png", img[:, :, ::-1])
    if not ok:
        raise RuntimeError("render_png: PNG encoding failed")
    return buf.tobytes()
