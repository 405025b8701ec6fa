"""Little-endian integers in a MAVLink payload buffer, for the compiled HIL codecs.

MAVLink puts every field little-endian. The codecs' kernels write (and read) the integer fields
of a payload byte by byte here instead of through typed views of the buffer (``buf.view(
np.int32)`` and so on): each view type is one more numba specialisation of ``ndarray.view`` to
compile on a first run (about a tenth of a second each), and the bytes are the same on any host.
Only float32 fields keep a view (their bit pattern needs one).
"""
from __future__ import annotations

from numba import int64, uint8, void

from .jit_inner import inner_njit

__all__ = ["put_le", "get_i64_le"]


@inner_njit(void(uint8[::1], int64, int64, int64))
def put_le(buf, offset, value, nbytes):
    """The low ``nbytes`` bytes of ``value`` (two's complement) at ``buf[offset:]``, least
    significant first: an int16/uint16 (2), int32/uint32 (4) or int64/uint64 (8) field."""
    for k in range(nbytes):
        buf[offset + k] = (value >> (8 * k)) & 0xFF


@inner_njit(int64(uint8[::1], int64))
def get_i64_le(buf, offset):
    """The 8 bytes at ``buf[offset:]`` as a little-endian int64 (a uint64 field above 2**63 - 1
    comes out negative)."""
    v = int64(0)
    for k in range(8):
        v |= int64(buf[offset + k]) << (8 * k)
    return v
