"""The autopilot's GCS link over real UDP on 127.0.0.1.

A :class:`GcsLink` runs in the test process with a real Commander, ParamStore and FlightCore
(no simulator: the commander is fed an estimate at rest on the ground); a raw pymavlink client
on its own socket plays the ground station. Sim time advances by the control period per step;
the wall clock handed to the link is synthetic (it advances with sim time unless a test moves
it), so rates and timeouts are exact and no test sleeps. Every loop is bounded in steps and in
real wall time. Frames: README "Conventions" (ENU/FLU inside, NED/FRD on the wire).
"""
from __future__ import annotations

import math
import socket
import struct
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from autopilot.commander import (RESULT_ACCEPTED, RESULT_DENIED, RESULT_TEMPORARILY_REJECTED,
                                 RESULT_UNSUPPORTED, Commander,
                                 CommanderParams, LandedState, Mode)
from autopilot.control import layout as cl
from autopilot.core import FlightCore
from autopilot.estimator import Q_G, Q_L
from autopilot.gcs.commands import QUIET_REFUSALS
from autopilot.gcs.commands import mode_from_do_set_mode, mode_from_set_mode
from autopilot.gcs.link import GcsLink
from autopilot.gcs.parameters import decode_param_value
from gcs_tools.mavclient import param_number
from autopilot.gcs.telemetry import CAPABILITIES, CAPABILITIES_PX4
from qball_common.frames import quat_from_euler as _quat_from_euler
from qball_common.frames import euler_enu_flu_to_ned_frd
from autopilot.params import MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32, ParamStore

DT_S = 0.004  # control period (250 Hz)
REAL_WALL_LIMIT_S = 10.0  # no single wait in this file may take longer in real time
NAN = math.nan
ORIGIN = (47.397742, 8.545594, 488.0)
GCS_SYSID, GCS_COMPID = 255, 190


class Client:
    """A raw pymavlink ground station on its own UDP socket."""

    def __init__(self, sysid: int = GCS_SYSID, compid: int = GCS_COMPID):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True

    @property
    def addr(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def frame(self, msg) -> bytes:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        return buf

    def send_raw(self, data: bytes, to) -> None:
        self.sock.sendto(data, to)

    def send(self, msg, to) -> None:
        self.send_raw(self.frame(msg), to)

    def drain(self) -> list:
        out = []
        while True:
            try:
                data, _ = self.sock.recvfrom(65535)
            except BlockingIOError:
                return out
            out += [m for m in self.mav.parse_buffer(data) or []
                    if not isinstance(m, mavlink.MAVLink_bad_data)]

    def close(self) -> None:
        self.sock.close()


class Bench:
    """Vehicle side (commander, params, flight core, link) + one client, stepped together."""

    def __init__(self, tlog_path=None, sysid: int = 1, signing=None, identity: str = "px4"):
        self.commander = Commander()
        self.core = FlightCore()
        self.params = ParamStore(self.core, self.commander)
        self.E = np.zeros(cl.N_EST)  # at rest on the ground at the origin, level, facing east
        self.estimate_ok = True
        self.t_s = 0.0
        self.wall_s = 100.0
        self.commander.update(self.t_s, DT_S, self.E, self.estimate_ok)
        self.client = Client()
        self.link = GcsLink(self.commander, self.params, self.core, sysid=sysid,
                            outputs=[self.client.addr], origin=ORIGIN, tlog_path=tlog_path,
                            signing=signing, identity=identity)
        self.received: list = []

    def step(self, n: int = 1, *, advance_sim: bool = True, wall_dt_s: float = DT_S) -> list:
        """n control steps: commander, link poll + update, client receive. Returns the new
        messages the client got."""
        new = []
        for _ in range(n):
            if advance_sim:
                self.t_s += DT_S
                self.commander.update(self.t_s, DT_S, self.E, self.estimate_ok)
            self.wall_s += wall_dt_s
            self.link.poll(self.wall_s)
            self.link.update(self.t_s, self.wall_s)
            new += self.client.drain()
        self.received += new
        return new

    def send(self, msg) -> None:
        self.client.send_raw(self.client.frame(msg), self.link.local_address)

    def wait_for(self, pred, max_steps: int = 200) -> list:
        """Step until a message satisfying ``pred`` arrived; returns everything received."""
        got = []
        deadline = time.monotonic() + REAL_WALL_LIMIT_S
        for _ in range(max_steps):
            got += self.step()
            if any(pred(m) for m in got):
                return got
            if time.monotonic() > deadline:
                break
        raise AssertionError(f"no matching message in {max_steps} steps; got "
                             f"{sorted({m.get_type() for m in got})}")

    def command(self, command: int, *params: float, is_int: bool = False, frame: int = 0,
                target: int = 1) -> tuple[int, list]:
        """Send COMMAND_LONG (or COMMAND_INT) and return (ack result, messages received)."""
        p = list(params) + [0.0] * (7 - len(params))
        if is_int:
            msg = self.client.mav.command_int_encode(target, 1, frame, command, 0, 0, *p[:4],
                                                     int(p[4]), int(p[5]), p[6])
        else:
            msg = self.client.mav.command_long_encode(target, 1, command, 0, *p)
        self.send(msg)
        got = self.wait_for(lambda m: is_ack(m, command))
        acks = [m for m in got if is_ack(m, command)]
        assert len(acks) == 1, f"command {command}: {len(acks)} acks"
        got += self.step(2)  # follow-up messages sent after the ACK
        return acks[0].result, got

    def heartbeat(self, mav_type: int = mavlink.MAV_TYPE_GCS) -> None:
        self.send(self.client.mav.heartbeat_encode(mav_type, mavlink.MAV_AUTOPILOT_INVALID,
                                                   0, 0, mavlink.MAV_STATE_ACTIVE))

    def close(self) -> None:
        self.link.close()
        self.client.close()


def is_ack(m, command: int) -> bool:
    return m.get_type() == "COMMAND_ACK" and m.command == command


def of_type(msgs, name: str) -> list:
    return [m for m in msgs if m.get_type() == name]


def texts(msgs) -> list[str]:
    return [m.text for m in of_type(msgs, "STATUSTEXT")]


@pytest.fixture
def bench():
    b = Bench()
    yield b
    b.close()


def f32(x: float) -> float:
    return float(np.float32(x))


# ------------------------------------------------------------------------- identity
@pytest.mark.parametrize("identity, autopilot", [("px4", mavlink.MAV_AUTOPILOT_PX4),
                                                 ("generic", mavlink.MAV_AUTOPILOT_GENERIC)])
def test_heartbeat_identifies_a_px4_encoded_quadrotor(identity, autopilot):
    bench = Bench(identity=identity)
    try:
        _check_heartbeat(bench, autopilot)
    finally:
        bench.close()


def _check_heartbeat(bench, autopilot):
    # Given a vehicle at rest, disarmed
    got = bench.wait_for(lambda m: m.get_type() == "HEARTBEAT")
    hb = of_type(got, "HEARTBEAT")[0]
    # Then the heartbeat says quadrotor, the identity's autopilot, custom mode in PX4 layout
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.type == mavlink.MAV_TYPE_QUADROTOR
    assert hb.autopilot == autopilot
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == mavlink.MAV_STATE_STANDBY
    assert hb.custom_mode == Mode.POSITION.custom_mode
    assert ((hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF) == (3, 0)  # POSCTL
    assert hb.mavlink_version == 3

    # When armed and switched to HOLD
    assert bench.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)[0] == RESULT_ACCEPTED
    bench.commander.request_mode(Mode.HOLD)
    bench.step(260)  # > 1 s of sim time: a fresh heartbeat
    hb = of_type(bench.received, "HEARTBEAT")[-1]
    # Then it is armed, active, in AUTO.LOITER (4, 3), with honest auto/guided flags
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_AUTO_ENABLED
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    assert hb.system_status == mavlink.MAV_STATE_ACTIVE
    assert ((hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF) == (4, 3)


def test_heartbeat_keeps_coming_while_the_simulation_is_frozen(bench):
    # Given a frozen simulation (sim time does not move) and 4.1 s of wall time
    bench.step()
    before = len(of_type(bench.received, "HEARTBEAT"))
    got = bench.step(41, advance_sim=False, wall_dt_s=0.1)
    # Then one heartbeat per wall second still goes out, and no sim-time telemetry
    assert len(of_type(got, "HEARTBEAT")) == 4
    assert before == 1
    assert not of_type(got, "ATTITUDE")


def test_autopilot_version_on_request_message_and_on_capabilities_request(bench):
    result, got = bench.command(mavlink.MAV_CMD_REQUEST_MESSAGE,
                                mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert result == RESULT_ACCEPTED
    (v,) = of_type(got, "AUTOPILOT_VERSION")
    for bit in (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT,
                mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
                mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2,
                mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,  # the px4 identity's
                mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED,
                mavlink.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION):  # DO_FLIGHTTERMINATION
        assert v.capabilities & bit
    assert not v.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    assert v.capabilities == CAPABILITIES_PX4
    assert v.uid != 0
    generic = Bench(identity="generic")
    try:
        r, got = generic.command(mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
        (g,) = of_type(got, "AUTOPILOT_VERSION")
        assert g.capabilities == CAPABILITIES  # C-cast: every parameter REAL32
        assert g.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
        assert not g.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    finally:
        generic.close()

    result, got = bench.command(mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
    assert result == RESULT_ACCEPTED
    (v2,) = of_type(got, "AUTOPILOT_VERSION")
    assert v2.uid == v.uid  # stable

    other = Bench(sysid=2)
    try:
        r, got = other.command(mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1, target=2)
        assert r == RESULT_ACCEPTED
        assert of_type(got, "AUTOPILOT_VERSION")[0].uid != v.uid  # one uid per vehicle
    finally:
        other.close()


# ------------------------------------------------------------------------ telemetry
def test_telemetry_rates_over_sim_time(bench):
    # When 10 s of sim time pass at 250 Hz
    n_steps = 2500
    bench.step(n_steps)
    duration_s = n_steps * DT_S
    counts: dict[str, int] = {}
    for m in bench.received:
        counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    # Then every stream ran at its default rate (within one message)
    expected_hz = {"HEARTBEAT": 1, "SYS_STATUS": 1, "ATTITUDE": 50, "ATTITUDE_QUATERNION": 50,
                   "LOCAL_POSITION_NED": 30, "GLOBAL_POSITION_INT": 10, "GPS_RAW_INT": 5,
                   "EXTENDED_SYS_STATE": 2, "SERVO_OUTPUT_RAW": 10, "MISSION_CURRENT": 1,
                   "HOME_POSITION": 0.5, "VFR_HUD": 4}
    for name, hz in expected_hz.items():
        assert abs(counts.get(name, 0) - hz * duration_s) <= 1, (name, counts.get(name))
    names: dict[str, int] = {}
    for m in of_type(bench.received, "NAMED_VALUE_FLOAT"):
        names[m.name] = names.get(m.name, 0) + 1
    assert set(names) == {"SWG_ALPHA", "SWG_BETA", "ERR_X", "ERR_Y", "ERR_Z", "DHAT_X",
                          "DHAT_Y", "DHAT_Z", "WNORM_X", "SAT", "ROPE"}
    assert all(abs(c - 10 * duration_s) <= 1 for c in names.values()), names
    assert bench.link.stats["tx_errors"] == 0


def test_telemetry_is_ned_frd_and_geodetic_about_the_origin(bench):
    # Given the vehicle 1 m east, 2 m north, 3 m up, moving north at 0.5 m/s, yawed 0
    # (facing east), pitched nose down by 0.1 rad (FLU), rolling at 0.2 rad/s, motors at 0.557
    bench.E[cl.E_POS:cl.E_POS + 3] = (1.0, 2.0, 3.0)
    bench.E[cl.E_VEL:cl.E_VEL + 3] = (0.0, 0.5, 0.0)
    bench.E[cl.E_EUL:cl.E_EUL + 3] = (0.0, 0.1, 0.0)
    bench.E[cl.E_OMEGA:cl.E_OMEGA + 3] = (0.2, 0.0, 0.3)
    bench.E[cl.E_ALPHA] = 0.05
    bench.core.E[:] = bench.E
    bench.core.D[cl.D_DHAT] = 0.7
    bench.core.u[:] = 0.557
    got = bench.step(30)
    lp = of_type(got, "LOCAL_POSITION_NED")[-1]
    # Then NED: x north, y east, z down
    assert (lp.x, lp.y, lp.z) == pytest.approx((2.0, 1.0, -3.0))
    assert (lp.vx, lp.vy, lp.vz) == pytest.approx((0.5, 0.0, 0.0))
    att = of_type(got, "ATTITUDE")[-1]
    # facing east = heading +90 deg; FLU nose-down pitch is a negative FRD pitch
    assert att.yaw == pytest.approx(math.pi / 2)
    assert att.pitch == pytest.approx(-0.1, abs=1e-6)
    assert (att.rollspeed, att.pitchspeed, att.yawspeed) == pytest.approx((0.2, 0.0, -0.3))
    gp = of_type(got, "GLOBAL_POSITION_INT")[-1]
    # east and north of the origin; 3 m above it and above home
    assert gp.lon > ORIGIN[1] * 1e7 and gp.lat > ORIGIN[0] * 1e7
    assert gp.relative_alt == 3000
    assert gp.alt == pytest.approx((ORIGIN[2] + 3.0) * 1000, abs=2)
    assert gp.hdg == 9000 and gp.vx == 50
    gps = of_type(got, "GPS_RAW_INT")[-1]
    assert gps.fix_type == mavlink.GPS_FIX_TYPE_3D_FIX and gps.satellites_visible == 12
    assert (gps.lat, gps.lon) == pytest.approx((gp.lat, gp.lon), abs=1)
    servo = of_type(got, "SERVO_OUTPUT_RAW")[-1]
    assert [servo.servo1_raw, servo.servo2_raw, servo.servo3_raw, servo.servo4_raw] == [1557] * 4
    nvf = {m.name: m.value for m in of_type(got, "NAMED_VALUE_FLOAT")}
    assert nvf["SWG_ALPHA"] == pytest.approx(0.05) and nvf["DHAT_X"] == pytest.approx(0.7)
    state = of_type(got, "EXTENDED_SYS_STATE")[-1]
    assert state.landed_state == int(LandedState.ON_GROUND)


def test_attitude_conversion_agrees_with_the_rotation_matrices():
    """The telemetry's attitude: R_ned_frd = P R_enu_flu F with P = R_ned_from_enu,
    F = R_flu_from_frd, as Euler angles and as the ATTITUDE_QUATERNION."""
    def rx(a):
        return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])

    def ry(a):
        return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])

    def rz(a):
        return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])

    def quat_matrix(w, x, y, z):
        return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                         [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                         [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])

    P = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1]])
    F = np.diag([1, -1, -1])
    rng = np.random.default_rng(7)
    for roll, pitch, yaw in rng.uniform([-1, -1, -math.pi], [1, 1, math.pi], (50, 3)):
        R_ned = P @ rz(yaw) @ ry(pitch) @ rx(roll) @ F
        r, p, y = euler_enu_flu_to_ned_frd(roll, pitch, yaw)
        assert np.allclose(rz(y) @ ry(p) @ rx(r), R_ned, atol=1e-12)
        assert np.allclose(quat_matrix(*_quat_from_euler(r, p, y)), R_ned, atol=1e-12)


