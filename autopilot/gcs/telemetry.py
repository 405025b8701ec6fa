"""The GCS link's telemetry: the streams on a grid of sim time, the HEARTBEAT schedule and the
message builders (also those sent only on request). No sockets: :meth:`Telemetry.due` returns
the messages, the link sends them.

Clocks. Telemetry intervals are sim time (``update(t_s, ...)``): at any speed factor a 50 Hz
ATTITUDE is 50 messages per simulated second. The HEARTBEAT is also sent when a wall second has
passed while sim time stands still (a frozen simulation still shows a live vehicle).

Telemetry (default intervals; SET_MESSAGE_INTERVAL (511) changes them: interval µs > 0 (at
most 2^31 - 1, what MESSAGE_INTERVAL can report), 0 back to the default, -1 off; a stream is
sampled once per control step, so it is never faster than the control rate (250 Hz, 4000 µs
apart, unless ``--hil-rate`` says otherwise) whatever the interval asked for: a shorter
request is accepted (as PX4 accepts it) and flown at the control rate, and
GET_MESSAGE_INTERVAL (510) reports the interval the stream is sent at
(:meth:`Telemetry.effective_interval_s`); REQUEST_MESSAGE (512) sends one now):

======================  ========  ==========================================================
message                 default   content
======================  ========  ==========================================================
HEARTBEAT               1 Hz      fixed; QUADROTOR, PX4 or GENERIC (identity), honest
                                  base_mode, PX4 custom_mode
SYS_STATUS              1 Hz      sensors present/enabled/healthy (vision = estimate valid)
ATTITUDE (+_QUAT.)      50 Hz     NED/FRD attitude and body rates
LOCAL_POSITION_NED      30 Hz     position/velocity NED about the world origin
GLOBAL_POSITION_INT     10 Hz     geodetic about ``origin`` (WGS-84, pymap3d), relative to home
GPS_RAW_INT             5 Hz      the same position as a 3D fix with 12 satellites
EXTENDED_SYS_STATE      2 Hz      landed state (commander)
SERVO_OUTPUT_RAW        10 Hz     1000 + 1000 u µs for motors 1..4
VFR_HUD                 4 Hz      ground speed (also as airspeed), heading, throttle %, AMSL, climb
MISSION_CURRENT         1 Hz      current item, total, state (also at once on a change)
NAMED_VALUE_FLOAT       10 Hz     SWG_ALPHA, SWG_BETA (rad), ERR_X/Y/Z (m), DHAT_X/Y/Z (m/s^2),
                                  WNORM_X, SAT, ROPE (0 on ground, 1 taut, 2 slack):
                                  controller internals on the controller's own axes (x east,
                                  y north, z up, as in ``core.D``)
HOME_POSITION           0.5 Hz    as PX4; also on request and at once whenever the home changes
BATTERY_STATUS          0.5 Hz    the simulated battery (:mod:`autopilot.battery`): cell voltages,
                                  remaining %; current and consumption unknown (-1). SYS_STATUS
                                  carries its pack voltage and remaining % too
ORBIT_EXECUTION_STATUS  2 Hz      in ORBIT only: the circle's radius (positive clockwise), centre
ODOMETRY                off       (SET_MESSAGE_INTERVAL / REQUEST_MESSAGE, as PX4's normal mode)
                                  the estimate: LOCAL_NED position, attitude, body FRD velocity and
                                  rates, covariances unknown, estimator MOCAP, quality 100 (-1 lost)
FLIGHT_INFORMATION      off       (as above; MAVSDK's Info asks for 1 Hz) flight_uuid = armings
                                  since start; UTC times 0 (unknown: no wall-clock date, as
                                  SYSTEM_TIME)
GPS_GLOBAL_ORIGIN       off       on request and in answer to SET_GPS_GLOBAL_ORIGIN: the origin
                                  (``--origin``; fixed, a request to move it is refused by
                                  STATUSTEXT)
AUTOPILOT_VERSION       off       on request; PROTOCOL_VERSION (300, MAVLink 2) on request
STATUSTEXT              -         every commander message, every command refusal but of message
                                  intervals and requests (chunked > 50)
======================  ========  ==========================================================

The periodic messages (ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED, GLOBAL_POSITION_INT,
GPS_RAW_INT, SERVO_OUTPUT_RAW, NAMED_VALUE_FLOAT) are framed by a :mod:`struct` fast path that
makes the bytes pymavlink's ``pack`` makes (signed through
:func:`qball_common.signing.sign_frame` when signing is on); the geodetic position of the
per-step messages uses :class:`qball_common.geodesy.LocalGeodetic` (pymap3d's closed form in
scalar math, within 1e-10 deg and 1 um of pymap3d), everything else pymavlink.

Identity: under "px4" the HEARTBEAT says MAV_AUTOPILOT_PX4 and AUTOPILOT_VERSION's
``flight_sw_version`` is :data:`PX4_COMPAT_VERSION`; under "generic" MAV_AUTOPILOT_GENERIC and
our version.
"""
from __future__ import annotations

