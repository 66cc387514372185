"""One-sided leaf area from a noisy, unevenly sampled, partly holed surface sample.

Why not a hull: a convex hull or alpha shape of a patch measures the volume's skin, so a
curled or sparse leaf comes out too large. Here the area is that of a local surface
triangulation: each point is first moved onto the plane fitted to its neighbours (one
step of moving least squares, which takes the noise out of the normal direction), then
robust-laplacian's point-cloud Laplacian gives every point its mass, a third of the area
of the triangles around it in the Delaunay triangulation of its neighbours on their
tangent plane (30 neighbours: with fewer, the local triangulations miss triangles and
the sum falls short). That area follows the surface (curling costs nothing), adapts to the
local spacing (uneven sampling) and spans gaps smaller than the neighbourhood (holes).
A point on the leaf's outer edge has triangles on one side only, and nothing covers the
strip between the outermost samples and the true edge; so every point on or next to
an edge (its neighbours, seen on the tangent plane, leave an angular gap over 150
degrees) gets the mean area of the nearby points that are not. Sampling is treated as a
local density: N points at one per cell cover N cells, whether or not the last row's
cells were triangulated. Holes wider than a neighbourhood stay uncounted (missing data
lowers the area by about the hole's area).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np


@dataclass
class LeafArea:
    area: float  # mm^2, with the edge correction
    area_uncorrected: float  # mm^2, the plain sum of point areas
    points: int
    edge_points: int

    @property
    def uncertainty(self) -> float:
        """Half the edge correction: the part of the answer that rests on the edge model."""
        return 0.5 * abs(self.area - self.area_uncorrected)


def _frames(points: np.ndarray, nbr: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per point: neighbourhood centroid, unit normal (smallest PCA axis), and a tangent axis."""
    Q = points[nbr]
    c = Q.mean(axis=1)
    C = np.einsum("nki,nkj->nij", Q - c[:, None], Q - c[:, None])
    _, V = np.linalg.eigh(C)
    return c, V[:, :, 0], V[:, :, 2]


def mls_project(points: np.ndarray, k: int = 16) -> np.ndarray:
    """Each point moved onto the plane of its k nearest neighbours (noise out of the normal)."""
    from scipy.spatial import cKDTree

    k = min(k, len(points))
    _, nbr = cKDTree(points).query(points, k=k)
    c, n, _ = _frames(points, nbr)
    d = np.einsum("ni,ni->n", points - c, n)
    return points - d[:, None] * n


def edge_points(points: np.ndarray, k: int = 16, gap_deg: float = 150.0) -> np.ndarray:
    """Points whose neighbours, seen on the local tangent plane, leave an angular gap > gap_deg."""
    from scipy.spatial import cKDTree

    k = min(k + 1, len(points))
    _, nbr = cKDTree(points).query(points, k=k)
    _, n, e1 = _frames(points, nbr)
    e2 = np.cross(n, e1)
    d = points[nbr[:, 1:]] - points[:, None]
    ang = np.sort(np.arctan2(np.einsum("nki,ni->nk", d, e2), np.einsum("nki,ni->nk", d, e1)), axis=1)
    gaps = np.diff(np.concatenate([ang, ang[:, :1] + 2 * np.pi], axis=1), axis=1)
    return gaps.max(axis=1) > np.radians(gap_deg)


def leaf_area(points: np.ndarray, n_neighbors: int = 30, smooth_k: int = 16) -> LeafArea:
    """One-sided area of one leaf's (or one surface patch's) samples, mm^2 for mm input."""
    import robust_laplacian
    from scipy.spatial import cKDTree

    P = np.asarray(points, dtype=np.float64)
    if len(P) < 8:
        return LeafArea(0.0, 0.0, len(P), len(P))
    P = np.unique(P, axis=0)
    Pm = mls_project(P, smooth_k)
    # a grid-like sample (voxel centres) has co-circular neighbours whose local Delaunay
    # triangulations disagree and overlap; a jitter of 1 % of the spacing settles them
    d1, _ = cKDTree(Pm).query(Pm, k=2)
    Pm = Pm + np.random.default_rng(0).normal(0, 0.01 * float(np.median(d1[:, 1])), Pm.shape)
    _, M = robust_laplacian.point_cloud_laplacian(Pm, mollify_factor=1e-5, n_neighbors=min(n_neighbors, len(Pm) - 1))
    a = np.asarray(M.diagonal(), dtype=np.float64)
    edge = edge_points(Pm)
    _, nbr = cKDTree(Pm).query(Pm, k=min(13, len(Pm)))
    near_edge = edge | edge[nbr[:, 1:7]].any(axis=1)
    pool = np.where(near_edge[nbr], np.nan, a[nbr])
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        local = np.nanmean(pool, axis=1)  # all-NaN rows take the fallback below
    fallback = float(a[~near_edge].mean()) if (~near_edge).any() else float(np.median(a))
    corrected = a.copy()
    corrected[near_edge] = np.where(np.isfinite(local), local, fallback)[near_edge]
    return LeafArea(float(corrected.sum()), float(a.sum()), int(len(P)), int(edge.sum()))


def separate_leaves(points: np.ndarray, link_mm: float, min_points: int = 30,
                    stem: np.ndarray | None = None, collar_mm: float = 4.0) -> np.ndarray:
    """A leaf index per point (0, 1, ... by size; -1 for fragments under min_points): the
    connected components of the graph linking leaf points closer than link_mm. Leaves meet
    at the stem, so the points within collar_mm of a stem point are left out of the graph
    and then given the leaf of their nearest linked point."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    n = len(points)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    core = np.ones(n, bool)
    if stem is not None and len(stem):
        d, _ = cKDTree(stem).query(points, distance_upper_bound=collar_mm)
        core = ~np.isfinite(d)
        if core.sum() < min_points:
            core[:] = True
    C = points[core]
    pairs = cKDTree(C).query_pairs(link_mm, output_type="ndarray")
    G = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(C), len(C)))
    _, comp = connected_components(G, directed=False)
    sizes = np.bincount(comp)
    order = np.argsort(-sizes)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    lab_core = rank[comp]
    lab_core[sizes[comp] < min_points] = -1
    out = np.full(n, -1, dtype=np.int64)
    out[core] = lab_core
    if (~core).any():
        good = lab_core >= 0
        if good.any():
            _, j = cKDTree(C[good]).query(points[~core])
            out[~core] = lab_core[good][j]
    return out
