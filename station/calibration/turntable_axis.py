"""The turntable's axis and each camera's pose for any encoder angle, from a board on the platter.

As Horus does, the board's poses at several table angles must be one rigid pose turned
about one axis: the axis direction comes from the relative rotations, its position from
a circle fit of the board's motion, and a joint least-squares fit of all corners at all
angles (axis, board pose, encoder angle as read) refines both. A view whose corners the
joint fit does not predict (a misdetection, a table that had not settled) is dropped and
reported and the fit repeated; only when many views disagree is the run refused (the
camera moved or the board slid). An axis far from where the station config puts the
table means the wrong camera, config or mount.

The table may turn either way as the encoder counts up (`direction`, seen from above:
"ccw" turns the plant by +a about +y, "cw" by -a); the fit and the stored pose use the
configured sense, and a table found turning the other way is refused.

Plant frame (the world frame of every scan): origin on the axis at the platter's top,
y up along the axis, x along the board's x edge at encoder 0 (lay the board with that
edge along the platter's index mark). A camera's pose at encoder angle a is
`pose_at_zero.compose_turntable(a)`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares

from station.calibration.errors import CameraMoved, CalibrationRejected, NotEnoughPoses
from station.camera_model import Intrinsics, Pose


def rot(axis: np.ndarray, deg: float) -> np.ndarray:
    """Right-handed rotation by `deg` about unit `axis`."""
    return cv2.Rodrigues(np.asarray(axis, float).reshape(3) * np.deg2rad(deg))[0]


@dataclass(frozen=True)
class AxisLimits:
    max_axis_tilt_deg: float = 5.0  # from the nominal camera's idea of "up"
    axis_tolerance_mm: float = 15.0  # horizontal distance from the configured axis position
    axis_position_mm: tuple[float, float] = (0.0, 0.0)  # (x, z) in the station frame
    max_rms_px: float = 0.5  # joint fit, all corners, all angles
    moved_px: float = 0.5  # a view whose joint-fit residual is above this and ...
    moved_factor: float = 6.0  # ... this many times the median own-pose residual disagrees
    min_angles: int = 5
    min_span_deg: float = 60.0
    max_obliquity_deg: float = 70.0  # views of the board seen more edge-on are not used
    direction: str = "ccw"  # "ccw" | "cw": the platter seen from above as the encoder counts up
    max_outlier_fraction: float = 0.25  # more disagreeing views than this = the camera moved

    @property
    def sign(self) -> float:
        if self.direction not in ("ccw", "cw"):
            raise ValueError(f"turntable direction: expected 'ccw' or 'cw', got {self.direction!r}")
        return 1.0 if self.direction == "ccw" else -1.0


@dataclass
class AxisFit:
    """One camera's view of the turntable, in that camera's frame (mm)."""

    camera: str
    axis_dir: np.ndarray  # unit, plant +y seen from the camera
    axis_point: np.ndarray  # the axis at platter-top height (plant origin)
    board_R0: np.ndarray  # board -> camera at encoder 0
    board_t0: np.ndarray
    angles_deg: list[float]
    per_angle_rms_px: list[float]
    rms_px: float
    circle_rms_mm: float  # per-angle PnP board centres vs the fitted circle (radial)
    plane_rms_mm: float  # ... and along the axis
    radius_mm: float
    pose_at_zero: Pose = field(default_factory=Pose)  # plant -> camera at encoder 0
    direction: str = "ccw"
    dropped: dict[str, str] = field(default_factory=dict)  # "angle deg" -> why it was not used
    moved_limit_px: float = 0.0  # a view's joint-fit residual above this disagreed

    @property
    def azimuth_deg(self) -> float:
        """Where the camera stands about the axis, from plant +x towards +z... measured as
        atan2(x, z) of its centre in the plant frame at encoder 0 (the encoder offset)."""
        c = self.pose_at_zero.center
        return float(np.degrees(np.arctan2(c[0], c[2])))

    def to_dict(self) -> dict:
        return {"axis_direction_cam": self.axis_dir.tolist(), "axis_point_cam": self.axis_point.tolist(),
                "pose_at_zero": self.pose_at_zero.to_dict(), "azimuth_deg": self.azimuth_deg,
                "encoder_offset_deg": self.azimuth_deg, "angles_deg": list(self.angles_deg),
                "per_angle_rms_px": list(self.per_angle_rms_px), "rms_px": self.rms_px,
                "circle_rms_mm": self.circle_rms_mm, "plane_rms_mm": self.plane_rms_mm,
                "radius_mm": self.radius_mm, "camera_height_mm": float(self.pose_at_zero.center[1]),
                "direction": self.direction, "angle_sign": 1.0 if self.direction == "ccw" else -1.0,
                "dropped_views": dict(self.dropped), "moved_limit_px": self.moved_limit_px}


def _pnp(obj: np.ndarray, uv: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    uv = np.asarray(uv, float)
    ok, rv, tv = cv2.solvePnP(obj, uv, intr.K, np.asarray(intr.dist, float), flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise CalibrationRejected("solvePnP failed on a board view")
    rv, tv = cv2.solvePnPRefineLM(obj, uv, intr.K, np.asarray(intr.dist, float), rv, tv)
    return cv2.Rodrigues(rv)[0], tv.reshape(3)


def _initial_axis(Rs, ts, angles) -> tuple[np.ndarray, np.ndarray]:
    """Axis direction from the relative rotations, a point on it from the circle
    condition t_i - p = Q_i (t_0 - p) (linear least squares)."""
    R0, t0 = Rs[0], ts[0]
    num = np.zeros(3)
    den = 0.0
    for R, a in zip(Rs[1:], angles[1:]):
        d = np.deg2rad(a - angles[0])
        rv = cv2.Rodrigues(R @ R0.T)[0].ravel()
        num += rv * d
        den += d * d
    axis = num / np.linalg.norm(num)
    A, b = [], []
    for R, t, a in zip(Rs[1:], ts[1:], angles[1:]):
        Q = rot(axis, a - angles[0])
        A.append(np.eye(3) - Q)
        b.append(t - Q @ t0)
    p = np.linalg.lstsq(np.concatenate(A), np.concatenate(b), rcond=None)[0]
    return axis, p


def _perp_basis(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    e1 = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(a, e1)


def unwrap_angles(angles) -> np.ndarray:
    """Encoder angles made contiguous around their circular mean (350, 0, 10 -> -10, 0, 10)."""
    a = np.asarray(angles, float)
    if not len(a):
        return a
    ref = float(np.degrees(np.arctan2(np.mean(np.sin(np.radians(a))), np.mean(np.cos(np.radians(a))))))
    return a + 360.0 * np.round((ref - a) / 360.0)  # whole turns only: angles in range stay as read


def _view_rms(obj, uv, R, t, intr) -> float:
    proj, _ = cv2.projectPoints(obj, cv2.Rodrigues(R)[0], t, intr.K, np.asarray(intr.dist, float))
    return float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - uv) ** 2, axis=1))))


def _joint_fit(intr: Intrinsics, obj: np.ndarray, thetas: np.ndarray, uvs: list, pnp: list):
    """All corners at all plant angles `thetas`: (axis, point, board R, t at 0, per-view RMS, RMS)."""
    Rs, ts = [p[0] for p in pnp], [p[1] for p in pnp]
    a0, p0 = _initial_axis(Rs, ts, thetas)
    e1, e2 = _perp_basis(a0)
    Q = rot(a0, -thetas[0])  # board pose at angle 0, extrapolated from the first view
    R0 = Q @ Rs[0]
    t0 = Q @ (ts[0] - p0) + p0
    x0 = np.concatenate([[0.0, 0.0], [0.0, 0.0], cv2.Rodrigues(R0)[0].ravel(), t0])
    dist = np.asarray(intr.dist, float)

    def unpack(x):
        a = a0 + x[0] * e1 + x[1] * e2
        a /= np.linalg.norm(a)
        p = p0 + x[2] * e1 + x[3] * e2
        return a, p, cv2.Rodrigues(x[4:7])[0], x[7:10]

    def residuals(x):
        a, p, Rb, tb = unpack(x)
        out = []
        for ang, uv in zip(thetas, uvs):
            Qi = rot(a, ang)
            proj, _ = cv2.projectPoints(obj, cv2.Rodrigues(Qi @ Rb)[0], Qi @ (tb - p) + p, intr.K, dist)
            out.append((proj.reshape(-1, 2) - uv).ravel())
        return np.concatenate(out)

    # soft_l1: one misdetected corner must not tilt the axis (it shows in the residuals)
    sol = least_squares(residuals, x0, method="trf", loss="soft_l1", f_scale=0.5, x_scale="jac")
    a, p, Rb, tb = unpack(sol.x)
    r = sol.fun.reshape(len(uvs), -1, 2)
    per = np.sqrt(np.mean(np.sum(r * r, axis=2), axis=1))
    return a, p, Rb, tb, per, float(np.sqrt(np.mean(np.sum(r * r, axis=2))))


def fit_axis(camera: str, intr: Intrinsics, obj: np.ndarray, views: list[tuple[float, np.ndarray]],
             board_body: np.ndarray, nominal_pose: Pose, limits: AxisLimits = AxisLimits()) -> AxisFit:
    """`views` = [(encoder angle deg, (N, 2) detected corners)], `obj` the corners in the
    board frame, `board_body` (8, 3) the board's box corners in the board frame (its lowest
    point touches the platter). Views in any order give the same fit. Raises
    NotEnoughPoses / CameraMoved / CalibrationRejected."""
    sign = limits.sign
    # One order for one set of views (angle, then content), before anything is summed.
    views = sorted(((float(a), np.asarray(uv, float)) for a, uv in views),
                   key=lambda v: (v[0], np.round(v[1], 6).tobytes()))
    angles = unwrap_angles([a for a, _ in views])
    order = np.argsort(angles, kind="stable")
    angles = angles[order]
    uvs = [views[i][1] for i in order]
    n_all = len(uvs)

    def enough(n_views, span, why):
        if n_views < limits.min_angles or span < limits.min_span_deg:
            raise NotEnoughPoses(
                f"camera {camera}: {why} {n_views} table angles spanning {span:.0f} deg; at least "
                f"{limits.min_angles} angles over {limits.min_span_deg:.0f} deg needed: put the board where "
                f"this camera sees it while the table turns")

    enough(n_all, float(np.ptp(angles)) if n_all else 0.0, "the board was found at")
    pnp = [_pnp(obj, uv, intr) for uv in uvs]
    dropped: dict[str, str] = {}
    # Corners of a board seen nearly edge-on are unreliable: keep views within 70 deg of face-on.
    keep = []
    for i, (R, t) in enumerate(pnp):
        c = R @ obj.mean(axis=0) + t
        off = float(np.degrees(np.arccos(min(1.0, abs(np.dot(R[:, 2], c / np.linalg.norm(c)))))))
        if off > limits.max_obliquity_deg:
            dropped[f"{angles[i]:g}"] = f"board seen {off:.0f} deg from face-on (limit {limits.max_obliquity_deg:g})"
        else:
            keep.append(i)
    idx = list(keep)
    enough(len(idx), float(np.ptp(angles[idx])) if idx else 0.0, "the board is seen face-on enough at")
    pnp_rms = np.array([_view_rms(obj, uvs[i], *pnp[i], intr) for i in range(n_all)])
    while True:
        th = sign * angles[idx]
        a, p, Rb, tb, per, rms = _joint_fit(intr, obj, th, [uvs[i] for i in idx], [pnp[i] for i in idx])
        limit = max(limits.moved_px, limits.moved_factor * float(np.median(pnp_rms[idx])))
        worst = int(np.argmax(per))
        if per[worst] <= limit:
            break
        n_bad = sum(1 for w in dropped.values() if "circle" in w) + 1
        if n_bad / n_all > limits.max_outlier_fraction:
            bad = [(float(angles[i]), float(x)) for i, x in zip(idx, per) if x > limit]
            raise CameraMoved(
                f"camera {camera}: the board poses at {[round(x, 1) for x, _ in bad]} deg (and "
                f"{n_bad - 1} dropped before: {sorted(k for k, w in dropped.items() if 'circle' in w)}) do not "
                f"lie on one circle about one axis with the others (residuals {[round(y, 2) for _, y in bad]} px, "
                f"limit {limit:.2f}): the camera moved or the board slid during the run; fix the camera, put "
                f"the board back and run again")
        i = idx.pop(worst)
        dropped[f"{angles[i]:g}"] = (f"not on one circle with the other views: residual {per[worst]:.2f} px "
                                     f"> {limit:.2f} (its own pose fits to {pnp_rms[i]:.2f})")
        enough(len(idx), float(np.ptp(angles[idx])), "after dropping views that disagree, the board is left at")
    # Circle diagnostics from the per-angle PnP board centres.
    centre_b = obj.mean(axis=0)
    cs = np.array([pnp[i][0] @ centre_b + pnp[i][1] for i in idx])
    h = (cs - p) @ a
    radial = np.linalg.norm((cs - p) - np.outer(h, a), axis=1)
    if np.dot(a, nominal_pose.R @ np.array([0.0, 1.0, 0.0])) < 0:
        seen = "clockwise" if limits.direction == "ccw" else "counter-clockwise"
        said = "counter-clockwise" if limits.direction == "ccw" else "clockwise"
        raise CalibrationRejected(
            f"camera {camera}: the table turned {seen} seen from above as the encoder counted up, but the "
            f"station file says {said} (turntable.direction: {limits.direction}); if the camera is not upside "
            f"down, set turntable.direction to {'cw' if limits.direction == 'ccw' else 'ccw'} or fix the motor "
            f"direction / encoder sign, then run again")
    # Platter height: the board's lowest body point along the axis at encoder 0.
    body_cam = board_body @ Rb.T + tb
    h0 = float(np.min((body_cam - p) @ a))
    origin = p + h0 * a
    # Plant frame at encoder 0 in the camera: y = axis, x = board x projected, origin on the axis.
    xb = Rb[:, 0] - np.dot(Rb[:, 0], a) * a
    xb /= np.linalg.norm(xb)
    zb = np.cross(xb, a)
    R_cp = np.stack([xb, a, zb], axis=1)
    fit = AxisFit(camera, a, origin, Rb, tb, angles[idx].tolist(), per.tolist(), rms,
                  float(np.std(radial)), float(np.std(h)), float(np.mean(radial)), Pose(R_cp, origin.copy()),
                  limits.direction, dropped, limit)
    check_axis_bounds(fit, nominal_pose, limits)
    return fit


def check_axis_bounds(fit: AxisFit, nominal_pose: Pose, lim: AxisLimits) -> None:
    up_nom = nominal_pose.R @ np.array([0.0, 1.0, 0.0])
    tilt = float(np.degrees(np.arccos(np.clip(np.dot(fit.axis_dir, up_nom), -1, 1))))
    if tilt > lim.max_axis_tilt_deg:
        raise CalibrationRejected(
            f"camera {fit.camera}: the fitted axis is tilted {tilt:.1f} deg from the vertical the station "
            f"config implies (limit {lim.max_axis_tilt_deg:g}): check the camera's position_mm / look_at_mm "
            f"and that the board lies still on the platter, then run again")
    o_station = nominal_pose.R.T @ (fit.axis_point - nominal_pose.t)
    dx, dz = o_station[0] - lim.axis_position_mm[0], o_station[2] - lim.axis_position_mm[1]
    off = float(np.hypot(dx, dz))
    if off > lim.axis_tolerance_mm:
        raise CalibrationRejected(
            f"camera {fit.camera}: the fitted axis is {off:.0f} mm from where the station config puts the "
            f"turntable (axis_position_mm {list(lim.axis_position_mm)}, tolerance {lim.axis_tolerance_mm:g} mm): "
            f"check the camera's config (position_mm, look_at_mm), the board size, or the camera "
            f"calibration; then run again")
    if fit.rms_px > lim.max_rms_px:
        raise CalibrationRejected(
            f"camera {fit.camera}: the axis fit leaves {fit.rms_px:.2f} px RMS (limit {lim.max_rms_px:g}): "
            f"recalibrate the camera's intrinsics first, or check that the board is flat and still")


def board_body_corners(squares: tuple[int, int], square_mm: float, margin_mm: float,
                       thickness_mm: float) -> np.ndarray:
    """(8, 3) corners of the printed board's body in the board frame of
    firmware_sim.world.chessboard (origin at the outer corner of square (0, 0), z into the board)."""
    lo = np.array([-margin_mm, -margin_mm, 0.0])
    hi = np.array([squares[0] * square_mm + margin_mm, squares[1] * square_mm + margin_mm, thickness_mm])
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def board_corners_object(squares: tuple[int, int], square_mm: float) -> np.ndarray:
    """Inner corners in that board frame, in detection order (row by row, x fastest)."""
    i, j = np.meshgrid(np.arange(1, squares[0]), np.arange(1, squares[1]))
    return np.stack([i.ravel(), j.ravel(), np.zeros(i.size)], axis=1) * float(square_mm)
