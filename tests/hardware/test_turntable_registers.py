"""The register map's codecs and tables (station/hardware/registers.py)."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from station.hardware import registers as R


@given(st.integers(R.INT32_MIN, R.INT32_MAX))
def test_int32_split_join_round_trip(v):
    hi, lo = R.split_int32(v)
    assert 0 <= hi <= 0xFFFF and 0 <= lo <= 0xFFFF
    assert R.join_int32(hi, lo) == v


def test_int32_word_order_is_high_word_first():
    assert R.split_int32(-1) == (0xFFFF, 0xFFFF)
    assert R.split_int32(0x12345678) == (0x1234, 0x5678)
    assert R.split_int32(-36000) == (0xFFFF, 0x7360)
    with pytest.raises(ValueError):
        R.split_int32(1 << 31)


@given(st.floats(-2e7, 2e7, allow_nan=False))
def test_degrees_to_counts_within_half_a_count(deg):
    assert abs(R.counts_to_deg(R.deg_to_counts(deg)) - deg) <= 0.005 + 1e-9


def test_rates_and_their_range():
    assert R.rate_to_reg(45.0, "speed") == 4500
    for bad in (0.0, 0.004, 655.36, -1.0):
        with pytest.raises(ValueError, match="speed"):
            R.rate_to_reg(bad, "speed")


@given(st.builds(R.PollBlock,
                 status=st.integers(0, 0x3F).map(R.StatusBit),
                 fault_code=st.integers(0, 4),
                 position_counts=st.integers(R.INT32_MIN, R.INT32_MAX),
                 target_counts=st.integers(R.INT32_MIN, R.INT32_MAX),
                 velocity_counts=st.integers(-0x8000, 0x7FFF),
                 last_seq=st.integers(0, 0xFFFF)))
def test_poll_block_round_trip(block):
    regs = block.encode()
    assert len(regs) == R.POLL_COUNT and all(0 <= r <= 0xFFFF for r in regs)
    assert R.PollBlock.decode(regs) == block


def test_poll_block_rejects_short_reads():
    with pytest.raises(ValueError, match="8 registers"):
        R.PollBlock.decode([0, 0, 0])


def test_map_layout():
    assert R.POLL_COUNT == 8 and R.INPUT_COUNT == 10 and R.CMD_BLOCK_COUNT == 4
    assert [a.value for a in R.Input] == list(range(R.INPUT_COUNT))  # one contiguous read
    assert R.command_block(R.Command.MOVE_ABS, 0x1_0005, -1) == [3, 5, 0xFFFF, 0xFFFF]
    assert R.register_name("input", 0) == "input STATUS@0x0000"
    assert R.register_name("holding", 0x0F) == "holding register 0x000F"
    assert R.fault_name(2) == "STALL" and "unknown" in R.fault_name(77)


def test_unit_keyword_matches_the_installed_pymodbus():
    import inspect

    from pymodbus.client import ModbusSerialClient

    params = inspect.signature(ModbusSerialClient.write_register).parameters
    assert R.UNIT_KEYWORD in params
