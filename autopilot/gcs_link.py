"""The autopilot's ground-station link: MAVLink 2 over UDP (the only GCS-facing MAVLink module).

pymavlink is used only here, through the generated ``dialects.v20.common`` module
(:data:`qball_common.mavwire.mavlink`) on a raw non-blocking UDP socket (no ``mavutil``: it is
slower and keeps process-wide state). Frames
follow README "Conventions": the flight stack is ENU / FLU, the wire is NED / FRD; the
conversions are those of :mod:`qball_common.frames` (the project's one frame module, shared
with the HIL link).

Clocks. Telemetry intervals are sim time (``update(t_s, ...)``): at any speed factor a 50 Hz
ATTITUDE is 50 messages per simulated second. Wall time (``wall_now_s``, any monotonic clock
in seconds) is used only where a person or a client program is on the other end: the HEARTBEAT
is also sent when a wall second has passed (a frozen simulation still shows a live vehicle),
the parameter list is paced in wall time, and the GCS-loss failsafe compares the wall time
since the last ground-station HEARTBEAT with ``COM_GCS_TIMEOUT`` (only once a ground station
has been heard: a vehicle flown without one, e.g. ``--experiment paper``, never loses it;
``NAV_GCS_ACT`` then says what the commander does, land by default). Because that clock is the
human's, it scales with the sim speed by itself (at 10x, 5 s of wall time are 50 s of sim
time), as PX4 learned the hard way (its PR #12010); ``speed_factor`` only reports that scale.

Peers. Everything is sent to the configured ``outputs`` (QGC and MAVProxy listen on 14550)
and to every address that sent us a valid message in the last ``PEER_TIMEOUT_S`` wall seconds.

Identity (``identity``, ``qball-autopilot --identity``): "px4" (the default) says
MAV_AUTOPILOT_PX4 in the HEARTBEAT, so that QGC loads its PX4 plugin (mode menu, guided
actions) and MAVProxy names the modes; "generic" says MAV_AUTOPILOT_GENERIC. The custom modes
are PX4's either way. What changes with it: the HEARTBEAT's ``autopilot``, the
AUTOPILOT_VERSION ``flight_sw_version`` (:data:`PX4_COMPAT_VERSION`, or our version), the
DO_SET_MODE / SET_MODE rule below (PX4 numbers only, under px4), and NAV_TAKEOFF (under px4
it is accepted on the ground while disarmed and climbs at the arm, as QGC sends it, and a
COMMAND_LONG param7 at or above home's AMSL altitude is AMSL).

Messages with a ``target_system`` other than ours and not 0 (broadcast), or a
``target_component`` other than ours and not 0, are ignored and counted
(``stats["rx_ignored"]``). SET_POSITION_TARGET_* must name our system exactly.

Offboard setpoints (SET_POSITION_TARGET_LOCAL_NED in LOCAL_NED, SET_POSITION_TARGET_GLOBAL_INT
in GLOBAL_INT / GLOBAL_RELATIVE_ALT_INT): the commander obeys them only in OFFBOARD and only
inside its geofence (:meth:`autopilot.commander.Commander.offboard_setpoint`); in other modes
they only keep the stream alive for a switch to OFFBOARD. Counted in ``stats``: ``sp_applied``,
``sp_held`` (another mode), ``sp_refused`` (non-finite, absurd, outside the fence, another
frame; also counted in ``rx_rejected``). A refusal goes out as a STATUSTEXT of at most 50
characters, at most one per ``SP_TEXT_INTERVAL_S`` wall second (the log counts the others).
Datagrams that do not parse (bad CRC, truncated, garbage) are counted (``stats["rx_bad"]``) and
dropped; the valid messages in the same datagram are still handled.

Telemetry (default intervals; SET_MESSAGE_INTERVAL (511) changes them: interval µs > 0, 0 back
to the default, -1 off; REQUEST_MESSAGE (512) sends one now):

====================  ========  ==========================================================
message               default   content
====================  ========  ==========================================================
HEARTBEAT             1 Hz      fixed; QUADROTOR, PX4 or GENERIC (identity), honest
                                base_mode, PX4 custom_mode
SYS_STATUS            1 Hz      sensors present/enabled/healthy (vision = estimate valid)
ATTITUDE (+_QUAT.)    50 Hz     NED/FRD attitude and body rates
LOCAL_POSITION_NED    30 Hz     position/velocity NED about the world origin
GLOBAL_POSITION_INT   10 Hz     geodetic about ``origin`` (WGS-84, pymap3d), relative to home
GPS_RAW_INT           5 Hz      the same position as a 3D fix with 12 satellites
EXTENDED_SYS_STATE    2 Hz      landed state (commander)
SERVO_OUTPUT_RAW      10 Hz     1000 + 1000 u µs for motors 1..4
VFR_HUD               4 Hz      ground speed (also as airspeed), heading, throttle %, AMSL, climb
MISSION_CURRENT       1 Hz      current item, total, state (also at once on a change)
NAMED_VALUE_FLOAT     10 Hz     SWG_ALPHA, SWG_BETA (rad), ERR_X/Y/Z (m), DHAT_X/Y/Z (m/s^2),
                                WNORM_X, SAT: controller internals on the controller's own
                                axes (x east, y north, z up, as in ``core.D``)
HOME_POSITION         off       on request and whenever the home changes
AUTOPILOT_VERSION     off       on request; PROTOCOL_VERSION (300, MAVLink 2) on request
STATUSTEXT            -         every commander message, every command refusal (chunked > 50)
====================  ========  ==========================================================

Framing: the messages of one send (everything due at one ``update``, a COMMAND_ACK and its
follow-ups) go to each destination in as few UDP datagrams as fit ``MAX_DATAGRAM_BYTES``,
several MAVLink messages per datagram as PX4 sends them (QGC, MAVProxy, MAVSDK and pymavlink's
``parse_buffer`` read them all). The periodic messages (ATTITUDE, ATTITUDE_QUATERNION,
LOCAL_POSITION_NED, GLOBAL_POSITION_INT, GPS_RAW_INT, SERVO_OUTPUT_RAW, NAMED_VALUE_FLOAT) are
framed by a :mod:`struct` fast path that makes the bytes pymavlink's ``pack`` makes (signed
through :func:`qball_common.signing.sign_frame` when signing is on); the geodetic position of
the per-step messages uses :class:`qball_common.geodesy.LocalGeodetic` (pymap3d's closed form
in scalar math, within 1e-10 deg and 1 um of pymap3d), everything else pymavlink.

Commands (COMMAND_LONG and COMMAND_INT; every one gets a COMMAND_ACK, UNSUPPORTED when
unknown, and DENIED/FAILED reasons also go out as STATUSTEXT): COMPONENT_ARM_DISARM (400;
param2 21196 forces), NAV_TAKEOFF (22; COMMAND_LONG param7 = metres above home, NaN or 0 = the
default MIS_TAKEOFF_ALT; COMMAND_INT z in its frame: GLOBAL[_INT] AMSL,
GLOBAL_RELATIVE_ALT[_INT] above home, LOCAL_ENU / LOCAL_NED about the origin), NAV_LAND (21),
NAV_RETURN_TO_LAUNCH (20), MISSION_START (300), DO_SET_MODE (176), DO_CHANGE_SPEED (178),
GET_HOME_POSITION (410), GET_MESSAGE_INTERVAL (510), SET_MESSAGE_INTERVAL (511),
REQUEST_MESSAGE (512), REQUEST_PROTOCOL_VERSION (519), REQUEST_AUTOPILOT_CAPABILITIES (520),
DO_REPOSITION (192: fly to the position and HOLD there, NaN keeps a coordinate: QGC's PX4
"Pause", "Go to location", "Change altitude"; inside the geofence only). NaN or inf in a
required parameter: DENIED. REQUEST_MESSAGE of a message this link does not send (e.g.
COMPONENT_INFORMATION, COMPONENT_METADATA, AVAILABLE_MODES) is DENIED at once, so that QGC
moves on without waiting for its timeouts. The SET_MODE message (11) is answered by a COMMAND_ACK for command 11, as
ArduPilot does.

DO_SET_MODE. param1 must carry MAV_MODE_FLAG_CUSTOM_MODE_ENABLED. Under the px4 identity
``(main, sub) = (param2, param3)`` are always PX4 numbers (what QGC's PX4 plugin, MAVSDK and
pymavlink's ``set_mode_px4`` / MAVProxy send to a PX4 autopilot). Under the generic identity
both dialects are understood, with ``main = param2`` and ``sub = param3``:

1. PX4 layout (``Mode.from_px4(main, sub)``) if ``sub != 0``, or if any of param4..param7 is
   NaN: MAVSDK sends PX4 numbers to a non-ArduPilot autopilot and fills every parameter it does
   not use with NaN (``start_mission`` = (4, 4), ``hold`` = (4, 3), ``offboard.start`` = (6, 0),
   ``set_flight_mode(POSCTL)`` = (3, 0)).
2. Otherwise (sub == 0 and param4..param7 finite, what pymavlink's ``set_mode`` and so
   MAVProxy send: zeros): ArduCopter numbers (``Mode.from_ardupilot``): 3 AUTO, 4 GUIDED,
   5 LOITER, 6 RTL, 9 LAND, 0/2/16 position hold.

SET_MODE (11): custom_mode >= 65536 is the PX4 layout (main << 16 | sub << 24: PX4 main modes
are >= 1, so such values are never ArduCopter numbers), smaller values are ArduCopter numbers
(generic identity only; under px4 they are refused).

Parameters (parameter protocol; ``param_count`` = ``len(params)``, ``param_index`` = table
position). Encoding: PARAM_ENCODE_C_CAST (value converted to float). Every parameter, integer
ones included, is sent as MAV_PARAM_TYPE_REAL32 holding the value: QGC and MAVSDK read integer
types of a non-ArduPilot autopilot bytewise and MAVProxy reads them C-cast, so any INT32 on the
wire would be wrong in one of them, while a REAL32 means the same number to all three (and
C-cast and bytewise agree for REAL32). The store still types and checks integer parameters. A
PARAM_SET is read as C-cast; an integer ``param_type`` whose float is not a whole number (a
bytewise integer, e.g. from MAVSDK ``set_param_int``) is reinterpreted bytewise. Received
floats are taken as the shortest decimal of their float32 (0.85f -> 0.85). Every PARAM_SET
of a known name is answered by PARAM_VALUE (the old value when refused, with a STATUSTEXT); an
unknown name by PARAM_ERROR (DOES_NOT_EXIST). PARAM_REQUEST_LIST streams ``PARAM_RATE_HZ``
parameters per wall second; changes made elsewhere (e.g. DO_CHANGE_SPEED) are announced with
PARAM_VALUE.

MAVLink FTP (FILE_TRANSFER_PROTOCOL): there is no file system. Every request is answered at
once so that clients stop waiting (MAVProxy otherwise waits ~11 s before the parameter
protocol): ResetSessions gets an ACK, everything else a NAK (``req_opcode`` echoed, error in
data[0]: FileNotFound for requests that name a path, InvalidSession for session operations,
UnknownCommand otherwise).

Missions: the mission protocol (upload answered with MISSION_REQUEST_INT, download, clear,
set current, MISSION_ITEM_REACHED, MISSION_CURRENT) is served by
:class:`autopilot.missions.MissionServer` (``self.missions``); its executor flies the mission.

MAVLink 2 signing (``signing``: a :class:`~qball_common.signing.SigningConfig`,
``qball-autopilot --signing-key FILE``): every message sent is signed; only validly signed,
fresh messages are obeyed (commands, modes, missions, parameters, offboard setpoints, even
parameter and mission reads). Unsigned, forged and replayed messages are dropped and counted
(``stats["rx_unauthenticated"]``; by cause in :attr:`GcsLink.signing_counters`). The one
exception is an unsigned HEARTBEAT: it makes its sender a telemetry peer, so an observer without
the key (QGC, a logger) still sees the vehicle, but it does not count as a ground station for the
GCS-loss failsafe. Rules and key files: :mod:`qball_common.signing`.

``.tlog`` (``tlog_path``): every sent and received message, each prefixed by its wall-clock
time as a big-endian uint64 in µs since the epoch, the format ``mavutil.mavlink_connection``
reads.
"""
from __future__ import annotations

