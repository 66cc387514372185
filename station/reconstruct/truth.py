"""A simulated scan's true surfaces (`ground_truth_mesh.npz`), for reporting accuracy only.

Why here and not in firmware_sim: a scan folder is self-contained, so the worker reads
the truth the simulator left in the folder (docs/scan-format.md) without importing the
simulator, exactly as it would read a real scan without one. Nothing in reconstruction
reads this module's output to make the cloud.

Distances from cloud points to the truth are exact point-to-triangle distances
(open3d's RaycastingScene); completeness, stem width and the scale fit work on dense
area-uniform samples of the same triangles (station.reconstruct.accuracy).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

# firmware_sim.world.mesh's labels -> station.reconstruct.accuracy's (0 pot + soil, 1 stem, 2 leaf, 3 block)
_MESH_TO_ACCURACY = {0: 0, 1: 1, 2: 2, 3: 0, 5: 3}


class TruthError(ValueError):
    """The truth file is missing or unreadable (names the file and the field)."""


@dataclass
class TruthMesh:
    vertices: np.ndarray  # (V,3) float64 mm
    triangles: np.ndarray  # (T,3) int32
    labels: np.ndarray  # (T,) accuracy labels (0 pot+soil, 1 stem, 2 leaf, 3 block)

    def shifted(self, offset) -> "TruthMesh":
        return TruthMesh(self.vertices + np.asarray(offset, float), self.triangles, self.labels)

    def distances(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distance to the nearest true triangle, that triangle's label) per point."""
        import open3d as o3d

        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(self.vertices.astype(np.float32)),
                            o3d.core.Tensor(self.triangles.astype(np.uint32)))
        q = o3d.core.Tensor(np.asarray(points, np.float32))
        ans = scene.compute_closest_points(q)
        closest = ans["points"].numpy().astype(np.float64)
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        return np.linalg.norm(np.asarray(points, np.float64) - closest, axis=1), self.labels[prim]

    def sample(self, per_mm2: dict[int, float], seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Area-uniform samples (points, labels), `per_mm2[label]` samples per mm^2."""
        rng = np.random.default_rng(seed)
        a, b, c = (self.vertices[self.triangles[:, i]] for i in range(3))
        area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
        pts, labs = [], []
        for lab, dens in per_mm2.items():
            sel = np.flatnonzero(self.labels == lab)
            if len(sel) == 0 or dens <= 0:
                continue
            n = int(np.ceil(area[sel].sum() * dens))
            tri = rng.choice(sel, size=n, p=area[sel] / area[sel].sum())
            u, v = rng.random(n), rng.random(n)
            flip = u + v > 1
            u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
            pts.append(a[tri] + u[:, None] * (b[tri] - a[tri]) + v[:, None] * (c[tri] - a[tri]))
            labs.append(np.full(n, lab, np.int64))
        return np.concatenate(pts), np.concatenate(labs)


def load_truth_mesh(path: str | Path, label_map: dict[int, int] | None = None) -> TruthMesh:
    """The simulator's true surfaces; `label_map` (mesh label -> kept label, default the
    accuracy's) chooses which triangles are kept and how they are labelled."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as d:
            missing = [k for k in ("vertices", "triangles", "labels") if k not in d.files]
            if missing:
                raise TruthError(f"{path}: {', '.join(missing)}: missing array")
            v, t, lab = d["vertices"], d["triangles"], d["labels"]
    except FileNotFoundError:
        raise TruthError(f"{path}: missing") from None
    except TruthError:
        raise
    except (OSError, ValueError) as e:
        raise TruthError(f"{path}: not a readable npz ({e})") from None
    if v.ndim != 2 or v.shape[1] != 3 or t.ndim != 2 or t.shape[1] != 3 or lab.shape != (len(t),):
        raise TruthError(f"{path}: vertices/triangles/labels: expected (V,3), (T,3), (T,), got "
                         f"{v.shape}, {t.shape}, {lab.shape}")
    mapped = np.full(len(lab), -1, np.int64)
    for src, dst in (_MESH_TO_ACCURACY if label_map is None else label_map).items():
        mapped[lab == src] = dst
    keep = mapped >= 0
    return TruthMesh(v.astype(np.float64), t[keep].astype(np.int32), mapped[keep])


def score(points: np.ndarray, mesh: TruthMesh, *, soil_y_mm: float) -> dict:
    """Issue 8's accuracy figures of a cleaned cloud against the true surfaces (one frame, mm).

    mean_dist_mm / stem_mean_dist_mm are exact distances to the triangles (stem: the cloud
    points whose nearest true surface is the stem); the rest come from
    station.reconstruct.accuracy on samples (stem 100 per mm^2, the rest 20 per mm^2)."""
    from station.reconstruct.accuracy import accuracy

    P = np.asarray(points, np.float64)
    samples, labels = mesh.sample({0: 20.0, 1: 100.0, 2: 20.0, 3: 20.0})
    out = accuracy(P, samples, labels, soil_y_mm=soil_y_mm)
    d, lab = mesh.distances(P)
    out["mean_dist_mm"] = float(d.mean())
    out["median_dist_mm"] = float(np.median(d))
    out["p95_dist_mm"] = float(np.percentile(d, 95))
    out["stem_mean_dist_mm"] = float(d[lab == 1].mean()) if (lab == 1).any() else None
    out["stem_points"] = int((lab == 1).sum())
    out["distance_method"] = "exact point-to-triangle (ground_truth_mesh.npz)"
    return out
