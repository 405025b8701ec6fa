"""The HIL link's per-step codec, compiled: datagram bytes in, sensor-input array out, and the
HIL_ACTUATOR_CONTROLS answer.

:func:`decode_frames` is the fast path of :meth:`autopilot.hil.HilClient._on_datagram`: it walks
the unsigned MAVLink 2 frames of one datagram (HIL_SENSOR, ATT_POS_MOCAP, DEBUG_VECT,
HIL_STATE_QUATERNION), checks each one's X.25 checksum with its crc_extra, zero-extends trimmed
payloads and applies them to the input array ``S`` and the link state exactly as the Python
decoder of :mod:`autopilot.hil` does: the same arithmetic in the same order (FRD -> FLU,
NED -> ENU, the quaternion conversion of :mod:`qball_common.frames`, the payload angles with the
same libm ``atan2`` / ``asin``), the same plausibility rules and the same monotonic-time and
new-stream rules, so that ``S`` is bit for bit what the Python decoder writes
(``tests/unit/test_hil_decode_kernel.py``). It stops at the first frame it does not take as it
is (not one of the four messages, MAVLink 1, signed, a bad checksum, truncated, a time_usec
beyond int64, or link state held by Python beyond int64) with nothing of that frame applied,
and returns its offset: the Python decoder goes on from there, as it always did.

:func:`encode_actuators` writes the HIL_ACTUATOR_CONTROLS frame of ``Mav2Encoder.encode`` (the
bytes of pymavlink's ``pack``) into a buffer; -1 where Python would fail or pack a non-finite
float (the caller then runs the Python encoder).

pymavlink is not imported here (it stays in :mod:`autopilot.hil`): the client passes the
message ids, crc_extra bytes, system/component ids and the DEBUG_VECT name in the constant
part of the integer table (``K_*``), the plausibility limits in the float table (``F_*``), and
checks that pymavlink's payload formats are :data:`FORMATS`, the layouts these kernels read and
write. The tables also hold the link state (``K_FT`` ... ``K_NEW_STREAM``, ``F_MOCAP_POS``),
which the client exposes as its attributes so that both paths share it. Kernels are compiled by
numba with ``cache=True`` (cache directory keyed by :mod:`qball_common.jit_cache`), for the
argument types given (other types raise ``TypeError`` at the call: the caller falls back).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, types

from qball_common.jit_inner import ERROR_MODEL, inner_njit
from qball_common.mavwire import x25_accumulate_jit as _crc_byte  # the checksum, compiled
from qball_common.wirebytes import get_i64_le as _get_i64_le, put_le as _put_le

from .layout import (
    F_ACC_L1, F_GYRO_L1, F_MOCAP_POS, F_PAY, F_POS2, I_ACC, I_ALPHA, I_BARO_ALT, I_BETA, I_GYRO,
    I_MAG, I_MOC_POS, I_MOC_QUAT, I_MOC_T, I_PAY_POS, I_PRESS, I_T, I_TEMP, K_ACT_EXTRA,
    K_ACT_ID, K_COMPID, K_EXTRA, K_FT, K_HAVE_FT, K_ID, K_MOCAP_PY, K_MOCAP_US, K_MODE, K_NAME,
    K_NEW_STREAM, K_SEQ, K_SYSID, K_TRUTH_A, K_TRUTH_B, N_F, N_INPUT, N_K,
)

__all__ = ["FORMATS", "ACT_FORMAT", "ACT_BYTES", "tables", "decode_frames", "encode_actuators",
           "unpack_result"]

#: pymavlink payload formats (``msg_cls.unpacker.format``) the decoder reads: HIL_SENSOR,
#: ATT_POS_MOCAP, DEBUG_VECT, HIL_STATE_QUATERNION
FORMATS = ("<QfffffffffffffIB", "<Q4ffff21f", "<Qfff10s", "<Q4ffffiiihhhHHhhh")
#: HIL_ACTUATOR_CONTROLS, the encoder's layout (time_usec, flags, controls[16], mode)
ACT_FORMAT = "<QQ16fB"
_LEN_ACT = 81
ACT_BYTES = 128  # the encoder's output buffer (12 bytes of framing + 81 of payload)
# payload bytes the decoder reads of each message (the fields it uses)
_NEED_SENSOR, _NEED_MOCAP, _NEED_DEBUG, _NEED_STATE = 60, 36, 30, 8

# --- result of decode_frames ------------------------------------------------------------------
_OFF_BITS = 17  # offset where decoding stopped (a datagram is at most 65535 bytes)
_CNT_BITS = 13  # frames, nonfinite and stale counts
_CNT_MASK = (1 << _CNT_BITS) - 1
_MAX_N = (1 << _OFF_BITS) - 1
DR_OFFSET = _MAX_N  # mask of the offset
DR_FRAMES, DR_NONFINITE, DR_STALE = (_OFF_BITS, _OFF_BITS + _CNT_BITS,
                                  _OFF_BITS + 2 * _CNT_BITS)  # shifts of the counts
DR_COUNT_MASK = _CNT_MASK
DR_TRUTH = 1 << (_OFF_BITS + 3 * _CNT_BITS)  # a HIL_STATE_QUATERNION was taken: K_TRUTH_A/B

_SQRT_HALF = math.sqrt(0.5)  # qball_common.frames' quaternion conversion factor


def tables(*, msg_ids, crc_extras, debug_name: bytes, sysid: int, compid: int, act_id: int,
           act_crc_extra: int, acc_l1_max: float, gyro_l1_max: float, mocap_pos_max: float,
           payload_vec_max: float) -> tuple[np.ndarray, np.ndarray]:
    """The (integer, float) tables of the kernels, link state reset (no frame, no mocap sample,
    a new stream allowed). ``msg_ids`` and ``crc_extras`` in the order of :data:`FORMATS`."""
    K = np.zeros(N_K, dtype=np.int64)
    K[K_FT], K[K_HAVE_FT] = 0, 0
    K[K_MOCAP_US], K[K_MOCAP_PY] = -1, 0
    K[K_NEW_STREAM] = 1
    K[K_TRUTH_A] = K[K_TRUTH_B] = 0
    K[K_ID:K_ID + 4] = msg_ids
    K[K_EXTRA:K_EXTRA + 4] = crc_extras
    if len(debug_name) > 10:
        raise ValueError(f"DEBUG_VECT name is at most 10 bytes, got {debug_name!r}")
    K[K_NAME:K_NAME + len(debug_name)] = list(debug_name)
    K[K_SYSID], K[K_COMPID] = sysid, compid
    K[K_ACT_ID], K[K_ACT_EXTRA] = act_id, act_crc_extra
    F = np.zeros(N_F)
    F[F_ACC_L1], F[F_GYRO_L1] = acc_l1_max, gyro_l1_max
    F[F_POS2] = mocap_pos_max * mocap_pos_max
    F[F_PAY] = payload_vec_max
    return K, F


def unpack_result(r: int) -> tuple[int, int, int, int, bool]:
    """(offset, frames, nonfinite, stale, truth taken) of a :func:`decode_frames` result."""
    return (r & _MAX_N, (r >> _OFF_BITS) & _CNT_MASK, (r >> (_OFF_BITS + _CNT_BITS)) & _CNT_MASK,
            (r >> (_OFF_BITS + 2 * _CNT_BITS)) & _CNT_MASK, bool(r & DR_TRUTH))


@inner_njit
def _result(i, frames, nonfinite, stale, truth):
    return (i | (frames << _OFF_BITS) | (nonfinite << (_OFF_BITS + _CNT_BITS))
            | (stale << (_OFF_BITS + 2 * _CNT_BITS)) | truth)


_DECODE_SIG = types.int64(types.Bytes(types.uint8, 1, "C", readonly=True),
                          types.float64[::1], types.int64[::1], types.float64[::1])


@njit(_DECODE_SIG, cache=True, no_cfunc_wrapper=True, error_model=ERROR_MODEL)
def decode_frames(data, S, K, F):
    """Apply the frames of ``data`` from its start to ``S`` and the link state in ``K``, ``F``
    until the first one that is not taken here; returns that offset (``len(data)`` when all
    were taken) with the counts of frames, sensor dropouts / implausible samples (nonfinite)
    and late copies (stale) of the frames taken, and :data:`DR_TRUTH` (see
    :func:`unpack_result`)."""
    n = len(data)
    if (n > _MAX_N or S.shape[0] < N_INPUT or K.shape[0] < N_K or F.shape[0] < N_F
            or K[K_HAVE_FT] > 1 or K[K_MOCAP_PY] != 0):
        return 0
    pay = np.zeros(64, dtype=np.uint8)
    f4 = pay.view(np.float32)  # the float32 fields; time_usec is read byte by byte (get_i64_le)
    id_sensor = K[K_ID]
    id_mocap = K[K_ID + 1]
    id_debug = K[K_ID + 2]
    id_state = K[K_ID + 3]
    frames = 0
    nonfinite = 0
    stale = 0
    truth = 0
    i = 0
    while n - i >= 12 and data[i] == 253 and data[i + 2] == 0:
        plen = np.int64(data[i + 1])
        end = i + 12 + plen
        mid = np.int64(data[i + 7]) | (np.int64(data[i + 8]) << 8) | (np.int64(data[i + 9]) << 16)
        if mid == id_sensor:
            k = 0
            need = _NEED_SENSOR
        elif mid == id_mocap:
            k = 1
            need = _NEED_MOCAP
        elif mid == id_debug:
            k = 2
            need = _NEED_DEBUG
        elif mid == id_state:
            k = 3
            need = _NEED_STATE
        else:
            break
        if end > n:
            break
        crc = 0xFFFF
        for j in range(i + 1, end - 2):
            crc = _crc_byte(crc, np.int64(data[j]))
        crc = _crc_byte(crc, K[K_EXTRA + k])
        if crc != np.int64(data[end - 2]) | (np.int64(data[end - 1]) << 8):
            break
        m = plen if plen < need else need
        for j in range(m):
            pay[j] = data[i + 10 + j]
        for j in range(m, need):
            pay[j] = 0
        t = _get_i64_le(pay, 0)
        if t < 0:  # beyond int64 (time_usec is unsigned): Python's integers take it
            break
        have = K[K_HAVE_FT]
        f = K[K_FT]
        new_ok = K[K_NEW_STREAM] != 0
        if k == 0:  # HIL_SENSOR
            if not (have == 0 or t >= f or new_ok):
                stale += 1  # a late copy of an older frame: not a frame
                i = end
                continue
            if have == 1 and t < f:
                K[K_MOCAP_US] = -1  # a new stream (restarted SITL): its own clock
            K[K_NEW_STREAM] = 0
            v1 = np.float64(f4[2])
            v2 = np.float64(f4[3])
            v3 = np.float64(f4[4])
            v4 = np.float64(f4[5])
            v5 = np.float64(f4[6])
            v6 = np.float64(f4[7])
            v7 = np.float64(f4[8])
            v8 = np.float64(f4[9])
            v9 = np.float64(f4[10])
            v10 = np.float64(f4[11])
            v12 = np.float64(f4[13])
            v13 = np.float64(f4[14])
            s = v1 + v2 + v3 + v4 + v5 + v6 + v7 + v8 + v9 + v10 + v12 + v13
            ok = False
            if not (s - s != 0.0):
                ok = (abs(v1) + abs(v2) + abs(v3) <= F[F_ACC_L1]
                      and abs(v4) + abs(v5) + abs(v6) <= F[F_GYRO_L1])
            if ok:
                S[I_T] = t * 1e-6
                S[I_ACC + 0] = v1
                S[I_ACC + 1] = -v2
                S[I_ACC + 2] = -v3
                S[I_GYRO + 0] = v4
                S[I_GYRO + 1] = -v5
                S[I_GYRO + 2] = -v6
                S[I_MAG + 0] = v7
                S[I_MAG + 1] = -v8
                S[I_MAG + 2] = -v9
                S[I_PRESS] = v10
                S[I_TEMP] = v13
                S[I_BARO_ALT] = v12
            else:  # a dropout: the frame's time, the last good readings
                S[I_T] = t * 1e-6
                nonfinite += 1
            K[K_FT] = t
            K[K_HAVE_FT] = 1
            frames += 1
        elif k == 3:  # HIL_STATE_QUATERNION: kept as bytes
            if have == 0 or t >= f or new_ok:
                K[K_TRUTH_A] = i
                K[K_TRUTH_B] = end
                truth = DR_TRUTH
        elif k == 1:  # ATT_POS_MOCAP
            v1 = np.float64(f4[2])
            v2 = np.float64(f4[3])
            v3 = np.float64(f4[4])
            v4 = np.float64(f4[5])
            v5 = np.float64(f4[6])
            v6 = np.float64(f4[7])
            v7 = np.float64(f4[8])
            qq = v1 * v1 + v2 * v2 + v3 * v3 + v4 * v4
            pp = v5 * v5 + v6 * v6 + v7 * v7
            if not (0.25 <= qq and qq <= 2.25 and pp <= F[F_POS2]):
                nonfinite += 1
            elif not (t >= K[K_MOCAP_US] or new_ok):
                stale += 1
            else:
                K[K_MOCAP_US] = t
                p0 = v6
                p1 = v5
                p2 = -v7
                F[F_MOCAP_POS] = p0
                F[F_MOCAP_POS + 1] = p1
                F[F_MOCAP_POS + 2] = p2
                w = (v1 + v4) * _SQRT_HALF
                x = (v2 + v3) * _SQRT_HALF
                y = (v2 - v3) * _SQRT_HALF
                z = (v1 - v4) * _SQRT_HALF
                if w < 0.0:
                    w, x, y, z = -w, -x, -y, -z
                S[I_MOC_T] = t * 1e-6
                S[I_MOC_POS + 0] = p0
                S[I_MOC_POS + 1] = p1
                S[I_MOC_POS + 2] = p2
                S[I_MOC_QUAT + 0] = w
                S[I_MOC_QUAT + 1] = x
                S[I_MOC_QUAT + 2] = y
                S[I_MOC_QUAT + 3] = z
        else:  # DEBUG_VECT: the payload marker's offset from the vehicle marker, NED
            named = True
            for j in range(10):
                if np.int64(pay[20 + j]) != K[K_NAME + j]:
                    named = False
            if named:
                if not (t >= K[K_MOCAP_US] or new_ok):
                    stale += 1
                else:
                    dx = np.float64(f4[3])
                    dy = np.float64(f4[2])
                    dz = -np.float64(f4[4])
                    dist = math.sqrt(dx * dx + dy * dy + dz * dz)
                    if not dist <= F[F_PAY]:  # also NaN
                        nonfinite += 1
                    else:
                        if dist > 1e-9:
                            alpha = math.atan2(dy, -dz)
                            r = dx / dist
                            lo = 1.0  # min(1.0, r), max(-1.0, .) as Python's builtins pick
                            if r < lo:
                                lo = r
                            c = -1.0
                            if lo > c:
                                c = lo
                            beta = math.asin(c)
                        else:
                            alpha = 0.0
                            beta = 0.0
                        S[I_PAY_POS] = F[F_MOCAP_POS] + dx
                        S[I_PAY_POS + 1] = F[F_MOCAP_POS + 1] + dy
                        S[I_PAY_POS + 2] = F[F_MOCAP_POS + 2] + dz
                        S[I_ALPHA] = alpha
                        S[I_BETA] = beta
        i = end
    return _result(i, frames, nonfinite, stale, truth)


@inner_njit
def _f32_ok(v):
    """float32(v) packs as struct does and is finite (else the Python encoder decides)."""
    return math.isfinite(v) and np.isfinite(np.float32(v))


_ENCODE_SIG = types.int64(types.uint8[::1], types.float64[:], types.int64[::1])


@njit(_ENCODE_SIG, cache=True, no_cfunc_wrapper=True, error_model=ERROR_MODEL)
def encode_actuators(buf, u, K):
    """The HIL_ACTUATOR_CONTROLS answering the current frame (time_usec = K_FT, 0 without a
    frame; flags = 1, lockstep) with sequence number K_SEQ and mode K_MODE: controls[0..3] =
    u[0..3] when armed (K_MODE != 0), else zero. Writes the frame into ``buf`` and returns its
    length; -1 when the Python encoder must do it (odd state, a non-finite or non-float32
    control, a short ``u``)."""
    have = K[K_HAVE_FT]
    t = K[K_FT] if have == 1 else 0
    seq = K[K_SEQ]
    mode = K[K_MODE]
    if (have > 1 or t < 0 or seq < 0 or seq > 255 or mode < 0 or mode > 255
            or buf.shape[0] < ACT_BYTES):
        return -1
    pay = np.zeros(88, dtype=np.uint8)
    f4 = pay.view(np.float32)  # the float32 fields; the integers go in byte by byte (put_le)
    _put_le(pay, 0, t, 8)
    _put_le(pay, 8, 1, 8)
    if mode != 0:
        if u.shape[0] < 4:
            return -1
        for j in range(4):
            if not _f32_ok(u[j]):
                return -1
            f4[4 + j] = np.float32(u[j])
    pay[80] = mode
    n = _LEN_ACT
    while n > 1 and pay[n - 1] == 0:
        n -= 1
    mid = K[K_ACT_ID]
    buf[0] = 253
    buf[1] = n
    buf[2] = 0
    buf[3] = 0
    buf[4] = seq
    buf[5] = K[K_SYSID]
    buf[6] = K[K_COMPID]
    buf[7] = mid & 0xFF
    buf[8] = (mid >> 8) & 0xFF
    buf[9] = (mid >> 16) & 0xFF
    for j in range(n):
        buf[10 + j] = pay[j]
    crc = 0xFFFF
    for j in range(1, 10 + n):
        crc = _crc_byte(crc, np.int64(buf[j]))
    crc = _crc_byte(crc, K[K_ACT_EXTRA])
    buf[10 + n] = crc & 0xFF
    buf[11 + n] = crc >> 8
    return 12 + n
