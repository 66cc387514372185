"""Metric scale from the calibration block, and the per-scan block check (issue 8, item 8).

The seed puts a block of known size in the scene and takes the scale factor as its true
height over its reconstructed height. Here the block is found in the aligned cloud (pot
frame, see align.py): the largest connected group of points outside the pot's radius
and below the rim's height, a yaw search for the rectangle it stands on, then its faces:
each side face and the top face is a peak in the points' coordinate across it, and the
bottom edge (the block stands on the platter, which is background) is extrapolated from
the lowest 2-20 % of its points (uniform in height on the side faces). Every scan
reports the measured block against its true size; when poses are not metric (SfM), the
scale is the true height over the measured height (the seed's ratio; the hull of a box is
wider than the box at its vertical edges, so width and depth are reported, not used).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from station.camera_model import rotation_y


class BlockNotFound(ValueError):
    """The calibration block was not found in the cloud; the message says where it looked."""


@dataclass
class BlockFit:
    centre: np.ndarray  # (3,) footprint centre (x, bottom y, z), cloud units, pot frame
    size: np.ndarray  # (3,) measured (width along its x, height, depth), cloud units
    yaw_deg: float  # its x axis about +y, the station file's rotation_deg convention
    points: int
    true_size_mm: tuple[float, float, float]
    messages: list[str] = field(default_factory=list)

    @property
    def scale(self) -> float:
        """mm per cloud unit: true height / measured height, the seed's ratio. Width and depth
        are not used: a visual hull of a box from a ring of views is wider than the box at
        its vertical edges (a few % at 24 views), while its top face and its foot are exact."""
        return float(self.true_size_mm[1] / self.size[1])

    def check(self, scale: float = 1.0) -> dict:
        """The block measured at `scale` (mm per unit) against its true size."""
        meas = self.size * scale
        rel = meas / np.asarray(self.true_size_mm) - 1.0
        return {"measured_mm": [float(x) for x in meas], "true_mm": [float(x) for x in self.true_size_mm],
                "rel_err": [float(x) for x in rel], "max_abs_rel_err": float(np.max(np.abs(rel))),
                "height_rel_err": float(rel[1])}

    def to_dict(self) -> dict:
        return {"centre": [float(x) for x in self.centre], "size": [float(x) for x in self.size],
                "yaw_deg": self.yaw_deg, "points": self.points, "scale_mm_per_unit": self.scale,
                "messages": list(self.messages)}


def _peak(values: np.ndarray, bin_w: float, side: str) -> float:
    """The densest position (a face) in the outer 35 % of `values` on `side` ('lo'/'hi')."""
    q = np.quantile(values, 0.35 if side == "lo" else 0.65)
    v = values[values <= q] if side == "lo" else values[values >= q]
    lo, hi = float(v.min()), float(v.max())
    nb = max(8, int(math.ceil((hi - lo) / bin_w)))
    hist, edges = np.histogram(v, bins=nb, range=(lo, lo + nb * bin_w))
    k = np.exp(-0.5 * (np.arange(-4, 5) / 2.0) ** 2)
    sm = np.convolve(hist, k / k.sum(), mode="same")
    i = int(np.argmax(sm))
    if 0 < i < nb - 1:
        y0, y1, y2 = sm[i - 1], sm[i], sm[i + 1]
        den = y0 - 2 * y1 + y2
        frac = float(np.clip(0.5 * (y0 - y2) / den, -1, 1)) if abs(den) > 1e-12 else 0.0
    else:
        frac = 0.0
    return float(edges[i] + (0.5 + frac) * bin_w)


def _bottom_edge(y: np.ndarray) -> float:
    """Where the side faces end below: their heights are uniform, so the lowest 2-20 % of
    the sorted heights lie on a line of rank against height; its intercept at rank 0."""
    ys = np.sort(y)
    n = len(ys)
    i0, i1 = int(0.02 * n), max(int(0.20 * n), int(0.02 * n) + 10)
    F = (np.arange(i0, i1) + 0.5) / n
    A = np.stack([np.ones_like(F), F], axis=1)
    (b, _), *_ = np.linalg.lstsq(A, ys[i0:i1], rcond=None)
    return float(b)


def _largest_component(P: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of the points in the largest 26-connected group of occupied voxels."""
    from scipy import ndimage

    keys = np.floor((P - P.min(axis=0)) / voxel).astype(np.int64)
    shape = keys.max(axis=0) + 1
    if np.prod(shape) > 60_000_000:
        raise BlockNotFound(f"block search region too large ({shape.tolist()} voxels of {voxel:g})")
    grid = np.zeros(shape, dtype=bool)
    grid[keys[:, 0], keys[:, 1], keys[:, 2]] = True
    lab, n = ndimage.label(grid, structure=np.ones((3, 3, 3), bool))
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    pl = lab[keys[:, 0], keys[:, 1], keys[:, 2]]
    counts = np.bincount(pl, minlength=n + 1)
    counts[0] = 0
    return np.flatnonzero(pl == int(np.argmax(counts)))


