"""The flight core: estimator -> control cascade, one call per control step.

This is the piece that runs identically in-process (experiments, campaigns) and behind
MAVLink (the autopilot process feeds it the sensor frames decoded from HIL messages). It holds
no clock: ``dt_s`` is the control period in sim time.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from .control import layout as cl
from .control.laws import cascade_step
from .control.params import Gains
from .estimator import DEFAULT_GAINS, N_ESTATE, N_QGAIN, Q_G, Q_L, estimator_step


@njit(cache=True)
def core_step(ES, Q, S, C, G, R, dt, u, D, E, armed, use_estimator):
    """Estimate (unless ``use_estimator`` is False: E is given, e.g. truth) and control.
    Returns False while the estimate is not valid (no mocap yet / lost): motors are then
    commanded to zero by the caller's failsafe logic."""
    ok = True
    if use_estimator:
        ok = estimator_step(ES, Q, S, dt, E)
    if not ok:
        for i in range(4):
            u[i] = 0.0
        return False
    cascade_step(C, G, E, R, dt, u, D, armed)
    return True


@njit(cache=True)
def all_finite(u, E):
    """True when every motor command and every estimate is a finite number."""
    for i in range(u.shape[0]):
        if not np.isfinite(u[i]):
            return False
    for i in range(E.shape[0]):
        if not np.isfinite(E[i]):
            return False
    return True


class FlightCore:
    """Estimator + cascade state for one vehicle."""

    def __init__(self, gains: Gains | None = None, control_rate_hz: float = 250.0,
                 use_estimator: bool = True):
        self.gains = gains if gains is not None else Gains()
        self.dt_s = 1.0 / control_rate_hz
        self.use_estimator = use_estimator
        self.Q = DEFAULT_GAINS.copy()
        assert self.Q.shape == (N_QGAIN,)
        self.ES = np.zeros(N_ESTATE)
        self.C = np.zeros(cl.N_CSTATE)
        self.E = np.zeros(cl.N_EST)
        self.D = np.zeros(cl.N_DIAG)
        self.R = np.zeros(cl.N_REF)
        self.u = np.zeros(4)
        self.sync_model()

    def sync_model(self) -> None:
        """Copy the nominal rope length and gravity from the gains to the estimator."""
        self.Q[Q_L] = self.gains.get("PAY_ROPE_LEN")
        self.Q[Q_G] = self.gains.get("GRAVITY")

    def reset(self) -> None:
        self.ES[:] = 0.0
        self.C[:] = 0.0
        self.D[:] = 0.0
        self.u[:] = 0.0

    def step(self, sensors: np.ndarray, reference: np.ndarray, armed: bool) -> bool:
        """One control step. ``reference`` layout R_*; result in ``self.u``."""
        return core_step(self.ES, self.Q, sensors, self.C, self.gains.array, reference,
                         self.dt_s, self.u, self.D, self.E, armed, self.use_estimator)

    def outputs_finite(self) -> bool:
        """False when the last step produced a NaN/inf motor command or estimate (then the
        caller resets the core and enters the numerical-fault failsafe)."""
        return all_finite(self.u, self.E)
