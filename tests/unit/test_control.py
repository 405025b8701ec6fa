"""The control cascade (autopilot.control): directions per channel, analytic checks of the
position law and the mixer (eq. 21), disarm/reset, anti-windup, integral action and RBF weight
bounds in closed loop with the simulator, the paper's helix per variant, robustness to a
vehicle that differs from the nominal model (the paper's premise), and the parameter table.

Frames and rotor numbering: README "Conventions" (world ENU z up, body FLU; rotor 1 rear (-x),
2 front (+x), 3 left (+y), 4 right (-y); roll torque l(T3 - T4), pitch torque l(T1 - T2), yaw
torque (My/Mt)(T1 + T2 - T3 - T4)). Positive pitch = nose down (accelerates toward +x),
positive roll = right side down (accelerates toward -y).
"""
from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from autopilot.control import layout as cl
from autopilot.control.laws import cascade_step, mixer, reference_handoff
from autopilot.control.params import (
    CONTROL_PARAMS, GI, N_GAINS, SPECS, Gains, variant_gains,
)
from autopilot.core import FlightCore
from qball_flights.inprocess import flight_verdict, fly_paper, truth_estimate
from sitl.params import SimConfig
from sitl.runner import run_closed_loop
from qball_common.flightlog import FlightLog
from sitl.simulation import Simulator

DT_S = 1.0 / 250.0  # control period
M_KG = 1.8
M_P_KG = 0.2
G = 9.81
MT_N = 8.8
MY_N_M = 0.4
ARM_M = 0.2
U_HOVER = (M_KG + M_P_KG) * G / (4.0 * MT_N)  # 0.5574
HOVER_POS_M = (0.0, 0.0, 1.0)


# --- helpers --------------------------------------------------------------------------------


class Cascade:
    """A bare cascade_step with its arrays: the estimate ``E`` is set by the test (held between
    steps), the controller state starts fresh. The vertical disturbance observer is off unless
    a test sets POS_Z_DOB_WN: with the estimate held, the measured acceleration does not answer
    the command, so the observer would take any command for a disturbance (it is tested in
    closed loop with the simulator)."""

    def __init__(self, variant: str = "rbf", **gain_overrides: float):
        gain_overrides.setdefault("POS_Z_DOB_WN", 0.0)
        self.G = variant_gains(variant, **gain_overrides).array
        self.C = np.zeros(cl.N_CSTATE)
        self.E = np.zeros(cl.N_EST)
        self.R = np.zeros(cl.N_REF)
        self.u = np.zeros(4)
        self.D = np.zeros(cl.N_DIAG)
        # at rest at (0, 0, 1), level, payload hanging straight down on the taut rope
        self.E[cl.E_POS:cl.E_POS + 3] = HOVER_POS_M
        self.E[cl.E_TAUT] = 1.0
        self.R[cl.R_POS:cl.R_POS + 3] = HOVER_POS_M

    def step(self, n: int = 1, armed: bool = True) -> None:
        for _ in range(n):
            cascade_step(self.C, self.G, self.E, self.R, DT_S, self.u, self.D, armed)

    @classmethod
    def at_hover(cls, variant: str = "rbf", **gain_overrides: float) -> "Cascade":
        """Fresh controller stepped 1 s at the hover set-point, so that the internal motor model
        of the lag pre-compensation has converged to the hover thrust."""
        c = cls(variant, **gain_overrides)
        c.step(250)
        return c

    @property
    def tau(self) -> np.ndarray:
        return self.D[cl.D_TAU:cl.D_TAU + 3]

    @property
    def eul_sp(self) -> np.ndarray:
        return self.D[cl.D_EUL_D:cl.D_EUL_D + 3]


def hover_flight(variant: str, duration_s: float, *, wind: dict | None = None,
                 estimator: str = "observer", gains: dict | None = None,
                 reference_m=HOVER_POS_M, **sections) -> tuple[FlightLog, np.ndarray]:
    """Closed loop with the simulator: vehicle starting at 1 m with the payload hanging, a
    constant position reference, the autopilot's flight core (estimator from the sensor frames,
    or the true state). Returns the log and the controller diagnostics per control step."""
    cfg = SimConfig().replace(
        initial={"position_enu_m": list(HOVER_POS_M), "payload": "hanging"},
        wind=wind or {"mean_speed_m_s": 0.0}, **sections)
    sim = Simulator(cfg)
    g = variant_gains(variant, **(gains or {}))
    core = FlightCore(g, 1.0 / DT_S, use_estimator=(estimator == "observer"))
    core.R[:] = 0.0
    core.R[cl.R_POS:cl.R_POS + 3] = reference_m
    n = int(round(duration_s / DT_S))
    diag = np.zeros((n, cl.N_DIAG))
    k = [0]
    L_true = cfg.payload.rope_length_m

    def ctrl(t_s: float, sens: np.ndarray) -> np.ndarray:
        if estimator == "truth":
            truth_estimate(sim.X, core.E, L_true, sim.aux)
        core.step(sens, core.R, True)
        if k[0] < n:
            diag[k[0]] = core.D
        k[0] += 1
        return core.u

    log = run_closed_loop(sim, ctrl, duration_s, 1.0 / DT_S)
    return log, diag[:len(log.t_s)]


CONSTANT_WIND_5 = {"mean_speed_m_s": 5.0, "onset_s": 0.0, "ramp_s": 0.5, "turbulence": False,
                   "speed_variation": 0.0, "direction_variation_deg": 0.0,
                   "direction_to_deg": 30.0}
STRONG_TURBULENT_WIND = {"mean_speed_m_s": 6.7, "onset_s": 0.0, "turbulence": True}


def mean_xy_error(f) -> tuple[float, float]:
    return f.metrics["mean_abs_err_x_5_35_m"], f.metrics["mean_abs_err_y_5_35_m"]


# --- direction tests (one channel at a time, from hover) -----------------------------------


