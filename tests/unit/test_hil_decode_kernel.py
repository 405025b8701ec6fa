"""The compiled HIL codec (:mod:`autopilot.hilframe`) behaves exactly as the Python codec of
:mod:`autopilot.hil` it stands in front of.

Two clients see the same datagrams: one with the compiled codec, one with the Python codec only
(``_compiled = False``, the reference). After every datagram their return values, sensor-input
arrays (bit for bit), counters, link state and truth must be equal: on thousands of random
frames (random, non-finite, out-of-range and boundary values, trimmed and over-long payloads,
late copies, re-sent frames, restarted streams with and without a HEARTBEAT, times beyond
int64, odd frames of every kind among them) and on the cases of ``test_hil_codec.py`` and
``test_autopilot_guards.py``. The HIL_ACTUATOR_CONTROLS encoder likewise, bytes and exceptions.
"""
from __future__ import annotations

import math
import random
import struct

import numpy as np
import pytest

from qball_common.mavwire import mavlink  # noqa: E402

from autopilot import hil, hilframe  # noqa: E402
from autopilot.hil import HilClient  # noqa: E402

SENSOR = mavlink.MAVLink_hil_sensor_message
MOCAP = mavlink.MAVLink_att_pos_mocap_message
DEBUG = mavlink.MAVLink_debug_vect_message
STATE = mavlink.MAVLink_hil_state_quaternion_message
NAN, INF = math.nan, math.inf


def test_the_kernels_read_pymavlinks_layouts():
    assert hil.COMPILED


@pytest.fixture
def pair(monkeypatch):
    """(compiled client, reference client, record of what the kernel took)."""
    took = {"calls": 0, "bytes": 0, "frames": 0, "nonfinite": 0, "stale": 0, "truth": 0,
            "whole": 0}
    kernel = hil._decode_frames

    def recording(data, S, K, F):
        r = kernel(data, S, K, F)
        i, frames, nonfinite, stale, truth = hilframe.unpack_result(r)
        took["calls"] += 1
        took["bytes"] += i
        took["frames"] += frames
        took["nonfinite"] += nonfinite
        took["stale"] += stale
        took["truth"] += truth
        took["whole"] += i == len(data)
        return r
    monkeypatch.setattr(hil, "_decode_frames", recording)
    fast, ref = HilClient(("127.0.0.1", 9)), HilClient(("127.0.0.1", 9))
    ref._compiled = False
    yield fast, ref, took
    fast.close()
    ref.close()


def _truth_key(t):
    if t is None or isinstance(t, bytes):
        return t
    return ("msg", t.get_msgbuf())


def _same(fast: HilClient, ref: HilClient, where="") -> None:
    assert fast.S.tobytes() == ref.S.tobytes(), where
    assert fast.stats == ref.stats, where
    assert fast.frame_time_usec == ref.frame_time_usec, where
    assert type(fast.frame_time_usec) is type(ref.frame_time_usec), where
    assert fast._newest_mocap_us == ref._newest_mocap_us, where
    assert fast._new_stream_ok == ref._new_stream_ok, where
    assert fast._mocap_pos == ref._mocap_pos, where
    assert _truth_key(fast._truth) == _truth_key(ref._truth), where


def _feed(fast: HilClient, ref: HilClient, data, where="") -> bool:
    """One datagram to both, as HilClient.poll hands it over (exceptions counted as bad)."""
    out = []
    for c in (fast, ref):
        try:
            out.append(c._on_datagram(data))
        except Exception as exc:  # what poll does with it
            out.append(type(exc))
            c.stats["bad"] += 1
            c._reset_parser()
    assert out[0] == out[1], where
    _same(fast, ref, where)
    return out[0]


# --- frames built by hand: any payload length, flags, checksum ---------------------------------

def _frame(cls, values, *, seq=0, trim=True, plen=None, incompat=0, compat=0, crc_delta=0,
           sysid=1, compid=25) -> bytes:
    payload = cls.unpacker.pack(*values)
    if trim:
        payload = payload.rstrip(b"\x00") or b"\x00"
    if plen is not None:
        payload = (payload + bytes(255))[:plen]
    mid = cls.id
    hdr = bytes([253, len(payload), incompat, compat, seq, sysid, compid, mid & 0xFF,
                 (mid >> 8) & 0xFF, mid >> 16])
    crc = (mavlink.x25crc(hdr[1:] + payload + bytes([cls.crc_extra])).crc + crc_delta) & 0xFFFF
    return hdr + payload + crc.to_bytes(2, "little")


