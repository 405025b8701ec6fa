"""The GCS link's offboard setpoints: SET_POSITION_TARGET_LOCAL_NED (frames LOCAL_NED,
LOCAL_OFFSET_NED, BODY_NED, BODY_OFFSET_NED: :data:`_LOCAL_FRAMES`) and
SET_POSITION_TARGET_GLOBAL_INT (frames GLOBAL_INT, GLOBAL_RELATIVE_ALT_INT), and the global ->
world conversion they share with DO_REPOSITION. No sockets: refusals go out through the link.

The commander obeys them only in OFFBOARD and only inside its geofence
(:meth:`autopilot.commander.Commander.offboard_setpoint`); in other modes they only keep the
stream alive for a switch to OFFBOARD. The type_mask is read per axis, as PX4 reads it: an
axis whose position is used flies to it, one whose position is ignored and velocity used flies
at that velocity (inside the fence, above home), one with neither holds; a yaw rate (yaw
ignored, yaw rate used) turns the heading setpoint; acceleration fields
are checked but not used (acceleration alone is refused), and a setpoint that uses no field
at all (yaw included) is refused. SET_ATTITUDE_TARGET (attitude or rate setpoints) is refused. They must name our system exactly.

MANUAL_CONTROL (a joystick: QGC's virtual one, MAVSDK's ``ManualControl``) is read as PX4
reads it: x forward and y right in [-1000, 1000], z the throttle in [0, 1000] (500 hover:
up = z / 500 - 1), r yaw right; INT16_MAX marks an axis not given (centred). The commander
flies the sticks in POSITION only (:meth:`~autopilot.commander.Commander.manual_input`).
It must name our system exactly. Counted in the link's
``stats``: ``sp_applied``, ``sp_held`` (another mode), ``sp_refused`` (non-finite, absurd,
outside the fence, another frame; also counted in ``rx_rejected``). A refusal goes out as a
STATUSTEXT of at most 50 characters, at most one per ``SP_TEXT_INTERVAL_S`` wall second (the
log counts the others).
"""
from __future__ import annotations

import logging
import math

import numpy as np
import pymap3d

from ..commander import OFFBOARD_MAX_YAW_RAD, SP_APPLIED, SP_HELD
from .wire import SEV_WARNING, enu3, mavlink, yaw_ned_from_enu

__all__ = ["Offboard", "global_to_enu", "SP_TEXT_INTERVAL_S"]

log = logging.getLogger(__name__)

SP_TEXT_INTERVAL_S = 1.0  # wall s: at most one STATUSTEXT per this about refused setpoints

# SET_POSITION_TARGET_* type_mask bits (POSITION_TARGET_TYPEMASK): a set bit ignores the
# field; per axis, in the message's (NED) order x/north, y/east, z/down
_IGNORE_POS = (0x1, 0x2, 0x4)
_IGNORE_VEL = (0x8, 0x10, 0x20)
_IGNORE_ACC = (0x40, 0x80, 0x100)
_IGNORE_YAW = 0x400
_IGNORE_YAW_RATE = 0x800
#: SET_POSITION_TARGET_LOCAL_NED frames: positions absolute (LOCAL_NED) or offsets from where
#: the vehicle is (the others); vectors in NED axes, or in the body's heading-rotated axes
#: (forward, right, down: the BODY frames), as PX4 reads them
_LOCAL_FRAMES = {mavlink.MAV_FRAME_LOCAL_NED: (False, False),
                 mavlink.MAV_FRAME_LOCAL_OFFSET_NED: (True, False),
                 mavlink.MAV_FRAME_BODY_NED: (True, True),
                 mavlink.MAV_FRAME_BODY_OFFSET_NED: (True, True)}


def _ned_axes_to_enu(used: tuple[bool, bool, bool]) -> np.ndarray:
    """Which ENU axes (east, north, up) the NED axes (north, east, down) flags name."""
    return np.array([used[1], used[0], used[2]])


