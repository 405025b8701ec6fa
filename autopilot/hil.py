"""HIL link, autopilot side: the only module of the autopilot that speaks to the simulator.

The autopilot sends HEARTBEAT to the SITL (UDP 127.0.0.1:4560+i) until frames arrive; each
HIL step the SITL sends ATT_POS_MOCAP and DEBUG_VECT "PAYLOAD" when a new motion-capture
sample is delivered, HIL_STATE_QUATERNION (truth, for logs) and HIL_SENSOR; the frame is
complete when HIL_SENSOR arrives (the SITL sends it last). The messages of a frame may come in
one UDP datagram or in several (MAVLink over UDP allows both; the SITL sends one datagram per
frame). The autopilot answers each HIL_SENSOR with exactly one HIL_ACTUATOR_CONTROLS whose
``time_usec`` echoes the frame's.

Decoding fills the autopilot's sensor-input array (layout ``I_*`` of
:mod:`autopilot.estimator`, world ENU / body FLU): FRD -> FLU body vectors, NED -> ENU
positions, quaternions via :mod:`qball_common.frames`; the payload marker arrives as its offset
from the vehicle marker in NED.

Per-step codec. The four per-step messages are decoded, and HIL_ACTUATOR_CONTROLS is encoded,
by a fast path on :mod:`struct` with pymavlink's own message layouts (``unpacker``,
``crc_extra``): unsigned MAVLink 2 frames, CRC checked, trimmed payloads zero-extended, the
same values (and, encoding, the same bytes) as pymavlink's ``decode`` / ``pack`` (tested in
``tests/unit/test_hil_codec.py``). Anything else in a datagram (MAVLink 1, signed frames, other
messages, a bad CRC, a truncated frame) goes, from that frame on, through pymavlink's parser as
before. HIL_STATE_QUATERNION is kept as bytes and decoded only when :attr:`HilClient.truth` is
read.

Compiled codec. In front of that fast path, the compiled kernels of :mod:`autopilot.hilframe`
do the same work in one call each: ``decode_frames`` walks the datagram (a ``bytes``) and
applies the frames it takes to :attr:`HilClient.S` and the link state, bit for bit as the
Python code below does (same arithmetic in the same order, same plausibility, monotonic and
new-stream rules, same counters; ``tests/unit/test_hil_decode_kernel.py``), and stops at the
first frame it does not take as it is (the odd frames above, a time_usec beyond int64): the
Python fast path, the reference, goes on from there as before. ``encode_actuators`` writes the
HIL_ACTUATOR_CONTROLS bytes of :class:`Mav2Encoder`, or leaves odd input (non-finite controls,
not a float64 array) to it. The link state (frame time, newest mocap sample, new-stream flag,
last mocap position) lives in the kernels' tables; the attributes of the Python path read and
write it there. pymavlink's layouts are checked against the kernels' at import; when they
differ, only the Python path runs.

Hostile input. The socket is connected to the SITL's address, so the kernel drops datagrams
from anyone else. Values that no sensor can produce never reach the estimator: a HIL_SENSOR
with a NaN/inf or beyond any IMU's range (|a|_1 > ``ACC_L1_MAX_M_S2``, |w|_1 >
``GYRO_L1_MAX_RAD_S``) is a sensor dropout (the frame is answered, its time taken, the previous
readings kept); such a motion-capture pose (non-finite, |p| > ``MOCAP_POS_MAX_M``, quaternion
norm off by 50 %) or payload vector (> ``PAYLOAD_VEC_MAX_M``) is dropped, as a lost sample
would be (the estimator's motion-capture-loss failsafe covers a lasting loss). All are counted
in ``stats["nonfinite"]``.

Late copies. UDP may deliver a re-sent frame behind the next one. ``time_usec`` is therefore
kept monotonic: a HIL_SENSOR older than the newest one taken is not a frame (not answered,
counted in ``stats["stale"]``), and an older ATT_POS_MOCAP / DEBUG_VECT sample or
HIL_STATE_QUATERNION is dropped. The one exception is a restarted simulator, whose clock starts
again at 0: it streams only after it heard our HEARTBEAT, so an older frame that comes after
:meth:`HilClient.send_heartbeat` (which the autopilot calls only when frames stopped) starts a
new stream. A re-sent copy of the current frame (same ``time_usec``) is a frame again, so that
the autopilot can repeat its answer.
"""
from __future__ import annotations