def _f32(x: float) -> float:
    """x as float32 (what the wire carries), keeping non-finite values."""
    if not math.isfinite(x):
        return x
    return struct.unpack("<f", struct.pack("<f", max(-3.4e38, min(3.4e38, x))))[0]


class Gen:
    def __init__(self, seed: int):
        self.rng = random.Random(seed)
        self.t = 4000
        self.seq = 0

    def f(self, scale=20.0) -> float:
        r = self.rng.random()
        if r < 0.97:
            return self.rng.uniform(-scale, scale)
        return self.rng.choice([NAN, INF, -INF, 0.0, -0.0, 3.0e38, -3.0e38, 1e-40, -1e-42,
                                1e30, scale, -scale, 1e-12])

    def time(self, base: int) -> int:
        r = self.rng.random()
        if r < 0.8:
            return max(0, base)
        if r < 0.87:
            return max(0, base - self.rng.randrange(1, 40000))  # a late copy
        if r < 0.9:
            return max(0, base - 4000)
        if r < 0.905:
            return self.rng.choice([0, 1, (1 << 63) - 1, 1 << 63, (1 << 64) - 1,
                                    (1 << 63) + 4000])
        return base + self.rng.randrange(1, 10000)

    def sensor(self, t):
        rng = self.rng
        k = rng.random()
        if k < 0.15:  # at the IMU limits
            a = [rng.uniform(-1, 1) for _ in range(3)]
            s = sum(abs(x) for x in a) or 1.0
            lim = rng.choice([500.0, 499.99, 500.01, 120.0])
            acc = [x / s * lim for x in a]
            g = [x / s * rng.choice([120.0, 119.999, 120.001, 3.0]) for x in a]
        else:
            acc = [self.f(30.0) for _ in range(3)]
            g = [self.f(10.0) for _ in range(3)]
        other = [self.f(1.0) for _ in range(3)] + [self.f(1000.0), self.f(1.0), self.f(500.0),
                                                     self.f(40.0)]
        vals = [_f32(x) for x in acc + g + other]
        return SENSOR, [t, *vals, rng.choice([0, 0x1BFF, 0xFFFFFFFF]), rng.choice([0, 0, 7])]

    def mocap(self, t):
        rng = self.rng
        q = [rng.gauss(0, 1) for _ in range(4)]
        nq = math.sqrt(sum(x * x for x in q)) or 1.0
        norm = rng.choice([1.0, 1.0, 1.0, 0.5, 0.49999, 0.50001, 1.5, 1.49999, 1.50001, 0.1, 3.0])
        q = [x / nq * norm for x in q]
        if rng.random() < 0.05:
            q[rng.randrange(4)] = rng.choice([NAN, INF, -INF])
        pos = [self.f(5.0) for _ in range(3)]
        if rng.random() < 0.1:
            pos = [rng.choice([1e4, -1e4, 9999.999, 10000.001, 7071.07, 7071.068]), 0.0, 0.0]
            rng.shuffle(pos)
            if rng.random() < 0.5:
                pos[(pos.index(max(pos, key=abs)) + 1) % 3] = pos[pos.index(max(pos, key=abs))]
        cov = [0.0] * 21 if rng.random() < 0.5 else [self.f(1.0) for _ in range(21)]
        return MOCAP, [t, *[_f32(x) for x in q], *[_f32(x) for x in pos],
                       *[_f32(x) for x in cov]]

    def debug(self, t):
        rng = self.rng
        name = rng.choice([b"PAYLOAD"] * 6 + [b"OTHER", b"PAYLOADX", b"PAYLOAD\x00X", b"",
                                              b"PAYLOA", b"payload", b"PAYLOAD\x00\x00\x01"])
        k = rng.random()
        if k < 0.6:
            v = [rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(0.0, 1.0)]
        elif k < 0.7:  # the 100 m limit, along an axis or not
            v = [0.0, 0.0, 0.0]
            v[rng.randrange(3)] = rng.choice([100.0, -100.0, 100.00001, 99.99999])
        elif k < 0.8:  # (almost) at the vehicle marker
            v = [rng.choice([0.0, -0.0, 1e-10, 1e-9, 2e-9, -1e-10]) for _ in range(3)]
        elif k < 0.9:  # straight along one axis: |dx / dist| = 1
            v = [0.0, 0.0, 0.0]
            v[rng.randrange(3)] = rng.uniform(-3, 3)
        else:
            v = [self.f(50.0) for _ in range(3)]
        return DEBUG, [t, *[_f32(x) for x in v], name]

    def state(self, t):
        rng = self.rng
        return STATE, [t, *[_f32(self.f(1.0)) for _ in range(7)],
                       rng.randrange(-2 ** 31, 2 ** 31), rng.randrange(-2 ** 31, 2 ** 31),
                       rng.randrange(-2 ** 31, 2 ** 31), *[rng.randrange(-2 ** 15, 2 ** 15)
                                                           for _ in range(3)],
                       rng.randrange(2 ** 16), rng.randrange(2 ** 16),
                       *[rng.randrange(-2 ** 15, 2 ** 15) for _ in range(3)]]

    def encode(self, msg) -> bytes:
        rng = self.rng
        cls, values = msg
        self.seq = (self.seq + 1) & 0xFF
        r = rng.random()
        if r < 0.85:
            return _frame(cls, values, seq=self.seq)
        if r < 0.9:  # trimmed further / zero-extended by the decoder
            return _frame(cls, values, seq=self.seq, plen=rng.randrange(1, cls.unpacker.size))
        if r < 0.93:  # longer than the message: the decoder ignores the rest
            return _frame(cls, values, seq=self.seq, trim=False,
                          plen=rng.randrange(cls.unpacker.size, 256))
        if r < 0.95:  # untrimmed
            return _frame(cls, values, seq=self.seq, trim=False)
        if r < 0.97:  # compatibility flags set (ignored)
            return _frame(cls, values, seq=self.seq, compat=rng.randrange(1, 256))
        if r < 0.985:  # a bad checksum
            return _frame(cls, values, seq=self.seq, crc_delta=rng.randrange(1, 65536))
        return _frame(cls, values, seq=self.seq, incompat=rng.choice([1, 2, 0x80]))

    def odd(self) -> bytes:
        rng = self.rng
        tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=25)
        k = rng.randrange(5)
        if k == 0:
            return mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(tx)
        if k == 1:
            m = SENSOR(self.t, *[0.1] * 13, 0, 0)
            return m.pack(tx, force_mavlink1=True)
        if k == 2:
            tx.signing.secret_key = bytes(32)
            tx.signing.sign_outgoing = True
            tx.signing.link_id = 1
            return DEBUG(b"PAYLOAD", self.t, 0.1, 0.2, 0.3).pack(tx)
        if k == 3:
            return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40)))
        return bytes([253]) + bytes(rng.randrange(256) for _ in range(rng.randrange(0, 20)))

    def datagrams(self):
        """The datagrams of one step (usually one), and whether to send a HEARTBEAT first."""
        rng = self.rng
        heartbeat = False
        r = rng.random()
        if r < 0.02:  # a restarted simulator: its clock starts again
            self.t = rng.choice([0, 4000, 8000])
            heartbeat = rng.random() < 0.7
        elif r < 0.04:
            heartbeat = True
        self.t += 4000
        t = self.t
        msgs = []
        if rng.random() < 0.8:
            msgs.append(self.state(self.time(t)))
        if rng.random() < 0.5:
            tm = self.time(t - 2000)
            msgs.append(self.mocap(tm))
            msgs.append(self.debug(tm if rng.random() < 0.9 else self.time(t - 2000)))
        if rng.random() < 0.05:
            rng.shuffle(msgs)
        msgs.append(self.sensor(self.time(t)))
        if rng.random() < 0.05:
            msgs.append(self.sensor(self.time(t)))  # two in one datagram
        bufs = [self.encode(m) for m in msgs]
        if rng.random() < 0.06:
            bufs.insert(rng.randrange(len(bufs) + 1), self.odd())
        if rng.random() < 0.03:  # a truncated frame
            j = rng.randrange(len(bufs))
            bufs[j] = bufs[j][:rng.randrange(1, len(bufs[j]))]
        if rng.random() < 0.15:
            return heartbeat, bufs  # one message per datagram
        return heartbeat, [b"".join(bufs)]


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_random_frames_decode_as_the_python_codec_does(pair, seed):
    fast, ref, took = pair
    gen = Gen(seed)
    for step in range(2000):
        heartbeat, datagrams = gen.datagrams()
        if heartbeat:
            fast.send_heartbeat()
            ref.send_heartbeat()
        for d in datagrams:
            _feed(fast, ref, d, (seed, step))
    # the kernel did the work, with every rule exercised
    assert took["frames"] > 0.8 * ref.stats["frames"] > 1000
    assert took["stale"] > 200 and took["nonfinite"] > 200
    assert took["truth"] > 800 and took["whole"] > 1500
    assert ref.stats["bad"] > 0 and ref.stats["other"] > 0
    assert fast.stats == ref.stats


