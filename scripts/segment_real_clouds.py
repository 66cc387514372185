"""Segment the real clouds of ../shared/data/real/ with the shipped models; pictures for the docs.

    PYTHONPATH=. python scripts/segment_real_clouds.py [--real ../shared/data/real] [--out docs/images]

These clouds carry no organ labels: the pictures show whether the split is plausible, no
accuracy is claimed. Each cloud is turned into the station's aligned frame (y up) from
its own up axis, in mm (docs/segmentation.md, "Real clouds").
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from station.atomic import write_bytes_atomic
from station.cloud_io import read_ply
from station.reconstruct.render_png import render_view
from station.segment import CLASS_COLOURS, CLASS_NAMES, segment_cloud

# (name, file under the real-data folder, units_mm, up axis of the file)
CLOUDS = (
    ("tomato_03-10", "ipb-4dreg-tomato-maize/data/tomato/03-10.ply", 1.0, "z"),
    ("tomato_03-05", "ipb-4dreg-tomato-maize/data/tomato/03-05.xyz", 1.0, "z"),
    ("maize_03-13", "ipb-4dreg-tomato-maize/data/maize/03-13.ply", 1.0, "z"),
    ("arabidopsis", "romi-arabi-2018/arabi_normals.ply", 1000.0, "z"),  # metres
)


def load(path: Path) -> np.ndarray:
    if path.suffix == ".xyz":
        return np.loadtxt(path, usecols=(0, 1, 2))
    v = read_ply(path)
    return np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64)


def to_aligned(P: np.ndarray, up: str) -> np.ndarray:
    """z-up (x, y, z) -> the station's y-up (x, z, -y), right-handed."""
    return P if up == "y" else np.stack([P[:, 0], P[:, 2], -P[:, 1]], axis=1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--real", type=Path, default=Path("../shared/data/real"))
    ap.add_argument("--out", type=Path, default=Path("docs/images"))
    ap.add_argument("--models", default="station,pointnet2")
    args = ap.parse_args()
    import cv2

    summary = {}
    for name, rel, units, up in CLOUDS:
        P = to_aligned(load(args.real / rel), up)
        row = []
        for model in args.models.split(","):
            r = segment_cloud(P, None, model=model, units_mm=units)
            summary[f"{name}:{model}"] = {"points": len(P), **{n: round(r.info["counts"][n] / len(P), 3)
                                                               for n in CLASS_NAMES},
                                          "seconds": r.info["time_s"]["total"]}
            print(name, model, summary[f"{name}:{model}"], flush=True)
            col = CLASS_COLOURS[r.labels]
            row.append(np.concatenate([render_view(P, col, "front", 360), render_view(P, col, "side", 360)], 1))
        img = np.concatenate(row, 0)
        ok, buf = cv2.imencode(".png", img[:, :, ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
        write_bytes_atomic(args.out / f"segment_real_{name}.png", buf.tobytes())
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
