"""The fast MAVLink codecs of the lockstep path, held to pymavlink.

* the checksum (C and standard-library variants) is pymavlink's ``x25crc``;
* :class:`autopilot.hil.Mav2Encoder` (HIL_ACTUATOR_CONTROLS, the GCS telemetry) and the SITL's
  ``_Encoder`` make the bytes of pymavlink's ``msg.pack(mav)``;
* the autopilot's fast HIL decoder fills the sensor-input array exactly as the pymavlink path
  does, for whole frames in one datagram (what qball-sitl sends) and message by message, and
  hands everything it does not take (MAVLink 1, signed, bad CRC, unknown, truncated) to
  pymavlink;
* the GCS telemetry built on the fast path decodes (pymavlink) to the fields it means, goes
  out in datagrams of at most ``MAX_DATAGRAM_BYTES``, in order, every message in the tlog;
* the GCS link's scalar geodetic conversion agrees with pymap3d;
* the SITL's latency histogram gives the right percentiles.
"""
from __future__ import annotations

import math
import random
import re
import socket

import numpy as np
import pymap3d
import pytest

from qball_common.mavwire import mavlink  # noqa: E402

from autopilot import hil  # noqa: E402
from autopilot.commander import Commander  # noqa: E402
from autopilot.control import layout as cl  # noqa: E402
from autopilot.core import FlightCore  # noqa: E402
from autopilot.gcs.link import GcsLink  # noqa: E402
from autopilot.gcs.transport import MAX_DATAGRAM_BYTES  # noqa: E402
from qball_common.geodesy import LocalGeodetic as _LocalGeodetic  # noqa: E402
from autopilot.hil import HilClient, Mav2Encoder  # noqa: E402
from autopilot.params import ParamStore  # noqa: E402

ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
ORIGIN = (47.397742, 8.545594, 488.0)


def _pack(msg, mav) -> bytes:
    buf = msg.pack(mav)
    mav.seq = (mav.seq + 1) & 0xFF
    return buf


def _wire_values(msg) -> list:
    """A pymavlink message's fields in wire order, arrays flattened."""
    out = []
    for name in msg.ordered_fieldnames:
        v = getattr(msg, name)
        out.extend(v) if isinstance(v, list) else out.append(v)
    return out


# --- checksum -----------------------------------------------------------------------------------

def test_checksums_are_pymavlinks():
    rng = random.Random(1)
    from qball_common.mavwire import x25crc_portable
    from sitl import mavwire
    for n in [0, 1, 2, 9, 10, 63, 64, 65, 255, 300] + [rng.randrange(400) for _ in range(50)]:
        data = bytes(rng.randrange(256) for _ in range(n))
        want = mavlink.x25crc(data).crc
        assert hil.x25crc(data) == want  # both links use the one checksum of the wire helpers
        assert mavwire._x25crc(data) == want
        assert x25crc_portable(data) == want
        assert x25crc_portable(bytearray(data)) == want


# --- encoding -----------------------------------------------------------------------------------

