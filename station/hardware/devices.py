"""What the daemon drives: one turntable controller (motion + lights), cameras, a panel.

Why here and not in the daemon: the factory that builds them (station/hardware/factory.py)
and the simulator that hands in its own cameras (firmware_sim/station.py) both need the
type, and the hardware layer must not import the daemon above it.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

from station.hardware.protocols import Camera, FrontPanel, HardwareError, Lights, Turntable

log = logging.getLogger("station.hardware")


@runtime_checkable
class TurntableController(Turntable, Lights, Protocol):
    """The station's motion controller: the turntable, its light channels and its input
    shaper (station/shaping.py impulses, or None for plain moves)."""

    def set_shaper(self, impulses: list[tuple[float, float]] | None = None) -> None: ...


@dataclass
class Devices:
    """The station's devices, built by station.hardware.factory.build_devices."""

    turntable: TurntableController
    cameras: dict[str, Camera]
    panel: FrontPanel | None = None
    # files every new scan folder gets at creation ({relative path: bytes}), e.g. the
    # simulator's ground_truth.json: the daemon adds them without knowing what they are
    scan_files: list[Callable[[], dict[str, bytes]]] = field(default_factory=list)

    def close(self) -> None:
        """Close every device; a failing one is logged and the others still closed."""
        parts: list[Camera | FrontPanel | TurntableController] = [*self.cameras.values()]
        if self.panel is not None:
            parts.append(self.panel)
        parts.append(self.turntable)
        for part in parts:
            try:
                part.close()
            except (HardwareError, OSError) as e:
                log.warning("closing %s: %s", type(part).__name__, e)
