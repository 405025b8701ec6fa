"""State estimator: IMU + motion capture (+ payload marker) -> position, velocity, attitude,
body rates, payload swing and swing rates. Compiled; stepped at the control rate in sim time.

Sensor input ``S`` (autopilot's own copy of the sensor-frame layout; world ENU, body FLU, SI)::

    S[0] t_s  S[1:4] specific force FLU m/s^2  S[4:7] gyro FLU rad/s  S[7:10] mag FLU gauss
    S[10] pressure hPa  S[11] temperature C  S[12] pressure altitude m
    S[13] mocap sample time s (-1: none yet)  S[14:17] mocap position ENU m
    S[17:21] mocap attitude [w, x, y, z] FLU->ENU  S[21:24] payload marker position ENU m
    S[24] alpha rad  S[25] beta rad (from the markers)

Filters (fixed-gain observers, gains placed as triple/double real poles):
* attitude: gyro integration (bias-corrected), corrected by the mocap attitude; gyro bias
  estimated from the same innovation;
* position/velocity: strapdown prediction with the accelerometer (R f - g e_z), corrected by the
  mocap position with a third-order observer (position, velocity, accelerometer bias);
* swing: the exact pendulum kinematics of MODEL.md 2.1 driven by the measured specific force
  (alpha'' = 2 tan b a' b' - (dn/da).f / (L cos^2 b), beta'' = -sb cb a'^2 - (dn/db).f / L),
  corrected by the marker angles.
Every mocap correction is applied against the estimate stored at the sample instant (latency
compensation over a history ring). The rope counts as taut while the payload marker is off the
ground, below the vehicle and at least ``SLACK_FRACTION`` of the rope length away from it; a
marker off the ground but closer is a slack rope (ES_ROPE / E_ROPE: 0 on the ground, 1 taut,
2 slack). The rope length is the one :mod:`autopilot.payload_id` identifies in flight (ES_PID_L),
Q_L until it has one. While the rope is not taut the swing angles follow the markers and mean
nothing (the cascade and the flight report ignore them there).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from qball_common.jit_inner import ERROR_MODEL, inner_njit

from .control.layout import (
    E_ACC, E_ALPHA, E_ALPHA_D, E_BETA, E_BETA_D, E_EUL, E_OMEGA, E_PAY_L, E_PAY_M, E_POS, E_ROPE,
    E_TAUT, E_VEL,
)

# the flat-array layouts (sensor input I_*, state ES_*, history row H_*, gains Q_*)
from .layout import (  # noqa: E402,F401  (re-exported)
    ESTATE, HIST_ROW, HIST_ROWS, INPUT, QGAINS,
    I_T, I_ACC, I_GYRO, I_MAG, I_PRESS, I_TEMP, I_BARO_ALT, I_MOC_T, I_MOC_POS, I_MOC_QUAT,
    I_PAY_POS, I_ALPHA, I_BETA, N_INPUT,
    H_T, H_POS, H_QUAT, H_ALPHA, H_BETA, HIST_W,
    ES_POS, ES_VEL, ES_Q, ES_GB, ES_AB, ES_SW, ES_MOC_T, ES_INIT, ES_T, ES_TAUT, ES_HIDX,
    ES_LAST_MOC_WALL, ES_SWB, ES_ROPE, ES_PID_L, ES_PID_M, ES_HIST, N_ESTATE,
    Q_W_POS, Q_W_ATT, Q_W_GB, Q_W_SW, Q_L, Q_G, Q_TAUT_Z, N_QGAIN,
)

DEFAULT_GAINS = np.array([12.0, 5.0, 0.2, 12.0, 0.4, 9.81, 0.03])

#: a payload marker off the ground nearer to the vehicle than this share of the rope length
#: hangs on a slack rope
SLACK_FRACTION = 0.5
#: the estimate is valid while the newest motion-capture sample is younger than this (sim s),
#: and the estimator (re)starts only from such a sample
MOCAP_VALID_S = 0.5
ROPE_ON_GROUND = 0.0
ROPE_TAUT = 1.0
ROPE_SLACK = 2.0


@inner_njit
def _quat_mul(aw, ax, ay, az, bw, bx, by, bz):
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


@inner_njit
def _rot(qw, qx, qy, qz, vx, vy, vz):
    """R(q) v, q body->world."""
    r00 = 1.0 - 2.0 * (qy * qy + qz * qz)
    r01 = 2.0 * (qx * qy - qw * qz)
    r02 = 2.0 * (qx * qz + qw * qy)
    r10 = 2.0 * (qx * qy + qw * qz)
    r11 = 1.0 - 2.0 * (qx * qx + qz * qz)
    r12 = 2.0 * (qy * qz - qw * qx)
    r20 = 2.0 * (qx * qz - qw * qy)
    r21 = 2.0 * (qy * qz + qw * qx)
    r22 = 1.0 - 2.0 * (qx * qx + qy * qy)
    return (r00 * vx + r01 * vy + r02 * vz, r10 * vx + r11 * vy + r12 * vz,
            r20 * vx + r21 * vy + r22 * vz)


@inner_njit
def _hist_interp(ES, t, out):
    """Estimate at time ``t`` interpolated between the two history rows that bracket it
    (nearest end row outside the stored span). ``out`` (HIST_W - H_POS): the row from H_POS
    on (pos, quat, alpha, beta).
    Returns False when the history is empty."""
    lo = -1
    hi = -1
    t_lo = -1e300
    t_hi = 1e300
    oldest = -1
    t_old = 1e300
    newest = -1
    t_new = -1e300
    for k in range(HIST_ROWS):
        base = ES_HIST + HIST_W * k
        tk = ES[base + H_T]
        if tk < 0.0:
            continue
        if tk <= t and tk > t_lo:
            t_lo = tk
            lo = k
        if tk >= t and tk < t_hi:
            t_hi = tk
            hi = k
        if tk < t_old:
            t_old = tk
            oldest = k
        if tk > t_new:
            t_new = tk
            newest = k
    if newest < 0:
        return False
    if lo < 0:
        lo = oldest
        hi = oldest
    elif hi < 0:
        lo = newest
        hi = newest
    a = ES_HIST + HIST_W * lo
    b = ES_HIST + HIST_W * hi
    w = 0.0
    if hi != lo and ES[b + H_T] > ES[a + H_T]:
        w = (t - ES[a + H_T]) / (ES[b + H_T] - ES[a + H_T])
    for i in range(HIST_W - H_POS):
        out[i] = (1.0 - w) * ES[a + H_POS + i] + w * ES[b + H_POS + i]
    return True


@inner_njit
def _hist_store(ES, row, t, qw, qx, qy, qz):
    base = ES_HIST + HIST_W * row
    ES[base + H_T] = t
    for i in range(3):
        ES[base + H_POS + i] = ES[ES_POS + i]
    ES[base + H_QUAT + 0] = qw
    ES[base + H_QUAT + 1] = qx
    ES[base + H_QUAT + 2] = qy
    ES[base + H_QUAT + 3] = qz
    ES[base + H_ALPHA] = ES[ES_SW + 0]
    ES[base + H_BETA] = ES[ES_SW + 1]


@njit(cache=True, no_cfunc_wrapper=True, error_model=ERROR_MODEL)
def estimator_step(ES, Q, S, dt, E_out):
    """Advance the estimate by ``dt`` with the sensor frame ``S``; write the controller's
    estimate vector ``E_out`` (layout E_* of autopilot.control.layout). Returns True while
    the estimate is valid (mocap received within the last :data:`MOCAP_VALID_S`). It starts
    (and starts again after a reset) only from a sample that recent: a stale one would make an
    estimate valid that is not (during a motion-capture loss, after a numerical fault)."""
    g = Q[Q_G]
    if ES[ES_INIT] < 0.5:
        if S[I_MOC_T] < 0.0 or S[I_T] - S[I_MOC_T] >= MOCAP_VALID_S:
            return False
        for i in range(3):
            ES[ES_POS + i] = S[I_MOC_POS + i]
            ES[ES_VEL + i] = 0.0
            ES[ES_GB + i] = 0.0
            ES[ES_AB + i] = 0.0
        for i in range(4):
            ES[ES_Q + i] = S[I_MOC_QUAT + i]
        ES[ES_SW + 0] = S[I_ALPHA]
        ES[ES_SW + 1] = S[I_BETA]
        ES[ES_SW + 2] = 0.0
        ES[ES_SW + 3] = 0.0
        ES[ES_SWB + 0] = 0.0
        ES[ES_SWB + 1] = 0.0
        ES[ES_MOC_T] = S[I_MOC_T]
        ES[ES_LAST_MOC_WALL] = S[I_T]
        for k in range(HIST_ROWS):
            ES[ES_HIST + HIST_W * k + H_T] = -1.0
        ES[ES_HIDX] = 0.0
        ES[ES_INIT] = 1.0

    # ---- prediction: attitude from the gyro ----
    p = S[I_GYRO + 0] - ES[ES_GB + 0]
    q = S[I_GYRO + 1] - ES[ES_GB + 1]
    r = S[I_GYRO + 2] - ES[ES_GB + 2]
    qw = ES[ES_Q + 0]
    qx = ES[ES_Q + 1]
    qy = ES[ES_Q + 2]
    qz = ES[ES_Q + 3]
    ang = math.sqrt(p * p + q * q + r * r) * dt
    if ang > 1e-12:
        s = math.sin(0.5 * ang) / (ang / dt)
        dw = math.cos(0.5 * ang)
        qw, qx, qy, qz = _quat_mul(qw, qx, qy, qz, dw, p * s, q * s, r * s)

    # ---- prediction: position / velocity from the accelerometer ----
    fx, fy, fz = _rot(qw, qx, qy, qz, S[I_ACC + 0], S[I_ACC + 1], S[I_ACC + 2])
    ax = fx - ES[ES_AB + 0]
    ay = fy - ES[ES_AB + 1]
    az = fz - ES[ES_AB + 2] - g
    ES[ES_POS + 0] += ES[ES_VEL + 0] * dt + 0.5 * ax * dt * dt
    ES[ES_POS + 1] += ES[ES_VEL + 1] * dt + 0.5 * ay * dt * dt
    ES[ES_POS + 2] += ES[ES_VEL + 2] * dt + 0.5 * az * dt * dt
    ES[ES_VEL + 0] += ax * dt
    ES[ES_VEL + 1] += ay * dt
    ES[ES_VEL + 2] += az * dt

    # ---- prediction: swing (exact pendulum kinematics driven by the specific force) ----
    L = ES[ES_PID_L] if ES[ES_PID_L] > 0.0 else Q[Q_L]
    al = ES[ES_SW + 0]
    be = ES[ES_SW + 1]
    ald = ES[ES_SW + 2]
    bed = ES[ES_SW + 3]
    sa = math.sin(al)
    ca = math.cos(al)
    sb = math.sin(be)
    cb = math.cos(be)
    if cb < 0.2:
        cb = 0.2
    sfx = fx - ES[ES_AB + 0]
    sfy = fy - ES[ES_AB + 1]
    sfz = fz - ES[ES_AB + 2]
    taut = ES[ES_TAUT] > 0.5
    if taut:
        dna = ca * cb * sfy + sa * cb * sfz
        dnb = cb * sfx - sa * sb * sfy + ca * sb * sfz
        aldd = 2.0 * (sb / cb) * ald * bed - dna / (L * cb * cb) + ES[ES_SWB + 0]
        bedd = -sb * cb * ald * ald - dnb / L + ES[ES_SWB + 1]
    else:
        aldd = 0.0
        bedd = 0.0
    ES[ES_SW + 0] = al + ald * dt + 0.5 * aldd * dt * dt
    ES[ES_SW + 1] = be + bed * dt + 0.5 * bedd * dt * dt
    ES[ES_SW + 2] = ald + aldd * dt
    ES[ES_SW + 3] = bed + bedd * dt

    # the prediction for this instant joins the history (so a zero-latency sample compares
    # with it), then a new delayed mocap sample is compared with the estimate interpolated at
    # its sample time
    h = ES[ES_HIDX]
    # an index from a float: never out of bounds, even from a corrupted (NaN) state
    row_now = int(h) if 0.0 <= h < HIST_ROWS else 0
    _hist_store(ES, row_now, S[I_T], qw, qx, qy, qz)
    ES[ES_HIDX] = float((row_now + 1) % HIST_ROWS)
    t_m = S[I_MOC_T]
    if t_m > ES[ES_MOC_T] + 1e-9:
        ES[ES_MOC_T] = t_m
        ES[ES_LAST_MOC_WALL] = S[I_T]
        dtm = 0.01
        hv = np.empty(HIST_W - H_POS)  # a history row from H_POS on: hv[k] = row[H_POS + k]
        _hist_interp(ES, t_m, hv)
        hp0 = hv[H_POS - H_POS + 0]
        hp1 = hv[H_POS - H_POS + 1]
        hp2 = hv[H_POS - H_POS + 2]
        hq = H_QUAT - H_POS
        hn = math.sqrt(hv[hq + 0] ** 2 + hv[hq + 1] ** 2 + hv[hq + 2] ** 2 + hv[hq + 3] ** 2)
        hqw = hv[hq + 0] / hn
        hqx = hv[hq + 1] / hn
        hqy = hv[hq + 2] / hn
        hqz = hv[hq + 3] / hn
        hal = hv[H_ALPHA - H_POS]
        hbe = hv[H_BETA - H_POS]
        w = Q[Q_W_POS]
        l1 = 3.0 * w * dtm
        l2 = 3.0 * w * w * dtm
        l3 = w * w * w * dtm
        for i, hp in ((0, hp0), (1, hp1), (2, hp2)):
            nu = S[I_MOC_POS + i] - hp
            ES[ES_POS + i] += l1 * nu
            ES[ES_VEL + i] += l2 * nu
            ES[ES_AB + i] -= l3 * nu
        # attitude innovation: small rotation from the estimate (at t_m) to the measurement
        mw = S[I_MOC_QUAT + 0]
        mx = S[I_MOC_QUAT + 1]
        my = S[I_MOC_QUAT + 2]
        mz = S[I_MOC_QUAT + 3]
        ew, ex, ey, ez = _quat_mul(hqw, -hqx, -hqy, -hqz, mw, mx, my, mz)
        if ew < 0.0:
            ew = -ew
            ex = -ex
            ey = -ey
            ez = -ez
        dthx = 2.0 * ex
        dthy = 2.0 * ey
        dthz = 2.0 * ez
        ka = min(1.0, Q[Q_W_ATT] * dtm)
        kb = Q[Q_W_GB] * Q[Q_W_ATT] * dtm
        cw, cx, cy, cz = _quat_mul(qw, qx, qy, qz, 1.0, 0.5 * ka * dthx, 0.5 * ka * dthy,
                                   0.5 * ka * dthz)
        qw, qx, qy, qz = cw, cx, cy, cz
        ES[ES_GB + 0] -= kb * dthx
        ES[ES_GB + 1] -= kb * dthy
        ES[ES_GB + 2] -= kb * dthz
        # payload: taut detection and swing correction
        off_ground = S[I_PAY_POS + 2] > Q[Q_TAUT_Z]
        pdx = S[I_PAY_POS + 0] - S[I_MOC_POS + 0]
        pdy = S[I_PAY_POS + 1] - S[I_MOC_POS + 1]
        pdz = S[I_PAY_POS + 2] - S[I_MOC_POS + 2]
        stretched = pdx * pdx + pdy * pdy + pdz * pdz >= (SLACK_FRACTION * L) ** 2
        lifted = off_ground and pdz < 0.0 and stretched
        if lifted and not taut:
            ES[ES_SW + 0] = S[I_ALPHA]
            ES[ES_SW + 1] = S[I_BETA]
            ES[ES_SW + 2] = 0.0
            ES[ES_SW + 3] = 0.0
            ES[ES_SWB + 0] = 0.0
            ES[ES_SWB + 1] = 0.0
        elif lifted:
            # third-order observer per angle: angle, rate and a constant angular-acceleration
            # bias (the payload's drag, which the pendulum model does not know)
            ws = Q[Q_W_SW]
            k1 = 3.0 * ws * dtm
            k2 = 3.0 * ws * ws * dtm
            k3 = ws * ws * ws * dtm
            nua = S[I_ALPHA] - hal
            nub = S[I_BETA] - hbe
            ES[ES_SW + 0] += k1 * nua
            ES[ES_SW + 1] += k1 * nub
            ES[ES_SW + 2] += k2 * nua
            ES[ES_SW + 3] += k2 * nub
            ES[ES_SWB + 0] += k3 * nua
            ES[ES_SWB + 1] += k3 * nub
        else:
            ES[ES_SW + 0] = S[I_ALPHA]
            ES[ES_SW + 1] = S[I_BETA]
            ES[ES_SW + 2] = 0.0
            ES[ES_SW + 3] = 0.0
        ES[ES_TAUT] = 1.0 if lifted else 0.0
        ES[ES_ROPE] = ROPE_TAUT if lifted else (ROPE_SLACK if off_ground else ROPE_ON_GROUND)

    nq = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw /= nq
    qx /= nq
    qy /= nq
    qz /= nq
    ES[ES_Q + 0] = qw
    ES[ES_Q + 1] = qx
    ES[ES_Q + 2] = qy
    ES[ES_Q + 3] = qz
    ES[ES_T] = S[I_T]

    # the history row of this instant holds the corrected estimate
    _hist_store(ES, row_now, S[I_T], qw, qx, qy, qz)

    # ---- controller estimate ----
    for i in range(3):
        E_out[E_POS + i] = ES[ES_POS + i]
        E_out[E_VEL + i] = ES[ES_VEL + i]
    E_out[E_EUL + 0] = math.atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy))
    sp = 2.0 * (qw * qy - qz * qx)
    if sp > 1.0:
        sp = 1.0
    elif sp < -1.0:
        sp = -1.0
    E_out[E_EUL + 1] = math.asin(sp)
    E_out[E_EUL + 2] = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    E_out[E_OMEGA + 0] = p
    E_out[E_OMEGA + 1] = q
    E_out[E_OMEGA + 2] = r
    E_out[E_ALPHA] = ES[ES_SW + 0]
    E_out[E_BETA] = ES[ES_SW + 1]
    E_out[E_ALPHA_D] = ES[ES_SW + 2]
    E_out[E_BETA_D] = ES[ES_SW + 3]
    E_out[E_TAUT] = ES[ES_TAUT]
    E_out[E_ROPE] = ES[ES_ROPE]
    # the payload in use (autopilot.payload_id updates it next; L = 0: none yet)
    E_out[E_PAY_M] = ES[ES_PID_M]
    E_out[E_PAY_L] = ES[ES_PID_L]
    # the measured acceleration of this step's prediction (specific force in the world frame,
    # bias-corrected, gravity removed), without the motion-capture corrections
    E_out[E_ACC + 0] = ax
    E_out[E_ACC + 1] = ay
    E_out[E_ACC + 2] = az
    return S[I_T] - ES[ES_LAST_MOC_WALL] < MOCAP_VALID_S


def new_estimator_state() -> np.ndarray:
    return np.zeros(N_ESTATE)