def test_set_message_interval_changes_disables_and_restores_a_rate(bench):
    att = mavlink.MAVLINK_MSG_ID_ATTITUDE
    # When ATTITUDE is set to 10 Hz
    assert bench.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, att, 100_000)[0] == RESULT_ACCEPTED
    got = bench.step(500)  # 2 s
    assert abs(len(of_type(got, "ATTITUDE")) - 20) <= 1
    result, got = bench.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, att)
    assert result == RESULT_ACCEPTED
    assert of_type(got, "MESSAGE_INTERVAL")[0].interval_us == 100_000
    # a message the vehicle never streams: 0, "not available"; no message id at all: DENIED
    bat = mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR  # (no range finder)
    result, got = bench.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, bat)
    assert result == RESULT_ACCEPTED
    assert [(m.message_id, m.interval_us) for m in of_type(got, "MESSAGE_INTERVAL")] == [(bat, 0)]
    for bad in (-5, 1.5, math.nan, 2 ** 25):
        assert bench.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, bad)[0] == RESULT_DENIED
    # When disabled (-1): none; when 0: the default 50 Hz again
    assert bench.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, att, -1)[0] == RESULT_ACCEPTED
    assert not of_type(bench.step(250), "ATTITUDE")
    assert bench.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, att, 0)[0] == RESULT_ACCEPTED
    assert abs(len(of_type(bench.step(500), "ATTITUDE")) - 100) <= 1
    # HOME_POSITION, at 0.5 Hz by default (as PX4), can be streamed faster
    assert [(m.message_id, m.interval_us) for m in of_type(bench.command(
        mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_HOME_POSITION)[1],
        "MESSAGE_INTERVAL")] == [(mavlink.MAVLINK_MSG_ID_HOME_POSITION, 2_000_000)]
    assert bench.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                         mavlink.MAVLINK_MSG_ID_HOME_POSITION, 500_000)[0] == RESULT_ACCEPTED
    assert abs(len(of_type(bench.step(500), "HOME_POSITION")) - 4) <= 1
    # an interval MESSAGE_INTERVAL cannot report (int32 us) is refused, the stream unchanged
    for too_long in (2.0 ** 31, 3e9, 1e12):
        result, got = bench.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, att, too_long)
        assert result == RESULT_DENIED
    assert abs(len(of_type(bench.step(250), "ATTITUDE")) - 50) <= 1
    assert bench.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, att, 2_000_000_000)[0] == \
        RESULT_ACCEPTED  # a long but reportable one: GET answers with it
    (mi,) = of_type(bench.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, att)[1],
                    "MESSAGE_INTERVAL")
    assert mi.interval_us == 2_000_000_000
    assert bench.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, att, 0)[0] == RESULT_ACCEPTED


def _quat_matrix(w, x, y, z):
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def test_odometry_and_flight_information_stream_on_request_as_px4(bench):
    """ODOMETRY and FLIGHT_INFORMATION are off by default (PX4's normal mode), streamed on
    SET_MESSAGE_INTERVAL (MAVSDK's Info asks FLIGHT_INFORMATION at 1 Hz: it was refused) and
    sent on REQUEST_MESSAGE. ODOMETRY as PX4 fills it: LOCAL_NED position, the attitude
    quaternion of ATTITUDE_QUATERNION, the velocity in the body FRD frame (the child frame),
    FRD rates, unknown covariances; FLIGHT_INFORMATION's flight_uuid counts the armings."""
    E = bench.core.E
    E[cl.E_POS:cl.E_POS + 3] = (1.0, 2.0, 3.0)     # ENU
    E[cl.E_VEL:cl.E_VEL + 3] = (0.5, -0.2, 0.1)
    E[cl.E_EUL:cl.E_EUL + 3] = (0.1, -0.2, 0.7)    # roll, pitch, yaw of FLU in ENU
    E[cl.E_OMEGA:cl.E_OMEGA + 3] = (0.01, 0.02, -0.03)
    odo, fi = mavlink.MAVLINK_MSG_ID_ODOMETRY, mavlink.MAVLINK_MSG_ID_FLIGHT_INFORMATION
    assert not of_type(bench.step(250), "ODOMETRY")  # off by default
    (mi,) = of_type(bench.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, odo)[1],
                    "MESSAGE_INTERVAL")
    assert mi.interval_us == -1  # a stream of this vehicle, off
    assert bench.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, odo, 100_000)[0] == \
        RESULT_ACCEPTED
    got = bench.step(250)
    msgs = of_type(got, "ODOMETRY")
    assert abs(len(msgs) - 10) <= 1
    m = msgs[-1]
    assert (m.frame_id, m.child_frame_id) == (mavlink.MAV_FRAME_LOCAL_NED,
                                              mavlink.MAV_FRAME_BODY_FRD)
    assert (m.x, m.y, m.z) == pytest.approx((2.0, 1.0, -3.0), abs=1e-6)  # north, east, down
    aq = of_type(got, "ATTITUDE_QUATERNION")[-1]
    assert m.q == pytest.approx([aq.q1, aq.q2, aq.q3, aq.q4], abs=1e-6)
    R = _quat_matrix(*m.q)  # body FRD -> NED
    v_ned = np.array([-0.2, 0.5, -0.1])
    assert [m.vx, m.vy, m.vz] == pytest.approx(R.T @ v_ned, abs=1e-5)
    assert (m.rollspeed, m.pitchspeed, m.yawspeed) == pytest.approx((0.01, -0.02, 0.03),
                                                                    abs=1e-6)
    assert math.isnan(m.pose_covariance[0]) and math.isnan(m.velocity_covariance[0])
    assert (m.estimator_type, m.quality) == (mavlink.MAV_ESTIMATOR_TYPE_MOCAP, 100)
    # FLIGHT_INFORMATION on request, then streamed; flight_uuid 0 before the first arming
    result, got = bench.command(mavlink.MAV_CMD_REQUEST_MESSAGE, fi)
    assert result == RESULT_ACCEPTED
    (info,) = of_type(got, "FLIGHT_INFORMATION")
    assert info.flight_uuid == 0 and info.time_boot_ms == pytest.approx(bench.t_s * 1e3, abs=20)
    E[:] = 0.0
    E[cl.E_POS + 2] = 0.0
    assert bench.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, fi, 1_000_000)[0] == \
        RESULT_ACCEPTED
    assert bench.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)[0] == RESULT_ACCEPTED
    got = bench.step(300)
    assert [i.flight_uuid for i in of_type(got, "FLIGHT_INFORMATION")][-1:] == [1]


def test_refused_message_interval_requests_are_not_said_but_other_refusals_are(bench):
    """A refused SET_MESSAGE_INTERVAL / REQUEST_MESSAGE (a message this vehicle does not
    send: MAVSDK and QGC ask for several at connection) is answered by its COMMAND_ACK alone,
    as PX4; each was broadcast as a STATUSTEXT WARNING to every ground station. Other refusals
    are still said."""
    bat = mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR  # (no range finder)
    for command, params in ((mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (bat, 1_000_000)),
                            (mavlink.MAV_CMD_REQUEST_MESSAGE, (bat,)),
                            (mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, (-5,))):
        result, got = bench.command(command, *params)
        assert result == RESULT_DENIED
        assert not texts(got + bench.step(25)), texts(got)
    result, got = bench.command(mavlink.MAV_CMD_NAV_LAND)
    assert result == RESULT_DENIED and texts(got)  # "land: not armed"


def test_a_stream_asked_for_between_two_samples_keeps_to_its_grid_of_sim_time(bench):
    """Asked for at any sim time (the wall clock decides when a ground station's request
    arrives), a stream is sampled on the multiples of its interval only: the same samples at
    any speed. (It was sampled first at the request's time, off the grid.)"""
    att = mavlink.MAVLINK_MSG_ID_ATTITUDE
    for offset_steps in (1, 3, 25):  # 4, 12 and 100 ms: off and on the 100 ms grid
        bench.step(offset_steps)
        result, got = bench.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, att, 100_000)
        assert result == RESULT_ACCEPTED
        got += bench.step(250)
        stamps = [m.time_boot_ms for m in of_type(got, "ATTITUDE")]
        assert len(stamps) >= 9
        assert all(ms % 100 == 0 for ms in stamps), stamps
    assert bench.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, att, 0)[0] == RESULT_ACCEPTED


