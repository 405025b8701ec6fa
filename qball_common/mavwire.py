"""The MAVLink wire helpers: the MAVLink 2 dialect set up once, the X.25 checksum with the
messages' ``crc_extra``, and float32 rounding. The one home of each, for every package.

* :data:`mavlink`: pymavlink's generated MAVLink 2 ``common`` dialect. pymavlink's global
  switch ``MAVLINK20`` (only ``mavutil`` reads it) is set here, before the first pymavlink
  import, so that any ``mavutil`` connection in the process speaks MAVLink 2 as well; import
  this module (or :data:`mavlink` from it) instead of setting the variable.
* :func:`x25crc`: MAVLink's checksum (CRC-16/MCRF4XX: X.25 polynomial, reflected, init 0xFFFF)
  of ``data``, pymavlink's ``x25crc(data).crc``: the C implementation pymavlink itself uses when
  ``fastcrc`` is installed, else :func:`x25crc_portable` (standard library only).
  :func:`frame_crc` is the checksum of a frame: the bytes after the magic byte, then the
  message's ``crc_extra``.
* :func:`x25_accumulate`: one byte into the running checksum, in plain integer arithmetic that
  numba compiles; the compiled kernels (the HIL frame codecs) call :data:`x25_accumulate_jit`,
  built on first use (numba is imported only then).
* :func:`f32`: a float rounded to float32 and back, what a MAVLink ``float`` field carries.
* :func:`statustext_chunks`, :func:`statustext_messages`: a text cut into STATUSTEXT's
  50-character chunks (MAVLink 2 ``id`` / ``chunk_seq``), and the messages that carry it.
"""
from __future__ import annotations

import binascii
import math
import os
import struct

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

__all__ = ["mavlink", "x25crc", "x25crc_portable", "frame_crc", "x25_accumulate", "f32",
           "f32_decimal",
           "X25_INIT", "STATUSTEXT_LEN", "statustext_chunks", "statustext_messages"]

#: the characters of one STATUSTEXT's ``text``
STATUSTEXT_LEN = 50

#: the checksum's initial value
X25_INIT = 0xFFFF

try:  # the C implementation pymavlink itself uses when it is installed
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx
except ImportError:  # pragma: no cover - depends on the environment
    _mcrf4xx = None

_BITREV = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))


def x25crc_portable(data) -> int:
    """MAVLink's checksum with the standard library only: a reflected CRC is the bit-reversed
    plain CRC (``binascii.crc_hqx``, same polynomial) of the bit-reversed bytes."""
    c = binascii.crc_hqx(bytes(data).translate(_BITREV), X25_INIT)
    return (_BITREV[c & 0xFF] << 8) | _BITREV[c >> 8]


#: ``x25crc(data) -> int``: the MAVLink checksum of ``data`` (C when available)
x25crc = _mcrf4xx if _mcrf4xx is not None else x25crc_portable


def frame_crc(after_magic: bytes, crc_extra: int) -> int:
    """The checksum a frame ends with: of its bytes after the magic byte (header and payload)
    followed by the message type's ``crc_extra``."""
    return x25crc(bytes(after_magic) + bytes((crc_extra,)))


def x25_accumulate(crc: int, b: int) -> int:
    """The running checksum ``crc`` after the byte ``b`` (start from :data:`X25_INIT`)."""
    tmp = (b ^ (crc & 0xFF)) & 0xFF
    tmp = (tmp ^ (tmp << 4)) & 0xFF
    return ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF


_F32 = struct.Struct("<f")


def f32(v: float) -> float:
    """``v`` rounded to float32 (nearest, as a MAVLink ``float`` field carries it)."""
    return _F32.unpack(_F32.pack(float(v)))[0]


def f32_decimal(v: float) -> float:
    """The number a received ``float`` field stands for: the shortest decimal that rounds to
    the same float32 (0.01 arrives as 0.009999999776; this gives 0.01 back, so a value a
    user typed at a range's limit is taken). Not finite: ``v`` as it is."""
    v = float(v)
    if not math.isfinite(v):
        return v
    x = f32(v)
    for digits in range(1, 10):  # 9 significant digits always round-trip a float32
        d = float(f"{x:.{digits}g}")
        if f32(d) == x:
            return d
    return x


_jit = None


def __getattr__(name: str):
    # x25_accumulate_jit: compiled on first use, so that importing the wire helpers does not
    # import numba (the ground station does not need it)
    global _jit
    if name == "x25_accumulate_jit":
        if _jit is None:
            from numba import int64

            from .jit_inner import inner_njit

            # one signature: a literal first byte (X25_INIT) would make a second specialisation
            _jit = inner_njit(int64(int64, int64))(x25_accumulate)
        return _jit
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def statustext_messages(severity: int, text: str, text_id: int) -> tuple[list, int]:
    """The STATUSTEXT messages that carry ``text``, and the ``id`` to pass next time: one
    message with id 0 when it fits, else its chunks (:func:`statustext_chunks`) under the next
    id after ``text_id`` (1..65535, wrapping), ``chunk_seq`` 0, 1, ..."""
    chunks = statustext_chunks(text)
    if len(chunks) == 1:
        return [mavlink.MAVLink_statustext_message(severity, chunks[0])], text_id
    text_id = text_id % 0xFFFF + 1
    return [mavlink.MAVLink_statustext_message(severity, chunk, text_id, seq)
            for seq, chunk in enumerate(chunks)], text_id


def statustext_chunks(text: str) -> list[bytes]:
    """``text`` (ASCII, others replaced) as the texts of STATUSTEXTs: one when it fits in
    :data:`STATUSTEXT_LEN` characters, else the chunks in order (sent with one ``id`` and
    ``chunk_seq`` 0, 1, ...; a text whose length is a multiple of 50 ends with an empty chunk,
    so that a receiver knows it is complete)."""
    raw = text.encode("ascii", errors="replace")
    if len(raw) <= STATUSTEXT_LEN:
        return [raw]
    chunks = [raw[i:i + STATUSTEXT_LEN] for i in range(0, len(raw), STATUSTEXT_LEN)]
    if len(chunks[-1]) == STATUSTEXT_LEN:
        chunks.append(b"")
    return chunks
