"""Organ-segmentation training data: the station's real reconstruction of simulated scans,
labelled from the simulator's true surfaces (docs/segmentation-data.md).

Why this way and not clean surface samples: the network must learn what the worker's
reconstruction actually produces (its density, noise, holes, carved-away needles, the
stem merging with the pot, the colours), so each seedling is scanned by the simulated
station exactly as `station bench process` scans (its `make_scan`), reconstructed by the
worker's `reconstruction` stage, and every cloud point takes the label of the nearest
labelled true triangle (exact point-to-triangle distance, `station.reconstruct.truth`),
recording that distance as `dist_mm`.

The folder is written so that a reader can use whatever exists at any moment: one
atomic `.npz` per seedling, then `dataset.json` updated atomically under a lock (read,
merge this seedling, write), so runs are resumable (done seedlings are skipped) and
incremental (new seed ranges add seedlings); several runs may share a folder.
"""

from __future__ import annotations

import argparse
import fcntl
import io
import json
import os
import shutil
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import yaml

from station.atomic import write_bytes_atomic, write_json_atomic

ROOT = Path(__file__).resolve().parents[1]
PROFILES = ROOT / "profiles"
SPECIES_PROFILE = {"massoniana": PROFILES / "massoniana-1y.yaml", "millet": PROFILES / "millet.yaml"}
DEFAULT_STATION = PROFILES / "station-sim.yaml"
# the station's real configuration (the one validation and test seedlings use)
STATION_SIZE, STATION_VIEWS = (1280, 916), 72
SPLITS = ("train", "val", "test")
SEED_RANGES = {"train": (1000, 1999), "val": (2000, 2099), "test": (3000, 3099)}
# ground_truth_mesh.npz labels (firmware_sim.world.mesh) -> organ labels: 0 pot and all that
# is not plant (pot, soil, platter, calibration block), 1 stem, 2 leaf
MESH_TO_ORGAN = {0: 0, 1: 1, 2: 2, 3: 0, 4: 0, 5: 0}
CLASSES = ("pot", "stem", "leaf")
SCAN_ATTEMPTS = 3
# the simulated turntable answers from a thread of the scanning process: on a loaded
# machine its replies take longer than a real controller's, so the scans' station file
# allows more time (the images do not change)
LOADED_MACHINE_TURNTABLE = {"timeout_s": 2.0, "retries": 5}
# a seedling with one of these statuses is made (skipped by later runs); "error" is retried
DONE = ("ok", "qc_failed", "recon_failed")
FORMAT = 1


class TrainingDataError(ValueError):
    """Bad input for the generator: the message names the file, field or argument."""


@dataclass(frozen=True)
class ScanConfig:
    width: int
    height: int
    views: int
    settle: str  # "profile" (the species profile's settle, adaptive) or "fixed" (no settle frames)

    @property
    def key(self) -> str:
        return f"{self.width}x{self.height}_v{self.views}_{self.settle}"

    @property
    def is_station(self) -> bool:
        return (self.width, self.height) == STATION_SIZE and self.views == STATION_VIEWS \
            and self.settle == "profile"


# ---------------------------------------------------------------------------------------
# label transfer


def load_truth_pot_frame(scan: Path, transform: np.ndarray):
    """The scan's true surfaces with organ labels, carried into the reconstruction's pot
    frame by the reconstruction's own transform (pot = T @ plant frame at encoder 0), so
    that `dist_mm` measures the surface error and not the alignment's. Returns (TruthMesh,
    frame offset: max |T v - (v - rim_y)| over the vertices, how far the estimated frame is
    from the true one)."""
    from station.reconstruct.align import apply_transform
    from station.reconstruct.truth import TruthError, TruthMesh, load_truth_mesh

    mesh_file, gt_file = scan / "ground_truth_mesh.npz", scan / "ground_truth.json"
    for f in (mesh_file, gt_file):
        if not f.is_file():
            raise TrainingDataError(f"{f}: missing: not a simulated scan with ground truth "
                                    f"(training data needs the simulator's true surfaces)")
    try:
        rim_y = float(json.loads(gt_file.read_text())["rim_y_mm"])
    except (ValueError, KeyError, TypeError) as e:
        raise TrainingDataError(f"{gt_file}: rim_y_mm: unreadable ({e})") from None
    try:
        truth = load_truth_mesh(mesh_file, MESH_TO_ORGAN)
    except TruthError as e:
        raise TrainingDataError(str(e)) from None
    V = truth.vertices
    Vp = apply_transform(np.asarray(transform, np.float64), V)
    offset = float(np.max(np.linalg.norm(Vp - (V - np.array([0.0, rim_y, 0.0])), axis=1)))
    return TruthMesh(Vp, truth.triangles, truth.labels), offset


