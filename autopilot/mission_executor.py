"""Mission executor: the stored mission as a smooth, time-parameterised reference.

The commander (:mod:`autopilot.commander`) calls :meth:`MissionExecutor.start` when MISSION
mode is entered and :meth:`MissionExecutor.reference` once per control step; the reference
(layout R_* of :mod:`autopilot.control.layout`: position ENU m, velocity m/s, acceleration
m/s^2, yaw rad; README "Conventions") feeds the backstepping feed-forward, so position,
velocity and acceleration are exact derivatives of one another and continuous. ``reference``
returns False while the mission runs, True when it has ended (the commander holds the last
reference) and ``Mode.LAND`` / ``Mode.RTL`` to hand over to the commander's landing / return.

How the items are flown (one *action* at a time, each starting and ending at rest, so every
junction is continuous in position, velocity and acceleration):

* NAV_TAKEOFF: a vertical climb at the current horizontal position to the item's altitude
  above home at the climb speed (MPC_Z_VEL_MAX_UP or a DO_CHANGE_SPEED climb speed); nothing
  when already that high. The item's lat/lon are not used.
* A *run*: consecutive NAV_WAYPOINT / NAV_SPLINE_WAYPOINT items without a hold (and the
  DO_CHANGE_SPEED and DO_JUMP items between them, jumps unrolled with their repeat counts) is
  one curve through the point where the vehicle is at rest and the waypoints, flown at the
  commanded speed (DO_CHANGE_SPEED ground/air speed, default MPC_XY_VEL_MAX) along the curve.
  A run ends at a waypoint with a hold (param1 > 0 s), a NAV_LOITER_TIME (its position, then
  param1 s), a waypoint with autocontinue 0 (the mission then pauses: HOLD until MISSION is
  started again), the point above a NAV_LAND, before a NAV_TAKEOFF or NAV_RETURN_TO_LAUNCH, at
  the end of the mission, after ``MAX_RUN_POINTS`` points, and at a *corner*: a waypoint where
  the path turns by more than ``SHARP_TURN_DEG`` (60 deg) or whose legs differ in length by
  more than ``SPACING_RATIO_MAX`` (4x). Waypoints that turn gently at an even spacing sample a
  smooth path (the paper's helix turns 15 deg per waypoint); through sparse corners a spline
  is a poor path (one through the 2 m square's corners bulges 0.67 m outside it, and uneven
  spacing makes it ring by metres), so a corner is a stop and the legs meet there.
* A waypoint within its acceptance radius (at most ``MERGE_TOL_M``) of the point before it,
  e.g. of where the vehicle is, is reached there (no separate point).
* Holds and loiters keep the position (reference at rest) for their time.
* NAV_LAND: the run ends above the landing point (at the altitude reached), then LAND is handed
  to the commander (descent, touchdown detection, disarm). NAV_RETURN_TO_LAUNCH: RTL is handed
  over. Items after either are not flown.
* Waypoint yaw (param4, heading in degrees, NaN: keep) is reached at the waypoint, blended
  smoothly along the leg before it; a takeoff's yaw during its climb.
* ArduPilot's home row as item 0 (:func:`autopilot.missions.is_home_item`) is not flown.

The curve of a run. MISSION_ITEM_INT carries lat/lon as int32 degE7, a resolution of 11 mm
north and 7.5 mm east here (a uniform rounding error of sigma = step / sqrt(12)); an
interpolating spline through rounded points wiggles by that much. The curve is therefore a
penalised least-squares quintic spline (C4: smooth acceleration and jerk) fitted to the
points with weights 1 / sigma (sigma per item and axis from how its coordinates were carried,
:func:`autopilot.missions.position_sigmas_m`), with the smoothing chosen so that the weighted
residual is ``RESIDUAL_FRACTION`` * n (the discrepancy principle: the curve stays within the
points' own resolution), and the start point (where the vehicle is at rest) held exactly. The
penalty is not the usual one: a plain smoothing spline penalises curvature and so shrinks every
turn (by 8 to 15 mm on the paper's helix at that residual). Here each horizontal axis is
penalised by the change of its turn, the integral of (x''' + w(u)^2 x')^2, w being the turn
rate of the horizontal tangent (from a first fit with w = 0); arcs, circles and helices (the
shapes of coordinated flight) cost nothing, so the smoothing removes the rounding noise
without bias. The vertical axis is penalised by z''' (climbs at constant rate cost nothing).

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

Changes in flight: an accepted upload or MISSION_CLEAR_ALL (a new store version), and
MISSION_SET_CURRENT, make the vehicle brake smoothly along its current path (the speed ramps
down from its current speed and acceleration) and then fly the new mission from item 0 (or the
set item; an empty mission ends in HOLD). Entering MISSION again after leaving it resumes at
the first item not yet reached (from the start once the mission was completed).

MISSION_ITEM_REACHED: every navigation item is reported when the reference arrives at it
along the trajectory (waypoints of a run when the reference passes their point of the curve,
a takeoff at the end of its climb, a LAND / RTL at the hand-over); :meth:`pop_reached` hands
them to the mission server.
"""
from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from scipy import sparse
from scipy.interpolate import BPoly, BSpline, PPoly, make_interp_spline
from scipy.linalg import LinAlgError, solveh_banded

from qball_common.geodesy import DEFAULT_ORIGIN

from .commander import Mode
from .control import layout as cl
from .missions import MissionStore, is_home_item, position_sigmas_m, positions_enu_m

__all__ = ["MissionExecutor", "fit_curve", "PathCurve", "SpeedProfile", "ramp_time",
           "ACC_MAX_M_S2", "JERK_MAX_M_S3", "LAT_ACC_MAX_M_S2", "RESIDUAL_FRACTION",
           "MAX_RUN_POINTS", "SHARP_TURN_DEG", "SPACING_RATIO_MAX"]

log = logging.getLogger(__name__)

