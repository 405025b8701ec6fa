"""Sensor models, evaluated only when a sensor frame is read.

* IMU: specific force f = R^T (a + g e_z) and body rates, each with white noise, a random
  initial bias and a bias random walk. The walk is advanced in closed form over the time since
  the last read (sigma sqrt(dt)), so reading at any rate gives the same statistics.
* Magnetometer: the configured world field rotated into the body, plus white noise.
* Barometer: ISA pressure at the altitude AMSL (ground altitude + z), plus white noise; the
  pressure altitude is derived from the noisy pressure.
* Motion capture (OptiTrack-like): vehicle pose and payload marker sampled at the mocap rate
  inside the physics step (exact sample instants, noise drawn from the physics noise stream),
  delivered after the configured latency. The payload swing angles (alpha, beta) of MODEL.md are
  computed from the two markers.

All output is in the simulator's frames (world ENU, body FLU; layout ``S_*`` in
:mod:`sitl.layout`). Conversion to MAVLink's NED/FRD happens only in the bridge.
"""
from __future__ import annotations

import math

from numba import njit

from qball_common.jit_inner import ERROR_MODEL, inner_njit

from .layout import (
    MB_PPOS, MB_POS, MB_QUAT, MB_T, S_ACC, S_ALPHA, S_BARO_ALT, S_BETA, S_GYRO, S_MAG,
    S_MOC_POS, S_MOC_QUAT, S_MOC_T, S_PAY_POS, S_PRESS, S_T, S_TEMP, SP_ACC_N, SP_ACC_RW,
    SP_ALT0, SP_BARO_N, SP_G, SP_GYR_N, SP_GYR_RW, SP_MAG_E, SP_MAG_N, SP_MOC_LAT, SP_P0,
    SP_TEMP, SS_ACC_B, SS_GYR_B, SS_T_LAST, X_STEP, A_ACCEL, P_DT, X_POS, X_QUAT, X_OMEGA,
    SN_ACC, SN_ACC_RW, SN_GYR, SN_GYR_RW, SN_MAG, SN_BARO,
)

ISA_LAPSE = 2.25577e-5  # 1/m
ISA_EXP = 5.25588


@inner_njit
def rotation_from_quat(qw, qx, qy, qz):
    """Entries of R_world_from_body (row-major) of a unit quaternion [w, x, y, z]."""
    return (1.0 - 2.0 * (qy * qy + qz * qz), 2.0 * (qx * qy - qw * qz), 2.0 * (qx * qz + qw * qy),
            2.0 * (qx * qy + qw * qz), 1.0 - 2.0 * (qx * qx + qz * qz), 2.0 * (qy * qz - qw * qx),
            2.0 * (qx * qz - qw * qy), 2.0 * (qy * qz + qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy))


@inner_njit
def isa_pressure_hpa(p0_hpa, alt_amsl_m):
    return p0_hpa * (1.0 - ISA_LAPSE * alt_amsl_m) ** ISA_EXP


@inner_njit
def isa_altitude_m(p0_hpa, p_hpa):
    return (1.0 - (p_hpa / p0_hpa) ** (1.0 / ISA_EXP)) / ISA_LAPSE


@njit(cache=True, no_cfunc_wrapper=True, error_model=ERROR_MODEL)
def swing_angles(dx, dy, dz):
    """(alpha, beta) of the rope direction d = payload - vehicle (MODEL.md section 1:
    n = (sin b, sin a cos b, -cos a cos b))."""
    dist = math.sqrt(dx * dx + dy * dy + dz * dz)
    if dist < 1e-9:
        return 0.0, 0.0
    sb = dx / dist
    if sb > 1.0:
        sb = 1.0
    elif sb < -1.0:
        sb = -1.0
    return math.atan2(dy, -dz), math.asin(sb)


@njit(cache=True, no_cfunc_wrapper=True, error_model=ERROR_MODEL)
def swing_rates(dx, dy, dz, vx, vy, vz):
    """(alpha', beta') from the rope vector d = payload - vehicle and its rate d'."""
    r2 = dy * dy + dz * dz
    dist2 = dx * dx + r2
    if r2 < 1e-18 or dist2 < 1e-18:
        return 0.0, 0.0
    # alpha = atan2(dy, -dz); beta = asin(dx / |d|)
    alpha_rate = (vy * (-dz) - dy * (-vz)) / r2
    dist = math.sqrt(dist2)
    ddist = (dx * vx + dy * vy + dz * vz) / dist
    beta_rate = (vx * dist - dx * ddist) / (dist * math.sqrt(r2))
    return alpha_rate, beta_rate