import hashlib
import math
import struct
from importlib import metadata
from typing import Callable

from qball_common.frames import (euler_enu_flu_to_ned_frd, quat_from_euler,
                                 rotate_world_to_body)
from qball_common.geodesy import LocalGeodetic as _LocalGeodetic
from qball_common.signing import sign_frame

from ..battery import BatteryState, battery_state
from ..commander import Mode
from ..control import layout as cl
from ..hil import Mav2Encoder
from .wire import UINT16_MAX, cdeg, frd3, mavlink, ned3, yaw_ned_from_enu

__all__ = ["Telemetry", "CAPABILITIES", "CAPABILITIES_PX4", "PX4_COMPAT_VERSION", "DEFAULT_INTERVALS_S",
           "NAMED_VALUES", "next_on_grid"]

#: the capabilities of the generic identity; the px4 identity has PARAM_ENCODE_BYTEWISE
#: instead of PARAM_ENCODE_C_CAST (its integer parameters are INT32 bytewise, as PX4's:
#: :mod:`autopilot.gcs.parameters`)
CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION)  # DO_FLIGHTTERMINATION
CAPABILITIES_PX4 = (CAPABILITIES & ~mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
                    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
#: the PX4 release whose MAVLink interface this link follows, reported as flight_sw_version under
#: the px4 identity (QGC warns below PX4 1.4.1); our own version goes in flight_custom_version
PX4_COMPAT_VERSION = (1, 15, 0)
MAVLINK_VERSION = 200  # PROTOCOL_VERSION: MAVLink 2 only

HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
AUTOPILOT_VERSION = mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
HOME_POSITION = mavlink.MAVLINK_MSG_ID_HOME_POSITION
NAMED_VALUE_FLOAT = mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT
VFR_HUD = mavlink.MAVLINK_MSG_ID_VFR_HUD
PROTOCOL_VERSION = 300  # not in pymavlink's common dialect: framed by _ProtocolVersionSpec
ODOMETRY = mavlink.MAVLINK_MSG_ID_ODOMETRY
FLIGHT_INFORMATION = mavlink.MAVLINK_MSG_ID_FLIGHT_INFORMATION
ORBIT_EXECUTION_STATUS = mavlink.MAVLINK_MSG_ID_ORBIT_EXECUTION_STATUS
GPS_GLOBAL_ORIGIN = mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN
BATTERY_STATUS = mavlink.MAVLINK_MSG_ID_BATTERY_STATUS
INT16_MAX = 0x7FFF  # BATTERY_STATUS temperature: unknown
_UNKNOWN_COVARIANCE = [math.nan] + [0.0] * 20  # the first element NaN: unknown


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
    HOME_POSITION: 2.0,     # as PX4 (0.5 Hz), and at once when the home changes
    BATTERY_STATUS: 2.0,    # as PX4 (0.5 Hz)
    ODOMETRY: -1.0,         # off, as in PX4's normal mode: on SET_MESSAGE_INTERVAL
    GPS_GLOBAL_ORIGIN: -1.0,  # on request (MAVSDK's get_gps_global_origin)
    FLIGHT_INFORMATION: -1.0,
    ORBIT_EXECUTION_STATUS: 0.5,  # 2 Hz, in ORBIT only (QGC draws the circle from it)
}