def test_sitl_like_frames_are_taken_whole_by_the_kernel(pair):
    """qball-sitl's datagrams (the four messages, plausible values) never leave the kernel."""
    fast, ref, took = pair
    rng = np.random.default_rng(7)
    tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=25)
    for k in range(500):
        t_us = 4000 * (k + 1)
        q = rng.standard_normal(4)
        q /= np.linalg.norm(q)
        f = [float(x) for x in rng.uniform(-10, 10, 16)]
        msgs = [STATE(t_us, [float(x) for x in q], f[0], f[1], f[2], 473977420, 85455940,
                      488500, -12, 35, 4, 65, 70, 3, -5, -2)]
        if k % 5 in (0, 2):
            msgs += [MOCAP(t_us - 2000, [float(x) for x in q], f[3], f[4], f[5],
                           [0.0] * 20 + [1e-6]),
                     DEBUG(b"PAYLOAD", t_us - 2000, f[6], f[7], abs(f[8]))]
        msgs.append(SENSOR(t_us, *f[9:15], 0.2, 0.01, 0.43, 955.9, 0.0, 488.0 + f[0], 15.0,
                           0x1BFF, 0))
        bufs = []
        for m in msgs:
            bufs.append(m.pack(tx))
            tx.seq = (tx.seq + 1) & 0xFF
        assert _feed(fast, ref, b"".join(bufs)) is True
    assert took["whole"] == took["calls"] == 500 and took["frames"] == 500
    assert _truth_key(fast.truth) == _truth_key(ref.truth)