@njit(cache=True, no_cfunc_wrapper=True, error_model=ERROR_MODEL)
def read_sensors(X, P, S, SS, aux, MB, noise, noise_idx, out):
    """Fill the sensor frame ``out`` for the current state. Consumes one row of ``noise``
    (N_SNOISE standard normals). Returns the new noise index."""
    nz = noise[noise_idx]
    t = X[X_STEP] * P[P_DT]
    dt_read = t - SS[SS_T_LAST]
    if dt_read < 0.0:
        dt_read = 0.0
    SS[SS_T_LAST] = t
    sq = math.sqrt(dt_read)
    for i in range(3):
        SS[SS_ACC_B + i] += S[SP_ACC_RW] * sq * nz[SN_ACC_RW + i]
        SS[SS_GYR_B + i] += S[SP_GYR_RW] * sq * nz[SN_GYR_RW + i]

    qw = X[X_QUAT + 0]
    qx = X[X_QUAT + 1]
    qy = X[X_QUAT + 2]
    qz = X[X_QUAT + 3]
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = rotation_from_quat(qw, qx, qy, qz)

    fx = aux[A_ACCEL + 0]
    fy = aux[A_ACCEL + 1]
    fz = aux[A_ACCEL + 2] + S[SP_G]
    out[S_T] = t
    out[S_ACC + 0] = (r00 * fx + r10 * fy + r20 * fz + SS[SS_ACC_B + 0]
                      + S[SP_ACC_N] * nz[SN_ACC + 0])
    out[S_ACC + 1] = (r01 * fx + r11 * fy + r21 * fz + SS[SS_ACC_B + 1]
                      + S[SP_ACC_N] * nz[SN_ACC + 1])
    out[S_ACC + 2] = (r02 * fx + r12 * fy + r22 * fz + SS[SS_ACC_B + 2]
                      + S[SP_ACC_N] * nz[SN_ACC + 2])
    for i in range(3):
        out[S_GYRO + i] = X[X_OMEGA + i] + SS[SS_GYR_B + i] + S[SP_GYR_N] * nz[SN_GYR + i]
    me = S[SP_MAG_E + 0]
    mn = S[SP_MAG_E + 1]
    mu = S[SP_MAG_E + 2]
    out[S_MAG + 0] = r00 * me + r10 * mn + r20 * mu + S[SP_MAG_N] * nz[SN_MAG + 0]
    out[S_MAG + 1] = r01 * me + r11 * mn + r21 * mu + S[SP_MAG_N] * nz[SN_MAG + 1]
    out[S_MAG + 2] = r02 * me + r12 * mn + r22 * mu + S[SP_MAG_N] * nz[SN_MAG + 2]
    p = isa_pressure_hpa(S[SP_P0], S[SP_ALT0] + X[X_POS + 2]) + S[SP_BARO_N] * nz[SN_BARO]
    out[S_PRESS] = p
    out[S_TEMP] = S[SP_TEMP]
    out[S_BARO_ALT] = isa_altitude_m(S[SP_P0], p)

    # newest mocap sample that is older than the latency
    limit = t - S[SP_MOC_LAT] + 1e-9
    best = -1
    best_t = -1.0
    for row in range(MB.shape[0]):
        ts = MB[row, MB_T]
        if ts >= 0.0 and ts <= limit and ts > best_t:
            best_t = ts
            best = row
    out[S_MOC_T] = best_t
    if best >= 0:
        for i in range(3):
            out[S_MOC_POS + i] = MB[best, MB_POS + i]
            out[S_PAY_POS + i] = MB[best, MB_PPOS + i]
        for i in range(4):
            out[S_MOC_QUAT + i] = MB[best, MB_QUAT + i]
        a, b = swing_angles(MB[best, MB_PPOS + 0] - MB[best, MB_POS + 0],
                            MB[best, MB_PPOS + 1] - MB[best, MB_POS + 1],
                            MB[best, MB_PPOS + 2] - MB[best, MB_POS + 2])
        out[S_ALPHA] = a
        out[S_BETA] = b
    return noise_idx + 1
