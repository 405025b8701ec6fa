"""Compiled physics of the QBall2 + rope payload (MODEL.md section 2), over the flat arrays of
:mod:`sitl.layout`.

The step reads as a pipeline: wind -> forces (thrust, drag) -> constrained accelerations (rope,
ground) -> RK4 -> rope/ground events -> time.

Translation and swing are integrated in Cartesian coordinates (vehicle position r, payload
position r1) with the rope as a unilateral constraint |r1 - r| <= L. While the rope is taut
its tension is the exact closed form of MODEL.md 2.1,

    F = (m M / (M + m)) [ |d'|^2 / L + n . (F_p/m - (U + F_q)/M) ],   n = (r1 - r)/L,

which is the 5x5 mass-matrix solution of the (alpha, beta) chart written without the chart:
it has no singularity at beta = +-90 deg and the same state holds a slack rope. Tension, ground
normal forces and their complementarity (a rope only pulls, the ground only pushes) are solved
together as a 3x3 linear complementarity problem by enumeration. After each step the rope
length is restored by a centre-of-mass-preserving projection (momentum and potential energy
unchanged) and a rope that comes taut again takes an inelastic jerk: the relative velocity
along the rope is removed by an internal impulse, which conserves total momentum and never
adds energy (the same impulse removes the tiny relative velocity along a taut rope that the
integration leaves). A rope at full length whose ends approach each other is slack.

Attitude: quaternion body FLU -> world ENU, I w' = tau - w x I w, with the rotor torques of
eq. (21). Motors: first-order lag T' = w_m (Mt u - T), u clipped to [0, 1].
Ground: the plane z = 0 (vehicle reference point and payload), unilateral normal force,
Coulomb friction with stick and slip, a level-restoring torque while the vehicle rests on it,
and inelastic touchdown (the downward velocity is removed; nothing goes below z = 0).

Friction (see :func:`_friction`). A body in contact whose horizontal velocity is exactly zero
at the start of a step sticks while the horizontal force on it is at most mu_s N: its
horizontal acceleration is exactly zero in every RK4 stage, so a resting body does not move at
all (no creep: a regularised Coulomb law, velocity-proportional below a small speed, lets a
constant force push a body at force / damping rate forever). Beyond mu_s N it breaks away
along the force against mu_k N. A sliding body feels mu_k N against its velocity at the start
of the step, the same direction in all four stages (friction is discontinuous at v = 0, and
RK4 stages that straddle it chatter or settle on a spurious steady slide); when that velocity
reverses within a step the body has stopped, and its horizontal velocity is set to exactly
zero, i.e. it sticks again. Stick is a property of the state (in contact, horizontal velocity
exactly zero), not a separate flag, so lifting off leaves it by itself. While a stuck body
hangs on a taut rope, the rope tension is solved with that body's horizontal motion blocked,
and the rope's length projection and jerk move it only vertically (the ground and friction
take the horizontal part). Sliding friction is applied after the contact LCP (it does not
enter the rope tension of that stage).
"""
from __future__ import annotations

import math

import numpy as np
from numba import boolean, float64, int64, njit, void

from qball_common.jit_inner import ERROR_MODEL, inner_njit

from .layout import (
    MB_POS, MB_PPOS, MB_QUAT, MB_T, NZ_MOCAP, NZ_TURB, P_MOCAP_ATT_N, P_MOCAP_EVERY, P_MOCAP_POS_N,
    P_PAY_POS_N,
    A_ACCEL, A_CONTACT, A_MEAN_WIND, A_NORMAL, A_PCONTACT, A_TAUT, A_TENSION, A_WIND,
    GUST_WIDTH, N_DYN, P_ARM, P_CDA_H, P_CDA_P, P_CDA_V, P_DT, P_FIXED, P_G, P_GROUND,
    P_GROUND_C, P_GROUND_K, P_IXX, P_IYY, P_IZZ, P_MASS, P_MT, P_MU, P_MU_STATIC, P_MY,
    P_PAYLOAD, P_PMASS,
    P_RHO, P_ROPE, P_WM, STATUS_BAD_COMMAND, STATUS_NONFINITE, STATUS_OK, T_C, T_CHOL, T_PHI, T_X,
    W_DIR,
    W_DIR_PERIOD, W_DIR_VAR, W_GUST0, W_N_GUSTS, W_ONSET, W_RAMP, W_SPD_PERIOD, W_SPD_VAR,
    W_SPEED, W_TURB, X_STEP, X_POS, X_VEL, X_QUAT, X_OMEGA, X_THRUST, X_PPOS, X_PVEL,
    NZ_MOCAP_ATT, NZ_MOCAP_PAY, GUST_START, GUST_RISE, GUST_HOLD, GUST_PEAK, GUST_DIR, N_TURB,
)
from .sensors import read_sensors, rotation_from_quat
from .turbulence import dryden_advance, gust_1cos

SCRATCH_ROWS = 7
#: the row of :func:`advance`'s work array that holds the wind, the mean wind and the turbulence
#: at the vehicle (columns 0-2, 3-5, 6-8) of the last step
SCRATCH_WIND = 6
GROUND_TOL_M = 1e-9  # a body at z <= this is in contact with the ground
ROPE_TOL_M = 1e-9  # a rope within this of its length counts as taut

