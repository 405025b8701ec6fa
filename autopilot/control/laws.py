"""The compiled control cascade: position + swing -> thrust vector -> attitude -> mixer -> PWM.

Pure algorithms, no I/O, stepped with ``dt_s`` from sim time. Array layouts in
:mod:`autopilot.control.layout`; gains in :mod:`autopilot.control.params`.

Position, per axis (integral backstepping, the paper's eq. (37)/(47) as the derivation means
them): e1 = r_d - r, gamma = int e1, e2 = e1' + k1 e1 + mu gamma,

    a = r_d'' + (1 - k1^2 + mu) e1 + (k1 + k2) e2 - k1 mu gamma - d_hat,

which gives e1' = -k1 e1 - mu gamma + e2, e2' = -e1 - k2 e2 + (d_hat - d) for the plant
r'' = a + d. ``bks``: mu = 0, d_hat = 0. ``adp``: d_hat' = -lambda e2 (projection).
``rbf``: d_hat = W^T h(k1 e1, e2) with Gaussian nodes, W' = -lambda (e2 h + sigma W) (corrected
sign, sigma-modification, norm bound). Adaptation and integration freeze while a limit is active.

Reference hand-off (REF_HO_WN > 0; off by default): a jump of the horizontal reference
velocity is absorbed into an offset that returns to zero in two shaped halves, so the position
loop tracks a continuous reference (:func:`reference_handoff`).

Vertical: a disturbance observer on the measured acceleration (E_ACC) against the one the
cascade expected, low-passed, is subtracted from a_z (POS_Z_DOB_*; off for bks).

Swing (MODEL.md section 3): a_x += c_pos HP(beta - beta_ff) + c_vel beta',
a_y += c_pos HP(alpha - alpha_ff) + c_vel alpha', HP = washout, (alpha_ff, beta_ff) the
quasi-static swing of the reference acceleration; both terms times a fade factor that leaves
them out beyond the small-angle range or while the limits stay active (:func:`swing_fade`).

Thrust vector, exact payload inverse (no alpha'', beta''):
U = M (a + g e_z) + m [n.(a + g e_z) - L |n'|^2] n while the rope is taut, with m and L the
payload the flight core identified in flight or was told (E_PAY_M / E_PAY_L, autopilot.payload_id).

Attitude: roll/pitch setpoints from the thrust direction (tilt limit), through a slew-limited
second-order command filter (its rate and acceleration feed forward), integral backstepping on
the Euler angles, then the exact rigid-body inversion tau = I W^-1 (eta'' - W' w) + w x I w.
Mixer: eq. (21) inverted, with attitude priority under saturation; motor-lag pre-compensation
u = [T_hat + (w_eff / w_m)(T_des - T_hat)] / Mt around an internal motor model.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from qball_common.jit_inner import inner_njit

from .layout import (
    C_CF, C_DHAT, C_DOB, C_GAMMA, C_GAMMA_ATT, C_HO, C_HO_HOLD, C_HO_PREV, C_INIT, C_LP, C_SAT,
    C_SWG_FADE, C_THAT, C_W, D_DHAT, D_ERR,
    D_EUL_D, D_PAY, D_SAT, D_SWING_ACC, D_TAU, D_THRUST, D_WNORM, E_ACC, E_ALPHA, E_ALPHA_D, E_BETA,
    E_BETA_D, E_EUL, E_OMEGA, E_PAY_L, E_PAY_M, E_POS, E_TAUT, E_VEL, N_NODES, R_ACC, R_POS,
    R_VEL, R_YAW,
)
from .params import GI

# gain indices as compile-time constants
G_VARIANT = GI["CTL_VARIANT"]
G_XY_K1 = GI["POS_XY_K1"]
G_XY_K2 = GI["POS_XY_K2"]
G_XY_MU = GI["POS_XY_MU"]
G_Z_K1 = GI["POS_Z_K1"]
G_Z_K2 = GI["POS_Z_K2"]
G_Z_MU = GI["POS_Z_MU"]
G_Z_DOB_WN = GI["POS_Z_DOB_WN"]
G_Z_DOB_MAX = GI["POS_Z_DOB_MAX"]
G_I_LIM = GI["POS_I_LIM"]
G_I_SEP = GI["POS_I_SEP"]
G_ACC_LIM = GI["POS_ACC_LIM"]
G_HO_WN = GI["REF_HO_WN"]
G_JUMP_MIN = GI["REF_JUMP_MIN"]
G_SWG_EN = GI["SWG_ENABLE"]
G_SWG_CP = GI["SWG_C_POS"]
G_SWG_CV = GI["SWG_C_VEL"]
G_SWG_TAU = GI["SWG_WASHOUT"]
G_SWG_LIM = GI["SWG_ANG_LIM"]
G_FADE_ANG = GI["SWG_FADE_ANG"]
G_FADE_SAT = GI["SWG_FADE_SAT"]
G_FADE_TAU = GI["SWG_FADE_TAU"]
G_FADE_OUT = GI["SWG_FADE_OUT"]
G_FADE_IN = GI["SWG_FADE_IN"]
G_ATT_K1 = GI["ATT_K1"]
G_ATT_K2 = GI["ATT_K2"]
G_ATT_MU = GI["ATT_MU"]
G_YAW_K1 = GI["YAW_K1"]
G_YAW_K2 = GI["YAW_K2"]
G_YAW_MU = GI["YAW_MU"]
G_ATT_I_LIM = GI["ATT_I_LIM"]
G_TILT = GI["ATT_TILT_MAX"]
G_CF_WN = GI["ATT_CMD_WN"]
G_SLEW = GI["ATT_SLEW"]
G_LAG_COMP = GI["MOT_LAG_COMP"]
G_W_MODEL = GI["MOT_W_MODEL"]
G_W_EFF = GI["MOT_W_EFF"]
G_M = GI["VEH_MASS"]
G_PM = GI["PAY_MASS"]
G_L = GI["PAY_ROPE_LEN"]
G_ARM = GI["VEH_ARM"]
G_IXX = GI["VEH_IXX"]
G_IYY = GI["VEH_IYY"]
G_IZZ = GI["VEH_IZZ"]
G_MT = GI["MOT_MT"]
G_MY = GI["MOT_MY"]
G_G = GI["GRAVITY"]
G_ADP_L = GI["ADP_LAMBDA"]
G_ADP_LA = GI["ADP_LAMBDA_ATT"]
G_ADP_DMAX = GI["ADP_D_MAX"]
G_ADP_DAMAX = GI["ADP_DA_MAX"]
G_RBF_L = GI["RBF_LAMBDA"]
G_RBF_LA = GI["RBF_LAMBDA_ATT"]
G_RBF_SIG = GI["RBF_SIGMA"]
G_RBF_WMAX = GI["RBF_W_MAX"]
G_RBF_C = GI["RBF_CENTER"]
G_RBF_B = GI["RBF_WIDTH"]
G_RBF_AS = GI["RBF_ATT_SCALE"]

VARIANT_BKS = 0
VARIANT_ADP = 1
VARIANT_RBF = 2


#: scratch floats of :func:`attitude_to_motors` (the RBF features, the command filter's
#: setpoint, rate and acceleration, the Euler-angle acceleration command, the rotor thrusts)
#: and of :func:`cascade_step` (those, the tracked reference, the acceleration command and the
#: reference acceleration)
N_ATT_WORK = N_NODES + 16
N_CASCADE_WORK = N_ATT_WORK + 12


@inner_njit
def rbf_features(x1, x2, center, width, h):
    """Gaussian features on a 3x3 grid of centres {-c, 0, c}^2 over the inputs (x1, x2)."""
    inv = 1.0 / (2.0 * width * width)
    k = 0
    for i in range(3):
        c1 = (i - 1) * center
        for j in range(3):
            c2 = (j - 1) * center
            h[k] = math.exp(-((x1 - c1) ** 2 + (x2 - c2) ** 2) * inv)
            k += 1


@inner_njit
def disturbance_estimate(C, G, ch, x1, x2, e2, lam_adp, dmax, lam_rbf, frozen, dt, h):
    """Disturbance estimate of channel ``ch`` (0..5) for the current variant, and its update.
    ``x1, x2``: network inputs; ``e2``: the backstepping velocity error that drives the
    adaptive law d_hat' = -lambda e2 (corrected sign, MODEL.md)."""
    variant = int(G[G_VARIANT])
    if variant == VARIANT_ADP:
        d = C[C_DHAT + ch]
        if not frozen:
            d -= lam_adp * e2 * dt
            if d > dmax:
                d = dmax
            elif d < -dmax:
                d = -dmax
            C[C_DHAT + ch] = d
        return d
    if variant == VARIANT_RBF:
        rbf_features(x1, x2, G[G_RBF_C], G[G_RBF_B], h)
        base = C_W + N_NODES * ch
        d = 0.0
        for k in range(N_NODES):
            d += C[base + k] * h[k]
        if not frozen:
            sig = G[G_RBF_SIG]
            nrm = 0.0
            for k in range(N_NODES):
                w = C[base + k] - lam_rbf * (e2 * h[k] + sig * C[base + k]) * dt
                C[base + k] = w
                nrm += w * w
            nrm = math.sqrt(nrm)
            wmax = G[G_RBF_WMAX]
            if nrm > wmax:
                for k in range(N_NODES):
                    C[base + k] *= wmax / nrm
        return d
    return 0.0


