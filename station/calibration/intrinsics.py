"""Camera intrinsics and distortion by Zhang's method (OpenCV), checked against physics.

The solve starts from the lens/sensor prediction, drops images whose own residual is
far above the others' and solves again; if high residuals do not go away the images do
not come from one unchanged camera (lens bumped, focus or zoom turned) and the result is
refused, as is a focal length or principal point far from what the hardware allows.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from station.calibration.corners import Detection
from station.calibration.errors import CameraMoved, CalibrationRejected, NotEnoughPoses
from station.camera_model import Intrinsics


@dataclass(frozen=True)
class IntrinsicsLimits:
    """Physical bounds a solution must meet (from the station config)."""

    focal_tolerance_rel: float = 0.05  # |f / f_lens - 1|
    max_aspect_rel: float = 0.01  # |fy / fx - 1|: sensors have square pixels
    max_principal_offset_rel: float = 0.05  # of the image width / height
    max_rms_px: float = 0.5
    min_images: int = 8
    outlier_factor: float = 3.0  # an image is an outlier above factor x median ...
    outlier_floor_px: float = 0.25  # ... and above this
    max_outlier_fraction: float = 0.25  # more outliers than this = the camera changed


@dataclass
class IntrinsicsResult:
    intrinsics: Intrinsics
    rms_px: float
    per_image_rms: dict[str, float]  # source -> rms of the final solve's images
    outliers: dict[str, float]  # source -> rms in the first solve, dropped
    first_rms_px: float
    rvecs: list[np.ndarray] = field(default_factory=list)
    tvecs: list[np.ndarray] = field(default_factory=list)
    residuals: list[np.ndarray] = field(default_factory=list)  # per kept image (N, 2) px
    kept: list[Detection] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"intrinsics": self.intrinsics.to_dict(), "rms_px": self.rms_px,
                "first_rms_px": self.first_rms_px, "per_image_rms_px": self.per_image_rms,
                "outliers_rms_px": self.outliers, "images": [d.source for d in self.kept]}


NARROW_FIELD_R = 0.3  # image half-diagonal / focal below which k2 and k3 stay at 0


def solve_flags(nominal: Intrinsics) -> int:
    """k3 always fixed; k2 fixed too for a narrow field of view, where k2 r^4 is a
    fraction of a pixel and only trades noise against k1 and the principal point."""
    r_max = float(np.hypot(nominal.width, nominal.height) / 2 / nominal.fx)
    flags = cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_K3
    if r_max < NARROW_FIELD_R:
        flags |= cv2.CALIB_FIX_K2
    return flags


def _solve(dets: list[Detection], obj: np.ndarray, nominal: Intrinsics):
    objs = [obj.astype(np.float32)] * len(dets)
    imgs = [d.corners.astype(np.float32).reshape(-1, 1, 2) for d in dets]
    size = (nominal.width, nominal.height)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(objs, imgs, size, nominal.K.copy(), np.zeros(5),
                                                     flags=solve_flags(nominal), criteria=crit)
    dist = np.asarray(dist, float).ravel()[:5]
    res = []
    for d, rv, tv in zip(dets, rvecs, tvecs):
        proj, _ = cv2.projectPoints(obj, rv, tv, K, dist)
        res.append(d.corners - proj.reshape(-1, 2))
    per = np.array([float(np.sqrt(np.mean(np.sum(r * r, axis=1)))) for r in res])
    intr = Intrinsics(nominal.width, nominal.height, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]),
                      float(K[1, 2]), tuple(float(x) for x in dist))
    return float(rms), intr, per, rvecs, tvecs, res


def check_bounds(intr: Intrinsics, nominal: Intrinsics, rms: float, lim: IntrinsicsLimits, camera: str) -> None:
    """Raise CalibrationRejected with a technician's next step if the result is unphysical."""
    rel = intr.fx / nominal.fx - 1.0
    if abs(rel) > lim.focal_tolerance_rel:
        raise CalibrationRejected(
            f"camera {camera}: focal length {intr.fx:.1f} px is {rel * 100:+.1f} % from the {nominal.fx:.1f} px "
            f"that the lens and sensor predict (tolerance {lim.focal_tolerance_rel * 100:.1f} %): check "
            f"focal_mm / pixel_um in the station config, calibration.board_square_mm, and that the lens "
            f"is the one configured; then calibrate again")
    if abs(intr.fy / intr.fx - 1.0) > lim.max_aspect_rel:
        raise CalibrationRejected(
            f"camera {camera}: fy/fx = {intr.fy / intr.fx:.4f}, but pixels are square: the board poses were "
            f"too alike (tilt it more, left/right and up/down) or the board is not flat; capture again")
    dx, dy = intr.cx - nominal.cx, intr.cy - nominal.cy
    if abs(dx) > lim.max_principal_offset_rel * nominal.width or abs(dy) > lim.max_principal_offset_rel * nominal.height:
        raise CalibrationRejected(
            f"camera {camera}: principal point ({intr.cx:.1f}, {intr.cy:.1f}) is ({dx:+.1f}, {dy:+.1f}) px from "
            f"the image centre (limit {lim.max_principal_offset_rel * 100:.0f} % of the image): cover the "
            f"image corners and tilt the board more, then calibrate again")
    if rms > lim.max_rms_px:
        raise CalibrationRejected(
            f"camera {camera}: RMS reprojection error {rms:.3f} px exceeds {lim.max_rms_px:.3f} px: check that "
            f"the board is flat and sharp (focus, exposure) and hold it still; then calibrate again")


