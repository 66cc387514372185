"""Dense reconstruction of a scan on the CPU: carved hull, snapped to the silhouettes, coloured.

Why carving and not stereo: the station's background is black, so every view gives an
exact silhouette, and the visual hull of 144 silhouettes from two heights holds stems
of a few pixels that pairwise stereo places to about 1 mm. The front camera's stem
merges with the pot near the soil; the oblique camera, carved together with it, cuts
it free there.

Steps (timings and counts of each go into `DenseResult.info`):
1. views: load, undistort, mask (views.py, masks.py); bad views are left out with the reason;
2. carve: coarse-to-fine, finest test on the voxel centre with `tolerance_px` (the
   colour threshold loses a fraction of an anti-aliased edge pixel), up to
   `allowed_misses` views may disagree (a hole in one mask does not cut the plant);
3. surface: the finest cells with a face open to the outside;
4. snap: each surface point moves onto the nearest silhouette cone (sub-pixel signed
   distance in the view that bounds it most tightly), which also gives its normal; this
   takes the cloud from the voxel lattice to the hull's surface (a 4 mm stem is
   otherwise a voxel too thin);
5. colour: each point takes the weighted mean colour of the views that see it
   (visibility from a depth buffer of the cloud itself, weight = cosine between normal
   and view ray); the spread of those colours is kept per point (photo-consistency:
   points over a concavity, such as the hull's lid over the soil, see a different
   surface in each view).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np

from station.reconstruct.carve import CarveResult, GridSpec, Silhouette, carve
from station.reconstruct.masks import (BACKGROUND_MAX, BACKGROUND_MIN, PLATTER_MAX_CHROMA, PLATTER_TOLERANCE,
                                       foreground_mask, platter_region)
from station.reconstruct.views import ViewError, load_view, pinhole, problem

_FACE_DIRS = np.array([(-1, 0, 0), (1, 0, 0), (0, -1, 0), (0, 1, 0), (0, 0, -1), (0, 0, 1)], np.float64)


class DenseError(ValueError):
    """The scan cannot give a cloud (too few usable views, an empty scene); says why."""


@dataclass(frozen=True)
class DenseParams:
    background_min_rgb: tuple[int, int, int] = BACKGROUND_MIN
    background_max_rgb: tuple[int, int, int] = BACKGROUND_MAX
    # the platter: dark neutral grey where a pixel's ray meets it is background (masks.py)
    platter_radius_mm: float = 160.0  # 0: no platter rule
    platter_thickness_mm: float = 15.0
    platter_tolerance: int = PLATTER_TOLERANCE  # grey levels above the platter's own (found per view)
    platter_max_chroma: int = PLATTER_MAX_CHROMA
    voxel_mm: float = 1.0
    tolerance_px: float = 0.7
    # where the snapped surface sits relative to the mask's edge (px, + outwards); 0: on it
    # (tuned on simulated seeds 100-199: 0.4 px made the stem 8 % wide, 0 px 0.3 %)
    snap_tolerance_px: float = 0.0
    allowed_misses: int = 1
    # above the platter: its top (y = 0) and the marks printed on it (flat, neutral, brighter
    # than its grey) are left out of the box, 1 mm of it
    box_lo_mm: tuple[float, float, float] = (-160.0, 1.0, -160.0)
    box_hi_mm: tuple[float, float, float] = (160.0, 700.0, 160.0)
    min_views: int = 8
    snap: bool = True
    drop_unseen: bool = True
    visibility_mm: float = 4.0  # a point up to this far behind the depth buffer counts as seen
    keep_images_mb: float = 1024.0  # above this the images are read a second time for colour


def params_from(source) -> DenseParams:
    """DenseParams from a Profile (its `reconstruct` section), a dict, DenseParams or None."""
    if source is None:
        return DenseParams()
    if isinstance(source, DenseParams):
        return source
    if isinstance(source, dict):
        return DenseParams(**source)
    rc = getattr(source, "reconstruct", None)
    if rc is None:
        raise DenseError(f"dense_cloud: cannot take parameters from {type(source).__name__}")
    names = {f.name for f in dataclasses.fields(DenseParams)}
    return DenseParams(**{k: getattr(rc, k) for k in names if hasattr(rc, k)})


@dataclass
class DenseResult:
    points: np.ndarray  # (N, 3) float64 mm, world (plant) frame
    colors: np.ndarray  # (N, 3) uint8 RGB
    normals: np.ndarray  # (N, 3) float32 unit, outward
    info: dict = field(default_factory=dict)
    colour_spread: np.ndarray | None = None  # (N,) float32: std of the seeing views' grey levels (0..255)
    views_seen: np.ndarray | None = None  # (N,) int16: views that saw the point
    colour_jump: np.ndarray | None = None  # (N,) float32: rms grey change between neighbouring views (NaN: none)
    # the views used, as (pinhole CameraModel, Silhouette of its undistorted mask): what the
    # quality check reprojects the cloud into (`Silhouette.full_mask()` one view at a time)
    silhouettes: list[tuple[object, Silhouette]] = field(default_factory=list)
    # the carving's finest kept cells (int indices, edge voxel_mm) and the views as (pinhole
    # model, undistorted image or None when not kept, silhouette, source view): what the bark
    # votes inside the hull (station.reconstruct.bark) work on
    hull_cells: np.ndarray | None = None
    voxel_mm: float = 1.0
    colour_views: list[tuple[object, np.ndarray | None, Silhouette, object]] = field(default_factory=list)


@dataclass
class _View:
    src: object
    sil: Silhouette
    model: object  # pinhole CameraModel
    image: np.ndarray | None


def _progress(cb, msg: str, frac: float) -> None:
    if cb is not None:
        cb(msg, frac)


def view_mask(image: np.ndarray, model, p: DenseParams) -> np.ndarray:
    """The foreground of one undistorted view (pinhole `model`): the box's black and,
    where the rays meet the platter, its dark grey are background (masks.py)."""
    region = platter_region(model, p.platter_radius_mm, p.platter_thickness_mm) if p.platter_radius_mm > 0 else None
    return foreground_mask(image, p.background_min_rgb, p.background_max_rgb, platter=region,
                           platter_max_chroma=p.platter_max_chroma,
                           platter_tolerance=p.platter_tolerance)


def prepare_views(views, p: DenseParams, progress=None) -> tuple[list[_View], list[dict]]:
    """Load, undistort and mask every view; (usable views, problems)."""
    out, problems = [], []
    budget = p.keep_images_mb * 1e6
    used = 0.0
    views = list(views)
    for i, v in enumerate(views):
        try:
            lv = load_view(v)
            mask = view_mask(lv.image, lv.model, p)
            if not mask.any():
                raise ViewError(f"{lv.image_path}: no foreground at all (lights off, or nothing on the platter?)")
        except (ViewError, OSError, cv2.error) as e:
            problems.append(problem(v, e))
            continue
        keep = used + lv.image.nbytes <= budget
        used += lv.image.nbytes if keep else 0
        out.append(_View(v, Silhouette.from_camera(lv.model, mask, f"{lv.camera}/{lv.view}", outside="keep"), lv.model,
                         lv.image if keep else None))
        _progress(progress, f"masks {i + 1}/{len(views)}", 0.1 * (i + 1) / len(views))
    return out, problems


def _sample(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of a 2-D float map at (x col, y row), clamped to its edges."""
    h, w = img.shape
    x = np.clip(x, 0, w - 1.001)
    y = np.clip(y, 0, h - 1.001)
    x0 = x.astype(np.int64)
    y0 = y.astype(np.int64)
    fx, fy = (x - x0).astype(np.float32), (y - y0).astype(np.float32)
    a = img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx
    b = img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx
    return a * (1 - fy) + b * fy


