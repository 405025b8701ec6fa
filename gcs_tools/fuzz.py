"""Hostile datagrams for the stack's UDP endpoints: a seeded generator and a rate-bounded sender.

Generator (:func:`generate`): ``n`` datagrams for one endpoint (:func:`endpoint_profile`), every
random choice drawn from ``seed`` (the same seed gives the same bytes). Kinds (:data:`KINDS`,
default mix in :data:`DEFAULT_WEIGHTS`):

=================  ==============================================================================
``random``         uniform random bytes, length 0..``max_len`` (default 2000; 30 % of them longer
                   than 280 bytes, the largest MAVLink 2 frame)
``jumbo``          random bytes of ``max_len``..``jumbo_len`` (default 65507, the largest UDP
                   datagram over IPv4); rare
``valid``          one MAVLink 1 or 2 frame of a random message type of the common dialect with
                   random field values (random payload bytes; 30 % with NaN / inf / extreme
                   integers / non-ASCII or unterminated strings written into some fields;
                   MAVLink 2 payloads trimmed or cut short as the zero-extension rule allows;
                   target fields biased to the endpoint's own ids), CRC correct
``bitflip``        a real frame with 1..8 bits flipped
``truncate``       a real frame cut short anywhere
``extend``         a real frame followed by 1..300 random bytes
``bad_crc``        a real frame with a wrong checksum
``wrong_target``   a real frame addressed to another system / component (CRC recomputed); for a
                   message without target fields: another sender id in the header
``bad_magic``      a real frame whose start byte is not a MAVLink start byte, or the other
                   version's
``length_lie``     a real frame whose length byte lies (CRC left as it was, or recomputed over
                   the bytes the lie covers)
``bad_flags``      a MAVLink 2 frame with unknown incompatibility flags (CRC correct)
``signed_garbage`` a MAVLink 2 frame with the signed flag and 13 random signature bytes (CRC
                   correct)
``concat``         2..10 of the above (frames and junk) in one datagram
=================  ==============================================================================

"Real frames" are the endpoint's own protocol (:func:`endpoint_profile` builds them with
pymavlink: the SITL's HIL frame for the autopilot's HIL client, HIL_ACTUATOR_CONTROLS for the
SITL's HIL port, commands, parameters and missions for the GCS link, ...) or random valid frames.

Obeyed frames. Some CRC-valid frames are *meant* to be obeyed by an endpoint (a disarm command
to the autopilot, a SIM_WIND_SPD change to the simulator, a sensor frame to the autopilot's HIL
client, a HEARTBEAT that takes over the simulator's silent HIL link). The profile says which
(:attr:`EndpointProfile.obeys`): no datagram of a generated set contains one (at any byte
offset, and, for an endpoint whose parser keeps bytes across datagrams, across datagram
boundaries); frames that would be are re-addressed to another system or get a wrong CRC
(:attr:`FuzzSet.repaired` counts the datagrams changed). An endpoint with MAVLink 2 signing
(``endpoint_profile(..., signed=True)``: the fuzzer has no key) must reject every unsigned or
badly signed command, so its profile obeys nothing of that kind and the commands stay in.

Sender (:class:`Blaster`): several streams (one per endpoint), each from a few source sockets,
sent as a fraction of each stream at a time (:meth:`Blaster.pump`, so that a caller can spread
them over a flight), never faster than ``max_rate_hz`` per stream and, given the room left in a
receiver's kernel queue, never more than fits; :func:`blast` sends one set at a bounded rate.
:func:`kernel_udp_stats` reads the kernel's per-socket receive-queue and drop counters (Linux
``/proc/net/udp``; ``{}`` elsewhere), to tell datagrams that reached an endpoint from datagrams
the kernel dropped. :class:`HilTap` relays the HIL link and injects datagrams from the
addresses each side trusts (the autopilot's HIL client takes datagrams from its SITL only).

Campaign (:func:`run_campaign`, :class:`CampaignOptions`): the paper flight through
``qball-sitl`` and ``qball-autopilot --experiment paper`` in lockstep while every endpoint is
fuzzed (:data:`STREAMS`), the processes' exit counters, exit codes and tracebacks collected, and
the flight compared with the same flight flown in-process (``benchmarks/faults_fuzz.py`` prints
it; ``tests/integration/test_fuzz.py`` asserts it).

Command line (one endpoint, e.g. a running autopilot's GCS link)::

    python -m gcs_tools.fuzz --endpoint autopilot-gcs --to 127.0.0.1:18570 --count 100000 \\
        --rate 5000 --seed 1
"""
from __future__ import annotations

import math
import random
import re
import socket
import struct
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Sequence

import numpy as np

from qball_common import cliargs as ca
from qball_common.controllers import DEFAULT_CONTROLLER
from qball_common.mavwire import mavlink
from qball_common.mavwire import x25crc as _x25crc
from qball_common.net import free_udp_ports
from qball_common.proctree import ChildProcess

__all__ = ["KINDS", "DEFAULT_WEIGHTS", "ENDPOINTS", "STREAMS", "EndpointProfile", "FuzzSet",
           "Blaster", "HilTap", "CampaignOptions", "CampaignResult", "endpoint_profile",
           "stream_profile", "generate", "obeyed_frames", "blast", "kernel_udp_stats",
           "kernel_bytes", "run_campaign", "format_result", "x25crc", "frame_v1", "frame_v2"]

KINDS = ("random", "jumbo", "valid", "bitflip", "truncate", "extend", "bad_crc", "wrong_target",
         "bad_magic", "length_lie", "bad_flags", "signed_garbage", "concat")
DEFAULT_WEIGHTS = {"random": 0.20, "jumbo": 0.0005, "valid": 0.16, "bitflip": 0.08,
                   "truncate": 0.07, "extend": 0.06, "bad_crc": 0.06, "wrong_target": 0.08,
                   "bad_magic": 0.04, "length_lie": 0.06, "bad_flags": 0.03,
                   "signed_garbage": 0.05, "concat": 0.09}
ENDPOINTS = ("sitl-hil", "sitl-sim", "autopilot-gcs", "autopilot-hil")
MAVLINK_MAX_FRAME = 280  # MAVLink 2: 10 header + 255 payload + 2 CRC + 13 signature
UDP_MAX_PAYLOAD = 65507

_V1, _V2 = 0xFE, 0xFD
_SIGNED = 0x01

# --- checksum ------------------------------------------------------------------------------------

#: ``x25crc(data) -> int``: MAVLink's checksum (CRC-16/MCRF4XX), qball_common.mavwire's
x25crc: Callable[[bytes], int] = _x25crc


# --- message layouts -----------------------------------------------------------------------------

_TOKEN = re.compile(r"(\d*)([xcbB?hHiIlLqQnNefdsp])")


@dataclass(frozen=True)
class MsgType:
    """Wire layout of one message type: fields in wire order as (name, offset, struct code,
    element count, size in bytes)."""
    cls: type
    id: int
    name: str
    extra: int
    size: int
    fields: tuple
    ts: int | None  # offset of target_system
    tc: int | None  # offset of target_component


def _layout(cls) -> MsgType:
    fmt = cls.unpacker.format
    fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
    tokens = _TOKEN.findall(fmt[1:])
    if len(tokens) != len(cls.ordered_fieldnames):  # pragma: no cover - pymavlink changed
        raise RuntimeError(f"cannot map {cls.msgname}'s format {fmt!r} to its fields")
    out, off, ts, tc = [], 0, None, None
    for (cnt, code), name in zip(tokens, cls.ordered_fieldnames):
        size = struct.calcsize("<" + cnt + code)
        n = 1 if code == "s" else int(cnt or 1)
        out.append((name, off, code, n, size))
        if name == "target_system" and code in "Bb":
            ts = off
        elif name == "target_component" and code in "Bb":
            tc = off
        off += size
    if off != cls.unpacker.size:  # pragma: no cover - pymavlink changed
        raise RuntimeError(f"{cls.msgname}: layout {off} bytes, unpacker {cls.unpacker.size}")
    return MsgType(cls, cls.id, cls.msgname, cls.crc_extra, off, tuple(out), ts, tc)


TYPES: dict[int, MsgType] = {cls.id: _layout(cls) for cls in mavlink.mavlink_map.values()}
_BY_NAME: dict[str, MsgType] = {t.name: t for t in TYPES.values()}
_ALL_IDS = tuple(sorted(TYPES))
_V1_IDS = tuple(i for i in _ALL_IDS if i < 256)

