"""Accuracy of a reconstruction against the simulator's true surfaces (reporting only).

The ground truth is read here and nowhere else in reconstruction: it never shapes the
cloud. Inputs are the cleaned cloud and the true surface samples (firmware_sim's
labelled cloud: 0 pot+soil, 1 stem, 2 leaf; callers may add other true surfaces the
cloud can contain, e.g. the calibration block as label 3, see `box_surface_samples`), in
one frame with y up (the pot frame: truth minus (0, rim_y_mm, 0)). Distances are to the
nearest true sample: sample densely (the bias is about half the sample spacing, e.g.
~0.05 mm at 100 samples per mm^2).

The figures are the ones issue 8 names:
- mean_dist_mm: mean distance of every cloud point to the true surfaces;
- stem_mean_dist_mm: the same over the cloud points nearest to a stem sample;
- stem_completeness_1mm: share of the true stem samples with a cloud point within 1 mm;
- stem_width_rel_err: stem width 20-50 mm above the soil (2 x median distance of the
  points to their slice's fitted circle centre, 5 mm slices), cloud / truth - 1, over
  the cloud points whose nearest true surface is the stem (what a perfect segmentation
  hands the traits; the needles that leave the stem there would otherwise widen it:
  `stem_width_all_points_rel_err` keeps that figure, every point near the stem);
- height_rel_err: (max y of the cloud - soil y) / (max y of the true plant - soil y) - 1;
- scale_rel_err: the scale of the similarity (scale, rotation, translation) that best
  fits the cloud onto the true pot, stem and block surfaces (point-to-plane ICP), - 1.
Relative errors are signed; the issue's criteria are on their absolute values.
"""

from __future__ import annotations

import math

import numpy as np

from station.camera_model import rotation_y
from station.reconstruct.align import fit_circle_2d


def box_surface_samples(size_mm, centre_xz, yaw_deg: float, base_y: float, n: int,
                        rng: np.random.Generator) -> np.ndarray:
    """Uniform samples on a standing box's top and four side faces (the calibration block)."""
    w, h, d = (float(x) for x in size_mm)
    areas = np.array([w * d, h * d, h * d, w * h, w * h])
    face = rng.choice(5, size=n, p=areas / areas.sum())
    a, b = rng.uniform(-0.5, 0.5, n), rng.uniform(0.0, 1.0, n)
    p = np.empty((n, 3))
    top, xs, zs = face == 0, (face == 1) | (face == 2), (face == 3) | (face == 4)
    p[top] = np.stack([a[top] * w, np.full(top.sum(), h), (b[top] - 0.5) * d], 1)
    p[xs] = np.stack([np.where(face[xs] == 1, w / 2, -w / 2), b[xs] * h, a[xs] * d], 1)
    p[zs] = np.stack([a[zs] * w, b[zs] * h, np.where(face[zs] == 3, d / 2, -d / 2)], 1)
    return p @ rotation_y(yaw_deg).T + np.array([centre_xz[0], base_y, centre_xz[1]])


def _circle_width(xz: np.ndarray) -> float:
    c, _ = fit_circle_2d(xz, iterations=5)
    return 2.0 * float(np.median(np.linalg.norm(xz - c, axis=1)))


def stem_width(points: np.ndarray, truth_stem: np.ndarray, soil_y: float, lo_mm: float = 20.0,
               hi_mm: float = 50.0, slice_mm: float = 5.0, margin_mm: float = 2.0):
    """(cloud width, true width) averaged over the slices, or (None, true) without cloud points."""
    widths_c, widths_t = [], []
    for y0 in np.arange(soil_y + lo_mm, soil_y + hi_mm - 1e-9, slice_mm):
        t = truth_stem[(truth_stem[:, 1] >= y0) & (truth_stem[:, 1] < y0 + slice_mm)]
        if len(t) < 20:
            continue
        wt = _circle_width(t[:, [0, 2]])
        ct, rt = fit_circle_2d(t[:, [0, 2]], iterations=5)
        sl = points[(points[:, 1] >= y0) & (points[:, 1] < y0 + slice_mm)]
        near = sl[np.linalg.norm(sl[:, [0, 2]] - ct, axis=1) < rt + margin_mm]
        widths_t.append(wt)
        if len(near) >= 10:
            widths_c.append(_circle_width(near[:, [0, 2]]))
    if not widths_t:
        return None, None
    return (float(np.mean(widths_c)) if widths_c else None), float(np.mean(widths_t))


def _normals(points: np.ndarray, k: int = 10) -> np.ndarray:
    from scipy.spatial import cKDTree

    _, idx = cKDTree(points).query(points, k=k)
    nb = points[idx] - points[idx].mean(axis=1, keepdims=True)
    cov = nb.transpose(0, 2, 1) @ nb
    _, vec = np.linalg.eigh(cov)
    return vec[:, :, 0]


