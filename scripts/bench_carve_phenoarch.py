"""Time the 1 mm carving of the real PhenoArch maize plant (13 views) and draw it.

Usage: PYTHONPATH=. python scripts/bench_carve_phenoarch.py [--voxel-mm 1] [--png PATH] [--json PATH]
Prints {"voxel_mm", "views", "voxels", "surface_voxels", "carve_s", "peak_rss_mb"}; the
issue's target is under 30 s and 2 GiB at 1 mm (OpenAlea Phenomenal: 5 min 38 s, 6.9 GiB).
The loader of the cabin's format lives with the tests (tests/reconstruct/phenoarch_data.py).
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "reconstruct"))
sys.path.insert(0, str(ROOT))

from phenoarch_data import load_silhouettes  # noqa: E402

from station.reconstruct.carve import GridSpec, carve  # noqa: E402


def picture(points: np.ndarray, path: Path, px: float = 2.0) -> None:
    """Two orthographic views (front: x-z, side: y-z; z up) of surface voxels, shaded by depth."""
    panels = []
    for a, b, depth in ((0, 2, 1), (1, 2, 0)):
        u = points[:, a]
        v = points[:, b]
        d = points[:, depth]
        u0, v1 = u.min() - 20, v.max() + 20
        w = int((u.max() + 20 - u0) / px) + 1
        h = int((v1 - (v.min() - 20)) / px) + 1
        iu = ((u - u0) / px).astype(int)
        iv = ((v1 - v) / px).astype(int)
        order = np.argsort(-d)  # far first, near last wins
        img = np.full((h, w, 3), 255, np.uint8)
        shade = ((d - d.min()) / max(np.ptp(d), 1e-9))
        col = np.stack([40 + 60 * shade, 110 + 90 * shade, 40 + 40 * shade], 1).astype(np.uint8)  # greens
        img[iv[order], iu[order]] = col[order][:, ::-1]
        panels.append(img)
    h = max(p.shape[0] for p in panels)
    panels = [np.pad(p, ((0, h - p.shape[0]), (0, 10), (0, 0)), constant_values=255) for p in panels]
    cv2.imwrite(str(path), np.concatenate(panels, 1))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--voxel-mm", type=float, default=1.0)
    ap.add_argument("--png", type=Path)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    sils = load_silhouettes()
    t = time.perf_counter()
    res = carve(sils, GridSpec((-2048.0,) * 3, (2048.0,) * 3, a.voxel_mm), rule="footprint")
    dt = time.perf_counter() - t
    surf, _ = res.surface()
    out = {"voxel_mm": a.voxel_mm, "views": len(sils), "voxels": res.count(), "surface_voxels": int(len(surf)),
           "carve_s": round(dt, 2), "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}
    print(json.dumps(out))
    if a.json:
        a.json.write_text(json.dumps(out, indent=1) + "\n")
    if a.png:
        picture(res.centres(surf), a.png)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
