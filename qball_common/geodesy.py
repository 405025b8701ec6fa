"""Fast local ENU -> WGS-84 geodetic about a fixed origin, in scalar math.

A few microseconds a call (pymap3d's vectorised ``enu2geodetic`` takes ~0.2 ms): the origin's
ECEF position comes from pymap3d, ENU -> ECEF is the exact rotation, and ECEF -> geodetic is
pymap3d's closed form (You 2000, eqs. 4a-4c, 7, 13), within 1e-10 deg and 1 um of pymap3d
(tested). Used per step by the SITL's HIL_STATE_QUATERNION and by the autopilot's telemetry.
"""
from __future__ import annotations

import math

import pymap3d


class LocalGeodetic:
    """(east, north, up) m about the origin (lat_deg, lon_deg, alt_m) -> (lat_deg, lon_deg,
    alt_m). The attributes are read by the SITL's compiled frame encoder (sitl.hilframe)."""

    __slots__ = ("_x0", "_y0", "_z0", "_r", "_a", "_b", "_e2ab")

    def __init__(self, lat_deg: float, lon_deg: float, alt_m: float):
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
