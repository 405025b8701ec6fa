"""The autopilot's ground-station link, one module per job (as PX4 splits its mavlink receiver).

:mod:`.link` composes :class:`~autopilot.gcs.link.GcsLink` from the socket side
(:mod:`.transport`) and the protocol handlers, which never touch a socket: :mod:`.telemetry`
(the sim-time streams), :mod:`.commands` (COMMAND_LONG / COMMAND_INT, SET_MODE),
:mod:`.parameters` (PARAM_*), :mod:`.missions` (MISSION_*), :mod:`.ftp` (MAVLink FTP) and
:mod:`.offboard` (SET_POSITION_TARGET_*, inside the geofence); :mod:`.wire` holds what they share.
"""