_F32_SPECIAL = [struct.pack("<f", v) for v in (math.nan, math.inf, -math.inf, 0.0, -0.0,
                                               3.4e38, -3.4e38, 1e-45, 1.0, -1.0)]
_F64_SPECIAL = [struct.pack("<d", v) for v in (math.nan, math.inf, -math.inf, 0.0, -0.0,
                                               1.7e308, -1.7e308, 5e-324, 1.0)]
_STR_SPECIAL = (b"\xff\xfe\x80", b"PAYLOAD", b"SIM_WIND_SPD", b"SIM_GUST_NOW", b"MPC_XY_VEL_MAX",
                b"\x00abc", "€ü".encode(), b"%s%n%x", b"A" * 300)


def _int_special(code: str) -> list[bytes]:
    size = struct.calcsize("<" + code)
    lo, hi = (-(1 << (8 * size - 1)), (1 << (8 * size - 1)) - 1) if code.islower() else \
        (0, (1 << (8 * size)) - 1)
    return [v.to_bytes(size, "little", signed=code.islower()) for v in {lo, hi, 0, 1, hi - 1}] + \
        ([(-1).to_bytes(size, "little", signed=True)] if code.islower() else [])


_INT_SPECIAL = {c: _int_special(c) for c in "bBhHiIqQ"}


# --- framing -------------------------------------------------------------------------------------

def frame_v2(msgid: int, extra: int, payload: bytes, seq: int = 0, sysid: int = 1,
             compid: int = 1, incompat: int = 0, signature: bytes = b"") -> bytes:
    """A MAVLink 2 frame with a correct checksum (``signature`` appended as given)."""
    head = bytes((len(payload), incompat & 0xFF, 0, seq & 0xFF, sysid & 0xFF, compid & 0xFF,
                  msgid & 0xFF, (msgid >> 8) & 0xFF, (msgid >> 16) & 0xFF))
    crc = x25crc(head + payload + bytes((extra,)))
    return b"\xfd" + head + payload + crc.to_bytes(2, "little") + signature


def frame_v1(msgid: int, extra: int, payload: bytes, seq: int = 0, sysid: int = 1,
             compid: int = 1) -> bytes:
    """A MAVLink 1 frame with a correct checksum."""
    head = bytes((len(payload), seq & 0xFF, sysid & 0xFF, compid & 0xFF, msgid & 0xFF))
    crc = x25crc(head + payload + bytes((extra,)))
    return b"\xfe" + head + payload + crc.to_bytes(2, "little")


@dataclass
class _Rec:
    """A frame before encoding (so that mutations can re-encode it)."""
    ver: int  # 1 or 2
    t: MsgType
    payload: bytes
    seq: int
    sysid: int
    compid: int

    def encode(self, incompat: int = 0, signature: bytes = b"") -> bytes:
        if self.ver == 1:
            return frame_v1(self.t.id, self.t.extra, self.payload, self.seq, self.sysid,
                            self.compid)
        return frame_v2(self.t.id, self.t.extra, self.payload, self.seq, self.sysid,
                        self.compid, incompat, signature)

    def with_payload(self, payload: bytes) -> "_Rec":
        return _Rec(self.ver, self.t, payload, self.seq, self.sysid, self.compid)


def _rec_from_msg(msg, sysid: int, compid: int, seq: int = 0, ver: int = 2) -> _Rec:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.seq = seq
    buf = msg.pack(mav, force_mavlink1=(ver == 1))
    hl = 6 if ver == 1 else 10
    return _Rec(ver, TYPES[msg.id], bytes(buf[hl:-2]), seq, sysid, compid)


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


# --- the generator -------------------------------------------------------------------------------

@dataclass
class FuzzSet:
    """Generated datagrams with the kind of each (an index into :data:`KINDS`)."""
    endpoint: str
    seed: int
    datagrams: list
    kinds: np.ndarray
    repaired: int = 0
    gen_s: float = 0.0

    def __len__(self) -> int:
        return len(self.datagrams)

    def count(self, kind: str) -> int:
        return int(np.count_nonzero(self.kinds == KINDS.index(kind)))

    @property
    def n_nonempty(self) -> int:
        return sum(1 for d in self.datagrams if d)

    @property
    def n_oversized(self) -> int:
        """Datagrams longer than the largest MAVLink frame (280 bytes)."""
        return sum(1 for d in self.datagrams if len(d) > MAVLINK_MAX_FRAME)

    @property
    def n_bad_start(self) -> int:
        """Non-empty datagrams whose first byte is not a MAVLink start byte: every parser must
        count each of them as bad."""
        return sum(1 for d in self.datagrams if d and d[0] not in (_V1, _V2))

    @property
    def n_bytes(self) -> int:
        return sum(len(d) for d in self.datagrams)

    def summary(self) -> dict:
        out = {k: self.count(k) for k in KINDS}
        out.update(datagrams=len(self), bytes=self.n_bytes, oversized=self.n_oversized,
                   empty=len(self) - self.n_nonempty, bad_start=self.n_bad_start,
                   repaired=self.repaired, gen_s=round(self.gen_s, 3))
        return out