# Explicit signatures of the helpers that callers reach with constant arguments: without one,
# numba compiles a separate specialisation for every literal (``store`` False / True, the
# index of each body), each as long to compile as the first. One signature, one compile.
_F8 = float64[::1]
_RHS_STEP_SIG = void(_F8, _F8, _F8, _F8, boolean, _F8, _F8, boolean, float64, float64, float64,
                     float64)
_STOP_SIG = boolean(_F8, int64, float64, float64)


@inner_njit
def wind_at(t_s, W, TD, noise_row, out_wind, out_mean, turb):
    """Advance the turbulence filter by one physics step and write the total wind (world ENU,
    m/s) into ``out_wind`` and the mean wind into ``out_mean``; ``turb`` (3,) is scratch."""
    # Dryden filter: x <- phi x + chol noise (always advanced, so the noise stream is
    # consumed one row per physics step whatever the wind settings: determinism).
    dryden_advance(TD[T_X:T_PHI], TD[T_PHI:T_CHOL].reshape(5, 5),
                   TD[T_CHOL:T_C].reshape(5, 5), TD[T_C:N_TURB].reshape(3, 5),
                   noise_row[NZ_TURB:NZ_MOCAP], turb)
    tu = turb[0]
    tv = turb[1]
    tw = turb[2]

    mx = 0.0
    my = 0.0
    wx = 0.0
    wy = 0.0
    wz = 0.0
    tau = t_s - W[W_ONSET]
    if W[W_SPEED] > 0.0 and tau >= 0.0:
        ramp_len = W[W_RAMP]
        if ramp_len > 0.0 and tau < ramp_len:
            ramp = 0.5 * (1.0 - math.cos(math.pi * tau / ramp_len))
        else:
            ramp = 1.0
        spd = W[W_SPEED] * ramp
        if W[W_SPD_PERIOD] > 0.0:
            spd *= 1.0 + W[W_SPD_VAR] * math.sin(2.0 * math.pi * tau / W[W_SPD_PERIOD])
        direction = W[W_DIR]
        if W[W_DIR_PERIOD] > 0.0:
            direction += W[W_DIR_VAR] * math.sin(2.0 * math.pi * tau / W[W_DIR_PERIOD])
        c = math.cos(direction)
        s = math.sin(direction)
        mx = spd * c
        my = spd * s
        wx = mx
        wy = my
        if W[W_TURB] > 0.0:
            wx += ramp * (tu * c - tv * s)
            wy += ramp * (tu * s + tv * c)
            wz += ramp * tw
    n_g = int(W[W_N_GUSTS])
    for k in range(n_g):
        base = W_GUST0 + GUST_WIDTH * k
        gs = gust_1cos(t_s, W[base + GUST_START], W[base + GUST_RISE], W[base + GUST_HOLD],
                       W[base + GUST_PEAK])
        if gs != 0.0:
            wx += gs * math.cos(W[base + GUST_DIR])
            wy += gs * math.sin(W[base + GUST_DIR])
    out_wind[0] = wx
    out_wind[1] = wy
    out_wind[2] = wz
    out_mean[0] = mx
    out_mean[1] = my
    out_mean[2] = 0.0


@inner_njit
def _solve_lcp(A, c, cand, lam, sol):
    """Solve the linear complementarity problem w = A lam + c >= 0, lam >= 0, lam.w = 0 over
    the candidate constraints ``cand`` (bit i set: constraint i may be active) by enumeration
    of the active sets (at most 8). ``A`` is 3x3 symmetric positive semi-definite, flat in row
    order (A[i, j] = A[3 i + j]). Writes ``lam``; returns True on success. ``sol``
    (float64[3]) is a work array of the caller (an allocation per active set tried cost more
    than the solve: the payload rests on the ground for the first seconds of every flight;
    scalars and flat arrays instead of small 2-D and index arrays: each kind of array numba
    allocates is one more compile on a first run)."""
    best_set = -1
    for mask in range(8):
        if mask & ~cand:
            continue
        k = 0
        i0 = 0
        i1 = 0
        for i in range(3):
            if (mask >> i) & 1:
                if k == 0:
                    i0 = i
                elif k == 1:
                    i1 = i
                k += 1
        for i in range(3):
            sol[i] = 0.0
        if k == 1:
            a = A[4 * i0]
            if a <= 1e-300:
                continue
            sol[i0] = -c[i0] / a
        elif k == 2:
            a00 = A[4 * i0]
            a01 = A[3 * i0 + i1]
            a11 = A[4 * i1]
            det = a00 * a11 - a01 * a01
            if abs(det) <= 1e-12 * (a00 * a11 + 1e-300):
                continue
            sol[i0] = (-c[i0] * a11 + c[i1] * a01) / det
            sol[i1] = (-c[i1] * a00 + c[i0] * a01) / det
        elif k == 3:
            det = (A[0] * (A[4] * A[8] - A[5] * A[7])
                   - A[1] * (A[3] * A[8] - A[5] * A[6])
                   + A[2] * (A[3] * A[7] - A[4] * A[6]))
            scale = A[0] * A[4] * A[8] + 1e-300
            if abs(det) <= 1e-12 * scale:
                continue
            inv00 = (A[4] * A[8] - A[5] * A[7]) / det
            inv01 = (A[2] * A[7] - A[1] * A[8]) / det
            inv02 = (A[1] * A[5] - A[2] * A[4]) / det
            inv10 = (A[5] * A[6] - A[3] * A[8]) / det
            inv11 = (A[0] * A[8] - A[2] * A[6]) / det
            inv12 = (A[2] * A[3] - A[0] * A[5]) / det
            inv20 = (A[3] * A[7] - A[4] * A[6]) / det
            inv21 = (A[1] * A[6] - A[0] * A[7]) / det
            inv22 = (A[0] * A[4] - A[1] * A[3]) / det
            sol[0] = -(inv00 * c[0] + inv01 * c[1] + inv02 * c[2])
            sol[1] = -(inv10 * c[0] + inv11 * c[1] + inv12 * c[2])
            sol[2] = -(inv20 * c[0] + inv21 * c[1] + inv22 * c[2])
        valid = True
        for i in range(3):
            active = (mask >> i) & 1
            if active:
                if sol[i] < -1e-12:
                    valid = False
            elif (cand >> i) & 1:
                w = c[i] + A[3 * i] * sol[0] + A[3 * i + 1] * sol[1] + A[3 * i + 2] * sol[2]
                if w < -1e-9:
                    valid = False
        if valid:
            for i in range(3):
                lam[i] = max(sol[i], 0.0)
            best_set = mask
            break
    if best_set < 0:
        lam[0] = 0.0
        lam[1] = 0.0
        lam[2] = 0.0
        return False
    return True