def test_statustext_carries_every_commander_message_and_chunks_long_ones(bench):
    long_text = "payload swing above the limit: " + "x" * 90
    bench.commander.say(mavlink.MAV_SEVERITY_WARNING, "short one")
    bench.commander.say(mavlink.MAV_SEVERITY_WARNING, long_text)
    got = of_type(bench.step(2), "STATUSTEXT")
    assert got[0].text == "short one" and got[0].id == 0
    chunks = got[1:]
    assert len(chunks) == 3 and len({c.id for c in chunks}) == 1 and chunks[0].id != 0
    assert [c.chunk_seq for c in chunks] == [0, 1, 2]
    assert "".join(c.text for c in chunks) == long_text
    assert not bench.commander.messages  # drained


# ----------------------------------------------------------------------- parameters
@pytest.mark.parametrize("identity", ["px4", "generic"])
def test_parameter_list_download_is_complete_with_unique_indices(identity):
    bench = Bench(identity=identity)
    try:
        _parameter_list_download(bench, identity)
    finally:
        bench.close()


def _parameter_list_download(bench, identity: str) -> None:
    bench.send(bench.client.mav.param_request_list_encode(1, 1))
    values = {}
    deadline = time.monotonic() + REAL_WALL_LIMIT_S
    for _ in range(500):
        for m in of_type(bench.step(), "PARAM_VALUE"):
            values[m.param_index] = m
        if len(values) == len(bench.params) or time.monotonic() > deadline:
            break
    count = len(bench.params)
    assert count > 50
    assert sorted(values) == list(range(count))
    assert all(m.param_count == count for m in values.values())
    assert [values[i].param_id for i in range(count)] == list(bench.params.names)
    assert len({m.param_id for m in values.values()}) == count
    integers = {n for n in bench.params.names if bench.params.spec(n).integer}
    assert {"CTL_VARIANT", "NAV_GCS_ACT"} <= integers
    for i, m in values.items():
        value = bench.params.get(m.param_id)
        if identity == "px4" and m.param_id in integers:
            # as PX4: INT32, the integer's bytes in the float field (autopilot.gcs.parameters)
            assert m.param_type == mavlink.MAV_PARAM_TYPE_INT32
            assert struct.unpack("<i", struct.pack("<f", m.param_value))[0] == value
        else:  # REAL32 holding the value: every parameter under the generic identity
            assert m.param_type == mavlink.MAV_PARAM_TYPE_REAL32
            assert m.param_value == f32(value)
    v = values[bench.params.index("CTL_VARIANT")]
    assert param_number(v) == 2.0  # either way, as the ground tools read it


def param_set(bench, name: str, value: float, ptype: int | None = None):
    """PARAM_SET of ``name`` in ``ptype`` (default: the parameter's own, INT32 for an integer
    one, its value C-cast)."""
    if ptype is None:
        ptype = (mavlink.MAV_PARAM_TYPE_INT32
                 if name in bench.params and bench.params.spec(name).integer
                 else mavlink.MAV_PARAM_TYPE_REAL32)
    bench.send(bench.client.mav.param_set_encode(1, 1, name.encode(), value, ptype))
    got = bench.wait_for(lambda m: m.get_type() in ("PARAM_VALUE", "PARAM_ERROR"))
    got += bench.step(2)
    return got


def echoed(got, name: str) -> list[float]:
    """The values of the PARAM_VALUE echoes of ``name`` (integers read C-cast or bytewise)."""
    return [param_number(m) for m in of_type(got, "PARAM_VALUE") if m.param_id == name]


def test_param_set_valid_values_are_applied_and_echoed(bench):
    got = param_set(bench, "POS_XY_K1", 2.5)
    assert echoed(got, "POS_XY_K1") == [2.5]
    assert not of_type(got, "PARAM_ERROR")
    assert bench.core.gains.get("POS_XY_K1") == 2.5
    # the float32 on the wire is read as its shortest decimal: 0.85f -> 0.85 exactly
    param_set(bench, "POS_XY_MU", 0.85)
    assert bench.core.gains.get("POS_XY_MU") == 0.85
    # a commander parameter lands in CommanderParams
    assert echoed(param_set(bench, "MPC_XY_VEL_MAX", 1.5), "MPC_XY_VEL_MAX") == [1.5]
    assert bench.commander.params.xy_speed_m_s == 1.5
    # the range's upper end survives float32 rounding (1.2f > 1.2)
    param_set(bench, "ATT_TILT_MAX", 1.2)
    assert bench.core.gains.get("ATT_TILT_MAX") == 1.2
    # the rope length reaches the estimator's model (sync_model)
    param_set(bench, "PAY_ROPE_LEN", 0.6)
    assert bench.core.Q[Q_L] == pytest.approx(0.6)
    # integers: INT32 C-cast (MAVProxy to a generic autopilot), bytewise (PX4's way: MAVSDK's
    # set_param_int, QGC, MAVProxy to PX4)
    param_set(bench, "CTL_VARIANT", 1.0)
    assert bench.core.gains.get("CTL_VARIANT") == 1.0
    bytewise_zero_or_one = struct.unpack("<f", struct.pack("<i", 0))[0]
    param_set(bench, "CTL_VARIANT", bytewise_zero_or_one, mavlink.MAV_PARAM_TYPE_INT32)
    assert bench.core.gains.get("CTL_VARIANT") == 0.0
    got = param_set(bench, "NAV_GCS_ACT", struct.unpack("<f", struct.pack("<i", 2))[0],
                    mavlink.MAV_PARAM_TYPE_INT32)
    assert echoed(got, "NAV_GCS_ACT") == [2.0]
    assert of_type(got, "PARAM_VALUE")[-1].param_type == mavlink.MAV_PARAM_TYPE_INT32  # (px4)
    assert bench.commander.params.gcs_loss_action == 2


@pytest.mark.parametrize("name, bad", [("POS_XY_K1", NAN), ("POS_XY_K1", math.inf),
                                       ("POS_XY_K1", 100.0), ("CTL_VARIANT", 1.5),
                                       ("MIS_TAKEOFF_ALT", -1.0)])
def test_param_set_invalid_values_echo_the_old_value(bench, name, bad):
    old = bench.params.get(name)
    got = param_set(bench, name, bad)
    assert echoed(got, name) == [f32(old)]
    assert bench.params.get(name) == old
    assert any(name in t for t in texts(got))  # the reason, as STATUSTEXT
    # and the parameter protocol's own answer, before the legacy echo
    (err,) = of_type(got, "PARAM_ERROR")
    assert (err.param_id, err.param_index, err.error) == (
        name, bench.params.index(name), mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE)
    kinds = [m.get_type() for m in got if m.get_type() in ("PARAM_ERROR", "PARAM_VALUE")]
    assert kinds == ["PARAM_ERROR", "PARAM_VALUE"]


@pytest.mark.parametrize("name, value, param_type, type_name", [
    ("MPC_XY_VEL_MAX", struct.unpack("<f", struct.pack("<i", 3))[0], mavlink.MAV_PARAM_TYPE_INT32,
     "INT32"),
    ("MPC_XY_VEL_MAX", 1.5, mavlink.MAV_PARAM_TYPE_REAL64, "REAL64"),
    ("MPC_XY_VEL_MAX", 1.5, mavlink.MAV_PARAM_TYPE_UINT8, "UINT8"),
    ("MPC_XY_VEL_MAX", 1.5, 99, "99"),
    ("CTL_VARIANT", 1.0, 99, "99"),
    ("CTL_VARIANT", 1.0, mavlink.MAV_PARAM_TYPE_REAL64, "REAL64"),
    # an integer parameter as REAL32 or another integer type: as PX4, not taken (before, the
    # px4 identity took them, and a GCS that worked here failed on PX4; found by review)
    ("CTL_VARIANT", 1.0, mavlink.MAV_PARAM_TYPE_REAL32, "REAL32"),
    ("NAV_GCS_ACT", 2.0, mavlink.MAV_PARAM_TYPE_INT8, "INT8"),
])
def test_param_set_of_the_wrong_type_is_not_taken(bench, name, value, param_type, type_name):
    # as PX4: a real parameter set as an integer (its bytes would be another number), an
    # integer one set in another type, or an unknown type is not set; the old value is echoed
    # with the reason (found by review)
    old = bench.params.get(name)
    got = param_set(bench, name, value, param_type)
    assert echoed(got, name) == [f32(old)] and bench.params.get(name) == old
    # (one STATUSTEXT in chunks of 50 characters)
    assert f"param {name}: param_type {type_name} does not match" in "".join(texts(got))
    # and the parameter protocol's answer before the echo (common.xml MAV_PARAM_ERROR: 6 a
    # type no parameter is stored in, 7 one this parameter is not; found by review)
    (err,) = of_type(got, "PARAM_ERROR")
    assert err.param_id == name and err.param_index == bench.params.index(name)
    assert err.error == (6 if type_name in ("REAL64", "99") else 7)
    kinds = [m.get_type() for m in got if m.get_type() in ("PARAM_ERROR", "PARAM_VALUE")]
    assert kinds == ["PARAM_ERROR", "PARAM_VALUE"]


def test_the_generic_identity_takes_an_integer_parameter_in_any_integer_type_or_real32():
    # as ArduPilot, which reads the value in the parameter's own type
    bench = Bench(identity="generic")
    try:
        for value, ptype in ((1.0, mavlink.MAV_PARAM_TYPE_REAL32),
                             (0.0, mavlink.MAV_PARAM_TYPE_INT8),
                             (1.0, mavlink.MAV_PARAM_TYPE_INT32)):
            got = param_set(bench, "CTL_VARIANT", value, ptype)
            assert echoed(got, "CTL_VARIANT") == [value]
            assert bench.core.gains.get("CTL_VARIANT") == value
        got = param_set(bench, "POS_XY_K1", 2.5, mavlink.MAV_PARAM_TYPE_INT32)
        assert echoed(got, "POS_XY_K1") != [2.5]  # a real one still takes REAL32 only
    finally:
        bench.close()


def test_param_set_of_an_unknown_name_gets_param_error_and_reads_work(bench):
    got = param_set(bench, "NO_SUCH_PARAM", 1.0)
    (err,) = of_type(got, "PARAM_ERROR")
    assert err.param_id == "NO_SUCH_PARAM" and err.error == mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST
    assert not echoed(got, "NO_SUCH_PARAM")
    # PARAM_REQUEST_READ by name and by index
    bench.send(bench.client.mav.param_request_read_encode(1, 1, b"MPC_LAND_SPEED", -1))
    got = bench.wait_for(lambda m: m.get_type() == "PARAM_VALUE")
    (pv,) = of_type(got, "PARAM_VALUE")
    assert pv.param_index == bench.params.index("MPC_LAND_SPEED")
    assert pv.param_value == f32(bench.commander.params.land_speed_m_s)
    bench.send(bench.client.mav.param_request_read_encode(1, 1, b"", 0))
    got = bench.wait_for(lambda m: m.get_type() == "PARAM_VALUE")
    assert of_type(got, "PARAM_VALUE")[0].param_id == bench.params.names[0]
    # an index below -1 is no parameter (-1 means "by name"): the error echoes it
    bench.send(bench.client.mav.param_request_read_encode(1, 1, b"MPC_LAND_SPEED", -2))
    got = bench.wait_for(lambda m: m.get_type() in ("PARAM_VALUE", "PARAM_ERROR"))
    (err,) = of_type(got, "PARAM_ERROR")
    assert err.param_index == -2 and err.error == mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST
    assert not of_type(got, "PARAM_VALUE")


