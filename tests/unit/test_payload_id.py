"""Payload identification in flight (autopilot.payload_id, docs/PAYLOAD_ID.md): the autopilot
flies a payload it was not told about and finds its mass and rope length; the rope state of the
estimate says when the swing angles mean nothing (payload on the ground, slack rope).

Flights in-process (qball_flights.inprocess), the paper's scenario in strong wind unless said.
"""
from __future__ import annotations

import functools

import numpy as np
import pytest

from autopilot.control import layout as cl
from autopilot.control.params import variant_gains
from autopilot.core import FlightCore
from autopilot.estimator import ROPE_ON_GROUND, ROPE_TAUT
from qball_flights.inprocess import flight_verdict, fly_paper, rope_loaded
from sitl import layout as sl
from sitl.params import SimConfig
from sitl.runner import run_closed_loop
from sitl.simulation import Simulator

DT_S = 1.0 / 250.0
#: the identification must be this close from this long after the payload left the ground
ID_REL_TOL = 0.05
ID_AFTER_LIFT_OFF_S = 3.0
#: mean |error| of a flight that identifies the payload against one that was told it
TOLD_ERR_RATIO = 1.2
AXES = "xyz"


def lift_off_s(f) -> float:
    """Sim time at which the rope first carries the payload (truth)."""
    loaded = rope_loaded(f.log.aux)
    assert loaded.any()
    return float(f.log.t_s[np.argmax(loaded)])


#: the identification on (the default, said explicitly: these tests are about it)
IDENTIFIED = {"PAY_EST": 1}


@functools.lru_cache(maxsize=None)
def told_flight(mass_kg: float, rope_m: float) -> dict:
    """The same flight with the autopilot told the payload (parameters = truth, no
    identification)."""
    return fly_paper("rbf", "strong", 0,
                     sim_overrides={"payload": {"mass_kg": mass_kg, "rope_length_m": rope_m}},
                     gain_overrides={"PAY_EST": 0, "PAY_MASS": mass_kg,
                                     "PAY_ROPE_LEN": rope_m}).metrics


@pytest.mark.parametrize("mass_kg", [0.1, 0.2, 0.3])
@pytest.mark.parametrize("rope_m", [0.3, 0.5])
def test_an_untold_payload_is_identified_and_flown_as_if_told(mass_kg, rope_m):
    """Given the autopilot with the identification on (PAY_EST = 1, from its default PAY_MASS
    0.2 kg, PAY_ROPE_LEN 0.4 m) and a simulated payload of another mass / rope length, rbf, strong wind, seed 0,
    when the paper's scenario is flown,
    then from 3 s after the payload left the ground to the end the payload the cascade uses
    (D_PAY) is within 5 % of the truth, the flight does not fail, and the mean |error| X, Y, Z
    over [5, 35] s are <= 1.2 x those of the same flight with the autopilot told the payload."""
    f = fly_paper("rbf", "strong", 0,
                  sim_overrides={"payload": {"mass_kg": mass_kg, "rope_length_m": rope_m}},
                  gain_overrides=IDENTIFIED)
    assert not flight_verdict(f.metrics).failed, flight_verdict(f.metrics)
    after = f.log.t_s >= lift_off_s(f) + ID_AFTER_LIFT_OFF_S
    assert after.sum() > 0.7 * len(after)
    m_hat = f.diag[after, cl.D_PAY]
    L_hat = f.diag[after, cl.D_PAY + 1]
    assert np.abs(m_hat / mass_kg - 1.0).max() < ID_REL_TOL, (m_hat.min(), m_hat.max())
    assert np.abs(L_hat / rope_m - 1.0).max() < ID_REL_TOL, (L_hat.min(), L_hat.max())
    told = told_flight(mass_kg, rope_m)
    for ax in AXES:
        key = f"mean_abs_err_{ax}_5_35_m"
        assert f.metrics[key] <= TOLD_ERR_RATIO * told[key], (ax, f.metrics[key], told[key])


def test_without_identification_the_parameters_are_used_as_given():
    """Given PAY_EST = 0 and PAY_MASS / PAY_ROPE_LEN set to 0.25 kg / 0.45 m, a simulated
    payload of 0.3 kg on 0.5 m,
    when flown,
    then the cascade uses 0.25 kg and 0.45 m at every step it ran (from the first motion-capture
    sample on)."""
    f = fly_paper("rbf", "weak", 0,
                  sim_overrides={"payload": {"mass_kg": 0.3, "rope_length_m": 0.5}},
                  gain_overrides={"PAY_EST": 0, "PAY_MASS": 0.25, "PAY_ROPE_LEN": 0.45})
    ran = f.diag[:, cl.D_THRUST] > 0.0
    assert ran.mean() > 0.99
    assert np.all(f.diag[ran, cl.D_PAY] == 0.25)
    assert np.all(f.diag[ran, cl.D_PAY + 1] == 0.45)


