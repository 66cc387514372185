"""Camera intrinsics by Zhang's method (OpenCV), with the lens model chosen from the data.

A real rig often cannot determine every parameter: a narrow lens far from a small board
sees the principal point, the distortion and the focal length trade against each other,
and a free solve then lands on a focal length a few per cent off at a lower RMS. So the
model is chosen: starting from the focal lengths alone (centre fixed, no distortion),
each group (k1, principal point, then tangential once the centre is free, and k2 once k1
is free for a wide field) is freed only if

- the views it was not fitted on are predicted better (held-out reprojection error,
  K folds over views; a held-out view gets its own pose from PnP), and
- the data determine it: its standard deviation, from the Jacobian's covariance scaled by
  the measured residual variance, moves the image corner by at most `max_std_px` (1 px at
  1280 px of image width, the same angle on a wider sensor: `std_limit_px`), and
- the result stays physical (principal point, aspect).

Views are put in a canonical order (by content) first, so the answer does not depend on
the order of the images. A view the others do not predict (held-out residual far above
the rest) is dropped and reported; if many views disagree, the images do not come from
one unchanged camera (`CameraMoved`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from station.calibration.corners import Detection
from station.calibration.errors import CameraMoved, CalibrationRejected, NotEnoughPoses
from station.camera_model import Intrinsics

GROUPS = ("k1", "centre", "tangential", "k2")  # the order in which they are offered
GROUP_PARAMS = {"focal": ("fx", "fy"), "k1": ("k1",), "centre": ("cx", "cy"), "tangential": ("p1", "p2"),
                "k2": ("k2",)}
# Near the centre, tangential terms act like a shift of the principal point, and k2 refines
# k1: freeing either without the other would free the same thing in disguise.
REQUIRES = {"tangential": "centre", "k2": "k1"}
REQUIRES_WHY = {"tangential": "with the centre fixed it would stand in for a centre shift",
                "k2": "k2 only refines k1"}
NARROW_FIELD_R = 0.3  # image half-diagonal / focal below which k2 is not offered


@dataclass(frozen=True)
class IntrinsicsLimits:
    """Physical bounds a solution must meet and the model selection's settings."""

    focal_tolerance_rel: float = 0.05  # |f / f_lens - 1|
    max_aspect_rel: float = 0.01  # |fy / fx - 1|: sensors have square pixels
    max_principal_offset_rel: float = 0.05  # of the image width / height
    max_rms_px: float = 0.5
    min_images: int = 8
    outlier_factor: float = 3.0  # a view is an outlier above factor x median held-out residual ...
    outlier_floor_px: float = 0.25  # ... and above this
    max_outlier_fraction: float = 0.25  # more outliers than this = the views disagree
    moved_chi2: float = 50.0  # a view whose own focal length fits this much better (chi-square) disagrees
    model: str = "auto"  # or a forced model, e.g. "focal+k1+centre" (calibration.intrinsics_model)
    max_std_px: float = 1.0  # a freed parameter's 1-sigma effect at the image corner, in pixels of a
    # 1280 px wide image: wider images scale it (std_limit_px), narrower ones keep 1 px
    min_gain_rel: float = 0.0  # held-out RMS must drop by this fraction to free a group (0: not get worse)
    folds: int = 4


def std_limit_px(lim: IntrinsicsLimits, width: int) -> float:
    """The determinability limit in this image's pixels: `max_std_px` at 1280 px of width, the
    same angle of view on a wider sensor (3 px at 3840), never below `max_std_px` on a
    narrower one (a detection's noise is a fraction of a pixel whatever the size). Why: at
    3840 x 2748 the principal point's 1-sigma moved the corner by 1.13 px, a third of the angle
    that passes at 1280, and the centre left fixed at the image's middle made the views
    disagree on the focal length by 0.2 % (the camera seemed to have moved)."""
    return float(lim.max_std_px) * max(1.0, float(width) / 1280.0)


