"""One scan's reconstruction, in order: poses -> dense cloud -> clean -> pot frame -> metric -> QC.

Why one function over the parts: each part (dense, sfm, clean, align, scale, qc) is a
pure function of arrays and cameras that its own tests pin down; this module decides
which poses a scan gets, runs the parts, times them and collects what each found into
the record the stage writes (`stages/reconstruction.json`, docs/reconstruction.md).

Poses: a scan whose every camera is calibrated (intrinsics + turntable axis) has metric
poses from the encoder; structure from motion then only checks them when the profile
asks (`reconstruct.sfm: check`). Without a calibration, SfM gives the poses, the ring
of camera centres gives the axis and the calibration block in the cloud gives the
metric scale (the seed's method).

The ground truth of a simulated scan is read only at the end, to report accuracy.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

log = logging.getLogger(__name__)

Progress = Callable[[str, float], None]


class ReconstructionFailed(Exception):
    """The scan gives no usable cloud; `record` is what was found on the way."""

    def __init__(self, message: str, record: dict):
        super().__init__(message)
        self.record = record


@dataclass
class Reconstruction:
    """What the stage writes: the raw and the final cloud, the record, the SfM model dir."""

    raw_points: np.ndarray
    raw_colors: np.ndarray
    raw_normals: np.ndarray | None
    points: np.ndarray  # pot frame, mm
    colors: np.ndarray
    normals: np.ndarray | None
    record: dict
    sfm_dir: Path | None = None
    messages: list[str] = field(default_factory=list)
    # per point of `points`: 0 a silhouette surface, 1 bark seen through the needle crown
    # (bark.py), 2 the stem below the rim seen against the soil (below_rim.py); written to
    # cloud.ply as `hidden_stem` (None: no such point), read by the segmentation
    hidden_stem: np.ndarray | None = None


class _Timer:
    def __init__(self) -> None:
        self.s: dict[str, float] = {}

    def __call__(self, name: str):
        timer = self

        class _T:
            def __enter__(self):
                self.t0 = time.perf_counter()

            def __exit__(self, *exc):
                timer.s[name] = round(timer.s.get(name, 0.0) + time.perf_counter() - self.t0, 3)

        return _T()


def _rings(views) -> list[np.ndarray]:
    by_cam: dict[str, list[np.ndarray]] = {}
    for v in views:
        by_cam.setdefault(v.camera, []).append(v.model.pose.center)
    return [np.array(c) for _, c in sorted(by_cam.items()) if len(c) >= 3]


def _rotate_normals(T: np.ndarray, normals: np.ndarray | None) -> np.ndarray | None:
    if normals is None:
        return None
    R = T[:3, :3] / np.cbrt(np.linalg.det(T[:3, :3]))
    return (np.asarray(normals, np.float64) @ R.T).astype(np.float32)


def _sfm_masks(params):
    """Masks for SfM's features: the same background threshold the carving uses."""
    from station.reconstruct.masks import foreground_mask
    from station.reconstruct.views import read_image

    def mask(view):
        try:
            return foreground_mask(read_image(view), params.background_min_rgb, params.background_max_rgb)
        except Exception:  # an unreadable view: SfM reads it too and reports it
            return None

    return mask