@inner_njit
def vertical_disturbance_observer(C, G, az_m_s2, hold, dt):
    """The z disturbance observer's estimate (m/s^2) and its update.

    ``az_m_s2`` is the measured vertical acceleration (E_ACC: the IMU specific force in the
    world frame, bias-corrected, gravity removed); the expected one is the commanded specific
    force a_z + g scaled by the share of the commanded collective that the internal motor
    model of the lag pre-compensation delivers, minus g (stored by the previous step). Their
    difference, low-passed at POS_Z_DOB_WN, is
    the vertical disturbance (turbulence on the rotor discs, thrust lost to tilt, model
    errors) that the plant r'' = a + d adds; the cascade subtracts it. The estimate holds
    (``hold``) while a limit is active (the command was not applied) and while the rope is not
    taut (on the ground the acceleration does not answer the command, and while the rope takes
    up the payload's weight the load changes before the estimator calls the rope taut), and is
    clamped to POS_Z_DOB_MAX. POS_Z_DOB_WN = 0: off (estimate 0)."""
    if C[C_INIT] < 0.5:
        C[C_DOB + 0] = 0.0
        C[C_DOB + 1] = 0.0
    wn = G[G_Z_DOB_WN]
    if wn <= 0.0:
        C[C_DOB + 1] = 0.0
        return 0.0
    d = C[C_DOB + 1]
    if not hold:
        d += (az_m_s2 - C[C_DOB + 0] - d) * (1.0 - math.exp(-wn * dt))
        d = _clamp(d, -G[G_Z_DOB_MAX], G[G_Z_DOB_MAX])
        C[C_DOB + 1] = d
    return d


