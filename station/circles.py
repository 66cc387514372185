"""Circles in a plane from noisy points: RANSAC over circles through three of the points.

Why one module: the pot's rim in a slice of the wall (station.reconstruct.align) and the
stem's section among leaf bases (station.traits.measure) are both "the circle most of
these points lie on", with other things in the slice; both draw the candidates and count
their points the same way here.
"""

from __future__ import annotations

import numpy as np


def triple_circles(xy: np.ndarray, rng: np.random.Generator, trials: int,
                   r_range: tuple[float, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centre x, centre y, radius) of the circles through `trials` random triples of the
    points (n, 2), those with a radius in `r_range`; collinear or repeated triples are
    dropped."""
    n = len(xy)
    idx = rng.integers(0, n, size=(trials, 3))
    p1, p2, p3 = xy[idx[:, 0]], xy[idx[:, 1]], xy[idx[:, 2]]
    ax, ay = p1[:, 0], p1[:, 1]
    bx, by = p2[:, 0], p2[:, 1]
    cx, cy = p3[:, 0], p3[:, 1]
    d = 2 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
    ok = np.abs(d) > 1e-9
    d = np.where(ok, d, 1.0)
    a2, b2, c2 = ax * ax + ay * ay, bx * bx + by * by, cx * cx + cy * cy
    ux = (a2 * (by - cy) + b2 * (cy - ay) + c2 * (ay - by)) / d
    uy = (a2 * (cx - bx) + b2 * (ax - cx) + c2 * (bx - ax)) / d
    r = np.hypot(ax - ux, ay - uy)
    ok &= (r >= r_range[0]) & (r <= r_range[1])
    return ux[ok], uy[ok], r[ok]


def most_supported(xy: np.ndarray, ux: np.ndarray, uy: np.ndarray, r: np.ndarray, tol: float,
                   block: int = 256) -> tuple[int, np.ndarray]:
    """(index of the candidate circle with the most points within `tol` of it, the first of
    equals; those points as an (n,) mask). The distances are taken `block` candidates at
    a time, so memory stays (block, n) however many candidates there are."""
    counts = np.zeros(len(r), np.int64)
    for k0 in range(0, len(r), block):
        k1 = k0 + block
        dist = np.abs(np.hypot(xy[None, :, 0] - ux[k0:k1, None], xy[None, :, 1] - uy[k0:k1, None]) - r[k0:k1, None])
        counts[k0:k1] = (dist < tol).sum(axis=1)
    best = int(np.argmax(counts))
    return best, np.abs(np.hypot(xy[:, 0] - ux[best], xy[:, 1] - uy[best]) - r[best]) < tol
