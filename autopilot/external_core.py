"""The flight core with a controller of the user's own in place of the compiled cascade.

Same estimator, same arrays, same failsafe contract as :class:`autopilot.core.FlightCore`
(the estimate ``E``, reference ``R``, diagnostics ``D``, motor commands ``u``); each control
step calls the user's :class:`autopilot.control.external.Controller` in Python and, for a
thrust + attitude command, the built-in attitude loop and mixer
(:mod:`autopilot.control.attitude`). :func:`make_flight_core` is where a flight's controller is
chosen: a built-in name gives the compiled :class:`FlightCore`, ``module:Name`` this one.
"""
from __future__ import annotations

import logging
import math

import numpy as np

from qball_common.controllers import DEFAULT_CONTROLLER

from .control import layout as cl
from .control.attitude import attitude_step
from .control.external import (Controller, Estimate, MotorCommands, Reference, ThrustAttitude,
                               is_external, load_controller)
from .control.params import CONTROL_PARAMS, Gains, variant_gains
from .core import FlightCore, _core_step
from .control.laws import cascade_step
from .estimator import ES_INIT, I_T, estimator_step

log = logging.getLogger(__name__)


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
    """Estimator -> the user's controller (Python) -> [built-in attitude loop] -> ``u``.

    A controller that fails — ``reset`` or ``step`` raises, or ``step`` returns something
    other than a :class:`MotorCommands` / :class:`ThrustAttitude` of finite numbers — never
    reaches the motors: from that step on the compiled cascade of the paper's controller flies
    on the same arrays (its gains are the flight's, :func:`controller_gains`), until the next
    disarm; :meth:`take_controller_fault` says once what happened (the autopilot enters the
    "controller fault" failsafe and lands, an in-process flight is a failed flight) and the
    reason stays in :attr:`fault`."""

    def __init__(self, controller: Controller, gains: Gains | None = None,
                 control_rate_hz: float = 250.0, use_estimator: bool = True):
        super().__init__(gains, control_rate_hz, use_estimator)
        self.controller = controller
        self._est = Estimate(self.E)
        self._ref = Reference(self.R)
        self._ref_array = self.R  # the array self._ref views
        self._needs_reset = True
        #: why the user's controller failed (the built-in flies until the next disarm), or None
        self.fault: str | None = None
        self._fault_untold = False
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

    def take_controller_fault(self) -> str | None:
        if self._fault_untold:
            self._fault_untold = False
            return self.fault
        return None

    def step(self, sensors: np.ndarray, reference: np.ndarray, armed: bool) -> bool:
        """One control step, as :meth:`FlightCore.step`; result in ``self.u``."""
        if self.fault is not None:
            if armed:  # the built-in flies until the disarm
                return FlightCore.step(self, sensors, reference, armed)
            self.fault = None  # disarmed: the next arming is the user's controller's again
            self._needs_reset = True
        ok = True
        if self.use_estimator:
            ok = estimator_step(self.ES, self.Q, sensors, self.dt_s, self.E)
        u = self.u
        if not ok:
            # no estimate yet or disarmed: motors off; lost in flight: the built-in cascade
            # flies the failsafe's landing on the dead-reckoned estimate (as without a
            # controller of one's own)
            if armed and self.ES[ES_INIT] >= 0.5:
                cascade_step(self.C, self.gains.array, self.E, reference, self.dt_s, u, self.D,
                             armed)
            else:
                u[:] = 0.0
            self._needs_reset = True  # the user's controller starts afresh when it flies again
            return False
        if not armed:
            self.C[:] = 0.0
            self.D[:] = 0.0
            u[:] = 0.0
            self._needs_reset = True
            return True
        why = self._control(float(sensors[I_T]), reference)
        if why is not None:
            self._fail(why)
            # this step's estimate is made: the built-in controls from it
            return _core_step(self.ES, self.Q, sensors, self.C, self.gains.array, self.E,
                              self.D, reference, u, self.dt_s, armed, False)
        return True

    def _control(self, t_s: float, reference: np.ndarray) -> str | None:
        """The user's controller's step into ``self.u``; None, or why it failed."""
        try:
            if self._needs_reset:
                self.controller.reset(self.params())
                self._needs_reset = False
            if reference is not self._ref_array:
                self._ref, self._ref_array = Reference(reference), reference
            cmd = self.controller.step(t_s, self._est, self._ref, self.dt_s)
        except (Exception, SystemExit) as exc:  # a user's bug must not take the vehicle down
            # (sys.exit() too: it would end the autopilot in flight; KeyboardInterrupt stays
            # the operator's Ctrl-C)
            name = getattr(self.controller, "name", "?")
            where = "reset()" if self._needs_reset else "step()"
            log.error("controller %r raised in %s at t = %.3f s", name, where, t_s,
                      exc_info=True)
            return f"controller {name!r}: {where} raised {type(exc).__name__}: {exc}"
        values = _command_values(cmd)
        if isinstance(values, str):
            return (f"controller {getattr(self.controller, 'name', '?')!r}: step() returned "
                    f"{values}")
        D, u, E = self.D, self.u, self.E
        for i in range(3):
            D[cl.D_ERR + i] = reference[cl.R_POS + i] - E[cl.E_POS + i]
        if isinstance(cmd, ThrustAttitude):
            thrust_n, roll, pitch, yaw = values
            attitude_step(self.C, self.gains.array, E, thrust_n, roll, pitch, yaw, self.dt_s,
                          u, D)
        else:
            sat = False
            for i, v in enumerate(values):
                if v < 0.0 or v > 1.0:
                    sat = True
                    v = min(1.0, max(0.0, v))
                u[i] = v
            D[cl.D_SAT] = 1.0 if sat else 0.0
            D[cl.D_THRUST] = self.gains.get("MOT_MT") * float(u.sum())
        return None

    def _fail(self, why: str) -> None:
        self.fault = why
        self._fault_untold = True
        self.C[:] = 0.0  # the built-in starts from rest (as after an air restart)


def _command_values(cmd) -> tuple[float, ...] | str:
    """The numbers of a command (thrust, roll, pitch, yaw / u1..u4), or what is wrong with it."""
    if isinstance(cmd, ThrustAttitude):
        fields = ("thrust_n", "roll_rad", "pitch_rad", "yaw_rad")
    elif isinstance(cmd, MotorCommands):
        fields = ("u1", "u2", "u3", "u4")
    else:
        return f"{type(cmd).__name__}, not MotorCommands or ThrustAttitude"
    out = []
    for f in fields:
        v = getattr(cmd, f)
        if isinstance(v, (str, bytes, bool, np.bool_)):  # float() would take "0.5" and True
            return f"{type(cmd).__name__}.{f} = {v!r}: not a number"
        try:
            x = float(v)
        except (TypeError, ValueError):
            return f"{type(cmd).__name__}.{f} = {v!r}: not a number"
        if not math.isfinite(x):
            return f"{type(cmd).__name__}.{f} = {x!r}: not a finite number"
        out.append(x)
    return tuple(out)
