"""Analytic checks of the simulator core (MODEL.md section 2): energy, pendulum frequencies,
hover trim, direction of the rotor torques, the Cartesian rope kernel against the 5x5
(alpha, beta) Lagrangian of MODEL.md 2.1, and run-to-run determinism.

Frames and rotor numbering: README "Conventions" (world ENU z up, body FLU; motor 1 at -x
(rear), 2 at +x (front), 3 at +y (left), 4 at -y (right)).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from sitl import layout as ly
from sitl.dynamics import rhs
from sitl.params import SimConfig
from sitl.simulation import Simulator, euler_to_quat, hover_command

M_KG = 1.8
M_P_KG = 0.2
L_M = 0.4
G = 9.81
MT_N = 8.8


# --- helpers --------------------------------------------------------------------------------


def rope_unit(alpha: float, beta: float) -> np.ndarray:
    """n(alpha, beta) of MODEL.md section 1 (vehicle -> payload)."""
    sa, ca, sb, cb = math.sin(alpha), math.cos(alpha), math.sin(beta), math.cos(beta)
    return np.array([sb, sa * cb, -ca * cb])


def rope_partials(alpha: float, beta: float):
    """(dn/dalpha, dn/dbeta) and the second partials (n_aa, n_ab, n_bb)."""
    sa, ca, sb, cb = math.sin(alpha), math.cos(alpha), math.sin(beta), math.cos(beta)
    n_a = np.array([0.0, ca * cb, sa * cb])
    n_b = np.array([cb, -sa * sb, ca * sb])
    n_aa = np.array([0.0, -sa * cb, ca * cb])
    n_ab = np.array([0.0, -ca * sb, -sa * sb])
    n_bb = np.array([-sb, -sa * cb, ca * cb])
    return n_a, n_b, n_aa, n_ab, n_bb


def set_swing(sim: Simulator, alpha: float, beta: float, alpha_rate: float = 0.0,
              beta_rate: float = 0.0, vel_enu_m_s=(0.0, 0.0, 0.0)) -> None:
    """Put the payload on the taut rope at (alpha, beta) with the given angle rates, relative to
    the vehicle's current position and the vehicle velocity ``vel_enu_m_s``."""
    L = sim.cfg.payload.rope_length_m
    n_a, n_b, *_ = rope_partials(alpha, beta)
    r = sim.X[ly.X_POS:ly.X_POS + 3].copy()
    v = np.asarray(vel_enu_m_s, dtype=float)
    sim.set_state(vel_enu_m_s=v, payload_pos_enu_m=r + L * rope_unit(alpha, beta),
                  payload_vel_enu_m_s=v + L * (n_a * alpha_rate + n_b * beta_rate))


def hold_thrust(sim: Simulator, u: float) -> np.ndarray:
    """Motors at steady state for the command ``u`` on all four rotors; returns u (4,)."""
    u4 = np.full(4, u)
    sim.set_state(thrust_n=u4 * sim.cfg.vehicle.max_thrust_n)
    return u4


def zero_crossing_frequency(t: np.ndarray, s: np.ndarray) -> tuple[float, int]:
    """Angular frequency (rad/s) from the linearly interpolated zero crossings of ``s(t)``
    (one half period between consecutive crossings); returns (omega, number of crossings)."""
    idx = np.nonzero(np.signbit(s[:-1]) != np.signbit(s[1:]))[0]
    tc = t[idx] - s[idx] * (t[idx + 1] - t[idx]) / (s[idx + 1] - s[idx])
    return math.pi * (len(tc) - 1) / (tc[-1] - tc[0]), len(tc)


def record(sim: Simulator, u: np.ndarray, n_steps: int, fn) -> np.ndarray:
    """Step one physics step at a time and return ``fn(sim)`` after each step."""
    out = []
    for _ in range(n_steps):
        sim.step(u, 1)
        out.append(fn(sim))
    return np.array(out)


# --- defaults and trim ----------------------------------------------------------------------


def test_hover_trim_value():
    """Given the Table 1 defaults (M + m = 2 kg, Mt = 8.8 N),
    when the hover command is computed,
    then it is (M + m) g / (4 Mt) = 0.5574 (MODEL.md section 1, "What Table 1 implies")."""
    u = hover_command(SimConfig())
    assert u == pytest.approx((M_KG + M_P_KG) * G / (4.0 * MT_N), rel=1e-12)
    assert u == pytest.approx(0.5574, abs=1e-4)


