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

from dataclasses import dataclass
from typing import Callable

import numpy as np

from . import layout as ly
from .simulation import SimulationError, Simulator

Controller = Callable[[float, np.ndarray], np.ndarray]


@dataclass
class FlightLog:
    """Truth sampled at the control rate (rows = control steps, after the step)."""
    t_s: np.ndarray  # (n,)
    state: np.ndarray  # (n, N_STATE) full state vector, layout X_* of sitl.layout
    aux: np.ndarray  # (n, N_AUX) wind, tension, contacts (layout A_*)
    u: np.ndarray  # (n, 4) motor commands applied during the step that ended at t_s
    error: str | None = None  # set when the flight stopped early (non-finite state)

    @property
    def pos_enu_m(self) -> np.ndarray:
        return self.state[:, ly.X_POS:ly.X_POS + 3]

    @property
    def vel_enu_m_s(self) -> np.ndarray:
        return self.state[:, ly.X_VEL:ly.X_VEL + 3]

    @property
    def payload_pos_enu_m(self) -> np.ndarray:
        return self.state[:, ly.X_PPOS:ly.X_PPOS + 3]

    @property
    def quat_wxyz(self) -> np.ndarray:
        return self.state[:, ly.X_QUAT:ly.X_QUAT + 4]

    @property
    def euler_rpy_rad(self) -> np.ndarray:
        q = self.quat_wxyz
        w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
        roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
        pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
        yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        return np.stack([roll, pitch, yaw], axis=1)

    @property
    def swing_angles_rad(self) -> np.ndarray:
        """(alpha, beta) per row, MODEL.md convention."""
        d = self.payload_pos_enu_m - self.pos_enu_m
        dist = np.maximum(np.linalg.norm(d, axis=1), 1e-12)
        alpha = np.arctan2(d[:, 1], -d[:, 2])
        beta = np.arcsin(np.clip(d[:, 0] / dist, -1.0, 1.0))
        return np.stack([alpha, beta], axis=1)

    @property
    def swing_rad(self) -> np.ndarray:
        """Total rope angle from the vertical, arccos(cos a cos b) = angle of d from -e_z."""
        d = self.payload_pos_enu_m - self.pos_enu_m
        dist = np.maximum(np.linalg.norm(d, axis=1), 1e-12)
        return np.arccos(np.clip(-d[:, 2] / dist, -1.0, 1.0))

    @property
    def wind_enu_m_s(self) -> np.ndarray:
        return self.aux[:, ly.A_WIND:ly.A_WIND + 3]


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
