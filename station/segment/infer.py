"""Run a shipped segmentation model on a whole cloud with onnxruntime (no torch).

The network sees a fixed number of points per pass. A cloud is covered by passes over
random permutations of its points, so that every point is in about `coverage` passes
(at least `min_passes`, at most `max_passes`); each point's class probabilities are
summed over the passes it was in (voting). Points left out when a huge cloud hits
`max_passes` take the inverse-distance mean of their 3 nearest voted points, so every
point gets a label. Last, each point's probabilities are averaged with those of its
`smooth_k` nearest neighbours within `smooth_radius` (normalised units, so the same
share of the plant whatever the density): single stray labels inside an organ go.
coverage 4 and smoothing (8, 0.01 ~ 1.5 mm on a station cloud) were chosen on the val
seedlings (docs/segmentation.md: val mIoU 0.795 at coverage 1 -> 0.808 -> 0.817).
Each pass also sees the cloud turned about the vertical axis by its own random angle
(`turn`), as the network was trained to: the votes of one point then come from views
that differ in more than their subset, for the same network work: val mIoU 0.8977 ->
0.8987-0.8991, test unchanged (0.8977 -> 0.8978; docs/segmentation.md, fifteenth sitting).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from station.segment import prep

MODELS_DIR = Path(__file__).parent / "models"
CLASS_NAMES = ("pot", "stem", "leaf")
# The seed's Fig. 7 colours: pot blue, stem green, leaf red.
CLASS_COLOURS = np.array([[40, 90, 255], [40, 200, 60], [230, 40, 40]], dtype=np.uint8)
META_KEY = "station.segment"
# at most this many points through the network per cloud (96 passes of 2048): a 200k-point
# cloud stays within the 10 s on 2 cores; larger clouds get fewer votes per point
MAX_POINT_PASSES = 96 * 2048

_SESSIONS: dict[str, tuple[object, dict]] = {}


@dataclass
class SegmentResult:
    labels: np.ndarray  # (N,) uint8: 0 pot, 1 stem, 2 leaf
    info: dict = field(default_factory=dict)  # model, passes, timings, normalisation, counts
    probs: np.ndarray | None = None  # (N, 3) float32 mean class probabilities


def model_path(model: str) -> Path:
    """A shipped model's name ('station', 'pointnet2') or a path to an .onnx file."""
    p = Path(model)
    if p.suffix == ".onnx":
        if not p.is_file():
            raise FileNotFoundError(f"segmentation model {p}: no such file")
        return p
    p = MODELS_DIR / f"{model}.onnx"
    if not p.is_file():
        shipped = sorted(q.stem for q in MODELS_DIR.glob("*.onnx"))
        raise FileNotFoundError(f"segmentation model {model!r}: not shipped (shipped: {', '.join(shipped) or 'none'})")
    return p


def load_model(model: str = "station", threads: int = 2):
    """(onnxruntime session, metadata dict), cached per file."""
    p = model_path(model)
    key = f"{p.resolve()}:{p.stat().st_mtime_ns}:{threads}"
    if key not in _SESSIONS:
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        sess = ort.InferenceSession(str(p), sess_options=so, providers=["CPUExecutionProvider"])
        raw = sess.get_modelmeta().custom_metadata_map.get(META_KEY)
        if raw is None:
            raise ValueError(f"segmentation model {p}: no '{META_KEY}' metadata (not exported by station train)")
        _SESSIONS[key] = (sess, json.loads(raw))
    return _SESSIONS[key]


def pass_order(n: int, n_in: int, min_passes: int, max_passes: int, rng: np.random.Generator,
               coverage: float = 1.0) -> np.ndarray:
    """(passes, n_in) point indices: consecutive random permutations of range(n), chunked."""
    passes = min(max(min_passes, math.ceil(coverage * n / n_in)), max_passes)
    need = passes * n_in
    perms = [rng.permutation(n) for _ in range(math.ceil(need / n))]
    return np.concatenate(perms)[:need].reshape(passes, n_in)


