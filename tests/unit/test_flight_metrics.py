"""Flight metrics over explicit windows and the flight verdict, on synthetic logs with known
answers (no flights): constant error, a sinusoid, a payload resting on the ground and a slack
rope (left out of the swing), a non-finite state, saturation; and every rule of the verdict.

Synthetic logs are sampled at the control rate, 250 Hz, t = k * 4 ms (k = 1 .. 35 s * 250),
as ``fly_paper`` logs them; world frame ENU, z up (README "Conventions")."""
from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.control import layout as cl
from qball_flights.inprocess import flight_metrics
from gcs_tools.verdict import (DEFAULT_WINDOWS_S, FlightLimits, Verdict, flight_verdict,
                               window_key, window_metrics)
from sitl import layout as sl
from qball_common.flightlog import FlightLog

DT_S = 0.004
N = int(round(35.0 / DT_S))
ROPE_M = 0.4


def synthetic_log(err_m=(0.0, 0.0, 0.0), swing_deg=5.0) -> tuple[FlightLog, np.ndarray]:
    """Vehicle at (0, 0, 1) m, level, the payload on a taut 0.4 m rope at ``swing_deg`` from
    the vertical toward +x; the reference is the position + ``err_m`` (a constant (3,) or a
    function of t_s giving (n, 3)). Returns the log and the reference (n, 10)."""
    t = np.arange(1, N + 1) * DT_S
    X = np.zeros((N, sl.N_STATE))
    X[:, sl.X_POS + 2] = 1.0
    X[:, sl.X_QUAT] = 1.0
    a = math.radians(swing_deg)
    X[:, sl.X_PPOS + 0] = ROPE_M * math.sin(a)
    X[:, sl.X_PPOS + 2] = 1.0 - ROPE_M * math.cos(a)
    X[:, sl.X_STEP] = np.arange(1, N + 1) * 4
    aux = np.zeros((N, sl.N_AUX))
    aux[:, sl.A_TAUT] = 1.0
    aux[:, sl.A_TENSION] = 0.2 * 9.81
    e = err_m(t) if callable(err_m) else np.broadcast_to(np.asarray(err_m, float), (N, 3))
    ref = np.zeros((N, 10))
    ref[:, 0:3] = X[:, sl.X_POS:sl.X_POS + 3] + e
    return FlightLog(t_s=t, state=X, aux=aux, u=np.full((N, 4), 0.557)), ref