#: NAMED_VALUE_FLOAT names and where they come from: ("E" estimate | "D" diagnostics, index)
NAMED_VALUES: tuple[tuple[str, str, int], ...] = (
    ("SWG_ALPHA", "E", cl.E_ALPHA), ("SWG_BETA", "E", cl.E_BETA),
    ("ERR_X", "D", cl.D_ERR), ("ERR_Y", "D", cl.D_ERR + 1), ("ERR_Z", "D", cl.D_ERR + 2),
    ("DHAT_X", "D", cl.D_DHAT), ("DHAT_Y", "D", cl.D_DHAT + 1), ("DHAT_Z", "D", cl.D_DHAT + 2),
    ("WNORM_X", "D", cl.D_WNORM), ("SAT", "D", cl.D_SAT),
    # rope state: 0 payload on the ground, 1 taut, 2 slack (the swing angles mean something
    # only at 1)
    ("ROPE", "E", cl.E_ROPE),
)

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


def next_on_grid(t_s: float, interval_s: float) -> float:
    """The first multiple of ``interval_s`` after sim time ``t_s``. Telemetry is sampled on this
    grid of sim time, so a flight's telemetry is the same samples at any speed and whenever a
    ground station asked for the stream."""
    return (math.floor(t_s / interval_s + 1e-6) + 1.0) * interval_s


def first_on_grid(t_s: float, interval_s: float) -> float:
    """The first multiple of ``interval_s`` at or after sim time ``t_s`` (``t_s`` itself when
    it is one, to rounding): where a stream asked for at ``t_s`` takes its first sample."""
    return math.ceil(t_s / interval_s - 1e-6) * interval_s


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
                 "gps_raw", "servo_output", "named_value_float", "protocol_version")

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
        self.protocol_version = Mav2Encoder(_ProtocolVersionSpec, sysid, compid)