def test_hover_trim_after_warm_up():
    """Given the estimate at rest at (0, 0, 1) with the payload hanging and the reference there,
    when the fresh controller has run 1 s (internal motor model converged),
    then all four commands are the hover trim (M + m) g / (4 Mt) = 0.5574, the collective is
    (M + m) g and no torque, tilt or swing feedback is commanded."""
    c = Cascade.at_hover()
    assert c.u == pytest.approx(np.full(4, U_HOVER), abs=1e-9)
    assert c.D[cl.D_THRUST] == pytest.approx((M_KG + M_P_KG) * G, rel=1e-12)
    assert np.allclose(c.tau, 0.0, atol=1e-12)
    assert np.allclose(c.eul_sp, 0.0, atol=1e-12)
    assert c.D[cl.D_SAT] == 0.0


@pytest.mark.parametrize("variant", ["bks", "adp", "rbf"])
def test_error_toward_plus_x_pitches_nose_down_and_speeds_up_rotor_1(variant):
    """Given hover, when the reference moves to x = +0.2 m,
    then the pitch set-point is > 0 (nose down, thrust tilted toward +x), the pitch torque
    D_TAU[1] > 0, rear rotor 1 is commanded above front rotor 2, roll and yaw stay zero."""
    c = Cascade.at_hover(variant)
    c.R[cl.R_POS + 0] = 0.2
    c.step(10)
    assert c.eul_sp[1] > 0.005
    assert c.tau[1] > 0.0
    assert c.u[0] > c.u[1]
    assert c.u[2] == pytest.approx(c.u[3], abs=1e-12)
    assert abs(c.eul_sp[0]) < 1e-12 and abs(c.tau[0]) < 1e-12 and abs(c.tau[2]) < 1e-12


@pytest.mark.parametrize("variant", ["bks", "adp", "rbf"])
def test_error_toward_plus_y_rolls_left_side_down(variant):
    """Given hover, when the reference moves to y = +0.2 m,
    then the roll set-point is < 0 (positive roll, right side down, would move toward -y),
    the roll torque D_TAU[0] < 0 and right rotor 4 is commanded above left rotor 3."""
    c = Cascade.at_hover(variant)
    c.R[cl.R_POS + 1] = 0.2
    c.step(10)
    assert c.eul_sp[0] < -0.005
    assert c.tau[0] < 0.0
    assert c.u[3] > c.u[2]
    assert c.u[0] == pytest.approx(c.u[1], abs=1e-12)


@pytest.mark.parametrize("dz_m, sign", [(0.2, +1), (-0.2, -1)])
def test_reference_above_raises_collective(dz_m, sign):
    """Given hover, when the reference moves 0.2 m up (down),
    then the collective thrust is above (below) (M + m) g and all four rotors move the same way."""
    c = Cascade.at_hover()
    c.R[cl.R_POS + 2] += dz_m
    c.step(1)
    assert sign * (c.D[cl.D_THRUST] - (M_KG + M_P_KG) * G) > 1.0
    assert np.all(sign * (c.u - U_HOVER) > 0.0)
    assert np.allclose(c.tau, 0.0, atol=1e-12)


def test_yaw_reference_counter_clockwise_speeds_up_rotors_1_and_2():
    """Given hover, when the yaw reference is +0.3 rad (counter-clockwise from above),
    then the yaw torque D_TAU[2] > 0, so u1 + u2 > u3 + u4 (rotors 1, 2 react with +z torque),
    at unchanged collective."""
    c = Cascade.at_hover()
    c.R[cl.R_YAW] = 0.3
    c.step(5)
    assert c.tau[2] > 0.0
    assert c.u[0] + c.u[1] > c.u[2] + c.u[3]
    assert c.eul_sp[2] == pytest.approx(0.3)
    assert np.allclose(c.tau[0:2], 0.0, atol=1e-12)


@pytest.mark.parametrize("what", ["angle", "rate"])
def test_payload_swung_toward_plus_x_pulls_vehicle_toward_plus_x(what):
    """Given hover with the payload hanging (swing washout initialised at beta = 0),
    when the payload swings toward +x (beta = +0.1 rad, or beta' = +0.5 rad/s),
    then the swing feedback asks for an acceleration toward +x (D_SWING_ACC[0] > 0, MODEL.md 3:
    the quad moves toward the side the payload has swung to) and the pitch set-point follows
    (> 0); nothing in y."""
    c = Cascade.at_hover()
    if what == "angle":
        c.E[cl.E_BETA] = 0.1
    else:
        c.E[cl.E_BETA_D] = 0.5
    c.step(5)
    assert c.D[cl.D_SWING_ACC + 0] > 0.3
    assert c.D[cl.D_SWING_ACC + 1] == 0.0
    assert c.eul_sp[1] > 0.0


def test_payload_swung_toward_plus_y_pulls_vehicle_toward_plus_y():
    """Given hover, when the payload swings toward +y (alpha = +0.1 rad: n_y = sin a cos b > 0),
    then D_SWING_ACC[1] > 0 and the roll set-point is < 0 (tilting toward +y)."""
    c = Cascade.at_hover()
    c.E[cl.E_ALPHA] = 0.1
    c.step(5)
    assert c.D[cl.D_SWING_ACC + 1] > 0.3
    assert c.eul_sp[0] < 0.0


def test_swing_feedback_off_and_payload_on_ground_give_no_swing_term():
    """Given the payload swung toward +x (beta = 0.1 rad, beta' = 0.5 rad/s),
    when SWG_ENABLE = 0, or the rope is reported slack (payload on the ground),
    then the swing feedback acceleration is exactly 0."""
    for overrides, taut in (({"SWG_ENABLE": 0}, 1.0), ({}, 0.0)):
        c = Cascade.at_hover(**overrides)
        c.E[cl.E_BETA] = 0.1
        c.E[cl.E_BETA_D] = 0.5
        c.E[cl.E_TAUT] = taut
        c.step(5)
        assert c.D[cl.D_SWING_ACC + 0] == 0.0
        assert c.D[cl.D_SWING_ACC + 1] == 0.0


