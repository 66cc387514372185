"""Where a model's stem errors are, and how trustworthy the stem labels are, on one split.

    PYTHONPATH=. python scripts/segment_errors.py --data DATA [--split val] [--model station]

Why: mIoU is held down by the stem (about 1 % of a cloud). Per seedling this prints the
confusion, the stem points by region (within 5 mm of the rim / pot-soil junction, the
bare stem below the crown, inside the crown: above the lowest 2 % of the leaf points),
the errors in each region, and the labels' distance to the true surface they came
from (`dist_mm`, docs/segmentation-data.md): a stem label far from the true stem is a
reconstruction artefact that took the stem's label because the stem was the nearest
true surface. Use it on val; the test split is for `station bench segment` only.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from station.segment import segment_cloud


def regions(y: np.ndarray, crown_y: float) -> dict[str, np.ndarray]:
    return {"junction (<5 mm)": y < 5.0, "bare stem": (y >= 5.0) & (y < crown_y), "in crown": y >= max(crown_y, 5.0)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--model", default="station")
    a = ap.parse_args(argv)
    total = np.zeros((3, 3), np.int64)
    for f in sorted((a.data / "clouds" / a.split).glob("*.npz")):
        with np.load(f, allow_pickle=False) as z:
            xyz, rgb, lab, dist = z["xyz"], z["rgb"], z["label"], z["dist_mm"]
        pred = segment_cloud(xyz, rgb, model=a.model).labels
        cm = np.bincount(lab.astype(np.int64) * 3 + pred, minlength=9).reshape(3, 3)
        total += cm
        y = xyz[:, 1]
        crown_y = float(np.percentile(y[lab == 2], 2)) if (lab == 2).any() else np.inf
        s = lab == 1
        iou = cm[1, 1] / max(cm[1].sum() + cm[:, 1].sum() - cm[1, 1], 1)
        print(f"{f.stem}: {len(lab)} points, stem {int(s.sum())} labelled / {int((pred == 1).sum())} predicted, "
              f"stem IoU {iou:.3f}; crown from y = {crown_y:.1f} mm")
        for name, r in regions(y, crown_y).items():
            print(f"  {name:17} stem {int((s & r).sum()):4d}: missed as pot {int((s & r & (pred == 0)).sum()):4d}, "
                  f"as leaf {int((s & r & (pred == 2)).sum()):4d}; false stem from pot "
                  f"{int(((lab == 0) & r & (pred == 1)).sum()):4d}, from leaf {int(((lab == 2) & r & (pred == 1)).sum()):4d}")
        if s.any():
            print(f"  stem labels farther than 1 / 2 / 4 mm from the true stem: "
                  + " / ".join(f"{100 * np.mean(dist[s] > t):.0f} %" for t in (1, 2, 4)))
    tp = np.diag(total).astype(float)
    iou = tp / np.maximum(total.sum(0) + total.sum(1) - tp, 1)
    print(f"all: OA {tp.sum() / total.sum():.4f}, IoU pot {iou[0]:.4f} stem {iou[1]:.4f} leaf {iou[2]:.4f}, "
          f"mIoU {iou.mean():.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
