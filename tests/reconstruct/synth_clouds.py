"""Synthetic clouds with known answers for the reconstruction tests: the simulator's true
surfaces (firmware_sim's labelled cloud) plus the calibration block, noise and outliers."""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from firmware_sim.world.labelled_cloud import sample_surface
from firmware_sim.world.population import draw_spec
from firmware_sim.world.seedling import build_seedling
from station.camera_model import rotation_y

BLOCK_SIZE = (40.0, 60.0, 30.0)
BLOCK_XZ = (95.0, 0.0)


@lru_cache(maxsize=4)
def seedling(seed: int = 3, species: str = "massoniana"):
    return build_seedling(draw_spec(seed, species))


def block_samples(n: int, rng: np.random.Generator, size=BLOCK_SIZE, centre_xz=BLOCK_XZ, yaw_deg=0.0) -> np.ndarray:
    """Uniform samples on the block's five visible faces (not its bottom), world frame."""
    w, h, d = size
    faces = [("top", w * d), ("+x", h * d), ("-x", h * d), ("+z", w * h), ("-z", w * h)]
    areas = np.array([a for _, a in faces])
    which = rng.choice(len(faces), size=n, p=areas / areas.sum())
    u, v = rng.uniform(-0.5, 0.5, n), rng.uniform(0.0, 1.0, n)
    p = np.empty((n, 3))
    for k, (name, _) in enumerate(faces):
        m = which == k
        if name == "top":
            p[m] = np.stack([u[m] * w, np.full(m.sum(), h), (v[m] - 0.5) * d], 1)
        elif name in ("+x", "-x"):
            p[m] = np.stack([np.full(m.sum(), w / 2 if name == "+x" else -w / 2), v[m] * h, u[m] * d], 1)
        else:
            p[m] = np.stack([u[m] * w, v[m] * h, np.full(m.sum(), d / 2 if name == "+z" else -d / 2)], 1)
    return p @ rotation_y(yaw_deg).T + np.array([centre_xz[0], 0.0, centre_xz[1]])


def scene_cloud(seed: int = 3, n_plant: int = 120_000, n_block: int = 15_000, noise_mm: float = 0.2,
                outliers: int = 0, rng_seed: int = 0, species: str = "massoniana"):
    """(points, colours uint8, labels (0 pot, 1 stem, 2 leaf, 3 block, 9 outlier), seedling)."""
    rng = np.random.default_rng(rng_seed)
    s = seedling(seed, species)
    ss = sample_surface(s, n_plant, rng)
    blk = block_samples(n_block, rng)
    pts = np.concatenate([ss.points, blk])
    col = np.concatenate([np.clip(ss.colours * 255, 0, 255), np.tile([200, 198, 180], (n_block, 1))]).astype(np.uint8)
    lab = np.concatenate([ss.labels, np.full(n_block, 3, np.uint8)])
    pts = pts + rng.normal(0.0, noise_mm, pts.shape)
    if outliers:
        lo, hi = pts.min(0) - 20, pts.max(0) + 20
        out = rng.uniform(lo, hi, (outliers, 3))
        pts = np.concatenate([pts, out])
        col = np.concatenate([col, rng.integers(60, 255, (outliers, 3)).astype(np.uint8)])
        lab = np.concatenate([lab, np.full(outliers, 9, np.uint8)])
    return pts, col, lab, s


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    a, b, c, d = q
    return np.array([[a * a + b * b - c * c - d * d, 2 * (b * c - a * d), 2 * (b * d + a * c)],
                     [2 * (b * c + a * d), a * a - b * b + c * c - d * d, 2 * (c * d - a * b)],
                     [2 * (b * d - a * c), 2 * (c * d + a * b), a * a - b * b - c * c + d * d]])


def camera_rings(views: int = 72):
    """The station-sim cameras' centres over one turn, in the plant frame (front, oblique)."""
    ang = np.deg2rad(np.arange(views) * 360.0 / views)
    rings = []
    for r, y in ((1150.0, 170.0), (880.0, 760.0)):
        rings.append(np.stack([r * np.sin(ang), np.full(views, y), -r * np.cos(ang)], 1))
    return rings