def _masked(values_ned, ignore_bits, mask: int, what: str):
    """The ENU vector of the fields the mask uses (NaN for the others; None when it uses
    none), or a refusal reason (str) when a used field is not finite."""
    used = tuple(not mask & b for b in ignore_bits)
    if not any(used):
        return None
    if not all(math.isfinite(v) for v, u in zip(values_ned, used) if u):
        return f"offboard refused: {what} not finite"
    enu = np.array(enu3(tuple(v if u else 0.0 for v, u in zip(values_ned, used))))
    return np.where(_ned_axes_to_enu(used), enu, np.nan)


#: the frames of a global position (x, y latitude and longitude): AMSL and above home
GLOBAL_FRAMES = (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT,
                 mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)


def global_to_enu(lat_deg: float, lon_deg: float, alt_m: float, frame: int,
                  origin: tuple[float, float, float], home_up_m: float
                  ) -> tuple[float, float, float] | None:
    """A global position in a MAVLink frame -> world ENU about ``origin`` (None: frame
    unsupported, or not a position on Earth). Altitudes: AMSL (GLOBAL*) or above home
    (GLOBAL_RELATIVE_ALT*), home altitude = origin altitude + home height ``home_up_m``, the
    conventions of the missions."""
    if not (abs(lat_deg) <= 90.0 and abs(lon_deg) <= 180.0 and math.isfinite(alt_m)):
        return None
    if frame in (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT):
        h = alt_m
    elif frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                   mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
        h = alt_m + origin[2] + home_up_m
    else:
        return None
    try:
        e, n, u = pymap3d.geodetic2enu(lat_deg, lon_deg, h, *origin, deg=True)
    except (ValueError, ArithmeticError):  # an absurd altitude: not a position on Earth
        return None
    out = (float(e), float(n), float(u))
    return out if all(math.isfinite(v) for v in out) else None


def _body_to_world(v: np.ndarray, yaw_enu_rad: float, what: str):
    """A vector of a BODY frame as :func:`_masked` gives it (east = right, north = forward,
    up = -down) -> world ENU for a vehicle at ``yaw_enu_rad``; a refusal reason (str) when only
    one of its horizontal components is used (the world axes would mix a used and an unused
    one)."""
    right, fwd = v[0], v[1]
    if math.isnan(right) != math.isnan(fwd):
        return f"offboard refused: {what}: body x, y both or neither"
    if math.isnan(right):
        return v
    c, s = math.cos(yaw_enu_rad), math.sin(yaw_enu_rad)
    return np.array([fwd * c + right * s, fwd * s - right * c, v[2]])


