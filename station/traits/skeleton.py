"""Stem skeleton: Laplacian contraction, the seed's ordering, its multi-iteration plane refinement.

shared/seeds/000 sections 2.5-2.6. Contraction (Cao et al. 2010) pulls the stem points
onto their medial curve by solving min |W_L L X'|^2 + |W_H (X' - X)|^2 repeatedly, L the
point-cloud Laplacian of robust-laplacian (a maintained intrinsic-Delaunay Laplacian;
cotangent weights are dimensionless, so the contraction does not depend on the units).
The contracted points are pooled into raw skeleton points; since branches are labelled
stem too, the main stem is the path from the lowest point through the skeleton
points' minimum spanning tree to the highest one, and its points are put in order by the seed's
nearest-neighbour sort from the lowest-y point. The refinement then walks that polyline:
each pair of consecutive points defines a normal, the two planes through them bound a
slice of stem points, and the new skeleton point is the slice's geometric median (moved
to the centre of the ring when the slice is one: see slice_centre); the new polyline
guides the next iteration.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


SMOOTH_PASSES = 2  # [1 2 1]/4 passes over each iteration's medians


class SkeletonError(ValueError):
    """The stem cannot be skeletonised (too few points, too short, broken); says why."""


@dataclass
class Skeleton:
    raw: np.ndarray  # (n,3) ordered raw skeleton points (contraction, main path, NN sort)
    refined: np.ndarray  # (m,3) refined skeleton points, base first
    contracted: np.ndarray  # (N,3) the contracted stem points
    radius_limit_mm: float  # slices keep stem points within this distance of the guide
    iterations: list[float] = field(default_factory=list)  # refined length after each iteration
    gaps: list[dict] = field(default_factory=list)  # empty stretches met while walking
    info: dict = field(default_factory=dict)

    @property
    def raw_length(self) -> float:
        return polyline_length(self.raw)

    @property
    def refined_length(self) -> float:
        return polyline_length(self.refined)


def polyline_length(p: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def voxel_down(points: np.ndarray, size: float) -> np.ndarray:
    """Mean of the points in each cubic voxel of edge `size`."""
    keys = np.floor(points / size).astype(np.int64)
    _, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.ravel()
    n = inv.max() + 1
    out = np.zeros((n, 3))
    np.add.at(out, inv, points)
    return out / np.bincount(inv, minlength=n)[:, None]


def contract(points: np.ndarray, iterations: int = 8, n_neighbors: int = 20, wl0: float = 1.0,
             wh0: float = 0.5, amplification: float = 2.0, max_wl: float = 2048.0) -> np.ndarray:
    """Laplacian contraction of a point cloud (Cao et al. 2010) with robust-laplacian's
    point-cloud Laplacian, recomputed each iteration as the points move."""
    import robust_laplacian
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    X = np.asarray(points, dtype=np.float64).copy()
    n = len(X)
    k = int(min(n_neighbors, n - 1))
    wl = wl0
    wh = np.full(n, wh0)
    _, M0 = robust_laplacian.point_cloud_laplacian(X, mollify_factor=1e-5, n_neighbors=k)
    a0 = np.maximum(M0.diagonal(), 1e-12)
    for _ in range(iterations):
        L, M = robust_laplacian.point_cloud_laplacian(X, mollify_factor=1e-5, n_neighbors=k)
        WH = sp.diags(wh)
        A = (wl * wl) * (L.T @ L) + WH @ WH
        try:
            lu = splu(sp.csc_matrix(A))
        except RuntimeError:  # singular: the points have collapsed as far as they can
            break
        X_new = lu.solve((wh * wh)[:, None] * X)
        if not np.all(np.isfinite(X_new)):
            break
        X = X_new
        a = np.maximum(M.diagonal(), 1e-12)
        wh = wh0 * np.sqrt(a0 / a)  # Cao: keep points whose neighbourhood has shrunk
        wh = np.minimum(wh, 1e3)
        wl = min(wl * amplification, max_wl)
    return X


def minimum_spanning_main_path(nodes: np.ndarray, link_mm: float) -> tuple[np.ndarray, list[np.ndarray]]:
    """Indices of the path from the lowest-y node to the highest node it reaches through the
    nodes' minimum spanning tree (edges shorter than link_mm), and the node index sets of
    the other components. The highest point, not the farthest: the leader tops the plant
    (apical dominance), and a longest path would take any detour a branch offers."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components, dijkstra, minimum_spanning_tree
    from scipy.spatial import cKDTree

    n = len(nodes)
    pairs = cKDTree(nodes).query_pairs(link_mm, output_type="ndarray")
    w = np.linalg.norm(nodes[pairs[:, 0]] - nodes[pairs[:, 1]], axis=1) + 1e-9 if len(pairs) else np.zeros(0)
    G = coo_matrix((w, (pairs[:, 0], pairs[:, 1])) if len(pairs) else (np.zeros(0), (np.zeros(0, int), np.zeros(0, int))),
                   shape=(n, n)).tocsr()
    ncomp, comp = connected_components(G, directed=False)
    root = int(np.argmin(nodes[:, 1]))
    T = minimum_spanning_tree(G)
    dist, pred = dijkstra(T, directed=False, indices=root, return_predecessors=True)
    reach = np.isfinite(dist)
    tip = int(np.flatnonzero(reach)[np.argmax(nodes[reach, 1])])
    path = [tip]
    while path[-1] != root and pred[path[-1]] >= 0:
        path.append(int(pred[path[-1]]))
    others = [np.flatnonzero(comp == c) for c in range(ncomp) if c != comp[root]]
    return np.array(path[::-1]), others


