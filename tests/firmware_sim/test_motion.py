"""Trapezoidal turntable kinematics: positions, limits, stops."""

import numpy as np
import pytest

from firmware_sim.motion import MotionPlan


def test_a_step_arrives_exactly_and_respects_limits():
    plan = MotionPlan()
    move = plan.plan(t0=10.0, delta_deg=5.0, v_max=45.0, a_max=180.0)
    assert plan.angle_at(9.0) == 0.0
    assert plan.angle_at(move.t_end + 0.01) == pytest.approx(5.0)
    ts = np.linspace(10.0, move.t_end, 400)
    angles = np.array([plan.angle_at(t) for t in ts])
    assert np.all(np.diff(angles) >= -1e-12)  # monotonic
    v = np.diff(angles) / np.diff(ts)
    assert v.max() <= 45.0 + 1e-6
    assert np.abs(np.diff(v) / np.diff(ts)[1:]).max() <= 180.0 * 1.05


def test_velocity_is_the_derivative_of_angle():
    plan = MotionPlan()
    plan.plan(0.0, 90.0, 30.0, 60.0)
    for t in (0.2, 1.0, 2.9, 3.3):
        num = (plan.angle_at(t + 1e-6) - plan.angle_at(t - 1e-6)) / 2e-6
        assert plan.velocity_at(t) == pytest.approx(num, rel=1e-4, abs=1e-6)


def test_accel_segments_integrate_to_zero_velocity():
    plan = MotionPlan()
    plan.plan(0.0, -20.0, 30.0, 60.0)
    dv = sum((b - a) * acc for a, b, acc in plan.accel_segments())
    assert dv == pytest.approx(0.0, abs=1e-9)


def test_controlled_stop_decelerates_and_estop_halts():
    plan = MotionPlan()
    plan.plan(0.0, 90.0, 30.0, 60.0)
    plan.stop_at(1.0, a_stop=60.0)  # at 1.0 s: 22.5 deg, 30 deg/s -> 7.5 deg to stop
    assert plan.angle_at(10.0) == pytest.approx(30.0)
    assert not plan.is_moving(1.6)
    plan.plan(20.0, 90.0, 30.0, 60.0)
    plan.stop_at(21.0)  # e-stop: standing at once
    assert plan.angle_at(30.0) == pytest.approx(30.0 + 22.5)
    assert not plan.is_moving(21.0 + 1e-9)
