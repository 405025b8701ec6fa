"""The geodetic origin and the WGS-84 maths: the one home of both, for every package.

The world frame is ENU metres (x east, y north, z up) about an origin given by geodetic
latitude, longitude and altitude (README "Conventions"). Missions, GLOBAL_POSITION_INT,
GPS_RAW_INT and HIL_STATE_QUATERNION are geodetic; physics and control are ENU. Every
conversion between the two goes through this module, so that the simulator, the autopilot and
the ground station agree to the micrometre.

Altitudes are called AMSL (as MAVLink does) but are used as heights above the WGS-84 ellipsoid
(as PX4 SITL does). Both directions use the same convention, so they are exact inverses; the
geoid offset only shifts the whole frame.

* :class:`GeoOrigin`, :data:`DEFAULT_ORIGIN`: the origin (also home).
* :func:`enu_to_geodetic`, :func:`geodetic_to_enu`: the reference conversions (pymap3d).
* :class:`LocalGeodetic`: the fast per-step ENU -> geodetic path, a few microseconds a call
  (pymap3d's vectorised ``enu2geodetic`` takes ~0.2 ms): the origin's ECEF position comes from
  pymap3d, ENU -> ECEF is the exact rotation, and ECEF -> geodetic is pymap3d's closed form
  (You 2000, eqs. 4a-4c, 7, 13), within 1e-10 deg and 1 um of pymap3d (tested). Used per step
  by the SITL's HIL_STATE_QUATERNION and by the autopilot's telemetry.
* :func:`horizontal_distance_m`: the distance check of the mission limits.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import pymap3d

__all__ = ["WGS84_A_M", "WGS84_E2", "SIM_ALT_RANGE_M", "GeoOrigin", "DEFAULT_ORIGIN", "enu_to_geodetic",
           "geodetic_to_enu", "LocalGeodetic", "horizontal_distance_m"]

#: WGS-84 semi-major axis, m
WGS84_A_M = 6378137.0
#: WGS-84 first eccentricity squared (to the precision of the mission limits' distance check)
WGS84_E2 = 6.69437999014e-3
#: the altitudes (m AMSL) of an origin the simulator flies at
SIM_ALT_RANGE_M = (-1000.0, 20000.0)


@dataclass(frozen=True)
class GeoOrigin:
    """Geodetic position of the world-frame origin (also home; WGS-84): latitude and longitude
    in degrees, altitude in m above mean sea level (used as the ellipsoid height). Any finite
    altitude is an origin (a mission file may name any home); the simulator takes only those
    of :data:`SIM_ALT_RANGE_M` (:meth:`check_simulated`)."""
    lat_deg: float
    lon_deg: float
    alt_m: float

    def __post_init__(self) -> None:
        for name in ("lat_deg", "lon_deg", "alt_m"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ValueError(f"GeoOrigin.{name} must be a number, got {v!r}")
            if not math.isfinite(v):
                raise ValueError(f"GeoOrigin.{name} must be finite, got {v!r}")
        if not -90.0 <= self.lat_deg <= 90.0:
            raise ValueError(f"GeoOrigin.lat_deg must be in [-90, 90], got {self.lat_deg!r}")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise ValueError(f"GeoOrigin.lon_deg must be in [-180, 180], got {self.lon_deg!r}")

    def check_simulated(self) -> "GeoOrigin":
        """``self`` if the simulator can fly at its altitude (:data:`SIM_ALT_RANGE_M`);
        ValueError naming the field otherwise."""
        lo, hi = SIM_ALT_RANGE_M
        if not lo <= self.alt_m <= hi:
            raise ValueError(f"GeoOrigin.alt_m must be in [{lo:g}, {hi:g}], got {self.alt_m!r}")
        return self

    def as_tuple(self) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_m)."""
        return (self.lat_deg, self.lon_deg, self.alt_m)


#: PX4 SITL's default home (Zurich, Irchel park): what QGC and MAVSDK users expect. Its
#: altitude matches the simulator's default ``environment.ground_altitude_amsl_m`` so that the
#: barometer and the geodetic truth agree.
DEFAULT_ORIGIN = GeoOrigin(lat_deg=47.397742, lon_deg=8.545594, alt_m=488.0)


def enu_to_geodetic(pos_enu_m: Sequence[float], origin: GeoOrigin = DEFAULT_ORIGIN
                    ) -> tuple[float, float, float]:
    """World position (east, north, up in m) -> (lat_deg, lon_deg, alt_m AMSL), pymap3d."""
    lat, lon, alt = pymap3d.enu2geodetic(float(pos_enu_m[0]), float(pos_enu_m[1]),
                                         float(pos_enu_m[2]), origin.lat_deg, origin.lon_deg,
                                         origin.alt_m, deg=True)
    return float(lat), float(lon), float(alt)


def geodetic_to_enu(lat_deg: float, lon_deg: float, alt_m: float,
                    origin: GeoOrigin = DEFAULT_ORIGIN) -> tuple[float, float, float]:
    """(lat_deg, lon_deg, alt_m AMSL) -> world position (east, north, up in m), pymap3d."""
    e, n, u = pymap3d.geodetic2enu(float(lat_deg), float(lon_deg), float(alt_m), origin.lat_deg,
                                   origin.lon_deg, origin.alt_m, deg=True)
    return float(e), float(n), float(u)