def parse_model(text: str) -> tuple[str, ...] | None:
    """"auto" -> None; "focal+k1+centre" -> ("k1", "centre"). Raises ValueError with the choices."""
    t = (text or "auto").strip().lower()
    if t == "auto":
        return None
    parts = [p.strip() for p in t.split("+")]
    bad = [p for p in parts[1:] if p not in GROUPS]
    if parts[0] != "focal" or bad or len(set(parts)) != len(parts):
        raise ValueError(f"intrinsics model {text!r}: expected 'auto' or 'focal' followed by any of "
                         f"+{', +'.join(GROUPS)} (e.g. 'focal+k1+centre')")
    return tuple(g for g in GROUPS if g in parts[1:])


def model_name(groups: tuple[str, ...]) -> str:
    return "+".join(("focal",) + tuple(g for g in GROUPS if g in groups))


def model_flags(groups: tuple[str, ...]) -> int:
    flags = cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_K3
    if "k1" not in groups:
        flags |= cv2.CALIB_FIX_K1
    if "k2" not in groups:
        flags |= cv2.CALIB_FIX_K2
    if "centre" not in groups:
        flags |= cv2.CALIB_FIX_PRINCIPAL_POINT
    if "tangential" not in groups:
        flags |= cv2.CALIB_ZERO_TANGENT_DIST
    return flags


def offered_groups(nominal: Intrinsics) -> tuple[str, ...]:
    """k2 only for a wide field: on a narrow one k2 r^4 is a fraction of a pixel."""
    r_max = float(np.hypot(nominal.width, nominal.height) / 2 / nominal.fx)
    return tuple(g for g in GROUPS if g != "k2" or r_max >= NARROW_FIELD_R)


@dataclass
class Fit:
    """One solve of one model on a set of views."""

    groups: tuple[str, ...]
    intrinsics: Intrinsics
    rms_px: float
    per_view: np.ndarray  # RMS per view (px)
    rvecs: list
    tvecs: list
    residuals: list  # (N, 2) per view, detected - projected
    std: dict[str, float] = field(default_factory=dict)  # free parameter -> 1 sigma
    heldout: np.ndarray | None = None  # held-out RMS per view (px)
    fold_intr: list = field(default_factory=list)  # the camera each view was predicted with

    def with_heldout(self, dets, obj, nominal, folds: int) -> "Fit":
        self.heldout = heldout_rms(dets, obj, nominal, self.groups, folds, start=self.intrinsics,
                                   fold_intr=self.fold_intr)
        return self

    @property
    def sigma2(self) -> float:
        """The measured residual variance per coordinate (dof-corrected)."""
        m = sum(r.size for r in self.residuals)
        p = 6 * len(self.residuals) + len(_freed(self.groups))
        return sum(float(np.sum(r * r)) for r in self.residuals) / max(m - p, 1)

    @property
    def heldout_rms(self) -> float:
        return float(np.sqrt(np.mean(self.heldout ** 2))) if self.heldout is not None else float("nan")


