"""The seedling spec: every number that shapes a synthetic seedling, as validated YAML.

A spec fully determines the mesh (the builder draws its remaining randomness from
`numpy.random.default_rng(spec.seed)`), so a spec file stored next to a synthetic scan
is its complete ground-truth provenance. Unknown keys, wrong types and out-of-range
values are errors that name the file and the dotted key. Units are in the field names.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml

SPECIES = ("massoniana", "millet")
RGB = tuple[float, float, float]


class SpecError(ValueError):
    """A seedling spec is malformed: the message names the file and the dotted key."""


def _f(default, lo=None, hi=None, doc="", unit=""):
    """A spec field with its valid range, unit and one-line meaning (used for docs too)."""
    meta = {"range": (lo, hi), "doc": doc, "unit": unit}
    if isinstance(default, (list, tuple)) and not isinstance(default, str):
        value = tuple(default) if isinstance(default, tuple) else list(default)
        return field(default_factory=lambda: value if isinstance(value, tuple) else list(value), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class PotLabelSpec:
    """A paper label glued on the pot wall: printed text-like marks for feature matchers."""

    azimuth_deg: float = _f(0.0, -360, 360, "centre of the label around the pot, atan2(z, x)", "deg")
    centre_height_mm: float = _f(45.0, 0, 300, "centre of the label above the pot bottom", "mm")
    width_mm: float = _f(35.0, 2, 300, "width along the wall (arc length)", "mm")
    height_mm: float = _f(25.0, 2, 300, "height along the wall", "mm")
    pattern_seed: int = _f(1, 0, 2**31 - 1, "seed of the printed pattern")
    paper_colour: RGB = _f((0.92, 0.91, 0.86), 0, 1, "paper RGB", "0..1")
    ink_colour: RGB = _f((0.06, 0.06, 0.10), 0, 1, "ink RGB", "0..1")


@dataclass
class PotSpec:
    """A tapered nursery pot standing on the platter, filled with soil to below the rim."""

    top_diameter_mm: float = _f(90.0, 20, 400, "outer diameter at the rim", "mm")
    bottom_diameter_mm: float = _f(65.0, 20, 400, "outer diameter at the bottom", "mm")
    height_mm: float = _f(85.0, 20, 400, "pot height (bottom at y=0 to rim)", "mm")
    wall_mm: float = _f(2.0, 0.3, 20, "wall thickness at the rim", "mm")
    colour: RGB = _f((0.62, 0.36, 0.24), 0, 1,
                     "pot RGB (not near-black: the paper removes RGB <= (40,45,50) as background)", "0..1")
    soil_depth_mm: float = _f(8.0, 0.5, 100, "soil surface below the rim", "mm")
    soil_colour: RGB = _f((0.25, 0.18, 0.12), 0, 1, "mean soil RGB", "0..1")
    grain_mm: float = _f(1.0, 0.1, 10, "soil grain size (texture scale)", "mm")
    segments: int = _f(64, 12, 512, "facets around the pot")
    labels: list[PotLabelSpec] = field(
        default_factory=lambda: [PotLabelSpec(0.0, 45.0, 35.0, 25.0, 1), PotLabelSpec(150.0, 40.0, 30.0, 30.0, 2),
                                 PotLabelSpec(260.0, 50.0, 28.0, 22.0, 3)],
        metadata={"range": (None, None), "doc": "paper labels on the wall (list)", "unit": ""})


@dataclass
class StemSpec:
    """The main stem (culm for millet): a tapered tube along a bowed axis rising along +y."""

    height_mm: float = _f(160.0, 5, 1000, "vertical height of the apex above the stem base", "mm")
    ground_diameter_mm: float = _f(3.5, 0.3, 30, "stem diameter at the soil surface", "mm")
    top_diameter_mm: float = _f(1.0, 0.1, 30, "stem diameter at the apex (linear taper)", "mm")
    bow_mm: float = _f(6.0, 0, 200, "mid-height deviation of the axis from the base-apex chord", "mm")
    bow_azimuth_deg: float = _f(0.0, -360, 360, "direction of the bow, atan2(z, x)", "deg")
    lean_mm: float = _f(3.0, 0, 200, "horizontal offset of the apex from the base", "mm")
    lean_azimuth_deg: float = _f(90.0, -360, 360, "direction of the lean, atan2(z, x)", "deg")
    wiggle_mm: float = _f(1.0, 0, 50, "amplitude of a small S-shaped wiggle across the bow", "mm")
    stiffness_mpa: float = _f(800.0, 10, 20000, "Young's modulus of the stem (sets sway frequency)", "MPa")
    bark_colour_base: RGB = _f((0.40, 0.28, 0.17), 0, 1, "bark RGB at the base (woody)", "0..1")
    bark_colour_top: RGB = _f((0.36, 0.47, 0.20), 0, 1, "bark RGB at the apex (green)", "0..1")
    stripe_count: int = _f(24, 0, 400, "fine bark stripes around the stem")
    sides: int = _f(12, 3, 64, "facets around the stem tube")
    ring_spacing_mm: float = _f(3.0, 0.2, 50, "distance between tube rings along the arc", "mm")


@dataclass
class NeedleSpec:
    """Pine needles in fascicles, clustered towards the top of the stem."""

    fascicles: int = _f(160, 0, 5000, "fascicles on the main stem")
    per_fascicle: int = _f(2, 1, 6, "needles per fascicle")
    length_mm: float = _f(35.0, 1, 400, "mean needle length", "mm")
    length_sd_mm: float = _f(6.0, 0, 200, "needle length standard deviation", "mm")
    width_mm: float = _f(0.8, 0.05, 10, "needle width", "mm")
    angle_deg: float = _f(40.0, 0, 150, "mean angle between needle and the stem's upward axis", "deg")
    angle_sd_deg: float = _f(10.0, 0, 90, "standard deviation of that angle", "deg")
    start_fraction: float = _f(0.35, 0, 1, "lowest fascicle, as a fraction of the stem arc length")
    clustering: float = _f(1.8, 0.1, 10, ">1 crowds fascicles towards the apex, 1 is uniform")
    droop: float = _f(0.15, 0, 1, "tip sag as a fraction of the needle length")
    colour: RGB = _f((0.17, 0.38, 0.12), 0, 1, "mean needle RGB", "0..1")
    colour_jitter: float = _f(0.06, 0, 0.5, "per-needle RGB jitter (standard deviation)")
    segments: int = _f(5, 1, 16, "segments along each needle")


@dataclass
class BranchSpec:
    """A side branch: a thin tube from the stem carrying its own fascicles."""

    position_fraction: float = _f(0.55, 0.02, 0.98, "attachment along the stem arc length")
    azimuth_deg: float = _f(0.0, -360, 360, "direction of the branch, atan2(z, x)", "deg")
    angle_deg: float = _f(55.0, 5, 120, "angle between branch and the stem's upward axis", "deg")
    length_mm: float = _f(40.0, 2, 500, "branch length", "mm")
    diameter_mm: float = _f(1.2, 0.1, 20, "branch diameter at its base", "mm")
    fascicles: int = _f(18, 0, 2000, "fascicles on the branch (needle shape from `needles`)")


@dataclass
class LeafSpec:
    """Grass-like strap leaves arising at nodes along the lower culm (millet)."""

    count: int = _f(6, 1, 60, "number of leaves")
    length_mm: float = _f(160.0, 5, 1000, "mean leaf length along its midrib", "mm")
    length_sd_mm: float = _f(25.0, 0, 500, "leaf length standard deviation", "mm")
    width_mm: float = _f(10.0, 0.5, 100, "maximum leaf width", "mm")
    angle_deg: float = _f(30.0, 0, 90, "mean initial angle of a leaf from vertical", "deg")
    angle_sd_deg: float = _f(8.0, 0, 45, "standard deviation of that angle", "deg")
    arch: float = _f(0.6, 0, 2, "how strongly a leaf arches over (curvature times length, rad)")
    attach_span_fraction: float = _f(0.8, 0, 1, "leaves attach along this lower fraction of the culm")
    crease_deg: float = _f(15.0, 0, 60, "V fold along the midrib (each half tilted by this)", "deg")
    colour: RGB = _f((0.22, 0.50, 0.16), 0, 1, "mean leaf RGB", "0..1")
    colour_jitter: float = _f(0.05, 0, 0.5, "per-leaf RGB jitter (standard deviation)")
    segments: int = _f(24, 2, 200, "segments along each leaf")


@dataclass
class SwaySpec:
    """The stem-top oscillator; null fields are derived from the plant (see sway.py)."""

    natural_freq_hz: float | None = _f(None, 0.1, 100, "first bending mode frequency (null: from size and stiffness)",
                                       "Hz")
    damping_ratio: float | None = _f(None, 0.001, 0.95, "damping ratio (null: from foliage drag)")
    gain_mm_per_deg_s2: float | None = _f(None, 0, 100, "static top deflection per platter acceleration "
                                          "(null: from crown lever and frequency)", "mm/(deg/s^2)")
    direction_deg: float | None = _f(None, -360, 360, "azimuth of the sway, atan2(z, x) (null: lean + 90)",
                                     "deg")


@dataclass
class SeedlingSpec:
    """One synthetic seedling: species, seed, pot, stem, foliage and sway."""

    species: str = _f("massoniana", doc="one of: " + ", ".join(SPECIES))
    seed: int = _f(0, 0, 2**63 - 1, "seed of every random draw in the builder")
    pot: PotSpec = field(default_factory=PotSpec, metadata={"range": (None, None), "doc": "the pot", "unit": ""})
    stem: StemSpec = field(default_factory=StemSpec, metadata={"range": (None, None), "doc": "the stem", "unit": ""})
    needles: NeedleSpec | None = field(default=None, metadata={"range": (None, None), "unit": "",
                                                              "doc": "pine needles (null: none)"})
    branches: list[BranchSpec] = field(default_factory=list, metadata={"range": (None, None), "unit": "",
                                                                       "doc": "side branches (list)"})
    leaves: LeafSpec | None = field(default=None, metadata={"range": (None, None), "unit": "",
                                                            "doc": "strap leaves (null: none)"})
    sway: SwaySpec = field(default_factory=SwaySpec, metadata={"range": (None, None), "unit": "",
                                                               "doc": "sway oscillator"})


def template(species: str, seed: int = 0) -> SeedlingSpec:
    """The default spec of a species: a typical plant, before population variation."""
    if species == "massoniana":
        return SeedlingSpec(species, seed, needles=NeedleSpec(),
                            branches=[BranchSpec(0.5, 30.0, 55.0, 38.0, 1.1, 16)])
    if species == "millet":
        stem = StemSpec(height_mm=45.0, ground_diameter_mm=4.0, top_diameter_mm=2.5, bow_mm=1.0, lean_mm=1.0,
                        wiggle_mm=0.3, stiffness_mpa=300.0, bark_colour_base=(0.55, 0.60, 0.32),
                        bark_colour_top=(0.30, 0.52, 0.18), stripe_count=40, ring_spacing_mm=3.0)
        return SeedlingSpec(species, seed, stem=stem, leaves=LeafSpec())
    raise SpecError(f"unknown species {species!r}: expected one of {', '.join(SPECIES)}")


# --- (de)serialisation -------------------------------------------------------------------------------------------

def spec_to_dict(spec) -> dict:
    """Plain dict (lists, no tuples) in field order, ready for YAML."""
    def conv(v):
        if dataclasses.is_dataclass(v):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [conv(x) for x in v]
        return v
    return conv(spec)


def dump_spec(spec: SeedlingSpec) -> str:
    """YAML text of a spec; the same spec always gives the same bytes."""
    return yaml.safe_dump(spec_to_dict(spec), sort_keys=False, default_flow_style=None, width=100)


def save_spec(path: str | Path, spec: SeedlingSpec) -> None:
    from station.atomic import write_text_atomic

    validate(spec, str(path))
    write_text_atomic(path, dump_spec(spec))


def load_spec(path: str | Path) -> SeedlingSpec:
    """Read and validate a spec file; errors name the file and the key."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise SpecError(f"{path}: cannot read seedling spec: {e}") from e
    return parse_spec(text, str(path))