def test_swing_angle_feedback_washes_out():
    """Given a constant swing offset beta = 0.1 rad (e.g. wind on the load),
    when it persists for 5 washout time constants (SWG_WASHOUT = 2 s),
    then the angle term has decayed to < 1 % of c_pos * 0.1 (steady offsets are left to the
    position loop, MODEL.md 3)."""
    c = Cascade.at_hover("bks")
    c.E[cl.E_BETA] = 0.1
    c.step(1)
    first = c.D[cl.D_SWING_ACC + 0]
    assert first == pytest.approx(7.64 * 0.1, rel=0.01)
    c.step(int(10.0 / DT_S))
    assert abs(c.D[cl.D_SWING_ACC + 0]) < 0.01 * first


def test_swing_feedback_fades_out_beyond_the_small_angle_range_and_back_in_once_small():
    """Given hover with the payload hanging (the swing fade factor C_SWG_FADE at 1),
    when the payload swings to beta' = 0.5 rad/s at beta = 0.5 rad (beyond SWG_FADE_ANG = 0.4
    rad: a payload lifted from the side), then to beta = 0.1 rad (below half of it),
    then the feedback fades out linearly to exactly 0 within SWG_FADE_OUT (0.1 s), and back in
    over SWG_FADE_IN (1 s; once the saturated share the large swing left has decayed) to
    exactly the unfaded feedback (MODEL.md section 3.3)."""
    c = Cascade.at_hover()
    assert c.C[cl.C_SWG_FADE] == 1.0
    c.E[cl.E_BETA] = 0.5
    c.E[cl.E_BETA_D] = 0.5
    c.step(1)
    assert 0.9 < c.C[cl.C_SWG_FADE] < 1.0 and c.D[cl.D_SWING_ACC + 0] > 0.0
    c.step(int(0.1 / DT_S))
    assert c.C[cl.C_SWG_FADE] == 0.0 and c.D[cl.D_SWING_ACC + 0] == 0.0
    c.E[cl.E_BETA] = 0.1
    c.E[cl.E_BETA_D] = 0.0
    c.step(int(0.5 / DT_S))
    assert 0.2 < c.C[cl.C_SWG_FADE] < 0.6
    c.step(int(1.0 / DT_S))
    assert c.C[cl.C_SWG_FADE] == 1.0
    same = Cascade.at_hover(SWG_FADE_ANG=0.0, SWG_FADE_SAT=0.0)
    same.E[:] = c.E
    same.C[:] = c.C
    c.step(1)
    same.step(1)
    assert c.D[cl.D_SWING_ACC + 0] == same.D[cl.D_SWING_ACC + 0] != 0.0


def test_swing_feedback_fades_out_while_the_limits_stay_active():
    """Given hover with a small swing (beta = 0.1 rad, inside the small-angle range),
    when the tilt limit is held active (a 3 m position error: the acceleration command
    saturates every step),
    then once the low-passed share of saturated steps exceeds SWG_FADE_SAT the swing feedback
    fades out to 0, and with the fade off (SWG_FADE_SAT = SWG_FADE_ANG = 0) it stays on."""
    for overrides, faded in (({}, True), ({"SWG_FADE_SAT": 0.0, "SWG_FADE_ANG": 0.0}, False)):
        c = Cascade.at_hover(**overrides)
        c.E[cl.E_BETA] = 0.1
        c.R[cl.R_POS] = 3.0
        c.step(int(1.0 / DT_S))
        assert c.D[cl.D_SAT] == 1.0
        assert (c.C[cl.C_SWG_FADE] == 0.0) == faded
        assert (c.D[cl.D_SWING_ACC + 0] == 0.0) == faded


# --- analytic checks of the position law ---------------------------------------------------


@pytest.mark.parametrize("variant", ["bks", "adp"])
def test_z_channel_is_the_ibs_pid_with_model_gains(variant):
    """Given level hover with the payload hanging straight down (the payload inverse then gives
    U_z = (M + m)(a_z + g)),
    when a fresh controller takes one step with a height error e and a rate error e',
    then the collective is (M + m)(g + Kp e + Kd e' + Ki gamma - d_hat) with gamma = e dt,
    Kp = 1 + mu + k1 k2, Kd = k1 + k2, Ki = k2 mu (MODEL.md 3), to 1e-9; for adp the estimate
    has taken its first step d_hat = -lambda e2 dt, e2 = e' + k1 e + mu gamma."""
    c = Cascade(variant)
    e, de = 0.05, -0.1
    c.R[cl.R_POS + 2] = HOVER_POS_M[2] + e
    c.R[cl.R_VEL + 2] = de
    c.step(1)
    k1, k2 = SPECS["POS_Z_K1"].default, SPECS["POS_Z_K2"].default
    mu = 0.0 if variant == "bks" else SPECS["POS_Z_MU"].default
    gamma = e * DT_S
    d_hat = 0.0 if variant == "bks" else -2.0 * (de + k1 * e + mu * gamma) * DT_S
    assert c.D[cl.D_DHAT + 2] == pytest.approx(d_hat, abs=1e-15)
    a = (1 + mu + k1 * k2) * e + (k1 + k2) * de + k2 * mu * gamma - d_hat
    assert c.D[cl.D_THRUST] == pytest.approx((M_KG + M_P_KG) * (G + a), rel=1e-9)


def test_default_xy_gains_are_the_model_pole_placement():
    """Given the default x/y gains (k1, k2, mu) = (1.29, 3.91, 0.85),
    then Kp = 1 + mu + k1 k2 = 6.90, Kd = k1 + k2 = 5.20, Ki = k2 mu = 3.30 (MODEL.md 3, to
    the two decimals given), and the swing gains are c_pos = +7.64, c_vel = +1.47."""
    g = Gains()
    k1, k2, mu = g.get("POS_XY_K1"), g.get("POS_XY_K2"), g.get("POS_XY_MU")
    assert 1 + mu + k1 * k2 == pytest.approx(6.90, abs=0.01)
    assert k1 + k2 == pytest.approx(5.20, abs=1e-12)
    assert k2 * mu == pytest.approx(3.30, abs=0.03)
    assert g.get("SWG_C_POS") == 7.64 and g.get("SWG_C_VEL") == 1.47


# --- mixer (eq. 21) ---------------------------------------------------------------------------


