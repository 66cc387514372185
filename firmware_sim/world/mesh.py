"""Triangle-mesh parts of the synthetic scene: the contract between geometry and renderer.

The seedling builder (geometry) produces `MeshPart`s in the rest pose; the renderer
casts rays at them, displaces swaying vertices by `sway_weight[:, None] * sway_vector`
and shades hits with `albedo` evaluated at the REST-frame point, so procedural
textures stay glued to a bending stem. Labels double as ground-truth organ classes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

LABEL_POT, LABEL_STEM, LABEL_LEAF = 0, 1, 2  # ground-truth organ labels
LABEL_SOIL, LABEL_PLATTER, LABEL_BLOCK, LABEL_BOARD, LABEL_BACKGROUND = 3, 4, 5, 6, 7  # scene-only

Albedo = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass
class MeshPart:
    """One textured, labelled triangle mesh in the plant/platter frame (mm, y up)."""

    name: str  # "pot", "soil", "stem", "needles", "branch-2", "leaf-3", "platter", "block", "board"
    label: int  # one of the LABEL_* constants
    vertices: np.ndarray  # (N,3) float64, mm, rest pose
    triangles: np.ndarray  # (M,3) int32
    albedo: Albedo  # (rest points (K,3), triangle ids (K,)) -> (K,3) RGB in 0..1
    sway_weight: np.ndarray | None = None  # (N,) bend factor; None = rigid
    rotates_with_table: bool = True  # False for world-fixed things
    two_sided: bool = True

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float64)
        self.triangles = np.ascontiguousarray(self.triangles, dtype=np.int32)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise ValueError(f"MeshPart {self.name!r}: vertices must be (N,3), got {self.vertices.shape}")
        if self.triangles.ndim != 2 or self.triangles.shape[1] != 3:
            raise ValueError(f"MeshPart {self.name!r}: triangles must be (M,3), got {self.triangles.shape}")
        if self.triangles.size and (self.triangles.min() < 0 or self.triangles.max() >= len(self.vertices)):
            raise ValueError(f"MeshPart {self.name!r}: triangle index out of range 0..{len(self.vertices) - 1}")
        if self.sway_weight is not None:
            self.sway_weight = np.ascontiguousarray(self.sway_weight, dtype=np.float64)
            if self.sway_weight.shape != (len(self.vertices),):
                raise ValueError(
                    f"MeshPart {self.name!r}: sway_weight must be ({len(self.vertices)},), got {self.sway_weight.shape}"
                )

    def displaced_vertices(self, sway_vector: np.ndarray) -> np.ndarray:
        """Vertices bent by the top-of-stem displacement `sway_vector` (3,) mm."""
        if self.sway_weight is None:
            return self.vertices
        return self.vertices + self.sway_weight[:, None] * np.asarray(sway_vector, dtype=np.float64)[None, :]

    def triangle_areas(self) -> np.ndarray:
        """(M,) area of each triangle in mm^2 (rest pose)."""
        v = self.vertices[self.triangles]
        return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)


def merge_parts(
    parts: Sequence[MeshPart],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Concatenate parts into one mesh: (vertices, triangles, labels_per_triangle, part_index_per_triangle)."""
    verts, tris, labels, index = [], [], [], []
    offset = 0
    for i, p in enumerate(parts):
        verts.append(p.vertices)
        tris.append(p.triangles.astype(np.int64) + offset)
        labels.append(np.full(len(p.triangles), p.label, dtype=np.int32))
        index.append(np.full(len(p.triangles), i, dtype=np.int32))
        offset += len(p.vertices)
    if not parts:
        return (np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros(0, np.int32), np.zeros(0, np.int32))
    return (
        np.concatenate(verts),
        np.concatenate(tris).astype(np.int32),
        np.concatenate(labels),
        np.concatenate(index),
    )
