"""The station's front-panel driver: keypad + character LCD + LED + buzzer on a serial URL.

A reader thread owns the receive side so that key frames are acknowledged at once (the
panel repeats an un-acknowledged key, and an e-stop must not wait for the daemon's next
poll); `on_key` lets the daemon react to e-stop from that thread. Bad bytes are counted
by the shared FrameReader and never reach the caller. The LCD is written line by line
and only lines that changed are sent; when the panel says HELLO again (it rebooted) the
whole display, LED included, is sent again.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Callable

import serial

from station.clock import Clock
from station.hardware.panel_protocol import (
    Ack, Beep, FrameReader, Heartbeat, Hello, Key, LcdLine, Led, LED_STATES, MAX_LINES,
    MAX_TEXT, PanelFrame, Query, encode, sanitize_text,
)
from station.hardware.protocols import HardwareError, KeyEvent

log = logging.getLogger(__name__)


class PanelLinkError(HardwareError):
    """The panel's serial port cannot be opened or written."""


class SerialFrontPanel:
    """`FrontPanel` over `serial.serial_for_url(url)` (a tty, a pty path, socket://...)."""

    def __init__(self, url: str, clock: Clock, width: int = 20, lines: int = 4,
                 heartbeat_s: float = 1.0, link_timeout_s: float = 3.0,
                 baudrate: int = 115200, poll_interval_s: float = 0.005, reopen_s: float = 0.5,
                 on_key: Callable[[KeyEvent], None] | None = None) -> None:
        if not 1 <= width <= MAX_TEXT or not 1 <= lines <= MAX_LINES:
            raise ValueError(f"panel LCD {lines}x{width} is outside 1..{MAX_LINES} x 1..{MAX_TEXT}")
        self.url = url
        self.clock = clock
        self.width = width
        self.lines = lines
        self.heartbeat_s = heartbeat_s
        self.link_timeout_s = link_timeout_s
        self.baudrate = baudrate
        self.poll_interval_s = poll_interval_s
        self.reopen_s = reopen_s
        self.on_key = on_key
        self.hello: Hello | None = None  # what the panel said about itself
        self.reader = FrameReader()
        self._counts = {"keys": 0, "duplicate_keys": 0, "tx_frames": 0, "read_errors": 0,
                        "reconnects": 0}
        self._port: serial.SerialBase | None = None
        self._lock = threading.Lock()  # port writes, shared state
        self._display_lock = threading.RLock()  # show/set_led vs. redraw on HELLO
        self._keys: deque[KeyEvent] = deque(maxlen=256)
        self._recent_seqs: deque[tuple[int, float]] = deque(maxlen=32)
        self._shown: list[str | None] = [None] * lines
        self._led: str | None = None
        self._last_rx: float | None = None
        self._last_hb = float("-inf")
        self._started_at = clock.now()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._opened = False
        self._link_error = ""  # why the port is down while it is being reopened

    # --- life cycle -----------------------------------------------------------------

    def open(self) -> None:
        if self._opened:
            return
        self._port = self._open_port()
        self._opened = True
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="panel-reader", daemon=True)
        self._thread.start()
        self._send(Query())

    def _open_port(self) -> serial.SerialBase:
        try:
            return serial.serial_for_url(self.url, baudrate=self.baudrate, timeout=0,
                                         write_timeout=1.0)
        except (serial.SerialException, ValueError, OSError) as exc:
            raise PanelLinkError(f"front panel: cannot open {self.url}: {exc}") from exc

    def close(self) -> None:
        self._opened = False
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._port is not None:
            try:
                self._port.close()
            except (serial.SerialException, OSError) as exc:
                log.debug("front panel: close: %s", exc)
            self._port = None

    def __enter__(self) -> "SerialFrontPanel":
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- FrontPanel -----------------------------------------------------------------

    def poll_keys(self) -> list[KeyEvent]:
        with self._lock:
            keys = list(self._keys)
            self._keys.clear()
        return keys

    def show(self, lines: list[str]) -> None:
        """Write the LCD; lines are cut to the width, padded, and sent only if changed."""
        if len(lines) > self.lines:
            log.debug("front panel: %d lines for a %d-line LCD; the rest is dropped",
                      len(lines), self.lines)
        wanted = [sanitize_text(t, self.width).ljust(self.width) for t in list(lines)[: self.lines]]
        wanted += [" " * self.width] * (self.lines - len(wanted))
        with self._display_lock:
            for i, text in enumerate(wanted):
                if self._shown[i] != text:
                    self._send(LcdLine(i, text))
                    self._shown[i] = text

    @property
    def shown(self) -> list[str]:
        """The whole screen as last sent (padded lines), never a half-sent update: a
        client that sees these lines on the LCD sees the screen the station meant."""
        with self._display_lock:
            return list(self._shown)

    def set_led(self, state: str) -> None:
        if state not in LED_STATES:
            raise ValueError(f"LED state {state!r} is not one of {', '.join(LED_STATES)}")
        with self._display_lock:
            self._send(Led(state))
            self._led = state

    def beep(self, ms: int = 100) -> None:
        self._send(Beep(max(1, min(5000, int(ms)))))

    # --- status ---------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        """A frame from the panel arrived within link_timeout_s (on the clock)."""
        last = self._last_rx
        return last is not None and self.clock.now() - last <= self.link_timeout_s

    @property
    def stats(self) -> dict[str, int]:
        """Frames ok, rejected per reason, noise bytes, keys, duplicates, frames sent."""
        with self._lock:
            return {**self.reader.stats, **self._counts}

    # --- internals ------------------------------------------------------------------

    def _send(self, frame: PanelFrame) -> None:
        wire = encode(frame)
        with self._lock:
            if self._port is None:
                if self._opened:
                    raise PanelLinkError(f"front panel link on {self.url} is down"
                                         f" ({self._link_error}); reconnecting")
                raise PanelLinkError(f"front panel on {self.url} is not open (call open())")
            try:
                self._port.write(wire)
            except (serial.SerialException, OSError) as exc:
                raise PanelLinkError(f"front panel: write to {self.url} failed: {exc}") from exc
            self._counts["tx_frames"] += 1

    def _run(self) -> None:
        while not self._stop.is_set():
            port = self._port
            if port is None:  # the link went down (USB adapter unplugged ...)
                if not self._stop.wait(self.reopen_s):
                    self._try_reopen()
                continue
            try:
                data = port.read(256)
            except (serial.SerialException, OSError) as exc:
                self._drop_port(exc)
                continue
            now = self.clock.now()
            with self._lock:  # gaps inside a frame are wire time, hence monotonic
                frames = self.reader.feed(data, time.monotonic())
            for frame in frames:
                self._handle(frame, now)
            if now - self._last_hb >= self.heartbeat_s:
                self._last_hb = now
                self._send_quietly(Heartbeat(int((now - self._started_at) * 1000) % 2**32))
            if not data:
                self._stop.wait(self.poll_interval_s)

    def _drop_port(self, exc: BaseException) -> None:
        log.warning("front panel: read from %s failed (%s); reconnecting every %.1f s",
                    self.url, exc, self.reopen_s)
        with self._lock:
            self._counts["read_errors"] += 1
            port, self._port = self._port, None
            self._link_error = str(exc) or type(exc).__name__
        try:
            if port is not None:
                port.close()
        except (serial.SerialException, OSError) as close_exc:
            log.debug("front panel: closing the failed port: %s", close_exc)

    def _try_reopen(self) -> None:
        try:
            port = self._open_port()
        except PanelLinkError as exc:
            self._link_error = str(exc)
            return
        with self._lock:
            self._port = port
            self._counts["reconnects"] += 1
        log.info("front panel: %s reopened", self.url)
        self._send_quietly(Query())  # its HELLO makes the display be sent again

    def _send_quietly(self, frame: PanelFrame) -> None:
        try:
            self._send(frame)
        except PanelLinkError as exc:
            log.warning("%s", exc)

    def _handle(self, frame: PanelFrame, now: float) -> None:
        self._last_rx = now
        if isinstance(frame, Key):
            self._send_quietly(Ack(frame.seq))
            with self._lock:
                seen = any(s == frame.seq and now - t < 2.0 for s, t in self._recent_seqs)
                if seen:
                    self._counts["duplicate_keys"] += 1
                    return
                self._recent_seqs.append((frame.seq, now))
                self._counts["keys"] += 1
                event = KeyEvent(frame.key)
                self._keys.append(event)
            if self.on_key is not None:
                self.on_key(event)
        elif isinstance(frame, Hello):
            self.hello = frame
            with self._lock:
                self._recent_seqs.clear()  # a rebooted panel counts from 0 again
            self._redraw()

    def _redraw(self) -> None:
        """The panel (re)booted: its LCD is blank, so send everything again."""
        with self._display_lock:
            shown, self._shown = self._shown, [None] * self.lines
            try:
                if any(s is not None for s in shown):
                    self.show([s or "" for s in shown])
                if self._led is not None:
                    self.set_led(self._led)
            except PanelLinkError as exc:
                log.warning("%s", exc)