@inner_njit
def _friction(ahx, ahy, v0x, v0y, n_acc, mu_s, mu_k):
    """Horizontal acceleration (ahx, ahy) of a body in contact with friction added. ``ahx,
    ahy``: its horizontal acceleration without friction; ``v0x, v0y``: its horizontal velocity
    at the start of the step; ``n_acc``: its normal force over its mass, m/s^2.

    Stick (v0 exactly zero, |a| <= mu_s n_acc): exactly zero. Break-away (v0 zero, beyond the
    static limit): mu_k n_acc against the force. Slip: mu_k n_acc against v0."""
    if v0x == 0.0 and v0y == 0.0:
        a2 = ahx * ahx + ahy * ahy
        lim = mu_s * n_acc
        if a2 <= lim * lim:
            return 0.0, 0.0
        k = mu_k * n_acc / math.sqrt(a2)
        return ahx - k * ahx, ahy - k * ahy
    v0 = math.hypot(v0x, v0y)  # (no underflow: the direction of a tiny velocity is exact)
    f = mu_k * n_acc
    return ahx - f * (v0x / v0), ahy - f * (v0y / v0)


@inner_njit
def _payload_ground_force(apz, inv_m_p):
    """The ground's normal force on the payload alone in contact under a slack rope (every
    take-off): the contact LCP with its one candidate in closed form, bit for bit what
    :func:`_contact_forces` returns for it (no force when the payload is not pressed into the
    ground, w = apz >= 0 within the solver's tolerance; else the force that holds it,
    Np / m = -apz), at half the cost of a physics step spent in the solver."""
    if apz < -1e-9 and inv_m_p > 1e-300:
        return max(-apz / inv_m_p, 0.0)
    return 0.0


@inner_njit
def _contact_forces(inv_m_p, inv_m_q, nx, ny, nz, apx, apy, apz, aqx, aqy, aqz, dd2, L,
                    rope_on, cont_p, cont_q, v0q_rest, v0p_rest, mu_s):
    """Rope tension and ground normal forces (F, Np, Nq) as a 3x3 LCP (a rope only pulls, the
    ground only pushes). A body that sticks (``v0*_rest``: at rest at the start of the step,
    and its load under the first solution within mu_s N) does not follow the rope sideways:
    then the LCP is solved again with its horizontal acceleration held at zero by friction
    (only its vertical motion answers the rope)."""
    # one float work array (A flat in row order, c, lam, the solver's sol): one allocation per
    # call instead of four plus two per active set tried
    work = np.zeros(18)
    A = work[0:9]
    c = work[9:12]
    lam = work[12:15]
    sol = work[15:18]
    cand = (1 if rope_on else 0) | (2 if cont_p else 0) | (4 if cont_q else 0)
    A[1] = -nz * inv_m_p
    A[2] = nz * inv_m_q
    A[3] = A[1]
    A[4] = inv_m_p
    A[6] = A[2]
    A[8] = inv_m_q
    c[1] = apz
    c[2] = aqz
    blk_p = False
    blk_q = False
    for attempt in range(2):
        kp = inv_m_p * nz * nz if blk_p else inv_m_p
        kq = inv_m_q * nz * nz if blk_q else inv_m_q
        hp = 0.0 if blk_p else 1.0
        hq = 0.0 if blk_q else 1.0
        A[0] = kp + kq
        c[0] = (-(nx * (hp * apx - hq * aqx) + ny * (hp * apy - hq * aqy) + nz * (apz - aqz))
                - dd2 / L)
        _solve_lcp(A, c, cand, lam, sol)
        if attempt == 1 or not rope_on:
            break
        F = lam[0]
        blk_q = (lam[2] > 0.0 and v0q_rest
                 and (aqx + F * nx * inv_m_q) ** 2 + (aqy + F * ny * inv_m_q) ** 2
                 <= (mu_s * lam[2] * inv_m_q) ** 2)
        blk_p = (lam[1] > 0.0 and v0p_rest
                 and (apx - F * nx * inv_m_p) ** 2 + (apy - F * ny * inv_m_p) ** 2
                 <= (mu_s * lam[1] * inv_m_p) ** 2)
        # Blocked, a body has only its vertical motion left, on which the rope and the ground
        # act alike: if the other end cannot move either (test stand, or stuck too) the split
        # between rope and ground is undetermined, and the first solution (the rope anchored,
        # friction only for what the two leave) is kept.
        if not (blk_q or blk_p) or (blk_q and blk_p) or (blk_p and inv_m_q == 0.0):
            break
    return lam[0], lam[1], lam[2]


