"""Frame conversions at the MAVLink edges, and the wind-direction conventions: the one home of
both, for the simulator, the autopilot and the ground station.

Conventions (README "Conventions", ARCHITECTURE "Frames and units"):

* world ENU: x east, y north, z up.  MAVLink world NED: x north, y east, z down.
* body FLU: x forward, y left, z up.  MAVLink body FRD: x forward, y right, z down.
* quaternions are scalar-first ``[w, x, y, z]`` and rotate body vectors into the world:
  ``q_enu_flu`` is body FLU -> world ENU, ``q_ned_frd`` is body FRD -> world NED (the attitude
  quaternion of HIL_STATE_QUATERNION and ATT_POS_MOCAP).
* the hemisphere: ``q`` and ``-q`` are the same attitude. A quaternion that enters the ENU/FLU
  side from MAVLink (:func:`quat_ned_frd_to_enu_flu`) is returned with its scalar part
  ``w >= 0``, so the estimator always starts from the same hemisphere; the way out
  (:func:`quat_enu_flu_to_ned_frd`) is the plain linear map and keeps the sign it is given
  (MAVLink readers accept either, and the SITL's compiled frame encoder reproduces it bit for
  bit).
* wind directions: ``direction_to_deg`` (the simulator's, its TOML ``direction_to_deg`` and
  the bus commands' payload field) is the direction the air moves TOWARD, measured from +x
  (east) toward +y (north), in degrees; ``compass_from_deg`` (ArduPilot's SIM_WIND_DIR,
  ``qball-gcs wind --dir``, the TOML's ``direction_from_deg``) is the compass direction the
  wind comes FROM (0 = from north, 90 = from east).

Vector conversions are axis permutations and sign flips, so their round trips are exact.
The quaternion conversion multiplies by sqrt(1/2) twice on a round trip (exact to 2 ulp)::

    R_ned_from_enu = [[0, 1, 0], [1, 0, 0], [0, 0, -1]]   (a 180 deg turn about (1, 1, 0)/sqrt 2)
    R_flu_from_frd = diag(1, -1, -1)                       (a 180 deg turn about x)
    q_ned_frd = q(R_ned_from_enu) * q_enu_flu * q(R_flu_from_frd)
              = sqrt(1/2) * (w + z, x + y, x - y, w - z)
"""
from __future__ import annotations

import math
from typing import Sequence

__all__ = [
    "enu_to_ned", "ned_to_enu", "flu_to_frd", "frd_to_flu",
    "quat_enu_flu_to_ned_frd", "quat_ned_frd_to_enu_flu", "euler_enu_flu_to_ned_frd",
    "rotate_world_to_body", "quat_from_euler",
    "direction_to_deg_from_compass_from", "compass_from_deg_from_direction_to",
    "direction_to_rad_from_compass_from",
]

_SQRT_HALF = math.sqrt(0.5)


# --- world and body vectors ------------------------------------------------------------------

def enu_to_ned(v_enu: Sequence[float]) -> tuple[float, float, float]:
    """World vector (position, velocity, acceleration, wind) ENU -> NED: (n, e, -u)."""
    return (v_enu[1], v_enu[0], -v_enu[2])


def ned_to_enu(v_ned: Sequence[float]) -> tuple[float, float, float]:
    """World vector NED -> ENU: (e, n, -d)."""
    return (v_ned[1], v_ned[0], -v_ned[2])


def flu_to_frd(v_flu: Sequence[float]) -> tuple[float, float, float]:
    """Body vector (specific force, rates, magnetic field) FLU -> FRD: (x, -y, -z)."""
    return (v_flu[0], -v_flu[1], -v_flu[2])


def frd_to_flu(v_frd: Sequence[float]) -> tuple[float, float, float]:
    """Body vector FRD -> FLU: (x, -y, -z)."""
    return (v_frd[0], -v_frd[1], -v_frd[2])


# --- attitudes -----------------------------------------------------------------------------------

