"""Metric check with the calibration block: its measured size against its true size.

The seed station scaled its point clouds by the block's true height over its measured
height. Here the turntable calibration already gives metric camera poses, so the block
is a check: its silhouettes in views at several table angles, from every camera, are
fitted with a box standing on the platter (position, turn, width, height, depth) and the
scale factor true / measured (and the scale error) is reported. A factor far from 1
means a wrong board square size, block size or a stale calibration.

Silhouette edges are found at half the local step between the block and what is behind
it (so a dim face and a bright face both give unbiased edges), undistorted with the
camera's calibration, and compared with the convex hull of the box's projected
corners (a box's silhouette is exactly that, for a pinhole).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import ConvexHull

from station.calibration.errors import BoardNotFound, CalibrationRejected, NotEnoughPoses
from station.calibration.corners import to_gray
from station.camera_model import CameraModel, rotation_y


def box_corners(centre_xz, yaw_deg: float, size) -> np.ndarray:
    """(8, 3) corners of a box standing on the platter (y from 0 to h), plant frame; index
    bits (x, y, z) -> corner k = 4*ix + 2*iy + iz."""
    w, h, d = size
    pts = np.array([[sx * w / 2, iy * h, sz * d / 2] for sx in (-1, 1) for iy in (0, 1) for sz in (-1, 1)])
    return pts @ rotation_y(yaw_deg).T + np.array([centre_xz[0], 0.0, centre_xz[1]])


def change_image(image: np.ndarray, empty: np.ndarray | None) -> np.ndarray:
    """What the block changed: |with block - empty platter| (summed over colours), or the
    grey image itself when no empty view was taken."""
    if empty is None:
        return to_gray(image).astype(np.float32)
    a = np.asarray(image, np.float32).reshape(image.shape[0], image.shape[1], -1)
    b = np.asarray(empty, np.float32).reshape(a.shape)
    return np.abs(a - b).sum(axis=2) / a.shape[2]


def block_mask(g: np.ndarray, smooth: bool = True) -> np.ndarray | None:
    """The largest blob that stands out in `g`, holes filled; None if none. (`smooth`
    only for the rough pass: blurring a final mask would grow it.)"""
    g = np.asarray(g, np.float32)
    if smooth:
        g = cv2.GaussianBlur(g, (3, 3), 0)
    if float(g.max()) - float(g.min()) < 12:
        return None
    m = (g > max(8.0, 0.3 * float(np.percentile(g, 99.9)))).astype(np.uint8)
    n, lab, stats, _c = cv2.connectedComponentsWithStats(m, 8)
    if n < 2:
        return None
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    if stats[k, cv2.CC_STAT_AREA] < 200:
        return None
    blob = (lab == k).astype(np.uint8)
    cnts, _ = cv2.findContours(blob, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    filled = np.zeros_like(blob)
    cv2.drawContours(filled, cnts, -1, 1, thickness=-1)
    return filled.astype(bool)


def silhouette_edges(image: np.ndarray, empty: np.ndarray | None = None, border_px: int = 3) -> np.ndarray:
    """(K, 2) outline points of the block (pixels), from the change against the empty view."""
    g = change_image(image, empty)
    rough = block_mask(g)
    if rough is None:
        return np.zeros((0, 2))
    k = np.ones((3, 3), np.uint8)
    inner = cv2.erode(rough.astype(np.uint8), k, iterations=3).astype(np.float32)
    outer = (1 - cv2.dilate(rough.astype(np.uint8), k, iterations=3)).astype(np.float32)

    def local_mean(w):
        num = cv2.blur(g * w, (15, 15))
        den = cv2.blur(w, (15, 15))
        return num / np.maximum(den, 1e-6), den

    v_in, d_in = local_mean(inner)
    v_in, d_in = local_mean(inner * (g > 0.7 * v_in))  # the face itself, not its printed dots
    v_out, d_out = local_mean(outer)
    level = np.where((d_in > 0.01) & (d_out > 0.01), 0.5 * (v_in + v_out), np.nan)
    band = cv2.dilate(rough.astype(np.uint8), k, iterations=2) & (1 - cv2.erode(rough.astype(np.uint8), k, iterations=2))
    mask = rough.copy()
    sel = band.astype(bool) & np.isfinite(level)
    mask[sel] = g[sel] > level[sel]
    mask = block_mask(mask.astype(np.float32) * 255.0, smooth=False)
    if mask is None:
        return np.zeros((0, 2))
    pts = []
    h, w = mask.shape
    # horizontal neighbours (u, u+1) and vertical (v, v+1) that straddle the outline
    dh = mask[:, 1:] != mask[:, :-1]
    vv, uu = np.nonzero(dh)
    pts.append(np.stack([uu + 0.5, vv.astype(float)], 1))
    dv = mask[1:, :] != mask[:-1, :]
    vv, uu = np.nonzero(dv)
    pts.append(np.stack([uu.astype(float), vv + 0.5], 1))
    p = np.concatenate(pts)
    keep = (p[:, 0] > border_px) & (p[:, 0] < w - 1 - border_px) & (p[:, 1] > border_px) & (p[:, 1] < h - 1 - border_px)
    return p[keep]


@dataclass
class BlockView:
    model: CameraModel  # the camera in the plant frame at this view's encoder angle
    edges_norm: np.ndarray  # (K, 2) undistorted normalized outline points
    camera: str
    angle_deg: float


def _hull_distance(points: np.ndarray, hull: np.ndarray) -> np.ndarray:
    """Signed distance (positive outside) of points to a convex polygon (N, 2), CCW or CW."""
    a = hull
    b = np.roll(hull, -1, axis=0)
    e = b - a
    n = np.stack([e[:, 1], -e[:, 0]], 1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    centre = hull.mean(axis=0)
    sgn = np.sign(np.sum((centre - a) * n, axis=1))  # inward normal has positive sign
    n = -n * sgn[:, None]  # outward normals
    return np.einsum("kij,ij->ki", points[:, None, :] - a[None, :, :], n).max(axis=1)


def fit_block(views: list[BlockView], init_centre, init_yaw: float, init_size) -> tuple[np.ndarray, float]:
    """Least-squares box (cx, cz, yaw, w, h, d) to every view's outline; returns (params, rms px)."""
    def residuals(x):
        corners = box_corners(x[0:2], x[2], x[3:6])
        out = []
        for v in views:
            pc = v.model.pose.to_camera(corners)
            if np.any(pc[:, 2] <= 1.0):
                out.append(np.full(len(v.edges_norm), 1e3))
                continue
            xy = pc[:, :2] / pc[:, 2:3]
            hull = xy[ConvexHull(xy).vertices]
            out.append(_hull_distance(v.edges_norm, hull) * v.model.intrinsics.fx)
        return np.concatenate(out)

    best = None
    for dyaw in (0.0, 30.0, 60.0):  # a box's silhouette repeats every 90 deg: three starts
        x0 = np.array([init_centre[0], init_centre[1], init_yaw + dyaw, *init_size], float)
        sol = least_squares(residuals, x0, loss="soft_l1", f_scale=0.5, x_scale=[5, 5, 5, 2, 2, 2])
        if best is None or sol.cost < best.cost:
            best = sol
    r = best.fun
    inl = np.abs(r) < 2.0
    return best.x, float(np.sqrt(np.mean(r[inl] ** 2))) if inl.any() else float("inf")