@njit(cache=True, no_cfunc_wrapper=True, error_model=ERROR_MODEL)
def rhs(X, P, u, wind, taut, dX, aux, store):
    """Time derivative of the dynamic state X[0:N_DYN] into dX. ``taut``: the rope was taut at the
    start of the step. With ``store`` the tension, acceleration, contacts and normal force are
    written to ``aux``. The state is its own start of step (friction: see :func:`rhs_step`)."""
    rhs_step(X, P, u, wind, taut, dX, aux, store, X[X_VEL + 0], X[X_VEL + 1], X[X_PVEL + 0],
             X[X_PVEL + 1])


@inner_njit(_RHS_STEP_SIG)
def rhs_step(X, P, u, wind, taut, dX, aux, store, v0qx, v0qy, v0px, v0py):
    """:func:`rhs` at the RK4 stage state ``X`` of a step that started with the horizontal
    velocities (v0qx, v0qy) of the vehicle and (v0px, v0py) of the payload: whether a body in
    contact sticks, and the direction of sliding friction, come from them (fixed for the whole
    step; see the module docstring). They are scalars, not the start state, because an extra
    array argument costs reference counting in every call: 5-9 % of the whole step."""
    M = P[P_MASS]
    m = P[P_PMASS]
    L = P[P_ROPE]
    g = P[P_G]
    fixed = P[P_FIXED] > 0.5
    has_payload = P[P_PAYLOAD] > 0.5
    ground = P[P_GROUND] > 0.5

    qw = X[X_QUAT + 0]
    qx = X[X_QUAT + 1]
    qy = X[X_QUAT + 2]
    qz = X[X_QUAT + 3]
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = rotation_from_quat(qw, qx, qy, qz)

    t1 = X[X_THRUST + 0]
    t2 = X[X_THRUST + 1]
    t3 = X[X_THRUST + 2]
    t4 = X[X_THRUST + 3]
    tsum = t1 + t2 + t3 + t4
    ux = tsum * r02
    uy = tsum * r12
    uz = tsum * r22

    # --- aerodynamic drag on the vehicle (body-axis drag areas) ---
    vrx = wind[0] - X[X_VEL + 0]
    vry = wind[1] - X[X_VEL + 1]
    vrz = wind[2] - X[X_VEL + 2]
    vmag = math.sqrt(vrx * vrx + vry * vry + vrz * vrz)
    k_d = 0.5 * P[P_RHO] * vmag
    bx = r00 * vrx + r10 * vry + r20 * vrz
    by = r01 * vrx + r11 * vry + r21 * vrz
    bz = r02 * vrx + r12 * vry + r22 * vrz
    fbx = k_d * P[P_CDA_H] * bx
    fby = k_d * P[P_CDA_H] * by
    fbz = k_d * P[P_CDA_V] * bz
    fqx = r00 * fbx + r01 * fby + r02 * fbz
    fqy = r10 * fbx + r11 * fby + r12 * fbz
    fqz = r20 * fbx + r21 * fby + r22 * fbz

    inv_m_q = 0.0 if fixed else 1.0 / M
    aqx = (ux + fqx) * inv_m_q
    aqy = (uy + fqy) * inv_m_q
    aqz = (uz + fqz) * inv_m_q - (0.0 if fixed else g)

    # --- payload drag ---
    apx = 0.0
    apy = 0.0
    apz = 0.0
    nx = 0.0
    ny = 0.0
    nz = -1.0
    dd2 = 0.0
    if has_payload:
        pvrx = wind[0] - X[X_PVEL + 0]
        pvry = wind[1] - X[X_PVEL + 1]
        pvrz = wind[2] - X[X_PVEL + 2]
        pk = 0.5 * P[P_RHO] * P[P_CDA_P] * math.sqrt(pvrx * pvrx + pvry * pvry + pvrz * pvrz)
        apx = pk * pvrx / m
        apy = pk * pvry / m
        apz = pk * pvrz / m - g
        dx = X[X_PPOS + 0] - X[X_POS + 0]
        dy = X[X_PPOS + 1] - X[X_POS + 1]
        dz = X[X_PPOS + 2] - X[X_POS + 2]
        dist = math.sqrt(dx * dx + dy * dy + dz * dz)
        if dist > 1e-12:
            nx = dx / dist
            ny = dy / dist
            nz = dz / dist
        ddx = X[X_PVEL + 0] - X[X_VEL + 0]
        ddy = X[X_PVEL + 1] - X[X_VEL + 1]
        ddz = X[X_PVEL + 2] - X[X_VEL + 2]
        dd2 = ddx * ddx + ddy * ddy + ddz * ddz

    # --- constraint forces: rope tension F, payload normal Np, vehicle normal Nq ---
    rope_on = has_payload and taut
    cont_p = has_payload and ground and X[X_PPOS + 2] <= GROUND_TOL_M
    cont_q = ground and (not fixed) and X[X_POS + 2] <= GROUND_TOL_M
    F = 0.0
    Np = 0.0
    Nq = 0.0
    inv_m_p = 1.0 / m if has_payload else 0.0
    if rope_on and not cont_p and not cont_q:
        # fast path: closed-form tension (MODEL.md 2.1), clamped: a rope only pulls
        k_r = inv_m_p + inv_m_q
        F = (dd2 / L + nx * (apx - aqx) + ny * (apy - aqy) + nz * (apz - aqz)) / k_r
        if F < 0.0:
            F = 0.0
    elif cont_p and not rope_on and not cont_q:
        Np = _payload_ground_force(apz, inv_m_p)
    elif rope_on or cont_p or cont_q:
        F, Np, Nq = _contact_forces(inv_m_p, inv_m_q, nx, ny, nz, apx, apy, apz, aqx, aqy, aqz,
                                    dd2, L, rope_on, cont_p, cont_q,
                                    v0qx == 0.0 and v0qy == 0.0, v0px == 0.0 and v0py == 0.0,
                                    P[P_MU_STATIC])

    ax = aqx + F * nx * inv_m_q
    ay = aqy + F * ny * inv_m_q
    az = aqz + (F * nz + Nq) * inv_m_q
    a1x = apx - F * nx * inv_m_p
    a1y = apy - F * ny * inv_m_p
    a1z = apz + (Np - F * nz) * inv_m_p
    # an active contact holds its body's vertical acceleration at exactly 0 (w = 0 in the LCP);
    # the sum above leaves a rounding residual of ~1e-15 m/s^2 that lifts a resting body
    if Nq > 0.0:
        az = 0.0
    if Np > 0.0:
        a1z = 0.0
    # Coulomb friction, stick or slip (see _friction and the module docstring)
    if Nq > 0.0:
        ax, ay = _friction(ax, ay, v0qx, v0qy, Nq * inv_m_q, P[P_MU_STATIC], P[P_MU])
    if Np > 0.0:
        a1x, a1y = _friction(a1x, a1y, v0px, v0py, Np * inv_m_p, P[P_MU_STATIC], P[P_MU])

    # --- attitude: rotor torques (eq. 21), gyroscopic coupling, ground restoring torque ---
    p = X[X_OMEGA + 0]
    q = X[X_OMEGA + 1]
    r = X[X_OMEGA + 2]
    l_arm = P[P_ARM]
    taux = l_arm * (t3 - t4)
    tauy = l_arm * (t1 - t2)
    tauz = (P[P_MY] / P[P_MT]) * (t1 + t2 - t3 - t4)
    if Nq > 0.0:
        share = min(1.0, Nq / (M * g))
        # world tilt axis b3 x e_z = (r12, -r02, 0), rotated into the body frame
        kx = P[P_GROUND_K] * share
        cg = P[P_GROUND_C] * share
        taux += kx * (r00 * r12 - r10 * r02) - cg * p
        tauy += kx * (r01 * r12 - r11 * r02) - cg * q
        tauz += -cg * r
    ixx = P[P_IXX]
    iyy = P[P_IYY]
    izz = P[P_IZZ]
    dp = (taux - (q * izz * r - r * iyy * q)) / ixx
    dq = (tauy - (r * ixx * p - p * izz * r)) / iyy
    dr = (tauz - (p * iyy * q - q * ixx * p)) / izz

    if fixed:
        for i in range(X_POS, X_THRUST):  # position, velocity, attitude, rates
            dX[i] = 0.0
    else:
        dX[X_POS + 0] = X[X_VEL + 0]
        dX[X_POS + 1] = X[X_VEL + 1]
        dX[X_POS + 2] = X[X_VEL + 2]
        dX[X_VEL + 0] = ax
        dX[X_VEL + 1] = ay
        dX[X_VEL + 2] = az
        dX[X_QUAT + 0] = -0.5 * (qx * p + qy * q + qz * r)
        dX[X_QUAT + 1] = 0.5 * (qw * p + qy * r - qz * q)
        dX[X_QUAT + 2] = 0.5 * (qw * q + qz * p - qx * r)
        dX[X_QUAT + 3] = 0.5 * (qw * r + qx * q - qy * p)
        dX[X_OMEGA + 0] = dp
        dX[X_OMEGA + 1] = dq
        dX[X_OMEGA + 2] = dr
    wm = P[P_WM]
    mt = P[P_MT]
    for i in range(4):
        ui = u[i]
        if ui < 0.0:
            ui = 0.0
        elif ui > 1.0:
            ui = 1.0
        dX[X_THRUST + i] = wm * (mt * ui - X[X_THRUST + i])
    if has_payload:
        dX[X_PPOS + 0] = X[X_PVEL + 0]
        dX[X_PPOS + 1] = X[X_PVEL + 1]
        dX[X_PPOS + 2] = X[X_PVEL + 2]
        dX[X_PVEL + 0] = a1x
        dX[X_PVEL + 1] = a1y
        dX[X_PVEL + 2] = a1z
    else:
        for i in range(3):
            dX[X_PPOS + i] = dX[X_POS + i]
            dX[X_PVEL + i] = dX[X_VEL + i]
    if store:
        aux[A_TENSION] = F
        aux[A_TAUT] = 1.0 if (rope_on and F > 0.0) else 0.0
        aux[A_CONTACT] = 1.0 if Nq > 0.0 else 0.0
        aux[A_PCONTACT] = 1.0 if Np > 0.0 else 0.0
        aux[A_ACCEL + 0] = dX[X_VEL + 0]
        aux[A_ACCEL + 1] = dX[X_VEL + 1]
        aux[A_ACCEL + 2] = dX[X_VEL + 2]
        aux[A_NORMAL] = Nq


