"""`station sim seedling`: draw a synthetic seedling spec, optionally with its truth and a cloud.

Wired under the `station sim` command: `sim_cmd` calls `register_seedling(sim_subparsers)`.
"""

from __future__ import annotations

import sys

import numpy as np


def register_seedling(sim_sub) -> None:
    p = sim_sub.add_parser("seedling", help="draw a synthetic seedling spec from the nursery population")
    p.add_argument("--seed", type=int, required=True, help="population seed (same seed, same spec bytes)")
    p.add_argument("--species", default="massoniana", choices=["massoniana", "millet"])
    p.add_argument("--out", required=True, metavar="SPEC.yaml", help="spec file to write")
    p.add_argument("--ground-truth", metavar="GT.json", help="also write the measured true traits")
    p.add_argument("--cloud", metavar="CLOUD.ply|.npz", help="also write a labelled cloud sampled from the surfaces")
    p.add_argument("--points", type=int, default=200_000, help="points in --cloud (default 200000)")
    p.set_defaults(func=_seedling)


def _seedling(args) -> int:
    from firmware_sim.world.ground_truth import write_ground_truth
    from firmware_sim.world.labelled_cloud import sample_surface, write_cloud_npz, write_cloud_ply
    from firmware_sim.world.population import draw_spec
    from firmware_sim.world.seedling import build_seedling
    from firmware_sim.world.spec import SpecError, save_spec

    try:
        spec = draw_spec(args.seed, args.species)
    except SpecError as e:
        print(f"station sim seedling: {e}", file=sys.stderr)
        return 2
    save_spec(args.out, spec)
    print(f"{args.out}: {spec.species} seed {spec.seed}, stem {spec.stem.height_mm} mm x "
          f"{spec.stem.ground_diameter_mm} mm")
    if args.ground_truth or args.cloud:
        seedling = build_seedling(spec)
        if args.ground_truth:
            gt = write_ground_truth(args.ground_truth, seedling)
            print(f"{args.ground_truth}: plant height {gt['plant_height_mm']:.1f} mm, ground diameter "
                  f"{gt['ground_diameter_mm']:.2f} mm, stem length {gt['stem_length_mm']:.1f} mm")
        if args.cloud:
            if args.points <= 0:
                print("station sim seedling: --points must be > 0", file=sys.stderr)
                return 2
            s = sample_surface(seedling, args.points, np.random.default_rng(spec.seed))
            if str(args.cloud).endswith(".npz"):
                write_cloud_npz(args.cloud, s.points, s.labels, s.colours)
            else:
                write_cloud_ply(args.cloud, s.points, s.labels, s.colours, binary=True)
            print(f"{args.cloud}: {args.points} labelled points")
    return 0