def segment_cloud(points, colours=None, model: str = "station", units_mm: float = 1.0, *, min_passes: int = 4,
                  max_passes: int | None = None, coverage: float = 4.0, smooth_k: int = 8, smooth_radius: float = 0.01,
                  batch: int = 16, seed: int = 0, threads: int = 2, turn: bool = True) -> SegmentResult:
    """Labels (0 pot, 1 stem, 2 leaf) for every point of one plant's cloud.

    points: (N, 3) in the aligned frame (y up, along the stem), in units of `units_mm` mm;
    colours: (N, 3) uint8 (or 0..1 floats) or None. Raises SegmentationInputError on a
    cloud that cannot be segmented (empty, NaN, a scale no seedling has, too few points)."""
    t0 = time.perf_counter()
    P, C = prep.check_cloud(points, colours, units_mm)
    sess, meta = load_model(model, threads)
    cfg = prep.NetConfig.from_dict(meta["net"])
    frame = prep.frame_of(P)
    xyz_n = (P - frame.origin) / frame.scale
    feats = prep.features(xyz_n, C if meta.get("colour", True) else None)
    rng = np.random.default_rng(seed)
    if max_passes is None:  # the network's work is bounded in points, whatever its pass size
        max_passes = max(min_passes, MAX_POINT_PASSES // cfg.n_points)
    order = pass_order(len(P), cfg.n_points, min_passes, max_passes, rng, coverage)
    votes = np.zeros((len(P), 3), np.float64)
    t_prep = t_net = 0.0
    names = prep.input_names(cfg)
    for b0 in range(0, len(order), batch):
        tp = time.perf_counter()
        chunk = order[b0:b0 + batch]
        xyz_b, feats_b = xyz_n[chunk], feats[chunk]
        if turn:
            xyz_b, feats_b = turned(xyz_b, feats_b, rng.uniform(0.0, 2 * math.pi, len(chunk)))
        inputs = prep.graph_inputs(xyz_b, feats_b, cfg)
        tn = time.perf_counter()
        (logits,) = sess.run(["logits"], {k: inputs[k] for k in names})
        t_net += time.perf_counter() - tn
        t_prep += tn - tp
        z = logits - logits.max(axis=-1, keepdims=True)
        p = np.exp(z)
        p /= p.sum(axis=-1, keepdims=True)
        np.add.at(votes, chunk.reshape(-1), p.reshape(-1, 3))
    voted = votes.sum(axis=1) > 0
    probs = votes / np.maximum(votes.sum(axis=1, keepdims=True), 1e-12)
    if not voted.all():
        idx, w = prep.interp3(xyz_n[voted], xyz_n[~voted])
        probs[~voted] = (probs[voted][idx] * w[:, :, None]).sum(axis=1)
    ts = time.perf_counter()
    if smooth_k > 1 and smooth_radius > 0:
        probs = smooth_probs(xyz_n, probs, smooth_k, smooth_radius, threads)
    t_smooth = time.perf_counter() - ts
    labels = probs.argmax(axis=1).astype(np.uint8)
    counts = np.bincount(labels, minlength=3)
    info = {"model": meta.get("name", str(model)), "model_version": meta.get("version"),
            "model_file": model_path(model).name, "points": int(len(P)), "passes": int(len(order)),
            "points_per_pass": cfg.n_points, "points_voted": int(voted.sum()), "units_mm": float(units_mm),
            "coverage": coverage, "turned_passes": bool(turn), "smooth": {"k": smooth_k, "radius": smooth_radius},
            "colour_used": C is not None, "normalisation": frame.to_dict(),
            "counts": {n: int(c) for n, c in zip(CLASS_NAMES, counts)},
            "time_s": {"prep": round(t_prep, 3), "network": round(t_net, 3), "smooth": round(t_smooth, 3),
                       "total": round(time.perf_counter() - t0, 3)}}
    return SegmentResult(labels, info, probs.astype(np.float32))


def turned(xyz: np.ndarray, feats: np.ndarray, angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Passes (B, n, 3) and their features (B, n, F) turned about the vertical axis through
    the frame's origin (the pot's axis), pass b by angles[b]. The features' first three
    columns are the coordinates; the others (colour, distance to the axis) do not change."""
    c, s = np.cos(angles)[:, None], np.sin(angles)[:, None]
    x, z = xyz[:, :, 0], xyz[:, :, 2]
    out = xyz.copy()
    out[:, :, 0] = c * x + s * z
    out[:, :, 2] = c * z - s * x
    f = feats.copy()
    f[:, :, :3] = out
    return out, f


def smooth_probs(xyz_n: np.ndarray, probs: np.ndarray, k: int, radius: float, threads: int = 1) -> np.ndarray:
    """Each point's probabilities averaged over its k nearest points within `radius` (itself included)."""
    from scipy.spatial import cKDTree

    k = min(k, len(xyz_n))
    d, i = cKDTree(xyz_n).query(xyz_n, k=k, distance_upper_bound=radius, workers=threads)
    d, i = np.asarray(d).reshape(len(xyz_n), k), np.asarray(i).reshape(len(xyz_n), k)
    ok = np.isfinite(d)
    i = np.where(ok, i, np.arange(len(xyz_n))[:, None])
    return (probs[i] * ok[..., None]).sum(axis=1) / ok.sum(axis=1, keepdims=True)