ACC_MAX_M_S2 = 0.5  # tangential acceleration of speed ramps
JERK_MAX_M_S3 = 1.0  # jerk of speed ramps
LAT_ACC_MAX_M_S2 = 1.0  # centripetal acceleration cap of a run's speed
RESIDUAL_FRACTION = 0.5  # weighted residual of the curve fit = this * number of points
MAX_RUN_POINTS = 500
MERGE_TOL_M = 0.1  # a waypoint this close to the point before it (or to the start) is merged
TAKEOFF_TOL_M = 0.02  # already at the takeoff altitude
OMEGA_MAX_RAD_M = 10.0  # turn-rate cap of the smoothing penalty (1 / 0.1 m)
TURN_RATE_RAD_S = 0.5  # mean yaw rate of a turn on the spot
SHARP_TURN_DEG = 60.0  # a waypoint where the path turns more than this ends a run
SPACING_RATIO_MAX = 4.0  # ... and one whose legs differ in length more than this
_MIN_SPEED_M_S = 1e-3
_SPLINE_DEGREE = 5
_FIT_PASSES = 2
_MAX_WALK_STEPS = 100_000
_MAX_ACTIONS_PER_STEP = 64

# MAV_CMD and MISSION_STATE values (the numbers are fixed by MAVLink)
_WAYPOINT, _SPLINE_WAYPOINT, _LOITER_TIME, _LAND, _TAKEOFF, _RTL = 16, 82, 19, 21, 22, 20
_CHANGE_SPEED, _JUMP = 178, 177
STATE_NO_MISSION, STATE_NOT_STARTED, STATE_ACTIVE, STATE_PAUSED, STATE_COMPLETE = 1, 2, 3, 4, 5


# ===================================================================== curve fitting
def _deriv_op(t: np.ndarray, k: int) -> sparse.csr_matrix:
    """Coefficients of a degree-k spline on knots t -> those of its derivative (knots t[1:-1])."""
    nb = len(t) - k - 1
    fac = k / (t[k + 1:k + nb] - t[1:nb])
    return sparse.diags([-fac, fac], [0, 1], shape=(nb - 1, nb), format="csr")


def _banded(A, k: int) -> np.ndarray:
    A = A.tocsr()
    ab = np.zeros((k + 1, A.shape[0]))
    for d in range(k + 1):
        ab[k - d, d:] = A.diagonal(d)
    return ab


class _Basis:
    """A not-a-knot B-spline basis on the data parameters u, the design matrix at u and the
    derivative matrices at Gauss points of every knot interval."""

    def __init__(self, u: np.ndarray, k: int):
        self.k = k
        self.t = make_interp_spline(u, u, k=k).t
        self.B = BSpline.design_matrix(u, self.t, k).tocsr()
        xg, wg = np.polynomial.legendre.leggauss(k + 3)
        ut = np.unique(self.t)
        a, b = ut[:-1], ut[1:]
        self.X = (0.5 * (b - a)[:, None] * xg[None, :] + 0.5 * (a + b)[:, None]).ravel()
        self.W = sparse.diags((0.5 * (b - a)[:, None] * wg[None, :]).ravel())
        nb = len(self.t) - k - 1
        M = sparse.identity(nb, format="csr")
        tm, km = self.t, k
        self.D: dict[int, sparse.csr_matrix] = {}
        for m in range(1, 4):
            M = _deriv_op(tm, km) @ M
            tm, km = tm[1:-1], km - 1
            self.D[m] = (BSpline.design_matrix(self.X, tm, km).tocsr() @ M).tocsr()


def _fit_axis(basis: _Basis, omega: sparse.csr_matrix, y: np.ndarray, w: np.ndarray,
              target: float) -> np.ndarray:
    """Coefficients minimising sum (w (f(u) - y))^2 + lam * (penalty) with f(u0) = y0 exactly
    and lam such that the weighted residual equals ``target`` (bisection in log lam)."""
    B, k = basis.B, basis.k
    w = w.copy()
    w[0] = 0.0  # the first point is held exactly (its coefficient is fixed below)
    W2 = sparse.diags(w ** 2)
    G = (B.T @ W2 @ B).tocsr()
    c0 = np.zeros(B.shape[1])
    c0[0] = y[0]  # not-a-knot clamped basis: f(u0) = c0
    rhs = (B.T @ (w ** 2 * y) - G @ c0)[1:]
    Gf, Of = G[1:, 1:], omega[1:, 1:]
    Of0 = (omega @ c0)[1:]
    scale = Gf.diagonal().mean() / max(Of.diagonal().mean(), 1e-300)

    def fit(log_mu: float) -> tuple[np.ndarray, float]:
        lam = scale * 10.0 ** log_mu
        c = c0.copy()
        c[1:] = solveh_banded(_banded(Gf + lam * Of, k), rhs - lam * Of0)
        return c, float(np.sum((w * (B @ c - y)) ** 2))

    lo, hi = -14.0, 10.0
    c, r = fit(hi)
    if r <= target:
        return c
    c_lo, r = fit(lo)
    if r >= target:
        return c_lo
    for _ in range(60):
        if hi - lo < 0.01:
            break
        mid = 0.5 * (lo + hi)
        c, r = fit(mid)
        if r > target:
            hi = mid
        else:
            lo = mid
    return fit(lo)[0]


def fit_curve(points_enu_m, sigmas_m, residual_fraction: float = RESIDUAL_FRACTION
              ) -> tuple[BSpline, np.ndarray]:
    """The smoothing curve of a run (see the module doc) through ``points_enu_m`` (n, 3): the
    first point held exactly (its sigma is not used), the others weighted by 1 / ``sigmas_m``
    (n, 3) with their weighted residual = ``residual_fraction`` * (n - 1). Returns the
    vector-valued spline p(u) and the parameter u of every point (chord length, m)."""
    P = np.asarray(points_enu_m, dtype=float)
    sig = np.asarray(sigmas_m, dtype=float)
    n = len(P)
    if n < 2:
        raise ValueError(f"fit_curve: need at least 2 points, got {n}")
    u = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
    if np.any(np.diff(u) <= 0.0):
        raise ValueError("fit_curve: consecutive points must differ")
    k = min(_SPLINE_DEGREE, n - 1)
    if k < 3:  # 2 or 3 points: the interpolating line / parabola (nothing to smooth)
        return make_interp_spline(u, P, k=k), u
    try:
        basis = _Basis(u, k)
        W = basis.W
        omega_z = (basis.D[3].T @ W @ basis.D[3]).tocsr()
        om2 = np.zeros(len(basis.X))
        coef = np.zeros((basis.B.shape[1], 3))
        for _ in range(_FIT_PASSES):
            L = (basis.D[3] + sparse.diags(om2) @ basis.D[1]).tocsr()
            omega_h = (L.T @ W @ L).tocsr()
            for ax in range(3):
                coef[:, ax] = _fit_axis(basis, omega_h if ax < 2 else omega_z, P[:, ax],
                                        1.0 / sig[:, ax], residual_fraction * (n - 1))
            # turn rate of the horizontal tangent of this fit (rad per m of u)
            x1, y1, z1 = (basis.D[1] @ coef[:, a] for a in range(3))
            x2, y2 = (basis.D[2] @ coef[:, a] for a in range(2))
            h2 = x1 ** 2 + y1 ** 2
            horizontal = h2 > 1e-4 * (h2 + z1 ** 2)
            om2 = np.where(horizontal,
                           (x1 * y2 - y1 * x2) ** 2 / np.maximum(h2, 1e-300) ** 2, 0.0)
            om2 = np.minimum(om2, OMEGA_MAX_RAD_M ** 2)
        return BSpline(basis.t, coef, k), u
    except (LinAlgError, ValueError, FloatingPointError) as exc:  # never leave a run unflown
        log.warning("curve fit failed (%s): interpolating the points", exc)
        return make_interp_spline(u, P, k=k), u


