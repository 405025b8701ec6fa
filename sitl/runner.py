"""Headless closed-loop runner: the simulator stepped with any controller callable.

The controller is called at ``control_rate_hz`` with the sim time and the sensor frame (the same
numbers the HIL bridge sends over MAVLink, in the simulator's ENU/FLU frames, layout ``S_*``)
and returns four normalised motor commands, held (zero-order hold) until its next call:

    def controller(t_s: float, sensors: np.ndarray) -> np.ndarray: ...

The runner records ground truth at every control step into preallocated arrays
(:class:`FlightLog`). It knows nothing of any particular flight stack: in-process experiments
pass the autopilot's step function, tests pass a simple hover hold.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from qball_common.flightlog import FlightLog  # noqa: F401  (re-exported)

from . import layout as ly
from .simulation import SimulationError, Simulator

Controller = Callable[[float, np.ndarray], np.ndarray]


def run_closed_loop(sim: Simulator, controller: Controller, duration_s: float,
                    control_rate_hz: float = 250.0) -> FlightLog:
    """Fly ``duration_s`` of sim time. The physics rate must be an integer multiple of the
    control rate. A non-finite state ends the flight early with ``FlightLog.error`` set."""
    phys_hz = sim.cfg.sim.physics_rate_hz
    ratio = phys_hz / control_rate_hz
    n_sub = int(round(ratio))
    if n_sub < 1 or abs(ratio - n_sub) > 1e-9:
        raise ValueError(f"control_rate_hz = {control_rate_hz} must divide the physics rate "
                         f"{phys_hz} Hz")
    n = int(round(duration_s * control_rate_hz))
    t_log = np.empty(n)
    x_log = np.empty((n, ly.N_STATE))
    a_log = np.empty((n, ly.N_AUX))
    u_log = np.empty((n, 4))
    sens = sim.read_sensor_array()
    error = None
    k = 0
    for k in range(n):
        u = controller(sim.t_s, sens)
        try:
            sens = sim.step_and_read(u, n_sub)
        except SimulationError as exc:
            error = str(exc)
            break
        t_log[k] = (sim.step_count) * sim.dt_s
        x_log[k] = sim.X
        a_log[k] = sim.aux
        u_log[k] = u
    else:
        k = n
    return FlightLog(t_s=t_log[:k], state=x_log[:k], aux=a_log[:k], u=u_log[:k], error=error)