class _Gen:
    def __init__(self, profile: EndpointProfile, seed: int, max_len: int, jumbo_len: int,
                 n: int):
        self.p = profile
        self.rnd = random.Random(seed)
        rng = np.random.default_rng(seed)
        # one pool of random bytes, sliced at random offsets (numpy makes it in milliseconds)
        self.pool = rng.bytes(max(1 << 20, min(32 << 20, 300 * n)) + jumbo_len)
        self.max_len = max_len
        self.jumbo_len = jumbo_len
        self.own = (profile.sysid, profile.compid if profile.compid is not None else 1)

    # fast draws (random.Random's randrange/choice cost ~1 us each; these ~0.1 us)
    def _below(self, n: int) -> int:
        return int(self.rnd.random() * n)

    def _between(self, lo: int, hi: int) -> int:
        return lo + int(self.rnd.random() * (hi - lo + 1))

    def _pick(self, seq):
        return seq[int(self.rnd.random() * len(seq))]

    def junk(self, n: int) -> bytes:
        if n <= 0:
            return b""
        o = self._below(len(self.pool) - n)
        return self.pool[o:o + n]

    # -- field values
    def _target_value(self, own: int) -> int:
        r = self.rnd.random()
        if r < 0.4:
            return own
        if r < 0.6:
            return 0
        return self._below(256)

    def _wrong(self, own: int) -> int:
        v = self._between(1, 255 - 1)
        return v if v != own else 255 - own

    def _special(self, payload: bytearray, t: MsgType) -> None:
        rnd = self.rnd
        for _ in range(self._between(1, 3)):
            name, off, code, cnt, size = t.fields[self._below(len(t.fields))]
            if code == "s":
                v = self._pick(_STR_SPECIAL)[:size]
                payload[off:off + size] = v + bytes(size - len(v))
                continue
            if code == "f":
                choices, w = _F32_SPECIAL, 4
            elif code == "d":
                choices, w = _F64_SPECIAL, 8
            elif code in _INT_SPECIAL:
                choices, w = _INT_SPECIAL[code], struct.calcsize("<" + code)
            else:
                continue
            if rnd.random() < 0.3:  # the whole array
                v = self._pick(choices)
                payload[off:off + size] = v * cnt
            else:
                k = self._below(cnt)
                payload[off + k * w:off + (k + 1) * w] = self._pick(choices)

    def valid_rec(self, t: MsgType | None = None, ver: int | None = None) -> _Rec:
        rnd = self.rnd
        if ver is None:
            ver = 1 if rnd.random() < 0.3 else 2
        if t is None:
            t = TYPES[self._pick(_V1_IDS if ver == 1 else _ALL_IDS)]
        elif ver == 1 and t.id > 255:
            ver = 2
        payload = bytearray(self.junk(t.size))
        if rnd.random() < 0.3:
            self._special(payload, t)
        if t.ts is not None:
            payload[t.ts] = self._target_value(self.own[0])
        if t.tc is not None:
            payload[t.tc] = self._target_value(self.own[1])
        if ver == 2:
            r = rnd.random()
            if r < 0.5:  # trailing zeros trimmed, as senders must
                payload = payload.rstrip(b"\x00") or bytearray(1)
            elif r < 0.7:  # cut short: the receiver zero-extends
                payload = payload[:self._between(1, t.size)]
        r = rnd.random()
        sysid, compid = (self.p.peer_ids if r < 0.5 else
                         (self._below(256), self._below(256)))
        return _Rec(ver, t, bytes(payload), self._below(256), sysid, compid)

    def safe(self, rec: _Rec) -> _Rec:
        """``rec``, re-addressed to another system when the endpoint would obey it."""
        if rec.t.id not in self.p.obeyable or not self.p.obeys_payload(rec.t, rec.payload):
            return rec
        if rec.t.ts is not None and self.p.name not in ("autopilot-hil", "sitl-hil"):
            b = bytearray(rec.payload.ljust(rec.t.ts + 1, b"\x00"))
            b[rec.t.ts] = self._wrong(self.p.sysid)
            return rec.with_payload(bytes(b))
        return self.valid_rec(TYPES[mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT])

    def base(self) -> _Rec:
        """A real frame of the endpoint's protocol (60 %) or a random valid one."""
        if self.p.corpus and self.rnd.random() < 0.6:
            rec = self._pick(self.p.corpus)
            if rec.t.id < 256 and self.rnd.random() < 0.15:
                rec = _Rec(1, rec.t, rec.payload.ljust(rec.t.size, b"\x00"), rec.seq, rec.sysid,
                           rec.compid)
            return rec
        return self.valid_rec()

    # -- the kinds
    def random(self) -> bytes:
        rnd = self.rnd
        if rnd.random() < 0.7:
            return self.junk(self._between(0, min(MAVLINK_MAX_FRAME, self.max_len)))
        return self.junk(self._between(MAVLINK_MAX_FRAME + 1, max(self.max_len, 281)))

    def jumbo(self) -> bytes:
        return self.junk(self._between(self.max_len, self.jumbo_len))

    def valid(self) -> bytes:
        return self.safe(self.valid_rec()).encode()

    def bitflip(self) -> bytes:
        b = bytearray(self.base().encode())
        for _ in range(self._between(1, 8)):
            k = self._below(len(b) * 8)
            b[k >> 3] ^= 1 << (k & 7)
        return bytes(b)

    def truncate(self) -> bytes:
        f = self.base().encode()
        return f[:self._below(len(f))]

    def extend(self) -> bytes:
        return self.safe(self.base()).encode() + self.junk(self._between(1, 300))

    def bad_crc(self) -> bytes:
        b = bytearray(self.base().encode())
        x = self._between(1, (1 << 16) - 1)
        b[-2] ^= x & 0xFF
        b[-1] ^= x >> 8
        return bytes(b)

    def wrong_target(self) -> bytes:
        rec = self.base()
        t = rec.t
        rnd = self.rnd
        if t.ts is not None:
            b = bytearray(rec.payload.ljust(max(t.ts, t.tc or 0) + 1, b"\x00"))
            r = rnd.random()
            if r < 0.6 or t.tc is None:
                b[t.ts] = self._wrong(self.p.sysid)
            if t.tc is not None and r >= 0.3:
                b[t.tc] = self._wrong(self.own[1])
            rec = rec.with_payload(bytes(b))
        else:  # no target fields: another sender
            rec = _Rec(rec.ver, t, rec.payload, rec.seq, self._wrong(rec.sysid),
                       self._below(256))
        return self.safe(rec).encode()

    def bad_magic(self) -> bytes:
        b = bytearray(self.base().encode())
        if self.rnd.random() < 0.5:
            b[0] = _V1 if b[0] == _V2 else _V2
        else:
            b[0] = self._below(0xFD)
        return bytes(b)

    def length_lie(self) -> bytes:
        rec = self.base()
        b = bytearray(rec.encode())
        true_len = b[1]
        lie = self._below(256)
        if lie == true_len:
            lie = (lie + 1) & 0xFF
        b[1] = lie
        if self.rnd.random() < 0.5:  # CRC over what the lie covers, where the lie puts it
            hl = 6 if b[0] == _V1 else 10
            body = bytes(b[1:hl]) + bytes(b[hl:hl + min(lie, true_len)]).ljust(lie, b"\x00")
            crc = x25crc(body + bytes((rec.t.extra,)))
            b = bytearray(b"\xfd" if b[0] == _V2 else b"\xfe") + bytearray(body) + \
                bytearray(crc.to_bytes(2, "little"))
            if lie < true_len:
                b += self.junk(true_len - lie)  # the rest dangles after the "frame"
        return bytes(b)

    def bad_flags(self) -> bytes:
        rec = self.base()
        if rec.ver == 1:
            rec = _Rec(2, rec.t, rec.payload, rec.seq, rec.sysid, rec.compid)
        flags = self._between(2, 255)
        sig = self.junk(13) if flags & _SIGNED else b""
        return rec.encode(incompat=flags, signature=sig)

    def signed_garbage(self) -> bytes:
        rec = self.base()
        if rec.ver == 1:
            rec = _Rec(2, rec.t, rec.payload, rec.seq, rec.sysid, rec.compid)
        if not self.p.signed:
            rec = self.safe(rec)
        return rec.encode(incompat=_SIGNED, signature=self.junk(13))

    _PARTS = ("valid", "bitflip", "truncate", "extend", "bad_crc", "wrong_target", "bad_magic",
              "length_lie", "bad_flags", "signed_garbage", "corpus", "junk")

    def concat(self) -> bytes:
        rnd = self.rnd
        parts = []
        for _ in range(self._between(2, 10)):
            what = self._pick(self._PARTS)
            if what == "corpus":
                parts.append(self.safe(self.base()).encode())
            elif what == "junk":
                parts.append(self.junk(self._between(1, 40)))
            else:
                parts.append(getattr(self, what)())
        return b"".join(parts)


def generate(n: int, seed: int, profile: EndpointProfile | str = "autopilot-gcs", *,
             weights: dict | None = None, max_len: int = 2000,
             jumbo_len: int = UDP_MAX_PAYLOAD) -> FuzzSet:
    """``n`` hostile datagrams for ``profile``'s endpoint (module doc), all from ``seed``."""
    t0 = time.perf_counter()
    if isinstance(profile, str):
        profile = endpoint_profile(profile)
    w = dict(DEFAULT_WEIGHTS if weights is None else weights)
    unknown = set(w) - set(KINDS)
    if unknown:
        raise ValueError(f"unknown kinds {sorted(unknown)}; known: {', '.join(KINDS)}")
    if not 0 < max_len <= jumbo_len <= UDP_MAX_PAYLOAD:
        raise ValueError(f"need 0 < max_len <= jumbo_len <= {UDP_MAX_PAYLOAD}")
    p = np.array([w.get(k, 0.0) for k in KINDS], dtype=float)
    if not (np.all(p >= 0) and p.sum() > 0):
        raise ValueError("weights must be >= 0 and not all 0")
    rng = np.random.default_rng([seed, 1])
    kinds = rng.choice(len(KINDS), size=n, p=p / p.sum()).astype(np.uint8)
    g = _Gen(profile, seed, max_len, jumbo_len, n)
    makers = [getattr(g, k) for k in KINDS]
    out = [makers[k]() for k in kinds.tolist()]
    repaired = 0
    if profile.obeyable:
        for i, d in enumerate(out):
            fixed, changed = _repair(d, profile)
            if changed:
                out[i] = fixed
                repaired += 1
        if profile.persistent_parser:
            repaired += _repair_across(out, profile)
    return FuzzSet(profile.name, seed, out, kinds, repaired, time.perf_counter() - t0)


def _repair_across(out: list, profile: EndpointProfile, max_span: int = 8) -> int:
    """For a parser that continues an incomplete frame with the next datagram: break every
    obeyed frame that starts in one datagram and ends in a later one (by removing its start
    byte). Returns the number of datagrams changed."""
    repaired = 0
    lim = 12 + 255 + 13
    for i, d in enumerate(out):
        start = max(0, len(d) - lim)
        for p in _magic_positions(d[start:]):
            p += start
            joined = d[p:]
            for j in range(i + 1, min(len(out), i + 1 + max_span)):
                if len(joined) >= lim:
                    break
                joined += out[j]
            hit = _frame_at(joined, 0, profile.obeyable)
            if hit is None or hit[0] <= len(d) - p:
                continue  # no frame, or one inside this datagram (handled per datagram)
            if profile.obeys_payload(hit[1], hit[2]):
                b = bytearray(d)
                b[p] = 0x00
                out[i] = d = bytes(b)
                repaired += 1
    return repaired


