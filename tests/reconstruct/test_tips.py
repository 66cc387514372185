"""Tips thinner than the carving's test, grown upwards out of the hull (station.reconstruct.tips).

The scene is analytic: a body (vertical cylinder, r = 3 mm, y 0..20) with a needle on top
(r = 0.15 mm, y 20..30, standing off the body's axis), ray-cast into 2 x 24 pinhole views
on black. The needle is about one pixel wide, and its axis lies 0.35 mm from the nearest
centres of the 1 mm lattice, so the carving (centre test, 0.7 px) keeps the body only.
"""

from __future__ import annotations

import numpy as np
import pytest

from raycast import pixel_rays, vertical_cylinder_roots

from station.camera_model import CameraModel, Intrinsics, Pose
from station.reconstruct.carve import GridSpec, Silhouette, carve
from station.reconstruct.tips import TipParams, upward_tips

BODY_R, BODY_TOP = 3.0, 20.0
NEEDLE_XZ, NEEDLE_R, NEEDLE_TOP = (1.25, 0.25), 0.15, 30.0


def _mask(model: CameraModel, needle: bool) -> np.ndarray:
    i = model.intrinsics
    o, d = pixel_rays(model)
    hit = np.zeros(len(d), bool)
    parts = [((0.0, 0.0), BODY_R, 0.0, BODY_TOP)] + ([(NEEDLE_XZ, NEEDLE_R, BODY_TOP, NEEDLE_TOP)] if needle else [])
    for (cx, cz), r, y0, y1 in parts:
        ok, near, far = vertical_cylinder_roots(o, d, (cx, cz), r)
        for t in (near, far):  # the near and the far wall
            y = o[1] + t * d[:, 1]
            hit |= ok & (t > 0) & (y >= y0) & (y <= y1)
        if r == BODY_R:  # the body's flat top
            t = (y1 - o[1]) / np.where(np.abs(d[:, 1]) > 1e-12, d[:, 1], 1e-12)
            x, z = o[0] + t * d[:, 0] - cx, o[2] + t * d[:, 2] - cz
            hit |= (t > 0) & (x * x + z * z <= r * r)
    return hit.reshape(i.height, i.width)


def _scene(needle: bool, needle_missing_in: tuple[int, ...] = (), focal: float = 600.0):
    intr = Intrinsics(160, 256, focal, focal, 79.5, 127.5)
    sils = []
    for cam_y in (15.0, 80.0):  # a front ring and an oblique ring
        base = Pose.look_at((0.0, cam_y, -150.0), (0.0, 15.0, 0.0))
        for k in range(24):
            m = CameraModel(intr, base.compose_turntable(15.0 * k))
            sils.append(Silhouette.from_camera(m, _mask(m, needle and len(sils) not in needle_missing_in)))
    cr = carve(sils, GridSpec((-8.0, 0.5, -8.0), (8.0, 40.0, 8.0), 1.0), rule="centre", tolerance_px=0.7,
               allowed_misses=1)
    cloud = cr.centres(cr.surface()[0])  # the world frame is the pot frame here
    return sils, cr, cloud


@pytest.fixture(scope="module")
def with_needle():
    return _scene(True)


def test_the_needle_that_the_carving_cut_is_grown_back_to_its_tip(with_needle):
    sils, cr, cloud = with_needle
    assert cloud[:, 1].max() < BODY_TOP + 0.6  # the carving kept the body only
    pts, nearest, info = upward_tips(sils, np.eye(4), cloud, cr.cells, cr.voxel_mm)
    assert info["points"] == len(pts) > 0
    assert pts[:, 1].max() == pytest.approx(NEEDLE_TOP, abs=1.0)
    off_axis = np.hypot(pts[:, 0] - NEEDLE_XZ[0], pts[:, 2] - NEEDLE_XZ[1])
    assert off_axis.max() < 0.8  # the needle, not a fattened shell around it
    assert np.all(pts[:, 1] > cloud[:, 1].max())  # only above the cloud's top
    assert np.all((nearest >= 0) & (nearest < len(cloud)))
    assert info["top_after_mm"] == pytest.approx(pts[:, 1].max(), abs=1e-3)


@pytest.mark.parametrize("focal", [600.0, 150.0], ids=["4px-per-mm", "1px-per-mm"])
def test_a_plain_top_grows_nothing(focal):
    """With coarse pixels the relaxed test passes a skin several cells thick over the
    body's flat top; it is wider than any needle, so nothing of it grows."""
    sils, cr, cloud = _scene(False, focal=focal)
    pts, _, info = upward_tips(sils, np.eye(4), cloud, cr.cells, cr.voxel_mm)
    assert len(pts) == 0 and info["points"] == 0
    if focal < 600.0:
        skin, _, _ = upward_tips(sils, np.eye(4), cloud, cr.cells, cr.voxel_mm, TipParams(max_width_mm=100.0))
        assert len(skin) > 0  # what the width rule holds back


def test_views_that_miss_the_needle_are_outvoted_only_when_allowed():
    """A flat needle seen edge-on vanishes from a few masks: with no share allowed the
    growth stops at the body (one miss is always allowed, as the carving allows); with the default share (10 % of 48 views: 4) it reaches the tip."""
    sils, cr, cloud = _scene(True, needle_missing_in=(3, 20, 30))
    strict, _, _ = upward_tips(sils, np.eye(4), cloud, cr.cells, cr.voxel_mm, TipParams(miss_share=0.0))
    loose, _, _ = upward_tips(sils, np.eye(4), cloud, cr.cells, cr.voxel_mm)
    assert len(strict) == 0
    assert loose[:, 1].max() == pytest.approx(NEEDLE_TOP, abs=1.0)
