"""The true traits of a synthetic seedling, measured on its own geometry.

These are what the worker's traits are scored against, defined as the seed paper
defines them (plant height = highest leaf point minus the stem base, ground diameter at
the soil surface, stem length along the curved axis, H/D ratio) plus the millet paper's
leaf area (one-sided) and height above the pot rim. They are measured on the built mesh
and axis, not copied from the spec, so they include what the builder actually made
(needles above the apex, arching leaves).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from station.atomic import write_json_atomic

from .mesh import LABEL_LEAF, LABEL_STEM
from .spec import dump_spec


def ground_truth(seedling) -> dict:
    """Trait dict of a `Seedling` (lengths mm, areas mm^2), JSON-serialisable."""
    spec = seedling.spec
    base_y = float(seedling.stem_base[1])
    leaves = seedling.parts_with_label(LABEL_LEAF)
    stems = seedling.parts_with_label(LABEL_STEM)
    plant = leaves + stems
    top_leaf_y = max(float(p.vertices[:, 1].max()) for p in leaves) if leaves else float(
        seedling.stem_axis.centres[-1, 1])
    top_plant_y = max(float(p.vertices[:, 1].max()) for p in plant)
    height = top_leaf_y - base_y
    diameter = 2.0 * float(seedling.stem_axis.radii[0])
    sm = seedling.sway_model
    gt = {
        "species": spec.species,
        "seed": int(spec.seed),
        "spec_sha256": hashlib.sha256(dump_spec(spec).encode()).hexdigest(),
        "plant_height_mm": height,
        "ground_diameter_mm": diameter,
        "stem_length_mm": float(seedling.stem_axis.arc[-1]),
        "height_diameter_ratio": height / diameter,
        "plant_height_above_rim_mm": top_plant_y - float(seedling.rim_y_mm),
        "stem_base_mm": [float(x) for x in seedling.stem_base],
        "soil_y_mm": float(seedling.soil_y_mm),
        "rim_y_mm": float(seedling.rim_y_mm),
        "triangles": int(seedling.triangle_count),
        "sway": {"natural_freq_hz": sm.natural_freq_hz, "damping_ratio": sm.damping_ratio,
                 "gain_mm_per_deg_s2": sm.gain_mm_per_deg_s2, "direction_deg": sm.direction_deg},
    }
    if spec.leaves is not None:
        gt["leaf_area_mm2"] = float(sum(p.triangle_areas().sum() for p in leaves))
        gt["leaf_count"] = len(leaves)
    if spec.needles is not None:
        n = spec.needles
        gt["needle_count"] = n.per_fascicle * (n.fascicles + sum(b.fascicles for b in spec.branches))
        gt["branch_count"] = len(spec.branches)
    return gt


def station_truth(cameras: dict, sizes: dict[str, tuple[int, int]], block=None, sim_seed: int | None = None) -> dict:
    """The simulated station's part of ground_truth.json: each true camera (`TrueCamera` of
    firmware_sim.station) at the scan's image size, world -> camera in the station frame (= the
    plant frame at encoder 0; at encoder a the camera is `pose.compose_turntable(a)`), and the block."""
    out: dict = {"cameras": {}}
    for name, cam in cameras.items():
        w, h = sizes.get(name, (cam.intrinsics.width, cam.intrinsics.height))
        out["cameras"][name] = {"intrinsics": cam.at_size(w, h).to_dict(),
                                "sensor_intrinsics": cam.intrinsics.to_dict(),
                                "pose_at_zero": cam.pose.to_dict(),
                                "center_mm": [float(x) for x in cam.pose.center]}
    if sim_seed is not None:
        out["sim_seed"] = int(sim_seed)
    if block is not None:
        out["block"] = {"size_mm": [float(x) for x in block.size_mm],
                        "center_xz_mm": [float(x) for x in block.center_xz],
                        "yaw_deg": float(block.yaw_deg)}
    return out


def truth_mesh_npz(parts) -> bytes:
    """ground_truth_mesh.npz: the true surfaces a reconstruction is scored against.

    Why a mesh and not samples: distances to the true surface are then exact (a cloud
    of samples biases them by about half the sample spacing, as large as the 0.5 mm the
    stem is held to). One triangle soup of the rest-pose `parts` (plant frame at encoder
    0, mm): `vertices` (V,3) float32, `triangles` (T,3) int32, `labels` (T,) uint8 with
    firmware_sim.world.mesh's LABEL_* values (0 pot, 1 stem, 2 leaf, 3 soil, 5 block),
    `names` (P,) the parts' names and `part` (T,) uint16 each triangle's part index."""
    import io

    verts, tris, labels, owner, names = [], [], [], [], []
    base = 0
    for i, p in enumerate(parts):
        verts.append(np.asarray(p.vertices, np.float32))
        tris.append(np.asarray(p.triangles, np.int64) + base)
        labels.append(np.full(len(p.triangles), int(p.label), np.uint8))
        owner.append(np.full(len(p.triangles), i, np.uint16))
        names.append(p.name)
        base += len(p.vertices)
    buf = io.BytesIO()
    np.savez_compressed(buf, vertices=np.concatenate(verts), triangles=np.concatenate(tris).astype(np.int32),
                        labels=np.concatenate(labels), part=np.concatenate(owner), names=np.array(names))
    return buf.getvalue()


def write_ground_truth(path: str | Path, seedling) -> dict:
    """Write the trait dict as JSON atomically; returns it."""
    gt = ground_truth(seedling)
    write_json_atomic(path, gt)
    return gt


def stem_slice_diameter(vertices: np.ndarray, y_lo: float, y_hi: float) -> float:
    """The seed paper's ground diameter on a slice: ((x_max-x_min) + (z_max-z_min)) / 2."""
    v = np.asarray(vertices)
    sl = v[(v[:, 1] >= y_lo) & (v[:, 1] <= y_hi)]
    if len(sl) == 0:
        raise ValueError(f"no vertices in the slice y in [{y_lo}, {y_hi}]")
    return float(((sl[:, 0].max() - sl[:, 0].min()) + (sl[:, 2].max() - sl[:, 2].min())) / 2)


# the labelled clouds live in labelled_cloud.py; re-exported here, next to the traits they accompany
from .labelled_cloud import (read_cloud_ply, sample_labelled_cloud, sample_surface, write_cloud_npz,  # noqa: E402,F401
                             write_cloud_ply)
