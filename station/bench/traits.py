"""`station bench traits --n 30 --seed S`: the seed's 30-seedling trait evaluation, simulated.

Why: the station is judged on how well its traits match the truth (shared/seeds/000
section 3.4-3.5: R² 0.8893 height, 0.8677 ground diameter, 0.7191 stem length, 0.8354
ratio over 30 seedlings). Seedlings are drawn from population seeds 5000 + 100 S + i
(the trait benchmark's range; species alternate unless --species names one), each is
scanned by the simulated station (both cameras, `--views` views) with the scan maker of
`station bench process` (scans are kept under --work and reused: a rerun costs only
processing, with the --profiles folder's current reconstruct and traits sections:
ScanFolder.reprofile), processed in a fresh process through the worker's stage runner, and its
stages/traits.json compared with the scan's ground_truth.json. Prints R², RMSE and mean
absolute percentage error per trait with the seed's R² beside ours, the time per stage
in total, and writes predicted-against-true scatter plots (the seed's Figs. 18-19).

`--segmentation truth` labels the reconstructed cloud from the scan's true surfaces
(ground_truth_mesh.npz, nearest triangle) instead of the model: it measures the traits
stage alone, and runs before a segmentation model exists.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

SEED_R2 = {"plant_height_mm": 0.8893, "ground_diameter_mm": 0.8677, "stem_length_mm": 0.7191,
           "stem_length_raw_mm": 0.5142, "height_diameter_ratio": 0.8354}
# predicted key -> true key in ground_truth.json
COMPARED = {"plant_height_mm": "plant_height_mm", "ground_diameter_mm": "ground_diameter_mm",
            "ground_diameter_seed_mm": "ground_diameter_mm", "stem_length_mm": "stem_length_mm",
            "stem_length_raw_mm": "stem_length_mm", "height_diameter_ratio": "height_diameter_ratio",
            "leaf_area_mm2": "leaf_area_mm2"}
SEED_BASE = 5000
STAGES = ("reconstruction", "segmentation", "traits")
# the reconstruction's accuracy figures and their targets (docs/reconstruction.md): (limit,
# compared in absolute value); completeness is a floor, the others ceilings
ACCURACY_TARGETS = {"mean_dist_mm": (1.0, False), "stem_mean_dist_mm": (0.5, False),
                    "stem_completeness_1mm": (0.90, False), "stem_width_rel_err": (0.05, True),
                    "height_rel_err": (0.02, True), "scale_rel_err": (0.005, True)}

_CHILD = r"""
import json, sys
from station.bench.traits import stage_map
from station.scan.folder import ScanFolder
from station.stages import StageFailed, run_stages
status = "ok"
try:
    run_stages(ScanFolder.open(sys.argv[1]), only=sys.argv[3].split(","), stages=stage_map(sys.argv[2]))
except StageFailed as e:
    status = f"failed: {e}"
