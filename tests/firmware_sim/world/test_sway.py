"""Sway: closed form against an ODE integration, and the behaviour the settle logic relies on."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from firmware_sim.motion import MotionPlan
from firmware_sim.world.seedling import build_seedling
from firmware_sim.world.spec import template
from firmware_sim.world.sway import SwayModel, derive_sway


def _steps(n=1, a_max=300.0, v_max=30.0, step=5.0, gap=1.5, t0=0.5):
    plan = MotionPlan()
    for i in range(n):
        plan.plan(t0 + i * gap, step, v_max, a_max)
    return plan.accel_segments()


def _ode(model: SwayModel, segs, t_end, t_eval):
    """Integrate x'' + 2ζω x' + ω² x = -ω² g α(t) piece by piece (forcing is piecewise constant)."""
    cuts = sorted({0.0, t_end, *[s[0] for s in segs], *[s[1] for s in segs]})
    cuts = [c for c in cuts if 0.0 <= c <= t_end]
    w, z, g = model.omega, model.damping_ratio, model.gain_mm_per_deg_s2
    y = np.zeros(2)
    ts, xs = [], []
    for a, b in zip(cuts[:-1], cuts[1:]):
        mid = 0.5 * (a + b)
        acc = sum(s[2] for s in segs if s[0] <= mid < s[1])
        te = t_eval[(t_eval >= a) & (t_eval < b)]
        sol = solve_ivp(lambda t, y: [y[1], -2 * z * w * y[1] - w * w * y[0] - w * w * g * acc], (a, b), y,
                        t_eval=te, rtol=1e-10, atol=1e-12, method="DOP853")
        ts.append(sol.t)
        xs.append(sol.y[0])
        y = solve_ivp(lambda t, y: [y[1], -2 * z * w * y[1] - w * w * y[0] - w * w * g * acc], (a, b), y,
                      rtol=1e-10, atol=1e-12, method="DOP853").y[:, -1]
    return np.concatenate(ts), np.concatenate(xs)


@pytest.mark.parametrize("n_steps", [1, 3])
def test_closed_form_matches_ode(n_steps):
    model = SwayModel(3.0, 0.05, 0.001, direction_deg=30.0)
    segs = _steps(n_steps)
    t_eval = np.linspace(0.0, 6.0, 1201)
    t, x_ode = _ode(model, segs, 6.0, t_eval)
    x = model.scalar_mm(t, segs)
    peak = np.abs(x_ode).max()
    assert peak > 0.1
    assert np.abs(x - x_ode).max() < 1e-6 * max(1.0, peak) + 1e-7
    # the velocity from the closed form is the derivative of its displacement
    xs, vs = model.state(t, segs)
    np.testing.assert_allclose(np.gradient(xs, t)[5:-5], vs[5:-5], atol=0.02 * np.abs(vs).max())


def test_zero_before_any_motion_and_without_motion():
    model = SwayModel(2.0, 0.04, 0.002)
    segs = _steps(1, t0=2.0)
    assert np.all(model.scalar_mm(np.linspace(0.0, 2.0, 50), segs) == 0.0)
    assert np.array_equal(model.displacement_mm(5.0, []), np.zeros(3))
    assert model.settle_time_s(0.01, []) == -np.inf


def test_direction_is_horizontal():
    model = SwayModel(2.0, 0.04, 0.002, direction_deg=60.0)
    d = model.displacement_mm(0.62, _steps(1))
    assert d[1] == 0.0 and np.linalg.norm(d) > 0
    assert np.degrees(np.arctan2(d[2], d[0])) % 180 == pytest.approx(60.0)


def test_large_after_step_then_below_threshold_after_settle_time():
    seedling = build_seedling(template("massoniana", seed=1))
    model = seedling.sway_model
    a_max = 600.0
    segs = _steps(1, a_max=a_max, v_max=60.0)
    t_end = max(s[1] for s in segs)
    static = model.gain_mm_per_deg_s2 * a_max
    after = np.linspace(t_end, t_end + 1.0 / model.natural_freq_hz, 400)
    assert np.abs(model.scalar_mm(after, segs)).max() > 0.3 * static
    thr = 0.02 * static
    t_settle = model.settle_time_s(thr, segs)
    assert t_settle > t_end
    late = np.linspace(t_settle, t_settle + 10.0, 4000)
    assert np.abs(model.scalar_mm(late, segs)).max() < thr
    # and the bound is tight: within two periods before it the swing still exceeds half the threshold
    before = np.linspace(t_settle - 2.0 / model.natural_freq_hz, t_settle, 400)
    assert np.abs(model.scalar_mm(before, segs)).max() > 0.5 * thr


def test_larger_acceleration_larger_sway():
    model = SwayModel(3.0, 0.05, 0.001)
    peaks = []
    for a_max in (100.0, 400.0, 1600.0):
        segs = _steps(1, a_max=a_max, v_max=40.0)
        peaks.append(np.abs(model.scalar_mm(np.linspace(0, 4, 4000), segs)).max())
    assert peaks[0] < peaks[1] < peaks[2]


def test_taller_plants_swing_more_and_slower_floppy_ones_ring_longer():
    def model(height=160.0, stiffness=800.0):
        s = template("massoniana", seed=1)
        s.stem.height_mm, s.stem.stiffness_mpa = height, stiffness
        s.needles.fascicles = int(height)  # a taller seedling carries more needles
        return derive_sway(s)

    short, tall = model(100.0), model(240.0)
    assert tall.natural_freq_hz < short.natural_freq_hz
    segs = _steps(1, a_max=500.0, v_max=50.0)
    t = np.linspace(0, 3, 3000)
    assert np.abs(tall.scalar_mm(t, segs)).max() > 2 * np.abs(short.scalar_mm(t, segs)).max()
    stiff, floppy = model(stiffness=3000.0), model(stiffness=200.0)
    assert floppy.settle_time_s(0.05, segs) > stiff.settle_time_s(0.05, segs) + 1.0
    assert floppy.settle_time_s(0.01, segs) - segs[-1][1] > 2.0  # rings for seconds


def test_spec_overrides_and_validation():
    s = template("millet", seed=0)
    s.sway.natural_freq_hz, s.sway.damping_ratio, s.sway.gain_mm_per_deg_s2, s.sway.direction_deg = 2.5, 0.1, 0.01, 45
    m = build_seedling(s).sway_model
    assert (m.natural_freq_hz, m.damping_ratio, m.gain_mm_per_deg_s2, m.direction_deg) == (2.5, 0.1, 0.01, 45.0)
    with pytest.raises(ValueError, match="damping_ratio"):
        SwayModel(2.0, 1.0, 0.01)
    with pytest.raises(ValueError, match="natural_freq_hz"):
        SwayModel(0.0, 0.1, 0.01)