def reconstruct(folder, out_dir: Path, *, progress: Progress | None = None) -> Reconstruction:
    """Reconstruct the scan in `folder` (a ScanFolder); SfM's model goes under `out_dir/sfm`."""
    from station.config import load_profile, load_station
    from station.reconstruct import align as align_mod
    from station.reconstruct import qc as qc_mod
    from station.reconstruct import scale as scale_mod
    from station.reconstruct.clean import clean_with_config
    from station.reconstruct.dense import DenseError, dense_cloud, params_from
    from station.scan.cameras import scan_cameras

    say = progress or (lambda msg, frac: None)
    timer = _Timer()
    profile = load_profile(folder.path / "profile.yaml")
    station = load_station(folder.path / "station.yaml")
    rc = profile.reconstruct
    dense_params = params_from(profile)
    record: dict = {"stages_s": timer.s, "points": {}, "messages": []}
    messages: list[str] = record["messages"]

    with timer("cameras"):
        views = scan_cameras(folder)
    sources = sorted({v.source for v in views})
    for w in sorted({w for v in views for w in v.warnings}):
        messages.append(w)
    calibrated = bool(views) and all(v.source == "calibrated" for v in views)
    record["poses"] = {"source": "calibrated" if calibrated else "sfm", "camera_sources": sources,
                       "views": len(views)}

    # --- poses -------------------------------------------------------------------------
    sfm_dir = None
    pose_residuals = None
    metric = calibrated
    if not calibrated or rc.sfm == "check":
        if rc.sfm == "never" and not calibrated:
            raise ReconstructionFailed("no turntable calibration and SfM is off (reconstruct.sfm: never): "
                                       "run `station calibrate camera` and `turntable`, or allow SfM", record)
        from station.reconstruct.sfm import SfmError, compare_with_encoder, run_sfm, to_station_frame

        sfm_dir = Path(out_dir) / "sfm"
        try:
            with timer("sfm"):
                say("sfm", 0.0)
                res = run_sfm(views, sfm_dir, masks=_sfm_masks(dense_params), neighbours=rc.sfm_neighbours,
                              progress=lambda step, done, total: say(f"sfm {step} {done}/{total}", 0.0))
        except SfmError as e:
            if calibrated:
                messages.append(f"SfM cross-check skipped: {e}")
                record["sfm"] = {"error": str(e)}
                res = None
            else:
                raise ReconstructionFailed(f"no calibration and no SfM solution: {e}", record) from None
        if res is not None:
            record["sfm"] = res.to_dict()
            if calibrated:
                check = compare_with_encoder(res, views)
                record["sfm"]["encoder_check"] = check.to_dict()
                pose_residuals = {f"{c}/{v}": r for (c, v), r in check.rotation_deg.items()}
                if check.flagged:
                    messages.append(f"{len(check.flagged)} view(s) disagree with the encoder poses (slipped pot "
                                    f"or missed step?): " + ", ".join(f"{c}/{v}" for c, v in check.flagged[:8]))
            else:
                frame = to_station_frame(res, views)
                record["sfm"]["frame"] = frame.to_dict() if hasattr(frame, "to_dict") else {}
                registered = []
                for v in views:
                    cam = res.cameras.get((v.camera, int(v.view)))
                    if cam is not None:
                        registered.append(dataclasses.replace(v, model=frame.axis.apply_camera(cam), source="sfm"))
                left = len(views) - len(registered)
                if left:
                    messages.append(f"{left} view(s) not registered by SfM: left out")
                views = registered
                record["poses"]["source"] = "sfm"

    # --- dense cloud -------------------------------------------------------------------
    try:
        with timer("dense"):
            dense = dense_cloud(views, profile, progress=lambda m, f: say(f"dense: {m}", f))
    except DenseError as e:
        raise ReconstructionFailed(str(e), record) from None
    for k, v in dense.info.get("stages_s", {}).items():
        if k != "total":
            timer.s[f"dense.{k}"] = v
    record["dense"] = {k: dense.info[k] for k in ("views_total", "views_used", "views_left_out", "counts", "params")
                       if k in dense.info}
    for p in dense.info.get("views_left_out", []):
        messages.append(f"view left out: {p.get('camera')}/{p.get('view')}: {p.get('reason')}")
    record["points"]["raw"] = int(len(dense.points))

    # --- cleaning ----------------------------------------------------------------------
    with timer("clean"):
        cleaned = clean_with_config(dense.points, dense.colors, rc.clean,
                                    background=(rc.background_min_rgb, rc.background_max_rgb))
    record["clean"] = cleaned.report()
    record["points"]["clean"] = int(len(cleaned.points))
    normals = dense.normals[cleaned.kept] if dense.normals is not None else None
    if len(cleaned.points) < 200:
        raise ReconstructionFailed(f"empty scene: {len(cleaned.points)} points left after cleaning "
                                   f"(nothing on the platter, or the masks' thresholds are wrong)", record)

    # --- pot frame and metric scale (the block: the scale without calibration, else a check)
    blk = station.calibration_block
    try:
        with timer("align_scale"):
            T, frame = scale_mod.calibrate_frame(
                cleaned.points, blk, metric=metric, camera_centres=_rings(views),
                camera_up=np.array([-v.model.pose.R[1] for v in views]), mm_per_unit=1.0)
    except align_mod.PotNotFound as e:
        raise ReconstructionFailed(f"pot not found: {e}", record) from None
    except scale_mod.BlockNotFound as e:
        raise ReconstructionFailed(f"no metric scale: {e}", record) from None
    messages.extend(frame.get("messages", []))
    block_check, block_error = frame.get("block_check"), frame.get("block_error")
    if block_error:
        messages.append(block_error)
    record["alignment"] = frame["alignment"]
    record["block"] = {**(frame.get("block") or {}), "check": block_check, "error": block_error}
    record["scale"] = float(frame["scale"])
    record["scale_source"] = frame["scale_source"]
    record["transform"] = np.asarray(T).tolist()
    P = align_mod.apply_transform(T, cleaned.points)
    colours, normals, world = cleaned.colours, _rotate_normals(T, normals), cleaned.points
    if rc.clean.drop_lid:
        with timer("lid"):
            keep = _lid_keep(P, T, views, frame, record, normals)
        P, world = P[keep], world[keep]
        colours = colours[keep] if colours is not None else None
        normals = normals[keep] if normals is not None else None

    # inferred points join the silhouette surface: `hidden` flags them (0 seen, 1 stem in the
    # crown, 2 stem below the rim; None while there is none)
    hidden = None

    def add(pot, wld, col, nrm, flag: int) -> None:
        nonlocal P, world, colours, normals, hidden
        if not len(pot):
            return
        flags = hidden if hidden is not None else np.zeros(len(P), np.uint8)
        hidden = np.concatenate([flags, np.full(len(pot), flag, np.uint8)])
        P, world = np.concatenate([P, pot]), np.concatenate([world, wld])
        colours = np.concatenate([colours, col]) if colours is not None else None
        normals = np.concatenate([normals, nrm]) if normals is not None else None
        record["points"]["clean"] = int(len(P))

    T_inv = np.linalg.inv(np.asarray(T, np.float64))
    if getattr(rc, "hidden_stem", True) and dense.hull_cells is not None and len(P):
        with timer("hidden_stem"):
            add_w, add_c, add_n = _hidden_stem(dense, T, frame, world, record)
        add(align_mod.apply_transform(T, add_w), add_w, add_c, _rotate_normals(T, add_n), 1)
        record["points"]["hidden_stem"] = int(len(add_w))

    if getattr(rc, "thin_tips", True) and dense.hull_cells is not None and len(P):
        with timer("tips"):
            add_w, add_c, add_n = _tips(dense, T, P, colours, record)
        add(align_mod.apply_transform(T, add_w), add_w, add_c, add_n, 0)
        record["points"]["tips"] = int(len(add_w))

    if getattr(rc, "stem_below_rim", True) and rc.clean.drop_lid and len(P):
        with timer("stem_below_rim"):
            add_p, add_c, add_n = _stem_below_rim(dense, T, frame, P, colours, record)
        add(add_p, align_mod.apply_transform(T_inv, add_p), add_c, add_n, 2)
        record["points"]["stem_below_rim"] = int(len(add_p))
    if hidden is not None and not hidden.any():
        hidden = None

    # --- is the plant's top inside the frame? ------------------------------------------
    if dense.silhouettes:
        record["frame_top"] = frame_top_record(sil for _, sil in dense.silhouettes)
        if not record["frame_top"]["plant_top_in_view"]:
            messages.append(f"the plant reaches the top edge of the image in every camera "
                            f"({views_cut_text(record['frame_top'])}): it is taller than the field of view, and "
                            f"the cloud's top is the frame's")

    # --- quality check -----------------------------------------------------------------
    with timer("qc"):
        qc_views = ((model, sil.full_mask()) for model, sil in dense.silhouettes) if dense.silhouettes else None
        record["qc"] = qc_mod.run_qc(views=qc_views, points_world=world, points_aligned=P,
                                     pose_residuals_px=None, block_check=block_check, block_error=block_error,
                                     thresholds=rc.qc)
    if pose_residuals is not None:
        record["qc"]["pose_rotation_deg"] = pose_residuals
        flagged = record.get("sfm", {}).get("encoder_check", {}).get("flagged", [])
        if flagged:
            record["qc"]["passed"] = False
            record["qc"]["reasons"].append(f"{len(flagged)} view(s) whose SfM pose disagrees with the encoder")

    # --- accuracy against the truth (simulated scans only) -------------------------------
    with timer("accuracy"):
        acc = accuracy_if_simulated(folder.path, P, record["scale_source"])
    if acc is not None:
        record["accuracy"] = acc

    record["total_s"] = round(sum(v for k, v in timer.s.items() if "." not in k), 3)
    return Reconstruction(dense.points, dense.colors, dense.normals, P, colours, normals, record, sfm_dir, messages,
                          hidden_stem=hidden)


