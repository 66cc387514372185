"""The simulated controller as a slave on a shared RS-485 bus, checked with hand-made
frames (no Modbus library), as a third-party client written from
docs/turntable-modbus.md would: only its own unit id is answered, broadcast never,
every function code outside the doc's table gets exception 01, noise then a gap then a
valid request gets an answer; and the doc's decided open points.
"""

from __future__ import annotations

import struct
import time

import pytest
import serial

from firmware_sim.rtu_slave import crc_ok, split_frames, with_crc
from station.hardware import registers as R

UNIT = 1
TABLE = (1, 3, 4, 5, 6, 15, 16)
QUIET_S = 0.15  # a slave answers within 20 ms; this long with nothing means no answer


@pytest.fixture
def port(sim_turntable):
    p = serial.serial_for_url(sim_turntable.url, baudrate=115200, timeout=QUIET_S)
    yield p
    p.close()


def ask(port, frame: bytes, expect: int | None = None, crc: bool = True) -> bytes:
    """Send one frame (CRC added), then read the `expect` bytes of the answer, or (None)
    whatever comes back within QUIET_S."""
    port.reset_input_buffer()
    port.write(with_crc(frame) if crc else frame)
    port.flush()
    time.sleep(0.01)  # the inter-frame gap after our frame
    if expect is not None:
        port.timeout = 5.0  # a loaded CI machine may be slow; an answer ends the wait
        try:
            return port.read(expect)
        finally:
            port.timeout = QUIET_S
    out = b""
    while chunk := port.read(256):
        out += chunk
    return out


def poll_frame(unit: int = UNIT) -> bytes:
    return bytes((unit, 4)) + struct.pack(">HH", R.Input.STATUS, R.POLL_COUNT)


def assert_answers(port) -> None:
    rsp = ask(port, poll_frame(), expect=5 + 2 * R.POLL_COUNT)
    assert rsp[:3] == bytes((UNIT, 4, 2 * R.POLL_COUNT)) and crc_ok(rsp), rsp.hex(" ")


def write_regs(address: int, words: list[int], unit: int = UNIT) -> bytes:
    return bytes((unit, 16)) + struct.pack(f">HHB{len(words)}H", address, len(words), 2 * len(words), *words)


@pytest.mark.parametrize("unit", [2, 0, 247])
def test_only_the_own_unit_id_is_answered(port, sim_turntable, unit):
    assert ask(port, poll_frame(unit)) == b""
    # a write addressed elsewhere (or broadcast) is not executed either
    assert ask(port, bytes((unit, 5)) + struct.pack(">HH", 0, 0xFF00)) == b""
    assert sim_turntable.lights[0] is False
    assert_answers(port)  # and the bus is still in step


def test_every_function_code_outside_the_table_gets_exception_01(port):
    for fc in range(1, 128):
        if fc in TABLE:
            continue
        for body in (b"", struct.pack(">HH", 0, 1)):  # with and without a data field
            rsp = ask(port, bytes((UNIT, fc)) + body, expect=5)
            assert rsp == with_crc(bytes((UNIT, fc | 0x80, 0x01))), f"function {fc:#04x}: {rsp.hex(' ')}"
    assert_answers(port)


def test_noise_then_a_gap_then_a_valid_request_is_answered(port):
    port.write(b"\x5a\xa5\x13")  # line noise
    port.flush()
    time.sleep(0.05)
    assert_answers(port)


def test_a_bad_crc_is_dropped_silently_and_the_next_request_answered(port):
    frame = with_crc(poll_frame())
    assert ask(port, frame[:-1] + bytes((frame[-1] ^ 0xFF,)), crc=False) == b""
    assert_answers(port)


def test_frames_without_a_gap_are_split_by_their_length():
    a, b = with_crc(poll_frame()), with_crc(bytes((UNIT, 6)) + struct.pack(">HH", R.Holding.CMD_CODE, 0))
    assert split_frames(a + b) == [a, b]
    assert split_frames(b"\x5a\xa5\x13" + a) == [a]  # noise glued to a frame: the frame found by its CRC
    assert split_frames(b"\x5a\xa5\x13" + a[:-1]) == []  # noise and a torn frame: nothing
    odd = with_crc(bytes((UNIT, 0x41, 1, 2, 3)))
    assert split_frames(odd) == [odd]