def transfer_labels(points: np.ndarray, mesh) -> tuple[np.ndarray, np.ndarray]:
    """(label uint8, dist_mm float32) per point: the nearest labelled true triangle's label
    and the exact distance to it."""
    if len(points) == 0:
        return np.zeros(0, np.uint8), np.zeros(0, np.float32)
    d, lab = mesh.distances(np.asarray(points, np.float64))
    return lab.astype(np.uint8), d.astype(np.float32)


def read_cloud(path: Path) -> dict[str, np.ndarray]:
    """xyz float32, rgb uint8, normals float32 and hidden_stem uint8 (the reconstruction's
    bark flags, 0 where the cloud has none) of a station cloud PLY (stages/cloud.ply)."""
    from station.cloud_io import read_ply

    if not path.is_file():
        raise TrainingDataError(f"{path}: missing (the reconstruction wrote no cloud)")
    try:
        v = read_ply(path)
    except ValueError as e:
        raise TrainingDataError(str(e)) from None
    n = len(v["x"])

    def stack(names, dtype):
        return (np.stack([v[k] for k in names], axis=1).astype(dtype) if set(names) <= v.keys()
                else np.zeros((n, len(names)), dtype))

    return {"xyz": stack(("x", "y", "z"), np.float32), "rgb": stack(("red", "green", "blue"), np.uint8),
            "normals": stack(("nx", "ny", "nz"), np.float32),
            "hidden_stem": np.asarray(v["hidden_stem"], np.uint8) if "hidden_stem" in v else np.zeros(n, np.uint8)}


def stem_length_mm(mesh) -> float:
    """The true stem's vertical extent (mm): the denominator of points per mm of stem."""
    tri = mesh.triangles[mesh.labels == 1]
    if len(tri) == 0:
        return 0.0
    y = mesh.vertices[tri.ravel(), 1]
    return float(y.max() - y.min())


def label_scan(scan: Path) -> dict:
    """Arrays and statistics of a reconstructed scan (stages/cloud.ply + reconstruction.json)."""
    rec_file = scan / "stages" / "reconstruction.json"
    try:
        rec = json.loads(rec_file.read_text())
    except FileNotFoundError:
        raise TrainingDataError(f"{rec_file}: missing (the reconstruction stage did not run)") from None
    except ValueError as e:
        raise TrainingDataError(f"{rec_file}: not JSON ({e})") from None
    if "transform" not in rec:
        raise TrainingDataError(f"{rec_file}: transform: missing (the reconstruction stopped before the "
                                f"pot frame: {rec.get('error', 'no reason given')})")
    mesh, offset = load_truth_pot_frame(scan, np.asarray(rec["transform"], np.float64))
    cloud = read_cloud(scan / "stages" / "cloud.ply")
    xyz = cloud["xyz"]
    t0 = time.perf_counter()
    label, dist = transfer_labels(xyz, mesh)
    counts = {c: int((label == i).sum()) for i, c in enumerate(CLASSES)}
    stem_len = stem_length_mm(mesh)
    stats = {"points": int(len(xyz)), "label_counts": counts,
             "label_fractions": {c: (n / len(xyz) if len(xyz) else None) for c, n in counts.items()},
             "mean_dist_mm": float(dist.mean()) if len(dist) else None,
             "mean_dist_mm_per_class": {c: (float(dist[label == i].mean()) if counts[c] else None)
                                        for i, c in enumerate(CLASSES)},
             "p95_dist_mm": float(np.percentile(dist, 95)) if len(dist) else None,
             "stem_points_per_mm": counts["stem"] / stem_len if stem_len > 0 else None,
             "true_stem_length_mm": stem_len, "frame_offset_mm": offset,
             "hidden_stem_points": int(np.count_nonzero(cloud["hidden_stem"])),
             "transfer_s": round(time.perf_counter() - t0, 3)}
    qc = rec.get("qc", {})
    acc = rec.get("accuracy") or {}
    recon = {"status": rec.get("status"), "qc_passed": bool(qc.get("passed", False)),
             "qc_reasons": list(qc.get("reasons", [])), "wall_s": rec.get("wall_s"),
             "points_raw": (rec.get("points") or {}).get("raw"),
             "accuracy": {k: acc.get(k) for k in ("mean_dist_mm", "stem_mean_dist_mm", "stem_completeness_1mm",
                                                   "height_rel_err", "scale_rel_err") if k in acc}}
    return {"arrays": {**cloud, "label": label, "dist_mm": dist},
            "stats": stats, "reconstruction": recon}