# --- sending -------------------------------------------------------------------------------------

@dataclass
class _Stream:
    name: str
    datagrams: Sequence[bytes]
    addr: tuple[str, int]
    socks: list
    max_rate_hz: float
    sent: int = 0
    errors: int = 0
    tokens: float = 0.0
    t_last: float = 0.0
    t_first: float | None = None
    t_done: float | None = None


class Blaster:
    """Sends several datagram streams, each to its address from ``sources`` sockets (round
    robin), no stream faster than ``max_rate_hz``. Nothing is random here: the order is the
    datagrams' order.

    ``pump(fraction)`` sends until every stream has sent ``fraction`` of its datagrams (or the
    call's wall ``budget_s`` is used up; ``room`` limits a stream to what fits in its
    receiver's kernel queue now); ``drain()`` reads and discards what the endpoints answered
    (counted in :attr:`replies` / :attr:`reply_bytes`)."""

    def __init__(self, streams: dict[str, tuple], *, max_rate_hz: float = 20_000.0,
                 sources: int = 4, bind: str = "127.0.0.1"):
        """``streams``: name -> (datagrams, addr) or (datagrams, addr, sockets): with sockets
        given (e.g. a :class:`HilTap`'s), those send the stream; they are neither drained nor
        closed here."""
        if not (max_rate_hz > 0 and math.isfinite(max_rate_hz)):
            raise ValueError("max_rate_hz must be finite and > 0")
        if not 1 <= sources <= 64:
            raise ValueError("sources must be in [1, 64]")
        self.streams: dict[str, _Stream] = {}
        self._own: set[int] = set()  # id() of the sockets made here
        self.replies = 0
        self.reply_bytes = 0
        try:
            for name, spec in streams.items():
                datagrams, addr = spec[0], spec[1]
                socks = list(spec[2]) if len(spec) > 2 else []
                for _ in range(0 if socks else sources):
                    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                    socks.append(s)
                    self._own.add(id(s))
                    s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
                    s.bind((bind, 0))
                    s.setblocking(False)
                self.streams[name] = _Stream(name, datagrams, (addr[0], int(addr[1])), socks,
                                             float(max_rate_hz))
        except OSError:
            self.close()
            raise

    def source_ports(self, name: str) -> list[int]:
        return [s.getsockname()[1] for s in self.streams[name].socks]

    @property
    def done(self) -> bool:
        return all(s.sent + s.errors >= len(s.datagrams) for s in self.streams.values())

    def sent(self) -> dict[str, int]:
        return {k: s.sent for k, s in self.streams.items()}

    def errors(self) -> dict[str, int]:
        return {k: s.errors for k, s in self.streams.items()}

    def rates(self) -> dict[str, float]:
        """Mean send rate of each stream from its first to its last datagram (Hz)."""
        out = {}
        for k, s in self.streams.items():
            end = s.t_done if s.t_done is not None else time.monotonic()
            out[k] = s.sent / (end - s.t_first) if s.t_first is not None and end > s.t_first \
                else 0.0
        return out

    def pump(self, fraction: float = 1.0, budget_s: float = 0.02,
             room: dict[str, int] | None = None) -> int:
        """Send towards ``fraction`` (0..1) of every stream; a stream named in ``room`` sends
        only datagrams whose kernel memory (:func:`kernel_bytes`) fits in its room, which is
        used up in place (so one look at the receivers' queues can serve several calls).
        Returns the datagrams sent."""
        fraction = min(1.0, max(0.0, fraction))
        deadline = time.monotonic() + budget_s
        total = 0
        left = room if room is not None else {}
        for s in self.streams.values():
            left.setdefault(s.name, math.inf)
        live = [s for s in self.streams.values() if left[s.name] > 0]
        for _ in range(1_000_000):  # bounded; each pass sends at most 64 per stream
            progressed = False
            now = time.monotonic()
            for s in live:
                goal = min(len(s.datagrams), math.ceil(fraction * len(s.datagrams)))
                if s.sent + s.errors >= goal:
                    continue
                if s.t_first is None:
                    s.t_first = s.t_last = now
                    s.tokens = min(64.0, s.max_rate_hz * 0.01)
                s.tokens = min(s.max_rate_hz * 0.05 + 1.0,
                               s.tokens + (now - s.t_last) * s.max_rate_hz)
                s.t_last = now
                k = min(int(s.tokens), goal - s.sent - s.errors, 64)
                for _j in range(k):
                    i = s.sent + s.errors
                    cost = kernel_bytes(len(s.datagrams[i]))
                    if cost > left[s.name]:
                        break
                    left[s.name] -= cost
                    sock = s.socks[i % len(s.socks)]
                    try:
                        sock.sendto(s.datagrams[i], s.addr)
                        s.sent += 1
                    except BlockingIOError:  # our send buffer is full: later
                        break
                    except OSError:  # e.g. refused (the endpoint is gone): skip this one
                        s.errors += 1
                    s.tokens -= 1.0
                    total += 1
                    progressed = True
                if s.sent + s.errors >= len(s.datagrams) and s.t_done is None:
                    s.t_done = time.monotonic()
            if time.monotonic() >= deadline:
                break
            if not progressed:
                if all(s.sent + s.errors >= min(len(s.datagrams),
                                                math.ceil(fraction * len(s.datagrams)))
                       or kernel_bytes(len(s.datagrams[min(s.sent + s.errors,
                                                           len(s.datagrams) - 1)]))
                       > left[s.name]
                       for s in live):
                    break
                time.sleep(0.0005)  # rate-limited: wait for tokens
        return total

    def drain(self, max_datagrams: int = 10_000) -> int:
        """Read and drop what the endpoints sent back (bounded); returns the count."""
        n = 0
        for s in self.streams.values():
            for sock in s.socks:
                if id(sock) not in self._own:
                    continue
                for _ in range(max_datagrams):
                    try:
                        data = sock.recv(65535)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:  # ICMP errors surface here
                        continue
                    n += 1
                    self.reply_bytes += len(data)
        self.replies += n
        return n

    def close(self) -> None:
        for s in self.streams.values():
            for sock in s.socks:
                if id(sock) in self._own:
                    sock.close()

    def __enter__(self) -> "Blaster":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class HilTap:
    """A transparent relay on the HIL link that can inject datagrams from the addresses each
    side trusts: the autopilot is pointed at :attr:`listen_address` (``--sitl``), the tap
    forwards every datagram to the SITL's HIL port from :attr:`sitl_side` and everything the
    SITL sends back to the autopilot from :attr:`autopilot_side`. So what is sent from
    ``autopilot_side`` to :attr:`client` reaches the autopilot's HIL client as if the SITL had
    sent it (that socket is connected to its SITL and receives nothing from anyone else), and
    what is sent from ``sitl_side`` to the SITL comes from the SITL's autopilot. Datagrams are
    forwarded whole and unchanged, in order. :attr:`sim_time_s` is the time_usec of the
    newest HIL_SENSOR forwarded (the flight's sim clock). Single-threaded: call
    :meth:`service` often (a late forward only slows the lockstep, it does not change it)."""

    def __init__(self, sitl_addr: tuple[str, int], bind: tuple[str, int] = ("127.0.0.1", 0)):
        self.sitl_addr = (sitl_addr[0], int(sitl_addr[1]))
        self.autopilot_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sitl_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            for sock, addr in ((self.autopilot_side, bind), (self.sitl_side, (bind[0], 0))):
                for opt in (socket.SO_RCVBUF, socket.SO_SNDBUF):
                    sock.setsockopt(socket.SOL_SOCKET, opt, 1 << 21)
                sock.bind(addr)
                sock.setblocking(False)
        except OSError:
            self.close()
            raise
        self.client: tuple[str, int] | None = None
        self.sim_time_s = 0.0
        self.counters = {"up": 0, "down": 0, "no_client": 0, "tx_errors": 0}

    @property
    def listen_address(self) -> tuple[str, int]:
        return self.autopilot_side.getsockname()[:2]

    @property
    def sitl_side_address(self) -> tuple[str, int]:
        return self.sitl_side.getsockname()[:2]

    def fileno_list(self) -> list:
        return [self.autopilot_side, self.sitl_side]

    def service(self, timeout_s: float = 0.0, max_datagrams: int = 2000) -> int:
        """Forward what is pending (waiting at most ``timeout_s`` for the first datagram);
        returns the number forwarded."""
        import select
        r = select.select(self.fileno_list(), (), (), max(0.0, timeout_s))[0]
        n = 0
        for _ in range(max_datagrams):
            if not r:
                break
            moved = False
            if self.autopilot_side in r:
                moved |= self._move_up()
            if self.sitl_side in r:
                moved |= self._move_down()
            if not moved:
                break
            n += 1
        return n

    def _move_up(self) -> bool:
        try:
            data, addr = self.autopilot_side.recvfrom(65535)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError:
            return True
        self.client = addr[:2]
        self.counters["up"] += 1
        try:
            self.sitl_side.sendto(data, self.sitl_addr)
        except OSError:
            self.counters["tx_errors"] += 1
        return True

    def _move_down(self) -> bool:
        try:
            data, _addr = self.sitl_side.recvfrom(65535)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError:
            return True
        self.counters["down"] += 1
        self._clock(data)
        if self.client is None:
            self.counters["no_client"] += 1
            return True
        try:
            self.autopilot_side.sendto(data, self.client)
        except OSError:
            self.counters["tx_errors"] += 1
        return True

    def _clock(self, data: bytes) -> None:
        i, n = 0, len(data)
        for _ in range(64):  # the messages of one frame
            if n - i < 12 or data[i] != _V2:
                return
            ln = data[i + 1]
            if data[i + 7] == 107 and data[i + 8] == 0 and data[i + 9] == 0 and ln >= 8:
                self.sim_time_s = struct.unpack_from("<Q", data, i + 10)[0] * 1e-6
            i += 12 + ln + (13 if data[i + 2] & _SIGNED else 0)

    def close(self) -> None:
        self.autopilot_side.close()
        self.sitl_side.close()

    def __enter__(self) -> "HilTap":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def kernel_bytes(n: int) -> int:
    """Estimated receive-buffer memory of one n-byte UDP datagram over loopback (Linux charges
    the buffer's kmalloc size: the payload plus headers rounded up to a power of two, plus the
    sk_buff): 768 for 100 bytes, ~4.3 k for 2000, ~128 k for 65507."""
    return (1 << (n + 320).bit_length()) + 256


