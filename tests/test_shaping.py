"""Input shapers against the sway model's closed form, and shaped moves in the motion plan."""

from __future__ import annotations

import math

import pytest

from firmware_sim.motion import MotionPlan, ShapedMove
from firmware_sim.world.sway import SwayModel
from station.hardware import registers as R
from station.shaping import SHAPERS, duration_s, residual_ratio, shaper

STEP = (5.0, 45.0, 180.0)  # the profiles' 5 deg step


def _residual_after(sm: SwayModel, impulses) -> float:
    plan = MotionPlan()
    move = plan.plan(0.0, *STEP, impulses=impulses)
    return sm.amplitude_mm(move.t_end + 1e-9, plan.accel_segments())


@pytest.mark.parametrize("f,zeta", [(1.56, 0.053), (3.0, 0.063), (11.0, 0.056)])
@pytest.mark.parametrize("name", SHAPERS)
def test_shaper_cancels_the_sway_it_was_designed_for(name, f, zeta):
    sm = SwayModel(f, zeta, 0.01)
    plain = _residual_after(sm, ())
    assert plain > 0.01 * 0.3  # the plain step leaves a real swing
    shaped = _residual_after(sm, shaper(name, f, zeta))
    limit = 0.06 if name == "ei" else 0.01  # EI keeps a designed 5 % at its centre
    assert shaped < limit * plain + 1e-6
    assert residual_ratio(shaper(name, f, zeta), f, zeta) < limit


def test_frequency_error_costs_what_the_literature_says():
    f, z = 2.0, 0.05
    sm = SwayModel(f, z, 0.01)
    plain = _residual_after(sm, ())
    off = {n: _residual_after(sm, shaper(n, 1.1 * f, z)) / plain for n in SHAPERS}
    assert 0.08 < off["zv"] < 0.2  # ZV: ~16 % at 10 % off
    assert off["zvd"] < 0.04 and off["ei"] < 0.05  # the robust ones
    for n in SHAPERS:  # the closed form agrees with the simulated move
        assert residual_ratio(shaper(n, 1.1 * f, z), f, z) == pytest.approx(off[n], abs=0.02)


def test_a_shaped_move_arrives_within_the_plain_moves_limits():
    imp = shaper("zvd", 1.5, 0.05)
    plan = MotionPlan(10.0)
    move = plan.plan(2.0, *STEP, impulses=imp)
    plain = MotionPlan().plan(2.0, *STEP)
    assert isinstance(move, ShapedMove)
    assert move.duration == pytest.approx(plain.duration + duration_s(imp))
    ts = [2.0 + move.duration * k / 400 for k in range(401)]
    angles = [plan.angle_at(t) for t in ts]
    assert all(b >= a - 1e-12 for a, b in zip(angles, angles[1:]))  # never turns back
    assert plan.angle_at(move.t_end + 1) == pytest.approx(15.0)
    assert max(abs(plan.velocity_at(t)) for t in ts) <= 45.0 + 1e-9
    assert max(abs(s[2]) for s in move.accel_segments()) <= 180.0 + 1e-9
    assert plan.is_moving(move.t_end - 1e-3) and not plan.is_moving(move.t_end + 1e-6)
    plan.stop_at(2.0 + 0.5 * move.duration, 180.0)  # a stop cuts it like any move
    assert not plan.is_moving(move.t_end + 1.0)


def test_shaper_table_codec_and_what_the_controller_refuses():
    imp = shaper("zv", 1.56, 0.053)
    words = R.shaper_block(imp)
    assert len(words) == R.SHAPER_BLOCK_COUNT and words[0] == 2
    back = R.decode_shaper_block(words)
    assert sum(a for _, a in back) == pytest.approx(1.0)
    assert back[1][0] == pytest.approx(imp[1][0], abs=R.SHAPER_DELAY_S)
    assert R.shaper_block(None) == [0] * R.SHAPER_BLOCK_COUNT
    bad = {"sum": [2, 0, 5000, 3000, 4000, 0, 0, 0, 0], "first delay": [2, 10, 5000, 3000, 5000, 0, 0, 0, 0],
           "decreasing": [3, 0, 3000, 500, 4000, 400, 3000, 0, 0], "count": [5, 0, 10000, 0, 0, 0, 0, 0, 0]}
    for why, w in bad.items():
        with pytest.raises(R.ShaperTableError):
            R.decode_shaper_block(w)
    with pytest.raises(R.ShaperTableError):
        R.shaper_block([(0.0, 0.2)] * 5)
    with pytest.raises(ValueError, match="unknown shaper"):
        shaper("bang", 2.0, 0.05)
    assert math.isclose(sum(a for _, a in shaper("ei", 3.0, 0.1)), 1.0)


@pytest.mark.parametrize("f,zeta", [(1.56, 0.053), (11.0, 0.056)])
@pytest.mark.parametrize("name", SHAPERS)
def test_a_shaped_step_through_the_register_table_leaves_almost_no_swing_of_its_own(name, f, zeta):
    """The turntable gets the shaper as 0.1 ms / 1e-4 counts (MOVE_SHAPED's table): at the
    stiffest seedling's 11 Hz that quantisation must not spoil the cancellation. And the
    bench's measure of a shaped step is the swing the step itself starts: a swing the
    previous view left (a capture at the threshold leaves one) runs on through the move;
    counted in, it made well-tuned shaped steps look like 32-76 % of a plain one."""
    from station.bench.scan import _shaped_steps

    sm = SwayModel(f, zeta, 0.01)
    table = R.decode_shaper_block(R.shaper_block(shaper(name, f, zeta)))
    plan = MotionPlan()
    first = plan.plan(0.0, 30.0, 45.0, 180.0)  # a plain step: it swings, then the shaped one starts
    shaped = plan.plan(first.t_end + 0.05, 30.0, 45.0, 180.0, impulses=table)
    (own,) = _shaped_steps(plan, sm, 0.0)
    assert own < (0.06 if name == "ei" else 0.01)  # EI keeps a designed 5 %
    alone = MotionPlan()
    plain = alone.plan(0.0, 30.0, 45.0, 180.0)
    plain_swing = sm.amplitude_mm(plain.t_end, alone.accel_segments())
    carried = sm.amplitude_mm(shaped.t_end, plan.accel_segments())
    if f < 2:  # a floppy seedling: the first step's swing is still there at the shaped step's end
        assert carried > 0.3 * plain_swing
