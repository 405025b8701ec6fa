"""MAVLink wire frames for the fuzzer: the checksum (:data:`x25crc`), every message type's
payload layout of the common dialect (:data:`TYPES`), and MAVLink 1 / 2 framing
(:func:`frame_v1`, :func:`frame_v2`) of arbitrary (also wrong) payloads.
"""
from __future__ import annotations

import math
import re
import struct
from dataclasses import dataclass
from typing import Callable

from qball_common.mavwire import mavlink
from qball_common.mavwire import x25crc as _x25crc

__all__ = ["TYPES", "frame_v1", "frame_v2", "MsgType", "x25crc"]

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
