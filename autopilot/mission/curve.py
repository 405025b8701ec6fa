"""Curve fitting of a mission run: the penalised least-squares quintic spline through the
waypoints, and its arc-length parameterisation (:class:`PathCurve`). Used by the planner
(:mod:`autopilot.mission.planner`); no mission state here.

The curve of a run. MISSION_ITEM_INT carries lat/lon as int32 degE7, a resolution of 11 mm
north and 7.5 mm east here (a uniform rounding error of sigma = step / sqrt(12)); an
interpolating spline through rounded points wiggles by that much. The curve is therefore a
penalised least-squares quintic spline (C4: smooth acceleration and jerk) fitted to the
points with weights 1 / sigma (sigma per item and axis from how its coordinates were carried,
:func:`autopilot.mission.items.position_sigmas_m`), with the smoothing chosen so that the weighted
residual is ``RESIDUAL_FRACTION`` * n (the discrepancy principle: the curve stays within the
points' own resolution), and the start point (where the vehicle is at rest) held exactly. The
penalty is not the usual one: a plain smoothing spline penalises curvature and so shrinks every
turn (by 8 to 15 mm on the paper's helix at that residual). Here each horizontal axis is
penalised by the change of its turn, the integral of (x''' + w(u)^2 x')^2, w being the turn
rate of the horizontal tangent (from a first fit with w = 0); arcs, circles and helices (the
shapes of coordinated flight) cost nothing, so the smoothing removes the rounding noise
without bias. The vertical axis is penalised by z''' (climbs at constant rate cost nothing).
"""
from __future__ import annotations

import logging

import numpy as np
from scipy import sparse
from scipy.interpolate import BPoly, BSpline, PPoly, make_interp_spline
from scipy.linalg import LinAlgError, solveh_banded

__all__ = ["fit_curve", "PathCurve", "RESIDUAL_FRACTION"]

log = logging.getLogger(__name__)

RESIDUAL_FRACTION = 0.5  # weighted residual of the curve fit = this * number of points
OMEGA_MAX_RAD_M = 10.0  # turn-rate cap of the smoothing penalty (1 / 0.1 m)
_SPLINE_DEGREE = 5
_FIT_PASSES = 2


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
