"""The training data folder (docs/segmentation.md) and the augmented samples drawn from it.

Folder: dataset.json plus clouds/<split>/<species>_<seed>.npz (xyz mm in the pot frame,
rgb uint8, label uint8, ...), one file per seedling, written atomically by the data
generator; whatever files exist are used. A sample is one seedling cloud, augmented in
mm (rotation about the vertical axis, scale, jitter, holes, colour changes, sometimes
no colour or no pot), sub-sampled
to the network's point count and normalised exactly as inference normalises.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from station.segment import prep

SPLITS = ("train", "val", "test")


class DataFolderError(ValueError):
    """The training data folder is missing or malformed (the message names the file)."""


@dataclass
class Cloud:
    name: str  # <species>_<seed>
    xyz: np.ndarray  # (N,3) float64 mm
    rgb: np.ndarray  # (N,3) uint8
    label: np.ndarray  # (N,) uint8


def read_manifest(data: Path) -> dict:
    p = Path(data) / "dataset.json"
    if not p.is_file():
        return {}
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise DataFolderError(f"{p}: not valid JSON: {e}") from e


def load_split(data: Path, split: str, limit: int | None = None, folder: str = "clouds") -> list[Cloud]:
    """Every cloud of a split, sorted by name (a deterministic order for a seed); folder
    "rejected" reads the clouds whose reconstruction failed its quality check."""
    d = Path(data) / folder / split
    if not d.is_dir():
        raise DataFolderError(f"{d}: no such folder (expected clouds/<split>/<species>_<seed>.npz)")
    out = []
    for f in sorted(d.glob("*.npz"))[:limit]:
        try:
            with np.load(f, allow_pickle=False) as z:
                xyz, rgb, label = z["xyz"].astype(np.float64), z["rgb"].astype(np.uint8), z["label"].astype(np.uint8)
        except (KeyError, ValueError, OSError) as e:
            raise DataFolderError(f"{f}: cannot read xyz / rgb / label: {e}") from e
        if xyz.ndim != 2 or xyz.shape[1] != 3 or rgb.shape != xyz.shape or label.shape != (len(xyz),):
            raise DataFolderError(f"{f}: shapes xyz {xyz.shape}, rgb {rgb.shape}, label {label.shape} do not match")
        if label.size and label.max() > 2:
            raise DataFolderError(f"{f}: label values must be 0 pot, 1 stem, 2 leaf; found {int(label.max())}")
        if len(xyz) < prep.MIN_POINTS:
            continue
        out.append(Cloud(f.stem, xyz, rgb, label))
    return out


def class_weights(clouds: list[Cloud]) -> tuple[np.ndarray, np.ndarray]:
    """(frequencies F_i, weights median(F) / F_i): the seed's class-balanced loss (Eq. 4-5)."""
    counts = np.zeros(3)
    for c in clouds:
        counts += np.bincount(c.label, minlength=3)[:3]
    F = counts / max(counts.sum(), 1)
    return F, np.median(F) / np.maximum(F, 1e-6)


@dataclass(frozen=True)
class Augment:
    rotate: bool = True  # any angle about the vertical axis through the pot axis (x = z = 0)
    scale: tuple[float, float] = (0.8, 1.25)  # isotropic
    stretch: float = 0.08  # per-axis factor within 1 +- this
    tilt_deg: float = 4.0  # a small lean about a horizontal axis (a mis-levelled cloud)
    jitter_mm: float = 0.6  # Gaussian noise, sigma
    holes: int = 3  # up to this many balls of points removed
    hole_mm: tuple[float, float] = (4.0, 15.0)
    colour: float = 0.15  # brightness / contrast / per-channel gain spread
    no_colour_p: float = 0.1  # train sometimes without colour, for clouds that have none
    no_pot_p: float = 0.15  # sometimes only the plant: clouds from elsewhere may have no pot


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def sample(cloud: Cloud, cfg: prep.NetConfig, rng: np.random.Generator, aug: Augment | None
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """(normalised xyz (n, 3), features (n, C), labels (n,), FPS start) of one pass of
    n = cfg.n_points points drawn from the cloud; aug None: no augmentation."""
    xyz, rgb, lab = cloud.xyz, cloud.rgb, cloud.label
    use_colour = True
    if aug is not None:
        keep = np.ones(len(xyz), bool)
        if rng.uniform() < aug.no_pot_p and (lab != 0).sum() >= cfg.n_points // 2:
            keep &= lab != 0
        for _ in range(rng.integers(0, aug.holes + 1)):
            c = xyz[rng.integers(len(xyz))]
            keep &= np.linalg.norm(xyz - c, axis=1) > rng.uniform(*aug.hole_mm)
        if keep.sum() >= cfg.n_points // 2:
            xyz, rgb, lab = xyz[keep], rgb[keep], lab[keep]
    n = len(xyz)
    sel = rng.choice(n, cfg.n_points, replace=n < cfg.n_points)
    xyz, rgb, lab = xyz[sel], rgb[sel].astype(np.float64), lab[sel]
    if aug is not None:
        R = _rot(np.array([0.0, 1.0, 0.0]), rng.uniform(0, 2 * math.pi)) if aug.rotate else np.eye(3)
        h = rng.uniform(0, 2 * math.pi)
        R = _rot(np.array([math.cos(h), 0.0, math.sin(h)]), math.radians(rng.normal(0, aug.tilt_deg / 2))) @ R
        S = rng.uniform(*aug.scale) * rng.uniform(1 - aug.stretch, 1 + aug.stretch, 3)
        xyz = (xyz @ R.T) * S + rng.normal(0, aug.jitter_mm, xyz.shape)
        rgb = (rgb - 128) * rng.uniform(1 - aug.colour, 1 + aug.colour) + 128
        rgb = rgb * rng.uniform(1 - aug.colour / 2, 1 + aug.colour / 2, 3) + rng.normal(0, 255 * aug.colour / 3)
        rgb = np.clip(rgb, 0, 255)
        use_colour = rng.uniform() >= aug.no_colour_p
    frame = prep.frame_of(xyz)
    xyz_n = (xyz - frame.origin) / frame.scale
    feats = prep.features(xyz_n, rgb if use_colour else None)
    start = int(rng.integers(cfg.n_points)) if aug is not None else 0
    return xyz_n, feats, lab.astype(np.int64), start


def batch_inputs(samples: list[tuple], cfg: prep.NetConfig) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """(graph inputs with a batch axis, labels (B, n)) of samples from `sample`."""
    xyz = np.stack([s[0] for s in samples])
    feats = np.stack([s[1] for s in samples])
    starts = np.array([s[3] for s in samples])
    return prep.graph_inputs(xyz, feats, cfg, starts), np.stack([s[2] for s in samples])
