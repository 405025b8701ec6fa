"""The flight core with a controller of the user's own in place of the compiled cascade.

Same estimator, same arrays, same failsafe contract as :class:`autopilot.core.FlightCore`
(the estimate ``E``, reference ``R``, diagnostics ``D``, motor commands ``u``); each control
step calls the user's :class:`autopilot.control.external.Controller` in Python and, for a
thrust + attitude command, the built-in attitude loop and mixer
(:mod:`autopilot.control.attitude`). :func:`make_flight_core` is where a flight's controller is
chosen: a built-in name gives the compiled :class:`FlightCore`, ``module:Name`` this one.
"""
from __future__ import annotations

import numpy as np

from qball_common.controllers import DEFAULT_CONTROLLER

from .control import layout as cl
from .control.attitude import attitude_step
from .control.external import (Controller, Estimate, MotorCommands, Reference, ThrustAttitude,
                               is_external, load_controller)
from .control.params import CONTROL_PARAMS, Gains, variant_gains
from .core import FlightCore
from .estimator import I_T, estimator_step


def controller_gains(controller: str, **overrides: float) -> Gains:
    """The gains of a flight with ``controller``: the variant's for a built-in; for a
    controller of the user's own the paper's controller's (its attitude loop serves thrust +
    attitude commands; every parameter reaches the user's ``reset``)."""
    return variant_gains(DEFAULT_CONTROLLER if is_external(controller) else controller,
                         **overrides)


def make_flight_core(controller: str, gains: Gains, control_rate_hz: float = 250.0,
                     use_estimator: bool = True) -> FlightCore:
    """The flight core of ``controller``: a built-in name (bks, adp, rbf) -> the compiled
    :class:`FlightCore`; ``module:Name`` / ``path/file.py:Name`` -> :class:`ExternalFlightCore`
    (ValueError with a one-line reason if it cannot be loaded)."""
    if is_external(controller):
        return ExternalFlightCore(load_controller(controller), gains, control_rate_hz,
                                  use_estimator)
    return FlightCore(gains, control_rate_hz, use_estimator)


class ExternalFlightCore(FlightCore):
    """Estimator -> the user's controller (Python) -> [built-in attitude loop] -> ``u``."""

    def __init__(self, controller: Controller, gains: Gains | None = None,
                 control_rate_hz: float = 250.0, use_estimator: bool = True):
        super().__init__(gains, control_rate_hz, use_estimator)
        self.controller = controller
        self._est = Estimate(self.E)
        self._ref = Reference(self.R)
        self._ref_array = self.R  # the array self._ref views
        self._needs_reset = True
        # load the attitude kernel now (compiled or from its cache), not on the first armed
        # step, where it would hold up the lockstep
        attitude_step(np.zeros(cl.N_CSTATE), self.gains.array, np.zeros(cl.N_EST), 0.0, 0.0,
                      0.0, 0.0, self.dt_s, np.zeros(4), np.zeros(cl.N_DIAG))

    def params(self) -> dict[str, float]:
        """The controller parameters, name -> value (what ``reset`` gets)."""
        return {p.name: self.gains.get(p.name) for p in CONTROL_PARAMS}

    def reset(self) -> None:
        super().reset()
        self._needs_reset = True

    def step(self, sensors: np.ndarray, reference: np.ndarray, armed: bool) -> bool:
        """One control step, as :meth:`FlightCore.step`; result in ``self.u``."""
        ok = True
        if self.use_estimator:
            ok = estimator_step(self.ES, self.Q, sensors, self.dt_s, self.E)
        u = self.u
        if not ok:
            u[:] = 0.0
            return False
        if not armed:
            self.C[:] = 0.0
            self.D[:] = 0.0
            u[:] = 0.0
            self._needs_reset = True
            return True
        if self._needs_reset:
            self.controller.reset(self.params())
            self._needs_reset = False
        if reference is not self._ref_array:
            self._ref, self._ref_array = Reference(reference), reference
        cmd = self.controller.step(float(sensors[I_T]), self._est, self._ref, self.dt_s)
        D = self.D
        for i in range(3):
            D[cl.D_ERR + i] = reference[cl.R_POS + i] - self.E[cl.E_POS + i]
        if isinstance(cmd, ThrustAttitude):
            attitude_step(self.C, self.gains.array, self.E, float(cmd.thrust_n),
                          float(cmd.roll_rad), float(cmd.pitch_rad), float(cmd.yaw_rad),
                          self.dt_s, u, D)
        elif isinstance(cmd, MotorCommands):
            sat = False
            for i, v in enumerate((cmd.u1, cmd.u2, cmd.u3, cmd.u4)):
                v = float(v)
                if v < 0.0 or v > 1.0:
                    sat = True
                    v = min(1.0, max(0.0, v))
                u[i] = v  # NaN stays NaN: the caller's numerical-fault failsafe sees it
            D[cl.D_SAT] = 1.0 if sat else 0.0
            D[cl.D_THRUST] = self.gains.get("MOT_MT") * float(u.sum())
        else:
            raise TypeError(f"controller {self.controller.name!r}: step() returned "
                            f"{type(cmd).__name__}, not MotorCommands or ThrustAttitude")
        return True