def test_hover_trim_holds_position(make_sim):
    """Given the vehicle at 1 m with the payload hanging still, no wind, the motors at steady
    state for the trim command,
    when 5 s are flown with the command held,
    then neither body moves by more than 1 mm and the rope carries the payload weight."""
    sim = make_sim(initial={"position_enu_m": [0.3, -0.2, 1.0], "payload": "hanging"})
    u = hold_thrust(sim, hover_command(sim.cfg))
    r0 = sim.X[0:3].copy()
    p0 = sim.X[17:20].copy()
    traj = record(sim, u, 5000, lambda s: np.concatenate([s.X[0:3], s.X[17:20]]))
    assert np.max(np.abs(traj[:, 0:3] - r0)) < 1e-3
    assert np.max(np.abs(traj[:, 3:6] - p0)) < 1e-3
    assert sim.truth().rope_tension_n == pytest.approx(M_P_KG * G, rel=1e-9)
    assert np.allclose(sim.truth().euler_rpy_rad, 0.0, atol=1e-12)


# --- energy ---------------------------------------------------------------------------------


def test_energy_conserved_free_fall_with_swinging_payload(lab_config, make_sim,
                                                          mechanical_energy):
    """Given no ground, no drag, motors off, the vehicle free and the payload swinging on the
    taut rope (0.3 rad off the vertical, 1.2 and -0.7 rad/s),
    when 10 s are integrated at 1 kHz (the pair falls 490 m),
    then the total mechanical energy drifts by less than 1e-8 of the swing energy scale
    (kinetic energy of the swing + m g L), the internal kinetic energy of the rope (constant in
    free fall: a free rigid dumbbell) by less than 1e-8 relative, and the rope keeps its length."""
    sim = make_sim(lab_config)
    set_swing(sim, 0.3, 0.0, alpha_rate=1.2, beta_rate=-0.7)
    u = np.zeros(4)
    mu = M_KG * M_P_KG / (M_KG + M_P_KG)

    def probe(s):
        d = s.X[17:20] - s.X[0:3]
        dd = s.X[20:23] - s.X[3:6]
        return mechanical_energy(s), 0.5 * mu * float(dd @ dd), float(np.linalg.norm(d))

    e0, k0, _ = probe(sim)
    scale = k0 + M_P_KG * G * L_M
    out = record(sim, u, 10_000, probe)
    assert sim.X[2] < -480.0  # it really fell
    assert np.max(np.abs(out[:, 0] - e0)) / scale < 1e-8
    assert np.max(np.abs(out[:, 1] - k0)) / k0 < 1e-8
    assert np.max(np.abs(out[:, 2] - L_M)) < 1e-9
    assert sim.truth().rope_taut


def test_energy_minus_thrust_work_conserved_at_constant_thrust(lab_config, make_sim,
                                                              mechanical_energy):
    """Given no ground, no drag, constant vertical thrust U = (M + m) g e_z (motors at steady
    state, command held) and the payload swinging on the taut rope,
    when 10 s are integrated at 1 kHz,
    then E - U . r (the energy minus the work of the constant thrust) drifts by less than 1e-8
    of the swing energy scale and the attitude stays level."""
    sim = make_sim(lab_config)
    u = hold_thrust(sim, hover_command(sim.cfg))
    set_swing(sim, -0.25, 0.3, alpha_rate=0.8, beta_rate=0.5)
    uz = float(np.sum(sim.X[13:17]))
    assert uz == pytest.approx((M_KG + M_P_KG) * G, rel=1e-12)

    def invariant(s):
        return mechanical_energy(s) - uz * float(s.X[2])

    c0 = invariant(sim)
    d = sim.X[20:23] - sim.X[3:6]
    scale = 0.5 * M_P_KG * float(d @ d) + M_P_KG * G * L_M
    out = record(sim, u, 10_000, invariant)
    assert np.max(np.abs(out - c0)) / scale < 1e-8
    assert np.allclose(sim.X[10:13], 0.0, atol=1e-12)
    assert sim.truth().rope_taut


# --- pendulum -------------------------------------------------------------------------------