# --- the cases of test_hil_codec.py and test_autopilot_guards.py -------------------------------

TX = mavlink.MAVLink(None, srcSystem=1, srcComponent=25)


def _pack(msg, mav=TX) -> bytes:
    buf = msg.pack(mav)
    mav.seq = (mav.seq + 1) & 0xFF
    return buf


def _sensor(t_us, acc=(0.0, 0.0, -9.81), gyro=(0.0, 0.0, 0.0)):
    return SENSOR(t_us, *acc, *gyro, 0.2, 0.01, 0.43, 955.9, 0.0, 488.0, 15.0, 0x1BFF, 0)


def _mocap(t_us, q=(1.0, 0.0, 0.0, 0.0), pos=(1.0, 2.0, -0.5)):
    return MOCAP(t_us, list(q), *pos, [0.0] * 21)


def _debug(t_us, vec=(0.0, 0.0, 0.4), name=b"PAYLOAD"):
    return DEBUG(name, t_us, *vec)


def test_odd_frames_of_the_codec_tests(pair):
    fast, ref, _ = pair
    rng = np.random.default_rng(4)
    tx1 = mavlink.MAVLink(None, srcSystem=1, srcComponent=25)
    signed = mavlink.MAVLink(None, srcSystem=1, srcComponent=25)
    signed.signing.secret_key = bytes(32)
    signed.signing.sign_outgoing = True
    signed.signing.link_id = 1
    for k in range(60):
        t = 4000 * (k + 1)
        state = STATE(t, [1.0, 0.0, 0.0, 0.0], 0.1, 0.2, 0.3, 473977420, 85455940, 488500, -12,
                      35, 4, 65, 70, 3, -5, -2)
        mocap = _mocap(t - 2000)
        debug = _debug(t - 2000, name=b"OTHER" if k % 4 == 1 else b"PAYLOAD")
        sensor = _sensor(t)
        case = k % 6
        if case == 0:
            d = _pack(state) + mocap.pack(tx1, force_mavlink1=True) + _pack(sensor)
        elif case == 1:
            d = _pack(state) + _pack(debug, signed) + _pack(sensor)
        elif case == 2:
            bad = bytearray(_pack(state))
            bad[-1] ^= 0x55
            d = bytes(bad) + _pack(mocap) + _pack(sensor)
        elif case == 3:
            hb = mavlink.MAVLink_system_time_message(1, 2)  # (a HEARTBEAT counts apart)
            d = _pack(mocap) + _pack(debug) + _pack(hb) + _pack(sensor)
        elif case == 4:
            d = _pack(state) + _pack(sensor)[:-5]
        else:
            d = bytes(rng.integers(0, 256, 40, dtype=np.uint8))
        _feed(fast, ref, d, case)
        for c in (fast, ref):
            c.mav = mavlink.MAVLink(None, 1, 1)
            c.mav.robust_parsing = True
    assert fast.stats["bad"] > 0 and fast.stats["other"] > 0


