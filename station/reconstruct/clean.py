"""Cloud cleaning (issue 8, item 6): background colour, Statistical Outlier Removal, voxels,
and, once the cloud is in the pot frame, the visual hull's lid over the soil.

The seed paper removes every point whose colour lies in the box RGB (0,0,0)...(40,45,50)
(the black box showing through), then runs Statistical Outlier Removal with k = 6
neighbours. The station's box is the masks' (`reconstruct.background_*_rgb`, default
(0,0,0)...(8,8,8)): the seed's box also removed shaded needles. Each step here
reports how many points it removed, so a stage can record what cleaning did to a scan. Deterministic: same cloud in, same cloud out.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class CleanResult:
    points: np.ndarray  # (M,3) float64
    colours: np.ndarray | None  # (M,3) uint8
    kept: np.ndarray  # (M,) indices into the input (after voxels: index of a point in the voxel)
    steps: list[dict] = field(default_factory=list)  # [{"step", "removed", "remaining", params...}]

    def report(self) -> dict:
        return {"input": int(self.steps[0]["remaining"] + self.steps[0]["removed"]) if self.steps else len(self.points),
                "output": int(len(self.points)), "steps": self.steps}


def _check(points: np.ndarray, colours: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points: expected an (N,3) array, got shape {pts.shape}")
    if colours is not None:
        col = np.asarray(colours)
        if col.shape != pts.shape:
            raise ValueError(f"colours: expected shape {pts.shape} like the points, got {col.shape}")
        if col.dtype != np.uint8:
            raise ValueError(f"colours: expected uint8 RGB 0..255, got {col.dtype}")
        return pts, col
    return pts, None


def background_mask(colours: np.ndarray, rgb_min=(0, 0, 0), rgb_max=(40, 45, 50)) -> np.ndarray:
    """True where a colour lies inside the background box (inclusive on both ends)."""
    c = np.asarray(colours)
    lo, hi = np.asarray(rgb_min), np.asarray(rgb_max)
    return np.all((c >= lo) & (c <= hi), axis=1)


def sor_inliers(points: np.ndarray, neighbours: int = 6, std_ratio: float = 2.0) -> np.ndarray:
    """Boolean mask of the points kept by Statistical Outlier Removal (open3d's)."""
    import open3d as o3d

    if len(points) <= neighbours:
        return np.ones(len(points), dtype=bool)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))
    _, idx = pc.remove_statistical_outlier(nb_neighbors=int(neighbours), std_ratio=float(std_ratio))
    keep = np.zeros(len(points), dtype=bool)
    keep[np.asarray(idx, dtype=np.int64)] = True
    return keep