@pytest.mark.parametrize("plane", ["alpha (y swing)", "beta (x swing)"])
def test_pendulum_frequency_vehicle_fixed(lab_config, make_sim, plane):
    """Given the vehicle held fixed on the test stand and the payload released from rest at
    theta0 = 0.01 rad,
    when about 10 periods are flown,
    then the frequency from the interpolated zero crossings is sqrt(g/L) within 1e-4 relative,
    and within 1e-8 of the finite-amplitude value sqrt(g/L) (1 - theta0^2/16)."""
    theta0 = 0.01
    sim = make_sim(lab_config, sim={"vehicle_fixed": True})
    axis = 1 if plane.startswith("alpha") else 0
    if axis == 1:
        set_swing(sim, theta0, 0.0)
    else:
        set_swing(sim, 0.0, theta0)
    r0 = sim.X[0:3].copy()
    n = 13_000
    s = record(sim, np.zeros(4), n, lambda sm: sm.X[17 + axis] - sm.X[axis])
    t = np.arange(1, n + 1) * sim.dt_s
    omega, n_cross = zero_crossing_frequency(t, s)
    omega0 = math.sqrt(G / L_M)
    assert n_cross >= 20
    assert abs(omega / omega0 - 1.0) < 1e-4
    assert abs(omega / (omega0 * (1.0 - theta0 ** 2 / 16.0)) - 1.0) < 1e-8
    assert np.array_equal(sim.X[0:3], r0)  # the stand really holds the vehicle


@pytest.mark.parametrize("plane", ["alpha (y swing)", "beta (x swing)"])
def test_pendulum_frequency_vehicle_free_constant_thrust(lab_config, make_sim, plane):
    """Given the vehicle free with constant vertical thrust (M + m) g and the payload released
    from rest at theta0 = 0.01 rad,
    when about 10 periods are flown,
    then the swing frequency is sqrt(g (M + m) / (M L)) within 1e-4 relative (1e-8 with the
    finite-amplitude factor), and the vehicle swings against the payload about a fixed centre
    of mass."""
    theta0 = 0.01
    sim = make_sim(lab_config)
    u = hold_thrust(sim, hover_command(sim.cfg))
    axis = 1 if plane.startswith("alpha") else 0
    if axis == 1:
        set_swing(sim, theta0, 0.0)
    else:
        set_swing(sim, 0.0, theta0)
    cm0 = (M_KG * sim.X[0:3] + M_P_KG * sim.X[17:20]) / (M_KG + M_P_KG)
    n = 12_500
    out = record(sim, u, n, lambda sm: np.concatenate(
        [[sm.X[17 + axis] - sm.X[axis], sm.X[axis]], sm.X[0:3], sm.X[17:20]]))
    t = np.arange(1, n + 1) * sim.dt_s
    omega, n_cross = zero_crossing_frequency(t, out[:, 0])
    omega0 = math.sqrt(G * (M_KG + M_P_KG) / (M_KG * L_M))
    assert n_cross >= 20
    assert abs(omega / omega0 - 1.0) < 1e-4
    assert abs(omega / (omega0 * (1.0 - theta0 ** 2 / 16.0)) - 1.0) < 1e-8
    # the vehicle moves opposite to the payload, the centre of mass stays put
    assert np.corrcoef(out[:, 0], out[:, 1])[0, 1] < -0.99
    cm = (M_KG * out[:, 2:5] + M_P_KG * out[:, 5:8]) / (M_KG + M_P_KG)
    assert np.max(np.abs(cm - cm0)) < 1e-9


# --- direction tests -------------------------------------------------------------------------


def _direction_run(make_sim, attached: bool, du: np.ndarray, duration_s: float = 0.3):
    sim = make_sim(initial={"position_enu_m": [0.0, 0.0, 2.0], "payload": "hanging"},
                   payload={"attached": attached})
    u = hold_thrust(sim, hover_command(sim.cfg))
    sim.step(u + du, int(round(duration_s / sim.dt_s)))
    return sim.truth()


