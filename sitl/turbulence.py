"""Dryden turbulence (MIL-F-8785C, low altitude) as an exactly discretised linear filter, and
the 1-cos discrete gust (MODEL.md section 2.5).

Units and frames
----------------
SI throughout: m, s, m/s. Altitudes are converted to feet only inside
:func:`mil_8785c_low_altitude`, where the specification's formulas are written in feet.
The turbulence velocity ``(u, v, w)`` is given in the *mean-wind-aligned* frame:

* ``u`` along the mean wind (the direction the wind blows toward),
* ``v`` horizontal, 90 deg to the left of ``u`` (counter-clockwise seen from above),
* ``w`` vertical, up,

so ``(u, v, w)`` is right-handed with ``w`` along world +z (README "Conventions"). With the
mean-wind direction ``chi`` measured from +x toward +y, the world ENU turbulence is
``(u cos chi - v sin chi, u sin chi + v cos chi, w)``; that rotation belongs to the wind model,
not to this module.

Spectra (Taylor's frozen turbulence, advected at the airspeed ``V``)
--------------------------------------------------------------------
The shaping filters are the MIL-F-8785C forms::

    H_u(s) = sigma_u sqrt(2 L_u / (pi V)) / (1 + (L_u/V) s)
    H_v(s) = sigma_v sqrt(L_v / (pi V)) (1 + sqrt(3) (L_v/V) s) / (1 + (L_v/V) s)^2
    H_w(s) = sigma_w sqrt(L_w / (pi V)) (1 + sqrt(3) (L_w/V) s) / (1 + (L_w/V) s)^2

so that ``Phi(omega) = |H(j omega)|^2`` is the one-sided power spectrum in omega (rad/s),
integrating to sigma^2 over [0, inf)::

    Phi_u(omega) = sigma_u^2 (2 L_u / (pi V)) / (1 + (L_u omega / V)^2)
    Phi_v(omega) = sigma_v^2 (L_v / (pi V)) (1 + 3 (L_v omega / V)^2) / (1 + (L_v omega / V)^2)^2

(``w`` like ``v``). The paper's first-order stand-ins for ``v`` and ``w`` are not used.

Correlation lengths
-------------------
With the separation ``xi = V tau`` (m), the autocorrelation functions are::

    rho_u(xi) = exp(-xi / L_u)                          integral scale  L_u
    rho_v(xi) = (1 - xi / (2 L_v)) exp(-xi / L_v)       integral scale  L_v / 2

(``w`` like ``v``). The correlation length checked by the unit tests is the ``L`` of these
formulas, measured by a least-squares fit of the analytic shape to the sample autocorrelation
over ``0 <= xi <= L/2`` (the short lags carry most of the information about ``L``); it is not
the integral scale, which is ``L/2`` for ``v`` and ``w``.

Discretisation
--------------
State ``x`` (5,): ``x[0]`` the u filter, ``x[1:3]`` the v filter, ``x[3:5]`` the w filter;
output ``(u, v, w) = c @ x``. With ``T = L / V`` the realisations are

* u, with ``a = x[0]``: ``a' = -a / T + sqrt(2/T) n``, ``u = a``;
* v, with ``(a, b) = (x[1], x[2])``, and w, with ``(a, b) = (x[3], x[4])``:
  ``a' = b / T``, ``b' = (-a - 2 b) / T + n / sqrt(T)``, ``v = a + sqrt(3) b``,

with ``n`` unit-intensity white noise (``E[n(t) n(t')] = delta(t - t')``) and the noise
inputs multiplied by sigma. Their transfer functions are ``sqrt(pi) H`` (the factor converts
the MIL one-sided convention to unit-intensity noise), so the output spectra are the ``Phi``
above; the stationary state covariances are ``sigma^2`` (u) and ``sigma^2 diag(1/4, 1/4)``
(v, w), so the states are in m/s.

They are discretised exactly over ``dt`` (matrix exponential for ``phi``, Van Loan's method
for the process-noise covariance ``Qd``), so the samples ``x_k`` have exactly the joint
distribution of the continuous process at ``t = k dt``: the variance is sigma^2 and the
autocorrelation is the one above at every lag ``k dt``, for any ``dt``. Each filter's noise
input is finally rescaled so that the stationary output variance of the *stored*
floating-point model (from its discrete Lyapunov equation) is sigma^2 to rounding; this
removes the small errors of the matrix exponential and of rounding ``phi``, which
``1 / (1 - |lambda|^2)`` amplifies at small steps. The update is::

    x_{k+1} = phi @ x_k + chol_q @ n_k,   n_k ~ N(0, I_5),   (u, v, w)_{k+1} = c @ x_{k+1}

``phi`` and ``chol_q`` are block diagonal (the three components are independent).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numba import njit

from qball_common.jit_inner import ERROR_MODEL, inner_njit

__all__ = [
    "DrydenScales",
    "DrydenDiscrete",
    "mil_8785c_low_altitude",
    "dryden_discrete",
    "dryden_advance",
    "gust_1cos",
    "validate_gust_1cos",
    "generate",
    "N_TURB_STATE",
    "FT_M",
]

FT_M = 0.3048  # one international foot, m (exact)
N_TURB_STATE = 5  # length of the filter state x
MIL_MIN_ALT_FT = 10.0  # lower end of the MIL-F-8785C low-altitude model, ft
MIL_MAX_ALT_FT = 1000.0  # upper end of the MIL-F-8785C low-altitude model, ft

_BLOCKS = ((0, 1), (1, 3), (3, 5))  # state slices of the u, v, w filters
# Smallest step in units of the filter time constant, dt V / L: below it phi rounds so close
# to 1 that the stationary covariance is no longer determined (a random walk).
_MIN_STEP_OVER_TAU = 1e-10
_GENERATE_CHUNK_STEPS = 65536  # noise rows drawn per chunk in generate()


def _require_finite(where: str, name: str, value) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{where}: {name} must be finite, got {value!r}")
    return value


def _require_gt0(where: str, name: str, value) -> float:
    value = _require_finite(where, name, value)
    if not value > 0.0:
        raise ValueError(f"{where}: {name} must be > 0, got {value!r}")
    return value


def _require_ge0(where: str, name: str, value) -> float:
    value = _require_finite(where, name, value)
    if not value >= 0.0:
        raise ValueError(f"{where}: {name} must be >= 0, got {value!r}")
    return value


@dataclass(frozen=True)
class DrydenScales:
    """Turbulence intensities (1 sigma, m/s) and MIL-F-8785C scale lengths (m) of the
    ``u`` (along the mean wind), ``v`` (lateral) and ``w`` (vertical) components.

    Validated on construction: sigmas finite and >= 0 (0 switches a component off), lengths
    finite and > 0.
    """

    sigma_u_m_s: float
    sigma_v_m_s: float
    sigma_w_m_s: float
    length_u_m: float
    length_v_m: float
    length_w_m: float

    def __post_init__(self) -> None:
        for name in ("sigma_u_m_s", "sigma_v_m_s", "sigma_w_m_s"):
            object.__setattr__(self, name, _require_ge0("DrydenScales", name, getattr(self, name)))
        for name in ("length_u_m", "length_v_m", "length_w_m"):
            object.__setattr__(self, name, _require_gt0("DrydenScales", name, getattr(self, name)))


def mil_8785c_low_altitude(altitude_m: float, w20_m_s: float) -> DrydenScales:
    """MIL-F-8785C low-altitude turbulence scales.

    ``altitude_m`` (height above ground) is converted to feet and clamped to the model's
    range [10 ft, 1000 ft], so any finite value is accepted (a vehicle on the ground gets the
    10 ft scales). ``w20_m_s`` is the wind speed at 20 ft (>= 0). With h in ft::

        L_w = h,   L_u = L_v = h / (0.177 + 0.000823 h)^1.2          (converted to m)
        sigma_w = 0.1 W20,   sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4

    At h <= 10 ft: L_u = L_v = 23.1 m, L_w = 3.05 m, sigma_u = sigma_v = 1.963 sigma_w.
    """
    where = "mil_8785c_low_altitude"
    altitude_m = _require_finite(where, "altitude_m", altitude_m)
    w20_m_s = _require_ge0(where, "w20_m_s", w20_m_s)
    h_ft = min(max(altitude_m / FT_M, MIL_MIN_ALT_FT), MIL_MAX_ALT_FT)
    base = 0.177 + 0.000823 * h_ft
    length_uv_m = h_ft / base**1.2 * FT_M
    length_w_m = h_ft * FT_M
    sigma_w_m_s = 0.1 * w20_m_s
    sigma_uv_m_s = sigma_w_m_s / base**0.4
    return DrydenScales(
        sigma_u_m_s=sigma_uv_m_s,
        sigma_v_m_s=sigma_uv_m_s,
        sigma_w_m_s=sigma_w_m_s,
        length_u_m=length_uv_m,
        length_v_m=length_uv_m,
        length_w_m=length_w_m,
    )


def _check_array(name: str, arr, shape: tuple[int, ...]) -> np.ndarray:
    if not isinstance(arr, np.ndarray) or arr.dtype != np.float64 or arr.shape != shape \
            or not arr.flags.c_contiguous:
        got = (f"{type(arr).__name__}" if not isinstance(arr, np.ndarray)
               else f"{arr.dtype} {arr.shape}{'' if arr.flags.c_contiguous else ' non-contiguous'}")
        raise ValueError(f"DrydenDiscrete: {name} must be a C-contiguous float64 array of "
                         f"shape {shape}, got {got}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"DrydenDiscrete: {name} must be finite")
    return arr


@dataclass(frozen=True, eq=False)
class DrydenDiscrete:
    """The exactly discretised Dryden filter for one airspeed and step (module docstring).

    Arrays are float64, C-contiguous and read-only:

    * ``phi`` (5, 5): state transition over ``dt_s``;
    * ``chol_q`` (5, 5): lower-triangular factor of the process-noise covariance, driven by
      unit standard normals;
    * ``c`` (3, 5): output matrix, ``(u, v, w) = c @ x`` in m/s, mean-wind-aligned frame;
    * ``p0_chol`` (5, 5): lower-triangular factor of the stationary state covariance,
      ``x0 = p0_chol @ N(0, I_5)`` starts the filter in its stationary distribution.
    """

    phi: np.ndarray
    chol_q: np.ndarray
    c: np.ndarray
    p0_chol: np.ndarray
    scales: DrydenScales
    airspeed_m_s: float
    dt_s: float

    def __post_init__(self) -> None:
        n = N_TURB_STATE
        for name, shape in (("phi", (n, n)), ("chol_q", (n, n)), ("c", (3, n)),
                            ("p0_chol", (n, n))):
            _check_array(name, getattr(self, name), shape)
        if not isinstance(self.scales, DrydenScales):
            raise ValueError(f"DrydenDiscrete: scales must be a DrydenScales, "
                             f"got {type(self.scales).__name__}")
        object.__setattr__(self, "airspeed_m_s",
                           _require_gt0("DrydenDiscrete", "airspeed_m_s", self.airspeed_m_s))
        object.__setattr__(self, "dt_s", _require_gt0("DrydenDiscrete", "dt_s", self.dt_s))


def _van_loan(a: np.ndarray, b: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation of x' = a x + b n (n unit-intensity white noise) over dt_s:
    phi = e^{a dt}, Qd = int_0^dt e^{a s} b b^T e^{a^T s} ds (Van Loan 1978)."""
    n = a.shape[0]
    m = np.zeros((2 * n, 2 * n))
    m[:n, :n] = -a
    m[:n, n:] = b @ b.T
    m[n:, n:] = a.T
    f = scipy.linalg.expm(m * dt_s)
    phi = np.ascontiguousarray(f[n:, n:].T)
    qd = phi @ f[:n, n:]
    return phi, 0.5 * (qd + qd.T)


