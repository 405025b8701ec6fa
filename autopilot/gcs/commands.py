"""The GCS link's commands: COMMAND_LONG and COMMAND_INT, and the SET_MODE message. No sockets:
the replies go out through the link.

Every command gets a COMMAND_ACK, UNSUPPORTED when unknown, and DENIED/FAILED reasons also go
out as STATUSTEXT: COMPONENT_ARM_DISARM (400; param2 21196 forces), NAV_TAKEOFF (22;
COMMAND_LONG param7 = metres above home, NaN or 0 = the default MIS_TAKEOFF_ALT; COMMAND_INT z
in its frame: GLOBAL[_INT] AMSL, GLOBAL_RELATIVE_ALT[_INT] above home, LOCAL_ENU / LOCAL_NED
about the origin), NAV_LAND (21), NAV_RETURN_TO_LAUNCH (20), MISSION_START (300; its
first_item / last_item: ``_cmd_mission_start``), DO_SET_MODE
(176), DO_CHANGE_SPEED (178), GET_HOME_POSITION (410), GET_MESSAGE_INTERVAL (510: the
interval the stream is sent at, never shorter than the control period, whatever
SET_MESSAGE_INTERVAL asked for; -1 off, 0 a message this link never sends on its own),
SET_MESSAGE_INTERVAL (511), REQUEST_MESSAGE (512), REQUEST_PROTOCOL_VERSION (519),
REQUEST_AUTOPILOT_CAPABILITIES (520), DO_FLIGHTTERMINATION (185: motors off, latched until
a restart or a reboot, as PX4), PREFLIGHT_REBOOT_SHUTDOWN (246: the reboot of the flight logic
in place, disarmed only), DO_REPOSITION (192: fly to the position and HOLD there,
NaN keeps a coordinate: QGC's PX4 "Pause", "Go to location", "Change altitude"; inside the
geofence only), DO_ORBIT (34: fly a circle, ``_cmd_orbit``; the whole circle inside the
geofence only), DO_SET_HOME (179: param1 1 below the vehicle, 0 at param5/6 -- COMMAND_LONG
lat, lon; COMMAND_INT x, y degE7 in a GLOBAL or GLOBAL_TERRAIN frame -- within the mission
limits' distance of the origin, on the ground whatever param7 says (home altitude = origin
altitude); the vehicle, in flight also its target and mission, must stay inside the geofence
about it; kept across armings: ``Commander.request_set_home``). NaN or inf
in a required parameter: DENIED. REQUEST_MESSAGE of a message this
link does not send (e.g. COMPONENT_INFORMATION, COMPONENT_METADATA, AVAILABLE_MODES) is DENIED
at once, so that QGC moves on without waiting for its timeouts. The SET_MODE message (11) is
answered by a COMMAND_ACK for command 11, as ArduPilot does.

Identity: under "px4" NAV_TAKEOFF is accepted on the ground while disarmed and climbs at the
arm, as QGC sends it, and a COMMAND_LONG param7 at or above home's AMSL altitude is AMSL.

DO_SET_MODE. Without MAV_MODE_FLAG_CUSTOM_MODE_ENABLED in param1, the px4 identity reads the
base-mode flags as PX4 does (AUTO_ENABLED: MISSION; MANUAL_INPUT_ENABLED: POSCTL, the
manual and stabilised modes flown as position hold as below; neither: DENIED, where PX4
accepts it as a command that changes nothing), the generic
one refuses it, as ArduPilot. Under the px4 identity
``(main, sub) = (param2, param3)`` are always PX4 numbers (what QGC's PX4 plugin, MAVSDK and
pymavlink's ``set_mode_px4`` / MAVProxy send to a PX4 autopilot). Under the generic identity
both dialects are understood, with ``main = param2`` and ``sub = param3``:

1. PX4 layout (``Mode.from_px4(main, sub)``) if ``sub != 0``, or if any of param4..param7 is
   NaN: MAVSDK sends PX4 numbers to a non-ArduPilot autopilot and fills every parameter it does
   not use with NaN (``start_mission`` = (4, 4), ``hold`` = (4, 3), ``offboard.start`` = (6, 0),
   ``set_flight_mode(POSCTL)`` = (3, 0)).
2. Otherwise (sub == 0 and param4..param7 finite, what pymavlink's ``set_mode`` and so
   MAVProxy send: zeros): ArduCopter numbers (``Mode.from_ardupilot``): 3 AUTO, 4 GUIDED,
   5 LOITER, 6 RTL, 7 CIRCLE (ORBIT), 9 LAND, 0/2/16 position hold.

SET_MODE (11): custom_mode >= 65536 is the PX4 layout (main << 16 | sub << 24: PX4 main modes
are >= 1, so such values are never ArduCopter numbers), smaller values are ArduCopter numbers
(generic identity only; under px4 they are refused).
"""
from __future__ import annotations

