"""`station bench segment`: both shipped models on the held-out test seedlings.

Why: the issue's figures (OA, per-class IoU, mIoU) must come from a benchmark on
reconstructed clouds the models never saw (the data folder's test split, seeds
3000-3099), through the same onnxruntime inference the worker runs, next to the seed's
reported figures; plus the inference seconds per seedling.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from station.bench.report import emit

SEED_FIGURES = {"station": {"oa": 0.9430, "miou": 0.7872}, "pointnet2": {"oa": 0.8915, "miou": 0.6361}}
MODELS = ("station", "pointnet2")


def register(sub) -> None:
    p = sub.add_parser("segment", help="segmentation models on the held-out test seedlings: OA, IoU, mIoU, time")
    p.add_argument("--data", type=Path, required=True, help="data folder with clouds/test/*.npz (docs/segmentation.md)")
    p.add_argument("--split", default="test", help="split to measure (default test)")
    p.add_argument("--models", default=",".join(MODELS), help="models, comma-separated (default station,pointnet2)")
    p.add_argument("--limit", type=int, default=None, help="only the first N seedlings")
    p.add_argument("--json", metavar="PATH", help="also write the figures as JSON here")
    p.set_defaults(func=_run)


def _confusion(pred, truth) -> np.ndarray:
    return np.bincount(truth.astype(np.int64) * 3 + pred.astype(np.int64), minlength=9).reshape(3, 3)


def figures_of(cm: np.ndarray) -> dict:
    from station.segment import CLASS_NAMES

    tp = np.diag(cm).astype(float)
    union = cm.sum(0) + cm.sum(1) - tp
    iou = np.where(union > 0, tp / np.maximum(union, 1), 1.0)
    return {"oa": round(float(tp.sum() / max(cm.sum(), 1)), 4), "miou": round(float(iou.mean()), 4),
            "iou": {n: round(float(v), 4) for n, v in zip(CLASS_NAMES, iou)}}


def bench(data: Path, models=MODELS, split: str = "test", limit: int | None = None) -> dict:
    from station.segment import load_model, segment_cloud

    files = sorted((Path(data) / "clouds" / split).glob("*.npz"))[:limit]
    if not files:
        raise FileNotFoundError(f"{Path(data) / 'clouds' / split}: no *.npz seedling clouds")
    clouds = []
    for f in files:
        with np.load(f, allow_pickle=False) as z:
            clouds.append((f.stem, z["xyz"], z["rgb"], z["label"]))
    out = {"models": {}, "test_seedlings": len(clouds), "split": split, "data": str(data),
           "points_per_seedling": round(float(np.mean([len(c[1]) for c in clouds])), 1), "seed_paper": SEED_FIGURES}
    species = sorted({name.rpartition("_")[0] for name, *_ in clouds})
    for model in models:
        _, meta = load_model(model)
        cm = np.zeros((3, 3), np.int64)
        per_species = {s: np.zeros((3, 3), np.int64) for s in species}
        times = []
        for name, xyz, rgb, lab in clouds:
            t0 = time.perf_counter()
            res = segment_cloud(xyz, rgb, model=model)
            times.append(time.perf_counter() - t0)
            c = _confusion(res.labels, lab)
            cm += c
            per_species[name.rpartition("_")[0]] += c
        out["models"][model] = {**figures_of(cm), "infer_s_per_seedling": round(float(np.mean(times)), 3),
                                "version": meta.get("version"), "points_per_pass": meta["net"]["n_points"],
                                "per_species": {s: figures_of(m) for s, m in per_species.items()},
                                "confusion": cm.tolist()}
    return out


def _run(args) -> int:
    figs = bench(args.data, [m.strip() for m in args.models.split(",") if m.strip()], args.split, args.limit)
    emit(f"station bench segment: {figs['test_seedlings']} {args.split} seedlings", figs, args.json)
    return 0