def _fit(dets: list[Detection], obj: np.ndarray, nominal: Intrinsics, groups: tuple[str, ...],
         with_std: bool = False, start: Intrinsics | None = None) -> Fit:
    objs = [obj.astype(np.float32)] * len(dets)
    imgs = [d.corners.astype(np.float32).reshape(-1, 1, 2) for d in dets]
    size = (nominal.width, nominal.height)
    s = start or nominal
    K0 = np.array([[s.fx, 0, s.cx if "centre" in groups else nominal.cx],
                   [0, s.fy, s.cy if "centre" in groups else nominal.cy], [0, 0, 1.0]])
    d0 = np.zeros(5)
    if start is not None:
        d0[:4] = [start.dist[0] if "k1" in groups else 0.0, start.dist[1] if "k2" in groups else 0.0,
                  *(start.dist[2:4] if "tangential" in groups else (0.0, 0.0))]
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 30, 1e-9)
    flags = model_flags(groups)
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(objs, imgs, size, K0, d0, flags=flags, criteria=crit)
    dist = np.asarray(dist, float).ravel()[:5]
    intr = Intrinsics(nominal.width, nominal.height, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]),
                      float(K[1, 2]), tuple(float(x) for x in dist))
    res = []
    for d, rv, tv in zip(dets, rvecs, tvecs):
        proj, _ = cv2.projectPoints(obj, rv, tv, K, dist)
        res.append(d.corners - proj.reshape(-1, 2))
    per = np.array([float(np.sqrt(np.mean(np.sum(r * r, axis=1)))) for r in res])
    fit = Fit(tuple(groups), intr, float(rms), per, list(rvecs), list(tvecs), res)
    if with_std:
        fit.std = _std(fit, obj)
    return fit


_JAC_COL = {"fx": 6, "fy": 7, "cx": 8, "cy": 9, "k1": 10, "k2": 11, "p1": 12, "p2": 13}


def _std(fit: Fit, obj: np.ndarray) -> dict[str, float]:
    """1-sigma of the free intrinsics: the covariance sigma^2 (J^T J)^-1 of the full problem
    (every view's pose too), via the Schur complement over the poses, with sigma^2 the
    measured residual variance (the same figures as cv2.calibrateCameraExtended)."""
    names = _freed(fit.groups)
    cols = [_JAC_COL[n] for n in names]
    I = fit.intrinsics
    S = np.zeros((len(cols), len(cols)))
    for rv, tv in zip(fit.rvecs, fit.tvecs):
        _, J = cv2.projectPoints(obj, rv, tv, I.K, np.asarray(I.dist, float))
        Jp, Ji = J[:, :6], J[:, cols]
        V = Jp.T @ Jp
        W = Jp.T @ Ji
        S += Ji.T @ Ji - W.T @ np.linalg.solve(V, W)
    try:
        cov = fit.sigma2 * np.linalg.inv(S)
    except np.linalg.LinAlgError:
        return {n: float("inf") for n in names}
    return {n: float(np.sqrt(max(cov[i, i], 0.0))) for i, n in enumerate(names)}


def _pnp(obj: np.ndarray, uv: np.ndarray, intr: Intrinsics):
    K, dist = intr.K, np.asarray(intr.dist, float)
    ok, rv, tv = cv2.solvePnP(obj, uv, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        ok, rv, tv = cv2.solvePnP(obj, uv, K, dist)
    return cv2.solvePnPRefineLM(obj, uv, K, dist, rv, tv)


def pnp_rms(obj: np.ndarray, uv: np.ndarray, intr: Intrinsics) -> float:
    """RMS of one view reprojected with its own best pose under `intr`."""
    rv, tv = _pnp(obj, uv, intr)
    proj, _ = cv2.projectPoints(obj, rv, tv, intr.K, np.asarray(intr.dist, float))
    e = uv - proj.reshape(-1, 2)
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1))))


def fold_of(n: int, folds: int) -> np.ndarray:
    """Views are in canonical order; fold = index mod K (deterministic, order-free)."""
    return np.arange(n) % max(2, min(folds, n))


def heldout_rms(dets: list[Detection], obj: np.ndarray, nominal: Intrinsics, groups: tuple[str, ...],
                folds: int, start: Intrinsics | None = None, fold_intr: list | None = None) -> np.ndarray:
    """Per view: RMS when the camera is fitted on the other folds only (`fold_intr`, if
    given, receives the camera each view was predicted with)."""
    f = fold_of(len(dets), folds)
    out = np.zeros(len(dets))
    if fold_intr is not None:
        fold_intr[:] = [None] * len(dets)
    for k in np.unique(f):
        train = [d for d, fk in zip(dets, f) if fk != k]
        intr = _fit(train, obj, nominal, groups, start=start).intrinsics
        for i in np.nonzero(f == k)[0]:
            out[i] = pnp_rms(obj, dets[i].corners, intr)
            if fold_intr is not None:
                fold_intr[i] = intr
    return out


