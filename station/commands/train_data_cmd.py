"""`station train data`: the organ-segmentation training clouds (docs/segmentation-data.md).

Its own module so that the `train` group (station/commands/train_cmd.py) lists it beside
the training with one line; the generator (firmware_sim.training_data) is imported only
when the command runs.
"""

from __future__ import annotations

import sys
from pathlib import Path


def register_data(tsub) -> None:
    p = tsub.add_parser("data", help="labelled training clouds: simulated scans -> the real reconstruction -> "
                                     "true labels (docs/segmentation-data.md)")
    p.add_argument("--data", type=Path, required=True, help="the training-data folder (made if missing)")
    p.add_argument("--split", required=True, choices=("train", "val", "test"))
    p.add_argument("--species", default="massoniana,millet", help="comma-separated (default massoniana,millet)")
    p.add_argument("--from-scans", type=Path, nargs="+", metavar="DIR",
                   help="instead of scanning: label the reconstructed simulated scans found under DIR (e.g. "
                        "`station bench traits`' kept scans); their species and seed come from each scan")
    p.add_argument("--seeds", help="seeds, e.g. 1000-1039 or 2000,2001 (train 1000-1999, "
                                                  "val 2000-2099, test 3000-3099)")
    p.add_argument("--size", help="camera resolution WxH (default the station's 1280x916)")
    p.add_argument("--views", type=int, help="views per scan (default 72)")
    p.add_argument("--settle", choices=("profile", "fixed"), default="profile",
                   help="profile: the species profile's (adaptive) settle; fixed: a fixed delay, no settle "
                        "frames rendered (cheaper; train only)")
    p.add_argument("--jobs", type=int, default=1, help="seedlings made in parallel (default 1)")
    p.add_argument("--keep-scans", action="store_true", help="keep each scan folder under DATA/scratch/scans")
    p.add_argument("--redo", action="store_true", help="make the seedlings again even if already made")
    p.add_argument("--any-config", action="store_true",
                   help="allow validation / test seedlings at another configuration than the station's "
                        "(recorded per seedling; e.g. a quick validation set for early stopping)")
    p.add_argument("--calibration", type=Path,
                   help="a data dir whose calibration/ every scan copies (default DATA/scratch/calibration, "
                        "made once by the simulated technician)")
    p.set_defaults(func=_data)


def _data(args) -> int:
    from firmware_sim.training_data import (TrainingDataError, config_from_args, generate, import_scans, parse_seeds,
                                            parse_species)

    if (args.seeds is None) == (args.from_scans is None):
        print("station train data: give --seeds (scan new seedlings) or --from-scans (label kept scans)",
              file=sys.stderr)
        return 2
    try:
        if args.from_scans:
            summary = import_scans(args.data, args.split, args.from_scans, redo=args.redo)
        else:
            cfg = config_from_args(args.size, args.views, args.settle)
            summary = generate(args.data, args.split, parse_species(args.species), parse_seeds(args.seeds), cfg,
                               jobs=max(1, args.jobs), keep_scans=args.keep_scans, redo=args.redo,
                               calibration=args.calibration, any_config=args.any_config)
    except TrainingDataError as e:
        print(f"station train data: {e}", file=sys.stderr)
        return 2
    print(f"train data: {args.split}: {summary['ok']} made, {summary['qc_failed']} failed the quality check "
          f"(kept under rejected/), {summary['recon_failed']} without a cloud, {summary['error']} errors, "
          f"{summary['skipped']} already made")
    return 1 if summary["error"] else 0
