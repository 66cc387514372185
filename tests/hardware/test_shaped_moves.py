"""MOVE_SHAPED and the shaper table over the real stack (pymodbus client -> link -> simulated controller)."""

from __future__ import annotations

import pytest

from firmware_sim.motion import ShapedMove
from firmware_sim.world.sway import SwayModel
from station.hardware import registers as R
from station.hardware.protocols import TurntableFault
from station.hardware.turntable import ModbusTurntable
from station.shaping import shaper


@pytest.fixture
def table(sim_turntable, vclock):
    tt = ModbusTurntable(sim_turntable.url, 1, timeout_s=0.3, retries=2, poll_interval_s=0.05, clock=vclock)
    yield tt
    tt.close()


def test_shaped_moves_reach_the_target_and_leave_no_sway(table, sim_turntable, vclock):
    sm = SwayModel(1.56, 0.053, 0.005)
    table.home()
    table.set_motion(45.0, 180.0)
    plain_at = table.move_by(5.0)
    segs = sim_turntable.motion.accel_segments()
    plain = sm.amplitude_mm(max(s[1] for s in segs), segs)
    vclock.advance(30.0)  # let it die out

    table.set_shaper(shaper("zv", 1.56, 0.053))
    assert sim_turntable._shaper and len(sim_turntable._shaper) == 2  # the table arrived intact
    at = table.move_by(5.0)
    assert at == pytest.approx(plain_at + 5.0, abs=0.01)
    cmds = [e.command for e in sim_turntable.wire_log if e.command]
    assert cmds[-1] == "MOVE_SHAPED"
    segs = [s for s in sim_turntable.motion.accel_segments() if s[0] > vclock.now() - 5]
    shaped = sm.amplitude_mm(max(s[1] for s in segs), sim_turntable.motion.accel_segments())
    assert shaped < 0.02 * plain  # measured on the simulated plant, not assumed

    table.set_shaper(None)  # back to plain moves
    table.move_by(5.0)
    assert [e.command for e in sim_turntable.wire_log if e.command][-1] == "MOVE_ABS"
    assert not isinstance(sim_turntable.motion._moves[-1], ShapedMove)


def test_bad_tables_and_old_firmware_are_refused(table, sim_turntable):
    table.home()
    with pytest.raises(R.ShaperTableError):
        table.set_shaper([(0.0, 0.5), (0.2, 0.2)])  # amplitudes sum to 0.7: never sent
    client = table._client
    rsp = client.write_registers(R.Holding.SHAPER_COUNT, [2, 0, 6000, 100, 3000, 0, 0, 0, 0], **R.unit_kwargs(1))
    assert rsp.isError() and rsp.exception_code == R.Exc.ILLEGAL_VALUE  # the controller checks too
    assert sim_turntable._shaper == ()
    table.firmware_version = 0x0100  # a controller of map 1.0
    with pytest.raises(TurntableFault, match="no shaped moves"):
        table.set_shaper(shaper("zv", 2.0, 0.05))
