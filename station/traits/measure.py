"""The seed's morphological indicators (shared/seeds/000 section 2.6) and leaf area (004).

Input: a labelled cloud in the aligned frame (stem along +y, mm): label 0 pot or ground,
1 stem, 2 leaf, or every value >= 2 one leaf when leaves are labelled one by one. Every
trait comes with the method used and, where one can be given, an uncertainty; a trait
that cannot be measured is None with a message saying why (never a silent zero).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from station.circles import most_supported, triple_circles
from station.traits.leaf_area import leaf_area, separate_leaves
from station.traits.skeleton import Skeleton, SkeletonError, skeletonise

SCHEMA = "station.traits/1"
TRAIT_KEYS = ("plant_height_mm", "ground_diameter_mm", "stem_length_mm", "height_diameter_ratio",
              "leaf_area_mm2")
EXTRA_KEYS = ("ground_diameter_seed_mm", "stem_length_raw_mm", "crown_width_mm", "crown_height_mm")


@dataclass(frozen=True)
class TraitParams:
    ground_slice_mm: float = 5.0  # thickness of the stem slice for the ground diameter
    # where the base was inferred, the seen stem's taper over this span above the slice
    # start (in slices this thick) carries the diameter down to the base
    taper_span_mm: float = 20.0
    taper_slice_mm: float = 2.5
    taper_max_mm: float = 25.0  # no extrapolation over a longer unseen stretch
    # nor from slices that disagree: a taper whose uncertainty is over this fraction of the
    # slice's diameter is not a tube's (a grass culm among its leaf bases) and is not carried
    # (tuning seeds 5100-5111: pine stems 0.01-0.03, millet culms 0.14-0.91)
    taper_max_rel_uncertainty: float = 0.10
    # the stem's circle in a slice is the one most of its points lie on within this band
    # (the cloud's stem points lie 0.2-0.3 mm from the true surface); what the segmentation
    # wrongly calls stem beside it (a grass culm's leaf bases) stays off that circle
    ring_band_mm: float = 0.3
    ring_min_arc_deg: float = 180.0  # a circle seen over less of its round is a fragment's
    ground_gap_max_mm: float = 30.0  # a soil level further below the stem's lowest point is not its foot
    skeleton_step_mm: float = 3.0  # spacing of the refined skeleton's slices
    raw_spacing_mm: float = 6.0  # pooling of the contracted points into raw skeleton points
    refine_iterations: int = 3
    leaf_area: bool = False
    leaf_link_mm: float = 3.0  # leaf points closer than this belong to the same leaf
    min_leaf_points: int = 30


@dataclass
class Measured:
    values: dict  # key -> float | None
    methods: dict  # key -> {"method": str, "uncertainty": float | None, ...}
    messages: list[str]
    leaves: list[dict] | None
    skeleton: Skeleton | None
    diameter_slice: np.ndarray | None  # the stem points of the ground-diameter slice
    counts: dict = field(default_factory=dict)
    geometry: dict = field(default_factory=dict)  # what the sheet draws (heights, slice planes)

    def record(self) -> dict:
        """The traits part of stages/traits.json (docs/traits.md)."""
        out = {"schema": SCHEMA, "units": "mm"}
        for k in TRAIT_KEYS + EXTRA_KEYS:
            v = self.values.get(k)
            out[k] = None if v is None or not math.isfinite(v) else round(float(v), 4)
        out["methods"] = self.methods
        out["messages"] = list(self.messages)
        if self.leaves is not None:
            out["leaves"] = self.leaves
        out["counts"] = self.counts
        if self.skeleton is not None:
            out["skeleton"] = {"raw_points": int(len(self.skeleton.raw)),
                               "refined_points": int(len(self.skeleton.refined)),
                               "refined_length_per_iteration_mm": [round(x, 3) for x in self.skeleton.iterations],
                               "radius_limit_mm": round(self.skeleton.radius_limit_mm, 3),
                               "gaps": self.skeleton.gaps, **self.skeleton.info}
        return out


def _top_spread(y: np.ndarray, k: int = 10) -> float:
    """How far the k-th most extreme value lies from the extreme: the sampling/noise scale of a max."""
    if len(y) < k + 1:
        return float("nan")
    s = np.sort(y)
    return float(s[-1] - s[-k])


def circle_fit(xy: np.ndarray) -> tuple[float, float, np.ndarray]:
    """Robust circle fit (algebraic start, then soft-L1 geometric least squares): (radius,
    standard error of the radius, centre)."""
    from scipy.optimize import least_squares

    x, y = xy[:, 0], xy[:, 1]
    A = np.stack([x, y, np.ones_like(x)], 1)
    b = x * x + y * y
    c, *_ = np.linalg.lstsq(A, b, rcond=None)
    cx, cy = c[0] / 2, c[1] / 2
    r0 = math.sqrt(max(c[2] + cx * cx + cy * cy, 1e-12))

    def res(p):
        return np.hypot(x - p[0], y - p[1]) - p[2]

    fit = least_squares(res, [cx, cy, r0], loss="soft_l1", f_scale=max(0.1 * r0, 1e-3))
    r = float(abs(fit.x[2]))
    resid = fit.fun
    dof = max(len(x) - 3, 1)
    s2 = float(resid @ resid) / dof
    try:
        cov = np.linalg.inv(fit.jac.T @ fit.jac) * s2
        se = float(math.sqrt(max(cov[2, 2], 0.0)))
    except np.linalg.LinAlgError:
        se = float("nan")
    return r, se, fit.x[:2]


def ring_fit(xy: np.ndarray, max_radius: float, band: float = 0.3, trials: int = 2000,
             seed: int = 0) -> tuple[float, float, np.ndarray, int, float]:
    """The circle most points of a stem slice lie on: RANSAC over circles through three of
    the points (radius up to `max_radius`), the one with the most points within `band`,
    then `circle_fit` on those points. Returns (radius, its standard error, centre, the
    points within `band` of the refitted circle, the arc in degrees they cover).

    Why: a least-squares circle, even a robust one, is pulled towards whatever else lies in
    the slice, and on a grass culm the segmentation calls the leaf bases around it stem
    (docs/traits.md); the culm's section is still the one circle its points share.
    Deterministic (`seed`), so a cloud always gives the same diameter."""
    xy = np.asarray(xy, dtype=np.float64)
    n = len(xy)
    if n < 3:
        raise ValueError(f"ring_fit: {n} points, need 3")
    ux, uy, rr = triple_circles(xy, np.random.default_rng(seed), trials, (band, max_radius))
    on = most_supported(xy, ux, uy, rr, band)[1] if len(rr) else np.ones(n, bool)
    if on.sum() < 3:
        on = np.ones(n, bool)
    r, se, centre = circle_fit(xy[on])
    on = np.abs(np.hypot(xy[:, 0] - centre[0], xy[:, 1] - centre[1]) - r) < band
    if on.sum() == 0:
        return r, se, centre, 0, 0.0
    ang = np.sort(np.arctan2(xy[on, 1] - centre[1], xy[on, 0] - centre[0]))
    gap = float(np.max(np.diff(np.concatenate([ang, [ang[0] + 2 * math.pi]]))))
    return r, se, centre, int(on.sum()), math.degrees(2 * math.pi - gap)


def _taper_to_base(stem: np.ndarray, t: np.ndarray, use: np.ndarray, base: np.ndarray, n0: np.ndarray,
                   t0: float, p: TraitParams, max_radius: float, t_base: float = 0.0) -> dict | None:
    """The seen stem's diameter carried down its taper to the base (t = 0) when the lowest
    `t0` mm of the stem were not seen: circle fits of `taper_slice_mm` slices over
    `taper_span_mm` from t0 (`ring_fit`), a Theil-Sen line through them, its value at `t_base` (0, or
    below 0 where the skeleton was carried down to the soil).

    Why: the seed's W is the diameter at the soil; the cameras see the stem only from the
    pot's lid up (t0 is 5-10 mm on the simulated pots), and a stem tapers (on the tuning
    seedlings the seen slice read 2-7 % under the diameter at the soil, varying with the
    pot). A slope that widens upwards (a bulge, a fragment) is not carried (slope 0)."""
    from scipy.stats import theilslopes

    if t0 - t_base <= 0.5 or t0 - t_base > p.taper_max_mm:
        return None
    e1, e2 = _basis(n0)
    ts, ds = [], []
    for a in np.arange(t0, t0 + p.taper_span_mm - 1e-9, p.taper_slice_mm):
        q = stem[use & (t >= a) & (t < a + p.taper_slice_mm)]
        if len(q) < 8:
            continue
        xy = np.stack([(q - base) @ e1, (q - base) @ e2], 1)
        r = ring_fit(xy, max_radius, p.ring_band_mm)[0]
        ts.append(a + p.taper_slice_mm / 2)
        ds.append(2 * r)
    if len(ts) < 4:
        return None
    ts, ds = np.asarray(ts), np.asarray(ds)
    slope, _, lo, hi = theilslopes(ds, ts)
    slope = min(float(slope), 0.0)
    d0 = float(np.median(ds - slope * ts))
    resid = ds - (d0 + slope * ts)
    u = math.hypot(1.2533 * float(np.std(resid)) / math.sqrt(len(ts)),
                   0.5 * float(hi - lo) / 1.96 * float(ts.mean() - t_base))
    return {"diameter": d0 + slope * t_base, "taper_mm_per_mm": round(-slope, 5), "slices": int(len(ts)),
            "uncertainty": u}


def _basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    e1 = np.cross(n, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)


def measure(points: np.ndarray, labels: np.ndarray, params: TraitParams = TraitParams(),
            inferred: np.ndarray | None = None, ground_y: float | None = None,
            top_cut: str | None = None) -> Measured:
    """`inferred` (N,) bool marks points whose surface was inferred, not seen as a
    silhouette (the reconstruction's stem inside the crown and below the rim): they count
    for the skeleton, the height and the length, but the ground diameter is measured on
    the lowest stem the cameras saw, since the inferred surface is a staircase of cells.
    `ground_y`: the soil's level where it was measured (the reconstruction's sweep): a
    stem stands on the soil, so when its lowest point lies above that level (its foot
    hidden by the wall or needles) height, length and diameter are taken down to it.
    `top_cut`: why the plant's top is not in the cloud (it left every camera's frame), or
    None: the height, the crown's height and the ratio are then not measured, since the
    cloud's top is the frame's."""
    P = np.asarray(points, dtype=np.float64)
    lab = np.asarray(labels).astype(np.int64)
    if P.ndim != 2 or P.shape[1] != 3 or len(lab) != len(P):
        raise ValueError(f"points (N,3) and labels (N,) expected, got {P.shape} and {lab.shape}")
    seen = np.ones(len(P), bool) if inferred is None else ~np.asarray(inferred, bool).reshape(-1)
    if len(seen) != len(P):
        raise ValueError(f"inferred (N,) expected for {len(P)} points, got {len(seen)}")
    stem = P[lab == 1]
    stem_seen = seen[lab == 1]
    leaf_mask = lab >= 2
    leaf = P[leaf_mask]
    values: dict = {}
    methods: dict = {}
    messages: list[str] = []
    counts = {"points": int(len(P)), "pot": int((lab == 0).sum()), "stem": int(len(stem)), "leaf": int(len(leaf))}
    geometry: dict = {}
    if counts["pot"] == 0:
        messages.append("no pot points: the cloud's frame cannot be checked against the pot (traits are "
                        "measured in the cloud's own frame, +y up)")
    if len(stem) == 0:
        messages.append("no stem points in the segments: height from the leaves only is not the seed's "
                        "height; ground diameter, stem length and ratio not measured")
    # plant height (seed eq. 8): top of the leaves minus the bottom of the stem
    # the stem's foot: its lowest point, or the soil below it where the soil was measured
    foot, on_soil = None, False
    if len(stem):
        lowest = float(stem[:, 1].min())
        foot = lowest
        if ground_y is not None and math.isfinite(ground_y) and 0.0 < lowest - ground_y <= params.ground_gap_max_mm:
            foot, on_soil = float(ground_y), True
            messages.append(f"the stem's lowest point lies {lowest - ground_y:.1f} mm above the measured soil: "
                            f"height, length and ground diameter are taken down to the soil")
    if top_cut:
        messages.append(f"{top_cut}: plant height, crown height and ratio not measured")
    elif len(stem) and len(leaf):
        top, bottom = float(leaf[:, 1].max()), foot
        values["plant_height_mm"] = top - bottom
        u = math.hypot(_top_spread(leaf[:, 1]), _top_spread(-stem[:, 1]))
        methods["plant_height_mm"] = {
            "method": "max y of leaf points - " + ("the measured soil level below the stem's lowest point" if on_soil
                                                  else "min y of stem points (seed eq. 8)"),
            "uncertainty_mm": None if math.isnan(u) else round(u, 3)}
        geometry["height_y"] = [bottom, top]
    elif len(stem):
        messages.append("no leaf points: plant height not measured (the seed's height is to the top leaf)")
    # crown (leaf cloud) extents, percentiles against stray points
    if len(leaf) >= 10:
        lo, hi = np.percentile(leaf, 0.5, axis=0), np.percentile(leaf, 99.5, axis=0)
        values["crown_width_mm"] = float(((hi[0] - lo[0]) + (hi[2] - lo[2])) / 2)
        methods["crown_width_mm"] = {"method": "((x range) + (z range)) / 2 of leaf points, 0.5-99.5 percentile",
                                     "uncertainty_mm": None}
        if not top_cut:
            values["crown_height_mm"] = float(leaf[:, 1].max() - lo[1])
            methods["crown_height_mm"] = {"method": "max y - 0.5 percentile y of leaf points", "uncertainty_mm": None}
    sk: Skeleton | None = None
    dslice = None
    if len(stem):
        try:
            sk = skeletonise(stem, step_mm=params.skeleton_step_mm, raw_spacing_mm=params.raw_spacing_mm,
                             iterations=params.refine_iterations)
        except SkeletonError as e:
            messages.append(f"{e}: ground diameter, stem length and ratio not measured")
    if sk is not None:
        T = sk.refined
        n0 = T[1] - T[0]
        n0 /= np.linalg.norm(n0)
        q = stem - T[0]
        t = q @ n0
        # the foot below the skeleton's first point: straight down its first direction to the
        # stem's lowest point, or to the soil where that was measured below it
        extension = 0.0
        if foot is not None and foot < T[0][1] and n0[1] > 0.2:
            extension = float((T[0][1] - foot) / n0[1])
        radial = np.linalg.norm(q - np.outer(t, n0), axis=1)
        near = radial <= sk.radius_limit_mm
        # the slice starts at the base, or at the lowest stem the cameras saw when the base was inferred
        t0 = max(0.0, float(t[near & stem_seen].min())) if np.any(near & stem_seen) else 0.0
        m = (t >= t0) & (t < t0 + params.ground_slice_mm) & near & stem_seen
        dslice = stem[m]
        base = T[0] + t0 * n0
        geometry["slice"] = {"base": base.tolist(), "normal": n0.tolist(), "thickness_mm": params.ground_slice_mm}
        if len(dslice) >= 8:
            w_seed = float(((dslice[:, 0].max() - dslice[:, 0].min()) + (dslice[:, 2].max() - dslice[:, 2].min())) / 2)
            values["ground_diameter_seed_mm"] = w_seed
            methods["ground_diameter_seed_mm"] = {
                "method": f"((x max - x min) + (z max - z min)) / 2 of the stem slice from the base (or the "
                          f"lowest stem the cameras saw, where the base was inferred) {params.ground_slice_mm:g} mm "
                          f"up the refined skeleton (seed eq. 9)", "uncertainty_mm": None}
            e1, e2 = _basis(n0)
            xy = np.stack([(dslice - base) @ e1, (dslice - base) @ e2], 1)
            r, se, _, on_ring, arc = ring_fit(xy, sk.radius_limit_mm, params.ring_band_mm)
            taper = _taper_to_base(stem, t, near & stem_seen, T[0], n0, t0, params, sk.radius_limit_mm,
                                   t_base=-extension)
            if taper is not None and taper["uncertainty"] > params.taper_max_rel_uncertainty * 2 * r:
                messages.append(f"the stem's taper above the ground slice is uncertain ({taper['uncertainty']:.2f} mm "
                                f"on a {2 * r:.2f} mm stem: its slices are not one tube): not carried down to the "
                                f"base, the ground slice alone gives the diameter")
                taper = None
            ring = {"ring_points": on_ring, "ring_arc_deg": round(arc, 1)}
            if taper is not None and 0.5 * w_seed <= taper["diameter"] <= 1.5 * w_seed:
                values["ground_diameter_mm"] = taper["diameter"]
                methods["ground_diameter_mm"] = {
                    "method": f"the stem's circle (RANSAC, then soft-L1 on its points) in {params.taper_slice_mm:g} mm "
                              f"slices of the seen stem over {params.taper_span_mm:g} mm from the slice start, carried "
                              f"down their taper (Theil-Sen line) to the base",
                    "uncertainty_mm": round(taper["uncertainty"], 4),
                    "slice_points": int(len(dslice)), "slice_start_mm": round(t0, 3),
                    "slice_circle_fit_mm": round(2 * r, 4), "taper_mm_per_mm": taper["taper_mm_per_mm"],
                    "taper_slices": taper["slices"], **ring}
            elif arc >= params.ring_min_arc_deg:
                values["ground_diameter_mm"] = 2 * r
                methods["ground_diameter_mm"] = {
                    "method": "the stem's circle in the same slice, in the plane perpendicular to the skeleton "
                              "(RANSAC: the circle most slice points lie on, then soft-L1 on those points)",
                    "uncertainty_mm": None if math.isnan(se) else round(2 * se, 4),
                    "slice_points": int(len(dslice)), "slice_start_mm": round(t0, 3), **ring}
            else:  # a slice whose points cover too little of any circle (a fragment): the fit means nothing
                values["ground_diameter_mm"] = w_seed
                methods["ground_diameter_mm"] = {"method": f"seed eq. 9 (the stem's circle, {2 * r:.2f} mm, is seen over "
                                                           f"{arc:.0f} deg of its round only)",
                                                 "uncertainty_mm": None, "slice_points": int(len(dslice)), **ring}
                messages.append(f"ground slice is not a ring (its circle, {2 * r:.2f} mm, is seen over {arc:.0f} deg "
                                f"only; extent {w_seed:.2f} mm): ground diameter from the seed's formula")
        else:
            messages.append(f"ground slice holds {len(dslice)} stem points (need 8): ground diameter not measured")
        if sk.gaps:
            g = sk.gaps[0]
            messages.append(f"stem broken: no stem points over {g['length_mm']:.0f} mm from y = {g['at_mm'][1]:.0f} mm; "
                            f"stem length not measured")
        else:
            values["stem_length_mm"] = sk.refined_length + extension
            it = sk.iterations
            u = abs(it[-1] - it[-2]) if len(it) >= 2 else float("nan")
            methods["stem_length_mm"] = {
                "method": f"length of the refined skeleton (seed eq. 10; {len(it)} plane-method iterations, "
                          f"{params.skeleton_step_mm:g} mm slices)",
                "uncertainty_mm": None if math.isnan(u) else round(u, 3)}
            values["stem_length_raw_mm"] = sk.raw_length + extension
            methods["stem_length_raw_mm"] = {"method": "length of the raw (contracted, NN-sorted) skeleton",
                                              "uncertainty_mm": None}
            if extension > 0:
                for k in ("stem_length_mm", "stem_length_raw_mm"):
                    methods[k]["method"] += (" + a straight foot down to the measured soil" if on_soil
                                             else " + a straight foot down to the stem's lowest point")
                    methods[k]["foot_mm"] = round(extension, 3)
        for f in sk.info.get("top_fragments", []):
            if f["above_mm"] > 0:
                messages.append(f"the skeleton stops below a {f['gap_mm']:.0f} mm gap at y = {f['at_mm'][1]:.0f} mm: "
                                f"the {f['above_mm']:.0f} mm of stem above it, shorter than the gap, is not the stem "
                                f"going on and was left out")
            else:
                messages.append(f"the skeleton ends at the last stem points, y = {f['at_mm'][1]:.0f} mm (its guide ran "
                                f"{f['gap_mm']:.0f} mm on past them)")
        if sk.info.get("detached_stem_parts"):
            messages.append(f"{sk.info['detached_stem_parts']} stem part(s) not connected to the main stem were "
                            f"left out of the skeleton")
    H, W = values.get("plant_height_mm"), values.get("ground_diameter_mm")
    if H is not None and W:
        values["height_diameter_ratio"] = H / W
        uh = methods["plant_height_mm"]["uncertainty_mm"] or 0.0
        uw = methods["ground_diameter_mm"]["uncertainty_mm"] or 0.0
        methods["height_diameter_ratio"] = {"method": "H / W (seed eq. 11), W as ground_diameter_mm",
                                            "uncertainty": round(H / W * math.hypot(uh / H, uw / W), 4)}
    elif len(stem) and not top_cut:
        messages.append("height-to-diameter ratio not measured (needs plant height and ground diameter)")
    # leaf area: given per-leaf labels (>= 3 present) or connected components of the leaf points
    leaves = None
    if params.leaf_area:
        if len(leaf) < params.min_leaf_points:
            messages.append(f"{len(leaf)} leaf points: leaf area not measured")
        else:
            given = np.unique(lab[leaf_mask])
            if len(given) > 1 or given[0] != 2:
                ids, how = lab[leaf_mask], "given per-leaf labels"
            else:
                comp = separate_leaves(leaf, params.leaf_link_mm, params.min_leaf_points, stem=stem)
                ids, how = np.where(comp >= 0, comp + 2, -1), f"connected components at {params.leaf_link_mm:g} mm away from the stem"
            leaves = []
            total, unc = 0.0, 0.0
            for lid in np.unique(ids):
                if lid < 0:
                    continue
                la = leaf_area(leaf[ids == lid])
                leaves.append({"label": int(lid), "area_mm2": round(la.area, 3), "points": la.points,
                               "uncertainty_mm2": round(la.uncertainty, 3)})
                total += la.area
                unc += la.uncertainty
            dropped = int((ids < 0).sum())
            values["leaf_area_mm2"] = total
            methods["leaf_area_mm2"] = {
                "method": "one-sided area of a local surface triangulation (MLS plane projection, robust-laplacian "
                          f"mass, edge correction), summed over leaves ({how})",
                "uncertainty_mm2": round(unc, 3), "leaves": len(leaves), "fragment_points_left_out": dropped}
    return Measured(values, methods, messages, leaves, sk, dslice, counts, geometry)
