"""The compiled HIL frame encoder (:mod:`sitl.hilframe`) against its Python reference
(:meth:`sitl.hilframe_builder.HilFrameBuilder.build_reference`).

* the kernel's ``hypot`` is CPython's ``math.hypot`` and its geodetic conversion is
  :class:`qball_common.geodesy.LocalGeodetic`, to the last bit;
* on thousands of random and edge-case states (NaN-free: trailing zero bytes and all-zero
  payloads, velocities and accelerations that saturate the int16 fields, airspeeds that
  saturate at 65535, values exactly half-way between integers, steps with and without a new
  mocap sample, HIL_STATE_QUATERNION every step and at a lower rate) the datagram is byte for
  byte the one ``HilFrameBuilder.build_reference`` builds from the same frame state, and the
  frame state (sequence number, countdown, last mocap sample) advances the same way;
* pymavlink decodes the datagram to the intended field values and re-frames it identically;
* a flight through ``SitlBridge._step`` sends the same frames with either encoder;
* values the kernel does not pack (NaN, infinities, beyond float32) go through the Python
  encoder, which behaves as before (same bytes or the same exception).
"""
from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pymap3d
import pytest

from qball_common.mavwire import mavlink  # noqa: E402

from qball_common import frames, geodesy  # noqa: E402
from sitl import hilframe  # noqa: E402
from sitl import layout as ly  # noqa: E402
from sitl.bridge import BridgeConfig, SitlBridge  # noqa: E402
from sitl.mavwire import FIELDS_UPDATED, G0_M_S2, SIM_COMPONENT_ID  # noqa: E402
from sitl.params import SimConfig  # noqa: E402
from sitl.simulation import Simulator  # noqa: E402

NOISELESS = SimConfig().replace(sensors={"mocap_pos_noise_m": 0.0, "mocap_att_noise_rad": 0.0})
ZERO_ORIGIN = geodesy.GeoOrigin(0.0, 0.0, 0.0)


@pytest.fixture
def make_bridge():
    made = []

    def _make(cfg: SimConfig | None = None, **bridge) -> SitlBridge:
        b = SitlBridge(Simulator(cfg if cfg is not None else SimConfig()),
                       BridgeConfig(hil_port=0, sim_port=0, **bridge))
        made.append(b)
        return b
    yield _make
    for b in made:
        b.close()


def _f32(v: float) -> float:
    return struct.unpack("<f", struct.pack("<f", v))[0]


# --- the arithmetic the kernel must reproduce ----------------------------------------------------

def test_hypot_is_cpythons_to_the_bit():
    rng = np.random.default_rng(11)
    special = [0.0, -0.0, 5e-324, -5e-324, 2.2250738585072014e-308, 1e-310, 1e-300, 1.0, 3.0,
               4.0, 1e154, 1e300, 1.7e308, math.inf, -math.inf, math.nan]
    pairs = [(a, b) for a in special for b in special]
    for scale_a, scale_b in ((0, 0), (0, -8), (3, 3), (7, 0), (-300, -300), (12, 6), (0, -20)):
        a = rng.standard_normal(3000) * 10.0 ** scale_a
        b = rng.standard_normal(3000) * 10.0 ** scale_b
        pairs += list(zip(a.tolist(), b.tolist()))
    # the kernel's inputs: (r^2 - E^2, 2 E z), ECEF (x, y), (u, E), the altitude legs
    e = rng.uniform(-1e7, 1e7, (3000, 2))
    pairs += [(float(x) * 6.4e6, float(y)) for x, y in e] + [tuple(p) for p in e.tolist()]
    for x, y in pairs:
        want = math.hypot(x, y)
        got = hilframe.hypot(x, y)
        if math.isnan(want):
            assert math.isnan(got), (x, y)
        else:
            assert got == want, (x, y, got, want)


@pytest.mark.parametrize("origin", [(47.397742, 8.545594, 488.0), (-35.363261, 149.16523, 584.0),
                                    (0.0, 0.0, 0.0), (0.0, 179.9999, -900.0),
                                    (89.99, -10.0, 2000.0), (90.0, 0.0, 0.0),
                                    (-90.0, 45.0, 100.0)])
