"""Unit tests of sitl.turbulence: MIL-F-8785C scales, the exactly discretised Dryden filter,
the compiled step kernel and the 1-cos gust.

Correlation length measured here: the L of the analytic autocorrelations
rho_u(xi) = exp(-xi/L) and rho_v,w(xi) = (1 - xi/(2L)) exp(-xi/L), xi = V tau, obtained by a
least-squares fit of that shape to the sample autocorrelation (about the known zero mean) over
0 <= xi <= L/2.
"""
from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from sitl.turbulence import (
    DrydenDiscrete,
    DrydenScales,
    dryden_advance,
    dryden_discrete,
    generate,
    gust_1cos,
    mil_8785c_low_altitude,
    validate_gust_1cos,
)
from sitl.turbulence import _generate_kernel  # the compiled loop behind generate()

V_M_S = 6.7  # strong-wind case of MODEL.md 2.5: advection speed = W20 = mean wind
W20_M_S = 6.7
ALT_M = 0.5
BLOCKS = ((0, 1), (1, 3), (3, 5))  # documented state layout: u (1), v (2), w (2)


@pytest.fixture(scope="module")
def scales() -> DrydenScales:
    return mil_8785c_low_altitude(ALT_M, W20_M_S)


def _sigmas(sc: DrydenScales) -> np.ndarray:
    return np.array([sc.sigma_u_m_s, sc.sigma_v_m_s, sc.sigma_w_m_s])


def _lengths(sc: DrydenScales) -> np.ndarray:
    return np.array([sc.length_u_m, sc.length_v_m, sc.length_w_m])


def _rho_model(component: int, xi_m: np.ndarray, length_m: float) -> np.ndarray:
    if component == 0:
        return np.exp(-xi_m / length_m)
    return (1.0 - xi_m / (2.0 * length_m)) * np.exp(-xi_m / length_m)


# --- MIL-F-8785C scales --------------------------------------------------------------------------

def test_mil_scales_at_half_metre_strong_wind(scales):
    """Given the vehicle at 0.5 m (below the 10 ft floor) and W20 = 6.7 m/s,
    when the MIL-F-8785C low-altitude scales are computed,
    then they are the 10 ft values of MODEL.md 2.5."""
    assert scales.sigma_u_m_s == pytest.approx(1.315, abs=0.01)
    assert scales.sigma_v_m_s == pytest.approx(1.315, abs=0.01)
    assert scales.sigma_w_m_s == pytest.approx(0.67, rel=1e-12)
    assert scales.length_u_m == pytest.approx(23.1, abs=0.1)
    assert scales.length_v_m == pytest.approx(23.1, abs=0.1)
    assert scales.length_w_m == pytest.approx(3.05, abs=0.005)
    assert scales.sigma_u_m_s / scales.sigma_w_m_s == pytest.approx(1.963, abs=1e-3)


def test_mil_altitude_is_clamped_to_the_model_range():
    """Given altitudes below 10 ft (including the ground and below it) and above 1000 ft,
    when the scales are computed,
    then they equal the scales at 10 ft and 1000 ft, and in between L_w = h."""
    at_floor = mil_8785c_low_altitude(0.0, 5.0)
    for alt_m in (-0.2, 1.0, 3.0):
        assert mil_8785c_low_altitude(alt_m, 5.0) == at_floor
    assert at_floor.length_w_m == pytest.approx(10 * 0.3048, rel=1e-15)
    at_top = mil_8785c_low_altitude(2000.0, 5.0)
    assert mil_8785c_low_altitude(400.0, 5.0) == at_top
    assert at_top.length_w_m == pytest.approx(1000 * 0.3048, rel=1e-15)
    assert at_top.length_u_m == pytest.approx(1000 * 0.3048, rel=1e-12)  # base = 1 at 1000 ft
    mid = mil_8785c_low_altitude(30.48, 5.0)  # 100 ft
    assert mid.length_w_m == pytest.approx(30.48, rel=1e-12)
    assert mid.length_u_m == pytest.approx(100.0 / (0.177 + 0.0823) ** 1.2 * 0.3048, rel=1e-12)
    assert mid.sigma_u_m_s == pytest.approx(0.5 / (0.177 + 0.0823) ** 0.4, rel=1e-12)
    assert at_floor.length_u_m < mid.length_u_m < at_top.length_u_m  # scales grow with height