def _random_message(cls, rng: random.Random) -> list:
    """Wire values for ``cls``, random (a fifth of them zero, so that trimming happens)."""
    codes = []
    for count, code in re.findall(r"(\d*)([a-zA-Z])", cls.unpacker.format.lstrip("<")):
        if code == "s":
            codes.append((code, int(count)))
        else:
            codes += [(code, 1)] * (int(count) if count else 1)
    values = []
    for code, n in codes:
        zero = rng.random() < 0.2
        if code == "s":
            values.append(b"" if zero else bytes(rng.choice(b"ABCXYZ_") for _ in
                                                 range(rng.randrange(1, n + 1))))
        elif code == "f":
            values.append(0.0 if zero else rng.uniform(-1e4, 1e4))
        else:
            bits = {"B": 8, "b": 8, "H": 16, "h": 16, "I": 32, "i": 32, "Q": 64, "q": 64}[code]
            signed = code.islower()
            lo, hi = ((-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed
                      else (0, (1 << bits) - 1))
            values.append(0 if zero else rng.randint(lo, hi))
    return values


FAST_TYPES = (mavlink.MAVLink_hil_actuator_controls_message, mavlink.MAVLink_attitude_message,
              mavlink.MAVLink_attitude_quaternion_message,
              mavlink.MAVLink_local_position_ned_message,
              mavlink.MAVLink_global_position_int_message, mavlink.MAVLink_gps_raw_int_message,
              mavlink.MAVLink_servo_output_raw_message,
              mavlink.MAVLink_named_value_float_message, mavlink.MAVLink_hil_sensor_message,
              mavlink.MAVLink_hil_state_quaternion_message,
              mavlink.MAVLink_att_pos_mocap_message, mavlink.MAVLink_debug_vect_message)


@pytest.mark.parametrize("cls", FAST_TYPES, ids=lambda c: c.msgname)
def test_fast_encoders_are_byte_identical_to_pymavlink(cls):
    from sitl.mavwire import _Encoder
    rng = random.Random(cls.id)
    for _ in range(200):
        sysid, compid, seq = rng.randrange(1, 256), rng.randrange(256), rng.randrange(256)
        wire = _random_message(cls, rng)
        # a pymavlink message from the wire values (what its decoder would build)
        mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        mav.seq = seq
        payload = cls.unpacker.pack(*wire)
        frame = bytearray(_HDR(len(payload), seq, sysid, compid, cls.id) + payload)
        frame += (mavlink.x25crc(frame[1:] + bytes([cls.crc_extra])).crc).to_bytes(2, "little")
        msg = mav.decode(frame)
        mav.seq = seq
        want = msg.pack(mav)
        assert Mav2Encoder(cls, sysid, compid).encode(seq, *wire) == want
        assert _Encoder(cls, sysid, compid).encode(seq, *wire) == want


def _HDR(n: int, seq: int, sysid: int, compid: int, mid: int) -> bytes:
    return bytes([253, n, 0, 0, seq, sysid, compid, mid & 0xFF, (mid >> 8) & 0xFF, mid >> 16])


def test_all_zero_payload_keeps_one_byte_as_pymavlink_does():
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    msg = mavlink.MAVLink_hil_actuator_controls_message(0, [0.0] * 16, 0, 0)
    assert Mav2Encoder(type(msg), 1, 1).encode(0, *_wire_values(msg)) == msg.pack(mav)


def test_actuator_answer_is_pymavlinks_bytes_armed_and_disarmed():
    rng = np.random.default_rng(2)
    client = HilClient(("127.0.0.1", 9), sysid=3, compid=1)
    ref = mavlink.MAVLink(None, srcSystem=3, srcComponent=1)
    try:
        for k in range(300):
            u = rng.uniform(0.0, 1.0, 4)
            if k % 7 == 0:
                u[rng.integers(4)] = 0.0
            armed = k % 3 != 0
            client.frame_time_usec = int(rng.integers(0, 2 ** 40))
            client.mav.seq = ref.seq = k & 0xFF
            controls = [float(x) for x in u] if armed else [0.0] * 4
            want = mavlink.MAVLink_hil_actuator_controls_message(
                client.frame_time_usec, controls + [0.0] * 12, ARMED if armed else 0, 1).pack(ref)
            assert client.actuators_frame(u, armed) == want
    finally:
        client.close()


# --- decoding -----------------------------------------------------------------------------------

def _frame_messages(rng: np.random.Generator, t_us: int, name: bytes = b"PAYLOAD"):
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    f = [float(x) for x in rng.uniform(-10, 10, 16)]
    state = mavlink.MAVLink_hil_state_quaternion_message(
        t_us, [float(x) for x in q], f[0], f[1], f[2], 473977420, 85455940, 488500, -12, 35, 4,
        65, 70, 3, -5, -2)
    mocap = mavlink.MAVLink_att_pos_mocap_message(t_us - 2000, [float(x) for x in q], f[3], f[4],
                                                  f[5], [0.0] * 20 + [1e-6])
    debug = mavlink.MAVLink_debug_vect_message(name, t_us - 2000, f[6], f[7], abs(f[8]))
    sensor = mavlink.MAVLink_hil_sensor_message(t_us, *f[9:15], 0.2, 0.01, 0.43, 955.9, 0.0,
                                                488.0 + f[0], 15.0, 0x1BFF, 0)
    return state, mocap, debug, sensor


def _reference_client() -> HilClient:
    """A client that decodes every datagram with pymavlink (the path of odd frames)."""
    c = HilClient(("127.0.0.1", 9))

    def slow(data: bytes) -> bool:
        got = False
        msgs = c.mav.parse_buffer(data) or []
        if c.mav.buf_len() > 0:  # the product's rule: a truncated frame is dropped, counted
            c.stats["bad"] += 1
            c._reset_parser()
        for m in msgs:
            got = c._handle(m) or got
        return got
    c._on_datagram = slow
    return c


def test_fast_decoder_fills_the_sensor_input_as_pymavlink_does():
    rng = np.random.default_rng(3)
    tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=25)
    fast, ref = HilClient(("127.0.0.1", 9)), _reference_client()
    try:
        for k in range(400):
            t_us = 4000 * (k + 1)
            state, mocap, debug, sensor = _frame_messages(rng, t_us)
            msgs = [state] + ([mocap, debug] if k % 5 in (0, 2) else []) + [sensor]
            bufs = [_pack(m, tx) for m in msgs]
            if k % 2:  # one datagram per frame, as qball-sitl sends it
                datagrams = [b"".join(bufs)]
            else:  # one message per datagram
                datagrams = bufs
            for d in datagrams:
                got_fast = fast._on_datagram(d)
                got_ref = ref._on_datagram(d)
                assert got_fast == got_ref
            assert got_fast is True
            np.testing.assert_array_equal(fast.S, ref.S)
            assert fast.frame_time_usec == ref.frame_time_usec == t_us
            assert _wire_values(fast.truth) == _wire_values(ref.truth)
        assert fast.stats == ref.stats
        assert fast.stats["frames"] == 400 and fast.stats["bad"] == 0
    finally:
        fast.close()
        ref.close()