def test_geodetic_is_local_geodetic_to_the_bit(origin):
    geo = geodesy.LocalGeodetic(geodesy.GeoOrigin(*origin))
    F, _ = hilframe.frame_tables(sysid=1, compid=25, state_every=1, geo=geo, ias_scale=1.0,
                                 mg_per_m_s2=1.0, mocap_cov=[0.0] * 21, fields_updated=0,
                                 debug_name=b"", msg_ids=[0] * 4, crc_extras=[0] * 4)
    rng = np.random.default_rng(12)
    pts = np.concatenate([rng.uniform(-2.0, 2.0, (500, 3)), rng.uniform(-500, 500, (500, 3)),
                          rng.uniform(-5e4, 5e4, (200, 3)), np.zeros((1, 3)),
                          [[0.0, 0.0, -origin[2]], [1e-4, -1e-4, 3.0], [0.0, 0.0, 1e5]]])
    for e, n, u in pts.tolist():
        want = geo.enu_to_geodetic(e, n, u)
        got = hilframe.enu_to_geodetic(F, e, n, u)
        assert got == want, (e, n, u, got, want)
    lat, lon, alt = hilframe.enu_to_geodetic(F, 10.0, 20.0, 30.0)  # and it is the WGS-84 answer
    rlat, rlon, ralt = pymap3d.enu2geodetic(10.0, 20.0, 30.0, *origin, deg=True)
    assert abs(lat - rlat) < 1e-9 and abs((lon - rlon + 180.0) % 360.0 - 180.0) < 1e-9
    assert abs(alt - ralt) < 1e-5


def test_the_kernel_module_is_part_of_the_cache_key():
    """qball_common.jit_cache keys the cache directory by the sources that mention numba."""
    assert b"numba" in Path(hilframe.__file__).read_bytes()


# --- random and edge-case frames -----------------------------------------------------------------

def _half_way(rng, scale: float, lim: float) -> float:
    """A float x with x * scale exactly half-way between two integers (|x * scale| < lim)."""
    while True:
        k = int(rng.integers(-int(lim), int(lim)))
        x = (k + 0.5) / scale
        if x * scale == k + 0.5:
            return x


