"""The technician's routines end to end: capture, solve, check, report, store.

Hardware comes in through the protocols (Camera, Turntable), so `--sim` and a real box
run the same code. Nothing is stored unless the result passed every check; with
simulator truth at hand the result also records the truth and each estimate's error.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable

import numpy as np

from station.calibration import report
from station.calibration.corners import CoverageTracker, find_board
from station.calibration.errors import BoardNotFound, CalibrationRejected, CameraMoved, NotEnoughPoses
from station.calibration.guided import Technician, guided_capture
from station.calibration.intrinsics import IntrinsicsLimits, corner_effect_px, solve_intrinsics
from station.calibration.store import latest_calibration, save_calibration
from station.calibration.turntable_axis import (AxisFit, AxisLimits, board_body_corners,
                                                board_corners_object, fit_axis)
from station.camera_model import CameraModel, Intrinsics, Pose

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BoardGeometry:
    """The printed board: squares from the station config, margin/thickness/stand measured."""

    squares: tuple[int, int]
    square_mm: float
    margin_mm: float
    thickness_mm: float = 2.0
    stand_mm: float = 0.0  # height of the board's lowest edge above the platter

    @classmethod
    def from_config(cls, cal, margin_mm: float | None = None, thickness_mm: float = 2.0,
                    stand_mm: float = 0.0) -> "BoardGeometry":
        sq = float(cal.board_square_mm)
        return cls((int(cal.board_squares[0]), int(cal.board_squares[1])), sq,
                   sq if margin_mm is None else float(margin_mm), thickness_mm, stand_mm)

    @property
    def pattern(self) -> tuple[int, int]:
        return self.squares[0] - 1, self.squares[1] - 1

    def object_points(self) -> np.ndarray:
        return board_corners_object(self.squares, self.square_mm)

    def body(self) -> np.ndarray:
        """The board's box corners (board frame); its lowest point stands `stand_mm` above the platter."""
        return board_body_corners(self.squares, self.square_mm, self.margin_mm, self.thickness_mm)

    def to_dict(self) -> dict:
        return {"squares": list(self.squares), "square_mm": self.square_mm, "margin_mm": self.margin_mm,
                "thickness_mm": self.thickness_mm, "stand_mm": self.stand_mm}


def intrinsics_error(est: Intrinsics, true: Intrinsics) -> dict:
    return {"focal_rel": float(max(abs(est.fx / true.fx - 1), abs(est.fy / true.fy - 1))),
            "principal_px": float(np.hypot(est.cx - true.cx, est.cy - true.cy)),
            "k1_abs": float(abs(est.dist[0] - true.dist[0]))}


# --- camera ---------------------------------------------------------------------------

def intrinsics_limits(station, name: str, min_images: int) -> IntrinsicsLimits:
    cal = station.calibration
    return IntrinsicsLimits(focal_tolerance_rel=station.camera(name).focal_tolerance_rel,
                            max_rms_px=cal.max_rms_px, min_images=min_images,
                            model=getattr(cal, "intrinsics_model", "auto"))


