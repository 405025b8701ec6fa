"""MAVLink parameter values on the wire, for both ends of the parameter protocol.

PARAM_VALUE and PARAM_SET carry every value in a float field. An integer parameter
(``param_type`` an integer MAV_PARAM_TYPE) is either

* **bytewise** (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE, PX4's way): the float field holds
  the integer's bytes (3 travels as the float whose bits are 0x00000003, 4.2e-45); or
* **C-cast** (PARAM_ENCODE_C_CAST, ArduPilot's way): the float field holds the number (3.0).

QGC, MAVSDK and MAVProxy read a PX4 autopilot's integers bytewise; MAVProxy reads any other
autopilot's C-cast. :func:`decode_int` reads either: for the small integers a parameter holds,
a bytewise value is never a whole float (it is a denormal) and a C-cast value always is.
"""
from __future__ import annotations

import math
import struct

__all__ = ["INT_FORMATS", "decode_int", "encode_int", "encode_int_bytewise"]

#: MAV_PARAM_TYPE of the integer types -> their little-endian struct format
INT_FORMATS = {1: "<B", 2: "<b", 3: "<H", 4: "<h", 5: "<I", 6: "<i"}


def decode_int(value: float, param_type: int) -> float | None:
    """The number an integer-typed parameter value stands for, C-cast or bytewise (module
    doc); None when ``param_type`` is not an integer type."""
    fmt = INT_FORMATS.get(param_type)
    if fmt is None:
        return None
    if math.isfinite(value) and value == int(value):
        return float(value)  # C-cast
    raw = struct.pack("<f", value)
    return float(struct.unpack(fmt, raw[:struct.calcsize(fmt)])[0])


def encode_int_bytewise(value: int) -> float:
    """The float field of an INT32 parameter ``value``, bytewise."""
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def encode_int(value: int, param_type: int, bytewise: bool) -> float:
    """The float field of integer ``value`` of type ``param_type`` (an integer MAV_PARAM_TYPE),
    bytewise (its bytes, the rest zero) or C-cast (the number). ValueError when the value does
    not fit the type, or bytewise when its bytes are a signalling NaN (which a float may turn
    into another number)."""
    fmt = INT_FORMATS[param_type]
    try:
        raw = struct.pack(fmt, int(value))
    except struct.error:
        raise ValueError(f"{value} does not fit a MAV_PARAM_TYPE {param_type} parameter") from None
    if not bytewise:
        return float(int(value))
    bits = struct.unpack("<I", raw.ljust(4, b"\x00"))[0]
    if bits & 0x7F800000 == 0x7F800000 and not bits & 0x00400000 and bits & 0x003FFFFF:
        # a signalling NaN: a float (Python's, the C library's) may quiet it on the way, which
        # sets a bit and so sends another integer
        raise ValueError(f"{value} cannot travel bytewise in a float field (its bytes are a "
                         f"signalling NaN)")
    return struct.unpack("<f", raw.ljust(4, b"\x00"))[0]
