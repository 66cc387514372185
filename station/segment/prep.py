"""Input checks, normalisation and the network's sampling / grouping, in numpy.

Shared by inference (onnxruntime) and training (torch): the graph itself holds only
gathers, 1x1 convolutions, pooling and interpolation, so every index it needs is made
here, before the graph (farthest point sampling, ball query as a radius-bounded k-NN,
3-NN inverse-distance interpolation weights). docs/segmentation.md describes the layout.

Normalisation depends only on the cloud's extent in the aligned frame (y up) and on the
caller's units, never on its point density: y starts at the lowest point; x and z are
centred on the middle of the bounding box of the lowest 15 % of the height (the pot, or a
bare plant's stem base: the plant's axis, where the whole cloud's box would follow the
leaves to one side); all three are divided by half the largest extent, so a seedling
spans about [-1, 1] x [0, 2] x [-1, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_POINTS = 100
# Largest extent a seedling cloud may have, in mm: smaller or larger means the units are
# wrong (metres passed as mm, or mm as metres) or the cloud is not one plant in its pot.
MIN_EXTENT_MM = 20.0
MAX_EXTENT_MM = 3000.0
BASE_FRACTION = 0.15  # of the height: the part whose box centre is the plant's axis
FEATURES = ("x", "y", "z", "r", "g", "b", "radius")  # per-point network input channels


class SegmentationInputError(ValueError):
    """The cloud cannot be segmented as given (the message says what is wrong)."""


@dataclass(frozen=True)
class Level:
    """One set-abstraction level: `m` centroids, `k` neighbours within `radius` (normalised units)."""

    m: int
    k: int
    radius: float


@dataclass(frozen=True)
class NetConfig:
    """What the graph expects: points per pass and the levels' sampling (stored in the .onnx)."""

    n_points: int = 2048
    levels: tuple[Level, ...] = (Level(512, 16, 0.05), Level(128, 16, 0.1), Level(32, 16, 0.2),
                                 Level(8, 8, 0.4))

    def to_dict(self) -> dict:
        return {"n_points": self.n_points, "levels": [[lv.m, lv.k, lv.radius] for lv in self.levels]}

    @classmethod
    def from_dict(cls, d: dict) -> "NetConfig":
        return cls(int(d["n_points"]), tuple(Level(int(m), int(k), float(r)) for m, k, r in d["levels"]))


def check_cloud(points, colours=None, units_mm: float = 1.0) -> tuple[np.ndarray, np.ndarray | None]:
    """(points in mm float64 (N,3), colours uint8 (N,3) or None), or SegmentationInputError."""
    P = np.asarray(points)
    if P.ndim != 2 or P.shape[1] != 3:
        raise SegmentationInputError(f"points: expected an (N, 3) array, got shape {P.shape}")
    if len(P) == 0:
        raise SegmentationInputError("points: the cloud has no points")
    if not np.issubdtype(P.dtype, np.number):
        raise SegmentationInputError(f"points: expected numbers, got dtype {P.dtype}")
    P = P.astype(np.float64)
    bad = ~np.isfinite(P).all(axis=1)
    if bad.any():
        raise SegmentationInputError(f"points: {int(bad.sum())} of {len(P)} points have NaN or infinite "
                                     f"coordinates (first at index {int(np.argmax(bad))})")
    if len(P) < MIN_POINTS:
        raise SegmentationInputError(f"points: {len(P)} points is too few to segment (need at least {MIN_POINTS})")
    if not (np.isfinite(units_mm) and units_mm > 0):
        raise SegmentationInputError(f"units_mm: expected a positive number of mm per unit, got {units_mm!r}")
    P = P * float(units_mm)
    extent = float((P.max(axis=0) - P.min(axis=0)).max())
    if not MIN_EXTENT_MM <= extent <= MAX_EXTENT_MM:
        raise SegmentationInputError(
            f"points: the cloud is {extent:.4g} mm across (with units_mm={units_mm:g}); a seedling in its pot "
            f"is {MIN_EXTENT_MM:g}-{MAX_EXTENT_MM:g} mm: pass units_mm (1000 for metres) or check the cloud")
    C = None
    if colours is not None:
        C = np.asarray(colours)
        if C.shape != P.shape:
            raise SegmentationInputError(f"colours: expected shape {P.shape} like the points, got {C.shape}")
        if np.issubdtype(C.dtype, np.floating):
            if not np.isfinite(C).all():
                raise SegmentationInputError("colours: NaN or infinite values")
            if C.max(initial=0) <= 1.0:  # 0..1 floats, as open3d and the world's sampler give them
                C = C * 255.0
        C = np.clip(np.round(C), 0, 255).astype(np.uint8)
    return P, C


