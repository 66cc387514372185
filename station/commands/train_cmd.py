"""`station train SUB`: training commands (the organ-segmentation data and model).

A group of sub-commands, one register function each in SUBCOMMANDS; heavy modules (the
simulator for `data`, torch for `segmentation`) are imported only when a command runs,
never when the parser is built.
"""

from __future__ import annotations

from pathlib import Path

from station.commands.train_data_cmd import register_data


def _register_segmentation(tsub) -> None:
    p = tsub.add_parser("segmentation", help="train a pot / stem / leaf segmentation model and export it to ONNX")
    p.add_argument("--data", type=Path, required=True, help="training data folder (dataset.json, clouds/<split>/)")
    p.add_argument("--out", type=Path, required=True, help="folder for <model>.onnx and model_card.json / .md")
    p.add_argument("--model", choices=("station", "pointnet2"), default="station",
                   help="station: PointNet++ with the seed's weighting and dense head; pointnet2: the plain ablation")
    p.add_argument("--seed", type=int, default=0, help="seed of every random choice (default 0)")
    p.add_argument("--epochs", type=int, default=40)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--width", type=float, default=0.5, help="channel width multiplier (default 0.5)")
    p.add_argument("--points", type=int, default=2048, help="points per network pass (default 2048)")
    p.add_argument("--radii", type=_radii, default=(0.05, 0.1, 0.2, 0.4), metavar="R1,R2,R3,R4",
                   help="ball radii of the four set-abstraction levels, normalised (1 = half the cloud's "
                        "largest extent; default 0.05,0.1,0.2,0.4)")
    p.add_argument("--samples-per-cloud", type=int, default=1, help="augmented samples of each cloud per epoch")
    p.add_argument("--patience", type=int, default=10,
                   help="early stop after this many epochs without a better val mIoU")
    p.add_argument("--time-budget-min", type=float, default=None, help="stop after the epoch that passes this")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (default 1: on a busy 2-core machine a second one mostly spins)")
    p.add_argument("--limit-train", type=int, default=None, help="use only the first N train clouds")
    p.add_argument("--extra-train", action="append", default=[], metavar="DIR",
                   help="another data folder whose train clouds join the training (e.g. surface samples); "
                        "the --data train clouds are repeated to stay at least half of each epoch")
    p.add_argument("--limit-val", type=int, default=None, help="use only the first N val clouds")
    p.add_argument("--max-steps", type=int, default=None, help="stop after N optimiser steps (smoke tests)")
    p.add_argument("--include-rejected", action="store_true",
                   help="also train on DIR/rejected/train: reconstructions that failed their quality check")
    p.add_argument("--init", type=Path, default=None, metavar="PT",
                   help="start from the weights of an earlier run (its <model>.pt; same model and sizes)")
    p.add_argument("--no-full-val", action="store_true", help="skip the exported model's whole-cloud val figures")
    p.set_defaults(func=_run_segmentation)


def _radii(text: str) -> tuple[float, float, float, float]:
    import argparse

    try:
        r = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: four comma-separated numbers, e.g. 0.05,0.1,0.2,0.4") from None
    if len(r) != 4 or not all(0 <= a < b for a, b in zip((0.0,) + r[:-1], r)):
        raise argparse.ArgumentTypeError(f"{text!r}: four radii, each > 0 and larger than the one before")
    return r


def _run_segmentation(args) -> int:
    import sys

    try:
        from station.train.segmentation import TrainConfig, train
    except ImportError as e:
        print(f"station train segmentation needs the train extra (pip install -e '.[train]'): {e}", file=sys.stderr)
        return 2
    from station.train.data import DataFolderError

    cfg = TrainConfig(model=args.model, seed=args.seed, epochs=args.epochs, batch=args.batch, lr=args.lr,
                      width=args.width, n_points=args.points, radii=args.radii,
                      samples_per_cloud=args.samples_per_cloud,
                      patience=args.patience, time_budget_min=args.time_budget_min, threads=args.threads,
                      limit_train=args.limit_train, limit_val=args.limit_val, max_steps=args.max_steps,
                      full_val=not args.no_full_val, extra_train=tuple(str(d) for d in args.extra_train),
                      init=str(args.init) if args.init else None, include_rejected=args.include_rejected)
    try:
        card = train(args.data, args.out, cfg, log=lambda m: print(m, flush=True))
    except DataFolderError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    v = card["metrics"]["val_samples"]
    print(f"wrote {args.out / card['file']} ({card['bytes'] / 1e6:.2f} MB) and its model card; "
          f"best val epoch {v['epoch']}: OA {v['val_oa']}, mIoU {v['val_miou']}")
    return 0


SUBCOMMANDS = {
    "data": register_data,
    "segmentation": _register_segmentation,
}


def register(sub) -> None:
    p = sub.add_parser("train", help="training commands (the train extra: torch)")
    tsub = p.add_subparsers(dest="train_command", required=True, metavar="SUB")
    for reg in SUBCOMMANDS.values():
        reg(tsub)