def find_block(points: np.ndarray, rim_radius: float, block_size_mm, *, mm_per_unit: float = 1.0,
               rim_clearance: float = 1.12, max_height_mm: float = 20.0, voxel_mm: float = 3.0,
               min_points: int = 300) -> BlockFit:
    """The block in a cloud in the pot frame (origin at the rim centre, y up).

    Looks at points farther than `rim_clearance` x the rim radius from the axis and lower
    than `max_height_mm` above the rim plane. Raises BlockNotFound."""
    P = np.asarray(points, dtype=np.float64)
    k = float(mm_per_unit)
    true = tuple(float(x) for x in block_size_mm)
    r_xz = np.hypot(P[:, 0], P[:, 2])
    cand = np.flatnonzero((r_xz > rim_clearance * rim_radius) & (P[:, 1] * k < max_height_mm))
    if len(cand) < min_points:
        raise BlockNotFound(f"calibration block not found: only {len(cand)} points outside the pot "
                            f"(radius > {rim_clearance:g} x rim) and below the rim; need {min_points}")
    comp = cand[_largest_component(P[cand] * k, voxel_mm)]
    if len(comp) < min_points:
        raise BlockNotFound(f"calibration block not found: the largest group of points beside the pot has "
                            f"{len(comp)} points, need {min_points}")
    B = P[comp] * k  # mm-ish
    xz = B[:, [0, 2]] - np.median(B[:, [0, 2]], axis=0)

    def area(deg: np.ndarray) -> np.ndarray:
        a = np.deg2rad(deg)
        c, s = np.cos(a), np.sin(a)
        u = xz[:, 0][None, :] * c[:, None] - xz[:, 1][None, :] * s[:, None]
        v = xz[:, 0][None, :] * s[:, None] + xz[:, 1][None, :] * c[:, None]
        ext = lambda w: np.quantile(w, 0.995, axis=1) - np.quantile(w, 0.005, axis=1)  # noqa: E731
        return ext(u) * ext(v)

    xz = xz[:: max(1, len(xz) // 4000)]  # enough for the rectangle's orientation
    coarse = np.arange(0.0, 90.0, 1.0)
    a0 = coarse[int(np.argmin(area(coarse)))]
    fine = a0 + np.arange(-1.0, 1.0001, 0.05)
    yaw = float(fine[int(np.argmin(area(fine)))]) % 90.0
    # block axes: e_u = (cos, -sin) in (x, z) is the block's x axis at yaw (rotation_y convention)
    R = rotation_y(yaw)
    local = B @ R  # cloud -> block-aligned axes (R's columns are the block's axes)
    bw = 0.1
    x_lo, x_hi = _peak(local[:, 0], bw, "lo"), _peak(local[:, 0], bw, "hi")
    z_lo, z_hi = _peak(local[:, 2], bw, "lo"), _peak(local[:, 2], bw, "hi")
    y_top = _peak(local[:, 1], bw, "hi")
    y_bot = _bottom_edge(local[:, 1])
    size = np.array([x_hi - x_lo, y_top - y_bot, z_hi - z_lo])
    yaw0 = yaw
    msgs = []
    w_true, d_true = true[0], true[2]
    swap = abs(size[2] / size[0] - w_true / d_true) < abs(size[0] / size[2] - w_true / d_true)
    if abs(w_true - d_true) / max(w_true, d_true) > 0.05 and swap:
        size = size[[2, 1, 0]]
        yaw = (yaw + 90.0) % 180.0
    centre = rotation_y(yaw0) @ np.array([(x_lo + x_hi) / 2, y_bot, (z_lo + z_hi) / 2])
    ratio = np.asarray(true) / size
    if ratio.max() / ratio.min() > 1.15:
        msgs.append(f"block shape differs from {true}: measured {np.round(size, 2).tolist()} (mm-ish units); "
                    "the block may be clipped, occluded or not a box")
    return BlockFit(centre / k, size / k, yaw % 180.0, int(len(comp)), true, msgs)


def azimuth_correction(fit: BlockFit, block_position_mm, block_rotation_deg: float) -> tuple[float, list[str]]:
    """The turn about +y (degrees) that puts the found block where the station file says it
    stands: coarse from its centre's direction, refined by its faces' yaw (mod 180)."""
    ex, ez = block_position_mm
    want = math.degrees(math.atan2(-ez, ex))
    got = math.degrees(math.atan2(-fit.centre[2], fit.centre[0]))
    coarse = (want - got + 180.0) % 360.0 - 180.0
    face = (block_rotation_deg - fit.yaw_deg) % 180.0
    options = np.array([face - 360, face - 180, face, face + 180])
    best = float(options[int(np.argmin(np.abs(options - coarse)))])
    if abs(best - coarse) < 10.0:
        return best, []
    return coarse, [f"block faces (yaw {fit.yaw_deg:.1f} deg) disagree with its position by "
                    f"{abs(best - coarse):.1f} deg: azimuth from its position only"]


def yaw_matrix(deg: float) -> np.ndarray:
    """4x4 turn about +y by `deg` in the rotation_y convention."""
    T = np.eye(4)
    T[:3, :3] = rotation_y(deg)
    return T


def scale_matrix(s: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] *= s
    return T


def calibrate_frame(points: np.ndarray, block, *, metric: bool, camera_centres=None, camera_up=None,
                    mm_per_unit: float | None = None) -> tuple[np.ndarray, dict]:
    """Items 7 and 8 together: (4x4 similarity from the cloud's frame to the pot frame in
    mm, record). `block` is the station file's calibration_block (size_mm, position_mm,
    rotation_deg).

    Metric poses: the alignment only; the block is measured at scale 1 as the scan's
    calibration check (its absence is reported, not fatal). Other poses (SfM): the block
    gives the scale (median of true / measured) and the azimuth; no block raises
    BlockNotFound, since the cloud then has no metric scale. The record holds `scale`,
    `scale_source` ("calibration" | "block"), `alignment`, `block`, `block_check`,
    `block_error`, `azimuth_deg`, `messages`."""
    from station.reconstruct.align import align_to_pot

    unit = 1.0 if metric else mm_per_unit
    al = align_to_pot(points, camera_centres=camera_centres, camera_up=camera_up, mm_per_unit=unit)
    aligned = al.apply(points)
    rec = {"alignment": al.to_dict(), "messages": list(al.messages), "block": None, "block_check": None,
           "block_error": None, "azimuth_deg": 0.0}
    guess = al.wall.get("mm_per_unit", 1.0)
    try:
        fit = find_block(aligned, al.rim.radius, block.size_mm, mm_per_unit=guess)
    except BlockNotFound as e:
        if not metric:
            raise BlockNotFound(f"{e}; poses are not metric (SfM), so the cloud has no scale") from None
        rec.update(block_error=str(e), scale=1.0, scale_source="calibration")
        return al.transform, rec
    rec["block"] = fit.to_dict()
    rec["messages"] += fit.messages
    phi, msgs = azimuth_correction(fit, block.position_mm, block.rotation_deg)
    if metric:
        rec.update(scale=1.0, scale_source="calibration", block_check=fit.check(1.0),
                   block_azimuth_err_deg=float(-phi))
        return al.transform, rec
    rec["messages"] += msgs
    s = fit.scale
    T = scale_matrix(s) @ yaw_matrix(phi) @ al.transform
    rec.update(scale=float(s), scale_source="block", block_check=fit.check(s), azimuth_deg=float(phi))
    return T, rec
