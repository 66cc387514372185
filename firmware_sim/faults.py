"""The simulated turntable's fault menu: what tests (and `station sim`) can make go wrong.

Line faults (drop, corrupt, silence, lateness) act on whole RTU frames in the link
between client and device (firmware_sim/pty_link.py calls `on_request`/`on_reply`),
below pymodbus's framing, as a bad cable would. Motor faults (stall, lost steps,
homing failure) are consumed by the simulated controller when a move or homing run
starts. Thread safe: tests arm faults from their thread while the link and the
server answer from theirs. `applied(fault)` counts how often each one actually fired,
so a test can check that the fault it armed really happened.
"""

from __future__ import annotations

import enum
import threading
from dataclasses import dataclass


class Fault(enum.Enum):
    DROP_REPLY = "drop_reply"  # the reply never leaves the device (the request did arrive)
    CORRUPT_CRC = "corrupt_crc"  # the reply's CRC is wrong
    SILENT = "silent"  # the device neither hears nor answers (times counts requests)
    LATE_REPLY = "late_reply"  # value: delay in seconds before the reply goes out
    STALL = "stall"  # value: degrees travelled before the motor stalls
    LOSE_STEPS = "lose_steps"  # value: degrees short of the target; reports arrival
    REFUSE_HOME = "refuse_home"  # homing runs 1.5 turns without an index, then fails


ALWAYS = None  # `times=ALWAYS`: stays armed until disarmed


@dataclass
class _Armed:
    times: int | None  # remaining firings, None = always
    value: float


class FaultMenu:
    """Armed faults, each with a remaining count (or always) and a value."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._armed: dict[Fault, _Armed] = {}
        self._applied: dict[Fault, int] = {f: 0 for f in Fault}

    def arm(self, fault: Fault, times: int | None = 1, value: float = 0.0) -> None:
        """Arm `fault` for the next `times` occasions (None: until disarmed)."""
        if times is not None and times < 1:
            raise ValueError(f"times must be >= 1 or None (always), got {times}")
        if fault in (Fault.LATE_REPLY, Fault.STALL, Fault.LOSE_STEPS) and value <= 0:
            raise ValueError(f"{fault.name} needs a positive value (s or deg), got {value}")
        with self._lock:
            self._armed[fault] = _Armed(times, float(value))

    def disarm(self, fault: Fault) -> None:
        with self._lock:
            self._armed.pop(fault, None)

    def clear(self) -> None:
        with self._lock:
            self._armed.clear()

    def armed(self, fault: Fault) -> bool:
        with self._lock:
            return fault in self._armed

    def applied(self, fault: Fault) -> int:
        with self._lock:
            return self._applied[fault]

    def take(self, fault: Fault) -> float | None:
        """Fire `fault` once if armed: its value (0.0 if it has none), else None."""
        with self._lock:
            return self._take_locked(fault)

    def _take_locked(self, fault: Fault) -> float | None:
        armed = self._armed.get(fault)
        if armed is None:
            return None
        if armed.times is not None:
            armed.times -= 1
            if armed.times <= 0:
                del self._armed[fault]
        self._applied[fault] += 1
        return armed.value

    # --- the link's tap (pty_link.Tap) ---------------------------------------------

    def on_request(self, data: bytes) -> bytes:
        with self._lock:
            if self._take_locked(Fault.SILENT) is not None:
                return b""  # one request chunk lost (one frame, as requests come whole)
        return data

    def on_reply(self, frame: bytes) -> tuple[bytes, float]:
        with self._lock:
            if Fault.SILENT in self._armed:
                return b"", 0.0
            if self._take_locked(Fault.DROP_REPLY) is not None:
                return b"", 0.0
            delay = self._take_locked(Fault.LATE_REPLY) or 0.0
            if self._take_locked(Fault.CORRUPT_CRC) is not None and len(frame) >= 2:
                frame = frame[:-2] + bytes([frame[-2] ^ 0xFF, frame[-1] ^ 0x5A])
            return frame, delay