def frame_top_record(silhouettes, share: float = 0.5) -> dict:
    """Whether the plant's top is inside some camera's frame: {"views_cut": {camera: [views
    whose foreground reaches the image's top row, views]}, "plant_top_in_view": bool}.

    Why: a plant taller than every camera's field of view leaves the frame at the top, and
    the cloud's top is then the frame's, not the plant's (population seedling 5008, 284 mm:
    its tip lies above every image of both cameras, and the cloud read 257 mm). One camera
    whose foreground reaches the top row in at most `share` of its views is enough: the
    oblique camera cuts a tall crown while the front one still sees over it (seedling
    5000, 235 mm). The traits stage reads this and does not report a height it cannot see."""
    cut: dict[str, list[int]] = {}
    for sil in silhouettes:
        seen = cut.setdefault(sil.name.split("/")[0], [0, 0])
        seen[0] += int(sil.reaches_top)
        seen[1] += 1
    in_view = any(t <= share * n for t, n in cut.values() if n)
    return {"views_cut": cut, "share": share, "plant_top_in_view": bool(in_view)}


def views_cut_text(frame_top: dict) -> str:
    """frame_top_record's counts in words: "front 72 of 72, oblique 70 of 72 views"."""
    try:
        cut = ", ".join(f"{c} {int(t)} of {int(n)}" for c, (t, n) in sorted(frame_top.get("views_cut", {}).items()))
    except (TypeError, ValueError, AttributeError):
        cut = ""
    return f"{cut} views" if cut else "most views of every camera"


