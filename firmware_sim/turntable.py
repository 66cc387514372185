"""The simulated turntable controller: a pymodbus RTU slave with motion, encoder, faults.

It speaks the register map of station/hardware/registers.py over a pty link or a
socket:// listener (firmware_sim/pty_link.py), served by pymodbus in a background
thread. Its state is a pure function of the injected clock: a move is planned in a
`MotionPlan` when the command arrives, and status, encoder, homing completion and
stalls are worked out from `clock.now()` whenever a register is read, so a
`VirtualClock` runs a 72-view scan in seconds. The synthetic world reads `motion`
(platter angle and acceleration, which drive the seedling's sway) and `lights`.

Test hooks: `faults` (the FaultMenu, acting both on the wire and in the motor) and
`wire_log` (every request the controller received, with both time lines).
"""

from __future__ import annotations

import asyncio
import collections
import logging
import threading
import time
from dataclasses import dataclass

from pymodbus.constants import ExcCodes

from firmware_sim.faults import Fault, FaultMenu
from firmware_sim.motion import MotionPlan
from firmware_sim.pty_link import PtyLink, SocketLink
from station.clock import Clock
from station.hardware import registers as R

log = logging.getLogger(__name__)

MAX_SPEED_DPS = 360.0
HOMING_FAIL_TURNS = 1.5  # how far a homing run searches for the index before giving up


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
        self._link: PtyLink | SocketLink | None = None
        self._server_thread: _ServerThread | None = None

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
        if not R.INT32_MIN <= target <= R.INT32_MAX:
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

    def _write_command(self, fc: int, address: int, values: list[int],
                       t: float) -> tuple[R.Exc | None, str | None, bool]:
        """A write into the command block: (exception, command name, replay)."""
        block = dict(zip(range(address, address + len(values)), values))
        if R.Holding.CMD_CODE not in block:
            return None, None, False  # staging SEQ/ARG only: stored, nothing runs
        try:
            code = R.Command(block[R.Holding.CMD_CODE])
        except ValueError:
            return R.Exc.ILLEGAL_VALUE, f"unknown {block[R.Holding.CMD_CODE]}", False
        seq = block.get(R.Holding.CMD_SEQ)
        if seq is None and code not in R.IDEMPOTENT_COMMANDS:
            return R.Exc.ILLEGAL_VALUE, code.name, False  # moves need SEQ and ARG
        arg = 0
        if R.Holding.CMD_ARG_HI in block and R.Holding.CMD_ARG_LO in block:
            arg = R.join_int32(block[R.Holding.CMD_ARG_HI], block[R.Holding.CMD_ARG_LO])
        if seq is not None and seq == self._last_seq and code not in R.IDEMPOTENT_COMMANDS:
            return None, code.name, True  # a re-send after a lost reply: ack, don't redo
        exc = self._execute(code, arg, t)
        if exc is None and seq is not None:
            self._last_seq = seq
        return exc, code.name, False

    def handle(self, fc: int, address: int, count: int,
               values: list | None) -> tuple[list[int] | None, R.Exc | None]:
        """One register access: (input registers to present, exception)."""
        with self._lock:
            t = self.clock.now()
            self._update(t)
            exc, name, replay = None, None, False
            present = None
            if fc == 4:
                present = self._read_inputs(t)
            elif fc in (1, 3) or (fc in (5, 6, 15, 16) and values is None):
                pass  # reads (and pymodbus's read-back after a single write)
            elif fc in (6, 16) and address >= R.Holding.SHAPER_COUNT:
                if address + len(values) > R.Holding.SHAPER_COUNT + R.SHAPER_BLOCK_COUNT:
                    exc = R.Exc.ILLEGAL_ADDRESS
                else:
                    exc = self._write_shaper(address, list(values))
            elif fc in (6, 16):
                params = [v for i, v in enumerate(values)
                          if address + i <= R.Holding.HOMING_SPEED]
                if params:
                    exc = self._write_params(address, params)
                if exc is None and address + len(values) > R.Holding.CMD_CODE:
                    exc, name, replay = self._write_command(fc, address, list(values), t)
            elif fc in (5, 15):
                if address + len(values) > R.LIGHT_CHANNELS:
                    exc = R.Exc.ILLEGAL_ADDRESS
                else:
                    self._lights[address:address + len(values)] = [bool(v) for v in values]
            else:
                exc = R.Exc.ILLEGAL_ADDRESS  # discrete inputs are not part of the map
            if values is not None or fc in (1, 2, 3, 4):
                self.wire_log.append(WireEntry(time.monotonic(), t, fc, address, count,
                                               name, replay, int(exc or 0)))
            return present, exc

    async def _action(self, fc, start_address, address, count, registers, values):
        present, exc = self.handle(fc, address, count, values)
        if present is not None:
            registers[0:len(present)] = present  # input block starts at wire address 0
        if fc == 3 and address >= R.Holding.SHAPER_COUNT:
            off, at = address - R.Holding.SHAPER_COUNT, address - start_address
            registers[at:at + count] = self._shaper_words[off:off + count]
        elif fc == 3:
            registers[R.Holding.SPEED:R.Holding.HOMING_SPEED + 1] = [
                self._speed, self._accel, self._homing_speed]
        # pymodbus recognises only its own enum as "answer with an exception"
        return ExcCodes(int(exc)) if exc else None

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
        thread = _ServerThread(R.build_sim_device(self.unit_id, self._action),
                               link.device_path, self.baudrate)
        try:
            thread.start()
        except Exception:
            link.close()
            raise
        self._link, self._server_thread = link, thread
        log.info("simulated turntable (unit %d) on %s", self.unit_id, link.url)
        return link.url

    def close(self) -> None:
        if self._server_thread is not None:
            self._server_thread.stop()
            self._server_thread = None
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


class _ServerThread:
    """pymodbus's asyncio serial server, on its own loop in a daemon thread."""

    def __init__(self, device, port_path: str, baudrate: int) -> None:
        self._device = device
        self._path = port_path
        self._baudrate = baudrate
        self._loop = asyncio.new_event_loop()
        self._server = None
        self._thread = threading.Thread(target=self._run, name="sim-turntable-modbus",
                                        daemon=True)

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._loop.run_forever()
        self._loop.close()

    async def _listen(self):
        from pymodbus.framer import FramerType
        from pymodbus.server import ModbusSerialServer

        server = ModbusSerialServer(self._device, port=self._path, framer=FramerType.RTU,
                                    baudrate=self._baudrate)
        await server.serve_forever(background=True)
        return server

    def start(self) -> None:
        self._thread.start()
        fut = asyncio.run_coroutine_threadsafe(self._listen(), self._loop)
        try:
            self._server = fut.result(timeout=5.0)
        except Exception:
            self.stop()
            raise

    def stop(self) -> None:
        if self._server is not None and self._loop.is_running():
            fut = asyncio.run_coroutine_threadsafe(self._server.shutdown(), self._loop)
            try:
                fut.result(timeout=2.0)
            except (TimeoutError, asyncio.TimeoutError):
                log.warning("simulated turntable: server shutdown timed out")
            self._server = None
        if self._loop.is_running():
            self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=2.0)