def _solve_with_std(dets: list[Detection], obj: np.ndarray, nominal: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    objs = [obj.astype(np.float32)] * len(dets)
    imgs = [d.corners.astype(np.float32).reshape(-1, 1, 2) for d in dets]
    r = cv2.calibrateCameraExtended(objs, imgs, (nominal.width, nominal.height), nominal.K.copy(), np.zeros(5),
                                    flags=solve_flags(nominal))
    K, std = r[1], r[5].ravel()
    return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]]), std[:4]


def check_halves_agree(dets: list[Detection], obj: np.ndarray, nominal: Intrinsics, lim: IntrinsicsLimits,
                       camera: str, min_half: int = 6, z_max: float = 4.0) -> None:
    """The first and the second half of the capture (in time order) solved on their own
    must give the same camera. With a narrow lens, a turned focus ring or a knocked lens
    hides in the per-image extrinsics (small residuals everywhere), but not here."""
    if len(dets) < 2 * min_half:
        return
    k = len(dets) // 2
    a, sa = _solve_with_std(dets[:k], obj, nominal)
    b, sb = _solve_with_std(dets[k:], obj, nominal)
    z = np.abs(a - b) / np.sqrt(sa ** 2 + sb ** 2 + 1e-12)
    big = np.array([abs(a[0] / b[0] - 1) > lim.focal_tolerance_rel / 10, abs(a[1] / b[1] - 1) > lim.focal_tolerance_rel / 10,
                    abs(a[2] - b[2]) > 4.0, abs(a[3] - b[3]) > 4.0])
    bad = (z > z_max) & big
    if bad.any():
        names = np.array(["fx", "fy", "cx", "cy"])[bad]
        raise CameraMoved(
            f"camera {camera}: the first and second half of the images give different cameras "
            f"({', '.join(f'{n} {x:.1f} vs {y:.1f}' for n, x, y in zip(names, a[bad], b[bad]))} px): the lens, "
            f"focus or zoom moved during capture. Lock the lens and capture again")


def solve_intrinsics(dets: list[Detection], object_points: np.ndarray, nominal: Intrinsics,
                     limits: IntrinsicsLimits = IntrinsicsLimits(), camera: str = "camera") -> IntrinsicsResult:
    """Solve, drop outlier images once, solve again, check bounds. Raises NotEnoughPoses,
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
    names = [d.source or f"#{i}" for i, d in enumerate(dets)]
    rms0, intr, per, rvecs, tvecs, res = _solve(dets, object_points, nominal)
    thresh = max(limits.outlier_factor * float(np.median(per)), limits.outlier_floor_px)
    bad = per > thresh
    outliers = {names[i]: float(per[i]) for i in np.nonzero(bad)[0]}
    if bad.mean() > limits.max_outlier_fraction:
        raise CameraMoved(
            f"camera {camera}: {int(bad.sum())} of {len(dets)} images have residuals above {thresh:.2f} px "
            f"(median {np.median(per):.2f}): the images do not fit one camera. Did the camera, its lens, "
            f"focus or zoom move during capture? Fix it and capture again")
    kept = [d for d, b in zip(dets, bad) if not b]
    kept_names = [n for n, b in zip(names, bad) if not b]
    if bad.any():
        if len(kept) < limits.min_images:
            raise NotEnoughPoses(f"camera {camera}: only {len(kept)} images left after dropping outliers "
                                 f"{sorted(outliers)}; at least {limits.min_images} needed: capture more poses")
        rms, intr, per, rvecs, tvecs, res = _solve(kept, object_points, nominal)
        again = per > max(limits.outlier_factor * float(np.median(per)), limits.outlier_floor_px)
        if again.any():
            raise CameraMoved(
                f"camera {camera}: after dropping {sorted(outliers)} the images "
                f"{[n for n, a in zip(kept_names, again) if a]} still do not fit (residuals "
                f"{per[again].round(2).tolist()} px): the camera or its lens probably moved during capture; "
                f"fix it and capture again")
    else:
        rms = rms0
    check_halves_agree(kept, object_points, nominal, limits, camera)
    check_bounds(intr, nominal, rms, limits, camera)
    return IntrinsicsResult(intr, rms, dict(zip(kept_names, per.tolist())), outliers, rms0,
                            list(rvecs), list(tvecs), res, kept)
