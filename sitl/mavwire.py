"""The simulator's own MAVLink wire: the id numbers of its endpoints, a fast MAVLink 2 framer
for the per-step messages, the split of a datagram into frames and their decoding with the
counting of what is dropped. The dialect and the checksum come from their home,
:mod:`qball_common.mavwire`; the ports from :mod:`qball_common.ports`. No sockets and no
simulator here.

Malformed, wrong-CRC and unknown datagrams are counted (:attr:`sitl.bridge.SitlBridge.counters`)
and dropped. Encoding and decoding of the per-step messages use a fast path that produces the
same bytes as pymavlink's ``pack()`` (tested); everything else goes through pymavlink.
"""
from __future__ import annotations

import struct

from .linkstats import LinkCounters


# the dialect and the checksum have one home each in qball_common
from qball_common.mavwire import mavlink, x25crc as _x25crc  # noqa: E402

__all__ = ["mavlink", "SIM_COMPONENT_ID", "FIELDS_UPDATED", "PAYLOAD_DEBUG_NAME", "G0_M_S2",
           "decode_datagram"]

SIM_COMPONENT_ID = mavlink.MAV_COMP_ID_USER1
FIELDS_UPDATED = 0x7 | 0x38 | 0x1C0 | 0x1A00  # accel, gyro, mag, abs pressure + alt + temp
PAYLOAD_DEBUG_NAME = b"PAYLOAD"
G0_M_S2 = 9.80665  # the "G" of MAVLink's mG unit

_HDR = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")

# --- fast MAVLink 2 framing for the per-step messages ------------------------------------------

class _Encoder:
    """Packs one message type as unsigned MAVLink 2 frames, byte for byte what pymavlink's
    ``msg.pack(mav)`` produces; ``values`` in wire order (pymavlink's ``ordered_fieldnames``,
    arrays flattened)."""

    __slots__ = ("_payload", "_extra", "_id_lo", "_id_hi", "_sysid", "_compid")

    def __init__(self, msg_cls, sysid: int, compid: int):
        self._payload = msg_cls.unpacker.pack
        self._extra = bytes([msg_cls.crc_extra])
        self._id_lo = msg_cls.id & 0xFFFF
        self._id_hi = msg_cls.id >> 16
        self._sysid = sysid
        self._compid = compid

    def encode(self, seq: int, *values) -> bytes:
        p = self._payload(*values).rstrip(b"\x00") or b"\x00"  # MAVLink 2 trims trailing zeros
        body = _HDR.pack(253, len(p), 0, 0, seq, self._sysid, self._compid,
                         self._id_lo, self._id_hi) + p
        return body + _CRC.pack(_x25crc(body[1:] + self._extra))


_ACT = mavlink.MAVLink_hil_actuator_controls_message
_ACT_ID = _ACT.id
_ACT_SIZE = _ACT.unpacker.size
_ACT_UNPACK = _ACT.unpacker.unpack
_ACT_EXTRA = bytes([_ACT.crc_extra])


def _frames_of(data: bytes):
    """Split a datagram into MAVLink frames. Returns (frames, malformed) where malformed is
    True when bytes were left that are not a complete frame."""
    out = []
    i, n = 0, len(data)
    while i < n:
        magic = data[i]
        if magic == 253:
            if n - i < 12:
                return out, True
            if data[i + 2] & ~mavlink.MAVLINK_IFLAG_SIGNED:
                return out, True
            size = 12 + data[i + 1] + (13 if data[i + 2] & mavlink.MAVLINK_IFLAG_SIGNED else 0)
        elif magic == 254:
            if n - i < 8:
                return out, True
            size = 8 + data[i + 1]
        else:
            return out, True
        if i + size > n:
            return out, True
        out.append(data[i:i + size])
        i += size
    return out, False



def decode_datagram(mav, data: bytes, c: LinkCounters) -> list:
    """The valid messages of one datagram, decoded by ``mav`` (its signing rules apply); what
    is dropped is counted in ``c``."""
    frames_, malformed = _frames_of(data)
    if malformed:
        c.malformed += 1
    out = []
    for f in frames_:
        try:
            msg = mav.decode(bytearray(f))
        except mavlink.MAVError as exc:
            reason = str(exc)
            if "CRC" in reason:
                c.bad_crc += 1
            elif "signature" in reason:
                c.unauthenticated += 1
            else:
                c.malformed += 1
            continue
        except Exception:  # pymavlink may raise others on odd payloads
            c.malformed += 1
            continue
        if msg.get_msgId() < 0:  # MAVLink_unknown / bad data
            c.unknown_msgid += 1
            continue
        c.messages += 1
        out.append(msg)
    return out
