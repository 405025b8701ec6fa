"""Frame conversions at the simulator's MAVLink edge: ENU/FLU <-> NED/FRD, and local ENU <->
geodetic around an origin.

This is the only module in :mod:`sitl` that converts between the simulator's frames and
MAVLink's. The conventions (README "Conventions", ARCHITECTURE "Frames and units"):

* world ENU: x east, y north, z up.  MAVLink world NED: x north, y east, z down.
* body FLU: x forward, y left, z up.  MAVLink body FRD: x forward, y right, z down.
* quaternions are scalar-first ``[w, x, y, z]`` and rotate body vectors into the world:
  ``q_enu_flu`` is body FLU -> world ENU, ``q_ned_frd`` is body FRD -> world NED (the attitude
  quaternion of HIL_STATE_QUATERNION and ATT_POS_MOCAP).
* wind directions: the simulator's ``direction_to_deg`` is the direction the wind blows
  TOWARD, measured from +x (east) toward +y (north); ArduPilot's SIM_WIND_DIR is the compass
  direction the wind comes FROM (0 = from north, 90 = from east).

Vector conversions are axis permutations and sign flips, so their round trips are exact.
The quaternion conversion multiplies by sqrt(1/2) twice on a round trip (exact to 2 ulp).

    R_ned_from_enu = [[0, 1, 0], [1, 0, 0], [0, 0, -1]]   (a 180 deg turn about (1, 1, 0)/sqrt 2)
    R_flu_from_frd = diag(1, -1, -1)                       (a 180 deg turn about x)
    q_ned_frd = q(R_ned_from_enu) * q_enu_flu * q(R_flu_from_frd)
              = sqrt(1/2) * (w + z, x + y, x - y, w - z)

Geodetic conversions use WGS-84 through pymap3d (:func:`enu_to_geodetic`,
:func:`geodetic_to_enu`). :class:`LocalGeodetic` is the fast per-step path of the bridge: the
local ENU -> ECEF step is exact linear algebra, and ECEF -> geodetic is the same closed form
pymap3d uses (You, 2000), in scalar math; tests hold it to pymap3d within 1e-10 deg and 1 um.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import pymap3d

from qball_common.geodesy import LocalGeodetic as _LocalGeodetic

__all__ = [
    "GeoOrigin", "DEFAULT_ORIGIN", "LocalGeodetic",
    "enu_to_ned", "ned_to_enu", "flu_to_frd", "frd_to_flu",
    "quat_enu_flu_to_ned_frd", "quat_ned_frd_to_enu_flu", "rotate_world_to_body",
    "enu_to_geodetic", "geodetic_to_enu",
    "direction_to_deg_from_compass_from", "compass_from_deg_from_direction_to",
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


def quat_enu_flu_to_ned_frd(q_enu_flu: Sequence[float]) -> tuple[float, float, float, float]:
    """Attitude ``[w, x, y, z]`` body FLU -> world ENU  to  body FRD -> world NED.

    The identity attitude (body x pointing east) becomes yaw = +90 deg in NED."""
    w, x, y, z = q_enu_flu[0], q_enu_flu[1], q_enu_flu[2], q_enu_flu[3]
    s = _SQRT_HALF
    return ((w + z) * s, (x + y) * s, (x - y) * s, (w - z) * s)


def quat_ned_frd_to_enu_flu(q_ned_frd: Sequence[float]) -> tuple[float, float, float, float]:
    """Attitude ``[w, x, y, z]`` body FRD -> world NED  to  body FLU -> world ENU (the inverse
    of :func:`quat_enu_flu_to_ned_frd`, which is its own inverse)."""
    return quat_enu_flu_to_ned_frd(q_ned_frd)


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
    """ArduPilot wind direction (compass, where the wind comes FROM, 0 = from north) -> the
    simulator's ``direction_to_deg`` (where it blows TOWARD, from +x east toward +y north),
    normalised to [-180, 180).  From north (0) -> -90 (toward south, -y)."""
    return (-90.0 - compass_from_deg + 180.0) % 360.0 - 180.0


def compass_from_deg_from_direction_to(direction_to_deg: float) -> float:
    """The simulator's ``direction_to_deg`` -> compass direction the wind comes FROM, [0, 360)."""
    return (-90.0 - direction_to_deg) % 360.0


# --- geodetic ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class GeoOrigin:
    """Geodetic position of the world-frame origin (WGS-84): latitude and longitude in degrees,
    altitude in m above mean sea level (taken as the ellipsoid height, as PX4 SITL does)."""
    lat_deg: float
    lon_deg: float
    alt_m: float

    def __post_init__(self) -> None:
        for name in ("lat_deg", "lon_deg", "alt_m"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"GeoOrigin.{name} must be a finite number, got {v!r}")
        if not -90.0 <= self.lat_deg <= 90.0:
            raise ValueError(f"GeoOrigin.lat_deg must be in [-90, 90], got {self.lat_deg!r}")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise ValueError(f"GeoOrigin.lon_deg must be in [-180, 180], got {self.lon_deg!r}")
        if not -1000.0 <= self.alt_m <= 20000.0:
            raise ValueError(f"GeoOrigin.alt_m must be in [-1000, 20000], got {self.alt_m!r}")


#: PX4 SITL's default home (Zurich, Irchel park); its altitude matches the simulator's default
#: ``environment.ground_altitude_amsl_m`` so that the barometer and the geodetic truth agree.
DEFAULT_ORIGIN = GeoOrigin(lat_deg=47.397742, lon_deg=8.545594, alt_m=488.0)


def enu_to_geodetic(pos_enu_m: Sequence[float], origin: GeoOrigin = DEFAULT_ORIGIN
                    ) -> tuple[float, float, float]:
    """World position (east, north, up in m) -> (lat_deg, lon_deg, alt_m) with pymap3d."""
    lat, lon, alt = pymap3d.enu2geodetic(float(pos_enu_m[0]), float(pos_enu_m[1]),
                                         float(pos_enu_m[2]), origin.lat_deg, origin.lon_deg,
                                         origin.alt_m, deg=True)
    return float(lat), float(lon), float(alt)


def geodetic_to_enu(lat_deg: float, lon_deg: float, alt_m: float,
                    origin: GeoOrigin = DEFAULT_ORIGIN) -> tuple[float, float, float]:
    """(lat_deg, lon_deg, alt_m) -> world position (east, north, up in m) with pymap3d."""
    e, n, u = pymap3d.geodetic2enu(float(lat_deg), float(lon_deg), float(alt_m), origin.lat_deg,
                                   origin.lon_deg, origin.alt_m, deg=True)
    return float(e), float(n), float(u)


class LocalGeodetic(_LocalGeodetic):
    """Fast local ENU -> geodetic around a fixed :class:`GeoOrigin` (a few microseconds per
    call): :class:`qball_common.geodesy.LocalGeodetic` (pymap3d's closed form in scalar math)."""

    __slots__ = ("origin",)

    def __init__(self, origin: GeoOrigin = DEFAULT_ORIGIN):
        super().__init__(origin.lat_deg, origin.lon_deg, origin.alt_m)
        self.origin = origin
