"""Coordinate calibration without picking points (issue 8, item 7; the seed's eq. 1-3).

The seed clipped the pot in CloudCompare, picked four points on its top rim and derived
two rotations, R1 about z by theta and R2 about x by alpha, so that the rim plane is
parallel to xoz and the stem rises along +y. Here the rim is found in the cloud:

1. an up direction: the normal of the ring(s) of camera centres when cameras are given
   (signed by the cameras' image-up vectors), else each principal axis of the cloud is
   tried and the one along which the pot is found best wins;
2. the pot wall: the cloud is cut into slices across that direction and a circle is
   fitted to every slice (RANSAC); the longest run of slices with full, consistent
   circles is the pot; its end with the plant beyond it is the rim;
3. the rim: the top-most point of the wall in each of 90 angular bins, a RANSAC plane
   through them (the rim plane, its normal the new up), then a circle in that plane;
   steps 2-3 repeat along the new normal until the normal stops moving.

Output frame ("pot frame", docs): origin at the rim centre, y along the rim normal
towards the plant, x and z kept as the seed's two rotations leave them (about y they
turn nothing, so a cloud already in the station frame keeps its azimuth; an SfM cloud
gets its azimuth from the calibration block, see scale.py). Units are the input's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from station.circles import most_supported, triple_circles


class PotNotFound(ValueError):
    """No pot rim could be found in the cloud; the message says what was looked for."""


@dataclass
class Rim:
    centre: np.ndarray  # (3,) in the input frame
    radius: float  # input units
    normal: np.ndarray  # (3,) unit, towards the plant, input frame
    inliers: int  # rim samples (one per angular bin) within tolerance of plane and circle
    samples: int  # angular bins that had a rim sample
    rms: float  # rms distance of the inliers to the fitted rim circle (input units)

    def to_dict(self) -> dict:
        return {"centre": [float(x) for x in self.centre], "radius": float(self.radius),
                "normal": [float(x) for x in self.normal], "inliers": int(self.inliers),
                "samples": int(self.samples), "rms": float(self.rms)}


@dataclass
class Alignment:
    transform: np.ndarray  # (4,4): aligned = T @ [p, 1]; rotation + translation, input units
    rim: Rim
    theta_deg: float  # the seed's R1 angle about z
    alpha_deg: float  # the seed's R2 angle about x
    up_source: str  # "cameras" or "principal_axes"
    wall: dict = field(default_factory=dict)  # the pot wall run: slices, height, radii
    messages: list[str] = field(default_factory=list)

    def apply(self, points: np.ndarray) -> np.ndarray:
        return apply_transform(self.transform, points)

    def to_dict(self) -> dict:
        return {"transform": self.transform.tolist(), "rim": self.rim.to_dict(), "theta_deg": self.theta_deg,
                "alpha_deg": self.alpha_deg, "up_source": self.up_source, "wall": self.wall,
                "messages": list(self.messages)}


def apply_transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    return p @ T[:3, :3].T + T[:3, 3]


def seed_rotation(normal: np.ndarray) -> tuple[np.ndarray, float, float]:
    """The seed's R = R2(alpha) @ R1(theta) (equations 1-3) taking `normal` to +y."""
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    theta = math.atan2(-n[0], n[1])
    c, s = math.cos(theta), math.sin(theta)
    R1 = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    n1 = R1 @ n
    alpha = math.atan2(n1[2], n1[1])
    ca, sa = math.cos(alpha), math.sin(alpha)
    R2 = np.array([[1.0, 0.0, 0.0], [0.0, ca, sa], [0.0, -sa, ca]])
    return R2 @ R1, math.degrees(theta), math.degrees(alpha)


# --- small fits ---------------------------------------------------------------------