def _randomise(b: SitlBridge, rng: np.random.Generator, case: int) -> np.ndarray:
    """Fill the bridge's simulator state, aux and sensor array with a random state; returns the
    sensor array. ``case`` picks the flavour (magnitudes, zeros, saturation, half-way)."""
    sim = b.sim
    X, aux, s = sim.X, sim.aux, sim.sensor_array
    kind = case % 8

    def pick(n: int, scale: float) -> np.ndarray:
        v = rng.standard_normal(n) * scale
        v[rng.random(n) < 0.2] = 0.0  # zeros: trailing zero bytes, -0.0 after a sign flip
        return v

    pos_scale = (1.0, 30.0, 1e3, 5e4)[case % 4]
    vel_scale = 500.0 if kind == 3 else (0.0 if kind == 0 else (0.05, 3.0, 30.0)[case % 3])
    acc_scale = 2000.0 if kind == 4 else (0.0 if kind == 0 else (0.5, 9.0, 60.0)[case % 3])
    X[:] = 0.0
    X[ly.X_POS:ly.X_POS + 3] = pick(3, pos_scale)
    X[ly.X_POS + 2] = abs(X[ly.X_POS + 2]) if kind != 5 else -abs(X[ly.X_POS + 2]) * 0.01
    X[ly.X_VEL:ly.X_VEL + 3] = pick(3, vel_scale)
    q = pick(4, 1.0)
    if kind == 0:
        q[:] = 0.0
    elif kind != 6 and np.linalg.norm(q) > 0:
        q /= np.linalg.norm(q)  # kind 6: not unit (the codec does not care)
    X[ly.X_QUAT:ly.X_QUAT + 4] = q
    X[ly.X_OMEGA:ly.X_OMEGA + 3] = pick(3, 0.0 if kind == 0 else 3.0)
    X[ly.X_STEP] = float(rng.integers(0, 10 ** 7))
    aux[:] = 0.0
    aux[ly.A_WIND:ly.A_WIND + 3] = pick(3, 0.0 if kind == 0 else (800.0 if kind == 3 else 5.0))
    aux[ly.A_ACCEL:ly.A_ACCEL + 3] = pick(3, acc_scale)
    if kind == 7:  # exact ties for round(): time, velocities, accelerations
        X[ly.X_VEL:ly.X_VEL + 3] = [_half_way(rng, 100.0, 30000) for _ in range(3)]
        X[ly.X_QUAT:ly.X_QUAT + 4] = (1.0, 0.0, 0.0, 0.0)  # body = world: acc stays the tie
        k = 1000.0 / G0_M_S2
        aux[ly.A_ACCEL:ly.A_ACCEL + 3] = [_half_way(rng, k, 30000) for _ in range(3)]
        aux[ly.A_ACCEL + 1] = aux[ly.A_ACCEL + 2] = 0.0  # FRD flips y, z: keep x's tie
    s[:] = 0.0
    t = (_half_way(rng, 1e6, 10 ** 9) if kind == 7 else
         float(rng.integers(0, 10 ** 7)) * 0.004 if case % 2 else float(rng.uniform(0.0, 1e4)))
    s[ly.S_T] = abs(t) if kind != 0 else 0.0
    s[ly.S_ACC:ly.S_ACC + 3] = pick(3, 10.0 if kind else 0.0)
    s[ly.S_GYRO:ly.S_GYRO + 3] = pick(3, 2.0 if kind else 0.0)
    s[ly.S_MAG:ly.S_MAG + 3] = pick(3, 0.5 if kind else 0.0)
    s[ly.S_PRESS] = 0.0 if kind == 0 else float(rng.uniform(800.0, 1100.0))
    s[ly.S_TEMP] = 0.0 if kind in (0, 1) else float(rng.uniform(-40.0, 50.0))
    s[ly.S_BARO_ALT] = 0.0 if kind in (0, 1) else float(rng.uniform(-100.0, 5000.0))
    last = float(b.frame_builder.frame_f[hilframe.FF_LAST_MOCAP_T])
    r = rng.random()
    if r < 0.2:
        s[ly.S_MOC_T] = -1.0  # no sample delivered yet
    elif r < 0.45 and last >= 0.0:
        s[ly.S_MOC_T] = last  # the one already sent
    else:
        s[ly.S_MOC_T] = 0.0 if kind == 0 else (
            _half_way(rng, 1e6, 10 ** 9) if kind == 7 else float(rng.uniform(0.0, 1e4)))
        s[ly.S_MOC_T] = abs(s[ly.S_MOC_T])
    s[ly.S_MOC_POS:ly.S_MOC_POS + 3] = pick(3, pos_scale if kind else 0.0)
    mq = pick(4, 1.0 if kind else 0.0)
    s[ly.S_MOC_QUAT:ly.S_MOC_QUAT + 4] = mq
    s[ly.S_PAY_POS:ly.S_PAY_POS + 3] = (s[ly.S_MOC_POS:ly.S_MOC_POS + 3]
                                        + pick(3, 1.0 if kind else 0.0))
    return s


def _encode_both(b: SitlBridge, s: np.ndarray):
    """The compiled and the reference frame of ``s`` from the same frame state. Leaves the
    bridge in the state after the frame; asserts both advanced it identically."""
    fi, ff = b.frame_builder.frame_i.copy(), b.frame_builder.frame_f.copy()
    b.frame_builder.build_reference(s.tolist())
    ref, ref_us = b.frame_builder.frame, b.frame_builder.t_us
    fi_ref, ff_ref = b.frame_builder.frame_i.copy(), b.frame_builder.frame_f.copy()
    b.frame_builder.frame_i[:] = fi
    b.frame_builder.frame_f[:] = ff
    fb = b.frame_builder
    n, t_us = hilframe.encode_frame(b.sim.X, b.sim.aux, s, fb.frame_f, fb.frame_i, fb.buf)
    assert n >= 0, "the kernel declined a packable state"
    got = b.frame_builder.buf[:n].tobytes()
    np.testing.assert_array_equal(b.frame_builder.frame_i, fi_ref)
    np.testing.assert_array_equal(b.frame_builder.frame_f, ff_ref)
    # and the bridge's own entry point, from the same state again
    b.frame_builder.frame_i[:] = fi
    b.frame_builder.frame_f[:] = ff
    b.frame_builder.build(s)
    assert b.frame_builder.frame == ref and b.frame_builder.t_us == ref_us
    np.testing.assert_array_equal(b.frame_builder.frame_i, fi_ref)
    return got, t_us, ref, ref_us


