"""The turntable controller's Modbus register map: the one place both ends agree on.

The driver (station/hardware/turntable.py) and the simulated controller
(firmware_sim/turntable.py) import every address, unit, bit and code from here, so
they cannot drift apart; docs/turntable-modbus.md is this module written out for the
firmware author. Addresses are *wire* addresses (the 0-based number in the Modbus
PDU). This module also absorbs the pymodbus client API difference we care about:
3.10 renamed the unit keyword `slave=` to `device_id=` (`unit_kwargs`). The simulator
does not use pymodbus's server or datastore (firmware_sim/rtu_slave.py frames the
wire itself), so no datastore numbering can shift an address (a test reads every
register at its documented wire address through a real client).

Angles are signed 32-bit counts of 0.01 degree ("centidegrees"), high word first;
speeds 0.01 deg/s and accelerations 0.01 deg/s^2, unsigned 16-bit.
"""

from __future__ import annotations

import enum
import inspect
from dataclasses import dataclass

COUNTS_PER_DEG = 100  # encoder/target resolution: 0.01 degree
DEVICE_ID_MAGIC = 0x5454  # "TT": what the DEVICE_ID register of a turntable reads
FIRMWARE_VERSION = 0x0101  # major.minor in the high/low byte; major = register map
SHAPED_MOVES_MINOR = 1  # firmware minor version from which MOVE_SHAPED and the shaper table exist
MAP_MAJOR = FIRMWARE_VERSION >> 8
LIGHT_CHANNELS = 4  # coils 0..3
DEFAULT_UNIT = 1


class Input(enum.IntEnum):
    """Input registers (function 4, read-only). One read of STATUS..LAST_SEQ polls."""

    STATUS = 0x0000  # StatusBit flags
    FAULT_CODE = 0x0001  # FaultCode of the latched fault, 0 if none
    POSITION_HI = 0x0002  # encoder, int32 centidegrees since homing (high word)
    POSITION_LO = 0x0003
    TARGET_HI = 0x0004  # the controller's current target, int32 centidegrees
    TARGET_LO = 0x0005
    VELOCITY = 0x0006  # int16, 0.01 deg/s, signed
    LAST_SEQ = 0x0007  # CMD_SEQ of the last command executed
    DEVICE_ID = 0x0008  # DEVICE_ID_MAGIC
    FW_VERSION = 0x0009  # FIRMWARE_VERSION


POLL_COUNT = Input.LAST_SEQ - Input.STATUS + 1
INPUT_COUNT = Input.FW_VERSION - Input.STATUS + 1


class Holding(enum.IntEnum):
    """Holding registers (read 3, write 6/16). Parameters, then the command block."""

    SPEED = 0x0000  # uint16, 0.01 deg/s, cruise speed of moves
    ACCEL = 0x0001  # uint16, 0.01 deg/s^2, acceleration and deceleration (stop ramps too)
    HOMING_SPEED = 0x0002  # uint16, 0.01 deg/s
    CMD_CODE = 0x0010  # Command; writing this register executes the command
    CMD_SEQ = 0x0011  # sequence number: a re-sent command (same SEQ) is not re-executed
    CMD_ARG_HI = 0x0012  # int32 argument (centidegrees), high word
    CMD_ARG_LO = 0x0013
    SHAPER_COUNT = 0x0020  # uint16, impulses of the move shaper, 0..MAX_SHAPER_IMPULSES (map 1.1)
    SHAPER_TABLE = 0x0021  # per impulse: delay (uint16, 0.1 ms), amplitude (uint16, 1/10000)


PARAM_COUNT = Holding.HOMING_SPEED - Holding.SPEED + 1
CMD_BLOCK_COUNT = Holding.CMD_ARG_LO - Holding.CMD_CODE + 1
MAX_SHAPER_IMPULSES = 4
SHAPER_BLOCK_COUNT = 1 + 2 * MAX_SHAPER_IMPULSES  # SHAPER_COUNT + the table
SHAPER_DELAY_S = 1e-4  # one count of an impulse delay
SHAPER_AMP_ONE = 10000  # amplitude counts of 1.0: a table's amplitudes sum to this


class Coil(enum.IntEnum):
    """Coils (read 1, write 5/15): strip-light channels 0..LIGHT_CHANNELS-1."""

    LIGHT_0 = 0


class StatusBit(enum.IntFlag):
    MOVING = 1 << 0  # the motor is stepping (moves, stop ramps and homing)
    HOMED = 1 << 1  # the index mark was found; POSITION is referenced to it
    FAULT = 1 << 2  # a fault is latched (FAULT_CODE says which); moves are refused
    STALL = 1 << 3  # the motor stalled (with FAULT, code STALL)
    HOMING = 1 << 4  # a homing run is in progress
    ESTOP = 1 << 5  # an emergency stop is latched (with FAULT, code ESTOP)