@dataclass(frozen=True)
class Frame:
    """How mm map to network units: (p - origin) / scale."""

    origin: np.ndarray  # (3,) mm
    scale: float  # mm per network unit

    def to_dict(self) -> dict:
        return {"origin_mm": [round(float(v), 3) for v in self.origin], "scale_mm": round(self.scale, 3)}


def frame_of(points_mm: np.ndarray) -> Frame:
    """The density-independent normalisation of a cloud (module docstring)."""
    lo, hi = points_mm.min(axis=0), points_mm.max(axis=0)
    base = points_mm[points_mm[:, 1] <= lo[1] + BASE_FRACTION * (hi[1] - lo[1])]
    blo, bhi = base.min(axis=0), base.max(axis=0)
    origin = np.array([(blo[0] + bhi[0]) / 2, lo[1], (blo[2] + bhi[2]) / 2])
    return Frame(origin, float(max((hi - lo).max() / 2, 1e-9)))


def features(xyz_n: np.ndarray, colours: np.ndarray | None) -> np.ndarray:
    """(N, 7) float32 network input: normalised xyz, colour in [-0.5, 0.5] (0 when absent),
    distance to the vertical axis (frame_of's centre)."""
    n = len(xyz_n)
    rgb = np.zeros((n, 3)) if colours is None else np.asarray(colours, np.float64) / 255.0 - 0.5
    radius = np.hypot(xyz_n[:, 0], xyz_n[:, 2])[:, None]
    return np.concatenate([xyz_n, rgb, radius], axis=1).astype(np.float32)


def farthest_point_sample(xyz: np.ndarray, m: int, start=0) -> np.ndarray:
    """Indices (B, m) of `m` points by farthest point sampling in each of B clouds
    xyz (B, n, 3), from `start` (an int or one per cloud); a single (n, 3) cloud gives (m,)."""
    single = xyz.ndim == 2
    X = xyz[None] if single else xyz
    B, n, _ = X.shape
    cx, cy, cz = (np.ascontiguousarray(X[:, :, j], dtype=np.float32) for j in range(3))
    idx = np.empty((B, m), dtype=np.int64)
    d = np.full((B, n), np.inf, dtype=np.float32)
    cur = np.broadcast_to(np.asarray(start, dtype=np.int64), (B,)).copy()
    rows = np.arange(B)
    t = np.empty((B, n), dtype=np.float32)
    acc = np.empty((B, n), dtype=np.float32)
    for i in range(m):
        idx[:, i] = cur
        np.subtract(cx, cx[rows, cur][:, None], out=t)
        np.multiply(t, t, out=acc)
        np.subtract(cy, cy[rows, cur][:, None], out=t)
        acc += t * t
        np.subtract(cz, cz[rows, cur][:, None], out=t)
        acc += t * t
        np.minimum(d, acc, out=d)
        cur = d.argmax(axis=1)
    return idx[0] if single else idx


# Passes of a batch are moved this far apart along x (normalised units) so that one k-d
# tree serves the whole batch without a neighbour ever crossing from one pass to another.
_PASS_GAP = 1000.0


def _batched(X: np.ndarray) -> np.ndarray:
    B, n, _ = X.shape
    off = np.zeros((B, 1, 3))
    off[:, 0, 0] = np.arange(B) * _PASS_GAP
    return (X + off).reshape(B * n, 3)


