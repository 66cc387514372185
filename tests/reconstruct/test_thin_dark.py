"""A shaded needle survives the masks and the carving; the platter under it does not enter the cloud.

Why a drawn scene: the renders of the other tests are too coarse (about 1.8 mm a pixel)
to show a needle thinner than a pixel's worth of shade. Here each view is drawn
directly: the black box (3, 3, 3), the platter's dark grey disc at y = 0 with a brighter
printed ring, a brown stem and a thin dark-green needle (0.8 mm, RGB (14, 32, 10), darker
than the seed's background box (40, 45, 50)), from 18 turntable steps of two cameras.
With the seed's box as the mask threshold the needle is carved away (the crown of the
simulated massoniana went the same way); with the station's masks it stays, and the
platter, grey as it is, gives no points.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pytest

from station.camera_model import CameraModel, Intrinsics, Pose
from station.reconstruct.dense import DenseParams, dense_cloud
from station.reconstruct.masks import SEED_BACKGROUND_MAX

W, H, F = 480, 360, 900.0
STEM = (np.array([0.0, 0.0, 0.0]), np.array([0.0, 120.0, 0.0]), 2.0, (70, 45, 28))
NEEDLE = (np.array([0.0, 70.0, 0.0]), np.array([35.0, 95.0, 10.0]), 0.4, (14, 32, 10))
PARAMS = DenseParams(voxel_mm=1.0, box_lo_mm=(-60.0, 1.0, -60.0), box_hi_mm=(60.0, 140.0, 60.0))


@dataclass
class View:
    camera: str
    view: int
    image_path: Path
    encoder_deg: float
    model: CameraModel
    calibration_id: str = "drawn"
    source: str = "calibrated"
    warnings: list = field(default_factory=list)


def _project(model: CameraModel, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pc = model.pose.to_camera(np.atleast_2d(p))
    i = model.intrinsics
    return np.stack([i.fx * pc[:, 0] / pc[:, 2] + i.cx, i.fy * pc[:, 1] / pc[:, 2] + i.cy], 1), pc[:, 2]


def _draw(model: CameraModel) -> np.ndarray:
    """One view, drawn at 4x and averaged down (anti-aliased edges, as a camera gives)."""
    s = 4
    im = np.full((H * s, W * s, 3), 3, np.uint8)
    a = np.linspace(0, 2 * np.pi, 120, endpoint=False)
    for radius, colour in ((150.0, (21, 21, 22)), (110.0, (60, 60, 60)), (108.0, (21, 21, 22))):
        ring = np.stack([radius * np.cos(a), np.zeros_like(a), radius * np.sin(a)], 1)
        uv, _ = _project(model, ring)
        cv2.fillPoly(im, [np.round(uv * s).astype(np.int32)], colour)
    for p0, p1, r, colour in (STEM, NEEDLE):
        for t0 in np.linspace(0.0, 1.0, 40, endpoint=False):
            q0, q1 = p0 + t0 * (p1 - p0), p0 + (t0 + 1 / 40) * (p1 - p0)
            uv, z = _project(model, np.stack([q0, q1]))
            width = max(1, int(round(2 * r * F / z.mean() * s)))
            cv2.line(im, tuple(np.round(uv[0] * s).astype(int)), tuple(np.round(uv[1] * s).astype(int)), colour, width)
    return cv2.resize(im, (W, H), interpolation=cv2.INTER_AREA)


@pytest.fixture(scope="module")
def views(tmp_path_factory):
    out = tmp_path_factory.mktemp("thin")
    intr = Intrinsics(W, H, F, F, (W - 1) / 2, (H - 1) / 2, (0.0,) * 5)
    cams = {"front": Pose.look_at((0.0, 120.0, -700.0), (0.0, 60.0, 0.0)),
            "oblique": Pose.look_at((0.0, 520.0, -520.0), (0.0, 50.0, 0.0))}
    vs = []
    for name, pose in cams.items():
        for k in range(18):
            model = CameraModel(intr, pose.compose_turntable(20.0 * k))
            path = out / f"{name}_{k:03d}.png"
            cv2.imwrite(str(path), _draw(model)[:, :, ::-1])
            vs.append(View(name, k, path, 20.0 * k, model))
    return vs


def _near_segment(pts: np.ndarray, seg) -> np.ndarray:
    p0, p1, r, _ = seg
    d = p1 - p0
    t = np.clip((pts - p0) @ d / (d @ d), 0.0, 1.0)
    return np.linalg.norm(pts - (p0 + t[:, None] * d), axis=1)


def test_a_shaded_needle_survives_and_the_platter_stays_out(views):
    cloud = dense_cloud(views, PARAMS)
    dn = _near_segment(cloud.points, NEEDLE)
    ds = _near_segment(cloud.points, STEM)
    on_needle = (dn < 1.5) & (ds > 4.0)
    assert on_needle.sum() >= 25  # about 40 mm of needle away from the stem
    far = (dn > 3.0) & (ds > 4.0)
    assert far.sum() <= 0.02 * len(cloud.points)  # no platter, no ring, nothing else
    assert (cloud.points[:, 1] > 0.5).all()
    # the stem keeps about its width, 4 mm (20-50 mm up): here a pixel is 0.8 mm, and the
    # drawn edges are not the renderer's, so only roughly
    sl = cloud.points[(cloud.points[:, 1] > 20) & (cloud.points[:, 1] < 50) & (ds < 4.0)]
    width = 2 * np.median(np.hypot(sl[:, 0], sl[:, 2]))
    assert 3.6 < width < 5.0  # the simulator's scans pin the width down (docs/reconstruction.md)


def test_with_the_seeds_background_box_the_needle_is_carved_away(views):
    old = dataclasses.replace(PARAMS, background_max_rgb=SEED_BACKGROUND_MAX, platter_radius_mm=0.0)
    cloud = dense_cloud(views, old)
    dn = _near_segment(cloud.points, NEEDLE)
    ds = _near_segment(cloud.points, STEM)
    assert ((dn < 1.5) & (ds > 4.0)).sum() < 5