import hashlib
import logging
import math
import socket
import struct
import time
from collections import deque
from importlib import metadata
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import pymap3d
from qball_common.frames import enu_to_ned, euler_enu_flu_to_ned_frd, flu_to_frd, ned_to_enu
from qball_common.geodesy import DEFAULT_ORIGIN
from qball_common.geodesy import LocalGeodetic as _LocalGeodetic
from qball_common.mavwire import mavlink
from qball_common.ports import GCS_OUT_BASE_PORT, LOOPBACK
from qball_common.signing import SigningConfig, enable_signing, is_verified, sign_frame

from .commander import (RESULT_ACCEPTED, RESULT_DENIED, RESULT_FAILED, RESULT_UNSUPPORTED,
                        OFFBOARD_MAX_YAW_RAD, SP_APPLIED, SP_HELD, Commander, LandedState,
                        Mode)
from .control import layout as cl
from .hil import Mav2Encoder
from .missions import MissionServer
from .params import ParamStore

__all__ = ["GcsLink", "CAPABILITIES", "IDENTITIES", "PEER_TIMEOUT_S", "PARAM_RATE_HZ",
           "PX4_COMPAT_VERSION"]

log = logging.getLogger(__name__)

CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT)
#: the HEARTBEAT's ``autopilot`` field: "px4" (MAV_AUTOPILOT_PX4, the default: ground stations
#: load their PX4 support) or "generic" (MAV_AUTOPILOT_GENERIC)
IDENTITIES = ("px4", "generic")
#: the PX4 release whose MAVLink interface this link follows, reported as flight_sw_version under
#: the px4 identity (QGC warns below PX4 1.4.1); our own version goes in flight_custom_version
PX4_COMPAT_VERSION = (1, 15, 0)
MAVLINK_VERSION = 200  # PROTOCOL_VERSION: MAVLink 2 only
SP_TEXT_INTERVAL_S = 1.0  # wall s: at most one STATUSTEXT per this about refused setpoints
PEER_TIMEOUT_S = 30.0  # wall s: forget a peer (not an output) that stayed silent this long
MAX_PEERS = 16
PARAM_RATE_HZ = 1000.0  # parameter list pacing, wall clock
PARAM_BURST = 20
MAX_DATAGRAMS_PER_POLL = 4096
MAX_DATAGRAM_BYTES = 1400  # messages sent together share datagrams up to this size (< MTU)
FORCE_MAGIC = 21196  # COMPONENT_ARM_DISARM param2: force

HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
AUTOPILOT_VERSION = mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
HOME_POSITION = mavlink.MAVLINK_MSG_ID_HOME_POSITION
NAMED_VALUE_FLOAT = mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT
VFR_HUD = mavlink.MAVLINK_MSG_ID_VFR_HUD
PROTOCOL_VERSION = 300  # not in pymavlink's common dialect: framed by _ProtocolVersionSpec


class _ProtocolVersionSpec:
    """PROTOCOL_VERSION (300) as :class:`Mav2Encoder` needs it: version, min_version,
    max_version (uint16), spec_version_hash[8], library_version_hash[8] (uint8); CRC extra 217
    (the MAVLink definition's hash, as mavgen computes it)."""
    id = PROTOCOL_VERSION
    crc_extra = 217
    unpacker = struct.Struct("<HHH8B8B")

#: message id -> default interval in sim seconds (-1: only on request / change)
DEFAULT_INTERVALS_S: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 1.0 / 50.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 1.0 / 50.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0 / 30.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 1.0 / 10.0,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0 / 5.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0 / 2.0,
    mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 1.0 / 10.0,
    mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
    NAMED_VALUE_FLOAT: 1.0 / 10.0,
    VFR_HUD: 1.0 / 4.0,
    HOME_POSITION: -1.0,
}

#: NAMED_VALUE_FLOAT names and where they come from: ("E" estimate | "D" diagnostics, index)
NAMED_VALUES: tuple[tuple[str, str, int], ...] = (
    ("SWG_ALPHA", "E", cl.E_ALPHA), ("SWG_BETA", "E", cl.E_BETA),
    ("ERR_X", "D", cl.D_ERR), ("ERR_Y", "D", cl.D_ERR + 1), ("ERR_Z", "D", cl.D_ERR + 2),
    ("DHAT_X", "D", cl.D_DHAT), ("DHAT_Y", "D", cl.D_DHAT + 1), ("DHAT_Z", "D", cl.D_DHAT + 2),
    ("WNORM_X", "D", cl.D_WNORM), ("SAT", "D", cl.D_SAT),
)

_SEV_WARNING = mavlink.MAV_SEVERITY_WARNING
_SEV_INFO = mavlink.MAV_SEVERITY_INFO
_UINT16_MAX = 0xFFFF
_INT_PARAM_TYPES = {
    mavlink.MAV_PARAM_TYPE_UINT8: "<B", mavlink.MAV_PARAM_TYPE_INT8: "<b",
    mavlink.MAV_PARAM_TYPE_UINT16: "<H", mavlink.MAV_PARAM_TYPE_INT16: "<h",
    mavlink.MAV_PARAM_TYPE_UINT32: "<I", mavlink.MAV_PARAM_TYPE_INT32: "<i",
}
_SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
            | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION
            | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink.MAV_SYS_STATUS_AHRS)
