"""Masks from the seed's background range, and views that load, undistort or are left out."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pytest

from station.camera_model import CameraModel, Intrinsics, Pose
from station.reconstruct.masks import (SEED_BACKGROUND_MAX, SEED_BACKGROUND_MIN, MaskError, background_colour,
                                      foreground_mask, platter_region)
from station.reconstruct.views import load_view, load_views


@dataclass
class View:
    camera: str
    view: int
    image_path: Path
    encoder_deg: float
    model: CameraModel
    calibration_id: str = "test"
    source: str = "calibrated"
    warnings: list = field(default_factory=list)


def test_seed_background_range_is_inclusive_per_channel():
    im = np.array([[[0, 0, 0], [40, 45, 50], [41, 45, 50], [40, 46, 50], [40, 45, 51], [200, 10, 10]]], np.uint8)
    seed = foreground_mask(im, SEED_BACKGROUND_MIN, SEED_BACKGROUND_MAX)
    assert seed.tolist() == [[False, False, True, True, True, True]]
    assert background_colour(im[0]).tolist() == [True, True, False, False, False, False]
    assert foreground_mask(im, (10, 10, 10), (255, 255, 255)).tolist() == [[True, False, False, False, False, False]]


def test_default_box_keeps_shaded_needles():
    """Shaded needles (dark green, under the seed's (40, 45, 50)) are foreground; the box's noise is not."""
    im = np.array([[[3, 4, 2], [8, 8, 8], [9, 5, 4], [13, 30, 11], [20, 38, 14], [30, 30, 30]]], np.uint8)
    assert foreground_mask(im).tolist() == [[False, False, True, True, True, True]]


def test_platter_grey_is_background_only_where_the_rays_meet_the_platter():
    # a camera 1 m in front of the axis, 200 mm up, looking at the platter's centre
    cam = CameraModel(Intrinsics(160, 120, 150.0, 150.0, 79.5, 59.5, (0.0,) * 5),
                      Pose.look_at((0.0, 200.0, -1000.0), (0.0, 0.0, 0.0)))
    region = platter_region(cam, 150.0, 12.0)
    u, v = cam.project(np.array([[0.0, 0.0, 0.0], [0.0, 300.0, 0.0]])).round().astype(int)
    assert region[u[1], u[0]] and not region[v[1], v[0]]  # the centre is on the platter, 300 mm above is not
    im = np.zeros((120, 160, 3), np.uint8)
    im[:, :] = (21, 21, 22)  # the platter's grey everywhere ...
    im[u[1], u[0] + 2] = (14, 30, 10)  # ... and a shaded needle in front of it
    m = foreground_mask(im, platter=region)
    assert not m[u[1], u[0]]  # grey on the platter: background
    assert m[u[1], u[0] + 2]  # green on the platter: foreground
    assert m[v[1], v[0]]  # the same grey above the platter (off its region): foreground
    assert foreground_mask(im)[u[1], u[0]]  # without the region, grey is not background


@pytest.mark.parametrize("bad", [np.zeros((4, 4), np.uint8), np.zeros((4, 4, 4), np.uint8)])
def test_mask_refuses_non_rgb(bad):
    with pytest.raises(MaskError, match="RGB"):
        foreground_mask(bad)


def test_mask_refuses_inverted_range():
    with pytest.raises(MaskError, match="min <= max"):
        foreground_mask(np.zeros((2, 2, 3), np.uint8), (50, 0, 0), (40, 45, 50))


def _camera(w=160, h=120, dist=(-0.3, 0.1, 0.001, -0.001, 0.0)):
    intr = Intrinsics(w, h, 150.0, 150.0, 79.5, 59.5, dist)
    return CameraModel(intr, Pose.look_at((0.0, 0.0, -500.0), (0.0, 0.0, 0.0)))


def test_undistorted_image_obeys_the_pinhole_model(tmp_path):
    cam = _camera()
    pts = np.array([[215.0, 150.0, 0.0], [-225.0, -160.0, 0.0], [0.0, 0.0, 0.0]])
    im = np.zeros((120, 160, 3), np.uint8)
    for uv in cam.project(pts):  # a bright dot where the real lens puts each point
        cv2.circle(im, (int(round(uv[0] * 16)), int(round(uv[1] * 16))), 40, (255, 255, 255), -1, cv2.LINE_AA, 4)
    path = tmp_path / "dots.png"
    cv2.imwrite(str(path), im)
    lv = load_view(View("front", 0, path, 0.0, cam))
    assert not any(lv.model.intrinsics.dist)
    mask = foreground_mask(lv.image).astype(np.uint8)
    n, lab, stats, cent = cv2.connectedComponentsWithStats(mask)
    ideal = lv.model.project(pts)
    got = cent[1:]
    for uv in ideal:
        assert np.min(np.linalg.norm(got - uv, axis=1)) < 0.35
    # and the distortion is large here: the distorted dots are pixels away from the ideal ones
    assert np.max(np.linalg.norm(cam.project(pts) - ideal, axis=1)) > 3.0


def test_missing_corrupt_and_wrong_size_views_are_left_out_with_reasons(tmp_path):
    cam = _camera(dist=(0.0,) * 5)
    good = tmp_path / "good.png"
    cv2.imwrite(str(good), np.full((120, 160, 3), 90, np.uint8))
    corrupt = tmp_path / "corrupt.png"
    corrupt.write_bytes(b"\x89PNG\r\n\x1a\n not really")
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((60, 80, 3), np.uint8))
    views = [View("front", 0, good, 0.0, cam), View("front", 1, tmp_path / "gone.png", 5.0, cam),
             View("front", 2, corrupt, 10.0, cam), View("oblique", 3, small, 15.0, cam)]
    ok, problems = load_views(views)
    assert [v.view for v in ok] == [0]
    assert ok[0].image.shape == (120, 160, 3) and ok[0].image.dtype == np.uint8
    reasons = {p["view"]: p["reason"] for p in problems}
    assert "missing" in reasons[1] and "gone.png" in reasons[1]
    assert "cannot decode" in reasons[2]
    assert "80x60" in reasons[3] and "160x120" in reasons[3]
    assert problems[2]["camera"] == "oblique"
