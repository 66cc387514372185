"""The simulated turntable controller: a Modbus RTU slave with motion, encoder, faults.

It speaks the register map of station/hardware/registers.py over a pty link or a
socket:// listener (firmware_sim/pty_link.py), framed by firmware_sim/rtu_slave.py in
a background thread (its own unit id only, as a slave on a shared bus must). Its state is a pure function of the injected clock: a move is planned in a
`MotionPlan` when the command arrives, and status, encoder, homing completion and
stalls are worked out from `clock.now()` whenever a register is read, so a
`VirtualClock` runs a 72-view scan in seconds. The synthetic world reads `motion`
(platter angle and acceleration, which drive the seedling's sway) and `lights`.

Test hooks: `faults` (the FaultMenu, acting both on the wire and in the motor) and
`wire_log` (every request the controller received, with both time lines).
"""

from __future__ import annotations

import collections
import logging
import struct
import threading
import time
from dataclasses import dataclass

from firmware_sim.faults import Fault, FaultMenu
from firmware_sim.motion import MotionPlan
from firmware_sim.pty_link import PtyLink, SocketLink
from firmware_sim.rtu_slave import RtuSlave
from station.clock import Clock
from station.hardware import registers as R

log = logging.getLogger(__name__)

MAX_SPEED_DPS = 360.0
HOMING_FAIL_TURNS = 1.5  # how far a homing run searches for the index before giving up
_FUNCTIONS = frozenset({1, 3, 4, 5, 6, 15, 16})  # the contract's function codes; others: exception 01
_COILS_READABLE = 16  # coils 0..15 read (4..15 as 0); writes stop at LIGHT_CHANNELS
_HOLDING = frozenset([*range(R.Holding.SPEED, R.Holding.HOMING_SPEED + 1),
                      *range(R.Holding.CMD_CODE, R.Holding.CMD_ARG_LO + 1),
                      *range(R.Holding.SHAPER_COUNT, R.Holding.SHAPER_COUNT + R.SHAPER_BLOCK_COUNT)])


@dataclass(frozen=True)
class WireEntry:
    """One request as the controller received it."""

    wall_s: float  # time.monotonic()
    clock_s: float  # the simulation clock
    function: int  # Modbus function code
    address: int
    count: int
    command: str | None = None  # Command name, for writes that hit CMD_CODE
    replay: bool = False  # a re-sent command (same SEQ) acknowledged, not re-executed
    refused: int = 0  # the exception code answered, 0 if accepted


