"""ModbusTurntable against the simulated controller, over a pty link and socket://.

Table-driven like OctoPrint's comm tests: each row arms one fault on the running
simulator and says what the driver must do about it and what state must follow.
Everything goes through the real stack: pymodbus client -> serial port or TCP socket
-> link with the fault tap -> pymodbus RTU server -> simulated controller.
"""

from __future__ import annotations

import threading
import time

import pytest

from firmware_sim.faults import ALWAYS, Fault
from station.hardware import registers as R
from station.hardware.protocols import (HomingError, Lights, Turntable, TurntableCommError,
                                        TurntableFault)
from station.hardware.serial_url import SerialUrlError
from station.hardware.turntable import ModbusTurntable

TIMEOUT_S = 0.3  # generous: a loaded 2-core CI box can stall a thread for 150 ms
RETRIES = 2


def make_driver(url, clock, **kw) -> ModbusTurntable:
    args = dict(timeout_s=TIMEOUT_S, retries=RETRIES, poll_interval_s=0.05,
                arrival_tolerance_deg=0.05, move_timeout_s=10.0, max_correction_attempts=2,
                clock=clock)
    args.update(kw)
    return ModbusTurntable(url, 1, **args)


@pytest.fixture
def table(sim_turntable, vclock):
    tt = make_driver(sim_turntable.url, vclock)
    yield tt
    tt.close()


def commands(sim, name: str) -> list:
    return [e for e in sim.wire_log if e.command == name]


def test_implements_the_protocols(table):
    assert isinstance(table, Turntable) and isinstance(table, Lights)


def test_home_then_a_full_scan_of_steps(table, sim_turntable):
    table.home()
    st = table.status()
    assert st.homed and not st.fault and st.position_deg == 0.0
    assert sim_turntable.motion.angle_at(sim_turntable.clock.now()) == pytest.approx(360.0)
    for i in range(1, 13):
        pos = table.move_by(30.0)
        assert pos == pytest.approx(30.0 * i, abs=0.011)
    assert table.status().position_deg == pytest.approx(360.0, abs=0.011)
    assert table.firmware_version == R.FIRMWARE_VERSION


# --- the fault table ---------------------------------------------------------------

def _status(tt):
    tt.status()


def _move(tt):
    tt.move_by(5.0)


# fault, times, value, action, expected error (None = success), check(sim, table)
ROWS = [
    pytest.param(Fault.DROP_REPLY, 1, 0, _status, None,
                 lambda sim, tt: None, id="dropped-reply-retried"),
    pytest.param(Fault.DROP_REPLY, 1, 0, _move, None,
                 lambda sim, tt: [e.replay for e in commands(sim, "MOVE_ABS")] == [False, True],
                 id="dropped-ack-of-a-move-not-executed-twice"),
    pytest.param(Fault.CORRUPT_CRC, 1, 0, _status, None,
                 lambda sim, tt: None, id="crc-corrupted-once-retried"),
    pytest.param(Fault.CORRUPT_CRC, ALWAYS, 0, _status, TurntableCommError,
                 lambda sim, tt: sim.faults.applied(Fault.CORRUPT_CRC) == RETRIES + 1,
                 id="crc-corrupted-always"),
    pytest.param(Fault.SILENT, ALWAYS, 0, _status, TurntableCommError,
                 lambda sim, tt: sim.faults.applied(Fault.SILENT) == RETRIES + 1,
                 id="device-silent"),
    pytest.param(Fault.LATE_REPLY, 1, TIMEOUT_S / 3, _status, None,
                 lambda sim, tt: None, id="late-within-timeout"),
    pytest.param(Fault.LATE_REPLY, ALWAYS, TIMEOUT_S * (RETRIES + 1) + 0.3, _status,
                 TurntableCommError,
                 lambda sim, tt: True, id="late-beyond-timeout"),
    pytest.param(Fault.STALL, 1, 2.0, _move, TurntableFault,
                 lambda sim, tt: (tt.status().stalled and tt.status().fault_code == R.FaultCode.STALL
                                  and abs(tt.status().position_deg - 2.0) < 0.02),
                 id="stall-detected"),
    pytest.param(Fault.LOSE_STEPS, 1, 1.5, _move, None,
                 lambda sim, tt: (len(commands(sim, "MOVE_ABS")) == 2
                                  and abs(sim.encoder_deg() - 5.0) < 0.011),
                 id="lost-steps-corrected"),
    pytest.param(Fault.LOSE_STEPS, ALWAYS, 1.5, _move, TurntableFault,
                 lambda sim, tt: (len(commands(sim, "MOVE_ABS")) == 1 + tt.max_correction_attempts
                                  and not tt.status().fault),
                 id="lost-steps-persistent"),
    pytest.param(Fault.REFUSE_HOME, 1, 0, lambda tt: tt.home(), HomingError,
                 lambda sim, tt: (not tt.status().homed
                                  and tt.status().fault_code == R.FaultCode.HOMING_FAILED),
                 id="homing-refused"),
]


