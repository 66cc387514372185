"""One injectable clock for the daemon, the simulated devices and the world.

Everything that waits or time-stamps takes a `Clock`. Production uses `RealClock`.
Tests and batch benchmarks use `VirtualClock`: `sleep()` advances time at once, so a
72-view scan with settle waits runs in seconds of wall time while the settle logic
sees exactly the frames (the same simulated instants) it would see in real time.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol, runtime_checkable


@runtime_checkable
class Clock(Protocol):
    def now(self) -> float:
        """Seconds on a monotonic time line."""

    def sleep(self, seconds: float) -> None:
        """Let `seconds` pass on this clock."""


class RealClock:
    """Wall time (monotonic)."""

    def now(self) -> float:
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)


class WallClock:
    """Wall time (time.time): for times compared across processes and restarts, such as
    the job queue's leases; not monotonic, so never for measuring intervals."""

    def now(self) -> float:
        return time.time()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)


class VirtualClock:
    """Simulated time that moves only when someone sleeps (or `advance` is called).

    Thread safe: the simulated Modbus slave answers from its own thread and reads
    `now()` while the daemon's thread sleeps. Sleeping never blocks on wall time,
    except `real_pause_s`, a tiny real yield so that server threads get to run.
    """

    def __init__(self, start: float = 1000.0, real_pause_s: float = 0.0) -> None:
        self._t = float(start)
        self._lock = threading.Lock()
        self._real_pause_s = real_pause_s

    def now(self) -> float:
        with self._lock:
            return self._t

    def sleep(self, seconds: float) -> None:
        self.advance(seconds)
        if self._real_pause_s:
            time.sleep(self._real_pause_s)

    def advance(self, seconds: float) -> None:
        if seconds < 0:
            raise ValueError(f"cannot advance a clock by a negative time ({seconds} s)")
        with self._lock:
            self._t += seconds
