"""The built-in attitude loop + mixer, driven by a collective thrust and an attitude setpoint.

A controller of the user's own (:mod:`autopilot.control.external`) may command a collective
thrust (N) and a roll / pitch / yaw setpoint (rad, Z-Y-X Euler angles of body FLU -> world
ENU) instead of the four motor commands; this kernel turns them into motor commands exactly as
the attitude half of :func:`autopilot.control.laws.cascade_step` does (same command filter,
integral backstepping on the Euler angles with the variant's disturbance estimate, exact
rigid-body inversion, mixer with attitude priority, motor-lag pre-compensation), on the same
controller-state array ``C``. Roll and pitch setpoints are clamped to ATT_TILT_MAX.

The built-in cascade is not routed through here: it keeps its one compiled kernel, unchanged.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .laws import (G_ADP_DAMAX, G_ADP_LA, G_ATT_I_LIM, G_ATT_K1, G_ATT_K2, G_ATT_MU, G_CF_WN,
                   G_IXX, G_IYY, G_IZZ, G_LAG_COMP, G_MT, G_RBF_AS, G_RBF_LA, G_SLEW, G_TILT,
                   G_W_EFF, G_W_MODEL, G_YAW_K1, G_YAW_K2, G_YAW_MU, _clamp,
                   disturbance_estimate, mixer)
from .layout import (C_CF, C_GAMMA_ATT, C_INIT, C_SAT, C_THAT, D_DHAT, D_EUL_D, D_SAT, D_TAU,
                     D_THRUST, E_EUL, E_OMEGA, N_NODES)


@njit(cache=True)
def attitude_step(C, G, E, thrust_n, roll_rad, pitch_rad, yaw_rad, dt, u_out, D):
    """One step of the attitude loop toward (``roll_rad``, ``pitch_rad``, ``yaw_rad``) with the
    collective thrust ``thrust_n`` (N, along body z); writes the motor commands ``u_out`` (4,
    in [0, 1]) and the attitude part of the diagnostics ``D`` (EUL_D, THRUST, TAU, SAT,
    DHAT of roll/pitch/yaw). Returns True if any limit was active."""
    frozen = C[C_SAT] > 0.5
    h = np.empty(N_NODES)
    sat = False
    tmax = G[G_TILT]
    phi_cmd = roll_rad
    theta_cmd = pitch_rad
    if abs(phi_cmd) > tmax or abs(theta_cmd) > tmax:
        phi_cmd = _clamp(phi_cmd, -tmax, tmax)
        theta_cmd = _clamp(theta_cmd, -tmax, tmax)
        sat = True
    thrust = thrust_n if thrust_n > 0.0 else 0.0

    # slew-limited second-order command filter -> setpoint, rate, acceleration
    wn = G[G_CF_WN]
    slew = G[G_SLEW]
    if C[C_INIT] < 0.5:
        C[C_CF + 0] = E[E_EUL + 0]
        C[C_CF + 1] = 0.0
        C[C_CF + 2] = E[E_EUL + 1]
        C[C_CF + 3] = 0.0
        for i in range(4):
            C[C_THAT + i] = 0.0
        C[C_INIT] = 1.0
    eul_d = np.empty(3)
    rate_d = np.empty(3)
    acc_d = np.empty(3)
    for i in range(2):
        cmd = phi_cmd if i == 0 else theta_cmd
        x = C[C_CF + 2 * i]
        v = C[C_CF + 2 * i + 1]
        acc = wn * wn * (cmd - x) - 1.6 * wn * v  # zeta = 0.8
        v_new = _clamp(v + acc * dt, -slew, slew)
        acc = (v_new - v) / dt
        x += v_new * dt
        C[C_CF + 2 * i] = x
        C[C_CF + 2 * i + 1] = v_new
        eul_d[i] = x
        rate_d[i] = v_new
        acc_d[i] = acc
    eul_d[2] = yaw_rad
    rate_d[2] = 0.0
    acc_d[2] = 0.0

    # integral backstepping on the Euler angles + exact rigid-body inversion
    phi = E[E_EUL + 0]
    theta = E[E_EUL + 1]
    psi = E[E_EUL + 2]
    p = E[E_OMEGA + 0]
    q = E[E_OMEGA + 1]
    r = E[E_OMEGA + 2]
    sphi = math.sin(phi)
    cphi = math.cos(phi)
    cth = math.cos(theta)
    if abs(cth) < 0.1:
        cth = 0.1 if cth >= 0.0 else -0.1
    sth = math.sin(theta)
    tth = sth / cth
    phid = p + (q * sphi + r * cphi) * tth
    thd = q * cphi - r * sphi
    psid = (q * sphi + r * cphi) / cth
    eta = (phi, theta, psi)
    etad = (phid, thd, psid)
    etadd = np.empty(3)
    for i in range(3):
        if i < 2:
            k1 = G[G_ATT_K1]
            k2 = G[G_ATT_K2]
            mu = G[G_ATT_MU]
        else:
            k1 = G[G_YAW_K1]
            k2 = G[G_YAW_K2]
            mu = G[G_YAW_MU]
        e1 = eul_d[i] - eta[i]
        if i == 2:
            e1 = math.atan2(math.sin(e1), math.cos(e1))
        de1 = rate_d[i] - etad[i]
        gam = C[C_GAMMA_ATT + i]
        if mu > 0.0 and not frozen:
            gam = _clamp(gam + e1 * dt, -G[G_ATT_I_LIM], G[G_ATT_I_LIM])
            C[C_GAMMA_ATT + i] = gam
        e2 = de1 + k1 * e1 + mu * gam
        scale = G[G_RBF_AS]
        d_hat = disturbance_estimate(C, G, 3 + i, k1 * e1 / scale, e2 / scale, e2,
                                     G[G_ADP_LA], G[G_ADP_DAMAX], G[G_RBF_LA], frozen, dt, h)
        etadd[i] = acc_d[i] + (1.0 - k1 * k1 + mu) * e1 + (k1 + k2) * e2 - k1 * mu * gam - d_hat
        D[D_DHAT + 3 + i] = d_hat
        D[D_EUL_D + i] = eul_d[i]
    w0 = (cphi * phid * tth + sphi * thd / (cth * cth)) * q + (-sphi * phid * tth + cphi * thd / (cth * cth)) * r
    w1 = -sphi * phid * q - cphi * phid * r
    w2 = ((cphi * phid * cth + sphi * sth * thd) * q + (-sphi * phid * cth + cphi * sth * thd) * r) / (cth * cth)
    b0 = etadd[0] - w0
    b1 = etadd[1] - w1
    b2 = etadd[2] - w2
    dp_ = b0 - sth * b2
    dq_ = cphi * b1 + sphi * cth * b2
    dr_ = -sphi * b1 + cphi * cth * b2
    ixx = G[G_IXX]
    iyy = G[G_IYY]
    izz = G[G_IZZ]
    tx = ixx * dp_ + (q * izz * r - r * iyy * q)
    ty = iyy * dq_ + (r * ixx * p - p * izz * r)
    tz = izz * dr_ + (p * iyy * q - q * ixx * p)

    t_des = np.empty(4)
    if mixer(G, thrust, tx, ty, tz, t_des):
        sat = True

    # motor-lag pre-compensation around the internal motor model
    mt = G[G_MT]
    wm = G[G_W_MODEL]
    ratio = G[G_W_EFF] / wm if G[G_LAG_COMP] > 0.5 else 1.0
    decay = math.exp(-wm * dt)
    for i in range(4):
        that = C[C_THAT + i]
        ui = (that + ratio * (t_des[i] - that)) / mt
        if ui < 0.0:
            ui = 0.0
            if ratio > 1.0 and t_des[i] > 0.02 * mt:
                sat = True
        elif ui > 1.0:
            ui = 1.0
            sat = True
        u_out[i] = ui
        C[C_THAT + i] = mt * ui + (that - mt * ui) * decay
    C[C_SAT] = 1.0 if sat else 0.0
    D[D_SAT] = 1.0 if sat else 0.0
    D[D_THRUST] = thrust
    D[D_TAU + 0] = tx
    D[D_TAU + 1] = ty
    D[D_TAU + 2] = tz
    return sat
