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

__all__ = ["INT_FORMATS", "PARAM_ERROR_TYPE_MISMATCH", "PARAM_ERROR_TYPE_UNSUPPORTED",
           "decode_int", "encode_int", "encode_int_bytewise", "type_error_code"]

#: MAV_PARAM_TYPE of the integer types -> their little-endian struct format
INT_FORMATS = {1: "<B", 2: "<b", 3: "<H", 4: "<h", 5: "<I", 6: "<i"}

#: MAV_PARAM_ERROR codes of common.xml that pymavlink's enum may not have yet: a
#: ``param_type`` that is no type a parameter of ours is stored in (REAL64, 0, ...), and one
#: that is, but not the parameter's
PARAM_ERROR_TYPE_UNSUPPORTED = 6
PARAM_ERROR_TYPE_MISMATCH = 7
#: the ``param_type`` values a parameter of ours can be set in: the integers UINT8 (1) to
#: INT64 (8) and REAL32 (9), not REAL64 (10)
_STORED_TYPES = frozenset(range(1, 10))


def type_error_code(param_type: int) -> int:
    """The PARAM_ERROR code for a PARAM_SET whose ``param_type`` its parameter does not take:
    TYPE_MISMATCH for a type parameters are stored in, TYPE_UNSUPPORTED for any other."""
    return (PARAM_ERROR_TYPE_MISMATCH if param_type in _STORED_TYPES
            else PARAM_ERROR_TYPE_UNSUPPORTED)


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
