"""The built-in attitude loop + mixer, driven by a collective thrust and an attitude setpoint.

A controller of the user's own (:mod:`autopilot.control.external`) may command a collective
thrust (N) and a roll / pitch / yaw setpoint (rad, Z-Y-X Euler angles of body FLU -> world
ENU) instead of the four motor commands; this kernel turns them into motor commands with the
attitude half of the built-in cascade (command filter, integral backstepping on the Euler
angles with the variant's disturbance estimate, exact rigid-body inversion, mixer with attitude
priority, motor-lag pre-compensation), on the same controller-state array ``C``. Roll and pitch
setpoints are clamped to ATT_TILT_MAX.

The loop itself is :func:`autopilot.control.laws.attitude_to_motors`, the one the built-in
cascade runs: this module only clamps the setpoint and the thrust.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from qball_common.jit_inner import ERROR_MODEL

from .laws import G_TILT, N_ATT_WORK, _clamp, attitude_to_motors
from .layout import C_SAT, D_SAT, D_TAU, D_THRUST


@njit(cache=True, no_cfunc_wrapper=True, error_model=ERROR_MODEL)
def attitude_step(C, G, E, thrust_n, roll_rad, pitch_rad, yaw_rad, dt, u_out, D):
    """One step of the attitude loop toward (``roll_rad``, ``pitch_rad``, ``yaw_rad``) with the
    collective thrust ``thrust_n`` (N, along body z); writes the motor commands ``u_out`` (4,
    in [0, 1]) and the attitude part of the diagnostics ``D`` (EUL_D, THRUST, TAU, SAT,
    DHAT of roll/pitch/yaw). Returns True if any limit was active."""
    frozen = C[C_SAT] > 0.5
    h = np.empty(N_ATT_WORK)
    sat = False
    tmax = G[G_TILT]
    phi_cmd = roll_rad
    theta_cmd = pitch_rad
    if abs(phi_cmd) > tmax or abs(theta_cmd) > tmax:
        phi_cmd = _clamp(phi_cmd, -tmax, tmax)
        theta_cmd = _clamp(theta_cmd, -tmax, tmax)
        sat = True
    thrust = thrust_n if thrust_n > 0.0 else 0.0
    sat_att, tx, ty, tz = attitude_to_motors(C, G, E, phi_cmd, theta_cmd, yaw_rad, thrust, frozen,
                                             dt, h, u_out, D)
    if sat_att:
        sat = True
    C[C_SAT] = 1.0 if sat else 0.0
    D[D_SAT] = 1.0 if sat else 0.0
    D[D_THRUST] = thrust
    D[D_TAU + 0] = tx
    D[D_TAU + 1] = ty
    D[D_TAU + 2] = tz
    return sat