# --- sample statistics ---------------------------------------------------------------------------

def _sample_statistics(disc: DrydenDiscrete, total_s: float, seed0: int):
    """Sample sigma, mean and fitted correlation length of u, v, w from independent 1000 s
    segments (each started in the stationary distribution by generate()). The autocorrelation
    is taken on the output decimated to 10 ms."""
    dt_s = disc.dt_s
    seg_steps = int(round(1000.0 / dt_s))
    n_seg = int(round(total_s / 1000.0))
    dec = max(1, int(round(0.01 / dt_s)))
    lag_s = dt_s * dec
    lengths_m = _lengths(disc.scales)
    max_lag = [int(math.floor(0.5 * length / (disc.airspeed_m_s * lag_s))) for length in lengths_m]
    sum_sq = np.zeros(3)
    sum_y = np.zeros(3)
    count = 0
    acf_sum = [np.zeros(m + 1) for m in max_lag]
    pairs = [np.zeros(m + 1) for m in max_lag]
    for seg in range(n_seg):
        y = generate(disc, seg_steps, seed0 + seg)
        sum_sq += np.einsum("ij,ij->j", y, y)
        sum_y += y.sum(axis=0)
        count += y.shape[0]
        yd = y[::dec]
        n = yd.shape[0]
        for comp in range(3):
            nfft = 1 << int(math.ceil(math.log2(n + max_lag[comp] + 1)))
            f = np.fft.rfft(yd[:, comp], nfft)
            acf_sum[comp] += np.fft.irfft(f * np.conj(f), nfft)[: max_lag[comp] + 1]
            pairs[comp] += n - np.arange(max_lag[comp] + 1)
    sigma = np.sqrt(sum_sq / count)
    mean = sum_y / count
    fitted = np.zeros(3)
    for comp in range(3):
        acov = acf_sum[comp] / pairs[comp]
        rho = acov / acov[0]
        xi_m = disc.airspeed_m_s * lag_s * np.arange(max_lag[comp] + 1)
        true_l = lengths_m[comp]
        res = minimize_scalar(
            lambda length, comp=comp, xi_m=xi_m, rho=rho:
                float(np.sum((rho - _rho_model(comp, xi_m, length)) ** 2)),
            bounds=(0.2 * true_l, 5.0 * true_l), method="bounded",
            options={"xatol": 1e-6 * true_l})
        fitted[comp] = res.x
    return sigma, mean, fitted


@pytest.mark.parametrize("dt_s, seed0", [(1e-3, 81_000), (1e-2, 82_000)])
def test_sample_sigma_and_correlation_length(scales, dt_s, seed0):
    """Given the 0.5 m / 6.7 m/s scales at V = 6.7 m/s and a 1 ms or 10 ms step,
    when 10 000 s of turbulence are generated (~2900 correlation times of u and v,
    ~22 000 of w),
    then the sample sigma of u, v, w is within 5 % of the spec, the mean is near zero, and
    the fitted correlation length is within 10 % of L (sampling std over independent seeds:
    sigma 1.0 %, L 2.4 % for u and v, 0.9 % for w, at either step)."""
    disc = dryden_discrete(scales, V_M_S, dt_s)
    sigma, mean, fitted = _sample_statistics(disc, 10_000.0, seed0)
    want_sigma = _sigmas(scales)
    np.testing.assert_allclose(sigma, want_sigma, rtol=0.05)
    assert np.all(np.abs(mean) < 0.15 * want_sigma), mean
    np.testing.assert_allclose(fitted, _lengths(scales), rtol=0.10)


# --- exactness of the discrete model -------------------------------------------------------------

