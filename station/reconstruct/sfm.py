"""Camera poses from the images alone (pycolmap SfM), and their check against the encoder.

Why: a station without a turntable calibration has only nominal poses (the station
file's rig turned by the encoder angle), and even a calibrated one can be wrong for a
single scan (a pot that slipped on the platter, a missed motor step). Structure from
motion recovers the poses from the plant's own texture (pot labels, block print,
needles); its poses serve when there is no calibration and check the encoder's when
there is one.

What turns and what stands still: the plant, pot, block and platter turn with the table;
the cameras and the box stand still. In the plant's frame, the one SfM reconstructs,
the cameras orbit the table axis, so anything that stands still (box walls, lights,
dust on a window) contradicts the solution: the views' masks keep features on the
turning parts only. The orbit is also what `to_station_frame` uses: each camera's
centres lie on a circle around the table axis, which gives the station's y axis.

Pipeline: SIFT on the CPU per image (cropped to its mask's bounding box, keypoints kept
inside the mask), matching of ring-neighbour pairs only (each view with its +-N
neighbours in its camera's ring and the other cameras' views at nearby angles, far
fewer pairs than exhaustive matching), then poses: triangulation at the encoder poses,
every view placed on its own by PnP against the other views' points, bundle adjustment
with all poses free (COLMAP's incremental mapping from the images alone fails on the
demo rig's nearly affine views: docs/sfm.md). One camera (intrinsics) per station
camera, held at the views' own intrinsics. The model is written in COLMAP's text format.

Pixel convention: COLMAP puts pixel centres at +0.5 (the image's corner is (0, 0)),
`station.camera_model` at integer coordinates; conversions add or remove 0.5.
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from station.camera_model import CameraModel, Intrinsics, Pose

log = logging.getLogger(__name__)

ViewKey = tuple[str, int]

#: COLMAP camera models this module converts to and from `Intrinsics` (OpenCV's k1, k2,
#: p1, p2, k3). SIMPLE_RADIAL (f, cx, cy, k1) is the default: it registered every view of
#: a 72-view scan where RADIAL with free k1, k2 failed.
CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")

MIN_VIEWS = 3


class SfmError(RuntimeError):
    """SfM found no usable solution; the message is a sentence the stage can report."""


# --- results -------------------------------------------------------------------------------


@dataclass
class SfmResult:
    """What SfM recovered, in its own frame (arbitrary origin, orientation and scale)."""

    cameras: dict[ViewKey, CameraModel | None]  # per (camera, view); None: not registered
    intrinsics: dict[str, Intrinsics]  # refined, per station camera (station pixel convention)
    points: np.ndarray  # (N, 3) sparse points, SfM frame
    colors: np.ndarray  # (N, 3) uint8 RGB
    point_errors_px: np.ndarray  # (N,) mean reprojection error of each point
    mean_reprojection_px: float
    model_dir: Path  # COLMAP text model (cameras.txt, images.txt, points3D.txt, ...)
    timings_s: dict[str, float]
    pairs: int
    keypoints_mean: float
    models_found: int
    camera_model: str
    warnings: list[str] = field(default_factory=list)

    @property
    def registered(self) -> int:
        return sum(1 for c in self.cameras.values() if c is not None)

    @property
    def total(self) -> int:
        return len(self.cameras)

    def unregistered(self) -> list[ViewKey]:
        return sorted(k for k, c in self.cameras.items() if c is None)

    def to_dict(self) -> dict:
        """The figures for a stage's JSON (no arrays)."""
        return {
            "registered": self.registered, "views": self.total,
            "unregistered": [list(k) for k in self.unregistered()],
            "mean_reprojection_px": self.mean_reprojection_px,
            "points": int(len(self.points)), "pairs": self.pairs,
            "keypoints_mean": self.keypoints_mean, "models_found": self.models_found,
            "camera_model": self.camera_model,
            "intrinsics": {k: v.to_dict() for k, v in sorted(self.intrinsics.items())},
            "model_dir": str(self.model_dir.name), "timings_s": dict(self.timings_s),
            "warnings": list(self.warnings),
        }


# --- camera model conversions -------------------------------------------------------------


def colmap_params(intr: Intrinsics, model: str) -> list[float]:
    """Station intrinsics -> COLMAP parameters of `model` (initial values for SfM)."""
    k1, k2, p1, p2, k3 = (tuple(intr.dist) + (0.0,) * 5)[:5]
    fx, fy, cx, cy = intr.fx, intr.fy, intr.cx + 0.5, intr.cy + 0.5
    f = 0.5 * (fx + fy)
    if model == "SIMPLE_PINHOLE":
        return [f, cx, cy]
    if model == "PINHOLE":
        return [fx, fy, cx, cy]
    if model == "SIMPLE_RADIAL":
        return [f, cx, cy, k1]
    if model == "RADIAL":
        return [f, cx, cy, k1, k2]
    if model == "OPENCV":
        return [fx, fy, cx, cy, k1, k2, p1, p2]
    if model == "FULL_OPENCV":
        return [fx, fy, cx, cy, k1, k2, p1, p2, k3, 0.0, 0.0, 0.0]
    raise ValueError(f"camera_model: expected one of {', '.join(CAMERA_MODELS)}, got {model!r}")


