"""Timing of a mission run: speed ramps and the speed profile s(t) along a curve. Used by the
planner (:mod:`autopilot.mission.planner`) and the actions; no mission state here.

Timing along the curve. The curve is re-parameterised by arc length (a quintic Hermite table of
u(s) with exact derivatives), and flown with a speed profile s(t) made of cubic-Hermite speed
ramps (continuous acceleration, bounded jerk: |a| <= ``ACC_MAX_M_S2``, |jerk| <=
``JERK_MAX_M_S3``) and cruise at the commanded speed. Where the curve needs it the speed is
lowered over that stretch only, so that the centripetal acceleration stays within
``LAT_ACC_MAX_M_S2`` and the climb / descent rate within the vertical limit: a backward pass
over these speed zones makes every slow-down end where its zone begins and the final one end
at rest at the last point. Position = p(s(t)), velocity = p'(s) s', acceleration =
p''(s) s'^2 + p'(s) s'', so the speed along the path is the commanded speed to ~1e-9 in cruise
and velocity and acceleration agree with finite differences of the position.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["SpeedProfile", "ramp_time", "ACC_MAX_M_S2", "JERK_MAX_M_S3"]

ACC_MAX_M_S2 = 0.5  # tangential acceleration of speed ramps
JERK_MAX_M_S3 = 1.0  # jerk of speed ramps
_MIN_SPEED_M_S = 1e-3


# ======================================================================= speed profiles
def _hermite(v0: float, a0: float, v1: float, T: float, x: float) -> tuple[float, float, float]:
    """Cubic-Hermite speed from (v0, a0) to (v1, 0) over T: (distance, speed, acceleration)
    at x = tau / T in [0, 1]."""
    x2, x3 = x * x, x * x * x
    v = v0 * (2 * x3 - 3 * x2 + 1) + a0 * T * (x3 - 2 * x2 + x) + v1 * (3 * x2 - 2 * x3)
    a = (v0 * (6 * x2 - 6 * x) + a0 * T * (3 * x2 - 4 * x + 1) + v1 * (6 * x - 6 * x2)) / T
    x4 = x2 * x2
    s = T * (v0 * (0.5 * x4 - x3 + x) + a0 * T * (0.25 * x4 - 2.0 * x3 / 3.0 + 0.5 * x2)
             + v1 * (x3 - 0.5 * x4))
    return s, v, a


def ramp_time(v0: float, a0: float, v1: float, a_max: float = ACC_MAX_M_S2,
              j_max: float = JERK_MAX_M_S3) -> float:
    """Shortest duration of a cubic-Hermite speed ramp (v0, a0) -> (v1, 0) with |a| <= a_max
    (or |a0| if larger) and |jerk| <= j_max; when braking to 0 with a0 < 0 it never exceeds
    3 v0 / |a0| (the speed would turn negative)."""
    dv = v1 - v0
    if abs(dv) < 1e-12 and abs(a0) < 1e-12:
        return 0.0
    T = max(1.5 * abs(dv) / a_max, math.sqrt(6.0 * abs(dv) / j_max), 1e-3)
    a_lim = max(a_max, abs(a0)) * (1.0 + 1e-9)
    for _ in range(200):
        j0 = abs(-6.0 * v0 - 4.0 * a0 * T + 6.0 * v1) / T ** 2
        j1 = abs(6.0 * v0 + 2.0 * a0 * T - 6.0 * v1) / T ** 2
        xs = [0.0, 1.0]
        qa = 3.0 * a0 * T  # a(x) * T = a0T(3x^2-4x+1) + 6 dv (x - x^2): vertex of the parabola
        qa2 = qa - 6.0 * dv
        if abs(qa2) > 1e-15:
            xv = (4.0 * a0 * T - 6.0 * dv) / (2.0 * qa2)
            if 0.0 < xv < 1.0:
                xs.append(xv)
        amax = max(abs(_hermite(v0, a0, v1, T, x)[2]) for x in xs)
        if j0 <= j_max * (1 + 1e-9) and j1 <= j_max * (1 + 1e-9) and amax <= a_lim:
            break
        T *= 1.05
    if v1 == 0.0 and a0 < 0.0 and v0 > 0.0:
        T = min(T, 3.0 * v0 / -a0)
    return T


def _ramp_distance(v0: float, v1: float, a_max: float, j_max: float) -> float:
    return 0.5 * ramp_time(v0, 0.0, v1, a_max, j_max) * (v0 + v1)


@dataclass(frozen=True)
class _Piece:
    t0: float
    T: float
    s0: float
    v0: float
    a0: float
    v1: float
    t_end: float


class SpeedProfile:
    """s(t) along a path: cubic-Hermite speed pieces (continuous speed and acceleration)."""

    def __init__(self, pieces: list[_Piece], length_m: float):
        self.pieces = pieces
        self.length_m = length_m
        self.duration_s = pieces[-1].t_end if pieces else 0.0

    @classmethod
    def rest_to_rest(cls, length_m: float, zones: list[tuple[float, float]],
                     a_max: float = ACC_MAX_M_S2, j_max: float = JERK_MAX_M_S3
                     ) -> "SpeedProfile":
        """From rest at s = 0 to rest at s = length_m. ``zones``: (s_start, speed limit) sorted
        by s_start, the first at 0: the limit from s_start on. Slow-downs end at the start of
        the slower zone, speed-ups begin at the start of the faster one; a backward pass
        lowers the speed wherever a later limit or the final stop could not be reached in
        time, then a forward pass takes in each zone the highest speed that fits."""
        L = float(length_m)
        if L <= 1e-9:
            return cls([], max(L, 0.0))
        zl: list[list[float]] = []
        for s_k, v_k in sorted(zones, key=lambda z: z[0]):
            s_k = max(float(s_k), 0.0)
            if s_k >= L - 1e-9:
                continue
            if zl and s_k - zl[-1][0] < 1e-9:
                zl[-1][1] = float(v_k)  # several at one point: the last one counts
            else:
                zl.append([s_k, float(v_k)])
        if not zl or zl[0][0] > 0.0:
            zl.insert(0, [0.0, zl[0][1] if zl else _MIN_SPEED_M_S])
        n = len(zl)
        starts = [z[0] for z in zl] + [L]
        limit = [max(z[1], _MIN_SPEED_M_S) for z in zl]

        def dist(va: float, vb: float) -> float:
            return _ramp_distance(va, vb, a_max, j_max)

        def largest(lo: float, hi: float, ok) -> float:
            if ok(hi):
                return hi
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                if ok(mid):
                    lo = mid
                else:
                    hi = mid
            return lo

        # backward: the highest speed at each zone start from which every later limit (and
        # the stop at L) can still be met
        entry_cap = [0.0] * (n + 1)
        for k in range(n - 1, -1, -1):
            length, nxt = starts[k + 1] - starts[k], entry_cap[k + 1]
            entry_cap[k] = limit[k] if limit[k] <= nxt else largest(
                nxt, limit[k], lambda u: dist(u, nxt) <= length)
        # forward: in each zone, speed up from the entry speed to the highest cruise speed
        # that still leaves room to slow down to the next zone's cap
        pieces: list[_Piece] = []
        t = 0.0
        e = 0.0
        for k in range(n):
            s_a, s_b = starts[k], starts[k + 1]
            length, cap_next = s_b - s_a, entry_cap[k + 1]

            def fits(v: float) -> bool:
                return dist(e, v) + (dist(v, cap_next) if v > cap_next else 0.0) <= length

            v = largest(e, max(limit[k], e), fits)
            if v <= 0.0:
                v = min(limit[k], 1e-6)
            x = min(v, cap_next)
            T_up = ramp_time(e, 0.0, v, a_max, j_max)
            T_dn = ramp_time(v, 0.0, x, a_max, j_max)
            d_up, d_dn = 0.5 * T_up * (e + v), 0.5 * T_dn * (v + x)
            s = s_a
            if T_up > 0.0:
                pieces.append(_Piece(t, T_up, s, e, 0.0, v, t + T_up))
                t, s = t + T_up, s + d_up
            cruise = s_b - d_dn - s
            if cruise > 1e-12:
                T_c = cruise / v
                pieces.append(_Piece(t, T_c, s, v, 0.0, v, t + T_c))
                t, s = t + T_c, s + cruise
            if T_dn > 0.0:
                pieces.append(_Piece(t, T_dn, s, v, 0.0, x, t + T_dn))
                t = t + T_dn
            e = x
        prof = cls(pieces, L)
        prof._fix_end(L)
        return prof

    def _fix_end(self, L: float) -> None:
        """Absorb the rounding of the last piece so that the profile ends exactly at L."""
        if not self.pieces:
            return
        p = self.pieces[-1]
        end = p.s0 + _hermite(p.v0, p.a0, p.v1, p.T, 1.0)[0]
        if abs(end - L) > 1e-6 and p.v0 > 0 and p.v1 == 0.0 and p.a0 == 0.0:
            T = 2.0 * (L - p.s0) / p.v0  # distance of a rest ramp = T v0 / 2
            if T > 0:
                self.pieces[-1] = _Piece(p.t0, T, p.s0, p.v0, 0.0, 0.0, p.t0 + T)
                self.duration_s = p.t0 + T
        self.length_m = L

    def eval(self, tau_s: float) -> tuple[float, float, float]:
        """(s, speed, acceleration) at tau_s since the start (clamped to the profile)."""
        if not self.pieces:
            return 0.0, 0.0, 0.0
        if tau_s >= self.duration_s:
            p = self.pieces[-1]
            return min(p.s0 + _hermite(p.v0, p.a0, p.v1, p.T, 1.0)[0], self.length_m), 0.0, 0.0
        tau = max(tau_s, 0.0)
        lo, hi = 0, len(self.pieces) - 1
        while lo < hi:  # the piece with t0 <= tau < t_end
            mid = (lo + hi + 1) // 2
            if self.pieces[mid].t0 <= tau:
                lo = mid
            else:
                hi = mid - 1
        p = self.pieces[lo]
        ds, v, a = _hermite(p.v0, p.a0, p.v1, p.T, (tau - p.t0) / p.T)
        return p.s0 + ds, v, a

    def braked(self, tau_s: float, a_max: float = ACC_MAX_M_S2, j_max: float = JERK_MAX_M_S3
               ) -> "SpeedProfile":
        """This profile until tau_s, then a ramp from the speed and acceleration at tau_s down
        to rest (or this profile, when it stops sooner anyway)."""
        if tau_s >= self.duration_s or not self.pieces:
            return self
        s, v, a = self.eval(tau_s)
        T = ramp_time(v, a, 0.0, a_max, j_max)
        stop_s = s + _hermite(v, a, 0.0, T, 1.0)[0] if T > 0 else s
        if stop_s >= self.length_m - 1e-9:
            return self
        kept = []
        for p in self.pieces:
            if p.t0 >= tau_s:
                break
            kept.append(_Piece(p.t0, p.T, p.s0, p.v0, p.a0, p.v1, min(p.t_end, tau_s)))
        if T > 0:
            kept.append(_Piece(tau_s, T, s, v, a, 0.0, tau_s + T))
        out = SpeedProfile(kept, stop_s)
        out.duration_s = tau_s + T
        return out