def voxel_downsample(points: np.ndarray, colours: np.ndarray | None, voxel: float
                     ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """One point per occupied voxel (the mean of its points, colour averaged); returns
    (points, colours, index of one input point per voxel). Order: by voxel key, so it is
    deterministic."""
    keys = np.floor(points / voxel).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    n = len(first)
    counts = np.bincount(inverse, minlength=n).astype(np.float64)
    out = np.stack([np.bincount(inverse, points[:, k], n) for k in range(3)], axis=1) / counts[:, None]
    col = None
    if colours is not None:
        c = colours.astype(np.float64)
        col = np.stack([np.bincount(inverse, c[:, k], n) for k in range(3)], axis=1) / counts[:, None]
        col = np.clip(np.round(col), 0, 255).astype(np.uint8)
    return out, col, first


def clean_cloud(points: np.ndarray, colours: np.ndarray | None = None, *, background_rgb_min=(0, 0, 0),
                background_rgb_max=(8, 8, 8), sor_neighbours: int = 6, sor_std_ratio: float = 2.0,
                voxel_mm: float = 0.0, sor: bool = True) -> CleanResult:
    """Background colour (when colours are given), then SOR, then optional voxels.

    `sor_std_ratio` is the SOR's n-sigma: the seed does not give it; 1.0 (CloudCompare's
    default) also strips the single-voxel rows of needle tips in a carved cloud, so the
    profile default is 2.0 (docs/config.md). `voxel_mm` 0 keeps every point."""
    pts, col = _check(points, colours)
    kept = np.arange(len(pts))
    steps: list[dict] = []
    if col is not None:
        bg = background_mask(col, background_rgb_min, background_rgb_max)
        pts, col, kept = pts[~bg], col[~bg], kept[~bg]
        steps.append({"step": "background_colour", "removed": int(bg.sum()), "remaining": int(len(pts)),
                      "rgb_min": list(map(int, background_rgb_min)), "rgb_max": list(map(int, background_rgb_max))})
    else:
        steps.append({"step": "background_colour", "removed": 0, "remaining": int(len(pts)),
                      "skipped": "no colours"})
    keep = sor_inliers(pts, sor_neighbours, sor_std_ratio) if sor else np.ones(len(pts), bool)
    steps.append({"step": "statistical_outlier_removal", "removed": int((~keep).sum()), "remaining": int(keep.sum()),
                  "neighbours": int(sor_neighbours), "std_ratio": float(sor_std_ratio),
                  **({} if sor else {"skipped": "off in the profile (reconstruct.clean.sor)"})})
    pts, kept = pts[keep], kept[keep]
    col = col[keep] if col is not None else None
    if voxel_mm and voxel_mm > 0 and len(pts):
        before = len(pts)
        pts, col, first = voxel_downsample(pts, col, float(voxel_mm))
        kept = kept[first]
        steps.append({"step": "voxel_downsample", "removed": int(before - len(pts)), "remaining": int(len(pts)),
                      "voxel_mm": float(voxel_mm)})
    return CleanResult(pts, col, kept, steps)


def clean_with_config(points: np.ndarray, colours: np.ndarray | None, cfg, background=None) -> CleanResult:
    """`clean_cloud` with a profile's `reconstruct.clean` section (station.config.CleanConfig);
    `background`: the (min, max) RGB box, the profile's `reconstruct.background_*_rgb`
    (None: the section's old keys if set, else the default box)."""
    if background is None:
        lo = getattr(cfg, "background_rgb_min", None) or (0, 0, 0)
        hi = getattr(cfg, "background_rgb_max", None) or (8, 8, 8)
    else:
        lo, hi = background
    return clean_cloud(points, colours, background_rgb_min=tuple(lo), background_rgb_max=tuple(hi),
                       sor_neighbours=cfg.sor_neighbours, sor_std_ratio=cfg.sor_std_ratio, voxel_mm=cfg.voxel_mm,
                       sor=getattr(cfg, "sor", True))


def lid_points(points: np.ndarray, rim_radius_mm: float, cap_slope: float, *, wall_mm: float = 3.0,
               margin_mm: float = 1.0, stem_band_mm: float = 10.0, normals: np.ndarray | None = None,
               up_facing: float = 0.9) -> tuple[np.ndarray, dict]:
    """The visual hull's lid over the soil, in the pot frame (rim centre at the origin, y up).

    Why: silhouettes cannot see into the pot, so the hull closes it with a cap over the
    rim, 5-15 mm above the soil; its points are no surface of the plant or pot. From a
    camera whose rays over the rim fall at slope `cap_slope` (tan of its elevation above
    the rim plane, the lowest camera's), the cap at distance r from the axis is at most
    (R - r) * slope above the rim. A point inside the wall (r < R - wall_mm), above the rim
    plane (- 1.5 margin: the pot's wall below tapers inwards) and below that height
    (+ margin) is the cap, except the stem's column: the points within the stem's
    radius of its axis, found in the `stem_band_mm` just above the cap's top. Inside the
    column, where `normals` are given, a point of the cap that faces up (normal's y above
    `up_facing`) is the cap's flat top all the same: a stem's wall faces sideways, and a
    grass's leaves spreading from just above the cap widen the column to a disc of lid.
    Returns (lid mask, figures)."""
    P = np.asarray(points, np.float64)
    R = float(rim_radius_mm)
    r = np.hypot(P[:, 0], P[:, 2])
    cap = (R - r) * float(cap_slope) + margin_mm
    lid = (r < R - wall_mm) & (P[:, 1] < cap) & (P[:, 1] > -1.5 * margin_mm)
    top = R * float(cap_slope) + margin_mm
    band = (P[:, 1] >= top) & (P[:, 1] < top + stem_band_mm) & (r < 0.3 * R)
    info = {"rim_radius_mm": R, "cap_slope": float(cap_slope), "cap_top_mm": top}
    if band.sum() >= 10:
        c = np.median(P[band][:, [0, 2]], axis=0)
        rho = float(np.percentile(np.linalg.norm(P[band][:, [0, 2]] - c, axis=1), 90)) + 0.5
        stem = np.linalg.norm(P[:, [0, 2]] - c, axis=1) <= rho
        if normals is not None:
            flat = stem & lid & (np.asarray(normals, np.float64)[:, 1] > up_facing)
            stem &= ~flat
            info["column_cap_points"] = int(flat.sum())
        lid &= ~stem
        info.update(stem_axis_xz_mm=[float(c[0]), float(c[1])], stem_column_radius_mm=rho)
    return lid, info