def calibrate_camera(camera, name: str, station, technician: Technician, data_dir, *,
                     nominal: Intrinsics, board: BoardGeometry, max_frames: int = 120,
                     show: Callable[[str], None] | None = None, panel=None,
                     true_intrinsics: Intrinsics | None = None, now=None,
                     min_images: int | None = None, expose: bool = True) -> dict:
    """Guided capture + Zhang solve for one camera; stores a new version and returns its
    summary (the `--out` figures). Raises a CalibrationError subclass, storing nothing."""
    cal = station.calibration
    obj = board.object_points()
    need = int(min_images if min_images is not None else cal.min_images)
    tracker = CoverageTracker((nominal.width, nominal.height), obj, nominal, min_images=need)
    first = False
    if expose:
        from station.calibration.guided import auto_expose

        if not technician.next_pose("hold the board in the middle of the image"):
            raise NotEnoughPoses(f"camera {name}: capture cancelled")
        auto_expose(camera)
        first = True
    log_ = guided_capture(camera, technician, tracker, board.pattern, max_frames=max_frames,
                          show=show, panel=panel, camera_name=name, first_pose_ready=first)
    if not log_.kept:
        why = "; ".join(sorted({r for _, r in tracker.rejected})) or "no frames"
        raise BoardNotFound(
            f"camera {name}: no usable board in {log_.frames} frames ({why}). Check that a "
            f"{board.squares[0]} x {board.squares[1]}-square board (calibration.board_squares) is in view, "
            f"lit and in focus")
    if not tracker.sufficient():
        raise NotEnoughPoses(f"camera {name}: capture stopped with coverage incomplete: "
                             f"{'; '.join(tracker.missing())}. Run again and follow the hints")
    return solve_and_store_camera(name, station, data_dir, log_.kept, nominal=nominal, board=board,
                                  min_images=min(need, len(log_.kept)), frames=log_.frames,
                                  rejected=[f"{s}: {r}" for s, r in tracker.rejected],
                                  coverage=tracker.coverage(), images=log_.images,
                                  true_intrinsics=true_intrinsics, now=now, source="guided capture")


def solve_and_store_camera(name: str, station, data_dir, dets: list, *, nominal: Intrinsics,
                           board: BoardGeometry, min_images: int, frames: int | None = None,
                           rejected: list[str] = (), coverage: dict | None = None, images: dict | None = None,
                           true_intrinsics: Intrinsics | None = None, now=None, source: str = "") -> dict:
    """The part every camera calibration shares, live or from files: solve with model
    selection and checks, report (pictures, text), store; returns the summary."""
    obj = board.object_points()
    res = solve_intrinsics(dets, obj, nominal, intrinsics_limits(station, name, min_images), camera=name)
    I = res.intrinsics
    frames = len(dets) if frames is None else frames
    m = res.model
    summary = {"rms_px": res.rms_px, "fx": I.fx, "fy": I.fy, "cx": I.cx, "cy": I.cy, "dist": list(I.dist),
               "model": m["name"], "model_why": m["why"], "images": len(res.kept), "frames": frames,
               "per_image_rms_px": res.per_image_rms, "outliers": res.outliers,
               "outliers_why": m.get("dropped_why", {}), "rejected": list(rejected)}
    sections = {"intrinsics": I.to_dict(),
                "camera_calibration": {**res.to_dict(), "board": board.to_dict(), "frames": frames,
                                       "rejected": list(rejected), "coverage": coverage,
                                       "nominal": nominal.to_dict(), "source": source},
                "turntable": None, "scale": None}  # new intrinsics invalidate the old axis
    if true_intrinsics is not None:
        err = intrinsics_error(I, true_intrinsics)
        summary["error"] = err
        sections["sim"] = {"true_intrinsics": true_intrinsics.to_dict(), "intrinsics_error": err}
    dropped = m.get("dropped_why", {})
    rows = [(d.source, res.per_image_rms[d.source], res.heldout_per_image.get(d.source), "") for d in res.kept]
    rows += [(k, v, v, dropped.get(k, "dropped")) for k, v in res.outliers.items()]
    rows.sort(key=lambda r: r[0])
    files = {"residuals.png": report.residual_picture(
        (I.width, I.height), [d.corners for d in res.kept], res.residuals,
        f"{name}: model {m['name']}, RMS {res.rms_px:.3f} px, {len(res.kept)} images"),
        "views.png": report.per_view_picture(
            f"{name}: per-view residuals, model {m['name']} ({'forced' if m.get('forced') else 'chosen'})",
            f"freed {', '.join(m['freed'])}; dropped {len(res.outliers)}: {', '.join(sorted(res.outliers)) or 'none'}",
            rows)}
    shown = next((d for d in res.kept if d.source in (images or {})), None)
    if shown is not None:
        files["corners.png"] = report.corners_picture(images[shown.source], shown.corners, board.pattern,
                                                      f"{name}: {shown.source}")
    lines = [f"camera {name}: {len(res.kept)} images kept of {frames} ({source or 'capture'})",
             f"model {m['name']}{' (forced by the station file)' if m.get('forced') else ''}: {m['why']}",
             f"fx {I.fx:.2f} fy {I.fy:.2f} cx {I.cx:.2f} cy {I.cy:.2f} px; dist {np.round(I.dist, 5).tolist()}",
             f"1-sigma at the image corner (px): "
             f"{ {k: round(v, 3) for k, v in corner_effect_px(res.model.get('std', {}), I).items()} }",
             f"RMS reprojection {res.rms_px:.3f} px (first screening solve {res.first_rms_px:.3f}), held-out RMS "
             f"{m.get('heldout_rms_px', float('nan')):.3f} px",
             *[f"  {k}: {v:.3f} px (held-out {res.heldout_per_image.get(k, float('nan')):.3f})"
               for k, v in res.per_image_rms.items()],
             f"views dropped: {dropped or 'none'}"]
    for c in m.get("candidates", []):
        lines.append(f"  candidate {c['model']}: {'taken' if c['taken'] else 'not taken'}, RMS {c['rms_px']:.4f}, "
                     f"fx {c['fx']:.1f} fy {c['fy']:.1f} cx {c['cx']:.1f} cy {c['cy']:.1f}: {c['why']}")
    if "error" in summary:
        lines.append(f"sim error: {summary['error']}")
    files["report.txt"] = report.text_report(f"Camera calibration: {name}", lines)
    stored = save_calibration(data_dir, name, "camera", sections, station=station.name, now=now,
                              extra_files=files)
    summary["id"] = stored.id
    summary["path"] = str(stored.path)
    return summary