def focal_change_chi2(obj: np.ndarray, uv: np.ndarray, intr: Intrinsics, sigma2: float) -> tuple[float, float]:
    """How much better one view would fit if its own focal length could change (a refocused
    or zoomed lens): the score test at the view's best pose, i.e. the chi-square of the
    improvement with the measured residual variance `sigma2` (about 1 for a view of the
    same camera), and the relative focal change it points to."""
    rv, tv = _pnp(obj, uv, intr)
    dist = np.asarray(intr.dist, float)
    proj, J = cv2.projectPoints(obj, rv, tv, intr.K, dist)
    r = (uv - proj.reshape(-1, 2)).ravel()
    A = np.column_stack([J[:, :6], J[:, 6] * intr.fx + J[:, 7] * intr.fy])  # pose, focal scale
    g = A.T @ r
    try:
        step = np.linalg.solve(A.T @ A, g)
    except np.linalg.LinAlgError:
        return 0.0, 0.0
    return max(0.0, float(g @ step)) / sigma2, float(step[6])


def corner_effect_px(std: dict[str, float], intr: Intrinsics) -> dict[str, float]:
    """Each parameter's 1-sigma as a shift (px) of the image corner farthest from the centre."""
    xc = max(intr.cx, intr.width - 1 - intr.cx) / intr.fx
    yc = max(intr.cy, intr.height - 1 - intr.cy) / intr.fy
    r2 = xc * xc + yc * yc
    f = 0.5 * (intr.fx + intr.fy)
    scale = {"fx": xc, "fy": yc, "cx": 1.0, "cy": 1.0, "k1": f * r2 ** 1.5, "k2": f * r2 ** 2.5,
             "p1": f * (r2 + 2 * max(xc, yc) ** 2), "p2": f * (r2 + 2 * max(xc, yc) ** 2)}
    return {k: float(v * scale[k]) for k, v in std.items()}


def check_bounds(intr: Intrinsics, nominal: Intrinsics, rms: float, lim: IntrinsicsLimits, camera: str) -> None:
    """Raise CalibrationRejected with a technician's next step if the result is unphysical."""
    why = bounds_problem(intr, nominal, lim, camera)
    if why:
        raise CalibrationRejected(why)
    if rms > lim.max_rms_px:
        raise CalibrationRejected(
            f"camera {camera}: RMS reprojection error {rms:.3f} px exceeds {lim.max_rms_px:.3f} px: check that "
            f"the board is flat and sharp (focus, exposure) and hold it still; then calibrate again")


def bounds_problem(intr: Intrinsics, nominal: Intrinsics, lim: IntrinsicsLimits, camera: str) -> str:
    rel = intr.fx / nominal.fx - 1.0
    if abs(rel) > lim.focal_tolerance_rel:
        return (f"camera {camera}: focal length {intr.fx:.1f} px is {rel * 100:+.1f} % from the {nominal.fx:.1f} px "
                f"that the lens and sensor predict (tolerance {lim.focal_tolerance_rel * 100:.1f} %): check "
                f"focal_mm / pixel_um in the station config, calibration.board_square_mm, and that the lens "
                f"is the one configured; then calibrate again")
    if abs(intr.fy / intr.fx - 1.0) > lim.max_aspect_rel:
        return (f"camera {camera}: fy/fx = {intr.fy / intr.fx:.4f}, but pixels are square: the board poses were "
                f"too alike (tilt it more, left/right and up/down) or the board is not flat; capture again")
    dx, dy = intr.cx - nominal.cx, intr.cy - nominal.cy
    if abs(dx) > lim.max_principal_offset_rel * nominal.width or abs(dy) > lim.max_principal_offset_rel * nominal.height:
        return (f"camera {camera}: principal point ({intr.cx:.1f}, {intr.cy:.1f}) is ({dx:+.1f}, {dy:+.1f}) px from "
                f"the image centre (limit {lim.max_principal_offset_rel * 100:.0f} % of the image): cover the "
                f"image corners and tilt the board more, then calibrate again")
    return ""