@pytest.mark.parametrize("attached", [False, True], ids=["no payload", "payload hanging"])
class TestDirections:
    """Single-motor changes from hover, the paper's senses (MODEL.md section 1).

    The rope is tied to the vehicle's reference point (centre of mass), so the payload exerts
    no torque and the attitude senses must be the same with and without it: both are run
    (with the matching hover trim), the detached case being the clean reference."""

    def test_raising_motor_3_rolls_right_side_down(self, make_sim, attached):
        """Given hover, when motor 3 (+y, left) is raised by 0.05 for 0.3 s,
        then the roll rate and roll angle are positive (rotation about +x: the left side rises,
        the right side goes down), the reaction torque of motor 3 yaws the vehicle clockwise
        (negative; eq. 21), pitch stays small (only the gyroscopic coupling of roll and yaw
        rates with Ixx != Izz), and the tilted thrust starts to push the vehicle toward -y."""
        tr = _direction_run(make_sim, attached, np.array([0.0, 0.0, 0.05, 0.0]))
        roll, pitch, yaw = tr.euler_rpy_rad
        assert tr.omega_flu_rad_s[0] > 0.1 and roll > 0.01
        assert tr.omega_flu_rad_s[2] < 0.0 and -0.5 * roll < yaw < 0.0
        assert abs(pitch) < 0.05 * roll
        assert tr.vel_enu_m_s[1] < 0.0

    def test_raising_motor_1_pitches_nose_down(self, make_sim, attached):
        """Given hover, when motor 1 (-x, rear) is raised by 0.05 for 0.3 s,
        then pitch rate and pitch are positive (nose down), the reaction torque of motor 1 yaws
        the vehicle counter-clockwise (positive), roll stays small (gyroscopic coupling only),
        and the tilted thrust starts to push the vehicle forward (+x)."""
        tr = _direction_run(make_sim, attached, np.array([0.05, 0.0, 0.0, 0.0]))
        roll, pitch, yaw = tr.euler_rpy_rad
        assert tr.omega_flu_rad_s[1] > 0.1 and pitch > 0.01
        assert tr.omega_flu_rad_s[2] > 0.0 and 0.0 < yaw < 0.5 * pitch
        assert abs(roll) < 0.05 * pitch
        assert tr.vel_enu_m_s[0] > 0.0

    def test_motors_1_2_up_3_4_down_yaws_counter_clockwise(self, make_sim, attached):
        """Given hover, when motors 1 and 2 are raised and 3 and 4 lowered by 0.05 (total
        thrust unchanged) for 0.3 s,
        then the yaw rate and yaw are positive (counter-clockwise seen from above), roll and
        pitch stay zero and the height does not change."""
        tr = _direction_run(make_sim, attached, np.array([0.05, 0.05, -0.05, -0.05]))
        roll, pitch, yaw = tr.euler_rpy_rad
        assert tr.omega_flu_rad_s[2] > 0.01 and yaw > 1e-3
        assert abs(roll) < 1e-9 and abs(pitch) < 1e-9
        assert abs(tr.pos_enu_m[2] - 2.0) < 1e-9

    def test_all_motors_up_climbs(self, make_sim, attached):
        """Given hover, when all four motors are raised by 0.05 for 0.3 s,
        then the vehicle climbs (upward velocity and height gain) with the attitude level."""
        tr = _direction_run(make_sim, attached, np.full(4, 0.05))
        assert tr.vel_enu_m_s[2] > 0.05 and tr.pos_enu_m[2] > 2.005
        assert np.allclose(tr.euler_rpy_rad, 0.0, atol=1e-12)
        assert np.allclose(tr.vel_enu_m_s[0:2], 0.0, atol=1e-12)


# --- the Cartesian kernel against the 5x5 Lagrangian of MODEL.md 2.1 -----------------------


def lagrangian_accel(q, qd, U, Fq, Fp, M, m, L, g):
    """Solve M(q) q'' = rhs(q, q') of MODEL.md 2.1 for q = (X, Y, Z, alpha, beta)."""
    a, b = q[3], q[4]
    ad, bd = qd[3], qd[4]
    sa, ca, sb, cb = math.sin(a), math.cos(a), math.sin(b), math.cos(b)
    Mq = np.array([
        [M + m, 0.0, 0.0, 0.0, m * L * cb],
        [0.0, M + m, 0.0, m * L * ca * cb, -m * L * sa * sb],
        [0.0, 0.0, M + m, m * L * sa * cb, m * L * ca * sb],
        [0.0, m * L * ca * cb, m * L * sa * cb, m * L * L * cb * cb, 0.0],
        [m * L * cb, -m * L * sa * sb, m * L * ca * sb, 0.0, m * L * L],
    ])
    rhs_q = np.array([
        U[0] + Fq[0] + Fp[0] + m * L * bd ** 2 * sb,
        U[1] + Fq[1] + Fp[1] + m * L * (ad ** 2 * sa * cb + bd ** 2 * sa * cb
                                        + 2.0 * ad * bd * ca * sb),
        U[2] + Fq[2] + Fp[2] - (M + m) * g - m * L * (ad ** 2 * ca * cb + bd ** 2 * ca * cb
                                                      - 2.0 * ad * bd * sa * sb),
        L * cb * (Fp[1] * ca + Fp[2] * sa) + 2.0 * m * L * L * sb * cb * ad * bd
        - m * g * L * sa * cb,
        L * (Fp[0] * cb - Fp[1] * sa * sb + Fp[2] * ca * sb) - m * L * L * sb * cb * ad ** 2
        - m * g * L * ca * sb,
    ])
    return np.linalg.solve(Mq, rhs_q)