def in_window(t: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return (t >= lo) & (t <= hi)


# ---------------------------------------------------------------------------------- metrics

def test_constant_error_gives_it_back_in_every_window():
    """Given a constant error (0.1, -0.2, 0.03) m
    Then mean |error|, RMS and max |error| are its magnitudes per axis in both default
    windows, under the keys the rest of the code reads (mean_abs_err_x_5_35_m ...)."""
    log, ref = synthetic_log((0.1, -0.2, 0.03))
    m = flight_metrics(log, ref)
    assert m["diverged"] is False
    for k in ("5_35", "15_35"):
        for ax, v in zip("xyz", (0.1, 0.2, 0.03)):
            for name in ("mean_abs_err", "rms_err", "max_abs_err"):
                assert m[f"{name}_{ax}_{k}_m"] == pytest.approx(v, rel=1e-12)
        assert m[f"max_err_norm_{k}_m"] == pytest.approx(math.sqrt(0.01 + 0.04 + 0.0009))
    # [5, 35] s holds t = 5.000 .. 35.000 s: 7501 samples at 4 ms, both ends included
    assert m["n_samples_5_35"] == 7501 and m["n_samples_15_35"] == 5001


def test_sinusoid_mean_abs_is_2a_over_pi_and_rms_a_over_sqrt2():
    """Given an X error A sin(2 pi t / 1 s), A = 0.05 m (30 whole periods in [5, 35] s)
    Then mean |error| = 2A/pi and RMS = A/sqrt(2), exactly as sampled: 7501 samples, 250 per
    period (sum of |sin| over a half period of 125 samples = cot(pi/250), of sin^2 over a
    period = 125) plus one end sample at 0, i.e. 2A/pi and A/sqrt(2) within 2e-4; max ~ A, and
    Y, Z are 0."""
    amp = 0.05

    def err(t):
        e = np.zeros((len(t), 3))
        e[:, 0] = amp * np.sin(2 * np.pi * t)
        return e

    log, ref = synthetic_log(err)
    m = flight_metrics(log, ref)
    mean_abs = amp * 60 / math.tan(math.pi / 250) / 7501
    rms = amp * math.sqrt(30 * 125 / 7501)
    assert m["mean_abs_err_x_5_35_m"] == pytest.approx(mean_abs, rel=1e-9)
    assert m["rms_err_x_5_35_m"] == pytest.approx(rms, rel=1e-9)
    assert mean_abs == pytest.approx(2 * amp / math.pi, rel=2e-4)
    assert rms == pytest.approx(amp / math.sqrt(2), rel=2e-4)
    # the crest falls half a sample (pi/250 rad) from the nearest samples
    assert m["max_abs_err_x_5_35_m"] == pytest.approx(amp * math.cos(math.pi / 250), rel=1e-9)
    assert m["mean_abs_err_y_5_35_m"] == 0.0 and m["mean_abs_err_z_15_35_m"] == 0.0


def test_explicit_windows_count_only_their_samples():
    """Given an X error of 0.1 m before t = 20 s and 0.4 m from 20 s on
    When the metrics are asked for [0, 10], [20, 30] and [15, 25] s
    Then each window sees only its samples (lo <= t <= hi): 0.1, 0.4 and the sample-weighted
    mix, and no default-window key appears."""
    log, ref = synthetic_log(lambda t: np.stack([np.where(t < 20.0, 0.1, 0.4),
                                                 0 * t, 0 * t], axis=1))
    m = flight_metrics(log, ref, windows=[(0.0, 10.0), (20.0, 30.0), (15.0, 25.0)])
    assert m["mean_abs_err_x_0_10_m"] == pytest.approx(0.1)
    assert m["mean_abs_err_x_20_30_m"] == pytest.approx(0.4)
    n_lo = int(np.sum(in_window(log.t_s, 15.0, 25.0) & (log.t_s < 20.0)))
    n = int(np.sum(in_window(log.t_s, 15.0, 25.0)))
    assert m["n_samples_15_25"] == n
    assert m["mean_abs_err_x_15_25_m"] == pytest.approx((0.1 * n_lo + 0.4 * (n - n_lo)) / n)
    assert not any("5_35" in k for k in m)
    # a window with no samples: counted as empty, no values
    m = flight_metrics(log, ref, windows=[(40.0, 50.0)])
    assert m["n_samples_40_50"] == 0 and "mean_abs_err_x_40_50_m" not in m


@pytest.mark.parametrize("bad", [[(35.0, 5.0)], [(5.0, 5.0)], [(0.0, math.inf)], [],
                                 [(1.0,)], ["5:35"]])
def test_bad_windows_are_refused_with_one_line(bad):
    log, ref = synthetic_log()
    with pytest.raises(ValueError) as exc:
        flight_metrics(log, ref, windows=bad)
    assert "\n" not in str(exc.value)


def test_payload_resting_on_the_ground_and_slack_rope_are_left_out_of_the_swing():
    """Given the payload lying on the ground beside the vehicle until t = 10 s (rope taut and
    horizontal: 90 deg from the vertical, payload contact flag set), then a slack rope until
    12 s (payload 0.1 m below the vehicle, 0 deg), then hanging at 5 deg to the end
    When the metrics are computed
    Then the swing over [5, 35] s is 5 deg (max and RMS), and the excluded fraction is the
    share of [5, 12) s in the window; over [15, 35] s nothing is excluded."""
    log, ref = synthetic_log(swing_deg=5.0)
    t = log.t_s
    ground = t < 10.0
    log.state[ground, sl.X_POS + 2] = 0.05
    ref[ground, 2] = 0.05  # a landed vehicle, on its reference
    log.state[ground, sl.X_PPOS + 0] = ROPE_M
    log.state[ground, sl.X_PPOS + 2] = 0.05
    log.aux[ground, sl.A_PCONTACT] = 1.0
    slack = (t >= 10.0) & (t < 12.0)
    log.state[slack, sl.X_PPOS + 0] = 0.0
    log.state[slack, sl.X_PPOS + 2] = 0.9
    log.aux[slack, sl.A_TAUT] = 0.0
    log.aux[slack, sl.A_TENSION] = 0.0
    assert np.degrees(log.swing_rad[ground]).min() > 89.9  # what an unmasked metric would see
    m = flight_metrics(log, ref)
    assert m["swing_max_5_35_deg"] == pytest.approx(5.0, rel=1e-9)
    assert m["swing_rms_5_35_deg"] == pytest.approx(5.0, rel=1e-9)
    win = in_window(t, 5.0, 35.0)
    assert m["swing_excluded_fraction_5_35"] == pytest.approx(np.mean(t[win] < 12.0))
    assert m["swing_excluded_fraction_15_35"] == 0.0
    assert not flight_verdict(m).failed
    # a window in which the payload never hangs has no swing at all, and says so
    m = flight_metrics(log, ref, windows=[(0.0, 11.0)])
    assert "swing_max_0_11_deg" not in m and m["swing_excluded_fraction_0_11"] == 1.0


def test_non_finite_state_is_diverged_and_failed_not_flattering():
    """Given a state that turns NaN at t = 20 s
    Then the flight is diverged, the error means over windows reaching past 20 s are NaN (not
    the mean of the finite part), and the verdict fails for both reasons."""
    log, ref = synthetic_log((0.01, 0.01, 0.001))
    log.state[log.t_s >= 20.0, :sl.N_DYN] = np.nan
    m = flight_metrics(log, ref)
    assert m["diverged"] is True
    assert math.isnan(m["mean_abs_err_x_5_35_m"])
    v = flight_verdict(m)
    assert v.failed
    assert v.reasons[0] == "diverged (non-finite state)"
    assert any("not finite" in r for r in v.reasons)
    # a flight the simulator stopped early: the row's error text is quoted
    log2, ref2 = synthetic_log((0.01, 0.01, 0.001))
    log2.error = "t = 20.0000 s: the state became non-finite"
    row = {**flight_metrics(log2, ref2), "error": log2.error}  # as qball-experiment's rows
    v2 = flight_verdict(row)
    assert v2.failed and v2.reasons == (f"diverged ({log2.error})",)


@pytest.mark.parametrize("fraction, failed", [(0.0, False), (0.04, False), (0.1, True)])
def test_saturation_fraction_and_its_limit(fraction, failed):
    """Given a limit active on the first ``fraction`` of the control steps (diag D_SAT = 1)
    Then saturated_fraction is that fraction, and above 5 % the flight fails."""
    log, ref = synthetic_log((0.02, 0.02, 0.002))
    diag = np.zeros((N, cl.N_DIAG))
    diag[:int(round(fraction * N)), cl.D_SAT] = 1.0
    m = flight_metrics(log, ref, diag)
    assert m["saturated_fraction"] == pytest.approx(fraction)
    v = flight_verdict(m)
    assert v.failed is failed
    if failed:
        assert v.reasons == ("saturated 10.0 % of the steps > 5 %",)


def test_window_metrics_on_arrays_with_a_separate_swing_clock():
    """The array-level function the report uses: swing at its own (10 Hz) times, NaN and
    unloaded samples left out of the swing and counted as excluded."""
    t = np.arange(0, 3501) * 0.01
    err = np.tile([0.1, 0.0, 0.0], (len(t), 1))
    ts = np.arange(0, 351) * 0.1
    sw = np.full(len(ts), 3.0)
    sw[ts < 6.0] = np.nan  # no estimate yet
    loaded = ts < 30.0  # landed afterwards
    sw[ts >= 30.0] = 90.0
    m = window_metrics(t, err, [(5.0, 35.0)], swing_t_s=ts, swing_deg=sw, swing_loaded=loaded)
    assert m["mean_abs_err_x_5_35_m"] == pytest.approx(0.1)
    assert m["swing_max_5_35_deg"] == pytest.approx(3.0)
    n = np.sum(in_window(ts, 5.0, 35.0))
    kept = np.sum(in_window(ts, 5.0, 35.0) & (ts >= 6.0) & (ts < 30.0))
    assert m["swing_excluded_fraction_5_35"] == pytest.approx(1.0 - kept / n)
    assert window_key((5.0, 35.0)) == "5_35" and window_key((0.0, 14.9)) == "0_14.9"
    assert DEFAULT_WINDOWS_S == ((5.0, 35.0), (15.0, 35.0))


# ---------------------------------------------------------------------------------- verdict

GOOD = {"diverged": False, "mean_abs_err_x_5_35_m": 0.03, "mean_abs_err_y_5_35_m": 0.02,
        "mean_abs_err_z_5_35_m": 0.003, "saturated_fraction": 0.004, "swing_max_5_35_deg": 11.0}


def test_a_flight_like_the_measured_ones_passes():
    assert flight_verdict(GOOD) == Verdict(False, ())
    assert str(flight_verdict(GOOD)) == "ok"


def test_the_issues_example_fails_for_error_and_saturation():
    """Given the flight the issue quotes as counted fine: 0.94 m error, 88 % saturation,
    finite state
    Then it fails, naming both."""
    v = flight_verdict({**GOOD, "mean_abs_err_x_5_35_m": 0.94, "saturated_fraction": 0.88})
    assert v.failed
    assert v.reasons == ("mean |error| X 0.940 m > 0.3 m over [5, 35] s",
                         "saturated 88.0 % of the steps > 5 %")
    assert str(v).startswith("failed: mean |error| X 0.940 m")


@pytest.mark.parametrize("key, value, reason", [
    ("mean_abs_err_y_5_35_m", 0.31, "mean |error| Y 0.310 m > 0.3 m over [5, 35] s"),
    ("mean_abs_err_z_5_35_m", 0.06, "mean |error| Z 0.060 m > 0.05 m over [5, 35] s"),
    ("swing_max_5_35_deg", 61.0, "swing 61.0 deg > 60 deg over [5, 35] s"),
    ("saturated_fraction", math.nan, "saturated nan % of the steps > 5 %"),
    ("mean_abs_err_x_5_35_m", math.inf, "mean |error| X over [5, 35] s is not finite"),
    ("diverged", True, "diverged (non-finite state)"),
])
def test_each_limit_fails_the_flight_with_its_reason(key, value, reason):
    v = flight_verdict({**GOOD, key: value})
    assert v.failed and v.reasons == (reason,)


def test_limits_are_inclusive_and_missing_optional_metrics_are_not_judged():
    """At exactly the limit a flight passes; without saturation (no diagnostics in a
    telemetry log) or swing (the payload never hung) those are not judged; without the error
    of the verdict's window the flight cannot be judged and fails."""
    at = {**GOOD, "mean_abs_err_x_5_35_m": 0.3, "saturated_fraction": 0.05,
          "swing_max_5_35_deg": 60.0}
    assert not flight_verdict(at).failed
    bare = {k: v for k, v in GOOD.items() if k not in ("saturated_fraction",
                                                       "swing_max_5_35_deg")}
    assert not flight_verdict(bare).failed
    v = flight_verdict({"diverged": False, "mean_abs_err_x_15_35_m": 0.01})
    assert v.failed and v.reasons == ("no tracking error over [5, 35] s",)


def test_limits_are_a_typed_table_and_can_be_changed():
    """Other limits or another window judge the same metrics differently; nonsense limits
    are refused naming the field."""
    strict = FlightLimits(max_mean_abs_err_xy_m=0.025)
    assert flight_verdict(GOOD, strict).reasons == (
        "mean |error| X 0.030 m > 0.025 m over [5, 35] s",)
    late = FlightLimits(window_s=(15.0, 35.0))
    assert flight_verdict({**GOOD, "mean_abs_err_x_15_35_m": 0.5, "mean_abs_err_y_15_35_m": 0,
                           "mean_abs_err_z_15_35_m": 0}, late).reasons == (
        "mean |error| X 0.500 m > 0.3 m over [15, 35] s",)
    assert FlightLimits().as_dict()["window_s"] == [5.0, 35.0]
    with pytest.raises(ValueError, match="max_swing_deg"):
        FlightLimits(max_swing_deg=-1.0)
    with pytest.raises(ValueError, match="hi > lo"):
        FlightLimits(window_s=(35.0, 5.0))