@dataclass
class IntrinsicsResult:
    intrinsics: Intrinsics
    rms_px: float
    per_image_rms: dict[str, float]  # source -> rms of the final solve's images
    outliers: dict[str, float]  # source -> held-out rms, dropped
    first_rms_px: float
    rvecs: list[np.ndarray] = field(default_factory=list)
    tvecs: list[np.ndarray] = field(default_factory=list)
    residuals: list[np.ndarray] = field(default_factory=list)  # per kept image (N, 2) px
    kept: list[Detection] = field(default_factory=list)
    model: dict = field(default_factory=dict)  # name, freed, forced, why, candidates
    heldout_per_image: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"intrinsics": self.intrinsics.to_dict(), "rms_px": self.rms_px,
                "first_rms_px": self.first_rms_px, "per_image_rms_px": self.per_image_rms,
                "heldout_rms_px": self.heldout_per_image, "outliers_rms_px": self.outliers,
                "images": [d.source for d in self.kept], "model": self.model}


def canonical(dets: list[Detection]) -> list[Detection]:
    """One order for one set of views, whatever order they came in (content, then name)."""
    return sorted(dets, key=lambda d: (np.round(d.corners, 6).tobytes(), d.source))


def select_model(dets: list[Detection], obj: np.ndarray, nominal: Intrinsics, lim: IntrinsicsLimits,
                 camera: str) -> tuple[Fit, dict]:
    """Greedy forward selection over GROUPS (see the module text); returns the chosen fit
    (with held-out residuals) and the record of every candidate and why it was or was not taken."""
    forced = parse_model(lim.model)
    if forced is not None:
        fit = _fit(dets, obj, nominal, forced, with_std=True)
        fit.with_heldout(dets, obj, nominal, lim.folds)
        return fit, {"name": model_name(forced), "freed": _freed(forced), "forced": True,
                     "why": f"forced by the station file (calibration.intrinsics_model = {lim.model!r})",
                     "std_px": corner_effect_px(fit.std, fit.intrinsics), "heldout_rms_px": fit.heldout_rms,
                     "candidates": []}
    cur = _fit(dets, obj, nominal, (), with_std=True)
    cur.with_heldout(dets, obj, nominal, lim.folds)
    cands = [_candidate_record((), cur, "base model: focal lengths only, centre fixed, no distortion", True)]
    reasons = []
    for g in offered_groups(nominal):
        need = REQUIRES.get(g)
        if need and need not in cur.groups:
            reasons.append(f"{g} not tried: it needs {need} free ({REQUIRES_WHY[g]})")
            continue
        groups = tuple(x for x in GROUPS if x in cur.groups + (g,))
        fit = _fit(dets, obj, nominal, groups, with_std=True, start=cur.intrinsics)
        eff = corner_effect_px(fit.std, fit.intrinsics)
        new = {p: eff[p] for p in GROUP_PARAMS[g] if p in eff}
        worst = max(new, key=new.get)
        limit = std_limit_px(lim, nominal.width)
        if new[worst] > limit:
            why = (f"{g} not determined: {worst} +/- {fit.std[worst]:.3g} moves the image corner by "
                   f"{new[worst]:.2f} px (limit {limit:.3g})")
            cands.append(_candidate_record(groups, fit, why, False, eff))
            reasons.append(why)
            continue
        problem = bounds_problem(fit.intrinsics, nominal, lim, camera)
        if problem:
            why = f"{g} freed lands outside physical bounds ({problem.split(': ', 1)[1].split(':')[0]})"
            cands.append(_candidate_record(groups, fit, why, False, eff))
            reasons.append(why)
            continue
        fit.with_heldout(dets, obj, nominal, lim.folds)
        gain = 1.0 - fit.heldout_rms / cur.heldout_rms
        if gain < lim.min_gain_rel:
            why = (f"{g} does not predict held-out views better (held-out RMS {fit.heldout_rms:.4f} vs "
                   f"{cur.heldout_rms:.4f} px, gain {gain * 100:+.1f} %, needed {lim.min_gain_rel * 100:g} %)")
            cands.append(_candidate_record(groups, fit, why, False, eff))
            reasons.append(why)
            continue
        why = (f"{g} freed: held-out RMS {cur.heldout_rms:.4f} -> {fit.heldout_rms:.4f} px "
               f"({gain * 100:+.1f} %), {worst} +/- {new[worst]:.2f} px at the image corner")
        cands.append(_candidate_record(groups, fit, why, True, eff))
        reasons.append(why)
        cur = fit
    name = model_name(cur.groups)
    summary = f"{name} chosen; " + "; ".join(reasons) if reasons else f"{name} (nothing else offered)"
    if any("not determined" in r for r in reasons):
        summary += (". Parameters the views cannot determine stay fixed: to free them, tilt the board more "
                    "and bring the corners nearer the image edges and corners")
    return cur, {"name": name, "freed": _freed(cur.groups), "forced": False, "why": summary,
                 "std_px": corner_effect_px(cur.std, cur.intrinsics), "heldout_rms_px": cur.heldout_rms,
                 "candidates": cands}