# --- turntable --------------------------------------------------------------------------

def _unwrap(enc: float, commanded: float) -> float:
    return enc - 360.0 * round((enc - commanded) / 360.0)


def capture_turntable_views(turntable, cameras: dict, pattern: tuple[int, int], angles: list[float],
                            clock, settle_s: float = 0.5, grab_timeout_s: float = 2.0,
                            home: bool = True) -> tuple[dict[str, list], dict[str, dict]]:
    """Turn through `angles` (deg from encoder zero); at each, grab every camera and detect.
    Returns ({camera: [(encoder deg, corners)]}, {camera: {encoder deg: image}})."""
    if home:
        turntable.home()
    views = {n: [] for n in cameras}
    images = {n: {} for n in cameras}
    here = 0.0
    for a in angles:
        enc = turntable.move_by(a - here)
        here = a
        clock.sleep(settle_s)
        enc = _unwrap(float(enc), a)
        for n, cam in cameras.items():
            fr = cam.grab(grab_timeout_s)
            det, why = find_board(fr.image, pattern, source=f"{n}@{enc:.2f}")
            if det is not None:
                views[n].append((enc, det.corners))
                if not images[n] or abs(enc) < abs(next(iter(images[n]))):
                    images[n] = {enc: fr.image}  # one frame for the picture, not all of them
            else:
                log.info("camera %s at %.2f deg: %s", n, enc, why)
    turntable.move_by(-here)  # back to zero for the next routine
    clock.sleep(settle_s)
    for n, cam in cameras.items():  # the closing check: the board where it was at zero?
        zero = [uv for enc, uv in views[n] if abs(enc) < 0.2]
        if not zero:
            continue
        det, _ = find_board(cam.grab(grab_timeout_s).image, pattern)
        shift = float(np.max(np.linalg.norm(det.corners - zero[0], axis=1))) if det is not None else np.inf
        if shift > 1.0:
            raise CameraMoved(
                f"camera {n}: back at 0 deg the board is {shift:.1f} px from where this camera saw it at "
                f"0 deg at the start: the camera (or the board) moved during the run; fix it and run again")
    return views, images