@pytest.mark.parametrize("fault,times,value,action,expected,check", ROWS)
def test_fault_table(table, sim_turntable, fault, times, value, action, expected, check):
    sim = sim_turntable
    table.home()
    sim.wire_log.clear()
    sim.faults.arm(fault, times=times, value=value)
    if expected is None:
        action(table)
    else:
        with pytest.raises(expected) as err:
            action(table)
        assert sim_turntable.url in str(err.value) and "unit 1" in str(err.value)
        if fault == Fault.LATE_REPLY:
            time.sleep(value)  # let the late replies land (the next request drains them)
    assert sim.faults.applied(fault) >= 1, "the armed fault never fired"
    sim.faults.clear()
    assert check(sim, table) is not False
    # the link itself recovers once the fault is gone
    assert table.status().homed == (fault != Fault.REFUSE_HOME)


def test_comm_error_names_register_and_retries(table, sim_turntable):
    table.status()
    sim_turntable.faults.arm(Fault.SILENT, times=ALWAYS)
    t0 = time.monotonic()
    with pytest.raises(TurntableCommError, match=r"STATUS@0x0000.*3 attempt\(s\)"):
        table.status()
    elapsed = time.monotonic() - t0
    assert (RETRIES + 1) * TIMEOUT_S * 0.9 < elapsed < (RETRIES + 1) * TIMEOUT_S + 1.0


def test_move_before_homing_is_refused(table):
    with pytest.raises(TurntableFault, match="not homed"):
        table.move_by(5.0)


def test_stall_latches_until_cleared_and_homed(table, sim_turntable):
    table.home()
    sim_turntable.faults.arm(Fault.STALL, value=1.0)
    with pytest.raises(TurntableFault, match="stalled"):
        table.move_by(10.0)
    with pytest.raises(TurntableFault, match="STALL is latched"):
        table.start_move_by(5.0)
    table.clear_fault()
    assert not table.status().fault
    assert table.move_by(4.0) == pytest.approx(5.0, abs=0.011)  # from where it stalled


def test_estop_mid_move_from_another_thread_halts_and_latches(table, sim_turntable):
    sim = sim_turntable
    table.home()
    outcome: dict = {}

    def mover():
        try:
            outcome["pos"] = table.move_by(180.0)
        except TurntableFault as e:
            outcome["error"] = e

    th = threading.Thread(target=mover)
    th.start()
    deadline = time.monotonic() + 5.0
    while sim.encoder_deg() < 20.0 and time.monotonic() < deadline:
        time.sleep(0.002)
    table.estop()
    halted_at = sim.encoder_deg()
    th.join(5.0)
    assert not th.is_alive()
    assert "error" in outcome and "ESTOP" in str(outcome["error"])
    now = sim.clock.now()
    assert not sim.motion.is_moving(now)
    assert 20.0 <= halted_at < 180.0
    assert sim.encoder_deg() == pytest.approx(halted_at, abs=0.011)  # halted, no coasting
    st = table.status()
    assert st.fault and st.fault_code == R.FaultCode.ESTOP and not st.homed
    with pytest.raises(TurntableFault, match="ESTOP is latched"):
        table.start_move_by(5.0)
    table.clear_fault()
    with pytest.raises(TurntableFault, match="not homed"):
        table.start_move_by(5.0)
    table.home()
    assert table.move_by(5.0) == pytest.approx(5.0, abs=0.011)


