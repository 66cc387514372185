"""Ray casting of analytic scenes for the reconstruction tests (test helper): every pixel's
ray of a pinhole camera, and where rays meet a vertical cylinder."""

from __future__ import annotations

import numpy as np


def pixel_rays(model) -> tuple[np.ndarray, np.ndarray]:
    """(origin (3,), unit directions (H*W, 3) in the world, row-major) of a pinhole CameraModel."""
    i = model.intrinsics
    u, v = np.meshgrid(np.arange(i.width), np.arange(i.height))
    d = np.stack([(u - i.cx) / i.fx, (v - i.cy) / i.fy, np.ones_like(u, float)], -1).reshape(-1, 3) @ model.pose.R
    return model.pose.center, d / np.linalg.norm(d, axis=1, keepdims=True)


def vertical_cylinder_roots(o: np.ndarray, d: np.ndarray, centre_xz, r: float):
    """Where rays o + t d meet the infinite vertical cylinder |(x, z) - centre_xz| = r:
    (hit (N,) bool, t of the near wall, t of the far wall; inf where missed)."""
    ox, oz = o[0] - centre_xz[0], o[2] - centre_xz[1]
    a = d[:, 0] ** 2 + d[:, 2] ** 2
    b = 2 * (ox * d[:, 0] + oz * d[:, 2])
    q = ox * ox + oz * oz - r * r
    disc = b * b - 4 * a * q
    ok = disc >= 0
    s = np.sqrt(np.where(ok, disc, 0))
    return ok, np.where(ok, (-b - s) / (2 * a), np.inf), np.where(ok, (-b + s) / (2 * a), np.inf)