def axis_limits(station) -> AxisLimits:
    tt = station.turntable
    return AxisLimits(axis_tolerance_mm=tt.axis_tolerance_mm, axis_position_mm=tuple(tt.axis_position_mm),
                      max_rms_px=max(station.calibration.max_rms_px, 0.5),
                      direction=getattr(tt, "direction", "ccw"))


def latest_intrinsics(data_dir, names, given: dict | None = None) -> dict[str, Intrinsics]:
    intr = {}
    for n in names:
        if given and n in given:
            intr[n] = given[n]
            continue
        latest = latest_calibration(data_dir, n)
        if latest is None or latest.intrinsics is None:
            raise NotEnoughPoses(f"camera {n}: no camera calibration in {data_dir}: run "
                                 f"`station calibrate camera --camera {n}` first")
        intr[n] = latest.intrinsics
    return intr


def calibrate_turntable(turntable, cameras: dict, station, data_dir, *, board: BoardGeometry,
                        angles: list[float], clock, intrinsics: dict[str, Intrinsics] | None = None,
                        true_poses: dict[str, Pose] | None = None, now=None,
                        limits: AxisLimits | None = None) -> dict:
    """Axis + pose at encoder 0 for every camera; stores a new version per camera (all or
    none) and returns {"cameras": {name: summary}}."""
    intr = latest_intrinsics(data_dir, list(cameras), intrinsics)
    from station.calibration.guided import auto_expose

    turntable.home()
    for cam in cameras.values():
        auto_expose(cam)
    views, images = capture_turntable_views(turntable, cameras, board.pattern, angles, clock, home=False)
    return fit_and_store_turntable(station, data_dir, views, images, board=board, intrinsics=intr,
                                   true_poses=true_poses, now=now, limits=limits, source="capture",
                                   n_angles=len(angles))


def fit_and_store_turntable(station, data_dir, views: dict[str, list], images: dict[str, dict] | None, *,
                            board: BoardGeometry, intrinsics: dict[str, Intrinsics],
                            true_poses: dict[str, Pose] | None = None, now=None, limits: AxisLimits | None = None,
                            source: str = "", n_angles: int | None = None) -> dict:
    """The part every turntable calibration shares, live or from files: fit each camera's
    axis (dropping and reporting views off the circle), report, store all or none."""
    lim = limits or axis_limits(station)
    obj = board.object_points()
    body = board.body()
    fits: dict[str, AxisFit] = {}
    for n, vs in views.items():
        if not vs:
            raise BoardNotFound(f"camera {n}: no board of {board.pattern[0]} x {board.pattern[1]} inner corners "
                                f"at any of {n_angles or 0} table angles: stand the board on the platter facing "
                                f"the cameras (calibration.board_squares must match it)")
        nominal_pose = station.camera(n).nominal_pose()
        fits[n] = fit_axis(n, intrinsics[n], obj, vs, body, nominal_pose, lim)
        if board.stand_mm:
            f = fits[n]
            f.axis_point = f.axis_point - board.stand_mm * f.axis_dir
            f.pose_at_zero = Pose(f.pose_at_zero.R, f.axis_point.copy())
    out = {}
    staged = []
    for n, f in fits.items():
        summ = {k: v for k, v in f.to_dict().items() if k not in ("pose_at_zero",)}
        sections = {"turntable": {**f.to_dict(), "board": board.to_dict(), "intrinsics_used": intrinsics[n].to_dict(),
                                  "source": source}}
        if true_poses is not None and n in true_poses:
            err = axis_error(f, true_poses[n])
            summ["error"] = err
            sections["sim_turntable"] = {"true_pose_at_zero": true_poses[n].to_dict(), "error": err}
        model = CameraModel(intrinsics[n], f.pose_at_zero)
        I = intrinsics[n]
        if images and images.get(n):
            enc0 = next(iter(images[n]))
            img0 = images[n][enc0]
        else:  # corners from a file: draw on a dark frame with the corners of the view nearest 0
            enc0, uv0 = min(views[n], key=lambda v: abs(v[0]))
            img0 = report.blank_view((I.width, I.height), [uv0])
        sign = lim.sign
        rows = [(f"{a:g} deg", x, None, "") for a, x in zip(f.angles_deg, f.per_angle_rms_px)]
        rows += [(f"{k} deg", float("nan") if "circle" not in w else float(w.split("residual ")[1].split(" ")[0]),
                  None, w) for k, w in f.dropped.items()]
        rows = [(a, 0.0 if np.isnan(x) else x, h, w) for a, x, h, w in rows]
        files = {"axis.png": report.axis_picture(img0, _model_at(model, sign * enc0), None,
                                                 f"{n}: axis, table at {enc0:.1f} deg, RMS {f.rms_px:.2f} px"),
                 "views.png": report.per_view_picture(
                     f"{n}: turntable, residual per table angle (joint fit of all views)",
                     f"dropped {len(f.dropped)}: {', '.join(f.dropped) or 'none'}; direction {f.direction}", rows,
                     f.moved_limit_px),
                 "report.txt": report.text_report(f"Turntable calibration: {n}", [
                     f"source: {source or 'capture'}; table direction {f.direction} (seen from above, encoder up)",
                     f"angles {np.round(f.angles_deg, 2).tolist()}",
                     f"per-angle RMS px {np.round(f.per_angle_rms_px, 3).tolist()}",
                     f"views dropped: {f.dropped or 'none'}",
                     f"axis direction (camera) {np.round(f.axis_dir, 5).tolist()}",
                     f"plant origin (camera, mm) {np.round(f.axis_point, 2).tolist()}",
                     f"camera azimuth at encoder 0: {f.azimuth_deg:.2f} deg",
                     f"board circle: radius {f.radius_mm:.1f} mm, radial rms {f.circle_rms_mm:.2f} mm, "
                     f"plane rms {f.plane_rms_mm:.2f} mm",
                     *([f"sim error: {summ['error']}"] if "error" in summ else [])])}
        staged.append((n, sections, files))
        out[n] = summ
    for n, sections, files in staged:  # every camera passed: store them all
        stored = save_calibration(data_dir, n, "turntable", sections, station=station.name, now=now,
                                  extra_files=files)
        out[n]["id"] = stored.id
        out[n]["path"] = str(stored.path)
    return {"cameras": out}


