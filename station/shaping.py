"""Input shapers: moves that excite almost none of the seedling's sway.

A seedling on the platter is a damped oscillator driven by the platter's angular
acceleration (firmware_sim/world/sway.py models it; real stems behave alike). Convolving
a move's motion profile with a few impulses spaced by half the damped period cancels the
oscillation that each part of the move starts, as printers do (Klipper's input shaping,
after Singer & Seering 1990 and Singhose's EI shaper). The convolution of the controller's
trapezoid with the impulses is a sum of scaled, delayed trapezoids: the turntable
executes it as one MOVE_SHAPED command (docs/turntable-modbus.md); every speed and
acceleration stays within the unshaped move's (the amplitudes sum to 1).

- ZV: 2 impulses, +T/2 on every move, cancels the exact frequency; 10 % off leaves ~16 %.
- ZVD: 3 impulses, +T, 10 % off leaves ~2.5 %.
- EI: 3 impulses, +T, residual <= 5 % over about +-20 % of frequency.
"""

from __future__ import annotations

import math
from typing import Sequence

Impulses = tuple[tuple[float, float], ...]  # (delay s, amplitude), amplitudes sum to 1

SHAPERS = ("zv", "zvd", "ei")
EI_TOLERANCE = 0.05  # EI's vibration tolerance at the design frequency


def shaper(name: str, freq_hz: float, damping_ratio: float) -> Impulses:
    """The impulses of shaper `name` for a mode of natural frequency `freq_hz`."""
    if not freq_hz > 0:
        raise ValueError(f"shaper frequency must be > 0 Hz, got {freq_hz}")
    if not 0 <= damping_ratio < 1:
        raise ValueError(f"shaper damping ratio must be in [0, 1), got {damping_ratio}")
    df = math.sqrt(1.0 - damping_ratio**2)
    k = math.exp(-damping_ratio * math.pi / df)
    td = 1.0 / (freq_hz * df)  # damped period
    if name == "zv":
        a, t = [1.0, k], [0.0, 0.5 * td]
    elif name == "zvd":
        a, t = [1.0, 2 * k, k * k], [0.0, 0.5 * td, td]
    elif name == "ei":
        a1 = 0.25 * (1 + EI_TOLERANCE)
        a, t = [a1, 0.5 * (1 - EI_TOLERANCE) * k, a1 * k * k], [0.0, 0.5 * td, td]
    else:
        raise ValueError(f"unknown shaper {name!r} (expected one of {', '.join(SHAPERS)})")
    s = sum(a)
    return tuple((ti, ai / s) for ti, ai in zip(t, a))


def duration_s(impulses: Sequence[tuple[float, float]]) -> float:
    """How much longer a shaped move takes than the unshaped one."""
    return max((t for t, _ in impulses), default=0.0)


def residual_ratio(impulses: Sequence[tuple[float, float]], freq_hz: float, damping_ratio: float) -> float:
    """Residual vibration of the shaped move relative to the unshaped one, for a mode at
    `freq_hz` (how much a frequency error costs; 0 at the design point)."""
    w = 2 * math.pi * freq_hz
    wd = w * math.sqrt(1 - damping_ratio**2)
    tn = duration_s(impulses)
    c = sum(a * math.exp(-damping_ratio * w * (tn - t)) * math.cos(wd * t) for t, a in impulses)
    s = sum(a * math.exp(-damping_ratio * w * (tn - t)) * math.sin(wd * t) for t, a in impulses)
    return math.hypot(c, s)