def parse_spec(text: str, source: str = "<string>") -> SeedlingSpec:
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise SpecError(f"{source}: not valid YAML: {e}") from e
    if data is None:
        data = {}
    return spec_from_dict(data, source)


def spec_from_dict(data, source: str = "<dict>") -> SeedlingSpec:
    """Build and validate; keys left out take the species template's values."""
    if not isinstance(data, dict):
        raise SpecError(f"{source}: top level: expected a mapping, got {type(data).__name__}")
    species = data.get("species", "massoniana")
    if species not in SPECIES:
        raise SpecError(f"{source}: 'species' = {species!r}: expected one of {', '.join(SPECIES)}")
    spec = _build(SeedlingSpec, _merge(spec_to_dict(template(species)), data), "", source)
    validate(spec, source)
    return spec


def _merge(base, over):
    """`over` on top of `base`, recursively for mappings (lists and scalars replace)."""
    if isinstance(base, dict) and isinstance(over, dict):
        out = dict(base)
        for k, v in over.items():
            out[k] = _merge(base[k], v) if k in base else v
        return out
    return over


def _build(cls, data, where: str, source: str):
    if not isinstance(data, dict):
        raise SpecError(f"{source}: {where or 'top level'}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name: f for f in dataclasses.fields(cls)}
    for key in data:
        if key not in names:
            raise SpecError(f"{source}: unknown key '{_join(where, key)}' (allowed: {', '.join(names)})")
    kwargs = {}
    for name, f in names.items():
        if name in data:
            kwargs[name] = _value(hints[name], data[name], _join(where, str(name)), source, f.metadata)
    return cls(**kwargs)


def _join(where: str, key) -> str:
    return f"{where}.{key}" if where else str(key)


def _value(tp, v, where: str, source: str, meta):
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if v is None:
            return None
        return _value(args[0], v, where, source, meta)
    if dataclasses.is_dataclass(tp):
        return _build(tp, v, where, source)
    if origin is list:
        (item,) = typing.get_args(tp)
        if not isinstance(v, list):
            raise SpecError(f"{source}: '{where}' must be a list, got {type(v).__name__}")
        return [_value(item, x, f"{where}[{i}]", source, meta) for i, x in enumerate(v)]
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(v, (list, tuple)) or len(v) != len(args):
            raise SpecError(f"{source}: '{where}' must be a list of {len(args)} numbers, got {v!r}")
        return tuple(_value(a, x, where, source, meta) for a, x in zip(args, v))
    if tp is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise SpecError(f"{source}: '{where}' must be a number, got {type(v).__name__} {v!r}")
        v = float(v)
        if not math.isfinite(v):
            raise SpecError(f"{source}: '{where}' must be finite, got {v!r}")
    elif tp is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise SpecError(f"{source}: '{where}' must be an integer, got {type(v).__name__} {v!r}")
    elif tp is str:
        if not isinstance(v, str):
            raise SpecError(f"{source}: '{where}' must be a string, got {type(v).__name__} {v!r}")
    lo, hi = meta.get("range", (None, None))
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise SpecError(f"{source}: '{where}' = {v!r} is outside {lo}..{hi}")
    return v


def _check_ranges(obj, where: str, source: str) -> None:
    """Re-check types and ranges of a spec built in code (not only parsed ones)."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        key = _join(where, f.name)
        if dataclasses.is_dataclass(v):
            _check_ranges(v, key, source)
        elif isinstance(v, list) and v and dataclasses.is_dataclass(v[0]):
            for i, x in enumerate(v):
                _check_ranges(x, f"{key}[{i}]", source)
        else:
            _value(hints[f.name], spec_to_dict(v) if isinstance(v, tuple) else v, key, source, f.metadata)


def validate(spec: SeedlingSpec, source: str = "<spec>") -> None:
    """Type, range and cross-field checks; raises SpecError naming the key."""
    _check_ranges(spec, "", source)
    if spec.species not in SPECIES:
        raise SpecError(f"{source}: 'species' = {spec.species!r}: expected one of {', '.join(SPECIES)}")
    p, s = spec.pot, spec.stem
    if p.soil_depth_mm >= p.height_mm:
        raise SpecError(f"{source}: 'pot.soil_depth_mm' = {p.soil_depth_mm} must be below the pot height "
                        f"{p.height_mm}")
    if 2 * p.wall_mm >= min(p.top_diameter_mm, p.bottom_diameter_mm) / 2:
        raise SpecError(f"{source}: 'pot.wall_mm' = {p.wall_mm} is too thick for the pot diameters")
    if s.ground_diameter_mm >= p.top_diameter_mm / 2:
        raise SpecError(f"{source}: 'stem.ground_diameter_mm' = {s.ground_diameter_mm} does not fit the pot")
    if s.top_diameter_mm > s.ground_diameter_mm:
        raise SpecError(f"{source}: 'stem.top_diameter_mm' = {s.top_diameter_mm} exceeds "
                        f"stem.ground_diameter_mm = {s.ground_diameter_mm} (a stem tapers upwards)")
    for i, lab in enumerate(p.labels):
        if lab.centre_height_mm - lab.height_mm / 2 < 0 or lab.centre_height_mm + lab.height_mm / 2 > p.height_mm:
            raise SpecError(f"{source}: 'pot.labels[{i}]' does not fit on the pot wall (0..{p.height_mm} mm)")
    if spec.needles is None and spec.leaves is None:
        raise SpecError(f"{source}: a seedling needs 'needles' or 'leaves'")
    if spec.branches and spec.needles is None:
        raise SpecError(f"{source}: 'branches' need 'needles' (the branch needle shape)")


def schema_markdown() -> str:
    """The field reference of docs/seedling-spec.md, generated from the dataclasses."""
    out = []
    for cls, key in [(SeedlingSpec, "(top level)"), (PotSpec, "pot"), (PotLabelSpec, "pot.labels[i]"),
                     (StemSpec, "stem"), (NeedleSpec, "needles"), (BranchSpec, "branches[i]"),
                     (LeafSpec, "leaves"), (SwaySpec, "sway")]:
        out.append(f"### `{key}` — {cls.__doc__.splitlines()[0]}\n")
        out.append("| key | unit | default | range | meaning |")
        out.append("|---|---|---|---|---|")
        for f in dataclasses.fields(cls):
            lo, hi = f.metadata.get("range", (None, None))
            rng = "" if lo is None and hi is None else f"{lo} … {hi}"
            if f.default is not dataclasses.MISSING:
                d = f.default
            elif dataclasses.is_dataclass(cls) and f.default_factory is not dataclasses.MISSING:
                d = f.default_factory()
                d = "see below" if dataclasses.is_dataclass(d) or (isinstance(d, list) and d) else d
            else:
                d = ""
            d = "null" if d is None else (list(d) if isinstance(d, tuple) else d)
            out.append(f"| `{f.name}` | {f.metadata.get('unit', '')} | {d} | {rng} | {f.metadata.get('doc', '')} |")
        out.append("")
    return "\n".join(out)
