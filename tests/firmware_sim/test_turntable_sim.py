"""The simulated turntable controller, spoken to with a plain pymodbus client.

These pin the wire contract of docs/turntable-modbus.md (addresses, exception codes,
sequence numbers, timing against the MotionPlan) independently of our driver, and
the pty link / fault tap underneath.
"""

from __future__ import annotations

import struct

import pytest
import serial
from pymodbus.client import ModbusSerialClient, ModbusTcpClient
from pymodbus.framer import FramerType

from firmware_sim.faults import ALWAYS, Fault, FaultMenu
from firmware_sim.pty_link import PtyLink, ReplySplitter, rtu_reply_length
from firmware_sim.turntable import SimTurntable
from station.hardware import registers as R
from station.hardware.serial_url import parse_serial_url

U = R.unit_kwargs(1)


@pytest.fixture
def client(sim_turntable):
    ep = parse_serial_url(sim_turntable.url)
    if ep.kind == "socket":
        c = ModbusTcpClient(ep.host, port=ep.port, framer=FramerType.RTU, timeout=1.0, retries=0)
    else:
        c = ModbusSerialClient(sim_turntable.url, framer=FramerType.RTU, timeout=1.0, retries=0)
    assert c.connect()
    yield c
    c.close()


def poll(c) -> R.PollBlock:
    return R.PollBlock.decode(c.read_input_registers(R.Input.STATUS, count=R.POLL_COUNT, **U).registers)


def command(c, code, seq, arg=0):
    return c.write_registers(R.Holding.CMD_CODE, R.command_block(code, seq, arg), **U)


def home(c, sim):
    assert not command(c, R.Command.HOME, 1).isError()
    sim.clock.advance(30.0)
    assert poll(c).status & R.StatusBit.HOMED


def test_registers_sit_at_their_documented_wire_addresses(client):
    """pymodbus 3.16's legacy datastore is 1-based; ours must not be shifted."""
    assert client.read_input_registers(8, count=1, **U).registers == [R.DEVICE_ID_MAGIC]
    assert client.read_input_registers(9, count=1, **U).registers == [R.FIRMWARE_VERSION]
    assert client.read_holding_registers(0, count=3, **U).registers == [4500, 18000, 9000]
    assert client.read_input_registers(10, count=1, **U).exception_code == R.Exc.ILLEGAL_ADDRESS
    assert client.read_holding_registers(3, count=1, **U).exception_code == R.Exc.ILLEGAL_ADDRESS
    assert client.write_coil(4, True, **U).exception_code == R.Exc.ILLEGAL_ADDRESS


def test_homing_takes_the_planned_time_and_zeroes_the_encoder(client, sim_turntable):
    sim = sim_turntable
    assert poll(client).position_counts == 0  # power-up: encoder 0, not homed
    t0 = sim.clock.now()
    command(client, R.Command.HOME, 1)
    st = poll(client)
    assert st.status & R.StatusBit.HOMING and st.status & R.StatusBit.MOVING
    assert not st.status & R.StatusBit.HOMED
    # 123.4 -> index at 360: 236.6 deg at 90 deg/s, ramps at 180 deg/s^2
    duration = 0.5 + (236.6 - 45.0) / 90.0 + 0.5
    sim.clock.advance(duration - 0.01)
    assert poll(client).status & R.StatusBit.HOMING
    sim.clock.advance(0.02)
    st = poll(client)
    assert st.status == R.StatusBit.HOMED and st.position_counts == 0
    assert sim.motion.angle_at(sim.clock.now()) == pytest.approx(360.0)
    assert sim.clock.now() - t0 == pytest.approx(duration, abs=0.011)


def test_move_follows_the_motion_plan_and_reports_velocity(client, sim_turntable):
    sim = sim_turntable
    home(client, sim)
    command(client, R.Command.MOVE_ABS, 2, 9000)
    t0 = sim.clock.now()
    # 90 deg at 45 deg/s, 180 deg/s^2: 0.25 s ramps, 1.75 s cruise
    sim.clock.advance(1.0)
    st = poll(client)
    assert st.velocity_counts == 4500 and st.target_counts == 9000
    assert st.position_counts == round(sim.motion.angle_at(t0 + 1.0) * 100 - 36000)
    sim.clock.advance(1.24)
    assert poll(client).status & R.StatusBit.MOVING
    sim.clock.advance(0.02)
    st = poll(client)
    assert not st.status & R.StatusBit.MOVING and st.position_counts == 9000
    command(client, R.Command.MOVE_REL, 3, -1000)
    sim.clock.advance(5.0)
    assert poll(client).position_counts == 8000