@inner_njit
def swing_fade(C, G, swing_rad, taut, saturated, dt):
    """The factor (0..1) the swing feedback is applied with, and its update.

    The swing gains c_pos, c_vel are a pole placement of the small-angle linearisation
    around the hanging payload with the cascade unsaturated (MODEL.md section 3.3). Far from
    that (a payload lifted from a rope length to the side swings up from about 70 deg; a
    feedback that drives the tilt and acceleration limits turns into a bang-bang one) the
    feedback keeps a saturating limit cycle alive instead of damping the swing. So it fades
    out (linearly over SWG_FADE_OUT) while the rope is taut and ``swing_rad`` (the swing from
    its quasi-static angle, rad) exceeds SWG_FADE_ANG, or while the share of steps with a limit
    active (``saturated``: the previous step's flag, low-passed over SWG_FADE_TAU) exceeds
    SWG_FADE_SAT, and fades back in (linearly over SWG_FADE_IN) once both are below half of
    their threshold (hysteresis); between the two it holds. Nominal flights never reach
    either threshold, so there the factor stays exactly 1."""
    if C[C_INIT] < 0.5:
        C[C_SWG_FADE + 0] = 1.0
        C[C_SWG_FADE + 1] = 0.0
    share = C[C_SWG_FADE + 1]
    share += ((1.0 if saturated else 0.0) - share) * (1.0 - math.exp(-dt / G[G_FADE_TAU]))
    C[C_SWG_FADE + 1] = share
    ang_lim = G[G_FADE_ANG]
    sat_lim = G[G_FADE_SAT]
    f = C[C_SWG_FADE + 0]
    out = ((ang_lim > 0.0 and taut and swing_rad > ang_lim)
           or (sat_lim > 0.0 and share > sat_lim))
    back = ((ang_lim <= 0.0 or swing_rad < 0.5 * ang_lim)
            and (sat_lim <= 0.0 or share < 0.5 * sat_lim))
    if out:
        f = max(f - dt / G[G_FADE_OUT], 0.0)
    elif back and f < 1.0:
        f = min(f + dt / G[G_FADE_IN], 1.0)
    C[C_SWG_FADE + 0] = f
    return f


