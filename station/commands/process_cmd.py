"""`station process DIR [--from STAGE]`: (re)run the processing stages on one scan folder."""

from __future__ import annotations

import sys
from pathlib import Path


def register(sub) -> None:
    from station.stages import STAGES

    p = sub.add_parser("process", help="run the processing stages on a scan folder (in this process)")
    p.add_argument("scan", type=Path, metavar="DIR", help="a scan folder (scans/<date>_<plant>_<n>)")
    p.add_argument("--from", dest="from_stage", choices=list(STAGES), metavar="STAGE",
                   help=f"start at this stage (stages: {', '.join(STAGES)})")
    p.add_argument("--only", action="append", choices=list(STAGES), metavar="STAGE",
                   help="run just this stage (repeatable)")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from station.scan.folder import ScanFolder, ScanFolderError
    from station.stages import STAGES, StageFailed, run_stage, stage_order

    try:
        folder = ScanFolder.open(args.scan)
    except ScanFolderError as e:
        print(f"process: {e}", file=sys.stderr)
        return 2
    names = stage_order(args.only)
    if args.from_stage:
        if args.from_stage not in names:
            print(f"process: --from {args.from_stage} is not among {names}", file=sys.stderr)
            return 2
        names = names[names.index(args.from_stage):]
    for name in names:
        try:
            rec = run_stage(folder, STAGES[name])
        except StageFailed as e:
            print(f"{name:>14}: FAILED: {e}  (see {folder.path / 'stages' / (name + '.json')})",
                  file=sys.stderr)
            return 1
        counts = ", ".join(f"{k} {v}" for k, v in rec.get("counts", {}).items())
        print(f"{name:>14}: ok in {rec['wall_s']:.2f} s  {counts}")
        for m in rec.get("messages", []):
            print(f"{'':>16}{m}")
    return 0