def eq21(t: np.ndarray) -> tuple[float, float, float, float]:
    """(collective, roll, pitch, yaw torque) of rotor thrusts T1..T4 (paper eq. 21)."""
    return (t.sum(), ARM_M * (t[2] - t[3]), ARM_M * (t[0] - t[1]),
            MY_N_M / MT_N * (t[0] + t[1] - t[2] - t[3]))


def thrusts_from_differentials(base: float, dp: float, dr: float, dy: float) -> np.ndarray:
    """Rotor thrusts of collective/4 ``base`` and the pitch, roll, yaw differentials."""
    return np.array([base + dp + dy, base - dp + dy, base + dr - dy, base - dr - dy])


def test_mixer_inverts_eq21_for_feasible_commands():
    """Given 500 random rotor thrust sets inside [0, Mt] whose yaw differential fits beside the
    larger of the roll/pitch differentials on both sides (the region this mixer treats as
    unsaturated), and their (thrust, tx, ty, tz) by eq. (21),
    when the mixer is asked for those,
    then it returns the same thrusts (1e-12), so eq. (21) reproduces the request, and reports
    no saturation."""
    G_ = Gains().array
    rng = np.random.default_rng(1)
    out = np.empty(4)
    for _ in range(500):
        base = rng.uniform(0.1 * MT_N, 0.9 * MT_N)
        span = rng.uniform(0.0, 0.95) * min(base, MT_N - base)
        dp, dr = span * rng.uniform(-1.0, 1.0, 2)
        s = max(abs(dp), abs(dr))
        dy = rng.uniform(-1.0, 1.0) * min(base - s, MT_N - base - s)
        t = thrusts_from_differentials(base, dp, dr, dy)
        thrust, tx, ty, tz = eq21(t)
        sat = mixer(G_, thrust, tx, ty, tz, out)
        assert not sat
        assert np.allclose(out, t, rtol=0, atol=1e-12)
        assert np.allclose(eq21(out), (thrust, tx, ty, tz), rtol=0, atol=1e-12)


def test_mixer_reproduces_every_feasible_request():
    """Given a request that rotor thrusts inside [0, Mt] can meet exactly: hover collective
    19.62 N, pitch torque 0.8 N m, yaw torque -0.4545 N m (T = 4.405, 0.405, 7.405, 7.405 N),
    when mixed,
    then the mixer returns those thrusts and reports no saturation.
    (It returns 5.01, 1.01, 6.80, 6.80 N: yaw cut to -0.3445 N m, saturation flagged, which
    also freezes the integrators and adaptation for a step. For yaw differential dy > 0 the
    limit is min(Mt - base - |dp|, base - |dr|), for dy < 0 min(base - |dp|, Mt - base - |dr|);
    the mixer uses min(base, Mt - base) - max(|dp|, |dr|) for both.)"""
    G_ = Gains().array
    out = np.empty(4)
    t = np.array([4.405, 0.405, 7.405, 7.405])
    assert not mixer(G_, *eq21(t), out)
    assert np.allclose(out, t, rtol=0, atol=1e-12)


def test_mixer_gives_up_yaw_before_roll_and_pitch():
    """Given hover collective, moderate roll/pitch torques and a yaw torque far beyond authority,
    when mixed,
    then every rotor stays in [0, Mt], collective, roll and pitch are reproduced exactly, the
    yaw torque keeps its sign but is reduced, and saturation is reported."""
    G_ = Gains().array
    out = np.empty(4)
    req = ((M_KG + M_P_KG) * G, 0.3, -0.2, 5.0)
    assert mixer(G_, *req, out)
    assert np.all(out >= 0.0) and np.all(out <= MT_N)
    thrust, tx, ty, tz = eq21(out)
    assert (thrust, tx, ty) == pytest.approx(req[0:3], abs=1e-12)
    assert 0.0 < tz < req[3]


def test_mixer_scales_excess_roll_pitch_keeping_direction():
    """Given roll/pitch torques beyond what a rotor pair can give (|dT| > Mt/2),
    when mixed,
    then the rotors stay in [0, Mt], the roll:pitch ratio is kept, yaw is dropped."""
    G_ = Gains().array
    out = np.empty(4)
    assert mixer(G_, 20.0, 3.0, -1.5, 0.2, out)
    assert np.all(out >= -1e-12) and np.all(out <= MT_N + 1e-12)
    _, tx, ty, tz = eq21(out)
    assert tx / ty == pytest.approx(3.0 / -1.5, rel=1e-12)
    assert max(abs(tx), abs(ty)) == pytest.approx(ARM_M * MT_N, rel=1e-12)
    assert tz == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("thrust_n", [34.0, 1.0])
def test_mixer_shifts_collective_to_keep_roll(thrust_n):
    """Given a collective near full (near zero) thrust and a roll torque that then does not fit,
    when mixed,
    then the collective is shifted, the roll torque is reproduced exactly and rotors stay in
    [0, Mt] (attitude priority over thrust)."""
    G_ = Gains().array
    out = np.empty(4)
    assert mixer(G_, thrust_n, 0.8, 0.0, 0.0, out)
    assert np.all(out >= -1e-12) and np.all(out <= MT_N + 1e-12)
    assert eq21(out)[1] == pytest.approx(0.8, abs=1e-12)


def test_mixer_random_requests_stay_in_range_and_keep_feasible_attitude():
    """Given 500 random requests, many infeasible,
    when mixed,
    then every rotor thrust is in [0, Mt], and whenever roll and pitch alone fit (each pair's
    half difference <= Mt/2) they are reproduced exactly, whatever happens to yaw."""
    G_ = Gains().array
    rng = np.random.default_rng(2)
    out = np.empty(4)
    for _ in range(500):
        req = (rng.uniform(-5.0, 45.0), rng.uniform(-2.5, 2.5), rng.uniform(-2.5, 2.5),
               rng.uniform(-1.5, 1.5))
        mixer(G_, *req, out)
        assert np.all(out >= -1e-12) and np.all(out <= MT_N + 1e-12), req
        if max(abs(req[1]), abs(req[2])) / (2 * ARM_M) <= MT_N / 2:
            assert eq21(out)[1:3] == pytest.approx(req[1:3], abs=1e-12), req