class Command(enum.IntEnum):
    NOP = 0
    HOME = 1  # find the index mark, POSITION := 0; clears a latched fault first
    MOVE_REL = 2  # target := TARGET + ARG
    MOVE_ABS = 3  # target := ARG
    STOP = 4  # decelerate at ACCEL to rest (also ends a homing run, unhomed)
    ESTOP = 5  # cut motion at once, latch ESTOP, clear HOMED
    CLEAR_FAULT = 6  # clear a latched fault (HOMED stays as it is)
    MOVE_SHAPED = 7  # target := ARG, the trapezoid convolved with the shaper table (map 1.1)


# commands that are harmless to execute twice: always executed, even with a stale SEQ,
# and accepted as a single-register write (function 6) to CMD_CODE
IDEMPOTENT_COMMANDS = frozenset({Command.NOP, Command.STOP, Command.ESTOP, Command.CLEAR_FAULT})


class FaultCode(enum.IntEnum):
    NONE = 0
    ESTOP = 1  # emergency stop commanded (or the hardware e-stop chain opened)
    STALL = 2  # the motor stopped short of the target (stall detector / following error)
    HOMING_FAILED = 3  # no index mark within one and a half turns
    DRIVER_ALARM = 4  # the stepper driver's alarm output (over-current, over-temperature)


class Exc(enum.IntEnum):
    """Modbus exception codes the controller answers with, and what they mean here."""

    ILLEGAL_FUNCTION = 0x01
    ILLEGAL_ADDRESS = 0x02  # register outside the map
    ILLEGAL_VALUE = 0x03  # unknown command, bad argument, speed/accel 0 or too large
    REFUSED = 0x04  # (SLAVE_DEVICE_FAILURE) a move while a fault is latched or not homed
    BUSY = 0x06  # a move while homing is in progress


EXC_MEANING = {
    Exc.ILLEGAL_FUNCTION: "illegal function",
    Exc.ILLEGAL_ADDRESS: "illegal data address (register outside the map: wrong device or firmware?)",
    Exc.ILLEGAL_VALUE: "illegal data value (unknown command or argument out of range)",
    Exc.REFUSED: "command refused (a fault is latched or the table is not homed)",
    Exc.BUSY: "busy (homing in progress)",
}


# --- value codecs ---------------------------------------------------------------------

INT32_MIN, INT32_MAX = -(1 << 31), (1 << 31) - 1
# the targets a move accepts: within 100 turns of the index (a larger one is a caller's bug,
# a move of days); beyond: exception 03
TARGET_LIMIT_COUNTS = 100 * 360 * COUNTS_PER_DEG


def deg_to_counts(deg: float) -> int:
    counts = round(deg * COUNTS_PER_DEG)
    if not INT32_MIN <= counts <= INT32_MAX:
        raise ValueError(f"angle {deg} deg does not fit the 32-bit position registers")
    return counts


def counts_to_deg(counts: int) -> float:
    return counts / COUNTS_PER_DEG


def rate_to_reg(value: float, name: str) -> int:
    """A speed (deg/s) or acceleration (deg/s^2) as an unsigned 16-bit register."""
    reg = round(value * COUNTS_PER_DEG)
    if not 1 <= reg <= 0xFFFF:
        raise ValueError(f"{name} {value} is outside 0.01..655.35 (the register's range)")
    return reg


def split_int32(value: int) -> tuple[int, int]:
    """Signed 32-bit -> (high word, low word)."""
    if not INT32_MIN <= value <= INT32_MAX:
        raise ValueError(f"{value} does not fit 32 signed bits")
    u = value & 0xFFFFFFFF
    return u >> 16, u & 0xFFFF


def join_int32(hi: int, lo: int) -> int:
    u = ((hi & 0xFFFF) << 16) | (lo & 0xFFFF)
    return u - (1 << 32) if u & 0x80000000 else u


def to_int16(value: int) -> int:
    """Signed 16-bit -> register word (two's complement), clipped to range."""
    return max(-0x8000, min(0x7FFF, value)) & 0xFFFF


def from_int16(word: int) -> int:
    return word - 0x10000 if word & 0x8000 else word


@dataclass(frozen=True)
class PollBlock:
    """STATUS..LAST_SEQ decoded: what one poll of the controller says."""

    status: StatusBit
    fault_code: int
    position_counts: int
    target_counts: int
    velocity_counts: int
    last_seq: int

    @classmethod
    def decode(cls, regs: list[int]) -> PollBlock:
        if len(regs) < POLL_COUNT:
            raise ValueError(f"poll block needs {POLL_COUNT} registers, got {len(regs)}")
        return cls(
            status=StatusBit(regs[Input.STATUS] & 0x3F),
            fault_code=regs[Input.FAULT_CODE],
            position_counts=join_int32(regs[Input.POSITION_HI], regs[Input.POSITION_LO]),
            target_counts=join_int32(regs[Input.TARGET_HI], regs[Input.TARGET_LO]),
            velocity_counts=from_int16(regs[Input.VELOCITY]),
            last_seq=regs[Input.LAST_SEQ],
        )

    def encode(self) -> list[int]:
        return [int(self.status), self.fault_code,
                *split_int32(self.position_counts), *split_int32(self.target_counts),
                to_int16(self.velocity_counts), self.last_seq & 0xFFFF]


