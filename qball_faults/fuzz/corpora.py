"""What each endpoint speaks and obeys: its corpus of real frames and its profile
(:func:`endpoint_profile`, :class:`EndpointProfile`), and the search for frames it would obey
(:func:`obeyed_frames`), which a generated set must not contain.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Iterable

from qball_common.mavwire import mavlink
from qball_faults.fuzz.frames import (_BY_NAME, MsgType, _rec_from_msg, _SIGNED, TYPES, _V2, x25crc)

__all__ = ["ENDPOINTS", "endpoint_profile", "EndpointProfile", "obeyed_frames"]

ENDPOINTS = ("sitl-hil", "sitl-sim", "autopilot-gcs", "autopilot-hil")


# --- endpoint profiles ---------------------------------------------------------------------------

def _addressed(m, sysid: int, compid: int | None) -> bool:
    """Whether ``m`` is addressed to (sysid, compid) or broadcast; a message without target
    fields is addressed to everyone. ``compid`` None: the endpoint ignores target_component."""
    ts = getattr(m, "target_system", 0)
    if ts not in (0, sysid):
        return False
    if compid is None:
        return True
    return getattr(m, "target_component", 0) in (0, compid)


#: per endpoint: the messages it obeys when they are addressed to it (command-type: the ones
#: MAVLink 2 signing protects), and the ones it obeys from anyone (whatever the signing)
_OBEYED = {
    "sitl-hil": ((), ("HEARTBEAT",)),  # a HEARTBEAT takes over a silent HIL link
    "sitl-sim": (("PARAM_SET", "COMMAND_LONG", "COMMAND_INT"), ()),
    "autopilot-gcs": (("COMMAND_LONG", "COMMAND_INT", "SET_MODE", "PARAM_SET", "MISSION_COUNT",
                       "MISSION_ITEM", "MISSION_ITEM_INT", "MISSION_CLEAR_ALL",
                       "MISSION_SET_CURRENT", "SET_POSITION_TARGET_LOCAL_NED",
                       "HEARTBEAT"),  # a GCS HEARTBEAT arms the GCS-loss failsafe
                      ()),
    "autopilot-hil": ((), ("HIL_SENSOR", "ATT_POS_MOCAP", "HIL_STATE_QUATERNION",
                           "DEBUG_VECT")),
}
#: the endpoints that can run MAVLink 2 signing (the HIL link is not signed)
_VERIFIES = frozenset({"sitl-sim", "autopilot-gcs"})
#: the component id each endpoint answers as (None: it does not look at target_component)
_OWN_COMPID = {"sitl-hil": None, "sitl-sim": None, "autopilot-gcs": 1, "autopilot-hil": None}


@dataclass(frozen=True)
class EndpointProfile:
    """What one endpoint speaks and what it would obey (module doc).

    ``corpus``: real frames of its protocol (for mutation); ``obeyable``: message ids it may
    obey, ``obeys(msg)``: whether it would obey this decoded (pymavlink) message,
    ``obeys_payload(type, payload)`` the same decided on the wire payload; ``persistent_parser``:
    its parser keeps an incomplete frame from one datagram and continues it with the next
    (so obeyed frames are also looked for across datagram boundaries)."""
    name: str
    sysid: int
    compid: int | None
    signed: bool
    corpus: tuple
    obeyable: frozenset
    obeys: Callable
    obeys_payload: Callable
    persistent_parser: bool = False
    peer_ids: tuple = (255, 190)  # the sender ids a legitimate peer uses


def _corpus(name: str, sysid: int) -> tuple[list, tuple[int, int]]:
    M = mavlink
    s = sysid
    if name == "autopilot-hil":  # what the SITL sends: one HIL frame's four messages
        t = 12_345_678
        msgs = [
            M.MAVLink_hil_state_quaternion_message(t, [0.9999, 0.001, -0.002, 0.01], 0.01,
                                                   -0.02, 0.003, 473977420, 85455940, 488500,
                                                   12, -5, 3, 64, 65, 10, -20, -1000),
            M.MAVLink_att_pos_mocap_message(t - 8000, [0.9999, 0.001, -0.002, 0.01], 1.0, 2.0,
                                            -0.5, [1e-6] * 21),
            M.MAVLink_debug_vect_message(b"PAYLOAD", t - 8000, 0.01, -0.02, 0.35),
            M.MAVLink_hil_sensor_message(t, 0.1, -0.05, -9.81, 0.01, -0.02, 0.003, 0.21, 0.02,
                                         0.43, 955.3, 0.0, 488.5, 15.0, 0x1BFF, 0),
        ]
        return msgs, (s, M.MAV_COMP_ID_USER1)
    if name == "sitl-hil":  # what the autopilot sends (time stamps that answer no frame: HIL
        # frames are at multiples of 1/250 s, so a matching answer would be obeyed)
        msgs = [
            M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_GENERIC, 0, 0,
                                        M.MAV_STATE_ACTIVE, 3),
            M.MAVLink_hil_actuator_controls_message(
                4001, [0.557, 0.557, 0.56, 0.55] + [0.0] * 12, M.MAV_MODE_FLAG_SAFETY_ARMED, 1),
            M.MAVLink_hil_actuator_controls_message(
                8003, [1.0, 0.0, math.nan, 0.5] + [0.0] * 12, M.MAV_MODE_FLAG_SAFETY_ARMED, 1),
        ]
        return msgs, (s, 1)
    gcs_hb = M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                         M.MAV_STATE_ACTIVE, 3)
    if name == "sitl-sim":
        c = M.MAV_COMP_ID_USER1
        msgs = [
            gcs_hb,
            M.MAVLink_param_request_list_message(s, c),
            M.MAVLink_param_request_read_message(s, c, b"SIM_WIND_SPD", -1),
            M.MAVLink_param_request_read_message(s, c, b"", 3),
            M.MAVLink_param_set_message(s, c, b"SIM_WIND_SPD", 6.7, M.MAV_PARAM_TYPE_REAL32),
            M.MAVLink_param_set_message(s, c, b"SIM_GUST_NOW", 1.0, M.MAV_PARAM_TYPE_REAL32),
            M.MAVLink_command_long_message(s, c, M.MAV_CMD_USER_1, 0, 3.0, 240.0, 0.5, 1.0, 0.0,
                                           0, 0),
            M.MAVLink_command_int_message(s, c, 0, M.MAV_CMD_USER_1, 0, 0, 3.0, 240.0, 0.5, 1.0,
                                          0, 0, 0.0),
            M.MAVLink_file_transfer_protocol_message(0, s, c, [0, 0, 0, 4] + [0] * 247),
        ]
        return msgs, (255, 190)
    if name == "autopilot-gcs":
        c = 1
        cmd = M.MAVLink_command_long_message
        msgs = [
            gcs_hb,
            cmd(s, c, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0.0, 21196.0, 0, 0, 0, 0, 0),
            cmd(s, c, M.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0),
            cmd(s, c, M.MAV_CMD_NAV_RETURN_TO_LAUNCH, 0, 0, 0, 0, 0, 0, 0, 0),
            cmd(s, c, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, math.nan, math.nan, math.nan, 3.0),
            cmd(s, c, M.MAV_CMD_DO_SET_MODE, 0, 1, 4, 3, 0, 0, 0, 0),
            cmd(s, c, M.MAV_CMD_DO_CHANGE_SPEED, 0, 1, 5.0, -1, 0, 0, 0, 0),
            cmd(s, c, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 30, 1000, 0, 0, 0, 0, 0),
            cmd(s, c, M.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0),
            M.MAVLink_command_int_message(s, c, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                          M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0, 2.0),
            M.MAVLink_set_mode_message(s, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6),
            M.MAVLink_param_request_list_message(s, c),
            M.MAVLink_param_request_read_message(s, c, b"MPC_XY_VEL_MAX", -1),
            M.MAVLink_param_set_message(s, c, b"COM_GCS_TIMEOUT", 0.1, M.MAV_PARAM_TYPE_REAL32),
            M.MAVLink_mission_count_message(s, c, 3, M.MAV_MISSION_TYPE_MISSION),
            M.MAVLink_mission_item_int_message(s, c, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                               M.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0,
                                               473977420, 85455940, 2.0,
                                               M.MAV_MISSION_TYPE_MISSION),
            M.MAVLink_mission_request_list_message(s, c, M.MAV_MISSION_TYPE_MISSION),
            M.MAVLink_mission_request_int_message(s, c, 0, M.MAV_MISSION_TYPE_MISSION),
            M.MAVLink_mission_ack_message(s, c, 0, M.MAV_MISSION_TYPE_MISSION),
            M.MAVLink_mission_clear_all_message(s, c, M.MAV_MISSION_TYPE_MISSION),
            M.MAVLink_mission_set_current_message(s, c, 2),
            M.MAVLink_set_position_target_local_ned_message(
                0, s, c, M.MAV_FRAME_LOCAL_NED, 0x0FF8, 1.0, 2.0, -3.0, 0, 0, 0, 0, 0, 0, 0, 0),
            M.MAVLink_file_transfer_protocol_message(0, s, c, [0, 0, 0, 4] + [0] * 247),
            M.MAVLink_timesync_message(0, 123456789),
        ]
        return msgs, (255, 190)
    raise ValueError(f"unknown endpoint {name!r}; one of {', '.join(ENDPOINTS)}")


def endpoint_profile(name: str, sysid: int = 1, *, signed: bool = False,
                     from_peer: bool = False, avoid: Iterable[str] = (),
                     keep_all: bool = False) -> EndpointProfile:
    """The profile of one endpoint of vehicle ``sysid`` (instance ``sysid - 1``):
    ``sitl-hil`` (qball-sitl's HIL port), ``sitl-sim`` (its sim-control port), ``autopilot-gcs``
    (qball-autopilot's GCS link) or ``autopilot-hil`` (the autopilot's HIL client socket).

    ``signed``: the endpoint runs MAVLink 2 signing (the fuzzer has no key), so command-type
    messages are not obeyed and may appear CRC-valid in the stream. ``from_peer``
    (``sitl-hil``): the datagrams come from the address the SITL serves (an in-path tap), so a
    HEARTBEAT takes nothing over and may appear. ``avoid``: message names kept out of the
    stream as if the endpoint obeyed them (e.g. to bisect a crash). ``keep_all``: nothing is
    kept out, not even what the endpoint would obey: for a stream that must never reach it
    (sent from addresses it does not accept datagrams from)."""
    if name not in _OBEYED:
        raise ValueError(f"unknown endpoint {name!r}; one of {', '.join(ENDPOINTS)}")
    avoid = frozenset(avoid)
    unknown = avoid - set(_BY_NAME)
    if unknown:
        raise ValueError(f"avoid: unknown message names {sorted(unknown)}")
    signed = signed and name in _VERIFIES
    msgs, (src_sys, src_comp) = _corpus(name, sysid)
    corpus = tuple(_rec_from_msg(m, src_sys, src_comp, k) for k, m in enumerate(msgs))
    commands, always = _OBEYED[name]
    if from_peer and name == "sitl-hil":
        always = ()
    names = set(always) | (set() if signed else set(commands))
    if keep_all:
        names = set()
    obeyable = frozenset(_BY_NAME[n].id for n in names | avoid)
    compid = _OWN_COMPID[name]
    M = mavlink

    def obeys(m) -> bool:
        t = m.get_type()
        if t in avoid:
            return True
        if t not in names:
            return False
        if name == "autopilot-hil":
            return t != "DEBUG_VECT" or m.name == "PAYLOAD"
        if name == "sitl-hil":
            return True
        if t == "HEARTBEAT":
            return m.type == M.MAV_TYPE_GCS
        return _addressed(m, sysid, compid)

    hb_type = _offset("HEARTBEAT", "type")
    dv_name = _offset("DEBUG_VECT", "name")

    def obeys_payload(t: MsgType, payload: bytes) -> bool:
        n = t.name
        if n in avoid:
            return True
        if n not in names:
            return False
        p = payload[:t.size].ljust(t.size, b"\x00")  # as receivers read it: zero-extended
        if name == "autopilot-hil":
            return n != "DEBUG_VECT" or \
                p[dv_name:dv_name + 10].split(b"\x00", 1)[0] == b"PAYLOAD"
        if name == "sitl-hil":
            return True
        if n == "HEARTBEAT":
            return p[hb_type] == M.MAV_TYPE_GCS
        ts = p[t.ts] if t.ts is not None else 0
        tc = p[t.tc] if t.tc is not None else 0
        return ts in (0, sysid) and (compid is None or tc in (0, compid))

    return EndpointProfile(name, sysid, compid, signed, corpus, obeyable, obeys, obeys_payload,
                           persistent_parser=(name == "autopilot-hil"),
                           peer_ids=(src_sys, src_comp))


def _offset(msg: str, fieldname: str) -> int:
    for f in _BY_NAME[msg].fields:
        if f[0] == fieldname:
            return f[1]
    raise KeyError(f"{msg}.{fieldname}")  # pragma: no cover


# --- finding obeyed frames -----------------------------------------------------------------------

def _frame_at(data: bytes, p: int, obeyable) -> tuple[int, MsgType, bytes] | None:
    """If a CRC-valid frame of an ``obeyable`` type starts at ``p`` and ends inside ``data``:
    (end, type, payload). Incompatibility flags other than "signed" make a frame invalid."""
    n = len(data)
    if data[p] == _V2:
        if n - p < 12:
            return None
        t = TYPES.get(data[p + 7] | (data[p + 8] << 8) | (data[p + 9] << 16))
        if t is None or t.id not in obeyable:
            return None
        flags = data[p + 2]
        if flags & ~_SIGNED:
            return None
        ln = data[p + 1]
        end = p + 12 + ln
        if end + (13 if flags & _SIGNED else 0) > n:
            return None
        if x25crc(data[p + 1:p + 10 + ln] + bytes((t.extra,))) != \
                data[end - 2] | (data[end - 1] << 8):
            return None
        return end + (13 if flags & _SIGNED else 0), t, data[p + 10:p + 10 + ln]
    if n - p < 8:
        return None
    t = TYPES.get(data[p + 5])
    if t is None or t.id not in obeyable:
        return None
    ln = data[p + 1]
    end = p + 8 + ln
    if end > n:
        return None
    if x25crc(data[p + 1:p + 6 + ln] + bytes((t.extra,))) != data[end - 2] | (data[end - 1] << 8):
        return None
    return end, t, data[p + 6:p + 6 + ln]


def _magic_positions(data: bytes) -> list[int]:
    out = []
    for magic in (b"\xfd", b"\xfe"):
        p = data.find(magic)
        while p >= 0:
            out.append(p)
            p = data.find(magic, p + 1)
    out.sort()
    return out


def obeyed_frames(data: bytes, profile: EndpointProfile) -> list[tuple[int, int, str]]:
    """Every (start, end, message name) in ``data`` that ``profile``'s endpoint would obey: a
    CRC-valid frame of an obeyable type at any byte offset (whatever a parser's alignment)
    whose payload ``profile.obeys_payload``."""
    if not profile.obeyable:
        return []
    out = []
    for p in _magic_positions(data):
        hit = _frame_at(data, p, profile.obeyable)
        if hit is not None and profile.obeys_payload(hit[1], hit[2]):
            out.append((p, hit[0], hit[1].name))
    return out


def _break_frame(data: bytes, start: int, end: int) -> bytes:
    """Make the frame data[start:end] CRC-invalid (its checksum bytes changed)."""
    signed = data[start] == _V2 and data[start + 2] & _SIGNED
    crc_at = end - (13 if signed else 0) - 2
    b = bytearray(data)
    b[crc_at] ^= 0x5A
    return bytes(b)


def _repair(data: bytes, profile: EndpointProfile) -> tuple[bytes, bool]:
    changed = False
    for _ in range(16):
        hits = obeyed_frames(data, profile)
        if not hits:
            return data, changed
        for start, end, _m in hits:
            data = _break_frame(data, start, end)
        changed = True
    # pathological: replace it with random bytes that hold no start byte at all
    return bytes(b if b < 0xFD else b - 3 for b in data), True