print("BENCH-TRAITS " + json.dumps({"status": status}))
"""


def truth_segmentation_stage():
    """A `segmentation` stand-in: stages/cloud.ply labelled by its nearest true triangle."""
    from station.stages import Stage, StageFailed

    def run(ctx) -> dict:
        from station.cloud_io import write_ply
        from station.reconstruct.truth import TruthError, load_truth_mesh
        from station.traits.cloud_read import read_cloud
        from station.traits.report import label_colours

        path = ctx.folder.path
        try:
            gt = json.loads((path / "ground_truth.json").read_text())
            mesh = load_truth_mesh(path / "ground_truth_mesh.npz").shifted((0.0, -float(gt["rim_y_mm"]), 0.0))
        except (OSError, ValueError, KeyError, TruthError) as e:
            raise StageFailed(f"truth segmentation needs the simulator's truth: {e}") from None
        cloud = read_cloud(ctx.out_dir / "cloud.ply")
        d, lab = mesh.distances(cloud.points)
        lab = np.where(lab == 3, 0, lab).astype(np.uint8)  # the block is not plant
        write_ply(ctx.out_dir / "segments.ply", cloud.points, label_colours(lab), fields={"label": lab},
                  comments=["station bench traits: labels of the nearest true triangle (truth segmentation)"])
        counts = {n: int((lab == i).sum()) for i, n in enumerate(("pot", "stem", "leaf"))}
        return {"method": "truth: label of the nearest true triangle", "counts": counts,
                "mean_dist_mm": float(d.mean()), "outputs": ["segments.ply"]}

    return Stage("segmentation", run, "labels from the simulator's truth (bench stand-in)", record="segment")


def stage_map(segmentation: str) -> dict:
    from station.stages import STAGES as REGISTERED
    from station.stages import traits

    stages = dict(REGISTERED)
    if segmentation == "truth":
        stages["segmentation"] = truth_segmentation_stage()
    elif "segmentation" not in stages:
        raise SystemExit("bench traits: this install has no segmentation stage; use --segmentation truth")
    stages["traits"] = traits.STAGE
    return stages


def register(sub) -> None:
    from station.config import DEFAULT_STATION, PROFILES

    p = sub.add_parser("traits", help="traits against the truth over n simulated seedlings (the seed's 30)")
    p.add_argument("--n", type=int, default=30, help="seedlings (default 30)")
    p.add_argument("--seed", type=int, default=0, help="benchmark seed S: seedlings 5000 + 100 S + i (default 0)")
    p.add_argument("--species", choices=("both", "massoniana", "millet"), default="both",
                   help="species drawn (default both, alternating)")
    p.add_argument("--jobs", type=int, default=1, help="seedlings scanned and processed at once, each scan by its own simulated station (default 1; the scans are the same as one at a time)")
    p.add_argument("--work", type=Path, default=Path("bench-traits"),
                   help="where scans are kept and reused (default ./bench-traits)")
    p.add_argument("--views", type=int, default=72, help="views per scan (default 72)")
    p.add_argument("--size", default="1280x916", help="camera resolution WxH (default 1280x916)")
    p.add_argument("--segmentation", choices=("model", "truth"), default="model",
                   help="labels from the segmentation stage (default) or from the scan's true surfaces")
    p.add_argument("--station", type=Path, default=DEFAULT_STATION)
    p.add_argument("--profiles", type=Path, default=PROFILES, help="folder of <species> profiles")
    p.add_argument("--score-only", action="store_true",
                   help="scan and process nothing: score the kept scans as their stages/ last left them "
                        "(interim figures while a long run is under way; seedlings not yet processed are "
                        "counted as such)")
    p.add_argument("--json", metavar="PATH", help="also write the figures as JSON here")
    p.set_defaults(func=_run)


def seedlings(n: int, seed: int, species: str) -> list[tuple[str, int]]:
    if n < 1 or n > 100:
        raise ValueError(f"--n: expected 1..100, got {n}")
    if seed < 0:
        raise ValueError(f"--seed: expected >= 0, got {seed}")
    names = ("massoniana", "millet") if species == "both" else (species,)
    return [(names[i % len(names)], SEED_BASE + 100 * seed + i) for i in range(n)]


def _profile_for(profiles: Path, species: str) -> Path:
    p = profiles / ("massoniana-1y.yaml" if species == "massoniana" else f"{species}.yaml")
    if not p.is_file():
        raise ValueError(f"no profile for {species}: {p} not found")
    return p


def _stage_records(scan: Path) -> dict:
    """{stage: its record} for the stages whose record under stages/ can be read."""
    from station.stages import record_file

    out = {}
    for name in STAGES:
        try:
            out[name] = json.loads((scan / "stages" / record_file(name)).read_text())
        except (OSError, ValueError):
            continue
    return out


def _kept_outputs(scan: Path) -> dict:
    """A scan's result as its stages/ holds it (nothing is run)."""
    from station.stages import record_file

    records = _stage_records(scan)
    status = "ok"
    for name in STAGES:
        rec = records.get(name)
        if rec is None:
            status = f"not processed: no {record_file(name)}"
            break
        if rec.get("status") not in (None, "ok"):
            status = f"failed: {'; '.join((rec.get('qc') or {}).get('reasons') or [str(rec.get('error'))])}"
            break
    return _collect({"status": status}, records)


def _collect(out: dict, records: dict) -> dict:
    """Add each stage's seconds, the traits record (the traits stage's record is
    traits.json) and the reconstruction's accuracy."""
    out["stage_s"] = {n: r["wall_s"] for n, r in records.items() if isinstance(r.get("wall_s"), (int, float))}
    out["traits"] = records.get("traits")
    acc = (records.get("reconstruction") or {}).get("accuracy")
    out["accuracy"] = {k: acc.get(k) for k in ACCURACY_TARGETS} if isinstance(acc, dict) else None
    return out


