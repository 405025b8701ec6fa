"""Static and kinetic ground friction against the analytic Coulomb results.

A body resting on the ground (the plane z = 0) holds still while the horizontal force on it is
at most mu_s N and slides against mu_k N beyond it (sitl.dynamics, "Friction"). The horizontal
force here is the drag of a steady wind, F = 0.5 rho CdA V^2 on a body at rest (no turbulence,
no speed or direction variation, full speed from t = 0), so a sliding body obeys

    m dw/dt = -(k w^2 - mu_k N),   w = V - v (the air speed relative to the body), k = 0.5 rho CdA,

whose closed form is w(t) = s coth(s k t / m + phi), s = sqrt(mu_k N / k), phi = atanh(s / V),
and x(t) = V t - (m / k) ln(sinh(s k t / m + phi) / sinh(phi)).

Frames and units: README "Conventions" (world ENU z up, SI).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from sitl import layout as ly
from sitl.params import ConfigError, SimConfig
from sitl.runner import run_closed_loop
from sitl.simulation import Simulator, hover_command

G = 9.81
RHO = 1.225
M_KG = 1.8
M_P_KG = 0.2
CDA_H_M2 = 0.08  # vehicle, horizontal
CDA_P_M2 = 0.005  # payload
MU_S = 0.5
MU_K = 0.4
STILL_M = 1e-9  # "does not move": the displacement bound over a whole test


def steady_wind(speed_m_s: float, direction_to_deg: float = 0.0) -> dict:
    return {"mean_speed_m_s": speed_m_s, "direction_to_deg": direction_to_deg,
            "speed_variation": 0.0, "direction_variation_deg": 0.0, "onset_s": 0.0,
            "ramp_s": 0.0, "turbulence": False}


def wind_for_drag(force_n: float, cda_m2: float) -> float:
    """Wind speed whose drag on a body at rest is ``force_n``."""
    return math.sqrt(2.0 * force_n / (RHO * cda_m2))


def slide_closed_form(t_s: np.ndarray, mass_kg: float, cda_m2: float, wind_m_s: float):
    """Position and velocity of a body sliding from rest under the drag of a steady wind,
    against kinetic friction mu_k m g (module docstring)."""
    k = 0.5 * RHO * cda_m2
    s = math.sqrt(MU_K * mass_kg * G / k)
    phi = math.atanh(s / wind_m_s)
    arg = s * k * t_s / mass_kg + phi
    x = wind_m_s * t_s - (mass_kg / k) * np.log(np.sinh(arg) / math.sinh(phi))
    v = wind_m_s - s / np.tanh(arg)
    return x, v


def test_config_has_both_coefficients_and_checks_their_order():
    """The defaults are mu_s = 0.5, mu_k = 0.4; a kinetic coefficient above the static one is
    a config error naming the field."""
    env = SimConfig().environment
    assert (env.ground_friction_static, env.ground_friction_kinetic) == (MU_S, MU_K)
    with pytest.raises(ConfigError, match="environment.ground_friction_kinetic must be <="):
        SimConfig().replace(environment={"ground_friction_static": 0.3,
                                         "ground_friction_kinetic": 0.4})
    with pytest.raises(ConfigError, match="ground_friction_static must be >= 0"):
        SimConfig().replace(environment={"ground_friction_static": -0.1})


@pytest.mark.parametrize("direction_to_deg", [0.0, 30.0, 225.0])
def test_resting_vehicle_and_payload_hold_below_the_static_limit(make_sim, direction_to_deg):
    """Given the vehicle and the payload resting on the ground, motors off, in a steady wind
    whose drag on the vehicle is 0.95 mu_s M g (8.4 N; above mu_k M g = 7.1 N, so kinetic
    friction alone could not hold it; 0.52 N on the payload, whose limit is 0.98 N),
    when 60 s of sim time pass,
    then neither moves: both displacements are below 1e-9 m (in fact exactly zero) and both
    horizontal velocities are exactly zero."""
    wind = wind_for_drag(0.95 * MU_S * M_KG * G, CDA_H_M2)
    sim = make_sim(wind=steady_wind(wind, direction_to_deg))
    x0 = sim.X.copy()
    for _ in range(60):
        sim.step(np.zeros(4), 1000)
        assert np.all(np.abs(sim.X[ly.X_POS:ly.X_POS + 3] - x0[ly.X_POS:ly.X_POS + 3]) < STILL_M)
        assert np.all(np.abs(sim.X[ly.X_PPOS:ly.X_PPOS + 3] - x0[ly.X_PPOS:ly.X_PPOS + 3])
                      < STILL_M)
    assert sim.t_s == pytest.approx(60.0)
    assert np.all(sim.X[ly.X_VEL:ly.X_VEL + 3] == 0.0)
    assert np.all(sim.X[ly.X_PVEL:ly.X_PVEL + 3] == 0.0)
    tr = sim.truth()
    assert tr.on_ground and tr.payload_on_ground
    assert np.linalg.norm(tr.wind_enu_m_s) == pytest.approx(wind, rel=1e-12)  # the wind blew


@pytest.mark.parametrize("turbulence", [False, True])
def test_home_stays_put_in_the_operators_wind(make_sim, turbulence):
    """Given the disarmed vehicle and its payload on the ground in the issue's wind, 6.7 m/s
    (drag 2.2 N against a friction limit of 8.8 N), steady or with MIL-F-8785C turbulence,
    when 60 s of sim time pass,
    then the vehicle (home) and the payload stay exactly where they were (< 1e-9 m; the old
    regularised friction crept 7 cm here)."""
    wind = steady_wind(6.7, 30.0)
    if turbulence:
        wind = {"mean_speed_m_s": 6.7, "direction_to_deg": 30.0, "onset_s": 0.0,
                "turbulence": True}
    sim = make_sim(wind=wind)
    x0 = sim.X.copy()
    sim.step(np.zeros(4), 60000)
    assert np.max(np.abs(sim.X[ly.X_POS:ly.X_POS + 3] - x0[ly.X_POS:ly.X_POS + 3])) < STILL_M
    assert np.max(np.abs(sim.X[ly.X_PPOS:ly.X_PPOS + 3] - x0[ly.X_PPOS:ly.X_PPOS + 3])) < STILL_M
    assert sim.truth().on_ground


def test_vehicle_above_the_static_limit_slides_with_the_kinetic_acceleration(make_sim):
    """Given the vehicle (payload detached) resting on the ground and a steady wind toward +x
    whose drag at rest is 1.5 mu_s M g (13.2 N),
    when 1 s is flown with the motors off,
    then it breaks away at once with acceleration (F - mu_k M g) / M = 3.44 m/s^2 (to 1e-9
    relative) and follows the closed-form slide x(t), v(t) to 1e-7 m and 1e-7 m/s; it stays
    on the ground and does not move sideways."""
    force = 1.5 * MU_S * M_KG * G
    wind = wind_for_drag(force, CDA_H_M2)
    sim = make_sim(wind=steady_wind(wind), payload={"attached": False})
    k_drag = 0.5 * RHO * CDA_H_M2
    t, x, v = [], [], []
    for _ in range(1000):
        sim.step(np.zeros(4), 1)
        t.append(sim.t_s)
        x.append(sim.X[0])
        v.append(sim.X[3])
        assert sim.X[1] == 0.0 and sim.X[4] == 0.0 and sim.X[2] == 0.0
        # the kernel's acceleration (IMU) is Coulomb's: (drag - mu_k M g) / M
        a_ref = (k_drag * (wind - v[-1]) ** 2 - MU_K * M_KG * G) / M_KG
        assert sim.aux[ly.A_ACCEL] == pytest.approx(a_ref, rel=1e-9)
    a0 = (force - MU_K * M_KG * G) / M_KG
    assert x[0] == pytest.approx(0.5 * a0 * t[0] ** 2, rel=1e-3)  # breaks away at once
    x_ref, v_ref = slide_closed_form(np.array(t), M_KG, CDA_H_M2, wind)
    assert np.max(np.abs(np.array(x) - x_ref)) < 1e-7
    assert np.max(np.abs(np.array(v) - v_ref)) < 1e-7
    assert x[-1] > 1.0  # it really slid (about 1.5 m)


def test_payload_below_and_above_its_static_limit(make_sim):
    """Given the vehicle held on the test stand at 0.2 m and the payload resting on the ground
    below it (rope slack), in a steady wind whose drag on the payload is 0.95 mu_s m g,
    when 20 s pass, then the payload does not move (< 1e-9 m);
    and in a wind of 1.5 mu_s m g, when 0.2 s pass (before the rope can come taut), it slides
    along the closed-form x(t) to 1e-7 m, starting at (F - mu_k m g) / m."""
    stand = {"vehicle_fixed": True}
    start = {"position_enu_m": [0.0, 0.0, 0.2]}
    below = wind_for_drag(0.95 * MU_S * M_P_KG * G, CDA_P_M2)
    sim = make_sim(wind=steady_wind(below, 60.0), sim=stand, initial=start)
    p0 = sim.X[ly.X_PPOS:ly.X_PPOS + 3].copy()
    sim.step(np.zeros(4), 20000)
    assert np.max(np.abs(sim.X[ly.X_PPOS:ly.X_PPOS + 3] - p0)) < STILL_M
    assert sim.truth().payload_on_ground

    force = 1.5 * MU_S * M_P_KG * G
    above = wind_for_drag(force, CDA_P_M2)
    sim = make_sim(wind=steady_wind(above), sim=stand, initial=start)
    t, x = [], []
    for _ in range(200):
        sim.step(np.zeros(4), 1)
        t.append(sim.t_s)
        x.append(sim.X[ly.X_PPOS])
        assert sim.X[ly.X_PPOS + 1] == 0.0 and sim.X[ly.X_PPOS + 2] == 0.0
    assert not sim.truth().rope_taut
    x_ref, _ = slide_closed_form(np.array(t), M_P_KG, CDA_P_M2, above)
    assert np.max(np.abs(np.array(x) - x_ref)) < 1e-7
    a0 = (force - MU_K * M_P_KG * G) / M_P_KG
    assert x[0] == pytest.approx(0.5 * a0 * t[0] ** 2, rel=1e-3)


@pytest.mark.parametrize("drag_over_limit", [0.9, 2.0])
def test_payload_on_a_taut_rope_to_the_test_stand_stays_put(make_sim, drag_over_limit):
    """Given the vehicle held on the test stand 0.3 m east of the payload and high enough that
    the rope (0.4 m) is exactly taut at theta = 48.6 deg from the vertical, the payload resting
    on the ground, and a steady wind blowing it away from the vehicle (west) with 0.9 or 2.0
    times mu_s m g (below m g tan(theta) = 2.2 N, where it would swing up),
    when 10 s pass,
    then it stays exactly where it is (< 1e-9 m, velocity exactly zero) and the rope keeps its
    length to 1e-12 m, carrying the drag: tension = drag / sin(theta) (the anchored rope holds
    it; the ground carries the rest of its weight, and friction is not needed)."""
    z_q = math.sqrt(0.4 ** 2 - 0.3 ** 2)
    drag = drag_over_limit * MU_S * M_P_KG * G
    sim = make_sim(wind=steady_wind(wind_for_drag(drag, CDA_P_M2), 180.0),
                   sim={"vehicle_fixed": True}, initial={"position_enu_m": [0.3, 0.0, z_q]})
    sim.set_state(payload_pos_enu_m=[0.0, 0.0, 0.0])
    assert sim.truth().rope_taut
    p0 = sim.X[ly.X_PPOS:ly.X_PPOS + 3].copy()
    for _ in range(100):
        sim.step(np.zeros(4), 100)
        assert np.max(np.abs(sim.X[ly.X_PPOS:ly.X_PPOS + 3] - p0)) < STILL_M
        assert np.all(sim.X[ly.X_PVEL:ly.X_PVEL + 3] == 0.0)
        rope = np.linalg.norm(sim.X[ly.X_PPOS:ly.X_PPOS + 3] - sim.X[ly.X_POS:ly.X_POS + 3])
        assert abs(rope - 0.4) < 1e-12
        assert sim.aux[ly.A_TENSION] == pytest.approx(drag / 0.75, rel=1e-9)
    assert sim.truth().payload_on_ground


def test_a_stuck_payload_anchors_the_rope_of_the_flying_vehicle(make_sim):
    """Given the vehicle in the air, level, its thrust M g, 0.3 m east of the payload that
    rests on the ground, the rope (0.4 m) exactly taut, both at rest, and a steady 3 m/s wind
    toward the east (drag D = 0.44 N on the vehicle; the payload's horizontal load, 0.28 N,
    is below its friction limit),
    when the forces are evaluated,
    then the payload sticks and anchors the rope: the tension is D e_x . e (e: the unit vector
    from the payload to the vehicle), the vehicle's acceleration is the anchored pendulum's,
    (D e_x - tension e) / M, perpendicular to the rope (to 1e-9), and the payload's is zero;
    and over 0.2 s of flight it stays put (horizontally exactly) while the vehicle swings on
    the rope."""
    z_q = math.sqrt(0.4 ** 2 - 0.3 ** 2)
    e = np.array([0.3, 0.0, z_q]) / 0.4
    sim = make_sim(wind=steady_wind(3.0, 0.0), initial={"position_enu_m": [0.3, 0.0, z_q]})
    sim.step(np.zeros(4), 1)  # the wind reaches the kernel's outputs
    thrust = np.full(4, M_KG * G / 4.0)
    sim.set_state(pos_enu_m=[0.3, 0.0, z_q], vel_enu_m_s=[0.0, 0.0, 0.0],
                  quat_wxyz=[1.0, 0.0, 0.0, 0.0], omega_flu_rad_s=[0.0, 0.0, 0.0],
                  thrust_n=thrust, payload_pos_enu_m=[0.0, 0.0, 0.0],
                  payload_vel_enu_m_s=[0.0, 0.0, 0.0])
    drag = 0.5 * RHO * CDA_H_M2 * 3.0 ** 2
    tension = drag * e[0]
    assert sim.aux[ly.A_TENSION] == pytest.approx(tension, rel=1e-9)
    a_ref = (np.array([drag, 0.0, 0.0]) - tension * e) / M_KG
    np.testing.assert_allclose(sim.aux[ly.A_ACCEL:ly.A_ACCEL + 3], a_ref, rtol=0, atol=1e-9)
    assert sim.aux[ly.A_PCONTACT] == 1.0

    u = thrust / sim.cfg.vehicle.max_thrust_n
    for _ in range(200):
        sim.step(u, 1)
        assert np.all(sim.X[ly.X_PPOS:ly.X_PPOS + 2] == 0.0)
        assert 0.0 <= sim.X[ly.X_PPOS + 2] < 1e-12  # (the rope's length projection: rounding)
        rope = np.linalg.norm(sim.X[ly.X_PPOS:ly.X_PPOS + 3] - sim.X[ly.X_POS:ly.X_POS + 3])
        assert abs(rope - 0.4) < 1e-12
    assert sim.X[ly.X_POS] > 0.3 + 1e-3  # it swung east on the rope


def test_sliding_vehicle_stops_where_kinetic_friction_says_and_then_sticks(make_sim):
    """Given the vehicle (payload detached, no air) on the ground moving at 1 m/s toward
    30 deg with the motors off,
    when 2 s pass,
    then it decelerates at mu_k g, stops after v0 / (mu_k g) = 0.255 s (within one step) at
    v0^2 / (2 mu_k g) = 0.1274 m (within v0 dt = 1 mm), along its initial direction, and from
    then on its velocity is exactly zero and it does not move (no creep, no chatter)."""
    sim = make_sim(payload={"attached": False}, environment={"air_density_kg_m3": 0.0})
    v0 = 1.0
    e = np.array([math.cos(math.radians(30.0)), math.sin(math.radians(30.0)), 0.0])
    sim.set_state(vel_enu_m_s=v0 * e)
    t_stop = None
    stopped_at = None
    for k in range(1, 2001):
        sim.step(np.zeros(4), 1)
        v = sim.X[ly.X_VEL:ly.X_VEL + 3]
        if t_stop is None:
            if np.all(v == 0.0):
                t_stop = sim.t_s
                stopped_at = sim.X[0:3].copy()
            else:  # decelerating at mu_k g along -e
                assert v @ e == pytest.approx(v0 - MU_K * G * sim.t_s, abs=1e-9)
        else:
            assert np.all(v == 0.0) and np.all(sim.X[0:3] == stopped_at), k
    assert t_stop == pytest.approx(v0 / (MU_K * G), abs=sim.dt_s)
    dist = v0 ** 2 / (2.0 * MU_K * G)
    assert np.linalg.norm(stopped_at) == pytest.approx(dist, abs=v0 * sim.dt_s)
    assert np.linalg.norm(np.cross(stopped_at, e)) < 1e-12


def test_take_off_in_wind_leaves_stick_cleanly(make_sim):
    """Given the vehicle and the payload resting on the ground in a steady 6.7 m/s wind toward
    +x (drag 2.2 N on the vehicle, held by static friction) and, from t = 0.5 s, a vertical
    PD on truth that climbs to 1 m (no horizontal control: the wind drifts the vehicle),
    when 4 s are flown with every physics step logged,
    then the vehicle stays exactly at x = 0 while mu_s N (N: the ground's normal force, which
    falls as the thrust rises) exceeds the drag, breaks away only once it does not, and drifts
    downwind once airborne; the payload stays exactly put until the rope comes taut and lifts
    it, at an angle, then hangs from the rope below the drifting vehicle; nothing goes below
    the ground and the rope never stretches."""
    sim = make_sim(wind=steady_wind(6.7))
    u_hover = hover_command(sim.cfg)
    drag_n = 0.5 * RHO * CDA_H_M2 * 6.7 ** 2

    def controller(t_s, _sensors):
        if t_s < 0.5:
            return np.zeros(4)
        z_ref = min(1.0, 0.5 * (t_s - 0.5))
        vz_ref = 0.0 if t_s > 2.5 else 0.5
        e = z_ref - sim.X[2]
        ed = vz_ref - sim.X[5]
        return np.full(4, min(1.0, max(0.0, u_hover * (1.0 + (6.0 * e + 4.0 * ed) / G))))

    log = run_closed_loop(sim, controller, 4.0, control_rate_hz=1000.0)
    assert log.error is None
    pos = log.pos_enu_m
    ppos = log.payload_pos_enu_m
    assert np.all(pos[:, 2] >= 0.0) and np.all(ppos[:, 2] >= 0.0)
    rope = np.linalg.norm(ppos - pos, axis=1)
    assert np.all(rope <= 0.4 + 1e-9)

    held = MU_S * log.aux[:, ly.A_NORMAL] > 1.01 * drag_n  # (1 %: N is sampled per step)
    i_free = np.nonzero(~held)[0][0]
    assert log.t_s[i_free] > 0.5  # the motors start at 0.5 s
    assert np.all(pos[:i_free, 0:2] == 0.0) and np.all(log.vel_enu_m_s[:i_free, 0:2] == 0.0)
    i_off = np.nonzero(pos[:, 2] > 0.0)[0][0]
    assert i_off >= i_free
    assert pos[i_off, 0] < 1e-3  # it slid less than a millimetre before it lifted off
    # downwind from then on (a = F / M = 1.2 m/s^2 at first)
    assert np.all(np.diff(pos[i_off:i_off + 200, 0]) > 0.0)
    assert pos[-1, 0] > 0.05

    i_lift = np.nonzero(ppos[:, 2] > 0.0)[0][0]
    assert i_lift > i_off
    assert np.all(ppos[:i_lift + 1, 0:2] == 0.0)  # held by static friction until lifted
    assert log.aux[i_lift, ly.A_TAUT] == 1.0
    assert pos[i_lift, 0] > 0.1  # the rope lifted it at an angle (> 14 deg)
    assert ppos[-1, 2] > 0.3 and ppos[-1, 0] > 0.05  # hanging below the drifting vehicle


def test_resting_vehicle_is_level_and_carries_its_weight_with_static_friction(make_sim):
    """Given the vehicle resting in a steady wind below the friction limit,
    when 1 s passes,
    then the sample-instant acceleration (IMU) is exactly zero horizontally and the ground
    carries M g: static friction is a force balance, not a slow slide."""
    sim = make_sim(wind=steady_wind(wind_for_drag(0.5 * MU_S * M_KG * G, CDA_H_M2)))
    sim.step(np.zeros(4), 1000)
    assert np.all(sim.aux[ly.A_ACCEL:ly.A_ACCEL + 3] == 0.0)
    assert sim.aux[ly.A_NORMAL] == pytest.approx(M_KG * G, rel=1e-9)
    assert sim.aux[ly.A_CONTACT] == 1.0 and sim.aux[ly.A_PCONTACT] == 1.0


def test_simulator_packs_the_coefficients():
    """The config's coefficients reach the kernel's parameter vector."""
    sim = Simulator(SimConfig().replace(environment={"ground_friction_static": 0.9,
                                                     "ground_friction_kinetic": 0.6}))
    assert (sim.P[ly.P_MU_STATIC], sim.P[ly.P_MU]) == (0.9, 0.6)