def test_a_resent_command_is_acknowledged_not_repeated(client, sim_turntable):
    sim = sim_turntable
    home(client, sim)
    assert not command(client, R.Command.MOVE_REL, 7, 500).isError()
    assert not command(client, R.Command.MOVE_REL, 7, 500).isError()  # same SEQ: a re-send
    sim.clock.advance(5.0)
    st = poll(client)
    assert st.position_counts == 500 and st.last_seq == 7
    assert [e.replay for e in sim.wire_log if e.command == "MOVE_REL"] == [False, True]
    command(client, R.Command.MOVE_REL, 8, 500)  # a new SEQ runs
    sim.clock.advance(5.0)
    assert poll(client).position_counts == 1000


# state set-up, request, expected exception code
REFUSALS = [
    pytest.param("unhomed", (R.Command.MOVE_ABS, 100), R.Exc.REFUSED, id="move-unhomed"),
    pytest.param("homing", (R.Command.MOVE_ABS, 100), R.Exc.BUSY, id="move-while-homing"),
    pytest.param("estop", (R.Command.MOVE_REL, 100), R.Exc.REFUSED, id="move-estop-latched"),
    pytest.param("homed", (99, 0), R.Exc.ILLEGAL_VALUE, id="unknown-command"),
]


@pytest.mark.parametrize("state,request_,exc", REFUSALS)
def test_refused_commands_answer_exceptions(client, sim_turntable, state, request_, exc):
    if state in ("homed", "estop"):
        home(client, sim_turntable)
    if state == "homing":
        command(client, R.Command.HOME, 1)
    if state == "estop":
        client.write_register(R.Holding.CMD_CODE, R.Command.ESTOP, **U)
    code, arg = request_
    rsp = client.write_registers(R.Holding.CMD_CODE, [code, 50, *R.split_int32(arg)], **U)
    assert rsp.isError() and rsp.exception_code == exc
    assert poll(client).last_seq != 50  # a refused command does not consume its SEQ


def test_moves_need_the_full_block_but_stops_do_not(client, sim_turntable):
    home(client, sim_turntable)
    rsp = client.write_register(R.Holding.CMD_CODE, R.Command.MOVE_ABS, **U)
    assert rsp.exception_code == R.Exc.ILLEGAL_VALUE
    assert not client.write_register(R.Holding.CMD_CODE, R.Command.STOP, **U).isError()


def test_stop_ramps_down_estop_halts_and_latches(client, sim_turntable):
    sim = sim_turntable
    home(client, sim)
    command(client, R.Command.MOVE_ABS, 2, 36000)
    sim.clock.advance(2.0)
    client.write_register(R.Holding.CMD_CODE, R.Command.STOP, **U)
    at_stop = poll(client).position_counts
    sim.clock.advance(1.0)
    st = poll(client)
    assert st.position_counts - at_stop == pytest.approx(562.5, abs=1)  # 45^2 / (2*180) deg
    assert st.target_counts == st.position_counts and st.status == R.StatusBit.HOMED
    command(client, R.Command.MOVE_ABS, 3, 36000)
    sim.clock.advance(1.0)
    client.write_register(R.Holding.CMD_CODE, R.Command.ESTOP, **U)
    at_estop = poll(client).position_counts
    sim.clock.advance(1.0)
    st = poll(client)
    assert st.position_counts == at_estop  # no coasting
    assert st.status == R.StatusBit.FAULT | R.StatusBit.ESTOP
    assert st.fault_code == R.FaultCode.ESTOP
    command(client, R.Command.HOME, 4)  # homing clears the latch
    sim.clock.advance(30.0)
    assert poll(client).status == R.StatusBit.HOMED


def test_parameters_are_validated(client):
    assert client.write_registers(R.Holding.SPEED, [0, 100], **U).exception_code == R.Exc.ILLEGAL_VALUE
    assert not client.write_registers(R.Holding.SPEED, [6000, 12000], **U).isError()
    assert client.read_holding_registers(R.Holding.SPEED, count=2, **U).registers == [6000, 12000]


def test_lights_follow_the_coils(client, sim_turntable):
    client.write_coils(0, [True, False, True, True], **U)
    assert sim_turntable.lights == (True, False, True, True)
    client.write_coil(2, False, **U)
    assert sim_turntable.lights == (True, False, False, True)
    assert client.read_coils(0, count=4, **U).bits[:4] == [True, False, False, True]


def test_wire_log_records_requests_in_order(client, sim_turntable):
    sim_turntable.wire_log.clear()
    poll(client)
    client.write_register(R.Holding.CMD_CODE, R.Command.STOP, **U)
    client.write_coil(1, True, **U)
    log = list(sim_turntable.wire_log)
    assert [(e.function, e.address, e.command) for e in log] == [
        (4, 0, None), (6, R.Holding.CMD_CODE, "STOP"), (5, 1, None)]
    assert log[0].wall_s <= log[1].wall_s <= log[2].wall_s