def _i16(v: float) -> int:
    r = round(v)
    return max(-32767, min(32767, r))


def _check_decoded(b: SitlBridge, data: bytes, s: np.ndarray, seq0: int) -> list:
    """pymavlink decodes ``data`` to the frame's intended values; returns the message types."""
    rx = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    msgs = rx.parse_buffer(data) or []
    kinds = [m.get_type() for m in msgs]
    assert kinds[-1] == "HIL_SENSOR" and "BAD_DATA" not in kinds
    assert kinds in (["HIL_SENSOR"], ["HIL_STATE_QUATERNION", "HIL_SENSOR"],
                     ["ATT_POS_MOCAP", "DEBUG_VECT", "HIL_SENSOR"],
                     ["HIL_STATE_QUATERNION", "ATT_POS_MOCAP", "DEBUG_VECT", "HIL_SENSOR"])
    again = b""
    X, aux = b.sim.X.tolist(), b.sim.aux.tolist()
    t_us = round(s[ly.S_T] * 1e6)
    for i, m in enumerate(msgs):
        assert m.get_seq() == (seq0 + i) & 0xFF
        assert (m.get_srcSystem(), m.get_srcComponent()) == (b.cfg.sysid, SIM_COMPONENT_ID)
        tx = mavlink.MAVLink(None, srcSystem=b.cfg.sysid, srcComponent=SIM_COMPONENT_ID)
        tx.seq = m.get_seq()
        again += m.pack(tx)
        kind = m.get_type()
        if kind == "HIL_SENSOR":
            assert m.time_usec == t_us and m.fields_updated == FIELDS_UPDATED and m.id == 0
            assert [m.xacc, m.yacc, m.zacc] == [_f32(v) for v in frames.flu_to_frd(
                s[ly.S_ACC:ly.S_ACC + 3].tolist())]
            assert [m.xgyro, m.ygyro, m.zgyro] == [_f32(v) for v in frames.flu_to_frd(
                s[ly.S_GYRO:ly.S_GYRO + 3].tolist())]
            assert [m.xmag, m.ymag, m.zmag] == [_f32(v) for v in frames.flu_to_frd(
                s[ly.S_MAG:ly.S_MAG + 3].tolist())]
            assert (m.abs_pressure, m.diff_pressure, m.pressure_alt, m.temperature) == (
                _f32(s[ly.S_PRESS]), 0.0, _f32(s[ly.S_BARO_ALT]), _f32(s[ly.S_TEMP]))
        elif kind == "HIL_STATE_QUATERNION":
            assert m.time_usec == t_us
            assert m.attitude_quaternion == [_f32(v) for v in frames.quat_enu_flu_to_ned_frd(
                X[ly.X_QUAT:ly.X_QUAT + 4])]
            lat, lon, alt = b.frame_builder.geo.enu_to_geodetic(X[0], X[1], X[2])
            assert (m.lat, m.lon, m.alt) == (round(lat * 1e7), round(lon * 1e7),
                                             round(alt * 1000.0))
            v = frames.enu_to_ned(X[ly.X_VEL:ly.X_VEL + 3])
            assert (m.vx, m.vy, m.vz) == tuple(_i16(c * 100.0) for c in v)
            tas = math.dist(X[ly.X_VEL:ly.X_VEL + 3], aux[ly.A_WIND:ly.A_WIND + 3]) * 100.0
            assert abs(m.true_airspeed - min(tas, 65535.0)) <= 0.5 + 1e-6 * tas
        elif kind == "ATT_POS_MOCAP":
            assert m.time_usec == round(s[ly.S_MOC_T] * 1e6)
            assert [m.x, m.y, m.z] == [_f32(v) for v in frames.enu_to_ned(
                s[ly.S_MOC_POS:ly.S_MOC_POS + 3].tolist())]
            assert m.covariance == [_f32(c) for c in b.frame_builder.mocap_cov]
        else:
            assert m.name == "PAYLOAD" and m.time_usec == round(s[ly.S_MOC_T] * 1e6)
    assert again == data  # pymavlink frames the decoded messages to the same bytes
    return kinds