import logging
import math
import socket
import struct
import time

import numpy as np

from qball_common.frames import ned_to_enu, quat_ned_frd_to_enu_flu
from qball_common.mavwire import mavlink, x25crc
from qball_common.spinwait import SpinBudget

from .estimator import (
    I_ACC, I_ALPHA, I_BARO_ALT, I_BETA, I_GYRO, I_MAG, I_MOC_POS, I_MOC_QUAT, I_MOC_T,
    I_PAY_POS, I_PRESS, I_T, I_TEMP, N_INPUT,
)
from . import hilframe as _hf

log = logging.getLogger(__name__)

MAX_DATAGRAM = 65535
_DONTWAIT = socket.MSG_DONTWAIT
_perf_counter = time.perf_counter

# the decoder writes contiguous blocks of the input array: the layout it relies on
assert (I_ACC, I_GYRO, I_MAG, I_PRESS, I_TEMP, I_BARO_ALT) == tuple(
    I_T + k for k in (1, 4, 7, 10, 11, 12))
assert (I_MOC_POS, I_MOC_QUAT) == (I_MOC_T + 1, I_MOC_T + 4)
assert (I_ALPHA, I_BETA) == (I_PAY_POS + 3, I_PAY_POS + 4)
_SENSOR_BLOCK = slice(I_T, I_BARO_ALT + 1)
_MOCAP_BLOCK = slice(I_MOC_T, I_MOC_QUAT + 4)
_PAYLOAD_BLOCK = slice(I_PAY_POS, I_BETA + 1)

#: plausibility limits of the HIL inputs (beyond any sensor of this vehicle class)
ACC_L1_MAX_M_S2 = 500.0  # |ax| + |ay| + |az|: 3 x 16 g is 471
GYRO_L1_MAX_RAD_S = 120.0  # |p| + |q| + |r|: 3 x 2000 deg/s is 105
MOCAP_POS_MAX_M = 1.0e4
PAYLOAD_VEC_MAX_M = 100.0


def _sensor_values_ok(v) -> bool:
    """HIL_SENSOR values (wire order) finite and within the IMU limits."""
    s = v[1] + v[2] + v[3] + v[4] + v[5] + v[6] + v[7] + v[8] + v[9] + v[10] + v[12] + v[13]
    if s - s != 0.0:  # NaN or inf in any of them (an overflowing sum is absurd input too)
        return False
    return (abs(v[1]) + abs(v[2]) + abs(v[3]) <= ACC_L1_MAX_M_S2
            and abs(v[4]) + abs(v[5]) + abs(v[6]) <= GYRO_L1_MAX_RAD_S)


def _mocap_values_ok(v) -> bool:
    """ATT_POS_MOCAP values (time, q[4], x, y, z) finite and plausible."""
    qq = v[1] * v[1] + v[2] * v[2] + v[3] * v[3] + v[4] * v[4]
    pp = v[5] * v[5] + v[6] * v[6] + v[7] * v[7]
    return 0.25 <= qq <= 2.25 and pp <= MOCAP_POS_MAX_M * MOCAP_POS_MAX_M  # False for NaN


# --- MAVLink 2 framing of the per-step messages -------------------------------------------------

_CRC16 = struct.Struct("<H")
_ZEROS = bytes(256)