def quat_enu_flu_to_ned_frd(q_enu_flu: Sequence[float]) -> tuple[float, float, float, float]:
    """Attitude ``[w, x, y, z]`` body FLU -> world ENU  to  body FRD -> world NED (the linear
    map of the module doc; the sign is kept). The identity attitude (body x pointing east)
    becomes yaw = +90 deg in NED."""
    w, x, y, z = q_enu_flu[0], q_enu_flu[1], q_enu_flu[2], q_enu_flu[3]
    s = _SQRT_HALF
    return ((w + z) * s, (x + y) * s, (x - y) * s, (w - z) * s)


def quat_ned_frd_to_enu_flu(q_ned_frd: Sequence[float]) -> tuple[float, float, float, float]:
    """Attitude ``[w, x, y, z]`` body FRD -> world NED  to  body FLU -> world ENU, with the
    scalar part ``w >= 0`` (the hemisphere convention of the module doc). The linear map is
    its own inverse, so up to the sign this undoes :func:`quat_enu_flu_to_ned_frd`."""
    a, b, c, d = q_ned_frd[0], q_ned_frd[1], q_ned_frd[2], q_ned_frd[3]
    s = _SQRT_HALF
    w, x, y, z = (a + d) * s, (b + c) * s, (b - c) * s, (a - d) * s
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    return (w, x, y, z)


def euler_enu_flu_to_ned_frd(roll: float, pitch: float, yaw: float
                             ) -> tuple[float, float, float]:
    """Z-Y-X Euler angles (rad) ENU/FLU -> NED/FRD. Roll keeps its sense (right side down is
    positive in both); pitch changes sign (nose down is positive about FLU's left-pointing y,
    nose up about FRD's right-pointing y); yaw from east counter-clockwise becomes yaw from
    north clockwise, wrapped to [-pi, pi]."""
    yaw_ned = math.pi / 2.0 - yaw
    yaw_ned = math.atan2(math.sin(yaw_ned), math.cos(yaw_ned))
    return (roll, -pitch, yaw_ned)


def quat_from_euler(roll: float, pitch: float, yaw: float
                    ) -> tuple[float, float, float, float]:
    """Z-Y-X Euler angles (rad) -> quaternion ``[w, x, y, z]`` in the same frames as the angles
    (ENU/FLU angles give the simulator's attitude, NED/FRD ones the wire's)."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def rotate_world_to_body(q_wxyz: Sequence[float], v_world: Sequence[float]
                         ) -> tuple[float, float, float]:
    """``R(q)^T v``: a world vector expressed in the body frame of the attitude ``q``
    (``q`` rotates body -> world; works for ENU/FLU and NED/FRD alike; ``q`` unit norm)."""
    w, x, y, z = q_wxyz[0], q_wxyz[1], q_wxyz[2], q_wxyz[3]
    vx, vy, vz = v_world[0], v_world[1], v_world[2]
    # rows of R^T are the columns of R
    return (
        (1.0 - 2.0 * (y * y + z * z)) * vx + 2.0 * (x * y + w * z) * vy
        + 2.0 * (x * z - w * y) * vz,
        2.0 * (x * y - w * z) * vx + (1.0 - 2.0 * (x * x + z * z)) * vy
        + 2.0 * (y * z + w * x) * vz,
        2.0 * (x * z + w * y) * vx + 2.0 * (y * z - w * x) * vy
        + (1.0 - 2.0 * (x * x + y * y)) * vz,
    )


# --- wind directions ---------------------------------------------------------------------------

def direction_to_deg_from_compass_from(compass_from_deg: float) -> float:
    """Compass direction the wind comes FROM (0 = from north) -> ``direction_to_deg`` (where
    it blows TOWARD, from +x east toward +y north), normalised to [-180, 180).
    From north (0) -> -90 (toward south, -y)."""
    return (-90.0 - compass_from_deg + 180.0) % 360.0 - 180.0


def compass_from_deg_from_direction_to(direction_to_deg: float) -> float:
    """``direction_to_deg`` -> compass direction the wind comes FROM, [0, 360)."""
    return (-90.0 - direction_to_deg) % 360.0


def direction_to_rad_from_compass_from(compass_from_deg: float) -> float:
    """Compass direction FROM (deg) -> direction TOWARD in ENU, rad in [-pi, pi)."""
    return math.radians(direction_to_deg_from_compass_from(compass_from_deg))
