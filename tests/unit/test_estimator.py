"""The autopilot's estimator (autopilot.estimator) fed with the simulator's own sensor frames
(Simulator.read_sensor_array / step_and_read), compared with the simulator's truth at the
same instant: accuracy at rest, in hover and on the paper's helix, taut-rope detection,
mocap-latency compensation, and validity (no estimate before the first mocap sample, none
after mocap is lost).

Frames: README "Conventions" (world ENU z up, body FLU; swing angles alpha, beta of MODEL.md).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from autopilot import estimator as est
from autopilot.control import layout as cl
from autopilot.control.laws import cascade_step
from autopilot.control.params import variant_gains
from autopilot.trajectory import paper_reference
from qball_flights.inprocess import truth_estimate
from sitl import layout as sl
from sitl.params import SimConfig
from sitl.simulation import Simulator

DT_S = 1.0 / 250.0  # control (and estimator) period
N_SUB = 4  # physics steps (1 kHz) per control step
HANGING_AT_1M = {"initial": {"position_enu_m": [0.0, 0.0, 1.0], "payload": "hanging"}}


@dataclass
class EstimatorRun:
    """Per control step: sim time, validity, the estimate E and the true state in the same
    layout (both at the sensor frame's instant), truth of rope taut / payload height."""
    t_s: np.ndarray
    valid: np.ndarray
    E: np.ndarray
    E_true: np.ndarray
    payload_z_m: np.ndarray

    def rms(self, sl_: slice, mask: np.ndarray) -> np.ndarray:
        d = self.E[mask, sl_] - self.E_true[mask, sl_]
        if sl_.start == cl.E_EUL:
            d = np.arctan2(np.sin(d), np.cos(d))
        return np.sqrt((d ** 2).mean(axis=0))

    def max_abs(self, sl_: slice, mask: np.ndarray) -> np.ndarray:
        d = self.E[mask, sl_] - self.E_true[mask, sl_]
        if sl_.start == cl.E_EUL:
            d = np.arctan2(np.sin(d), np.cos(d))
        return np.abs(d).max(axis=0)


POS = slice(cl.E_POS, cl.E_POS + 3)
VEL = slice(cl.E_VEL, cl.E_VEL + 3)
EUL = slice(cl.E_EUL, cl.E_EUL + 3)
SWING = slice(cl.E_ALPHA, cl.E_BETA + 1)
SWING_RATE = slice(cl.E_ALPHA_D, cl.E_BETA_D + 1)


def hold_at(z_m: float):
    def ref(t_s: float, R: np.ndarray) -> None:
        R[:] = 0.0
        R[cl.R_POS + 2] = z_m
    return ref


def paper(t_s: float, R: np.ndarray) -> None:
    paper_reference(t_s, 0.0, 0.0, R)


def fly(cfg: SimConfig, duration_s: float, reference=None) -> EstimatorRun:
    """Estimator -> rbf cascade -> simulator at 250 Hz / 1 kHz. ``reference`` None: motors
    off. The controller flies on the estimate; motors are off while it is not valid."""
    sim = Simulator(cfg)
    ES = est.new_estimator_state()
    Q = est.DEFAULT_GAINS.copy()
    Q[est.Q_L] = 0.4  # the autopilot's nominal rope length
    G = variant_gains("rbf").array
    C = np.zeros(cl.N_CSTATE)
    R = np.zeros(cl.N_REF)
    D = np.zeros(cl.N_DIAG)
    u = np.zeros(4)
    E = np.zeros(cl.N_EST)
    n = int(round(duration_s / DT_S))
    out = EstimatorRun(np.empty(n), np.empty(n, bool), np.empty((n, cl.N_EST)),
                       np.empty((n, cl.N_EST)), np.empty(n))
    L_true = cfg.payload.rope_length_m
    sens = sim.read_sensor_array()
    for k in range(n):
        t = sim.t_s
        assert sens[sl.S_T] == t
        ok = est.estimator_step(ES, Q, sens, DT_S, E)
        out.t_s[k] = t
        out.valid[k] = ok
        out.E[k] = E
        truth_estimate(sim.X, out.E_true[k], L_true, sim.aux)
        out.payload_z_m[k] = sim.X[sl.X_PPOS + 2]
        if reference is not None and ok:
            reference(t, R)
            cascade_step(C, G, E, R, DT_S, u, D, True)
        else:
            u[:] = 0.0
        sens = sim.step_and_read(u, N_SUB)
    return out


# --- layout and validity ---------------------------------------------------------------------


def test_sensor_input_layout_mirrors_the_simulators_sensor_frame():
    """The autopilot's I_* indices equal the simulator's S_* indices, entry by entry."""
    names = ["T", "ACC", "GYRO", "MAG", "PRESS", "TEMP", "BARO_ALT", "MOC_T", "MOC_POS",
             "MOC_QUAT", "PAY_POS", "ALPHA", "BETA"]
    for name in names:
        assert getattr(est, f"I_{name}") == getattr(sl, f"S_{name}"), name
    assert est.N_INPUT == sl.N_SENS


@pytest.mark.parametrize("latency_s", [0.005, 0.02])
def test_invalid_until_the_first_mocap_sample_arrives(latency_s):
    """Given the vehicle on the ground, motors off, mocap at 100 Hz with the latency,
    when the estimator is stepped from t = 0 with the simulator's frames,
    then it reports invalid and leaves E untouched while no mocap sample has been delivered
    (S_MOC_T = -1), and valid with E at the mocap pose from the first delivered sample on
    (the first sample, taken at 10 ms, arrives after the latency)."""
    sim = Simulator(SimConfig().replace(sensors={"mocap_latency_s": latency_s}))
    ES = est.new_estimator_state()
    Q = est.DEFAULT_GAINS.copy()
    E = np.full(cl.N_EST, np.nan)
    u = np.zeros(4)
    sens = sim.read_sensor_array()
    first_valid = None
    for _ in range(25):
        ok = est.estimator_step(ES, Q, sens, DT_S, E)
        if sens[sl.S_MOC_T] < 0.0:
            assert not ok
            assert np.all(np.isnan(E))
        else:
            assert ok
            assert np.all(np.isfinite(E))
            if first_valid is None:
                first_valid = sens[sl.S_T]
                # initialised at the mocap position (then one IMU prediction step)
                assert E[cl.E_POS:cl.E_POS + 3] == pytest.approx(
                    sens[sl.S_MOC_POS:sl.S_MOC_POS + 3], abs=1e-5)
        sens = sim.step_and_read(u, N_SUB)
    assert first_valid is not None and first_valid >= 0.01 + latency_s - 1e-9


def test_invalid_half_a_second_after_mocap_is_lost():
    """Given a valid estimate on the ground,
    when the mocap part of the frames stops changing (no new sample: camera dropout) while the
    IMU keeps coming,
    then the estimate stays valid for < 0.5 s and is invalid after 0.5 s."""
    sim = Simulator()
    ES = est.new_estimator_state()
    Q = est.DEFAULT_GAINS.copy()
    E = np.zeros(cl.N_EST)
    u = np.zeros(4)
    sens = sim.read_sensor_array()
    for _ in range(50):
        assert est.estimator_step(ES, Q, sens, DT_S, E) or sens[sl.S_MOC_T] < 0
        sens = sim.step_and_read(u, N_SUB)
    frozen = sens[sl.S_MOC_T:].copy()
    t_lost = frozen[0]
    valid = []
    for _ in range(250):
        s = sens.copy()
        s[sl.S_MOC_T:] = frozen
        valid.append((s[sl.S_T], est.estimator_step(ES, Q, s, DT_S, E)))
        sens = sim.step_and_read(u, N_SUB)
    t_valid = np.array([t for t, ok in valid if ok])
    t_invalid = np.array([t for t, ok in valid if not ok])
    # the last sample arrived at t_lost + latency (+ <= one control period)
    arrived = t_lost + sim.cfg.sensors.mocap_latency_s
    assert 0.5 - DT_S < t_valid.max() - arrived < 0.5 + DT_S
    assert t_invalid.min() > t_valid.max()  # once invalid, it stays invalid


# --- accuracy against truth ------------------------------------------------------------------


def test_at_rest_on_the_ground():
    """Given the vehicle and the payload resting on the ground, motors off, sensor noise and
    random IMU biases on,
    when the estimator runs 5 s,
    then (after 1 s) position RMS < 2 mm, velocity RMS < 2 cm/s, attitude within 0.3 deg, and
    the rope is never reported taut."""
    run = fly(SimConfig(), 5.0)
    m = run.valid & (run.t_s >= 1.0)
    assert run.rms(POS, m).max() < 2e-3
    assert run.rms(VEL, m).max() < 2e-2
    assert np.degrees(run.max_abs(EUL, m)).max() < 0.3
    assert not np.any(run.E[run.valid, cl.E_TAUT] > 0.5)


def test_at_rest_with_payload_hanging_from_a_test_stand():
    """Given the vehicle held on a test stand at 1 m with the payload hanging still,
    when the estimator runs 5 s,
    then position RMS < 2 mm, velocity RMS < 2 cm/s, attitude and swing angles within 0.3 and
    0.5 deg, and the rope is reported taut throughout."""
    run = fly(SimConfig().replace(sim={"vehicle_fixed": True}, **HANGING_AT_1M), 5.0)
    m = run.valid & (run.t_s >= 1.0)
    assert run.rms(POS, m).max() < 2e-3
    assert run.rms(VEL, m).max() < 2e-2
    assert np.degrees(run.max_abs(EUL, m)).max() < 0.3
    assert np.degrees(run.max_abs(SWING, m)).max() < 0.5
    assert np.all(run.E[m, cl.E_TAUT] == 1.0)


def test_hover_hold_flight():
    """Given the rbf cascade flying on the estimate, holding 1 m with the payload hanging,
    no wind,
    when 10 s are flown,
    then against truth (after 1 s): position RMS < 2 mm, velocity RMS < 2 cm/s, attitude within
    0.3 deg, swing angles within 0.5 deg, rope taut throughout."""
    run = fly(SimConfig().replace(**HANGING_AT_1M), 10.0, hold_at(1.0))
    m = run.valid & (run.t_s >= 1.0)
    assert run.rms(POS, m).max() < 2e-3
    assert run.rms(VEL, m).max() < 2e-2
    assert np.degrees(run.max_abs(EUL, m)).max() < 0.3
    assert np.degrees(run.max_abs(SWING, m)).max() < 0.5
    assert np.all(run.E[m, cl.E_TAUT] == 1.0)


@pytest.mark.slow
def test_taut_detection_during_take_off_and_helix():
    """Given the paper's flight from the ground (payload resting below the vehicle),
    when the take-off lifts the payload and the helix is flown (35 s),
    then the rope is reported slack at every step while the payload rests on the ground, and
    taut at every step once the payload is more than 5 cm up (after one mocap period plus
    the latency); the swing estimate then tracks truth within 0.5 deg."""
    run = fly(SimConfig(), 35.0, paper)
    on_ground = run.payload_z_m <= 1e-9
    assert on_ground[:100].all()  # it did start on the ground
    assert not np.any(run.E[run.valid & on_ground, cl.E_TAUT] > 0.5)
    t_up = run.t_s[np.argmax(run.payload_z_m > 0.05)]
    assert t_up < 5.0
    lifted = run.t_s >= t_up + 0.01 + 0.005 + DT_S
    assert np.all(run.payload_z_m[lifted] > 0.05)
    assert np.all(run.E[lifted, cl.E_TAUT] == 1.0)
    assert np.all(run.E_true[lifted, cl.E_TAUT] == 1.0)
    assert np.degrees(run.max_abs(SWING, lifted)).max() < 0.5


@pytest.mark.slow
def test_latency_compensation_on_the_helix():
    """Given mocap delivered 20 ms late (the helix moves 12.7 mm in that time at 0.636 m/s,
    which an uncompensated estimate would lag by),
    when the paper's helix is flown on the estimate,
    then the position estimate is within 5 mm RMS of truth over [5, 35] s per axis (and the
    velocity within 2 cm/s RMS)."""
    run = fly(SimConfig().replace(sensors={"mocap_latency_s": 0.02}), 35.0, paper)
    m = run.t_s >= 5.0
    assert np.all(run.valid[m])
    assert run.rms(POS, m).max() < 5e-3
    assert run.rms(VEL, m).max() < 2e-2


@pytest.mark.slow
def test_zero_latency_is_not_less_accurate_than_the_default_latency():
    """Given the paper's helix flown on the estimate,
    when mocap arrives with 0 latency instead of the default 5 ms,
    then the position estimate is no worse (RMS ratio <= 1.25).
    (Measured: 1.39 mm at 0 ms against 0.42 mm at 5 ms and 0.63 mm at 20 ms. With no latency a
    sample taken at the control instant t is matched to the history row of t - 4 ms (the row for
    t is written after the correction) and one taken 2 ms earlier to t - 4 ms as well, so the
    innovation always sees an older estimate: a systematic v * 2..4 ms error. Interpolating
    between the two stored rows that bracket the sample time, with the current prediction as
    the newest row, gives 0.16 / 0.16 / 0.23 mm at 0 / 5 / 20 ms.)"""
    m_pos = []
    for latency in (0.0, 0.005):
        run = fly(SimConfig().replace(sensors={"mocap_latency_s": latency}), 35.0, paper)
        m_pos.append(run.rms(POS, run.t_s >= 5.0)[0:2].max())
    assert m_pos[0] <= 1.25 * m_pos[1], m_pos


def test_swing_rate_estimate_unbiased_in_steady_wind():
    """Given hover at 1 m in a steady 5 m/s wind (no turbulence, from t = 0), rbf on the
    estimate,
    when settled (10-15 s),
    then the mean swing-rate error (alpha', beta') is < 0.02 rad/s: the payload hangs still.
    (Measured: -0.067 and -0.116 rad/s, angles biased by -3 and -5 mrad. With the payload's drag
    area set to 0 the bias vanishes (< 5e-4 rad/s), so the cause is the unmodelled payload drag
    F_p/m = 0.38 m/s^2: the observer alpha'' = ... - (dn/da).f / (L cos^2 b) leaves it out and,
    having no bias state, settles at a rate error of about -2 F_p / (m L w_sw), w_sw = 12 rad/s.
    Through SWG_C_VEL = 1.47 it feeds -0.17 m/s^2 into the position loop, which is why bks
    settles 28 % closer in wind on the observer than on the true state.)"""
    wind = {"mean_speed_m_s": 5.0, "onset_s": 0.0, "turbulence": False,
            "speed_variation": 0.0, "direction_variation_deg": 0.0}
    run = fly(SimConfig().replace(wind=wind, **HANGING_AT_1M), 15.0, hold_at(1.0))
    m = run.t_s >= 10.0
    bias = (run.E[m, SWING_RATE] - run.E_true[m, SWING_RATE]).mean(axis=0)
    assert np.abs(bias).max() < 0.02, bias
