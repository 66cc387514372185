"""The turntable controller over Modbus RTU: moves verified against the encoder.

`ModbusTurntable` implements the `Turntable` and `Lights` protocols on the register
map of station/hardware/registers.py (docs/turntable-modbus.md). The endpoint is a
serial URL: a port or pty goes through pymodbus's serial client (which opens it with
`serial.serial_for_url`); `socket://HOST:PORT` goes through pymodbus's TCP client with
the RTU framer, so the same RTU frames (unit id, CRC) travel over the socket.

Every Modbus failure becomes a typed error whose message names the URL, the unit, the
register and what happened: `TurntableCommError` (no valid reply after the configured
retries), `TurntableFault` (the controller refuses or reports a fault, a stall, lost
steps, a move that never ends) and `HomingError`. Commands carry a sequence number,
so a command re-sent after a lost reply is not executed twice.

Thread safety: one request at a time on the bus, behind a lock that `stop()` and
`estop()` jump: they go on the wire next, ahead of any queued request, even while
another thread is in `wait_arrived` (which holds the bus only during each poll and
sleeps on the injected clock in between).
"""

from __future__ import annotations

import contextlib
import logging
import select
import socket
import threading
from collections.abc import Callable, Iterator

from station.clock import Clock, RealClock
from station.hardware import registers as R
from station.hardware.protocols import (HomingError, TurntableCommError, TurntableFault,
                                        TurntableStatus)
from station.hardware.serial_url import parse_serial_url

log = logging.getLogger(__name__)


class _BusLock:
    """A mutex with a fast lane: urgent holders go before every ordinary waiter."""

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._busy = False
        self._urgent_waiting = 0

    @contextlib.contextmanager
    def hold(self, urgent: bool = False) -> Iterator[None]:
        with self._cv:
            if urgent:
                self._urgent_waiting += 1
            try:
                while self._busy or (not urgent and self._urgent_waiting):
                    self._cv.wait()
            finally:
                if urgent:
                    self._urgent_waiting -= 1
            self._busy = True
        try:
            yield
        finally:
            with self._cv:
                self._busy = False
                self._cv.notify_all()


