"""The simulated front panel: the device end of the panel protocol on a pseudo-terminal.

It behaves like the panel firmware in docs/front-panel.md: HELLO at boot and on QUERY,
a heartbeat every `heartbeat_s`, key frames repeated until acknowledged, an LCD, an LED
and a buzzer. The station opens `url` (the pty's slave path) with pyserial, so the
driver under test goes through the real termios path.

Test hooks act as the operator or as a bad cable: `press`, `type_digits`, `reboot`,
`inject` (raw bytes onto the wire) and the `sim_` fault switches. `stats` counts what
the panel rejected from the station (a correct driver leaves every reason at 0).
"""

from __future__ import annotations

import logging
import os
import select
import threading
import time
import tty

from station.clock import Clock, RealClock
from station.hardware.panel_protocol import (
    KEYS, PROTOCOL_VERSION, Ack, Beep, Clear, FrameReader, Heartbeat, Hello, Key, LcdLine,
    Led, PanelFrame, Query, encode,
)

log = logging.getLogger(__name__)

_POLL_S = 0.005


class SimulatedPanel:
    """Keypad + `rows` x `cols` LCD + LED + buzzer behind a pty. Thread safe."""

    def __init__(self, clock: Clock | None = None, cols: int = 20, rows: int = 4,
                 firmware: str = "sim-1.0", heartbeat_s: float = 1.0,
                 retransmit_s: float = 0.2, max_retransmits: int = 3) -> None:
        self.clock = clock or RealClock()
        self.cols, self.rows, self.firmware = cols, rows, firmware
        self.heartbeat_s = heartbeat_s
        self.retransmit_s = retransmit_s
        self.max_retransmits = max_retransmits
        self.reader = FrameReader()
        self.beeps: list[int] = []
        self.received: list[PanelFrame] = []  # every valid frame from the station
        # fault switches
        self.sim_ignore_acks = False  # keys are repeated as if no ACK arrived
        self.sim_mute = False  # the panel sends nothing (cable cut, panel hung)
        self._lock = threading.RLock()
        self._lcd = [" " * cols for _ in range(rows)]
        self._led = "off"
        self._seq = 0
        self._pending: dict[int, list] = {}  # seq -> [frame bytes, last sent, tries]
        self._acked: list[int] = []
        self._booted_at = self.clock.now()
        self._last_hb = float("-inf")
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # raw until the station's pyserial configures it
        os.set_blocking(self._master, False)
        self.url = os.ttyname(self._slave)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False

    # --- life cycle -----------------------------------------------------------------

    def start(self) -> "SimulatedPanel":
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="sim-panel", daemon=True)
            self._thread.start()
            self._send(self._hello())
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def close(self) -> None:
        self.stop()
        if self._closed:
            return  # never close a file descriptor number twice: it may be reused
        self._closed = True
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self) -> "SimulatedPanel":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- operator -------------------------------------------------------------------

    def press(self, key: str) -> int:
        """Press one key; returns the key frame's sequence number."""
        if key not in KEYS:
            raise ValueError(f"the panel has no key {key!r}; keys: {', '.join(KEYS)}")
        with self._lock:
            seq = self._seq
            self._seq = (self._seq + 1) % 256
            wire = encode(Key(seq, key))
            self._pending[seq] = [wire, self.clock.now(), 1]
        self._write(wire)
        return seq

    def type_digits(self, text: str) -> list[int]:
        """Press the digit keys of `text` in order ("P00123" types 0 0 1 2 3: the
        keypad has no letters, the station adds a plant id's prefix)."""
        return [self.press(c) for c in text if c.isdigit()]

    def reboot(self) -> None:
        """Power-cycle: blank LCD, LED off, sequence numbers from 0, HELLO again."""
        with self._lock:
            self._lcd = [" " * self.cols for _ in range(self.rows)]
            self._led, self._seq = "off", 0
            self._pending.clear()
            self._booted_at = self.clock.now()
        self._send(self._hello())

    def inject(self, raw: bytes) -> None:
        """Put raw bytes on the wire towards the station (line noise, bad frames)."""
        self._write(bytes(raw))

    # --- what the operator sees -----------------------------------------------------

    def lcd_lines(self) -> list[str]:
        with self._lock:
            return list(self._lcd)

    @property
    def led(self) -> str:
        with self._lock:
            return self._led

    @property
    def acked(self) -> list[int]:
        with self._lock:
            return list(self._acked)

    @property
    def pending(self) -> list[int]:
        """Sequence numbers of key frames not acknowledged yet."""
        with self._lock:
            return sorted(self._pending)

    @property
    def stats(self) -> dict[str, int]:
        with self._lock:
            return dict(self.reader.stats)

    # --- internals ------------------------------------------------------------------

    def _hello(self) -> Hello:
        return Hello(PROTOCOL_VERSION, self.firmware, self.cols, self.rows)

    def _write(self, data: bytes) -> None:
        if self.sim_mute:
            return
        view = memoryview(data)
        while view:
            try:
                n = os.write(self._master, view)
            except BlockingIOError:
                ready = select.select([], [self._master], [], 0.5)[1]
                if not ready:
                    log.warning("simulated panel: pty full, %d bytes dropped", len(view))
                    return
                continue
            except OSError as exc:
                log.debug("simulated panel: write failed: %s", exc)
                return
            view = view[n:]

    def _send(self, frame: PanelFrame) -> None:
        self._write(encode(frame))

    def _run(self) -> None:
        while not self._stop.is_set():
            ready = select.select([self._master], [], [], _POLL_S)[0]
            data = b""
            if ready:
                try:
                    data = os.read(self._master, 4096)
                except (BlockingIOError, InterruptedError):
                    data = b""
                except OSError:
                    data = b""  # no station has the slave open (EIO): nobody to hear
                    self._stop.wait(_POLL_S)
            now = self.clock.now()
            with self._lock:  # gaps inside a frame are wire time, hence monotonic
                frames = self.reader.feed(data, time.monotonic())
            for frame in frames:
                self._handle(frame)
            self._timers(now)

    def _timers(self, now: float) -> None:
        if now - self._last_hb >= self.heartbeat_s:
            self._last_hb = now
            self._send(Heartbeat(int((now - self._booted_at) * 1000) % 2**32))
        resend = []
        with self._lock:
            for seq, entry in list(self._pending.items()):
                wire, sent, tries = entry
                if now - sent < self.retransmit_s:
                    continue
                if tries > self.max_retransmits:
                    del self._pending[seq]  # given up, like the firmware
                    continue
                entry[1], entry[2] = now, tries + 1
                resend.append(wire)
        for wire in resend:
            self._write(wire)

    def _handle(self, frame: PanelFrame) -> None:
        with self._lock:
            self.received.append(frame)
            if isinstance(frame, LcdLine):
                if frame.line < self.rows:
                    self._lcd[frame.line] = frame.text[: self.cols].ljust(self.cols)
            elif isinstance(frame, Clear):
                self._lcd = [" " * self.cols for _ in range(self.rows)]
            elif isinstance(frame, Led):
                self._led = frame.state
            elif isinstance(frame, Beep):
                self.beeps.append(frame.ms)
            elif isinstance(frame, Ack) and not self.sim_ignore_acks:
                if self._pending.pop(frame.seq, None) is not None:
                    self._acked.append(frame.seq)
        if isinstance(frame, Query):
            self._send(self._hello())