def rotation_zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R_world_from_body = Rz(yaw) Ry(pitch) Rx(roll) (paper eq. 1)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


def test_kernel_matches_lagrangian_mass_matrix_solve():
    """Given 50 random taut-rope states (|beta| < 1.2, random swing rates, random attitude and
    rotor thrusts, random wind with drag on both bodies: the drag forces are recomputed here
    from MODEL.md 2.4 and the body-axis drag areas),
    when the kernel's Cartesian accelerations (sitl.dynamics.rhs) are mapped to
    (X'', Y'', Z'', alpha'', beta'') and compared with the solve of the 5x5 mass-matrix system
    of MODEL.md 2.1,
    then they agree to 1e-9, the kernel's rope tension equals the closed form of MODEL.md 2.1
    and the tension implied by the 5x5 solution, and the acceleration along the rope satisfies
    the length constraint."""
    rng = np.random.default_rng(20240601)
    cfg = SimConfig().replace(environment={"ground": False},
                              initial={"position_enu_m": [0.0, 0.0, 10.0], "payload": "hanging"})
    sim = Simulator(cfg)
    P = sim.P.copy()
    M, m, L, g = P[ly.P_MASS], P[ly.P_PMASS], P[ly.P_ROPE], P[ly.P_G]
    rho, cda_h, cda_v, cda_p = P[ly.P_RHO], P[ly.P_CDA_H], P[ly.P_CDA_V], P[ly.P_CDA_P]
    assert rho > 0.0 and cda_h > 0.0 and cda_v > 0.0 and cda_p > 0.0
    checked = 0
    worst_acc = 0.0
    worst_f = 0.0
    while checked < 50:
        alpha = rng.uniform(-1.4, 1.4)
        beta = rng.uniform(-1.2, 1.2)
        ad, bd = rng.uniform(-3.0, 3.0, 2)
        roll, pitch = rng.uniform(-0.6, 0.6, 2)
        yaw = rng.uniform(-math.pi, math.pi)
        thrusts = rng.uniform(1.0, 8.8, 4)
        wind = rng.uniform(-8.0, 8.0, 3)
        r = rng.uniform(-5.0, 5.0, 3) + np.array([0.0, 0.0, 10.0])
        v = rng.uniform(-3.0, 3.0, 3)
        n = rope_unit(alpha, beta)
        n_a, n_b, n_aa, n_ab, n_bb = rope_partials(alpha, beta)
        r1 = r + L * n
        v1 = v + L * (n_a * ad + n_b * bd)

        R = rotation_zyx(roll, pitch, yaw)
        U = R[:, 2] * thrusts.sum()
        vrel = wind - v
        fb = 0.5 * rho * np.linalg.norm(vrel) * np.array([cda_h, cda_h, cda_v]) * (R.T @ vrel)
        Fq = R @ fb
        vrel_p = wind - v1
        Fp = 0.5 * rho * cda_p * np.linalg.norm(vrel_p) * vrel_p
        ndot2 = bd ** 2 + math.cos(beta) ** 2 * ad ** 2
        F_closed = (m * M / (M + m)) * (L * ndot2 - n @ (U + Fq) / M + n @ Fp / m)
        if F_closed <= 0.05:
            continue  # slack: the rigid-rope model does not apply

        X = np.zeros(ly.N_STATE)
        X[0:3], X[3:6] = r, v
        X[6:10] = euler_to_quat(roll, pitch, yaw)
        X[10:13] = rng.uniform(-1.0, 1.0, 3)
        X[13:17] = thrusts
        X[17:20], X[20:23] = r1, v1
        dX = np.zeros(ly.N_DYN)
        aux = np.zeros(ly.N_AUX)
        rhs(X, P, np.full(4, 0.5), wind, True, dX, aux, True)

        # kernel (Cartesian) -> generalised accelerations
        acc_q = dX[3:6]
        dd_rel = (dX[20:23] - dX[3:6]) / L - (n_aa * ad ** 2 + 2.0 * n_ab * ad * bd
                                               + n_bb * bd ** 2)
        alpha_dd = (n_a @ dd_rel) / math.cos(beta) ** 2
        beta_dd = n_b @ dd_rel
        kernel_qdd = np.array([*acc_q, alpha_dd, beta_dd])

        ref_qdd = lagrangian_accel(np.array([*r, alpha, beta]), np.array([*v, ad, bd]),
                                   U, Fq, Fp, M, m, L, g)
        scale = max(1.0, float(np.max(np.abs(ref_qdd))))
        worst_acc = max(worst_acc, float(np.max(np.abs(kernel_qdd - ref_qdd))) / scale)
        # rope constraint: no stretching along n (d'' . n = -L |n'|^2)
        assert (dd_rel @ n) == pytest.approx(0.0, abs=1e-9 * scale)

        # tension implied by the 5x5 solution: payload: m r1'' = Fp - m g e_z - F n
        a1_ref = ref_qdd[0:3] + L * (n_a * ref_qdd[3] + n_b * ref_qdd[4] + n_aa * ad ** 2
                                     + 2.0 * n_ab * ad * bd + n_bb * bd ** 2)
        F_ref = float(n @ (Fp - m * g * np.array([0.0, 0.0, 1.0]) - m * a1_ref))
        worst_f = max(worst_f, abs(aux[ly.A_TENSION] - F_closed) / max(1.0, F_closed),
                      abs(F_ref - F_closed) / max(1.0, F_closed))
        assert aux[ly.A_TAUT] == 1.0
        checked += 1
    assert worst_acc < 1e-9
    assert worst_f < 1e-9