def blast(datagrams: Sequence[bytes], addr: tuple[str, int], rate_hz: float = 10_000.0, *,
          max_wall_s: float = 600.0, sources: int = 4) -> dict:
    """Send ``datagrams`` to ``addr`` at most ``rate_hz`` for at most ``max_wall_s``; returns
    sent, errors, wall_s, rate_hz."""
    t0 = time.monotonic()
    with Blaster({"x": (datagrams, addr)}, max_rate_hz=rate_hz, sources=sources) as b:
        for _ in range(10_000_000):
            if b.done or time.monotonic() - t0 > max_wall_s:
                break
            b.pump(1.0, budget_s=0.05)
            b.drain(1000)
        wall = time.monotonic() - t0
        return {"sent": b.sent()["x"], "errors": b.errors()["x"], "wall_s": wall,
                "rate_hz": b.rates()["x"], "replies": b.replies}


def kernel_udp_stats(ports: Iterable[int]) -> dict[int, dict[str, int]]:
    """Per local UDP port on 127.0.0.1 (IPv4): the receive queue in bytes and the datagrams the
    kernel dropped on that socket (receive buffer full), from Linux's ``/proc/net/udp``; empty
    where that file does not exist."""
    want = set(int(p) for p in ports)
    out: dict[int, dict[str, int]] = {}
    try:
        with open("/proc/net/udp", encoding="ascii") as f:
            lines = f.read().splitlines()[1:]
    except OSError:
        return out
    for line in lines:
        cols = line.split()
        if len(cols) < 13:
            continue
        try:
            port = int(cols[1].split(":")[1], 16)
            rx_queue = int(cols[4].split(":")[1], 16)
            drops = int(cols[12])
        except (IndexError, ValueError):
            continue
        if port in want:
            out[port] = {"rx_queue": rx_queue, "drops": drops}
    return out


# --- the campaign: every endpoint fuzzed during the paper flight ---------------------------------

#: the streams of a campaign (what is sent where):
#:
#: * ``sitl-hil``: to the SITL's HIL port from other addresses than its autopilot's
#: * ``sitl-hil-peer``: to the SITL's HIL port from its autopilot's address (through the tap)
#: * ``sitl-sim``: to the SITL's sim-control port
#: * ``autopilot-gcs``: to the autopilot's GCS link
#: * ``autopilot-hil``: to the autopilot's HIL client from its SITL's address (through the tap)
#: * ``autopilot-hil-foreign``: to the autopilot's HIL client port from other addresses
STREAMS = ("sitl-hil", "sitl-hil-peer", "sitl-sim", "autopilot-gcs", "autopilot-hil",
           "autopilot-hil-foreign")
#: stream -> (endpoint profile, from_peer, keep_all). The foreign stream to the autopilot's
#: HIL client keeps everything, CRC-valid sensor frames included: the client must receive
#: nothing from addresses other than its SITL's (its socket is connected to the SITL).
_STREAM_PROFILE = {"sitl-hil": ("sitl-hil", False, False),
                   "sitl-hil-peer": ("sitl-hil", True, False),
                   "sitl-sim": ("sitl-sim", False, False),
                   "autopilot-gcs": ("autopilot-gcs", False, False),
                   "autopilot-hil": ("autopilot-hil", False, False),
                   "autopilot-hil-foreign": ("autopilot-hil", False, True)}


def stream_profile(stream: str, signed: bool = False, avoid: Iterable[str] = ()) -> EndpointProfile:
    """The profile a campaign generates ``stream``'s datagrams with."""
    ep, peer, keep = _STREAM_PROFILE[stream]
    return endpoint_profile(ep, 1, signed=signed, from_peer=peer, avoid=avoid, keep_all=keep)
_REPO_ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


@dataclass
class CampaignOptions:
    """One fuzz campaign: the paper flight (``--experiment paper``, strong wind, lockstep at
    ``speed``) with ``count`` datagrams into each stream, spread over sim time
    [``fuzz_from_s``, ``fuzz_until_s``] of the flight."""
    workdir: object  # a directory for logs, the truth log, the key
    count: int = 100_000
    seed: int = 0
    flight_seed: int = 0
    speed: float = 1.0
    signed: bool = False  # MAVLink 2 signing on the GCS link and the sim-control endpoint
    controller: str = DEFAULT_CONTROLLER
    stop_at_s: float = 35.0
    fuzz_from_s: float = 0.5
    fuzz_until_s: float = 30.0
    max_rate_hz: float = 20_000.0  # per stream
    counts: dict = field(default_factory=dict)  # stream -> datagrams, instead of ``count``
    sources: int = 2  # source sockets per directly sent stream (each one a telemetry peer)
    #: backpressure (Linux): a stream sends only what fits in this much of its receiver's kernel
    #: queue (the autopilot's HIL client has the default 208 KB receive buffer; a 64 KB
    #: datagram takes 128 KB of it)
    queue_limit_bytes: int = 160_000
    streams: tuple = STREAMS
    avoid: dict = field(default_factory=dict)  # stream -> message names kept out of it
    startup_timeout_s: float = 90.0  # wall; a first start compiles the numba kernels
    flight_timeout_s: float | None = None  # wall; default 4 x the paced flight + 60 s
    reference: bool = True  # fly the same flight in-process and compare
    workers: int = 2  # processes generating the sets (while the SITL starts)
    repo: object = _REPO_ROOT
    python: str = sys.executable


