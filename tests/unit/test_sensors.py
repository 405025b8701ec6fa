"""Sensor models (sitl.sensors, read through sitl.simulation.Simulator): IMU specific force,
magnetometer, barometer, motion capture latency and the swing angles from the mocap markers,
and the handling of a non-finite motor command.

Frames: README "Conventions" (world ENU z up, body FLU).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from sitl import layout as ly
from sitl.params import SimConfig
from sitl.simulation import SimulationError, Simulator, euler_to_quat, hover_command

G = 9.81
L_M = 0.4


def test_accelerometer_at_rest_reads_plus_g(make_sim):
    """Given the vehicle resting on the ground with the motors off (default sensor noise and a
    random initial bias),
    when 4000 IMU frames are read (one per physics step, 4 s),
    then the mean specific force is +g along body z and 0 along x, y within the noise
    (5 sigma of bias, bias walk and white noise averaged), and the mean gyro rate is 0 within
    the same kind of bound."""
    sim = make_sim(sim={"seed": 3})
    s = sim.cfg.sensors
    acc, gyr = [], []
    for _ in range(4000):
        f = sim.step_and_read(np.zeros(4), 1)
        acc.append(f[ly.S_ACC:ly.S_ACC + 3].copy())
        gyr.append(f[ly.S_GYRO:ly.S_GYRO + 3].copy())
    acc, gyr = np.array(acc), np.array(gyr)
    n, t = len(acc), 4.0
    tol_a = 5.0 * math.sqrt(s.accel_bias_m_s2 ** 2 + s.accel_bias_walk_m_s2_sqrt_s ** 2 * t
                            + s.accel_noise_m_s2 ** 2 / n)
    tol_g = 5.0 * math.sqrt(s.gyro_bias_rad_s ** 2 + s.gyro_bias_walk_rad_s_sqrt_s ** 2 * t
                            + s.gyro_noise_rad_s ** 2 / n)
    assert np.allclose(acc.mean(axis=0), [0.0, 0.0, G], rtol=0.0, atol=tol_a)
    assert np.allclose(gyr.mean(axis=0), 0.0, rtol=0.0, atol=tol_g)
    # the white noise is there with the configured size
    assert np.std(acc[:, 2]) == pytest.approx(s.accel_noise_m_s2, rel=0.1)


def test_accelerometer_without_bias_is_unbiased_and_zero_in_free_fall(make_sim, lab_config):
    """Given the IMU bias switched off, (a) the vehicle at rest on the ground and (b) the
    vehicle falling freely with a slack rope (no ground, no drag, motors off),
    when 2000 frames are read,
    then (a) the mean reads (0, 0, +g) within 5 sigma / sqrt(n) of the white noise, and
    (b) the accelerometer reads 0 (free fall has no specific force)."""
    no_bias = {"accel_bias_m_s2": 0.0, "accel_bias_walk_m_s2_sqrt_s": 0.0}
    for case in ("rest", "free fall"):
        if case == "rest":
            sim = make_sim(sensors=no_bias)
        else:
            sim = make_sim(lab_config, sensors=no_bias)
            sim.set_state(payload_pos_enu_m=sim.X[0:3] - [0.0, 0.0, 0.3])
        acc = np.array([sim.step_and_read(np.zeros(4), 1)[ly.S_ACC:ly.S_ACC + 3].copy()
                        for _ in range(2000)])
        want = [0.0, 0.0, G] if case == "rest" else [0.0, 0.0, 0.0]
        tol = 5.0 * sim.cfg.sensors.accel_noise_m_s2 / math.sqrt(len(acc))
        assert np.allclose(acc.mean(axis=0), want, rtol=0.0, atol=tol), case


def test_magnetometer_turns_with_yaw(make_sim):
    """Given noise-free sensors and the vehicle on the ground yawed by +90 deg (nose toward
    world +y, north),
    when the magnetometer is read,
    then body x sees the north component, body y the west (= -east) component and body z the
    up component of the configured world field."""
    sim = make_sim(sensors={"mag_noise_gauss": 0.0},
                   environment={"mag_east_gauss": 0.05, "mag_north_gauss": 0.21,
                                "mag_up_gauss": -0.43})
    sim.set_state(quat_wxyz=euler_to_quat(0.0, 0.0, math.pi / 2))
    mag = sim.sensors().mag_flu_gauss
    assert np.allclose(mag, [0.21, -0.05, -0.43], atol=1e-12)


@pytest.mark.parametrize("latency_s, rate_hz", [(0.005, 100.0), (0.012, 100.0), (0.0, 250.0)])
def test_mocap_sample_lags_by_latency_on_mocap_grid(make_sim, lab_config, latency_s, rate_hz):
    """Given a vehicle falling from 2 m/s down (no ground, motors off, so its position changes
    by 2 mm or more per physics step),
    mocap at ``rate_hz`` with ``latency_s``,
    when the sensors are read after every physics step for 0.5 s,
    then the delivered sample is the newest one on the mocap grid (t = k / rate) that is at
    least the latency old (lag in [latency, latency + 1/rate)), none before the first one is
    due, and its position is the truth of that sample instant within the mocap noise (not
    the truth of the read instant)."""
    sim = make_sim(lab_config, sensors={"mocap_latency_s": latency_s, "mocap_rate_hz": rate_hz},
                   sim={"seed": 11})
    sim.set_state(vel_enu_m_s=[0.0, 0.0, -2.0], payload_vel_enu_m_s=[0.0, 0.0, -2.0])
    period = 1.0 / rate_hz
    noise = sim.cfg.sensors.mocap_pos_noise_m
    truth_z = {0: float(sim.X[2])}
    errs = []
    for k in range(1, 501):
        f = sim.step_and_read(np.zeros(4), 1)
        t = k * sim.dt_s
        truth_z[k] = float(sim.X[2])
        want = math.floor((t - latency_s) / period + 1e-9) * period
        if want < period - 1e-12:  # no sample taken and delivered yet
            assert f[ly.S_MOC_T] == -1.0
            continue
        assert f[ly.S_MOC_T] == pytest.approx(want, abs=1e-12)
        lag = t - f[ly.S_MOC_T]
        assert latency_s - 1e-12 <= lag < latency_s + period - 1e-12
        k_sample = int(round(f[ly.S_MOC_T] / sim.dt_s))
        errs.append(f[ly.S_MOC_POS + 2] - truth_z[k_sample])
        if lag > 0.002:
            # the vehicle moved by more than the noise since: the sample is really old
            assert abs(f[ly.S_MOC_POS + 2] - truth_z[k]) > 5.0 * noise
    errs = np.array(errs)
    assert np.max(np.abs(errs)) < 5.0 * noise
    assert np.std(errs) == pytest.approx(noise, rel=0.3)


def test_swing_angles_from_mocap_match_truth(make_sim, lab_config):
    """Given the vehicle held fixed and the payload swinging in both alpha and beta (0.25 and
    -0.15 rad), zero mocap latency,
    when the sensors are read at the mocap rate for 3 s,
    then the swing angles computed from the two noisy markers match the truth within 5 sigma
    of the marker noise (sqrt(sigma_vehicle^2 + sigma_payload^2) / L) with zero mean error."""
    sim = make_sim(lab_config, sim={"vehicle_fixed": True, "seed": 5},
                   sensors={"mocap_latency_s": 0.0})
    a0, b0 = 0.25, -0.15
    n = np.array([math.sin(b0), math.sin(a0) * math.cos(b0), -math.cos(a0) * math.cos(b0)])
    sim.set_state(payload_pos_enu_m=sim.X[0:3] + L_M * n)
    s = sim.cfg.sensors
    sigma = math.hypot(s.mocap_pos_noise_m, s.payload_pos_noise_m) / L_M
    every = int(round(sim.cfg.sim.physics_rate_hz / s.mocap_rate_hz))
    da, db = [], []
    for _ in range(300):
        f = sim.step_and_read(np.zeros(4), every)
        tr = sim.truth()
        assert f[ly.S_MOC_T] == pytest.approx(tr.t_s, abs=1e-12)
        da.append(f[ly.S_ALPHA] - tr.alpha_rad)
        db.append(f[ly.S_BETA] - tr.beta_rad)
    da, db = np.array(da), np.array(db)
    assert np.max(np.abs(da)) < 5.0 * sigma / math.cos(b0) and np.max(np.abs(db)) < 5.0 * sigma
    assert abs(da.mean()) < 5.0 * sigma / math.sqrt(len(da))
    assert abs(db.mean()) < 5.0 * sigma / math.sqrt(len(db))
    assert np.std(da) > 0.2 * sigma  # the noise is really there


def test_baro_altitude_follows_altitude_change(make_sim):
    """Given the vehicle held at 0 m and then at 10 m (test stand, default baro noise),
    when 500 baro frames are averaged at each height,
    then the mean pressure altitude is the ground altitude AMSL at 0 m and rises by 10 m
    within the averaged noise, and the pressure drops (about 1.1 hPa)."""
    means = {}
    for z in (0.0, 10.0):
        sim = make_sim(sim={"vehicle_fixed": True, "seed": 2},
                       initial={"position_enu_m": [0.0, 0.0, z]},
                       environment={"ground": False})
        frames = [sim.step_and_read(np.zeros(4), 1).copy() for _ in range(500)]
        means[z] = (np.mean([f[ly.S_BARO_ALT] for f in frames]),
                    np.mean([f[ly.S_PRESS] for f in frames]))
    alt0 = SimConfig().environment.ground_altitude_amsl_m
    # baro noise 0.01 hPa ~ 0.09 m per frame here; averaged over 500 frames: ~0.004 m
    assert means[0.0][0] == pytest.approx(alt0, abs=0.03)
    assert means[10.0][0] - means[0.0][0] == pytest.approx(10.0, abs=0.03)
    assert 1.0 < means[0.0][1] - means[10.0][1] < 1.3


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("api", ["step", "step_and_read"])
def test_non_finite_motor_command_raises_and_keeps_state(make_sim, bad, api):
    """Given a vehicle in hover after 0.1 s of flight,
    when a motor command containing NaN or inf is given (through step or step_and_read),
    then SimulationError names the bad command and the state, the auxiliary outputs and the
    sim time are unchanged; the simulator still steps normally afterwards."""
    sim = make_sim(initial={"position_enu_m": [0.0, 0.0, 1.0], "payload": "hanging"})
    u = np.full(4, hover_command(sim.cfg))
    sim.set_state(thrust_n=u * sim.cfg.vehicle.max_thrust_n)
    sim.step(u, 100)
    x0, aux0, t0 = sim.X.copy(), sim.aux.copy(), sim.t_s
    bad_u = u.copy()
    bad_u[2] = bad
    with pytest.raises(SimulationError, match="non-finite motor command"):
        if api == "step":
            sim.step(bad_u, 4)
        else:
            sim.step_and_read(bad_u, 4)
    assert np.array_equal(sim.X, x0)
    assert np.array_equal(sim.aux, aux0)
    assert sim.t_s == t0
    sim.step(u, 4)
    assert sim.t_s == pytest.approx(t0 + 0.004)


def test_step_and_read_accepts_any_sequence_of_four_commands(make_sim):
    """Given two twin simulators,
    when one gets the commands through step_and_read and step as a float64 array and the
    other as a list, as float32 (0.625 is exact there) or as a strided view,
    then both end in the same state with the same sensor frame (no new kernel specialisation,
    no silently ignored entries), and a wrong number of commands raises ValueError naming u."""
    a, b = make_sim(), make_sim()
    ref = np.full(4, 0.625)
    for u in ([0.625, 0.625, 0.625, 0.625], ref.astype(np.float32), np.full(8, 0.625)[::2]):
        fa = a.step_and_read(ref, 4).copy()
        fb = b.step_and_read(u, 4).copy()
        assert np.array_equal(a.X, b.X) and np.array_equal(fa, fb)
        b.step(u, 2)
        a.step(ref, 2)
        assert np.array_equal(a.X, b.X)
    with pytest.raises(ValueError, match="u must have 4 entries"):
        b.step_and_read(np.full(5, 0.625), 4)
    with pytest.raises(ValueError, match="u must have 4 entries"):
        b.step([0.625] * 3, 4)
