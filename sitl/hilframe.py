"""The HIL frame datagram, compiled: state and sensor arrays in, MAVLink 2 bytes out.

One call of :func:`encode_frame` per HIL step writes the whole frame that
:class:`sitl.bridge.SitlBridge` sends (module doc of :mod:`sitl.bridge`): HIL_STATE_QUATERNION
(every ``state_every`` steps), ATT_POS_MOCAP and DEBUG_VECT "PAYLOAD" when a new motion-capture
sample was delivered, HIL_SENSOR last, each an unsigned MAVLink 2 frame (trailing zero bytes of
the payload trimmed, at least one kept; X.25 checksum with the message's crc_extra), into a
preallocated ``uint8`` buffer, and returns its length. Python then only slices the buffer.

The bytes are the ones the Python encoder (``sitl.hilframe_builder.HilFrameBuilder``'s
``build_reference`` with its ``_Encoder``) produces, bit for bit: the same arithmetic in the same order (world ENU /
body FLU -> NED / FRD as :mod:`qball_common.frames` converts, the geodetic closed form of
:class:`qball_common.geodesy.LocalGeodetic` with CPython's correctly rounded ``math.hypot`` reproduced),
float32 rounding of the ``float`` fields, round-half-even for the integer fields (Python's
``round``), the int16 saturation at +-32767 and the airspeed saturation at 65535
(``tests/unit/test_sitl_frame_codec.py``). Where the Python encoder would fail or would pack a
non-finite float (NaN or infinite inputs, a float beyond float32, an integer outside its field)
the kernel writes nothing, leaves the frame state alone and returns -1: the builder then runs
the Python encoder, which behaves as it always did.

pymavlink is not imported here (it stays in :mod:`sitl.mavwire`): the frame builder passes the
message ids, crc_extra bytes, system/component ids, FIELDS_UPDATED and the DEBUG_VECT name in the
integer table (``FI_*``; both tables are laid out in :mod:`sitl.layout`), and checks that
pymavlink's payload formats are :data:`FORMATS`, the layouts this kernel writes. The float
table (``FF_*``) holds the geodetic origin, the unit scales and the mocap covariance, and the
time of the last mocap sample sent; the integer table also holds the sequence number and the
HIL_STATE_QUATERNION countdown. Kernels are compiled by numba with ``cache=True`` (cache
directory keyed by :mod:`qball_common.jit_cache`).
"""
from __future__ import annotations

import math

import numpy as np
from numba import boolean, float32, float64, int64, njit, uint8

from qball_common.jit_inner import ERROR_MODEL, inner_njit
from qball_common.mavwire import x25_accumulate_jit as _crc_byte  # the checksum, compiled
from qball_common.wirebytes import put_le as _put_le  # the integer fields, little-endian

from .layout import (
    FF_A, FF_A2, FF_B, FF_B2, FF_COV, FF_E, FF_E2, FF_IAS, FF_LAST_MOCAP_T, FF_MG, FF_R, FF_X0,
    FI_COMPID, FI_COUNTDOWN, FI_EXTRA, FI_FIELDS, FI_ID, FI_NAME, FI_SEQ, FI_STATE_EVERY,
    FI_SYSID, N_FF, N_FI,
    A_ACCEL, A_WIND, S_ACC, S_BARO_ALT, S_GYRO, S_MAG, S_MOC_POS, S_MOC_QUAT, S_MOC_T, S_PAY_POS,
    S_PRESS, S_T, S_TEMP, X_OMEGA, X_POS, X_QUAT, X_VEL,
)

__all__ = ["FORMATS", "FRAME_BYTES", "frame_tables", "encode_frame", "enu_to_geodetic",
           "hypot"]

#: pymavlink payload formats (``msg_cls.unpacker.format``) this kernel writes, in frame order
FORMATS = ("<Q4ffffiiihhhHHhhh",  # HIL_STATE_QUATERNION, 64 bytes
           "<Q4ffff21f",  # ATT_POS_MOCAP, 120 bytes
           "<Qfff10s",  # DEBUG_VECT, 30 bytes
           "<QfffffffffffffIB")  # HIL_SENSOR, 65 bytes
_LEN_STATE, _LEN_MOCAP, _LEN_DEBUG, _LEN_SENSOR = 64, 120, 30, 65
#: the largest frame: 4 messages of 12 bytes framing each plus their payloads (327), rounded up
FRAME_BYTES = 512