@dataclass
class CampaignResult:
    options: CampaignOptions
    sets: dict = field(default_factory=dict)  # stream -> FuzzSet.summary()
    fuzz_sets: dict = field(default_factory=dict, repr=False)  # stream -> FuzzSet
    sent: dict = field(default_factory=dict)
    send_errors: dict = field(default_factory=dict)
    rates_hz: dict = field(default_factory=dict)
    kernel: dict = field(default_factory=dict)  # stream -> target socket's rx_queue/drops
    sitl_counters: dict | None = None  # {"hil": {...}, "sim": {...}} from its exit log line
    sitl_signing: dict | None = None
    sitl_steps: int | None = None
    autopilot_counters: dict | None = None  # {"gcs": {...}, "hil": {...}}
    autopilot_signing: dict | None = None
    autopilot_steps: int | None = None
    sys_status_errors_comm_max: int = -1
    sitl_exit: int | None = None
    autopilot_exit: int | None = None
    autopilot_alive_after_flight: bool = False
    tracebacks: dict = field(default_factory=dict)  # process -> count
    error_lines: dict = field(default_factory=dict)  # process -> [lines]
    hil_link_lost: int = 0  # "HIL link lost" warnings of the SITL
    hil_link_restored: int = 0  # and its "HIL link restored" notes
    hil_latency: str = ""  # the SITL's latency percentiles (frame sent -> answer received)
    hil_latency_max_s: float = math.nan
    autopilot_addr_logged: tuple | None = None  # from the SITL's "starting the HIL stream"
    tap: dict = field(default_factory=dict)
    replies: int = 0
    reply_bytes: int = 0
    fuzz_done_sim_s: float | None = None
    held: int = 0  # stream-rounds held back by backpressure
    flight_finished: bool = False
    timed_out: str = ""  # a wait ran out (start-up, the flight)
    aborted: str = ""  # a process exited during the flight
    truth_rows: int = 0
    metrics: dict = field(default_factory=dict)
    ref_metrics: dict = field(default_factory=dict)
    max_pos_diff_m: float = math.nan
    worst_metric_rel: float = math.nan  # relative; lengths relative to at least 0.1 m
    wall_s: dict = field(default_factory=dict)
    cpu_s: dict = field(default_factory=dict)  # this process; its children (generator
    # workers, qball-sitl, qball-autopilot), user + system
    logs: dict = field(default_factory=dict)  # process -> path
    log_bytes: dict = field(default_factory=dict)

    @property
    def crashed(self) -> list:
        """The processes that left a traceback or exited with a code other than 0."""
        exits = {"sitl": self.sitl_exit, "autopilot": self.autopilot_exit}
        return [k for k in ("sitl", "autopilot")
                if self.tracebacks.get(k, 0) or exits[k] not in (0,)]

    @property
    def received(self) -> dict:
        """Datagrams of each stream that the kernel delivered to the endpoint's socket (sent
        minus the socket's receive-buffer drops; the foreign stream to the autopilot's HIL
        client is never delivered)."""
        out = {}
        for k, n in self.sent.items():
            if k == "autopilot-hil-foreign":
                out[k] = 0
                continue
            out[k] = n - self.kernel.get(k, {}).get("drops", 0)
        return out


def _kv(text: str) -> dict:
    return {k: int(v) for k, v in re.findall(r"(\w+)=(-?\d+)\b", text)}


class _Child(ChildProcess):
    """A stack process of a fuzz campaign (started at once, unbuffered output in its log)."""

    def __init__(self, name: str, argv: list, log_path, cwd):
        super().__init__(name, argv, log_path, env={"PYTHONUNBUFFERED": "1"}, cwd=cwd)
        self.start()

    def text(self) -> str:
        try:
            return open(self.log_path, encoding="utf-8", errors="replace").read()
        except OSError:
            return ""

    def wait_log(self, pattern: str, timeout_s: float, tick=None):
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        for _ in range(int(timeout_s / 0.01) + 2):
            m = rx.search(self.text())
            if m:
                return m
            if not self.alive() or time.monotonic() > deadline:
                return None
            if tick is not None:
                tick()
            else:
                time.sleep(0.01)
        return None

    def stop(self, timeout_s: float = 10.0) -> int | None:
        return super().stop(timeout_s)