def test_guard_cases(pair):
    fast, ref, took = pair
    _feed(fast, ref, _pack(_mocap(3000)) + _pack(_debug(3000)) + _pack(_sensor(4000)))
    for m in (_sensor(8000, acc=(NAN, 0.0, -9.81)), _sensor(12000, gyro=(0.0, INF, 0.0)),
              _sensor(16000, acc=(1e6, 0.0, 0.0)), _sensor(20000, gyro=(50.0, 50.0, 50.0)),
              _sensor(24000, acc=(500.0, 0.0, 0.0)), _sensor(28000, gyro=(0.0, -120.0, 0.0))):
        assert _feed(fast, ref, _pack(m)) is True
    for m in (_mocap(27000, pos=(NAN, 0.0, 0.0)), _mocap(27000, q=(0.1, 0.0, 0.0, 0.0)),
              _mocap(27000, q=(INF, 0.0, 0.0, 0.0)), _mocap(27000, pos=(1e9, 0.0, 0.0)),
              _mocap(27000, q=(0.5, 0.0, 0.0, 0.0)), _mocap(27000, q=(0.0, 0.0, -1.5, 0.0)),
              _mocap(27000, pos=(1e4, 0.0, 0.0)),
              _debug(27000, vec=(NAN, 0.0, 0.4)), _debug(27000, vec=(0.0, 0.0, 1e5)),
              _debug(27000, vec=(0.0, 0.0, 0.0)), _debug(27000, vec=(0.0, 100.0, 0.0))):
        _feed(fast, ref, _pack(m) + _pack(_sensor(32000)))
    _feed(fast, ref, _pack(_mocap(31000, pos=(3.0, 2.0, -1.0))) + _pack(_sensor(36000)))
    assert fast.stats["nonfinite"] >= 10
    # late copies: an older frame is stale, an older sample dropped, the current one re-taken
    for d in (_pack(_sensor(20000)), _pack(_mocap(3000)) + _pack(_debug(3000)),
              _pack(_sensor(36000)), _pack(_mocap(31000)) + _pack(_sensor(36000))):
        _feed(fast, ref, d)
    assert fast.stats["stale"] >= 3
    # a restarted simulator: older frames are a new stream only after a HEARTBEAT
    _feed(fast, ref, _pack(_mocap(2000)) + _pack(_sensor(4000)))
    fast.send_heartbeat()
    ref.send_heartbeat()
    _feed(fast, ref, _pack(_mocap(2000)) + _pack(_debug(2000)) + _pack(_sensor(4000)))
    _feed(fast, ref, _pack(_mocap(1000)) + _pack(_sensor(8000)))  # an older sample: dropped
    assert fast.frame_time_usec == 4000 + 4000
    # a time beyond int64 (Python integers) and back through a new stream
    _feed(fast, ref, _pack(_sensor((1 << 64) - 1)) + _pack(_mocap((1 << 63) + 5)))
    assert fast.frame_time_usec == (1 << 64) - 1
    _feed(fast, ref, _pack(_sensor(12000)))  # stale now
    fast.send_heartbeat()
    ref.send_heartbeat()
    _feed(fast, ref, _pack(_mocap(10000)) + _pack(_debug(10000)) + _pack(_sensor(12000)))
    _feed(fast, ref, _pack(_mocap(14000)) + _pack(_sensor(16000)))
    assert fast.frame_time_usec == 16000
    assert took["frames"] > 10 and took["stale"] > 0 and took["nonfinite"] > 0


