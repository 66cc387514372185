"""A nursery population of seedlings: `draw_spec(seed)` gives one plausible individual.

One-year container seedlings of P. massoniana vary a lot: 80–250 mm tall, 2–5 mm ground
diameter, taller ones thicker (height and diameter drawn log-normally with correlation
0.7), stems bowed and leaning by a few percent of their height, stiff and floppy
individuals (Young's modulus spread log-normally over a factor of ~10), more needles on
bigger plants, a side branch or two on some. Millet seedlings vary in culm size, leaf
count, length and width. Values are rounded so the spec files stay readable; the same
seed gives the same spec and the same YAML bytes. The population draws from
`default_rng((seed, 1))`, a stream separate from the builder's `default_rng(seed)`.
"""

from __future__ import annotations

import math

import numpy as np

from .spec import (BranchSpec, LeafSpec, NeedleSpec, PotLabelSpec, PotSpec, SeedlingSpec, SpecError, StemSpec,
                   template, validate)

HEIGHT_RANGE_MM = {"massoniana": (80.0, 250.0), "millet": (20.0, 70.0)}
DIAMETER_RANGE_MM = {"massoniana": (2.0, 5.0), "millet": (2.5, 5.0)}
HEIGHT_DIAMETER_CORRELATION = 0.7

_POT_COLOURS = [(0.62, 0.36, 0.24), (0.45, 0.46, 0.48), (0.18, 0.32, 0.21), (0.80, 0.79, 0.75), (0.30, 0.33, 0.45)]


def _r(x: float, nd: int = 2) -> float:
    return float(round(float(x), nd))


def _jitter(rng, colour, sd: float = 0.03):
    return tuple(_r(c, 3) for c in np.clip(np.asarray(colour) + rng.normal(0.0, sd, 3), 0.0, 1.0))


def _correlated(rng) -> tuple[float, float]:
    z1, z2 = rng.standard_normal(2)
    rho = HEIGHT_DIAMETER_CORRELATION
    return float(z1), float(rho * z1 + math.sqrt(1 - rho**2) * z2)


def _pot(rng) -> PotSpec:
    top = float(rng.choice([70.0, 80.0, 90.0, 100.0, 110.0]))
    height = _r(rng.uniform(70.0, 110.0), 1)
    labels = []
    n = int(rng.integers(2, 5))
    az0 = rng.uniform(0.0, 360.0)
    for i in range(n):
        h = _r(rng.uniform(15.0, min(32.0, height * 0.5)), 1)
        c = _r(rng.uniform(h / 2 + 4.0, height - h / 2 - 6.0), 1)
        labels.append(PotLabelSpec(azimuth_deg=_r((az0 + i * 360.0 / n + rng.normal(0, 15)) % 360.0, 1),
                                   centre_height_mm=c, width_mm=_r(rng.uniform(20.0, 40.0), 1), height_mm=h,
                                   pattern_seed=int(rng.integers(0, 2**31 - 1)),
                                   paper_colour=_jitter(rng, (0.92, 0.91, 0.86), 0.02)))
    return PotSpec(top_diameter_mm=top, bottom_diameter_mm=_r(top * rng.uniform(0.65, 0.82), 1), height_mm=height,
                   wall_mm=_r(rng.uniform(1.2, 2.5), 2), colour=_jitter(rng, _POT_COLOURS[int(rng.integers(0, 5))]),
                   soil_depth_mm=_r(rng.uniform(5.0, 15.0), 1), soil_colour=_jitter(rng, (0.25, 0.18, 0.12), 0.025),
                   grain_mm=_r(rng.uniform(0.6, 1.6), 2), labels=labels)