@inner_njit
def reference_handoff(C, G, R, omega_p, dt, r_t):
    """The horizontal reference the position loop tracks (``r_t``: pos, vel, acc of x and y,
    6 entries), and the hand-off's update.

    A reference whose velocity jumps (the paper's helix starts at 0.63 m/s from hover) asks
    the vehicle for a velocity step: the position loop answers with a hard acceleration pulse
    and the payload swings out (about 11 deg at the helix start). Instead, a jump in the
    horizontal velocity (and the acceleration jump that comes with it) by more than
    REF_JUMP_MIN beyond what the reference's own acceleration explains is absorbed into an
    offset, so the tracked reference r_d + delta stays continuous, and the offset returns to
    zero through the critically damped third order (s + REF_HO_WN)^3. It is split into two
    halves, the second released half a pendulum period (pi / ``omega_p``) after the first: a
    zero-vibration shaper, the swing the first half starts the second half cancels. While
    half 2 waits it keeps the absorbed velocity and acceleration (the tracked reference
    continues the vehicle's motion). REF_HO_WN = 0: off (r_t = the reference)."""
    wn = G[G_HO_WN]
    first = C[C_INIT] < 0.5
    if first or wn <= 0.0:  # at the start, and while off: no offset
        for i in range(12):
            C[C_HO + i] = 0.0
        C[C_HO_HOLD] = 0.0
    if first:
        for ax in range(2):
            C[C_HO_PREV + ax] = R[R_VEL + ax]
            C[C_HO_PREV + 2 + ax] = R[R_ACC + ax]
    if wn > 0.0:
        jx = C[C_HO_PREV + 0] + C[C_HO_PREV + 2] * dt - R[R_VEL + 0]
        jy = C[C_HO_PREV + 1] + C[C_HO_PREV + 3] * dt - R[R_VEL + 1]
        if math.sqrt(jx * jx + jy * jy) > G[G_JUMP_MIN]:
            for ax in range(2):
                jv = jx if ax == 0 else jy
                ja = C[C_HO_PREV + 2 + ax] - R[R_ACC + ax]
                for half in range(2):
                    b = C_HO + 6 * half + 3 * ax
                    C[b + 1] += 0.5 * jv
                    C[b + 2] += 0.5 * ja
            C[C_HO_HOLD] = math.pi / omega_p
        # propagate: half 0 always, half 1 after its hold
        c3 = wn * wn * wn
        c2 = 3.0 * wn * wn
        c1 = 3.0 * wn
        for half in range(2):
            hold = half == 1 and C[C_HO_HOLD] > 0.0
            for ax in range(2):
                b = C_HO + 6 * half + 3 * ax
                jerk = 0.0 if hold else -(c3 * C[b] + c2 * C[b + 1] + c1 * C[b + 2])
                C[b + 2] += jerk * dt
                C[b + 1] += C[b + 2] * dt
                C[b] += C[b + 1] * dt
        if C[C_HO_HOLD] > 0.0:
            C[C_HO_HOLD] = max(C[C_HO_HOLD] - dt, 0.0)
    for ax in range(2):
        C[C_HO_PREV + ax] = R[R_VEL + ax]
        C[C_HO_PREV + 2 + ax] = R[R_ACC + ax]
        for k in range(3):
            r_t[3 * ax + k] = (R[(R_POS, R_VEL, R_ACC)[k] + ax] + C[C_HO + 3 * ax + k]
                               + C[C_HO + 6 + 3 * ax + k])