_SQRT_HALF = math.sqrt(0.5)  # qball_common.frames' quaternion conversion factor
_RAD2DEG = math.degrees(1.0)  # math.degrees(x) = x * (180 / pi)
_DBL_MIN = 2.2250738585072014e-308
_SPLIT = 134217729.0  # 2^27 + 1, Veltkamp's splitting constant
# Explicit signatures of the helpers that the encoder calls with constant arguments (field
# index, payload length, message number): without one numba compiles a specialisation per
# literal, 13 of _f32 and 4 of _emit, which is most of this module's compile time.
_EMIT_SIG = int64(uint8[::1], int64, uint8[::1], int64, int64, int64[::1], int64)
_F32_SIG = boolean(float32[::1], int64, float64)


def frame_tables(*, sysid: int, compid: int, state_every: int, geo, ias_scale: float,
                 mg_per_m_s2: float, mocap_cov, fields_updated: int, debug_name: bytes,
                 msg_ids, crc_extras) -> tuple[np.ndarray, np.ndarray]:
    """The (float, integer) tables of :func:`encode_frame`, frame state reset (sequence 0, a
    HIL_STATE_QUATERNION in the first frame, no mocap sample sent). ``geo`` is the bridge's
    :class:`qball_common.geodesy.LocalGeodetic`; ``msg_ids`` and ``crc_extras`` in frame order
    (HIL_STATE_QUATERNION, ATT_POS_MOCAP, DEBUG_VECT, HIL_SENSOR)."""
    F = np.zeros(N_FF)
    x0, r, a, b, e2 = geo.kernel_constants()
    F[FF_X0:FF_X0 + 3] = x0
    F[FF_R:FF_R + 9] = r
    F[FF_A], F[FF_B], F[FF_E2] = a, b, e2
    F[FF_E] = math.sqrt(e2)
    F[FF_A2], F[FF_B2] = a ** 2, b ** 2
    F[FF_IAS] = ias_scale
    F[FF_MG] = mg_per_m_s2
    if len(mocap_cov) != 21:
        raise ValueError(f"mocap_cov must have 21 entries, got {len(mocap_cov)}")
    F[FF_COV:FF_COV + 21] = mocap_cov
    F[FF_LAST_MOCAP_T] = -1.0
    I = np.zeros(N_FI, dtype=np.int64)
    I[FI_SYSID], I[FI_COMPID] = sysid, compid
    I[FI_STATE_EVERY] = state_every
    I[FI_FIELDS] = fields_updated
    I[FI_ID:FI_ID + 4] = msg_ids
    I[FI_EXTRA:FI_EXTRA + 4] = crc_extras
    if len(debug_name) > 10:
        raise ValueError(f"DEBUG_VECT name is at most 10 bytes, got {debug_name!r}")
    I[FI_NAME:FI_NAME + len(debug_name)] = list(debug_name)
    I[FI_SEQ] = 0
    I[FI_COUNTDOWN] = 0
    return F, I


# --- CPython's math.hypot -----------------------------------------------------------------------

@inner_njit
def _two_prod(a, b):
    """a * b = p + e exactly (Dekker's product with Veltkamp's split; no overflow here)."""
    p = a * b
    c = _SPLIT * a
    ah = c - (c - a)
    al = a - ah
    c = _SPLIT * b
    bh = c - (c - b)
    bl = b - bh
    e = ((ah * bh - p) + ah * bl + al * bh) + al * bl
    return p, e


@inner_njit
def _norm2(x, y, mx):
    """CPython's ``vector_norm`` for two finite non-negative numbers, ``mx`` their maximum
    (> 0, normal): the correctly rounded sqrt(x^2 + y^2) of ``math.hypot``."""
    e = math.frexp(mx)[1]
    scale = math.ldexp(1.0, -e)
    csum = 1.0
    frac1 = 0.0
    frac2 = 0.0
    v = x * scale
    hi, lo = _two_prod(v, v)
    s = csum + hi
    frac2 += (csum - s) + hi
    csum = s
    frac1 += lo
    v = y * scale
    hi, lo = _two_prod(v, v)
    s = csum + hi
    frac2 += (csum - s) + hi
    csum = s
    frac1 += lo
    h = math.sqrt(csum - 1.0 + (frac1 + frac2))
    hi, lo = _two_prod(-h, h)
    s = csum + hi
    frac2 += (csum - s) + hi
    csum = s
    frac1 += lo
    d = csum - 1.0 + (frac1 + frac2)
    h += d / (2.0 * h)
    return h / scale