def test_int_param_decoding_rule():
    as_float = struct.unpack("<f", struct.pack("<i", 3))[0]
    assert decode_param_value(as_float, mavlink.MAV_PARAM_TYPE_INT32) == 3.0  # bytewise
    assert decode_param_value(3.0, mavlink.MAV_PARAM_TYPE_INT32) == 3.0  # C-cast
    assert decode_param_value(0.1, mavlink.MAV_PARAM_TYPE_REAL32) == 0.1
    assert math.isnan(decode_param_value(NAN, mavlink.MAV_PARAM_TYPE_REAL32))


# ------------------------------------------------------------------------- commands
@pytest.fixture
def generic_bench():
    b = Bench(identity="generic")
    yield b
    b.close()


def test_every_command_gets_the_expected_ack(generic_bench):
    # the generic identity: NAV_TAKEOFF's param7 is metres above home, takeoff needs an arm
    bench = generic_bench
    cmd = mavlink
    table = [  # (what, command, params, expected result), run in this order
        ("arm NaN", cmd.MAV_CMD_COMPONENT_ARM_DISARM, (NAN,), RESULT_DENIED),
        ("arm 2", cmd.MAV_CMD_COMPONENT_ARM_DISARM, (2.0,), RESULT_DENIED),
        ("takeoff disarmed", cmd.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, NAN, NAN, NAN, 1.0),
         RESULT_DENIED),
        ("arm", cmd.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), RESULT_ACCEPTED),
        ("takeoff inf", cmd.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, math.inf), RESULT_DENIED),
        ("takeoff below home", cmd.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, -1.0),
         RESULT_DENIED),
        ("takeoff default", cmd.MAV_CMD_NAV_TAKEOFF, (NAN,) * 7, RESULT_ACCEPTED),
        ("land", cmd.MAV_CMD_NAV_LAND, (), RESULT_ACCEPTED),
        ("rtl", cmd.MAV_CMD_NAV_RETURN_TO_LAUNCH, (), RESULT_ACCEPTED),
        ("mission start, no mission", cmd.MAV_CMD_MISSION_START, (0, 0), RESULT_DENIED),
        ("speed 2 m/s", cmd.MAV_CMD_DO_CHANGE_SPEED, (1, 2.0, -1), RESULT_ACCEPTED),
        ("speed -5", cmd.MAV_CMD_DO_CHANGE_SPEED, (1, -5.0, -1), RESULT_DENIED),
        ("speed NaN", cmd.MAV_CMD_DO_CHANGE_SPEED, (1, NAN, -1), RESULT_DENIED),
        ("speed type 7", cmd.MAV_CMD_DO_CHANGE_SPEED, (7, 1.0, -1), RESULT_DENIED),
        ("speed too fast", cmd.MAV_CMD_DO_CHANGE_SPEED, (1, 1000.0, -1), RESULT_ACCEPTED),
        ("speed 0", cmd.MAV_CMD_DO_CHANGE_SPEED, (1, 0.0, -1), RESULT_DENIED),
        ("request version", cmd.MAV_CMD_REQUEST_MESSAGE, (148,), RESULT_ACCEPTED),
        ("request home", cmd.MAV_CMD_REQUEST_MESSAGE, (242,), RESULT_ACCEPTED),
        ("request unknown msg", cmd.MAV_CMD_REQUEST_MESSAGE, (60000,), RESULT_DENIED),
        ("request NaN msg", cmd.MAV_CMD_REQUEST_MESSAGE, (NAN,), RESULT_DENIED),
        ("interval ok", cmd.MAV_CMD_SET_MESSAGE_INTERVAL, (32, 50_000), RESULT_ACCEPTED),
        ("interval bad id", cmd.MAV_CMD_SET_MESSAGE_INTERVAL, (60000, 50_000), RESULT_DENIED),
        ("interval NaN", cmd.MAV_CMD_SET_MESSAGE_INTERVAL, (32, NAN), RESULT_DENIED),
        ("capabilities", cmd.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, (1,), RESULT_ACCEPTED),
        ("get home", cmd.MAV_CMD_GET_HOME_POSITION, (), RESULT_ACCEPTED),
        ("protocol version", cmd.MAV_CMD_REQUEST_PROTOCOL_VERSION, (1,), RESULT_ACCEPTED),
        ("set mode NaN", cmd.MAV_CMD_DO_SET_MODE, (NAN, 4, 3), RESULT_DENIED),
        ("unknown command", 31000, (), RESULT_UNSUPPORTED),
        ("disarm on the ground", cmd.MAV_CMD_COMPONENT_ARM_DISARM, (0.0,), RESULT_ACCEPTED),
    ]
    for what, command, params, expected in table:
        result, got = bench.command(command, *params)
        assert result == expected, what
        if expected == RESULT_DENIED and command not in QUIET_REFUSALS:
            assert texts(got), f"{what}: the reason goes out as STATUSTEXT"
        elif expected == RESULT_DENIED:  # message intervals and requests: the ACK alone
            assert not texts(got), f"{what}: a client's probing is not broadcast"
        if what == "takeoff default":
            assert bench.commander.mode == Mode.TAKEOFF
            assert bench.commander.target[2] == pytest.approx(bench.params.get("MIS_TAKEOFF_ALT"))
        if what == "speed 2 m/s":  # the flight's speed; the parameter (the limit) unchanged
            assert bench.commander.speed_limits()[0] == min(2.0, bench.params.get(
                "MPC_XY_VEL_MAX"))
            assert bench.params.get("MPC_XY_VEL_MAX") == bench.params.spec(
                "MPC_XY_VEL_MAX").default
            assert not echoed(got, "MPC_XY_VEL_MAX")
        if what == "speed too fast":  # as PX4: at most the limit, and said so
            assert bench.commander.speed_limits()[0] == bench.params.get("MPC_XY_VEL_MAX")
            assert any("above MPC_XY_VEL_MAX" in t for t in texts(got))
        if what == "request home":
            assert of_type(got, "HOME_POSITION")
    assert not bench.commander.armed
    assert bench.commander.speed_cmd == {}  # DO_CHANGE_SPEED lasts one flight
    assert bench.link.stats["rx_bad"] == 0


def test_flight_termination_cuts_the_motors_and_locks_arming_until_a_restart(bench):
    """DO_FLIGHTTERMINATION (MAVSDK's terminate()): as PX4, motors off at once, in the air
    too, and no arming afterwards, forced or not; param1 <= 0.5 changes nothing."""
    cmd = mavlink
    assert bench.command(cmd.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)[0] == RESULT_ACCEPTED
    assert bench.command(cmd.MAV_CMD_DO_FLIGHTTERMINATION, 0.0)[0] == RESULT_ACCEPTED
    assert bench.commander.armed
    assert bench.command(cmd.MAV_CMD_DO_FLIGHTTERMINATION, NAN)[0] == RESULT_DENIED
    result, got = bench.command(cmd.MAV_CMD_DO_FLIGHTTERMINATION, 1.0)
    assert result == RESULT_ACCEPTED and not bench.commander.armed
    assert any("flight termination" in t for t in texts(got + bench.step(2)))
    for force in (0.0, 21196.0):
        result, got = bench.command(cmd.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, force)
        assert result == RESULT_DENIED and not bench.commander.armed
        assert any("restart or reboot the autopilot" in t for t in texts(got))
    # nor does a takeoff or a mode other than POSCTL get accepted on it
    assert bench.command(cmd.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, 1.0)[0] == \
        RESULT_DENIED
    assert bench.command(cmd.MAV_CMD_DO_SET_MODE, cmd.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4,
                         6)[0] == RESULT_DENIED  # AUTO.LAND
    assert bench.commander.mode == Mode.POSITION


def test_a_reboot_command_lifts_a_flight_termination_and_keeps_parameters_and_mission(bench):
    """PREFLIGHT_REBOOT_SHUTDOWN (246; MAVSDK's reboot()) as PX4 answers it: param1 0 does
    nothing, 1 reboots when disarmed and is DENIED when armed, other values DENIED. A reboot
    starts the flight logic again: the flight termination's lock is lifted (before, only
    killing the process did), the mode is POSCTL, and the parameters and the stored mission
    are kept, as PX4 keeps them in storage."""
    cmd = mavlink
    reboot = cmd.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN
    bench.params.set("MPC_XY_VEL_MAX", 1.5)
    from autopilot.mission.items import StoredItem
    item = StoredItem.from_msg(cmd.MAVLink_mission_item_int_message(
        1, 1, 0, cmd.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, cmd.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0,
        NAN, int(ORIGIN[0] * 1e7), int(ORIGIN[1] * 1e7), 1.0))
    bench.link.missions.store.replace([item])
    assert bench.command(cmd.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)[0] == RESULT_ACCEPTED
    result, got = bench.command(reboot, 1.0)
    assert result == RESULT_DENIED and bench.commander.armed
    assert any("disarm first" in t for t in texts(got))
    assert bench.command(cmd.MAV_CMD_DO_FLIGHTTERMINATION, 1.0)[0] == RESULT_ACCEPTED
    assert bench.command(cmd.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)[0] == RESULT_DENIED
    assert bench.command(reboot, 0.0)[0] == RESULT_ACCEPTED  # nothing: still locked
    assert bench.command(cmd.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)[0] == RESULT_DENIED
    for bad in (2.0, 3.0, 1.5, NAN):
        assert bench.command(reboot, bad)[0] == RESULT_DENIED
    result, got = bench.command(reboot, 1.0)
    assert result == RESULT_ACCEPTED
    assert any("autopilot restarted" in t for t in texts(got + bench.step(5)))
    assert bench.commander.failsafe == "" and bench.commander.mode == Mode.POSITION
    bench.step(50)  # the estimate again
    assert bench.command(cmd.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)[0] == RESULT_ACCEPTED
    assert bench.params.get("MPC_XY_VEL_MAX") == pytest.approx(1.5)
    assert len(bench.link.missions.store) == 1
    assert bench.commander.flights == 2  # FLIGHT_INFORMATION's flight_uuid goes on


def test_an_accepted_arm_is_dated_by_a_system_time_right_after_its_ack(bench):
    bench.step(25)  # sim time 0.1 s
    t_sent_s = bench.t_s
    result, got = bench.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    assert result == RESULT_ACCEPTED
    k = next(i for i, m in enumerate(got) if is_ack(m, mavlink.MAV_CMD_COMPONENT_ARM_DISARM))
    after = [m for m in got[k + 1:] if m.get_srcSystem() == 1]
    # the vehicle's next message is SYSTEM_TIME: sim time in ms, no wall-clock date
    assert after and after[0].get_type() == "SYSTEM_TIME"
    assert after[0].time_unix_usec == 0
    # of the control step that accepted it: between the sending and the ACK's arrival
    assert round(1000 * t_sent_s) <= after[0].time_boot_ms <= round(1000 * bench.t_s)
    # a refused arm (already armed: accepted again, no new date) and a disarm send none
    result, got = bench.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)
    assert result == RESULT_ACCEPTED
    assert "SYSTEM_TIME" not in [m.get_type() for m in got]
    # and SYSTEM_TIME can be asked for (REQUEST_MESSAGE 2)
    result, got = bench.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 2)
    assert result == RESULT_ACCEPTED and "SYSTEM_TIME" in [m.get_type() for m in got]