@njit(cache=True, no_cfunc_wrapper=True, error_model=ERROR_MODEL)
def rope_is_taut(X, P):
    """The rope is taut when it is at full length and not shortening by more than ROPE_TOL_M
    per step (a rope at full length whose ends approach each other is going slack: it cannot
    pull)."""
    if P[P_PAYLOAD] < 0.5:
        return False
    dx = X[X_PPOS + 0] - X[X_POS + 0]
    dy = X[X_PPOS + 1] - X[X_POS + 1]
    dz = X[X_PPOS + 2] - X[X_POS + 2]
    dist = math.sqrt(dx * dx + dy * dy + dz * dz)
    if dist < P[P_ROPE] - ROPE_TOL_M:
        return False
    vr = (dx * (X[X_PVEL + 0] - X[X_VEL + 0]) + dy * (X[X_PVEL + 1] - X[X_VEL + 1])
          + dz * (X[X_PVEL + 2] - X[X_VEL + 2])) / dist
    return vr * P[P_DT] >= -ROPE_TOL_M


@inner_njit(_STOP_SIG)
def _stop_if_reversed(X, i, v0x, v0y):
    """A body sliding on the ground whose horizontal velocity (X[i], X[i + 1]) turned against
    its velocity at the start of the step (v0x, v0y) has stopped within the step: it sticks
    (velocity exactly zero). Returns True when the body sticks after the step."""
    if v0x == 0.0 and v0y == 0.0:
        return X[i] == 0.0 and X[i + 1] == 0.0
    if X[i] * v0x + X[i + 1] * v0y <= 0.0:
        X[i] = 0.0
        X[i + 1] = 0.0
        return True
    return False