# --- the doc's open points, decided -----------------------------------------------

def _home(port, sim):
    rsp = ask(port, write_regs(R.Holding.CMD_CODE, R.command_block(R.Command.HOME, 1)), expect=8)
    assert rsp[1] == 16, rsp.hex(" ")
    sim.clock.advance(30.0)


def _exc(rsp: bytes) -> int | None:
    return rsp[2] if len(rsp) == 5 and rsp[1] & 0x80 else None


@pytest.mark.parametrize("target", [R.INT32_MAX, R.TARGET_LIMIT_COUNTS + 1, -R.TARGET_LIMIT_COUNTS - 1])
def test_move_targets_beyond_100_turns_are_refused(port, sim_turntable, target):
    _home(port, sim_turntable)
    rsp = ask(port, write_regs(R.Holding.CMD_CODE, R.command_block(R.Command.MOVE_ABS, 2, target)), expect=5)
    assert _exc(rsp) == R.Exc.ILLEGAL_VALUE
    rsp = ask(port, write_regs(R.Holding.CMD_CODE, R.command_block(R.Command.MOVE_ABS, 3, R.TARGET_LIMIT_COUNTS)),
              expect=8)
    assert rsp[1] == 16


def test_a_move_without_its_argument_is_refused(port, sim_turntable):
    _home(port, sim_turntable)
    rsp = ask(port, write_regs(R.Holding.CMD_CODE, [int(R.Command.MOVE_ABS), 7]), expect=5)
    assert _exc(rsp) == R.Exc.ILLEGAL_VALUE
    assert sim_turntable.poll().last_seq != 7


def test_a_coil_value_other_than_on_or_off_is_refused(port, sim_turntable):
    rsp = ask(port, bytes((UNIT, 5)) + struct.pack(">HH", 1, 0x1234), expect=5)
    assert _exc(rsp) == R.Exc.ILLEGAL_VALUE and sim_turntable.lights[1] is False


def test_command_registers_read_back_the_last_accepted_write(port, sim_turntable):
    read = bytes((UNIT, 3)) + struct.pack(">HH", R.Holding.CMD_CODE, R.CMD_BLOCK_COUNT)
    assert ask(port, read, expect=13)[3:11] == bytes(8)  # power-up: zeros
    _home(port, sim_turntable)
    block = R.command_block(R.Command.MOVE_ABS, 2, 9000)
    ask(port, write_regs(R.Holding.CMD_CODE, block), expect=8)
    assert list(struct.unpack(">4H", ask(port, read, expect=13)[3:11])) == block
    refused = R.command_block(R.Command.MOVE_ABS, 3, R.INT32_MAX)
    assert _exc(ask(port, write_regs(R.Holding.CMD_CODE, refused), expect=5)) == R.Exc.ILLEGAL_VALUE
    assert list(struct.unpack(">4H", ask(port, read, expect=13)[3:11])) == block  # unchanged


def test_homed_survives_a_stall(port, sim_turntable):
    """The encoder is on the platter: a stall loses steps, not the index reference."""
    from firmware_sim.faults import Fault

    _home(port, sim_turntable)
    sim_turntable.faults.arm(Fault.STALL, value=2.0)
    ask(port, write_regs(R.Holding.CMD_CODE, R.command_block(R.Command.MOVE_ABS, 2, 9000)), expect=8)
    sim_turntable.clock.advance(10.0)
    st = sim_turntable.poll()
    assert st.fault_code == R.FaultCode.STALL and st.status & R.StatusBit.HOMED
    ask(port, bytes((UNIT, 6)) + struct.pack(">HH", R.Holding.CMD_CODE, R.Command.CLEAR_FAULT), expect=8)
    rsp = ask(port, write_regs(R.Holding.CMD_CODE, R.command_block(R.Command.MOVE_ABS, 3, 0)), expect=8)
    assert rsp[1] == 16  # moves again without a new HOME
