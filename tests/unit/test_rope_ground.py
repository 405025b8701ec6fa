"""The unilateral rope (slack, re-tautening jerk, the beta = +-90 deg chart singularity) and the
ground plane (resting, take-off with the payload lifted off the floor, landing, drop).

Frames: README "Conventions" (world ENU z up). The ground is the plane z = 0 for both the
vehicle reference point and the payload.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from sitl import layout as ly
from sitl.runner import run_closed_loop
from sitl.simulation import euler_to_quat, hover_command

M_KG = 1.8
M_P_KG = 0.2
L_M = 0.4
G = 9.81
E_Z = np.array([0.0, 0.0, 1.0])


def rope_length(sim) -> float:
    return float(np.linalg.norm(sim.X[ly.X_PPOS:ly.X_PPOS + 3] - sim.X[ly.X_POS:ly.X_POS + 3]))


# --- slack rope -----------------------------------------------------------------------------


@pytest.mark.parametrize("how", ["closing velocity", "inverted thrust"])
def test_slack_rope_leaves_payload_ballistic(lab_config, make_sim, how):
    """Given the payload hanging at full rope length, no ground, no drag, and the vehicle driven
    toward it: either moving down at 1 m/s relative to the still payload with the motors off,
    or flying upside down with 4 x 6 N of thrust (accelerating down at g + 13.3 m/s^2),
    when 0.2 s are flown,
    then the rope is slack from the first step on: zero tension, the payload falls freely
    (its velocity is exactly -g t e_z) and the energy does not grow."""
    sim = make_sim(lab_config)
    if how == "closing velocity":
        u = np.zeros(4)
        sim.set_state(vel_enu_m_s=[0.0, 0.0, -1.0])
    else:
        u = np.full(4, 6.0 / sim.cfg.vehicle.max_thrust_n)
        sim.set_state(quat_wxyz=euler_to_quat(math.pi, 0.0, 0.0),
                      thrust_n=u * sim.cfg.vehicle.max_thrust_n)
    v1_0 = sim.X[20:23].copy()
    for k in range(1, 201):
        sim.step(u, 1)
        t = k * sim.dt_s
        tr = sim.truth()
        assert tr.rope_tension_n == 0.0, f"tension at step {k}"
        assert not tr.rope_taut
        assert np.allclose(tr.payload_vel_enu_m_s, v1_0 - G * t * E_Z, rtol=0.0, atol=1e-12)
        assert np.linalg.norm(tr.pos_enu_m - tr.payload_pos_enu_m) < L_M
    az = sim.truth().accel_enu_m_s2[2]
    if how == "inverted thrust":
        assert az < -G - 10.0  # the vehicle really goes down faster than g
    else:
        assert az == pytest.approx(-G, abs=1e-12)  # free fall: no rope force on it either


def test_slack_rope_closing_velocity_does_not_create_energy(lab_config, make_sim,
                                                            mechanical_energy):
    """Given the rope at full length with the vehicle moving down onto the payload at 1 m/s
    (no ground, no drag, motors off),
    when one step is taken,
    then no rope force acts: the energy is unchanged to rounding (a rope that is already
    shortening cannot pull)."""
    sim = make_sim(lab_config)
    sim.set_state(vel_enu_m_s=[0.0, 0.0, -1.0])
    assert sim.truth().rope_tension_n == 0.0
    e0 = mechanical_energy(sim)
    sim.step(np.zeros(4), 1)
    assert mechanical_energy(sim) == pytest.approx(e0, abs=1e-12)


def test_rope_jerk_conserves_momentum_and_never_adds_energy(lab_config, make_sim,
                                                            mechanical_energy, linear_momentum):
    """Given a slack rope (payload 0.2 m below the vehicle) and the payload thrown outward and
    sideways, no ground, no drag, motors off (gravity acts equally on both),
    when 1.5 s are flown (the rope jerks taut, then swings, slackens and jerks again),
    then at every step the total momentum is P0 - (M + m) g t e_z to 1e-9, the energy never
    grows, and the jerks really happened (energy lost, rope taut afterwards)."""
    sim = make_sim(lab_config)
    r = sim.X[0:3].copy()
    sim.set_state(payload_pos_enu_m=r + np.array([0.0, 0.0, -0.2]),
                  payload_vel_enu_m_s=[1.5, 0.8, -2.0])
    p0 = linear_momentum(sim)
    e_prev = mechanical_energy(sim)
    e0 = e_prev
    taut_steps = 0
    for k in range(1, 1501):
        sim.step(np.zeros(4), 1)
        t = k * sim.dt_s
        p = linear_momentum(sim)
        assert np.allclose(p, p0 - (M_KG + M_P_KG) * G * t * E_Z, rtol=0.0, atol=1e-9), k
        e = mechanical_energy(sim)
        assert e <= e_prev + 1e-9, f"energy grew by {e - e_prev} J at step {k}"
        assert rope_length(sim) <= L_M + 1e-9
        e_prev = e
        taut_steps += sim.truth().rope_taut
    assert e0 - e_prev > 0.05  # the inelastic jerk took energy out
    assert taut_steps > 100


# --- the beta = +-90 deg singularity of the (alpha, beta) chart --------------------------------


@pytest.mark.parametrize("start", ["loop over the top", "released horizontal"])
def test_swing_through_beta_90_deg(lab_config, make_sim, mechanical_energy, start):
    """Given the vehicle held fixed and the payload swinging in the x-z plane, either looping
    over the top (5 m/s at the bottom) or released from rest with the rope horizontal along +x,
    so that beta passes through +-90 deg where the (alpha, beta) mass matrix is singular,
    when 5 s are flown,
    then nothing blows up, the rope length stays L within 1e-9 m and the energy is conserved
    to 1e-8 of m g L (no drag, no ground)."""
    sim = make_sim(lab_config, sim={"vehicle_fixed": True})
    r = sim.X[0:3].copy()
    if start == "loop over the top":
        sim.set_state(payload_pos_enu_m=r - L_M * E_Z, payload_vel_enu_m_s=[5.0, 0.0, 0.0])
    else:
        sim.set_state(payload_pos_enu_m=r + np.array([L_M, 0.0, 0.0]),
                      payload_vel_enu_m_s=[0.0, 0.0, 0.0])
    e0 = mechanical_energy(sim)
    max_sin_beta = 0.0
    min_sin_beta = 0.0
    over_top = False
    for _ in range(5000):
        sim.step(np.zeros(4), 1)
        d = sim.X[17:20] - sim.X[0:3]
        assert np.all(np.isfinite(sim.X))
        assert abs(np.linalg.norm(d) - L_M) < 1e-9
        assert abs(mechanical_energy(sim) - e0) < 1e-8 * M_P_KG * G * L_M
        max_sin_beta = max(max_sin_beta, d[0] / L_M)
        min_sin_beta = min(min_sin_beta, d[0] / L_M)
        over_top |= bool(d[2] > 0.9 * L_M)
    assert max_sin_beta > math.sin(math.radians(89.0))
    assert min_sin_beta < -math.sin(math.radians(89.0))
    assert over_top == (start == "loop over the top")
    assert np.all(np.isfinite([sim.truth().alpha_rad, sim.truth().beta_rad]))


# --- ground ---------------------------------------------------------------------------------


def test_resting_on_ground_motors_off(make_sim):
    """Given the vehicle and the payload resting on the ground (default start) with the motors
    off and noise-free sensors,
    when 3 s pass,
    then the vehicle stays at z = 0 (no sinking, no bounce), the payload too, the ground
    carries the vehicle weight, and the accelerometer reads +g along body z."""
    sim = make_sim(sensors={"accel_noise_m_s2": 0.0, "accel_bias_m_s2": 0.0,
                            "accel_bias_walk_m_s2_sqrt_s": 0.0})
    for _ in range(300):
        s = sim.step_and_read(np.zeros(4), 10)
        assert 0.0 <= sim.X[2] < 1e-12 and 0.0 <= sim.X[19] < 1e-12
        assert abs(sim.X[5]) < 1e-12
        assert np.allclose(s[ly.S_ACC:ly.S_ACC + 3], [0.0, 0.0, G], rtol=0.0, atol=1e-9)
    tr = sim.truth()
    assert tr.on_ground and tr.payload_on_ground and not tr.rope_taut
    assert sim.aux[ly.A_NORMAL] == pytest.approx(M_KG * G, rel=1e-9)


def _vertical_pd(sim, z_ref_fn, kp=6.0, kd=4.0, off_after_s=None):
    """A vertical PD on truth (no attitude control needed: equal rotor commands keep the
    vehicle level), thrust scaled from the full-load hover command."""
    u_hover = hover_command(sim.cfg)

    def controller(t_s, _sensors):
        if off_after_s is not None and t_s >= off_after_s:
            return np.zeros(4)
        z_ref, vz_ref = z_ref_fn(t_s)
        e = z_ref - sim.X[2]
        ed = vz_ref - sim.X[5]
        return np.full(4, min(1.0, max(0.0, u_hover * (1.0 + (kp * e + kd * ed) / G))))
    return controller


def _smooth_step(t, t0, t1, z0, z1):
    """Cosine blend from z0 at t0 to z1 at t1; returns (z, dz/dt)."""
    if t <= t0:
        return z0, 0.0
    if t >= t1:
        return z1, 0.0
    s = (t - t0) / (t1 - t0)
    return (z0 + (z1 - z0) * 0.5 * (1.0 - math.cos(math.pi * s)),
            (z1 - z0) * 0.5 * math.pi * math.sin(math.pi * s) / (t1 - t0))


def test_take_off_lifts_payload_at_rope_length_and_landing_sets_it_down_first(make_sim):
    """Given the vehicle and the payload on the ground, and a vertical PD on truth that climbs
    to 1 m, holds, and descends to below the ground (motors off at the end),
    when the flight is run in sitl.runner.run_closed_loop with every physics step logged,
    then the payload stays on the ground until the vehicle reaches z ~ L = 0.4 m, then the
    rope goes taut and lifts it; on landing the payload touches down first (vehicle at z ~ L)
    and stays down, then the vehicle; nothing is ever below z = 0 (every physics step) and both
    end at rest on the ground."""
    sim = make_sim()

    def z_ref(t):
        if t < 5.0:
            return _smooth_step(t, 0.5, 3.5, 0.0, 1.0)
        return _smooth_step(t, 5.5, 8.5, 1.0, -0.5)

    log = run_closed_loop(sim, _vertical_pd(sim, z_ref, off_after_s=9.5), 11.0,
                          control_rate_hz=1000.0)
    assert log.error is None
    z = log.pos_enu_m[:, 2]
    z1 = log.payload_pos_enu_m[:, 2]
    t = log.t_s
    assert np.all(z >= 0.0) and np.all(z1 >= 0.0)

    lifted = np.nonzero(z1 > 0.0)[0]
    i_lift = lifted[0]
    assert np.all(z1[:i_lift] == 0.0)
    assert L_M - 1e-6 <= z[i_lift] < L_M + 0.01  # lift-off exactly when the rope comes taut
    assert log.aux[i_lift + 5, ly.A_TAUT] == 1.0
    hold = (t > 4.0) & (t < 5.5)
    assert np.all(np.abs(z[hold] - 1.0) < 0.05)
    assert np.all(np.abs(z1[hold] - (z[hold] - L_M)) < 1e-6)  # hanging straight below

    landing = t > 5.5
    i_pdown = np.nonzero(landing & (z1 == 0.0))[0][0]
    i_vdown = np.nonzero(landing & (z == 0.0))[0][0]
    assert t[i_pdown] < t[i_vdown] - 0.3
    assert z[i_pdown] == pytest.approx(L_M, abs=0.01)
    assert np.all(z1[i_pdown:] == 0.0)  # set down, not dragged up again
    # (right after touchdown the lagging motors may still lift it by a micron; once they are
    # off it stays down)
    assert np.all(z[t > 10.0] == 0.0)
    assert np.all(np.abs(log.vel_enu_m_s[-1]) < 1e-9)


def test_dropped_vehicle_comes_to_rest(make_sim):
    """Given the vehicle released from 0.3 m with the motors off, tilted by 8 deg of roll, and
    the payload on the ground below it,
    when 1.5 s pass,
    then it lands once (inelastic touchdown, no bounce: z stays exactly 0 after the first
    contact), nothing goes below the ground, and it ends at rest and level."""
    sim = make_sim(initial={"position_enu_m": [0.0, 0.0, 0.3]})
    sim.set_state(euler_rpy_rad=(math.radians(8.0), 0.0, 0.0))
    z = []
    for _ in range(1500):
        sim.step(np.zeros(4), 1)
        z.append(sim.X[2])
        assert sim.X[19] >= 0.0
    z = np.array(z)
    assert np.all(z >= 0.0)
    i_touch = np.nonzero(z == 0.0)[0][0]
    assert i_touch * sim.dt_s == pytest.approx(math.sqrt(2 * 0.3 / G), abs=2e-3)
    assert np.all(z[i_touch:] == 0.0)
    tr = sim.truth()
    assert np.all(np.abs(tr.vel_enu_m_s) < 1e-9)
    assert np.all(np.abs(tr.omega_flu_rad_s) < 1e-3)
    assert abs(tr.euler_rpy_rad[0]) < 1e-3 and abs(tr.euler_rpy_rad[1]) < 1e-3


@pytest.mark.parametrize("apz", [-G, -1e-3, -1.0000001e-9, -1e-9, -0.5e-9, -0.0, 0.0, 1e-12, 3.0,
                                 math.inf, -math.inf, math.nan])
@pytest.mark.parametrize("inv_m_p", [1.0 / M_P_KG, 1e-300, 0.0])
def test_the_payload_alone_on_the_ground_gets_the_lcps_normal_force_bit_for_bit(apz, inv_m_p):
    """Given the payload alone in contact with the ground under a slack rope (every take-off
    starts so), with its vertical acceleration without contact ``apz`` on either side of the
    solver's tolerance, zero of both signs, non-finite,
    when its normal force comes from the closed form instead of the contact LCP,
    then it is the LCP's to the bit, and the LCP gives no rope or vehicle force."""
    from sitl.dynamics import _contact_forces, _payload_ground_force

    F, Np, Nq = _contact_forces(inv_m_p, 1.0 / M_KG, 0.3, -0.2, -0.9, 0.1, -0.2, apz, 0.0, 0.0,
                                -G, 0.5, L_M, False, True, False, False, True, 0.6)
    assert F == 0.0 and Nq == 0.0
    closed = _payload_ground_force(apz, inv_m_p)
    assert np.float64(closed).tobytes() == np.float64(Np).tobytes()