def landing_flight(duration_s: float, descend_at_s: float, mass_kg: float):
    """Hover at 1 m with the payload hanging (0.4 m rope), then go down to 0.2 m: the payload
    comes to rest on the ground. Returns the log, the estimates E and the diagnostics D per
    control step (rbf, no wind, the estimator in the loop)."""
    cfg = SimConfig().replace(initial={"position_enu_m": [0.0, 0.0, 1.0], "payload": "hanging"},
                              wind={"mean_speed_m_s": 0.0}, payload={"mass_kg": mass_kg})
    sim = Simulator(cfg)
    core = FlightCore(variant_gains("rbf", **IDENTIFIED), 1.0 / DT_S)
    n = int(round(duration_s / DT_S))
    E = np.zeros((n, cl.N_EST))
    D = np.zeros((n, cl.N_DIAG))
    k = [0]

    def ctrl(t_s: float, sens: np.ndarray) -> np.ndarray:
        core.R[:] = 0.0
        core.R[cl.R_POS + 2] = 1.0 if t_s < descend_at_s else 0.2
        core.step(sens, core.R, True)
        if k[0] < n:
            E[k[0]] = core.E
            D[k[0]] = core.D
        k[0] += 1
        return core.u

    log = run_closed_loop(sim, ctrl, duration_s, 1.0 / DT_S)
    return log, E[:len(log.t_s)], D[:len(log.t_s)]


def test_a_payload_that_lands_is_on_the_ground_not_swung_and_its_identification_holds():
    """Given the vehicle hovering with a 0.25 kg payload it was told is 0.2 kg, identifying it,
    when it goes down until the payload rests on the ground (8 s on),
    then while it hangs (3-8 s) the rope state is taut and the mass is identified (within 5 %),
    and once the payload rests on the ground (truth) the rope state is "on ground" on >= 95 %
    of those steps (the swing angles there mean nothing and are not used), the swing feedback
    is off there, and the identified mass and rope length hold at what they were before the
    landing."""
    log, E, D = landing_flight(14.0, 8.0, 0.25)
    assert log.error is None
    t = log.t_s
    hanging = (t >= 3.0) & (t < 8.0)
    assert np.all(E[hanging, cl.E_ROPE] == ROPE_TAUT)
    assert np.abs(E[(t >= 6.0) & (t < 8.0), cl.E_PAY_M] / 0.25 - 1.0).max() < ID_REL_TOL
    from qball_common import truth_layout as tl
    resting = (log.aux[:, tl.A_PCONTACT] > 0.5) & (t > 8.0)
    assert resting.sum() > 0.3 * (t > 8.0).sum()  # the payload did land
    assert np.mean(E[resting, cl.E_ROPE] == ROPE_ON_GROUND) >= 0.95
    assert np.all(D[resting & (E[:, cl.E_ROPE] == ROPE_ON_GROUND),
                    cl.D_SWING_ACC:cl.D_SWING_ACC + 2] == 0.0)
    k_before = np.searchsorted(t, 8.0)
    assert np.all(E[resting, cl.E_PAY_M] == E[k_before, cl.E_PAY_M])
    assert np.all(E[resting, cl.E_PAY_L] == E[k_before, cl.E_PAY_L])


def test_with_the_truth_estimate_an_untold_payload_is_identified_too():
    """Given the identification on and the simulator's true state as the estimate (the
    experiments' "truth" estimator: the flight core's own estimator does not run), a simulated
    payload of 0.3 kg on 0.5 m, rbf, strong wind, seed 0,
    when the paper's scenario is flown,
    then from 3 s after the payload left the ground to the end the payload the cascade uses is
    within 5 % of the truth (a window opens at the lift-off whatever the estimate's source)."""
    f = fly_paper("rbf", "strong", 0, estimator="truth",
                  sim_overrides={"payload": {"mass_kg": 0.3, "rope_length_m": 0.5}},
                  gain_overrides=IDENTIFIED)
    assert not flight_verdict(f.metrics).failed, flight_verdict(f.metrics)
    after = f.log.t_s >= lift_off_s(f) + ID_AFTER_LIFT_OFF_S
    assert np.abs(f.diag[after, cl.D_PAY] / 0.3 - 1.0).max() < ID_REL_TOL
    assert np.abs(f.diag[after, cl.D_PAY + 1] / 0.5 - 1.0).max() < ID_REL_TOL