def test_command_int_takeoff_in_a_relative_altitude_frame(bench):
    assert bench.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)[0] == RESULT_ACCEPTED
    result, _ = bench.command(mavlink.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, 0, 0, 2.5,
                              is_int=True, frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
    assert result == RESULT_ACCEPTED
    assert bench.commander.target[2] == pytest.approx(2.5)
    # AMSL frame: 1.5 m above the origin's altitude
    result, _ = bench.command(mavlink.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, 0, 0, ORIGIN[2] + 1.5,
                              is_int=True, frame=mavlink.MAV_FRAME_GLOBAL_INT)
    assert result == RESULT_ACCEPTED
    assert bench.commander.target[2] == pytest.approx(1.5)
    result, _ = bench.command(31001, is_int=True)
    assert result == RESULT_UNSUPPORTED


def test_arming_is_denied_without_an_estimate_and_accepted_with_one(bench):
    # Given no position estimate (motion capture not seen)
    bench.estimate_ok = False
    bench.step()
    result, got = bench.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    # refused for now (it may pass later: TEMPORARILY_REJECTED, as PX4 answers a failed check)
    assert result == RESULT_TEMPORARILY_REJECTED
    assert any("estimate" in t for t in texts(got))
    assert not bench.commander.armed
    # When the estimate is valid
    bench.estimate_ok = True
    bench.step()
    result, got = bench.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert result == RESULT_ACCEPTED
    assert bench.commander.armed
    assert "armed" in texts(got)
    hb = bench.wait_for(lambda m: m.get_type() == "HEARTBEAT" and
                        m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED, max_steps=300)
    assert hb


# -------------------------------------------------------------------------- modes
def test_do_set_mode_rule():
    cm = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    mavsdk = [  # PX4 numbers, unused parameters NaN
        ((cm, 4, 4), Mode.MISSION), ((cm, 4, 3), Mode.HOLD), ((cm, 6, 0), Mode.OFFBOARD),
        ((cm, 3, 0), Mode.POSITION), ((cm | 128, 4, 6), Mode.LAND), ((cm, 4, 2), Mode.TAKEOFF)]
    for (p1, p2, p3), mode in mavsdk:
        assert mode_from_do_set_mode([p1, p2, p3, NAN, NAN, NAN, NAN])[0] == mode
    mavproxy = [(3, Mode.MISSION), (4, Mode.OFFBOARD), (5, Mode.HOLD), (6, Mode.RTL),
                (9, Mode.LAND)]  # ArduCopter numbers, zeros
    for number, mode in mavproxy:
        assert mode_from_do_set_mode([cm, number, 0, 0, 0, 0, 0])[0] == mode
    assert mode_from_do_set_mode([cm, 4, 5, 0, 0, 0, 0])[0] == Mode.RTL  # sub != 0: PX4
    assert mode_from_do_set_mode([0, 4, 3, 0, 0, 0, 0])[0] is None  # no custom flag
    assert mode_from_do_set_mode([cm, 42, 0, 0, 0, 0, 0])[0] is None
    assert mode_from_set_mode(cm, Mode.HOLD.custom_mode)[0] == Mode.HOLD
    assert mode_from_set_mode(cm, 6)[0] == Mode.RTL
    # the px4 identity: always PX4 numbers, as pymavlink's set_mode_px4 (MAVProxy) and QGC
    # send them to a PX4 autopilot: (main, 0) with zeros is POSCTL / OFFBOARD, not ArduCopter
    px4 = [((cm, 3, 0), Mode.POSITION), ((cm, 6, 0), Mode.OFFBOARD), ((cm, 4, 3), Mode.HOLD),
           ((cm | 28, 4, 4), Mode.MISSION), ((cm, 4, 6), Mode.LAND), ((cm, 4, 5), Mode.RTL)]
    for (p1, p2, p3), mode in px4:
        assert mode_from_do_set_mode([p1, p2, p3, 0, 0, 0, 0], px4_only=True)[0] == mode
    assert mode_from_do_set_mode([cm, 9, 0, 0, 0, 0, 0], px4_only=True)[0] is None
    # AUTO (4) without a sub mode is the mission, as PX4's commander takes it (it was HOLD:
    # found by review)
    assert mode_from_do_set_mode([cm, 4, 0, 0, 0, 0, 0], px4_only=True)[0] == Mode.MISSION
    assert mode_from_set_mode(cm, 4 << 16, px4_only=True)[0] == Mode.MISSION
    assert mode_from_set_mode(cm, 9, px4_only=True)[0] is None
    assert mode_from_set_mode(cm, Mode.RTL.custom_mode, px4_only=True)[0] == Mode.RTL
    # the px4 identity reads a base mode without the custom flag as PX4's commander does
    # (it was DENIED: found by review); the generic one refuses it, as ArduPilot
    F = mavlink
    base = [(F.MAV_MODE_FLAG_AUTO_ENABLED, Mode.MISSION),
            (F.MAV_MODE_AUTO_ARMED, Mode.MISSION),  # the MAV_MODE enum, the armed flag in it
            (F.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | F.MAV_MODE_FLAG_GUIDED_ENABLED,
             Mode.POSITION),
            (F.MAV_MODE_GUIDED_DISARMED, Mode.POSITION),
            (F.MAV_MODE_MANUAL_DISARMED, Mode.POSITION),  # flown as position hold (no sticks)
            (F.MAV_MODE_STABILIZE_DISARMED, Mode.POSITION), (0, None),
            (F.MAV_MODE_FLAG_SAFETY_ARMED, None)]
    for flags, mode in base:
        assert mode_from_do_set_mode([flags, 0, 0, 0, 0, 0, 0], px4_only=True)[0] == mode, flags
        assert mode_from_set_mode(flags, 0, px4_only=True)[0] == mode, flags
        assert mode_from_do_set_mode([flags, 0, 0, 0, 0, 0, 0])[0] is None
        assert mode_from_set_mode(flags, 0)[0] is None
    for bad in (NAN, 256.0, -1.0, 1.5):
        assert mode_from_do_set_mode([bad, 4, 4, 0, 0, 0, 0], px4_only=True)[0] is None


def test_px4_identity_takes_off_from_the_ground_as_qgc_commands_it(bench):
    # QGC's PX4 take-off: NAV_TAKEOFF (COMMAND_LONG, param7 = AMSL altitude) while disarmed,
    # then the arm; the vehicle climbs to that altitude above home at the arm
    amsl_m = ORIGIN[2] + 1.7
    result, _ = bench.command(mavlink.MAV_CMD_NAV_TAKEOFF, -1, 0, 0, NAN, NAN, NAN, amsl_m)
    assert result == RESULT_ACCEPTED
    assert bench.commander.mode == Mode.TAKEOFF and not bench.commander.armed
    assert bench.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)[0] == RESULT_ACCEPTED
    bench.step(2)
    assert bench.commander.mode == Mode.TAKEOFF
    assert bench.commander.target[2] == pytest.approx(1.7, abs=1e-4)  # float32 of an AMSL alt
    # a value below home's AMSL altitude is metres above home (MAVProxy's "takeoff 1"),
    # AMSL more than 50 m above home is refused
    result, got = bench.command(mavlink.MAV_CMD_NAV_TAKEOFF, -1, 0, 0, NAN, NAN, NAN, 1.2)
    assert result == RESULT_ACCEPTED
    assert bench.commander.target[2] == pytest.approx(1.2)
    result, got = bench.command(mavlink.MAV_CMD_NAV_TAKEOFF, -1, 0, 0, NAN, NAN, NAN,
                                ORIGIN[2] + 60.0)
    assert result == RESULT_DENIED and any("above 50 m" in t for t in texts(got))


def test_do_set_mode_both_encodings_reach_the_right_mode(generic_bench):
    bench = generic_bench  # ArduCopter numbers are understood under the generic identity only
    cm = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    set_mode = mavlink.MAV_CMD_DO_SET_MODE
    assert bench.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)[0] == RESULT_ACCEPTED
    steps = [  # (params as the client sends them, expected result, expected mode)
        ((cm | 128, 4, 3, NAN, NAN, NAN, NAN), RESULT_ACCEPTED, Mode.HOLD),  # MAVSDK hold
        ((cm | 128, 3, 0, NAN, NAN, NAN, NAN), RESULT_ACCEPTED, Mode.POSITION),  # MAVSDK posctl
        ((cm, 5, 0, 0, 0, 0, 0), RESULT_ACCEPTED, Mode.HOLD),  # MAVProxy LOITER
        ((cm, 3, 0, 0, 0, 0, 0), RESULT_DENIED, Mode.HOLD),  # MAVProxy AUTO: no mission
        ((cm, 6, 0, 0, 0, 0, 0), RESULT_ACCEPTED, Mode.RTL),  # MAVProxy RTL
        ((cm, 9, 0, 0, 0, 0, 0), RESULT_ACCEPTED, Mode.LAND),  # MAVProxy LAND
        ((cm | 128, 4, 2, NAN, NAN, NAN, NAN), RESULT_ACCEPTED, Mode.TAKEOFF),  # MAVSDK takeoff
        ((cm | 128, 4, 4, NAN, NAN, NAN, NAN), RESULT_DENIED, Mode.TAKEOFF),  # start_mission
    ]
    for params, result, mode in steps:
        got_result, got = bench.command(set_mode, *params)
        assert got_result == result, params
        # the mode was entered (RTL at home hands over to LAND at once: see the STATUSTEXT)
        assert bench.commander.mode == mode or f"mode {mode.name}" in texts(got), params
    # the heartbeat reports the PX4 encoding of the mode
    hb = of_type(bench.step(260), "HEARTBEAT")[-1]
    assert hb.custom_mode == Mode.TAKEOFF.custom_mode
    # old clients: the SET_MODE message, answered by a COMMAND_ACK for message 11
    bench.send(bench.client.mav.set_mode_encode(1, cm, Mode.HOLD.custom_mode))
    got = bench.wait_for(lambda m: is_ack(m, mavlink.MAVLINK_MSG_ID_SET_MODE))
    assert of_type(got, "COMMAND_ACK")[0].result == RESULT_ACCEPTED
    assert bench.commander.mode == Mode.HOLD
    bench.send(bench.client.mav.set_mode_encode(1, cm, 9))  # ArduCopter LAND
    bench.wait_for(lambda m: is_ack(m, mavlink.MAVLINK_MSG_ID_SET_MODE))
    assert bench.commander.mode == Mode.LAND
    # addressed to another system: ignored; broadcast (target_system 0): obeyed, as any message
    bench.send(bench.client.mav.set_mode_encode(2, cm, Mode.HOLD.custom_mode))
    assert not any(is_ack(m, mavlink.MAVLINK_MSG_ID_SET_MODE) for m in bench.step(50))
    assert bench.commander.mode != Mode.HOLD
    bench.send(bench.client.mav.set_mode_encode(0, cm, Mode.HOLD.custom_mode))
    got = bench.wait_for(lambda m: is_ack(m, mavlink.MAVLINK_MSG_ID_SET_MODE))
    assert of_type(got, "COMMAND_ACK")[0].result == RESULT_ACCEPTED
    assert bench.commander.mode == Mode.HOLD


# -------------------------------------------------------------- other protocols
def test_a_ping_to_every_system_is_answered_to_its_sender_and_an_answer_is_not(bench):
    """(found by review: PING went unanswered, MAVLink 1 and 2, where PX4 answers it)"""
    bench.send(bench.client.mav.ping_encode(123456789, 42, 0, 0))
    got = of_type(bench.wait_for(lambda m: m.get_type() == "PING"), "PING")
    assert [(m.time_usec, m.seq, m.target_system, m.target_component) for m in got] == \
        [(123456789, 42, bench.client.mav.srcSystem, bench.client.mav.srcComponent)]
    # a PING addressed to the vehicle would be an answer to one of its own: no reply
    bench.send(bench.client.mav.ping_encode(5, 43, 1, 1))
    assert not of_type(bench.step(20), "PING")