def _lid_keep(P, T, views, frame, record, normals=None) -> np.ndarray:
    """The points that are not the hull's lid over the soil (station.reconstruct.clean.
    lid_points) in the aligned cloud; the step goes into the cleaning record."""
    from station.reconstruct.align import apply_transform
    from station.reconstruct.clean import lid_points

    centres = apply_transform(T, np.array([v.model.pose.center for v in views]))
    horiz = np.hypot(centres[:, 0], centres[:, 2])
    slope = float(np.min(np.maximum(centres[:, 1], 0.0) / np.maximum(horiz, 1e-9)))
    radius = float(frame["alignment"]["rim"]["radius"]) * float(frame.get("scale", 1.0))
    lid, info = lid_points(P, radius, slope, normals=normals)
    keep = ~lid
    record["clean"]["steps"].append({"step": "lid_over_soil", "removed": int(lid.sum()), "remaining": int(keep.sum()),
                                     **info})
    record["clean"]["output"] = int(keep.sum())
    record["points"]["clean"] = int(keep.sum())
    return keep


def _hidden_stem(dense, T, frame, surface_world, record):
    """The stem inside the needle crown (station.reconstruct.bark) from the hull's cells
    above the pot's cap and within 1.2 rim radii of the axis (the block and the pot's own
    colours stay out of the vote); (world points, colours, normals)."""
    from station.reconstruct.align import apply_transform
    from station.reconstruct.bark import hidden_stem_points
    from station.reconstruct.views import load_view

    vox = float(dense.voxel_mm)
    cells = dense.hull_cells
    C = apply_transform(T, (cells.astype(np.float64) + 0.5) * vox)
    R = float(frame["alignment"]["rim"]["radius"]) * float(frame.get("scale", 1.0))
    lid = next((s for s in record.get("clean", {}).get("steps", []) if s.get("step") == "lid_over_soil"), {})
    floor = float(lid.get("cap_top_mm", 0.0)) + 1.0
    sel = (C[:, 1] > floor) & (np.hypot(C[:, 0], C[:, 2]) < 1.2 * R)

    def views():
        for model, image, sil, src in dense.colour_views:
            if image is None:  # not kept in memory (large images): read it again
                try:
                    image = load_view(src).image
                except (ValueError, OSError):
                    continue
            yield model, image, sil

    pts, col, nrm, info = hidden_stem_points(views(), cells[sel], vox, surface_world)
    record["hidden_stem"] = {**info, "floor_mm": floor, "radius_mm": 1.2 * R}
    return pts, col, nrm


