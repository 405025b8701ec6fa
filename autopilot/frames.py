"""Frame conversions at the autopilot's MAVLink edges (HIL link and GCS link).

README "Conventions": inside the autopilot everything is world ENU / body FLU; MAVLink is
world NED / body FRD. Vectors convert by permutation and sign flips (exact); quaternions
``[w, x, y, z]`` (body -> world) by the fixed rotations R_ned_from_enu (180 deg about
(1, 1, 0)/sqrt 2) and R_flu_from_frd (180 deg about x):

    q_ned_frd = sqrt(1/2) (w + z, x + y, x - y, w - z)

and back by the inverse of that linear map (:func:`quat_ned_frd_to_enu_flu`).
"""
from __future__ import annotations

import math

_SQRT_HALF = math.sqrt(0.5)


def enu_to_ned(v):
    return (v[1], v[0], -v[2])


def ned_to_enu(v):
    return (v[1], v[0], -v[2])


def flu_to_frd(v):
    return (v[0], -v[1], -v[2])


def frd_to_flu(v):
    return (v[0], -v[1], -v[2])


def quat_enu_flu_to_ned_frd(q):
    w, x, y, z = q[0], q[1], q[2], q[3]
    s = _SQRT_HALF
    return ((w + z) * s, (x + y) * s, (x - y) * s, (w - z) * s)


def quat_ned_frd_to_enu_flu(q):
    """Inverse of :func:`quat_enu_flu_to_ned_frd`."""
    a, b, c, d = q[0], q[1], q[2], q[3]
    s = _SQRT_HALF
    # a = (w+z)s, d = (w-z)s -> w = (a+d)s, z = (a-d)s ; b = (x+y)s, c = (x-y)s -> x = (b+c)s, y = (b-c)s
    w, x, y, z = (a + d) * s, (b + c) * s, (b - c) * s, (a - d) * s
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    return (w, x, y, z)


def euler_enu_flu_to_ned_frd(roll: float, pitch: float, yaw: float):
    """Z-Y-X Euler angles ENU/FLU -> NED/FRD. Roll keeps its sense (right side down is
    positive in both); pitch changes sign (nose down is positive about FLU's left-pointing y,
    nose up about FRD's right-pointing y); yaw from east counter-clockwise becomes yaw from
    north clockwise."""
    yaw_ned = math.pi / 2.0 - yaw
    yaw_ned = math.atan2(math.sin(yaw_ned), math.cos(yaw_ned))
    return (roll, -pitch, yaw_ned)