def test_timesync_is_answered_with_a_nonzero_clock_and_answers_are_not_answered():
    """TIMESYNC: a request (tc1 0) is answered with ts1 echoed and the vehicle's clock in tc1,
    which is never 0, also at sim time 0 (an answer with tc1 0 would be a request); a message
    that is an answer (tc1 not 0) gets no reply."""
    bench = Bench()
    try:
        assert bench.link.t_s == 0.0
        bench.send(bench.client.mav.timesync_encode(0, 123456789))
        got = of_type(bench.wait_for(lambda m: m.get_type() == "TIMESYNC"), "TIMESYNC")
        assert [(m.ts1, m.tc1 > 0) for m in got] == [(123456789, True)]
        assert got[0].tc1 < 1e9 * (bench.link.t_s + 1.0)  # sim ns, not wall
        bench.send(bench.client.mav.timesync_encode(5, 987654321))
        assert not of_type(bench.step(100), "TIMESYNC")
    finally:
        bench.close()


def ftp_request(seq: int, opcode: int, data: bytes = b"", session: int = 0) -> list[int]:
    header = struct.pack("<HBBBBBBI", seq, session, opcode, len(data), 0, 0, 0, 0)
    payload = header + data
    return list(payload + bytes(251 - len(payload)))


@pytest.mark.parametrize("opcode, reply, error", [
    (mavlink.MAV_FTP_OPCODE_OPENFILERO, mavlink.MAV_FTP_OPCODE_NAK, mavlink.MAV_FTP_ERR_FILENOTFOUND),
    (mavlink.MAV_FTP_OPCODE_LISTDIRECTORY, mavlink.MAV_FTP_OPCODE_NAK, mavlink.MAV_FTP_ERR_FILENOTFOUND),
    (mavlink.MAV_FTP_OPCODE_READFILE, mavlink.MAV_FTP_OPCODE_NAK, mavlink.MAV_FTP_ERR_INVALIDSESSION),
    (mavlink.MAV_FTP_OPCODE_RESETSESSION, mavlink.MAV_FTP_OPCODE_ACK, None),
])
def test_mavlink_ftp_requests_are_answered_at_once(bench, opcode, reply, error):
    # Given MAVProxy asking for the parameter file over FTP
    bench.send(bench.client.mav.file_transfer_protocol_encode(
        0, 1, 1, ftp_request(41, opcode, b"@PARAM/param.pck")))
    got = bench.wait_for(lambda m: m.get_type() == "FILE_TRANSFER_PROTOCOL")
    (m,) = of_type(got, "FILE_TRANSFER_PROTOCOL")
    assert (m.target_system, m.target_component) == (GCS_SYSID, GCS_COMPID)
    seq, _session, op, size, req_op, _b, _p, _off = struct.unpack_from("<HBBBBBBI", bytes(m.payload))
    # Then the reply echoes the request's opcode, with seq + 1 and the error in data[0]
    assert (seq, op, req_op) == (42, reply, opcode)
    if error is None:
        assert size == 0
    else:
        assert size == 1 and m.payload[12] == error


def test_malformed_datagrams_are_counted_and_the_link_keeps_answering(bench):
    frame = bench.client.frame(bench.client.mav.param_request_read_encode(1, 1, b"", 0))
    bad_crc = bytearray(frame)
    bad_crc[-1] ^= 0xFF
    garbage_then_valid = b"\x00\x01\x02garbage" + frame
    for data in (b"\x00\x01\x02hello", frame[:-4], bytes(bad_crc), bytes(range(256)),
                 garbage_then_valid):
        bench.client.send_raw(data, bench.link.local_address)
    got = bench.step(3)
    assert bench.link.stats["rx_bad"] == 5
    # the valid message after the garbage was still handled
    assert len(of_type(got, "PARAM_VALUE")) == 1
    bench.send(bench.client.mav.param_request_read_encode(1, 1, b"", 1))
    got = bench.wait_for(lambda m: m.get_type() == "PARAM_VALUE")
    assert of_type(got, "PARAM_VALUE")[0].param_index == 1
    assert bench.link.stats["rx_bad"] == 5


def test_messages_for_another_system_are_ignored(bench):
    bench.step()
    ignored = bench.link.stats["rx_ignored"]
    bench.send(bench.client.mav.command_long_encode(7, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                                    0, 1, 0, 0, 0, 0, 0, 0))
    bench.send(bench.client.mav.param_request_read_encode(7, 1, b"", 0))
    bench.send(bench.client.mav.command_long_encode(1, 100, mavlink.MAV_CMD_NAV_LAND,
                                                    0, 0, 0, 0, 0, 0, 0, 0))  # a camera
    got = bench.step(5)
    assert bench.link.stats["rx_ignored"] == ignored + 3
    assert not of_type(got, "COMMAND_ACK") and not of_type(got, "PARAM_VALUE")
    assert not bench.commander.armed


def test_offboard_setpoints_are_converted_to_enu_for_our_system_only(bench):
    mask = 0b1001_1111_1000  # position + yaw used; velocity, acceleration, yaw rate not
    sp = bench.client.mav.set_position_target_local_ned_encode(
        0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, mask, 2.0, 1.0, -1.5, 0, 0, 0, 0, 0, 0, 0.0, 0)
    bench.send(sp)
    bench.step(2)
    # outside OFFBOARD the setpoint is only remembered (tests/integration/test_offboard_safety)
    assert bench.commander.target == pytest.approx([0.0, 0.0, 0.0])
    assert bench.link.stats["sp_held"] == 1
    assert bench.commander.request_mode(Mode.OFFBOARD)[0] == RESULT_ACCEPTED
    # north 2, east 1, down -1.5 -> ENU (1, 2, 1.5); heading north = ENU yaw +90 deg
    assert bench.commander.target == pytest.approx([1.0, 2.0, 1.5])
    assert bench.commander.yaw_sp_rad == pytest.approx(math.pi / 2)
    # the same setpoint for system 2, and one with NaN in a used field, change nothing
    for target, x in ((2, 5.0), (1, NAN)):
        bench.send(bench.client.mav.set_position_target_local_ned_encode(
            0, target, 1, mavlink.MAV_FRAME_LOCAL_NED, mask, x, 1.0, -1.5, 0, 0, 0, 0, 0, 0,
            0.0, 0))
    bench.step(2)
    assert bench.commander.target == pytest.approx([1.0, 2.0, 1.5])
    assert bench.link.stats["rx_rejected"] == 1 and bench.link.stats["rx_ignored"] >= 1


def test_gcs_loss_is_detected_on_the_wall_clock(bench):
    timeout_s = bench.params.get("COM_GCS_TIMEOUT")
    bench.params.set("NAV_GCS_ACT", 2)
    assert bench.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)[0] == RESULT_ACCEPTED
    # a companion computer's heartbeat is not a ground station
    bench.heartbeat(mavlink.MAV_TYPE_ONBOARD_CONTROLLER)
    bench.step(1, wall_dt_s=timeout_s + 1.0)
    assert not bench.commander.gcs_lost  # no GCS seen yet: nothing to lose
    # Given a GCS heartbeat, then silence just under the timeout (sim time runs 1 step)
    bench.heartbeat()
    bench.step()
    bench.step(1, wall_dt_s=timeout_s - 0.5)
    assert not bench.commander.gcs_lost
    # When the wall clock passes the timeout
    got = bench.step(1, wall_dt_s=1.0)
    assert bench.commander.gcs_lost
    assert any("GCS" in t for t in texts(got))
    got = bench.step(260)  # the commander's failsafe shows in the heartbeat
    assert bench.commander.failsafe == "gcs loss"
    assert of_type(got, "HEARTBEAT")[-1].system_status == mavlink.MAV_STATE_CRITICAL
    # Then a new GCS heartbeat ends it
    bench.heartbeat()
    bench.step(2)
    assert not bench.commander.gcs_lost


def test_gcs_loss_lands_by_default_but_only_after_a_gcs_was_heard(bench, caplog):
    # NAV_GCS_ACT's default is 3 (land)
    assert bench.params.get("NAV_GCS_ACT") == 3 == bench.params.spec("NAV_GCS_ACT").default
    bench.link.speed_factor = math.inf  # as with --speed max: the log must not say "inf s"
    # Given a vehicle flying at 1 m in HOLD that never heard a ground station
    assert bench.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)[0] == RESULT_ACCEPTED
    bench.E[cl.E_POS + 2] = 1.0
    bench.step(5)
    bench.commander.request_mode(Mode.HOLD)
    timeout_s = bench.params.get("COM_GCS_TIMEOUT")
    # When a long time passes without any GCS (the paper experiment flies like this)
    bench.step(10, wall_dt_s=10.0 * timeout_s)
    # Then there is no GCS loss: nothing was there to lose
    assert not bench.commander.gcs_lost and bench.commander.mode == Mode.HOLD
    # Given a GCS that heart-beats, When it goes silent beyond the timeout
    bench.heartbeat()
    bench.step(2)
    with caplog.at_level("WARNING", logger="autopilot.gcs"):
        got = bench.step(2, wall_dt_s=timeout_s)
        got += bench.step(5)
    # Then the vehicle lands, and says so
    assert bench.commander.gcs_lost and bench.commander.failsafe == "gcs loss"
    assert bench.commander.mode == Mode.LAND
    assert any("GCS lost, LAND" in t for t in texts(got)), texts(got)
    lost = [r.getMessage() for r in caplog.records if "GCS lost" in r.getMessage()]
    assert lost and "inf" not in lost[0] and "--speed max" in lost[0], lost


def test_a_busy_port_is_named_in_the_bind_error():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        commander = Commander()
        with pytest.raises(OSError, match=rf"cannot bind udp 127.0.0.1:{port}"):
            GcsLink(commander, ParamStore(None, commander), FlightCore(),
                    bind=("127.0.0.1", port), outputs=[])


def test_qball_autopilot_on_a_busy_gcs_port_exits_1_naming_the_port(tmp_path):
    import subprocess
    import sys
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        # generous bound: a cold start loads the compiled kernels first
        r = subprocess.run([sys.executable, "-m", "autopilot.cli", "--gcs-port", str(port),
                            "--sitl", "127.0.0.1:9", "--out", "127.0.0.1:9"],
                           capture_output=True, text=True, timeout=180, cwd=tmp_path)
    # 1: the network failed (2 is for a bad command line), as qball-sitl
    assert r.returncode == 1, r.stderr[-2000:]
    errors = [line for line in r.stderr.splitlines() if line.startswith("qball-autopilot:")]
    assert len(errors) == 1 and f"127.0.0.1:{port}" in errors[0], r.stderr[-2000:]
    assert "Traceback" not in r.stderr


def test_home_position_is_sent_when_the_home_changes(bench):
    # Given the vehicle resting 1 m east of the origin
    bench.E[cl.E_POS] = 1.0
    bench.step()
    # When it arms there (the home moves from the origin to here)
    got = bench.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)[1]
    (home,) = of_type(got, "HOME_POSITION")
    assert (home.x, home.y, home.z) == pytest.approx((0.0, 1.0, 0.0))  # NED: 1 m east
    assert home.longitude > ORIGIN[1] * 1e7
    # unchanged: not repeated (beside the 0.5 Hz stream, off here)
    assert bench.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                         mavlink.MAVLINK_MSG_ID_HOME_POSITION, -1)[0] == RESULT_ACCEPTED
    assert not of_type(bench.step(300), "HOME_POSITION")


def test_whoever_talks_to_the_link_gets_its_messages_too(bench):
    # Given a second client that is not a configured output
    other = Client(sysid=254)
    try:
        bench.step()
        assert not other.drain()
        # When it sends a heartbeat, it receives telemetry and the answers to its requests
        other.send_raw(other.frame(other.mav.heartbeat_encode(
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)), bench.link.local_address)
        bench.step(300)
        assert {"HEARTBEAT", "ATTITUDE"} <= {m.get_type() for m in other.drain()}
        assert other.addr in bench.link.peers
        # and the configured output still gets everything
        assert of_type(bench.received, "ATTITUDE")
    finally:
        other.close()


