"""Pine needles in fascicles, and the side branches that carry them.

A needle is two crossed thin strips (visible from any side at a few triangles each),
tapering to the tip and sagging by `droop`. Fascicles are placed by arc-length fraction
along the stem, crowded towards the apex by `clustering`, spiralling at the golden
angle with jitter; the apical ones point upwards into the terminal tuft. Every needle
vertex carries the sway weight of its attachment point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .spec import BranchSpec, NeedleSpec
from .stem import StemAxis, transport_frames, tube

GOLDEN_DEG = 137.50776


@dataclass
class NeedleMesh:
    vertices: np.ndarray
    triangles: np.ndarray
    tri_colours: np.ndarray  # (M,3)
    attach_index: np.ndarray  # (N,) needle index per vertex
    count: int


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def needle_strips(bases: np.ndarray, dirs: np.ndarray, lengths: np.ndarray, width: float, droop: float,
                  segments: int) -> tuple[np.ndarray, np.ndarray]:
    """Crossed-strip needles: vertices (n*2*2*(S+1), 3) grouped per needle, triangles (n*4*S, 3)."""
    n, S = len(bases), segments
    s = np.linspace(0.0, 1.0, S + 1)
    sag = np.array([0.0, -1.0, 0.0])
    mid = bases[:, None, :] + (lengths[:, None] * s[None, :])[..., None] * dirs[:, None, :] \
        + (droop * lengths[:, None] * s[None, :] ** 2)[..., None] * sag
    tang = _unit(np.gradient(mid, axis=1))
    side = np.cross(tang, np.array([0.0, 1.0, 0.0]))
    bad = np.linalg.norm(side, axis=-1) < 1e-6
    side[bad] = np.array([1.0, 0.0, 0.0])
    w1 = _unit(side)
    w2 = _unit(np.cross(tang, w1))
    half = 0.5 * width * (1.0 - 0.8 * s)[None, :, None]
    strips = []
    for w in (w1, w2):
        strips.append(np.stack([mid - half * w, mid + half * w], axis=2))  # (n, S+1, 2, 3)
    verts = np.stack(strips, axis=1).reshape(n, 2 * (S + 1) * 2, 3)
    tri = []
    for strip in range(2):
        o = strip * (S + 1) * 2
        k = np.arange(S)
        a, b, c, d = o + 2 * k, o + 2 * k + 1, o + 2 * k + 2, o + 2 * k + 3
        tri.append(np.stack([a, b, d], -1))
        tri.append(np.stack([a, d, c], -1))
    tri = np.concatenate(tri)  # (4S, 3) per needle
    per = verts.shape[1]
    tris = (tri[None, :, :] + (np.arange(n) * per)[:, None, None]).reshape(-1, 3)
    return verts.reshape(-1, 3), tris.astype(np.int32)


def place_fascicles(rng: np.random.Generator, axis_pts: np.ndarray, axis_tan: np.ndarray, radii: np.ndarray,
                    fractions: np.ndarray, spec: NeedleSpec, apex_tuft: bool):
    """Needle bases, directions and lengths for fascicles at the given points of a stem or branch."""
    nf = len(fractions)
    k = spec.per_fascicle
    phi0 = np.radians(GOLDEN_DEG * np.arange(nf) + rng.normal(0.0, 12.0, nf))
    ref = np.where(np.abs(axis_tan[:, :1]) < 0.9, np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    nrm = _unit(ref - (ref * axis_tan).sum(-1, keepdims=True) * axis_tan)
    bin_ = np.cross(axis_tan, nrm)
    bases, dirs = [], []
    for j in range(k):
        phi = phi0 + (2 * math.pi * j / k) * 0.25 + rng.normal(0.0, 0.25, nf)
        alpha = np.radians(np.clip(rng.normal(spec.angle_deg, spec.angle_sd_deg, nf), 3.0, 150.0))
        if apex_tuft:
            tuft = np.clip((fractions - 0.9) / 0.1, 0.0, 1.0)
            alpha = alpha * (1.0 - 0.65 * tuft)
        radial = np.cos(phi)[:, None] * nrm + np.sin(phi)[:, None] * bin_
        bases.append(axis_pts + radial * radii[:, None] * 0.9)
        dirs.append(_unit(np.cos(alpha)[:, None] * axis_tan + np.sin(alpha)[:, None] * radial))
    bases = np.stack(bases, 1).reshape(-1, 3)
    dirs = np.stack(dirs, 1).reshape(-1, 3)
    lengths = np.clip(rng.normal(spec.length_mm, spec.length_sd_mm, nf * k), 0.3 * spec.length_mm,
                      2.0 * spec.length_mm)
    return bases, dirs, lengths


def fascicle_fractions(rng: np.random.Generator, count: int, start: float, clustering: float) -> np.ndarray:
    """Arc-length fractions of fascicles, denser towards 1 when clustering > 1, sorted upwards."""
    r = rng.uniform(0.0, 1.0, count)
    return np.sort(1.0 - (1.0 - start) * r**clustering)


def build_needles(rng: np.random.Generator, bases, dirs, lengths, spec: NeedleSpec) -> NeedleMesh:
    verts, tris = needle_strips(bases, dirs, lengths, spec.width_mm, spec.droop, spec.segments)
    n = len(bases)
    per_v, per_t = len(verts) // max(n, 1), len(tris) // max(n, 1)
    col = np.clip(np.asarray(spec.colour)[None, :] + rng.normal(0.0, spec.colour_jitter, (n, 3)), 0, 1)
    return NeedleMesh(verts, tris, np.repeat(col, per_t, axis=0), np.repeat(np.arange(n), per_v), n)


@dataclass
class BranchMesh:
    vertices: np.ndarray
    triangles: np.ndarray
    attach_fraction: float
    centres: np.ndarray
    radii: np.ndarray


def build_branch(axis: StemAxis, br: BranchSpec, sides: int) -> BranchMesh:
    """A gently upward-curving tapered tube leaving the stem at `position_fraction`."""
    p, t, r = axis.at_fraction([br.position_fraction])
    p, t, r = p[0], t[0], r[0]
    a = math.radians(br.azimuth_deg)
    out = np.array([math.cos(a), 0.0, math.sin(a)])
    out = _unit(out - np.dot(out, t) * t)
    n_seg = max(4, int(math.ceil(br.length_mm / 3.0)))
    s = np.linspace(0.0, 1.0, n_seg + 1)
    alpha0 = math.radians(br.angle_deg)
    alpha = alpha0 - 0.35 * alpha0 * s  # bends upwards towards its tip
    step = br.length_mm / n_seg
    d = np.cos(alpha)[:, None] * t + np.sin(alpha)[:, None] * out
    centres = p + np.vstack([np.zeros(3), np.cumsum(d[1:] * step, axis=0)])
    d0 = min(br.diameter_mm, 2 * r * 0.9)
    radii = 0.5 * d0 * (1.0 - 0.6 * s)
    v, tri = tube(centres, radii, max(4, sides // 2), cap_top=True)
    return BranchMesh(v, tri, br.position_fraction, centres, radii)


def branch_fascicles(rng: np.random.Generator, branch: BranchMesh, br: BranchSpec, spec: NeedleSpec):
    """Bases, directions, lengths of needles on a branch (shorter, along its outer 70%)."""
    f = np.sort(rng.uniform(0.3, 1.0, br.fascicles))
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(branch.centres, axis=0), axis=1))])
    s = f * arc[-1]
    pts = np.stack([np.interp(s, arc, branch.centres[:, k]) for k in range(3)], axis=1)
    tan, _, _ = transport_frames(branch.centres)
    seg = np.clip(np.searchsorted(arc, s) - 1, 0, len(arc) - 1)
    return place_fascicles(rng, pts, tan[seg], np.interp(s, arc, branch.radii), f, spec, apex_tuft=False)