class ModbusTurntable:
    """The real turntable driver (and, over a simulator's URL, the simulated one)."""

    def __init__(self, url: str, unit_id: int = R.DEFAULT_UNIT, *, baudrate: int = 115200,
                 timeout_s: float = 0.3, retries: int = 3, poll_interval_s: float = 0.02,
                 arrival_tolerance_deg: float = 0.05, move_timeout_s: float = 10.0,
                 max_correction_attempts: int = 2, home_timeout_s: float = 60.0,
                 clock: Clock | None = None) -> None:
        self.endpoint = parse_serial_url(url)  # SerialUrlError (a ValueError) if bad
        if not 1 <= unit_id <= 247:
            raise ValueError(f"turntable unit_id {unit_id} is outside 1..247")
        if timeout_s <= 0 or poll_interval_s <= 0 or retries < 0:
            raise ValueError("turntable timeout_s and poll_interval_s must be > 0, retries >= 0")
        self.url = url
        self.unit_id = unit_id
        self.baudrate = baudrate
        self.timeout_s = timeout_s
        self.retries = retries
        self.poll_interval_s = poll_interval_s
        self.arrival_tolerance_deg = arrival_tolerance_deg
        self.move_timeout_s = move_timeout_s
        self.max_correction_attempts = max_correction_attempts
        self.home_timeout_s = home_timeout_s
        self.clock: Clock = clock or RealClock()
        self.firmware_version: int | None = None
        self._bus = _BusLock()
        self._state = threading.Lock()  # _seq, _target, _identified
        self._ident = threading.Lock()
        self._client = None
        self._identified = False
        self._seq = 0
        self._target: float | None = None  # the driver's chain of targets, deg
        self.shaper: tuple[tuple[float, float], ...] = ()  # impulses of every move (set_shaper)

    # --- transport ------------------------------------------------------------------

    def _where(self) -> str:
        return f"turntable at {self.url} (unit {self.unit_id})"

    def _open_client(self):
        from pymodbus.client import ModbusSerialClient, ModbusTcpClient
        from pymodbus.framer import FramerType

        ep = self.endpoint
        if ep.kind == "socket":
            client = ModbusTcpClient(ep.host, port=ep.port, framer=FramerType.RTU,
                                     timeout=self.timeout_s, retries=0)
        else:
            client = ModbusSerialClient(self.url, framer=FramerType.RTU, baudrate=self.baudrate,
                                        timeout=self.timeout_s, retries=0)
        # we retry and reconnect ourselves; pymodbus must not close on its own
        client.set_max_no_responses(1 << 30)
        if not client.connect():
            client.close()
            hint = ("is the controller (or `station sim`) listening there?" if ep.is_network
                    else "check the device path, permissions and that nothing else holds it")
            raise TurntableCommError(f"{self._where()}: cannot open the link: {hint}")
        return client

    def _drain(self, client) -> None:
        """Throw away bytes left from a late reply, so they can't answer this request."""
        sock = getattr(client, "socket", None)
        if isinstance(sock, socket.socket):
            with contextlib.suppress(OSError):
                while select.select([sock], [], [], 0)[0]:
                    if not sock.recv(4096):
                        break
        elif sock is not None and hasattr(sock, "reset_input_buffer"):
            with contextlib.suppress(OSError, ValueError):
                sock.reset_input_buffer()

    def _drop_client(self) -> None:
        if self._client is not None:
            with contextlib.suppress(OSError):
                self._client.close()
            self._client = None
        self._identified = False  # whatever answers next may be a rebooted controller

    def _transact(self, what: str, register: str, fc: int, call: Callable,
                  urgent: bool = False, size: int = 0):
        """One request with retries; the reply, or an ExceptionResponse to map.

        RTU has no transaction id: a reply of another function or size (a late answer
        to an earlier request) is discarded and the request re-sent."""
        from pymodbus.exceptions import ConnectionException, ModbusIOException

        attempts = self.retries + 1
        problems: list[str] = []
        for _ in range(attempts):
            with self._bus.hold(urgent):  # per attempt: an e-stop may cut in between
                if self._client is None:
                    self._client = self._open_client()
                client = self._client
                self._drain(client)
                try:
                    rsp = call(client)
                except ModbusIOException:
                    problems.append(f"no valid reply within {self.timeout_s:g} s")
                    continue
                except (ConnectionException, OSError) as e:
                    problems.append(f"link lost ({e})")
                    self._drop_client()
                    continue
            if rsp is None or (rsp.function_code & 0x7F) != fc:
                problems.append(f"reply to another request ({rsp})")
                continue
            if size and not self._is_exception(rsp) and len(rsp.registers) != size:
                problems.append(f"{len(rsp.registers)} registers in the reply, {size} asked")
                continue
            return rsp
        summary = problems[-1] if len(set(problems)) == 1 else "; ".join(problems)
        raise TurntableCommError(
            f"{self._where()}: {what} ({register}): {summary}, {attempts} attempt(s) "
            f"with a {self.timeout_s:g} s timeout: check the cable, power, baud rate and unit id",
            summary="turntable: no answer")

    @staticmethod
    def _is_exception(rsp) -> bool:
        return bool(rsp.function_code & 0x80)

    def _read_input(self, address: int, count: int, what: str, urgent: bool = False) -> list[int]:
        reg = R.register_name("input", address)
        rsp = self._transact(what, reg, 4, lambda c: c.read_input_registers(
            address, count=count, **R.unit_kwargs(self.unit_id)), urgent, size=count)
        if self._is_exception(rsp):
            raise TurntableCommError(f"{self._where()}: {what} ({reg}): the controller answered "
                                     f"{_exc_text(rsp.exception_code)}")
        return list(rsp.registers)

    def _ensure_identified(self) -> None:
        """Check that a turntable of our register map answers, once per connection."""
        if self._identified:
            return
        with self._ident:
            if self._identified:
                return
            dev_id, fw = self._read_input(R.Input.DEVICE_ID, 2, "identify the controller")
            if dev_id != R.DEVICE_ID_MAGIC:
                raise TurntableCommError(
                    f"{self._where()}: DEVICE_ID reads 0x{dev_id:04X}, expected 0x"
                    f"{R.DEVICE_ID_MAGIC:04X}: not a turntable controller (wrong port or unit?)")
            if fw >> 8 != R.MAP_MAJOR:
                raise TurntableCommError(
                    f"{self._where()}: firmware {fw >> 8}.{fw & 0xFF} speaks register map "
                    f"{fw >> 8}, this driver map {R.MAP_MAJOR}: update one of them")
            last_seq = self._read_input(R.Input.LAST_SEQ, 1, "read the command sequence")[0]
            with self._state:
                self._seq = last_seq
                self.firmware_version = fw
                self._identified = True

    # --- commands -------------------------------------------------------------------

    def _poll(self, what: str) -> R.PollBlock:
        return R.PollBlock.decode(self._read_input(R.Input.STATUS, R.POLL_COUNT, what))

    def _command(self, code: R.Command, arg_counts: int = 0, *, what: str,
                 urgent: bool = False) -> None:
        kw = R.unit_kwargs(self.unit_id)
        if code in R.IDEMPOTENT_COMMANDS:  # one short frame, no sequence needed
            fc, reg = 6, R.register_name("holding", R.Holding.CMD_CODE)
            call = lambda c: c.write_register(R.Holding.CMD_CODE, int(code), **kw)  # noqa: E731
        else:
            with self._state:
                self._seq = (self._seq + 1) & 0xFFFF
                block = R.command_block(code, self._seq, arg_counts)
            fc, reg = 16, R.register_name("holding", R.Holding.CMD_CODE)
            call = lambda c: c.write_registers(R.Holding.CMD_CODE, block, **kw)  # noqa: E731
        rsp = self._transact(f"{what} ({code.name})", reg, fc, call, urgent)
        if self._is_exception(rsp):
            self._raise_refused(code, rsp.exception_code, what)

    def _raise_refused(self, code: R.Command, exc: int, what: str) -> None:
        reason = _exc_text(exc)
        if exc in (R.Exc.ILLEGAL_ADDRESS, R.Exc.ILLEGAL_FUNCTION):
            raise TurntableCommError(f"{self._where()}: {what}: {code.name} answered {reason}")
        detail = ""
        if exc == R.Exc.REFUSED:
            st = self._poll("read why a command was refused")
            if st.status & R.StatusBit.FAULT:
                detail = (f": fault {R.fault_name(st.fault_code)} is latched "
                          "(clear_fault(), then home())")
            elif not st.status & R.StatusBit.HOMED:
                detail = ": not homed (home() first)"
        err = HomingError if code == R.Command.HOME else TurntableFault
        raise err(f"{self._where()}: {what}: {code.name} refused, {reason}{detail}")

    def _check_fault(self, st: R.PollBlock, doing: str) -> None:
        if not st.status & R.StatusBit.FAULT:
            return
        pos = R.counts_to_deg(st.position_counts)
        name = R.fault_name(st.fault_code)
        with self._state:
            self._target = None
        if st.fault_code == R.FaultCode.HOMING_FAILED:
            raise HomingError(f"{self._where()}: {doing}: no index mark found (fault {name}); "
                              "check the index sensor and its cable", summary="turntable: no index mark")
        if st.status & R.StatusBit.STALL:
            raise TurntableFault(f"{self._where()}: {doing}: the motor stalled at {pos:.2f} deg "
                                 f"(fault {name}): check for an obstruction, then "
                                 "clear_fault() and home()")
        raise TurntableFault(f"{self._where()}: {doing}: controller fault {name} at "
                             f"{pos:.2f} deg; clear_fault() and home() to go on")

    # --- Turntable protocol ---------------------------------------------------------

    def status(self) -> TurntableStatus:
        self._ensure_identified()
        st = self._poll("read status")
        return TurntableStatus(
            position_deg=R.counts_to_deg(st.position_counts),
            target_deg=R.counts_to_deg(st.target_counts),
            moving=bool(st.status & R.StatusBit.MOVING),
            homed=bool(st.status & R.StatusBit.HOMED),
            fault=bool(st.status & R.StatusBit.FAULT),
            stalled=bool(st.status & R.StatusBit.STALL),
            fault_code=st.fault_code,
        )

    def home(self) -> None:
        self._ensure_identified()
        self._command(R.Command.HOME, what="home")
        deadline = self.clock.now() + self.home_timeout_s
        while True:
            st = self._poll("wait for homing")
            if st.status & R.StatusBit.FAULT:
                try:
                    self._check_fault(st, "homing")
                except HomingError:
                    raise
                except TurntableFault as e:
                    raise HomingError(str(e), summary=e.summary) from None
            if not st.status & R.StatusBit.HOMING:
                if not st.status & R.StatusBit.HOMED:
                    raise HomingError(f"{self._where()}: homing ended without the HOMED bit "
                                      "(stopped while homing?)")
                with self._state:
                    self._target = 0.0
                return
            if self.clock.now() >= deadline:
                self.stop()
                raise HomingError(f"{self._where()}: homing did not finish within "
                                  f"{self.home_timeout_s:g} s; stopped")
            self.clock.sleep(self.poll_interval_s)

    def start_move_by(self, delta_deg: float) -> float:
        self._ensure_identified()
        with self._state:
            base = self._target
        if base is None:  # after a stop or fault: go on from where the encoder is
            base = R.counts_to_deg(self._poll("read the position").position_counts)
        target = R.counts_to_deg(R.deg_to_counts(base + delta_deg))
        code = R.Command.MOVE_SHAPED if len(self.shaper) > 1 else R.Command.MOVE_ABS
        self._command(code, R.deg_to_counts(target),
                      what=f"move by {delta_deg:g} deg to {target:.2f} deg")
        with self._state:
            self._target = target
        return target

    def wait_arrived(self, target_deg: float, on_poll: Callable[[], None] | None = None) -> float:
        """Poll until the move ends, verify the encoder, correct missed steps. `on_poll`
        runs between polls while the table moves (the daemon reads the stop keys there;
        whatever it raises leaves the wait)."""
        self._ensure_identified()
        doing = f"moving to {target_deg:.2f} deg"
        corrections = 0
        deadline = self.clock.now() + self.move_timeout_s
        while True:
            st = self._poll("wait for arrival")
            self._check_fault(st, doing)
            if not st.status & R.StatusBit.MOVING:
                pos = R.counts_to_deg(st.position_counts)
                error = target_deg - pos
                if abs(error) <= self.arrival_tolerance_deg:
                    return pos
                if corrections >= self.max_correction_attempts:
                    with self._state:
                        self._target = None
                    raise TurntableFault(
                        f"{self._where()}: {doing}: the encoder reads {pos:.2f} deg, "
                        f"{error:+.2f} deg short, after {corrections} correction move(s): "
                        "lost steps (slipping belt, load too heavy for the speed/acceleration?)")
                corrections += 1
                log.warning("%s: %s: encoder %.2f deg, %+.2f deg off: correction move %d",
                            self._where(), doing, pos, error, corrections)
                self._command(R.Command.MOVE_ABS, R.deg_to_counts(target_deg),
                              what=f"correct to {target_deg:.2f} deg")
                deadline = self.clock.now() + self.move_timeout_s
                continue
            if on_poll is not None:
                on_poll()
            if self.clock.now() >= deadline:
                self.stop()
                raise TurntableFault(f"{self._where()}: {doing}: still moving after "
                                     f"{self.move_timeout_s:g} s; stopped")
            self.clock.sleep(self.poll_interval_s)

    def move_by(self, delta_deg: float) -> float:
        return self.wait_arrived(self.start_move_by(delta_deg))

    def stop(self) -> None:
        """Decelerate to rest; goes ahead of anything queued on the bus."""
        self._command(R.Command.STOP, what="stop", urgent=True)
        with self._state:
            self._target = None

    def estop(self) -> None:
        """Halt now; the controller latches ESTOP until homed. Jumps the bus queue."""
        self._command(R.Command.ESTOP, what="emergency stop", urgent=True)
        with self._state:
            self._target = None

    def clear_fault(self) -> None:
        self._ensure_identified()
        self._command(R.Command.CLEAR_FAULT, what="clear the fault")
        with self._state:
            self._target = None

    def set_motion(self, speed_dps: float, accel_dps2: float) -> None:
        """Cruise speed and acceleration of the next moves (and of stop ramps)."""
        regs = [R.rate_to_reg(speed_dps, "speed_dps"), R.rate_to_reg(accel_dps2, "accel_dps2")]
        self._ensure_identified()
        reg = R.register_name("holding", R.Holding.SPEED)
        rsp = self._transact("set speed and acceleration", reg, 16, lambda c: c.write_registers(
            R.Holding.SPEED, regs, **R.unit_kwargs(self.unit_id)))
        if self._is_exception(rsp):
            raise TurntableFault(f"{self._where()}: speed {speed_dps:g} deg/s, acceleration "
                                 f"{accel_dps2:g} deg/s^2 refused: {_exc_text(rsp.exception_code)}")

    def set_shaper(self, impulses=None) -> None:
        """Shape every following move with `impulses` ((delay s, amplitude), amplitudes
        summing to 1; None or one impulse: unshaped). Writes the controller's shaper table;
        moves then go out as MOVE_SHAPED (corrections stay plain MOVE_ABS: they are tiny).
        Needs register map 1.1; older firmware is refused with a message saying so."""
        imp = tuple((float(t), float(a)) for t, a in (impulses or ()))
        self._ensure_identified()
        fw = self.firmware_version or 0
        if imp and (fw & 0xFF) < R.SHAPED_MOVES_MINOR:
            raise TurntableFault(f"{self._where()}: firmware {fw >> 8}.{fw & 0xFF} has no shaped moves "
                                 f"(MOVE_SHAPED needs map {R.MAP_MAJOR}.{R.SHAPED_MOVES_MINOR}): set "
                                 "scan.shaper: none in the profile, or update the firmware")
        if not imp and not self.shaper:
            return
        words = R.shaper_block(imp if len(imp) > 1 else ())
        reg = R.register_name("holding", R.Holding.SHAPER_COUNT)
        rsp = self._transact("set the move shaper", reg, 16, lambda c: c.write_registers(
            R.Holding.SHAPER_COUNT, words, **R.unit_kwargs(self.unit_id)))
        if self._is_exception(rsp):
            raise TurntableFault(f"{self._where()}: shaper table {imp} refused: {_exc_text(rsp.exception_code)}")
        self.shaper = imp if len(imp) > 1 else ()

    # --- Lights protocol ------------------------------------------------------------

    def set_lights(self, channels: dict[int, bool]) -> None:
        for ch in channels:
            if not isinstance(ch, int) or not 0 <= ch < R.LIGHT_CHANNELS:
                raise ValueError(f"light channel {ch!r} is outside 0..{R.LIGHT_CHANNELS - 1}")
        self._ensure_identified()
        kw = R.unit_kwargs(self.unit_id)
        for ch, on in sorted(channels.items()):
            rsp = self._transact(f"switch light {ch} {'on' if on else 'off'}", f"coil {ch}", 5,
                                 lambda c, ch=ch, on=on: c.write_coil(ch, bool(on), **kw))
            if self._is_exception(rsp):
                raise TurntableFault(f"{self._where()}: light coil {ch}: "
                                     f"{_exc_text(rsp.exception_code)}")

    def get_lights(self) -> dict[int, bool]:
        self._ensure_identified()
        rsp = self._transact("read the lights", "coil 0", 1, lambda c: c.read_coils(
            R.Coil.LIGHT_0, count=R.LIGHT_CHANNELS, **R.unit_kwargs(self.unit_id)))
        if self._is_exception(rsp):
            raise TurntableCommError(f"{self._where()}: reading the light coils: "
                                     f"{_exc_text(rsp.exception_code)}")
        return {i: bool(b) for i, b in enumerate(rsp.bits[:R.LIGHT_CHANNELS])}

    def close(self) -> None:
        with self._bus.hold(urgent=True):
            self._drop_client()
        with self._state:
            self._identified = False

    def __enter__(self) -> ModbusTurntable:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _exc_text(code: int) -> str:
    try:
        return f"exception {code:02X} {R.EXC_MEANING[R.Exc(code)]}"
    except (ValueError, KeyError):
        return f"exception {code:02X}"