def command_block(code: Command, seq: int, arg_counts: int = 0) -> list[int]:
    """CMD_CODE..CMD_ARG_LO for one function-16 write."""
    return [int(code), seq & 0xFFFF, *split_int32(arg_counts)]


class ShaperTableError(ValueError):
    """A shaper table the controller must refuse (exception 03)."""


def shaper_block(impulses) -> list[int]:
    """SHAPER_COUNT + table for one function-16 write; `impulses` are (delay s, amplitude)
    with amplitudes summing to 1 (None or empty: unshaped). Rounding goes to the first
    amplitude so that the counts sum to exactly SHAPER_AMP_ONE."""
    imp = list(impulses or ())
    if len(imp) > MAX_SHAPER_IMPULSES:
        raise ShaperTableError(f"{len(imp)} shaper impulses, the table holds {MAX_SHAPER_IMPULSES}")
    delays = [round(t / SHAPER_DELAY_S) for t, _ in imp]
    amps = [round(a * SHAPER_AMP_ONE) for _, a in imp]
    if amps and abs(sum(amps) - SHAPER_AMP_ONE) > len(amps):
        raise ShaperTableError(f"shaper amplitudes sum to {sum(a for _, a in imp):.4f}, not 1")
    if amps:
        amps[0] += SHAPER_AMP_ONE - sum(amps)  # rounding only
    words = [len(imp)]
    for d, a in zip(delays, amps):
        words += [d, a]
    words += [0] * (SHAPER_BLOCK_COUNT - len(words))
    decode_shaper_block(words)  # the same checks the controller makes
    return words


def decode_shaper_block(words: list[int]) -> tuple[tuple[float, float], ...]:
    """The impulses a SHAPER_COUNT..table write describes; ShaperTableError if the
    controller must refuse it (count > 4, first delay not 0, delays decreasing or over
    6.5535 s, an amplitude 0, amplitudes not summing to SHAPER_AMP_ONE)."""
    if len(words) != SHAPER_BLOCK_COUNT:
        raise ShaperTableError(f"the shaper block is {SHAPER_BLOCK_COUNT} registers, got {len(words)}")
    n = words[0]
    if n > MAX_SHAPER_IMPULSES:
        raise ShaperTableError(f"SHAPER_COUNT {n} > {MAX_SHAPER_IMPULSES}")
    pairs = [(words[1 + 2 * i], words[2 + 2 * i]) for i in range(n)]
    if not pairs:
        return ()
    if pairs[0][0] != 0:
        raise ShaperTableError(f"the first impulse's delay must be 0, got {pairs[0][0]}")
    if any(b[0] < a[0] for a, b in zip(pairs, pairs[1:])):
        raise ShaperTableError("impulse delays must not decrease")
    if any(not 1 <= a <= SHAPER_AMP_ONE for _, a in pairs) or any(not 0 <= d <= 0xFFFF for d, _ in pairs):
        raise ShaperTableError("impulse amplitudes must be 1..10000, delays 0..65535")
    if sum(a for _, a in pairs) != SHAPER_AMP_ONE:
        raise ShaperTableError(f"impulse amplitudes sum to {sum(a for _, a in pairs)}, not {SHAPER_AMP_ONE}")
    return tuple((d * SHAPER_DELAY_S, a / SHAPER_AMP_ONE) for d, a in pairs)


def fault_name(code: int) -> str:
    try:
        return FaultCode(code).name
    except ValueError:
        return f"unknown fault code {code}"


def register_name(kind: str, address: int) -> str:
    """'input STATUS@0x0000' style names for error messages."""
    table = {"input": Input, "holding": Holding, "coil": None}[kind]
    if table is None:
        return f"coil {address}"
    try:
        return f"{kind} {table(address).name}@0x{address:04X}"
    except ValueError:
        return f"{kind} register 0x{address:04X}"


# --- pymodbus differences -------------------------------------------------------------

def _unit_keyword() -> str:
    from pymodbus.client import ModbusSerialClient

    params = inspect.signature(ModbusSerialClient.read_input_registers).parameters
    return "device_id" if "device_id" in params else "slave"


UNIT_KEYWORD = _unit_keyword()


def unit_kwargs(unit: int) -> dict[str, int]:
    """The unit-id keyword for client calls: device_id= (>= 3.10) or slave= (older)."""
    return {UNIT_KEYWORD: unit}