def _massoniana(rng, seed: int) -> SeedlingSpec:
    z_h, z_d = _correlated(rng)
    (h0, h1), (d0, d1) = HEIGHT_RANGE_MM["massoniana"], DIAMETER_RANGE_MM["massoniana"]
    height = float(np.clip(150.0 * math.exp(0.28 * z_h), h0, h1))
    diam = float(np.clip(3.4 + 0.7 * z_d, d0, d1))
    stem = StemSpec(height_mm=_r(height, 1), ground_diameter_mm=_r(diam, 2),
                    top_diameter_mm=_r(max(0.5, diam * rng.uniform(0.22, 0.4)), 2),
                    bow_mm=_r(min(abs(rng.normal(0.0, 0.04 * height)), 0.12 * height), 1),
                    bow_azimuth_deg=_r(rng.uniform(0.0, 360.0), 1),
                    lean_mm=_r(min(abs(rng.normal(0.0, 0.03 * height)), 0.1 * height), 1),
                    lean_azimuth_deg=_r(rng.uniform(0.0, 360.0), 1),
                    wiggle_mm=_r(rng.uniform(0.0, 0.01 * height), 2),
                    stiffness_mpa=_r(float(np.clip(800.0 * math.exp(rng.normal(0.0, 0.6)), 120.0, 5000.0)), 0),
                    bark_colour_base=_jitter(rng, (0.40, 0.28, 0.17)), bark_colour_top=_jitter(rng, (0.36, 0.47, 0.20)),
                    stripe_count=int(rng.integers(16, 40)))
    needles = NeedleSpec(fascicles=int(round(160 * height / 160.0 * rng.uniform(0.8, 1.2))),
                         per_fascicle=int(rng.choice([2, 2, 2, 3])),
                         length_mm=_r(rng.uniform(25.0, 45.0), 1), length_sd_mm=_r(rng.uniform(3.0, 8.0), 1),
                         width_mm=_r(rng.uniform(0.6, 1.0), 2), angle_deg=_r(rng.uniform(30.0, 55.0), 1),
                         angle_sd_deg=_r(rng.uniform(6.0, 14.0), 1), start_fraction=_r(rng.uniform(0.25, 0.5), 2),
                         clustering=_r(rng.uniform(1.2, 2.5), 2), droop=_r(rng.uniform(0.05, 0.3), 2),
                         colour=_jitter(rng, (0.17, 0.38, 0.12)))
    branches = []
    for _ in range(int(min(3, rng.poisson(0.8)))):
        length = height * rng.uniform(0.15, 0.35)
        branches.append(BranchSpec(position_fraction=_r(rng.uniform(0.35, 0.75), 2),
                                   azimuth_deg=_r(rng.uniform(0.0, 360.0), 1), angle_deg=_r(rng.uniform(40.0, 70.0), 1),
                                   length_mm=_r(length, 1), diameter_mm=_r(diam * rng.uniform(0.3, 0.45), 2),
                                   fascicles=int(round(length / 2.2))))
    return SeedlingSpec("massoniana", seed, pot=_pot(rng), stem=stem, needles=needles, branches=branches)


def _millet(rng, seed: int) -> SeedlingSpec:
    z_h, z_d = _correlated(rng)
    (h0, h1), (d0, d1) = HEIGHT_RANGE_MM["millet"], DIAMETER_RANGE_MM["millet"]
    height = float(np.clip(42.0 * math.exp(0.3 * z_h), h0, h1))
    diam = float(np.clip(3.7 + 0.6 * z_d, d0, d1))
    base = template("millet").stem
    stem = StemSpec(height_mm=_r(height, 1), ground_diameter_mm=_r(diam, 2),
                    top_diameter_mm=_r(diam * rng.uniform(0.5, 0.75), 2), bow_mm=_r(rng.uniform(0.0, 0.04 * height), 2),
                    bow_azimuth_deg=_r(rng.uniform(0.0, 360.0), 1), lean_mm=_r(rng.uniform(0.0, 0.05 * height), 2),
                    lean_azimuth_deg=_r(rng.uniform(0.0, 360.0), 1), wiggle_mm=_r(rng.uniform(0.0, 0.5), 2),
                    stiffness_mpa=_r(float(np.clip(300.0 * math.exp(rng.normal(0.0, 0.5)), 60.0, 2000.0)), 0),
                    bark_colour_base=_jitter(rng, base.bark_colour_base),
                    bark_colour_top=_jitter(rng, base.bark_colour_top),
                    stripe_count=int(rng.integers(30, 60)))
    leaves = LeafSpec(count=int(rng.integers(4, 9)), length_mm=_r(160.0 * math.exp(0.25 * z_h), 1),
                      length_sd_mm=_r(rng.uniform(10.0, 35.0), 1), width_mm=_r(rng.uniform(6.0, 14.0), 2),
                      angle_deg=_r(rng.uniform(20.0, 40.0), 1), arch=_r(rng.uniform(0.3, 1.1), 2),
                      crease_deg=_r(rng.uniform(5.0, 25.0), 1), colour=_jitter(rng, (0.22, 0.50, 0.16)))
    return SeedlingSpec("millet", seed, pot=_pot(rng), stem=stem, leaves=leaves)


def draw_spec(seed: int, species: str = "massoniana") -> SeedlingSpec:
    """One seedling of the species' nursery population; deterministic in `seed`."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise SpecError(f"seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng((int(seed), 1))
    if species == "massoniana":
        spec = _massoniana(rng, int(seed))
    elif species == "millet":
        spec = _millet(rng, int(seed))
    else:
        raise SpecError(f"unknown species {species!r}: expected massoniana or millet")
    validate(spec, f"population draw (seed {seed}, {species})")
    return spec