def _freed(groups: tuple[str, ...]) -> list[str]:
    return [p for g in ("focal",) + tuple(groups) for p in GROUP_PARAMS[g]]


def _candidate_record(groups, fit: Fit, why: str, taken: bool, eff: dict | None = None) -> dict:
    I = fit.intrinsics
    return {"model": model_name(groups), "taken": taken, "why": why, "rms_px": fit.rms_px,
            "heldout_rms_px": None if fit.heldout is None else fit.heldout_rms,
            "fx": I.fx, "fy": I.fy, "cx": I.cx, "cy": I.cy, "dist": list(I.dist),
            "std": fit.std, "std_px": eff if eff is not None else corner_effect_px(fit.std, I)}


def _outliers(h: np.ndarray, lim: IntrinsicsLimits) -> tuple[np.ndarray, float]:
    thresh = max(lim.outlier_factor * float(np.median(h)), lim.outlier_floor_px)
    return h > thresh, thresh


def _moved(camera: str, n: int, why: dict[str, str]) -> CameraMoved:
    shown = "; ".join(f"{k}: {v}" for k, v in list(why.items())[:5]) + ("; ..." if len(why) > 5 else "")
    return CameraMoved(
        f"camera {camera}: {len(why)} of {n} views are not predicted by the camera fitted on the other views "
        f"({shown}): the images do not fit one camera. Did the camera, its lens, focus or zoom move during "
        f"capture, or is the board not flat? Fix it and capture again")


def disagreeing_views(dets: list[Detection], obj: np.ndarray, fit: Fit, lim: IntrinsicsLimits) -> dict[str, str]:
    """{view: why} for views the camera fitted on the other folds does not predict: held-out
    residual far above the others', or a focal length of their own fitting much better than
    the measured noise allows (a refocus or zoom hides in the pose otherwise)."""
    bad, thresh = _outliers(fit.heldout, lim)
    out = {}
    s2 = fit.sigma2
    for i, d in enumerate(dets):
        if bad[i]:
            out[d.source] = f"held-out RMS {fit.heldout[i]:.2f} px > {thresh:.2f}"
            continue
        chi2, df = focal_change_chi2(obj, d.corners, fit.fold_intr[i] or fit.intrinsics, s2)
        if chi2 > lim.moved_chi2:
            out[d.source] = f"its own focal length {df * 100:+.2f} % fits better by chi2 {chi2:.0f} > {lim.moved_chi2:g}"
    return out