class _Telemetry:
    """The ground station's port: drains the autopilot's telemetry, keeps SYS_STATUS.errors_comm
    (the GCS link's count of bad datagrams, saturating at 65535)."""

    def __init__(self, port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setblocking(False)
        self.errors_comm_max = -1
        self.n = 0

    def drain(self, max_datagrams: int = 500) -> None:
        for _ in range(max_datagrams):
            try:
                data = self.sock.recv(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue
            self.n += 1
            i, n = 0, len(data)
            for _k in range(64):  # SYS_STATUS (id 1) by its layout; no decoding of the rest
                if n - i < 12 or data[i] != _V2:
                    break
                ln = data[i + 1]
                if data[i + 7] == 1 and data[i + 8] == 0 and data[i + 9] == 0:
                    p = data[i + 10:i + 10 + ln].ljust(31, b"\x00")
                    errors_comm = struct.unpack_from("<H", p, 20)[0]
                    self.errors_comm_max = max(self.errors_comm_max, errors_comm)
                i += 12 + ln + (13 if data[i + 2] & _SIGNED else 0)

    def close(self) -> None:
        self.sock.close()


def _generate_one(args) -> FuzzSet:
    name, signed, avoid, count, seed = args
    return generate(count, seed, stream_profile(name, signed, avoid))


def _generate_sets(opts: CampaignOptions, cache: dict | None) -> dict:
    """Every stream's set (from ``cache`` when it has it), in ``opts.workers`` processes."""
    jobs, out = {}, {}
    for k, name in enumerate(STREAMS):
        if name not in opts.streams:
            continue
        avoid = tuple(sorted(opts.avoid.get(name, ())))
        signed = stream_profile(name, opts.signed, avoid).signed
        count = opts.counts.get(name, opts.count)
        key = (name, count, opts.seed, signed, avoid)
        if cache is not None and key in cache:
            out[name] = cache[key]
        else:
            jobs[name] = (key, (name, signed, avoid, count, opts.seed * 101 + k))
    if jobs:
        import multiprocessing as mp
        workers = min(opts.workers, len(jobs))
        if workers > 1 and "fork" in mp.get_all_start_methods():
            with mp.get_context("fork").Pool(workers) as pool:
                made = pool.map(_generate_one, [a for _k, a in jobs.values()], chunksize=1)
        else:
            made = [_generate_one(a) for _k, a in jobs.values()]
        for (name, (key, _a)), fs in zip(jobs.items(), made):
            out[name] = fs
            if cache is not None:
                cache[key] = fs
    return out


class _Stop(Exception):
    """The campaign cannot go on (the reason is in the result)."""


def _cpu_s() -> dict:
    """User + system CPU seconds of this process and of its reaped children (POSIX)."""
    try:
        import resource
    except ImportError:  # pragma: no cover - not POSIX
        return {}
    out = {}
    for k, who in (("campaign", resource.RUSAGE_SELF), ("children", resource.RUSAGE_CHILDREN)):
        ru = resource.getrusage(who)
        out[k] = ru.ru_utime + ru.ru_stime
    return out


def run_campaign(opts: CampaignOptions, progress=None, cache: dict | None = None
                 ) -> CampaignResult:
    """Fly the paper scenario through qball-sitl and qball-autopilot (``--experiment paper``,
    ``--stop-at``) while fuzzing every stream of ``opts.streams``; stop both processes and
    collect what they counted (their exit log lines), the kernel's drops, exit codes,
    tracebacks, and the flight's errors against the same flight flown in-process. Every wait
    is bounded; both processes are killed on the way out whatever happens. ``cache``: a dict
    that keeps generated sets for later campaigns with the same streams, count and seed."""
    from pathlib import Path
    say = progress or (lambda text: None)
    res = CampaignResult(opts)
    t_start = time.monotonic()
    cpu0 = _cpu_s()
    work = Path(opts.workdir)
    work.mkdir(parents=True, exist_ok=True)
    repo = Path(opts.repo)
    unknown = set(opts.streams) - set(STREAMS)
    if unknown:
        raise ValueError(f"unknown streams {sorted(unknown)}; known: {', '.join(STREAMS)}")
    speed_arg = "max" if math.isinf(opts.speed) else f"{opts.speed:g}"
    flight_wall = (opts.stop_at_s / opts.speed) if math.isfinite(opts.speed) else opts.stop_at_s
    flight_timeout = opts.flight_timeout_s or 4.0 * flight_wall + 60.0
    hil_port, sim_port, gcs_port, out_port = free_udp_ports(4)
    truth = work / "truth.bin"
    if truth.exists():
        truth.unlink()
    key_args: list[str] = []
    if opts.signed:
        from qball_common.signing import write_key_file
        key = work / "signing.key"
        if key.exists():
            key.unlink()
        write_key_file(key)
        key_args = ["--signing-key", str(key)]
    sitl_argv = [opts.python, "-m", "sitl.cli", "--config",
                 str(repo / "configs" / "paper_strong.toml"), "--speed", speed_arg,
                 "--stop-at", f"{opts.stop_at_s:g}", "--truth-log", str(truth),
                 "--seed", str(opts.flight_seed), "--hil-port", str(hil_port),
                 "--sim-port", str(sim_port), *key_args]
    tele = _Telemetry(out_port)
    tap = HilTap(("127.0.0.1", hil_port))
    children: list[_Child] = []
    blaster: Blaster | None = None
    snapshots: dict[int, dict] = {}
    try:
        sitl = _Child("qball-sitl", sitl_argv, work / "sitl.log", repo)
        children.append(sitl)
        res.logs["sitl"] = str(sitl.log_path)
        # the datagrams, while the simulator starts (it waits for its autopilot)
        t0 = time.monotonic()
        sets = _generate_sets(opts, cache)
        for name in opts.streams:
            res.sets[name] = sets[name].summary()
            say(f"generated {name}: {res.sets[name]}")
        res.fuzz_sets = sets
        res.wall_s["generate"] = time.monotonic() - t0
        if sitl.wait_log(r"HIL link on ", opts.startup_timeout_s) is None:
            res.timed_out = "the SITL did not start"
            raise _Stop
        ap_argv = [opts.python, "-m", "autopilot.cli", "--experiment", "paper", "--controller",
                   opts.controller, "--speed", speed_arg,
                   "--sitl", "%s:%d" % tap.listen_address, "--gcs-port", str(gcs_port),
                   "--out", f"127.0.0.1:{out_port}", *key_args]
        ap = _Child("qball-autopilot", ap_argv, work / "autopilot.log", repo)
        children.append(ap)
        res.logs["autopilot"] = str(ap.log_path)
        t0 = time.monotonic()
        deadline = t0 + opts.startup_timeout_s
        for _ in range(10_000_000):
            tap.service(0.005)
            tele.drain()
            if tap.client is not None and tap.sim_time_s > 0.0:
                break
            if not (ap.alive() and sitl.alive()) or time.monotonic() > deadline:
                res.timed_out = "the HIL stream did not start"
                raise _Stop
        res.wall_s["startup"] = time.monotonic() - t0 + res.wall_s["generate"]
        m = sitl.wait_log(r"autopilot \(system \d+\) at ([\d.]+):(\d+): starting the HIL stream",
                          5.0, tick=lambda: tap.service(0.005))
        if m:
            res.autopilot_addr_logged = (m.group(1), int(m.group(2)))
        client = tap.client
        targets = {"sitl-hil": (("127.0.0.1", hil_port),),
                   "sitl-hil-peer": (("127.0.0.1", hil_port), [tap.sitl_side]),
                   "sitl-sim": (("127.0.0.1", sim_port),),
                   "autopilot-gcs": (("127.0.0.1", gcs_port),),
                   "autopilot-hil": (client, [tap.autopilot_side]),
                   "autopilot-hil-foreign": (client,)}
        target_port = {"sitl-hil": hil_port, "sitl-hil-peer": hil_port, "sitl-sim": sim_port,
                       "autopilot-gcs": gcs_port, "autopilot-hil": client[1],
                       "autopilot-hil-foreign": client[1]}
        blaster = Blaster({n: (sets[n].datagrams, *targets[n]) for n in opts.streams},
                          max_rate_hz=opts.max_rate_hz, sources=opts.sources)
        say(f"flying; fuzzing {', '.join(opts.streams)} from sim t = {opts.fuzz_from_s:g} s "
            f"to {opts.fuzz_until_s:g} s")
        t0 = time.monotonic()
        deadline = t0 + flight_timeout
        next_snap = next_q = 0.0
        room: dict = {}
        ports = sorted(set(target_port.values()))
        queued = {n: target_port[n] for n in opts.streams if n != "autopilot-hil-foreign"}
        sharing = {port: sum(1 for p in queued.values() if p == port) for port in ports}
        span = max(1e-9, opts.fuzz_until_s - opts.fuzz_from_s)
        last_say = 0.0
        for _ in range(100_000_000):
            now = time.monotonic()
            if not sitl.alive():
                break
            if not ap.alive():
                res.aborted = (f"qball-autopilot exited (code {ap.proc.returncode}) during "
                               f"the flight at sim t = {tap.sim_time_s:.2f} s")
                break
            if now > deadline:
                res.timed_out = (f"the flight did not finish within {flight_timeout:.0f} s "
                                 f"(sim t = {tap.sim_time_s:.2f} s)")
                break
            tap.service(0.001)
            frac = (tap.sim_time_s - opts.fuzz_from_s) / span
            if frac > 0.0 and not blaster.done:
                # backpressure: never overrun a receiver's socket buffer (its free room split
                # among the streams that share it, looked up every 5 ms and used up by the
                # bursts in between)
                if now >= next_q:
                    next_q = now + 0.005
                    q = kernel_udp_stats(queued.values())
                    room = {n: (opts.queue_limit_bytes - q.get(port, {}).get("rx_queue", 0))
                            // sharing[port] for n, port in queued.items()}
                    res.held += sum(1 for v in room.values() if v <= 0)
                blaster.pump(frac, budget_s=0.002, room=room)
                tap.service(0.0)
                if blaster.done:
                    res.fuzz_done_sim_s = tap.sim_time_s
            blaster.drain(200)
            tele.drain()
            if now >= next_snap:
                next_snap = now + 0.25
                for port, st in kernel_udp_stats(ports).items():
                    snapshots[port] = st
            if now - last_say > 5.0:
                last_say = now
                say(f"sim t = {tap.sim_time_s:6.2f} s, sent {sum(blaster.sent().values())}")
        res.wall_s["flight"] = time.monotonic() - t0
        # the flight's end: the simulator stopped at --stop-at; the autopilot must outlive it
        if not (res.timed_out or res.aborted):
            try:
                res.sitl_exit = sitl.proc.wait(10.0)
            except Exception:  # noqa: BLE001 - subprocess.TimeoutExpired
                res.sitl_exit = None
        for _ in range(20):
            tap.service(0.005)
            tele.drain()
            for port, st in kernel_udp_stats(ports).items():
                snapshots[port] = st
        res.autopilot_alive_after_flight = ap.alive()
        res.autopilot_exit = ap.stop(10.0)
        if res.sitl_exit is None:
            res.sitl_exit = sitl.stop(10.0)
        res.flight_finished = res.sitl_exit == 0 and not (res.timed_out or res.aborted)
        res.sent = blaster.sent()
        res.send_errors = blaster.errors()
        res.rates_hz = {k: round(v, 1) for k, v in blaster.rates().items()}
        res.replies, res.reply_bytes = blaster.replies, blaster.reply_bytes
        res.kernel = {n: snapshots.get(target_port[n], {}) for n in opts.streams
                      if n != "autopilot-hil-foreign"}
        res.tap = dict(tap.counters)
        res.sys_status_errors_comm_max = tele.errors_comm_max
    except _Stop:
        pass
    finally:
        if blaster is not None:
            blaster.close()
        for c in reversed(children):
            c.kill()
        tap.close()
        tele.close()
    _collect_logs(res, children)
    cpu1 = _cpu_s()
    res.cpu_s = {k: round(cpu1[k] - cpu0[k], 1) for k in cpu0}
    res.wall_s["processes"] = time.monotonic() - t_start
    if truth.exists() and opts.reference:
        t0 = time.monotonic()
        _compare_flight(res, truth)
        res.wall_s["reference"] = time.monotonic() - t0
    res.wall_s["total"] = time.monotonic() - t_start
    return res


def _collect_logs(res: CampaignResult, children) -> None:
    for c in children:
        who = "sitl" if c.name == "qball-sitl" else "autopilot"
        text = c.text()
        res.log_bytes[who] = len(text.encode("utf-8", errors="replace"))
        res.tracebacks[who] = text.count("Traceback (most recent call last)")
        res.error_lines[who] = [ln for ln in text.splitlines()
                                if re.search(r"\b(ERROR|CRITICAL)\b", ln)][:20]
        if who == "sitl":
            m = re.search(r"stopped after (\d+) HIL steps \(t = [\d.]+ s\); HIL link (.*?); "
                          r"sim-control (.*)$", text, re.M)
            if m:
                res.sitl_steps = int(m.group(1))
                res.sitl_counters = {"hil": _kv(m.group(2)), "sim": _kv(m.group(3))}
            m = re.search(r"sim-control signing: (.*)$", text, re.M)
            res.sitl_signing = _kv(m.group(1)) if m else None
            res.hil_link_lost = text.count("HIL link lost")
            res.hil_link_restored = text.count("HIL link restored")
            m = re.search(r"HIL latency \(.*?\): (.*)$", text, re.M)
            res.hil_latency = m.group(1) if m else ""
            m = re.search(r"\bmax=(\d+)us", res.hil_latency)
            res.hil_latency_max_s = int(m.group(1)) * 1e-6 if m else math.nan
        else:
            m = re.search(r"stopped after (\d+) control steps \(t = [-\d.]+ s\); GCS link "
                          r"(.*?); HIL link (.*)$", text, re.M)
            if m:
                res.autopilot_steps = int(m.group(1))
                res.autopilot_counters = {"gcs": _kv(m.group(2)), "hil": _kv(m.group(3))}
            m = re.search(r"GCS link signing: (.*)$", text, re.M)
            res.autopilot_signing = _kv(m.group(1)) if m else None


def _compare_flight(res: CampaignResult, truth) -> None:
    from autopilot.trajectory import paper_reference_array
    from gcs_tools.inprocess import flight_metrics, fly_paper
    from qball_common.truthlog import read_truth_log
    wire = read_truth_log(truth)
    res.truth_rows = len(wire.t_s)
    res.metrics = flight_metrics(wire, paper_reference_array(wire.t_s, 0.0))
    ref = fly_paper(res.options.controller, "strong", res.options.flight_seed,
                    duration_s=res.options.stop_at_s)
    res.ref_metrics = ref.metrics
    if len(ref.log.t_s) == len(wire.t_s) and np.array_equal(ref.log.t_s, wire.t_s):
        res.max_pos_diff_m = float(np.max(np.abs(wire.pos_enu_m - ref.log.pos_enu_m)))
    worst = 0.0
    for k, a in ref.metrics.items():
        b = res.metrics.get(k)
        if b is None or isinstance(a, bool) or not a:
            continue
        # a length relative to at least 0.1 m: a maximum of |error| follows the wire's float32
        # rounding of one sample (~1e-8 m), a large share of a 1 cm maximum
        scale = max(abs(a), 0.1) if k.endswith("_m") else abs(a)
        worst = max(worst, abs(a - b) / scale)
    res.worst_metric_rel = worst


def format_result(res: CampaignResult) -> str:
    """The campaign's figures as text lines."""
    o = res.options
    lines = [f"campaign: {o.count} datagrams per stream ({o.counts or 'all'}), seed {o.seed}, "
             f"flight seed "
             f"{o.flight_seed}, speed {o.speed:g}, signing {'on' if o.signed else 'off'}",
             "wall s: " + ", ".join(f"{k} {v:.1f}" for k, v in res.wall_s.items())
             + "; cpu s: " + ", ".join(f"{k} {v:.1f}" for k, v in res.cpu_s.items())]
    rec = res.received
    for n in o.streams:
        s = res.sets.get(n, {})
        lines.append(f"  {n:22s} sent {res.sent.get(n, 0):7d} (errors {res.send_errors.get(n, 0)}) "
                     f"at {res.rates_hz.get(n, 0):7.0f}/s, kernel drops "
                     f"{res.kernel.get(n, {}).get('drops', '-')}, delivered {rec.get(n, 0)}; "
                     f"set: {s.get('bytes', 0)} bytes, oversized {s.get('oversized', 0)}, "
                     f"bad start {s.get('bad_start', 0)}, repaired {s.get('repaired', 0)}")
    lines.append(f"fuzz finished at sim t = {res.fuzz_done_sim_s}; held back {res.held} stream-"
                 f"rounds for full receive queues; tap {res.tap}; replies "
                 f"to the fuzzer {res.replies} datagrams / {res.reply_bytes} bytes")
    lines.append(f"qball-sitl: exit {res.sitl_exit}, {res.sitl_steps} HIL steps, tracebacks "
                 f"{res.tracebacks.get('sitl')}, error lines {len(res.error_lines.get('sitl', []))}"
                 f", 'HIL link lost' {res.hil_link_lost} / restored {res.hil_link_restored}, log "
                 f"{res.log_bytes.get('sitl')} bytes")
    if res.sitl_counters:
        for k, v in res.sitl_counters.items():
            lines.append(f"  {k}: " + " ".join(f"{a}={b}" for a, b in v.items()))
    if res.sitl_signing:
        lines.append("  sim-control signing: " + " ".join(f"{a}={b}" for a, b in
                                                       res.sitl_signing.items()))
    lines.append(f"  HIL latency: {res.hil_latency}")
    lines.append(f"qball-autopilot: exit {res.autopilot_exit} (alive after the flight: "
                 f"{res.autopilot_alive_after_flight}), {res.autopilot_steps} control steps, "
                 f"tracebacks {res.tracebacks.get('autopilot')}, error lines "
                 f"{len(res.error_lines.get('autopilot', []))}, log "
                 f"{res.log_bytes.get('autopilot')} bytes, SYS_STATUS.errors_comm max "
                 f"{res.sys_status_errors_comm_max}")
    if res.autopilot_counters:
        for k, v in res.autopilot_counters.items():
            lines.append(f"  {k}: " + " ".join(f"{a}={b}" for a, b in v.items()))
    if res.autopilot_signing:
        lines.append("  GCS link signing: " + " ".join(f"{a}={b}" for a, b in
                                                     res.autopilot_signing.items()))
    for who, errs in res.error_lines.items():
        for ln in errs[:5]:
            lines.append(f"  {who} ERROR: {ln[:200]}")
    if res.timed_out:
        lines.append(f"TIMEOUT: {res.timed_out}")
    if res.aborted:
        lines.append(f"ABORTED: {res.aborted}")
    if res.metrics:
        keys = [k for k in res.ref_metrics if k.startswith("mean_abs_err_") and "5_35" in k]
        lines.append(f"flight: {res.truth_rows} truth rows, max |position - reference| "
                     f"{res.max_pos_diff_m:.3g} m, worst relative metric difference "
                     f"{res.worst_metric_rel:.3g}")
        for k in keys:
            a, b = res.ref_metrics[k], res.metrics.get(k, math.nan)
            lines.append(f"  {k}: fuzzed {b:.6f} m, reference {a:.6f} m "
                         f"({(b - a) / a * 100:+.4f} %)")
    return "\n".join(lines)


# --- command line --------------------------------------------------------------------------------

def main(argv: list[str] | None = None) -> int:
    ap = ca.OneLineParser(
        prog="python -m gcs_tools.fuzz",
        description="Send seeded hostile datagrams (random, valid, mutated MAVLink) to one UDP "
                    "endpoint of the stack at a bounded rate, or print what would be sent.")
    ap.add_argument("--endpoint", choices=ENDPOINTS, default="autopilot-gcs",
                    help="which endpoint's protocol and obeyed messages to use")
    ap.add_argument("--to", type=ca.host_port, default=None, help="HOST:PORT to send to")
    ap.add_argument("--count", type=ca.nonneg_int, default=100_000)
    ap.add_argument("--seed", type=ca.seed, default=0)
    ap.add_argument("--rate", type=ca.positive_float, default=5000.0, help="datagrams per second at most")
    ap.add_argument("--sysid", type=ca.int_in(1, ca.MAX_INSTANCE + 1), default=1, help="the vehicle's system id (1+instance)")
    ap.add_argument("--signed", action="store_true",
                    help="the endpoint runs MAVLink 2 signing: keep CRC-valid commands in")
    ap.add_argument("--max-len", type=ca.positive_int, default=2000)
    ap.add_argument("--max-wall", type=ca.positive_float, default=600.0, help="give up after this many s")
    args = ap.parse_args(argv)
    prof = endpoint_profile(args.endpoint, args.sysid, signed=args.signed)
    fs = generate(args.count, args.seed, prof, max_len=args.max_len)
    print(" ".join(f"{k}={v}" for k, v in fs.summary().items()))
    if args.to is None:
        return 0
    r = blast(fs.datagrams, args.to, args.rate, max_wall_s=args.max_wall)
    print(f"sent={r['sent']} errors={r['errors']} wall_s={r['wall_s']:.2f} "
          f"rate_hz={r['rate_hz']:.0f} replies={r['replies']}")
    return 0 if r["sent"] + r["errors"] == len(fs) else 1


if __name__ == "__main__":
    sys.exit(main())