def similarity_fit(points: np.ndarray, truth: np.ndarray, iterations: int = 8, max_dist: float = 3.0,
                   max_points: int = 20_000) -> dict:
    """Point-to-plane ICP for a similarity (scale about the origin, small rotation,
    translation) taking the cloud onto the truth: {"scale", "rot_deg", "offset_mm"}."""
    from scipy.spatial import cKDTree

    P = points[:: max(1, len(points) // max_points)].astype(np.float64)
    tree = cKDTree(truth)
    nrm = _normals(truth)
    s, R, t = 1.0, np.eye(3), np.zeros(3)
    for _ in range(iterations):
        Q = s * P @ R.T + t
        d, j = tree.query(Q, distance_upper_bound=max_dist)
        ok = np.isfinite(d)
        if ok.sum() < 50:
            break
        q, n, x = truth[j[ok]], nrm[j[ok]], Q[ok]
        # linearised: n . ((1+ds) x + w x x + dt - q) = 0, unknowns ds, w (3), dt (3)
        A = np.concatenate([(n * x).sum(1, keepdims=True), np.cross(x, n), n], axis=1)
        b = (n * (q - x)).sum(1)
        sol, *_ = np.linalg.lstsq(A, b, rcond=None)
        ds, w, dt = sol[0], sol[1:4], sol[4:7]
        ang = np.linalg.norm(w)
        dR = np.eye(3)
        if ang > 1e-12:
            kx = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / ang
            dR = np.eye(3) + math.sin(ang) * kx + (1 - math.cos(ang)) * kx @ kx
        s, R, t = s * (1 + ds), dR @ R, (1 + ds) * (dR @ t) + dt
        if abs(ds) < 1e-7 and ang < 1e-8:
            break
    rot = math.degrees(math.acos(float(np.clip((np.trace(R) - 1) / 2, -1, 1))))
    return {"scale": float(s), "rot_deg": rot, "offset_mm": float(np.linalg.norm(t))}


def accuracy(points: np.ndarray, truth_points: np.ndarray, truth_labels: np.ndarray, *, soil_y_mm: float,
             completeness_mm: float = 1.0) -> dict:
    """The figures of the module doc for a cleaned cloud against the true surfaces (one frame, mm)."""
    from scipy.spatial import cKDTree

    P = np.asarray(points, dtype=np.float64)
    T = np.asarray(truth_points, dtype=np.float64)
    L = np.asarray(truth_labels)
    if len(P) == 0:
        raise ValueError("accuracy: the cloud is empty")
    d, j = cKDTree(T).query(P)
    stem_pts = L[j] == 1
    true_stem = T[L == 1]
    plant = T[(L == 1) | (L == 2)]
    out = {"mean_dist_mm": float(d.mean()), "median_dist_mm": float(np.median(d)),
           "p95_dist_mm": float(np.percentile(d, 95)),
           "stem_mean_dist_mm": float(d[stem_pts].mean()) if stem_pts.any() else None,
           "points": int(len(P)), "truth_samples": int(len(T))}
    if len(true_stem):
        ds, _ = cKDTree(P).query(true_stem, distance_upper_bound=completeness_mm)
        out["stem_completeness_1mm"] = float(np.isfinite(ds).mean())
        wc, wt = stem_width(P[stem_pts], true_stem, soil_y_mm)
        out["stem_width_mm"], out["stem_width_true_mm"] = wc, wt
        out["stem_width_rel_err"] = (wc / wt - 1.0) if (wc is not None and wt) else None
        wa, _ = stem_width(P, true_stem, soil_y_mm)
        out["stem_width_all_points_mm"] = wa
        out["stem_width_all_points_rel_err"] = (wa / wt - 1.0) if (wa is not None and wt) else None
    else:
        out.update(stem_completeness_1mm=None, stem_width_mm=None, stem_width_true_mm=None, stem_width_rel_err=None,
                   stem_width_all_points_mm=None, stem_width_all_points_rel_err=None)
    if len(plant):
        h_c, h_t = float(P[:, 1].max() - soil_y_mm), float(plant[:, 1].max() - soil_y_mm)
        out.update(height_mm=h_c, height_true_mm=h_t, height_rel_err=h_c / h_t - 1.0)
    else:
        out.update(height_mm=None, height_true_mm=None, height_rel_err=None)
    rigid = (L == 0) | (L == 1) | (L == 3)
    on_rigid = rigid[j]
    Tr = T[rigid][:: max(1, int(rigid.sum()) // 40_000)]  # smooth surfaces: planes need few samples
    fit = similarity_fit(P[on_rigid], Tr) if rigid.sum() >= 100 and on_rigid.sum() >= 100 else None
    out["scale_rel_err"] = 1.0 / fit["scale"] - 1.0 if fit else None  # fit maps cloud -> truth
    out["frame_fit"] = fit
    return out
