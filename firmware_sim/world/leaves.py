"""Grass-like strap leaves (millet): arching ribbons with a V fold along the midrib.

Each leaf leaves the culm at a node, at an angle from vertical, and bends outwards with
constant curvature (`arch` radians over its length), alternating sides as grass leaves
do. Its width rises from a narrow base, peaks in the lower third and tapers to a pointed
tip. The surface across each half equals half the width, so the one-sided leaf area is
the integral of width along the midrib (tests check the mesh against that).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .spec import LeafSpec


def width_profile(x: np.ndarray) -> np.ndarray:
    """Relative width (0..1] at relative position x along the leaf (0 base, 1 tip)."""
    x = np.asarray(x, dtype=np.float64)
    return (1.0 - x**2) * (0.35 + 0.65 * np.minimum(1.0, x / 0.25))


@dataclass
class LeafGeometry:
    vertices: np.ndarray  # (3*(S+1), 3): left, mid, right per section
    triangles: np.ndarray  # (4S, 3)
    midrib: np.ndarray  # (S+1, 3)
    widths: np.ndarray  # (S+1,)
    tri_mid: np.ndarray  # (4S, 3) a midrib point per triangle (for the vein texture)
    tri_across: np.ndarray  # (4S, 3) unit across direction per triangle
    length_mm: float


def build_leaf(base: np.ndarray, azimuth_deg: float, angle_deg: float, length: float, spec: LeafSpec) -> LeafGeometry:
    S = spec.segments
    s = np.linspace(0.0, 1.0, S + 1)
    theta = math.radians(angle_deg) + spec.arch * s  # angle from vertical along the midrib
    a = math.radians(azimuth_deg)
    out = np.array([math.cos(a), 0.0, math.sin(a)])
    across = np.array([-math.sin(a), 0.0, math.cos(a)])
    ds = length / S
    tang = np.sin(theta)[:, None] * out + np.cos(theta)[:, None] * np.array([0.0, 1.0, 0.0])
    # midpoint rule on the angle: the polyline has exactly `length` arc length
    th_mid = 0.5 * (theta[1:] + theta[:-1])
    steps = (np.sin(th_mid)[:, None] * out + np.cos(th_mid)[:, None] * np.array([0.0, 1.0, 0.0])) * ds
    mid = np.asarray(base, dtype=np.float64) + np.vstack([np.zeros(3), np.cumsum(steps, axis=0)])
    up = np.cross(across, tang)  # the leaf's upper-side normal
    w = spec.width_mm * width_profile(s)
    c = math.radians(spec.crease_deg)
    half = (0.5 * w)[:, None]
    left = mid - half * (math.cos(c) * across) + half * math.sin(c) * up
    right = mid + half * (math.cos(c) * across) + half * math.sin(c) * up
    verts = np.stack([left, mid, right], axis=1).reshape(-1, 3)
    k = np.arange(S)
    L0, M0, R0 = 3 * k, 3 * k + 1, 3 * k + 2
    L1, M1, R1 = L0 + 3, M0 + 3, R0 + 3
    tris = np.concatenate([np.stack([L0, M0, M1], -1), np.stack([L0, M1, L1], -1),
                           np.stack([M0, R0, R1], -1), np.stack([M0, R1, M1], -1)])
    seg_of_tri = np.concatenate([k, k, k, k])
    tri_mid = 0.5 * (mid[seg_of_tri] + mid[seg_of_tri + 1])
    tri_across = np.tile(across, (len(tris), 1))
    return LeafGeometry(verts, tris.astype(np.int32), mid, w, tri_mid, tri_across, length)


def leaf_layout(rng: np.random.Generator, spec: LeafSpec):
    """Per leaf: (attachment fraction along the culm, azimuth deg, angle deg, length mm)."""
    n = spec.count
    frac = spec.attach_span_fraction * (np.arange(n) + rng.uniform(0.1, 0.6, n)) / n
    az0 = rng.uniform(0.0, 360.0)
    az = az0 + 180.0 * np.arange(n) + rng.normal(0.0, 25.0, n)
    ang = np.clip(rng.normal(spec.angle_deg, spec.angle_sd_deg, n), 2.0, 85.0)
    # younger (upper) leaves are shorter and more upright, as on a grass seedling
    youth = np.arange(n) / max(n - 1, 1)
    lengths = np.clip(rng.normal(spec.length_mm, spec.length_sd_mm, n) * (1.1 - 0.35 * youth),
                      0.2 * spec.length_mm, 3.0 * spec.length_mm)
    ang = ang * (1.0 - 0.4 * youth)
    return frac, az, ang, lengths