#: the restarted autopilot of take_over_flight takes over at this sim time (hovering at 1 m)
TAKE_OVER_AT_S = 8.0


def take_over_flight(mass_kg: float, rope_m: float, gains: dict, duration_s: float = 26.0):
    """Arm and take off to 1 m with a payload of ``mass_kg`` on ``rope_m`` (the autopilot not
    told, unless ``gains`` say so); at TAKE_OVER_AT_S the autopilot is replaced by a fresh one
    (a process killed and started again: new flight core and commander, the sim time goes on)
    that takes over in flight as autopilot.app does (its first valid estimate disarmed, then
    ``take_over_in_flight``, then NAV_TAKEOFF to 1 m). rbf, no wind, the estimator in the loop.
    Returns per control step: sim time, true altitude and vertical velocity, the payload the
    cascade uses (D_PAY) and whether the commander was armed."""
    from autopilot.commander import Commander, CommanderParams
    from autopilot.external_core import controller_gains, make_flight_core

    cfg = SimConfig().replace(payload={"mass_kg": mass_kg, "rope_length_m": rope_m})
    sim = Simulator(cfg)
    n_sub = int(round(cfg.sim.physics_rate_hz * DT_S))

    def autopilot():
        return (make_flight_core("rbf", controller_gains("rbf", **gains), 1.0 / DT_S),
                Commander(CommanderParams()))

    core, com = autopilot()
    S = sim.read_sensor_array().copy()
    est_ok = launched = restarted = decided = False
    rows = []
    while sim.t_s < duration_s:
        t = sim.t_s
        if not launched and t >= 0.5 and com.preflight_ok()[0]:
            assert com.request_arm(True)[0] == 0 and com.request_takeoff(1.0)[0] == 0
            launched = True
        if not restarted and t >= TAKE_OVER_AT_S:
            core, com = autopilot()
            est_ok = False
            restarted = True
        R = com.update(t, core.dt_s, core.E, est_ok)
        est_ok = core.step(S, R, com.armed)
        if restarted and not decided and est_ok:
            decided = True
            assert not com.armed and core.E[cl.E_POS + 2] > 0.15
            com.take_over_in_flight(core.E)
            assert com.request_takeoff(1.0)[0] == 0
        u = core.u if com.armed else np.zeros(4)
        S = sim.step_and_read(u, n_sub).copy()
        rows.append((t, sim.X[sl.X_POS + 2], sim.X[sl.X_VEL + 2], core.D[cl.D_PAY],
                     core.D[cl.D_PAY + 1], com.armed))
    return np.array(rows)


def test_an_autopilot_restarted_in_the_air_identifies_the_hanging_payload_and_hovers():
    """Given a vehicle hovering at 1 m with a 0.3 kg payload on a 0.5 m rope it was not told
    about (identification on, from PAY_MASS 0.2 kg / PAY_ROPE_LEN 0.4 m),
    when its autopilot is replaced at 8 s by a fresh one that takes over in flight (the
    autopilot killed and restarted: it never saw the payload on the ground),
    then the vehicle stays armed and above 0.6 m, the new autopilot identifies the payload
    within 5 % from 3 s after the take-over on (its window opens SETTLE_S after it armed with
    the rope taut), and the vehicle hovers at 1 m (within 0.05 m and 0.05 m/s, the kill trials'
    steady hover) over the last 5 s, as the same take-over with the autopilot told the payload
    does."""
    from autopilot.payload_id import SETTLE_S

    for gains in (IDENTIFIED, {"PAY_EST": 0, "PAY_MASS": 0.3, "PAY_ROPE_LEN": 0.5}):
        a = take_over_flight(0.3, 0.5, gains)
        t, z, vz = a[:, 0], a[:, 1], a[:, 2]
        after = t >= TAKE_OVER_AT_S + 0.1
        assert np.all(a[after, 5] == 1.0) and z[after].min() > 0.6, gains
        known = t >= TAKE_OVER_AT_S + SETTLE_S + 2.0
        assert np.abs(a[known, 3] / 0.3 - 1.0).max() < ID_REL_TOL, (gains, a[known, 3].min())
        assert np.abs(a[known, 4] / 0.5 - 1.0).max() < ID_REL_TOL, (gains, a[known, 4].min())
        last = t >= t[-1] - 5.0
        assert np.abs(z[last] - 1.0).max() < 0.05 and np.abs(vz[last]).max() < 0.05, gains


