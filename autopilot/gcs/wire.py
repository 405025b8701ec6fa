"""What the GCS link's protocol modules share at the wire: the MAVLink 2 dialect, severities,
and the ENU/FLU -> NED/FRD conversions of README "Conventions" as wire-ready tuples (those of
:mod:`qball_common.frames`, the project's one frame module, shared with the HIL link).

pymavlink is used only through the generated ``dialects.v20.common`` module
(:data:`qball_common.mavwire.mavlink`; no ``mavutil``: it is slower and keeps process-wide
state).
"""
from __future__ import annotations

import math

from qball_common.frames import enu_to_ned, euler_enu_flu_to_ned_frd, flu_to_frd, ned_to_enu
from qball_common.mavwire import mavlink

__all__ = ["mavlink"]

SEV_WARNING = mavlink.MAV_SEVERITY_WARNING
SEV_INFO = mavlink.MAV_SEVERITY_INFO
UINT16_MAX = 0xFFFF


def yaw_ned_from_enu(yaw_rad: float) -> float:
    """Heading from north, clockwise <-> yaw from east, counter-clockwise (pi/2 - yaw, wrapped;
    the map is its own inverse)."""
    return euler_enu_flu_to_ned_frd(0.0, 0.0, yaw_rad)[2]


def ned3(v) -> tuple[float, float, float]:
    return tuple(float(x) for x in enu_to_ned(v))


def enu3(v) -> tuple[float, float, float]:
    return tuple(float(x) for x in ned_to_enu(v))


def frd3(v) -> tuple[float, float, float]:
    return tuple(float(x) for x in flu_to_frd(v))


def cdeg(angle_rad: float) -> int:
    """Angle -> centidegrees in [0, 35999]."""
    return int(round(math.degrees(angle_rad) * 100.0)) % 36000