class Mav2Encoder:
    """Packs one message type as an unsigned MAVLink 2 frame, byte for byte what pymavlink's
    ``msg.pack(mav)`` produces for a MAVLink ``mav`` with this system/component id and
    sequence number (trailing zero bytes of the payload trimmed, at least one kept).
    ``values`` in wire order: the type's ``unpacker`` fields (``ordered_fieldnames``, arrays
    flattened)."""

    __slots__ = ("_pack", "_extra", "_ids", "crc_extra")

    def __init__(self, msg_cls, sysid: int, compid: int):
        self._pack = msg_cls.unpacker.pack
        self.crc_extra = msg_cls.crc_extra
        self._extra = bytes([msg_cls.crc_extra])
        mid = msg_cls.id
        self._ids = bytes([sysid, compid, mid & 0xFF, (mid >> 8) & 0xFF, mid >> 16])

    def encode(self, seq: int, *values) -> bytes:
        p = self._pack(*values).rstrip(b"\x00") or b"\x00"
        body = bytes((len(p), 0, 0, seq)) + self._ids + p  # the header after the magic byte
        return b"\xfd" + body + _CRC16.pack(x25crc(body + self._extra))


_SENSOR = mavlink.MAVLink_hil_sensor_message
_MOCAP = mavlink.MAVLink_att_pos_mocap_message
_DEBUG = mavlink.MAVLink_debug_vect_message
_STATE = mavlink.MAVLink_hil_state_quaternion_message
_ACTUATORS = mavlink.MAVLink_hil_actuator_controls_message
ID_SENSOR, ID_MOCAP, ID_DEBUG, ID_STATE = _SENSOR.id, _MOCAP.id, _DEBUG.id, _STATE.id

#: message id -> (crc_extra as bytes, payload size, unpack) of the fast decoder
_FAST_RX = {cls.id: (bytes([cls.crc_extra]), cls.unpacker.size, cls.unpacker.unpack)
            for cls in (_SENSOR, _MOCAP, _DEBUG, _STATE)}
_ACT_ZERO12 = (0.0,) * 12
_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
_PAYLOAD_NAME = b"PAYLOAD"

_RX_CLASSES = (_SENSOR, _MOCAP, _DEBUG, _STATE)  # the order of hilframe.FORMATS
#: the compiled codec reads and writes pymavlink's layouts of these messages
COMPILED = (tuple(c.unpacker.format for c in _RX_CLASSES) == _hf.FORMATS
            and _ACTUATORS.unpacker.format == _hf.ACT_FORMAT)
_decode_frames = _hf.decode_frames
_encode_actuators = _hf.encode_actuators
_R_OFF = _hf.DR_OFFSET
_R_FRAMES, _R_NONFINITE, _R_STALE = _hf.DR_FRAMES, _hf.DR_NONFINITE, _hf.DR_STALE
_R_CNT, _R_TRUTH = _hf.DR_COUNT_MASK, _hf.DR_TRUTH
_K_FT, _K_HAVE_FT, _K_MOCAP_US, _K_MOCAP_PY, _K_NEW_STREAM = (
    _hf.K_FT, _hf.K_HAVE_FT, _hf.K_MOCAP_US, _hf.K_MOCAP_PY, _hf.K_NEW_STREAM)
_K_TRUTH_A, _K_TRUTH_B, _K_SEQ, _K_MODE = _hf.K_TRUTH_A, _hf.K_TRUTH_B, _hf.K_SEQ, _hf.K_MODE
_F_POS = slice(_hf.F_MOCAP_POS, _hf.F_MOCAP_POS + 3)
_I64_MIN, _I64_MAX = -(1 << 63), (1 << 63) - 1