# --- arming, reset, anti-windup ----------------------------------------------------------------


@pytest.mark.parametrize("variant", ["adp", "rbf"])
def test_disarmed_outputs_zero_and_resets_all_state(variant):
    """Given a controller that has integrated, adapted and filtered for 2 s with a position,
    attitude and swing error,
    when it is stepped disarmed,
    then the motor commands and diagnostics are zero and every controller state entry is 0,
    and after re-arming it behaves exactly like a fresh controller."""
    c = Cascade(variant)
    c.R[cl.R_POS:cl.R_POS + 3] = (0.05, -0.04, 1.03)  # inside the integral separation band
    c.E[cl.E_EUL + 0] = 0.05
    c.E[cl.E_BETA] = 0.05
    c.step(500)
    assert np.all(c.C[cl.C_GAMMA:cl.C_GAMMA + 3] != 0.0)
    assert np.count_nonzero(c.C) > 15
    c.step(1, armed=False)
    assert np.all(c.u == 0.0)
    assert np.all(c.D == 0.0)
    assert np.all(c.C == 0.0)
    fresh = Cascade(variant)
    fresh.R[:] = c.R
    fresh.E[:] = c.E
    c.step(3)
    fresh.step(3)
    assert np.array_equal(c.u, fresh.u) and np.array_equal(c.C, fresh.C)


def test_integrators_and_adaptation_freeze_while_a_limit_is_active():
    """Given a 10 m position error (the acceleration and tilt limits are active) and the
    integral separation off (POS_I_SEP = 0, so that only the limit flag can stop integration),
    when 2 s are stepped,
    then the position integrals and the adaptive estimates have not moved beyond the single
    step taken before the limit flag was raised (conditional integration, MODEL.md 3)."""
    for variant in ("adp", "rbf"):
        c = Cascade(variant, POS_I_SEP=0.0)
        c.R[cl.R_POS + 0] = 10.0
        c.step(1)
        assert c.C[cl.C_GAMMA] == pytest.approx(10.0 * DT_S)  # the first step integrates
        after_one = c.C.copy()
        c.step(500)
        assert np.all(c.D[cl.D_SAT] == 1.0)
        assert c.C[cl.C_GAMMA] == after_one[cl.C_GAMMA]
        assert np.array_equal(c.C[cl.C_DHAT:cl.C_W + 6 * cl.N_NODES],
                              after_one[cl.C_DHAT:cl.C_W + 6 * cl.N_NODES])


@pytest.mark.parametrize("variant", ["adp", "rbf"])
@pytest.mark.parametrize("sep_m, error_m, integrates", [
    (0.1, 0.05, True), (0.1, 0.15, False), (0.0, 0.15, True)],
    ids=["inside the band", "outside the band", "separation off"])
def test_integral_separation(variant, sep_m, error_m, integrates):
    """Given hover and an x position error, with POS_I_SEP = 0.1 m (default) or 0 (off),
    when 50 steps (0.2 s) are taken,
    then the x integral and the x disturbance estimate move only if |e1| <= POS_I_SEP or the
    separation is off (a large transient is not a disturbance to integrate or learn)."""
    c = Cascade.at_hover(variant, POS_I_SEP=sep_m)
    c.R[cl.R_POS + 0] = error_m
    c.step(50)
    moved_gamma = c.C[cl.C_GAMMA + 0] != 0.0
    moved_dhat = c.D[cl.D_DHAT + 0] != 0.0
    assert moved_gamma == integrates and moved_dhat == integrates
    if integrates:
        assert c.C[cl.C_GAMMA + 0] > 0.0 and c.D[cl.D_DHAT + 0] < 0.0  # d_hat' = -lambda e2


# --- closed loop with the simulator ----------------------------------------------------------


@pytest.mark.parametrize("variant", ["bks", "adp", "rbf"])
def test_holds_hover_without_wind(variant):
    """Given the vehicle at 1 m with the payload hanging, motors at rest, no wind, the observer
    in the loop,
    when it is armed and 10 s are flown with the reference held there,
    then the spin-up sag (motors 15 rad/s from zero thrust) stays < 6 cm, and from 3 s on
    (after the integral overshoot of adp/rbf) the position stays within 5 mm of the reference
    and the swing below 0.5 deg."""
    log, diag = hover_flight(variant, 10.0)
    assert log.error is None
    err = np.abs(log.pos_enu_m - HOVER_POS_M)
    assert err.max() < 0.06
    settled = log.t_s >= 3.0
    assert err[settled].max() < 5e-3
    assert np.degrees(log.swing_rad[settled].max()) < 0.5
    assert diag[settled, cl.D_SAT].mean() == 0.0


def test_bks_steady_offset_in_constant_wind_is_drag_over_stiffness():
    """Given a constant 5 m/s wind toward 30 deg (no turbulence), bks with the true state,
    when hovering has settled (20-25 s),
    then the offset is downwind and equals F_drag / (M (1 + k1 k2)) per axis within 3 %
    (quad drag 0.5 rho CdA_h V^2 = 1.225 N; the payload's drag is cancelled by the exact
    payload inverse, so only the vehicle mass M appears)."""
    log, _ = hover_flight("bks", 25.0, wind=CONSTANT_WIND_5, estimator="truth")
    m = log.t_s >= 20.0
    offset = (log.pos_enu_m[m] - HOVER_POS_M).mean(axis=0)
    f_drag = 0.5 * 1.225 * 0.08 * 5.0 ** 2
    k1, k2 = 1.29, 3.91
    expect = f_drag / (M_KG * (1 + k1 * k2))
    d = math.radians(30.0)
    assert offset[0] == pytest.approx(expect * math.cos(d), rel=0.03)
    assert offset[1] == pytest.approx(expect * math.sin(d), rel=0.03)