class SimTurntable:
    """Controller state + its Modbus face. `serve()` puts it on a wire."""

    def __init__(self, clock: Clock, *, unit_id: int = R.DEFAULT_UNIT,
                 start_deg: float = 123.4, speed_dps: float = 45.0,
                 accel_dps2: float = 180.0, homing_speed_dps: float = 90.0,
                 baudrate: int = 115200, faults: FaultMenu | None = None) -> None:
        self.clock = clock
        self.unit_id = unit_id
        self.baudrate = baudrate
        self.faults = faults or FaultMenu()
        self.motion = MotionPlan(start_deg)
        self.wire_log: collections.deque[WireEntry] = collections.deque(maxlen=20000)
        self._lock = threading.RLock()
        self._speed = R.rate_to_reg(speed_dps, "speed")
        self._accel = R.rate_to_reg(accel_dps2, "acceleration")
        self._homing_speed = R.rate_to_reg(homing_speed_dps, "homing speed")
        self._lights = [False] * R.LIGHT_CHANNELS
        self._home_ref = start_deg  # physical angle where the encoder reads 0
        self._homed = False
        self._fault = R.FaultCode.NONE
        self._homing_end: float | None = None
        self._homing_fails = False
        self._index_deg = 0.0
        self._stall_at: float | None = None
        self._target = 0  # counts
        self._shaper_words = [0] * R.SHAPER_BLOCK_COUNT  # SHAPER_COUNT + table, as written
        self._shaper: tuple[tuple[float, float], ...] = ()
        self._last_seq = 0
        self._cmd_words = [0] * R.CMD_BLOCK_COUNT  # CMD_CODE..CMD_ARG_LO as last accepted
        self._link: PtyLink | SocketLink | None = None
        self._slave: RtuSlave | None = None

    # --- what the world and tests read ----------------------------------------------

    @property
    def lights(self) -> tuple[bool, ...]:
        with self._lock:
            return tuple(self._lights)

    @property
    def url(self) -> str:
        if self._link is None:
            raise RuntimeError("the simulated turntable is not serving (call serve())")
        return self._link.url

    def poll(self) -> R.PollBlock:
        """The controller's status now, as the STATUS..LAST_SEQ registers say it."""
        with self._lock:
            t = self.clock.now()
            self._update(t)
            return self._poll_at(t)

    def encoder_deg(self) -> float:
        return R.counts_to_deg(self.poll().position_counts)

    # --- controller logic -----------------------------------------------------------

    def _update(self, t: float) -> None:
        """Apply the transitions due by t (homing end, stall), lazily."""
        if self._stall_at is not None and t >= self._stall_at:
            self._stall_at = None
            self._fault = R.FaultCode.STALL
        if self._homing_end is not None and t >= self._homing_end:
            self._homing_end = None
            if self._homing_fails:
                self._fault = R.FaultCode.HOMING_FAILED
            else:
                self._homed = True
                self._home_ref = self._index_deg
                self._target = 0

    def _counts_at(self, t: float) -> int:
        return round((self.motion.angle_at(t) - self._home_ref) * R.COUNTS_PER_DEG)

    def _poll_at(self, t: float) -> R.PollBlock:
        bits = R.StatusBit(0)
        if self.motion.is_moving(t):
            bits |= R.StatusBit.MOVING
        if self._homed:
            bits |= R.StatusBit.HOMED
        if self._fault != R.FaultCode.NONE:
            bits |= R.StatusBit.FAULT
        if self._fault == R.FaultCode.STALL:
            bits |= R.StatusBit.STALL
        if self._fault == R.FaultCode.ESTOP:
            bits |= R.StatusBit.ESTOP
        if self._homing_end is not None:
            bits |= R.StatusBit.HOMING
        velocity = round(self.motion.velocity_at(t) * R.COUNTS_PER_DEG)
        return R.PollBlock(bits, int(self._fault), self._counts_at(t), self._target,
                           velocity, self._last_seq)

    def _rest_deg(self, t: float) -> float:
        return self.motion.angle_at(t + 1e6)  # where the plan comes to rest

    def _execute(self, code: R.Command, arg: int, t: float) -> R.Exc | None:
        accel = self._accel / R.COUNTS_PER_DEG
        if code == R.Command.NOP:
            return None
        if code == R.Command.ESTOP:
            self.motion.stop_at(t)  # halt at once
            self._fault = R.FaultCode.ESTOP
            self._homed = False
            self._homing_end = self._stall_at = None
            self._target = self._counts_at(t)
            return None
        if code == R.Command.STOP:
            self.motion.stop_at(t, accel)
            if self._homing_end is not None:
                self._homing_end = None  # an interrupted homing run leaves it unhomed
                self._homed = False
            self._stall_at = None
            self._target = round((self._rest_deg(t) - self._home_ref) * R.COUNTS_PER_DEG)
            return None
        if code == R.Command.CLEAR_FAULT:
            self._fault = R.FaultCode.NONE
            return None
        if code == R.Command.HOME:
            return self._start_homing(t, accel)
        # moves
        if self._homing_end is not None:
            return R.Exc.BUSY
        if self._fault != R.FaultCode.NONE or not self._homed:
            return R.Exc.REFUSED
        target = self._target + arg if code == R.Command.MOVE_REL else arg
        if not -R.TARGET_LIMIT_COUNTS <= target <= R.TARGET_LIMIT_COUNTS:
            return R.Exc.ILLEGAL_VALUE
        self._start_move(t, target, accel, self._shaper if code == R.Command.MOVE_SHAPED else ())
        return None

    def _start_homing(self, t: float, accel: float) -> R.Exc | None:
        if self._homing_end is not None:
            return None  # already homing
        self._fault = R.FaultCode.NONE
        self._stall_at = None
        self._homed = False
        phys = self.motion.angle_at(t)
        self._homing_fails = self.faults.take(Fault.REFUSE_HOME) is not None
        distance = 360.0 * HOMING_FAIL_TURNS if self._homing_fails else (-phys) % 360.0
        self._index_deg = phys + distance
        if distance < 1e-9:
            self._homing_end = t
        else:
            move = self.motion.plan(t, distance, self._homing_speed / R.COUNTS_PER_DEG, accel)
            self._homing_end = move.t_end
        return None

    def _start_move(self, t: float, target: int, accel: float,
                    impulses: tuple[tuple[float, float], ...] = ()) -> None:
        self._target = target
        here = self.motion.angle_at(t)
        delta = R.counts_to_deg(target) + self._home_ref - here
        if abs(delta) < 0.5 / R.COUNTS_PER_DEG:
            return
        sign = 1.0 if delta > 0 else -1.0
        lost = self.faults.take(Fault.LOSE_STEPS)
        if lost:
            delta = sign * max(0.0, abs(delta) - lost)  # fewer steps reach the platter
            if delta == 0.0:
                return
        move = self.motion.plan(t, delta, self._speed / R.COUNTS_PER_DEG, accel, impulses)
        stall = self.faults.take(Fault.STALL)
        if stall and stall < abs(delta):
            t_stall = _time_to_travel(move, stall)
            self.motion.stop_at(t_stall)  # the motor stops dead there
            self._stall_at = t_stall

    # --- register handlers (the Modbus face) ----------------------------------------

    def _read_inputs(self, t: float) -> list[int]:
        return self._poll_at(t).encode() + [R.DEVICE_ID_MAGIC, R.FIRMWARE_VERSION]

    def _write_params(self, address: int, values: list[int]) -> R.Exc | None:
        new = {R.Holding.SPEED: self._speed, R.Holding.ACCEL: self._accel,
               R.Holding.HOMING_SPEED: self._homing_speed}
        for i, v in enumerate(values):
            reg = R.Holding(address + i)
            limit = 0xFFFF if reg == R.Holding.ACCEL else round(MAX_SPEED_DPS * R.COUNTS_PER_DEG)
            if not 1 <= v <= limit:
                return R.Exc.ILLEGAL_VALUE
            new[reg] = v
        self._speed = new[R.Holding.SPEED]
        self._accel = new[R.Holding.ACCEL]
        self._homing_speed = new[R.Holding.HOMING_SPEED]
        return None

    def _write_shaper(self, address: int, values: list[int]) -> R.Exc | None:
        """A write into SHAPER_COUNT..table: checked as a whole (all or nothing)."""
        words = list(self._shaper_words)
        for i, v in enumerate(values):
            words[address + i - R.Holding.SHAPER_COUNT] = v
        try:
            self._shaper = R.decode_shaper_block(words)
        except R.ShaperTableError:
            return R.Exc.ILLEGAL_VALUE
        self._shaper_words = words
        return None

    def _write_command(self, block: dict[int, int], t: float) -> tuple[R.Exc | None, str | None, bool]:
        """A write into the command block ({address: value}): (exception, command, replay)."""
        if R.Holding.CMD_CODE not in block:
            return None, None, False  # staging SEQ/ARG only: stored, nothing runs
        try:
            code = R.Command(block[R.Holding.CMD_CODE])
        except ValueError:
            return R.Exc.ILLEGAL_VALUE, f"unknown {block[R.Holding.CMD_CODE]}", False
        if code not in R.IDEMPOTENT_COMMANDS and len(block) < R.CMD_BLOCK_COUNT:
            return R.Exc.ILLEGAL_VALUE, code.name, False  # HOME and moves: the whole block at once
        seq = block.get(R.Holding.CMD_SEQ)
        arg = 0
        if R.Holding.CMD_ARG_HI in block and R.Holding.CMD_ARG_LO in block:
            arg = R.join_int32(block[R.Holding.CMD_ARG_HI], block[R.Holding.CMD_ARG_LO])
        if seq is not None and seq == self._last_seq and code not in R.IDEMPOTENT_COMMANDS:
            return None, code.name, True  # a re-send after a lost reply: ack, don't redo
        exc = self._execute(code, arg, t)
        if exc is None and seq is not None:
            self._last_seq = seq
        return exc, code.name, False

    def _write_holding(self, address: int, values: list[int],
                       t: float) -> tuple[R.Exc | None, str | None, bool]:
        """Function 6 or 16: the registers must all be mapped (one block: the blocks are
        apart); all or nothing."""
        if any(a not in _HOLDING for a in range(address, address + len(values))):
            return R.Exc.ILLEGAL_ADDRESS, None, False
        if address <= R.Holding.HOMING_SPEED:
            return self._write_params(address, values), None, False
        if address >= R.Holding.SHAPER_COUNT:
            return self._write_shaper(address, values), None, False
        block = dict(zip(range(address, address + len(values)), values))
        exc, name, replay = self._write_command(block, t)
        if exc is None:
            for a, v in block.items():
                self._cmd_words[a - R.Holding.CMD_CODE] = v
        return exc, name, replay

    def _read_holding(self, address: int, count: int) -> list[int] | R.Exc:
        regs = {R.Holding.SPEED: self._speed, R.Holding.ACCEL: self._accel,
                R.Holding.HOMING_SPEED: self._homing_speed,
                **{R.Holding.CMD_CODE + i: v for i, v in enumerate(self._cmd_words)},
                **{R.Holding.SHAPER_COUNT + i: v for i, v in enumerate(self._shaper_words)}}
        out = [regs.get(a) for a in range(address, address + count)]
        return R.Exc.ILLEGAL_ADDRESS if None in out else out

    def handle_pdu(self, pdu: bytes) -> bytes:
        """One request PDU addressed to this unit -> the reply PDU (the wire contract of
        docs/turntable-modbus.md: functions 1, 3, 4, 5, 6, 15, 16; any other: exception 01)."""
        fc = pdu[0]
        with self._lock:
            t = self.clock.now()
            self._update(t)
            reply, exc, entry = self._dispatch(fc, pdu[1:], t)
            if entry is not None:
                address, count, name, replay = entry
                self.wire_log.append(WireEntry(time.monotonic(), t, fc, address, count, name, replay,
                                               int(exc or 0)))
        if exc is not None:
            return bytes((fc | 0x80, int(exc)))
        return reply

    def _dispatch(self, fc: int, data: bytes, t: float):
        """(reply PDU, exception, (address, count, command, replay) for the wire log)."""
        if fc not in _FUNCTIONS:
            return b"", R.Exc.ILLEGAL_FUNCTION, (0, 0, None, False)
        if len(data) < 4:
            return b"", R.Exc.ILLEGAL_VALUE, (0, 0, None, False)
        address, word = struct.unpack(">HH", data[:4])
        if fc in (1, 3, 4):
            count = word
            entry = (address, count, None, False)
            limit = 2000 if fc == 1 else 125
            if not 1 <= count <= limit:
                return b"", R.Exc.ILLEGAL_VALUE, entry
            if fc == 1:
                if address + count > _COILS_READABLE:
                    return b"", R.Exc.ILLEGAL_ADDRESS, entry
                bits = [self._lights[a] if a < R.LIGHT_CHANNELS else False
                        for a in range(address, address + count)]
                packed = bytes(sum(1 << k for k, b in enumerate(bits[i:i + 8]) if b)
                               for i in range(0, count, 8))
                return bytes((fc, len(packed))) + packed, None, entry
            if fc == 4:
                inputs = self._read_inputs(t)
                words = inputs[address:address + count] if address + count <= len(inputs) else R.Exc.ILLEGAL_ADDRESS
            else:
                words = self._read_holding(address, count)
            if isinstance(words, R.Exc):
                return b"", words, entry
            return bytes((fc, 2 * count)) + struct.pack(f">{count}H", *words), None, entry
        if fc == 5:
            entry = (address, 1, None, False)
            if word not in (0xFF00, 0x0000):
                return b"", R.Exc.ILLEGAL_VALUE, entry
            if address >= R.LIGHT_CHANNELS:
                return b"", R.Exc.ILLEGAL_ADDRESS, entry
            self._lights[address] = word == 0xFF00
            return bytes((fc,)) + data[:4], None, entry
        if fc == 6:
            exc, name, replay = self._write_holding(address, [word], t)
            return bytes((fc,)) + data[:4], exc, (address, 1, name, replay)
        # 15, 16: address, count, byte count, values
        count = word
        entry = (address, count, None, False)
        nbytes = data[4] if len(data) >= 5 else -1
        payload = data[5:]
        if fc == 15:
            if not 1 <= count <= 1968 or nbytes != (count + 7) // 8 or len(payload) != nbytes:
                return b"", R.Exc.ILLEGAL_VALUE, entry
            if address + count > R.LIGHT_CHANNELS:
                return b"", R.Exc.ILLEGAL_ADDRESS, entry
            for k in range(count):
                self._lights[address + k] = bool(payload[k // 8] >> (k % 8) & 1)
        else:
            if not 1 <= count <= 123 or nbytes != 2 * count or len(payload) != nbytes:
                return b"", R.Exc.ILLEGAL_VALUE, entry
            exc, name, replay = self._write_holding(address, list(struct.unpack(f">{count}H", payload)), t)
            entry = (address, count, name, replay)
            if exc is not None:
                return b"", exc, entry
        return bytes((fc,)) + data[:4], None, entry

    # --- serving --------------------------------------------------------------------

    def serve(self, transport: str = "pty", *, port: int = 0, host: str = "127.0.0.1") -> str:
        """Start answering on a new pty link ("pty") or TCP listener ("socket");
        returns the URL a client opens."""
        if self._link is not None:
            raise RuntimeError(f"already serving on {self._link.url}")
        if transport == "pty":
            link: PtyLink | SocketLink = PtyLink(tap=self.faults)
        elif transport == "socket":
            link = SocketLink(port, host, tap=self.faults)
        else:
            raise ValueError(f"transport must be 'pty' or 'socket', got {transport!r}")
        try:
            slave = RtuSlave(link.device_path, self.unit_id, self.handle_pdu, self.baudrate).start()
        except Exception:
            link.close()
            raise
        self._link, self._slave = link, slave
        log.info("simulated turntable (unit %d) on %s", self.unit_id, link.url)
        return link.url

    def close(self) -> None:
        if self._slave is not None:
            self._slave.close()
            self._slave = None
        if self._link is not None:
            self._link.close()
            self._link = None

    def __enter__(self) -> SimTurntable:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _time_to_travel(move, distance: float) -> float:
    """When `move` has covered `distance` degrees (bisection; offset is monotonic)."""
    lo, hi = move.t0, move.t_end
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if abs(move.offset_at(mid)) < distance:
            lo = mid
        else:
            hi = mid
    return hi