def _exact_stationary_cov(phi_blk: np.ndarray, chol_blk: np.ndarray) -> list[list[Fraction]]:
    """Exact (rational) solution of P = phi P phi^T + L L^T for the float entries as stored."""
    n = phi_blk.shape[0]
    phi = [[Fraction(float(v)) for v in row] for row in phi_blk]
    lo = [[Fraction(float(v)) for v in row] for row in chol_blk]
    q = [[sum(lo[i][k] * lo[j][k] for k in range(n)) for j in range(n)] for i in range(n)]
    unknowns = [(i, j) for i in range(n) for j in range(i, n)]
    index = {ij: k for k, ij in enumerate(unknowns)}
    m = len(unknowns)
    rows = []
    for (i, j) in unknowns:
        coef = [Fraction(0)] * (m + 1)
        coef[index[(i, j)]] += 1
        for k in range(n):
            for l in range(n):
                coef[index[(min(k, l), max(k, l))]] -= phi[i][k] * phi[j][l]
        coef[m] = q[i][j]
        rows.append(coef)
    for col in range(m):  # Gauss-Jordan, exact
        piv = next(r for r in range(col, m) if rows[r][col] != 0)
        rows[col], rows[piv] = rows[piv], rows[col]
        for r in range(m):
            if r != col and rows[r][col] != 0:
                f = rows[r][col] / rows[col][col]
                rows[r] = [a - f * b for a, b in zip(rows[r], rows[col])]
    sol = [rows[k][m] / rows[k][k] for k in range(m)]
    return [[sol[index[(min(i, j), max(i, j))]] for j in range(n)] for i in range(n)]


@pytest.mark.parametrize("dt_s", [1e-4, 1e-3, 0.05])
def test_stationary_output_variance_is_exactly_sigma_squared(scales, dt_s):
    """Given the discrete model at a small, a nominal and a large step,
    when its stationary covariance is solved exactly in rational arithmetic from the stored
    float phi and chol_q,
    then each output variance c P c^T equals sigma^2 to 1e-12 relative, and the three
    filters are exactly independent (block-diagonal phi, chol_q, c)."""
    disc = dryden_discrete(scales, V_M_S, dt_s)
    mask = np.zeros((5, 5), dtype=bool)
    for lo, hi in BLOCKS:
        mask[lo:hi, lo:hi] = True
    assert np.all(disc.phi[~mask] == 0.0) and np.all(disc.chol_q[~mask] == 0.0)
    for comp, (lo, hi) in enumerate(BLOCKS):
        assert np.all(np.delete(disc.c[comp], np.s_[lo:hi]) == 0.0)
        p = _exact_stationary_cov(disc.phi[lo:hi, lo:hi], disc.chol_q[lo:hi, lo:hi])
        c = [Fraction(float(v)) for v in disc.c[comp, lo:hi]]
        var = sum(c[i] * p[i][j] * c[j] for i in range(hi - lo) for j in range(hi - lo))
        want = Fraction(float(_sigmas(scales)[comp])) ** 2
        assert abs(float((var - want) / want)) < 1e-12


@pytest.mark.parametrize("dt_s", [1e-4, 1e-3, 0.05])
def test_start_covariance_is_the_stationary_one(scales, dt_s):
    """Given the discrete model,
    when P0 = p0_chol p0_chol^T is propagated one step,
    then it is unchanged (P0 = phi P0 phi^T + Q), its output variances are sigma^2 and
    p0_chol and chol_q are lower triangular."""
    disc = dryden_discrete(scales, V_M_S, dt_s)
    p0 = disc.p0_chol @ disc.p0_chol.T
    q = disc.chol_q @ disc.chol_q.T
    resid = p0 - (disc.phi @ p0 @ disc.phi.T + q)
    assert np.max(np.abs(resid)) < 1e-13 * np.max(np.abs(p0))
    np.testing.assert_allclose(np.diag(disc.c @ p0 @ disc.c.T), _sigmas(scales) ** 2,
                               rtol=1e-12)
    assert np.all(np.triu(disc.p0_chol, 1) == 0.0) and np.all(np.triu(disc.chol_q, 1) == 0.0)


@pytest.mark.parametrize("dt_s", [1e-3, 0.05])
def test_discrete_autocovariance_is_the_mil_one_at_every_lag(scales, dt_s):
    """Given the discrete model (exact discretisation),
    when its autocovariance c phi^k P0 c^T is evaluated at lags k dt up to 3 L_u / V,
    then it equals sigma^2 exp(-xi/L) for u and sigma^2 (1 - xi/2L) exp(-xi/L) for v and w
    (xi = V k dt) to 1e-10 of sigma^2, with no cross-covariance."""
    disc = dryden_discrete(scales, V_M_S, dt_s)
    p0 = disc.p0_chol @ disc.p0_chol.T
    sig2 = _sigmas(scales) ** 2
    lengths_m = _lengths(scales)
    stride = 10 if dt_s < 0.01 else 1  # check every stride-th lag
    n_lag = int(3.0 * scales.length_u_m / (V_M_S * dt_s))
    phi_stride = np.linalg.matrix_power(disc.phi, stride)
    c_k = disc.c.copy()  # c phi^k, propagated stride by stride
    worst = 0.0
    for k in range(0, n_lag + 1, stride):
        cov = c_k @ p0 @ disc.c.T
        xi_m = V_M_S * k * dt_s
        want = np.array([sig2[i] * _rho_model(i, np.array(xi_m), lengths_m[i])
                         for i in range(3)])
        worst = max(worst, float(np.max(np.abs(np.diag(cov) - want) / sig2)))
        worst = max(worst, float(np.max(np.abs(cov - np.diag(np.diag(cov)))) / sig2.min()))
        c_k = c_k @ phi_stride
    assert worst < 1e-10


