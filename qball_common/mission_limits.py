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

from qball_common.geodesy import horizontal_distance_m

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

def describe() -> str:
    """One line of the limits, for help texts and messages."""
    return (f"at most {MAX_ITEMS} items, positions within {MAX_DISTANCE_M:g} m of home and "
            f"{max(ALT_MIN_M, 0.0):g}..{ALT_MAX_M:g} m above it")
