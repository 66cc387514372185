"""Kinematics of the simulated turntable: trapezoidal (and shaped) moves on a clock.

The simulated turntable (Modbus slave) plans each move here, and the synthetic world
reads the same plan to know the platter's angle and angular acceleration at any instant
(the seedling's sway is driven by that acceleration). State is a pure function of
time: nothing ticks in a thread, so a `VirtualClock` works unchanged. A shaped move
(MOVE_SHAPED) is the trapezoid convolved with the shaper's impulses: a sum of scaled,
delayed trapezoids, so its acceleration stays piecewise constant (overlapping segments,
which the sway model superposes).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass


@dataclass(frozen=True)
class Move:
    """One planned move: starts at `t0` from `start_deg`, travels `delta_deg`."""

    t0: float
    start_deg: float
    delta_deg: float
    v_max: float  # deg/s, > 0
    a_max: float  # deg/s^2, > 0

    @property
    def _sign(self) -> float:
        return 1.0 if self.delta_deg >= 0 else -1.0

    @property
    def phases(self) -> tuple[float, float, float]:
        """Durations of (accelerate, cruise, decelerate) in seconds."""
        d = abs(self.delta_deg)
        t_acc = self.v_max / self.a_max
        d_acc = 0.5 * self.a_max * t_acc**2
        if 2 * d_acc >= d:  # triangular profile: never reaches v_max
            t_acc = math.sqrt(d / self.a_max)
            return t_acc, 0.0, t_acc
        return t_acc, (d - 2 * d_acc) / self.v_max, t_acc

    @property
    def duration(self) -> float:
        return sum(self.phases)

    @property
    def t_end(self) -> float:
        return self.t0 + self.duration

    def offset_at(self, t: float) -> float:
        """Degrees travelled (signed) at time t."""
        ta, tc, td = self.phases
        a = self.a_max
        v_peak = a * ta
        s = t - self.t0
        if s <= 0:
            return 0.0
        if s < ta:
            d = 0.5 * a * s**2
        elif s < ta + tc:
            d = 0.5 * a * ta**2 + v_peak * (s - ta)
        elif s < ta + tc + td:
            r = s - ta - tc
            d = 0.5 * a * ta**2 + v_peak * tc + v_peak * r - 0.5 * a * r**2
        else:
            d = abs(self.delta_deg)
        return self._sign * d

    def velocity_at(self, t: float) -> float:
        ta, tc, td = self.phases
        s = t - self.t0
        v_peak = self.a_max * ta
        if s <= 0 or s >= ta + tc + td:
            return 0.0
        if s < ta:
            v = self.a_max * s
        elif s < ta + tc:
            v = v_peak
        else:
            v = v_peak - self.a_max * (s - ta - tc)
        return self._sign * v

    def accel_segments(self) -> list[tuple[float, float, float]]:
        """Piecewise-constant angular acceleration as (t_start, t_end, deg/s^2)."""
        ta, tc, td = self.phases
        sg = self._sign
        t1 = self.t0 + ta
        t2 = t1 + tc
        t3 = t2 + td
        out = [(self.t0, t1, sg * self.a_max)]
        out.append((t2, t3, -sg * self.a_max))
        return out


class MotionPlan:
    """The history of moves of one turntable, queried by time.

    `stop_at(t)` cuts the current move short with a full-deceleration ramp (a stop)
    or at once (an e-stop), as the real controller does.
    """

    def __init__(self, start_deg: float = 0.0) -> None:
        self._lock = threading.Lock()
        self._moves: list[Move] = []
        self._base_deg = start_deg
        self._history_limit = 64

    def plan(self, t0: float, delta_deg: float, v_max: float, a_max: float,
             impulses: tuple[tuple[float, float], ...] = ()) -> Move:
        """Plan a move at t0; with `impulses` ((delay s, amplitude) summing to 1) it is shaped."""
        with self._lock:
            start = self._angle_at_locked(t0)
            if self._moves and t0 < self._moves[-1].t_end:
                # a new target while moving: stop where we are, go from there
                self._truncate_locked(t0)
            if len(impulses) > 1:
                move: Move = ShapedMove(t0, start, delta_deg, v_max, a_max, tuple(impulses))
            else:
                move = Move(t0, start, delta_deg, v_max, a_max)
            self._moves.append(move)
            if len(self._moves) > self._history_limit:
                dropped = self._moves.pop(0)
                self._base_deg = dropped.start_deg + dropped.delta_deg
            return move

    def stop_at(self, t: float, a_stop: float | None = None) -> None:
        """Stop the current move at t: decelerate with a_stop, or halt at once if None."""
        with self._lock:
            if not self._moves or t >= self._moves[-1].t_end:
                return
            m = self._moves[-1]
            pos = m.start_deg + m.offset_at(t)
            v = m.velocity_at(t)
            self._moves.pop()
            if m.t0 < t:
                # keep the part already travelled as an exact prefix
                self._moves.append(_Prefix(m, t, halt=a_stop is None))
            if a_stop is not None and abs(v) > 1e-9:
                stop_d = v * abs(v) / (2 * a_stop)
                self._moves.append(_Ramp(t, pos, v, a_stop, stop_d))

    def _truncate_locked(self, t: float) -> None:
        m = self._moves.pop()
        self._moves.append(_Prefix(m, t))

    def _angle_at_locked(self, t: float) -> float:
        angle = self._base_deg
        for m in self._moves:
            if t < m.t0:
                break
            angle = m.start_deg + m.offset_at(t)
        return angle

    def angle_at(self, t: float) -> float:
        with self._lock:
            return self._angle_at_locked(t)

    def velocity_at(self, t: float) -> float:
        with self._lock:
            for m in reversed(self._moves):
                if m.t0 <= t:
                    return m.velocity_at(t)
            return 0.0

    def is_moving(self, t: float) -> bool:
        with self._lock:
            return bool(self._moves) and self._moves[-1].t0 <= t < self._moves[-1].t_end

    def moves(self) -> list[Move]:
        """The moves kept in the history (the last 64), oldest first."""
        with self._lock:
            return list(self._moves)

    def accel_segments(self, since: float = -math.inf) -> list[tuple[float, float, float]]:
        """All (t_start, t_end, deg/s^2) segments that end after `since`."""
        with self._lock:
            segs = [s for m in self._moves for s in m.accel_segments()]
        return [s for s in segs if s[1] > since and s[1] > s[0]]


@dataclass(frozen=True)
class ShapedMove(Move):
    """The trapezoid of (delta, v_max, a_max) convolved with `impulses`: the sum over
    impulses (t_i, A_i) of the trapezoid scaled by A_i and started t_i later."""

    impulses: tuple[tuple[float, float], ...] = ()

    def _parts(self) -> list[Move]:
        return [Move(self.t0 + t, 0.0, self.delta_deg * a, self.v_max * a, self.a_max * a)
                for t, a in self.impulses]

    @property
    def duration(self) -> float:
        return max(t for t, _ in self.impulses) + Move.duration.fget(self)

    def offset_at(self, t: float) -> float:
        if t >= self.t_end:
            return self.delta_deg
        return sum(p.offset_at(t) for p in self._parts())

    def velocity_at(self, t: float) -> float:
        return sum(p.velocity_at(t) for p in self._parts())

    def accel_segments(self) -> list[tuple[float, float, float]]:
        return sorted(s for p in self._parts() for s in p.accel_segments())


class _Prefix(Move):
    """A move cut at `t_cut`: identical to `move` before, standing still after."""

    def __init__(self, move: Move, t_cut: float, halt: bool = True) -> None:
        object.__setattr__(self, "_m", move)
        object.__setattr__(self, "_halt", halt)
        object.__setattr__(self, "_cut", max(move.t0, min(t_cut, move.t_end)))
        travelled = move.offset_at(self._cut)
        super().__init__(move.t0, move.start_deg, travelled, move.v_max, move.a_max)

    @property
    def duration(self) -> float:
        return self._cut - self._m.t0

    def offset_at(self, t: float) -> float:
        return self._m.offset_at(min(t, self._cut))

    def velocity_at(self, t: float) -> float:
        return self._m.velocity_at(t) if t < self._cut else 0.0

    def accel_segments(self) -> list[tuple[float, float, float]]:
        out = []
        for a, b, acc in self._m.accel_segments():
            if a < self._cut:
                out.append((a, min(b, self._cut), acc))
        v = self._m.velocity_at(self._cut - 1e-12) if self._cut > self._m.t0 else 0.0
        if self._halt and abs(v) > 1e-9:
            # an instantaneous halt: model as a 5 ms violent deceleration
            out.append((self._cut, self._cut + 0.005, -v / 0.005))
        return out


class _Ramp(Move):
    """A deceleration ramp from velocity v0 to rest (a controlled stop)."""

    def __init__(self, t0: float, start_deg: float, v0: float, a: float, d: float) -> None:
        object.__setattr__(self, "_v0", v0)
        object.__setattr__(self, "_a", a)
        super().__init__(t0, start_deg, d, abs(v0), a)

    @property
    def duration(self) -> float:
        return abs(self._v0) / self._a

    def offset_at(self, t: float) -> float:
        s = min(max(t - self.t0, 0.0), self.duration)
        sg = 1.0 if self._v0 >= 0 else -1.0
        return sg * (abs(self._v0) * s - 0.5 * self._a * s**2)

    def velocity_at(self, t: float) -> float:
        s = t - self.t0
        if s <= 0 or s >= self.duration:
            return 0.0
        sg = 1.0 if self._v0 >= 0 else -1.0
        return sg * (abs(self._v0) - self._a * s)

    def accel_segments(self) -> list[tuple[float, float, float]]:
        sg = 1.0 if self._v0 >= 0 else -1.0
        return [(self.t0, self.t0 + self.duration, -sg * self._a)]