# the motion-capture position stands in for GPS: clients (MAVSDK's is_global_position_ok,
# QGC) read global-position health from the GPS bit; GLOBAL_POSITION_INT is derived from it
_SENSORS |= mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_PREARM_CHECK
_ESTIMATE_SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION | mavlink.MAV_SYS_STATUS_AHRS
                     | mavlink.MAV_SYS_STATUS_SENSOR_GPS)

# MAVLink FTP (payload: seq u16, session u8, opcode u8, size u8, req_opcode u8,
# burst_complete u8, padding u8, offset u32, data[239])
_FTP_HEADER = struct.Struct("<HBBBBBBI")
_FTP_PAYLOAD_LEN = 251
_FTP_PATH_OPS = {mavlink.MAV_FTP_OPCODE_LISTDIRECTORY, mavlink.MAV_FTP_OPCODE_OPENFILERO,
                 mavlink.MAV_FTP_OPCODE_CREATEFILE, mavlink.MAV_FTP_OPCODE_REMOVEFILE,
                 mavlink.MAV_FTP_OPCODE_CREATEDIRECTORY, mavlink.MAV_FTP_OPCODE_REMOVEDIRECTORY,
                 mavlink.MAV_FTP_OPCODE_OPENFILEWO, mavlink.MAV_FTP_OPCODE_TRUNCATEFILE,
                 mavlink.MAV_FTP_OPCODE_RENAME, mavlink.MAV_FTP_OPCODE_CALCFILECRC}
_FTP_SESSION_OPS = {mavlink.MAV_FTP_OPCODE_TERMINATESESSION, mavlink.MAV_FTP_OPCODE_READFILE,
                    mavlink.MAV_FTP_OPCODE_WRITEFILE, mavlink.MAV_FTP_OPCODE_BURSTREADFILE}

# SET_POSITION_TARGET_LOCAL_NED type_mask bits
_IGNORE_POS = 0x7
_IGNORE_VEL = 0x38
_IGNORE_ACC = 0x1C0
_IGNORE_YAW = 0x400


