"""`station process DIR [--from STAGE] [--profile FILE]`: (re)run the processing stages on one scan folder."""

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
    p.add_argument("--profile", type=Path, metavar="FILE",
                   help="process with this profile's reconstruct and traits sections from now on (the "
                        "capture sections stay as scanned; the scan's first copy is kept as "
                        "profile.scanned.yaml)")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from station.scan.folder import ScanFolder, ScanFolderError
    from station.stages import StageFailed, run_stages, stage_order

    try:
        folder = ScanFolder.open(args.scan)
    except ScanFolderError as e:
        print(f"process: {e}", file=sys.stderr)
        return 2
    if args.profile is not None:
        from station.config import load_profile

        try:
            changed = folder.reprofile(load_profile(args.profile))
        except (OSError, ValueError) as e:  # ConfigError and ScanFolderError are ValueErrors
            print(f"process: {e}", file=sys.stderr)
            return 2
        print(f"profile: {'processing with' if changed else 'already processed with'} {args.profile}'s "
              f"reconstruct and traits sections (profile.yaml; as scanned: profile.scanned.yaml)")
    if args.from_stage and args.from_stage not in stage_order(args.only):
        print(f"process: --from {args.from_stage} is not among {stage_order(args.only)}", file=sys.stderr)
        return 2
    current = [""]

    def show(name: str, rec: dict | None) -> None:
        current[0] = name
        if rec is None:
            return
        counts = ", ".join(f"{k} {v}" for k, v in rec.get("counts", {}).items())
        print(f"{name:>14}: ok in {rec['wall_s']:.2f} s  {counts}")
        for m in rec.get("messages", []):
            print(f"{'':>16}{m}")

    try:
        run_stages(folder, from_stage=args.from_stage, only=args.only, on_stage=show)
    except StageFailed as e:
        name = current[0]
        print(f"{name:>14}: FAILED: {e}  (see {folder.path / 'stages' / (name + '.json')})", file=sys.stderr)
        return 1
    return 0