# --- determinism -----------------------------------------------------------------------------


def _windy_flight(seed: int, fast_path: bool = True):
    cfg = SimConfig().replace(
        sim={"seed": seed},
        wind={"mean_speed_m_s": 4.4, "onset_s": 0.0, "turbulence": True},
        initial={"position_enu_m": [0.0, 0.0, 1.0], "payload": "hanging"})
    sim = Simulator(cfg)
    u = hold_thrust(sim, hover_command(cfg))
    frames = []
    winds = []
    for _ in range(500):  # 2 s at 250 Hz
        if fast_path:
            s = sim.step_and_read(u, 4)
        else:
            sim.step(u, 4)
            s = sim.read_sensor_array()
        frames.append(s.copy())
        winds.append(sim.aux[ly.A_WIND:ly.A_WIND + 3].copy())
    return sim, np.array(frames), np.array(winds)


def test_same_seed_is_bit_identical_and_seed_changes_turbulence():
    """Given two simulators with the same seed flying the same 2 s hover segment in a 4.4 m/s
    turbulent wind (wind on from t = 0), and one with another seed,
    when their truth and sensor frames are compared,
    then the same seed gives bit-identical states, auxiliary outputs and sensor frames (also
    when stepping and reading separately instead of through step_and_read), and another seed
    gives a different turbulence history."""
    a, fa, wa = _windy_flight(7)
    b, fb, wb = _windy_flight(7)
    c, fc, wc = _windy_flight(7, fast_path=False)
    d, fd, wd = _windy_flight(8)
    for other, f_o, w_o in ((b, fb, wb), (c, fc, wc)):
        assert np.array_equal(a.X, other.X)
        assert np.array_equal(a.aux, other.aux)
        assert np.array_equal(fa, f_o)
        assert np.array_equal(wa, w_o)
    ta, tb = a.truth(), b.truth()
    assert np.array_equal(ta.pos_enu_m, tb.pos_enu_m)
    assert np.array_equal(ta.payload_pos_enu_m, tb.payload_pos_enu_m)
    # the wind really blew and was turbulent
    assert np.linalg.norm(wa[-1]) > 1.0
    assert np.std(wa[:, 2]) > 0.05
    # another seed: another turbulence realisation
    assert np.max(np.abs(wa - wd)) > 0.1
    assert not np.array_equal(a.X, d.X)


# --- truth outputs and wind direction ---------------------------------------------------------