@njit(cache=True, no_cfunc_wrapper=True, error_model=ERROR_MODEL)
def hypot(x, y):
    """``math.hypot(x, y)`` of CPython >= 3.10 (correctly rounded; libm's may differ by an
    ulp), for use inside kernels that must reproduce Python arithmetic exactly."""
    x = abs(x)
    y = abs(y)
    mx = 0.0
    if x > mx:
        mx = x
    if y > mx:
        mx = y
    if math.isinf(mx):
        return mx
    if math.isnan(x) or math.isnan(y):
        return math.nan
    if mx == 0.0:
        return mx
    if math.frexp(mx)[1] < -1023:  # subnormal: scale up first, as CPython does
        return _DBL_MIN * _norm2(x / _DBL_MIN, y / _DBL_MIN, mx / _DBL_MIN)
    return _norm2(x, y, mx)


@njit(cache=True, no_cfunc_wrapper=True, error_model=ERROR_MODEL)
def enu_to_geodetic(F, east_m, north_m, up_m):
    """:meth:`qball_common.geodesy.LocalGeodetic.enu_to_geodetic`, operation for operation:
    (east, north, up) m -> (lat_deg, lon_deg, alt_m)."""
    x = F[FF_X0] + F[FF_R] * east_m + F[FF_R + 1] * north_m + F[FF_R + 2] * up_m
    y = F[FF_X0 + 1] + F[FF_R + 3] * east_m + F[FF_R + 4] * north_m + F[FF_R + 5] * up_m
    z = F[FF_X0 + 2] + F[FF_R + 6] * east_m + F[FF_R + 7] * north_m + F[FF_R + 8] * up_m
    a = F[FF_A]
    b = F[FF_B]
    e2 = F[FF_E2]
    E = F[FF_E]
    r2 = x * x + y * y + z * z
    u = math.sqrt(0.5 * (r2 - e2) + 0.5 * hypot(r2 - e2, 2.0 * E * z))
    hxy = hypot(x, y)
    huE = hypot(u, E)
    if u < 1e-3 or hxy < 1e-3:
        beta = 0.0 if abs(z) < 1e-9 else math.copysign(math.pi / 2, z)
    else:
        beta = math.atan(huE / u * z / hxy)
        beta += ((b * u - a * huE + e2) * math.sin(beta)) / (
            a * huE / math.cos(beta) - e2 * math.cos(beta))
    lat = math.atan(a / b * math.tan(beta))
    lon = math.atan2(y, x)
    cos_beta = math.cos(beta)
    alt = hypot(z - b * math.sin(beta), hxy - a * cos_beta)
    inside = x * x / F[FF_A2] + y * y / F[FF_A2] + z * z / F[FF_B2] < 1.0
    if inside:
        alt = -alt
    return lat * _RAD2DEG, lon * _RAD2DEG, alt


# --- MAVLink 2 framing --------------------------------------------------------------------------

@inner_njit(_EMIT_SIG)
def _emit(buf, o, pay, plen, seq, I, k):
    """Frame the payload ``pay[:plen]`` as message ``k`` (frame order) at ``buf[o:]``: MAVLink 2
    header, the payload with its trailing zeros trimmed (one byte kept), checksum. Returns the
    offset after it."""
    n = plen
    while n > 1 and pay[n - 1] == 0:
        n -= 1
    mid = I[FI_ID + k]
    buf[o] = 253
    buf[o + 1] = n
    buf[o + 2] = 0
    buf[o + 3] = 0
    buf[o + 4] = seq
    buf[o + 5] = I[FI_SYSID]
    buf[o + 6] = I[FI_COMPID]
    buf[o + 7] = mid & 0xFF
    buf[o + 8] = (mid >> 8) & 0xFF
    buf[o + 9] = (mid >> 16) & 0xFF
    for i in range(n):
        buf[o + 10 + i] = pay[i]
    crc = 0xFFFF
    for i in range(o + 1, o + 10 + n):
        crc = _crc_byte(crc, np.int64(buf[i]))
    crc = _crc_byte(crc, I[FI_EXTRA + k])
    buf[o + 10 + n] = crc & 0xFF
    buf[o + 11 + n] = crc >> 8
    return o + 12 + n


@njit(_F32_SIG, cache=True, no_cfunc_wrapper=True, error_model=ERROR_MODEL)
def _f32(f4, i, v):
    """Store float32(v) at f4[i]; False when Python would fail or pack a non-finite value."""
    if not math.isfinite(v):
        return False
    y = np.float32(v)
    if not np.isfinite(y):  # beyond float32: struct.pack('f') raises
        return False
    f4[i] = y
    return True


