"""Reference trajectories with smooth derivatives (position, velocity, acceleration; world ENU).

The paper's scenario (Section 4): take off from the ground to 0.5 m by t = 5 s, then the helix

    r(t) = [2 cos(pi t / 10), -2 sin(pi t / 10) + 2, 0.1 t]   for 5 <= t <= 35 s,

which passes through (0, 0, 0.5) at t = 5 s with speed 0.636 m/s. ``onset_s = 0`` reproduces
the paper's abrupt start (the reference velocity jumps from 0 to (-0.628, 0, 0.1) m/s at
t = 5 s); ``onset_s > 0`` runs the helix on a time warp phi(t) whose rate rises from 0 to 1 with
a quintic smoothstep over ``onset_s`` seconds (C2-continuous reference; after the onset the
helix runs at full speed, ``onset_s / 2`` behind the paper's clock).
The take-off is a quintic (zero velocity and acceleration at both ends) from z = 0 at
``takeoff_start_s`` to 0.5 m at 5 s.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from qball_common.jit_inner import ERROR_MODEL, inner_njit

HELIX_START_S = 5.0
HELIX_OMEGA_RAD_S = math.pi / 10.0
HELIX_RADIUS_M = 2.0
HELIX_CLIMB_M_S = 0.1


@inner_njit
def _helix(phase, out):
    """The helix at ``phase`` (s): position, velocity and acceleration into ``out[0:9]``
    (the reference's R_POS, R_VEL, R_ACC; no temporary arrays: this runs every control
    step)."""
    w = HELIX_OMEGA_RAD_S
    c = math.cos(w * phase)
    s = math.sin(w * phase)
    out[0] = HELIX_RADIUS_M * c
    out[1] = -HELIX_RADIUS_M * s + 2.0
    out[2] = HELIX_CLIMB_M_S * phase
    out[3] = -HELIX_RADIUS_M * w * s
    out[4] = -HELIX_RADIUS_M * w * c
    out[5] = HELIX_CLIMB_M_S
    out[6] = -HELIX_RADIUS_M * w * w * c
    out[7] = HELIX_RADIUS_M * w * w * s
    out[8] = 0.0


@njit(cache=True, no_cfunc_wrapper=True, error_model=ERROR_MODEL)
def paper_reference(t_s, onset_s, takeoff_start_s, out):
    """Write the paper's reference at ``t_s`` into ``out`` (layout R_* of
    autopilot.control.layout: pos, vel, acc, yaw)."""
    for i in range(10):
        out[i] = 0.0
    if t_s < HELIX_START_S:
        t0 = takeoff_start_s
        T = HELIX_START_S - t0
        if t_s <= t0:
            return
        tau = (t_s - t0) / T
        z_end = HELIX_CLIMB_M_S * HELIX_START_S
        out[2] = z_end * (10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5)
        out[5] = z_end * (30 * tau ** 2 - 60 * tau ** 3 + 30 * tau ** 4) / T
        out[8] = z_end * (60 * tau - 180 * tau ** 2 + 120 * tau ** 3) / (T * T)
        return
    if onset_s <= 0.0:
        _helix(t_s, out)
        return
    tau = (t_s - HELIX_START_S) / onset_s
    if tau >= 1.0:
        phase = t_s - 0.5 * onset_s
        rate = 1.0
        drate = 0.0
    else:
        phase = HELIX_START_S + onset_s * (2.5 * tau ** 4 - 3.0 * tau ** 5 + tau ** 6)
        rate = 10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5
        drate = (30 * tau ** 2 - 60 * tau ** 3 + 30 * tau ** 4) / onset_s
    _helix(phase, out)
    for i in range(3):
        vel = out[3 + i]
        out[3 + i] = vel * rate
        out[6 + i] = out[6 + i] * rate * rate + vel * drate


@njit(cache=True, no_cfunc_wrapper=True, error_model=ERROR_MODEL)
def _reference_rows(t_s, onset_s, takeoff_start_s, out):
    for k in range(t_s.shape[0]):
        paper_reference(t_s[k], onset_s, takeoff_start_s, out[k])


def paper_reference_array(t_s: np.ndarray, onset_s: float = 0.0,
                          takeoff_start_s: float = 0.0) -> np.ndarray:
    """The reference at many times, shape (n, 10) (for plots and metrics)."""
    t = np.ascontiguousarray(t_s, dtype=np.float64)
    out = np.empty((len(t), 10))
    _reference_rows(t, float(onset_s), float(takeoff_start_s), out)
    return out