class Telemetry:
    """The telemetry of one link (see the module doc). ``link``: the
    :class:`~autopilot.gcs.link.GcsLink` whose commander, core, origin and encoder it reads."""

    def __init__(self, link):
        self.link = link
        self._tx = link.transport.tx
        self._version_fields: tuple | None = None  # AUTOPILOT_VERSION, built once
        self._fast = _TelemetryEncoders(link.sysid, link.compid)
        self._geo = _LocalGeodetic(*link.origin)
        self._geo_cache: tuple[tuple[float, float, float], tuple[int, int, int]] | None = None
        self._t_s = 0.0
        self._t_last_update = -math.inf
        self._hb_next_t = -math.inf
        #: nothing on the sim-time grid is due before this (the earliest HEARTBEAT or stream
        #: sample, less the grid tolerance): a frame between two samples costs one comparison
        self._quiet_until_s = -math.inf
        self._hb_next_wall = -math.inf
        self._hb_state = None  # (armed, mode, failsafe) of the last HEARTBEAT sent
        self._t_moved_wall = -math.inf  # wall time at which sim time last advanced
        self._home_sent: tuple[float, float, float] | None = None
        self._armed_since_s: float | None = None  # sim time of the arming, None disarmed
        #: message id -> its stream (interval, next sample); SET_MESSAGE_INTERVAL changes them
        self.streams = {i: _Stream(i, v) for i, v in DEFAULT_INTERVALS_S.items()}
        #: message id -> builder of every message this link sends on its own or on request
        self.builders: dict[int, Callable[[], list]] = {
            HEARTBEAT: self.msg_heartbeat,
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
            HOME_POSITION: self.msg_home_position,
            GPS_GLOBAL_ORIGIN: self.msg_gps_global_origin,
            BATTERY_STATUS: self._msg_battery_status,
            AUTOPILOT_VERSION: self.msg_autopilot_version,
            PROTOCOL_VERSION: self.msg_protocol_version,
            mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: self.msg_system_time,
            ODOMETRY: self._msg_odometry,
            FLIGHT_INFORMATION: self._msg_flight_information,
            ORBIT_EXECUTION_STATUS: self._msg_orbit_execution_status,
        }

    def due(self, t_s: float, wall_now_s: float) -> list:
        """Everything due at sim time ``t_s`` (HEARTBEAT, streams, a changed home), in order."""
        if t_s < self._t_last_update:  # the simulation was reset: restart the schedules
            for s in self.streams.values():
                s.next_s = -math.inf
            self._hb_next_t = -math.inf
            self._quiet_until_s = -math.inf
        if t_s > self._t_last_update:
            self._t_moved_wall = wall_now_s  # sim time is advancing
        self._t_last_update = t_s
        self._t_s = t_s
        c = self.link.commander
        if not c.armed:
            self._armed_since_s = None
        elif self._armed_since_s is None:  # (the simulated battery drains from here)
            self._armed_since_s = t_s
        hb_state = (c.armed, c.mode, c.failsafe)
        home = c.home_enu_m
        home = (float(home[0]), float(home[1]), float(home[2]))
        if (t_s < self._quiet_until_s and hb_state == self._hb_state
                and home == self._home_sent and wall_now_s < self._hb_next_wall - 1e-9):
            return []  # between two samples, nothing changed: what the full pass would say
        due: list = []
        # HEARTBEAT: at 1 Hz of sim time, at once when arming, mode or status change, and on
        # the wall clock (1 Hz) only while sim time stands still
        if t_s >= self._hb_next_t - 1e-9 or hb_state != self._hb_state:
            due += self.msg_heartbeat()
            if t_s >= self._hb_next_t - 1e-9:
                self._hb_next_t = next_on_grid(t_s, 1.0)
            self._hb_next_wall = wall_now_s + 1.0
            self._hb_state = hb_state
        elif (wall_now_s >= self._hb_next_wall - 1e-9
              and wall_now_s - self._t_moved_wall >= 1.0):  # sim time stands still
            due += self.msg_heartbeat()
            self._hb_next_wall = wall_now_s + 1.0
        quiet = self._hb_next_t
        for s in self.streams.values():
            if s.interval_s > 0.0:
                if t_s >= s.next_s - 1e-9:
                    due += self._build(self.builders[s.msg_id])
                    s.next_s = next_on_grid(t_s, s.interval_s)  # no burst after a jump
                if s.next_s < quiet:
                    quiet = s.next_s
        self._quiet_until_s = quiet - 1e-9
        if home != self._home_sent:
            if self._home_sent is not None:
                due += self.msg_home_position()
            self._home_sent = home
        return due

    @property
    def control_period_s(self) -> float:
        """The sim time between two updates of the link (its flight core's control period):
        the shortest interval a stream can be sent at."""
        return float(self.link.core.dt_s)

    def effective_interval_s(self, msg_id: int) -> float:
        """The interval stream ``msg_id`` is sent at, in sim seconds (-1: off): the one asked
        for, but never shorter than :attr:`control_period_s` (a stream is sampled once per
        control step). A longer interval that is not a multiple of the control period is
        kept on average: each point of its grid is sampled at the first control step at or
        after it."""
        interval_s = self.streams[msg_id].interval_s
        if interval_s <= 0.0:
            return -1.0
        return max(interval_s, self.control_period_s)

    def set_interval(self, msg_id: int, interval_s: float) -> None:
        """A stream's new interval in sim seconds (-1: off), its next sample on its grid at or
        after now (SET_MESSAGE_INTERVAL): the samples of a flight do not depend on when a
        ground station asked, which the wall clock decides."""
        stream = self.streams[msg_id]
        stream.interval_s = interval_s
        if interval_s > 0.0:
            stream.next_s = first_on_grid(self.link.t_s, interval_s)
        self._quiet_until_s = -math.inf

    def _build(self, builder) -> list:
        """A telemetry builder's messages; none when the state it reports cannot be encoded
        (NaN, beyond the field's range: a diverged estimate must not stop the link)."""
        try:
            return builder()
        except (ValueError, OverflowError, struct.error) as exc:
            self.link.transport.tx_fault(exc)
            return []

    # ------------------------------------------------------------------ builders
    def _time_boot_ms(self) -> int:
        return int(round(self._t_s * 1000.0)) & 0xFFFFFFFF

    def _time_usec(self) -> int:
        return int(round(self._t_s * 1e6))

    def msg_heartbeat(self) -> list:
        c = self.link.commander
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED  # every mode flies to positions
        if c.mode != Mode.POSITION:
            base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED  # the autopilot chooses the targets
        if c.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if c.failsafe == "flight terminated":  # (commanded: DO_FLIGHTTERMINATION)
            status = mavlink.MAV_STATE_FLIGHT_TERMINATION
        elif c.failsafe:
            status = mavlink.MAV_STATE_CRITICAL
        else:
            status = mavlink.MAV_STATE_ACTIVE if c.armed else mavlink.MAV_STATE_STANDBY
        autopilot = mavlink.MAV_AUTOPILOT_PX4 if self.link.px4 else mavlink.MAV_AUTOPILOT_GENERIC
        return [self._tx.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, autopilot,
                                          base, c.mode.custom_mode, status, 3)]

    def _msg_sys_status(self) -> list:
        c = self.link.commander
        health = _SENSORS if c.estimate_ok else _SENSORS & ~_ESTIMATE_SENSORS
        # the pre-arm check bit: "always healthy when armed" (MAV_SYS_STATUS_PREARM_CHECK)
        if not c.armed and not c.preflight_ok()[0]:
            health &= ~mavlink.MAV_SYS_STATUS_PREARM_CHECK
        # the geofence (GF_MAX_HOR_DIST, GF_MAX_VER_DIST) is always on: present and enabled,
        # healthy while the vehicle's estimate is inside it
        if not c.outside_fence():
            health |= mavlink.MAV_SYS_STATUS_GEOFENCE
        present = _SENSORS | mavlink.MAV_SYS_STATUS_GEOFENCE
        bat = self.battery()
        return [self._tx.sys_status_encode(present, present, health, 0,
                                           int(round(bat.voltage_v * 1000.0)), -1,
                                           int(round(bat.remaining_frac * 100.0)),
                                           0, min(self.link.stats["rx_bad"], UINT16_MAX),
                                           0, 0, 0, 0)]

    def battery(self) -> BatteryState:
        """The simulated battery now (:mod:`autopilot.battery`; SIM_BAT_* parameters)."""
        armed_s = 0.0 if self._armed_since_s is None else self._t_s - self._armed_since_s
        p = self.link.params
        return battery_state(armed_s, p.get("SIM_BAT_DRAIN"), p.get("SIM_BAT_MIN_PCT") / 100.0,
                             int(p.get("BAT1_N_CELLS")))

    def _msg_battery_status(self) -> list:
        bat = self.battery()
        cell_mv = int(round(bat.cell_v * 1000.0))
        n = min(bat.n_cells, 14)
        cells = [cell_mv] * min(n, 10) + [UINT16_MAX] * (10 - min(n, 10))
        ext = [cell_mv] * (n - 10) + [0] * (4 - max(0, n - 10))  # cells 11-14 (0: none)
        return [self._tx.battery_status_encode(
            0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, INT16_MAX,
            cells, -1, -1, -1, int(round(bat.remaining_frac * 100.0)), 0,
            mavlink.MAV_BATTERY_CHARGE_STATE_OK, ext, 0, 0)]

    def _attitude_ned(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        E = self.link.core.E
        eul = euler_enu_flu_to_ned_frd(E[cl.E_EUL], E[cl.E_EUL + 1], E[cl.E_EUL + 2])
        return eul, frd3(E[cl.E_OMEGA:cl.E_OMEGA + 3])

    # The fast-path builders give their values in wire order (pymavlink's ordered_fieldnames,
    # arrays flattened), which differs from the *_encode argument order for GPS_RAW_INT,
    # SERVO_OUTPUT_RAW and NAMED_VALUE_FLOAT.
    def _msg_attitude(self) -> list:
        (r, p, y), (wx, wy, wz) = self._attitude_ned()
        return [_Packed(self._fast.attitude, (self._time_boot_ms(), r, p, y, wx, wy, wz))]

    def _msg_attitude_quaternion(self) -> list:
        eul, (wx, wy, wz) = self._attitude_ned()
        q1, q2, q3, q4 = quat_from_euler(*eul)
        return [_Packed(self._fast.attitude_quaternion,
                        (self._time_boot_ms(), q1, q2, q3, q4, wx, wy, wz, 0.0, 0.0, 0.0, 0.0))]

    def _msg_local_position(self) -> list:
        E = self.link.core.E
        x, y, z = ned3(E[cl.E_POS:cl.E_POS + 3])
        vx, vy, vz = ned3(E[cl.E_VEL:cl.E_VEL + 3])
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
        E = self.link.core.E
        lat, lon, alt = self._geodetic(E[cl.E_POS:cl.E_POS + 3])
        rel_mm = int(round((E[cl.E_POS + 2] - self.link.commander.home_enu_m[2]) * 1000.0))
        vn, ve, vd = ned3(E[cl.E_VEL:cl.E_VEL + 3])
        hdg = cdeg(yaw_ned_from_enu(E[cl.E_EUL + 2]))
        return [_Packed(self._fast.global_position, (
            self._time_boot_ms(), lat, lon, alt, rel_mm, int(round(vn * 100)),
            int(round(ve * 100)), int(round(vd * 100)), hdg))]

    def _msg_gps_raw(self) -> list:
        E = self.link.core.E
        lat, lon, alt = self._geodetic(E[cl.E_POS:cl.E_POS + 3])
        vn, ve, _ = ned3(E[cl.E_VEL:cl.E_VEL + 3])
        speed = math.hypot(vn, ve)
        cog = cdeg(math.atan2(ve, vn)) if speed > 0.05 else UINT16_MAX
        # wire order: time_usec, lat, lon, alt, eph, epv, vel, cog, fix_type,
        # satellites_visible, alt_ellipsoid, h_acc, v_acc, vel_acc, hdg_acc, yaw
        return [_Packed(self._fast.gps_raw, (
            self._time_usec(), lat, lon, alt, 50, 50,
            min(int(round(speed * 100)), UINT16_MAX - 1), cog, mavlink.GPS_FIX_TYPE_3D_FIX,
            12, alt, 10, 10, 10, 0, 0))]

    def _msg_extended_sys_state(self) -> list:
        return [self._tx.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED,
                                                   int(self.link.commander.landed))]

    def _msg_servo_output(self) -> list:
        pwm = [int(round(1000.0 + 1000.0 * min(1.0, max(0.0, float(u)))))
               for u in self.link.core.u[:4]]
        # wire order: time_usec, servo1..8, port (0), servo9..16
        return [_Packed(self._fast.servo_output, (self._time_usec() & 0xFFFFFFFF, *pwm,
                                                  0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))]

    def _msg_mission_current(self) -> list:
        return [self.link.missions.mission_current_msg()]

    def _msg_named_values(self) -> list:
        E, D, ms = self.link.core.E, self.link.core.D, self._time_boot_ms()
        enc = self._fast.named_value_float
        # wire order: time_boot_ms, value, name
        return [_Packed(enc, (ms, float((E if src == "E" else D)[i]), name.encode("ascii")))
                for name, src, i in NAMED_VALUES]

    def _msg_vfr_hud(self) -> list:
        """VFR_HUD: ground speed, heading, throttle (mean motor command, %), altitude AMSL,
        climb rate; airspeed is the ground speed (no air-data sensor: the wind is unknown)."""
        E = self.link.core.E
        vel = E[cl.E_VEL:cl.E_VEL + 3]
        ground_m_s = math.hypot(float(vel[0]), float(vel[1]))
        hdg_deg = math.degrees(yaw_ned_from_enu(float(E[cl.E_EUL + 2]))) % 360.0
        u = [min(1.0, max(0.0, float(x))) for x in self.link.core.u[:4]]
        throttle = int(round(100.0 * sum(u) / 4.0))
        alt_m = self.link.origin[2] + float(E[cl.E_POS + 2])
        return [self._tx.vfr_hud_encode(ground_m_s, ground_m_s, int(round(hdg_deg)) % 360,
                                        throttle, alt_m, float(vel[2]))]

    def _msg_odometry(self) -> list:
        """ODOMETRY as PX4 sends it: position in LOCAL_NED about the world origin, the
        attitude quaternion, velocity and rates in the body FRD frame (the child frame)."""
        E = self.link.core.E
        (r, p, y), rates = self._attitude_ned()
        x, yy, z = ned3(E[cl.E_POS:cl.E_POS + 3])
        q = quat_from_euler(r, p, y)  # body FRD -> NED
        vb = rotate_world_to_body(q, ned3(E[cl.E_VEL:cl.E_VEL + 3]))
        quality = 100 if self.link.commander.estimate_ok else -1
        return [self._tx.odometry_encode(
            self._time_usec(), mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD, x, yy, z,
            list(q), *vb, *rates, _UNKNOWN_COVARIANCE,
            _UNKNOWN_COVARIANCE, 0, mavlink.MAV_ESTIMATOR_TYPE_MOCAP, quality)]

    def _msg_flight_information(self) -> list:
        """FLIGHT_INFORMATION: the boot time (sim), flight_uuid the armings since start; the
        UTC times 0, unknown (a simulation has no wall-clock date; SYSTEM_TIME says 0 too)."""
        return [self._tx.flight_information_encode(self._time_boot_ms(), 0, 0,
                                                   self.link.commander.flights, 0)]

    def msg_protocol_version(self) -> list:
        """PROTOCOL_VERSION: MAVLink 2 only (QGC falls back to MAVLink 1 without it)."""
        return [_Packed(self._fast.protocol_version, (MAVLINK_VERSION, MAVLINK_VERSION,
                                                      MAVLINK_VERSION, *([0] * 16)))]

    def msg_system_time(self) -> list:
        """SYSTEM_TIME: time_boot_ms is sim time (the clock of every timestamped message);
        time_unix_usec 0 (a simulation has no wall-clock date). Also sent right after the
        COMMAND_ACK of an accepted arm, which dates the arming in a tlog."""
        return [self._tx.system_time_encode(0, self._time_boot_ms())]

    def _msg_orbit_execution_status(self) -> list:
        """ORBIT_EXECUTION_STATUS while in ORBIT (nothing otherwise): the radius (positive
        clockwise) and the centre, GLOBAL frame (latitude, longitude 1e7 deg, AMSL m)."""
        c = self.link.commander
        o = c.orbit
        if o is None or c.mode != Mode.ORBIT or not c.armed:
            return []
        lat, lon, alt_mm = self._geodetic(o.center_enu_m)
        return [self._tx.orbit_execution_status_encode(
            self._time_usec(), o.signed_radius_m, mavlink.MAV_FRAME_GLOBAL, lat, lon,
            alt_mm / 1000.0)]

    def msg_home_position(self) -> list:
        home = self.link.commander.home_enu_m
        lat, lon, alt = self._geodetic(home)
        x, y, z = ned3(home)
        return [self._tx.home_position_encode(lat, lon, alt, x, y, z, [1.0, 0.0, 0.0, 0.0],
                                              0.0, 0.0, 0.0, self._time_usec())]

    def msg_gps_global_origin(self) -> list:
        """GPS_GLOBAL_ORIGIN: the geodetic point of the world frame's origin (the autopilot's
        ``--origin``), on request and in answer to SET_GPS_GLOBAL_ORIGIN."""
        lat, lon, alt = self.link.origin
        return [self._tx.gps_global_origin_encode(int(round(lat * 1e7)), int(round(lon * 1e7)),
                                                  int(round(alt * 1e3)), self._time_usec())]

    def msg_autopilot_version(self) -> list:
        """AUTOPILOT_VERSION. flight_sw_version: our package version (generic identity) or
        :data:`PX4_COMPAT_VERSION` (px4 identity: QGC's PX4 support checks it), release type DEV
        (not an official PX4 build); flight_custom_version: our version as PX4 stores its own
        there (bytes 2, 1, 0 = major, minor, patch, which QGC shows). Its fields are worked out
        once (reading the package metadata takes about a millisecond: a burst of requests
        must not hold up the control loop)."""
        if self._version_fields is None:
            try:
                parts = [int(p) for p in metadata.version("qball-sitl").split(".")[:3]]
            except (metadata.PackageNotFoundError, ValueError):
                parts = [0, 0, 0]
            parts += [0] * (3 - len(parts))
            parts = [min(255, max(0, v)) for v in parts]
            major, minor, patch = PX4_COMPAT_VERSION if self.link.px4 else parts
            sw = (major << 24) | (minor << 16) | (patch << 8) | mavlink.FIRMWARE_VERSION_TYPE_DEV
            custom = [parts[2], parts[1], parts[0], 0, 0, 0, 0, 0]
            uid = int.from_bytes(hashlib.blake2b(f"qball-sitl/{self.link.sysid}".encode(),
                                                 digest_size=8).digest(), "little")
            caps = CAPABILITIES_PX4 if self.link.px4 else CAPABILITIES
            self._version_fields = (caps, sw, 0, 0, 0, custom, [0] * 8, [0] * 8, 0, 0, uid)
        return [self._tx.autopilot_version_encode(*self._version_fields)]