class LocalGeodetic:
    """(east, north, up) m about a fixed origin -> (lat_deg, lon_deg, alt_m), fast (module doc).

    Built from a :class:`GeoOrigin` or from ``(lat_deg, lon_deg, alt_m)``. The SITL's compiled
    frame encoder (``sitl.hilframe``) reads :meth:`kernel_constants`."""

    __slots__ = ("origin", "_x0", "_y0", "_z0", "_r", "_a", "_b", "_e2ab")

    def __init__(self, lat_deg: float | GeoOrigin = DEFAULT_ORIGIN, lon_deg: float | None = None,
                 alt_m: float | None = None):
        if isinstance(lat_deg, GeoOrigin):
            origin = lat_deg
        else:
            origin = GeoOrigin(float(lat_deg), float(lon_deg), float(alt_m))
        self.origin = origin
        lat_deg, lon_deg, alt_m = origin.lat_deg, origin.lon_deg, origin.alt_m
        x0, y0, z0 = pymap3d.geodetic2ecef(lat_deg, lon_deg, alt_m, deg=True)
        self._x0, self._y0, self._z0 = float(x0), float(y0), float(z0)
        lat = math.radians(lat_deg)
        lon = math.radians(lon_deg)
        sl, cl = math.sin(lat), math.cos(lat)
        so, co = math.sin(lon), math.cos(lon)
        # columns: east, north, up unit vectors in ECEF
        self._r = (-so, -sl * co, cl * co,
                   co, -sl * so, cl * so,
                   0.0, cl, sl)
        ell = pymap3d.Ellipsoid.from_name("wgs84")
        self._a = float(ell.semimajor_axis)
        self._b = float(ell.semiminor_axis)
        self._e2ab = self._a * self._a - self._b * self._b  # E^2

    def kernel_constants(self) -> tuple[tuple[float, float, float], tuple[float, ...], float,
                                        float, float]:
        """What a compiled encoder needs to do :meth:`enu_to_geodetic` itself: the origin in
        ECEF (x0, y0, z0) m, the ENU -> ECEF rotation (9 floats, row-major: the columns are
        the east, north and up unit vectors), the WGS-84 semi-axes a and b, m, and
        E^2 = a^2 - b^2, m^2."""
        return (self._x0, self._y0, self._z0), self._r, self._a, self._b, self._e2ab

    def enu_to_geodetic(self, east_m: float, north_m: float, up_m: float
                        ) -> tuple[float, float, float]:
        """(east, north, up) in m -> (lat_deg, lon_deg, alt_m)."""
        r = self._r
        x = self._x0 + r[0] * east_m + r[1] * north_m + r[2] * up_m
        y = self._y0 + r[3] * east_m + r[4] * north_m + r[5] * up_m
        z = self._z0 + r[6] * east_m + r[7] * north_m + r[8] * up_m
        a, b, e2 = self._a, self._b, self._e2ab
        E = math.sqrt(e2)
        r2 = x * x + y * y + z * z
        u = math.sqrt(0.5 * (r2 - e2) + 0.5 * math.hypot(r2 - e2, 2.0 * E * z))
        hxy = math.hypot(x, y)
        huE = math.hypot(u, E)
        if u < 1e-3 or hxy < 1e-3:  # on the axis or at the centre: the pymap3d special cases
            beta = 0.0 if abs(z) < 1e-9 else math.copysign(math.pi / 2, z)
        else:
            beta = math.atan(huE / u * z / hxy)
            beta += ((b * u - a * huE + e2) * math.sin(beta)) / (
                a * huE / math.cos(beta) - e2 * math.cos(beta))
        lat = math.atan(a / b * math.tan(beta))
        lon = math.atan2(y, x)
        cos_beta = math.cos(beta)
        alt = math.hypot(z - b * math.sin(beta), hxy - a * cos_beta)
        inside = x * x / a ** 2 + y * y / a ** 2 + z * z / b ** 2 < 1.0
        if inside:
            alt = -alt
        return math.degrees(lat), math.degrees(lon), alt

    __call__ = enu_to_geodetic


def horizontal_distance_m(lat0_deg: float, lon0_deg: float, lat_deg: float,
                          lon_deg: float) -> float:
    """Horizontal distance between two geodetic points, m: the local tangent plane at the
    first (WGS-84 radii of curvature), exact to < 0.1 % within a few km -- what a distance
    limit of the mission's size needs. inf for non-finite input."""
    if not all(math.isfinite(v) for v in (lat0_deg, lon0_deg, lat_deg, lon_deg)):
        return math.inf
    s = math.sin(math.radians(lat0_deg))
    w = math.sqrt(1.0 - WGS84_E2 * s * s)
    north_m_per_rad = WGS84_A_M * (1.0 - WGS84_E2) / (w * w * w)
    east_m_per_rad = WGS84_A_M / w * math.cos(math.radians(lat0_deg))
    dlon = (lon_deg - lon0_deg + 180.0) % 360.0 - 180.0
    return math.hypot(math.radians(lat_deg - lat0_deg) * north_m_per_rad,
                      math.radians(dlon) * east_m_per_rad)