@inner_njit
def _clamp(x, lo, hi):
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


@inner_njit
def mixer(G, thrust_n, tx, ty, tz, t_out):
    """Per-rotor thrusts from collective thrust and body torques (eq. 21 inverted), kept in
    [0, Mt] with attitude priority: yaw is given up first, then the collective is shifted,
    then roll/pitch are scaled. Returns True if any limit was active."""
    mt = G[G_MT]
    arm = G[G_ARM]
    k = G[G_MY] / G[G_MT] if G[G_MY] > 0.0 else 1e-9
    sat = False
    base = thrust_n / 4.0
    if base < 0.0:
        base = 0.0
        sat = True
    if base > mt:
        base = mt
        sat = True
    # roll/pitch differential (attitude priority)
    dr = tx / (2.0 * arm)
    dp = ty / (2.0 * arm)
    span = max(abs(dr), abs(dp))
    if span > mt / 2.0:
        s = (mt / 2.0) / span
        dr *= s
        dp *= s
        sat = True
        span = mt / 2.0
    # shift collective so that roll/pitch fit
    if base - span < 0.0:
        base = span
        sat = True
    elif base + span > mt:
        base = mt - span
        sat = True
    # yaw with the room left for its sign: dy > 0 raises rotors 1, 2 and lowers 3, 4
    dy = tz / (4.0 * k)
    if dy >= 0.0:
        room = min(mt - base - abs(dp), base - abs(dr))
    else:
        room = min(base - abs(dp), mt - base - abs(dr))
    if room < 0.0:
        room = 0.0
    if abs(dy) > room:
        dy = room if dy > 0.0 else -room
        sat = True
    t_out[0] = base + dp + dy
    t_out[1] = base - dp + dy
    t_out[2] = base + dr - dy
    t_out[3] = base - dr - dy
    return sat