def ball_group(src: np.ndarray, centres: np.ndarray, k: int, radius: float) -> np.ndarray:
    """(B, M, k) indices into each src (B, n, 3) of up to k nearest points within `radius`
    of each centre (B, M, 3); missing slots repeat the nearest (the ball query of
    PointNet++, bounded in space, so its reach does not depend on the sampling density)."""
    from scipy.spatial import cKDTree

    B, n, _ = src.shape
    M = centres.shape[1]
    k_eff = min(k, n)
    d, i = cKDTree(_batched(src)).query(_batched(centres), k=k_eff, distance_upper_bound=radius)
    i = np.asarray(i).reshape(B * M, k_eff)
    d = np.asarray(d).reshape(B * M, k_eff)
    miss = ~np.isfinite(d)
    if miss[:, 0].any():
        raise ValueError("ball_group: a centre with no source point in range (centres must come from src)")
    i = np.where(miss, i[:, :1], i) - (np.arange(B) * n).repeat(M)[:, None]
    if k_eff < k:
        i = np.concatenate([i, np.repeat(i[:, :1], k - k_eff, axis=1)], axis=1)
    return i.reshape(B, M, k).astype(np.int64)


def interp3(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(idx (..., len(dst), 3) into src, weights likewise): inverse-distance 3-NN, for one
    cloud (src (n, 3), dst (m, 3)) or a batch (src (B, n, 3), dst (B, m, 3), n >= 3)."""
    from scipy.spatial import cKDTree

    if src.ndim == 2:
        k = min(3, len(src))
        d, i = cKDTree(src).query(dst, k=k)
        d, i = np.asarray(d).reshape(len(dst), k), np.asarray(i).reshape(len(dst), k)
        if k < 3:
            d = np.concatenate([d, np.repeat(d[:, :1], 3 - k, axis=1)], axis=1)
            i = np.concatenate([i, np.repeat(i[:, :1], 3 - k, axis=1)], axis=1)
    else:
        B, n, _ = src.shape
        m = dst.shape[1]
        if n < 3:
            raise ValueError(f"interp3: need at least 3 source points per pass, got {n}")
        d, i = cKDTree(_batched(src)).query(_batched(dst), k=3)
        i = (i - (np.arange(B) * n).repeat(m)[:, None]).reshape(B, m, 3)
        d = d.reshape(B, m, 3)
    w = 1.0 / (d + 1e-8)
    w /= w.sum(axis=-1, keepdims=True)
    return i.astype(np.int64), w.astype(np.float32)


def graph_inputs(xyz_n: np.ndarray, feats: np.ndarray, cfg: NetConfig, start=0) -> dict[str, np.ndarray]:
    """The graph's inputs for a batch of passes, xyz_n (B, N, 3) and feats (B, N, C) with
    N = cfg.n_points (a single pass without the batch axis gives arrays without it):
    feat (B, N, C), xyz (B, N, 3), and per level l: idx{l} (B, M_l) centroid indices into
    level l-1, grp{l} (B, M_l, K_l) neighbour indices into level l-1, nn{l} / w{l}
    (B, M_{l-1}, 3) the interpolation from level l back to level l-1."""
    single = xyz_n.ndim == 2
    X = xyz_n[None] if single else xyz_n
    F = feats[None] if single else feats
    assert X.shape[1] == cfg.n_points, (X.shape, cfg.n_points)
    out = {"feat": F.astype(np.float32), "xyz": X.astype(np.float32)}
    prev = X.astype(np.float64)
    rows = np.arange(len(X))[:, None]
    for li, lv in enumerate(cfg.levels, start=1):
        idx = farthest_point_sample(prev, lv.m, start if li == 1 else 0)
        cen = prev[rows, idx]
        out[f"idx{li}"] = idx
        out[f"grp{li}"] = ball_group(prev, cen, lv.k, lv.radius)
        out[f"nn{li}"], out[f"w{li}"] = interp3(cen, prev)
        prev = cen
    return {k: v[0] for k, v in out.items()} if single else out


def input_names(cfg: NetConfig) -> list[str]:
    names = ["feat", "xyz"]
    for li in range(1, len(cfg.levels) + 1):
        names += [f"idx{li}", f"grp{li}", f"nn{li}", f"w{li}"]
    return names


