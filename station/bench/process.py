"""`station bench process`: a simulated 72-view two-camera scan processed end to end.

Why: the worker must keep up with the station. A scan is made once per resolution with
the simulated station (calibrated by the simulated technician first, as the demo is),
kept under `--work` and reused by later runs, then processed by the worker's stages in a
fresh subprocess, so that the peak memory reported is the processing's own and not the
renderer's. Figures: wall seconds and peak RSS per stage (from each stage's
`stages/<name>.json`), the total and the run's peak, and how each grows from the small
sensor to the seed's 3840 x 2748.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import yaml

from station.bench.report import emit

SIZES = ((1280, 916), (3840, 2748))

# Runs in the child: the stages on one folder, then its own figures as one JSON line.
_CHILD = r"""
import json, resource, sys, time
from station.scan.folder import ScanFolder
from station.stages import StageFailed, run_stages
t0 = time.perf_counter()
status = "ok"
try:
    run_stages(ScanFolder.open(sys.argv[1]))
except StageFailed as e:
    status = f"failed: {e}"
print("BENCH-PROCESS " + json.dumps({"total_s": time.perf_counter() - t0, "status": status,
      "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}))
"""


def register(sub) -> None:
    from station.config import DEFAULT_PROFILE, DEFAULT_STATION

    p = sub.add_parser("process", help="process a simulated 72-view two-camera scan: time per stage, memory")
    p.add_argument("--sizes", default=",".join(f"{w}x{h}" for w, h in SIZES),
                   help="camera resolutions WxH, comma-separated (default 1280x916,3840x2748)")
    p.add_argument("--views", type=int, default=72, help="views per scan (default 72)")
    p.add_argument("--seed", type=int, default=0, help="population seed of the seedling (default 0)")
    p.add_argument("--work", type=Path, default=Path("bench-process"),
                   help="where the scans are kept and reused (default ./bench-process)")
    p.add_argument("--station", type=Path, default=DEFAULT_STATION)
    p.add_argument("--profile", type=Path, default=DEFAULT_PROFILE)
    p.add_argument("--json", metavar="PATH", help="also write the figures as JSON here")
    p.set_defaults(func=_run)


def parse_sizes(text: str) -> list[tuple[int, int]]:
    out = []
    for part in text.split(","):
        try:
            w, h = (int(v) for v in part.lower().split("x"))
        except ValueError:
            raise ValueError(f"--sizes: {part!r} is not WxH (e.g. 1280x916)") from None
        if w < 64 or h < 64:
            raise ValueError(f"--sizes: {part!r} is too small (at least 64 x 64)")
        out.append((w, h))
    return out


def station_file_for(base: Path, size: tuple[int, int], out: Path) -> Path:
    """The station file with every camera at `size`: the same lens on a re-binned sensor
    (pixel pitch scaled), so the field of view and the scene stay the same."""
    doc = yaml.safe_load(base.read_text())
    for cam in doc["station"]["cameras"]:
        f = cam["width"] / size[0]
        cam["pixel_um"] = round(float(cam["pixel_um"]) * f, 6)
        sim = ((doc["station"].get("sim") or {}).get("cameras") or {}).get(cam["name"]) or {}
        if "principal_offset_px" in sim:  # the true lens's offset, in pixels of the binned sensor
            sim["principal_offset_px"] = [float(v) / f for v in sim["principal_offset_px"]]
        cam["width"], cam["height"] = size
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(yaml.safe_dump(doc, sort_keys=False))
    return out


def complete_scan(data_dir: Path) -> Path | None:
    """The first complete scan folder under data_dir/scans, or None (none made, or none finished)."""
    scans = data_dir / "scans"
    if not scans.is_dir():
        return None
    for d in sorted(scans.iterdir()):
        try:
            doc = json.loads((d / "scan.json").read_text())
        except (OSError, ValueError):
            continue
        if doc.get("status") == "complete":
            return d
    return None


def _station_cmd() -> list[str]:
    return [sys.executable, "-m", "station.cli"]


def make_scan(work: Path, size: tuple[int, int], args, calibration_from: Path | None = None
              ) -> tuple[Path, float | None]:
    """A complete simulated scan at `size` under `work` (made now, or the one kept). The
    first size's station is calibrated by the simulated technician (`--calibrate`); the
    others get a copy of that calibration (the same lens on a re-binned sensor: the scan's
    cameras scale the intrinsics to the images), so the seed's 3840 x 2748 costs no
    calibration renders at full size."""
    key = f"{size[0]}x{size[1]}"
    data_dir = work / key / f"seed{args.seed}_v{args.views}"
    found = complete_scan(data_dir)
    if found is not None:
        return found, None
    with scan_lock(data_dir) as lock:
        return _make_scan(work, key, data_dir, args, calibration_from, lock)


@contextlib.contextmanager
def scan_lock(data_dir: Path):
    """An exclusive lock on making the scan in `data_dir` (`.scan.lock`, flock), yielding
    its open file. Why: two bench runs sharing a work folder, or a new run beside the scan
    of one that was stopped (the scan is its own process and outlives it), would write the
    same station folder at once. The scan's process inherits the lock, so it is held until
    that process ends too. Raises RuntimeError naming the folder, at once."""
    data_dir.mkdir(parents=True, exist_ok=True)
    with open(data_dir / ".scan.lock", "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RuntimeError(f"bench: a scan is already being made in {data_dir} (by another bench run, or "
                               f"left running by one that was stopped); wait for it to end or stop it") from None
        yield f


def _make_scan(work: Path, key: str, data_dir: Path, args, calibration_from: Path | None, lock
               ) -> tuple[Path, float | None]:
    import shutil

    found = complete_scan(data_dir)  # another run may have finished it between the first look and the lock
    if found is not None:
        return found, None
    size = tuple(int(v) for v in key.split("x"))
    if calibration_from is not None and (calibration_from / "calibration").is_dir() \
            and not (data_dir / "calibration").exists():
        shutil.copytree(calibration_from / "calibration", data_dir / "calibration")
    st = station_file_for(args.station, size, work / key / "station.yaml")
    t0 = time.perf_counter()
    cmd = _station_cmd() + ["scan", "--sim", "--calibrate", "--station", str(st), "--profile", str(args.profile),
                            "--seed", str(args.seed), "--views", str(args.views), "--out", str(data_dir)]
    cmd += [str(a) for a in getattr(args, "scan_args", ())]  # e.g. --seedling SPEC (training data)
    print(f"bench process: scanning at {key} ({args.views} views) into {data_dir}", file=sys.stderr, flush=True)
    r = subprocess.run(cmd, pass_fds=(lock.fileno(),))
    found = complete_scan(data_dir)
    if r.returncode != 0 or found is None:
        raise RuntimeError(f"bench process: the simulated scan at {key} did not complete "
                           f"(exit {r.returncode}); see {data_dir}")
    return found, time.perf_counter() - t0


def process_scan(scan: Path) -> dict:
    """Run every stage on `scan` in a fresh process; its figures and each stage's wall time."""
    stages = scan / "stages"
    if stages.is_dir():  # start from nothing: a kept scan may hold an older run's outputs
        for f in stages.iterdir():
            if f.is_file():
                f.unlink()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    r = subprocess.run(_station_cmd()[:1] + ["-c", _CHILD, str(scan)], env=env, capture_output=True, text=True)
    line = next((ln for ln in r.stdout.splitlines() if ln.startswith("BENCH-PROCESS ")), None)
    if r.returncode != 0 or line is None:
        raise RuntimeError(f"bench process: processing {scan} crashed (exit {r.returncode}):\n{r.stderr[-2000:]}")
    fig = json.loads(line.split(" ", 1)[1])
    per_stage, stage_peak = {}, {}
    for f in sorted(stages.glob("*.json")):
        try:
            rec = json.loads(f.read_text())
        except ValueError:
            continue
        if isinstance(rec, dict) and "stage" in rec and "wall_s" in rec:
            per_stage[rec["stage"]] = rec["wall_s"]
            if rec.get("peak_rss_mb") is not None:
                stage_peak[rec["stage"]] = rec["peak_rss_mb"]
    # each stage restarts the process's high-water mark (its own peak), and Linux's ru_maxrss
    # reads that same mark: the child's figure is only its last stage's, the run's the largest
    peak = max([fig["peak_rss_mb"], *stage_peak.values()])
    return {"total_s": fig["total_s"], "stages_s": per_stage, "peak_rss_mb": peak,
            "stages_peak_rss_mb": stage_peak,
            "status": fig["status"], "scan": str(scan)}


def measure(args) -> dict:
    sizes = parse_sizes(args.sizes)
    runs, scan_s = {}, {}
    first_data = None
    for size in sizes:
        key = f"{size[0]}x{size[1]}"
        scan, made_s = make_scan(args.work, size, args, first_data)
        first_data = first_data or scan.parent.parent
        if made_s is not None:
            scan_s[key] = made_s
        print(f"bench process: processing {scan}", file=sys.stderr, flush=True)
        runs[key] = process_scan(scan)
    figures: dict = {"runs": runs, "views": args.views, "cameras": 2, "seed": args.seed}
    if scan_s:
        figures["scan_wall_s"] = scan_s
    keys = list(runs)
    if len(keys) >= 2:
        a, b = runs[keys[0]], runs[keys[-1]]
        pa = sizes[0][0] * sizes[0][1]
        pb = sizes[-1][0] * sizes[-1][1]
        figures["growth"] = {"pixels": pb / pa, "total_s": b["total_s"] / max(a["total_s"], 1e-9),
                             "peak_rss_mb": b["peak_rss_mb"] / max(a["peak_rss_mb"], 1e-9)}
    return figures


def _run(args) -> int:
    try:
        figures = measure(args)
    except (RuntimeError, ValueError) as e:
        print(e, file=sys.stderr)
        return 1
    emit(f"station bench process (simulated seed {args.seed}, {args.views} views x 2 cameras)", figures, args.json)
    return 0