def _model_at(model: CameraModel, encoder_deg: float) -> CameraModel:
    return CameraModel(model.intrinsics, model.pose.compose_turntable(encoder_deg))


def axis_error(fit: AxisFit, true_pose: Pose) -> dict:
    """Against the simulator: plant +y and origin seen from the true camera (the sim's
    encoder zero is the platter's rest frame, i.e. the station frame)."""
    a_true = true_pose.R @ np.array([0.0, 1.0, 0.0])
    o_true = true_pose.t
    ang = float(np.degrees(np.arccos(np.clip(np.dot(a_true, fit.axis_dir), -1.0, 1.0))))
    d = o_true - fit.axis_point
    perp = d - np.dot(d, fit.axis_dir) * fit.axis_dir
    est_c = fit.pose_at_zero.center
    true_c = true_pose.center
    az_true = float(np.degrees(np.arctan2(true_c[0], true_c[2])))
    return {"axis_angle_err_deg": ang, "axis_pos_err_mm": float(np.linalg.norm(perp)),
            "platter_height_err_mm": float(abs(np.dot(d, fit.axis_dir))),
            "camera_centre_err_mm": float(np.linalg.norm(est_c - true_c)),
            "azimuth_err_deg": float((fit.azimuth_deg - az_true + 180.0) % 360.0 - 180.0)}


def require_calibrated(data_dir, names) -> dict[str, CameraModel]:
    """{camera: model at encoder 0} from the latest calibrations; raises if one is missing."""
    out = {}
    for n in names:
        c = latest_calibration(data_dir, n)
        if c is None or c.intrinsics is None or c.pose_at_zero is None:
            raise CalibrationRejected(f"camera {n}: needs a camera and a turntable calibration first "
                                      f"(`station calibrate camera`, `station calibrate turntable`)")
        out[n] = CameraModel(c.intrinsics, c.pose_at_zero)
    return out