@pytest.mark.parametrize("dt_s", [1e-4, 1e-3, 0.05, 2.0])
def test_first_order_and_second_order_blocks_match_closed_forms(scales, dt_s):
    """Given the documented realisations (u: x' = -x/T + sqrt(2/T) n; v, w: double pole at -1/T),
    when discretised over dt,
    then phi_u = exp(-dt/T), the u noise std is sigma_u sqrt(1 - phi_u^2) and the v, w blocks
    of phi are exp(-s) [[1 + s, s], [-s, 1 - s]] with s = dt/T."""
    disc = dryden_discrete(scales, V_M_S, dt_s)
    t_u = scales.length_u_m / V_M_S
    phi_u = math.exp(-dt_s / t_u)
    assert disc.phi[0, 0] == pytest.approx(phi_u, rel=1e-14)
    assert disc.chol_q[0, 0] == pytest.approx(
        scales.sigma_u_m_s * math.sqrt(-math.expm1(-2.0 * dt_s / t_u)), rel=1e-12)
    for (lo, hi), length in ((BLOCKS[1], scales.length_v_m), (BLOCKS[2], scales.length_w_m)):
        s = dt_s * V_M_S / length
        want = math.exp(-s) * np.array([[1.0 + s, s], [-s, 1.0 - s]])
        np.testing.assert_allclose(disc.phi[lo:hi, lo:hi], want, rtol=1e-13, atol=1e-13)


def test_zero_sigma_gives_zero_component():
    """Given sigma_v = 0 (and then all sigmas 0),
    when turbulence is generated,
    then v (resp. every component) is exactly zero and the others are not."""
    sc = DrydenScales(sigma_u_m_s=1.0, sigma_v_m_s=0.0, sigma_w_m_s=0.5,
                      length_u_m=20.0, length_v_m=20.0, length_w_m=3.0)
    y = generate(dryden_discrete(sc, V_M_S, 1e-3), 5000, seed=3)
    assert np.all(y[:, 1] == 0.0)
    assert np.std(y[:, 0]) > 0.1 and np.std(y[:, 2]) > 0.05
    calm = DrydenScales(0.0, 0.0, 0.0, 20.0, 20.0, 3.0)
    assert np.all(generate(dryden_discrete(calm, V_M_S, 1e-3), 1000, seed=3) == 0.0)


# --- kernel --------------------------------------------------------------------------------------

def test_advance_matches_generate_step_for_step(scales):
    """Given the noise stream that generate() documents (z0, then 5 normals per step),
    when dryden_advance is stepped by hand over more than one generate() chunk,
    then every output matches generate() to 1e-15 m/s."""
    disc = dryden_discrete(scales, V_M_S, 1e-3)
    n, seed = 100_000, 11
    y_gen = generate(disc, n, seed)
    rng = np.random.Generator(np.random.PCG64(seed))
    x = disc.p0_chol @ rng.standard_normal(5)
    noise = rng.standard_normal((n, 5))
    out = np.empty(3)
    y_hand = np.empty((n, 3))
    for k in range(n):
        dryden_advance(x, disc.phi, disc.chol_q, disc.c, noise[k], out)
        y_hand[k] = out
    assert np.max(np.abs(y_hand - y_gen)) <= 1e-15


def test_advance_is_phi_x_plus_chol_noise(scales):
    """Given a state and a noise row,
    when dryden_advance runs once,
    then x becomes phi x + chol_q n and out_uvw = c x (numpy reference, 1e-15)."""
    disc = dryden_discrete(scales, V_M_S, 1e-2)
    rng = np.random.Generator(np.random.PCG64(5))
    x = rng.standard_normal(5)
    n = rng.standard_normal(5)
    want_x = disc.phi @ x + disc.chol_q @ n
    out = np.full(3, np.nan)
    dryden_advance(x, disc.phi, disc.chol_q, disc.c, n, out)
    np.testing.assert_allclose(x, want_x, rtol=0, atol=1e-15)
    np.testing.assert_allclose(out, disc.c @ want_x, rtol=0, atol=1e-15)