def test_truth_reports_swing_angles_and_rates(lab_config, make_sim):
    """Given the payload put on the taut rope at alpha = 0.4, beta = -0.3 rad with rates 1.1 and
    -0.6 rad/s (vehicle moving at (0.5, -0.2, 0.1) m/s),
    when the truth is read,
    then it reports those angles and rates, the total swing arccos(cos a cos b), and a taut rope
    carrying tension."""
    sim = make_sim(lab_config)
    set_swing(sim, 0.4, -0.3, alpha_rate=1.1, beta_rate=-0.6, vel_enu_m_s=(0.5, -0.2, 0.1))
    tr = sim.truth()
    assert tr.alpha_rad == pytest.approx(0.4, abs=1e-12)
    assert tr.beta_rad == pytest.approx(-0.3, abs=1e-12)
    assert tr.alpha_rate_rad_s == pytest.approx(1.1, abs=1e-12)
    assert tr.beta_rate_rad_s == pytest.approx(-0.6, abs=1e-12)
    assert tr.swing_rad == pytest.approx(math.acos(math.cos(0.4) * math.cos(-0.3)), abs=1e-12)
    assert tr.rope_taut and tr.rope_tension_n > 0.0


def test_gust_pushes_vehicle_downwind(make_sim):
    """Given the vehicle hovering at 1 m with the payload hanging, motors at the trim command,
    when a 3 m/s 1-cos gust blowing toward +y (90 deg) is triggered,
    then during the gust the wind at the vehicle points along +y, the vehicle drifts toward +y
    (not along x), the payload follows, and the payload trails on the upwind side (alpha < 0):
    the vehicle catches more drag per unit mass (0.08 m^2 / 1.8 kg against 0.005 m^2 / 0.2 kg),
    so it leads."""
    sim = make_sim(initial={"position_enu_m": [0.0, 0.0, 1.0], "payload": "hanging"})
    u = hold_thrust(sim, hover_command(sim.cfg))
    sim.trigger_gust(peak_m_s=3.0, direction_to_deg=90.0, rise_s=0.3, hold_s=1.0)
    sim.step(u, 500)
    tr = sim.truth()
    assert tr.wind_enu_m_s[1] == pytest.approx(3.0, abs=1e-9)
    assert abs(tr.wind_enu_m_s[0]) < 1e-9
    assert tr.vel_enu_m_s[1] > 0.05 and abs(tr.vel_enu_m_s[0]) < 1e-9
    assert tr.pos_enu_m[1] > 0.0
    assert tr.payload_vel_enu_m_s[1] > 0.0
    assert -0.05 < tr.alpha_rad < -0.002


def test_step_and_read_takes_any_4_commands_as_a_float64_array(make_sim):
    """Given identical simulators hovering with the payload hanging,
    when one steps with a plain float64 array of the command and the others with the same
    command as a list, a strided view and a non-native byte order (each converted to a
    contiguous float64 array of 4 before the kernel), and one more with float32 commands,
    then every sensor array and state equals that of the plain run bit for bit (the float32 one
    that of its commands rounded to float32 and passed as float64); commands of 3 or 5 entries
    or of shape (1, 4) are refused with ValueError and leave the state as it was."""
    def sim_at_hover():
        sim = make_sim(initial={"position_enu_m": [0.0, 0.0, 1.0], "payload": "hanging"})
        return sim, hold_thrust(sim, hover_command(sim.cfg)) + np.array([0.01, -0.01, 0.02, 0.0])

    ref, u = sim_at_hover()
    same = [u.tolist(), np.repeat(u, 2)[::2], u.astype(">f8")]
    sims = [sim_at_hover()[0] for _ in same]
    f32, _ = sim_at_hover()
    ref32, _ = sim_at_hover()
    u32 = u.astype(np.float32)
    for _ in range(50):
        s_ref = ref.step_and_read(u, 4).copy()
        for sim, x in zip(sims, same, strict=True):
            assert np.array_equal(sim.step_and_read(x, 4), s_ref)
        assert np.array_equal(f32.step_and_read(u32, 4),
                              ref32.step_and_read(u32.astype(np.float64), 4))
    for sim in sims:
        assert np.array_equal(sim.X, ref.X)
    assert np.array_equal(f32.X, ref32.X)
    X = ref.X.copy()
    for bad in (u[:3], np.append(u, 0.5), u.reshape(1, 4)):
        with pytest.raises(ValueError):
            ref.step_and_read(bad, 4)
        assert np.array_equal(ref.X, X)
