"""Analytic test shapes with closed-form traits: cylinders (straight or bowed along a
circular arc) and rectangles (flat or curled onto a cylinder), sampled on their surface,
optionally noisy, unevenly sampled and holed."""

from __future__ import annotations

import numpy as np


def cylinder(length: float, radius: float, n: int, rng, bow_radius: float | None = None,
             noise: float = 0.0, uneven: bool = False, hole: bool = False,
             radius_top: float | None = None) -> np.ndarray:
    """Surface of a cylinder of `radius` whose axis (length `length`, starting at the
    origin, going up +y) is straight or an arc of radius `bow_radius` in the x-y plane;
    with `radius_top`, a cone frustum tapering linearly from `radius` to it."""
    s = rng.uniform(0, length, n * 3)
    if uneven:  # density falls tenfold from one side of the stem to the other
        phi = rng.uniform(0, 2 * np.pi, n * 3)
        keep = rng.uniform(size=len(phi)) < 0.1 + 0.9 * (0.5 + 0.5 * np.cos(phi))
    else:
        phi = rng.uniform(0, 2 * np.pi, n * 3)
        keep = np.ones(len(phi), bool)
    if hole:  # a window 40 % of the way up: a quarter turn over 3 radii missing
        keep &= ~((np.abs(s - 0.4 * length) < 1.5 * radius) & (np.cos(phi) > 0.7))
    s, phi = s[keep][:n], phi[keep][:n]
    if bow_radius is None:
        c = np.stack([np.zeros_like(s), s, np.zeros_like(s)], 1)
        t = np.tile([0.0, 1.0, 0.0], (len(s), 1))
    else:
        a = s / bow_radius
        c = np.stack([bow_radius * (1 - np.cos(a)), bow_radius * np.sin(a), np.zeros_like(s)], 1)
        t = np.stack([np.sin(a), np.cos(a), np.zeros_like(s)], 1)
    e1 = np.cross(t, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(t, e1)
    rad = radius if radius_top is None else (radius + (radius_top - radius) * s / length)[:, None]
    p = c + rad * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
    if noise:
        p = p + rng.normal(0, noise, p.shape)
    return p


def rectangle(width: float, length: float, n: int, rng, curl_radius: float | None = None,
              noise: float = 0.0, uneven: bool = False, hole: bool = False) -> tuple[np.ndarray, float]:
    """Surface samples of a width x length rectangle, flat or rolled across its width onto a
    cylinder of `curl_radius`; returns (points, true one-sided area = width * length, holes
    being missing data, not missing leaf)."""
    u = rng.uniform(0, width, n * 4)
    v = rng.uniform(0, length, n * 4)
    keep = np.ones(len(u), bool)
    if uneven:  # density rises tenfold along the leaf
        keep &= rng.uniform(size=len(u)) < 0.1 + 0.9 * v / length
    if hole:  # two round holes of a fifth of the width
        for cv in (0.3, 0.7):
            keep &= np.hypot(u - width / 2, v - cv * length) > 0.2 * width
    u, v = u[keep][:n], v[keep][:n]
    if curl_radius is None:
        p = np.stack([u, v, np.zeros_like(u)], 1)
    else:
        a = u / curl_radius
        p = np.stack([curl_radius * np.sin(a), v, curl_radius * (1 - np.cos(a))], 1)
    if noise:
        p = p + rng.normal(0, noise, p.shape)
    return p, width * length


def bow_arc_length(length: float) -> float:
    return length