# ------------------------------------------------------------------------------- helpers
def _quat_from_euler(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """Z-Y-X Euler angles -> quaternion [w, x, y, z] (the same frames as the angles)."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def _yaw_ned_from_enu(yaw_rad: float) -> float:
    """Heading from north, clockwise <-> yaw from east, counter-clockwise (pi/2 - yaw, wrapped;
    the map is its own inverse)."""
    return euler_enu_flu_to_ned_frd(0.0, 0.0, yaw_rad)[2]


def _ned3(v) -> tuple[float, float, float]:
    return tuple(float(x) for x in enu_to_ned(v))


def _enu3(v) -> tuple[float, float, float]:
    return tuple(float(x) for x in ned_to_enu(v))


def _frd3(v) -> tuple[float, float, float]:
    return tuple(float(x) for x in flu_to_frd(v))


def _cdeg(angle_rad: float) -> int:
    """Angle -> centidegrees in [0, 35999]."""
    return int(round(math.degrees(angle_rad) * 100.0)) % 36000


# ----------------------------------------------------------------------------- decoding
def mode_from_do_set_mode(params: Sequence[float], px4_only: bool = False
                          ) -> tuple[Mode | None, str]:
    """DO_SET_MODE param1..param7 -> (mode or None, reason). The rule is in the module doc;
    ``px4_only`` (the px4 identity): always the PX4 layout, as clients then send it."""
    p1, p2, p3 = params[0], params[1], params[2]
    if not (math.isfinite(p1) and math.isfinite(p2)):
        return None, "DO_SET_MODE: param1 and param2 must be finite"
    if not int(p1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return None, "DO_SET_MODE: only custom modes (param1 with CUSTOM_MODE_ENABLED)"
    if p2 != int(p2) or (math.isfinite(p3) and p3 != int(p3)):
        return None, "DO_SET_MODE: mode numbers must be integers"
    main = int(p2)
    sub = int(p3) if math.isfinite(p3) else 0
    px4 = px4_only or sub != 0 or not math.isfinite(p3) or \
        any(math.isnan(p) for p in params[3:7])
    if px4:
        mode = Mode.from_px4(main, sub)
        return mode, (f"PX4 mode ({main}, {sub})" if mode is not None else
                      f"DO_SET_MODE: PX4 mode ({main}, {sub}) not supported")
    mode = Mode.from_ardupilot(main)
    return mode, (f"ArduCopter mode {main}" if mode is not None else
                  f"DO_SET_MODE: ArduCopter mode {main} not supported")


def mode_from_set_mode(base_mode: int, custom_mode: int, px4_only: bool = False
                       ) -> tuple[Mode | None, str]:
    """SET_MODE (message 11) -> (mode or None, reason). The rule is in the module doc;
    ``px4_only`` (the px4 identity): always the PX4 layout."""
    if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return None, "SET_MODE: only custom modes (MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)"
    if custom_mode >= 1 << 16 or px4_only:
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        mode = Mode.from_px4(main, sub)
        return mode, f"SET_MODE: PX4 mode ({main}, {sub})" + (
            "" if mode is not None else " not supported")
    mode = Mode.from_ardupilot(custom_mode)
    return mode, f"SET_MODE: ArduCopter mode {custom_mode}" + (
        "" if mode is not None else " not supported")


def decode_param_value(value: float, param_type: int) -> float:
    """PARAM_SET value -> number: C-cast, or bytewise for an integer type whose float is not a
    whole number; floats are taken as the shortest decimal of their float32."""
    fmt = _INT_PARAM_TYPES.get(param_type)
    if fmt is not None and not (math.isfinite(value) and value == int(value)):
        raw = struct.pack("<f", value)
        size = struct.calcsize(fmt)
        return float(struct.unpack(fmt, raw[:size])[0])
    if math.isfinite(value):
        return float(str(np.float32(value)))
    return value


def next_on_grid(t_s: float, interval_s: float) -> float:
    """The first multiple of ``interval_s`` after sim time ``t_s``. Telemetry is sampled on this
    grid of sim time, so a flight's telemetry is the same samples at any speed and whenever a
    ground station asked for the stream."""
    return (math.floor(t_s / interval_s + 1e-6) + 1.0) * interval_s


class _Stream:
    __slots__ = ("msg_id", "interval_s", "next_s")

    def __init__(self, msg_id: int, interval_s: float):
        self.msg_id = msg_id
        self.interval_s = interval_s
        self.next_s = -math.inf


class _Packed:
    """A telemetry message framed by a :class:`Mav2Encoder` instead of a pymavlink message
    object: ``pack(mav)`` gives the bytes pymavlink's ``msg.pack(mav)`` gives (unsigned)."""

    __slots__ = ("_enc", "_values")

    def __init__(self, enc: Mav2Encoder, values: tuple):
        self._enc = enc
        self._values = values  # in wire order

    def pack(self, mav) -> bytes:
        frame = self._enc.encode(mav.seq, *self._values)
        if mav.signing.sign_outgoing:
            return sign_frame(frame, self._enc.crc_extra, mav.signing)
        return frame


class _TelemetryEncoders:
    """The fast-path framers of the periodic telemetry of one link (sysid, compid)."""

    __slots__ = ("attitude", "attitude_quaternion", "local_position", "global_position",
                 "gps_raw", "servo_output", "named_value_float")

    def __init__(self, sysid: int, compid: int):
        M = mavlink
        self.attitude = Mav2Encoder(M.MAVLink_attitude_message, sysid, compid)
        self.attitude_quaternion = Mav2Encoder(M.MAVLink_attitude_quaternion_message, sysid,
                                               compid)
        self.local_position = Mav2Encoder(M.MAVLink_local_position_ned_message, sysid, compid)
        self.global_position = Mav2Encoder(M.MAVLink_global_position_int_message, sysid, compid)
        self.gps_raw = Mav2Encoder(M.MAVLink_gps_raw_int_message, sysid, compid)
        self.servo_output = Mav2Encoder(M.MAVLink_servo_output_raw_message, sysid, compid)
        self.named_value_float = Mav2Encoder(M.MAVLink_named_value_float_message, sysid, compid)


class GcsLink:
    """MAVLink 2 ground-station link of one autopilot (see the module doc).

    ``commander``: the :class:`Commander`; ``params``: the :class:`ParamStore`; ``core``: the
    :class:`~autopilot.core.FlightCore` (``E`` estimate, ``D`` diagnostics, ``u`` motors).
    ``origin``: (lat_deg, lon_deg, alt_m AMSL) of the world-frame origin.
    """

    def __init__(self, commander: Commander, params: ParamStore, core, *, sysid: int = 1,
                 compid: int = 1, bind: tuple[str, int] = ("127.0.0.1", 0),
                 outputs: Sequence[tuple[str, int]] | None = None,
                 origin: tuple[float, float, float] = DEFAULT_ORIGIN.as_tuple(),
                 speed_factor: float = 1.0, tlog_path: str | Path | None = None,
                 signing: SigningConfig | None = None, identity: str = "px4"):
        if identity not in IDENTITIES:
            raise ValueError(f"identity must be one of {', '.join(IDENTITIES)}, got {identity!r}")
        if not (1 <= sysid <= 255 and 0 <= compid <= 255):
            raise ValueError(f"sysid must be in [1, 255] and compid in [0, 255], "
                             f"got {sysid}, {compid}")
        lat, lon, alt = (float(v) for v in origin)
        if not (all(math.isfinite(v) for v in (lat, lon, alt)) and abs(lat) <= 90.0
                and abs(lon) <= 180.0):
            raise ValueError(f"origin must be finite (lat in [-90, 90], lon in [-180, 180]), "
                             f"got {origin!r}")
        self.commander = commander
        self.params = params
        self.core = core
        self.sysid = sysid
        self.compid = compid
        self.origin = (lat, lon, alt)
        self.speed_factor = speed_factor
        self.identity = identity
        self._px4 = identity == "px4"
        self._autopilot_type = (mavlink.MAV_AUTOPILOT_PX4 if self._px4
                                else mavlink.MAV_AUTOPILOT_GENERIC)
        self.outputs = [(str(h), int(p)) for h, p in
                        (outputs if outputs is not None else [(LOOPBACK, GCS_OUT_BASE_PORT)])]
        self.stats = dict.fromkeys(("rx_datagrams", "rx_msgs", "rx_bad", "rx_ignored",
                                    "rx_unhandled", "rx_rejected", "rx_unauthenticated",
                                    "tx_msgs", "tx_errors", "sp_applied", "sp_held",
                                    "sp_refused"), 0)
        self._sp_text_wall = -math.inf  # last STATUSTEXT about a refused setpoint
        self._sp_refused_quiet = 0  # refusals since then that got no STATUSTEXT

        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for opt in (socket.SO_RCVBUF, socket.SO_SNDBUF):
            try:
                self._sock.setsockopt(socket.SOL_SOCKET, opt, 1 << 20)
            except OSError:  # pragma: no cover - best effort
                pass
        try:
            self._sock.bind(bind)
        except OSError as exc:  # name the port: "[Errno 98] Address already in use" does not
            self._sock.close()
            raise OSError(exc.errno, f"GCS link: cannot bind udp {bind[0]}:{bind[1]}: "
                                     f"{exc.strerror or exc} (another qball-autopilot on this "
                                     f"port? --instance or --gcs-port choose another)") from exc
        self._sock.setblocking(False)
        self._tx = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.signing = signing
        self.signing_counters = (enable_signing(self._tx, signing) if signing is not None
                                 else None)
        self._fast = _TelemetryEncoders(sysid, compid)
        self._geo = _LocalGeodetic(lat, lon, alt)
        self._rx = self._new_parser()
        self._tlog = open(tlog_path, "wb") if tlog_path is not None else None

        self._peers: dict[tuple[str, int], float] = {}
        self._dests: list[tuple[str, int]] = list(dict.fromkeys(self.outputs))
        self._t_s = 0.0
        self._wall_s = 0.0
        self._t_last_update = -math.inf
        self._hb_next_t = -math.inf
        self._hb_next_wall = -math.inf
        self._hb_state = None  # (armed, mode, failsafe) of the last HEARTBEAT sent
        self._t_moved_wall = -math.inf  # wall time at which sim time last advanced
        self._streams = {i: _Stream(i, v) for i, v in DEFAULT_INTERVALS_S.items()}
        self._builders: dict[int, Callable[[], list]] = {
            HEARTBEAT: self._msg_heartbeat,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self._msg_sys_status,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: self._msg_attitude,
            mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._msg_attitude_quaternion,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._msg_local_position,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._msg_global_position,
            mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: self._msg_gps_raw,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._msg_extended_sys_state,
            mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: self._msg_servo_output,
            mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: self._msg_mission_current,
            NAMED_VALUE_FLOAT: self._msg_named_values,
            VFR_HUD: self._msg_vfr_hud,
            HOME_POSITION: self._msg_home_position,
            AUTOPILOT_VERSION: self._msg_autopilot_version,
            PROTOCOL_VERSION: self._msg_protocol_version,
        }
        self._protocol_version = Mav2Encoder(_ProtocolVersionSpec, sysid, compid)
        self._home_sent: tuple[float, float, float] | None = None
        self._geo_cache: tuple[tuple[float, float, float], tuple[int, int, int]] | None = None
        self._param_queue: deque[int] = deque()
        self._param_tokens = float(PARAM_BURST)
        self._param_wall = None
        self._in_param_set = False
        self._gcs_last_wall: float | None = None
        self._statustext_id = 0
        self.missions = MissionServer(self._tx, self._send, commander, self.origin,
                                      wall_clock=lambda: self._wall_s,
                                      statustext=self.statustext)
        self._handlers = {
            "HEARTBEAT": self._on_heartbeat,
            "COMMAND_LONG": self._on_command,
            "COMMAND_INT": self._on_command,
            "SET_MODE": self._on_set_mode,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_set_position_target,
            "SET_POSITION_TARGET_GLOBAL_INT": self._on_set_position_target,
            "FILE_TRANSFER_PROTOCOL": self._on_ftp,
            "TIMESYNC": self._on_timesync,
            **self.missions.handlers,  # the mission protocol (autopilot.missions)
        }
        self._commands = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm,
            mavlink.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mavlink.MAV_CMD_NAV_LAND: lambda p, m, i: self.commander.request_land(),
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda p, m, i: self.commander.request_rtl(),
            mavlink.MAV_CMD_MISSION_START:
                lambda p, m, i: self.commander.request_mode(Mode.MISSION),
            mavlink.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mavlink.MAV_CMD_DO_CHANGE_SPEED: self._cmd_change_speed,
            mavlink.MAV_CMD_GET_HOME_POSITION: self._cmd_get_home,
            mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_message_interval,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_capabilities,
            mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION: self._cmd_protocol_version,
            mavlink.MAV_CMD_DO_REPOSITION: self._cmd_reposition,
        }
        self._followups: list = []  # messages to send right after the COMMAND_ACK
        params.subscribe(self._on_param_changed)
        log.info("GCS link sysid %d (%s identity) on udp %s:%d, outputs %s", sysid, identity,
                 *self.local_address, ", ".join(f"{h}:{p}" for h, p in self.outputs))

    # ------------------------------------------------------------------------ public
    @property
    def local_address(self) -> tuple[str, int]:
        """The bound (host, port)."""
        return self._sock.getsockname()[:2]

    @property
    def sock(self) -> socket.socket:
        """The UDP socket (for ``select``; read it only through :meth:`poll`)."""
        return self._sock

    @property
    def peers(self) -> list[tuple[str, int]]:
        return list(self._peers)

    def poll(self, wall_now_s: float) -> None:
        """Receive and handle every pending datagram; never blocks."""
        self._wall_s = wall_now_s
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            try:
                data, addr = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:  # e.g. an ICMP error surfaced by the OS
                log.debug("recvfrom: %s", exc)
                self.stats["rx_bad"] += 1
                continue
            self._on_datagram(data, addr[:2], wall_now_s)
        self._service(wall_now_s)

    def update(self, t_s: float, wall_now_s: float) -> None:
        """Send what is due at sim time ``t_s`` (telemetry, HEARTBEAT, STATUSTEXT, params)."""
        if t_s < self._t_last_update:  # the simulation was reset: restart the schedules
            for s in self._streams.values():
                s.next_s = -math.inf
            self._hb_next_t = -math.inf
        if t_s > self._t_last_update:
            self._t_moved_wall = wall_now_s  # sim time is advancing
        self._t_last_update = t_s
        self._t_s = t_s
        self._wall_s = wall_now_s
        self._flush_texts()
        due: list = []  # everything due now is sent together
        # HEARTBEAT: at 1 Hz of sim time, at once when arming, mode or status change, and on
        # the wall clock (1 Hz) only while sim time stands still
        c = self.commander
        hb_state = (c.armed, c.mode, c.failsafe)
        if t_s >= self._hb_next_t - 1e-9 or hb_state != self._hb_state:
            due += self._msg_heartbeat()
            if t_s >= self._hb_next_t - 1e-9:
                self._hb_next_t = next_on_grid(t_s, 1.0)
            self._hb_next_wall = wall_now_s + 1.0
            self._hb_state = hb_state
        elif (wall_now_s >= self._hb_next_wall - 1e-9
              and wall_now_s - self._t_moved_wall >= 1.0):  # sim time stands still
            due += self._msg_heartbeat()
            self._hb_next_wall = wall_now_s + 1.0
        for s in self._streams.values():
            if s.interval_s > 0.0 and t_s >= s.next_s - 1e-9:
                due += self._build(self._builders[s.msg_id])
                s.next_s = next_on_grid(t_s, s.interval_s)  # no burst after a jump
        home = self.commander.home_enu_m
        home = (float(home[0]), float(home[1]), float(home[2]))
        if home != self._home_sent:
            if self._home_sent is not None:
                due += self._msg_home_position()
            self._home_sent = home
        if due:
            self._send_all(due)
        self._service(wall_now_s)

    def message_interval_s(self, msg_id: int) -> float:
        """Current interval of a telemetry stream in sim seconds (-1: off)."""
        return self._streams[msg_id].interval_s

    def close(self) -> None:
        self.params.unsubscribe(self._on_param_changed)
        try:
            self._sock.close()
        finally:
            if self._tlog is not None:
                self._tlog.close()
                self._tlog = None

    def __enter__(self) -> "GcsLink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---------------------------------------------------------------------- sending
    def _send_all(self, msgs) -> None:
        """Frame ``msgs`` (pymavlink messages or :class:`_Packed`) in order and send them to
        every destination, concatenated into datagrams of at most MAX_DATAGRAM_BYTES."""
        tx = self._tx
        tlog = self._tlog
        datagrams = []
        part: list[bytes] = []
        size = n = 0
        for msg in msgs:
            try:
                buf = msg.pack(tx)
            except (struct.error, ValueError, OverflowError) as exc:  # a value out of range
                self._tx_fault(exc)
                continue
            tx.seq = (tx.seq + 1) & 0xFF
            n += 1
            if tlog is not None:
                tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + buf)
            if part and size + len(buf) > MAX_DATAGRAM_BYTES:
                datagrams.append(b"".join(part))
                part, size = [], 0
            part.append(buf)
            size += len(buf)
        if not part:
            return
        self.stats["tx_msgs"] += n
        datagrams.append(part[0] if len(part) == 1 else b"".join(part))
        sendto = self._sock.sendto
        for data in datagrams:
            for addr in self._dests:
                try:
                    sendto(data, addr)
                except OSError as exc:  # full buffer, unreachable: drop, keep going
                    self.stats["tx_errors"] += 1
                    log.debug("sendto %s: %s", addr, exc)

    def _send(self, msg) -> None:
        self._send_all((msg,))

    def _build(self, builder) -> list:
        """A telemetry builder's messages; none when the state it reports cannot be encoded
        (NaN, beyond the field's range: a diverged estimate must not stop the link)."""
        try:
            return builder()
        except (ValueError, OverflowError, struct.error) as exc:
            self._tx_fault(exc)
            return []

    def _tx_fault(self, exc: Exception) -> None:
        self.stats["tx_errors"] += 1
        if self.stats["tx_errors"] & (self.stats["tx_errors"] - 1) == 0:  # 1, 2, 4, 8, ...
            log.warning("t=%.3f telemetry not encodable (%s; %d so far): dropped",
                        self._t_s, exc, self.stats["tx_errors"])

    def statustext(self, severity: int, text: str) -> None:
        """Send a STATUSTEXT now (chunked with id / chunk_seq when longer than 50 chars)."""
        raw = text.encode("ascii", errors="replace")
        if len(raw) <= 50:
            self._send(self._tx.statustext_encode(severity, raw))
            return
        self._statustext_id = self._statustext_id % 0xFFFF + 1
        chunks = [raw[i:i + 50] for i in range(0, len(raw), 50)]
        if len(chunks[-1]) == 50:  # a multiple of 50: an empty chunk terminates the text
            chunks.append(b"")
        for seq, chunk in enumerate(chunks):
            self._send(self._tx.statustext_encode(severity, chunk, self._statustext_id, seq))

    def _flush_texts(self) -> None:
        """The commander's STATUSTEXTs, now: before the HEARTBEAT of a state change they
        explain ("disarmed" arrives no later than the disarmed HEARTBEAT)."""
        msgs = self.commander.messages
        if msgs:
            pending = list(msgs)
            del msgs[:]
            for severity, text in pending:
                log.info("t=%.3f %s", self._t_s, text)
                self.statustext(severity, text)

    def _service(self, wall_now_s: float) -> None:
        self._flush_texts()
        self._check_gcs(wall_now_s)
        self._stream_params(wall_now_s)
        self.missions.update(wall_now_s)  # re-requests, MISSION_ITEM_REACHED, current changes
        stale = [a for a, w in self._peers.items() if wall_now_s - w > PEER_TIMEOUT_S]
        if stale:
            for a in stale:
                del self._peers[a]
            self._update_dests()

    def _update_dests(self) -> None:
        self._dests = list(dict.fromkeys([*self.outputs, *self._peers]))

    # ------------------------------------------------------------------ telemetry
    def _time_boot_ms(self) -> int:
        return int(round(self._t_s * 1000.0)) & 0xFFFFFFFF

    def _time_usec(self) -> int:
        return int(round(self._t_s * 1e6))

    def _msg_heartbeat(self) -> list:
        c = self.commander
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED  # every mode flies to positions
        if c.mode != Mode.POSITION:
            base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED  # the autopilot chooses the targets
        if c.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if c.failsafe:
            status = mavlink.MAV_STATE_CRITICAL
        else:
            status = mavlink.MAV_STATE_ACTIVE if c.armed else mavlink.MAV_STATE_STANDBY
        return [self._tx.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, self._autopilot_type,
                                          base, c.mode.custom_mode, status, 3)]

    def _msg_sys_status(self) -> list:
        health = _SENSORS if self.commander.estimate_ok else _SENSORS & ~_ESTIMATE_SENSORS
        if self.commander.armed or not self.commander.preflight_ok()[0]:
            health &= ~mavlink.MAV_SYS_STATUS_PREARM_CHECK
        # no geofence: report it healthy (as ArduPilot does) so clients see no breach
        health |= mavlink.MAV_SYS_STATUS_GEOFENCE
        return [self._tx.sys_status_encode(_SENSORS, _SENSORS, health, 0, _UINT16_MAX, -1, -1,
                                           0, min(self.stats["rx_bad"], _UINT16_MAX),
                                           0, 0, 0, 0)]

    def _attitude_ned(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        E = self.core.E
        eul = euler_enu_flu_to_ned_frd(E[cl.E_EUL], E[cl.E_EUL + 1], E[cl.E_EUL + 2])
        return eul, _frd3(E[cl.E_OMEGA:cl.E_OMEGA + 3])

    # The fast-path builders give their values in wire order (pymavlink's ordered_fieldnames,
    # arrays flattened), which differs from the *_encode argument order for GPS_RAW_INT,
    # SERVO_OUTPUT_RAW and NAMED_VALUE_FLOAT.
    def _msg_attitude(self) -> list:
        (r, p, y), (wx, wy, wz) = self._attitude_ned()
        return [_Packed(self._fast.attitude, (self._time_boot_ms(), r, p, y, wx, wy, wz))]

    def _msg_attitude_quaternion(self) -> list:
        eul, (wx, wy, wz) = self._attitude_ned()
        q1, q2, q3, q4 = _quat_from_euler(*eul)
        return [_Packed(self._fast.attitude_quaternion,
                        (self._time_boot_ms(), q1, q2, q3, q4, wx, wy, wz, 0.0, 0.0, 0.0, 0.0))]

    def _msg_local_position(self) -> list:
        E = self.core.E
        x, y, z = _ned3(E[cl.E_POS:cl.E_POS + 3])
        vx, vy, vz = _ned3(E[cl.E_VEL:cl.E_VEL + 3])
        return [_Packed(self._fast.local_position, (self._time_boot_ms(), x, y, z, vx, vy, vz))]

    def _geodetic(self, pos_enu_m) -> tuple[int, int, int]:
        """ENU position -> (lat 1e7 deg, lon 1e7 deg, alt mm AMSL), WGS-84 (the altitude is
        used as the height above the ellipsoid, as qball_common.geodesy does, so the ground
        station's conversions are the inverse): pymap3d's closed form in scalar math
        (:class:`qball_common.geodesy.LocalGeodetic`, within 1e-10 deg and 1 um of pymap3d).
        Cached for an unchanged position."""
        key = (float(pos_enu_m[0]), float(pos_enu_m[1]), float(pos_enu_m[2]))
        if self._geo_cache is not None and self._geo_cache[0] == key:
            return self._geo_cache[1]
        lat, lon, alt = self._geo(*key)
        out = (int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7)),
               int(round(float(alt) * 1000.0)))
        self._geo_cache = (key, out)
        return out

    def _msg_global_position(self) -> list:
        E = self.core.E
        lat, lon, alt = self._geodetic(E[cl.E_POS:cl.E_POS + 3])
        rel_mm = int(round((E[cl.E_POS + 2] - self.commander.home_enu_m[2]) * 1000.0))
        vn, ve, vd = _ned3(E[cl.E_VEL:cl.E_VEL + 3])
        hdg = _cdeg(_yaw_ned_from_enu(E[cl.E_EUL + 2]))
        return [_Packed(self._fast.global_position, (
            self._time_boot_ms(), lat, lon, alt, rel_mm, int(round(vn * 100)),
            int(round(ve * 100)), int(round(vd * 100)), hdg))]

    def _msg_gps_raw(self) -> list:
        E = self.core.E
        lat, lon, alt = self._geodetic(E[cl.E_POS:cl.E_POS + 3])
        vn, ve, _ = _ned3(E[cl.E_VEL:cl.E_VEL + 3])
        speed = math.hypot(vn, ve)
        cog = _cdeg(math.atan2(ve, vn)) if speed > 0.05 else _UINT16_MAX
        # wire order: time_usec, lat, lon, alt, eph, epv, vel, cog, fix_type,
        # satellites_visible, alt_ellipsoid, h_acc, v_acc, vel_acc, hdg_acc, yaw
        return [_Packed(self._fast.gps_raw, (
            self._time_usec(), lat, lon, alt, 50, 50,
            min(int(round(speed * 100)), _UINT16_MAX - 1), cog, mavlink.GPS_FIX_TYPE_3D_FIX,
            12, alt, 10, 10, 10, 0, 0))]

    def _msg_extended_sys_state(self) -> list:
        return [self._tx.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED,
                                                   int(self.commander.landed))]

    def _msg_servo_output(self) -> list:
        pwm = [int(round(1000.0 + 1000.0 * min(1.0, max(0.0, float(u))))) for u in self.core.u[:4]]
        # wire order: time_usec, servo1..8, port (0), servo9..16
        return [_Packed(self._fast.servo_output, (self._time_usec() & 0xFFFFFFFF, *pwm,
                                                  0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))]

    def _msg_mission_current(self) -> list:
        return [self.missions.mission_current_msg()]

    def _msg_named_values(self) -> list:
        E, D, ms = self.core.E, self.core.D, self._time_boot_ms()
        enc = self._fast.named_value_float
        # wire order: time_boot_ms, value, name
        return [_Packed(enc, (ms, float((E if src == "E" else D)[i]), name.encode("ascii")))
                for name, src, i in NAMED_VALUES]

    def _msg_vfr_hud(self) -> list:
        """VFR_HUD: ground speed, heading, throttle (mean motor command, %), altitude AMSL,
        climb rate; airspeed is the ground speed (no air-data sensor: the wind is unknown)."""
        E = self.core.E
        vel = E[cl.E_VEL:cl.E_VEL + 3]
        ground_m_s = math.hypot(float(vel[0]), float(vel[1]))
        hdg_deg = math.degrees(_yaw_ned_from_enu(float(E[cl.E_EUL + 2]))) % 360.0
        u = [min(1.0, max(0.0, float(x))) for x in self.core.u[:4]]
        throttle = int(round(100.0 * sum(u) / 4.0))
        alt_m = self.origin[2] + float(E[cl.E_POS + 2])
        return [self._tx.vfr_hud_encode(ground_m_s, ground_m_s, int(round(hdg_deg)) % 360,
                                        throttle, alt_m, float(vel[2]))]

    def _msg_protocol_version(self) -> list:
        """PROTOCOL_VERSION: MAVLink 2 only (QGC falls back to MAVLink 1 without it)."""
        return [_Packed(self._protocol_version, (MAVLINK_VERSION, MAVLINK_VERSION,
                                                 MAVLINK_VERSION, *([0] * 16)))]

    def _msg_home_position(self) -> list:
        home = self.commander.home_enu_m
        lat, lon, alt = self._geodetic(home)
        x, y, z = _ned3(home)
        return [self._tx.home_position_encode(lat, lon, alt, x, y, z, [1.0, 0.0, 0.0, 0.0],
                                              0.0, 0.0, 0.0, self._time_usec())]

    def _msg_autopilot_version(self) -> list:
        """AUTOPILOT_VERSION. flight_sw_version: our package version (generic identity) or
        :data:`PX4_COMPAT_VERSION` (px4 identity: QGC's PX4 support checks it), release type DEV
        (not an official PX4 build); flight_custom_version: our version as PX4 stores its own
        there (bytes 2, 1, 0 = major, minor, patch, which QGC shows)."""
        try:
            parts = [int(p) for p in metadata.version("qball-sitl").split(".")[:3]]
        except (metadata.PackageNotFoundError, ValueError):
            parts = [0, 0, 0]
        parts += [0] * (3 - len(parts))
        parts = [min(255, max(0, v)) for v in parts]
        major, minor, patch = PX4_COMPAT_VERSION if self._px4 else parts
        sw = (major << 24) | (minor << 16) | (patch << 8) | mavlink.FIRMWARE_VERSION_TYPE_DEV
        custom = [parts[2], parts[1], parts[0], 0, 0, 0, 0, 0]
        uid = int.from_bytes(hashlib.blake2b(f"qball-sitl/{self.sysid}".encode(),
                                             digest_size=8).digest(), "little")
        return [self._tx.autopilot_version_encode(CAPABILITIES, sw, 0, 0, 0, custom, [0] * 8,
                                                  [0] * 8, 0, 0, uid)]

    def _param_value(self, index: int):
        name = self.params.name_at(index)
        return self._tx.param_value_encode(name.encode("ascii"), float(self.params.get(name)),
                                           mavlink.MAV_PARAM_TYPE_REAL32, len(self.params), index)

    # ------------------------------------------------------------------- receiving
    def _new_parser(self):
        rx = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        rx.robust_parsing = True
        if self.signing is not None:  # continues the link's signing state (replay window)
            enable_signing(rx, self.signing, self.signing_counters, share_from=self._tx)
        return rx

    def _on_datagram(self, data: bytes, addr: tuple[str, int], wall_now_s: float) -> None:
        self.stats["rx_datagrams"] += 1
        try:
            msgs = self._rx.parse_buffer(data) or []
        except Exception as exc:  # defensive: pymavlink raising on odd input
            log.debug("parse error from %s: %s", addr, exc)
            self._rx = self._new_parser()
            self.stats["rx_bad"] += 1
            return
        bad = False
        if self._rx.buf_len() > 0:  # a truncated frame: datagrams never continue each other
            bad = True
            self._rx = self._new_parser()
        good = []
        for m in msgs:
            if isinstance(m, mavlink.MAVLink_bad_data):
                if m.reason == "Invalid signature":
                    self.stats["rx_unauthenticated"] += 1
                else:
                    bad = True
            elif isinstance(m, mavlink.MAVLink_unknown):
                bad = True  # an id we do not know: no CRC or signature was checked
            else:
                good.append(m)
        if bad:
            self.stats["rx_bad"] += 1
        if not good:
            return
        if addr not in self._peers:
            if len(self._peers) >= MAX_PEERS:
                del self._peers[min(self._peers, key=self._peers.get)]
            self._peers[addr] = wall_now_s
            self._update_dests()
            log.info("t=%.3f GCS link: new peer %s:%d", self._t_s, *addr)
        self._peers[addr] = wall_now_s
        for m in good:
            self.stats["rx_msgs"] += 1
            if self._tlog is not None:
                self._tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + bytes(m.get_msgbuf()))
            self._dispatch(m, wall_now_s)

    def _dispatch(self, m, wall_now_s: float) -> None:
        ts = getattr(m, "target_system", 0)
        tc = getattr(m, "target_component", 0)
        if ts not in (0, self.sysid) or tc not in (0, self.compid):
            self.stats["rx_ignored"] += 1
            return
        handler = self._handlers.get(m.get_type())
        if handler is None:
            self.stats["rx_unhandled"] += 1
            return
        handler(m)

    def _on_heartbeat(self, m) -> None:
        if m.type == mavlink.MAV_TYPE_GCS and (self.signing is None or is_verified(m)):
            self._gcs_last_wall = self._wall_s
            if self.commander.gcs_lost:
                self.commander.gcs_lost = False
                log.warning("t=%.3f GCS heartbeat regained", self._t_s)
                self.statustext(mavlink.MAV_SEVERITY_NOTICE, "GCS link regained")

    def _check_gcs(self, wall_now_s: float) -> None:
        if self._gcs_last_wall is None or self.commander.gcs_lost:
            return
        timeout = self.params.get("COM_GCS_TIMEOUT")
        if wall_now_s - self._gcs_last_wall > timeout:
            self.commander.gcs_lost = True
            if math.isfinite(self.speed_factor):
                scale = f"{timeout * self.speed_factor:.1f} s sim at {self.speed_factor:g}x"
            else:
                scale = "sim time unpaced: --speed max"
            log.warning("t=%.3f GCS lost: no heartbeat for %.1f s wall (%s)", self._t_s, timeout,
                        scale)
            self.statustext(_SEV_WARNING, f"GCS heartbeat lost for {timeout:g} s")

    # --------------------------------------------------------------------- commands
    def _on_command(self, m) -> None:
        is_int = m.get_type() == "COMMAND_INT"
        if is_int:
            p = [m.param1, m.param2, m.param3, m.param4, m.x, m.y, m.z]
        else:
            p = [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7]
        p = [float(v) for v in p]
        handler = self._commands.get(m.command)
        self._followups = []
        if handler is None:
            result, reason = RESULT_UNSUPPORTED, f"command {m.command} unsupported"
        else:
            try:
                result, reason = handler(p, m, is_int)
            except Exception as exc:  # a bug must not kill the link: FAILED, and say why
                log.exception("command %d failed", m.command)
                result, reason = RESULT_FAILED, f"command {m.command} failed: {exc}"
        self._ack(m.command, result, m)
        if result not in (RESULT_ACCEPTED, RESULT_UNSUPPORTED):
            self.statustext(_SEV_WARNING, reason)
        followups, self._followups = self._followups, []
        self._send_all(followups)

    def _ack(self, command: int, result: int, m) -> None:
        self._send(self._tx.command_ack_encode(command, result, 0, 0, m.get_srcSystem(),
                                               m.get_srcComponent()))

    @staticmethod
    def _finite(p: Sequence[float], *indices: int) -> bool:
        return all(math.isfinite(p[i]) for i in indices)

    def _cmd_arm(self, p, m, is_int) -> tuple[int, str]:
        if not self._finite(p, 0) or p[0] not in (0.0, 1.0):
            return RESULT_DENIED, "arm/disarm: param1 must be 1 (arm) or 0 (disarm)"
        return self.commander.request_arm(p[0] == 1.0, force=p[1] == FORCE_MAGIC)

    def _cmd_takeoff(self, p, m, is_int) -> tuple[int, str]:
        z = p[6]
        px4 = self._px4  # PX4: take off from the ground disarmed too (QGC arms after the ACK)
        if math.isinf(z):
            return RESULT_DENIED, "takeoff: altitude must be finite"
        if math.isnan(z):
            return self.commander.request_takeoff(None, allow_disarmed=px4)
        home_up = float(self.commander.home_enu_m[2])
        home_amsl_m = self.origin[2] + home_up
        if not is_int and px4 and z >= home_amsl_m:
            alt = z - home_amsl_m  # PX4 (QGC): param7 is AMSL
        elif not is_int:
            # metres above home (MAVProxy, qball-gcs; a local-only vehicle); under the px4
            # identity a value below home's AMSL altitude cannot be an AMSL take-off altitude,
            # so it is read this way too (unambiguous while home is more than 50 m AMSL)
            alt = z
        elif m.frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                         mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            alt = z
        elif m.frame in (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT):
            alt = z - (self.origin[2] + home_up)
        elif m.frame == mavlink.MAV_FRAME_LOCAL_ENU:
            alt = z - home_up
        elif m.frame == mavlink.MAV_FRAME_LOCAL_NED:
            alt = -z - home_up
        else:
            return RESULT_DENIED, f"takeoff: frame {m.frame} unsupported"
        if alt < 0.0:
            return RESULT_DENIED, f"takeoff: altitude {alt:.2f} m is below home"
        return self.commander.request_takeoff(alt if alt > 0.0 else None,  # 0: the default
                                              allow_disarmed=px4)

    def _request_mode(self, mode: Mode | None, reason: str) -> tuple[int, str]:
        if mode is None:
            return RESULT_DENIED, reason
        return self.commander.request_mode(mode)

    def _cmd_set_mode(self, p, m, is_int) -> tuple[int, str]:
        return self._request_mode(*mode_from_do_set_mode(p, px4_only=self._px4))

    def _on_set_mode(self, m) -> None:
        if m.target_system != self.sysid:
            self.stats["rx_ignored"] += 1
            return
        result, reason = self._request_mode(*mode_from_set_mode(m.base_mode, m.custom_mode,
                                                                px4_only=self._px4))
        self._ack(mavlink.MAVLINK_MSG_ID_SET_MODE, result, m)
        if result != RESULT_ACCEPTED:
            self.statustext(_SEV_WARNING, reason)

    def _cmd_change_speed(self, p, m, is_int) -> tuple[int, str]:
        if not self._finite(p, 0, 1):
            return RESULT_DENIED, "change speed: param1 (type) and param2 (speed) must be finite"
        name = {0.0: "MPC_XY_VEL_MAX", 1.0: "MPC_XY_VEL_MAX", 2.0: "MPC_Z_VEL_MAX_UP",
                3.0: "MPC_LAND_SPEED"}.get(p[0])
        if name is None:
            return RESULT_DENIED, f"change speed: speed type {p[0]:g} unsupported"
        if p[1] == -1.0:
            return RESULT_ACCEPTED, "speed unchanged"
        ok, msg = self.params.reset(name) if p[1] == -2.0 else self.params.set(name, p[1])
        return (RESULT_ACCEPTED, msg) if ok else (RESULT_DENIED, f"change speed: {msg}")

    def _msg_id(self, value: float) -> int | None:
        return int(value) if math.isfinite(value) and value == int(value) and value >= 0 else None

    def _cmd_request_message(self, p, m, is_int) -> tuple[int, str]:
        msg_id = self._msg_id(p[0])
        if msg_id is None or msg_id not in self._builders:
            return RESULT_DENIED, f"request message: {p[0]:g} is not a message this link sends"
        self._followups = self._builders[msg_id]()
        return RESULT_ACCEPTED, ""

    def _cmd_capabilities(self, p, m, is_int) -> tuple[int, str]:
        self._followups = self._msg_autopilot_version()
        return RESULT_ACCEPTED, ""

    def _cmd_protocol_version(self, p, m, is_int) -> tuple[int, str]:
        self._followups = self._msg_protocol_version()
        return RESULT_ACCEPTED, ""

    def _global_to_enu(self, lat_deg: float, lon_deg: float, alt_m: float, frame: int
                       ) -> tuple[float, float, float] | None:
        """A global position in a MAVLink frame -> world ENU (None: frame unsupported, or not a
        position on Earth). Altitudes: AMSL (GLOBAL*) or above home (GLOBAL_RELATIVE_ALT*),
        home altitude = origin altitude + home height, the conventions of the missions."""
        if not (abs(lat_deg) <= 90.0 and abs(lon_deg) <= 180.0 and math.isfinite(alt_m)):
            return None
        home_up = float(self.commander.home_enu_m[2])
        if frame in (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT):
            h = alt_m
        elif frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                       mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            h = alt_m + self.origin[2] + home_up
        else:
            return None
        try:
            e, n, u = pymap3d.geodetic2enu(lat_deg, lon_deg, h, *self.origin, deg=True)
        except (ValueError, ArithmeticError):  # an absurd altitude: not a position on Earth
            return None
        out = (float(e), float(n), float(u))
        return out if all(math.isfinite(v) for v in out) else None

    def _cmd_reposition(self, p, m, is_int) -> tuple[int, str]:
        """DO_REPOSITION (QGC's PX4 "Pause", "Go to location", "Change altitude"): fly to the
        position and hold there (HOLD); NaN latitude/longitude/altitude (COMMAND_INT: x, y =
        INT32_MAX or 0) keep the current one. Inside the geofence only."""
        c = self.commander
        if not c.armed or c.landed == LandedState.ON_GROUND:
            return RESULT_DENIED, "reposition: not flying"
        if is_int:
            lat = p[4] * 1e-7 if p[4] not in (0.0, float(0x7FFFFFFF)) else math.nan
            lon = p[5] * 1e-7 if p[5] not in (0.0, float(0x7FFFFFFF)) else math.nan
            frame = m.frame
        else:
            lat, lon, frame = p[4], p[5], mavlink.MAV_FRAME_GLOBAL  # COMMAND_LONG: AMSL
        alt = p[6]
        if any(math.isinf(v) for v in (lat, lon, alt)) or math.isnan(lat) != math.isnan(lon):
            return RESULT_DENIED, "reposition: latitude and longitude both given or both NaN"
        pos = np.array(c.R[cl.R_POS:cl.R_POS + 3], dtype=float)  # where the reference is now
        if not (math.isnan(lat) and math.isnan(alt)):
            q = self._global_to_enu(lat if not math.isnan(lat) else self.origin[0],
                                    lon if not math.isnan(lon) else self.origin[1],
                                    alt if not math.isnan(alt) else 0.0, frame)
            if q is None:
                return RESULT_DENIED, (f"reposition: frame {frame} unsupported or not a "
                                       f"position on Earth")
            if not math.isnan(lat):
                pos[0:2] = q[0:2]
            if not math.isnan(alt):
                pos[2] = q[2]
        why = c.fence_violation(pos)
        if why:
            return RESULT_DENIED, f"reposition refused: {why}"
        return c.request_reposition(pos)

    def _cmd_get_home(self, p, m, is_int) -> tuple[int, str]:
        self._followups = self._msg_home_position()
        return RESULT_ACCEPTED, ""

    def _cmd_set_message_interval(self, p, m, is_int) -> tuple[int, str]:
        msg_id = self._msg_id(p[0])
        stream = self._streams.get(msg_id) if msg_id is not None else None
        if stream is None:
            return RESULT_DENIED, f"message interval: {p[0]:g} is not a telemetry stream"
        us = p[1]
        if not math.isfinite(us) or us < -1.0:
            return RESULT_DENIED, "message interval: param2 must be -1, 0 or an interval in us"
        if us == 0.0:
            stream.interval_s = DEFAULT_INTERVALS_S[msg_id]
        elif us == -1.0:
            stream.interval_s = -1.0
        else:
            stream.interval_s = us * 1e-6
        stream.next_s = self._t_s  # send at the next update
        return RESULT_ACCEPTED, ""

    def _cmd_get_message_interval(self, p, m, is_int) -> tuple[int, str]:
        msg_id = self._msg_id(p[0])
        if msg_id == HEARTBEAT:
            us = 1_000_000
        elif msg_id is not None and msg_id in self._streams:
            iv = self._streams[msg_id].interval_s
            us = int(round(iv * 1e6)) if iv > 0 else -1
        else:
            return RESULT_DENIED, f"message interval: {p[0]:g} is not a telemetry stream"
        self._followups = [self._tx.message_interval_encode(msg_id, us)]
        return RESULT_ACCEPTED, ""

    # ------------------------------------------------------------------- parameters
    def _on_param_request_list(self, m) -> None:
        self._param_queue = deque(range(len(self.params)))

    def _stream_params(self, wall_now_s: float) -> None:
        if self._param_wall is not None:
            dt = max(0.0, wall_now_s - self._param_wall)
            self._param_tokens = min(float(PARAM_BURST), self._param_tokens + dt * PARAM_RATE_HZ)
        self._param_wall = wall_now_s
        while self._param_queue and self._param_tokens >= 1.0:
            self._param_tokens -= 1.0
            self._send(self._param_value(self._param_queue.popleft()))

    def _on_param_request_read(self, m) -> None:
        if m.param_index >= 0:
            if m.param_index >= len(self.params):
                self._send(self._tx.param_error_encode(
                    m.get_srcSystem(), m.get_srcComponent(), b"", m.param_index,
                    mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST))
                return
            self._send(self._param_value(m.param_index))
            return
        name = m.param_id
        if name not in self.params:
            self._send(self._tx.param_error_encode(
                m.get_srcSystem(), m.get_srcComponent(), name.encode("ascii", "replace")[:16],
                -1, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST))
            return
        self._send(self._param_value(self.params.index(name)))

    def _on_param_set(self, m) -> None:
        name = m.param_id
        if name not in self.params:
            self._send(self._tx.param_error_encode(
                m.get_srcSystem(), m.get_srcComponent(), name.encode("ascii", "replace")[:16],
                -1, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST))
            self.statustext(_SEV_WARNING, f"unknown parameter {name}")
            return
        value = decode_param_value(float(m.param_value), m.param_type)
        self._in_param_set = True
        try:
            ok, msg = self.params.set(name, value)
        finally:
            self._in_param_set = False
        self._send(self._param_value(self.params.index(name)))  # new value, or the old one
        if ok:
            log.info("t=%.3f param %s", self._t_s, msg)
        else:
            log.warning("t=%.3f param refused: %s", self._t_s, msg)
            self.statustext(_SEV_WARNING, msg)

    def _on_param_changed(self, name: str, value: float) -> None:
        if not self._in_param_set:  # changed by a command, a file, the application
            self._send(self._param_value(self.params.index(name)))

    # ------------------------------------------------------------- other messages
    def _on_set_position_target(self, m) -> None:
        """SET_POSITION_TARGET_LOCAL_NED (frame LOCAL_NED) and SET_POSITION_TARGET_GLOBAL_INT
        (frames GLOBAL_INT, GLOBAL_RELATIVE_ALT_INT). The commander decides: obeyed in
        OFFBOARD, remembered in other modes, refused outside the fence or when absurd
        (counted: stats sp_applied / sp_held / sp_refused; refusals as STATUSTEXT, at most one
        per SP_TEXT_INTERVAL_S wall seconds)."""
        if m.target_system != self.sysid:
            self.stats["rx_ignored"] += 1
            return
        is_global = m.get_type() == "SET_POSITION_TARGET_GLOBAL_INT"
        mask = m.type_mask
        use_pos, use_vel = not mask & _IGNORE_POS, not mask & _IGNORE_VEL
        use_acc, use_yaw = not mask & _IGNORE_ACC, not mask & _IGNORE_YAW
        pos = vel = acc = yaw = None
        frame = m.coordinate_frame
        if is_global:
            ok_frame = frame in (mavlink.MAV_FRAME_GLOBAL_INT,
                                 mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
        else:
            ok_frame = frame == mavlink.MAV_FRAME_LOCAL_NED
        if not ok_frame:
            self._refuse_setpoint(f"offboard refused: frame {frame} unsupported")
            return
        if use_pos:
            if is_global:
                q = self._global_to_enu(m.lat_int * 1e-7, m.lon_int * 1e-7, float(m.alt),
                                        frame)
                if q is None:
                    self._refuse_setpoint("offboard refused: not a position on Earth")
                    return
                pos = np.array(q)
            else:
                pos = np.array(_enu3((m.x, m.y, m.z)))
        if use_vel:
            vel = np.array(_enu3((m.vx, m.vy, m.vz)))
        if use_acc:
            acc = np.array(_enu3((m.afx, m.afy, m.afz)))
        if use_yaw:
            yaw = float(m.yaw)
            if math.isfinite(yaw) and abs(yaw) <= OFFBOARD_MAX_YAW_RAD:  # else: refused
                yaw = _yaw_ned_from_enu(yaw)  # NED heading -> ENU yaw
        status, reason = self.commander.offboard_setpoint(pos, vel, acc, yaw)
        if status == SP_APPLIED:
            self.stats["sp_applied"] += 1
        elif status == SP_HELD:
            self.stats["sp_held"] += 1
        else:
            self._refuse_setpoint(reason)

    def _refuse_setpoint(self, reason: str) -> None:
        self.stats["sp_refused"] += 1
        self.stats["rx_rejected"] += 1
        if self._wall_s - self._sp_text_wall < SP_TEXT_INTERVAL_S:
            self._sp_refused_quiet += 1
            return
        # the STATUSTEXT is the reason (one message); the log also counts the quiet ones
        log.warning("t=%.3f %s (%d more refused since the last report, %d in all)", self._t_s,
                    reason, self._sp_refused_quiet, self.stats["sp_refused"])
        self.statustext(_SEV_WARNING, reason)
        self._sp_text_wall = self._wall_s
        self._sp_refused_quiet = 0

    def _on_ftp(self, m) -> None:
        req = bytes(m.payload)
        if len(req) < _FTP_HEADER.size:
            self.stats["rx_rejected"] += 1
            return
        seq, session, opcode, _size, _req_op, _burst, _pad, offset = _FTP_HEADER.unpack_from(req)
        if opcode == mavlink.MAV_FTP_OPCODE_RESETSESSION:
            reply_op, data = mavlink.MAV_FTP_OPCODE_ACK, b""
        else:
            if opcode in _FTP_PATH_OPS:
                err = mavlink.MAV_FTP_ERR_FILENOTFOUND
            elif opcode in _FTP_SESSION_OPS:
                err = mavlink.MAV_FTP_ERR_INVALIDSESSION
            else:
                err = mavlink.MAV_FTP_ERR_UNKNOWNCOMMAND
            reply_op, data = mavlink.MAV_FTP_OPCODE_NAK, bytes([err])
        payload = _FTP_HEADER.pack((seq + 1) & 0xFFFF, session, reply_op, len(data), opcode,
                                   0, 0, offset) + data
        payload += bytes(_FTP_PAYLOAD_LEN - len(payload))
        self._send(self._tx.file_transfer_protocol_encode(0, m.get_srcSystem(),
                                                          m.get_srcComponent(), list(payload)))

    def _on_timesync(self, m) -> None:
        if m.tc1 == 0:  # a request: answer with our (sim) clock in ns
            self._send(self._tx.timesync_encode(int(self._t_s * 1e9), m.ts1))