@inner_njit
def _rope_events_stuck(X, P, inv_mq, inv_mp, stuck_q, stuck_p, dist, nx, ny, nz):
    """The rope length projection and jerk of :func:`_events` when a body is stuck on the
    ground: it moves only vertically (ground and friction take the horizontal part), so its
    inverse mass along the rope is inv_m nz^2; as its displacement is not along the rope the
    projection is repeated (it converges quadratically) to bring |d| back to L to rounding."""
    L = P[P_ROPE]
    hq = 0.0 if stuck_q else 1.0
    hp = 0.0 if stuck_p else 1.0
    for it in range(5):
        if it > 0:
            dx = X[X_PPOS + 0] - X[X_POS + 0]
            dy = X[X_PPOS + 1] - X[X_POS + 1]
            dz = X[X_PPOS + 2] - X[X_POS + 2]
            dist = math.sqrt(dx * dx + dy * dy + dz * dz)
            nx = dx / dist
            ny = dy / dist
            nz = dz / dist
        kq = inv_mq * nz * nz if stuck_q else inv_mq
        kp = inv_mp * nz * nz if stuck_p else inv_mp
        k_sum = kq + kp
        if k_sum <= 1e-12 * (inv_mq + inv_mp):  # both stuck, rope level: nothing moves
            return
        if it == 4:  # the last pass only measures the direction for the jerk
            break
        wq = inv_mq / k_sum
        wp = inv_mp / k_sum
        delta = dist - L
        X[X_POS + 0] += hq * wq * delta * nx
        X[X_POS + 1] += hq * wq * delta * ny
        X[X_POS + 2] += wq * delta * nz
        X[X_PPOS + 0] -= hp * wp * delta * nx
        X[X_PPOS + 1] -= hp * wp * delta * ny
        X[X_PPOS + 2] -= wp * delta * nz
    vr = (nx * (X[X_PVEL + 0] - X[X_VEL + 0]) + ny * (X[X_PVEL + 1] - X[X_VEL + 1])
          + nz * (X[X_PVEL + 2] - X[X_VEL + 2]))
    if vr * P[P_DT] > -ROPE_TOL_M:
        j = vr / k_sum
        X[X_VEL + 0] += hq * inv_mq * j * nx
        X[X_VEL + 1] += hq * inv_mq * j * ny
        X[X_VEL + 2] += inv_mq * j * nz
        X[X_PVEL + 0] -= hp * inv_mp * j * nx
        X[X_PVEL + 1] -= hp * inv_mp * j * ny
        X[X_PVEL + 2] -= inv_mp * j * nz


