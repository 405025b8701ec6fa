"""The flight core: estimator -> control cascade, one call per control step.

This is the piece that runs identically in-process (experiments, campaigns) and behind
MAVLink (the autopilot process feeds it the sensor frames decoded from HIL messages). It holds
no clock: ``dt_s`` is the control period in sim time.
"""
from __future__ import annotations

from collections import namedtuple

import numpy as np
from numba import njit

from qball_common.jit_inner import ERROR_MODEL

from .control import layout as cl
from .control.laws import cascade_step
from .control.params import Gains
from .estimator import DEFAULT_GAINS, N_ESTATE, N_QGAIN, Q_G, Q_L, estimator_step
from .layout import ES_INIT
from .payload_id import payload_id_step


#: The flight core's arrays as one group (numba types a namedtuple by its fields: a group
#: cannot be passed where another is expected, and the kernels read every array by name):
#: estimator state ``ES`` and gains ``Q`` (:mod:`autopilot.layout`), controller state ``C``,
#: gains ``G``, estimate ``E``, diagnostics ``D``, reference ``R`` (:mod:`autopilot.control.layout`)
#: and the motor commands ``u`` (4, normalised).
CoreArrays = namedtuple("CoreArrays", "ES Q C G E D R u")


@njit(cache=True, no_cfunc_wrapper=True, error_model=ERROR_MODEL)
def core_step(core, S, dt, armed, use_estimator):
    """Estimate from the sensor input ``S`` (unless ``use_estimator`` is False: ``core.E`` is
    given, e.g. truth) and control toward ``core.R``; ``core`` is a :data:`CoreArrays`.
    Returns False while the estimate is not valid (no mocap yet / lost): see
    :func:`_core_step` for what the motors do then."""
    return _core_step(core.ES, core.Q, S, core.C, core.G, core.E, core.D, core.R, core.u, dt,
                      armed, use_estimator)


@njit(cache=True, no_cfunc_wrapper=True, error_model=ERROR_MODEL)
def _core_step(ES, Q, S, C, G, E, D, R, u, dt, armed, use_estimator):
    """The body of :func:`core_step` on separate arrays, for its two callers, which pass every
    array by its name: :func:`core_step` and :meth:`FlightCore.step` (numba's dispatcher types
    a namedtuple argument from Python in Python, microseconds per call; separate arrays in C).

    Without a valid estimate: before the first motion-capture sample, or disarmed, the motors
    are off. An estimate lost in flight (no sample for 0.5 s) is dead-reckoned by the
    estimator on the IMU, and the cascade flies on it: the commander's motion-capture-loss
    failsafe lands on it, and cuts the motors after COM_POS_CUT_T (a disarm)."""
    ok = True
    if use_estimator:
        ok = estimator_step(ES, Q, S, dt, E)
    if not ok:
        if not armed or ES[ES_INIT] < 0.5:
            for i in range(4):
                u[i] = 0.0
        else:  # lost in flight: dead reckoning (no payload identification without the marker)
            cascade_step(C, G, E, R, dt, u, D, armed)
        return False
    # the payload the cascade uses: identified in flight or the parameters (PAY_EST)
    payload_id_step(ES, G, S, E, C, dt, armed)
    cascade_step(C, G, E, R, dt, u, D, armed)
    return True


@njit(cache=True, no_cfunc_wrapper=True, error_model=ERROR_MODEL)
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

    @property
    def arrays(self) -> CoreArrays:
        """The flight core's arrays as one group, for compiled loops (:data:`CoreArrays`)."""
        return CoreArrays(self.ES, self.Q, self.C, self.gains.array, self.E, self.D, self.R,
                          self.u)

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
        return _core_step(self.ES, self.Q, sensors, self.C, self.gains.array, self.E, self.D,
                          reference, self.u, self.dt_s, armed, self.use_estimator)

    def forget_estimate(self, pose: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
        """After :meth:`reset` on a numerical fault: the estimate until the estimator has
        started again is ``pose`` (position, velocity, Euler angles: where the vehicle was last
        seen, :meth:`autopilot.commander.Commander.last_pose`), everything else zero."""
        pos, vel, eul = pose
        E = self.E
        E[:] = 0.0
        E[cl.E_POS:cl.E_POS + 3] = pos
        E[cl.E_VEL:cl.E_VEL + 3] = vel
        E[cl.E_EUL:cl.E_EUL + 3] = eul

    def take_controller_fault(self) -> str | None:
        """What made the controller fail since the last call (once), or None. The compiled
        cascade never does; a controller of the user's own can
        (:class:`autopilot.external_core.ExternalFlightCore`)."""
        return None

    def outputs_finite(self) -> bool:
        """False when the last step produced a NaN/inf motor command or estimate (then the
        caller resets the core and enters the numerical-fault failsafe)."""
        return all_finite(self.u, self.E)