import logging
import math
from typing import Sequence

import numpy as np

from qball_common import mission_limits as limits

from ..commander import (RESULT_ACCEPTED, RESULT_DENIED, RESULT_FAILED,
                         RESULT_TEMPORARILY_REJECTED, RESULT_UNSUPPORTED, Commander,
                         LandedState, Mode)
from ..params import COMMANDER_PARAMS
from ..control import layout as cl
from .offboard import GLOBAL_FRAMES, global_to_enu
from .telemetry import DEFAULT_INTERVALS_S, HEARTBEAT
from .wire import SEV_WARNING, mavlink, yaw_ned_from_enu

__all__ = ["Commands", "mode_from_do_set_mode", "mode_from_set_mode", "FORCE_MAGIC"]

log = logging.getLogger(__name__)

FORCE_MAGIC = 21196  # COMPONENT_ARM_DISARM param2: force
#: DO_CHANGE_SPEED's kinds -> the name of the parameter that limits them (the commander's
#: table of their fields, named as in the parameter table)
_SPEED_PARAM = {kind: next(spec.name for spec, f in COMMANDER_PARAMS if f == field)
                for kind, field in Commander.SPEED_LIMIT_PARAMS.items()}
#: the longest message interval (us): MESSAGE_INTERVAL.interval_us is an int32
INTERVAL_US_MAX = 2**31 - 1
#: commands whose refusal is not said in a STATUSTEXT (every other refusal is): what ground
#: station libraries send on their own at connection (MAVSDK asks for the intervals of
#: messages this vehicle does not send, QGC requests component metadata), as PX4 answers
#: them with the COMMAND_ACK alone
QUIET_REFUSALS = frozenset((mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                             mavlink.MAV_CMD_GET_MESSAGE_INTERVAL,
                             mavlink.MAV_CMD_REQUEST_MESSAGE))