def side_lift_off_flight(controller: str, gains: dict, side_m: float, duration_s: float = 30.0,
                         record_fade: bool = False):
    """Arm and take off to 1 m (commander NAV_TAKEOFF, no wind, the estimator in the loop) with
    the payload resting ``side_m`` east of the vehicle (where a landing with the payload swinging
    can leave it; 0.4 m rope). Returns per control step: sim time, true position (ENU) and the
    estimated roll and pitch (``record_fade``: and the swing fade factor C_SWG_FADE)."""
    from autopilot.commander import Commander, CommanderParams
    from autopilot.external_core import controller_gains, make_flight_core

    cfg = SimConfig()
    sim = Simulator(cfg)
    sim.X[sl.X_PPOS:sl.X_PPOS + 3] = (side_m, 0.0, 0.0)
    n_sub = int(round(cfg.sim.physics_rate_hz * DT_S))
    core = make_flight_core(controller, controller_gains(controller, **gains), 1.0 / DT_S)
    com = Commander(CommanderParams())
    S = sim.read_sensor_array().copy()
    est_ok = launched = False
    rows = []
    while sim.t_s < duration_s:
        t = sim.t_s
        if not launched and t >= 0.5 and com.preflight_ok()[0]:
            assert com.request_arm(True)[0] == 0 and com.request_takeoff(1.0)[0] == 0
            launched = True
        R = com.update(t, core.dt_s, core.E, est_ok)
        est_ok = core.step(S, R, com.armed)
        S = sim.step_and_read(core.u if com.armed else np.zeros(4), n_sub).copy()
        rows.append((t, *sim.X[sl.X_POS:sl.X_POS + 3], core.E[cl.E_EUL], core.E[cl.E_EUL + 1])
                    + ((core.C[cl.C_SWG_FADE],) if record_fade else ()))
    return np.array(rows)


def _side_lift_off_params():
    for controller in ("bks", "adp", "rbf"):
        for side_m in (0.2, 0.3, 0.38) if controller == "rbf" else (0.38,):
            for pay_est in (0, 1):
                yield pytest.param(controller, side_m, pay_est,
                                   id=f"{controller}-{side_m} m-PAY_EST {pay_est}")


@pytest.mark.parametrize("controller, side_m, pay_est", list(_side_lift_off_params()))
def test_a_lift_off_with_the_payload_a_rope_length_to_the_side_settles(controller, side_m,
                                                                        pay_est):
    """Given the payload resting 0.2-0.38 m to the side of the vehicle (0.4 m rope), the
    identification on or off,
    when the vehicle takes off to 1 m (the payload swings up from 30-70 deg),
    then over the last 10 s of 30 s it hovers: tilt below 5 deg and within 0.05 m of where it
    took off horizontally. (Rbf fell into a saturating limit cycle of the swing feedback here,
    tilt +-30 deg, until the swing fade: MODEL.md section 3.3, docs/PAYLOAD_ID.md.)"""
    a = side_lift_off_flight(controller, {"PAY_EST": pay_est}, side_m)
    last = a[:, 0] >= a[-1, 0] - 10.0
    tilt_deg = np.degrees(np.abs(a[last, 4:6]).max())
    off_m = np.hypot(a[last, 1] - a[0, 1], a[last, 2] - a[0, 2]).max()
    assert tilt_deg < 5.0 and off_m < 0.05, (tilt_deg, off_m)
    assert np.abs(a[last, 3] - 1.0).max() < 0.05


def test_the_swing_fade_engages_in_a_side_lift_off_and_releases_once_the_swing_is_small():
    """Given Rbf lifting the payload from 0.38 m to the side (0.4 m rope),
    when the rope comes taut with the payload swinging up from the side,
    then the swing fade factor (C_SWG_FADE) falls to 0 (beyond SWG_FADE_ANG) and is back at
    exactly 1 within 5 s, and stays there for the rest of the flight."""
    fade = side_lift_off_flight("rbf", {}, 0.38, record_fade=True)
    t, f = fade[:, 0], fade[:, -1]
    armed = np.argmax(f == 1.0)  # (the controller state is zero while disarmed)
    t, f = t[armed:], f[armed:]
    assert t[0] < 1.0 and np.all(f[t < 1.0] == 1.0)
    assert f.min() == 0.0
    t_low = t[np.argmax(f == 0.0)]
    back = t > t_low + 5.0
    assert np.all(f[back] == 1.0)


@pytest.mark.parametrize("rope, shown", [(0.0, "swing deg         on ground"),
                                         (2.0, "swing deg         slack"),
                                         (1.0, "swing deg         alpha  90.00"),
                                         (None, "swing deg         alpha  90.00")])