@pytest.mark.parametrize("variant, integral", [("bks", False), ("adp", True), ("rbf", True)])
def test_integral_action_removes_steady_hover_offset_in_constant_wind(variant, integral):
    """Given a constant 5 m/s wind from t = 0 (no turbulence), the observer in the loop,
    when hovering has settled (20-25 s),
    then adp and rbf (integral action + adaptation) hold the set-point to < 5 mm, while bks
    (no integral) keeps a steady downwind offset > 2 cm: the expected difference."""
    log, _ = hover_flight(variant, 25.0, wind=CONSTANT_WIND_5)
    assert log.error is None
    m = log.t_s >= 20.0
    err_xy = np.linalg.norm(log.pos_enu_m[m, 0:2] - HOVER_POS_M[0:2], axis=1)
    if integral:
        assert err_xy.max() < 5e-3
    else:
        assert err_xy.min() > 0.02
        assert np.all(log.pos_enu_m[m, 0] > 0.0) and np.all(log.pos_enu_m[m, 1] > 0.0)


@pytest.mark.parametrize("dob_wn, max_sag_m", [(0.0, None), (15.0, 1e-3)],
                         ids=["observer off", "observer on"])
def test_vertical_disturbance_observer_removes_the_sag_of_an_unmodelled_payload(dob_wn,
                                                                                max_sag_m):
    """Given bks (no integral action) hovering with a 0.25 kg payload the nominal model takes
    for 0.2 kg (payload identification off, PAY_EST = 0: a constant vertical disturbance of -0.05 g / (M + m) = -0.24 m/s^2 on the
    vehicle, inside the observer's clamp POS_Z_DOB_MAX), no wind, the observer in the loop,
    when hovering has settled (6-8 s),
    then without the vertical disturbance observer the vehicle sags by about d / Kp
    (Kp = 1 + k1 k2), and with it (POS_Z_DOB_WN = 15 rad/s) it holds the height within 1 mm
    and the observer's estimate, part of the z disturbance estimate, is the disturbance."""
    log, diag = hover_flight("bks", 8.0, gains={"POS_Z_DOB_WN": dob_wn, "PAY_EST": 0},
                             payload={"mass_kg": 0.25})
    assert log.error is None
    m = log.t_s >= 6.0
    sag = HOVER_POS_M[2] - log.pos_enu_m[m, 2]
    d = -0.05 * G / (M_KG + 0.25)
    if max_sag_m is None:
        k1, k2 = SPECS["POS_Z_K1"].default, SPECS["POS_Z_K2"].default
        assert sag.mean() == pytest.approx(-d / (1 + k1 * k2), rel=0.15)
        assert np.all(diag[m, cl.D_DHAT + 2] == 0.0)
    else:
        assert np.abs(sag).max() < max_sag_m
        assert diag[m, cl.D_DHAT + 2].mean() == pytest.approx(d, rel=0.1)


@pytest.mark.slow
@pytest.mark.parametrize("w_max", [1.5, 0.3], ids=["default bound", "binding bound"])
def test_rbf_weights_stay_bounded_in_long_turbulent_wind(w_max):
    """Given rbf hovering 120 s in strong turbulent wind (6.7 m/s mean + Dryden, from t = 0),
    with the default weight bound and with a bound (0.3) small enough to be reached,
    when flown,
    then every network's weight norm stays <= RBF_W_MAX at every step and the flight stays
    bounded (|position error| < 0.2 m, no divergence)."""
    log, diag = hover_flight("rbf", 120.0, wind=STRONG_TURBULENT_WIND,
                             gains={"RBF_W_MAX": w_max})
    assert log.error is None and len(log.t_s) == 30000
    wn = diag[:, cl.D_WNORM:cl.D_WNORM + 6]
    assert wn.max() <= w_max * (1.0 + 1e-12)
    if w_max < 1.0:
        assert wn.max() > 0.99 * w_max  # the bound was really reached
    assert np.abs(log.pos_enu_m - HOVER_POS_M).max() < 0.2


HELIX_BOUNDS_M = {"bks": 0.25, "adp": 0.1, "rbf": 0.06}


@pytest.mark.slow
@pytest.mark.parametrize("variant, estimator", [("bks", "observer"), ("adp", "observer"),
                                                ("rbf", "observer"), ("rbf", "truth")])
def test_paper_helix_in_strong_wind_within_bounds(variant, estimator):
    """Given the paper's scenario (take-off, helix from t = 5 s, strong wind from 15 s, seed 0),
    when flown with the variant,
    then it does not diverge, mean |error| in X and Y over [5, 35] s is < 0.25 m (bks),
    < 0.1 m (adp), < 0.06 m (rbf), and the limits are active < 2 % of the time."""
    f = fly_paper(variant, "strong", 0, estimator=estimator)
    assert not f.metrics["diverged"]
    ex, ey = mean_xy_error(f)
    assert ex < HELIX_BOUNDS_M[variant] and ey < HELIX_BOUNDS_M[variant], (ex, ey)
    assert f.metrics["saturated_fraction"] < 0.02


ROBUSTNESS_CASES = [
    ("vehicle", {"motor_bandwidth_rad_s": 10.0}, "motor 10 rad/s"),
    ("vehicle", {"motor_bandwidth_rad_s": 20.0}, "motor 20 rad/s"),
    ("payload", {"mass_kg": 0.1}, "payload 0.1 kg"),
    ("payload", {"mass_kg": 0.3}, "payload 0.3 kg"),
    ("payload", {"rope_length_m": 0.3}, "rope 0.3 m"),
    ("payload", {"rope_length_m": 0.5}, "rope 0.5 m"),
]
ROBUSTNESS_SEEDS = (0, 1, 2)
# Off-nominal mean |error| X and Y may grow to this multiple of the nominal flight's of the same
# seed. Measured over seeds 0-9 (180 pairs, strong wind, observer): the light payload
# (0.1 kg against the model's 0.2 kg: it swings about twice as much) is the worst case,
# up to 1.54 (adp, seed 2, Y) and 1.41 (rbf, seed 6); the short rope up to 1.31 (adp), the slow
# motors 1.23 (rbf, seed 2); every other case <= 1.07. 1.75 keeps a 14 % margin over the worst
# pair and is still a tenth of what the old absolute bound (0.3 m) allowed an rbf flight.
ROBUST_ERR_RATIO = 1.75
# Saturated control steps, as a fraction of the flight: nominal flights 0.3-0.6 %, nearly all
# of it in the take-off and the abrupt helix start (0-5.2 s).
ROBUST_MAX_SATURATED = 0.05
# Once a known finding: rbf with 10 rad/s motors (the lag pre-compensation assumes 15) fell
# into a saturating limit cycle at the end of seed 2's flight (8.4 % of all steps saturated,
# 53 % of 30-35 s) while its x network's weight norm drifted to 1.64 under the old, never
# active bound of 10. The bound RBF_W_MAX = 1.5 (nominal flights reach 0.9 in weak and up to
# 1.7 in strong wind over 40 seeds, their means unchanged to 5 digits) stops the drift:
# seed 2 saturates 1.94 % of its steps, seed 6 1.27 % (strong wind).
KNOWN_ROBUSTNESS_FAILURES: dict = {}