def npz_bytes(arrays: dict, meta: dict) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays, meta=np.array(json.dumps(meta, sort_keys=True)))
    return buf.getvalue()


# ---------------------------------------------------------------------------------------
# the folder


def cloud_path(data: Path, split: str, species: str, seed: int, rejected: bool = False) -> Path:
    return data / ("rejected" if rejected else "clouds") / split / f"{species}_{seed}.npz"


def entry_key(split: str, species: str, seed: int) -> str:
    return f"{split}/{species}_{seed}"


def _empty_dataset() -> dict:
    return {"format": FORMAT,
            "generator": {"module": "firmware_sim.training_data", "labels": dict(enumerate(CLASSES)),
                          "mesh_to_label": {str(k): v for k, v in MESH_TO_ORGAN.items()},
                          "label_transfer": "nearest labelled true triangle (exact point-to-triangle "
                                            "distance, open3d RaycastingScene), truth carried into the pot "
                                            "frame by the reconstruction's transform",
                          "frame": "pot frame of the reconstruction (stages/cloud.ply): rim centre at the "
                                   "origin, stem along +y, mm",
                          "doc": "docs/segmentation-data.md"},
            "seedlings": {}}


def read_dataset(data: Path) -> dict:
    f = data / "dataset.json"
    if not f.is_file():
        return _empty_dataset()
    try:
        doc = json.loads(f.read_text())
    except ValueError as e:
        raise TrainingDataError(f"{f}: not JSON ({e})") from None
    if doc.get("format") != FORMAT or not isinstance(doc.get("seedlings"), dict):
        raise TrainingDataError(f"{f}: format: expected {FORMAT} with a 'seedlings' object, got "
                                f"{doc.get('format')!r}")
    return doc


@contextmanager
def _locked(data: Path):
    data.mkdir(parents=True, exist_ok=True)
    with open(data / ".dataset.lock", "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def record_entry(data: Path, key: str, entry: dict) -> None:
    """Merge one seedling into dataset.json (read, merge, atomic write, under the lock)."""
    with _locked(data):
        doc = read_dataset(data)
        doc["seedlings"][key] = entry
        doc["seedlings"] = dict(sorted(doc["seedlings"].items()))
        doc["updated_at"] = time.time()
        write_json_atomic(data / "dataset.json", doc)


def admit_block_only(data: Path) -> list[str]:
    """Apply `block_check_only` to seedlings recorded as qc_failed before the rule existed:
    their clouds move from rejected/ to clouds/ and their status becomes ok (qc_passed stays
    false). Returns the keys admitted."""
    admitted = []
    with _locked(data):
        doc = read_dataset(data)
        for key, e in doc["seedlings"].items():
            reasons = (e.get("reconstruction") or {}).get("qc_reasons") or []
            if e.get("status") != "qc_failed" or not e.get("file") or not block_check_only(reasons):
                continue
            src = data / e["file"]
            dst = cloud_path(data, e["split"], e["species"], e["seed"])
            if not src.is_file():
                continue
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.replace(src, dst)
            e.update(status="ok", qc_passed=False, file=str(dst.relative_to(data)))
            admitted.append(key)
        if admitted:
            doc["updated_at"] = time.time()
            write_json_atomic(data / "dataset.json", doc)
    return admitted


def is_done(doc: dict, data: Path, split: str, species: str, seed: int) -> bool:
    e = doc["seedlings"].get(entry_key(split, species, seed))
    if not e or e.get("status") not in DONE:
        return False
    return e.get("file") is None or (data / e["file"]).is_file()


def code_version(root: Path = ROOT) -> dict:
    """The git commit that makes a seedling (and whether the code differed from it)."""
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=20).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--", "station", "firmware_sim",
                                "profiles"], capture_output=True, text=True, timeout=20).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit or None, "dirty": bool(dirty) if commit else None}


