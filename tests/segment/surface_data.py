"""A small training-data folder in the segdata format from the world's true surfaces.

For the tests and for developing the model before the reconstructed data exists: points
drawn uniformly over the seedling's surfaces (firmware_sim.world.labelled_cloud), moved
to the pot frame (rim centre at the origin), with noise. Not what the shipped model is
trained on (that data goes through the reconstruction; docs/segmentation.md).
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from firmware_sim.world.labelled_cloud import sample_surface
from firmware_sim.world.population import draw_spec
from firmware_sim.world.seedling import build_seedling
from station.atomic import write_bytes_atomic, write_json_atomic


def surface_cloud(species: str, seed: int, n: int, noise_mm: float = 0.5):
    """(xyz mm pot frame float32, rgb uint8, label uint8) of one seedling."""
    spec = draw_spec(seed, species)
    s = sample_surface(build_seedling(spec), n, np.random.default_rng(seed))
    rng = np.random.default_rng(seed + 1)
    xyz = s.points - np.array([0.0, spec.pot.height_mm, 0.0]) + rng.normal(0, noise_mm, s.points.shape)
    rgb = np.clip(np.round(s.colours * 255 + rng.normal(0, 6, s.colours.shape)), 0, 255).astype(np.uint8)
    return xyz.astype(np.float32), rgb, s.labels.astype(np.uint8)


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