# The cascade's own robustness: the autopilot is not told the payload and does not identify it
# (PAY_EST = 0, its model stays at 0.2 kg and 0.4 m). With the identification on, the same
# comparison is in tests/unit/test_payload_id.py.
NOT_IDENTIFIED = {"PAY_EST": 0}


@functools.lru_cache(maxsize=None)
def nominal_helix(variant: str, seed: int) -> dict:
    """Metrics of the nominal vehicle's paper flight (strong wind, observer), flown once."""
    return fly_paper(variant, "strong", seed, gain_overrides=NOT_IDENTIFIED).metrics


def _robustness_params():
    for variant in ("bks", "adp", "rbf"):
        for section, values, name in ROBUSTNESS_CASES:
            for seed in ROBUSTNESS_SEEDS:
                known = KNOWN_ROBUSTNESS_FAILURES.get((variant, name, seed))
                marks = [pytest.mark.xfail(reason=known, strict=True)] if known else []
                yield pytest.param(variant, section, values, seed, marks=marks,
                                   id=f"{variant}-{name}-seed {seed}")


@pytest.mark.slow
@pytest.mark.parametrize("variant, section, values, seed", list(_robustness_params()))
def test_robust_to_a_vehicle_unlike_the_nominal_model(variant, section, values, seed):
    """Given the autopilot's nominal model unchanged (15 rad/s motors, 0.2 kg, 0.4 m rope, no
    payload identification) and a
    simulated vehicle that differs in one respect, strong wind, the observer in the loop,
    when the paper's helix is flown with a seed, and the nominal vehicle with the same seed,
    then neither flight fails (gcs_tools.verdict), the off-nominal mean |error| X and Y over
    [5, 35] s are <= ROBUST_ERR_RATIO x the nominal flight's, and the limits are active on
    <= 5 % of its steps."""
    nominal = nominal_helix(variant, seed)
    assert not flight_verdict(nominal).failed, flight_verdict(nominal)
    m = fly_paper(variant, "strong", seed, sim_overrides={section: values},
                  gain_overrides=NOT_IDENTIFIED).metrics
    verdict = flight_verdict(m)
    assert not verdict.failed, verdict
    for ax in "xy":
        key = f"mean_abs_err_{ax}_5_35_m"
        assert m[key] <= ROBUST_ERR_RATIO * nominal[key], (ax, m[key], nominal[key])
    assert m["saturated_fraction"] <= ROBUST_MAX_SATURATED, m["saturated_fraction"]


@pytest.mark.slow
def test_truth_estimate_flight_sees_a_shorter_rope_as_taut():
    """Given the paper's helix with the true state as estimate and a 0.3 m rope (nominal
    0.4 m),
    when flown,
    then the controller's swing feedback is active once the payload hangs (after 5 s).
    (fly_paper calls truth_estimate(sim.X, E, L_nom, sim.aux) with L_nom = 0.4 m; truth_estimate marks
    the rope taut only if |payload - vehicle| > L - 0.01 = 0.39 m, never true for a 0.3 m
    rope: E_TAUT stays 0, so neither the payload inverse nor the swing feedback is used
    (swing feedback active 0 % of the steps, max swing 18.4 deg against 10.9 deg on the
    observer). It should pass the simulated rope length, e.g. sim.cfg.payload.rope_length_m.)"""
    f = fly_paper("rbf", "strong", 0, estimator="truth",
                  sim_overrides={"payload": {"rope_length_m": 0.3}})
    sw = f.diag[f.log.t_s > 5.0, cl.D_SWING_ACC:cl.D_SWING_ACC + 2]
    assert np.mean(np.abs(sw).sum(axis=1) > 0.0) > 0.9


# --- reference hand-off ------------------------------------------------------------------------

HO_DT_S = 1.0 / 250.0
HO_OMEGA_P = math.sqrt(9.81 / 0.4 * 2.0 / 1.8)  # pendulum on the vehicle, nominal payload


def handoff_run(wn_rad_s: float, v_jump_m_s: float = -0.63, t_jump_s: float = 0.2,
                duration_s: float = 6.0):
    """The tracked reference (n, 6: x pos/vel/acc, y pos/vel/acc) of a reference at rest that
    jumps to moving at ``v_jump_m_s`` along x at ``t_jump_s``."""
    C = np.zeros(cl.N_CSTATE)
    G = variant_gains("rbf", REF_HO_WN=wn_rad_s).array
    R = np.zeros(cl.N_REF)
    r_t = np.zeros(6)
    out = []
    t = np.arange(int(round(duration_s / HO_DT_S))) * HO_DT_S
    for tk in t:
        moving = tk >= t_jump_s
        R[cl.R_POS] = v_jump_m_s * (tk - t_jump_s) if moving else 0.0
        R[cl.R_VEL] = v_jump_m_s if moving else 0.0
        reference_handoff(C, G, R, HO_OMEGA_P, HO_DT_S, r_t)
        C[cl.C_INIT] = 1.0  # (cascade_step's attitude half sets it after the first step)
        out.append(r_t.copy())
    return t, np.array(out)


