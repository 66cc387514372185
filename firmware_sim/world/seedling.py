"""Build a seedling's mesh parts from its spec, standing in its pot on the platter.

Pot bottom at y=0 on the turntable axis, stem base on the soil surface, stem along +y.
The result is the renderer's scene content (`parts`, see mesh.py), the geometry the
ground truth is measured on (ground_truth.py), and the sway model driving the bend.
All randomness comes from `numpy.random.default_rng(spec.seed)`, drawn in a fixed order,
so one spec gives identical arrays on every run.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .leaves import build_leaf, leaf_layout
from .mesh import LABEL_LEAF, LABEL_STEM, MeshPart, merge_parts
from .needles import (branch_fascicles, build_branch, build_needles, fascicle_fractions, place_fascicles)
from .plant_texture import BarkAlbedo, LeafAlbedo, PerTriangleAlbedo
from .pot import build_pot, soil_y
from .spec import SeedlingSpec, validate
from .stem import StemAxis, height_weight, sample_axis, tube
from .sway import SwayModel, derive_sway


@dataclass
class Seedling:
    """A built seedling: mesh parts in the rest pose, its stem axis and its sway model."""

    spec: SeedlingSpec
    parts: list[MeshPart]
    stem_axis: StemAxis  # ring centres / radii / arc length of the main stem
    stem_base: np.ndarray  # (3,) axis point on the soil surface
    soil_y_mm: float
    rim_y_mm: float
    sway_model: SwayModel

    def part(self, name: str) -> MeshPart:
        for p in self.parts:
            if p.name == name:
                return p
        raise KeyError(f"seedling has no part {name!r} (parts: {', '.join(p.name for p in self.parts)})")

    def parts_with_label(self, label: int) -> list[MeshPart]:
        return [p for p in self.parts if p.label == label]

    def displaced_vertices(self, part: MeshPart, sway_vector: np.ndarray) -> np.ndarray:
        """Vertices of `part` bent by a top-of-stem displacement (3,) mm (rest pose if rigid)."""
        return part.displaced_vertices(sway_vector)

    @property
    def triangle_count(self) -> int:
        return sum(len(p.triangles) for p in self.parts)

    def merged(self):
        return merge_parts(self.parts)


def build_seedling(spec: SeedlingSpec) -> Seedling:
    validate(spec, f"spec (seed {spec.seed})")
    rng = np.random.default_rng(spec.seed)
    st = spec.stem
    pot_part, soil_part = build_pot(spec.pot)
    sy = soil_y(spec.pot)
    base = np.array([0.0, sy, 0.0])
    axis = sample_axis(st, base)

    def weight(y):
        return height_weight(y, sy, st.height_mm)

    sv, stris = tube(axis.centres, axis.radii, st.sides, cap_top=True, first_normal=np.array([1.0, 0.0, 0.0]))
    ring_w = weight(axis.centres[:, 1])
    sw = np.concatenate([np.repeat(ring_w, st.sides), [ring_w[-1]]])
    parts = [pot_part, soil_part,
             MeshPart("stem", LABEL_STEM, sv, stris, BarkAlbedo(st, axis.centres), sway_weight=sw)]

    if spec.needles is not None:
        nd = spec.needles
        frac = fascicle_fractions(rng, nd.fascicles, nd.start_fraction, nd.clustering)
        pts, tan, rad = axis.at_fraction(frac)
        b, d, l = place_fascicles(rng, pts, tan, rad, frac, nd, apex_tuft=True)
        attach_w = [np.repeat(weight(pts[:, 1]), nd.per_fascicle)]
        bases, dirs, lengths = [b], [d], [l]
        for i, br in enumerate(spec.branches):
            bm = build_branch(axis, br, st.sides)
            bw = float(weight(axis.at_fraction([br.position_fraction])[0][:, 1])[0])
            bark = np.asarray(st.bark_colour_base) * 0.4 + np.asarray(st.bark_colour_top) * 0.6
            parts.append(MeshPart(f"branch-{i}", LABEL_STEM, bm.vertices, bm.triangles,
                                  PerTriangleAlbedo(np.tile(bark, (len(bm.triangles), 1)), 1.0, 0.12),
                                  sway_weight=np.full(len(bm.vertices), bw)))
            b, d, l = branch_fascicles(rng, bm, br, nd)
            bases.append(b)
            dirs.append(d)
            lengths.append(l)
            attach_w.append(np.full(len(b), bw))
        needles = build_needles(rng, np.vstack(bases), np.vstack(dirs), np.concatenate(lengths), nd)
        w_needle = np.concatenate(attach_w)[needles.attach_index]
        parts.append(MeshPart("needles", LABEL_LEAF, needles.vertices, needles.triangles,
                              PerTriangleAlbedo(needles.tri_colours), sway_weight=w_needle))

    if spec.leaves is not None:
        lf = spec.leaves
        frac, az, ang, lengths = leaf_layout(rng, lf)
        pts, _, rad = axis.at_fraction(frac)
        for i in range(lf.count):
            a = np.radians(az[i])
            out = np.array([np.cos(a), 0.0, np.sin(a)])
            geo = build_leaf(pts[i] + out * rad[i] * 0.9, az[i], ang[i], lengths[i], lf)
            colour = np.clip(np.asarray(lf.colour) + rng.normal(0.0, lf.colour_jitter, 3), 0, 1)
            parts.append(MeshPart(f"leaf-{i}", LABEL_LEAF, geo.vertices, geo.triangles,
                                  LeafAlbedo(colour, geo.tri_mid, geo.tri_across),
                                  sway_weight=np.full(len(geo.vertices), float(weight(pts[i:i + 1, 1])[0]))))

    return Seedling(spec, parts, axis, base, sy, spec.pot.height_mm, derive_sway(spec))
