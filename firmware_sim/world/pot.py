"""The pot and its soil: an open tapered wall with a rim, and the soil disk below the rim.

Pot bottom at y=0 on the turntable axis. Only surfaces a camera can see are meshed (outer
wall, rim, inner wall down to the soil, soil surface): the sampled ground-truth cloud
then matches what a reconstruction can recover. The paper labels are texture on the
outer wall (see plant_texture.PotAlbedo), not geometry.
"""

from __future__ import annotations

import math

import numpy as np

from .mesh import LABEL_POT, LABEL_SOIL, MeshPart
from .plant_texture import PotAlbedo, SoilAlbedo
from .spec import PotSpec


def _grid(rings: np.ndarray, seg: int, close: bool = True) -> np.ndarray:
    """Quads between consecutive rings of `seg` vertices (ring k starts at k*seg)."""
    R = len(rings)
    i = np.arange(R - 1)[:, None] * seg
    j = np.arange(seg)[None, :]
    a, b = i + j, i + (j + 1) % seg
    c, d = a + seg, b + seg
    return np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])


def _rings(radii: np.ndarray, ys: np.ndarray, seg: int) -> np.ndarray:
    ang = 2 * math.pi * np.arange(seg) / seg
    x = radii[:, None] * np.cos(ang)[None, :]
    z = radii[:, None] * np.sin(ang)[None, :]
    y = np.broadcast_to(ys[:, None], x.shape)
    return np.stack([x, y, z], -1).reshape(-1, 3)


def soil_y(pot: PotSpec) -> float:
    return pot.height_mm - pot.soil_depth_mm


def outer_radius(pot: PotSpec, y) -> np.ndarray:
    rb, rt = pot.bottom_diameter_mm / 2, pot.top_diameter_mm / 2
    return rb + (rt - rb) * np.asarray(y, dtype=np.float64) / pot.height_mm


def build_pot(pot: PotSpec) -> tuple[MeshPart, MeshPart]:
    """(pot, soil) mesh parts."""
    seg, H, w = pot.segments, pot.height_mm, pot.wall_mm
    ys = np.linspace(0.0, H, 9)
    outer = _rings(outer_radius(pot, ys), ys, seg)
    rim_ys = np.array([H, H])
    rim = _rings(np.array([outer_radius(pot, H), outer_radius(pot, H) - w]), rim_ys, seg)
    sy = soil_y(pot)
    iys = np.linspace(H, sy, 3)
    inner = _rings(outer_radius(pot, iys) - w, iys, seg)
    verts = np.vstack([outer, rim, inner])
    tris = np.vstack([_grid(ys, seg), _grid(rim_ys, seg) + len(outer), _grid(iys, seg) + len(outer) + len(rim)])
    pot_part = MeshPart("pot", LABEL_POT, verts, tris, PotAlbedo(pot))

    r_soil = float(outer_radius(pot, sy) - w)
    n_r = 8
    radii = r_soil * np.linspace(0.0, 1.0, n_r + 1)[1:]
    sv = np.vstack([[0.0, sy, 0.0], _rings(radii, np.full(n_r, sy), seg)])
    fan = np.stack([np.zeros(seg, int), 1 + (np.arange(seg) + 1) % seg, 1 + np.arange(seg)], -1)
    st = np.vstack([fan, _grid(radii, seg) + 1])
    soil_part = MeshPart("soil", LABEL_SOIL, sv, st, SoilAlbedo(pot))
    return pot_part, soil_part