def _tips(dense, T, P, colours, record):
    """Needle and leaf tips above the cloud's top, thinner than the carving's test
    (station.reconstruct.tips); (world points, colours of their nearest cloud points,
    pot-frame normals pointing up)."""
    from station.reconstruct.tips import upward_tips

    sils = [sil for _, sil in dense.silhouettes]
    pts, nearest, info = upward_tips(sils, T, P, dense.hull_cells, float(dense.voxel_mm))
    record["tips"] = info
    col = colours[nearest] if colours is not None else None
    nrm = np.tile(np.array([0.0, 1.0, 0.0], np.float32), (len(pts), 1))
    return pts, col, nrm


def _stem_below_rim(dense, T, frame, P, colours, record):
    """The stem between the soil and the lid's top (station.reconstruct.below_rim), from the
    views that look into the pot; (pot-frame points, colours, normals), empty when the lid
    step found no stem column above the lid or the views do not show the stem."""
    from station.reconstruct.below_rim import BelowRimParams, stem_below_rim
    from station.reconstruct.views import load_view

    p = BelowRimParams()
    lid = next((s for s in record.get("clean", {}).get("steps", []) if s.get("step") == "lid_over_soil"), {})
    empty = (np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros((0, 3), np.float32))
    if "stem_axis_xz_mm" not in lid or colours is None:
        record["stem_below_rim"] = {"points": 0, "reason": "no stem column found just above the lid"}
        return empty
    ax, rho, top = lid["stem_axis_xz_mm"], float(lid["stem_column_radius_mm"]), float(lid["cap_top_mm"])
    r = np.hypot(P[:, 0] - ax[0], P[:, 2] - ax[1])
    band = (P[:, 1] >= top) & (P[:, 1] < top + p.band_mm) & (r <= rho)
    R = float(frame["alignment"]["rim"]["radius"]) * float(frame.get("scale", 1.0))

    def reader(src):
        def read():
            try:
                return load_view(src).image
            except (ValueError, OSError):
                return None
        return read

    # an image not kept in memory (large images) is read again, only for the views into the pot
    views = ((model, image if image is not None else reader(src)) for model, image, _sil, src in dense.colour_views)
    pts, col, nrm, info = stem_below_rim(views, T, R, ax, rho, top, colours[band], p, occluders=P)
    record["stem_below_rim"] = info
    return pts, col, nrm


def accuracy_if_simulated(scan_path: Path, points_pot_frame: np.ndarray, scale_source: str) -> dict | None:
    """Issue 8's accuracy figures when the scan carries the simulator's truth, else None."""
    from station.reconstruct.truth import TruthError, load_truth_mesh, score

    gt_file, mesh_file = scan_path / "ground_truth.json", scan_path / "ground_truth_mesh.npz"
    if not (gt_file.is_file() and mesh_file.is_file()):
        return None
    try:
        gt = json.loads(gt_file.read_text())
        rim_y, soil_y = float(gt["rim_y_mm"]), float(gt["soil_y_mm"])
        mesh = load_truth_mesh(mesh_file).shifted((0.0, -rim_y, 0.0))
    except (TruthError, KeyError, ValueError, OSError) as e:
        return {"error": f"ground truth unreadable: {e}"}
    out = score(points_pot_frame, mesh, soil_y_mm=soil_y - rim_y)
    out["frame"] = "pot frame; truth moved by -rim_y_mm"
    out["scale_source"] = scale_source
    return out