def test_missions_are_reported_empty_until_missions_exist(bench):
    bench.send(bench.client.mav.mission_request_list_encode(1, 1, 0))
    got = bench.wait_for(lambda m: m.get_type() == "MISSION_COUNT")
    assert of_type(got, "MISSION_COUNT")[0].count == 0
    mc = bench.wait_for(lambda m: m.get_type() == "MISSION_CURRENT", max_steps=300)
    assert of_type(mc, "MISSION_CURRENT")[-1].seq == 0


def test_tlog_is_readable_by_mavutil_with_every_message(tmp_path, monkeypatch):
    path = tmp_path / "flight.tlog"
    b = Bench(tlog_path=path)
    try:
        b.heartbeat()
        b.command(mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
        b.send(b.client.mav.param_request_read_encode(1, 1, b"", 3))
        b.client.send_raw(b"\x00garbage", b.link.local_address)  # not logged
        b.step(300)
    finally:
        b.close()
    stats = b.link.stats
    monkeypatch.setenv("MAVLINK20", "1")  # mavutil's global switch, restored after the test
    from pymavlink import mavutil
    log = mavutil.mavlink_connection(str(path))
    types = []
    for _ in range(100_000):
        m = log.recv_msg()
        if m is None:
            break
        types.append(m.get_type())
    log.close()
    assert len(types) == stats["tx_msgs"] + stats["rx_msgs"]
    assert "BAD_DATA" not in types
    assert types.count("COMMAND_LONG") == 1 and "AUTOPILOT_VERSION" in types
    assert types.count("PARAM_REQUEST_READ") == 1


def test_malformed_datagrams_keep_the_received_count_honest(bench):
    bench.heartbeat()
    bench.client.send_raw(b"\xfd\x09garbage", bench.link.local_address)
    bench.step(2)
    assert bench.link.stats["rx_msgs"] == 1 and bench.link.stats["rx_bad"] == 1


# ---------------------------------------------------------------- parameter store
def test_param_store_refuses_bad_values_and_leaves_them_unchanged():
    core = FlightCore()
    store = ParamStore(core, Commander().params)
    for name, bad in [("POS_XY_K1", NAN), ("POS_XY_K1", math.inf), ("POS_XY_K1", -1.0),
                      ("CTL_VARIANT", 0.5), ("NAV_GCS_ACT", 4), ("POS_XY_K1", "fast"),
                      ("NOPE", 1.0)]:
        before = store.get(name) if name in store else None
        ok, msg = store.set(name, bad)
        assert not ok and name in msg
        if before is not None:
            assert store.get(name) == before
    assert store.param_type("CTL_VARIANT") == MAV_PARAM_TYPE_INT32
    assert store.param_type("POS_XY_K1") == MAV_PARAM_TYPE_REAL32
    assert all(len(n) <= 16 for n in store.names)
    # Given a new gravity, the flight core and the estimator's model follow
    assert store.set("GRAVITY", 9.8)[0]
    assert core.gains.get("GRAVITY") == 9.8 and core.Q[Q_G] == 9.8
    # bound to a Commander, the store follows a replaced commander.params
    commander = Commander()
    bound = ParamStore(core, commander)
    commander.params = CommanderParams()
    assert bound.set("MPC_LAND_SPEED", 0.4)[0]
    assert commander.params.land_speed_m_s == 0.4


def test_param_store_files_round_trip_and_errors_name_the_parameter(tmp_path):
    commander = Commander()
    store = ParamStore(FlightCore(), commander)
    store.set("POS_XY_K1", 1.75)
    store.set("NAV_GCS_ACT", 3)
    store.set("COM_GCS_TIMEOUT", 12.5)
    for name in ("p.toml", "p.parm"):
        store.save(tmp_path / name)
        fresh_commander = Commander()
        fresh = ParamStore(FlightCore(), fresh_commander.params)
        fresh.load(tmp_path / name)
        assert fresh.values() == store.values()
        assert fresh_commander.params.gcs_loss_action == 3
    # QGC's five-column export and MAVProxy-style lines with comments
    (tmp_path / "q.params").write_text("# comment\n1\t1\tPOS_XY_K2\t4.5\t9\n\nMPC_LAND_SPEED 0.25\n")
    assert store.load(tmp_path / "q.params") == ["POS_XY_K2", "MPC_LAND_SPEED"]
    assert commander.params.land_speed_m_s == 0.25
    # errors name the file, the line and the parameter; nothing of the file is applied
    (tmp_path / "bad.parm").write_text("POS_XY_K2 2.0\nPOS_XY_MU 99\n")
    with pytest.raises(ValueError, match=r"bad.parm:2: POS_XY_MU must be in"):
        store.load(tmp_path / "bad.parm")
    assert store.get("POS_XY_K2") == 4.5
    (tmp_path / "bad.toml").write_text("[params]\nPOS_XY_K1 = 1.0\nNO_SUCH = 2\n")
    with pytest.raises(ValueError, match="NO_SUCH"):
        store.load(tmp_path / "bad.toml")
    (tmp_path / "nan.parm").write_text("ATT_K1 nan\n")
    with pytest.raises(ValueError, match="ATT_K1 must be finite"):
        store.load(tmp_path / "nan.parm")


def test_a_diverged_estimate_does_not_stop_the_telemetry(bench):
    # Given an estimate (the flight core's, what telemetry reports) that no integer telemetry
    # field can carry (NaN velocity, a position 1e12 m off)
    bench.core.E[cl.E_VEL] = NAN
    bench.core.E[cl.E_POS] = 1e12
    # Then the link keeps running: what can be encoded is sent, the rest dropped and counted
    got = bench.step(300)
    kinds = {m.get_type() for m in got}
    assert {"HEARTBEAT", "ATTITUDE", "SYS_STATUS", "LOCAL_POSITION_NED"} <= kinds
    errors = bench.link.stats["tx_errors"]
    assert errors > 0  # the integer fields (cm/s, degE7) could not take it
    # and it recovers when the estimate does
    bench.core.E[cl.E_VEL] = 0.0
    bench.core.E[cl.E_POS] = 0.0
    bench.step(100)
    assert bench.link.stats["tx_errors"] == errors
    assert "GPS_RAW_INT" in {m.get_type() for m in bench.step(100)}


def test_unknown_message_ids_are_dropped_and_make_no_peer(bench):
    # A frame of a message id nobody defines: pymavlink returns it without any CRC check
    stranger = Client()
    try:
        stranger.send_raw(bytes.fromhex("fd000000000000ffffff0000"), bench.link.local_address)
        got = bench.step(50)
        assert bench.link.stats["rx_bad"] == 1 and bench.link.stats["rx_msgs"] == 0
        assert stranger.addr not in bench.link.peers and not stranger.drain()
        assert got  # the configured output still gets its telemetry
    finally:
        stranger.close()


def test_the_quiet_frames_between_samples_send_exactly_what_a_full_pass_sends():
    """Given two identical links stepped together, the second one forced through the full
    telemetry pass on every frame (its "nothing due before" mark cleared)
    When 10 s of sim time pass with a new stream interval, a home change, a mode change, 2 s
    of frozen sim time (wall-clock heartbeats) and a reset of sim time to 0 on the way
    Then both send the same messages on the same frames."""
    a, b = Bench(), Bench()
    try:
        t_s = wall_s = 0.0
        sent: list[list[list[str]]] = [[], []]
        for k in range(2500):
            frozen = 1200 <= k < 1700
            if not frozen:
                t_s += DT_S
            if k == 1800:
                t_s = DT_S  # the simulator restarted
            wall_s += DT_S
            for bench, out in zip((a, b), sent):
                if k == 500:
                    bench.link.telemetry.set_interval(mavlink.MAVLINK_MSG_ID_ATTITUDE, 0.013)
                if k == 800:
                    bench.commander.home_enu_m = np.array([1.0, 2.0, 0.0])
                if k == 1000:
                    bench.commander.mode = Mode.HOLD
                if bench is b:
                    bench.link.telemetry._quiet_until_s = -math.inf
                bench.link.update(t_s, 100.0 + wall_s)
                out.append([m.get_type() for m in bench.client.drain()])
        assert sent[0] == sent[1]
        names = [n for step in sent[0] for n in step]
        # the 0.5 Hz stream (five over the run) and the change, which was seen (one)
        assert names.count("HOME_POSITION") == 6
        assert sum(1 for step in sent[0][1200:1700] if "HEARTBEAT" in step) >= 1  # frozen
        att = [k for k, step in enumerate(sent[0]) if "ATTITUDE" in step]
        assert any(b2 - b1 in (3, 4) for b1, b2 in zip(att, att[1:]))  # 13 ms interval
        assert len(names) > 1000  # the streams ran
    finally:
        a.close()
        b.close()


def test_a_flight_termination_shows_in_the_heartbeat_as_flight_termination(bench):
    """Given a vehicle whose flight was terminated (DO_FLIGHTTERMINATION), Then its HEARTBEAT
    says MAV_STATE_FLIGHT_TERMINATION (not CRITICAL, which a GCS-loss failsafe says), until a
    reboot, after which it is STANDBY again."""
    got = bench.step(260)
    assert of_type(got, "HEARTBEAT")[-1].system_status == mavlink.MAV_STATE_STANDBY
    assert bench.command(mavlink.MAV_CMD_DO_FLIGHTTERMINATION, 1.0)[0] == RESULT_ACCEPTED
    got = bench.step(260)
    assert {m.system_status for m in of_type(got, "HEARTBEAT")} == {
        mavlink.MAV_STATE_FLIGHT_TERMINATION}
    assert bench.command(mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1.0)[0] == RESULT_ACCEPTED
    got = bench.step(260)
    assert of_type(got, "HEARTBEAT")[-1].system_status == mavlink.MAV_STATE_STANDBY


def test_the_pre_arm_check_bit_is_healthy_while_armed(bench):
    """MAV_SYS_STATUS_PREARM_CHECK is "always healthy when armed": Given the checks passing
    on the ground, When the vehicle is armed, Then SYS_STATUS keeps the bit healthy (present
    and enabled throughout)."""
    bit = mavlink.MAV_SYS_STATUS_PREARM_CHECK
    got = bench.step(260)
    ok, why = bench.commander.preflight_ok()
    s = of_type(got, "SYS_STATUS")[-1]
    assert s.onboard_control_sensors_present & bit and s.onboard_control_sensors_enabled & bit
    assert bool(s.onboard_control_sensors_health & bit) == ok, why
    assert bench.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 21196.0)[0] == \
        RESULT_ACCEPTED
    got = bench.step(260)
    sys_status = of_type(got, "SYS_STATUS")
    assert sys_status and all(m.onboard_control_sensors_health & bit for m in sys_status)


def test_the_geofence_bit_is_present_enabled_and_healthy_while_the_vehicle_is_inside(bench):
    """The geofence (GF_MAX_HOR_DIST, GF_MAX_VER_DIST) is always on: SYS_STATUS says so
    (present and enabled; it said healthy only, a contradictory bitmap: found by review), and
    healthy while the estimate is inside it, not while it is 10 m east of home (6 m)."""
    bit = mavlink.MAV_SYS_STATUS_GEOFENCE

    def last_sys_status():
        return of_type(bench.step(260), "SYS_STATUS")[-1]

    s = last_sys_status()
    assert s.onboard_control_sensors_present & bit and s.onboard_control_sensors_enabled & bit
    assert s.onboard_control_sensors_health & bit
    bench.E[cl.E_POS + 0] = 10.0
    s = last_sys_status()
    assert bench.commander.outside_fence() == "10 m > GF_MAX_HOR_DIST 6 m"
    assert s.onboard_control_sensors_present & bit and s.onboard_control_sensors_enabled & bit
    assert not s.onboard_control_sensors_health & bit
    bench.E[cl.E_POS + 0] = 0.0
    assert last_sys_status().onboard_control_sensors_health & bit