def test_odd_frames_go_through_pymavlink_and_count_as_before():
    rng = np.random.default_rng(4)
    fast, ref = HilClient(("127.0.0.1", 9)), _reference_client()
    tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=25)
    tx1 = mavlink.MAVLink(None, srcSystem=1, srcComponent=25)
    signed = mavlink.MAVLink(None, srcSystem=1, srcComponent=25)
    signed.signing.secret_key = bytes(32)
    signed.signing.sign_outgoing = True
    signed.signing.link_id = 1
    try:
        for k in range(60):
            state, mocap, debug, sensor = _frame_messages(rng, 4000 * (k + 1),
                                                          name=b"OTHER" if k % 4 == 1 else
                                                          b"PAYLOAD")
            case = k % 6
            if case == 0:  # MAVLink 1 in the middle of a frame
                d = _pack(state, tx) + mocap.pack(tx1, force_mavlink1=True) + _pack(sensor, tx)
            elif case == 1:  # a signed frame
                d = _pack(state, tx) + _pack(debug, signed) + _pack(sensor, tx)
            elif case == 2:  # a bad CRC in the first message: the rest still decodes
                bad = bytearray(_pack(state, tx))
                bad[-1] ^= 0x55
                d = bytes(bad) + _pack(mocap, tx) + _pack(sensor, tx)
            elif case == 3:  # another message type between them
                hb = mavlink.MAVLink_system_time_message(1, 2)  # (a HEARTBEAT counts apart)
                d = _pack(mocap, tx) + _pack(debug, tx) + _pack(hb, tx) + _pack(sensor, tx)
            elif case == 4:  # a truncated last message: the frame does not complete
                d = _pack(state, tx) + _pack(sensor, tx)[:-5]
            else:  # garbage
                d = bytes(rng.integers(0, 256, 40, dtype=np.uint8))
            assert fast._on_datagram(d) == ref._on_datagram(d), case
            np.testing.assert_array_equal(fast.S, ref.S)
            assert fast.frame_time_usec == ref.frame_time_usec
            # each case leaves the parsers in the same state: resynchronise both the same way
            fast.mav = mavlink.MAVLink(None, 1, 1)
            ref.mav = mavlink.MAVLink(None, 1, 1)
            fast.mav.robust_parsing = ref.mav.robust_parsing = True
        assert fast.stats == ref.stats
        assert fast.stats["bad"] > 0 and fast.stats["other"] > 0
    finally:
        fast.close()
        ref.close()


