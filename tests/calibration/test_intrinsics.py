"""Zhang solve on synthetic corners (cv2-free truth: station.camera_model projection).

Poses come from the simulated technician with rng seeds 101.. (tuning used seeds 0-7).
"""

from __future__ import annotations

import numpy as np
import pytest

from station.calibration.corners import Detection
from station.calibration.errors import CameraMoved, CalibrationRejected, NotEnoughPoses
from station.calibration.intrinsics import IntrinsicsLimits, solve_intrinsics
from firmware_sim.technician import technician_poses
from station.calibration.turntable_axis import board_corners_object
from station.camera_model import Intrinsics

W, H = 640, 458
TRUE = Intrinsics.from_lens(W, H, 16.0, 10.02, (-0.28, 0.12, 0.0004, -0.0003, 0.0), (2.0, -1.5))
NOMINAL = Intrinsics.from_lens(W, H, 16.0, 10.02)
OBJ = board_corners_object((12, 9), 9.0)


def _dets(n: int, seed: int, noise: float = 0.05, intr: Intrinsics = TRUE) -> list[Detection]:
    rng = np.random.default_rng(seed)
    out = []
    for i, hp in enumerate(technician_poses(intr, OBJ, n, rng, board_outline_mm=(117.0, 90.0))):
        uv = intr.project_camera_points(hp.pose.to_camera(OBJ)) + rng.normal(0, noise, (len(OBJ), 2))
        out.append(Detection(uv, (11, 8), (W, H), 1.0, f"img{i:02d}"))
    return out


def test_recovers_true_camera_from_noisy_corners():
    res = solve_intrinsics(_dets(20, 101), OBJ, NOMINAL, IntrinsicsLimits(min_images=10))
    I = res.intrinsics
    assert abs(I.fx / TRUE.fx - 1) < 0.005 and abs(I.fy / TRUE.fy - 1) < 0.005
    assert np.hypot(I.cx - TRUE.cx, I.cy - TRUE.cy) < 2.0
    assert abs(I.dist[0] - TRUE.dist[0]) < 0.02
    assert res.rms_px < 0.1 and not res.outliers
    assert len(res.per_image_rms) == 20


def test_the_model_is_chosen_and_named_and_order_does_not_matter():
    dets = _dets(20, 108)
    res = solve_intrinsics(dets, OBJ, NOMINAL, IntrinsicsLimits(min_images=10))
    m = res.model
    assert m["name"].startswith("focal+k1") and not m["forced"]  # the lens has k1 = -0.28
    assert "k1 freed" in m["why"] and m["candidates"][0]["model"] == "focal"
    assert m["std_px"]["k1"] < 1.0 and set(m["freed"]) >= {"fx", "fy", "k1"}
    shuffled = [dets[i] for i in np.random.default_rng(1).permutation(len(dets))]
    again = solve_intrinsics(shuffled, OBJ, NOMINAL, IntrinsicsLimits(min_images=10))
    assert again.intrinsics == res.intrinsics and again.model["name"] == m["name"]


def test_the_station_file_can_force_the_model():
    res = solve_intrinsics(_dets(16, 109), OBJ, NOMINAL, IntrinsicsLimits(min_images=10, model="focal+k1+centre"))
    assert res.model["name"] == "focal+k1+centre" and res.model["forced"]
    assert res.intrinsics.dist[1:] == (0.0, 0.0, 0.0, 0.0) and "forced" in res.model["why"]
    with pytest.raises(ValueError, match="focal"):
        solve_intrinsics(_dets(16, 109), OBJ, NOMINAL, IntrinsicsLimits(min_images=10, model="k1+centre"))


def test_outlier_image_is_dropped_and_the_solve_repeated():
    dets = _dets(20, 102)
    dets[5].corners = dets[5].corners + np.random.default_rng(0).normal(0, 1.5, dets[5].corners.shape)
    res = solve_intrinsics(dets, OBJ, NOMINAL, IntrinsicsLimits(min_images=10))
    assert list(res.outliers) == ["img05"] and res.outliers["img05"] > 1.0
    assert "img05" not in res.per_image_rms and res.rms_px < res.first_rms_px
    assert abs(res.intrinsics.fx / TRUE.fx - 1) < 0.005


def test_lens_changed_midway_is_camera_moved():
    # half the images through a refocused lens (focal +3 %, centre shifted): each such view's
    # own focal length fits it far better than the camera fitted on the other views allows
    bumped = Intrinsics(W, H, TRUE.fx * 1.03, TRUE.fy * 1.03, TRUE.cx + 15, TRUE.cy - 10, TRUE.dist)
    dets = _dets(10, 103) + _dets(10, 104, intr=bumped)
    with pytest.raises(CameraMoved, match="move"):
        solve_intrinsics(dets, OBJ, NOMINAL, IntrinsicsLimits(min_images=10))


def test_too_few_poses():
    with pytest.raises(NotEnoughPoses, match="at least 15"):
        solve_intrinsics(_dets(6, 105), OBJ, NOMINAL, IntrinsicsLimits(min_images=15))


def test_focal_far_from_the_lens_is_refused():
    wrong_lens = Intrinsics.from_lens(W, H, 25.0, 10.02)  # the config says 25 mm, the lens is 16 mm
    with pytest.raises(CalibrationRejected, match="focal length .* from the .* lens and sensor"):
        solve_intrinsics(_dets(16, 106), OBJ, wrong_lens, IntrinsicsLimits(min_images=10))


def test_noisy_corners_over_the_rms_limit_are_refused():
    with pytest.raises(CalibrationRejected, match="RMS reprojection error"):
        solve_intrinsics(_dets(16, 107, noise=0.6), OBJ, NOMINAL, IntrinsicsLimits(min_images=10, max_rms_px=0.3,
                                                                                  outlier_factor=10.0))


def test_a_full_size_sensor_frees_what_its_binned_version_frees():
    """The determinability limit is an angle of view (1 px at 1280 px of width), so the same
    lens gets the same model on a 640 px binned sensor and on the full 3840 x 2748 one. On
    the full one the unmodelled k2 (a narrow field: not offered) is six times more pixels
    of misfit, and the centre's 1-sigma rose over 1 px: with a fixed 1 px the centre stayed
    at the image's middle, and the views then disagreed on the focal length."""
    big_w, big_h = 3840, 2748
    k = big_w / W
    true_big, nominal_big = TRUE.scaled(big_w, big_h), NOMINAL.scaled(big_w, big_h)  # the same lens
    small = solve_intrinsics(_dets(16, 111), OBJ, NOMINAL, IntrinsicsLimits(min_images=10))
    rng = np.random.default_rng(111)
    dets = []
    for i, hp in enumerate(technician_poses(true_big, OBJ, 16, rng, board_outline_mm=(117.0, 90.0))):
        uv = true_big.project_camera_points(hp.pose.to_camera(OBJ)) + rng.normal(0, 0.05, (len(OBJ), 2))
        dets.append(Detection(uv, (11, 8), (big_w, big_h), 1.0, f"big{i:02d}"))
    big = solve_intrinsics(dets, OBJ, nominal_big, IntrinsicsLimits(min_images=10))
    assert "centre" in small.model["name"], small.model["why"]
    assert big.model["name"] == small.model["name"], big.model["why"]
    centre = next(c for c in big.model["candidates"] if c["model"] == "focal+k1+centre")
    assert centre["taken"] and centre["std_px"]["cx"] > 1.0  # over a fixed 1 px: the scaled limit frees it
    I = big.intrinsics
    assert np.hypot(I.cx - true_big.cx, I.cy - true_big.cy) < 3 * big.model["std_px"]["cx"]