SETUPS = ["default", "state_50hz", "noiseless_zero_origin", "instance_7_state_100hz"]


@pytest.mark.parametrize("setup", SETUPS)
def test_random_frames_are_byte_identical_to_the_python_encoder(make_bridge, setup):
    if setup == "default":
        b = make_bridge()
    elif setup == "state_50hz":
        b = make_bridge(state_rate_hz=50.0)
    elif setup == "noiseless_zero_origin":
        b = make_bridge(NOISELESS, origin=ZERO_ORIGIN)
    else:
        b = make_bridge(instance=7, state_rate_hz=100.0)
    rng = np.random.default_rng(100 + SETUPS.index(setup))
    seen: dict[tuple, int] = {}
    sizes = set()
    for case in range(1500):
        s = _randomise(b, rng, case)
        seq0 = int(b.frame_builder.frame_i[hilframe.FI_SEQ])
        got, t_us, ref, ref_us = _encode_both(b, s)
        assert got == ref, (case, got.hex(), ref.hex())
        assert t_us == ref_us
        if case % 3 == 0:
            kinds = tuple(_check_decoded(b, got, s, seq0))
            seen[kinds] = seen.get(kinds, 0) + 1
        sizes.add(len(got))
    # with and without a mocap sample, and (at a lower state rate) with and without the state
    assert len(seen) == (2 if b.cfg.state_rate_hz is None else 4)
    assert len(sizes) > 10  # trimming made many lengths


def test_edge_cases_saturation_ties_and_all_zero_payloads(make_bridge):
    b = make_bridge(NOISELESS, origin=ZERO_ORIGIN)
    sim = b.sim
    X, aux, s = sim.X, sim.aux, sim.sensor_array
    rx = mavlink.MAVLink(None)

    def frame() -> bytes:
        got, _, ref, _ = _encode_both(b, s)
        assert got == ref
        return got

    # everything zero at the origin (0, 0, 0): time_usec 0, zero covariance -> all-zero
    # payloads of HIL_STATE_QUATERNION and ATT_POS_MOCAP keep one byte; HIL_SENSOR keeps
    # fields_updated
    X[:] = 0.0
    aux[:] = 0.0
    s[:] = 0.0
    X[ly.X_OMEGA + 1:ly.X_OMEGA + 3] = -0.0  # FLU -> FRD flips them to +0.0 (-0.0 is 0x80000000)
    s[ly.S_MOC_POS + 2] = -0.0  # ENU -> NED the same
    data = frame()
    msgs = rx.parse_buffer(data)
    assert [m.get_type() for m in msgs] == ["HIL_STATE_QUATERNION", "ATT_POS_MOCAP",
                                            "DEBUG_VECT", "HIL_SENSOR"]
    assert data[1] == 1 and data[10] == 0  # HIL_STATE_QUATERNION: one zero byte
    assert data[13 + 1] == 1  # ATT_POS_MOCAP the same
    assert msgs[0].lat == msgs[0].lon == msgs[0].alt == 0
    # saturation: int16 at +-32767, airspeeds at 65535
    X[ly.X_QUAT] = 1.0
    for vel, acc, wind in (((400.0, -400.0, 1000.0), (3000.0, -3000.0, 500.0), (0.0, 0.0, 0.0)),
                           ((327.675, -327.665, 327.67), (321.3, -321.4, 0.0), (-400, 0, 0)),
                           ((-1e6, 1e6, -1e6), (1e9, -1e9, 1e9), (1e6, 0.0, 0.0)),
                           ((0.125, 0.375, -0.625), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))):
        X[ly.X_VEL:ly.X_VEL + 3] = vel
        aux[ly.A_ACCEL:ly.A_ACCEL + 3] = acc
        aux[ly.A_WIND:ly.A_WIND + 3] = wind
        s[ly.S_T] += 0.004
        b.frame_builder.frame_i[hilframe.FI_COUNTDOWN] = 0
        m = rx.parse_buffer(frame())[0]
        assert m.get_type() == "HIL_STATE_QUATERNION"
        v = frames.enu_to_ned(vel)
        assert (m.vx, m.vy, m.vz) == tuple(_i16(c * 100.0) for c in v)
        if vel[0] == 0.125:  # ties round half to even: 12.5 -> 12, 37.5 -> 38, 62.5 -> 62
            assert (m.vx, m.vy, m.vz) == (38, 12, 62)
        if abs(vel[0]) >= 400.0:
            assert max(abs(m.vx), abs(m.vy), abs(m.vz)) == 32767
            assert m.true_airspeed == 65535
    # the time of the frame half-way between two microseconds (ties to even)
    for k in (1, 2, 3, 10, 11):
        t = (k + 0.5) / 1e6
        if t * 1e6 == k + 0.5:
            s[ly.S_T] = t
            got, t_us, _, _ = _encode_both(b, s)
            assert t_us == round(k + 0.5)


