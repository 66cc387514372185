"""The automatic quality check of a reconstruction (issue 8, item 9).

The pear-tree seed (003) judged its registrations by eye. Here every scan gets numbers
and a verdict: the cloud reprojected into every view against that view's mask (IoU per
view: a wrong pose, a slipped pot or a cloud in the wrong frame shows as a low IoU),
pose residuals when SfM cross-checked the encoder poses, the point density on the stem
(points per mm of stem height, the trait extraction's raw material) and the block check
(scale.py). Thresholds come from the profile's `reconstruct.qc` (docs/config.md); an
item without input is reported as skipped, never as passed.
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Sequence

import numpy as np

from station.config import QcConfig


def _subsample(points: np.ndarray, max_points: int) -> np.ndarray:
    step = max(1, int(np.ceil(len(points) / max_points)))
    return points[::step]


def reprojection_ious(points_world: np.ndarray, views: Sequence, *, max_points: int = 80_000,
                      scale: float = 0.5) -> list[float]:
    """IoU of the splatted cloud and the mask in every (CameraModel, bool mask) view.

    Works at `scale` of the image size (speed); each point marks its pixel, then a
    closing as wide as the cloud's point spacing seen from that camera fills the gaps, so a dense
    enough correct cloud covers its silhouette without thickening needles."""
    import cv2
    from scipy.spatial import cKDTree

    P = _subsample(np.asarray(points_world, dtype=np.float64), max_points)
    if len(P) < 2:
        return [0.0 for _ in views]
    spacing = float(np.median(cKDTree(P).query(P, k=2)[0][:, 1]))
    out = []
    for cam, mask in views:
        mask = np.asarray(mask, dtype=bool)
        h, w = mask.shape
        hs, ws = max(1, int(round(h * scale))), max(1, int(round(w * scale)))
        m = cv2.resize(mask.astype(np.uint8) * 255, (ws, hs), interpolation=cv2.INTER_AREA) >= 128
        pc = cam.pose.to_camera(P)
        front = pc[:, 2] > 1e-6
        if not front.any():
            out.append(0.0)
            continue
        uv = cam.intrinsics.project_camera_points(pc[front])
        uu = np.floor((uv[:, 0] + 0.5) * ws / w).astype(np.int64)
        vv = np.floor((uv[:, 1] + 0.5) * hs / h).astype(np.int64)
        inside = (uu >= 0) & (uu < ws) & (vv >= 0) & (vv < hs)
        img = np.zeros((hs, ws), np.uint8)
        img[vv[inside], uu[inside]] = 255
        z = float(np.median(pc[front, 2]))
        r = int(np.clip(np.ceil(cam.intrinsics.fx * ws / w * spacing / z), 1, 8))
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        img = cv2.morphologyEx(img, cv2.MORPH_CLOSE, k) > 0  # fills gaps, keeps thin parts thin
        union = np.logical_or(img, m).sum()
        out.append(float(np.logical_and(img, m).sum() / union) if union else 0.0)
    return out


def stem_density(points_aligned: np.ndarray, labels: np.ndarray | None = None, *, y_from_mm: float = 5.0,
                 y_to_mm: float = 45.0, slice_mm: float = 5.0, column_mm: float = 5.0,
                 search_mm: float = 15.0) -> dict:
    """Points per mm of stem height in slices above the rim plane (pot frame, mm).

    With labels (1 = stem) the stem's points are counted; without, the stem is followed
    upwards from the axis: in each slice the median of the points within `search_mm` of
    the last centre is the new centre, and the points within `column_mm` of it count."""
    P = np.asarray(points_aligned, dtype=np.float64)
    edges = np.arange(y_from_mm, y_to_mm + 1e-9, slice_mm)
    per_mm = []
    centre = np.zeros(2)
    for lo, hi in zip(edges[:-1], edges[1:]):
        sl = P[(P[:, 1] >= lo) & (P[:, 1] < hi)]
        if labels is not None:
            lab = np.asarray(labels)[(P[:, 1] >= lo) & (P[:, 1] < hi)]
            per_mm.append(float((lab == 1).sum() / (hi - lo)))
            continue
        xz = sl[:, [0, 2]]
        near = np.linalg.norm(xz - centre, axis=1) < search_mm
        if near.sum() == 0:
            per_mm.append(0.0)
            continue
        centre = np.median(xz[near], axis=0)
        col = np.linalg.norm(xz - centre, axis=1) < column_mm
        per_mm.append(float(col.sum() / (hi - lo)))
    arr = np.asarray(per_mm) if per_mm else np.zeros(1)
    return {"per_slice": per_mm, "min": float(arr.min()), "median": float(np.median(arr)),
            "range_mm": [float(y_from_mm), float(y_to_mm)], "from": "labels" if labels is not None else "column"}


def run_qc(*, views: Sequence | None = None, points_world: np.ndarray | None = None,
           points_aligned: np.ndarray | None = None, labels: np.ndarray | None = None,
           pose_residuals_px=None, block_check: dict | None = None, block_error: str | None = None,
           thresholds: QcConfig = QcConfig(), iou_scale: float = 0.5) -> dict:
    """{"passed", "reasons", "skipped", "mask_iou_min", "mask_iou_median", "mask_iou", ...}.

    `views`: (CameraModel, mask) pairs in the frame of `points_world` (the cameras');
    `points_aligned`: the cleaned cloud in the pot frame, mm (stem density);
    `pose_residuals_px`: per-view SfM vs encoder residuals (list or {view: px});
    `block_check`: BlockFit.check(scale) or `block_error` when the block was not found."""
    reasons, skipped = [], []
    out: dict = {"thresholds": asdict(thresholds)}
    if views and points_world is not None and len(points_world):
        ious = reprojection_ious(points_world, views, scale=iou_scale)
        out.update(mask_iou=ious, mask_iou_min=float(min(ious)), mask_iou_median=float(np.median(ious)),
                   views_checked=len(ious))
        bad = [i for i, v in enumerate(ious) if v < thresholds.mask_iou_min]
        if bad:
            reasons.append(f"cloud does not match the masks: IoU {min(ious):.3f} < {thresholds.mask_iou_min} "
                           f"in {len(bad)} of {len(ious)} views (first: view {bad[0]})")
    else:
        out.update(mask_iou=[], mask_iou_min=None, mask_iou_median=None, views_checked=0)
        skipped.append("mask_iou")
    if pose_residuals_px is not None and len(pose_residuals_px):
        items = (list(pose_residuals_px.items()) if isinstance(pose_residuals_px, dict)
                 else list(enumerate(pose_residuals_px)))
        vals = np.array([float(v) for _, v in items])
        out.update(pose_residual_max_px=float(vals.max()), pose_residual_median_px=float(np.median(vals)))
        bad = [k for k, v in items if float(v) > thresholds.pose_residual_max_px]
        out["pose_flagged"] = bad
        if bad:
            reasons.append(f"{len(bad)} view(s) with pose residual > {thresholds.pose_residual_max_px} px "
                           f"(worst {vals.max():.2f} px)")
    else:
        out.update(pose_residual_max_px=None, pose_residual_median_px=None, pose_flagged=[])
        skipped.append("pose_residuals")
    if points_aligned is not None and len(points_aligned):
        d = stem_density(points_aligned, labels, y_from_mm=thresholds.stem_density_from_mm,
                         y_to_mm=thresholds.stem_density_to_mm)
        out.update(stem_points_per_mm_min=d["min"], stem_points_per_mm_median=d["median"], stem_density=d)
        if d["min"] < thresholds.stem_points_per_mm_min:
            reasons.append(f"stem too sparse: {d['min']:.1f} points/mm < {thresholds.stem_points_per_mm_min} "
                           f"between {d['range_mm'][0]:g} and {d['range_mm'][1]:g} mm above the rim")
    else:
        out.update(stem_points_per_mm_min=None, stem_points_per_mm_median=None)
        skipped.append("stem_density")
    if block_check is not None:
        out["block"] = block_check
        out["block_max_abs_rel_err"] = block_check["max_abs_rel_err"]
        out["block_height_rel_err"] = block_check["height_rel_err"]
        # the height, the seed's measure: a visual hull overstates a box's width and depth
        if abs(block_check["height_rel_err"]) > thresholds.block_tolerance_rel:
            reasons.append(f"calibration block measures {np.round(block_check['measured_mm'], 2).tolist()} mm, "
                           f"true {block_check['true_mm']} mm (height off by {100 * block_check['height_rel_err']:+.1f} % "
                           f"> {100 * thresholds.block_tolerance_rel:g} %)")
    else:
        out["block"], out["block_max_abs_rel_err"] = None, None
        if block_error:
            reasons.append(block_error)
        else:
            skipped.append("block")
    out["passed"] = not reasons
    out["reasons"] = reasons
    out["skipped"] = skipped
    return out
