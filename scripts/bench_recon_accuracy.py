"""Reconstruction accuracy per simulated seedling: the issue-8 figures, one row a seed.

Why: the accuracy targets are claimed on seedlings nothing was tuned on (seeds 900-949),
so the table must come from one repeatable command, not from hand-run experiments. Each
scan is made by `station bench process`'s own maker (the simulated station, calibrated
once by the simulated technician, 72 views x 2 cameras at the station's size) and kept
under `--work`: a rerun reuses every complete scan, so the command is resumable. Then the
worker's reconstruction stage runs on it (`--scan-only` skips this) and the figures of
`stages/reconstruction.json`'s `accuracy` are tabulated.

    PYTHONPATH=. python scripts/bench_recon_accuracy.py --seeds 900-904 --work DIR [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import types
from pathlib import Path

from station.config import DEFAULT_PROFILE, DEFAULT_STATION

COLUMNS = (("mean_dist_mm", "mean mm", 1.0), ("stem_mean_dist_mm", "stem mean mm", 1.0),
           ("stem_completeness_1mm", "stem <=1mm %", 100.0), ("stem_width_rel_err", "width %", 100.0),
           ("height_rel_err", "height %", 100.0), ("scale_rel_err", "scale %", 100.0))


def parse_seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        try:
            out += list(range(int(a), int(b) + 1)) if b else [int(a)]
        except ValueError:
            raise SystemExit(f"--seeds: {part!r} is not N or N-M") from None
    return out


def scan_seed(work: Path, seed: int, size, views: int, station: Path, profile: Path,
              calibration_from: Path | None) -> tuple[Path, float | None]:
    from station.bench.process import make_scan

    args = types.SimpleNamespace(seed=seed, views=views, station=station, profile=profile)
    return make_scan(work, size, args, calibration_from)


def reconstruct_scan(scan: Path) -> dict:
    """The worker's reconstruction stage on `scan`, in this process; its record."""
    from station.scan.folder import ScanFolder
    from station.stages import StageFailed, run_stages

    t0 = time.perf_counter()
    status = "ok"
    try:
        run_stages(ScanFolder.open(scan), only=["reconstruction"])
    except StageFailed as e:
        status = f"failed: {e}"
    rec = json.loads((scan / "stages" / "reconstruction.json").read_text())
    return {"status": status, "wall_s": time.perf_counter() - t0, "record": rec}


def row(seed: int, rec: dict) -> dict:
    acc = rec.get("accuracy") or {}
    r = {"seed": seed, "points": (rec.get("points") or {}).get("clean"),
         "hidden_stem": (rec.get("points") or {}).get("hidden_stem"),
         "stem_below_rim": (rec.get("points") or {}).get("stem_below_rim"),
         "qc_passed": (rec.get("qc") or {}).get("passed")}
    for key, _, _ in COLUMNS:
        r[key] = acc.get(key)
    return r


def format_rows(rows: list[dict]) -> str:
    head = ["seed"] + [c[1] for c in COLUMNS] + ["qc"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [str(r["seed"])]
        for key, _, f in COLUMNS:
            v = r.get(key)
            if v is None:
                cells.append("-")
            elif key == "stem_completeness_1mm":
                cells.append(f"{v * f:.1f}")
            else:
                cells.append(f"{v * f:.2f}" if f == 1.0 else f"{v * f:+.2f}")
        cells.append({True: "passed", False: "failed"}.get(r.get("qc_passed"), "-"))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", required=True, help="seeds, e.g. 900-904 or 100,102")
    ap.add_argument("--work", type=Path, required=True, help="where the scans are kept and reused")
    ap.add_argument("--size", default="1280x916", help="camera resolution WxH (default the station's 1280x916)")
    ap.add_argument("--views", type=int, default=72)
    ap.add_argument("--station", type=Path, default=DEFAULT_STATION)
    ap.add_argument("--profile", type=Path, default=DEFAULT_PROFILE)
    ap.add_argument("--scan-only", action="store_true", help="make (or find) the scans, do not reconstruct")
    ap.add_argument("--reuse", action="store_true",
                    help="tabulate a scan's existing stages/reconstruction.json instead of reconstructing again")
    ap.add_argument("--json", type=Path, help="also write the rows as JSON here")
    a = ap.parse_args(argv)
    from station.atomic import write_json_atomic
    from station.bench.process import parse_sizes

    size = parse_sizes(a.size)[0]
    rows, calib = [], None
    for seed in parse_seeds(a.seeds):
        scan, made_s = scan_seed(a.work, seed, size, a.views, a.station, a.profile, calib)
        calib = calib or scan.parent.parent  # one station, calibrated once: later seeds copy it
        print(f"seed {seed}: scan {scan}" + (f" made in {made_s:.0f} s" if made_s else " (kept)"), flush=True)
        if a.scan_only:
            continue
        rec_path = scan / "stages" / "reconstruction.json"
        if a.reuse and rec_path.is_file():
            rec = json.loads(rec_path.read_text())
        else:
            out = reconstruct_scan(scan)
            rec = out["record"]
            print(f"seed {seed}: reconstruction {out['status']} in {out['wall_s']:.0f} s", flush=True)
        rows.append(row(seed, rec))
        print(format_rows(rows[-1:]), flush=True)
    if rows:
        print(format_rows(rows))
        if a.json:
            write_json_atomic(a.json, {"size": a.size, "views": a.views, "cameras": 2,
                                       "profile": a.profile.name, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
