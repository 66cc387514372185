"""Axis fit on synthetic views: a board standing on the platter, turned about the true
axis, projected by the true camera (station.camera_model), with corner noise.
Seeds 201.. (not used while tuning)."""

from __future__ import annotations

import numpy as np
import pytest

from station.calibration.errors import CameraMoved, CalibrationRejected, NotEnoughPoses
from station.calibration.routines import axis_error
from station.calibration.turntable_axis import (AxisLimits, board_body_corners, board_corners_object,
                                                fit_axis, rot)
from station.camera_model import CameraModel, Intrinsics, Pose, rotation_y

INTR = Intrinsics.from_lens(640, 458, 16.0, 10.02, (-0.2, 0.05, 0, 0, 0), (2.0, -1.0))
SQUARES, SQ, MARGIN = (12, 9), 9.0, 4.5
OBJ = board_corners_object(SQUARES, SQ)
BODY = board_body_corners(SQUARES, SQ, MARGIN, 2.0)
NOMINAL = Pose.look_at((0.0, 170.0, -1150.0), (0.0, 170.0, 0.0))
# board -> plant: upright, facing -z, 40 mm in front of the axis, lower edge on the platter
BOARD = Pose(np.eye(3), np.array([-(SQUARES[0] * SQ) / 2, MARGIN, -40.0]))


def _views(true_pose: Pose, angles, seed: int, noise=0.05, moved_after=None, moved: Pose | None = None):
    rng = np.random.default_rng(seed)
    pts_plant = OBJ @ BOARD.R.T + BOARD.t
    out = []
    for i, a in enumerate(angles):
        cam = moved if (moved_after is not None and i >= moved_after) else true_pose
        pw = pts_plant @ rotation_y(a).T  # the table turns the board by +a about +y
        uv = CameraModel(INTR, cam).project(pw) + rng.normal(0, noise, (len(OBJ), 2))
        out.append((float(a), uv))
    return out


def _true_pose(seed: int) -> Pose:
    rng = np.random.default_rng(seed)
    c = NOMINAL.center + rng.uniform(-3, 3, 3)
    R = rot(rng.normal(size=3) / 3 ** 0.5, rng.uniform(-0.4, 0.4)) @ NOMINAL.R
    return Pose(R, -R @ c)


ANGLES = list(range(-60, 61, 15))


def test_axis_and_origin_recovered():
    true = _true_pose(201)
    fit = fit_axis("front", INTR, OBJ, _views(true, ANGLES, 202), BODY, NOMINAL)
    err = axis_error(fit, true)
    assert err["axis_angle_err_deg"] < 0.2
    assert err["axis_pos_err_mm"] < 1.0 and err["platter_height_err_mm"] < 1.0
    assert abs(err["azimuth_err_deg"]) < 0.2
    assert fit.rms_px < 0.1
    # the pose at any encoder angle reprojects the turned board where the camera saw it
    a = 30.0
    plant = OBJ @ BOARD.R.T + BOARD.t
    uv_true = CameraModel(INTR, true).project(plant @ rotation_y(a).T)  # the turned board, station frame
    uv_est = CameraModel(INTR, fit.pose_at_zero.compose_turntable(a)).project(plant)  # plant frame
    assert np.abs(uv_est - uv_true).max() < 0.3


@pytest.mark.parametrize("turn_deg, shift_mm, limits", [
    (1.0, 5.0, AxisLimits()),  # a knock a technician must hear about, default limits
    (0.3, 2.0, AxisLimits(moved_px=0.2)),  # a small one, with limits set to this camera's 0.05 px noise
])
def test_camera_moved_during_the_run(turn_deg, shift_mm, limits):
    true = _true_pose(203)
    bumped = Pose(rot([0, 1, 0], turn_deg) @ true.R, true.t + np.array([shift_mm, 0, 0]))
    with pytest.raises(CameraMoved, match="one circle"):
        fit_axis("front", INTR, OBJ, _views(true, ANGLES, 204, moved_after=5, moved=bumped), BODY, NOMINAL, limits)


def test_one_bad_view_is_dropped_and_reported_and_order_does_not_matter():
    true = _true_pose(211)
    views = _views(true, ANGLES, 212)
    a, uv = views[3]
    views[3] = (a, uv + np.array([1.5, -1.0]) * np.linspace(0, 1, len(uv))[:, None])  # a smeared detection
    fit = fit_axis("front", INTR, OBJ, views, BODY, NOMINAL)
    assert list(fit.dropped) == [f"{a:g}"] and "one circle" in fit.dropped[f"{a:g}"]
    assert a not in fit.angles_deg and len(fit.angles_deg) == len(ANGLES) - 1
    err = axis_error(fit, true)
    assert err["axis_angle_err_deg"] < 0.2 and err["axis_pos_err_mm"] < 1.0
    shuffled = [views[i] for i in np.random.default_rng(5).permutation(len(views))]
    again = fit_axis("front", INTR, OBJ, shuffled, BODY, NOMINAL)
    assert np.array_equal(again.axis_dir, fit.axis_dir) and np.array_equal(again.axis_point, fit.axis_point)


def test_a_clockwise_table_is_a_setting():
    true = _true_pose(213)
    views = [(-a, uv) for a, uv in _views(true, ANGLES, 214)]  # the encoder counts up as the table turns cw
    fit = fit_axis("front", INTR, OBJ, views, BODY, NOMINAL, AxisLimits(direction="cw"))
    err = axis_error(fit, true)
    assert err["axis_angle_err_deg"] < 0.2 and err["axis_pos_err_mm"] < 1.0
    assert fit.to_dict()["direction"] == "cw" and fit.to_dict()["angle_sign"] == -1.0


def test_axis_far_from_config_is_refused():
    true = _true_pose(205)
    lim = AxisLimits(axis_position_mm=(40.0, 0.0), axis_tolerance_mm=15.0)
    with pytest.raises(CalibrationRejected, match="from where the station config puts the turntable"):
        fit_axis("front", INTR, OBJ, _views(true, ANGLES, 206), BODY, NOMINAL, lim)


def test_table_turning_the_wrong_way_is_refused():
    true = _true_pose(207)
    views = [(-a, uv) for a, uv in _views(true, ANGLES, 208)]  # encoder counts the other way
    with pytest.raises(CalibrationRejected, match="turned clockwise .* set turntable.direction to cw"):
        fit_axis("front", INTR, OBJ, views, BODY, NOMINAL)


def test_too_few_angles():
    true = _true_pose(209)
    with pytest.raises(NotEnoughPoses, match="table angles"):
        fit_axis("front", INTR, OBJ, _views(true, [0, 10, 20], 210), BODY, NOMINAL)
