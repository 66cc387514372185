"""Views of a simulated seedling rendered with the simulator's true cameras (test helper).

Builds what `station.scan.cameras.scan_cameras` gives for a real scan folder (camera,
view, image_path, encoder_deg, model = intrinsics at the image size and the pose in the
plant frame at that view, calibration_id, source, warnings), from the world the images
were rendered in, so reconstruction can be scored against the world's true surfaces.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from firmware_sim.render import RenderSettings
from firmware_sim.station import true_intrinsics
from firmware_sim.world.population import draw_spec
from firmware_sim.world.scene import BlockSpec, StationWorld
from firmware_sim.world.seedling import build_seedling
from station.camera_model import CameraModel
from station.config import load_station

ROOT = Path(__file__).resolve().parents[2]


@dataclass
class SimView:
    camera: str
    view: int
    image_path: Path
    encoder_deg: float
    model: CameraModel
    calibration_id: str = "sim-true"
    source: str = "calibrated"
    warnings: list = field(default_factory=list)


class _Still:
    """A turntable standing at one angle (no sway)."""

    def __init__(self) -> None:
        self.angle = 0.0

    def angle_at(self, t: float) -> float:
        return self.angle

    def accel_segments(self, since: float = -np.inf) -> list:
        return []


def render_views(out: Path, seed: int = 0, size: tuple[int, int] = (320, 229), views: int = 36,
                 cameras: tuple[str, ...] = ("front", "oblique"), species: str = "massoniana",
                 supersample: int = 3, noise_sigma: float = 1.0):
    """Render `views` turntable steps per camera into `out` (PNG); returns (views, seedling, world)."""
    st = load_station(ROOT / "profiles" / "station-sim.yaml")
    seedling = build_seedling(draw_spec(seed, species))
    still = _Still()
    blk = st.calibration_block
    world = StationWorld(seedling, motion=still, block=BlockSpec(tuple(blk.size_mm), tuple(blk.position_mm),
                                                                    blk.rotation_deg),
                         settings=RenderSettings(supersample=supersample))
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    result = []
    for name in cameras:
        cc = st.camera(name)
        cc = dataclasses.replace(cc, width=size[0], height=size[1])
        intr = dataclasses.replace(st.camera(name), width=cc.width, height=cc.height)
        full = true_intrinsics(st, name)
        intr = full.scaled(*size)
        pose = st.camera(name).nominal_pose()
        cam = CameraModel(intr, pose)
        for k in range(views):
            angle = k * 360.0 / views
            still.angle = angle
            rgb = world.render(cam, 0.0, noise_sigma_dn=noise_sigma, seed=int(rng.integers(1 << 30)))
            path = out / f"{name}_{k:03d}.png"
            cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            result.append(SimView(name, k, path, angle, CameraModel(intr, pose.compose_turntable(angle))))
    return result, seedling, world


def score(points: np.ndarray, seedling, block=None, n_truth: int = 400_000, seed: int = 99) -> dict:
    """Cloud against the seedling's true surfaces (labelled samples): distances, stem
    completeness, stem width 20-50 mm above the soil, plant height. Points on the platter
    (y < 1 mm) and on the block are not scored (they are not in the labelled truth)."""
    from scipy.spatial import cKDTree

    from firmware_sim.world.labelled_cloud import sample_surface

    truth = sample_surface(seedling, n_truth, np.random.default_rng(seed))
    tp, tl = truth.points, truth.labels
    pts = np.asarray(points)
    keep = pts[:, 1] > 1.0
    if block is not None:
        R = np.array([[np.cos(np.deg2rad(block.yaw_deg)), 0, np.sin(np.deg2rad(block.yaw_deg))], [0, 1, 0],
                      [-np.sin(np.deg2rad(block.yaw_deg)), 0, np.cos(np.deg2rad(block.yaw_deg))]])
        local = (pts - np.array([block.center_xz[0], 0.0, block.center_xz[1]])) @ R
        half = np.asarray(block.size_mm) / 2 + 3.0
        inblk = (np.abs(local[:, 0]) < half[0]) & (local[:, 1] < block.size_mm[1] + 3) & (np.abs(local[:, 2]) < half[2])
        keep &= ~inblk
    pts = pts[keep]
    tree = cKDTree(tp)
    d, j = tree.query(pts)
    lab = tl[j]
    stem = lab == 1
    soil = float(seedling.soil_y_mm)
    out = {"points": int(len(pts)), "mean_dist_mm": float(d.mean()), "median_dist_mm": float(np.median(d)),
           "p90_dist_mm": float(np.percentile(d, 90)),
           "stem_mean_dist_mm": float(d[stem].mean()) if stem.any() else float("nan"),
           "pot_mean_dist_mm": float(d[lab == 0].mean()) if (lab == 0).any() else float("nan"),
           "leaf_mean_dist_mm": float(d[lab == 2].mean()) if (lab == 2).any() else float("nan")}
    ts = tp[tl == 1]
    dc, _ = cKDTree(pts).query(ts)
    out["stem_completeness_1mm"] = float((dc <= 1.0).mean())

    def width(p):
        ws = []
        for y0 in np.arange(soil + 20.0, soil + 50.0, 5.0):
            sl = p[(p[:, 1] >= y0) & (p[:, 1] < y0 + 5.0)]
            if len(sl) > 3:
                ws.append(((sl[:, 0].max() - sl[:, 0].min()) + (sl[:, 2].max() - sl[:, 2].min())) / 2)
        return float(np.mean(ws)) if ws else float("nan")

    wt, wc = width(ts), width(pts[stem])
    out.update({"stem_width_true_mm": wt, "stem_width_mm": wc, "stem_width_rel_err": (wc - wt) / wt})
    plant = lab > 0
    ht = float(tp[tl > 0, 1].max() - soil)
    hc = float(pts[plant, 1].max() - soil) if plant.any() else float("nan")
    out.update({"height_true_mm": ht, "height_mm": hc, "height_rel_err": (hc - ht) / ht})
    return out
