"""Procedural albedos of the seedling's parts: printed pot labels, soil grain, bark, needles, leaves.

Each albedo is a small callable object `(rest points (K,3), triangle ids (K,)) -> (K,3) RGB`
evaluated at REST-frame points, so the texture stays glued to a swaying stem. They are
deterministic (integer hashing, no global random state) and vectorised: the renderer
calls them once per frame with every hit pixel. Feature matchers need texture: the
labels carry sharp text-like print, the soil carries grain and perlite specks.
"""

from __future__ import annotations

import math

import numpy as np

from firmware_sim import render_kernel as _kernel

def _hash_seed(shape, seed: int) -> np.ndarray:
    return np.full(shape, (seed * 0x9E3779B1 + 0x85EBCA6B) & 0xFFFFFFFF, dtype=np.uint32)


def _hash_mix(h: np.ndarray, a, k: int) -> np.ndarray:
    """One round of `hash_unit`: fold integer coordinate k (array a) into the state h (a new array)."""
    h = h ^ np.asarray(a).astype(np.int64).astype(np.uint32) * np.uint32((0x27D4EB2F + 0x1000193 * k) & 0xFFFFFFFF)
    h *= np.uint32(0x85EBCA6B)
    h ^= h >> np.uint32(13)
    h *= np.uint32(0xC2B2AE35)
    h ^= h >> np.uint32(16)
    return h


def hash_unit(*ints: np.ndarray, seed: int = 0) -> np.ndarray:
    """Deterministic hash of integer lattice coordinates to floats in [0, 1) (the compiled
    loop of `firmware_sim.render_kernel`; `hash_unit_numpy` is its definition)."""
    shape = np.broadcast(*ints).shape
    cols = np.stack([np.broadcast_to(np.asarray(a).astype(np.int64), shape).ravel() for a in ints], axis=1)
    return _kernel.hash_unit(cols, int(seed)).reshape(shape)


def hash_unit_numpy(*ints: np.ndarray, seed: int = 0) -> np.ndarray:
    """Deterministic hash of integer lattice coordinates to floats in [0, 1).

    In uint32 arithmetic (wrapping = the low 32 bits of the uint64 products it was first
    written with: the same values at half the memory traffic; the renderer's hot path).
    An integer is taken by its low 32 bits (two's complement)."""
    h = _hash_seed(np.broadcast(*ints).shape, seed)
    for k, a in enumerate(ints):
        h = _hash_mix(h, a, k)
    return h.astype(np.float64) / 4294967296.0


def value_noise(p: np.ndarray, scale: float, seed: int = 0) -> np.ndarray:
    """Smooth noise in [0, 1) over 2-D or 3-D points, features about `scale` apart (the
    compiled loop of `firmware_sim.render_kernel`; `value_noise_numpy` is its definition)."""
    q = np.ascontiguousarray(p, dtype=np.float64)
    if q.ndim != 2 or not 1 <= q.shape[1] <= 3:
        raise ValueError(f"value_noise: points must be (n, 1..3), got {q.shape}")
    return _kernel.value_noise(q, float(scale), int(seed))


def value_noise_numpy(p: np.ndarray, scale: float, seed: int = 0) -> np.ndarray:
    """Smooth noise in [0, 1) over 2-D or 3-D points, features about `scale` apart.

    The lattice hashes of the 2^dim corners share their leading rounds (corners that
    agree in the first coordinates have the same partial state): 14 rounds in 3-D
    instead of 24, the same values as hashing every corner on its own."""
    q = np.asarray(p, dtype=np.float64) / scale
    i0 = np.floor(q)
    f = q - i0
    f = f * f * (3 - 2 * f)
    i0 = i0.astype(np.int64)
    dim = q.shape[1]
    states = {(): _hash_seed(len(q), seed)}
    for d in range(dim):
        states = {offs + (o,): _hash_mix(h, i0[:, d] + o, d) for offs, h in states.items() for o in (0, 1)}
    out = np.zeros(len(q))
    for corner in range(1 << dim):
        offs = tuple((corner >> d) & 1 for d in range(dim))
        w = np.ones(len(q))
        for d, o in enumerate(offs):
            w *= f[:, d] if o else 1 - f[:, d]
        out += w * (states[offs].astype(np.float64) / 4294967296.0)
    return out