# --- the link and the fault tap ----------------------------------------------------

def _crc16(data: bytes) -> int:
    crc = 0xFFFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


def _frame(body: bytes) -> bytes:
    return body + struct.pack("<H", _crc16(body))


@pytest.mark.parametrize("frame,length", [
    (_frame(bytes([1, 4, 4, 0, 1, 0, 2])), 9),
    (_frame(bytes([1, 0x84, 2])), 5),
    (_frame(bytes([1, 16, 0, 16, 0, 4])), 8),
    (_frame(bytes([1, 1, 1, 0x05])), 6),
])
def test_rtu_reply_length(frame, length):
    assert rtu_reply_length(frame) == length == len(frame)
    assert rtu_reply_length(frame[:-1]) is None
    assert rtu_reply_length(b"\x01\x63\x00garbage") == 10  # unknown function: pass it all


def test_splitter_rejoins_chunks_into_frames():
    a, b = _frame(bytes([1, 4, 2, 0, 7])), _frame(bytes([1, 6, 0, 16, 0, 4]))
    sp = ReplySplitter()
    stream = a + b
    out = []
    for i in range(0, len(stream), 3):
        out += sp.feed(stream[i:i + 3])
    assert out == [a, b]


def test_fault_tap_drops_corrupts_and_silences():
    menu = FaultMenu()
    good = _frame(bytes([1, 4, 2, 0, 7]))
    assert menu.on_reply(good) == (good, 0.0)
    menu.arm(Fault.CORRUPT_CRC)
    bad, _ = menu.on_reply(good)
    assert bad[:-2] == good[:-2] and _crc16(bad[:-2]) != struct.unpack("<H", bad[-2:])[0]
    assert menu.on_reply(good) == (good, 0.0)  # once only
    menu.arm(Fault.DROP_REPLY, times=2)
    assert [menu.on_reply(good)[0] for _ in range(3)] == [b"", b"", good]
    menu.arm(Fault.SILENT, times=ALWAYS)
    assert menu.on_request(b"\x01\x04") == b"" and menu.on_reply(good) == (b"", 0.0)
    menu.disarm(Fault.SILENT)
    assert menu.on_request(b"\x01\x04") == b"\x01\x04"
    assert menu.applied(Fault.DROP_REPLY) == 2 and menu.applied(Fault.CORRUPT_CRC) == 1
    with pytest.raises(ValueError, match="LATE_REPLY needs a positive value"):
        menu.arm(Fault.LATE_REPLY)
    with pytest.raises(ValueError, match="times"):
        menu.arm(Fault.DROP_REPLY, times=0)


def test_pty_link_is_a_null_modem_through_termios():
    with PtyLink() as link:
        a = serial.serial_for_url(link.url, baudrate=115200, timeout=1.0)
        b = serial.serial_for_url(link.device_path, baudrate=115200, timeout=1.0)
        a.write(b"\x01\x04\x00\x00")  # raw bytes, including NUL and ^D: no line discipline
        assert b.read(4) == b"\x01\x04\x00\x00"
        reply = _frame(bytes([1, 4, 2, 0, 4]))
        b.write(reply)
        assert a.read(len(reply)) == reply
        a.close()
        b.close()


def test_sim_serves_and_closes_cleanly(vclock):
    sim = SimTurntable(vclock)
    with pytest.raises(RuntimeError, match="not serving"):
        _ = sim.url
    url = sim.serve("socket")
    assert url.startswith("socket://127.0.0.1:")
    with pytest.raises(RuntimeError, match="already serving"):
        sim.serve("pty")
    sim.close()
    with pytest.raises(ValueError, match="transport"):
        sim.serve("carrier-pigeon")


def test_station_sim_command_serves_until_interrupted():
    """The technician's way: `station sim`, read the URL it prints, point a driver at it."""
    import signal
    import subprocess
    import sys

    from station.hardware.turntable import ModbusTurntable

    proc = subprocess.Popen([sys.executable, "-m", "station.cli", "sim", "--socket", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        first = proc.stdout.readline().strip()
        assert first.startswith("turntable: socket://127.0.0.1:"), first
        url = first.split(": ", 1)[1]
        tt = ModbusTurntable(url, 1, timeout_s=0.5, retries=1)
        st = tt.status()
        assert not st.homed and not st.fault
        tt.set_lights({1: True})
        assert tt.get_lights()[1] is True
        tt.close()
    finally:
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=10)
    assert rc == 0