def _signed_distance(sil: Silhouette, margin: int) -> tuple[np.ndarray, int, int]:
    """Signed distance (px, > 0 inside) to the silhouette's edge on its crop padded by
    `margin`; returns (map, row offset, col offset)."""
    r0, r1, c0, c1 = sil.roi
    fg = np.zeros((r1 - r0 + 2 * margin, c1 - c0 + 2 * margin), np.uint8)
    fg[margin:margin + r1 - r0, margin:margin + c1 - c0] = sil._crop
    d_in = cv2.distanceTransform(fg, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    d_out = cv2.distanceTransform(1 - fg, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    sd = np.where(fg > 0, d_in - 0.5, 0.5 - d_out).astype(np.float32)
    return sd, r0 - margin, c0 - margin


def _project(model, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u, v, depth z) of world points in a pinhole model."""
    pc = model.pose.to_camera(pts)
    z = pc[:, 2]
    i = model.intrinsics
    with np.errstate(divide="ignore", invalid="ignore"):
        return i.fx * pc[:, 0] / z + i.cx, i.fy * pc[:, 1] / z + i.cy, z


def snap_to_hull(pts: np.ndarray, normals: np.ndarray, views: list[_View], p: DenseParams, progress=None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Move each point onto the silhouette cone that bounds it most tightly.

    For every view the signed distance (mm at the point's depth) from the point to the
    cone of the mask's edge (widened by the tolerance) is sampled; the smallest one names
    the view whose cone the hull's surface follows there, and the point moves by it
    along that cone's normal. Views that missed the point (allowed misses) are skipped.
    Points more than 1.5 voxels from every cone keep their place and face normal.
    Returns (points, normals, moved mask)."""
    n = len(pts)
    best = np.full(n, np.inf, np.float64)
    best_dir = np.zeros((n, 3), np.float64)
    margin = int(math.ceil(max(p.tolerance_px, p.snap_tolerance_px))) + 4
    for k, vw in enumerate(views):
        sd, ro, co = _signed_distance(vw.sil, margin)
        u, v, z = _project(vw.model, pts)
        ok = z > 1e-6
        x, y = u - co, v - ro
        inside_map = (x >= 0) & (y >= 0) & (x < sd.shape[1] - 1) & (y < sd.shape[0] - 1) & ok
        s = np.full(n, -1e6, np.float32)
        s[inside_map] = _sample(sd, x[inside_map], y[inside_map])
        s += np.float32(p.snap_tolerance_px)
        f = 0.5 * (vw.model.intrinsics.fx + vw.model.intrinsics.fy)
        mm = s.astype(np.float64) * np.where(ok, z, 0.0) / f
        cand = (s > -1.0) & (mm < best)  # s <= -1 px: this view is one of the point's misses
        idx = np.flatnonzero(cand)
        if len(idx):
            gx = _sample(sd, x[idx] + 0.5, y[idx]) - _sample(sd, x[idx] - 0.5, y[idx])
            gy = _sample(sd, x[idx], y[idx] + 0.5) - _sample(sd, x[idx], y[idx] - 0.5)
            i = vw.model.intrinsics
            g_cam = np.stack([gx / i.fx, gy / i.fy, np.zeros(len(idx))], axis=1)
            g_w = g_cam @ vw.model.pose.R  # camera -> world for row vectors
            nrm = np.linalg.norm(g_w, axis=1)
            good = nrm > 1e-12
            idx, g_w, nrm = idx[good], g_w[good], nrm[good]
            best[idx] = mm[idx]
            best_dir[idx] = g_w / nrm[:, None]  # points inward (sd grows inside)
        _progress(progress, f"snap {k + 1}/{len(views)}", 0.55 + 0.15 * (k + 1) / len(views))
    moved = np.isfinite(best) & (np.abs(best) <= 1.5 * p.voxel_mm)
    out = pts.copy()
    out[moved] -= best[moved, None] * best_dir[moved]
    nout = normals.copy()
    nout[moved] = -best_dir[moved]
    return out, nout, moved


def colour_points(pts: np.ndarray, normals: np.ndarray, views: list[_View], p: DenseParams, progress=None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Visibility-aware colour: (colors uint8, grey spread, views seen, counts)."""
    n = len(pts)
    csum = np.zeros((n, 3), np.float64)
    wsum = np.zeros(n, np.float64)
    g1 = np.zeros(n, np.float64)
    g2 = np.zeros(n, np.float64)
    seen = np.zeros(n, np.int16)
    # colour change between consecutive views of one camera (5 degrees apart): small on a
    # real surface, large on the hull's lid over a concavity (each view sees other soil)
    jump2 = np.zeros(n, np.float64)
    jumps = np.zeros(n, np.int16)
    last: dict[str, tuple[int, np.ndarray]] = {}
    reread = 0
    views = sorted(views, key=lambda vw: (str(getattr(vw.src, "camera", "")), int(getattr(vw.src, "view", 0))))
    for k, vw in enumerate(views):
        img = vw.image
        if img is None:
            try:
                img = load_view(vw.src).image
                reread += 1
            except (ViewError, OSError, cv2.error):
                continue
        u, v, z = _project(vw.model, pts)
        i = vw.model.intrinsics
        ok = (z > 1e-6) & (u > -0.5) & (v > -0.5) & (u < i.width - 0.5) & (v < i.height - 0.5)
        idx = np.flatnonzero(ok)
        if len(idx) == 0:
            continue
        f = 0.5 * (i.fx + i.fy)
        zmed = float(np.median(z[idx]))
        d = max(1, int(round(p.voxel_mm * f / zmed)))  # depth-buffer cell about one voxel on the surface
        hb, wb = i.height // d + 1, i.width // d + 1
        cu = (np.floor(u[idx] + 0.5) // d).astype(np.int64)
        cv_ = (np.floor(v[idx] + 0.5) // d).astype(np.int64)
        flat = cv_ * wb + cu
        zbuf = np.full(hb * wb, np.inf, np.float32)
        np.minimum.at(zbuf, flat, z[idx].astype(np.float32))
        # each point covers its cell's neighbours too (3 x 3 minimum), so the buffer has no
        # holes between surface points through which hidden points would show
        zbuf = cv2.erode(zbuf.reshape(hb, wb), np.ones((3, 3), np.uint8)).reshape(-1)
        vis = z[idx] <= zbuf[flat] + p.visibility_mm
        idx = idx[vis]
        # weight: how squarely the surface faces this camera
        ray = pts[idx] - vw.model.pose.center[None, :]
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        cos = -(ray * normals[idx]).sum(axis=1)
        # the depth buffer decides what is seen; the normal only weights (a needle thinner
        # than a voxel has no reliable normal)
        w = 0.1 + 0.9 * np.clip(cos, 0.0, 1.0)
        col = np.stack([_sample(img[:, :, c].astype(np.float32), u[idx], v[idx]) for c in range(3)], axis=1)
        csum[idx] += col * w[:, None]
        wsum[idx] += w
        grey = col.mean(axis=1)
        g1[idx] += grey
        g2[idx] += grey * grey
        seen[idx] += 1
        cam, view_no = str(getattr(vw.src, "camera", "")), int(getattr(vw.src, "view", 0))
        now = np.full(n, np.nan, np.float32)
        now[idx] = grey
        prev = last.get(cam)
        if prev is not None and view_no - prev[0] == 1:
            both = np.isfinite(prev[1]) & np.isfinite(now)
            jump2[both] += (now[both] - prev[1][both]) ** 2
            jumps[both] += 1
        last[cam] = (view_no, now)
        _progress(progress, f"colour {k + 1}/{len(views)}", 0.7 + 0.3 * (k + 1) / len(views))
    has = wsum > 0
    colors = np.zeros((n, 3), np.uint8)
    colors[has] = np.clip(np.round(csum[has] / wsum[has, None]), 0, 255).astype(np.uint8)
    cnt = np.maximum(seen, 1).astype(np.float64)
    spread = np.sqrt(np.maximum(g2 / cnt - (g1 / cnt) ** 2, 0.0)).astype(np.float32)
    jump = np.where(jumps > 0, np.sqrt(jump2 / np.maximum(jumps, 1)), np.nan).astype(np.float32)
    return colors, spread, seen, jump, {"uncoloured": int((~has).sum()), "images_read_again": reread}


def dense_cloud(views, profile_or_params=None, *, voxel_mm: float | None = None,
                progress: Callable[[str, float], None] | None = None) -> DenseResult:
    """The scan's coloured surface cloud (see the module docstring for the steps)."""
    p = params_from(profile_or_params)
    if voxel_mm is not None:
        p = dataclasses.replace(p, voxel_mm=float(voxel_mm))
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    views = list(views)
    prepared, problems = prepare_views(views, p, progress)
    times["masks"] = time.perf_counter() - t0
    info = {"params": dataclasses.asdict(p), "views_total": len(views), "views_used": len(prepared),
            "views_left_out": problems, "stages_s": times}
    if views and not prepared and all("no foreground" in q["reason"] for q in problems):
        raise DenseError(f"empty scene: none of the {len(views)} views shows anything but background "
                         f"(RGB {tuple(p.background_min_rgb)}..{tuple(p.background_max_rgb)})")
    if len(prepared) < p.min_views:
        reasons = "; ".join(q["reason"] for q in problems[:5])
        raise DenseError(f"only {len(prepared)} of {len(views)} views usable (need {p.min_views})"
                         + (f": {reasons}" if reasons else ""))
    t = time.perf_counter()
    grid = GridSpec(tuple(p.box_lo_mm), tuple(p.box_hi_mm), p.voxel_mm)
    cr: CarveResult = carve([v.sil for v in prepared], grid, rule="centre", tolerance_px=p.tolerance_px,
                            allowed_misses=p.allowed_misses, min_covering=max(p.min_views, len(prepared) // 2),
                            progress=lambda m, f: _progress(progress, m, 0.1 + 0.35 * f))
    times["carve"] = time.perf_counter() - t
    info["carve"] = cr.info
    if cr.count() == 0:
        raise DenseError(f"empty scene: no voxel of {p.voxel_mm} mm is foreground in every view "
                         f"(is anything on the platter? are the masks' thresholds right?)")
    t = time.perf_counter()
    cells, faces = cr.surface()
    pts = cr.centres(cells)
    bits = ((faces[:, None] >> np.arange(6, dtype=np.uint8)[None, :]) & 1).astype(np.float64)
    normals = bits @ _FACE_DIRS
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    times["surface"] = time.perf_counter() - t
    info["counts"] = {"volume_voxels": cr.count(), "surface_points": int(len(pts))}
    _progress(progress, f"surface: {len(pts)} points", 0.55)
    if p.snap:
        t = time.perf_counter()
        pts, normals, moved = snap_to_hull(pts, normals, prepared, p, progress)
        times["snap"] = time.perf_counter() - t
        info["counts"]["snapped"] = int(moved.sum())
    t = time.perf_counter()
    colors, spread, seen, jump, cinfo = colour_points(pts, normals, prepared, p, progress)
    times["colour"] = time.perf_counter() - t
    info["counts"].update(cinfo)
    if p.drop_unseen:
        # a surface no camera sees is inside the object (a cavity carved by a mask's hole)
        keep = seen > 0
        info["counts"]["dropped_unseen"] = int((~keep).sum())
        pts, colors, normals, spread, seen, jump = (a[keep] for a in (pts, colors, normals, spread, seen, jump))
    times["total"] = time.perf_counter() - t0
    for k in times:
        times[k] = round(times[k], 3)
    info["counts"]["points"] = int(len(pts))
    return DenseResult(pts, colors, normals.astype(np.float32), info, spread, seen, jump,
                       [(v.model, v.sil) for v in prepared], cr.cells, p.voxel_mm,
                       [(v.model, v.image, v.sil, v.src) for v in prepared])