@inner_njit
def attitude_to_motors(C, G, E, phi_cmd, theta_cmd, psi_d, thrust, frozen, dt, h, u_out, D):
    """The attitude half of the cascade: the slew-limited command filter toward the roll/pitch
    setpoint (``phi_cmd``, ``theta_cmd``, rad) and yaw ``psi_d`` (rad), integral backstepping on
    the Euler angles with the variant's disturbance estimate, the exact rigid-body inversion,
    the mixer with the collective ``thrust`` (N, along body z), and the motor-lag
    pre-compensation around the internal motor model. Writes ``u_out`` (4, in [0, 1]) and the
    attitude diagnostics (EUL_D, DHAT of roll/pitch/yaw). ``h``: scratch of at least
    :data:`N_ATT_WORK` floats (the RBF features first; no state).
    Returns (any limit active, body torque x, y, z in N m). Used by :func:`cascade_step` and by
    the thrust + attitude commands of a controller of one's own
    (:mod:`autopilot.control.attitude`)."""
    sat = False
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
    # the step's scratch after the RBF features (one array from the caller: no allocation)
    eul_d = h[N_NODES:N_NODES + 3]
    rate_d = h[N_NODES + 3:N_NODES + 6]
    acc_d = h[N_NODES + 6:N_NODES + 9]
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
    eul_d[2] = psi_d
    rate_d[2] = 0.0
    acc_d[2] = 0.0

    # ---------------- attitude loop: IBS on Euler angles + exact inversion ----------------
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
    etadd = h[N_NODES + 9:N_NODES + 12]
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
    # W' w (derivative of the Euler-rate matrix times the body rates)
    w0 = (cphi * phid * tth + sphi * thd / (cth * cth)) * q + (-sphi * phid * tth + cphi * thd / (cth * cth)) * r
    w1 = -sphi * phid * q - cphi * phid * r
    w2 = ((cphi * phid * cth + sphi * sth * thd) * q + (-sphi * phid * cth + cphi * sth * thd) * r) / (cth * cth)
    b0 = etadd[0] - w0
    b1 = etadd[1] - w1
    b2 = etadd[2] - w2
    # omega' = W^-1 b
    dp_ = b0 - sth * b2
    dq_ = cphi * b1 + sphi * cth * b2
    dr_ = -sphi * b1 + cphi * cth * b2
    ixx = G[G_IXX]
    iyy = G[G_IYY]
    izz = G[G_IZZ]
    tx = ixx * dp_ + (q * izz * r - r * iyy * q)
    ty = iyy * dq_ + (r * ixx * p - p * izz * r)
    tz = izz * dr_ + (p * iyy * q - q * ixx * p)

    t_des = h[N_NODES + 12:N_ATT_WORK]
    if mixer(G, thrust, tx, ty, tz, t_des):
        sat = True

    # ---------------- motor-lag pre-compensation ----------------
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
    return sat, tx, ty, tz