# ---------------------------------------------------------------------------------------
# one seedling


@dataclass(frozen=True)
class Job:
    data: str
    split: str
    species: str
    seed: int
    config: ScanConfig
    calibration: str  # a data dir whose calibration/ every scan copies
    station: str
    keep_scans: bool
    code: dict
    profile: str  # the species profile file
    redo: bool = False


def _profile_for(job: Job, work: Path) -> Path:
    """The species profile for this configuration: `views` views spread over the full turn
    (the profile's step is for its own view count), and for `settle: fixed` a fixed settle
    delay (the simulated clock makes the wait free, and no settle frames are rendered)."""
    doc = yaml.safe_load(Path(job.profile).read_text())
    prof = doc["profile"]
    prof["scan"]["views"] = job.config.views
    prof["scan"]["step_deg"] = 360.0 / job.config.views
    if job.config.settle == "fixed":
        prof["settle"]["mode"] = "fixed"
    if job.config.width < STATION_SIZE[0]:
        # the quality check's block tolerance (2 % at 1280 px, ~1 pixel of the 60 mm block)
        # scaled to the coarser pixels, as a station with such cameras would set it
        qc = prof.setdefault("reconstruct", {}).setdefault("qc", {})
        qc.setdefault("block_tolerance_rel", round(0.02 * STATION_SIZE[0] / job.config.width, 4))
    out = work / f"profile-{job.species}-{job.config.key}.yaml"
    out.write_text(yaml.safe_dump(doc, sort_keys=False))
    return out


def make_seedling(job: Job) -> dict:
    """Scan, reconstruct and label one seedling; writes its .npz and returns its entry."""
    from firmware_sim.world.population import draw_spec
    from firmware_sim.world.spec import save_spec
    from station.bench.process import complete_scan, make_scan
    from station.scan.folder import ScanFolder
    from station.stages import StageFailed, run_stages

    data = Path(job.data)
    cfg = job.config
    work = data / "scratch" / "scans" / f"{job.split}_{job.species}_{job.seed}_{cfg.key}"
    key = f"{cfg.width}x{cfg.height}"
    data_dir = work / key / f"seed{job.seed}_v{cfg.views}"
    if complete_scan(data_dir) is None and work.exists():
        shutil.rmtree(work)  # an interrupted scan: start it again from nothing
    work.mkdir(parents=True, exist_ok=True)
    spec_file = work / "seedling.yaml"
    save_spec(spec_file, draw_spec(job.seed, job.species))
    args = argparse.Namespace(seed=job.seed, views=cfg.views, station=Path(job.station),
                              profile=_profile_for(job, work), scan_args=["--seedling", spec_file])
    entry = {"species": job.species, "seed": job.seed, "split": job.split, "config": asdict(cfg) | {"cameras": 2,
             "key": cfg.key, "station_config": cfg.is_station}, "code": job.code, "created_at": time.time()}
    t0, c0 = time.perf_counter(), _children_cpu_s()
    for attempt in range(1, SCAN_ATTEMPTS + 1):
        try:
            with _output_to(work / "scan.log"):  # the simulator's chatter stays out of the generator's log
                scan, _ = make_scan(work, (cfg.width, cfg.height), args, calibration_from=Path(job.calibration))
            break
        except RuntimeError:  # the simulated station faulted (e.g. its turntable thread starved)
            if attempt == SCAN_ATTEMPTS:
                raise
            shutil.rmtree(work / key, ignore_errors=True)
            time.sleep(10.0 * attempt)  # a moment for the machine's load to pass
    entry["scan_attempts"] = attempt
    entry["scan_s"] = round(time.perf_counter() - t0, 2)
    entry["scan_cpu_s"] = round(_children_cpu_s() - c0, 2)  # the scanning subprocess: load-independent cost
    stages = scan / "stages"
    if stages.is_dir():
        shutil.rmtree(stages)
    t0 = time.perf_counter()
    failed = None
    try:
        run_stages(ScanFolder.open(scan), only=["reconstruction"])
    except StageFailed as e:
        failed = str(e)
    entry["reconstruction_s"] = round(time.perf_counter() - t0, 2)
    rec = _read_json(scan / "stages" / "reconstruction.json")
    if failed is not None and "transform" not in rec:  # no cloud in the pot frame: nothing to label
        entry.update(status="recon_failed", reason=failed, points=0, file=None,
                     reconstruction={"status": rec.get("status"), "stages_s": rec.get("stages_s"),
                                     "points_raw": (rec.get("points") or {}).get("raw")})
        if not job.keep_scans:
            shutil.rmtree(work, ignore_errors=True)
        return entry
    entry["reconstruction_cpu_s"] = rec.get("cpu_s")
    write_labelled(data, scan, entry, failed)
    if not job.keep_scans:
        shutil.rmtree(work, ignore_errors=True)
    return entry