def intrinsics_from_colmap(model: str, width: int, height: int, params: Sequence[float]) -> Intrinsics:
    """COLMAP camera -> station `Intrinsics` (pixel centres back at integers)."""
    p = [float(x) for x in params]
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        f, cx, cy = p[:3]
        fx = fy = f
        dist = (p[3] if len(p) > 3 else 0.0, p[4] if len(p) > 4 else 0.0, 0.0, 0.0, 0.0)
    elif model in ("PINHOLE", "OPENCV", "FULL_OPENCV"):
        fx, fy, cx, cy = p[:4]
        rest = p[4:] + [0.0] * 5
        dist = tuple(rest[:4]) + ((rest[4] if model == "FULL_OPENCV" else 0.0),)
        if model == "FULL_OPENCV" and any(abs(x) > 0 for x in p[9:12]):
            raise ValueError("FULL_OPENCV with rational terms k4..k6 has no station equivalent")
    else:
        raise ValueError(f"camera model {model!r} has no station equivalent ({', '.join(CAMERA_MODELS)})")
    return Intrinsics(int(width), int(height), fx, fy, cx - 0.5, cy - 0.5, tuple(float(d) for d in dist))


# --- pairs ---------------------------------------------------------------------------------


def _angle_gap(a: float, b: float) -> float:
    d = (a - b) % 360.0
    return min(d, 360.0 - d)


def _ring_step(angles: Sequence[float]) -> float:
    a = np.sort(np.mod(np.asarray(angles, float), 360.0))
    if len(a) < 2:
        return 360.0
    gaps = np.diff(np.concatenate([a, [a[0] + 360.0]]))
    gaps = gaps[gaps > 1e-6]
    return float(np.median(gaps)) if len(gaps) else 360.0