# ============================================================ arc-length parameterisation
def _spline_deriv(spl: BSpline, m: int):
    if m > spl.k:
        zero = np.zeros(np.shape(spl.c)[1:])
        return lambda x: np.broadcast_to(zero, np.shape(x) + zero.shape).copy()
    return spl.derivative(m)


class _Piecewise:
    """A piecewise polynomial (power basis per interval, value and first two derivatives)
    evaluated without scipy's per-call overhead (the reference is evaluated every control
    step). ``pp``: a scipy PPoly with c of shape (k+1, m) or (k+1, m, d)."""

    def __init__(self, breaks: np.ndarray, coefs: np.ndarray):
        self.breaks = np.asarray(breaks, dtype=float)
        c = np.asarray(coefs, dtype=float)  # (k+1, m, d), highest power first
        k = c.shape[0] - 1
        self.c0 = np.ascontiguousarray(np.moveaxis(c, 0, 1))  # (m, k+1, d)
        p = np.arange(k, -1, -1, dtype=float)  # powers of the rows
        self.c1 = self.c0[:, :-1, :] * p[None, :-1, None]
        self.c2 = self.c1[:, :-1, :] * (p[None, 1:-1, None])
        self.k = k
        self._lo, self._hi = float(self.breaks[0]), float(self.breaks[-1])

    def eval3(self, x: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x = min(max(x, self._lo), self._hi)
        i = int(np.searchsorted(self.breaks, x, side="right")) - 1
        i = min(max(i, 0), len(self.c0) - 1)
        dx = x - self.breaks[i]
        k = self.k
        pw = dx ** np.arange(k, -1, -1, dtype=float)
        return pw @ self.c0[i], pw[1:] @ self.c1[i], pw[2:] @ self.c2[i]


def _piecewise_of_spline(spl: BSpline) -> _Piecewise:
    c = np.asarray(spl.c)
    cols = [PPoly.from_spline(BSpline(spl.t, c[:, a], spl.k)) for a in range(c.shape[1])]
    coefs = np.stack([pp.c for pp in cols], axis=-1)  # (k+1, m, d)
    keep = np.diff(cols[0].x) > 0  # drop the zero-length intervals of repeated knots
    return _Piecewise(cols[0].x[np.r_[keep, True]], coefs[:, keep, :])


class PathCurve:
    """A curve p(u) re-parameterised by arc length s (m): :meth:`eval` gives p(s), p'(s)
    (unit tangent) and p''(s) (curvature vector)."""

    _SUB = 4  # table nodes per knot interval
    _GAUSS = 8

    def __init__(self, spline: BSpline, u_points: np.ndarray):
        self.spline = spline
        d1s = _spline_deriv(spline, 1)
        d2s = _spline_deriv(spline, 2)
        u0, u1 = float(u_points[0]), float(u_points[-1])
        knots = np.unique(np.concatenate([np.asarray(spline.t), u_points]))
        knots = knots[(knots >= u0) & (knots <= u1)]
        frac = np.arange(self._SUB) / self._SUB
        nodes = np.concatenate([(a + (b - a) * frac) for a, b in zip(knots[:-1], knots[1:])]
                               + [[u1]])
        xg, wg = np.polynomial.legendre.leggauss(self._GAUSS)
        a, b = nodes[:-1], nodes[1:]
        xq = 0.5 * (b - a)[:, None] * xg[None, :] + 0.5 * (a + b)[:, None]
        speed = np.linalg.norm(d1s(xq.ravel()), axis=1).reshape(xq.shape)
        s_nodes = np.concatenate([[0.0], np.cumsum(0.5 * (b - a) * (speed @ wg))])
        d1, d2 = d1s(nodes), d2s(nodes)
        g = np.linalg.norm(d1, axis=1)
        if np.any(g <= 1e-12):
            raise ValueError("PathCurve: the curve has a cusp (zero speed)")
        up = 1.0 / g
        upp = -np.einsum("ij,ij->i", d1, d2) / g ** 4
        self.length_m = float(s_nodes[-1])
        u_of_s = PPoly.from_bernstein_basis(
            BPoly.from_derivatives(s_nodes, np.column_stack([nodes, up, upp]), orders=5))
        self._u = _Piecewise(u_of_s.x, u_of_s.c[:, :, None])
        self._p = _piecewise_of_spline(spline)
        self._spline_u = (spline, d1s, d2s, u_of_s)
        idx = np.searchsorted(nodes, u_points)
        self.s_points = s_nodes[np.minimum(idx, len(nodes) - 1)]  # the points are nodes

    def eval(self, s_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s = min(max(float(s_m), 0.0), self.length_m)
        u, u1, u2 = (float(v[0]) for v in self._u.eval3(s))
        p, d1, d2 = self._p.eval3(u)
        return p, d1 * u1, d2 * (u1 * u1) + d1 * u2

    def sample(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(s, p, tangent, curvature vector) at n points equally spaced in s."""
        spline, d1s, d2s, u_of_s = self._spline_u
        s = np.linspace(0.0, self.length_m, n)
        u = u_of_s(s)
        u1, u2 = u_of_s(s, 1), u_of_s(s, 2)
        d1, d2 = d1s(u), d2s(u)
        return s, spline(u), d1 * u1[:, None], d2 * (u1 ** 2)[:, None] + d1 * u2[:, None]


class _Line:
    """A straight segment (takeoff climb, approach), same interface as :class:`PathCurve`."""

    def __init__(self, p0, p1):
        self.p0 = np.asarray(p0, dtype=float)
        d = np.asarray(p1, dtype=float) - self.p0
        self.length_m = float(np.linalg.norm(d))
        self.tangent = d / self.length_m if self.length_m > 0 else np.zeros(3)
        self.s_points = np.array([0.0, self.length_m])

    def eval(self, s_m: float):
        s = min(max(float(s_m), 0.0), self.length_m)
        return self.p0 + self.tangent * s, self.tangent.copy(), np.zeros(3)

    def sample(self, n: int):
        s = np.linspace(0.0, self.length_m, n)
        return (s, self.p0 + s[:, None] * self.tangent, np.tile(self.tangent, (n, 1)),
                np.zeros((n, 3)))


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


# ============================================================================= actions
@dataclass
class _Cursor:
    """Where the mission continues: item index, DO_JUMP counts, mission speeds."""
    seq: int = 0
    jumps: dict[int, int] = field(default_factory=dict)
    speed_m_s: float | None = None  # None: MPC_XY_VEL_MAX
    climb_m_s: float | None = None  # None: MPC_Z_VEL_MAX_UP

    def copy(self) -> "_Cursor":
        return _Cursor(self.seq, dict(self.jumps), self.speed_m_s, self.climb_m_s)


def _turn_deg(a, b, c) -> float:
    """Angle (deg) between the directions a -> b and b -> c."""
    d1, d2 = np.asarray(b) - np.asarray(a), np.asarray(c) - np.asarray(b)
    n = float(np.linalg.norm(d1) * np.linalg.norm(d2))
    if n <= 0.0:
        return 0.0
    return math.degrees(math.acos(min(1.0, max(-1.0, float(d1 @ d2) / n))))


def _corner(pts: list, p) -> bool:
    """True when p, appended to a run's points, would make a corner the run must stop at:
    the path turns by more than SHARP_TURN_DEG at the last point, or the legs on either side of
    it differ in length by more than SPACING_RATIO_MAX (a spline through such points rings)."""
    if len(pts) < 2:
        return False
    l1 = float(np.linalg.norm(pts[-1] - pts[-2]))
    l2 = float(np.linalg.norm(np.asarray(p) - pts[-1]))
    if min(l1, l2) <= 0.0:
        return False
    return (_turn_deg(pts[-2], pts[-1], p) > SHARP_TURN_DEG
            or max(l1, l2) > SPACING_RATIO_MAX * min(l1, l2))


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _smooth5(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * x * (10.0 - 15.0 * x + 6.0 * x * x)


class _Action:
    t0_s = 0.0
    duration_s = 0.0
    end_pos: np.ndarray
    end_yaw: float
    after: _Cursor  # cursor once the action is complete
    redirected = False  # braking toward another item (new mission / set current)

    def fill(self, tau: float, R: np.ndarray) -> list[int]:
        """Write the reference at tau into R; return the seqs reached up to tau."""
        raise NotImplementedError

    def current_seq(self, tau: float) -> int:
        return self.after.seq

    def resume(self, tau: float) -> _Cursor:
        return self.after

    def brake(self, tau: float) -> None:
        """Come to rest as soon as smoothly possible."""

    def redirect(self, tau: float, cursor: _Cursor) -> None:
        """Brake, then continue at ``cursor`` (nothing more of this action is reported)."""
        self.brake(tau)
        self.after = cursor
        self.redirected = True


class _PathAction(_Action):
    def __init__(self, path, profile: SpeedProfile, marks: list[tuple[float, int, _Cursor]],
                 yaw_legs: list[tuple[float, float, float, float]], yaw0: float,
                 after: _Cursor, end_seq: int):
        self.path = path
        self.profile = profile
        self.marks = sorted(marks, key=lambda m: m[0])
        self.yaw_legs = yaw_legs
        self.yaw0 = yaw0
        self.after = after
        self.end_seq = end_seq
        self.duration_s = profile.duration_s
        self._next_mark = 0
        self.end_pos = path.eval(profile.length_m)[0]
        self.end_yaw = self._yaw(profile.length_m)

    def _yaw(self, s: float) -> float:
        yaw = self.yaw0
        for s_a, s_b, y_a, y_b in self.yaw_legs:
            if s < s_a:
                break
            x = 1.0 if s_b <= s_a else (s - s_a) / (s_b - s_a)
            yaw = y_a + _wrap(y_b - y_a) * _smooth5(x)
        return _wrap(yaw)

    def fill(self, tau: float, R: np.ndarray) -> list[int]:
        s, v, a = self.profile.eval(tau)
        p, d1, d2 = self.path.eval(s)
        R[cl.R_POS:cl.R_POS + 3] = p
        R[cl.R_VEL:cl.R_VEL + 3] = d1 * v
        R[cl.R_ACC:cl.R_ACC + 3] = d2 * (v * v) + d1 * a
        R[cl.R_YAW] = self._yaw(s)
        reached = []
        done = tau >= self.duration_s
        while self._next_mark < len(self.marks) and (
                done or self.marks[self._next_mark][0] <= s + 1e-9):
            reached.append(self.marks[self._next_mark][1])
            self._next_mark += 1
        return reached

    def current_seq(self, tau: float) -> int:
        if not self.redirected and self._next_mark < len(self.marks):
            return self.marks[self._next_mark][1]
        return self.after.seq if self.redirected else self.end_seq

    def resume(self, tau: float) -> _Cursor:
        if not self.redirected and self._next_mark < len(self.marks):
            return self.marks[self._next_mark][2]
        return self.after

    def redirect(self, tau: float, cursor: _Cursor) -> None:
        super().redirect(tau, cursor)
        self.marks = self.marks[:self._next_mark]  # passed while braking: not reported

    def brake(self, tau: float) -> None:
        self.profile = self.profile.braked(tau)
        self.duration_s = self.profile.duration_s
        self.end_pos = self.path.eval(self.profile.length_m)[0]
        self.end_yaw = self._yaw(self.profile.length_m)
        self.marks = [m for m in self.marks if m[0] <= self.profile.length_m + 1e-9]
        self._next_mark = min(self._next_mark, len(self.marks))


class _HoldAction(_Action):
    def __init__(self, pos, yaw: float, duration_s: float, seq: int, after: _Cursor):
        self.end_pos = np.asarray(pos, dtype=float).copy()
        self.end_yaw = yaw
        self.duration_s = max(0.0, float(duration_s))
        self.seq = seq
        self.after = after

    def fill(self, tau: float, R: np.ndarray) -> list[int]:
        R[cl.R_POS:cl.R_POS + 3] = self.end_pos
        R[cl.R_VEL:cl.R_ACC + 3] = 0.0
        R[cl.R_YAW] = self.end_yaw
        return []

    def current_seq(self, tau: float) -> int:
        return self.after.seq if self.redirected else self.seq

    def resume(self, tau: float) -> _Cursor:
        if self.redirected:
            return self.after
        c = self.after.copy()
        c.seq = self.seq  # hold again
        return c

    def brake(self, tau: float) -> None:
        self.duration_s = min(self.duration_s, max(tau, 0.0))


class _BrakeAction(_Action):
    """From any reference state to rest: per axis a cubic-Hermite velocity (v0, a0) -> 0."""

    def __init__(self, pos, vel, acc, yaw: float, after: _Cursor):
        self.p0 = np.asarray(pos, dtype=float).copy()
        self.v0 = np.asarray(vel, dtype=float).copy()
        self.a0 = np.asarray(acc, dtype=float).copy()
        self.yaw = yaw
        self.after = after
        self.duration_s = max(ramp_time(abs(v), a if v >= 0 else -a, 0.0)
                              for v, a in zip(self.v0, self.a0))
        self.duration_s = max(self.duration_s, 1e-3)
        self.end_pos = self._state(self.duration_s)[0]
        self.end_yaw = yaw

    def _state(self, tau: float):
        T = self.duration_s
        x = min(max(tau / T, 0.0), 1.0)
        out = [_hermite(v, a, 0.0, T, x) for v, a in zip(self.v0, self.a0)]
        return (self.p0 + np.array([o[0] for o in out]), np.array([o[1] for o in out]),
                np.array([o[2] for o in out]))

    def fill(self, tau: float, R: np.ndarray) -> list[int]:
        p, v, a = self._state(tau)
        if tau >= self.duration_s:
            v, a = np.zeros(3), np.zeros(3)
        R[cl.R_POS:cl.R_POS + 3] = p
        R[cl.R_VEL:cl.R_VEL + 3] = v
        R[cl.R_ACC:cl.R_ACC + 3] = a
        R[cl.R_YAW] = self.yaw
        return []


class _TurnAction(_Action):
    """At rest, turn smoothly from yaw0 to yaw1 (``TURN_RATE_RAD_S`` on average)."""

    def __init__(self, pos, yaw0: float, yaw1: float, after: _Cursor, seq: int):
        self.end_pos = np.asarray(pos, dtype=float).copy()
        self.yaw0 = yaw0
        self.end_yaw = _wrap(yaw1)
        self.after = after
        self.seq = seq
        self.duration_s = max(1.0, abs(_wrap(yaw1 - yaw0)) / TURN_RATE_RAD_S)

    def fill(self, tau: float, R: np.ndarray) -> list[int]:
        R[cl.R_POS:cl.R_POS + 3] = self.end_pos
        R[cl.R_VEL:cl.R_ACC + 3] = 0.0
        R[cl.R_YAW] = _wrap(self.yaw0 + _wrap(self.end_yaw - self.yaw0)
                            * _smooth5(tau / self.duration_s))
        return []

    def current_seq(self, tau: float) -> int:
        return self.after.seq if self.redirected else self.seq


class _Handover(_Action):
    """The end of the flown part: hand a mode over (LAND / RTL) or end (HOLD / pause)."""

    def __init__(self, pos, yaw: float, seq: int, result, after: _Cursor, state: int):
        self.end_pos = np.asarray(pos, dtype=float).copy()
        self.end_yaw = yaw
        self.seq = seq
        self.result = result  # Mode.LAND / Mode.RTL / True
        self.after = after
        self.state = state
        self.reached = [seq] if result in (Mode.LAND, Mode.RTL) else []

    def fill(self, tau: float, R: np.ndarray) -> list[int]:
        R[cl.R_POS:cl.R_POS + 3] = self.end_pos
        R[cl.R_VEL:cl.R_ACC + 3] = 0.0
        R[cl.R_YAW] = self.end_yaw
        return []

    def current_seq(self, tau: float) -> int:
        return self.seq


# ================================================================================ items
@dataclass(frozen=True)
class _Item:
    seq: int
    command: int
    pos: np.ndarray | None  # ENU m
    sigma: np.ndarray  # ENU m
    p1: float
    p2: float
    p4: float
    autocontinue: bool
    home: bool = False  # ArduPilot's home row (missions.is_home_item): not flown


# ============================================================================ executor
class MissionExecutor:
    """Flies the mission of ``store`` (see the module doc).

    ``origin``: (lat_deg, lon_deg, alt_m AMSL) of the world frame (home altitude = origin
    altitude). ``params``: the :class:`~autopilot.commander.Commander` or its
    :class:`~autopilot.commander.CommanderParams` (MPC_XY_VEL_MAX / MPC_Z_VEL_MAX_UP defaults,
    read when a run is planned).
    """

    def __init__(self, origin: tuple[float, float, float] = DEFAULT_ORIGIN.as_tuple(),
                 params=None, store: MissionStore | None = None, *,
                 acc_max_m_s2: float = ACC_MAX_M_S2, jerk_max_m_s3: float = JERK_MAX_M_S3,
                 lat_acc_max_m_s2: float = LAT_ACC_MAX_M_S2,
                 residual_fraction: float = RESIDUAL_FRACTION):
        self.origin = tuple(float(v) for v in origin)
        self._params = params
        self.store = store if store is not None else MissionStore()
        self.acc_max_m_s2 = acc_max_m_s2
        self.jerk_max_m_s3 = jerk_max_m_s3
        self.lat_acc_max_m_s2 = lat_acc_max_m_s2
        self.residual_fraction = residual_fraction
        self._reached: deque[int] = deque(maxlen=4096)
        self._state = STATE_NOT_STARTED
        self._version = self.store.version  # the version flown (or last started)
        self._items_cache: tuple[int, list[_Item]] | None = None
        self._cursor = _Cursor()
        self._actions: deque[_Action] = deque()
        self._active: _Action | None = None
        self._pending_start = False
        self._pending_goto: int | None = None
        self._last_t: float | None = None
        self._t_next = 0.0
        self._rest_pos = np.zeros(3)
        self._rest_yaw = 0.0
        self._last_R: np.ndarray | None = None  # the reference written by the last call
        self.last_plan_info: dict = {}  # the last run planned: points, length, duration, speeds

    # ------------------------------------------------------------------ public state
    def has_mission(self) -> bool:
        return len(self.store) > 0

    @property
    def mission_state(self) -> int:
        """MISSION_STATE value (NO_MISSION, NOT_STARTED, ACTIVE, PAUSED, COMPLETE)."""
        if not self.has_mission():
            return STATE_NO_MISSION
        if self.store.version != self._version and self._state != STATE_ACTIVE:
            return STATE_NOT_STARTED
        return self._state

    @property
    def current_seq(self) -> int:
        """The item flown toward / executed (MISSION_CURRENT.seq)."""
        n = len(self.store)
        if n == 0:
            return 0
        if self._pending_goto is not None:
            return self._pending_goto
        if self.store.version != self._version:
            return 0
        if self._active is not None and self._last_t is not None:
            seq = self._active.current_seq(self._last_t - self._active.t0_s)
        else:
            seq = self._cursor.seq
        return min(max(seq, 0), n - 1)

    def pop_reached(self) -> list[int]:
        """The seqs reached since the last call (MISSION_ITEM_REACHED), oldest first."""
        out = list(self._reached)
        self._reached.clear()
        return out

    # --------------------------------------------------------------------- requests
    def start(self, t_s: float, pos_enu_m=None) -> None:
        """MISSION mode entered: the reference continues from the commander's reference at
        the next :meth:`reference` (resuming at the first item not reached; from item 0 for a
        new or a completed mission). A start while the mission is being flown (nothing else
        wrote the reference since the last :meth:`reference`) changes nothing."""
        self._pending_start = True
        if pos_enu_m is not None:
            self._rest_pos = np.asarray(pos_enu_m, dtype=float).copy()

    def set_current(self, seq: int) -> bool:
        """MISSION_SET_CURRENT: continue at item ``seq`` (braking first when flying). False
        (and nothing changes) when there is no such item. Jump counters are kept."""
        if not 0 <= seq < len(self.store):
            return False
        if self.store.version != self._version:  # a new mission not started yet
            self._version = self.store.version
            self._items_cache = None
            self._cursor = _Cursor()
            self._active = None
            self._actions.clear()
            self._state = STATE_NOT_STARTED
        if self._state == STATE_ACTIVE:
            self._pending_goto = seq  # applied at the next reference
            return True
        self._cursor.seq = seq
        self._active = None
        self._actions.clear()
        if self._state == STATE_COMPLETE:
            self._state = STATE_PAUSED  # the next start continues at seq
        return True

    # ------------------------------------------------------------------- reference
    def reference(self, t_s: float, R: np.ndarray):
        """Fill R for sim time t_s. Returns False while flying, True when the mission ended or
        paused (HOLD), ``Mode.LAND`` / ``Mode.RTL`` to hand over to the commander."""
        result = self._reference(t_s, R)
        self._last_R = R.copy()
        return result

    def _reference(self, t_s: float, R: np.ndarray):
        if self._last_t is not None and t_s < self._last_t - 1e-9:
            self._pending_start = True  # sim time went back: start again from R
            self._last_R = None
        if self._pending_start:
            flying = (self._state == STATE_ACTIVE and self._last_R is not None
                      and self._last_t is not None and 0.0 <= t_s - self._last_t <= 0.1
                      and np.array_equal(R, self._last_R)
                      and self.store.version == self._version and self._pending_goto is None)
            if flying:  # MISSION requested again while it is being flown: go on
                self._pending_start = False
            else:
                self._begin(t_s, R)
        if self.store.version != self._version:
            self._redirect(t_s, None)
        elif self._pending_goto is not None:
            self._redirect(t_s, self._pending_goto)
        self._last_t = t_s
        for _ in range(_MAX_ACTIONS_PER_STEP):
            if self._active is None:
                if not self._actions:
                    self._plan()
                act = self._actions.popleft()
                act.t0_s = self._t_next
                self._active = act
            act = self._active
            if isinstance(act, _Handover):
                self._reached.extend(act.reached)
                self._cursor = act.after
                self._active = None
                self._actions.clear()
                self._state = act.state
                act.fill(0.0, R)
                return act.result
            tau = t_s - act.t0_s
            self._reached.extend(act.fill(min(tau, act.duration_s), R))
            if tau < act.duration_s:
                return False
            # complete: the next action starts at this one's exact end time
            self._t_next = act.t0_s + act.duration_s
            self._cursor = act.after
            self._rest_pos = act.end_pos.copy()
            self._rest_yaw = act.end_yaw
            self._active = None
        return False  # many zero-length actions: the rest at the next step

    # -------------------------------------------------------------------- internals
    def _begin(self, t_s: float, R: np.ndarray) -> None:
        """Start or resume from the reference state in R."""
        self._pending_start = False
        new_version = self.store.version != self._version
        if new_version or self._state == STATE_COMPLETE:
            self._cursor = _Cursor()  # from item 0, jump counters reset
        elif self._active is not None:
            self._cursor = self._active.resume(t_s - self._active.t0_s).copy()
        if self._pending_goto is not None:
            self._cursor.seq = self._pending_goto
            self._pending_goto = None
        self._version = self.store.version
        self._items_cache = None
        self._actions.clear()
        self._active = None
        self._state = STATE_ACTIVE
        self._t_next = t_s
        pos = np.array(R[cl.R_POS:cl.R_POS + 3], dtype=float)
        vel = np.array(R[cl.R_VEL:cl.R_VEL + 3], dtype=float)
        acc = np.array(R[cl.R_ACC:cl.R_ACC + 3], dtype=float)
        yaw = float(R[cl.R_YAW])
        self._rest_yaw = yaw if math.isfinite(yaw) else 0.0
        if np.all(np.isfinite(pos)):
            self._rest_pos = pos
        if np.all(np.isfinite(vel)) and np.all(np.isfinite(acc)) and \
                (np.linalg.norm(vel) > 1e-6 or np.linalg.norm(acc) > 1e-6):
            brake = _BrakeAction(self._rest_pos, vel, acc, self._rest_yaw, self._cursor)
            self._actions.append(brake)
        log.info("t=%.3f mission %s at item %d", t_s,
                 "started" if self._cursor.seq == 0 else "resumed", self._cursor.seq)

    def _redirect(self, t_s: float, goto: int | None) -> None:
        """A new mission (``goto`` None: item 0) or MISSION_SET_CURRENT: brake smoothly where
        the reference is, then continue there."""
        act = self._active
        if goto is None:
            self._version = self.store.version
            self._items_cache = None
            cursor = _Cursor()
            log.info("t=%.3f mission replaced in flight: braking, then item 0", t_s)
        else:
            base = act.resume(t_s - act.t0_s) if act is not None else self._cursor
            cursor = base.copy()
            cursor.seq = goto
            self._pending_goto = None
            log.info("t=%.3f mission: braking, then item %d", t_s, goto)
        self._actions.clear()
        self._cursor = cursor
        if act is not None:
            act.redirect(t_s - act.t0_s, cursor)

    # ----------------------------------------------------------------------- planning
    def _speeds(self) -> tuple[float, float]:
        """(MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP) now."""
        p = self._params
        p = getattr(p, "params", p)
        return float(getattr(p, "xy_speed_m_s", 1.0)), float(getattr(p, "climb_speed_m_s", 0.5))

    def _items(self) -> list[_Item]:
        if self._items_cache is not None and self._items_cache[0] == self.store.version:
            return self._items_cache[1]
        stored = self.store.items
        pos = positions_enu_m(stored, self.origin)
        sig = position_sigmas_m(stored)
        items = [_Item(k, it.command, pos[k] if it.is_positional else None, sig[k],
                       it.param1, it.param2, it.param4, bool(it.autocontinue),
                       is_home_item(it, k, self.origin[2]))
                 for k, it in enumerate(stored)]
        self._items_cache = (self.store.version, items)
        return items

    def _plan(self) -> None:
        """Append the next action(s), planned from the rest state and the cursor: the run (or
        takeoff) starting here and what ends it. Always appends at least one action."""
        items = self._items()
        n = len(items)
        cur = self._cursor.copy()
        xy_default, z_default = self._speeds()
        speed_start = cur.speed_m_s if cur.speed_m_s is not None else xy_default
        p0, yaw0 = self._rest_pos.copy(), self._rest_yaw
        pts = [p0]
        sig = [np.zeros(3)]
        marks: list[tuple[int, int, _Cursor]] = []  # (point index, seq, resume cursor)
        zones: list[tuple[int, float]] = []  # (point index, path speed from there)
        yaw_targets: list[tuple[int, float]] = []
        end: tuple = ("end",)
        for _ in range(_MAX_WALK_STEPS):
            if cur.seq >= n:
                end = ("end",)
                break
            it = items[cur.seq]
            c = it.command
            if it.home:
                cur.seq += 1
                continue
            if c == _CHANGE_SPEED:
                if it.p2 > 0.0 or it.p2 == -2.0:  # -1: no change
                    v = None if it.p2 == -2.0 else float(it.p2)
                    if it.p1 in (0.0, 1.0):
                        cur.speed_m_s = v
                        zones.append((len(pts) - 1, v if v is not None else xy_default))
                    else:
                        cur.climb_m_s = v
                cur.seq += 1
                continue
            if c == _JUMP:
                done = cur.jumps.get(cur.seq, 0)
                if it.p2 < 0 or done < it.p2:
                    cur.jumps[cur.seq] = done + 1
                    cur.seq = int(it.p1)
                else:
                    cur.seq += 1
                continue
            if c == _TAKEOFF:
                if len(pts) > 1:
                    end = ("next",)
                    break
                self._plan_takeoff(it, cur, p0, yaw0, z_default, marks)
                return
            if c in (_WAYPOINT, _SPLINE_WAYPOINT, _LOITER_TIME):
                resume = cur.copy()
                accept = it.p2 if c == _WAYPOINT and it.p2 > 0.0 else MERGE_TOL_M
                if np.linalg.norm(it.pos - pts[-1]) <= min(accept, MERGE_TOL_M):
                    idx = len(pts) - 1  # merged with the point before (e.g. where we are)
                elif _corner(pts, it.pos):
                    end = ("next",)  # stop at the point before; a new run starts there
                    break
                else:
                    pts.append(it.pos)
                    sig.append(it.sigma)
                    idx = len(pts) - 1
                marks.append((idx, cur.seq, resume))
                if math.isfinite(it.p4) and c != _LOITER_TIME:
                    yaw_targets.append((idx, math.pi / 2.0 - math.radians(it.p4)))
                hold = it.p1 if math.isfinite(it.p1) else 0.0
                cur.seq += 1
                if c == _LOITER_TIME or hold > 0.0:
                    end = ("hold", it.seq, max(hold, 0.0))
                    break
                if not it.autocontinue:
                    end = ("pause", it.seq)
                    break
                if len(pts) >= MAX_RUN_POINTS:
                    end = ("next",)
                    break
                continue
            if c == _LAND:
                approach = np.array([it.pos[0], it.pos[1], pts[-1][2]])
                if np.linalg.norm(approach[:2] - pts[-1][:2]) > 0.01:
                    if _corner(pts, approach):
                        end = ("next",)
                        break
                    pts.append(approach)
                    sig.append(np.array([it.sigma[0], it.sigma[1], 1e-6]))
                end = ("land", it.seq)
                cur.seq += 1
                break
            if c == _RTL:
                end = ("rtl", it.seq)
                cur.seq += 1
                break
            cur.seq += 1  # not flyable (validation keeps these out): skip
        after = cur
        end_pos, end_yaw = p0, yaw0
        if len(pts) > 1:
            act = self._run_action(pts, sig, marks, zones, yaw_targets, yaw0, speed_start,
                                   after, end, z_default)
            self._actions.append(act)
            end_pos, end_yaw = act.end_pos, act.end_yaw
        else:  # nothing to fly: the items are reached where we are
            for _, seq, _ in marks:
                self._reached.append(seq)
            yaw1 = yaw_targets[-1][1] if yaw_targets else yaw0
            seq_here = marks[-1][1] if marks else after.seq
            if abs(_wrap(yaw1 - yaw0)) > 1e-6:
                self._actions.append(_TurnAction(p0, yaw0, yaw1, after, seq_here))
                end_yaw = _wrap(yaw1)
            else:
                self._actions.append(_HoldAction(p0, yaw0, 0.0, seq_here, after))
        kind = end[0]
        if kind == "hold":
            self._actions.append(_HoldAction(end_pos, end_yaw, end[2], end[1], after))
        elif kind in ("land", "rtl"):
            mode = Mode.LAND if kind == "land" else Mode.RTL
            self._actions.append(_Handover(end_pos, end_yaw, end[1], mode, after,
                                           STATE_COMPLETE))
        elif kind == "pause":
            self._actions.append(_Handover(end_pos, end_yaw, end[1], True, after, STATE_PAUSED))
        elif kind == "end":
            self._actions.append(_Handover(end_pos, end_yaw, max(n - 1, 0), True, after,
                                           STATE_COMPLETE))
        # "next": planned again when this run is complete

    def _plan_takeoff(self, it: _Item, cur: _Cursor, p0, yaw0: float, z_default: float,
                      marks) -> None:
        """NAV_TAKEOFF: climb vertically to the item's altitude (already there: reached)."""
        for _, seq, _ in marks:  # waypoints merged with where we are
            self._reached.append(seq)
        z_target = float(it.pos[2])
        cur.seq += 1
        yaw1 = math.pi / 2.0 - math.radians(it.p4) if math.isfinite(it.p4) else yaw0
        if p0[2] >= z_target - TAKEOFF_TOL_M:
            self._reached.append(it.seq)
            if abs(_wrap(yaw1 - yaw0)) > 1e-6:
                self._actions.append(_TurnAction(p0, yaw0, yaw1, cur, it.seq))
            else:
                self._actions.append(_HoldAction(p0, yaw0, 0.0, it.seq, cur))
            return
        line = _Line(p0, (p0[0], p0[1], z_target))
        climb = cur.climb_m_s if cur.climb_m_s is not None else z_default
        prof = SpeedProfile.rest_to_rest(line.length_m, [(0.0, climb)], self.acc_max_m_s2,
                                         self.jerk_max_m_s3)
        legs = [(0.0, line.length_m, yaw0, yaw1)] if abs(_wrap(yaw1 - yaw0)) > 1e-9 else []
        resume = cur.copy()
        resume.seq = it.seq
        self._actions.append(_PathAction(line, prof, [(line.length_m, it.seq, resume)], legs,
                                         yaw0, cur, it.seq))
        self.last_plan_info = {"takeoff_m": line.length_m, "duration_s": prof.duration_s}

    def _run_action(self, pts, sig, marks, zones, yaw_targets, yaw0: float,
                    speed_start: float, after: _Cursor, end: tuple, z_default: float
                    ) -> _PathAction:
        """The curve through the run's points and its speed profile."""
        P = np.array(pts)
        S = np.array(sig)
        S[0] = 1.0  # the start point is held exactly
        path = None
        if len(P) > 2:
            spline, u = fit_curve(P, S, self.residual_fraction)
            try:
                path = PathCurve(spline, u)
                s_pts = path.s_points
            except ValueError as exc:  # a cusp: fly the chord to the last point instead
                log.warning("mission run: %s; flying straight to the last point", exc)
        if path is None:
            path = _Line(P[0], P[-1])
            chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0),
                                                                    axis=1))])
            s_pts = chord * (path.length_m / chord[-1])
        L = path.length_m
        # commanded speed zones (s, speed): the speed in force, then every DO_CHANGE_SPEED
        cmd = [(0.0, speed_start)] + [(float(s_pts[idx]), v) for idx, v in zones]
        cmd.sort(key=lambda z: z[0])
        climb = after.climb_m_s if after.climb_m_s is not None else z_default
        capped = self._speed_zones(path, cmd, climb, len(P))
        prof = SpeedProfile.rest_to_rest(L, capped, self.acc_max_m_s2, self.jerk_max_m_s3)
        mk = [(min(float(s_pts[idx]), prof.length_m), seq, resume) for idx, seq, resume in marks]
        legs = []
        y_prev, s_prev = yaw0, 0.0
        for idx, yaw in yaw_targets:
            s_i = float(s_pts[idx])
            legs.append((s_prev, s_i, y_prev, yaw))
            y_prev, s_prev = yaw, s_i
        end_seq = end[1] if len(end) > 1 else after.seq
        self.last_plan_info = {"points": len(P), "length_m": L, "duration_s": prof.duration_s,
                               "speeds_m_s": [v for _, v in capped]}
        log.info("mission run: %d points, %.2f m, %.1f s at %s m/s", len(P), L,
                 prof.duration_s, ", ".join(f"{v:.3f}" for _, v in capped))
        return _PathAction(path, prof, mk, legs, yaw0, after, end_seq)

    def _speed_zones(self, path, cmd: list[tuple[float, float]], climb_m_s: float,
                     n_points: int) -> list[tuple[float, float]]:
        """Speed zones (s_start, speed) of a run: the commanded speed, lowered where the curve
        needs it, so that the centripetal acceleration stays within lat_acc_max and the climb
        or descent rate within the vertical limit (the lowest limit of each such stretch, from
        one sample before it)."""
        n = max(200, 20 * n_points)
        s_smp, _, tangent, curvature = path.sample(n)
        k_cmd = np.searchsorted([z[0] for z in cmd], s_smp, side="right") - 1
        v_cmd = np.array([cmd[max(k, 0)][1] for k in k_cmd])
        kappa = np.linalg.norm(curvature, axis=1)
        tz = np.abs(tangent[:, 2])
        with np.errstate(divide="ignore"):
            v_lim = np.minimum(np.sqrt(self.lat_acc_max_m_s2 / np.maximum(kappa, 1e-12)),
                               climb_m_s / np.maximum(tz, 1e-12))
        limited = v_lim < v_cmd
        out: list[tuple[float, float]] = []
        i = 0
        while i < n:
            j = i
            while j + 1 < n and limited[j + 1] == limited[i] and k_cmd[j + 1] == k_cmd[i]:
                j += 1
            if limited[i]:
                v = float(v_lim[max(i - 1, 0):j + 2].min())
                s0 = float(s_smp[max(i - 1, 0)])
            else:
                v, s0 = float(v_cmd[i]), float(s_smp[i])
            v = max(v, _MIN_SPEED_M_S)
            if out and abs(out[-1][1] - v) < 1e-12:
                pass
            elif out and s0 <= out[-1][0]:
                out[-1] = (out[-1][0], min(out[-1][1], v))
            else:
                out.append((s0, v))
            i = j + 1
        if not out or out[0][0] > 0.0:
            out.insert(0, (0.0, float(v_cmd[0])))
        return out