def test_generate_runs_the_compiled_kernel_for_two_million_steps(scales):
    """Given a discrete model,
    when 2e6 steps (31 noise chunks) are generated,
    then they are (n, 3) float64 and finite, and they came from the numba-compiled loop (it has
    a compiled signature), not from a Python loop. Their speed (about 0.3 s for 2e6 steps)
    is a benchmark figure, ``python benchmarks/bench_turbulence.py``: a test on a shared
    machine cannot time it."""
    disc = dryden_discrete(scales, V_M_S, 1e-3)
    y = generate(disc, 2_000_000, seed=1)
    assert y.shape == (2_000_000, 3) and y.dtype == np.float64 and np.isfinite(y).all()
    assert _generate_kernel.signatures  # (dryden_advance is compiled into it)


def test_matrices_are_read_only_c_contiguous_float64(scales):
    """Given a discrete model,
    when its arrays are inspected,
    then they are float64, C-contiguous, of the documented shapes and not writeable."""
    disc = dryden_discrete(scales, V_M_S, 1e-3)
    for name, shape in (("phi", (5, 5)), ("chol_q", (5, 5)), ("c", (3, 5)), ("p0_chol", (5, 5))):
        arr = getattr(disc, name)
        assert arr.shape == shape and arr.dtype == np.float64 and arr.flags.c_contiguous
        assert not arr.flags.writeable
    assert disc.airspeed_m_s == V_M_S and disc.dt_s == 1e-3 and disc.scales == scales


# --- gust ----------------------------------------------------------------------------------------

START_S, RISE_S, HOLD_S, PEAK_M_S = 20.0, 0.7, 1.3, 3.0
END_S = START_S + 2.0 * RISE_S + HOLD_S


def test_gust_is_zero_outside_its_window_and_peak_in_the_hold():
    """Given a gust (start 20 s, rise 0.7 s, hold 1.3 s, peak 3 m/s),
    when it is evaluated before, at and after its window,
    then it is 0 up to the start and from start + 2 rise + hold on, non-zero just inside both
    ends (the duration is exact), and exactly the peak during the whole hold."""
    g = lambda t: gust_1cos(t, START_S, RISE_S, HOLD_S, PEAK_M_S)  # noqa: E731
    for t in (0.0, 19.0, START_S, END_S, END_S + 1e-9, 100.0):
        assert g(t) == 0.0
    assert g(np.nextafter(START_S, np.inf)) > 0.0
    assert g(np.nextafter(END_S, -np.inf)) > 0.0
    for t in np.linspace(START_S + RISE_S, START_S + RISE_S + HOLD_S, 101):
        assert g(t) == PEAK_M_S
    assert g(START_S + 0.5 * RISE_S) == pytest.approx(0.5 * PEAK_M_S, rel=1e-12)


def test_gust_rise_is_monotone_and_fall_mirrors_it():
    """Given the same gust,
    when sampled densely,
    then it never decreases while rising, never increases while falling, and the fall is
    the mirror image of the rise."""
    t_rise = np.linspace(START_S, START_S + RISE_S, 2001)
    rise = np.array([gust_1cos(t, START_S, RISE_S, HOLD_S, PEAK_M_S) for t in t_rise])
    assert np.all(np.diff(rise) >= 0.0)
    fall = np.array([gust_1cos(END_S - (t - START_S), START_S, RISE_S, HOLD_S, PEAK_M_S)
                     for t in t_rise])
    assert np.all(np.diff(fall) >= 0.0)  # read backwards in time: mirror of the rise
    np.testing.assert_allclose(fall, rise, rtol=0, atol=1e-12)


def test_gust_without_hold_peaks_once():
    """Given hold_s = 0 and a negative peak (gust against +direction),
    when evaluated,
    then the peak is reached exactly at start + rise and nowhere else on a fine grid."""
    start, rise, peak = 1.0, 0.5, -2.0
    assert gust_1cos(start + rise, start, rise, 0.0, peak) == peak
    ts = np.linspace(start, start + 2 * rise, 1001)
    vals = np.array([gust_1cos(t, start, rise, 0.0, peak) for t in ts])
    assert np.sum(vals == peak) == 1 and np.all(vals <= 0.0) and np.all(vals >= peak)