def nearest_neighbour_order(points: np.ndarray) -> np.ndarray:
    """The seed's sort (2.5.1): start at the lowest-y point, repeatedly append the nearest
    remaining point to the last one appended. Returns the order as indices."""
    left = list(range(len(points)))
    cur = int(np.argmin(points[:, 1]))
    order = [cur]
    left.remove(cur)
    while left:
        rest = np.array(left)
        j = int(rest[np.argmin(np.linalg.norm(points[rest] - points[cur], axis=1))])
        order.append(j)
        left.remove(j)
        cur = j
    return np.array(order)


def geometric_median(points: np.ndarray, iters: int = 60, tol: float = 1e-4) -> np.ndarray:
    """Weiszfeld's iteration: the point minimising the sum of Euclidean distances."""
    y = np.median(points, axis=0)
    for _ in range(iters):
        d = np.linalg.norm(points - y, axis=1)
        w = 1.0 / np.maximum(d, 1e-9)
        y_new = (points * w[:, None]).sum(0) / w.sum()
        if np.linalg.norm(y_new - y) < tol:
            return y_new
        y = y_new
    return y


def slice_centre(S: np.ndarray, n: np.ndarray, radius_limit: float) -> np.ndarray:
    """The seed's geometric median of the slice; then, when the slice is a ring (a robust
    circle fit in the slice plane with a radius under the limit and residuals under a
    fifth of it), the ring's centre: a median leans towards the densely sampled side of an
    unevenly sampled or partly missing stem wall, a circle's centre does not."""
    g = geometric_median(S)
    if len(S) < 12:
        return g
    from scipy.optimize import least_squares

    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    e1 = np.cross(n, a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    q = S - g
    xy = np.stack([q @ e1, q @ e2], 1)
    r0 = float(np.median(np.linalg.norm(xy, axis=1)))
    if r0 <= 1e-6:
        return g

    def res(p):
        return np.hypot(xy[:, 0] - p[0], xy[:, 1] - p[1]) - p[2]

    fit = least_squares(res, [0.0, 0.0, r0], loss="soft_l1", f_scale=max(0.1 * r0, 1e-3))
    cx, cy, r = fit.x
    if not (0 < r < radius_limit) or np.hypot(cx, cy) > r or np.median(np.abs(fit.fun)) > 0.2 * r:
        return g
    return g + cx * e1 + cy * e2


def resample(poly: np.ndarray, step: float) -> np.ndarray:
    """The polyline at (about) uniform spacing `step`, end points kept."""
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return poly[:1]
    n = max(int(np.ceil(s[-1] / step)), 1)
    t = np.linspace(0, s[-1], n + 1)
    return np.stack([np.interp(t, s, poly[:, i]) for i in range(3)], axis=1)


def refine(stem: np.ndarray, guide: np.ndarray, step: float, radius_limit: float, iterations: int = 3,
           max_gap_mm: float = 12.0) -> tuple[np.ndarray, list[float], list[dict], list[dict]]:
    """The multi-iteration plane method: slices between planes perpendicular to the guide at
    consecutive points, a geometric median per slice, two light smoothing passes, the ends carried to the stem's extreme
    points along the end directions. Returns (refined polyline, length per iteration, gaps,
    fragments: guide beyond a gap too short to be the stem going on, left out; _walk_end)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(stem)
    lengths: list[float] = []
    gaps: list[dict] = []
    fragments: list[dict] = []
    cur = guide
    for _ in range(iterations):
        g = resample(cur, step)
        if len(g) < 2:
            break
        out: list[np.ndarray] = []
        gaps = []
        segs = _slices(g, stem, tree, radius_limit)
        end = _walk_end(segs, max_gap_mm)
        if end is not None and end["kind"] == "gap":
            gaps.append({"at_mm": [float(v) for v in end["at"]], "length_mm": float(end["length"])})
        if end is not None and end["kind"] == "fragment":
            fragments.append({"at_mm": [float(v) for v in end["at"]], "gap_mm": round(float(end["length"]), 2),
                              "above_mm": round(float(end["rest"]), 2)})
        for a, nrm, _h, sel in segs[:None if end is None else end["stop"]]:
            if sel is None:
                continue
            c = slice_centre(sel, nrm, radius_limit)
            # a median pulled sideways (a branch or a leaf base in the slice) is held to half
            # the radius limit off the guide, so the walk cannot wander off along a branch
            off = (c - a) - ((c - a) @ nrm) * nrm
            lim = 0.5 * radius_limit
            if np.linalg.norm(off) > lim:
                c = c - off * (1 - lim / np.linalg.norm(off))
            out.append(c)
        if len(out) < 2:
            break
        T = np.array(out)
        for _ in range(SMOOTH_PASSES):  # [1 2 1]/4 passes: the medians' sideways jitter would add length
            if len(T) >= 3:
                T[1:-1] = 0.25 * T[:-2] + 0.5 * T[1:-1] + 0.25 * T[2:]
        T = _extend_ends(T, stem, tree, radius_limit, step)
        lengths.append(polyline_length(T))
        cur = T
        if gaps:
            break
    return cur, lengths, gaps, fragments


def _slices(g: np.ndarray, stem: np.ndarray, tree, radius_limit: float) -> list[tuple]:
    """Per step of the guide g: (start, direction, length, the stem points of its slice or
    None where the slice is empty)."""
    out = []
    for a, b in zip(g[:-1], g[1:]):
        d = b - a
        h = float(np.linalg.norm(d))
        if h <= 1e-9:
            continue
        nrm = d / h
        sel = None
        idx = tree.query_ball_point((a + b) / 2, np.hypot(h / 2, radius_limit))
        if idx:
            q = stem[idx] - a
            t = q @ nrm
            radial = np.linalg.norm(q - t[:, None] * nrm, axis=1)
            m = (t >= 0) & (t < h) & (radial <= radius_limit)
            if m.any():
                sel = stem[idx][m]
        out.append((a, nrm, h, sel))
    return out


def _walk_end(segs: list[tuple], max_gap_mm: float) -> dict | None:
    """Where the walk up the guide ends early: at the first stretch of over `max_gap_mm`
    without stem points. Beyond it, a stretch of guide shorter than the gap is a fragment
    (in a pine's crown, the needle tuft's bark votes above the stem's tip): the walk stops
    at the gap and the stem below is measured ("fragment"); a longer one is the stem going
    on above an occlusion ("gap": a broken stem). None: no such stretch."""
    i, n = 0, len(segs)
    while i < n:
        if segs[i][3] is not None:
            i += 1
            continue
        j, run = i, 0.0
        while j < n and segs[j][3] is None:
            run += segs[j][2]
            j += 1
        if run > max_gap_mm:
            rest = sum(s[2] for s in segs[j:])
            kind = "fragment" if rest < run else "gap"
            return {"kind": kind, "at": segs[i][0], "length": run, "rest": rest, "stop": i}
        i = j
    return None


def _extend_ends(T: np.ndarray, stem: np.ndarray, tree, radius_limit: float, step: float) -> np.ndarray:
    """Carry the first and last points to the furthest stem points along the end directions,
    by at most one slice (a slice median sits half a slice inside the stem's end); the end
    direction is taken over two slices, so one sideways median cannot turn it."""
    ends = []
    for p0, seq in ((T[0], T[1:]), (T[-1], T[-2::-1])):
        far = np.flatnonzero(np.linalg.norm(seq - p0, axis=1) >= 2 * step)
        p1 = seq[far[0]] if len(far) else seq[-1]
        d = p0 - p1
        nd = np.linalg.norm(d)
        if nd <= 1e-9:
            ends.append(p0)
            continue
        u = d / nd
        idx = tree.query_ball_point(p0, step + radius_limit)
        if not idx:
            ends.append(p0)
            continue
        q = stem[idx] - p0
        t = q @ u
        radial = np.linalg.norm(q - t[:, None] * u, axis=1)
        m = (t > 0) & (t <= step) & (radial <= radius_limit)
        ends.append(p0 + u * float(t[m].max()) if m.any() else p0)
    return np.vstack([ends[0], T, ends[1]])


def stem_radius(stem: np.ndarray, base: np.ndarray, axis: np.ndarray, span: float) -> float:
    """A generous stem radius: 1.25 x the median radial distance of the points within
    `span` of the base from the base slice's geometric median (a median: a branch or a
    needle at the base must not widen every slice)."""
    q = stem - base
    t = q @ axis
    m = (t >= 0) & (t < span)
    if m.sum() < 5:
        return 0.0
    c = geometric_median(stem[m])
    qq = stem[m] - c
    r = np.linalg.norm(qq - np.outer(qq @ axis, axis), axis=1)
    return float(1.25 * np.median(r))


def skeletonise(stem: np.ndarray, step_mm: float = 3.0, raw_spacing_mm: float = 6.0, iterations: int = 3,
                max_points: int = 3000, min_points: int = 30, min_length_mm: float = 10.0,
                seed: int = 0) -> Skeleton:
    """Raw and refined skeletons of the stem points (mm, stem along +y)."""
    stem = np.asarray(stem, dtype=np.float64)
    if len(stem) < min_points:
        raise SkeletonError(f"stem too small to skeletonise: {len(stem)} stem points (need {min_points})")
    extent = float(np.linalg.norm(stem.max(0) - stem.min(0)))
    if extent < min_length_mm:
        raise SkeletonError(f"stem too short to skeletonise: it spans {extent:.1f} mm (need {min_length_mm:g})")
    # even density for the contraction: voxel means at a fraction of a millimetre, capped count
    sub = stem
    if len(sub) > max_points:
        size = 0.5
        while len(sub) > max_points:
            sub = voxel_down(stem, size)
            size *= 1.3
    X = contract(sub)
    nodes = voxel_down(X, raw_spacing_mm)
    if len(nodes) < 2:
        raise SkeletonError(f"stem too short to skeletonise: its contracted points span under {raw_spacing_mm:g} mm")
    path, others = minimum_spanning_main_path(nodes, 2.5 * raw_spacing_mm)
    main = nodes[path]
    raw = main[nearest_neighbour_order(main)]
    ordering = "nearest-neighbour sort from the lowest point (seed 2.5.1)"
    if polyline_length(raw) > 1.05 * polyline_length(main):  # the sort jumped back and forth
        raw, ordering = main, "tree path order (the nearest-neighbour sort jumped: it was over 5 % longer)"
    gaps_detached = []
    fragments_above = 0
    top = float(main[:, 1].max())
    for comp in others:
        if len(comp) >= 3 and float(nodes[comp][:, 1].min()) > top - raw_spacing_mm:
            d = np.linalg.norm(nodes[comp][:, None] - main[None], axis=2)
            i, j = np.unravel_index(np.argmin(d), d.shape)
            span = float(np.linalg.norm(nodes[comp].max(0) - nodes[comp].min(0))) + raw_spacing_mm
            if span < d[i, j]:
                # shorter than the gap below it: not the stem going on above an occlusion but
                # a fragment (in a pine's crown, bark-coloured votes of the needle tuft above
                # the stem's tip): left out, the main stem measured
                fragments_above += 1
                continue
            # a stem part above the top the base reaches, as long as the gap: the stem is broken
            gaps_detached.append({"at_mm": [float(v) for v in main[j]], "length_mm": float(d[i, j]),
                                  "detached_nodes": int(len(comp)), "detached_span_mm": round(span, 2)})
    info = {"contraction_points": int(len(sub)), "raw_nodes": int(len(nodes)),
            "main_path_nodes": int(len(path)), "detached_stem_parts": int(len(others)),
            "detached_fragments_above_top": fragments_above, "raw_order": ordering}
    # the radius limit of a slice: twice a generous base radius, 1.5 to 10 mm; the base
    # direction from the first raw point at least 10 mm up (the nearest ones may sit side by side)
    far = np.flatnonzero(np.linalg.norm(raw - raw[0], axis=1) >= 10.0)
    axis0 = raw[far[0] if len(far) else -1] - raw[0]
    axis0 = axis0 / max(np.linalg.norm(axis0), 1e-9)
    base = stem[np.argmin(stem[:, 1])]
    r = stem_radius(stem, base, axis0, 3 * step_mm)
    rlim = min(max(2.0 * r, 1.5), 10.0)  # a seedling's stem is under 10 mm in radius
    refined, lengths, gaps, fragments = refine(stem, raw, step_mm, rlim, iterations,
                                               max_gap_mm=max(4 * step_mm, 12.0))
    info["detached_fragments_above_top"] += len(fragments)
    info["top_fragments"] = fragments
    if len(refined) < 2 or polyline_length(refined) < min_length_mm:
        raise SkeletonError(f"stem too short to skeletonise: refined skeleton {polyline_length(refined):.1f} mm")
    return Skeleton(raw=raw, refined=refined, contracted=X, radius_limit_mm=rlim, iterations=lengths,
                    gaps=gaps + gaps_detached, info=info)


def polyline_ply_bytes(points: np.ndarray, comment: str) -> bytes:
    """A binary little-endian PLY polyline: vertices (x y z float) and edges (vertex1 vertex2 int)."""
    P = np.asarray(points, dtype="<f4").reshape(-1, 3)
    n = len(P)
    E = np.stack([np.arange(n - 1), np.arange(1, n)], axis=1).astype("<i4") if n > 1 else np.zeros((0, 2), "<i4")
    head = ["ply", "format binary_little_endian 1.0", f"comment {comment}", f"element vertex {n}",
            "property float x", "property float y", "property float z", f"element edge {len(E)}",
            "property int vertex1", "property int vertex2", "end_header"]
    return ("\n".join(head) + "\n").encode("ascii") + P.tobytes() + E.tobytes()