def test_the_sitl_frame_datagram_decodes_to_the_simulators_sensors():
    """qball-sitl's one-datagram frame, through the fast decoder, is the simulator's sensor
    array to float32 (and frame conversions), exactly what pymavlink's path gives."""
    from sitl.bridge import BridgeConfig, SitlBridge
    from sitl.simulation import Simulator
    bridge = SitlBridge(Simulator(), BridgeConfig(hil_port=0, sim_port=0))
    fast, ref = HilClient(("127.0.0.1", 9)), _reference_client()
    try:
        bridge._u[:] = 0.6
        mocap_frames = 0
        for _ in range(60):
            bridge.step()
            frame = bridge.frame_builder.frame
            assert fast._on_datagram(frame) is True
            assert ref._on_datagram(frame) is True
            np.testing.assert_array_equal(fast.S, ref.S)
            s = bridge.sim.sensor_array
            assert fast.S[0] == pytest.approx(s[0], abs=1e-9)
            np.testing.assert_allclose(fast.S[1:13], s[1:13], rtol=1e-6, atol=1e-6)
            mocap_frames += len(frame) > 200  # with ATT_POS_MOCAP and DEBUG_VECT
        assert mocap_frames > 0
        assert fast.truth.get_type() == "HIL_STATE_QUATERNION"
    finally:
        bridge.close()
        fast.close()
        ref.close()


# --- GCS telemetry ------------------------------------------------------------------------------

@pytest.fixture
def link():
    commander = Commander()
    core = FlightCore()
    params = ParamStore(core, commander)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    sink.bind(("127.0.0.1", 0))
    sink.setblocking(False)
    g = GcsLink(commander, params, core, outputs=[sink.getsockname()], origin=ORIGIN)
    yield g, sink
    g.close()
    sink.close()


def _received(sink) -> list[bytes]:
    out = []
    while True:
        try:
            out.append(sink.recv(65535))
        except BlockingIOError:
            return out


def test_fast_telemetry_decodes_to_what_it_means_and_re_encodes_byte_identically(link):
    g, _ = link
    E, core = g.core.E, g.core
    E[cl.E_POS:cl.E_POS + 3] = (1.0, 2.0, 3.0)
    E[cl.E_VEL:cl.E_VEL + 3] = (0.3, 0.5, -0.1)
    E[cl.E_EUL:cl.E_EUL + 3] = (0.05, 0.1, 0.2)
    E[cl.E_OMEGA:cl.E_OMEGA + 3] = (0.2, -0.1, 0.3)
    E[cl.E_ALPHA] = 0.05
    core.D[cl.D_DHAT] = 0.7
    core.u[:] = (0.557, 0.6, 0.0, 1.0)
    tm = g.telemetry
    tm._t_s = 12.3456
    rx = mavlink.MAVLink(None, 255, 190)
    for builder in (tm._msg_attitude, tm._msg_attitude_quaternion, tm._msg_local_position,
                    tm._msg_global_position, tm._msg_gps_raw, tm._msg_servo_output,
                    tm._msg_named_values):
        for packed in builder():
            seq = g._tx.seq
            buf = packed.pack(g._tx)
            m = rx.decode(bytearray(buf))
            assert m.get_seq() == seq and m.get_srcSystem() == 1 and m.get_srcComponent() == 1
            again = mavlink.MAVLink(None, 1, 1)
            again.seq = seq
            assert m.pack(again) == buf  # pymavlink frames the decoded message identically
            kind = m.get_type()
            if kind == "GPS_RAW_INT":
                assert m.fix_type == mavlink.GPS_FIX_TYPE_3D_FIX and m.satellites_visible == 12
                assert (m.eph, m.epv, m.h_acc, m.v_acc) == (50, 50, 10, 10)
                assert m.alt_ellipsoid == m.alt and m.vel == round(math.hypot(0.5, 0.3) * 100)
                assert m.time_usec == 12345600
            elif kind == "SERVO_OUTPUT_RAW":
                assert m.port == 0 and m.time_usec == 12345600
                assert [m.servo1_raw, m.servo2_raw, m.servo3_raw, m.servo4_raw] == [
                    1557, 1600, 1000, 2000]
                assert m.servo5_raw == m.servo16_raw == 0
            elif kind == "NAMED_VALUE_FLOAT":
                assert m.time_boot_ms == 12346
                if m.name == "SWG_ALPHA":
                    assert m.value == pytest.approx(0.05)
                if m.name == "DHAT_X":
                    assert m.value == pytest.approx(0.7)
            elif kind == "LOCAL_POSITION_NED":
                assert (m.x, m.y, m.z, m.vx, m.vy, m.vz) == pytest.approx(
                    (2.0, 1.0, -3.0, 0.5, 0.3, 0.1))
            elif kind == "ATTITUDE_QUATERNION":
                assert m.repr_offset_q == [0.0] * 4
                assert math.hypot(m.q1, m.q2, m.q3, m.q4) == pytest.approx(1.0, abs=1e-6)
            elif kind == "GLOBAL_POSITION_INT":
                lat, lon, alt = pymap3d.enu2geodetic(1.0, 2.0, 3.0, *ORIGIN, deg=True)
                assert abs(m.lat - lat * 1e7) <= 1 and abs(m.lon - lon * 1e7) <= 1
                assert abs(m.alt - alt * 1000) <= 1 and m.relative_alt == 3000
            g._tx.seq = (g._tx.seq + 1) & 0xFF


