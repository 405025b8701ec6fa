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
HOLD_MAX_S                  3600        a waypoint's hold, a LOITER_TIME or a NAV_DELAY, s:
                                        an hour is far beyond a battery; a longer time is a
                                        unit slip (ms for s) that would park the vehicle
                                        (LOITER_UNLIM is the way to hold until told)
==========================  ==========  =====================================================

The commands and frames both sides take (:data:`SUPPORTED_COMMANDS`): the navigation commands
flown, DO_CHANGE_SPEED and DO_JUMP, and the camera and gimbal commands of QGC and MAVSDK
plans (:data:`IGNORED_COMMANDS`), which are stored, sent back on a download and skipped in
flight, as PX4 skips what it has no hardware for (a QBall2 carries no camera).

Home: mission coordinates are about the configured world origin, which is also home (home
altitude = origin altitude; README "Conventions"), so "from home" is "from the origin".
"""
from __future__ import annotations

from qball_common.geodesy import horizontal_distance_m
from qball_common.mavwire import mavlink as _M

__all__ = ["MAX_ITEMS", "ALT_MIN_M", "ALT_MAX_M", "MAX_DISTANCE_M", "SPEED_MAX_M_S",
           "CLIMB_SPEED_MAX_M_S", "HOLD_MAX_S", "MAX_SEQ", "horizontal_distance_m", "describe",
           "POSITIONAL_COMMANDS", "NON_POSITIONAL_COMMANDS", "IGNORED_COMMANDS",
           "SUPPORTED_COMMANDS", "RELATIVE_ALT_FRAMES", "AMSL_FRAMES", "GLOBAL_FRAMES",
           "NON_POSITIONAL_FRAMES"]

#: Commands that carry a position in x, y, z (lat, lon, alt).
POSITIONAL_COMMANDS = frozenset({
    _M.MAV_CMD_NAV_WAYPOINT, _M.MAV_CMD_NAV_SPLINE_WAYPOINT, _M.MAV_CMD_NAV_LOITER_TIME,
    _M.MAV_CMD_NAV_LOITER_UNLIM, _M.MAV_CMD_NAV_LAND, _M.MAV_CMD_NAV_TAKEOFF,
})
#: Commands without a position (x, y, z unused). NAV_DELAY holds where the vehicle is for
#: param1 seconds (MAVSDK's ``loiter_time_s``).
NON_POSITIONAL_COMMANDS = frozenset({
    _M.MAV_CMD_NAV_RETURN_TO_LAUNCH, _M.MAV_CMD_DO_CHANGE_SPEED, _M.MAV_CMD_DO_JUMP,
    _M.MAV_CMD_NAV_DELAY,
})
#: Camera and gimbal commands: accepted and stored, skipped in flight (no camera on board).
IGNORED_COMMANDS = frozenset({
    _M.MAV_CMD_DO_DIGICAM_CONFIGURE, _M.MAV_CMD_DO_DIGICAM_CONTROL,
    _M.MAV_CMD_DO_MOUNT_CONFIGURE, _M.MAV_CMD_DO_MOUNT_CONTROL,
    _M.MAV_CMD_DO_SET_CAM_TRIGG_DIST, _M.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL,
    _M.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, _M.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE,
    _M.MAV_CMD_IMAGE_START_CAPTURE, _M.MAV_CMD_IMAGE_STOP_CAPTURE,
    _M.MAV_CMD_VIDEO_START_CAPTURE, _M.MAV_CMD_VIDEO_STOP_CAPTURE,
    _M.MAV_CMD_SET_CAMERA_MODE, _M.MAV_CMD_SET_CAMERA_ZOOM, _M.MAV_CMD_SET_CAMERA_FOCUS,
})
SUPPORTED_COMMANDS = POSITIONAL_COMMANDS | NON_POSITIONAL_COMMANDS | IGNORED_COMMANDS

RELATIVE_ALT_FRAMES = frozenset({_M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                 _M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})
AMSL_FRAMES = frozenset({_M.MAV_FRAME_GLOBAL, _M.MAV_FRAME_GLOBAL_INT})
#: Frames of positional commands.
GLOBAL_FRAMES = RELATIVE_ALT_FRAMES | AMSL_FRAMES
#: Non-positional commands may also use MAV_FRAME_MISSION (2): QGC writes it for them.
NON_POSITIONAL_FRAMES = GLOBAL_FRAMES | {_M.MAV_FRAME_MISSION}

MAX_ITEMS = 1000
ALT_MIN_M = -0.01
ALT_MAX_M = 50.0
MAX_DISTANCE_M = 100.0
SPEED_MAX_M_S = 10.0
CLIMB_SPEED_MAX_M_S = 5.0
HOLD_MAX_S = 3600.0
#: the largest sequence number (and item count) the mission protocol can carry (uint16)
MAX_SEQ = 0xFFFF

def describe() -> str:
    """One line of the limits, for help texts and messages."""
    return (f"at most {MAX_ITEMS} items, positions within {MAX_DISTANCE_M:g} m of home and "
            f"{max(ALT_MIN_M, 0.0):g}..{ALT_MAX_M:g} m above it")