def test_the_global_origin_on_request_and_in_answer_to_a_set(bench):
    """Given the link's origin, When a ground station asks for GPS_GLOBAL_ORIGIN (MAVSDK's
    get_gps_global_origin), Then it gets the origin in degE7 and mm; When it asks to move it
    (SET_GPS_GLOBAL_ORIGIN), Then the origin stays (shared with the simulator's world frame)
    and the answer is GPS_GLOBAL_ORIGIN with it, and a STATUSTEXT saying why; the same origin
    asked again gets no warning."""
    lat, lon, alt = ORIGIN
    want = (round(lat * 1e7), round(lon * 1e7), round(alt * 1e3))
    result, got = bench.command(mavlink.MAV_CMD_REQUEST_MESSAGE,
                                mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
    assert result == RESULT_ACCEPTED
    (o,) = of_type(got, "GPS_GLOBAL_ORIGIN")
    assert (o.latitude, o.longitude, o.altitude) == want
    bench.send(bench.client.mav.set_gps_global_origin_encode(1, want[0] + 10_000, want[1],
                                                             want[2], 0))
    got = bench.step(2)
    (o,) = of_type(got, "GPS_GLOBAL_ORIGIN")
    assert (o.latitude, o.longitude, o.altitude) == want
    assert any("origin not moved" in t for t in texts(got))
    bench.send(bench.client.mav.set_gps_global_origin_encode(1, *want, 0))
    got = bench.step(2)
    assert len(of_type(got, "GPS_GLOBAL_ORIGIN")) == 1
    assert not any("origin" in t for t in texts(got))


def test_a_log_list_request_is_answered_with_no_logs(bench):
    """LOG_REQUEST_LIST (QGC's log download page) gets one LOG_ENTRY with num_logs 0 at once
    (there are no onboard logs) instead of a wait for the client's timeout."""
    bench.send(bench.client.mav.log_request_list_encode(1, 1, 0, 0xFFFF))
    (e,) = of_type(bench.step(2), "LOG_ENTRY")
    assert (e.num_logs, e.size) == (0, 0)


def test_the_simulated_battery_drains_while_armed_and_is_full_when_disarmed(bench):
    """The simulated battery (autopilot/battery.py): Given SIM_BAT_DRAIN 20 s and
    SIM_BAT_MIN_PCT 60, When the vehicle is armed for 12 s of sim time, Then BATTERY_STATUS
    and SYS_STATUS fall from 100 % (3 cells at 4.05 V) by 5 % per sim second to 60 % and stay
    there, the cell voltage linear in the charge; When it is disarmed, Then it is full again;
    with SIM_BAT_DRAIN 0 it never falls; BAT1_N_CELLS sets the cells reported."""
    from autopilot.battery import CELL_V_CHARGED, CELL_V_EMPTY

    p = bench.params
    p.set("SIM_BAT_DRAIN", 20.0)
    p.set("SIM_BAT_MIN_PCT", 60.0)
    got = bench.step(600)
    b = of_type(got, "BATTERY_STATUS")[-1]
    assert b.voltages[:4] == [4050, 4050, 4050, 0xFFFF] and b.battery_remaining == 100
    s = of_type(got, "SYS_STATUS")[-1]
    assert (s.voltage_battery, s.battery_remaining, s.current_battery) == (12150, 100, -1)
    assert bench.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 21196.0)[0] == \
        RESULT_ACCEPTED
    t_arm = bench.t_s
    got = bench.step(int(12.0 / DT_S))
    samples = of_type(got, "BATTERY_STATUS")
    assert len(samples) in (6, 7)  # 0.5 Hz over 12 s, on the 2 s grid of sim time
    # the k-th sample at the k-th grid point after the arming: armed 2k + 2 - (t_arm mod 2) s
    want = [max(60, 100 - 5 * (2 * k + 2 - (t_arm % 2.0))) for k in range(len(samples))]
    assert [m.battery_remaining for m in samples] == pytest.approx(want, abs=1)
    assert samples[-1].battery_remaining == 60
    frac = samples[-1].battery_remaining / 100.0
    assert samples[-1].voltages[0] == round(1000 * (CELL_V_EMPTY + frac * (CELL_V_CHARGED
                                                                           - CELL_V_EMPTY)))
    assert of_type(got, "SYS_STATUS")[-1].battery_remaining == 60
    assert bench.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, 21196.0)[0] == \
        RESULT_ACCEPTED
    got = bench.step(600)
    assert of_type(got, "BATTERY_STATUS")[-1].battery_remaining == 100
    p.set("SIM_BAT_DRAIN", 0.0)
    p.set("BAT1_N_CELLS", 4)
    assert bench.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 21196.0)[0] == \
        RESULT_ACCEPTED
    got = bench.step(int(5.0 / DT_S))
    b = of_type(got, "BATTERY_STATUS")[-1]
    assert b.battery_remaining == 100 and b.voltages[:5] == [4050] * 4 + [0xFFFF]
    assert of_type(got, "SYS_STATUS")[-1].voltage_battery == 16200


def _geodetic(east_m: float, north_m: float, up_m: float) -> tuple[float, float, float]:
    from qball_common.geodesy import GeoOrigin, enu_to_geodetic
    return enu_to_geodetic((east_m, north_m, up_m), GeoOrigin(*ORIGIN))


def test_do_set_home_moves_home_keeps_it_across_the_arming_and_refuses_what_cannot_be(bench):
    """MAV_CMD_DO_SET_HOME, as QGC's "Set Home Here" and MAVProxy's 'wp sethome' send it (it
    was UNSUPPORTED: found by review)."""
    home_cmd = mavlink.MAV_CMD_DO_SET_HOME
    # Given the vehicle on the ground 1 m east of the origin, disarmed
    bench.E[cl.E_POS] = 1.0
    bench.step()
    # When home is set 2 m north of the origin (COMMAND_LONG: lat, lon, AMSL, as float32: a
    # latitude to about 0.4 m)
    lat, lon, alt = _geodetic(0.0, 2.0, 0.0)
    result, got = bench.command(home_cmd, 0, 0, 0, 0, lat, lon, alt)
    # Then it is ACCEPTED, said, and HOME_POSITION goes out at once with the new home
    assert result == RESULT_ACCEPTED
    assert any(t.startswith("home set") for t in texts(got)), texts(got)
    (home,) = of_type(got, "HOME_POSITION")
    assert (home.x, home.y, home.z) == pytest.approx((2.0, 0.0, 0.0), abs=0.5)  # NED
    set_home = bench.commander.home_enu_m.copy()
    # and the arming keeps it (PX4's manual home), where it would have set home at the vehicle
    assert bench.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)[0] == RESULT_ACCEPTED
    assert bench.commander.home_enu_m == pytest.approx(set_home)
    # In flight (armed, 1 m up): "here" sets home on the ground below the vehicle, a home
    # whose geofence would leave the vehicle outside is refused
    bench.E[cl.E_POS + 2] = 1.0
    bench.step(5)
    far = _geodetic(0.0, 2.0 + 8.0, 0.0)  # the vehicle 8 m from it, GF_MAX_HOR_DIST 6 m
    result, got = bench.command(home_cmd, 0, 0, 0, 0, *far)
    assert result == RESULT_DENIED and "geofence" in "".join(texts(got)), texts(got)
    assert bench.command(home_cmd, 1)[0] == RESULT_ACCEPTED
    assert bench.commander.home_enu_m == pytest.approx([1.0, 0.0, 0.0], abs=1e-3)
    # an altitude given is not used: home is on the ground (home altitude = origin altitude,
    # which every mission's relative altitude counts from; found by review)
    lat, lon, _ = _geodetic(0.0, 1.0, 0.0)
    assert bench.command(home_cmd, 0, 0, 0, 0, lat, lon, ORIGIN[2] + 3.0)[0] == RESULT_ACCEPTED
    assert bench.commander.home_enu_m[2] == 0.0
    # COMMAND_INT: degE7 (any altitude)
    lat, lon, _ = _geodetic(0.5, 0.5, 0.0)
    result, _ = bench.command(home_cmd, 0, 0, 0, 0, lat * 1e7, lon * 1e7, -1.0, is_int=True,
                              frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
    assert result == RESULT_ACCEPTED
    assert bench.commander.home_enu_m == pytest.approx([0.5, 0.5, 0.0], abs=0.02)  # 1e-7 deg
    set_home = bench.commander.home_enu_m.copy()
    # COMMAND_INT in a frame whose x, y are not latitude and longitude: DENIED, named (it was
    # read as degE7 and refused as "more than 100 m from the origin"; found by review)
    for frame in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_ENU):
        result, got = bench.command(home_cmd, 0, 0, 0, 0, 10000, 10000, 0.0, is_int=True,
                                    frame=frame)
        assert result == RESULT_DENIED
        assert f"set home: frame {frame} unsupported" in "".join(texts(got)), texts(got)
    assert bench.commander.home_enu_m == pytest.approx(set_home)
    # a terrain frame's x, y are latitude and longitude too (its altitude is not used)
    lat, lon, _ = _geodetic(0.25, 0.5, 0.0)
    assert bench.command(home_cmd, 0, 0, 0, 0, lat * 1e7, lon * 1e7, 2.0, is_int=True,
                         frame=mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT)[0] == RESULT_ACCEPTED
    assert bench.commander.home_enu_m == pytest.approx([0.25, 0.5, 0.0], abs=0.02)
    set_home = bench.commander.home_enu_m.copy()
    # what cannot be a home is DENIED and changes nothing
    beyond = _geodetic(0.0, 150.0, 0.0)  # beyond the mission limits' 100 m from the origin
    for params in [(2,), (0, 0, 0, 0, math.nan, lon, alt), (0, 0, 0, 0, *beyond),
                   (0, 0, 0, 0, 91.0, lon, alt)]:
        result, got = bench.command(home_cmd, *params)
        assert result == RESULT_DENIED and texts(got), (params, texts(got))
    assert bench.commander.home_enu_m == pytest.approx(set_home)


def test_a_reboot_forgets_the_home_a_ground_station_set(bench):
    lat, lon, alt = _geodetic(0.0, 2.0, 0.0)
    assert bench.command(mavlink.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, lat, lon, alt)[0] \
        == RESULT_ACCEPTED
    assert bench.command(mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1)[0] == RESULT_ACCEPTED
    bench.E[cl.E_POS] = 1.0
    bench.step()
    assert bench.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)[0] == RESULT_ACCEPTED
    assert bench.commander.home_enu_m == pytest.approx([1.0, 0.0, 0.0], abs=1e-3)


def test_a_gcs_output_is_resolved_once_and_a_name_that_does_not_resolve_is_refused():
    """(found by review: a --out name that did not resolve was looked up on every send, and
    each failed lookup stalled the control loop)"""
    c = Commander()
    core = FlightCore()
    with pytest.raises(ValueError, match="cannot resolve host 'nohost.invalid'"):
        GcsLink(c, ParamStore(core, c), core, outputs=[("nohost.invalid", 14550)],
                origin=ORIGIN)
    link = GcsLink(c, ParamStore(core, c), core, outputs=[("localhost", 14550)], origin=ORIGIN)
    try:
        assert link.transport.outputs == [("127.0.0.1", 14550)]
    finally:
        link.close()
