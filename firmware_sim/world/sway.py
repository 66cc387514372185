"""Seedling sway: the stem top as a damped oscillator driven by the platter's acceleration.

The first bending mode of the stem, x'' + 2ζω x' + ω² x = -ω² g α(t), where α is the
platter's angular acceleration (deg/s², piecewise constant, from
`MotionPlan.accel_segments()`) and g the static top deflection per unit acceleration.
The crown lags behind the platter, hence the minus sign. Piecewise-constant forcing has a
closed form (superposed step responses), so the displacement at any time is exact and
needs no time stepping: the renderer asks for one instant per frame and a VirtualClock
works unchanged. Displacement is horizontal along `direction_deg` (azimuth atan2(z, x) in
the plant frame, by default tangential to the rotation at the leaning crown).
"""

from __future__ import annotations

import math
from typing import Iterable

import numpy as np

Segments = Iterable[tuple[float, float, float]]

RHO_KG_M3 = 950.0  # fresh stem and needle tissue
NEEDLE_THICKNESS_MM = 0.5
LEAF_THICKNESS_MM = 0.25


class SwayModel:
    """Closed-form sway of the stem top (mm) for a history of constant-acceleration segments."""

    def __init__(self, natural_freq_hz: float, damping_ratio: float, gain_mm_per_deg_s2: float,
                 direction_deg: float = 0.0) -> None:
        if not natural_freq_hz > 0:
            raise ValueError(f"natural_freq_hz must be > 0, got {natural_freq_hz}")
        if not 0 < damping_ratio < 1:
            raise ValueError(f"damping_ratio must be in (0, 1) (an underdamped stem), got {damping_ratio}")
        if gain_mm_per_deg_s2 < 0:
            raise ValueError(f"gain_mm_per_deg_s2 must be >= 0, got {gain_mm_per_deg_s2}")
        self.natural_freq_hz = float(natural_freq_hz)
        self.damping_ratio = float(damping_ratio)
        self.gain_mm_per_deg_s2 = float(gain_mm_per_deg_s2)
        self.direction_deg = float(direction_deg)
        self.omega = 2 * math.pi * self.natural_freq_hz
        self.omega_d = self.omega * math.sqrt(1 - self.damping_ratio**2)
        self.sigma = self.damping_ratio * self.omega  # decay rate 1/s
        a = math.radians(self.direction_deg)
        self.direction = np.array([math.cos(a), 0.0, math.sin(a)])

    def __repr__(self) -> str:
        return (f"SwayModel(natural_freq_hz={self.natural_freq_hz:.4g}, damping_ratio={self.damping_ratio:.4g}, "
                f"gain_mm_per_deg_s2={self.gain_mm_per_deg_s2:.4g}, direction_deg={self.direction_deg:.4g})")

    def _step(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unit-static-gain step response and its derivative, zero for tau <= 0."""
        tau = np.asarray(tau, dtype=np.float64)
        pos = tau > 0
        tt = np.where(pos, tau, 0.0)
        e = np.exp(-self.sigma * tt)
        c, s = np.cos(self.omega_d * tt), np.sin(self.omega_d * tt)
        k = self.damping_ratio / math.sqrt(1 - self.damping_ratio**2)
        x = np.where(pos, 1.0 - e * (c + k * s), 0.0)
        v = np.where(pos, e * s * self.omega / math.sqrt(1 - self.damping_ratio**2), 0.0)
        return x, v

    def state(self, t, accel_segments: Segments) -> tuple[np.ndarray, np.ndarray]:
        """(x mm, dx/dt mm/s) along `direction` at time(s) t."""
        t = np.asarray(t, dtype=np.float64)
        seg = np.array([s for s in accel_segments if s[1] > s[0] and s[2] != 0], dtype=np.float64).reshape(-1, 3)
        if len(seg) == 0:
            return np.zeros_like(t), np.zeros_like(t)
        tt = t[..., None]
        xa, va = self._step(tt - seg[:, 0])
        xb, vb = self._step(tt - seg[:, 1])
        f = -self.gain_mm_per_deg_s2 * seg[:, 2]
        return ((xa - xb) * f).sum(axis=-1), ((va - vb) * f).sum(axis=-1)

    def scalar_mm(self, t, accel_segments: Segments) -> np.ndarray:
        """Signed top displacement along `direction` (mm) at time(s) t."""
        return self.state(t, accel_segments)[0]

    def displacement_mm(self, t: float, accel_segments: Segments) -> np.ndarray:
        """The (3,) top-of-stem displacement in the plant frame at time t."""
        return float(self.scalar_mm(float(t), list(accel_segments))) * self.direction

    def amplitude_mm(self, t: float, accel_segments: Segments) -> float:
        """Envelope of the free oscillation from the state at t (valid once forcing has ended)."""
        x, v = self.state(float(t), list(accel_segments))
        x, v = float(x), float(v)
        return math.hypot(x, (v + self.sigma * x) / self.omega_d)

    def decay_time_s(self, amplitude_mm: float, threshold_mm: float) -> float:
        """Time for a free oscillation of envelope `amplitude_mm` to fall below `threshold_mm`."""
        if threshold_mm <= 0:
            raise ValueError(f"threshold_mm must be > 0, got {threshold_mm}")
        if amplitude_mm <= threshold_mm:
            return 0.0
        return math.log(amplitude_mm / threshold_mm) / self.sigma

    def settle_time_s(self, threshold_mm: float, accel_segments: Segments | None = None) -> float:
        """Absolute time after which |displacement| stays below threshold (envelope bound).

        Without segments: the decay time of a swing of one static deflection at 1000 deg/s²,
        a rule-of-thumb figure for choosing settle waits.
        """
        if accel_segments is None:
            return self.decay_time_s(self.gain_mm_per_deg_s2 * 1000.0, threshold_mm)
        segs = [s for s in accel_segments if s[1] > s[0] and s[2] != 0]
        if not segs:
            return -math.inf
        t_end = max(s[1] for s in segs)
        return t_end + self.decay_time_s(self.amplitude_mm(t_end, segs), threshold_mm)


def crown_mass_kg(spec) -> float:
    """Fresh mass of the foliage (needles or leaves), from their count and size."""
    vol_mm3 = 0.0
    if spec.needles is not None:
        n = spec.needles
        count = n.fascicles * n.per_fascicle + sum(b.fascicles for b in spec.branches) * n.per_fascicle
        vol_mm3 += count * n.length_mm * n.width_mm * NEEDLE_THICKNESS_MM * 0.7
    if spec.leaves is not None:
        lf = spec.leaves
        vol_mm3 += lf.count * lf.length_mm * lf.width_mm * 0.62 * LEAF_THICKNESS_MM
    return vol_mm3 * 1e-9 * RHO_KG_M3


def foliage_area_mm2(spec) -> float:
    a = 0.0
    if spec.needles is not None:
        n = spec.needles
        count = n.fascicles * n.per_fascicle + sum(b.fascicles for b in spec.branches) * n.per_fascicle
        a += count * n.length_mm * n.width_mm * 0.6
    if spec.leaves is not None:
        a += spec.leaves.count * spec.leaves.length_mm * spec.leaves.width_mm * 0.62
    return a


def crown_radius_mm(spec) -> float:
    r = 0.0
    if spec.needles is not None:
        r = max(r, spec.needles.length_mm * math.sin(math.radians(min(spec.needles.angle_deg, 90.0))))
    if spec.leaves is not None:
        r = max(r, 0.5 * spec.leaves.length_mm * math.sin(math.radians(min(spec.leaves.angle_deg + 30, 90.0))))
    return r


def derive_sway(spec) -> SwayModel:
    """The sway model of a spec: its explicit `sway` values, the rest from size and stiffness.

    Frequency: a cantilever of the stem's effective diameter and Young's modulus carrying
    the crown near its top, f = sqrt(3EI / (M L^3)) / 2π (taller and thinner: lower).
    Damping: a structural part plus foliage drag growing with leaf area.
    Gain: an effective lever times the angular acceleration is a tangential acceleration;
    divided by ω² it is the static deflection. A centred plant on a smooth table would
    barely bend, but real tables jerk and vibrate at every step (the seed paper had to
    wait out the shaking), so the lever is phenomenological: lean + crown radius + a
    tenth of the stem height, which makes a typical seedling swing about a millimetre
    at the profiles' 180 deg/s² and a tall floppy one several mm.
    """
    st, sw = spec.stem, spec.sway
    L = st.height_mm
    if spec.leaves is not None:  # a grass seedling bends over the culm and the lower leaves
        L += 0.5 * spec.leaves.length_mm
    d_eff = 0.6 * st.ground_diameter_mm + 0.4 * st.top_diameter_mm
    E = st.stiffness_mpa * 1e6
    inertia = math.pi * (d_eff * 1e-3) ** 4 / 64
    k = 3 * E * inertia / (L * 1e-3) ** 3  # N/m at the top
    m_stem = RHO_KG_M3 * math.pi / 4 * (d_eff * 1e-3) ** 2 * L * 1e-3
    m_tip = 0.6 * crown_mass_kg(spec) + 0.24 * m_stem
    f = sw.natural_freq_hz if sw.natural_freq_hz is not None else math.sqrt(k / m_tip) / (2 * math.pi)
    zeta = sw.damping_ratio if sw.damping_ratio is not None else min(
        0.3, 0.03 + 0.025 * math.sqrt(foliage_area_mm2(spec) / 5000.0))
    if sw.gain_mm_per_deg_s2 is not None:
        g = sw.gain_mm_per_deg_s2
    else:
        lever = st.lean_mm + crown_radius_mm(spec) + 0.1 * L
        g = lever * math.radians(1.0) / (2 * math.pi * f) ** 2
    direction = sw.direction_deg if sw.direction_deg is not None else st.lean_azimuth_deg - 90.0
    return SwayModel(f, zeta, g, direction)