def test_a_flight_sends_the_same_frames_with_either_encoder(make_bridge):
    for kw in ({}, {"state_rate_hz": 50.0}):
        fast, ref = make_bridge(**kw), make_bridge(**kw)
        ref.frame_builder.compiled = False  # the Python encoder
        fast.frame_builder.build(fast.sim.read_sensor_array().tolist())  # as run() starts
        ref.frame_builder.build(ref.sim.read_sensor_array().tolist())
        assert fast.frame_builder.frame == ref.frame_builder.frame
        mocap = 0
        for k in range(1500):
            u = 0.62 if k < 700 else 0.5
            fast._u[:] = ref._u[:] = u
            fast.step()
            ref.step()
            assert fast.frame_builder.frame == ref.frame_builder.frame, k
            assert fast.frame_builder.t_us == ref.frame_builder.t_us
            mocap += len(fast.frame_builder.frame) > 200
        np.testing.assert_array_equal(fast.sim.X, ref.sim.X)
        assert fast.sim.X[2] > 1.0 and mocap > 500


def test_unpackable_values_take_the_python_path(make_bridge):
    b = make_bridge()
    b.step()
    s = b.sim.sensor_array
    base = s.copy()
    for idx, value, error in ((ly.S_TEMP, math.nan, None), (ly.S_ACC, math.inf, None),
                              (ly.S_PRESS, 1e39, OverflowError), (ly.S_T, math.nan, ValueError),
                              (ly.S_T, -1.0, struct.error)):
        s[:] = base
        s[idx] = value
        fi, ff = b.frame_builder.frame_i.copy(), b.frame_builder.frame_f.copy()
        fb = b.frame_builder
        n, _ = hilframe.encode_frame(b.sim.X, b.sim.aux, s, fb.frame_f, fb.frame_i, fb.buf)
        assert n == -1  # declined, nothing changed
        np.testing.assert_array_equal(b.frame_builder.frame_i, fi)
        np.testing.assert_array_equal(b.frame_builder.frame_f, ff)
        if error is None:
            b.frame_builder.build_reference(s.tolist())
            want = b.frame_builder.frame
            b.frame_builder.frame_i[:] = fi
            b.frame_builder.frame_f[:] = ff
            b.frame_builder.build(s)
            assert b.frame_builder.frame == want
        else:
            with pytest.raises(error):
                b.frame_builder.build_reference(s.tolist())
            b.frame_builder.frame_i[:] = fi
            b.frame_builder.frame_f[:] = ff
            with pytest.raises(error):
                b.frame_builder.build(s)
        b.frame_builder.frame_i[:] = fi
        b.frame_builder.frame_f[:] = ff
    s[:] = base
    X = b.sim.X
    X[ly.X_VEL] = math.inf  # round(inf) in HIL_STATE_QUATERNION
    b.frame_builder.frame_i[hilframe.FI_COUNTDOWN] = 0
    with pytest.raises(OverflowError):
        b.frame_builder.build(s)
