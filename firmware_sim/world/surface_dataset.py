"""A segmentation data folder (docs/segmentation.md) from the world's true surfaces.

Points drawn uniformly over each seedling's surfaces (labelled_cloud.sample_surface) and
the calibration block's, moved to the pot frame (rim centre at the origin), with noise: cheap (about a second per
seedling), clean labels, none of the reconstruction's artefacts. Used by the tests, and
as extra training seedlings beside the reconstructed ones (`station train segmentation
--extra-train DIR`); val and test always come from reconstructed clouds.

    python -m firmware_sim.world.surface_dataset OUT --seeds 1500-1559 [--points 30000]
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from firmware_sim.world.labelled_cloud import CLOUD_LABEL, sample_surface
from firmware_sim.world.population import draw_spec
from firmware_sim.world.seedling import build_seedling
from station.atomic import write_bytes_atomic, write_json_atomic


def _block_points(rng: np.random.Generator, density: float) -> tuple[np.ndarray, np.ndarray]:
    """Points on the calibration block's visible faces (it stands beside the pot on the
    platter and is in every reconstructed cloud, labelled 0), `density` points per mm^2."""
    from firmware_sim.world.scene import BlockSpec

    b = BlockSpec()
    part = BlockSpec(b.size_mm, (b.center_xz[0] + rng.uniform(-4, 4), b.center_xz[1] + rng.uniform(-4, 4)),
                     b.yaw_deg + rng.uniform(-10, 10)).mesh_part()
    areas = part.triangle_areas()
    m = rng.poisson(density * areas.sum())
    pick = rng.choice(len(areas), size=m, p=areas / areas.sum())
    r1, r2 = rng.uniform(size=m), rng.uniform(size=m)
    q = np.sqrt(r1)
    bary = np.stack([1 - q, q * (1 - r2), q * r2], axis=1)
    pts = (part.vertices[part.triangles[pick]] * bary[:, :, None]).sum(axis=1)
    col = part.albedo(pts, pick)
    keep = pts[:, 1] > 0.5  # not the face standing on the platter
    return pts[keep], col[keep]


def surface_cloud(species: str, seed: int, n: int, noise_mm: float = 0.5, block: bool = True):
    """(xyz mm pot frame float32, rgb uint8, label uint8) of one seedling (and the block)."""
    spec = draw_spec(seed, species)
    seedling = build_seedling(spec)
    s = sample_surface(seedling, n, np.random.default_rng(seed))
    rng = np.random.default_rng(seed + 1)
    pts, cols, labels = s.points, s.colours, s.labels
    if block:
        area = sum(p.triangle_areas().sum() for p in seedling.parts if p.label in CLOUD_LABEL)
        bp, bc = _block_points(rng, n / area)
        pts, cols = np.vstack([pts, bp]), np.vstack([cols, bc])
        labels = np.concatenate([labels, np.zeros(len(bp), np.uint8)])
    xyz = pts - np.array([0.0, spec.pot.height_mm, 0.0]) + rng.normal(0, noise_mm, pts.shape)
    rgb = np.clip(np.round(cols * 255 + rng.normal(0, 6, cols.shape)), 0, 255).astype(np.uint8)
    return xyz.astype(np.float32), rgb, labels.astype(np.uint8)


def make_folder(root: Path, seeds: dict[str, list[int]], n: int = 6000,
                species=("massoniana", "millet")) -> Path:
    """root/dataset.json + root/clouds/<split>/<species>_<seed>.npz for the given seeds per split."""
    root = Path(root)
    rows = {}
    for split, ss in seeds.items():
        (root / "clouds" / split).mkdir(parents=True, exist_ok=True)
        for k, seed in enumerate(ss):
            sp = species[k % len(species)]
            xyz, rgb, lab = surface_cloud(sp, seed, n)
            buf = io.BytesIO()
            np.savez(buf, xyz=xyz, rgb=rgb, normals=np.zeros_like(xyz), label=lab,
                     dist_mm=np.zeros(len(xyz), np.float32), meta=json.dumps({"source": "surface sample"}))
            write_bytes_atomic(root / "clouds" / split / f"{sp}_{seed}.npz", buf.getvalue())
            rows[f"{split}/{sp}_{seed}"] = {"species": sp, "seed": seed, "split": split, "status": "ok",
                                            "file": f"clouds/{split}/{sp}_{seed}.npz", "points": len(xyz),
                                            "config": {"key": "surface"}, "scan_s": 0.0,
                                            "reconstruction_s": 0.0, "transfer_s": 0.0}
    write_json_atomic(root / "dataset.json", {"format": 1, "generator": {"source": "surface samples"},
                                              "seedlings": rows})
    return root


def main(argv=None) -> int:
    import argparse

    ap = argparse.ArgumentParser(description="surface-sampled seedlings as a segmentation data folder")
    ap.add_argument("out", type=Path)
    ap.add_argument("--seeds", required=True, help="A-B (both species alternate over the range)")
    ap.add_argument("--split", default="train")
    ap.add_argument("--points", type=int, default=30000)
    args = ap.parse_args(argv)
    a, _, b = args.seeds.partition("-")
    make_folder(args.out, {args.split: list(range(int(a), int(b or a) + 1))}, n=args.points)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
