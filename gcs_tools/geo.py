"""Local world frame <-> geodetic coordinates (WGS84), via pymap3d.

The world frame is the paper's: ENU metres (x east, y north, z up) about an
origin given by geodetic latitude, longitude and altitude (see the README
"Conventions"). Missions, GLOBAL_POSITION_INT and GPS_RAW_INT are geodetic;
physics and control are ENU. Every conversion between the two goes through this
module so that the ground station and the autopilot agree to the micrometre.

Altitudes are called AMSL (as MAVLink does) but are used as heights above the
WGS84 ellipsoid in the conversion. Both directions use the same convention, so
they are exact inverses; the geoid offset only shifts the whole frame and does
not change distances measurably over a laboratory-sized flight area.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pymap3d

__all__ = [
    "Origin",
    "DEFAULT_ORIGIN",
    "enu_to_geodetic",
    "geodetic_to_enu",
]


@dataclass(frozen=True)
class Origin:
    """Geodetic position of the world-frame origin (also used as home).

    lat_deg: latitude in degrees, [-90, 90]
    lon_deg: longitude in degrees, [-180, 180]
    alt_m:   altitude in metres AMSL
    """

    lat_deg: float
    lon_deg: float
    alt_m: float

    def __post_init__(self) -> None:
        for name in ("lat_deg", "lon_deg", "alt_m"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"Origin.{name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"Origin.{name} must be finite, got {value!r}")
        if abs(self.lat_deg) > 90.0:
            raise ValueError(f"Origin.lat_deg must be in [-90, 90], got {self.lat_deg!r}")
        if abs(self.lon_deg) > 180.0:
            raise ValueError(f"Origin.lon_deg must be in [-180, 180], got {self.lon_deg!r}")


#: PX4 SITL's default home (Zurich, Irchel park): what QGC and MAVSDK users expect.
DEFAULT_ORIGIN = Origin(lat_deg=47.397742, lon_deg=8.545594, alt_m=488.0)


def enu_to_geodetic(
    pos_enu_m: tuple[float, float, float], origin: Origin = DEFAULT_ORIGIN
) -> tuple[float, float, float]:
    """World-frame position (east, north, up in m) -> (lat_deg, lon_deg, alt_m AMSL)."""
    east_m, north_m, up_m = (float(v) for v in pos_enu_m)
    lat_deg, lon_deg, alt_m = pymap3d.enu2geodetic(
        east_m, north_m, up_m, origin.lat_deg, origin.lon_deg, origin.alt_m, deg=True
    )
    return float(lat_deg), float(lon_deg), float(alt_m)


def geodetic_to_enu(
    lat_deg: float, lon_deg: float, alt_m: float, origin: Origin = DEFAULT_ORIGIN
) -> tuple[float, float, float]:
    """(lat_deg, lon_deg, alt_m AMSL) -> world-frame position (east, north, up in m)."""
    east_m, north_m, up_m = pymap3d.geodetic2enu(
        float(lat_deg), float(lon_deg), float(alt_m),
        origin.lat_deg, origin.lon_deg, origin.alt_m, deg=True,
    )
    return float(east_m), float(north_m), float(up_m)
