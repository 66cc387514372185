"""Labelled point clouds sampled from a seedling's true surfaces, and their files.

Points are drawn uniformly by area over the visible surfaces (pot, soil, stem, branches,
needles, leaves) with the seed paper's labels 0 pot (soil counts as pot), 1 stem,
2 leaf: training data for the segmentation network and the reference for
reconstruction error. Files: .npz (points, labels, colours) and .ply (ascii or binary
little-endian, x y z, optional red green blue, and a `label` property).
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from station.atomic import write_bytes_atomic

from .mesh import LABEL_LEAF, LABEL_POT, LABEL_SOIL, LABEL_STEM

CLOUD_LABEL = {LABEL_POT: 0, LABEL_SOIL: 0, LABEL_STEM: 1, LABEL_LEAF: 2}


class CloudFormatError(ValueError):
    """A cloud file is malformed: the message names the file and what is wrong where."""


@dataclass
class SurfaceSample:
    points: np.ndarray  # (N,3) float64 mm, plant frame
    labels: np.ndarray  # (N,) uint8: 0 pot, 1 stem, 2 leaf
    colours: np.ndarray  # (N,3) float RGB 0..1 (the parts' albedo)
    part_index: np.ndarray  # (N,) index into seedling.parts


def sample_surface(seedling, n_points: int, rng: np.random.Generator,
                   sway_vector: np.ndarray | None = None) -> SurfaceSample:
    """Uniform-by-area samples over the labelled parts, optionally in a swayed pose."""
    if n_points < 0:
        raise ValueError(f"n_points must be >= 0, got {n_points}")
    parts = [(i, p) for i, p in enumerate(seedling.parts) if p.label in CLOUD_LABEL]
    areas = [p.triangle_areas() for _, p in parts]
    flat = np.concatenate(areas)
    owner = np.concatenate([np.full(len(a), k) for k, a in enumerate(areas)])
    local = np.concatenate([np.arange(len(a)) for a in areas])
    pick = rng.choice(len(flat), size=n_points, p=flat / flat.sum())
    r1, r2 = rng.uniform(size=n_points), rng.uniform(size=n_points)
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    points = np.empty((n_points, 3))
    colours = np.empty((n_points, 3))
    labels = np.empty(n_points, dtype=np.uint8)
    part_index = np.empty(n_points, dtype=np.int32)
    for k, (i, p) in enumerate(parts):
        m = owner[pick] == k
        if not m.any():
            continue
        tri = p.triangles[local[pick[m]]]
        rest = (p.vertices[tri] * bary[m][:, :, None]).sum(axis=1)
        colours[m] = p.albedo(rest, local[pick[m]])
        if sway_vector is not None and p.sway_weight is not None:
            w = (p.sway_weight[tri] * bary[m]).sum(axis=1)
            rest = rest + w[:, None] * np.asarray(sway_vector, dtype=np.float64)[None, :]
        points[m] = rest
        labels[m] = CLOUD_LABEL[p.label]
        part_index[m] = i
    return SurfaceSample(points, labels, colours, part_index)


def sample_labelled_cloud(seedling, n_points: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(points (N,3) mm, labels (N,) 0 pot / 1 stem / 2 leaf), uniform by area."""
    s = sample_surface(seedling, n_points, rng)
    return s.points, s.labels


def write_cloud_npz(path: str | Path, points: np.ndarray, labels: np.ndarray,
                    colours: np.ndarray | None = None) -> None:
    buf = io.BytesIO()
    arrays = {"points": np.asarray(points, dtype=np.float64), "labels": np.asarray(labels, dtype=np.uint8)}
    if colours is not None:
        arrays["colours"] = np.asarray(colours, dtype=np.float32)
    np.savez_compressed(buf, **arrays)
    write_bytes_atomic(path, buf.getvalue())


def write_cloud_ply(path: str | Path, points: np.ndarray, labels: np.ndarray, colours: np.ndarray | None = None,
                    binary: bool = True) -> None:
    """PLY with float x y z, optional uchar red green blue, uchar label."""
    pts = np.asarray(points, dtype=np.float32)
    lab = np.asarray(labels, dtype=np.uint8)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colours is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    fields.append(("label", "u1"))
    rec = np.empty(len(pts), dtype=fields)
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if colours is not None:
        c8 = np.clip(np.round(np.asarray(colours) * 255), 0, 255).astype(np.uint8)
        rec["red"], rec["green"], rec["blue"] = c8[:, 0], c8[:, 1], c8[:, 2]
    rec["label"] = lab
    header = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0",
              "comment station synthetic seedling cloud: label 0 pot, 1 stem, 2 leaf",
              f"element vertex {len(pts)}"]
    for name, t in fields:
        header.append(f"property {'float' if t == '<f4' else 'uchar'} {name}")
    header.append("end_header")
    head = ("\n".join(header) + "\n").encode("ascii")
    if binary:
        body = rec.tobytes()
    else:
        lines = []
        for r in rec:
            lines.append(" ".join(f"{r[n]:.6g}" if t == "<f4" else str(int(r[n])) for n, t in fields))
        body = ("\n".join(lines) + ("\n" if lines else "")).encode("ascii")
    write_bytes_atomic(path, head + body)


def read_cloud_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """(points, labels or None, colours 0..1 or None) from a PLY; errors name the file."""
    from station.cloud_io import PlyFormatError, read_ply

    try:
        rec = read_ply(path)
    except PlyFormatError as e:
        raise CloudFormatError(str(e)) from None
    names = list(rec)
    if not {"x", "y", "z"} <= set(names):
        raise CloudFormatError(f"{path}: vertex element lacks x, y, z properties")
    pts = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)
    labels = rec["label"].astype(np.uint8) if "label" in names else None
    colours = None
    if {"red", "green", "blue"} <= set(names):
        colours = np.stack([rec["red"], rec["green"], rec["blue"]], axis=1).astype(np.float64) / 255.0
    return pts, labels, colours