class HilClient:
    """UDP client of the SITL's HIL endpoint. Non-blocking; :meth:`poll` returns True when a
    complete sensor frame is ready in :attr:`S`.

    :meth:`wait` is :meth:`poll` that first blocks for the next datagram, up to the kernel
    timeout set by :meth:`set_wait_timeout` (a lockstep loop that waits on this socket alone:
    one ``recv`` per frame, no ``select``). Every other call on the socket passes
    ``MSG_DONTWAIT``, so :meth:`poll` and the sends never block in either mode."""

    def __init__(self, sitl_addr: tuple[str, int], sysid: int = 1, compid: int = 1,
                 bind: tuple[str, int] = ("127.0.0.1", 0)):
        self.sitl_addr = sitl_addr
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(bind)
        self.sock.connect(sitl_addr)  # only the SITL's datagrams are received
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        except OSError:  # pragma: no cover - best effort
            pass
        self.sock.setblocking(False)
        self.wait_timeout_s = 0.0  # the kernel timeout of wait(); 0: wait() is poll()
        self.spin = SpinBudget(0.0)  # wait()'s busy-poll before it blocks (off by default)
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        # the compiled codec's tables: constants and the link state (the properties below)
        self._k, self._f = _hf.tables(
            msg_ids=[c.id for c in _RX_CLASSES], crc_extras=[c.crc_extra for c in _RX_CLASSES],
            debug_name=_PAYLOAD_NAME, sysid=sysid, compid=compid, act_id=_ACTUATORS.id,
            act_crc_extra=_ACTUATORS.crc_extra, acc_l1_max=ACC_L1_MAX_M_S2,
            gyro_l1_max=GYRO_L1_MAX_RAD_S, mocap_pos_max=MOCAP_POS_MAX_M,
            payload_vec_max=PAYLOAD_VEC_MAX_M)
        self._ft_py = self._newest_mocap_py = None  # state values beyond the tables
        self._compiled = COMPILED  # False: the Python codec only (the reference)
        self._act_buf = np.zeros(_hf.ACT_BYTES, dtype=np.uint8)
        self._act_view = memoryview(self._act_buf)
        self._u_off = np.zeros(4)
        self.S = np.zeros(N_INPUT)
        self.S[I_MOC_T] = -1.0
        self.frame_time_usec = None
        self.stats = {"frames": 0, "bad": 0, "other": 0, "nonfinite": 0, "stale": 0,
                      "sent": 0, "heartbeats": 0}
        self._newest_mocap_us = -1
        self._new_stream_ok = True  # a HEARTBEAT went out since the last frame was taken
        self._mocap_pos = (0.0, 0.0, 0.0)
        self._truth = None  # the last HIL_STATE_QUATERNION: frame bytes, or the decoded message
        self._ready = False
        self._enc_act = Mav2Encoder(_ACTUATORS, sysid, compid)

    def fileno(self) -> int:
        return self.sock.fileno()

    def set_wait_timeout(self, timeout_s: float) -> None:
        """Let :meth:`wait` block up to ``timeout_s`` (wall clock, > 0; 0: never block) for
        the next datagram: the socket becomes blocking with that kernel receive timeout
        (``SO_RCVTIMEO``); :meth:`poll` and the sends stay non-blocking."""
        if not (timeout_s >= 0.0 and math.isfinite(timeout_s)):
            raise ValueError(f"wait timeout must be a finite number >= 0 s, got {timeout_s!r}")
        if timeout_s == 0.0:
            self.sock.setblocking(False)
        else:
            us = max(1, int(round(timeout_s * 1e6)))
            self.sock.setblocking(True)
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO,
                                 struct.pack("@ll", us // 1_000_000, us % 1_000_000))
        self.wait_timeout_s = float(timeout_s)

    # --- the link state, held in the compiled codec's tables --------------------------------
    @property
    def frame_time_usec(self) -> int | None:
        """time_usec of the newest frame taken (None before the first)."""
        k = self._k
        h = k.item(_K_HAVE_FT)
        if h == 1:
            return k.item(_K_FT)
        return None if h == 0 else self._ft_py

    @frame_time_usec.setter
    def frame_time_usec(self, v) -> None:
        k = self._k
        if v is None:
            k[_K_HAVE_FT] = 0
        elif type(v) is int and _I64_MIN <= v <= _I64_MAX:
            k[_K_FT] = v
            k[_K_HAVE_FT] = 1
        else:  # only the Python codec handles it
            self._ft_py = v
            k[_K_HAVE_FT] = 2

    @property
    def _newest_mocap_us(self):
        return self._newest_mocap_py if self._k.item(_K_MOCAP_PY) else self._k.item(_K_MOCAP_US)

    @_newest_mocap_us.setter
    def _newest_mocap_us(self, v) -> None:
        if type(v) is int and _I64_MIN <= v <= _I64_MAX:
            self._k[_K_MOCAP_US] = v
            self._k[_K_MOCAP_PY] = 0
        else:
            self._newest_mocap_py = v
            self._k[_K_MOCAP_PY] = 1

    @property
    def _new_stream_ok(self) -> bool:
        """A HEARTBEAT went out since the last frame was taken."""
        return self._k.item(_K_NEW_STREAM) != 0

    @_new_stream_ok.setter
    def _new_stream_ok(self, v) -> None:
        self._k[_K_NEW_STREAM] = 1 if v else 0

    @property
    def _mocap_pos(self) -> tuple:
        return tuple(self._f[_F_POS].tolist())

    @_mocap_pos.setter
    def _mocap_pos(self, v) -> None:
        self._f[_F_POS] = v

    @property
    def truth(self):
        """The last HIL_STATE_QUATERNION (a pymavlink message; None before the first one)."""
        t = self._truth
        if isinstance(t, bytes):
            t = self._truth = self.mav.decode(bytearray(t))
        return t

    def _send(self, msg) -> None:
        self._send_buf(msg.pack(self.mav))

    def _send_buf(self, buf: bytes) -> None:
        self.mav.seq = (self.mav.seq + 1) % 256
        try:
            self.sock.send(buf, _DONTWAIT)
            self.stats["sent"] += 1
        except OSError as exc:  # SITL not there (yet): keep going, it is UDP
            log.debug("HIL send failed: %s", exc)

    def send_heartbeat(self) -> None:
        self._new_stream_ok = True  # whatever streams after this may be a restarted SITL
        self._send(mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC, 0, 0,
            mavlink.MAV_STATE_ACTIVE, 3))

    def actuators_frame(self, u, armed: bool) -> bytes:
        """The HIL_ACTUATOR_CONTROLS answering the current frame with the next sequence number
        (lockstep: controls[0..3] = u1..u4, zero when disarmed; flags = lockstep)."""
        seq = self.mav.seq
        if self._compiled and type(seq) is int and 0 <= seq <= 255:
            k = self._k
            k[_K_SEQ] = seq
            if armed:
                k[_K_MODE] = _ARMED
                n = -1
                if type(u) is np.ndarray:
                    try:
                        n = _encode_actuators(self._act_buf, u, k)
                    except TypeError:  # not a 1-d float64 array: Python's rules
                        pass
            else:
                k[_K_MODE] = 0
                n = _encode_actuators(self._act_buf, self._u_off, k)
            if n > 0:
                return self._act_view[:n].tobytes()
        return self._actuators_frame_py(u, armed)

    def _actuators_frame_py(self, u, armed) -> bytes:
        """:meth:`actuators_frame` in Python (the reference; odd input)."""
        if armed:
            c = u.tolist() if type(u) is np.ndarray else u
            c0, c1, c2, c3 = float(c[0]), float(c[1]), float(c[2]), float(c[3])
            mode = _ARMED
        else:
            c0 = c1 = c2 = c3 = 0.0
            mode = 0
        return self._enc_act.encode(self.mav.seq, self.frame_time_usec or 0, 1,
                                    c0, c1, c2, c3, *_ACT_ZERO12, mode)

    def send_actuators(self, u: np.ndarray, armed: bool) -> None:
        """Answer the current frame (lockstep): controls[0..3] = u1..u4, zero when disarmed."""
        self._send_buf(self.actuators_frame(u, armed))

    def poll(self) -> bool:
        """Read every pending datagram; True if a new HIL_SENSOR completed a frame."""
        recv = self.sock.recv
        while True:
            try:
                data = recv(MAX_DATAGRAM, _DONTWAIT)
            except (BlockingIOError, InterruptedError):
                return False
            except OSError:  # ICMP port unreachable surfaces here on Linux
                return False
            if self._take(data):
                # a frame is complete: leave later datagrams for the next poll so that frames
                # are answered one by one
                return True

    def wait(self) -> bool:
        """Block up to :attr:`wait_timeout_s` for the next datagram, then as :meth:`poll`:
        True if a new HIL_SENSOR completed a frame (False after the timeout). When
        :attr:`spin` says so, the socket is first polled for up to its budget
        (:mod:`qball_common.spinwait`)."""
        recv = self.sock.recv
        spin = self.spin
        if spin.take():
            end = _perf_counter() + spin.budget_s
            while True:
                try:
                    data = recv(MAX_DATAGRAM, _DONTWAIT)
                except BlockingIOError:
                    if _perf_counter() < end:
                        continue
                    spin.miss()
                    break
                except OSError:  # ICMP port unreachable
                    return False
                spin.hit()
                return self._take(data) or self.poll()
        try:
            data = recv(MAX_DATAGRAM)  # non-blocking unless set_wait_timeout
        except OSError:  # the timeout (EAGAIN), or ICMP port unreachable
            return False
        return self._take(data) or self.poll()

    def _take(self, data: bytes) -> bool:
        """One datagram through the decoder; True if it completed a frame."""
        try:
            return self._on_datagram(data)
        except Exception as exc:  # a decoder bug on odd input must not stop the autopilot
            log.debug("HIL datagram dropped: %r", exc)
            self.stats["bad"] += 1
            self._reset_parser()
            return False

    def _on_datagram(self, data: bytes) -> bool:
        """Handle one datagram; True if it completed a frame."""
        if not self._compiled or type(data) is not bytes:
            return self._on_datagram_py(data, 0, False)
        try:
            r = _decode_frames(data, self.S, self._k, self._f)
        except TypeError:  # S is not a float64 array any more: Python's rules
            return self._on_datagram_py(data, 0, False)
        i = r & _R_OFF
        got = False
        if r > _R_OFF:  # something taken: its counts and the truth
            stats = self.stats
            c = (r >> _R_FRAMES) & _R_CNT
            if c:
                stats["frames"] += c
                got = True
            c = (r >> _R_NONFINITE) & _R_CNT
            if c:
                stats["nonfinite"] += c
            c = (r >> _R_STALE) & _R_CNT
            if c:
                stats["stale"] += c
            if r & _R_TRUTH:
                k = self._k
                self._truth = data[k.item(_K_TRUTH_A):k.item(_K_TRUTH_B)]
        if i == len(data):
            return got
        return self._on_datagram_py(data, i, got)

    def _on_datagram_py(self, data: bytes, i: int, got: bool) -> bool:
        """:meth:`_on_datagram` in Python from offset ``i`` on (the reference; ``got``: a
        frame was completed before ``i``)."""
        n = len(data)
        fast = _FAST_RX
        while n - i >= 12 and data[i] == 253 and not data[i + 2]:
            end = i + 12 + data[i + 1]
            mid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
            spec = fast.get(mid)
            if spec is None or end > n:
                break
            extra, size, unpack = spec
            if x25crc(data[i + 1:end - 2] + extra) != data[end - 2] | (data[end - 1] << 8):
                break  # pymavlink counts it and resynchronises
            p = data[i + 10:end - 2]
            plen = end - 12 - i
            if plen < size:
                p += _ZEROS[:size - plen]
            elif plen > size:
                p = p[:size]
            if mid == ID_SENSOR:
                if self._on_sensor(unpack(p)):
                    got = True
            elif mid == ID_STATE:
                if self._fresh(unpack(p)[0]):
                    self._truth = data[i:end]
            elif mid == ID_MOCAP:
                self._on_mocap(unpack(p))
            else:
                self._on_debug(unpack(p))
            i = end
        if i < n:
            try:
                msgs = self.mav.parse_buffer(data[i:] if i else data) or []
            except mavlink.MAVError:
                self.stats["bad"] += 1
                self._reset_parser()
                return got
            if self.mav.buf_len() > 0:  # a truncated frame: datagrams never continue each other
                self.stats["bad"] += 1
                self._reset_parser()
            for m in msgs:
                if self._handle(m):
                    got = True
        return got

    def _reset_parser(self) -> None:
        seq = self.mav.seq
        self.mav = mavlink.MAVLink(None, srcSystem=self.mav.srcSystem,
                                   srcComponent=self.mav.srcComponent)
        self.mav.robust_parsing = True
        self.mav.seq = seq

    # --- applying the decoded values (wire order of each message) ---------------------------
    def _fresh(self, t_us: int) -> bool:
        """Not older than the newest frame taken (or a new stream may start)."""
        f = self.frame_time_usec
        return f is None or t_us >= f or self._new_stream_ok

    def _on_sensor(self, v) -> bool:
        """Take a HIL_SENSOR; False when it is a late copy of an older frame (not a frame)."""
        t_us = v[0]
        if not self._fresh(t_us):
            self.stats["stale"] += 1
            return False
        if self.frame_time_usec is not None and t_us < self.frame_time_usec:
            self._newest_mocap_us = -1  # a new stream (restarted SITL): its own clock
        self._new_stream_ok = False
        if _sensor_values_ok(v):
            # I_T, I_ACC (FRD -> FLU), I_GYRO, I_MAG, I_PRESS, I_TEMP, I_BARO_ALT
            self.S[_SENSOR_BLOCK] = (t_us * 1e-6, v[1], -v[2], -v[3], v[4], -v[5], -v[6], v[7],
                                     -v[8], -v[9], v[10], v[13], v[12])
        else:  # a dropout: the frame's time, the last good readings
            self.S[I_T] = t_us * 1e-6
            self.stats["nonfinite"] += 1
        self.frame_time_usec = t_us
        self.stats["frames"] += 1
        return True

    def _sample_fresh(self, t_us: int) -> bool:
        """A motion-capture sample (or its payload vector) not older than the newest one."""
        if t_us >= self._newest_mocap_us or self._new_stream_ok:
            return True
        self.stats["stale"] += 1
        return False

    def _on_mocap(self, v) -> None:
        if not _mocap_values_ok(v):
            self.stats["nonfinite"] += 1
            return
        if not self._sample_fresh(v[0]):
            return
        self._newest_mocap_us = v[0]
        pos = ned_to_enu((v[5], v[6], v[7]))
        self._mocap_pos = pos
        q = quat_ned_frd_to_enu_flu((v[1], v[2], v[3], v[4]))
        self.S[_MOCAP_BLOCK] = (v[0] * 1e-6, pos[0], pos[1], pos[2], q[0], q[1], q[2], q[3])

    def _on_debug(self, v) -> None:
        if v[4].rstrip(b"\x00") != _PAYLOAD_NAME or not self._sample_fresh(v[0]):
            return
        dx, dy, dz = ned_to_enu((v[1], v[2], v[3]))
        p = self._mocap_pos
        dist = math.sqrt(dx * dx + dy * dy + dz * dz)
        if not dist <= PAYLOAD_VEC_MAX_M:  # also NaN
            self.stats["nonfinite"] += 1
            return
        if dist > 1e-9:
            alpha = math.atan2(dy, -dz)
            beta = math.asin(max(-1.0, min(1.0, dx / dist)))
        else:
            alpha = beta = 0.0
        self.S[_PAYLOAD_BLOCK] = (p[0] + dx, p[1] + dy, p[2] + dz, alpha, beta)

    def _handle(self, m) -> bool:
        """A message from pymavlink's parser (the path for everything but the fast frames)."""
        t = m.get_type()
        if t == "HIL_SENSOR":
            return self._on_sensor((m.time_usec, m.xacc, m.yacc, m.zacc, m.xgyro, m.ygyro,
                                    m.zgyro, m.xmag, m.ymag, m.zmag, m.abs_pressure,
                                    m.diff_pressure, m.pressure_alt, m.temperature,
                                    m.fields_updated, m.id))
        if t == "ATT_POS_MOCAP":
            self._on_mocap((m.time_usec, *m.q, m.x, m.y, m.z))
            return False
        if t == "DEBUG_VECT":
            name = m.name.encode("utf-8", "replace") if isinstance(m.name, str) else m.name
            self._on_debug((m.time_usec, m.x, m.y, m.z, name))
            return False
        if t == "HIL_STATE_QUATERNION":
            if self._fresh(m.time_usec):
                self._truth = m
            return False
        if t == "HEARTBEAT":  # the SITL holds its clock: the link is alive, sim time stands
            self.stats["heartbeats"] += 1
            return False
        if t == "BAD_DATA":
            self.stats["bad"] += 1
            return False
        self.stats["other"] += 1
        return False

    def close(self) -> None:
        self.sock.close()