def write_labelled(data: Path, scan: Path, entry: dict, failed: str | None = None) -> dict:
    """Label a reconstructed scan (label_scan) and write its .npz under clouds/ (usable)
    or rejected/ (failed the quality check on more than the block); completes and returns
    `entry` (species, seed, split, config, code already in it). `failed`: the stage's
    failure, if it failed after writing its cloud."""
    got = label_scan(scan)
    passed = failed is None and got["reconstruction"]["qc_passed"]
    usable = passed or block_check_only(got["reconstruction"]["qc_reasons"])
    entry.update(status="ok" if usable else "qc_failed", reason=failed, points=got["stats"]["points"],
                 **{k: v for k, v in got["stats"].items() if k != "points"}, reconstruction=got["reconstruction"])
    entry["qc_passed"] = passed
    out = cloud_path(data, entry["split"], entry["species"], entry["seed"], rejected=not usable)
    entry["file"] = str(out.relative_to(data))
    meta = {k: entry[k] for k in ("species", "seed", "split", "config", "code", "status", "reason", "qc_passed",
                                  "imported_from") if k in entry}
    meta["frame"] = "pot frame (stages/cloud.ply): rim centre at origin, +y up, mm"
    write_bytes_atomic(out, npz_bytes(got["arrays"], meta))
    # a seedling made again (--redo) may change verdict: its earlier file under the other
    # folder is stale, and training with --include-rejected would read it twice
    stale = cloud_path(data, entry["split"], entry["species"], entry["seed"], rejected=usable)
    stale.unlink(missing_ok=True)
    return entry


def check_disjoint(doc: dict, data: Path, split: str, species: str, seed: int, where: str = "") -> None:
    """A seedling made in another split may not join this one (training, validation and
    test seedlings stay apart)."""
    for other in SPLITS:
        e = doc["seedlings"].get(entry_key(other, species, seed))
        if other != split and e and e.get("status") in DONE:
            raise TrainingDataError(f"{data / 'dataset.json'}: {species} seed {seed} is already in split "
                                    f"{other!r}: splits must be disjoint{where}")


def _children_cpu_s() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def block_check_only(reasons) -> bool:
    """The quality check failed on the calibration block alone: the block's measured size
    (a scale check, ~1-2 pixels of a 60 mm box at 640 px) says nothing about how the plant
    and pot were reconstructed, so such a cloud is still a training cloud (flagged)."""
    return bool(reasons) and all("calibration block" in r for r in reasons)