def test_the_monitor_says_on_ground_or_slack_instead_of_an_angle(rope, shown):
    """Given the swing estimate at 90 deg (a payload lying beside the vehicle) and the rope state
    the autopilot sends (NAMED_VALUE_FLOAT ROPE; None: an autopilot that does not send it),
    when the monitor draws its screen,
    then it prints "on ground" / "slack" instead of the angle, and the angle while taut (or
    when the state is unknown)."""
    from gcs_tools.mavclient import VehicleState
    from gcs_tools.monitor import render

    st = VehicleState()
    st.named.update({"SWG_ALPHA": np.pi / 2, "SWG_BETA": 0.0})
    if rope is not None:
        st.named["ROPE"] = rope
    screen = render(st, now_wall_s=0.0)
    assert shown in screen
    if rope in (0.0, 2.0):
        assert "90.00" not in screen


ROBUSTNESS_CASES = [
    ("vehicle", {"motor_bandwidth_rad_s": 10.0}, "motor 10 rad/s"),
    ("vehicle", {"motor_bandwidth_rad_s": 20.0}, "motor 20 rad/s"),
    ("payload", {"mass_kg": 0.1}, "payload 0.1 kg"),
    ("payload", {"mass_kg": 0.3}, "payload 0.3 kg"),
    ("payload", {"rope_length_m": 0.3}, "rope 0.3 m"),
    ("payload", {"rope_length_m": 0.5}, "rope 0.5 m"),
]
# Off-nominal mean |error| X and Y against the nominal flight of the same seed, both with the
# payload identified (the default). Measured over seeds 0-2 (54 pairs, strong wind): the light
# payload is the worst case, up to 1.90 (adp, seed 2, against 1.54 with the model left at
# 0.2 kg) and 1.26 (rbf, seed 2); the 0.3 m rope 1.25 (adp); the heavier payload and the longer
# rope fly better than nominal (0.94-1.03); the motors 1.00-1.13. 2.1 keeps a 10 % margin over
# the worst pair (docs/PAYLOAD_ID.md says why the light payload is worse once it is known).
ROBUST_ERR_RATIO_IDENTIFIED = 2.1
ROBUST_MAX_SATURATED = 0.05
# (rbf + 10 rad/s motors, seed 2 was a known failure here as in tests/unit/test_control.py:
# the RBF weight bound RBF_W_MAX = 1.5 removed its limit cycle, MODEL.md section 3.7)
KNOWN_ROBUSTNESS_FAILURES: dict = {}


@functools.lru_cache(maxsize=None)
def nominal_identified(variant: str, seed: int) -> dict:
    return fly_paper(variant, "strong", seed, gain_overrides=IDENTIFIED).metrics


def _robustness_params():
    for variant in ("bks", "adp", "rbf"):
        for section, values, name in ROBUSTNESS_CASES:
            for seed in (0, 1, 2):
                known = KNOWN_ROBUSTNESS_FAILURES.get((variant, name, seed))
                marks = [pytest.mark.xfail(reason=known, strict=True)] if known else []
                yield pytest.param(variant, section, values, seed, marks=marks,
                                   id=f"{variant}-{name}-seed {seed}")


@pytest.mark.slow
@pytest.mark.parametrize("variant, section, values, seed", list(_robustness_params()))
def test_robust_with_the_payload_identified(variant, section, values, seed):
    """Given the autopilot with the payload identified in flight (PAY_EST = 1) and a simulated
    vehicle that differs from the nominal one in one respect, strong wind, the observer in the
    loop,
    when the paper's helix is flown with a seed, and the nominal vehicle with the same seed,
    then neither flight fails, the off-nominal mean |error| X and Y over [5, 35] s are
    <= ROBUST_ERR_RATIO_IDENTIFIED x the nominal flight's, and the limits are active on <= 5 %
    of its steps."""
    nominal = nominal_identified(variant, seed)
    assert not flight_verdict(nominal).failed, flight_verdict(nominal)
    m = fly_paper(variant, "strong", seed, sim_overrides={section: values},
                  gain_overrides=IDENTIFIED).metrics
    assert not flight_verdict(m).failed, flight_verdict(m)
    for ax in "xy":
        key = f"mean_abs_err_{ax}_5_35_m"
        assert m[key] <= ROBUST_ERR_RATIO_IDENTIFIED * nominal[key], (ax, m[key], nominal[key])
    assert m["saturated_fraction"] <= ROBUST_MAX_SATURATED, m["saturated_fraction"]
