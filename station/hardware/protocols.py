"""The small interfaces the station's logic talks to, one per kind of hardware.

Each has a real driver and a simulated twin (in `firmware_sim/`, or the same driver
over a simulated transport). The daemon, the settle logic and the calibration
routines know only these protocols.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np


# --- errors ---------------------------------------------------------------------------

class HardwareError(Exception):
    """A device failed; the message says which device, what and what to check.

    `summary` is the operator's first words (what the panel's two lines can hold, e.g.
    "turntable: no index mark"); the message keeps every detail for the log."""

    def __init__(self, message: str, summary: str | None = None):
        super().__init__(message)
        self.summary = summary

    def for_operator(self) -> str:
        """The summary first (the panel shows the start), then the whole message."""
        return f"{self.summary} ({self})" if self.summary else str(self)


class TurntableError(HardwareError):
    """The turntable (or its Modbus link) failed."""


class TurntableCommError(TurntableError):
    """No valid Modbus reply after the configured retries (silence, CRC, timeouts)."""


class TurntableFault(TurntableError):
    """The controller reports a fault, or motion failed verification (stall, lost steps)."""


class HomingError(TurntableFault):
    """Homing did not complete."""


class CameraError(HardwareError):
    """A camera failed."""


class CameraTimeout(CameraError):
    """No frame arrived within the grab timeout."""


class CameraLost(CameraError):
    """The device disappeared (unplugged, power loss) and could not be reopened."""


# --- turntable ------------------------------------------------------------------------

@dataclass(frozen=True)
class TurntableStatus:
    position_deg: float
    target_deg: float
    moving: bool
    homed: bool
    fault: bool
    stalled: bool
    fault_code: int = 0


@runtime_checkable
class Turntable(Protocol):
    def home(self) -> None:
        """Find the index mark; afterwards position_deg is 0."""

    def start_move_by(self, delta_deg: float) -> float:
        """Start a relative move without waiting; returns the commanded target angle."""

    def wait_arrived(self, target_deg: float, on_poll: Callable[[], None] | None = None) -> float:
        """Wait for the move to end and verify the encoder against the target (retrying
        a short correction on missed steps); returns the encoder angle. `on_poll` runs
        between status polls while the table moves: the caller's abort hook (it stops
        the motor itself and raises to leave the wait)."""

    def move_by(self, delta_deg: float) -> float:
        """start_move_by + wait_arrived."""

    def status(self) -> TurntableStatus:
        ...

    def stop(self) -> None:
        """Decelerate to rest."""

    def estop(self) -> None:
        """Cut motion at once; the controller latches a fault until homed again."""

    def clear_fault(self) -> None:
        """Acknowledge a latched fault (the table must be homed again before moving)."""

    def set_motion(self, speed_dps: float, accel_dps2: float) -> None:
        """Speed and acceleration of the following moves (the profile's values)."""

    def close(self) -> None: ...


@runtime_checkable
class Lights(Protocol):
    def set_lights(self, channels: dict[int, bool]) -> None:
        """Switch strip-light channels (index -> on)."""


# --- cameras --------------------------------------------------------------------------

@dataclass
class CameraSettings:
    width: int | None = None
    height: int | None = None
    pixel_format: str | None = None
    exposure_us: float | None = None
    gain_db: float | None = None
    trigger: bool | None = None  # software trigger per grab where the device has one


@dataclass
class ConfigureReport:
    applied: dict[str, object] = field(default_factory=dict)
    unsupported: dict[str, str] = field(default_factory=dict)  # name -> why not set


@dataclass
class Frame:
    image: np.ndarray  # H x W x 3 uint8 RGB
    timestamp: float  # on the station's clock
    camera: str
    meta: dict = field(default_factory=dict)


@runtime_checkable
class Camera(Protocol):
    name: str

    def open(self) -> None: ...

    def configure(self, settings: CameraSettings) -> ConfigureReport: ...

    def grab(self, timeout_s: float) -> Frame:
        """One frame (triggered if the device supports it); CameraTimeout, CameraLost."""

    def close(self) -> None: ...


@runtime_checkable
class TriggeredCamera(Camera, Protocol):
    """A camera whose exposure can be started by one call and its frame fetched by
    another, so that several cameras expose at the same instant (`grab_together`): each
    view of a capture then shows the plant at one moment, and the capture costs one
    exposure, not one per camera. `grab` is the two in a row."""

    def trigger_exposure(self) -> None:
        """Start an exposure now (a software trigger; a new one replaces one not collected)."""

    def collect(self, timeout_s: float) -> Frame:
        """The frame of the last `trigger_exposure`, stamped at its trigger (or a fresh
        grab when none is pending); CameraTimeout, CameraLost."""


def grab_together(cameras: "list[Camera]", timeout_s: float) -> list[Frame]:
    """One frame per camera, in order: every TriggeredCamera is triggered first, then each
    frame is collected (or grabbed, for a camera that cannot be triggered apart)."""
    triggered = [isinstance(c, TriggeredCamera) for c in cameras]
    for c, t in zip(cameras, triggered):
        if t:
            c.trigger_exposure()
    return [c.collect(timeout_s) if t else c.grab(timeout_s) for c, t in zip(cameras, triggered)]


# --- front panel ----------------------------------------------------------------------

@dataclass(frozen=True)
class KeyEvent:
    key: str  # "start", "stop", "up", "down", "ok", "back", "estop", "0".."9"


@runtime_checkable
class FrontPanel(Protocol):
    def poll_keys(self) -> list[KeyEvent]:
        """Keys pressed since the last poll (never blocks, never raises on bad frames)."""

    def show(self, lines: list[str]) -> None:
        """Write the LCD (lines are cut to the display width)."""

    def set_led(self, state: str) -> None:
        """"off", "green", "amber", "red", or "blink-red"."""

    def beep(self, ms: int = 100) -> None: ...

    def close(self) -> None: ...