def fit_plane(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares plane: (centroid, unit normal)."""
    c = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - c, full_matrices=False)
    return c, vt[-1]


def fit_circle_2d(xy: np.ndarray, iterations: int = 10) -> tuple[np.ndarray, float]:
    """Kasa's algebraic circle, then Gauss-Newton on the geometric distances."""
    x, y = xy[:, 0], xy[:, 1]
    A = np.stack([x, y, np.ones_like(x)], axis=1)
    sol, *_ = np.linalg.lstsq(A, x * x + y * y, rcond=None)
    c = np.array([sol[0] / 2, sol[1] / 2])
    r = math.sqrt(max(sol[2] + c @ c, 1e-12))
    for _ in range(iterations):
        d = xy - c
        dist = np.linalg.norm(d, axis=1)
        dist = np.where(dist < 1e-12, 1e-12, dist)
        J = np.concatenate([-d / dist[:, None], -np.ones((len(xy), 1))], axis=1)
        res = dist - r
        step, *_ = np.linalg.lstsq(J, -res, rcond=None)
        c, r = c + step[:2], r + step[2]
        if np.abs(step).max() < 1e-9:
            break
    return c, float(abs(r))


def _ransac_circles(xy: np.ndarray, rng: np.random.Generator, iters: int, tol: float,
                    r_range: tuple[float, float], centre0: np.ndarray, max_offset: float, prior=None):
    """Best circle through 3 random points by inlier count: (centre, r, inlier mask) or None.
    `prior` (centre, r): one more hypothesis (the slice below's circle), so that a slice
    where the wall is a minority (the soil disc) keeps the wall's circle."""
    ux, uy, r = triple_circles(xy, rng, iters, r_range)
    near = np.hypot(ux - centre0[0], uy - centre0[1]) <= max_offset
    if not near.any() and prior is None:
        return None
    ux, uy, r = ux[near], uy[near], r[near]
    if prior is not None:
        ux, uy, r = np.r_[ux, prior[0][0]], np.r_[uy, prior[0][1]], np.r_[r, prior[1]]
    best, on = most_supported(xy, ux, uy, r, tol)
    return np.array([ux[best], uy[best]]), float(r[best]), on


def _frame(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing u to an orthonormal frame (deterministic)."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    e1 = np.cross(u, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(u, e1)


# --- up direction from the cameras ----------------------------------------------------

def up_from_cameras(camera_centres, camera_up=None) -> tuple[np.ndarray, np.ndarray | None, bool]:
    """(axis direction, a point on the axis, sign known) from the ring(s) of camera centres.

    `camera_centres`: one (M,3) array per camera (or one array for all); each ring's plane
    normal is the turntable axis. `camera_up`: (K,3) image-up directions in the cloud's
    frame (-R[1] of each world->camera rotation); cameras are mounted upright, so their
    mean gives the sign."""
    rings = camera_centres if isinstance(camera_centres, (list, tuple)) else [camera_centres]
    rings = [np.asarray(r, dtype=np.float64) for r in rings if len(r) >= 3]
    if not rings:
        raise PotNotFound("camera centres: need at least 3 per ring to find the turntable axis")
    normals, centres, weights = [], [], []
    for ring in rings:
        c, n = fit_plane(ring)
        if normals and n @ normals[0] < 0:
            n = -n
        e1, e2 = _frame(n)
        cc, r = fit_circle_2d(np.stack([(ring - c) @ e1, (ring - c) @ e2], axis=1))
        normals.append(n)
        centres.append(c + cc[0] * e1 + cc[1] * e2)
        weights.append(len(ring))
    n = np.average(np.array(normals), axis=0, weights=weights)
    n /= np.linalg.norm(n)
    known = False
    if camera_up is not None and len(camera_up):
        m = np.asarray(camera_up, dtype=np.float64).mean(axis=0)
        if abs(m @ n) > 1e-6:
            n = n if m @ n > 0 else -n
            known = True
    return n, np.mean(np.array(centres), axis=0), known


# --- the pot wall and its rim ----------------------------------------------------------

@dataclass
class _Wall:
    u: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    origin: np.ndarray
    slices: list  # (h_lo, h_hi, centre2, r, inliers, coverage) of the run
    score: float


def _find_wall(P: np.ndarray, u: np.ndarray, axis_point: np.ndarray, slice_mm: float, tol_mm: float,
               r_range: tuple[float, float], max_offset_mm: float) -> _Wall | None:
    e1, e2 = _frame(u)
    rel = P - axis_point
    h = rel @ u
    a, b = rel @ e1, rel @ e2
    lo, hi = np.percentile(h, [0.05, 99.95])
    edges = np.arange(lo, hi + slice_mm, slice_mm)
    order = np.argsort(h, kind="stable")
    hs = h[order]
    starts = np.searchsorted(hs, edges)
    ab = np.stack([a, b], axis=1)[order]
    centre0 = np.zeros(2)
    near = np.hypot(ab[:, 0], ab[:, 1]) <= r_range[1] + max_offset_mm
    slices, prior = [], None
    for k in range(len(edges) - 1):
        s, e = starts[k], starts[k + 1]
        xy = ab[s:e][near[s:e]]
        if len(xy) < 20:
            slices.append(None)
            continue
        rng = np.random.default_rng(k)
        if len(xy) > 1500:
            xy = xy[rng.choice(len(xy), 1500, replace=False)]
        best = _ransac_circles(xy, rng, 160, tol_mm, r_range, centre0, max_offset_mm, prior)
        if best is None:
            slices.append(None)
            continue
        c, r, inl = best
        if inl.sum() >= 8:
            c, r = fit_circle_2d(xy[inl], iterations=5)
            inl = np.abs(np.hypot(*(xy - c).T) - r) < tol_mm
        ang = np.arctan2(xy[inl, 1] - c[1], xy[inl, 0] - c[0])
        cover = len(np.unique(np.floor((ang + np.pi) / (2 * np.pi) * 24).astype(int))) / 24
        ok = cover >= 0.7 and inl.sum() >= 15 and r_range[0] <= r <= r_range[1]
        slices.append((edges[k], edges[k + 1], c, r, int(inl.sum()), cover) if ok else None)
        prior = (c, r) if ok else None
    # the longest run of consistent circles (one missing slice tolerated)
    best_run, run, gap = [], [], 0
    for sl in slices:
        if sl is None:
            gap += 1
            if gap > 1 and run:
                best_run = run if len(run) > len(best_run) else best_run
                run = []
            continue
        if run and (abs(sl[3] - run[-1][3]) > 3.0 or np.linalg.norm(sl[2] - run[-1][2]) > 3.0):
            best_run = run if len(run) > len(best_run) else best_run
            run = []
        run.append(sl)
        gap = 0
    best_run = run if len(run) > len(best_run) else best_run
    if len(best_run) < 6:
        return None
    score = sum(s[5] for s in best_run)
    return _Wall(u, e1, e2, axis_point, best_run, score)


def _rim_end(P: np.ndarray, wall: _Wall, sign_known: bool) -> int:
    """+1 if the rim is the wall's top end along u, -1 if its bottom end: the rim is the
    end with the plant beyond it (points inside the pot's radius, 5-80 mm past the end)."""
    if sign_known:
        return 1
    hp = (P - wall.origin) @ wall.u
    counts = []
    for sl, beyond in ((wall.slices[-1], hp - wall.slices[-1][1]), (wall.slices[0], wall.slices[0][0] - hp)):
        c3 = wall.origin + sl[2][0] * wall.e1 + sl[2][1] * wall.e2
        rel = P - c3
        radial = np.linalg.norm(rel - np.outer(rel @ wall.u, wall.u), axis=1)
        counts.append(int(((beyond > 5.0) & (beyond < 80.0) & (radial < 0.8 * sl[3])).sum()))
    return 1 if counts[0] >= counts[1] else -1


def _fit_rim(P: np.ndarray, u: np.ndarray, centre: np.ndarray, radius: float, tol_mm: float,
             bins: int = 90) -> tuple[np.ndarray, np.ndarray, float, int, int, float]:
    """Rim plane and circle near (centre, radius) with up u: (centre, normal, r, inliers, samples, rms)."""
    e1, e2 = _frame(u)
    rel = P - centre
    h = rel @ u
    a, b = rel @ e1, rel @ e2
    rad = np.hypot(a, b)
    sel = (h > -8.0) & (h < 4.0) & (rad > radius - 4.5) & (rad < radius + 2.0)
    if sel.sum() < bins:
        raise PotNotFound(f"rim: only {int(sel.sum())} points near the rim circle of radius {radius:.1f} mm")
    idx = np.flatnonzero(sel)
    ang = np.floor((np.arctan2(b[idx], a[idx]) + np.pi) / (2 * np.pi) * bins).astype(int) % bins
    # the top-most point in each bin: sort by (bin, h) and take the last of each bin
    o = np.lexsort((h[idx], ang))
    ang_s = ang[o]
    last = np.flatnonzero(np.r_[ang_s[1:] != ang_s[:-1], True])
    top = idx[o[last]]
    if len(top) < 0.5 * bins:
        raise PotNotFound(f"rim: the wall top was seen in only {len(top)} of {bins} directions")
    S = P[top]
    # RANSAC plane (deterministic), then least squares on the inliers
    rng = np.random.default_rng(0)
    tri = rng.integers(0, len(S), size=(200, 3))
    nrm = np.cross(S[tri[:, 1]] - S[tri[:, 0]], S[tri[:, 2]] - S[tri[:, 0]])
    ln = np.linalg.norm(nrm, axis=1)
    good = ln > 1e-9
    nrm = nrm[good] / ln[good, None]
    d = np.abs(np.einsum("kj,knj->kn", nrm, S[None, :, :] - S[tri[good, 0]][:, None, :]))
    inl = d[int(np.argmax((d < tol_mm).sum(axis=1)))] < tol_mm
    pc, n = fit_plane(S[inl])
    if n @ u < 0:
        n = -n
    for _ in range(2):
        dist = np.abs((S - pc) @ n)
        inl = dist < max(tol_mm, 2.5 * np.median(dist[inl]) + 1e-6)
        pc, n = fit_plane(S[inl])
        if n @ u < 0:
            n = -n
    # the circle: the outer wall just below the rim plane, not the top-most points (on a
    # filled top, as a visual hull makes it, those drift inwards)
    f1, f2 = _frame(n)
    relp = P - pc
    hp = relp @ n
    xy_all = np.stack([relp @ f1, relp @ f2], axis=1)
    c0 = np.array([(centre - pc) @ f1, (centre - pc) @ f2])
    rad0 = np.hypot(*(xy_all - c0).T)
    r_lo, r_hi = 0.7 * radius, 1.3 * radius + 3.0
    W = xy_all[(hp > -5.0) & (hp < -0.7) & (rad0 > r_lo) & (rad0 < r_hi)]
    if len(W) < 30:
        raise PotNotFound(f"rim: only {len(W)} wall points just below the rim plane")
    sub = W[:: max(1, len(W) // 3000)]
    found = _ransac_circles(sub, np.random.default_rng(1), 200, 0.8, (r_lo, r_hi), c0, 10.0, prior=(c0, radius))
    c, r, _ = found
    inw = np.abs(np.hypot(*(W - c).T) - r) < 0.8
    c, r = fit_circle_2d(W[inw], iterations=8)
    inw = np.abs(np.hypot(*(W - c).T) - r) < 0.8
    for _ in range(3):  # a pot has an inner and an outer wall: the rim radius is the outer one
        dr = np.hypot(*(W - c).T) - r
        hist, edges = np.histogram(dr, bins=120, range=(-3.0, 3.0))
        k = np.exp(-0.5 * (np.arange(-4, 5) / 2.0) ** 2)
        sm = np.convolve(hist, k / k.sum(), mode="same")
        peaks = [i for i in range(1, 119) if sm[i] >= sm[i - 1] and sm[i] > sm[i + 1] and sm[i] >= 0.3 * sm.max()]
        if not peaks:
            break
        shift = float(edges[peaks[-1]] + 0.025)  # the outermost ring
        inw = np.abs(dr - shift) < 0.35
        if inw.sum() < 10:
            break
        c, r = fit_circle_2d(W[inw], iterations=8)
        if abs(shift) < 0.05:
            break
    inw = np.abs(np.hypot(*(W - c).T) - r) < 0.5
    res = np.hypot(*(W[inw] - c).T) - r
    xyS = np.stack([(S - pc) @ f1, (S - pc) @ f2], axis=1)
    # the top lies between r - wall and r; the samples were taken up to 4.5 mm inside the
    # rough circle, and the refined one may lie half a millimetre off it (a filled top
    # flush with the rim puts every bin's top-most point at that inner edge: tuning
    # seedling 104's pot had 48 of 90 at 4.5-4.6 mm inside and failed at 4.5)
    dr = np.hypot(*(xyS - c).T) - r
    on_rim = inl & (dr > -5.0) & (dr < 4.5)
    c3 = pc + c[0] * f1 + c[1] * f2
    c3 = c3 + _top_face_offset(P, c3, n, r) * n
    return c3, n, float(r), int(on_rim.sum()), len(S), float(np.sqrt(np.mean(res ** 2)))


def _top_face_offset(P: np.ndarray, c3: np.ndarray, n: np.ndarray, r: float) -> float:
    """Where the rim's top really is, relative to the plane through the top-most points
    (which lies ~2-3 noise sigmas above it, more the denser the cloud).

    The heights of the points near the rim circle are a plateau (the walls) that ends at
    the top H, plus a peak at H (the flat top face, absent on a rounded rim), both
    blurred by the noise, on a low floor (needles): fitted as
    A * Phi((H - h) / s) + B * N(h; H, s) + C. Returns H (0 when the fit fails)."""
    from scipy.optimize import curve_fit
    from scipy.special import erf

    rel = P - c3
    h = rel @ n
    rad = np.linalg.norm(rel - np.outer(h, n), axis=1)
    sel = (h > -4.0) & (h < 2.0) & (rad > r - 3.0) & (rad < r + 1.0)
    if sel.sum() < 200:
        return 0.0
    bw = 0.05
    hist, edges = np.histogram(h[sel], bins=120, range=(-4.0, 2.0))
    x = edges[:-1] + bw / 2

    def model(x, A, B, C, H, sg):
        return (A * 0.5 * (1 + erf((H - x) / (np.sqrt(2) * sg)))
                + B * np.exp(-0.5 * ((x - H) / sg) ** 2) + C)

    plateau = float(np.median(hist[:30]))
    p0 = [max(plateau, 1.0), max(float(hist.max()) - plateau, 0.0), 0.0, -0.5, 0.3]
    try:
        popt, _ = curve_fit(model, x, hist.astype(float), p0=p0,
                            bounds=([0, 0, 0, -4.0, 0.02], [np.inf, np.inf, np.inf, 2.0, 3.0]), maxfev=4000)
    except (RuntimeError, ValueError):
        return 0.0
    H = float(popt[3])
    return H if -3.5 < H < 1.5 else 0.0


def align_to_pot(points: np.ndarray, *, camera_centres=None, camera_up=None, mm_per_unit: float | None = 1.0,
                 slice_mm: float = 2.0, tol_mm: float = 1.0, radius_range_mm: tuple[float, float] = (12.0, 150.0),
                 max_offset_mm: float = 40.0) -> Alignment:
    """Find the pot rim and return the transform into the pot frame (see the module doc).

    `mm_per_unit`: roughly how many mm one cloud unit is (1 for a metric cloud; for an
    SfM cloud e.g. the nominal camera distance over the ring radius); None: guessed from
    the cloud's extent (~250 mm), good enough for the tolerances. Raises PotNotFound."""
    P0 = np.asarray(points, dtype=np.float64)
    if P0.ndim != 2 or P0.shape[1] != 3 or len(P0) < 200:
        raise PotNotFound(f"cloud: need an (N,3) array of at least 200 points to find a pot, got {P0.shape}")
    messages: list[str] = []
    if mm_per_unit is None:
        # units unknown (an SfM cloud without cameras): guess from the extent, then wider
        ext = np.percentile(P0, 99, axis=0) - np.percentile(P0, 1, axis=0)
        g = 250.0 / float(np.max(ext))
        errors = []
        for f in (1.0, 0.6, 1.6, 0.4, 2.5):
            try:
                a = align_to_pot(P0, camera_centres=camera_centres, camera_up=camera_up, mm_per_unit=g * f,
                                 slice_mm=slice_mm, tol_mm=tol_mm, radius_range_mm=radius_range_mm,
                                 max_offset_mm=max_offset_mm)
            except PotNotFound as e:
                errors.append(f"1 unit ~ {g * f:.4g} mm: {e}")
                continue
            a.messages.insert(0, f"cloud units unknown: assumed 1 unit ~ {g * f:.4g} mm from the cloud's extent")
            return a
        raise PotNotFound("no pot found at any assumed cloud unit: " + "; ".join(errors))
    k = float(mm_per_unit)
    P = P0 * k
    Ps = P[:: max(1, len(P) // 50_000)]  # the wall search needs no more; the rim fit uses all
    if camera_centres is not None:
        rings = camera_centres if isinstance(camera_centres, (list, tuple)) else [camera_centres]
        u0, axis_pt, sign_known = up_from_cameras([np.asarray(r) * k for r in rings], camera_up)
        candidates, up_source = [u0], "cameras"
    else:
        c = np.median(P, axis=0)
        _, _, vt = np.linalg.svd(Ps - c, full_matrices=False)
        candidates = list(vt) + _normal_axes(Ps)
        up_source, sign_known, axis_pt = "principal_axes", False, None
    best = None
    Pc = Ps if len(candidates) == 1 else P[:: max(1, len(P) // 15_000)]  # scoring candidates
    for u in candidates:
        ap = axis_pt if axis_pt is not None else _median_axis_point(Pc, u)
        wall = _find_wall(Pc, u, ap, slice_mm, tol_mm, radius_range_mm, max_offset_mm)
        if wall is not None and (best is None or wall.score > best.score):
            best = wall
    if best is not None and Pc is not Ps:
        best = _find_wall(Ps, best.u, best.origin, slice_mm, tol_mm, radius_range_mm, max_offset_mm) or best
    if best is None:
        raise PotNotFound("no pot found: no run of at least 6 slices with a full circle of radius "
                          f"{radius_range_mm[0]:g}-{radius_range_mm[1]:g} mm across the "
                          f"{'camera ring axis' if up_source == 'cameras' else 'principal axes'} of the cloud")
    wall = best
    for _ in range(3):
        end = _rim_end(Ps, wall, sign_known)
        u = wall.u * end
        top = wall.slices[-1] if end > 0 else wall.slices[0]
        centre = (wall.origin + top[2][0] * wall.e1 + top[2][1] * wall.e2
                  + (top[1] if end > 0 else top[0]) * wall.u)
        r = top[3]
        rel = P - centre
        hh = rel @ u
        near = (np.abs(hh) < 30.0) & (np.linalg.norm(rel - np.outer(hh, u), axis=1) < 1.5 * r + 10.0)
        Pr = P[near]  # the rim's neighbourhood: the iterations need no more of a dense cloud
        for _ in range(12):  # the band and the top-most points follow the normal: iterate
            centre, n, r, inl, ns, rms = _fit_rim(Pr, u, centre, r, tol_mm)
            step = math.degrees(math.acos(min(1.0, float(n @ u))))
            u = n
            if step < 0.002:
                break
        if math.degrees(math.acos(min(1.0, abs(float(n @ wall.u))))) < 3.0:
            break
        nxt = _find_wall(Ps, n, centre, slice_mm, tol_mm, radius_range_mm, max_offset_mm)
        if nxt is None:
            break
        wall, sign_known = nxt, True  # slicing along n, which points to the plant
    if inl < 0.5 * ns:
        raise PotNotFound(f"rim: only {inl} of {ns} rim samples fit one plane and circle")
    R, theta, alpha = seed_rotation(n)
    c_in = centre / k
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ c_in
    heights = [float((s[0] + s[1]) / 2) for s in wall.slices]
    info = {"slices": len(wall.slices), "height_mm": float(wall.slices[-1][1] - wall.slices[0][0]),
            "radius_mm": [float(wall.slices[0][3]), float(wall.slices[-1][3])],
            "mean_coverage": float(np.mean([s[5] for s in wall.slices])), "mm_per_unit": k,
            "span_mm": [min(heights), max(heights)]}
    rim = Rim(c_in, r / k, n, inl, ns, rms / k)
    return Alignment(T, rim, theta, alpha, up_source, info, messages)


def _normal_axes(P: np.ndarray) -> list[np.ndarray]:
    """Candidate up directions from the surface normals: the pot wall's normals are all
    square to its axis, so the axis is an eigenvector of their scatter matrix (the wall,
    the soil and the block's faces agree; leaves and needles blur it)."""
    import open3d as o3d

    sub = P[:: max(1, len(P) // 20_000)]
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(sub)))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=16))
    n = np.asarray(pc.normals)
    _, vec = np.linalg.eigh(n.T @ n)
    return [vec[:, k] for k in range(3)]


def _median_axis_point(P: np.ndarray, u: np.ndarray) -> np.ndarray:
    """A point of the axis guess: the cloud's median across u (the pot and plant are
    round about the axis; the block shifts it by a few mm, the circle fits correct it)."""
    e1, e2 = _frame(u)
    return np.median(P @ e1) * e1 + np.median(P @ e2) * e2


def rough_mm_per_unit(camera_centres, nominal_radii_mm) -> float:
    """How many mm one unit of an SfM cloud is, roughly: each camera's nominal distance
    from the turntable axis (the station file) over its ring's radius in the cloud."""
    rings = camera_centres if isinstance(camera_centres, (list, tuple)) else [camera_centres]
    ratios = []
    for ring, nominal in zip(rings, nominal_radii_mm):
        ring = np.asarray(ring, dtype=np.float64)
        if len(ring) < 3:
            continue
        c, n = fit_plane(ring)
        e1, e2 = _frame(n)
        _, r = fit_circle_2d(np.stack([(ring - c) @ e1, (ring - c) @ e2], axis=1))
        if r > 0:
            ratios.append(float(nominal) / r)
    if not ratios:
        raise PotNotFound("camera centres: no ring of at least 3 cameras to size the cloud by")
    return float(np.median(ratios))