@contextmanager
def _output_to(path: Path):
    """File descriptors 1 and 2 (this process's and its children's) into `path` meanwhile."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for f in (fd, *saved):
            os.close(f)


def _read_json(path: Path) -> dict:
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise TrainingDataError(f"{path}: missing (the reconstruction stage did not run)") from None
    except ValueError as e:
        raise TrainingDataError(f"{path}: not JSON ({e})") from None
    return doc if isinstance(doc, dict) else {}


def _run_job(job: Job) -> tuple[Job, dict]:
    claim = Path(job.data) / "scratch" / "claims" / f"{job.split}_{job.species}_{job.seed}.lock"
    claim.parent.mkdir(parents=True, exist_ok=True)
    with open(claim, "a") as fh:
        try:  # another run making the same seedling into this folder: leave it to that one
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return job, {"status": "busy"}
        try:
            if is_done(read_dataset(Path(job.data)), Path(job.data), job.split, job.species, job.seed) \
                    and not job.redo:
                return job, {"status": "busy"}  # made by another run meanwhile
            return job, _run_job_unlocked(job)
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _run_job_unlocked(job: Job) -> dict:
    try:
        return make_seedling(job)
    except Exception as e:  # recorded (status error) and retried by the next run
        return {"species": job.species, "seed": job.seed, "split": job.split, "status": "error",
                "reason": f"{type(e).__name__}: {e}", "config": asdict(job.config), "code": job.code,
                "created_at": time.time()}


# ---------------------------------------------------------------------------------------
# the run


def parse_seeds(text: str) -> list[int]:
    """'1000-1039' or '1000,1005,2000-2001'."""
    out: list[int] = []
    for part in str(text).split(","):
        part = part.strip()
        try:
            if "-" in part:
                a, b = (int(x) for x in part.split("-", 1))
                if b < a:
                    raise ValueError
                out.extend(range(a, b + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise TrainingDataError(f"--seeds: {part!r} is not a seed or a range A-B (A <= B)") from None
    if any(s < 0 for s in out):
        raise TrainingDataError("--seeds: seeds are non-negative")
    return list(dict.fromkeys(out))


def parse_species(text: str) -> list[str]:
    out = [s.strip() for s in str(text).split(",") if s.strip()]
    bad = [s for s in out if s not in SPECIES_PROFILE]
    if not out or bad:
        raise TrainingDataError(f"--species: {', '.join(bad) or 'none given'}: expected a comma-separated "
                                f"list of {', '.join(SPECIES_PROFILE)}")
    return out


def ensure_calibration(cal_dir: Path, station_file: Path, show=print) -> None:
    """The simulated technician's calibration of the station at its real size, made once
    into `cal_dir` and copied into every scan (re-binned sensors scale the intrinsics)."""
    from station.commands.sim_calibration import calibrate_sim_station, needs_calibration
    from station.config import load_station

    st = load_station(station_file)
    if not needs_calibration(cal_dir, st):
        return
    show(f"train data: calibrating the simulated station into {cal_dir} (once; a few minutes)")
    calibrate_sim_station(st, cal_dir, show=lambda m: show(f"  {m}"))


def patient_station_file(base: Path, out: Path) -> Path:
    """`base` with the turntable link's timeouts of LOADED_MACHINE_TURNTABLE."""
    doc = yaml.safe_load(base.read_text())
    doc["station"]["turntable"].update(LOADED_MACHINE_TURNTABLE)
    text = yaml.safe_dump(doc, sort_keys=False)
    if not out.is_file() or out.read_text() != text:
        write_bytes_atomic(out, text.encode())
    return out


def _bar(done: int, total: int, t0: float, width: int = 24) -> str:
    n = int(width * done / max(total, 1))
    el = time.perf_counter() - t0
    eta = el / done * (total - done) if done else float("nan")
    return f"[{'#' * n}{'.' * (width - n)}] {done}/{total} {el / 60:5.1f} min, ETA {eta / 60:5.1f} min"


