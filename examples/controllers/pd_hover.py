"""A controller of one's own, as simple as it gets: PD on position, the built-in attitude loop.

Per axis, a = r_d'' + KP (r_d - r) + KD (r_d' - r') (world ENU, m/s^2); the thrust vector
U = (M + m) (a + g e_z) (the payload's mass only while the rope carries it; no swing
feedback, no disturbance estimate) is commanded as a collective thrust and a roll / pitch
setpoint (the thrust direction, at the reference yaw), which the autopilot's attitude loop and
mixer fly. Fly it next to Rbf::

    qball-autopilot --controller examples.controllers.pd_hover:PD
    qball-campaign run --controllers rbf,examples.controllers.pd_hover:PD ...

(or name the file: ``--controller path/to/pd_hover.py:PD``). The interface:
:mod:`autopilot.control.external`.
"""
from __future__ import annotations

import math
from typing import Mapping

from autopilot.control.external import Estimate, Reference, ThrustAttitude


class PD:
    """PD position control through thrust + attitude commands."""

    name = "pd"
    KP_XY = 6.0  # 1/s^2
    KD_XY = 4.0  # 1/s
    KP_Z = 9.0
    KD_Z = 5.0

    def __init__(self) -> None:
        self.mass_kg = 0.0
        self.payload_kg = 0.0
        self.g_m_s2 = 9.81

    def reset(self, params: Mapping[str, float]) -> None:
        self.mass_kg = params["VEH_MASS"]
        self.payload_kg = params["PAY_MASS"]
        self.g_m_s2 = params["GRAVITY"]

    def step(self, t_s: float, est: Estimate, ref: Reference, dt_s: float) -> ThrustAttitude:
        e = ref.pos_enu_m - est.pos_enu_m
        de = ref.vel_enu_m_s - est.vel_enu_m_s
        a = ref.acc_enu_m_s2.copy()
        a[0:2] += self.KP_XY * e[0:2] + self.KD_XY * de[0:2]
        a[2] += self.KP_Z * e[2] + self.KD_Z * de[2]
        mass = self.mass_kg + (self.payload_kg if est.rope_taut else 0.0)
        ux, uy, uz = mass * a[0], mass * a[1], mass * max(a[2] + self.g_m_s2,
                                                            0.1 * self.g_m_s2)
        thrust = math.sqrt(ux * ux + uy * uy + uz * uz)
        fx, fy, fz = ux / thrust, uy / thrust, uz / thrust
        yaw = ref.yaw_rad
        sy, cy = math.sin(yaw), math.cos(yaw)
        roll = math.asin(max(-1.0, min(1.0, fx * sy - fy * cy)))
        pitch = math.atan2(fx * cy + fy * sy, fz)
        return ThrustAttitude(thrust, roll, pitch, yaw)
