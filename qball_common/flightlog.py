"""A flight's ground truth as arrays: :class:`FlightLog`.

Rows are control steps (the state after the step). The in-process runner (:mod:`sitl.runner`),
the truth log of a SITL flight (:mod:`qball_common.truthlog`) and every metric and report use this
one type, so in-process and process flights compare directly. Layouts: :mod:`qball_common.truth_layout`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import truth_layout as ly


@dataclass
class FlightLog:
    """Truth sampled at the control rate (rows = control steps, after the step)."""
    t_s: np.ndarray  # (n,)
    state: np.ndarray  # (n, N_STATE) full state vector, layout X_* of qball_common.truth_layout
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