def generate(data: Path, split: str, species: list[str], seeds: list[int], config: ScanConfig, *,
             jobs: int = 1, keep_scans: bool = False, redo: bool = False, calibration: Path | None = None,
             station_file: Path = DEFAULT_STATION, profiles: dict | None = None, any_config: bool = False,
             stream=sys.stderr) -> dict:
    """Make every (species, seed) not yet in the folder; returns counts by status.
    `profiles` overrides a species' profile file (tests: cheaper reconstruction settings)."""
    if split not in SPLITS:
        raise TrainingDataError(f"--split: {split!r}: expected one of {', '.join(SPLITS)}")
    if split in ("val", "test") and not config.is_station and not any_config:
        raise TrainingDataError(f"--split {split}: validation and test seedlings use the station's real "
                                f"configuration ({STATION_SIZE[0]}x{STATION_SIZE[1]}, {STATION_VIEWS} views, "
                                f"profile settle), got {config.key} (--any-config to make them anyway)")
    data = Path(data)
    for key in admit_block_only(data) if (data / "dataset.json").is_file() else []:
        print(f"train data: {key}: failed the quality check on the calibration block alone: now a training "
              f"cloud", file=stream)
    doc = read_dataset(data)
    for sp in species:
        for s in seeds:
            check_disjoint(doc, data, split, sp, s)
    lo, hi = SEED_RANGES[split]
    outside = [s for s in seeds if not lo <= s <= hi]
    if outside:
        print(f"train data: note: seeds {outside[:5]}{'...' if len(outside) > 5 else ''} are outside the "
              f"{split} range {lo}-{hi} of the seed allocation", file=stream)
    todo = [(sp, s) for s in seeds for sp in species
            if redo or not is_done(doc, data, split, sp, s)]
    summary = {"skipped": len(seeds) * len(species) - len(todo), "ok": 0, "qc_failed": 0, "recon_failed": 0,
               "error": 0}
    if not todo:
        print(f"train data: {split}: all {summary['skipped']} seedling(s) already made in {data}", file=stream)
        return summary
    cal = Path(calibration) if calibration else data / "scratch" / "calibration"
    station_file = patient_station_file(Path(station_file), data / "scratch" / "station-base.yaml")
    ensure_calibration(cal, station_file, show=lambda m: print(m, file=stream, flush=True))
    code = code_version()
    profiles = {**SPECIES_PROFILE, **(profiles or {})}
    batch = [Job(str(data), split, sp, s, config, str(cal), str(station_file), keep_scans, code, str(profiles[sp]),
                 redo) for sp, s in todo]
    print(f"train data: {split}: {len(todo)} seedling(s) to make at {config.key} "
          f"({summary['skipped']} already made), {jobs} job(s), code {code.get('commit')}", file=stream, flush=True)
    t0 = time.perf_counter()
    done = 0

    def finished(job: Job, entry: dict) -> None:
        nonlocal done
        done += 1
        if entry["status"] == "busy":
            summary["skipped"] += 1
            print(f"{_bar(done, len(batch), t0)}  {job.split}/{job.species}_{job.seed}: made by another run",
                  file=stream, flush=True)
            return
        record_entry(data, entry_key(job.split, job.species, job.seed), entry)
        summary[entry["status"]] += 1
        st = entry["status"]
        what = ""
        if st not in ("error", "recon_failed"):
            fr = entry["label_fractions"]
            what = (f"{entry['points']} points, stem {fr['stem']:.3f} leaf {fr['leaf']:.3f}, dist "
                    f"{entry['mean_dist_mm']:.2f} mm, scan {entry['scan_s']:.0f} s + recon "
                    f"{entry['reconstruction_s']:.0f} s")
        if entry.get("reason"):
            what += f" ({entry['reason'][:200]})"
        print(f"{_bar(done, len(batch), t0)}  {job.split}/{job.species}_{job.seed} {job.config.key}: {st} {what}",
              file=stream, flush=True)

    stop = _StopRequest(data)
    with stop:
        if jobs <= 1:
            for job in batch:
                if stop():
                    break
                finished(*_run_job(job))
        else:
            import multiprocessing as mp

            with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as pool:
                futs = [pool.submit(_run_job, j) for j in batch]
                for fut in as_completed(futs):
                    if stop():
                        for f in futs:
                            f.cancel()
                    if not fut.cancelled():
                        finished(*fut.result())
    if stop():
        summary["stopped"] = True
        print(f"train data: stopped on request after {done} seedling(s); the folder is consistent, run again "
              f"to continue", file=stream, flush=True)
    return summary


def find_scans(roots: list[Path]) -> list[Path]:
    """Reconstructed simulated scan folders at or under `roots` (a folder with
    ground_truth.json and stages/reconstruction.json), sorted."""
    found = set()
    for root in map(Path, roots):
        if not root.is_dir():
            raise TrainingDataError(f"--from-scans: {root}: no such folder")
        for gt in [root / "ground_truth.json", *root.rglob("ground_truth.json")]:
            if gt.is_file() and (gt.parent / "stages" / "reconstruction.json").is_file():
                found.add(gt.parent.resolve())
    return sorted(found)