def _process(scan: Path, segmentation: str, profile: Path) -> dict:
    from station.config import load_profile
    from station.scan.folder import ScanFolder
    from station.stages import record_file

    ScanFolder.open(scan).reprofile(load_profile(profile))  # a kept scan: today's processing sections
    stages = scan / "stages"
    for name in ("reconstruction", "segmentation", "traits"):  # start from nothing: older outputs go
        f = stages / record_file(name)
        if f.exists():
            f.unlink()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    r = subprocess.run([sys.executable, "-c", _CHILD, str(scan), segmentation, ",".join(STAGES)], env=env,
                       capture_output=True, text=True)
    line = next((ln for ln in r.stdout.splitlines() if ln.startswith("BENCH-TRAITS ")), None)
    if r.returncode != 0 or line is None:
        return {"status": f"crashed (exit {r.returncode}): {r.stderr.strip()[-400:]}"}
    return _collect(json.loads(line.split(" ", 1)[1]), _stage_records(scan))


def accuracy_summary(rows: list[dict]) -> dict:
    """The reconstruction's accuracy over the benchmark's seedlings (never tuned on), per
    figure: median, worst, and how many meet the reconstruction issue's target."""
    out: dict = {}
    for k, (limit, absolute) in ACCURACY_TARGETS.items():
        vals = [r["accuracy"][k] for r in rows if r.get("accuracy") and r["accuracy"].get(k) is not None]
        if not vals:
            continue
        v = np.asarray(vals, float)
        size = np.abs(v) if absolute else v
        worst = float(v[np.argmax(size)]) if k != "stem_completeness_1mm" else float(v.min())
        ok = (v >= limit) if k == "stem_completeness_1mm" else (size <= limit)
        out[k] = {"n": len(v), "median": round(float(np.median(v)), 4), "worst": round(worst, 4),
                  "target": limit, "meet": int(ok.sum())}
    return out


def scores(pred: list, true: list) -> dict:
    """R² (1 - SS_res / SS_tot, against the truth's mean), RMSE, MAPE (%) over the pairs
    measured; `not_measured` counts the plants with a truth but no prediction (a failed
    scan, a trait the report left null with its reason), which the figures leave out."""
    pairs = [(p, t) for p, t in zip(pred, true) if p is not None and t is not None and math.isfinite(p)]
    out: dict = {"n": len(pairs), "not_measured": sum(t is not None for t in true) - len(pairs)}
    if len(pairs) < 2:
        return {**out, "r2": None, "rmse": None, "mape": None}
    P, T = np.array(pairs, dtype=float).T
    ss_tot = float(((T - T.mean()) ** 2).sum())
    ss_res = float(((P - T) ** 2).sum())
    out["r2"] = round(1 - ss_res / ss_tot, 4) if ss_tot > 0 else None
    out["rmse"] = round(math.sqrt(ss_res / len(T)), 4)
    out["mape"] = round(float(np.mean(np.abs(P - T) / np.abs(T))) * 100, 3)
    return out