@inner_njit
def _events(X, P, v0qx, v0qy, v0px, v0py):
    """End-of-step events (v0..: the horizontal velocities at the start of the step, as in
    :func:`rhs_step`): quaternion normalisation, friction stops, rope length and jerk,
    ground."""
    nq = math.sqrt(X[X_QUAT + 0] ** 2 + X[X_QUAT + 1] ** 2 + X[X_QUAT + 2] ** 2
                   + X[X_QUAT + 3] ** 2)
    for i in range(X_QUAT, X_QUAT + 4):
        X[i] /= nq
    fixed = P[P_FIXED] > 0.5
    stuck_q = False
    stuck_p = False
    if P[P_GROUND] > 0.5:
        if not fixed and X[X_POS + 2] <= GROUND_TOL_M:
            stuck_q = _stop_if_reversed(X, X_VEL, v0qx, v0qy)
        if P[P_PAYLOAD] > 0.5 and X[X_PPOS + 2] <= GROUND_TOL_M:
            stuck_p = _stop_if_reversed(X, X_PVEL, v0px, v0py)
    if P[P_PAYLOAD] > 0.5:
        L = P[P_ROPE]
        dx = X[X_PPOS + 0] - X[X_POS + 0]
        dy = X[X_PPOS + 1] - X[X_POS + 1]
        dz = X[X_PPOS + 2] - X[X_POS + 2]
        dist = math.sqrt(dx * dx + dy * dy + dz * dz)
        if dist >= L - ROPE_TOL_M and dist > 0.0:
            nx = dx / dist
            ny = dy / dist
            nz = dz / dist
            inv_mq = 0.0 if fixed else 1.0 / P[P_MASS]
            inv_mp = 1.0 / P[P_PMASS]
            if stuck_q or stuck_p:
                _rope_events_stuck(X, P, inv_mq, inv_mp, stuck_q, stuck_p, dist, nx, ny, nz)
            else:
                wq = inv_mq / (inv_mq + inv_mp)
                wp = inv_mp / (inv_mq + inv_mp)
                delta = dist - L
                # centre-of-mass-preserving projection back onto |d| = L
                X[X_POS + 0] += wq * delta * nx
                X[X_POS + 1] += wq * delta * ny
                X[X_POS + 2] += wq * delta * nz
                X[X_PPOS + 0] -= wp * delta * nx
                X[X_PPOS + 1] -= wp * delta * ny
                X[X_PPOS + 2] -= wp * delta * nz
                vr = (nx * (X[X_PVEL + 0] - X[X_VEL + 0]) + ny * (X[X_PVEL + 1] - X[X_VEL + 1])
                      + nz * (X[X_PVEL + 2] - X[X_VEL + 2]))
                if vr * P[P_DT] > -ROPE_TOL_M:
                    # taut (see rope_is_taut): remove the relative velocity along the rope by
                    # an internal impulse (momentum conserved, energy only removed). For
                    # vr > 0 this is the inelastic jerk of a rope coming taut; for a tiny
                    # vr < 0 it is the velocity-level counterpart of the length projection
                    # above (otherwise the integration error left at low tension persists and
                    # the tension does work on it). A rope shortening faster than that is
                    # going slack and is left alone.
                    j = vr / (inv_mq + inv_mp)
                    X[X_VEL + 0] += inv_mq * j * nx
                    X[X_VEL + 1] += inv_mq * j * ny
                    X[X_VEL + 2] += inv_mq * j * nz
                    X[X_PVEL + 0] -= inv_mp * j * nx
                    X[X_PVEL + 1] -= inv_mp * j * ny
                    X[X_PVEL + 2] -= inv_mp * j * nz
    if P[P_GROUND] > 0.5:
        if X[X_POS + 2] < 0.0 and not fixed:
            X[X_POS + 2] = 0.0
            if X[X_VEL + 2] < 0.0:
                X[X_VEL + 2] = 0.0
        if X[X_PPOS + 2] < 0.0 and P[P_PAYLOAD] > 0.5:
            X[X_PPOS + 2] = 0.0
            if X[X_PVEL + 2] < 0.0:
                X[X_PVEL + 2] = 0.0
    if P[P_PAYLOAD] < 0.5:
        for i in range(3):
            X[X_PPOS + i] = X[X_POS + i]
            X[X_PVEL + i] = X[X_VEL + i]


@inner_njit
def _mocap_sample(X, P, MB, noise_row, t):
    """Record a motion-capture sample of the current truth (with its noise) in the ring."""
    every = P[P_MOCAP_EVERY]
    row = int(X[X_STEP] / every) % MB.shape[0]
    pn = P[P_MOCAP_POS_N]
    an = P[P_MOCAP_ATT_N]
    yn = P[P_PAY_POS_N]
    MB[row, MB_T] = t
    for i in range(3):
        MB[row, MB_POS + i] = X[X_POS + i] + pn * noise_row[NZ_MOCAP + i]
        MB[row, MB_PPOS + i] = X[X_PPOS + i] + yn * noise_row[NZ_MOCAP_PAY + i]
    # attitude noise: q (x) [1, d/2] with d ~ N(0, an^2 I3), renormalised
    dx = 0.5 * an * noise_row[NZ_MOCAP_ATT + 0]
    dy = 0.5 * an * noise_row[NZ_MOCAP_ATT + 1]
    dz = 0.5 * an * noise_row[NZ_MOCAP_ATT + 2]
    qw = X[X_QUAT + 0]
    qx = X[X_QUAT + 1]
    qy = X[X_QUAT + 2]
    qz = X[X_QUAT + 3]
    ow = qw - qx * dx - qy * dy - qz * dz
    ox = qx + qw * dx + qy * dz - qz * dy
    oy = qy + qw * dy + qz * dx - qx * dz
    oz = qz + qw * dz + qx * dy - qy * dx
    nq = math.sqrt(ow * ow + ox * ox + oy * oy + oz * oz)
    MB[row, MB_QUAT + 0] = ow / nq
    MB[row, MB_QUAT + 1] = ox / nq
    MB[row, MB_QUAT + 2] = oy / nq
    MB[row, MB_QUAT + 3] = oz / nq