def solve_intrinsics(dets: list[Detection], object_points: np.ndarray, nominal: Intrinsics,
                     limits: IntrinsicsLimits = IntrinsicsLimits(), camera: str = "camera") -> IntrinsicsResult:
    """Screen views, choose the model, re-screen, solve, check bounds. Raises NotEnoughPoses,
    CameraMoved or CalibrationRejected; returns the result otherwise."""
    size = (nominal.width, nominal.height)
    dets = [d for d in dets if d is not None]
    for d in dets:
        if tuple(d.image_size) != size:
            raise CalibrationRejected(f"camera {camera}: image {d.source or '?'} is {d.image_size[0]}x"
                                      f"{d.image_size[1]}, the camera is {size[0]}x{size[1]}")
    if len(dets) < limits.min_images:
        raise NotEnoughPoses(f"camera {camera}: {len(dets)} usable board poses, at least {limits.min_images} "
                             f"needed: show the board at more places and tilts")
    parse_model(limits.model)  # a bad forced model is an error before any work
    dets = canonical(dets)
    for i, d in enumerate(dets):
        if not d.source:
            d.source = f"#{i}"
    n_all = len(dets)
    # 1. Screen with the richest model offered (it fits best, so it flags only real misfits).
    rich = offered_groups(nominal)
    fit0 = _fit(dets, object_points, nominal, rich).with_heldout(dets, object_points, nominal, limits.folds)
    bad, thresh = _outliers(fit0.heldout, limits)
    why = {dets[i].source: f"held-out RMS {fit0.heldout[i]:.2f} px > {thresh:.2f}" for i in np.nonzero(bad)[0]}
    outliers = {dets[i].source: float(fit0.heldout[i]) for i in np.nonzero(bad)[0]}
    if len(why) / n_all > limits.max_outlier_fraction:
        raise _moved(camera, n_all, why)
    kept = [d for d, b in zip(dets, bad) if not b]
    _enough(kept, outliers, limits, camera)
    # 2. Choose the model on the views that agree; 3. re-screen with it, views predicted by the others only.
    fit, model = select_model(kept, object_points, nominal, limits, camera)
    again = disagreeing_views(kept, object_points, fit, limits)
    if again:
        why.update(again)
        if len(why) / n_all > limits.max_outlier_fraction:
            raise _moved(camera, n_all, why)
        held = {d.source: (h, fi) for d, h, fi in zip(kept, fit.heldout, fit.fold_intr)}
        for d in kept:
            if d.source in again:
                outliers[d.source] = float(held[d.source][0])
        kept = [d for d in kept if d.source not in again]
        _enough(kept, outliers, limits, camera)
        fit = _fit(kept, object_points, nominal, fit.groups, with_std=True, start=fit.intrinsics)
        fit.heldout = np.array([held[d.source][0] for d in kept])
        fit.fold_intr = [held[d.source][1] for d in kept]
        model["std_px"] = corner_effect_px(fit.std, fit.intrinsics)
    check_bounds(fit.intrinsics, nominal, fit.rms_px, limits, camera)
    model["std"] = fit.std
    model["dropped_why"] = why
    return IntrinsicsResult(fit.intrinsics, fit.rms_px, {d.source: float(x) for d, x in zip(kept, fit.per_view)},
                            outliers, fit0.rms_px, fit.rvecs, fit.tvecs, fit.residuals, kept, model,
                            {d.source: float(x) for d, x in zip(kept, fit.heldout)})


def _enough(kept, outliers, limits, camera) -> None:
    if len(kept) < limits.min_images:
        raise NotEnoughPoses(f"camera {camera}: only {len(kept)} views left after dropping outliers "
                             f"{sorted(outliers)}; at least {limits.min_images} needed: capture more poses")