def scatter_png(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    keys = [k for k in COMPARED if any(r["pred"].get(k) is not None for r in rows)]
    cols = 4
    nrows = max(1, math.ceil(len(keys) / cols))
    fig = Figure(figsize=(4 * cols, 4 * nrows), dpi=90)
    for i, k in enumerate(keys):
        ax = fig.add_subplot(nrows, cols, i + 1)
        # one colour and marker per species in every panel (a panel with only millet, leaf
        # area, would otherwise draw it in the first colour, massoniana's)
        for sp, mk, col in (("massoniana", "o", "tab:blue"), ("millet", "^", "tab:orange")):
            pts = [(r["true"].get(COMPARED[k]), r["pred"].get(k)) for r in rows if r["species"] == sp]
            pts = [(t, p) for t, p in pts if t is not None and p is not None]
            if pts:
                t, p = np.array(pts).T
                ax.scatter(t, p, marker=mk, c=col, s=18, label=sp)
        vals = [v for r in rows for v in (r["true"].get(COMPARED[k]), r["pred"].get(k)) if v is not None]
        if vals:
            lo, hi = min(vals), max(vals)
            ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
        s = scores([r["pred"].get(k) for r in rows], [r["true"].get(COMPARED[k]) for r in rows])
        ax.set_title(f"{k}\nR² {s['r2']}  RMSE {s['rmse']}", fontsize=9)
        ax.set_xlabel("true")
        ax.set_ylabel("predicted")
        if i == 0:
            ax.legend(fontsize=7)
    fig.tight_layout()
    from station.atomic import write_bytes_atomic
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    write_bytes_atomic(path, buf.getvalue())


def trait_scores(rows: list[dict]) -> dict:
    """{trait: scores} over `rows` (the plants with a truth for it), the seed's R² beside."""
    traits = {}
    for k, tk in COMPARED.items():
        use = [r for r in rows if tk in r["true"] and r["true"][tk] is not None]
        if not use:
            continue
        s = scores([r["pred"][k] for r in use], [r["true"][tk] for r in use])
        if k in SEED_R2:
            s["seed_r2"] = SEED_R2[k]
        traits[k] = s
    return traits


def measure(args) -> dict:
    from station.bench.process import make_scan

    t_start = time.perf_counter()
    plants = seedlings(args.n, args.seed, args.species)
    size = tuple(int(v) for v in args.size.lower().split("x"))
    def scan_one(plant, calibration_from):
        species, seed = plant
        ns = argparse.Namespace(seed=seed, views=args.views, station=args.station,
                                profile=_profile_for(args.profiles, species))
        scan, made_s = make_scan(args.work / species, size, ns, calibration_from)
        return species, seed, scan, made_s

    # the first seedling's station is calibrated by the simulated technician; the others copy
    # that calibration and are scanned `--jobs` at a time, each by its own simulated station
    # in its own process (a scan depends on its seed only: the same scans as one at a time)
    if getattr(args, "score_only", False):  # nothing is run: what the kept scans' stages/ hold
        from station.bench.process import complete_scan

        scans, results = [], []
        for species, seed in plants:
            d = args.work / species / f"{size[0]}x{size[1]}" / f"seed{seed}_v{args.views}"
            scan = complete_scan(d) if d.is_dir() else None
            if scan is None:
                continue  # not scanned yet: left out of the figures (`seeds` lists those scored)
            scans.append((species, seed, scan, None))
            results.append(_kept_outputs(scan))
        if not scans:
            raise RuntimeError(f"bench traits --score-only: no complete scan under {args.work}")
    else:
        first = scan_one(plants[0], None)
        first_data = first[2].parent.parent
        with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
            scans = [first] + list(pool.map(lambda p: scan_one(p, first_data), plants[1:]))
        print(f"bench traits: processing {len(scans)} scans ({args.jobs} at a time)", file=sys.stderr, flush=True)
        with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
            results = list(pool.map(lambda s: _process(s[2], args.segmentation, _profile_for(args.profiles, s[0])),
                                    scans))
    rows = []
    stage_s = {n: 0.0 for n in STAGES}
    for (species, seed, scan, made_s), res in zip(scans, results):
        gt = json.loads((scan / "ground_truth.json").read_text())
        tr = res.get("traits") or {}
        for n, v in res.get("stage_s", {}).items():
            stage_s[n] += v
        rows.append({"species": species, "seed": seed, "scan": str(scan), "status": res["status"],
                     "scan_made_s": made_s,
                     "pred": {k: tr.get(k) for k in COMPARED},
                     "true": {k: gt.get(k) for k in set(COMPARED.values())},
                     "messages": tr.get("messages", []), "accuracy": res.get("accuracy")})
    traits = trait_scores(rows)
    species = sorted({r["species"] for r in rows})
    by_species = ({sp: trait_scores([r for r in rows if r["species"] == sp]) for sp in species}
                  if len(species) > 1 else {})
    score_only = bool(getattr(args, "score_only", False))
    plot = args.work / f"traits_scatter_seed{args.seed}_n{args.n}{'_interim' if score_only else ''}.png"
    scatter_png(rows, plot)
    made = [r["scan_made_s"] for r in rows if r["scan_made_s"] is not None]
    figures = {"n": len(rows), "score_only": score_only, "seed": args.seed, "seeds": [r["seed"] for r in rows],
               "species": args.species,
               "segmentation": args.segmentation, "views": args.views, "cameras": 2, "size": args.size,
               "traits": traits, "by_species": by_species,
               "reconstruction": {sp: accuracy_summary([r for r in rows if r["species"] == sp]) for sp in species},
               "refined_better_than_raw": (traits.get("stem_length_mm", {}).get("rmse") or math.inf)
               < (traits.get("stem_length_raw_mm", {}).get("rmse") or math.inf),
               "stage_s": {k: round(v, 3) for k, v in stage_s.items()},
               "scans_made": len(made), "scan_s": round(sum(made), 3),
               "failed": [f"{r['species']} {r['seed']}: {r['status']}" for r in rows if r["status"] != "ok"],
               "total_s": round(time.perf_counter() - t_start, 3), "plot": str(plot), "seedlings": rows}
    return figures


def _run(args) -> int:
    from station.bench.report import emit

    try:
        figures = measure(args)
    except (RuntimeError, ValueError) as e:
        print(e, file=sys.stderr)
        return 1
    table = {k: v for k, v in figures.items() if k != "seedlings"}
    emit(f"station bench traits (n {figures['n']}, seed {args.seed}, {args.segmentation} segmentation)",
         table, None)
    if args.json:
        from station.atomic import write_json_atomic

        write_json_atomic(args.json, figures)
        print(f"figures written to {args.json}")
    return 0
