"""Dense reconstruction of a simulated seedling, scored against its true surfaces.

Small and coarse to stay fast (12 views per camera at 256 x 183, 1.5 mm voxels): the
figures the issue asks for come from the lead's full-size benchmark; this test checks
that the real stack (renderer -> PNG -> views -> masks -> carve -> snap -> colour) makes
a cloud on the plant, and that bad views and empty scenes are handled. Seed 11 was not
used to tune the parameters (seeds 3 and 5 were).
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from sim_views import render_views, score

from station.reconstruct.dense import DenseError, DenseParams, dense_cloud
from station.reconstruct.masks import SEED_BACKGROUND_MAX

# At 256 px a pixel is about 1.8 mm: the station's low black box (12, 12, 12) would widen
# every edge by ~0.6 mm here, so this coarse check of the stack masks with the seed's
# box, its snap and 0.4 px carving tolerance; the station's masks are checked in test_thin_dark.py and measured on
# full-size scans (docs/reconstruction.md).
PARAMS = DenseParams(voxel_mm=1.5, background_max_rgb=SEED_BACKGROUND_MAX, tolerance_px=0.4, snap_tolerance_px=0.4)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("dense")
    views, seedling, world = render_views(out, seed=11, size=(256, 183), views=12)
    return views, seedling, world


@pytest.fixture(scope="module")
def cloud(scene):
    views, _, _ = scene
    return dense_cloud(views, PARAMS)


def test_cloud_lies_on_the_true_surfaces(scene, cloud):
    _, seedling, world = scene
    assert cloud.points.shape[1] == 3 and cloud.points.dtype == np.float64
    assert cloud.colors.shape == cloud.points.shape and cloud.colors.dtype == np.uint8
    assert np.allclose(np.linalg.norm(cloud.normals, axis=1), 1.0, atol=1e-3)
    s = score(cloud.points, seedling, world.block, n_truth=200_000)
    assert s["median_dist_mm"] < 1.0
    assert s["stem_completeness_1mm"] > 0.25
    assert abs(s["height_rel_err"]) < 0.15
    assert s["leaf_mean_dist_mm"] < 1.5


def test_points_take_the_colour_of_what_they_are(scene, cloud):
    _, seedling, _ = scene
    p, c = cloud.points, cloud.colors.astype(float)
    top = p[:, 1] > seedling.rim_y_mm + 0.6 * (p[:, 1].max() - seedling.rim_y_mm)
    assert c[top, 1].mean() > c[top, 0].mean()  # needles: green over red
    assert cloud.info["counts"]["points"] == len(p)
    for k in ("masks", "carve", "surface", "snap", "colour", "total"):
        assert cloud.info["stages_s"][k] >= 0


def test_missing_and_corrupt_views_are_left_out_and_reported(scene, tmp_path):
    views, _, _ = scene
    bad = list(views)
    bad[3] = dataclasses.replace(bad[3], image_path=tmp_path / "gone.png")
    corrupt = tmp_path / "corrupt.png"
    corrupt.write_bytes(b"not a png")
    bad[15] = dataclasses.replace(bad[15], image_path=corrupt)
    res = dense_cloud(bad, dataclasses.replace(PARAMS, voxel_mm=3.0, snap=False))
    left = res.info["views_left_out"]
    assert res.info["views_used"] == len(views) - 2
    assert {(q["camera"], q["view"]) for q in left} == {(bad[3].camera, bad[3].view), (bad[15].camera, bad[15].view)}
    assert any("missing" in q["reason"] for q in left) and any("cannot decode" in q["reason"] for q in left)
    assert len(res.points) > 1000


def test_too_few_views_and_an_empty_scene_are_clear_errors(scene, tmp_path):
    views, _, _ = scene
    with pytest.raises(DenseError, match="only 3 of 3 views usable"):
        dense_cloud(views[:3], PARAMS)
    black = tmp_path / "black.png"
    cv2.imwrite(str(black), np.zeros((183, 256, 3), np.uint8))
    empty = [dataclasses.replace(v, image_path=black) for v in views]
    with pytest.raises(DenseError, match="empty scene"):
        dense_cloud(empty, PARAMS)