def ring_pairs(views: Sequence[Any], neighbours: int = 8) -> list[tuple[int, int]]:
    """Index pairs to match: each view with the views of its own camera within
    `neighbours` turntable steps, and with other cameras' views within half as many
    (at least one) steps. Angles come from the encoder (the manifest's reading)."""
    if neighbours < 1:
        raise ValueError(f"neighbours must be >= 1, got {neighbours}")
    by_cam: dict[str, list[int]] = {}
    for i, v in enumerate(views):
        by_cam.setdefault(v.camera, []).append(i)
    step = float(np.median([_ring_step([views[i].encoder_deg for i in idx]) for idx in by_cam.values()]))
    within = neighbours * step + 0.5 * step
    across = max(1, neighbours // 2) * step + 0.5 * step
    pairs = []
    for i in range(len(views)):
        for j in range(i + 1, len(views)):
            gap = _angle_gap(views[i].encoder_deg, views[j].encoder_deg)
            same = views[i].camera == views[j].camera
            if gap <= (within if same else across):
                pairs.append((i, j))
    return pairs


# --- features ------------------------------------------------------------------------------


def _read_grey(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise SfmError(f"SfM could not read the image {path} (missing or not an image).")
    return img


def _mask_for(masks, view) -> np.ndarray | None:
    if masks is None:
        return None
    m = masks(view) if callable(masks) else masks.get((view.camera, int(view.view)))
    return None if m is None else np.asarray(m).astype(bool)


def _extract(extractor, grey: np.ndarray, mask: np.ndarray | None, margin: int = 16):
    """SIFT keypoints (N x 4, COLMAP pixels) and uint8 descriptors, inside the mask."""
    import pycolmap

    x0 = y0 = 0
    crop = grey
    if mask is not None:
        if mask.shape != grey.shape:
            raise SfmError(f"SfM: a mask of {mask.shape[1]} x {mask.shape[0]} px does not fit its "
                           f"{grey.shape[1]} x {grey.shape[0]} px image.")
        rows, cols = np.nonzero(mask.any(axis=1))[0], np.nonzero(mask.any(axis=0))[0]
        if len(rows) == 0:
            return np.zeros((0, 4), np.float32), np.zeros((0, 128), np.uint8)
        y0, x0 = max(0, rows[0] - margin), max(0, cols[0] - margin)
        y1, x1 = min(grey.shape[0], rows[-1] + 1 + margin), min(grey.shape[1], cols[-1] + 1 + margin)
        crop = np.ascontiguousarray(grey[y0:y1, x0:x1])
    kp, desc = extractor.extract(pycolmap.Bitmap.from_array(crop))
    k = pycolmap.keypoints_to_matrix(kp).astype(np.float32).reshape(-1, 4)
    d = np.asarray(desc.data, dtype=np.uint8).reshape(-1, 128)
    k[:, 0] += x0
    k[:, 1] += y0
    if mask is not None and len(k):
        u = np.clip(np.floor(k[:, 0]).astype(int), 0, mask.shape[1] - 1)
        v = np.clip(np.floor(k[:, 1]).astype(int), 0, mask.shape[0] - 1)
        keep = mask[v, u]
        k, d = k[keep], d[keep]
    return np.ascontiguousarray(k), np.ascontiguousarray(d)


# --- the run -------------------------------------------------------------------------------


def _link_images(views: Sequence[Any], root: Path) -> list[str]:
    """`<camera>/<file name>` under root (symlinks, copies where links fail): the names
    the model uses, the same as in a scan folder's images/."""
    names = []
    for v in views:
        src = Path(v.image_path)
        if not src.is_file():
            raise SfmError(f"SfM: the image of {v.camera} view {v.view} is missing ({src}).")
        name = f"{v.camera}/{src.name}"
        dst = root / name
        dst.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.symlink(src.resolve(), dst)
        except OSError:
            shutil.copyfile(src, dst)
        names.append(name)
    if len(set(names)) != len(names):
        raise SfmError("SfM: two views share one image name; views must be unique per camera.")
    return names


def _prior_intrinsics(views: Sequence[Any], names: Sequence[str], root: Path) -> dict[str, Intrinsics]:
    """The first view's intrinsics of each camera, scaled to its image if sizes differ."""
    import cv2

    out: dict[str, Intrinsics] = {}
    for v, name in zip(views, names):
        if v.camera in out:
            continue
        intr = v.model.intrinsics
        img = cv2.imread(str(root / name), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise SfmError(f"SfM could not read the image {v.image_path} (corrupt or not an image).")
        h, w = img.shape[:2]
        if (intr.width, intr.height) != (w, h):
            intr = intr.scaled(w, h)
        out[v.camera] = intr
    return out


def _pose_from_rigid(rigid) -> Pose:
    m = np.asarray(rigid.matrix(), dtype=float)
    return Pose(m[:3, :3].copy(), m[:3, 3].copy())


def _write_model(rec, model_dir: Path) -> None:
    """The model in COLMAP text format, replacing an older one only once complete."""
    tmp = model_dir.with_name(f".{model_dir.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    rec.write_text(str(tmp))
    for f in tmp.iterdir():
        with open(f, "rb") as fh:
            os.fsync(fh.fileno())
    old = model_dir.with_name(f".{model_dir.name}.old-{os.getpid()}")
    if model_dir.exists():
        os.replace(model_dir, old)
    os.replace(tmp, model_dir)
    shutil.rmtree(old, ignore_errors=True)


def _rigid(pose: Pose):
    import pycolmap

    return pycolmap.Rigid3d(np.hstack([pose.R, pose.t[:, None]]))


def _triangulation_options(max_px: float, seed: int):
    import pycolmap

    o = pycolmap.IncrementalPipelineOptions()
    o.random_seed = seed
    o.ba_refine_focal_length = o.ba_refine_extra_params = o.ba_refine_principal_point = False
    t = o.triangulation
    t.merge_max_reproj_error = t.complete_max_reproj_error = max_px
    t.create_max_angle_error = t.continue_max_angle_error = max(2.0, max_px / 4.0)
    o.mapper.filter_max_reproj_error = max_px
    return o


def _correspondences(db, rec, image_id: int, kp: dict[int, np.ndarray], pairs_of: dict[int, list[int]]):
    """2D points of one image and the 3D points they match through the other images'
    triangulated keypoints (never through the image's own observations)."""
    uv, xyz, seen = [], [], set()
    for other in pairs_of.get(image_id, []):
        if not rec.exists_image(other):
            continue
        m = db.read_two_view_geometry(image_id, other).inlier_matches
        if m is None or len(m) == 0:
            continue
        pts2d = rec.images[other].points2D
        for a, b in np.asarray(m, dtype=np.int64).reshape(-1, 2):
            if a in seen:
                continue
            p2 = pts2d[int(b)]
            if p2.has_point3D():
                seen.add(int(a))
                uv.append(kp[image_id][a])
                xyz.append(rec.points3D[p2.point3D_id].xyz)
    return np.asarray(uv, float).reshape(-1, 2), np.asarray(xyz, float).reshape(-1, 3)


def _map_from_encoder(db_path: Path, img_root: Path, views, names, ids, pairs, out_dir: Path, seed: int,
                      min_inliers: int, refine_intrinsics: bool, say, bundle_adjust: bool = True):
    """Poses from the images, started at the encoder poses: triangulate with the encoder
    poses (loose limits), then every view on its own by PnP against the points the
    *other* views triangulated, then points again and a bundle adjustment with all poses
    free. A view the encoder has wrong (a missed step, a slipped pot) is placed by its
    image; a view whose image does not fit the others stays unregistered."""
    import pycolmap

    db = pycolmap.Database.open(str(db_path))
    try:
        rec = pycolmap.Reconstruction()
        for cam in db.read_all_cameras():
            rec.add_camera_with_trivial_rig(cam)
        kp = {}
        for v, name in zip(views, names):
            iid = ids[name]
            k = np.asarray(db.read_keypoints(iid), dtype=np.float64)[:, :2].copy()
            kp[iid] = k
            im = pycolmap.Image(name=name, keypoints=k, camera_id=db.read_image(iid).camera_id, image_id=iid)
            rec.add_image_with_trivial_frame(im, _rigid(v.model.pose))
        pairs_of: dict[int, list[int]] = {}
        for i, j in pairs:
            a, b = ids[names[i]], ids[names[j]]
            pairs_of.setdefault(a, []).append(b)
            pairs_of.setdefault(b, []).append(a)
    finally:
        db.close()

    say("mapping", 0, 2)
    rec = pycolmap.triangulate_points(rec, str(db_path), str(img_root), str(out_dir / "tri0"),
                                      options=_triangulation_options(24.0, seed))
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = 8.0
    est.ransac.random_seed = seed
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.refine_focal_length = ref.refine_extra_params = False
    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_focal_length = refine_intrinsics
    ba.refine_extra_params = refine_intrinsics
    ba.print_summary = False
    ba.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    # two rounds: the second places every view again against the points of the first
    # round's adjusted poses (a view placed wrongly on weak early points gets a second try)
    for rnd in range(2):
        db = pycolmap.Database.open(str(db_path))
        try:
            poses, unplaced = {}, []
            for name in names:
                iid = ids[name]
                uv, xyz = _correspondences(db, rec, iid, kp, pairs_of)
                out = None
                if len(uv) >= min_inliers:
                    cam = rec.cameras[rec.images[iid].camera_id]
                    out = pycolmap.estimate_and_refine_absolute_pose(uv, xyz, cam, est, ref)
                if out is None or int(out["num_inliers"]) < min_inliers:
                    unplaced.append(iid)
                else:
                    poses[iid] = out["cam_from_world"]
        finally:
            db.close()
        for iid, pose in poses.items():
            if rec.images[iid].has_pose:
                rec.frames[rec.images[iid].frame_id].rig_from_world = pose
        if rnd == 1:
            for iid in unplaced:
                if rec.images[iid].has_pose:
                    rec.deregister_frame(rec.images[iid].frame_id)
        if rec.num_reg_images() < MIN_VIEWS:
            return rec
        rec = pycolmap.triangulate_points(rec, str(db_path), str(img_root), str(out_dir / f"tri{rnd + 1}"),
                                          options=_triangulation_options(8.0 if rnd == 0 else 4.0, seed))
        if bundle_adjust:
            pycolmap.bundle_adjustment(rec, ba)
        say("mapping", rnd + 1, 2)
    return rec


def run_sfm(views: Sequence[Any], work_dir: str | os.PathLike, *, masks=None, neighbours: int = 8,
            camera_model: str = "SIMPLE_RADIAL", progress: Callable[[str, int, int], None] | None = None,
            refine_intrinsics: bool = False, min_registered_fraction: float = 0.5,
            init_min_inliers: int = 100, keep_database: bool = False, seed: int = 0,
            start: str = "encoder", min_inliers: int = 30, bundle_adjust: bool = True) -> SfmResult:
    """SfM over `views` (objects with camera, view, image_path, encoder_deg, model).

    `masks`: None, a mapping {(camera, view): HxW bool array} or a callable(view) -> array
    or None; features are kept only where the mask is true (the turning plant, pot, block
    and platter). The model goes to `work_dir/sparse/` (COLMAP text); the database and
    image links live in a temporary folder under work_dir, removed unless
    `keep_database`. Raises SfmError when fewer than `min_registered_fraction` of the
    views register (or nothing does)."""
    import pycolmap

    if start not in ("encoder", "images"):
        raise ValueError(f"start: expected 'encoder' or 'images', got {start!r}")
    if camera_model not in CAMERA_MODELS:
        raise ValueError(f"camera_model: expected one of {', '.join(CAMERA_MODELS)}, got {camera_model!r}")
    views = list(views)
    if len(views) < MIN_VIEWS:
        raise SfmError(f"SfM needs at least {MIN_VIEWS} views, got {len(views)}.")
    keys = [(v.camera, int(v.view)) for v in views]
    if len(set(keys)) != len(keys):
        raise SfmError("SfM: a (camera, view) appears twice in the views.")
    say = progress or (lambda step, done, total: None)
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    tmp = work_dir / f".sfm-work-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    timings: dict[str, float] = {}
    t_start = time.perf_counter()
    try:
        pycolmap.set_random_seed(seed)
        img_root = tmp / "images"
        names = _link_images(views, img_root)
        priors = _prior_intrinsics(views, names, img_root)
        db_path = tmp / "database.db"

        # images, one camera (rig) per station camera, its intrinsics as the prior
        pycolmap.Database.open(str(db_path)).close()
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = camera_model
        pycolmap.import_images(str(db_path), str(img_root), pycolmap.CameraMode.PER_FOLDER, names, reader)
        db = pycolmap.Database.open(str(db_path))
        try:
            ids = {im.name: im.image_id for im in db.read_all_images()}
            cam_of_name = {im.name: im.camera_id for im in db.read_all_images()}
            for v, name in zip(views, names):
                cam = db.read_camera(cam_of_name[name])
                cam.params = colmap_params(priors[v.camera], camera_model)
                cam.has_prior_focal_length = True
                db.update_camera(cam)

            t0 = time.perf_counter()
            opts = pycolmap.FeatureExtractionOptions()
            opts.num_threads = 1
            extractor = pycolmap.FeatureExtractor.create(opts, pycolmap.Device.cpu)
            counts = []
            for i, (v, name) in enumerate(zip(views, names)):
                k, d = _extract(extractor, _read_grey(img_root / name), _mask_for(masks, v))
                db.write_keypoints(ids[name], k)
                db.write_descriptors(ids[name], pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, d))
                counts.append(len(k))
                say("features", i + 1, len(views))
            timings["features"] = time.perf_counter() - t0
        finally:
            db.close()
        featureless = [k for k, c in zip(keys, counts) if c < 8]
        if len(featureless) == len(views):
            raise SfmError(f"SfM found no features in any of the {len(views)} views "
                           "(blank or black images, or empty masks?).")

        t0 = time.perf_counter()
        pairs = ring_pairs(views, neighbours)
        pairs_file = tmp / "pairs.txt"
        pairs_file.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in pairs))
        matching = pycolmap.FeatureMatchingOptions()
        pairing = pycolmap.ImportedPairingOptions()
        pairing.match_list_path = str(pairs_file)
        say("matching", 0, len(pairs))
        pycolmap.match_image_pairs(str(db_path), matching, pairing, device=pycolmap.Device.cpu)
        say("matching", len(pairs), len(pairs))
        timings["matching"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        if start == "encoder":
            rec = _map_from_encoder(db_path, img_root, views, names, ids, pairs, tmp, seed, min_inliers,
                                    refine_intrinsics, say, bundle_adjust)
            recs = {0: rec} if rec.num_reg_images() > 0 else {}
        else:
            recs = _map_incremental(db_path, img_root, tmp, views, camera_model, refine_intrinsics,
                                    init_min_inliers, seed, say)
        timings["mapping"] = time.perf_counter() - t0
        if not recs:
            raise SfmError(f"SfM found no solution for the {len(views)} views: too few matches between "
                           "neighbouring views (too little texture, blank images or wrong masks?).")
        rec = max(recs.values(), key=lambda r: r.num_reg_images())
        cameras: dict[ViewKey, CameraModel | None] = {k: None for k in keys}
        intrinsics: dict[str, Intrinsics] = {}
        view_of = dict(zip(names, views))
        for image_id in rec.reg_image_ids():
            im = rec.images[image_id]
            v = view_of[im.name]
            c = rec.cameras[im.camera_id]
            intr = intrinsics_from_colmap(c.model_name, c.width, c.height, c.params)
            intrinsics[v.camera] = intr
            cameras[(v.camera, int(v.view))] = CameraModel(intr, _pose_from_rigid(im.cam_from_world()))
        registered = sum(1 for c in cameras.values() if c is not None)
        need = max(MIN_VIEWS, math.ceil(min_registered_fraction * len(views)))
        if registered < need:
            raise SfmError(f"SfM registered only {registered} of {len(views)} views (needs {need}): the "
                           "poses cannot be trusted (too little texture, or the plant moved?).")
        model_dir = work_dir / "sparse"
        _write_model(rec, model_dir)
        pts = rec.points3D
        xyz = np.array([p.xyz for p in pts.values()], float).reshape(-1, 3)
        rgb = np.array([p.color for p in pts.values()], np.uint8).reshape(-1, 3)
        err = np.array([p.error for p in pts.values()], float)
        warnings = []
        if len(recs) > 1:
            warnings.append(f"SfM split the views into {len(recs)} models; the largest "
                            f"({registered} views) is used.")
        missing = [k for k, c in cameras.items() if c is None]
        if missing:
            warnings.append(f"SfM left {len(missing)} of {len(views)} views unregistered: "
                            + ", ".join(f"{c} {v}" for c, v in sorted(missing)[:10])
                            + (" ..." if len(missing) > 10 else ""))
        if keep_database:
            os.replace(db_path, work_dir / "database.db")
        timings["total"] = time.perf_counter() - t_start
        return SfmResult(cameras, intrinsics, xyz, rgb, err, float(rec.compute_mean_reprojection_error()),
                         model_dir, timings, len(pairs), float(np.mean(counts)), len(recs), camera_model, warnings)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _map_incremental(db_path: Path, img_root: Path, tmp: Path, views, camera_model: str, refine_intrinsics: bool,
                     init_min_inliers: int, seed: int, say) -> dict:
    """COLMAP's incremental mapping from the images alone (no pose used). On the demo rig
    (25 mm lens, 1 m from a small plant: nearly affine views) it fragments and flips
    depth; kept for rigs with wider views."""
    import pycolmap

    mopts = pycolmap.IncrementalPipelineOptions()
    mopts.random_seed = seed
    # intrinsics held at the views' (calibrated or nominal) values unless asked: with a
    # long lens far from a small plant the focal length is nearly unobservable, and
    # refining it from the first few views sent it to half its value (and k1 past -1)
    free = refine_intrinsics and camera_model not in ("SIMPLE_PINHOLE", "PINHOLE")
    mopts.ba_refine_focal_length = refine_intrinsics
    mopts.ba_refine_extra_params = free
    mopts.ba_refine_principal_point = False
    mopts.mapper.abs_pose_refine_focal_length = refine_intrinsics
    mopts.mapper.abs_pose_refine_extra_params = free
    mopts.mapper.init_min_num_inliers = int(init_min_inliers)
    mopts.min_model_size = min(10, max(MIN_VIEWS, len(views) // 4))
    done = [0]

    def _next_image() -> None:
        done[0] += 1
        say("mapping", done[0], len(views))

    recs = pycolmap.incremental_mapping(str(db_path), str(img_root), str(tmp / "mapper"), mopts,
                                        next_image_callback=_next_image)
    return recs


# --- frames: from the SfM frame to the station's ----------------------------------------------


@dataclass
class Similarity:
    """X_to = scale * R @ X_from + t."""

    scale: float
    R: np.ndarray
    t: np.ndarray

    def apply(self, points: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(points, float) @ self.R.T + self.t

    def apply_camera(self, cam: CameraModel) -> CameraModel:
        """The same camera with its pose in the target frame (centre moved and scaled)."""
        R = cam.pose.R @ self.R.T
        centre = self.apply(cam.pose.center[None])[0]
        return CameraModel(cam.intrinsics, Pose(R, -R @ centre))

    def to_dict(self) -> dict:
        return {"scale": float(self.scale), "R": self.R.tolist(), "t": self.t.tolist()}


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> Similarity:
    """Least-squares similarity dst ~ s R src + t (Umeyama 1991)."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    if len(src) < 3:
        raise ValueError(f"a similarity needs at least 3 point pairs, got {len(src)}")
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0
    R = U @ D @ Vt
    var = (a * a).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var) if with_scale and var > 0 else 1.0
    return Similarity(s, R, md - s * R @ ms)


def _rotation_to_y(n: np.ndarray) -> np.ndarray:
    """A rotation taking unit vector n to +y (the smallest one)."""
    n = n / np.linalg.norm(n)
    y = np.array([0.0, 1.0, 0.0])
    v = np.cross(n, y)
    c = float(n @ y)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx * (1.0 / (1.0 + c))


@dataclass
class RingFit:
    """One camera's orbit in the SfM frame: plane normal, circle centre and radius."""

    camera: str
    views: int
    normal: np.ndarray
    centre: np.ndarray
    radius: float
    plane_rms_rel: float  # RMS distance from the plane / radius
    circle_rms_rel: float  # RMS radial residual / radius

    def to_dict(self) -> dict:
        return {"views": self.views, "normal": self.normal.tolist(), "centre": self.centre.tolist(),
                "radius": self.radius, "plane_rms_rel": self.plane_rms_rel,
                "circle_rms_rel": self.circle_rms_rel}


def fit_ring(camera: str, centres: np.ndarray) -> RingFit:
    """Plane then circle (algebraic, in the plane) through one camera's centres."""
    c = np.asarray(centres, float)
    m = c.mean(0)
    _, _, Vt = np.linalg.svd(c - m)
    n = Vt[2]
    e1, e2 = Vt[0], Vt[1]
    uv = np.stack([(c - m) @ e1, (c - m) @ e2], 1)
    A = np.column_stack([2 * uv, np.ones(len(uv))])
    sol, *_ = np.linalg.lstsq(A, (uv ** 2).sum(1), rcond=None)
    cu, cv = sol[:2]
    r = float(np.sqrt(max(sol[2] + cu * cu + cv * cv, 0.0)))
    centre = m + cu * e1 + cv * e2
    rad = np.linalg.norm(uv - [cu, cv], axis=1)
    plane = (c - m) @ n
    r_safe = r if r > 0 else 1.0
    return RingFit(camera, len(c), n, centre, r, float(np.sqrt(np.mean(plane ** 2)) / r_safe),
                   float(np.sqrt(np.mean((rad - r) ** 2)) / r_safe))


@dataclass
class StationFrame:
    """Ways from the SfM frame to the station's (mm, y up the table axis, origin on it).

    `axis`: the table axis from the rings of camera centres (y along it, turned about it
    so that the cameras' azimuths match the encoder poses'); its scale and height come
    from the encoder poses' camera circles, so they are only as good as those poses
    (`scale_source`): metric for a calibrated turntable, approximate for nominal poses,
    where the calibration block must set the scale. `encoder`: the similarity that best
    maps SfM camera centres onto the encoder poses' centres (all 7 degrees of freedom;
    with calibrated poses it is metric and a cross-check of `axis`)."""

    axis: Similarity
    rings: dict[str, RingFit]
    axis_tilt_between_rings_deg: float
    axis_vs_encoder_deg: float | None  # angle between the SfM axis and the encoder frame's y
    encoder: Similarity | None
    encoder_rms_mm: float | None
    scale_source: str  # "calibrated" | "nominal"
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"axis": self.axis.to_dict(), "rings": {k: v.to_dict() for k, v in self.rings.items()},
                "axis_tilt_between_rings_deg": self.axis_tilt_between_rings_deg,
                "axis_vs_encoder_deg": self.axis_vs_encoder_deg,
                "encoder": self.encoder.to_dict() if self.encoder is not None else None,
                "encoder_rms_mm": self.encoder_rms_mm, "scale_source": self.scale_source,
                "warnings": list(self.warnings)}


def _registered(result: SfmResult, views: Sequence[Any]) -> list[tuple[Any, CameraModel]]:
    out = []
    for v in views:
        cam = result.cameras.get((v.camera, int(v.view)))
        if cam is not None:
            out.append((v, cam))
    return out


def _scale_source(views: Iterable[Any]) -> str:
    return "calibrated" if all(getattr(v, "source", "nominal") == "calibrated" for v in views) else "nominal"


def to_station_frame(result: SfmResult, views: Sequence[Any]) -> StationFrame:
    """Fit the table axis from each camera's ring of SfM centres and express the SfM frame
    in the station's; also the similarity onto the encoder poses' centres."""
    reg = _registered(result, views)
    by_cam: dict[str, list[tuple[Any, CameraModel]]] = {}
    for v, cam in reg:
        by_cam.setdefault(v.camera, []).append((v, cam))
    rings: dict[str, RingFit] = {}
    for name, items in sorted(by_cam.items()):
        if len(items) >= 5:
            rings[name] = fit_ring(name, np.array([c.pose.center for _, c in items]))
    if not rings:
        raise SfmError("SfM: no camera has 5 registered views, so the turntable axis cannot be fitted.")
    warnings: list[str] = []

    # axis direction: plane normals (signs agreed), weighted by views; sign from the sense of
    # rotation (the encoder angle turns the plant by +angle about +y, so in the plant's frame
    # the cameras go round by -angle)
    ref = max(rings.values(), key=lambda r: r.views).normal
    n = sum(r.views * (r.normal if r.normal @ ref >= 0 else -r.normal) for r in rings.values())
    n = n / np.linalg.norm(n)
    turn = 0.0
    for name, items in by_cam.items():
        if name not in rings:
            continue
        o = rings[name].centre
        order = sorted(items, key=lambda it: it[0].encoder_deg)
        for (va, ca), (vb, cb) in zip(order, order[1:]):
            d = vb.encoder_deg - va.encoder_deg
            turn += np.sign(d) * float(np.cross(ca.pose.center - o, cb.pose.center - o) @ n)
    if turn > 0:
        n = -n
    tilts = [math.degrees(math.acos(min(1.0, abs(float(r.normal @ n))))) for r in rings.values()]
    tilt = float(max(tilts)) if len(rings) > 1 else 0.0
    if tilt > 2.0:
        warnings.append(f"the cameras' rings disagree on the table axis by {tilt:.1f} deg")
    # image up (-y of each camera) should point up the axis on an upright rig
    up = np.mean([float(-c.pose.R[1] @ n) for _, c in reg])
    if up < 0:
        warnings.append("the cameras look upside down relative to the table's turning sense "
                        "(turntable direction or encoder sign reversed?)")

    Ry = _rotation_to_y(n)
    # axis point: least squares over the ring centres, each projected onto the plane _|_ n
    o = np.mean([r.centre - (r.centre @ n) * n for r in rings.values()], axis=0)

    # encoder poses: their circle radius and height give scale and the height of the origin;
    # their azimuths the turn about the axis
    enc = np.array([v.model.pose.center for v, _ in reg])
    sfm = np.array([c.pose.center for _, c in reg])
    local = (sfm - o) @ Ry.T  # axis frame, SfM units, y along the axis
    r_sfm = np.hypot(local[:, 0], local[:, 2])
    r_enc = np.hypot(enc[:, 0], enc[:, 2])
    s = float(np.median(r_enc) / np.median(r_sfm)) if np.median(r_sfm) > 0 else 1.0
    dpsi = np.arctan2(enc[:, 0], enc[:, 2]) - np.arctan2(local[:, 0], local[:, 2])
    alpha = float(np.arctan2(np.sin(dpsi).mean(), np.cos(dpsi).mean()))
    from station.camera_model import rotation_y

    Rz = rotation_y(math.degrees(alpha))
    R = Rz @ Ry
    height = float(np.median(enc[:, 1] - s * local[:, 1]))
    axis = Similarity(s, R, np.array([0.0, height, 0.0]) - s * R @ o)

    encoder_sim, rms, axis_vs = None, None, None
    if len(reg) >= 3:
        encoder_sim = _robust_similarity(sfm, enc)
        res = np.linalg.norm(encoder_sim.apply(sfm) - enc, axis=1)
        rms = float(np.sqrt(np.mean(res ** 2)))
        y_enc = encoder_sim.R @ (n)  # the SfM axis, as the encoder similarity maps it
        axis_vs = math.degrees(math.acos(min(1.0, float(y_enc @ [0.0, 1.0, 0.0]))))
    return StationFrame(axis, rings, tilt, axis_vs, encoder_sim, rms, _scale_source(v for v, _ in reg), warnings)


def _robust_similarity(src: np.ndarray, dst: np.ndarray, rounds: int = 4) -> Similarity:
    """Umeyama, refitted on the pairs within 3 x the median residual (so that a few
    wrong encoder poses, the ones to flag, do not pull the fit)."""
    keep = np.ones(len(src), bool)
    sim = umeyama(src, dst)
    for _ in range(rounds):
        res = np.linalg.norm(sim.apply(src) - dst, axis=1)
        thr = max(3.0 * float(np.median(res[keep])), 1e-9)
        new = res <= thr
        if new.sum() < 3 or np.array_equal(new, keep):
            break
        keep = new
        sim = umeyama(src[keep], dst[keep])
    return sim


# --- the encoder check ------------------------------------------------------------------------


@dataclass
class EncoderCheck:
    """Per view, how far the SfM pose (mapped onto the encoder poses by one similarity)
    is from the encoder pose, after removing one constant rotation per camera (reported
    in `camera_offset_deg`); views over either limit are flagged."""

    rotation_deg: dict[ViewKey, float]
    centre_mm: dict[ViewKey, float]
    flagged: list[ViewKey]
    unregistered: list[ViewKey]
    similarity: Similarity
    max_rotation_deg: float
    max_centre_mm: float
    source: str  # the encoder poses': "calibrated" | "nominal"
    camera_offset_deg: dict[str, float] = field(default_factory=dict)  # per camera, removed

    def to_dict(self) -> dict:
        return {"camera_offset_deg": dict(self.camera_offset_deg), "flagged": [list(k) for k in self.flagged], "unregistered": [list(k) for k in self.unregistered],
                "rotation_deg_median": float(np.median(list(self.rotation_deg.values()))),
                "rotation_deg_max": float(max(self.rotation_deg.values())),
                "centre_mm_median": float(np.median(list(self.centre_mm.values()))),
                "centre_mm_max": float(max(self.centre_mm.values())),
                "max_rotation_deg": self.max_rotation_deg, "max_centre_mm": self.max_centre_mm,
                "scale": self.similarity.scale, "source": self.source,
                "per_view": {f"{c}/{v}": [self.rotation_deg[(c, v)], self.centre_mm[(c, v)]]
                             for c, v in sorted(self.rotation_deg)}}


def compare_with_encoder(result: SfmResult, views: Sequence[Any], *, max_rotation_deg: float = 2.0,
                         max_centre_mm: float = 25.0) -> EncoderCheck:
    """Disagreement of every registered view's SfM pose with its encoder pose.

    One similarity (fitted robustly on the camera centres) maps SfM onto the encoder
    frame; per view the rotation between the two camera orientations (deg) and the
    distance between the centres (mm). A missed 5 deg step at 1 m moves a centre by about
    87 mm and turns the view by 5 deg; a calibrated rig agrees to a fraction of that."""
    reg = _registered(result, views)
    if len(reg) < 3:
        raise SfmError(f"SfM registered {len(reg)} views: too few to compare with the encoder poses.")
    sfm = np.array([c.pose.center for _, c in reg])
    enc = np.array([v.model.pose.center for v, _ in reg])
    sim = _robust_similarity(sfm, enc)
    mapped = {(v.camera, int(v.view)): sim.apply_camera(cam) for v, cam in reg}
    # one constant rotation per camera (its mount, or SfM's tilt-versus-height ambiguity
    # for a small plant far away) is not a per-view fault: it is removed and reported
    offsets: dict[str, np.ndarray] = {}
    for name in sorted({v.camera for v, _ in reg}):
        rs = [mapped[(v.camera, int(v.view))].pose.R @ v.model.pose.R.T for v, _ in reg if v.camera == name]
        offsets[name] = _rotation_median(rs)
    rot, cen, flagged = {}, {}, []
    for v, cam in reg:
        key = (v.camera, int(v.view))
        m = mapped[key]
        dR = offsets[v.camera].T @ m.pose.R @ v.model.pose.R.T
        rot[key] = _angle_deg(dR)
        cen[key] = float(np.linalg.norm(m.pose.center - v.model.pose.center))
        if rot[key] > max_rotation_deg or cen[key] > max_centre_mm:
            flagged.append(key)
    unreg = sorted((v.camera, int(v.view)) for v in views if result.cameras.get((v.camera, int(v.view))) is None)
    return EncoderCheck(rot, cen, sorted(flagged), unreg, sim, max_rotation_deg, max_centre_mm,
                        _scale_source(v for v, _ in reg), {k: _angle_deg(q) for k, q in offsets.items()})


def _angle_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def _rotation_median(rs: Sequence[np.ndarray], rounds: int = 3) -> np.ndarray:
    """A robust mean rotation: the chordal mean, refitted on the rotations nearest it."""
    rs = list(rs)
    keep = rs
    for _ in range(rounds):
        U, _, Vt = np.linalg.svd(sum(keep))
        q = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
        d = np.array([_angle_deg(q.T @ r) for r in rs])
        keep = [r for r, e in zip(rs, d) if e <= max(2.0 * float(np.median(d)), 1e-6)] or rs
    return q