class Offboard:
    """The offboard setpoints of one link (see the module doc)."""

    def __init__(self, link):
        self.link = link
        self._sp_text_wall = -math.inf  # last STATUSTEXT about a refused setpoint
        self._sp_refused_quiet = 0  # refusals since then that got no STATUSTEXT
        self.handlers = {"SET_POSITION_TARGET_LOCAL_NED": self._on_set_position_target,
                         "SET_POSITION_TARGET_GLOBAL_INT": self._on_set_position_target,
                         "SET_ATTITUDE_TARGET": self._on_set_attitude_target,
                         "MANUAL_CONTROL": self._on_manual_control}

    def _on_manual_control(self, m) -> None:
        if m.target != self.link.sysid:
            self.link.stats["rx_ignored"] += 1
            return

        def axis(v: int, centre: float = 0.0) -> float:
            return centre if v == 0x7FFF else v / 1000.0

        up = axis(m.z, 0.5) * 2.0 - 1.0
        self.link.commander.manual_input(axis(m.x), axis(m.y), up, axis(m.r))

    def _on_set_attitude_target(self, m) -> None:
        """Attitude and rate setpoints are not flown (AUTOPILOT_VERSION does not claim
        SET_ATTITUDE_TARGET): refused, said as for any refused setpoint, so that a client
        streaming them learns why OFFBOARD is refused (it was silently ignored)."""
        if m.target_system != self.link.sysid:
            self.link.stats["rx_ignored"] += 1
            return
        self._refuse_setpoint("offboard refused: SET_ATTITUDE_TARGET unsupported")

    def _on_set_position_target(self, m) -> None:
        """The commander decides: obeyed in OFFBOARD, remembered in other modes, refused outside
        the fence or when absurd."""
        link = self.link
        if m.target_system != link.sysid:
            link.stats["rx_ignored"] += 1
            return
        is_global = m.get_type() == "SET_POSITION_TARGET_GLOBAL_INT"
        mask = m.type_mask
        use_yaw = not mask & _IGNORE_YAW
        yaw = None
        frame = m.coordinate_frame
        offset = body = False
        if is_global:
            ok_frame = frame in (mavlink.MAV_FRAME_GLOBAL_INT,
                                 mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
        else:
            ok_frame = frame in _LOCAL_FRAMES
            offset, body = _LOCAL_FRAMES.get(frame, (False, False))
        if not ok_frame:
            self._refuse_setpoint(f"offboard refused: frame {frame} unsupported")
            return
        if is_global:
            used = tuple(not mask & b for b in _IGNORE_POS)
            pos = None
            if any(used):
                lat = m.lat_int * 1e-7 if used[0] else link.origin[0]
                lon = m.lon_int * 1e-7 if used[1] else link.origin[1]
                alt = float(m.alt) if used[2] else 0.0
                q = global_to_enu(lat, lon, alt, frame, link.origin,
                                  float(link.commander.home_enu_m[2]))
                if q is None:
                    self._refuse_setpoint("offboard refused: not a position on Earth")
                    return
                pos = np.where(_ned_axes_to_enu(used), np.array(q), np.nan)
        else:
            pos = _masked((m.x, m.y, m.z), _IGNORE_POS, mask, "position")
        vel = _masked((m.vx, m.vy, m.vz), _IGNORE_VEL, mask, "velocity")
        acc = _masked((m.afx, m.afy, m.afz), _IGNORE_ACC, mask, "acceleration")
        if body:  # forward, right, down -> the world's axes, by the vehicle's heading
            yaw_enu = link.commander.heading_enu_rad
            parts = []
            for part, what in ((pos, "position"), (vel, "velocity"), (acc, "acceleration")):
                parts.append(_body_to_world(part, yaw_enu, what)
                             if isinstance(part, np.ndarray) else part)
            pos, vel, acc = parts
        if offset and isinstance(pos, np.ndarray):  # from where the vehicle is
            pos = np.where(np.isfinite(pos), pos + link.commander.position_enu_m, np.nan)
        yaw_rate = None
        if not mask & _IGNORE_YAW_RATE and not use_yaw:
            yaw_rate = -float(m.yaw_rate)  # NED (clockwise) -> ENU (counter-clockwise)
        for part in (pos, vel, acc):
            if isinstance(part, str):
                self._refuse_setpoint(part)
                return
        if use_yaw:
            yaw = float(m.yaw)
            if math.isfinite(yaw) and abs(yaw) <= OFFBOARD_MAX_YAW_RAD:  # else: refused
                yaw = yaw_ned_from_enu(yaw)  # NED heading -> ENU yaw
        status, reason = link.commander.offboard_setpoint(pos, vel, acc, yaw, yaw_rate)
        if status == SP_APPLIED:
            link.stats["sp_applied"] += 1
        elif status == SP_HELD:
            link.stats["sp_held"] += 1
        else:
            self._refuse_setpoint(reason)

    def _refuse_setpoint(self, reason: str) -> None:
        stats, wall_s = self.link.stats, self.link.wall_s
        stats["sp_refused"] += 1
        stats["rx_rejected"] += 1
        if wall_s - self._sp_text_wall < SP_TEXT_INTERVAL_S:
            self._sp_refused_quiet += 1
            return
        # the STATUSTEXT is the reason (one message); the log also counts the quiet ones
        log.warning("t=%.3f %s (%d more refused since the last report, %d in all)",
                    self.link.t_s, reason, self._sp_refused_quiet, stats["sp_refused"])
        self.link.statustext(SEV_WARNING, reason)
        self._sp_text_wall = wall_s
        self._sp_refused_quiet = 0
