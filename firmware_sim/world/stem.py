"""The stem: a bowed axis curve, resampled by arc length, swept into a tapered tube.

The axis is an analytic curve (so tests can integrate its true arc length independently
of the mesh): height grows linearly with the parameter while a half-sine bow, a linear
lean and a small S-shaped wiggle move it sideways, so the stem's arc length exceeds its
height as a real bent seedling's does. Tubes are built with parallel-transported frames,
shared with the side branches.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .spec import StemSpec


def _azimuth(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([math.cos(a), 0.0, math.sin(a)])


def axis_point(stem: StemSpec, u) -> np.ndarray:
    """Axis points (K,3) relative to the stem base for parameters u in [0, 1]."""
    u = np.atleast_1d(np.asarray(u, dtype=np.float64))
    b, l = _azimuth(stem.bow_azimuth_deg), _azimuth(stem.lean_azimuth_deg)
    w = _azimuth(stem.bow_azimuth_deg + 90.0)
    lateral = (stem.bow_mm * np.sin(math.pi * u))[:, None] * b + (stem.lean_mm * u)[:, None] * l \
        + (stem.wiggle_mm * np.sin(2 * math.pi * u))[:, None] * w
    lateral[:, 1] = stem.height_mm * u
    return lateral


def axis_derivative(stem: StemSpec, u) -> np.ndarray:
    """d(axis_point)/du, analytic (K,3)."""
    u = np.atleast_1d(np.asarray(u, dtype=np.float64))
    b, l = _azimuth(stem.bow_azimuth_deg), _azimuth(stem.lean_azimuth_deg)
    w = _azimuth(stem.bow_azimuth_deg + 90.0)
    d = (stem.bow_mm * math.pi * np.cos(math.pi * u))[:, None] * b + stem.lean_mm * np.ones_like(u)[:, None] * l \
        + (stem.wiggle_mm * 2 * math.pi * np.cos(2 * math.pi * u))[:, None] * w
    d[:, 1] = stem.height_mm
    return d


@dataclass
class StemAxis:
    """The stem axis sampled at the tube's rings, equally spaced along the arc."""

    u: np.ndarray  # (R,) curve parameter of each ring
    centres: np.ndarray  # (R,3) ring centres in the plant frame
    radii: np.ndarray  # (R,) tube radius at each ring
    arc: np.ndarray  # (R,) arc length from the base along the polyline

    def at_fraction(self, f) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(points, unit tangents, radii) at arc-length fractions f in [0, 1]."""
        f = np.atleast_1d(np.asarray(f, dtype=np.float64))
        s = np.clip(f, 0, 1) * self.arc[-1]
        pts = np.stack([np.interp(s, self.arc, self.centres[:, k]) for k in range(3)], axis=1)
        seg = np.clip(np.searchsorted(self.arc, s, side="right") - 1, 0, len(self.arc) - 2)
        tan = self.centres[seg + 1] - self.centres[seg]
        tan /= np.linalg.norm(tan, axis=1, keepdims=True)
        return pts, tan, np.interp(s, self.arc, self.radii)


def sample_axis(stem: StemSpec, base: np.ndarray) -> StemAxis:
    """Rings spaced `ring_spacing_mm` along the arc (at least 8 segments)."""
    fine = np.linspace(0.0, 1.0, 4001)
    pts = axis_point(stem, fine)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    n_seg = max(8, int(math.ceil(cum[-1] / stem.ring_spacing_mm)))
    u = np.interp(np.linspace(0.0, cum[-1], n_seg + 1), cum, fine)
    centres = axis_point(stem, u) + np.asarray(base, dtype=np.float64)[None, :]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(centres, axis=0), axis=1))])
    r0, r1 = stem.ground_diameter_mm / 2, stem.top_diameter_mm / 2
    radii = r0 + (r1 - r0) * arc / arc[-1]
    return StemAxis(u, centres, radii, arc)


def transport_frames(centres: np.ndarray, first_normal: np.ndarray | None = None):
    """Unit tangents, normals and binormals (each (R,3)) along a polyline, rotation-minimising."""
    c = np.asarray(centres, dtype=np.float64)
    t = np.gradient(c, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    if first_normal is None:
        ref = np.eye(3)[int(np.argmin(np.abs(t[0])))]
        first_normal = ref
    n = np.empty_like(t)
    prev = np.asarray(first_normal, dtype=np.float64)
    for i in range(len(t)):
        v = prev - np.dot(prev, t[i]) * t[i]
        v /= np.linalg.norm(v)
        n[i] = prev = v
    b = np.cross(t, n)
    return t, n, b


def tube(centres: np.ndarray, radii: np.ndarray, sides: int, cap_top: bool = True,
         first_normal: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Tube mesh (vertices, triangles) around a polyline; ring k's vertices are k*sides..; an apex cap."""
    t, n, b = transport_frames(centres, first_normal)
    ang = 2 * math.pi * np.arange(sides) / sides
    ca, sa = np.cos(ang), np.sin(ang)
    ring = (n[:, None, :] * ca[None, :, None] + b[:, None, :] * sa[None, :, None]) * np.asarray(radii)[:, None, None]
    verts = (np.asarray(centres)[:, None, :] + ring).reshape(-1, 3)
    R = len(centres)
    i = np.arange(R - 1)[:, None] * sides
    j = np.arange(sides)[None, :]
    a, bb = i + j, i + (j + 1) % sides
    c, d = a + sides, bb + sides
    tris = np.concatenate([np.stack([a, bb, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    if cap_top:
        apex = np.asarray(centres[-1]) + t[-1] * radii[-1]
        k = len(verts)
        verts = np.vstack([verts, apex])
        top = (R - 1) * sides
        tris = np.vstack([tris, np.stack([top + np.arange(sides), top + (np.arange(sides) + 1) % sides,
                                          np.full(sides, k)], -1)])
    return verts, tris.astype(np.int32)


def height_weight(y: np.ndarray, y_base: float, height: float) -> np.ndarray:
    """Sway bend factor (h/H)^2: 0 at the stem base and below, 1 at the apex height."""
    h = np.clip((np.asarray(y, dtype=np.float64) - y_base) / height, 0.0, None)
    return np.minimum(h, 1.0) ** 2