def test_messages_sent_together_share_datagrams_in_order_and_the_tlog_has_each(link, tmp_path):
    g, sink = link
    g.transport._tlog = open(tmp_path / "t.tlog", "wb")
    msgs = [g._tx.statustext_encode(6, f"message {i:03d}".encode()) for i in range(60)]
    before = g.stats["tx_msgs"]
    g.transport.send_all(msgs)
    g.transport._tlog.close()
    g.transport._tlog = None
    datagrams = _received(sink)
    assert 1 < len(datagrams) < 60
    assert all(len(d) <= MAX_DATAGRAM_BYTES for d in datagrams)
    rx = mavlink.MAVLink(None, 255, 190)
    got = [m for d in datagrams for m in rx.parse_buffer(d) or []]
    assert [m.text for m in got] == [f"message {i:03d}" for i in range(60)]
    assert [m.get_seq() for m in got] == [(got[0].get_seq() + i) & 0xFF for i in range(60)]
    assert g.stats["tx_msgs"] - before == 60
    raw = (tmp_path / "t.tlog").read_bytes()
    stamped = []
    i = 0
    while i < len(raw):  # 8-byte time stamp, then one MAVLink 2 frame
        n = 8 + 12 + raw[i + 9]
        stamped.append(raw[i + 8:i + n])
        i += n
    assert b"".join(stamped) == b"".join(datagrams)


def test_an_update_sends_everything_due_in_one_datagram(link):
    g, sink = link
    del g.commander.messages[:]  # no STATUSTEXT (those are sent on their own)
    _received(sink)
    g.update(0.0, 100.0)  # every stream is due at the first update
    datagrams = _received(sink)
    assert len(datagrams) == 1
    rx = mavlink.MAVLink(None, 255, 190)
    kinds = [m.get_type() for m in rx.parse_buffer(datagrams[0])]
    assert kinds[0] == "HEARTBEAT" and "ATTITUDE" in kinds and "GPS_RAW_INT" in kinds
    assert kinds.count("NAMED_VALUE_FLOAT") == 11


def test_scalar_geodetic_agrees_with_pymap3d():
    rng = np.random.default_rng(5)
    for origin in (ORIGIN, (-35.363261, 149.165230, 584.0), (0.0, 179.9999, 0.0),
                   (89.5, -10.0, 2000.0)):
        geo = _LocalGeodetic(*origin)
        for p in rng.uniform([-500, -500, -20], [500, 500, 300], size=(100, 3)):
            lat, lon, alt = geo(*p)
            rlat, rlon, ralt = pymap3d.enu2geodetic(*p, *origin, deg=True)
            assert abs(lat - rlat) < 1e-10
            assert abs((lon - rlon + 180) % 360 - 180) < 1e-10
            assert abs(alt - ralt) < 1e-6


# --- the SITL's latency record ------------------------------------------------------------------

def test_latency_record_percentiles():
    from sitl.linkstats import LatencyRecord
    r = LatencyRecord(max_s=0.01)
    assert math.isnan(r.percentile(50))
    assert r.describe() == "n=0 (no frame was answered)"  # not "mean=nanus"
    for us in range(1, 1001):  # 1 .. 1000 us
        r.add(us * 1e-6 - 1e-7)
    r.add(0.5)  # above the histogram
    assert r.n == 1001 and r.over == 1 and r.max_s == 0.5
    assert r.percentile(50) == pytest.approx(501e-6)
    assert r.percentile(99) == pytest.approx(991e-6)
    assert r.percentile(100) == math.inf
    d = r.summary()
    assert set(d) == {"n", "mean", "p50", "p90", "p99", "p99.9", "max"}
    assert "p99=991us" in r.describe()
