"""Waiting out sway, measured on the simulated camera's frames of a swaying seedling."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from firmware_sim.camera import SimCamera
from firmware_sim.motion import MotionPlan
from firmware_sim.station import true_intrinsics
from firmware_sim.world.population import draw_spec
from firmware_sim.world.scene import StationWorld
from firmware_sim.world.seedling import build_seedling
from station.clock import VirtualClock
from station.config import load_station
from station.hardware.protocols import CameraSettings
from station.settle import MotionMeter, foreground_mask, wait_fixed, wait_settled

from pathlib import Path

STATION = Path(__file__).resolve().parents[1] / "profiles" / "station-sim.yaml"

FULL = (320, 229)  # the "full" resolution of these tests; settle frames at half of it
STEP = (5.0, 45.0, 180.0)


@pytest.fixture(scope="module")
def seedling():
    return build_seedling(draw_spec(0))  # a floppy one: f 1.6 Hz, damping 0.05


def _rig(seedling, settle_res=(160, 115)):
    st = load_station(STATION)
    cc = st.camera("front")
    clock = VirtualClock()
    motion = MotionPlan()
    world = StationWorld(seedling, motion, clock)
    cam = SimCamera("front", world, true_intrinsics(st, cc.name).scaled(*FULL), cc.nominal_pose(), clock,
                    frame_interval_s=0.05, seed=1)
    cam.open()
    cam.configure(CameraSettings(width=settle_res[0], height=settle_res[1]))
    px_per_mm = cam.native.fx / np.linalg.norm(cc.position_mm) * 1.0  # at FULL resolution, ~ at the axis
    return clock, motion, cam, px_per_mm


def _step(clock, motion):
    m = motion.plan(clock.now(), *STEP)
    clock.advance(m.duration)
    return m.t_end


def test_meter_reads_known_shifts_and_ignores_noise(seedling):
    clock, motion, cam, _ = _rig(seedling, FULL)
    a = cam.grab(1.0).image
    b = cam.grab(1.0).image  # same still scene, fresh sensor noise
    meter = MotionMeter()
    meter.feed(a)
    assert meter.feed(b) < 0.1
    for shift in (0.5, 1.5, 3.0):
        moved = cv2.warpAffine(a, np.float32([[1, 0, shift], [0, 1, 0]]), (a.shape[1], a.shape[0]),
                               flags=cv2.INTER_LINEAR)
        meter.reset()
        meter.feed(a)
        assert meter.feed(moved) == pytest.approx(shift, rel=0.15, abs=0.05)
    assert foreground_mask(np.zeros((8, 8, 3), np.uint8)).sum() == 0


def test_adaptive_settle_waits_until_the_swing_has_decayed(seedling):
    clock, motion, cam, px_per_mm = _rig(seedling, FULL)  # settle frames 320 wide, as the daemon's
    t_end = _step(clock, motion)
    sm = seedling.sway_model
    thr = 0.15  # px at 320 x 229 (0.6 px at the station's 1280 x 916)
    res = wait_settled(cam, clock, thr, 3, 0.05, 8.0, full_width=FULL[0])
    assert res.settled and res.warning is None and res.residual_motion_px < thr
    t_dec = t_end + res.settle_time_s

    # the swing's frame-to-frame motion envelope at the top of the stem, from the sway model
    segs = motion.accel_segments()

    def envelope_px(t):
        return sm.amplitude_mm(t, segs) * 2 * math.pi * sm.natural_freq_hz * 0.05 * px_per_mm

    assert envelope_px(t_end) > 3 * thr  # there was a real swing to wait out
    assert envelope_px(t_dec) < 2.0 * thr  # ... it had decayed when the wait ended
    t_quiet = t_end + next(dt for dt in np.arange(0, 8, 0.05) if envelope_px(t_end + dt) < 0.5 * thr)
    assert t_dec <= t_quiet + 1.0  # and the wait did not go on much longer than needed
    assert res.frames < 40  # sparse sampling while the swing is large


def test_max_wait_ends_in_a_warning_not_a_silent_capture(seedling):
    clock, motion, cam, _ = _rig(seedling)
    _step(clock, motion)
    t0 = clock.now()
    res = wait_settled(cam, clock, 0.3, 3, 0.05, 0.4, full_width=FULL[0])
    assert not res.settled
    assert "still moving" in res.warning and "captured anyway" in res.warning
    assert res.residual_motion_px > 0.3
    assert 0.4 <= clock.now() - t0 < 0.7
    assert res.meta()["settle_warning"] == res.warning


def test_abort_and_fixed_delay(seedling):
    clock, motion, cam, _ = _rig(seedling)
    _step(clock, motion)
    calls = []
    res = wait_settled(cam, clock, 0.3, 3, 0.05, 8.0, full_width=FULL[0],
                       should_abort=lambda: calls.append(1) or len(calls) >= 2)
    assert res.warning == "aborted" and not res.settled and res.frames == 4

    _step(clock, motion)
    t0 = clock.now()
    fixed = wait_fixed(clock, 1.5, cam, 0.15, full_width=FULL[0])
    assert fixed.mode == "fixed" and fixed.frames == 2
    assert 1.5 <= clock.now() - t0 <= 1.5 + 0.06  # the delay, plus the last frame's readout
    assert math.isfinite(fixed.residual_motion_px)
    assert fixed.settled == (fixed.residual_motion_px < 0.15) == (fixed.warning is None)
    _step(clock, motion)
    long = wait_fixed(clock, 9.0, cam, 0.15, full_width=FULL[0])
    assert long.settled and long.residual_motion_px < 0.15  # 9 s: the swing is gone
    blind = wait_fixed(clock, 0.5)
    assert blind.settle_time_s == pytest.approx(0.5) and math.isnan(blind.residual_motion_px)


# --- predictive settle -------------------------------------------------------------------

from station.settle import IDENTIFY_PERIODS, SwayEstimate, fit_sway, wait_predictive  # noqa: E402


def test_fit_recovers_a_damped_oscillation_from_uneven_samples():
    rng = np.random.default_rng(3)
    f, z = 3.2, 0.06
    w = 2 * math.pi * f
    t = np.sort(rng.uniform(0.0, 0.6, 45))
    x = 0.4 + np.exp(-z * w * t) * (0.8 * np.cos(w * math.sqrt(1 - z * z) * t) - 0.3 * np.sin(w * math.sqrt(1 - z * z) * t))
    d = np.stack([x, 0.2 * x], axis=1) + rng.normal(0, 0.01, (len(t), 2))
    fit = fit_sway((t, d))
    assert fit.freq_hz == pytest.approx(f, rel=0.02) and fit.damping_ratio == pytest.approx(z, abs=0.015)
    assert fit.amplitude_px == pytest.approx(math.hypot(0.8, 0.3) * math.hypot(1, 0.2), rel=0.05)
    # with the mode known, five samples of a later stretch give amplitude and phase
    late = (t > 0.3) & (t < 0.42)
    known = fit_sway((t[late], d[late]), SwayEstimate(f, z))
    assert known.amplitude_px == pytest.approx(fit.amplitude_px, rel=0.15)
    assert fit_sway((t[:3], d[:3])) is None  # too few samples to say anything


def _damped(f, z, amp, noise, span, n, seed):
    rng = np.random.default_rng(seed)
    w = 2 * math.pi * f
    t = np.sort(rng.uniform(0.0, span, n))
    x = 0.1 + amp * np.exp(-z * w * t) * np.cos(w * math.sqrt(1 - z * z) * t + 0.7)
    return t, np.stack([x, -0.5 * x], axis=1) + rng.normal(0, noise, (n, 2))


def test_identified_damping_is_the_data_s_when_clear_and_near_the_population_s_when_faint():
    """The refinement's prior on ζ (settle.DAMPING_PRIOR): a clear swing keeps its own
    damping, even far from the prior; one at the tracker's noise no longer comes out
    anywhere between 0.006 and 0.16 (the bench's seeds 17 and 15 before the prior)."""
    from station.settle import DAMPING_PRIOR

    clear = fit_sway(_damped(3.0, 0.15, 1.0, 0.005, 2.5 / 3.0, 80, 1))
    assert clear.damping_ratio == pytest.approx(0.15, abs=0.01) and clear.freq_hz == pytest.approx(3.0, rel=0.01)
    faint = [fit_sway(_damped(3.5, 0.057, 0.1, 0.05, 2.5 / 3.5, 36, s)) for s in range(8)]  # without: 0.04-0.24
    zs = [fit.damping_ratio for fit in faint]
    assert all(abs(z - DAMPING_PRIOR[0]) < DAMPING_PRIOR[1] for z in zs), zs
    assert all(fit.freq_hz == pytest.approx(3.5, rel=0.1) for fit in faint)


def _fast_rig(spec, frame_interval_s=0.01, size=(96, 69), exposure_us=5000.0):
    """Both cameras of the station, `size` settle frames of a 320 x 229 station, fast frames."""
    st = load_station(STATION)
    seedling = build_seedling(spec)
    clock = VirtualClock()
    motion = MotionPlan()
    world = StationWorld(seedling, motion, clock)
    cams = []
    for i, cc in enumerate(st.cameras):
        cam = SimCamera(cc.name, world, true_intrinsics(st, cc.name).scaled(*FULL), cc.nominal_pose(), clock,
                        frame_interval_s=frame_interval_s, seed=i, sub_instants=1)
        cam.open()
        cam.configure(CameraSettings(width=size[0], height=size[1], exposure_us=exposure_us,
                                     gain_db=20 * math.log10(20000.0 / exposure_us)))
        cams.append(cam)
    px_per_mm = cams[0].native.fx / np.linalg.norm(st.cameras[0].position_mm)
    return clock, motion, cams, seedling.sway_model, px_per_mm


def _swaying(f, zeta, gain):
    import dataclasses

    spec = draw_spec(0)
    return dataclasses.replace(spec, sway=dataclasses.replace(spec.sway, natural_freq_hz=f, damping_ratio=zeta,
                                                              gain_mm_per_deg_s2=gain))


def test_predictive_settle_identifies_the_sway_then_predicts_the_capture():
    clock, motion, cams, sm, px_per_mm = _fast_rig(_swaying(4.0, 0.1, 0.003))
    thr, interval = 0.3, 0.05

    def true_motion_px(t):  # the swing's frame-to-frame motion envelope, full-resolution px
        return sm.amplitude_mm(t, motion.accel_segments()) * sm.omega * interval * px_per_mm

    prior = None
    for step in range(2):
        t_end = _step(clock, motion)
        # (a species whose damping is about this seedling's 0.1: the prior is the profile's)
        res = wait_predictive(cams, clock, thr, interval, 8.0, [FULL[0]] * 2, prior=prior, margin=0.65,
                              damping_prior=(0.1, 0.02))
        assert res.settled and res.mode == "predictive" and res.warning is None
        assert res.fit.freq_hz == pytest.approx(4.0, rel=0.05)  # the truth of the sway model
        t_cap = t_end + res.settle_time_s
        t_true = t_end + math.log(true_motion_px(t_end) / thr) / sm.sigma
        assert true_motion_px(t_end) > 3 * thr  # there was a swing to wait out
        assert res.residual_motion_px <= 0.65 * thr + 1e-9  # the fitted envelope of the crown (the profile's margin)
        assert true_motion_px(t_cap) < 1.25 * thr  # the stem tip, which moves more than the crown
        if prior is not None:  # predicting: not much later than the physics allows
            # (the damping these 96 px frames identify over 2.5 periods comes out below the true
            # 0.1: the envelope is predicted to decay slower, and the capture is late, on the
            # safe side; the bench measures it over a batch, at its frames)
            assert t_cap < t_true + 0.8
        else:  # identifying watches at least IDENTIFY_PERIODS periods first
            assert t_end + IDENTIFY_PERIODS / 4.0 <= t_cap < t_end + 2.0
        if prior is None:
            identify_frames = res.frames
            prior = res.fit.estimate()
        else:
            assert res.frames < identify_frames  # identifying takes more frames than predicting
        assert res.meta()["sway_freq_hz"] == pytest.approx(res.fit.freq_hz, abs=1e-3)


def test_predictive_settle_warns_when_its_frames_are_too_slow_for_a_stiff_seedling():
    clock, motion, cams, sm, _ = _fast_rig(_swaying(11.0, 0.05, 0.0008), frame_interval_s=0.05, size=(80, 57))
    _step(clock, motion)
    res = wait_predictive(cams[:1], clock, 0.3, 0.05, 0.6, FULL[0])
    assert res.warning is not None and "alias" in res.warning and "20 Hz" in res.warning


def _ar1(rng, n, rho, sd):
    e = np.zeros(n)
    for i in range(1, n):
        e[i] = rho * e[i - 1] + rng.normal(0, sd)
    return e


def test_frame_to_frame_correlated_tracker_errors_weigh_the_damping_prior_more():
    """The tracker's errors follow the texture from frame to frame: its frames carry fewer
    independent samples than they number. The damping these frames identify (2.5 periods
    of a faint swing) stays near the species' prior; counted as white noise they would
    pull it away (identified 0.037-0.095 for true 0.054-0.069 on the bench's seedlings)."""
    from station.settle import _correlation_inflation, _linear_fit

    rng = np.random.default_rng(5)
    groups = [(np.arange(200.0), np.stack([rng.normal(0, 1, 200), rng.normal(0, 1, 200)], axis=1))]
    assert _correlation_inflation(groups, _linear_fit(groups, 0.01, 0.0)[2]) < 1.3  # white: ~1
    corr = [(np.arange(200.0), np.stack([_ar1(rng, 200, 0.8, 1.0), _ar1(rng, 200, 0.8, 1.0)], axis=1))]
    assert 5 < _correlation_inflation(corr, _linear_fit(corr, 0.001, 0.0)[2]) < 14  # (1 + 0.8) / (1 - 0.8) = 9

    prior = (0.058, 0.007)
    f, z, span, n = 3.5, 0.07, 2.5 / 3.5, 72
    w = 2 * math.pi * f
    errs = []
    for s in range(6):
        r = np.random.default_rng(10 + s)
        t = np.linspace(0, span, n)
        x = 0.2 * np.exp(-z * w * t) * np.cos(w * math.sqrt(1 - z * z) * t + 0.4)
        d = np.stack([x + _ar1(r, n, 0.85, 0.03), 0.3 * x + _ar1(r, n, 0.85, 0.03)], axis=1)
        errs.append(abs(fit_sway((t, d), damping_prior=prior).damping_ratio - z))
    assert max(errs) < 0.025, errs  # the data's own pull is not overcounted


def test_a_short_burst_leaves_the_amplitude_uncertain_and_the_capture_waits_for_it():
    """The capture decision takes the envelope's upper confidence bound: four frames over a
    tenth of a period pin the amplitude down far worse than frames over a whole period."""
    f, z = 3.0, 0.06
    w = 2 * math.pi * f
    known = SwayEstimate(f, z, rms_px=0.05)

    def swing(t):
        x = np.exp(-z * w * t) * 0.5 * np.cos(w * math.sqrt(1 - z * z) * t + 0.3)
        return np.stack([x, 0.1 * x], axis=1)

    burst = np.arange(4) * 0.01
    spread = np.arange(8) * (1 / f / 8)
    fb, fs = fit_sway((burst, swing(burst)), known), fit_sway((spread, swing(spread)), known)
    assert fb.amp_sd_unit[0] > 3 * fs.amp_sd_unit[0]
    debiased = math.sqrt(fs.amplitude_px**2 - 2 * 0.05**2 * fs.amp_var_unit[0])  # (two axes of noise)
    assert fs.amplitude_bound_px(0.05, 1.0) == pytest.approx(debiased + 0.05 * fs.amp_sd_unit[0])
    assert fb.amplitude_bound_px(0.0, 1.0) == pytest.approx(fb.amplitude_px)
    thr = 0.2
    assert fb.time_below(thr, 0.05, 0.05, 1.0) > fb.time_below(thr, 0.05) + 0.05  # waits for a surer fit


def test_the_fit_constants_are_profile_keys_and_bad_values_name_the_field(tmp_path):
    from station.config import ConfigError, load_profile

    shipped = load_profile(Path(__file__).resolve().parents[1] / "profiles" / "massoniana-1y.yaml").settle
    assert (shipped.damping_prior, shipped.damping_prior_sd) == (0.058, 0.007)  # the species' own
    assert shipped.fit_confidence == 1.0 and shipped.identify_periods == 2.5 and shipped.max_sway_hz == 15.0
    for key, value, msg in (("damping_prior", 0.9, "at most 0.7"), ("damping_prior_sd", 0, "at least 0.001"),
                            ("fit_confidence", -1, "at least 0.0"), ("identify_periods", 0.5, "at least 1.0")):
        p = tmp_path / f"{key}.yaml"
        p.write_text(f"profile:\n  name: a\n  species: massoniana\n  settle:\n    {key}: {value}\n")
        with pytest.raises(ConfigError, match=rf"profile\.settle\.{key}: expected {msg}"):
            load_profile(p)


def test_the_noise_s_bias_comes_off_the_amplitude_and_the_noise_is_pooled_over_views():
    """√(a² + b²) of noisy a, b is biased up: on a still crown it is mostly that bias, and
    the capture waited for it (stiff seedlings, 0.1-0.5 s a view where their swing was
    already far below the threshold). A clear swing keeps its amplitude."""
    f, z, noise = 3.0, 0.06, 0.1
    known = SwayEstimate(f, z, rms_px=noise)
    t = np.arange(12) * (1 / f / 12)
    raw, debiased = [], []
    for s in range(30):
        d = np.random.default_rng(s).normal(0, noise, (len(t), 2))  # a still crown: noise only
        fit = fit_sway((t, d), known)
        raw.append(fit.amplitude_px)
        debiased.append(fit.amplitude_bound_px(noise, 0.0))
    assert np.mean(debiased) < 0.6 * np.mean(raw)
    w = 2 * math.pi * f
    x = np.exp(-z * w * t) * np.cos(w * math.sqrt(1 - z * z) * t + 0.3)
    clear = fit_sway((t, np.stack([x, 0.2 * x], 1) + np.random.default_rng(1).normal(0, noise, (len(t), 2))), known)
    assert clear.amplitude_bound_px(noise, 0.0) == pytest.approx(clear.amplitude_px, rel=0.05)

    # pooling: each view's residuals, by their degrees of freedom
    ident = SwayEstimate(f, z, rms_px=0.05, noise_dof=100)
    assert clear.dof == 2 * len(t) - 6
    pooled = ident.pooled(clear)
    assert pooled.noise_dof == 100 + clear.dof
    assert pooled.rms_px == pytest.approx(math.sqrt((0.05**2 * 100 + clear.rss) / (100 + clear.dof)))
    assert pooled.rms_px > ident.rms_px  # (this view's noise, 0.1 px, is larger)
    assert pooled.freq_hz == f and pooled.damping_ratio == z