def test_estop_jumps_the_bus_queue(sim_turntable, vclock):
    """A slow reply holds the bus; a status poll queues behind it; then e-stop:
    the e-stop must reach the controller before the queued poll."""
    sim = sim_turntable
    tt = make_driver(sim.url, vclock, timeout_s=1.5)
    tt.status()
    sim.wire_log.clear()
    sim.faults.arm(Fault.LATE_REPLY, times=1, value=0.6)
    slow = threading.Thread(target=tt.status)
    queued = threading.Thread(target=tt.status)
    slow.start()
    deadline = time.monotonic() + 2.0
    while not sim.wire_log and time.monotonic() < deadline:
        time.sleep(0.005)  # the slow request has reached the controller: it holds the bus
    queued.start()
    time.sleep(0.05)
    tt.estop()
    slow.join(3)
    queued.join(3)
    tt.close()
    order = [(e.function, e.command) for e in sim.wire_log]
    assert order == [(4, None), (6, "ESTOP"), (4, None)], order


def test_lights_switch(table, sim_turntable):
    table.set_lights({0: True, 2: True})
    assert sim_turntable.lights == (True, False, True, False)
    table.set_lights({0: False, 3: True})
    assert sim_turntable.lights == (False, False, True, True)
    assert table.get_lights() == {0: False, 1: False, 2: True, 3: True}
    with pytest.raises(ValueError, match="channel 4"):
        table.set_lights({4: True})


def test_stop_decelerates_and_forgets_the_target(table, sim_turntable, vclock):
    table.home()
    table.set_motion(45.0, 90.0)
    target = table.start_move_by(180.0)
    vclock.advance(1.5)  # cruising at 45 deg/s by now
    table.stop()
    at_stop = sim_turntable.encoder_deg()
    vclock.advance(2.0)
    rest = sim_turntable.encoder_deg()
    # a 45 deg/s -> 0 ramp at 90 deg/s^2 covers 11.25 deg
    assert rest - at_stop == pytest.approx(11.25, abs=0.05)
    assert rest < target
    assert table.move_by(5.0) == pytest.approx(rest + 5.0, abs=0.011)


def test_set_motion_validates(table):
    with pytest.raises(ValueError, match="speed_dps"):
        table.set_motion(0.0, 90.0)
    table.home()
    with pytest.raises(TurntableFault, match="refused"):
        table.set_motion(500.0, 90.0)  # above the controller's 360 deg/s limit


def test_wrong_unit_id_is_a_comm_error(sim_turntable, vclock):
    tt = ModbusTurntable(sim_turntable.url, 7, timeout_s=TIMEOUT_S, retries=0, clock=vclock)
    with pytest.raises(TurntableCommError, match="unit 7"):
        tt.status()
    tt.close()


def test_bad_urls_and_absent_endpoints(vclock):
    with pytest.raises(SerialUrlError, match="port"):
        ModbusTurntable("socket://127.0.0.1:99999", 1, clock=vclock)
    tt = ModbusTurntable("socket://127.0.0.1:1", 1, timeout_s=0.1, retries=0, clock=vclock)
    with pytest.raises(TurntableCommError, match="cannot open"):
        tt.status()
    tt = ModbusTurntable("/dev/does-not-exist", 1, timeout_s=0.1, retries=0, clock=vclock)
    with pytest.raises(TurntableCommError, match="/dev/does-not-exist"):
        tt.status()


def test_reconnects_to_a_restarted_controller(vclock):
    from firmware_sim.turntable import SimTurntable

    first = SimTurntable(vclock)
    url = first.serve("socket")
    port = int(url.rsplit(":", 1)[1])
    tt = make_driver(url, vclock)
    tt.home()
    assert tt.status().homed
    first.close()
    second = SimTurntable(vclock)  # power-cycled: not homed, LAST_SEQ back to 0
    second.serve("socket", port=port)
    try:
        assert not tt.status().homed
        tt.home()
        assert tt.move_by(5.0) == pytest.approx(5.0, abs=0.011)
        assert [e.replay for e in second.wire_log if e.command == "MOVE_ABS"] == [False]
    finally:
        tt.close()
        second.close()