@inner_njit
def advance(X, P, W, TD, noise, noise_idx, u, n_steps, aux, MB, scratch):
    """Advance the state by ``n_steps`` physics steps of ``P[P_DT]`` with the motor commands
    ``u`` (4,) held. Consumes one row of ``noise`` (standard normals, shape (N, N_NOISE)) per
    step starting at ``noise_idx``; records motion-capture samples into the ring ``MB`` every
    ``P[P_MOCAP_EVERY]`` steps. ``scratch`` is a (SCRATCH_ROWS, N_DYN) work array; its row
    ``SCRATCH_WIND`` holds the wind, the mean wind and the turbulence of the last step (with
    ``n_steps`` 0 the sample-instant outputs are computed at the present state with the wind
    found there). Returns (new noise index, status)."""
    dt = P[P_DT]
    for i in range(4):
        if not math.isfinite(u[i]):
            return noise_idx, STATUS_BAD_COMMAND
    k1 = scratch[0]
    k2 = scratch[1]
    k3 = scratch[2]
    k4 = scratch[3]
    xt = scratch[4]
    x_prev = scratch[5]
    wind = scratch[SCRATCH_WIND, 0:3]
    mean = scratch[SCRATCH_WIND, 3:6]
    turb = scratch[SCRATCH_WIND, 6:9]
    for _ in range(n_steps):
        t = X[X_STEP] * dt
        nrow = noise[noise_idx]
        wind_at(t, W, TD, nrow, wind, mean, turb)
        noise_idx += 1
        taut = rope_is_taut(X, P)
        for i in range(N_DYN):
            x_prev[i] = X[i]
        v0qx = X[X_VEL + 0]
        v0qy = X[X_VEL + 1]
        v0px = X[X_PVEL + 0]
        v0py = X[X_PVEL + 1]
        rhs_step(X, P, u, wind, taut, k1, aux, False, v0qx, v0qy, v0px, v0py)
        for i in range(N_DYN):
            xt[i] = X[i] + 0.5 * dt * k1[i]
        rhs_step(xt, P, u, wind, taut, k2, aux, False, v0qx, v0qy, v0px, v0py)
        for i in range(N_DYN):
            xt[i] = X[i] + 0.5 * dt * k2[i]
        rhs_step(xt, P, u, wind, taut, k3, aux, False, v0qx, v0qy, v0px, v0py)
        for i in range(N_DYN):
            xt[i] = X[i] + dt * k3[i]
        rhs_step(xt, P, u, wind, taut, k4, aux, False, v0qx, v0qy, v0px, v0py)
        for i in range(N_DYN):
            X[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        _events(X, P, v0qx, v0qy, v0px, v0py)
        finite = True
        for i in range(N_DYN):
            if not math.isfinite(X[i]):
                finite = False
        if not finite:
            for i in range(N_DYN):  # leave the last good state for the report
                X[i] = x_prev[i]
            return noise_idx, STATUS_NONFINITE
        X[X_STEP] += 1.0
        if X[X_STEP] % P[P_MOCAP_EVERY] == 0.0:
            _mocap_sample(X, P, MB, nrow, X[X_STEP] * dt)
    # sample-instant outputs (IMU acceleration, tension, contacts) at the final state
    for i in range(3):
        aux[A_WIND + i] = wind[i]
        aux[A_MEAN_WIND + i] = mean[i]
    rhs_step(X, P, u, wind, rope_is_taut(X, P), k1, aux, True, X[X_VEL + 0], X[X_VEL + 1],
             X[X_PVEL + 0], X[X_PVEL + 1])
    return noise_idx, STATUS_OK


@njit(cache=True, no_cfunc_wrapper=True, error_model=ERROR_MODEL)
def advance_and_sense(X, P, W, TD, noise, noise_idx, u, n_steps, aux, MB, scratch,
                      S, SS, snoise, snoise_idx, sens_out):
    """:func:`advance`, then a sensor read into ``sens_out`` (one call from Python instead of
    two: the in-process runner and the HIL bridge use it every HIL step); an empty
    ``sens_out`` reads no sensor (the simulator's plain steps: one kernel for both, so a first
    run compiles the physics once). Returns (noise index, sensor noise index, status)."""
    noise_idx, status = advance(X, P, W, TD, noise, noise_idx, u, n_steps, aux, MB, scratch)
    if status == STATUS_OK and sens_out.shape[0] > 0:
        snoise_idx = read_sensors(X, P, S, SS, aux, MB, snoise, snoise_idx, sens_out)
    return noise_idx, snoise_idx, status