def test_state_set_from_outside_is_the_kernels_too(pair):
    fast, ref, _ = pair
    _feed(fast, ref, _pack(_sensor(4000)))  # a frame taken: no new stream any more
    for c in (fast, ref):
        c.frame_time_usec = 40000
    _feed(fast, ref, _pack(_sensor(36000)))  # older than the frame set: stale
    for c in (fast, ref):
        c.frame_time_usec = 36000.0  # not an int: the Python rules only
    _feed(fast, ref, _pack(_sensor(36000)))
    for c in (fast, ref):
        c.frame_time_usec = None
    _feed(fast, ref, _pack(_sensor(1000)))
    assert fast.frame_time_usec == 1000 and fast.stats["stale"] == 1


def test_other_buffer_types_take_the_python_path(pair):
    fast, ref, took = pair
    d = _pack(_mocap(3000)) + _pack(_debug(3000)) + _pack(_sensor(4000))
    assert _feed(fast, ref, bytearray(d)) is True
    assert _feed(fast, ref, memoryview(d[:10])) is False
    assert took["calls"] == 0


# --- HIL_ACTUATOR_CONTROLS ----------------------------------------------------------------------

def _answer(c: HilClient, u, armed):
    try:
        return c.actuators_frame(u, armed)
    except Exception as exc:
        return type(exc)


def test_actuator_frames_are_the_python_encoders(monkeypatch):
    encoded = []
    kernel = hil._encode_actuators

    def recording(buf, u, K):
        n = kernel(buf, u, K)
        encoded.append(n > 0)
        return n
    monkeypatch.setattr(hil, "_encode_actuators", recording)
    rng = random.Random(11)
    fast, ref = HilClient(("127.0.0.1", 9), sysid=3, compid=7), HilClient(("127.0.0.1", 9),
                                                                        sysid=3, compid=7)
    ref._compiled = False
    odd = [NAN, INF, -INF, 3.5e38, -1e39, 1e-46, -0.0, 0.0, 1.0, 2.0 ** 128]
    try:
        for k in range(3000):
            u = np.array([rng.uniform(0.0, 1.0) if rng.random() < 0.9 else rng.choice(odd)
                          for _ in range(4)])
            if k % 11 == 0:
                u[rng.randrange(4)] = 0.0
            if k % 13 == 0:
                u[:] = 0.0
            armed = rng.random() < 0.7
            if k % 17 == 0:
                with np.errstate(over="ignore"):
                    u32 = u.astype(np.float32)
                u = rng.choice([u32, list(u), u[:3], u.reshape(2, 2),
                                np.concatenate([u, u])[::2], np.concatenate([u, u])])
            if k % 19 == 0:
                armed = rng.choice([0, 1, np.bool_(True), None])
            ft = rng.choice([None, 0, 4000 * k, rng.randrange(2 ** 40), (1 << 64) - 1,
                             (1 << 63) + 1, -5] if k % 7 == 0 else [4000 * k])
            seq = k & 0xFF if k % 23 else rng.choice([0, 255, 256, -1])
            for c in (fast, ref):
                c.frame_time_usec = ft
                c.mav.seq = seq
            a, b = _answer(fast, u, armed), _answer(ref, u, armed)
            assert a == b, (k, u, armed, ft, seq)
            assert type(a) is type(b)
        assert sum(encoded) > 2000 and not all(encoded)
    finally:
        fast.close()
        ref.close()