def _rgb(c) -> np.ndarray:
    return np.asarray(c, dtype=np.float64)


class PotAlbedo:
    """Pot plastic with paper labels printed with barcode stripes and text-like glyph rows."""

    def __init__(self, pot) -> None:
        self.colour = _rgb(pot.colour)
        self.rb, self.rt, self.h = pot.bottom_diameter_mm / 2, pot.top_diameter_mm / 2, pot.height_mm
        self.wall = pot.wall_mm
        self.labels = list(pot.labels)

    def outer_radius(self, y: np.ndarray) -> np.ndarray:
        return self.rb + (self.rt - self.rb) * np.clip(y / self.h, 0, 1)

    def __call__(self, points: np.ndarray, tri_ids: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)
        out = np.tile(self.colour, (len(p), 1)) * (0.85 + 0.3 * value_noise(p, 3.0, seed=11))[:, None]
        y = p[:, 1]
        r = np.hypot(p[:, 0], p[:, 2])
        outer = np.flatnonzero(r > self.outer_radius(y) - 0.5 * self.wall)
        y = y[outer]
        # a label's band of heights first, then its azimuths there alone (the same values
        # point by point as over all points; most hits are on no label)
        for lab in self.labels:
            v = lab.centre_height_mm + lab.height_mm / 2 - y  # 0..height, top down
            band = np.flatnonzero((v >= 0) & (v <= lab.height_mm))
            yb, vb = y[band], v[band]
            az = np.degrees(np.arctan2(p[outer[band], 2], p[outer[band], 0]))
            d = (az - lab.azimuth_deg + 180.0) % 360.0 - 180.0
            u = np.radians(d) * self.outer_radius(yb) + lab.width_mm / 2  # 0..width along the wall
            inside = (u >= 0) & (u <= lab.width_mm)
            if not inside.any():
                continue
            ink = self._print(u[inside], vb[inside], lab)
            paper, inkc = _rgb(lab.paper_colour), _rgb(lab.ink_colour)
            out[outer[band[inside]]] = paper[None, :] * (1 - ink[:, None]) + inkc[None, :] * ink[:, None]
        return np.clip(out, 0, 1)

    @staticmethod
    def _print(u: np.ndarray, v: np.ndarray, lab) -> np.ndarray:
        """Ink coverage 0/1 at label coordinates (mm): a barcode band, then rows of glyphs."""
        margin = 1.5
        ink = np.zeros(len(u))
        inner = (u > margin) & (u < lab.width_mm - margin) & (v > margin) & (v < lab.height_mm - margin)
        band = max(3.0, 0.25 * lab.height_mm)
        bar = inner & (v < margin + band)
        col = np.floor((u - margin) / 0.45).astype(np.int64)
        ink[bar] = (hash_unit(col[bar], seed=lab.pattern_seed) > 0.45).astype(float)
        text = inner & (v >= margin + band + 1.0)
        vt = v - (margin + band + 1.0)
        line_pitch, glyph_h = 2.6, 1.8
        row = np.floor(vt / line_pitch).astype(np.int64)
        in_line = (vt - row * line_pitch) < glyph_h
        gw = 1.3
        gcol = np.floor((u - margin) / gw).astype(np.int64)
        word = hash_unit(row, gcol // 5, seed=lab.pattern_seed + 7) > 0.2  # gaps between words
        space = (gcol % 5 == 4) | ~word
        # a 3x4 bit glyph per character cell
        gx = np.clip(np.floor(((u - margin) - gcol * gw) / gw * 3.0), 0, 2).astype(np.int64)
        gy = np.clip(np.floor((vt - row * line_pitch) / glyph_h * 4.0), 0, 3).astype(np.int64)
        bit = hash_unit(row, gcol, gx + 3 * gy, seed=lab.pattern_seed + 13) > 0.5
        glyph_margin = ((u - margin) - gcol * gw) < 0.85 * gw
        ink[text] = (in_line & ~space & bit & glyph_margin)[text].astype(float)
        return ink


class SoilAlbedo:
    """Potting soil: mottled brown grain with scattered pale perlite specks."""

    def __init__(self, pot) -> None:
        self.colour = _rgb(pot.soil_colour)
        self.grain = pot.grain_mm

    def __call__(self, points: np.ndarray, tri_ids: np.ndarray) -> np.ndarray:
        xz = np.asarray(points, dtype=np.float64)[:, [0, 2]]
        g = self.grain
        n = 0.55 * value_noise(xz, g, seed=21) + 0.3 * value_noise(xz, 0.4 * g, seed=22) + 0.15 * value_noise(
            xz, 4 * g, seed=23)
        out = self.colour[None, :] * (0.45 + 1.1 * n)[:, None]
        cell = np.floor(xz / (1.7 * g)).astype(np.int64)
        speck = hash_unit(cell[:, 0], cell[:, 1], seed=24) > 0.965
        local = xz / (1.7 * g) - cell - 0.5
        speck &= (local**2).sum(axis=1) < 0.12
        out[speck] = np.array([0.86, 0.85, 0.80])
        return np.clip(out, 0, 1)


class BarkAlbedo:
    """Bark: woody brown at the base fading to green at the apex, with fine stripes along the stem."""

    def __init__(self, stem, axis: np.ndarray) -> None:
        self.base, self.top = _rgb(stem.bark_colour_base), _rgb(stem.bark_colour_top)
        self.stripes = stem.stripe_count
        self.axis = np.asarray(axis, dtype=np.float64)  # ring centres, y increasing

    def __call__(self, points: np.ndarray, tri_ids: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)
        ax = self.axis
        y0, y1 = ax[0, 1], ax[-1, 1]
        frac = np.clip((p[:, 1] - y0) / max(y1 - y0, 1e-9), 0, 1)
        cx = np.interp(p[:, 1], ax[:, 1], ax[:, 0])
        cz = np.interp(p[:, 1], ax[:, 1], ax[:, 2])
        theta = np.arctan2(p[:, 2] - cz, p[:, 0] - cx)
        t = np.sqrt(frac)[:, None]
        col = self.base[None, :] * (1 - t) + self.top[None, :] * t
        wobble = 2.0 * value_noise(np.stack([p[:, 1], theta * 3.0], axis=1), 6.0, seed=31)
        stripe = 0.5 + 0.5 * np.sin(self.stripes * theta + wobble)
        shade = 0.82 + 0.22 * stripe + 0.12 * (value_noise(p, 0.8, seed=32) - 0.5)
        return np.clip(col * shade[:, None], 0, 1)


class PerTriangleAlbedo:
    """One colour per triangle (needles, branches), lightly mottled in space."""

    def __init__(self, tri_colours: np.ndarray, mottle_mm: float = 1.5, amount: float = 0.15) -> None:
        self.colours = np.asarray(tri_colours, dtype=np.float64)
        self.mottle, self.amount = mottle_mm, amount

    def __call__(self, points: np.ndarray, tri_ids: np.ndarray) -> np.ndarray:
        c = self.colours[np.asarray(tri_ids, dtype=np.int64)]
        n = value_noise(np.asarray(points, dtype=np.float64), self.mottle, seed=41) - 0.5
        return np.clip(c * (1 + 2 * self.amount * n)[:, None], 0, 1)


class LeafAlbedo:
    """A strap leaf: its own green, a pale midrib and faint parallel veins."""

    def __init__(self, colour, mid: np.ndarray, across: np.ndarray, vein_pitch_mm: float = 0.9) -> None:
        self.colour = _rgb(colour)
        self.mid = np.asarray(mid, dtype=np.float64)  # (M,3) a midrib point per triangle
        self.across = np.asarray(across, dtype=np.float64)  # (M,3) unit across-leaf direction per triangle
        self.pitch = vein_pitch_mm

    def __call__(self, points: np.ndarray, tri_ids: np.ndarray) -> np.ndarray:
        t = np.asarray(tri_ids, dtype=np.int64)
        d = np.abs(((np.asarray(points, dtype=np.float64) - self.mid[t]) * self.across[t]).sum(axis=1))
        shade = 0.94 + 0.06 * np.cos(2 * math.pi * d / self.pitch)
        out = self.colour[None, :] * shade[:, None]
        rib = d < 0.5
        out[rib] = out[rib] * 0.6 + 0.4 * np.array([0.75, 0.85, 0.55])
        return np.clip(out, 0, 1)