def mode_from_do_set_mode(params: Sequence[float], px4_only: bool = False
                          ) -> tuple[Mode | None, str]:
    """DO_SET_MODE param1..param7 -> (mode or None, reason). The rule is in the module doc;
    ``px4_only`` (the px4 identity): always the PX4 layout, as clients then send it."""
    p1, p2, p3 = params[0], params[1], params[2]
    if not math.isfinite(p1) or p1 != int(p1) or not 0 <= p1 <= 255:
        return None, "DO_SET_MODE: param1 (the base mode) must be an integer in [0, 255]"
    if not int(p1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        if px4_only:
            return _px4_base_mode(int(p1), "DO_SET_MODE")
        return None, "DO_SET_MODE: only custom modes (param1 with CUSTOM_MODE_ENABLED)"
    if not math.isfinite(p2):
        return None, "DO_SET_MODE: param1 and param2 must be finite"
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
        if px4_only:
            return _px4_base_mode(base_mode, "SET_MODE")
        return None, "SET_MODE: only custom modes (MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)"
    if custom_mode >= 1 << 16 or px4_only:
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        mode = Mode.from_px4(main, sub)
        return mode, f"SET_MODE: PX4 mode ({main}, {sub})" + (
            "" if mode is not None else " not supported")
    mode = Mode.from_ardupilot(custom_mode)
    return mode, f"SET_MODE: ArduCopter mode {custom_mode}" + (
        "" if mode is not None else " not supported")


def _px4_base_mode(base_mode: int, what: str) -> tuple[Mode | None, str]:
    """A mode from the base-mode flags alone, as PX4's commander reads a DO_SET_MODE / SET_MODE
    without CUSTOM_MODE_ENABLED: AUTO_ENABLED -> the mission, MANUAL_INPUT + GUIDED -> POSCTL,
    MANUAL_INPUT otherwise (MANUAL, STABILIZED) -> POSCTL too, as PX4's custom MANUAL and
    STABILIZED are flown here (no manual input: position hold)."""
    F = mavlink
    if base_mode & F.MAV_MODE_FLAG_AUTO_ENABLED:
        return Mode.MISSION, f"{what}: base mode AUTO: MISSION"
    if base_mode & F.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED:
        return Mode.POSITION, f"{what}: base mode MANUAL_INPUT: POSCTL"
    return None, (f"{what}: base mode {base_mode} names no mode (set AUTO_ENABLED, "
                  f"MANUAL_INPUT_ENABLED, or CUSTOM_MODE_ENABLED with a custom mode)")


def _finite(p: Sequence[float], *indices: int) -> bool:
    return all(math.isfinite(p[i]) for i in indices)


def _msg_id(value: float) -> int | None:
    return int(value) if math.isfinite(value) and value == int(value) and value >= 0 else None


#: COMMAND_INT frames of DO_SET_HOME: x, y latitude and longitude (its altitude is not used)
_HOME_FRAMES = GLOBAL_FRAMES + (mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT,
                                mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT)


class Commands:
    """COMMAND_LONG / COMMAND_INT and SET_MODE of one link (see the module doc). ``link``: the
    :class:`~autopilot.gcs.link.GcsLink` (commander, params, origin, telemetry, sending)."""

    def __init__(self, link):
        self.link = link
        self._tx = link.transport.tx
        c = link.commander
        self.handlers = {"COMMAND_LONG": self._on_command, "COMMAND_INT": self._on_command,
                         "SET_MODE": self._on_set_mode}
        self._commands = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm,
            mavlink.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mavlink.MAV_CMD_NAV_LAND: lambda p, m, i: c.request_land(),
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda p, m, i: c.request_rtl(),
            mavlink.MAV_CMD_MISSION_START: self._cmd_mission_start,
            mavlink.MAV_CMD_DO_SET_MISSION_CURRENT: self._cmd_set_mission_current,
            mavlink.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mavlink.MAV_CMD_DO_CHANGE_SPEED: self._cmd_change_speed,
            mavlink.MAV_CMD_GET_HOME_POSITION: self._cmd_get_home,
            mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_message_interval,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_capabilities,
            mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION: self._cmd_protocol_version,
            mavlink.MAV_CMD_DO_REPOSITION: self._cmd_reposition,
            mavlink.MAV_CMD_DO_ORBIT: self._cmd_orbit,
            mavlink.MAV_CMD_DO_SET_HOME: self._cmd_set_home,
            mavlink.MAV_CMD_DO_FLIGHTTERMINATION: self._cmd_terminate,
            mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: self._cmd_reboot,
        }
        self._followups: list = []  # messages to send right after the COMMAND_ACK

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
            if m.command in QUIET_REFUSALS:  # a client library's probing: the ACK is the answer
                log.info("command %d: %s", m.command, reason)
            else:
                self.link.statustext(SEV_WARNING, reason)
        followups, self._followups = self._followups, []
        self.link.transport.send_all(followups)

    def _ack(self, command: int, result: int, m) -> None:
        self.link.transport.send(self._tx.command_ack_encode(
            command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))

    def _cmd_arm(self, p, m, is_int) -> tuple[int, str]:
        if not _finite(p, 0) or p[0] not in (0.0, 1.0):
            return RESULT_DENIED, "arm/disarm: param1 must be 1 (arm) or 0 (disarm)"
        result, reason = self.link.commander.request_arm(p[0] == 1.0, force=p[1] == FORCE_MAGIC)
        if result == RESULT_ACCEPTED and p[0] == 1.0:
            self._followups = self.link.telemetry.msg_system_time()  # dates the arming
        return result, reason

    def _cmd_terminate(self, p, m, is_int) -> tuple[int, str]:
        """DO_FLIGHTTERMINATION (185): param1 > 0.5 terminates (motors off, latched until
        the autopilot restarts: Commander.terminate); anything else changes nothing."""
        if not _finite(p, 0):
            return RESULT_DENIED, "flight termination: param1 must be finite"
        if p[0] <= 0.5:
            return RESULT_ACCEPTED, "flight termination: not requested"
        return self.link.commander.terminate()

    def _cmd_reboot(self, p, m, is_int) -> tuple[int, str]:
        """PREFLIGHT_REBOOT_SHUTDOWN (246), as PX4 answers it: param1 0 does nothing
        (ACCEPTED); 1 reboots the autopilot when disarmed (DENIED when armed): its flight logic
        and flight core start again as at start (Commander.reboot: the flight-termination
        latch lifted), parameters, mission and links kept; anything else (shutdown,
        bootloader) DENIED. param2 (the onboard computer) is not ours to act on."""
        if not _finite(p, 0):
            return RESULT_DENIED, "reboot: param1 must be finite"
        what = int(p[0])
        if p[0] != what or what not in (0, 1):
            return RESULT_DENIED, f"reboot: param1 {p[0]:g} unsupported (0 or 1, reboot)"
        if what == 0:
            return RESULT_ACCEPTED, "reboot: nothing asked of the autopilot"
        result, reason = self.link.commander.reboot()
        if result == RESULT_ACCEPTED:
            self.link.core.reset()  # the estimator and the controller start afresh
            log.warning("rebooted by a ground station (system %d)", m.get_srcSystem())
        return result, reason

    def _cmd_set_home(self, p, m, is_int) -> tuple[int, str]:
        c, origin = self.link.commander, self.link.origin
        if p[0] == 1.0:
            return c.request_set_home(None)
        if p[0] != 0.0:
            return RESULT_DENIED, (f"set home: param1 must be 1 (here) or 0 (the position in "
                                   f"param5..7), got {p[0]!r}")
        if is_int and m.frame not in _HOME_FRAMES:
            return RESULT_DENIED, (f"set home: frame {m.frame} unsupported (a GLOBAL frame: "
                                   f"x, y are latitude and longitude, degE7)")
        lat, lon = (p[4] * 1e-7, p[5] * 1e-7) if is_int else (p[4], p[5])
        if not all(math.isfinite(v) for v in (lat, lon)):
            return RESULT_DENIED, "set home: latitude and longitude must be finite"
        # the altitude (param7) is not used: home is on the ground (home altitude = origin
        # altitude); QGC's "Set Home Here" sends its map's terrain height, not this world's
        q = global_to_enu(lat, lon, origin[2], mavlink.MAV_FRAME_GLOBAL, origin, 0.0)
        if q is None:
            return RESULT_DENIED, "set home: not a position on Earth"
        dist = math.hypot(q[0], q[1])
        if dist > limits.MAX_DISTANCE_M:
            return RESULT_DENIED, (f"set home refused: {dist:.0f} m from the origin, more than "
                                   f"{limits.MAX_DISTANCE_M:g} m")
        return c.request_set_home(np.array(q))

    def _cmd_takeoff(self, p, m, is_int) -> tuple[int, str]:
        z = p[6]
        px4 = self.link.px4  # PX4: take off from the ground disarmed too (QGC arms after the ACK)
        commander, origin = self.link.commander, self.link.origin
        if math.isinf(z):
            return RESULT_DENIED, "takeoff: altitude must be finite"
        if math.isnan(z):
            return commander.request_takeoff(None, allow_disarmed=px4)
        home_up = float(commander.home_enu_m[2])
        home_amsl_m = origin[2] + home_up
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
            alt = z - (origin[2] + home_up)
        elif m.frame == mavlink.MAV_FRAME_LOCAL_ENU:
            alt = z - home_up
        elif m.frame == mavlink.MAV_FRAME_LOCAL_NED:
            alt = -z - home_up
        else:
            return RESULT_DENIED, f"takeoff: frame {m.frame} unsupported"
        if alt < 0.0:
            return RESULT_DENIED, f"takeoff: altitude {alt:.2f} m is below home"
        return commander.request_takeoff(alt if alt > 0.0 else None,  # 0: the default
                                         allow_disarmed=px4)

    def _request_mode(self, mode: Mode | None, reason: str) -> tuple[int, str]:
        if mode is None:
            return RESULT_DENIED, reason
        return self.link.commander.request_mode(mode)

    def _cmd_set_mode(self, p, m, is_int) -> tuple[int, str]:
        return self._request_mode(*mode_from_do_set_mode(p, px4_only=self.link.px4))

    def _on_set_mode(self, m) -> None:
        # (the link dispatches only what is for our system or broadcast, target_system 0)
        result, reason = self._request_mode(*mode_from_set_mode(m.base_mode, m.custom_mode,
                                                                px4_only=self.link.px4))
        self._ack(mavlink.MAVLINK_MSG_ID_SET_MODE, result, m)
        if result != RESULT_ACCEPTED:
            self.link.statustext(SEV_WARNING, reason)

    def _cmd_change_speed(self, p, m, is_int) -> tuple[int, str]:
        if not _finite(p, 0, 1):
            return RESULT_DENIED, "change speed: param1 (type) and param2 (speed) must be finite"
        kind = {0.0: "xy", 1.0: "xy", 2.0: "up", 3.0: "land"}.get(p[0])
        if kind is None:
            return RESULT_DENIED, f"change speed: speed type {p[0]:g} unsupported"
        if p[1] == -1.0:
            return RESULT_ACCEPTED, "speed unchanged"
        if p[1] != -2.0 and p[1] <= 0.0:
            return RESULT_DENIED, (f"change speed: {p[1]:g} m/s must be > 0 (-1: unchanged, "
                                   f"-2: the default)")
        c = self.link.commander
        now = c.change_speed(kind, None if p[1] == -2.0 else float(p[1]))
        name = _SPEED_PARAM[kind]
        if p[1] != -2.0 and p[1] > now:  # as PX4: at most the limit (and said so)
            why = f"change speed: {p[1]:g} m/s above {name}: {now:g} m/s"
            self.link.statustext(SEV_WARNING, why)
            return RESULT_ACCEPTED, why
        return RESULT_ACCEPTED, f"speed {now:g} m/s (until the disarm)"

    def _cmd_set_mission_current(self, p, m, is_int) -> tuple[int, str]:
        """MAV_CMD_DO_SET_MISSION_CURRENT: param1 the item to fly next (-1: the current one),
        param2 1 = reset the mission (not supported: DENIED); FAILED when the item is not in
        the mission, as the command's definition asks."""
        if not _finite(p, 0):
            return RESULT_DENIED, "set mission current: param1 (item) must be finite"
        if math.isfinite(p[1]) and p[1] != 0.0:
            return RESULT_DENIED, "set mission current: mission reset (param2) not supported"
        seq = p[0]
        if seq == -1.0:
            return RESULT_ACCEPTED, "mission current unchanged"
        if seq < 0 or seq != int(seq):
            return RESULT_DENIED, f"set mission current: item {seq:g} is not a whole number >= 0"
        ok, reason = self.link.missions.set_current(int(seq))
        return (RESULT_ACCEPTED, f"mission current {int(seq)}") if ok else (RESULT_FAILED,
                                                                            reason)

    def _cmd_mission_start(self, p, m, is_int) -> tuple[int, str]:
        """MAV_CMD_MISSION_START: MISSION mode. param1 first_item: 0, -1 or NaN start (or resume
        at the first item not reached, as ArduPilot does: what clients send by default); an
        item > 0 starts there (as MISSION_SET_CURRENT, then MISSION; PX4 does so for any
        item). param2 last_item: 0, -1, NaN or the mission's last item; the mission always
        runs to its end, so another last item is DENIED rather than silently ignored. Under
        the px4 identity a disarmed vehicle is armed too, as PX4's commander does ("switch to
        AUTO_MISSION and ARM"): TEMPORARILY_REJECTED with the reason when it cannot arm (the
        mode stays MISSION, as PX4's)."""
        n = len(self.link.missions.store)
        first, last = p[0], p[1]
        if not n:
            return self.link.commander.request_mode(Mode.MISSION)  # DENIED: no mission
        for name, v in (("first_item", first), ("last_item", last)):
            if not math.isnan(v) and (math.isinf(v) or v < -1 or v != int(v) or v >= n):
                return RESULT_DENIED, (f"mission start: {name} {v:g} is not an item of the "
                                       f"mission of {n} (0..{n - 1}, or -1)")
        if not math.isnan(last) and last not in (0.0, -1.0, float(n - 1)):
            return RESULT_DENIED, (f"mission start: last_item {last:g}: a mission runs to its "
                                   f"last item ({n - 1}); ending early is not supported")
        c = self.link.commander
        result, reason = c.request_mode(Mode.MISSION)
        if result == RESULT_ACCEPTED and math.isfinite(first) and first > 0:
            ok, why = self.link.missions.set_current(int(first))
            reason = f"mission started at item {int(first)}" if ok else why
        if result == RESULT_ACCEPTED and self.link.px4 and not c.armed:
            armed, why = c.request_arm(True)
            if armed != RESULT_ACCEPTED:
                return RESULT_TEMPORARILY_REJECTED, f"mission start denied: {why}"
            self._followups = self.link.telemetry.msg_system_time()  # dates the arming
            reason = f"{reason}; armed"
        return result, reason

    def _cmd_request_message(self, p, m, is_int) -> tuple[int, str]:
        msg_id = _msg_id(p[0])
        builders = self.link.telemetry.builders
        if msg_id is None or msg_id not in builders:
            return RESULT_DENIED, f"request message: {p[0]:g} is not a message this link sends"
        self._followups = builders[msg_id]()
        return RESULT_ACCEPTED, ""

    def _cmd_capabilities(self, p, m, is_int) -> tuple[int, str]:
        self._followups = self.link.telemetry.msg_autopilot_version()
        return RESULT_ACCEPTED, ""

    def _cmd_protocol_version(self, p, m, is_int) -> tuple[int, str]:
        self._followups = self.link.telemetry.msg_protocol_version()
        return RESULT_ACCEPTED, ""

    def _cmd_reposition(self, p, m, is_int) -> tuple[int, str]:
        """DO_REPOSITION (QGC's PX4 "Pause", "Go to location", "Change altitude"): fly to the
        position and hold there (HOLD); NaN latitude/longitude/altitude (COMMAND_INT: x, y =
        INT32_MAX or 0) keep the current one. param1 the ground speed (m/s, as DO_CHANGE_SPEED;
        -1, 0 or NaN: as now), param4 the yaw from north, clockwise (NaN: keep the heading):
        in radians under the px4 identity, as PX4's navigator reads it and as MAVSDK's
        ``goto_location`` and QGC's PX4 plugin send it, in degrees under the generic identity
        (the MAVLink spec's unit). Inside the geofence only."""
        c = self.link.commander
        if not c.armed or c.landed == LandedState.ON_GROUND:
            return RESULT_DENIED, "reposition: not flying"
        speed = p[0] if math.isfinite(p[0]) and p[0] > 0.0 else None
        if math.isinf(p[3]):
            return RESULT_DENIED, "reposition: yaw (param4) must be finite or NaN"
        yaw_ned_rad = p[3] if self.link.px4 else math.radians(p[3])
        yaw_enu = yaw_ned_from_enu(yaw_ned_rad) if math.isfinite(p[3]) else None
        xy, z, why = self._position_of(p, m, is_int, "reposition")
        if why:
            return RESULT_DENIED, why
        pos = np.array(c.R[cl.R_POS:cl.R_POS + 3], dtype=float)  # where the reference is now
        if xy is not None:
            pos[0:2] = xy
        if z is not None:
            pos[2] = z
        why = c.fence_violation(pos)
        if why:
            return RESULT_DENIED, f"reposition refused: {why}"
        return c.request_reposition(pos, yaw_enu, speed)

    def _position_of(self, p, m, is_int: bool, what: str, frame_read: bool = True):
        """A command's position (param5..7; COMMAND_INT x, y, z in its frame, COMMAND_LONG
        latitude, longitude, AMSL altitude) in ENU about the origin: (x, y) or None, z or None
        (NaN / INT32_MAX or 0 latitude and longitude, NaN altitude: not given) and "" or why
        it is not a position. ``frame_read`` False: COMMAND_INT's frame is not read (x, y
        degE7, z AMSL, as COMMAND_LONG's)."""
        c, origin = self.link.commander, self.link.origin
        if is_int:
            lat = p[4] * 1e-7 if p[4] not in (0.0, float(0x7FFFFFFF)) else math.nan
            lon = p[5] * 1e-7 if p[5] not in (0.0, float(0x7FFFFFFF)) else math.nan
            frame = m.frame if frame_read else mavlink.MAV_FRAME_GLOBAL
        else:
            lat, lon, frame = p[4], p[5], mavlink.MAV_FRAME_GLOBAL  # COMMAND_LONG: AMSL
        alt = p[6]
        if any(math.isinf(v) for v in (lat, lon, alt)) or math.isnan(lat) != math.isnan(lon):
            return None, None, f"{what}: latitude and longitude both given or both NaN"
        if math.isnan(lat) and math.isnan(alt):
            return None, None, ""
        q = global_to_enu(lat if not math.isnan(lat) else origin[0],
                          lon if not math.isnan(lon) else origin[1],
                          alt if not math.isnan(alt) else 0.0, frame,
                          origin, float(c.home_enu_m[2]))
        if q is None:
            return None, None, (f"{what}: ({lat:.7g}, {lon:.7g}) in frame {frame}: not a "
                                f"position on Earth or the frame unsupported")
        return (None if math.isnan(lat) else np.array(q[0:2], dtype=float),
                None if math.isnan(alt) else float(q[2]), "")

    def _cmd_orbit(self, p, m, is_int) -> tuple[int, str]:
        """DO_ORBIT (34; MAVSDK's ``do_orbit``, QGC's "Orbit"): fly a circle (ORBIT).
        param1 the radius (m; positive clockwise, NaN: the current or default one), param2
        the tangential speed (m/s; NaN: the current or default one), param3 the yaw
        behaviour (ORBIT_YAW_BEHAVIOUR; NaN: the current or front to the centre), param4 the
        angle to orbit (rad; 0 or NaN: forever), param5..7 the centre as DO_REPOSITION's
        position (NaN / INT32_MAX: the current centre, or where the vehicle is; NaN
        altitude: its height). Under the px4 identity the altitude is AMSL and x, y degE7
        whatever COMMAND_INT's frame says, as PX4 reads DO_ORBIT (MAVSDK's ``do_orbit`` sends
        its absolute altitude in GLOBAL_RELATIVE_ALT); under the generic one the frame is
        read. The whole circle inside the geofence only."""
        c = self.link.commander
        if math.isinf(p[2]) or (math.isfinite(p[2]) and p[2] != int(p[2])):
            return RESULT_DENIED, "orbit: yaw behaviour (param3) must be 0-5 or NaN"
        xy, z, why = self._position_of(p, m, is_int, "orbit", frame_read=not self.link.px4)
        if why:
            return RESULT_DENIED, why
        return c.request_orbit(xy, z, p[0] if not math.isnan(p[0]) else None,
                               p[1] if not math.isnan(p[1]) else None,
                               int(p[2]) if math.isfinite(p[2]) else None,
                               p[3] if not math.isnan(p[3]) else None)

    def _cmd_get_home(self, p, m, is_int) -> tuple[int, str]:
        self._followups = self.link.telemetry.msg_home_position()
        return RESULT_ACCEPTED, ""

    def _cmd_set_message_interval(self, p, m, is_int) -> tuple[int, str]:
        msg_id = _msg_id(p[0])
        stream = self.link.telemetry.streams.get(msg_id) if msg_id is not None else None
        if stream is None:
            return RESULT_DENIED, f"message interval: {p[0]:g} is not a telemetry stream"
        us = p[1]
        if not math.isfinite(us) or us < -1.0:
            return RESULT_DENIED, "message interval: param2 must be -1, 0 or an interval in us"
        if us > INTERVAL_US_MAX:  # MESSAGE_INTERVAL's int32 could not report it
            return RESULT_DENIED, (f"message interval: {us:.0f} us is longer than "
                                   f"{INTERVAL_US_MAX} us")
        if us == 0.0:
            interval_s = DEFAULT_INTERVALS_S[msg_id]
        elif us == -1.0:
            interval_s = -1.0
        else:
            interval_s = us * 1e-6
        self.link.telemetry.set_interval(msg_id, interval_s)  # sent at the next update
        return RESULT_ACCEPTED, ""

    def _cmd_get_message_interval(self, p, m, is_int) -> tuple[int, str]:
        msg_id = _msg_id(p[0])
        streams = self.link.telemetry.streams
        if msg_id == HEARTBEAT:
            us = 1_000_000
        elif msg_id is not None and msg_id in streams:
            # the interval it is sent at (the spec's "interval between two messages"): a
            # request faster than the control rate is flown at the control rate
            iv = self.link.telemetry.effective_interval_s(msg_id)
            us = min(int(round(iv * 1e6)), INTERVAL_US_MAX) if iv > 0 else -1
        elif msg_id is not None and msg_id <= 0xFFFFFF:
            us = 0  # the message's definition: 0 = not available (this vehicle never streams it)
        else:
            return RESULT_DENIED, f"message interval: {p[0]:g} is not a message id"
        self._followups = [self._tx.message_interval_encode(msg_id, us)]
        return RESULT_ACCEPTED, ""
