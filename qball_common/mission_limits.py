"""The mission limits: one table for the vehicle and the ground station.

The vehicle's mission server (:mod:`autopilot.gcs.missions`) refuses an upload that breaks one of
these; ``qball-gcs mission validate`` / ``upload`` / ``fly`` check a file against the same
numbers before sending it, and ``qball-gcs mission spiral`` refuses to write a mission the
vehicle would reject (or a generator size that would take minutes to build). Keeping them in
one place (``qball_common``, which both sides import) is what makes "valid" on the ground
mean "accepted" on the vehicle.

==========================  ==========  =====================================================
limit                       value       why
==========================  ==========  =====================================================
MAX_ITEMS                   1000        items of one mission (NO_SPACE above); far below the
                                        65,535 sequence numbers MAVLink's uint16 ``seq`` holds
ALT_MIN_M                   -0.01       lowest positional item, m above home (1 cm below 0
                                        for the rounding of MISSION_ITEM_INT)
ALT_MAX_M                   50          highest positional item, m above home
MAX_DISTANCE_M              100         horizontal distance of a positional item from home
                                        (the world origin), m: a QBall2 flies in a lab
                                        arena; 100 m catches a wrong origin or a typo in a
                                        coordinate long before the vehicle flies off
SPEED_MAX_M_S               10          DO_CHANGE_SPEED ground / air speed (MPC_XY_VEL_MAX)
CLIMB_SPEED_MAX_M_S         5           DO_CHANGE_SPEED climb / descent (MPC_Z_VEL_MAX_UP)
==========================  ==========  =====================================================

Home: mission coordinates are about the configured world origin, which is also home (home
altitude = origin altitude; README "Conventions"), so "from home" is "from the origin".
"""
from __future__ import annotations

import math

__all__ = ["MAX_ITEMS", "ALT_MIN_M", "ALT_MAX_M", "MAX_DISTANCE_M", "SPEED_MAX_M_S",
           "CLIMB_SPEED_MAX_M_S", "MAX_SEQ", "horizontal_distance_m", "describe"]

MAX_ITEMS = 1000
ALT_MIN_M = -0.01
ALT_MAX_M = 50.0
MAX_DISTANCE_M = 100.0
SPEED_MAX_M_S = 10.0
CLIMB_SPEED_MAX_M_S = 5.0
#: the largest sequence number (and item count) the mission protocol can carry (uint16)
MAX_SEQ = 0xFFFF

# WGS-84
_A_M = 6378137.0
_E2 = 6.69437999014e-3


def horizontal_distance_m(lat0_deg: float, lon0_deg: float, lat_deg: float,
                          lon_deg: float) -> float:
    """Horizontal distance between two geodetic points, m: the local tangent plane at the
    first (WGS-84 radii of curvature), exact to < 0.1 % within a few km -- what a distance
    limit of this size needs. inf for non-finite input."""
    if not all(math.isfinite(v) for v in (lat0_deg, lon0_deg, lat_deg, lon_deg)):
        return math.inf
    s = math.sin(math.radians(lat0_deg))
    w = math.sqrt(1.0 - _E2 * s * s)
    north_m_per_rad = _A_M * (1.0 - _E2) / (w * w * w)
    east_m_per_rad = _A_M / w * math.cos(math.radians(lat0_deg))
    dlon = (lon_deg - lon0_deg + 180.0) % 360.0 - 180.0
    return math.hypot(math.radians(lat_deg - lat0_deg) * north_m_per_rad,
                      math.radians(dlon) * east_m_per_rad)


def describe() -> str:
    """One line of the limits, for help texts and messages."""
    return (f"at most {MAX_ITEMS} items, positions within {MAX_DISTANCE_M:g} m of home and "
            f"{max(ALT_MIN_M, 0.0):g}..{ALT_MAX_M:g} m above it")