def triangulate_centre(views: list[BlockView]) -> tuple[float, float]:
    """The point nearest to every view's ray through its outline's centroid (plant x, z)."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for v in views:
        c = v.edges_norm.mean(axis=0)
        d = np.array([c[0], c[1], 1.0]) @ v.model.pose.R  # camera ray -> plant frame
        d /= np.linalg.norm(d)
        o = v.model.pose.center
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ o
    p = np.linalg.solve(A, b)
    return float(p[0]), float(p[2])


def measure_block(images: dict[str, dict[float, np.ndarray]], models: dict[str, CameraModel], block_cfg,
                  empty: dict[str, dict[float, np.ndarray]] | None = None,
                  max_scale_error: float = 0.02, max_rms_px: float = 1.0) -> dict:
    """Fit the block seen in `images` {camera: {encoder deg: image}} (and the same views of
    the empty platter, `empty`) with the calibrated `models` (plant frame at encoder 0).
    Returns the figures; raises if unusable."""
    edges = {cam: {ang: silhouette_edges(img, (empty or {}).get(cam, {}).get(ang)) for ang, img in by.items()}
             for cam, by in images.items()}
    return measure_block_edges(edges, models, block_cfg, max_scale_error, max_rms_px)


def measure_block_edges(edges: dict[str, dict[float, np.ndarray]], models: dict[str, CameraModel], block_cfg,
                        max_scale_error: float = 0.02, max_rms_px: float = 1.0) -> dict:
    """The same from outline points already found ({camera: {encoder deg: (K, 2) px}}), so
    that a full-resolution run need not keep every frame in memory."""
    views = []
    for cam, by_angle in edges.items():
        m = models[cam]
        for ang, e in by_angle.items():
            if len(e) < 50:
                continue
            xy = m.intrinsics.undistort_pixels(e)
            views.append(BlockView(CameraModel(m.intrinsics, m.pose.compose_turntable(ang)), xy, cam, ang))
    if not views:
        raise BoardNotFound("no calibration block found in any view: put the block on the platter, "
                            "lights on, and run again")
    if len(views) < 4:
        raise NotEnoughPoses(f"the block was found in {len(views)} views, at least 4 needed")
    true = np.asarray(block_cfg.size_mm, float)
    cx, cz = triangulate_centre(views)
    x, rms = fit_block(views, (cx, cz), float(block_cfg.rotation_deg), true)
    w, h, d = np.abs(x[3:6])
    if int(round((x[2] - block_cfg.rotation_deg) / 90.0)) % 2:  # fitted a quarter turn round
        w, d = d, w
    err_h = h / true[1] - 1.0
    if rms > max_rms_px:
        raise CalibrationRejected(
            f"the block's outline fits a box only to {rms:.2f} px RMS (limit {max_rms_px:g}): something else "
            f"is on the platter, or the calibration is off; clear the platter and run again")
    if abs(err_h) > max_scale_error:
        raise CalibrationRejected(
            f"the block measures {h:.2f} mm high, its configured height is {true[1]:.2f} mm "
            f"({err_h * 100:+.2f} %, limit {max_scale_error * 100:g} %): check calibration_block.size_mm and "
            f"calibration.board_square_mm in the station config, then recalibrate camera and turntable")
    return {"scale": float(true[1] / h), "scale_error_rel": float(err_h),
            "measured_mm": [float(w), float(h), float(d)], "true_mm": true.tolist(),
            "size_error_rel": (np.array([w, h, d]) / true - 1.0).tolist(),
            "centre_xz_mm": [float(x[0]), float(x[1])], "yaw_deg": float(x[2] % 90.0), "rms_px": rms,
            "views": [f"{v.camera}@{v.angle_deg:.1f}" for v in views],
            "params": x.tolist()}
