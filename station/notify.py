"""systemd's notify protocol (sd_notify) and a watchdog that only pets while the loop lives.

`Type=notify` units get NOTIFY_SOCKET: a datagram socket (a path, or an abstract name
written with a leading '@') that takes newline-separated KEY=VALUE lines. Outside
systemd the variable is unset and every call is a no-op, so the daemon never needs to
know how it was started. The watchdog pings only while the main loop keeps calling
`tick()`: a hung loop (stuck driver call, deadlock) stops the pings and systemd
restarts the service, which is the point of WatchdogSec.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from typing import Mapping

log = logging.getLogger(__name__)


class SystemdNotifier:
    def __init__(self, environ: Mapping[str, str] | None = None):
        env = os.environ if environ is None else environ
        self._env = dict(env)
        addr = env.get("NOTIFY_SOCKET") or None
        if addr and addr.startswith("@"):
            addr = "\0" + addr[1:]
        self.address = addr
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()
        self._warned = False

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def notify(self, *lines: str) -> bool:
        """Send one datagram; False (and one warning) when systemd cannot be reached."""
        if self.address is None:
            return False
        msg = "\n".join(lines).encode("utf-8")
        with self._lock:
            try:
                if self._sock is None:
                    self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.sendto(msg, self.address)
                return True
            except OSError as e:
                if not self._warned:
                    log.warning("sd_notify to %r failed: %s", self.address, e)
                    self._warned = True
                return False

    def ready(self, status: str | None = None) -> bool:
        return self.notify("READY=1", *([f"STATUS={status}"] if status else []))

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text.replace(chr(10), ' ')}")

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str | None = None) -> bool:
        return self.notify("STOPPING=1", *([f"STATUS={status}"] if status else []))

    def extend_timeout(self, seconds: float) -> bool:
        """Ask for more start/stop time (homing a turntable can take a while)."""
        return self.notify(f"EXTEND_TIMEOUT_USEC={int(seconds * 1e6)}")

    def watchdog_interval(self) -> float | None:
        """How often to ping: half of WATCHDOG_USEC, as sd_watchdog_enabled(3) advises; None
        when no watchdog is set for this process."""
        usec = self._env.get("WATCHDOG_USEC")
        pid = self._env.get("WATCHDOG_PID")
        if not usec or (pid and pid.strip() != str(os.getpid())):
            return None
        try:
            v = int(usec)
        except ValueError:
            log.warning("ignoring WATCHDOG_USEC=%r (not an integer)", usec)
            return None
        return v / 2e6 if v > 0 else None

    def close(self) -> None:
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None


class Watchdog:
    """Sends WATCHDOG=1 every `interval` s from a thread, but only if the main loop has
    called `tick()` within `stale_after_s` (default 2 x interval)."""

    def __init__(self, notifier: SystemdNotifier, interval: float | None = None,
                 stale_after_s: float | None = None):
        self.notifier = notifier
        self.interval = interval if interval is not None else notifier.watchdog_interval()
        self.stale_after_s = stale_after_s if stale_after_s is not None else (
            2 * self.interval if self.interval else None)
        self._last_tick = time.monotonic()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.pings = 0
        self.missed = 0

    @property
    def enabled(self) -> bool:
        return bool(self.interval) and self.notifier.enabled

    def tick(self) -> None:
        """The main loop is alive (call it at least every interval)."""
        self._last_tick = time.monotonic()

    def start(self) -> "Watchdog":
        if self.enabled and self._thread is None:
            self.tick()
            self._thread = threading.Thread(target=self._run, name="sd-watchdog", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def _run(self) -> None:
        stalled = False
        while not self._stop.wait(self.interval):
            age = time.monotonic() - self._last_tick
            if age < self.stale_after_s:
                if self.notifier.watchdog():
                    self.pings += 1
                if stalled:
                    log.warning("main loop alive again after %.1f s", age)
                stalled = False
            else:
                self.missed += 1
                if not stalled:
                    log.error("main loop stalled for %.1f s: no watchdog ping (systemd will restart us)", age)
                    self.notifier.status(f"main loop stalled for {age:.0f} s")
                stalled = True

    def __enter__(self) -> "Watchdog":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def watchdog_interval(environ: Mapping[str, str] | None = None) -> float | None:
    """Half of WATCHDOG_USEC for this process (None without a watchdog)."""
    return SystemdNotifier(environ).watchdog_interval()