@inner_njit
def _round_i(v, lo, hi):
    """Python's round(v) (half to even) when it is an integer in [lo, hi]; else the flag."""
    if not np.isfinite(v):
        return 0, False
    r = np.rint(v)
    if r < lo or r > hi:
        return 0, False
    return np.int64(r), True


@inner_njit
def _sat_i16(v):
    """round(v) saturated to +-32767 (the bridge's int16 fields); flag False for NaN/inf."""
    if not np.isfinite(v):
        return 0, False
    r = np.rint(v)
    if r > 32767.0:
        return 32767, True
    if r < -32767.0:
        return -32767, True
    return np.int64(r), True


@njit(cache=True, no_cfunc_wrapper=True, error_model=ERROR_MODEL)
def encode_frame(X, aux, s, F, I, buf):
    """Write the frame of the sensor array ``s`` (and the truth ``X``, ``aux``) into ``buf``.
    Returns (length in bytes, HIL_SENSOR time_usec); (-1, 0) when a value cannot be packed
    (nothing written to the tables: the caller falls back to the Python encoder)."""
    pay = np.empty(128, dtype=np.uint8)
    f4 = pay.view(np.float32)  # the float32 fields; the integers go in byte by byte (put_le)
    ok = True
    seq = I[FI_SEQ]
    countdown = I[FI_COUNTDOWN] - 1
    last_mt = F[FF_LAST_MOCAP_T]
    t_us, good = _round_i(s[S_T] * 1e6, 0.0, 9.2e18)
    if not good:
        return -1, 0
    o = 0

    # --- HIL_STATE_QUATERNION ---
    if countdown <= 0:
        countdown = I[FI_STATE_EVERY]
        qw = X[X_QUAT]
        qx = X[X_QUAT + 1]
        qy = X[X_QUAT + 2]
        qz = X[X_QUAT + 3]
        _put_le(pay, 0, t_us, 8)
        ok &= _f32(f4, 2, (qw + qz) * _SQRT_HALF)
        ok &= _f32(f4, 3, (qx + qy) * _SQRT_HALF)
        ok &= _f32(f4, 4, (qx - qy) * _SQRT_HALF)
        ok &= _f32(f4, 5, (qw - qz) * _SQRT_HALF)
        ok &= _f32(f4, 6, X[X_OMEGA])
        ok &= _f32(f4, 7, -X[X_OMEGA + 1])
        ok &= _f32(f4, 8, -X[X_OMEGA + 2])
        lat, lon, alt = enu_to_geodetic(F, X[X_POS], X[X_POS + 1], X[X_POS + 2])
        v, good = _round_i(lat * 1e7, -2147483648.0, 2147483647.0)
        ok &= good
        _put_le(pay, 36, v, 4)
        v, good = _round_i(lon * 1e7, -2147483648.0, 2147483647.0)
        ok &= good
        _put_le(pay, 40, v, 4)
        v, good = _round_i(alt * 1000.0, -2147483648.0, 2147483647.0)
        ok &= good
        _put_le(pay, 44, v, 4)
        ax = X[X_VEL] - aux[A_WIND]
        ay = X[X_VEL + 1] - aux[A_WIND + 1]
        az = X[X_VEL + 2] - aux[A_WIND + 2]
        tas = math.sqrt(ax * ax + ay * ay + az * az) * 100.0
        # qball_common.frames.rotate_world_to_body(q, aux[A_ACCEL:]), then FLU -> FRD
        w, x, y, z = qw, qx, qy, qz
        vx = aux[A_ACCEL]
        vy = aux[A_ACCEL + 1]
        vz = aux[A_ACCEL + 2]
        r0 = ((1.0 - 2.0 * (y * y + z * z)) * vx + 2.0 * (x * y + w * z) * vy
              + 2.0 * (x * z - w * y) * vz)
        r1 = (2.0 * (x * y - w * z) * vx + (1.0 - 2.0 * (x * x + z * z)) * vy
              + 2.0 * (y * z + w * x) * vz)
        r2 = (2.0 * (x * z + w * y) * vx + 2.0 * (y * z - w * x) * vy
              + (1.0 - 2.0 * (x * x + y * y)) * vz)
        k = F[FF_MG]
        v, good = _sat_i16(X[X_VEL + 1] * 100.0)
        ok &= good
        _put_le(pay, 48, v, 2)
        v, good = _sat_i16(X[X_VEL] * 100.0)
        ok &= good
        _put_le(pay, 50, v, 2)
        v, good = _sat_i16(-X[X_VEL + 2] * 100.0)
        ok &= good
        _put_le(pay, 52, v, 2)
        ias = tas * F[FF_IAS]
        if ias < 65535.0:
            v, good = _round_i(ias, 0.0, 65535.0)
            ok &= good
            _put_le(pay, 54, v, 2)
        else:
            _put_le(pay, 54, 65535, 2)
        if tas < 65535.0:
            v, good = _round_i(tas, 0.0, 65535.0)
            ok &= good
            _put_le(pay, 56, v, 2)
        else:
            _put_le(pay, 56, 65535, 2)
        v, good = _sat_i16(r0 * k)
        ok &= good
        _put_le(pay, 58, v, 2)
        v, good = _sat_i16(-r1 * k)
        ok &= good
        _put_le(pay, 60, v, 2)
        v, good = _sat_i16(-r2 * k)
        ok &= good
        _put_le(pay, 62, v, 2)
        if not ok:
            return -1, 0
        o = _emit(buf, o, pay, _LEN_STATE, seq, I, 0)
        seq = (seq + 1) & 0xFF

    # --- ATT_POS_MOCAP + DEBUG_VECT "PAYLOAD", on a new mocap sample ---
    mt = s[S_MOC_T]
    if mt >= 0.0 and mt != last_mt:
        last_mt = mt
        m_us, good = _round_i(mt * 1e6, 0.0, 9.2e18)
        ok &= good
        _put_le(pay, 0, m_us, 8)
        mw = s[S_MOC_QUAT]
        mx = s[S_MOC_QUAT + 1]
        my = s[S_MOC_QUAT + 2]
        mz = s[S_MOC_QUAT + 3]
        ok &= _f32(f4, 2, (mw + mz) * _SQRT_HALF)
        ok &= _f32(f4, 3, (mx + my) * _SQRT_HALF)
        ok &= _f32(f4, 4, (mx - my) * _SQRT_HALF)
        ok &= _f32(f4, 5, (mw - mz) * _SQRT_HALF)
        ok &= _f32(f4, 6, s[S_MOC_POS + 1])
        ok &= _f32(f4, 7, s[S_MOC_POS])
        ok &= _f32(f4, 8, -s[S_MOC_POS + 2])
        for i in range(21):
            ok &= _f32(f4, 9 + i, F[FF_COV + i])
        if not ok:
            return -1, 0
        o = _emit(buf, o, pay, _LEN_MOCAP, seq, I, 1)
        seq = (seq + 1) & 0xFF
        _put_le(pay, 0, m_us, 8)
        ok &= _f32(f4, 2, s[S_PAY_POS + 1] - s[S_MOC_POS + 1])
        ok &= _f32(f4, 3, s[S_PAY_POS] - s[S_MOC_POS])
        ok &= _f32(f4, 4, -(s[S_PAY_POS + 2] - s[S_MOC_POS + 2]))
        for i in range(10):
            pay[20 + i] = I[FI_NAME + i]
        if not ok:
            return -1, 0
        o = _emit(buf, o, pay, _LEN_DEBUG, seq, I, 2)
        seq = (seq + 1) & 0xFF

    # --- HIL_SENSOR ---
    _put_le(pay, 0, t_us, 8)
    ok &= _f32(f4, 2, s[S_ACC])
    ok &= _f32(f4, 3, -s[S_ACC + 1])
    ok &= _f32(f4, 4, -s[S_ACC + 2])
    ok &= _f32(f4, 5, s[S_GYRO])
    ok &= _f32(f4, 6, -s[S_GYRO + 1])
    ok &= _f32(f4, 7, -s[S_GYRO + 2])
    ok &= _f32(f4, 8, s[S_MAG])
    ok &= _f32(f4, 9, -s[S_MAG + 1])
    ok &= _f32(f4, 10, -s[S_MAG + 2])
    ok &= _f32(f4, 11, s[S_PRESS])
    f4[12] = 0.0  # diff_pressure
    ok &= _f32(f4, 13, s[S_BARO_ALT])
    ok &= _f32(f4, 14, s[S_TEMP])
    _put_le(pay, 60, I[FI_FIELDS], 4)
    pay[64] = 0  # id
    if not ok:
        return -1, 0
    o = _emit(buf, o, pay, _LEN_SENSOR, seq, I, 3)
    I[FI_SEQ] = (seq + 1) & 0xFF
    I[FI_COUNTDOWN] = countdown
    F[FF_LAST_MOCAP_T] = last_mt
    return o, t_us