def _stationary_cov(phi: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """Solve P = phi P phi^T + qd accurately when phi is close to the identity.

    Written with E = phi - I (exact in floating point for diagonal entries in [0.5, 2]):
    -(E P + P E^T + E P E^T) = qd. The usual form (I - phi (x) phi) loses about
    log10(1/(1 - |lambda|^2)) digits to the cancellation 1 - lambda^2 at small steps.
    """
    n = phi.shape[0]
    e = phi - np.eye(n)
    eye = np.eye(n)
    op = -(np.kron(e, eye) + np.kron(eye, e) + np.kron(e, e))
    p = np.linalg.solve(op, qd.reshape(-1)).reshape(n, n)
    return 0.5 * (p + p.T)


def _chol_lower(mat: np.ndarray) -> np.ndarray:
    """Lower Cholesky factor of a symmetric positive-definite matrix (1x1 handled exactly)."""
    if mat.shape == (1, 1):
        return np.sqrt(mat)
    return np.linalg.cholesky(mat)


@functools.lru_cache(maxsize=256)
def dryden_discrete(scales: DrydenScales, airspeed_m_s: float, dt_s: float) -> DrydenDiscrete:
    """Exactly discretised Dryden filter for the advection speed ``airspeed_m_s`` (> 0; callers
    clamp to a small minimum such as 0.5 m/s) and the step ``dt_s`` (> 0).

    The stationary variance of each output component equals sigma^2 to rounding at any step
    (module docstring). A sigma of 0 gives a component that is identically zero. Raises
    ValueError naming the argument for invalid input, including a step so small against the
    filter time constant (``dt_s * airspeed_m_s / L < 1e-10``) that ``phi`` rounds to 1.
    """
    where = "dryden_discrete"
    if not isinstance(scales, DrydenScales):
        raise ValueError(f"{where}: scales must be a DrydenScales, got {type(scales).__name__}")
    airspeed_m_s = _require_gt0(where, "airspeed_m_s", airspeed_m_s)
    dt_s = _require_gt0(where, "dt_s", dt_s)

    n = N_TURB_STATE
    phi = np.zeros((n, n))
    chol_q = np.zeros((n, n))
    c = np.zeros((3, n))
    p0_chol = np.zeros((n, n))
    comps = (
        (scales.sigma_u_m_s, scales.length_u_m, True),
        (scales.sigma_v_m_s, scales.length_v_m, False),
        (scales.sigma_w_m_s, scales.length_w_m, False),
    )
    for row, ((lo, hi), (sigma_m_s, length_m, first_order)) in enumerate(zip(_BLOCKS, comps)):
        tau_s = length_m / airspeed_m_s
        if not dt_s / tau_s >= _MIN_STEP_OVER_TAU:
            raise ValueError(
                f"{where}: dt_s * airspeed_m_s / length = {dt_s / tau_s!r} is below "
                f"{_MIN_STEP_OVER_TAU} (length {length_m!r} m): raise airspeed_m_s or dt_s")
        if first_order:
            a = np.array([[-1.0 / tau_s]])
            b = np.array([[math.sqrt(2.0 / tau_s)]])
            c_blk = np.array([1.0])
        else:
            a = np.array([[0.0, 1.0], [-1.0, -2.0]]) / tau_s
            b = np.array([[0.0], [1.0 / math.sqrt(tau_s)]])
            c_blk = np.array([1.0, math.sqrt(3.0)])
        phi_blk, qd_blk = _van_loan(a, b, dt_s)
        chol_blk = _chol_lower(qd_blk)
        # Stationary covariance of the model as stored (unit-variance design, so gain ~ 1):
        p_blk = _stationary_cov(phi_blk, chol_blk @ chol_blk.T)
        var_unit = float(c_blk @ p_blk @ c_blk)
        gain = sigma_m_s / math.sqrt(var_unit)
        phi[lo:hi, lo:hi] = phi_blk
        chol_q[lo:hi, lo:hi] = gain * chol_blk
        p0_chol[lo:hi, lo:hi] = gain * _chol_lower(p_blk)
        c[row, lo:hi] = c_blk
    for arr in (phi, chol_q, c, p0_chol):
        arr.setflags(write=False)
    return DrydenDiscrete(phi=phi, chol_q=chol_q, c=c, p0_chol=p0_chol, scales=scales,
                          airspeed_m_s=airspeed_m_s, dt_s=dt_s)


@inner_njit(fastmath=False)
def dryden_advance(x, phi, chol_q, c, noise, out_uvw):
    """One filter step, in place and without allocation (runs every physics step).

    ``x`` (5,) <- ``phi @ x + chol_q @ noise``; ``out_uvw`` (3,) <- ``c @ x`` (new state), m/s,
    mean-wind-aligned frame. ``noise`` is a (5,) view of pre-drawn standard normals. Shapes
    are not checked here (validate where the arrays are built).
    """
    xo = (x[0], x[1], x[2], x[3], x[4])  # old state: phi @ x needs it while x is rewritten
    for i in range(5):
        acc = 0.0
        for j in range(5):
            acc += phi[i, j] * xo[j]
        for j in range(5):
            acc += chol_q[i, j] * noise[j]
        x[i] = acc
    for r in range(3):
        acc = 0.0
        for j in range(5):
            acc += c[r, j] * x[j]
        out_uvw[r] = acc


@inner_njit(fastmath=False)
def gust_1cos(t_s, start_s, rise_s, hold_s, peak_m_s):
    """1-cos discrete gust speed at sim time ``t_s`` (m/s).

    0 for ``t_s <= start_s``; ``peak/2 (1 - cos(pi (t - start)/rise))`` while rising
    (evaluated as ``peak sin^2(pi (t - start)/(2 rise))``, which has no cancellation near the
    ends, so the gust is non-zero right after the start and right before the end);
    exactly ``peak_m_s`` for ``start_s + rise_s <= t_s <= start_s + rise_s + hold_s``; the
    mirror image while falling; exactly 0 for ``t_s >= start_s + 2.0 * rise_s + hold_s``
    (the boundaries are these expressions, evaluated in this order).
    Callers must pass ``rise_s > 0`` and ``hold_s >= 0`` (not checked here; see
    :func:`validate_gust_1cos`). ``peak_m_s`` may have either sign.
    """
    if t_s <= start_s:
        return 0.0
    end_rise_s = start_s + rise_s
    if t_s < end_rise_s:
        s = math.sin(0.5 * math.pi * (t_s - start_s) / rise_s)
        return peak_m_s * s * s
    end_hold_s = start_s + rise_s + hold_s
    if t_s <= end_hold_s:
        return peak_m_s
    end_s = start_s + 2.0 * rise_s + hold_s
    if t_s < end_s:
        s = math.sin(0.5 * math.pi * (end_s - t_s) / rise_s)
        return peak_m_s * s * s
    return 0.0


def validate_gust_1cos(start_s: float, rise_s: float, hold_s: float, peak_m_s: float) -> None:
    """Raise ValueError naming the argument unless the :func:`gust_1cos` arguments are valid
    (all finite, ``rise_s > 0``, ``hold_s >= 0``)."""
    where = "gust_1cos"
    _require_finite(where, "start_s", start_s)
    _require_gt0(where, "rise_s", rise_s)
    _require_ge0(where, "hold_s", hold_s)
    _require_finite(where, "peak_m_s", peak_m_s)


@njit(cache=True, no_cfunc_wrapper=True, error_model=ERROR_MODEL, fastmath=False)
def _generate_kernel(x, phi, chol_q, c, noise, out, row0):
    for k in range(noise.shape[0]):
        dryden_advance(x, phi, chol_q, c, noise[k], out[row0 + k])


def generate(disc: DrydenDiscrete, n_steps: int, seed: int) -> np.ndarray:
    """``n_steps`` consecutive turbulence samples (n_steps, 3) = (u, v, w) in m/s.

    Starts in the stationary distribution, ``x0 = p0_chol @ z0``, then row ``k`` is
    ``c @ x_{k+1}`` with ``x_{k+1} = phi @ x_k + chol_q @ n_k``. Random numbers come from
    ``numpy.random.Generator(PCG64(seed))`` in this order: ``z0`` (5 standard normals), then
    the rows ``n_0, n_1, ...`` (5 each), as ``standard_normal(5)`` followed by
    ``standard_normal((n_steps, 5))`` would draw them.
    """
    where = "generate"
    if not isinstance(disc, DrydenDiscrete):
        raise ValueError(f"{where}: disc must be a DrydenDiscrete, got {type(disc).__name__}")
    if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 0:
        raise ValueError(f"{where}: n_steps must be an integer >= 0, got {n_steps!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"{where}: seed must be an integer >= 0, got {seed!r}")
    n_steps = int(n_steps)
    rng = np.random.Generator(np.random.PCG64(int(seed)))
    x = disc.p0_chol @ rng.standard_normal(N_TURB_STATE)
    out = np.empty((n_steps, 3))
    for row0 in range(0, n_steps, _GENERATE_CHUNK_STEPS):
        rows = min(_GENERATE_CHUNK_STEPS, n_steps - row0)
        noise = rng.standard_normal((rows, N_TURB_STATE))
        _generate_kernel(x, disc.phi, disc.chol_q, disc.c, noise, out, row0)
    return out