# --- scale ---------------------------------------------------------------------------------

def turn_and_grab(turntable, cameras: dict, angles: list[float], clock, on_frame: Callable, settle_s: float = 0.5,
                  grab_timeout_s: float = 2.0) -> None:
    """Turn through `angles` from encoder zero calling `on_frame(camera, angle, image)`; back to zero after."""
    here = 0.0
    for a in angles:
        turntable.move_by(a - here)
        here = a
        clock.sleep(settle_s)
        for n, cam in cameras.items():
            on_frame(n, float(a), cam.grab(grab_timeout_s).image)
    turntable.move_by(-here)


def check_scale(turntable, cameras: dict, station, data_dir, *, angles: list[float], clock,
                place_block: Callable[[bool], None], true_size_mm=None, now=None,
                max_scale_error: float = 0.02) -> dict:
    """Measure the calibration block with the calibrated cameras: the views with the block,
    then the same views of the empty platter (`place_block(False)` asks for it to be
    removed). Stores a `scale` section for every camera and returns the figures."""
    from station.calibration.guided import auto_expose
    from station.calibration.scale import box_corners, measure_block_edges, silhouette_edges

    models = require_calibrated(data_dir, list(cameras))
    turntable.home()
    place_block(True)
    for cam in cameras.values():
        auto_expose(cam)
    import cv2

    # Frames of the first pass are kept PNG-compressed (a 10-megapixel frame is 30 MB raw);
    # the second pass turns each pair into outline points at once.
    with_block: dict[str, dict[float, bytes]] = {n: {} for n in cameras}
    shown: dict[str, tuple[float, np.ndarray]] = {}

    def keep(n, a, img):
        with_block[n][a] = cv2.imencode(".png", img)[1].tobytes()
        shown.setdefault(n, (a, img))

    turn_and_grab(turntable, cameras, angles, clock, keep)
    place_block(False)
    edges: dict[str, dict[float, np.ndarray]] = {n: {} for n in cameras}

    sign = axis_limits(station).sign  # the plant turns by sign * encoder angle about +y

    def outline(n, a, empty_img):
        img = cv2.imdecode(np.frombuffer(with_block[n].pop(a), np.uint8), cv2.IMREAD_UNCHANGED)
        edges[n][sign * a] = silhouette_edges(img, empty_img)

    turn_and_grab(turntable, cameras, angles, clock, outline)
    fig = measure_block_edges(edges, models, station.calibration_block, max_scale_error=max_scale_error)
    if true_size_mm is not None:
        t = np.asarray(true_size_mm, float)
        fig["error"] = {"scale_rel": float(abs(fig["measured_mm"][1] / t[1] - 1.0)),
                        "size_rel": (np.abs(np.asarray(fig["measured_mm"]) / t - 1.0)).tolist()}
    corners = box_corners(fig["params"][0:2], fig["params"][2], fig["params"][3:6])
    section = {k: v for k, v in fig.items() if k != "params"}
    ids = {}
    for n, m in models.items():
        a0, img0 = shown[n]
        pc = m.pose.compose_turntable(sign * a0).to_camera(corners)
        files = {"block.png": report.box_picture(img0, m.intrinsics, pc,
                                                 f"{n}: block {np.round(fig['measured_mm'], 2).tolist()} mm"),
                 "report.txt": report.text_report("Scale check (calibration block)", [
                     f"measured {np.round(fig['measured_mm'], 3).tolist()} mm, true {fig['true_mm']} mm",
                     f"scale factor (true/measured height) {fig['scale']:.5f}, error {fig['scale_error_rel'] * 100:+.3f} %",
                     f"outline fit RMS {fig['rms_px']:.3f} px over {len(fig['views'])} views"])}
        stored = save_calibration(data_dir, n, "scale", {"scale": section}, station=station.name, now=now,
                                  extra_files=files)
        ids[n] = stored.id
    fig["ids"] = ids
    return fig