@inner_njit
def cascade_step(C, G, E, R, dt, u_out, D, armed):
    """One control step. Writes the motor commands ``u_out`` (4, in [0, 1]) and the
    diagnostics ``D``. ``armed`` False: outputs zero and resets every integrator/estimate."""
    if not armed:
        for i in range(C.shape[0]):
            C[i] = 0.0
        for i in range(4):
            u_out[i] = 0.0
        for i in range(D.shape[0]):
            D[i] = 0.0
        return
    g = G[G_G]
    M = G[G_M]
    # the payload: the one the flight core identified or was told (E_PAY_*), else the
    # parameters (an estimate from elsewhere that leaves E_PAY_L at 0)
    if E[E_PAY_L] > 0.0:
        m = E[E_PAY_M]
        L = E[E_PAY_L]
    else:
        m = G[G_PM]
        L = G[G_L]
    frozen = C[C_SAT] > 0.5
    # the step's scratch, one allocation: the attitude half's (RBF features first), then the
    # tracked reference, the acceleration command and the reference acceleration
    h = np.empty(N_CASCADE_WORK)
    sat = False

    # ---------------- reference hand-off (horizontal velocity jumps) ----------------
    r_t = h[N_ATT_WORK:N_ATT_WORK + 6]
    omega_p = math.sqrt(g / L * (M + m) / M) if L > 0.0 else math.sqrt(g / G[G_L])
    reference_handoff(C, G, R, omega_p, dt, r_t)

    # ---------------- position loop (integral backstepping per axis) ----------------
    a_cmd = h[N_ATT_WORK + 6:N_ATT_WORK + 9]
    ref_acc = h[N_ATT_WORK + 9:N_CASCADE_WORK]
    for ax in range(3):
        if ax < 2:
            k1 = G[G_XY_K1]
            k2 = G[G_XY_K2]
            mu = G[G_XY_MU]
        else:
            k1 = G[G_Z_K1]
            k2 = G[G_Z_K2]
            mu = G[G_Z_MU]
        if ax < 2:
            e1 = r_t[3 * ax] - E[E_POS + ax]
            de1 = r_t[3 * ax + 1] - E[E_VEL + ax]
            ref_acc[ax] = r_t[3 * ax + 2]
        else:
            e1 = R[R_POS + ax] - E[E_POS + ax]
            de1 = R[R_VEL + ax] - E[E_VEL + ax]
            ref_acc[ax] = R[R_ACC + ax]
        gam = C[C_GAMMA + ax]
        # integral separation: a large transient error (e.g. the paper's velocity jump at
        # t = 5 s) is not a disturbance to integrate or learn
        sep = G[G_I_SEP]
        hold = frozen or (sep > 0.0 and abs(e1) > sep)
        if mu > 0.0 and not hold:
            gam = _clamp(gam + e1 * dt, -G[G_I_LIM], G[G_I_LIM])
            C[C_GAMMA + ax] = gam
        e2 = de1 + k1 * e1 + mu * gam
        d_hat = disturbance_estimate(C, G, ax, k1 * e1, e2, e2, G[G_ADP_L], G[G_ADP_DMAX],
                                     G[G_RBF_L], hold, dt, h)
        a_cmd[ax] = (ref_acc[ax] + (1.0 - k1 * k1 + mu) * e1 + (k1 + k2) * e2
                     - k1 * mu * gam - d_hat)
        if ax == 2:
            d_dob = vertical_disturbance_observer(C, G, E[E_ACC + 2], frozen or E[E_TAUT] < 0.5, dt)
            a_cmd[2] -= d_dob
            d_hat += d_dob
        D[D_ERR + ax] = e1
        D[D_DHAT + ax] = d_hat

    # ---------------- swing suppression ----------------
    taut = E[E_TAUT] > 0.5
    alpha = E[E_ALPHA]
    beta = E[E_BETA]
    gz = ref_acc[2] + g
    beta_ff = math.asin(_clamp(-ref_acc[0] / math.sqrt(ref_acc[0] ** 2 + ref_acc[1] ** 2 + gz * gz), -1.0, 1.0))
    alpha_ff = math.atan2(-ref_acc[1], gz)
    lim = G[G_SWG_LIM]
    ea = _clamp(alpha - alpha_ff, -lim, lim)
    eb = _clamp(beta - beta_ff, -lim, lim)
    fade = swing_fade(C, G, max(abs(alpha - alpha_ff), abs(beta - beta_ff)), taut, frozen, dt)
    if C[C_INIT] < 0.5:
        C[C_LP + 0] = ea
        C[C_LP + 1] = eb
    tau_w = G[G_SWG_TAU]
    C[C_LP + 0] += (ea - C[C_LP + 0]) * dt / tau_w
    C[C_LP + 1] += (eb - C[C_LP + 1]) * dt / tau_w
    sw_x = 0.0
    sw_y = 0.0
    if G[G_SWG_EN] > 0.5 and taut:
        sw_x = G[G_SWG_CP] * (eb - C[C_LP + 1]) + G[G_SWG_CV] * E[E_BETA_D]
        sw_y = G[G_SWG_CP] * (ea - C[C_LP + 0]) + G[G_SWG_CV] * E[E_ALPHA_D]
        if fade < 1.0:
            sw_x *= fade
            sw_y *= fade
    a_cmd[0] += sw_x
    a_cmd[1] += sw_y
    D[D_SWING_ACC + 0] = sw_x
    D[D_SWING_ACC + 1] = sw_y
    ah = math.sqrt(a_cmd[0] ** 2 + a_cmd[1] ** 2)
    if ah > G[G_ACC_LIM]:
        a_cmd[0] *= G[G_ACC_LIM] / ah
        a_cmd[1] *= G[G_ACC_LIM] / ah
        sat = True

    # ---------------- thrust vector with the exact payload inverse ----------------
    Ax = a_cmd[0]
    Ay = a_cmd[1]
    Az = a_cmd[2] + g
    if Az < 0.1 * g:
        Az = 0.1 * g
        sat = True
    Ux = M * Ax
    Uy = M * Ay
    Uz = M * Az
    if taut and m > 0.0:
        sa = math.sin(alpha)
        ca = math.cos(alpha)
        sb = math.sin(beta)
        cb = math.cos(beta)
        nx = sb
        ny = sa * cb
        nz = -ca * cb
        nd2 = E[E_BETA_D] ** 2 + cb * cb * E[E_ALPHA_D] ** 2
        s = m * (nx * Ax + ny * Ay + nz * Az - L * nd2)
        Ux += s * nx
        Uy += s * ny
        Uz += s * nz
    # (payload resting on the ground: the vehicle carries only itself)

    # ---------------- attitude setpoint from the thrust direction ----------------
    psi_d = R[R_YAW]
    un = math.sqrt(Ux * Ux + Uy * Uy + Uz * Uz)
    fx = Ux / un
    fy = Uy / un
    fz = Uz / un
    tilt = math.acos(_clamp(fz, -1.0, 1.0))
    tmax = G[G_TILT]
    if tilt > tmax:
        hn = math.sqrt(fx * fx + fy * fy)
        fx = fx / hn * math.sin(tmax)
        fy = fy / hn * math.sin(tmax)
        fz = math.cos(tmax)
        sat = True
    sp = math.sin(psi_d)
    cp = math.cos(psi_d)
    phi_cmd = math.asin(_clamp(fx * sp - fy * cp, -1.0, 1.0))
    theta_cmd = math.atan2(fx * cp + fy * sp, fz)

    # collective thrust along the current body z axis (cos(theta) bounded away from 0 as in
    # the attitude loop's Euler-rate inversion)
    phi = E[E_EUL + 0]
    theta = E[E_EUL + 1]
    psi = E[E_EUL + 2]
    sphi = math.sin(phi)
    cphi = math.cos(phi)
    cth = math.cos(theta)
    if abs(cth) < 0.1:
        cth = 0.1 if cth >= 0.0 else -0.1
    sth = math.sin(theta)
    b3x = cphi * sth * math.cos(psi) + sphi * math.sin(psi)
    b3y = cphi * sth * math.sin(psi) - sphi * math.cos(psi)
    b3z = cphi * cth
    thrust = Ux * b3x + Uy * b3y + Uz * b3z
    if thrust < 0.0:
        thrust = 0.0

    sat_att, tx, ty, tz = attitude_to_motors(C, G, E, phi_cmd, theta_cmd, psi_d, thrust, frozen,
                                             dt, h, u_out, D)
    if sat_att:
        sat = True
    C[C_SAT] = 1.0 if sat else 0.0
    # the vertical acceleration the z disturbance observer expects at the next step: the
    # commanded specific force scaled by the share of the commanded collective that the
    # internal motor model delivers (its lag, and any clipping of the commands sent)
    t_model = C[C_THAT + 0] + C[C_THAT + 1] + C[C_THAT + 2] + C[C_THAT + 3]
    C[C_DOB + 0] = (t_model / thrust) * Az - g if thrust > 1e-6 else -g

    for i in range(6):
        nrm = 0.0
        for k in range(N_NODES):
            nrm += C[C_W + N_NODES * i + k] ** 2
        D[D_WNORM + i] = math.sqrt(nrm)
    D[D_SAT] = 1.0 if sat else 0.0
    D[D_PAY + 0] = m
    D[D_PAY + 1] = L
    D[D_THRUST] = thrust
    D[D_TAU + 0] = tx
    D[D_TAU + 1] = ty
    D[D_TAU + 2] = tz