# --- bad inputs ----------------------------------------------------------------------------------

GOOD = dict(sigma_u_m_s=1.0, sigma_v_m_s=1.0, sigma_w_m_s=0.5,
            length_u_m=20.0, length_v_m=20.0, length_w_m=3.0)


@pytest.mark.parametrize("field, value", [
    ("sigma_u_m_s", -0.1), ("sigma_v_m_s", math.nan), ("sigma_w_m_s", math.inf),
    ("length_u_m", 0.0), ("length_v_m", -3.0), ("length_w_m", math.inf),
])
def test_bad_scales_name_the_field(field, value):
    """Given one invalid DrydenScales field,
    when the scales are built,
    then ValueError names that field."""
    with pytest.raises(ValueError, match=field):
        DrydenScales(**{**GOOD, field: value})


@pytest.mark.parametrize("kwargs, pattern", [
    (dict(airspeed_m_s=0.0, dt_s=1e-3), r"dryden_discrete: airspeed_m_s must be > 0"),
    (dict(airspeed_m_s=-1.0, dt_s=1e-3), r"dryden_discrete: airspeed_m_s must be > 0"),
    (dict(airspeed_m_s=math.nan, dt_s=1e-3), r"dryden_discrete: airspeed_m_s must be finite"),
    (dict(airspeed_m_s=math.inf, dt_s=1e-3), r"dryden_discrete: airspeed_m_s must be finite"),
    (dict(airspeed_m_s=5.0, dt_s=0.0), r"dryden_discrete: dt_s must be > 0"),
    (dict(airspeed_m_s=5.0, dt_s=math.nan), r"dryden_discrete: dt_s must be finite"),
    (dict(airspeed_m_s=1e-12, dt_s=1e-3), r"dryden_discrete: dt_s \* airspeed_m_s / length"),
])
def test_bad_discretisation_inputs_name_the_argument(kwargs, pattern):
    """Given an invalid airspeed or step (or a step that is vanishingly small against the
    filter time constant, where phi would round to 1),
    when the filter is discretised,
    then ValueError names the function and the argument."""
    with pytest.raises(ValueError, match=pattern):
        dryden_discrete(DrydenScales(**GOOD), **kwargs)


def test_zero_airspeed_message_is_exact():
    """Given airspeed 0, when discretising, then the message says what is wrong and the value."""
    with pytest.raises(ValueError) as err:
        dryden_discrete(DrydenScales(**GOOD), 0.0, 1e-3)
    assert str(err.value) == "dryden_discrete: airspeed_m_s must be > 0, got 0.0"


@pytest.mark.parametrize("call, name", [
    (lambda: mil_8785c_low_altitude(math.nan, 5.0), "altitude_m"),
    (lambda: mil_8785c_low_altitude(1.0, -1.0), "w20_m_s"),
    (lambda: dryden_discrete("not scales", 5.0, 1e-3), "scales"),
    (lambda: generate(dryden_discrete(DrydenScales(**GOOD), 5.0, 1e-3), -1, 0), "n_steps"),
    (lambda: generate(dryden_discrete(DrydenScales(**GOOD), 5.0, 1e-3), 10, -5), "seed"),
    (lambda: generate(None, 10, 0), "disc"),
    (lambda: validate_gust_1cos(0.0, 0.0, 1.0, 2.0), "rise_s"),
    (lambda: validate_gust_1cos(0.0, 0.5, -1.0, 2.0), "hold_s"),
    (lambda: validate_gust_1cos(math.nan, 0.5, 1.0, 2.0), "start_s"),
    (lambda: DrydenDiscrete(phi=np.zeros((4, 4)), chol_q=np.zeros((5, 5)), c=np.zeros((3, 5)),
                            p0_chol=np.zeros((5, 5)), scales=DrydenScales(**GOOD),
                            airspeed_m_s=5.0, dt_s=1e-3), "phi"),
])
def test_other_bad_inputs_name_the_argument(call, name):
    """Given an invalid argument to any public function,
    when it is called,
    then ValueError names the argument."""
    with pytest.raises(ValueError, match=name):
        call()