def test_reference_handoff_off_tracks_the_reference_itself():
    """Given REF_HO_WN = 0 (the default) and a reference whose velocity jumps,
    then the tracked reference is the reference."""
    assert variant_gains("rbf").get("REF_HO_WN") == 0.0
    t, rt = handoff_run(0.0)
    moving = t >= 0.2
    assert np.array_equal(rt[:, 1], np.where(moving, -0.63, 0.0))
    assert np.array_equal(rt[:, 0], np.where(moving, -0.63 * (t - 0.2), 0.0))


def test_reference_handoff_absorbs_a_velocity_jump_in_two_halves_and_returns_to_it():
    """Given REF_HO_WN = 3 rad/s and a reference that jumps from rest to 0.63 m/s,
    when the hand-off runs,
    then the tracked velocity does not jump (no step larger than the filter's acceleration
    over one step), until half a pendulum period later it has gained about half of
    the jump (the first half only), and after 5 s the tracked reference is the reference within 1 mm and 1 mm/s."""
    t, rt = handoff_run(3.0)
    dv = np.abs(np.diff(rt[:, 1]))
    assert dv.max() < 0.05  # the reference itself jumps by 0.63 m/s
    k0 = np.searchsorted(t, 0.2)
    kh = np.searchsorted(t, 0.2 + math.pi / HO_OMEGA_P)
    # before the second half starts, the tracked velocity has gained about half the jump (the
    # third-order return overshoots a little), not the whole
    assert -0.45 < rt[kh - 2, 1] < -0.2
    assert rt[k0, 1] > -0.01
    late = t >= 5.2
    ref_pos = -0.63 * (t[late] - 0.2)
    assert np.max(np.abs(rt[late, 0] - ref_pos)) < 1e-3
    assert np.max(np.abs(rt[late, 1] + 0.63)) < 1e-3
    assert np.all(rt[:, 3:] == 0.0)  # y untouched


@pytest.mark.slow
def test_reference_handoff_lowers_the_helix_start_swing():
    """Given the paper's helix (rbf, strong wind, seed 0), whose abrupt start at 5 s asks for
    a 0.63 m/s velocity step,
    when flown with REF_HO_WN = 3 rad/s and with it off,
    then the maximum swing over [5, 8] s is lower with the hand-off (measured 11.1 deg off),
    at the cost of a larger X error over the hand-off (the reason it is off by default)."""
    def start(f):
        m = (f.log.t_s >= 5.0) & (f.log.t_s <= 8.0)
        return (np.degrees(f.log.swing_rad[m]).max(),
                np.abs(f.reference[m, 0] - f.log.pos_enu_m[m, 0]).mean())
    sw_off, ex_off = start(fly_paper("rbf", "strong", 0))
    sw_on, ex_on = start(fly_paper("rbf", "strong", 0, gain_overrides={"REF_HO_WN": 3.0}))
    assert sw_on < sw_off - 1.0, (sw_on, sw_off)
    assert ex_on > ex_off, (ex_on, ex_off)


# --- parameter table -------------------------------------------------------------------------


@pytest.mark.parametrize("spec", CONTROL_PARAMS, ids=[p.name for p in CONTROL_PARAMS])
def test_param_spec_is_well_formed(spec):
    """Every parameter: default within [min, max], MAVLink-sized name (<= 16 chars, upper case),
    integer parameters with integer default and bounds, a description."""
    assert spec.min <= spec.default <= spec.max
    assert len(spec.name) <= 16
    assert spec.name == spec.name.upper()
    assert spec.doc
    if spec.integer:
        assert spec.default == int(spec.default) and spec.min == int(spec.min)


def test_param_names_unique_and_packed_in_table_order():
    names = [p.name for p in CONTROL_PARAMS]
    assert len(set(names)) == len(names) == N_GAINS
    assert [GI[n] for n in names] == list(range(N_GAINS))
    assert np.array_equal(Gains().array, [p.default for p in CONTROL_PARAMS])


@pytest.mark.parametrize("value, what", [(float("nan"), "finite"), (float("inf"), "finite"),
                                         (-float("inf"), "finite"), (25.0, "in \\["),
                                         (0.0, "in \\[")])
def test_gains_set_rejects_bad_values_naming_the_parameter(value, what):
    """Given Gains, when POS_XY_K1 is set to NaN, +-inf or outside [0.05, 20],
    then ValueError names the parameter (and the range), and the value is unchanged."""
    g = Gains()
    with pytest.raises(ValueError, match=f"POS_XY_K1 must be {what}"):
        g.set("POS_XY_K1", value)
    assert g.get("POS_XY_K1") == SPECS["POS_XY_K1"].default


def test_gains_reject_unknown_name_and_non_integer_switch():
    g = Gains()
    with pytest.raises(KeyError, match="POS_XY_KK"):
        g.set("POS_XY_KK", 1.0)
    with pytest.raises(ValueError, match="SWG_ENABLE must be an integer"):
        g.set("SWG_ENABLE", 0.5)
    with pytest.raises(ValueError, match="ATT_TILT_MAX"):
        Gains(ATT_TILT_MAX=2.0)


def test_variant_gains():
    """bks has no integral gains and no vertical disturbance observer; adp and rbf keep them; overrides are validated; an unknown
    variant is rejected with the list of valid names."""
    bks = variant_gains("bks")
    assert bks.get("CTL_VARIANT") == 0
    for n in ("POS_XY_MU", "POS_Z_MU", "ATT_MU", "YAW_MU", "POS_Z_DOB_WN"):
        assert bks.get(n) == 0.0
    assert variant_gains("adp").get("CTL_VARIANT") == 1
    assert variant_gains("adp").get("POS_Z_DOB_WN") == variant_gains("rbf").get("POS_Z_DOB_WN") > 0
    rbf = variant_gains("rbf", RBF_W_MAX=3.0)
    assert rbf.get("CTL_VARIANT") == 2 and rbf.get("POS_XY_MU") == 0.85
    assert rbf.get("RBF_W_MAX") == 3.0
    with pytest.raises(ValueError, match="bks, adp, rbf"):
        variant_gains("pid")
    with pytest.raises(ValueError, match="RBF_W_MAX"):
        variant_gains("rbf", RBF_W_MAX=-1.0)