def _scan_config(scan: Path) -> dict:
    """The configuration a scan was made at (an entry's `config`), from its scan.json and
    its manifest's first image."""
    try:
        doc = json.loads((scan / "scan.json").read_text())
        with open(scan / "manifest.jsonl") as f:
            first = json.loads(f.readline())
        cfg = ScanConfig(int(first["width"]), int(first["height"]), int(doc["views"]),
                         "fixed" if first.get("settle_mode") == "fixed" else "profile")
        cameras = len(doc.get("cameras", []))
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise TrainingDataError(f"{scan}: scan.json views / manifest.jsonl width, height: unreadable ({e})") from None
    return asdict(cfg) | {"cameras": cameras, "key": cfg.key, "station_config": cfg.is_station}


def import_scans(data: Path, split: str, roots: list[Path], *, redo: bool = False, stream=sys.stderr) -> dict:
    """Label simulated scans that were already scanned and reconstructed elsewhere (for
    example `station bench traits`' kept scans) into `split`, exactly as `generate` labels
    its own: the seedling's species and seed come from its ground_truth.json, the
    configuration from the scan. Splits stay disjoint; done seedlings are skipped."""
    if split not in SPLITS:
        raise TrainingDataError(f"--split: {split!r}: expected one of {', '.join(SPLITS)}")
    data = Path(data)
    scans = find_scans(roots)
    if not scans:
        raise TrainingDataError(f"--from-scans: no reconstructed simulated scan (ground_truth.json and "
                                f"stages/reconstruction.json) under {', '.join(map(str, roots))}")
    summary = {"skipped": 0, "ok": 0, "qc_failed": 0, "recon_failed": 0, "error": 0}
    code = code_version()
    lo, hi = SEED_RANGES[split]
    t0 = time.perf_counter()
    for i, scan in enumerate(scans, 1):
        gt_file = scan / "ground_truth.json"
        try:
            gt = json.loads(gt_file.read_text())
            species, seed = str(gt["species"]), int(gt["seed"])
        except (ValueError, KeyError, TypeError) as e:
            raise TrainingDataError(f"{gt_file}: species / seed: unreadable ({e})") from None
        key = entry_key(split, species, seed)
        if not lo <= seed <= hi:
            print(f"train data: note: {species} seed {seed} is outside the {split} range {lo}-{hi} of the seed "
                  f"allocation", file=stream)
        doc = read_dataset(data)
        check_disjoint(doc, data, split, species, seed, f" ({scan})")
        if not redo and is_done(doc, data, split, species, seed):
            summary["skipped"] += 1
            continue
        entry = write_labelled(data, scan, {"species": species, "seed": seed, "split": split, "code": code,
                                            "created_at": time.time(), "imported_from": str(scan),
                                            "config": _scan_config(scan)})
        record_entry(data, key, entry)
        summary[entry["status"]] += 1
        print(f"{_bar(i, len(scans), t0)}  {key} {entry['config']['key']}: {entry['status']} {entry['points']} points, "
              f"{entry['hidden_stem_points']} bark-flagged, dist {entry['mean_dist_mm']:.2f} mm  ({scan})",
              file=stream, flush=True)
    return summary


class _StopRequest:
    """SIGTERM, or a file DATA/STOP, stops the run between seedlings (the one being made is
    finished and recorded first), so that stopping never leaves half a seedling."""

    def __init__(self, data: Path) -> None:
        self.file, self.flag, self.old = data / "STOP", False, None

    def __enter__(self):
        import signal

        def on_term(signum, frame):
            self.flag = True

        try:
            self.old = signal.signal(signal.SIGTERM, on_term)
        except ValueError:  # not the main thread
            self.old = None
        return self

    def __exit__(self, *exc):
        import signal

        if self.old is not None:
            signal.signal(signal.SIGTERM, self.old)

    def __call__(self) -> bool:
        return self.flag or self.file.exists()


def config_from_args(size: str | None, views: int | None, settle: str | None) -> ScanConfig:
    if size:
        try:
            w, h = (int(v) for v in size.lower().split("x"))
        except ValueError:
            raise TrainingDataError(f"--size: {size!r} is not WxH (e.g. 1280x916)") from None
        if w < 64 or h < 64:
            raise TrainingDataError(f"--size: {size!r} is too small (at least 64 x 64)")
    else:
        w, h = STATION_SIZE
    v = STATION_VIEWS if views is None else int(views)
    if v < 3:
        raise TrainingDataError(f"--views: {v}: at least 3")
    return ScanConfig(w, h, v, settle or "profile")
