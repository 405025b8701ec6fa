"""qball-sitl over real UDP: the HIL lockstep link and the sim-control endpoint.

Each test starts ``python -m sitl.cli`` as a subprocess on free loopback ports. A test
autopilot written with raw pymavlink over a UDP socket plays the flight stack: it sends
HEARTBEAT, then answers each HIL_SENSOR with HIL_ACTUATOR_CONTROLS echoing its time_usec. A
test GCS talks to the sim-control endpoint. Every wait is bounded in count and wall time, and
every subprocess is killed in the fixture's finalizer.

The first section checks the fast MAVLink framing in-process (the frame conversions are
``tests/unit/test_frames.py``).
"""
from __future__ import annotations

import math
import random
import re
import signal
import socket
import subprocess
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from qball_common.mavwire import mavlink
from qball_common.net import free_udp_ports
from qball_common.proctree import ChildProcess

REPO = Path(__file__).resolve().parents[2]
HIL_STEP_US = 4000  # 250 Hz HIL
FIELDS_UPDATED = 0x7 | 0x38 | 0x1C0 | 0x1A00
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
SIM_PARAM_NAMES = {"SIM_WIND_SPD", "SIM_WIND_DIR", "SIM_WIND_TURB", "SIM_WIND_T0",
                   "SIM_GUST_PEAK", "SIM_GUST_DIR", "SIM_GUST_RISE", "SIM_GUST_HOLD",
                   "SIM_GUST_NOW", "SIM_HOLD", "SIM_HOLD_AT", "SIM_HOLD_DISARM",
                   "SIM_MOCAP_DROP"}
STARTUP_S = 60.0  # the first start may compile the physics kernels
# A signalled SITL stops within one 50 ms poll; this generous bound only tells "stopped" from
# "hangs" (Python's exit under the load of a shared 2-core machine can take seconds).
STOP_S = 30.0


# ================================================================================================
# fast MAVLink framing == pymavlink
# ================================================================================================

def test_fast_encoder_is_byte_identical_to_pymavlink():
    from sitl.mavwire import _Encoder
    rng = random.Random(4)
    mav = mavlink.MAVLink(None, srcSystem=3, srcComponent=25)
    for _ in range(200):
        f = [rng.uniform(-1e3, 1e3) for _ in range(30)]
        t = rng.randrange(0, 2 ** 40)
        seq = rng.randrange(256)
        mav.seq = seq
        cases = [
            (mavlink.MAVLink_hil_sensor_message(t, *f[:13], 0x1BFF, 0),
             (t, *f[:13], 0x1BFF, 0)),
            (mavlink.MAVLink_hil_state_quaternion_message(
                t, f[:4], f[4], f[5], f[6], 473977420, -85455940, 488000, -3, 250, 0, 100, 0,
                -1000, 0, 7), (t, *f[:4], f[4], f[5], f[6], 473977420, -85455940, 488000, -3,
                               250, 0, 100, 0, -1000, 0, 7)),
            (mavlink.MAVLink_att_pos_mocap_message(t, f[:4], f[4], f[5], 0.0, [0.0] * 21),
             (t, *f[:4], f[4], f[5], 0.0, *([0.0] * 21))),
            (mavlink.MAVLink_debug_vect_message(b"PAYLOAD", t, f[0], f[1], 0.0),
             (t, f[0], f[1], 0.0, b"PAYLOAD")),
            (mavlink.MAVLink_debug_vect_message(b"PAYLOAD", 0, 0.0, 0.0, 0.0),
             (0, 0.0, 0.0, 0.0, b"PAYLOAD")),
        ]
        for msg, values in cases:
            mav.seq = seq
            assert _Encoder(type(msg), 3, 25).encode(seq, *values) == msg.pack(mav)


def test_fast_actuator_decode_matches_pymavlink():
    from sitl.bridge import BridgeConfig, SitlBridge
    from sitl.simulation import Simulator
    bridge = SitlBridge(Simulator(), BridgeConfig(hil_port=0, sim_port=0))
    try:
        mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        peer = ("127.0.0.1", 5)
        bridge._peer = peer
        for controls, mode in (([0.557] * 4, ARMED), ([0.0, 0.25, 1.0, 0.5], ARMED),
                               ([0.9] * 4, 0), ([0.0] * 4, ARMED)):
            buf = mavlink.MAVLink_hil_actuator_controls_message(
                12000, controls + [0.0] * 12, mode, 1).pack(mav)
            bridge._outstanding_us = 12000
            assert bridge.on_hil_datagram(buf, peer) is True
            want = np.float32(controls) if mode & ARMED else np.zeros(4)
            np.testing.assert_array_equal(bridge._u, want)
            # the same message again: stale, ignored
            assert bridge.on_hil_datagram(buf, peer) is False
        assert bridge.hil_counters.stale == 4
        # Given a corrupted CRC, Then it is counted and does not answer the frame
        bad = bytearray(buf)
        bad[-1] ^= 0xFF
        bridge._outstanding_us = 12000
        assert bridge.on_hil_datagram(bytes(bad), peer) is False
        assert bridge.hil_counters.bad_crc == 1
        # MAVLink 1 framing goes through pymavlink and answers too
        mav1 = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        buf1 = mavlink.MAVLink_hil_actuator_controls_message(
            12000, [0.3] * 16, ARMED, 1).pack(mav1, force_mavlink1=True)
        assert bridge.on_hil_datagram(buf1, peer) is True
        np.testing.assert_array_equal(bridge._u, np.float32([0.3] * 4))
    finally:
        bridge.close()


def test_motor_commands_outside_0_1_are_counted_and_said_once(caplog):
    """Given an autopilot that sends motor commands outside [0, 1] (a mixer of its own)
    Then each such answer is applied (clipped by the motor model) and counted as
    ``clipped_controls``, one warning says so with the first values, and in-range answers
    (the bounds included) are not counted."""
    from sitl.bridge import BridgeConfig, SitlBridge
    from sitl.simulation import Simulator
    bridge = SitlBridge(Simulator(), BridgeConfig(hil_port=0, sim_port=0))
    try:
        mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        peer = ("127.0.0.1", 5)
        bridge._peer = peer
        cases = (([0.0, 1.0, 0.5, 0.557], False), ([1.2, 0.5, 0.5, 0.5], True),
                 ([0.5, 0.5, -0.1, 0.5], True), ([1.0] * 4, False), ([0.5, 0.5, 0.5, 1.5], True))
        with caplog.at_level("WARNING", logger="sitl.bridge"):
            for k, (controls, outside) in enumerate(cases):
                t_us = 12000 + 4000 * k
                buf = mavlink.MAVLink_hil_actuator_controls_message(
                    t_us, controls + [0.0] * 12, ARMED, 1).pack(mav)
                bridge._outstanding_us = t_us
                before = bridge.hil_counters.clipped_controls
                assert bridge.on_hil_datagram(buf, peer) is True
                assert bridge.hil_counters.clipped_controls - before == int(outside), controls
                np.testing.assert_array_equal(bridge._u, np.float32(controls))
        assert bridge.hil_counters.clipped_controls == 3
        said = [r.getMessage() for r in caplog.records if "outside [0, 1]" in r.getMessage()]
        assert len(said) == 1 and "1.2" in said[0], said
        assert bridge.counters["hil"]["clipped_controls"] == 3
    finally:
        bridge.close()


# ================================================================================================
# harness: the SITL subprocess, a test autopilot, a test GCS
# ================================================================================================

def free_udp_port() -> int:
    """A free port below the ephemeral range (qball_common.net: no client socket of another
    test can be given it before the SITL binds it)."""
    return free_udp_ports(1)[0]


class SitlProcess:
    """``python -m sitl.cli`` on free ports (a :class:`qball_common.proctree.ChildProcess`),
    its output collected line by line in :attr:`lines`."""

    def __init__(self, args: list[str], tmp_path: Path, config: str | None = None):
        self.hil_port = free_udp_port()
        self.sim_port = free_udp_port()
        cmd = [sys.executable, "-m", "sitl.cli", "--hil-port", str(self.hil_port),
               "--sim-port", str(self.sim_port)]
        if config is not None:
            path = tmp_path / "sitl.toml"
            path.write_text(config)
            cmd += ["--config", str(path)]
        self.lines: list[str] = []  # its output, line by line as it arrives
        self.child = ChildProcess("qball-sitl", cmd + args, cwd=REPO, forward_to=self,
                                  new_session=False).start()
        self.proc = self.child.proc

    def write(self, line: str) -> None:  # the stream the child's output is forwarded to
        self.lines.append(line.rstrip("\n"))

    def flush(self) -> None:
        pass

    @property
    def log(self) -> str:
        return "\n".join(self.lines)

    def wait_log(self, pattern: str, timeout: float = 5.0) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in list(self.lines):
                if re.search(pattern, line):
                    return line
            time.sleep(0.01)
        raise AssertionError(f"no log line matching {pattern!r} in {timeout} s:\n{self.log}")

    def stop(self, sig=signal.SIGTERM, timeout: float = STOP_S) -> int:
        """Send ``sig``; returns the exit code (raises when it has not exited in ``timeout``
        wall seconds: a hang)."""
        self.proc.send_signal(sig)
        code = self.child.wait(timeout)
        self.child.kill()  # nothing left to kill: the rest of its output read
        return code

    def kill(self) -> None:
        self.child.kill()


@pytest.fixture
def start_sitl(tmp_path):
    """Factory ``start_sitl(*args, config=TOML)`` -> SitlProcess; all killed at teardown."""
    procs: list[SitlProcess] = []

    def _start(*args: str, config: str | None = None) -> SitlProcess:
        p = SitlProcess(list(args), tmp_path, config)
        procs.append(p)
        return p

    yield _start
    for p in procs:
        p.kill()
        print(f"--- qball-sitl {' '.join(p.proc.args[3:])} ---\n{p.log}")  # shown on failure


@dataclass
class Frame:
    sensor: object
    state: object = None
    mocap: object = None
    debug: object = None

    @property
    def time_usec(self) -> int:
        return self.sensor.time_usec


@dataclass
class TestAutopilot:
    """Plays the autopilot on the HIL link with raw pymavlink over a UDP socket."""
    hil_port: int
    sock: socket.socket = field(init=False)
    current: Frame | None = field(init=False, default=None)

    __test__ = False  # not a test class

    def __post_init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.peer = ("127.0.0.1", self.hil_port)
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.mav.robust_parsing = True
        self.pending: deque = deque()
        self._partial = Frame(sensor=None)

    def close(self):
        self.sock.close()

    def send(self, msg) -> bytes:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        self.sock.sendto(buf, self.peer)
        return buf

    def send_raw(self, buf: bytes) -> None:
        self.sock.sendto(buf, self.peer)

    def heartbeat(self) -> None:
        self.send(mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC, 0, 0,
            mavlink.MAV_STATE_STANDBY, 3))

    def recv_msg(self, timeout: float):
        """The next MAVLink message, or None after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while not self.pending:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self.sock.settimeout(left)
            try:
                data, _ = self.sock.recvfrom(65535)
            except socket.timeout:
                return None
            for m in self.mav.parse_buffer(data) or []:
                if m.get_type() != "BAD_DATA":
                    self.pending.append(m)
        return self.pending.popleft()

    def next_frame(self, timeout: float = 5.0, after_us: int | None = None) -> Frame | None:
        """The next complete frame (ending with HIL_SENSOR), skipping frames whose time_usec
        is <= after_us (re-sends); None after ``timeout``."""
        deadline = time.monotonic() + timeout
        for _ in range(100000):
            m = self.recv_msg(max(0.0, deadline - time.monotonic()))
            if m is None:
                return None
            kind = m.get_type()
            f = self._partial
            if kind == "HIL_STATE_QUATERNION":
                f.state = m
            elif kind == "ATT_POS_MOCAP":
                f.mocap = m
            elif kind == "DEBUG_VECT":
                f.debug = m
            elif kind == "HIL_SENSOR":
                f.sensor = m
                self._partial = Frame(sensor=None)
                if after_us is None or m.time_usec > after_us:
                    return f
        raise AssertionError("next_frame: too many messages")

    def connect(self, timeout: float = STARTUP_S) -> Frame:
        """HEARTBEAT until the first frame arrives (the SITL may still be starting)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.heartbeat()
            f = self.next_frame(timeout=0.25)
            if f is not None:
                self.current = f
                return f
        raise AssertionError("the SITL sent no HIL frame")

    def answer(self, time_usec: int, u=(0.0, 0.0, 0.0, 0.0), armed: bool = True,
               lockstep: bool = True) -> bytes:
        return self.send(mavlink.MAVLink_hil_actuator_controls_message(
            time_usec, list(u) + [0.0] * 12, ARMED if armed else 0, 1 if lockstep else 0))

    def fly(self, n: int, u=(0.0, 0.0, 0.0, 0.0), armed: bool = True) -> list[Frame]:
        """Answer the current frame and each following one, n times; returns the n new frames
        (each the answer to the previous one). Asserts exact lockstep."""
        out = []
        for _ in range(n):
            t = self.current.time_usec
            self.answer(t, u, armed)
            f = self.next_frame(after_us=t)
            assert f is not None, f"no frame after answering t = {t} us"
            assert f.time_usec == t + HIL_STEP_US, f"stepped {t} -> {f.time_usec} us"
            out.append(f)
            self.current = f
        return out

    def frames_without_answer(self, wall_s: float) -> list[Frame]:
        """Everything that arrives in ``wall_s`` while not answering."""
        out = []
        deadline = time.monotonic() + wall_s
        while True:
            f = self.next_frame(timeout=max(0.0, deadline - time.monotonic()))
            if f is None:
                return out
            out.append(f)


@pytest.fixture
def autopilots():
    made: list[TestAutopilot] = []

    def _make(port: int) -> TestAutopilot:
        ap = TestAutopilot(port)
        made.append(ap)
        return ap

    yield _make
    for ap in made:
        ap.close()


class TestGcs:
    """A ground station on the sim-control endpoint."""

    __test__ = False

    def __init__(self, port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.peer = ("127.0.0.1", port)
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.mav.robust_parsing = True

    def close(self):
        self.sock.close()

    def send(self, msg) -> None:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        self.sock.sendto(buf, self.peer)

    def heartbeat(self) -> None:
        self.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS,
                                                    mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))

    def recv(self, kind: str, timeout: float = 3.0, where=lambda m: True):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.sock.settimeout(max(1e-3, deadline - time.monotonic()))
            try:
                data, _ = self.sock.recvfrom(65535)
            except socket.timeout:
                return None
            for m in self.mav.parse_buffer(data) or []:
                if m.get_type() == kind and where(m):
                    return m
        return None

    def param_set(self, name: str, value: float, sysid: int = 1):
        self.send(mavlink.MAVLink_param_set_message(sysid, 0, name.encode(), value,
                                                    mavlink.MAV_PARAM_TYPE_REAL32))
        return self.recv("PARAM_VALUE", where=lambda m: m.param_id == name)

    def exchange(self, msg, settle_s: float = 0.5, timeout: float = 3.0) -> list:
        """Send ``msg``; every message received until ``settle_s`` passes without one (at
        most ``timeout``), HEARTBEATs left out."""
        self.send(msg)
        got = []
        deadline = time.monotonic() + timeout
        quiet_until = time.monotonic() + settle_s
        while time.monotonic() < min(deadline, quiet_until):
            self.sock.settimeout(max(1e-3, min(deadline, quiet_until) - time.monotonic()))
            try:
                data, _ = self.sock.recvfrom(65535)
            except socket.timeout:
                break
            new = [m for m in self.mav.parse_buffer(data) or [] if m.get_type() != "HEARTBEAT"]
            if new:
                got += new
                quiet_until = time.monotonic() + settle_s
        return got

    def command(self, command: int, *params: float, sysid: int = 1):
        p = list(params) + [0.0] * (7 - len(params))
        self.send(mavlink.MAVLink_command_long_message(sysid, 0, command, 0, *p))
        return self.recv("COMMAND_ACK", where=lambda m: m.command == command)


@pytest.fixture
def gcs():
    made: list[TestGcs] = []

    def _make(port: int) -> TestGcs:
        g = TestGcs(port)
        made.append(g)
        return g

    yield _make
    for g in made:
        g.close()


AIR_START = """
[initial]
position_enu_m = [0.0, 0.0, {z}]
payload = "hanging"
"""


def airspeed_m_s(f: Frame) -> float:
    return f.state.true_airspeed / 100.0


def final_counters(proc: SitlProcess, link: str) -> dict[str, int]:
    line = proc.wait_log(r"stopped after")
    part = line.split(f"{link} ")[1].split(";")[0]
    return {k: int(v) for k, v in re.findall(r"(\w+)=(\d+)", part)}


# ================================================================================================
# command line
# ================================================================================================

def test_bad_config_exits_2_naming_the_field(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[payload]\nrope_length_m = -1.0\n")
    r = subprocess.run([sys.executable, "-m", "sitl.cli", "--config", str(path)], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "payload.rope_length_m" in r.stderr


def test_hil_rate_that_does_not_divide_the_physics_rate_exits_2():
    r = subprocess.run([sys.executable, "-m", "sitl.cli", "--hil-rate", "300",
                        "--hil-port", "0", "--sim-port", "0"], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "hil_rate_hz" in r.stderr


def test_help_exits_0():
    from sitl.cli import main
    assert main(["--help"]) == 0
    assert main(["--speed", "fast"]) == 2


# ================================================================================================
# HIL link
# ================================================================================================

def test_lockstep_on_the_ground_with_motors_off(start_sitl, autopilots):
    # Given the default ground start and an autopilot that answers with motors off
    sitl = start_sitl("--speed", "max")
    ap = autopilots(sitl.hil_port)
    first = ap.connect()
    # Then the first frame is at sim time 0 and carries truth but no mocap sample yet
    assert first.time_usec == 0
    assert first.state is not None and first.mocap is None
    # When it answers 250 frames (1 s of sim time)
    fl = ap.fly(250)
    # Then time advanced exactly 4000 us per answer (asserted in fly), and the IMU reads
    # gravity as an upward specific force: -9.81 on FRD z
    zacc = np.array([f.sensor.zacc for f in fl])
    assert zacc.mean() == pytest.approx(-9.81, abs=0.1)
    assert abs(np.mean([f.sensor.xacc for f in fl])) < 0.1
    assert all(f.sensor.fields_updated == FIELDS_UPDATED for f in fl)
    s = fl[-1].sensor
    assert s.abs_pressure == pytest.approx(955.9, abs=0.5)  # ISA at 488 m
    assert s.pressure_alt == pytest.approx(488.0, abs=1.0)
    assert s.temperature == pytest.approx(15.0)
    # the magnetic field points north and down: body x faces east (yaw 0 in ENU), so north is
    # to the left: negative FRD y; down is positive FRD z
    assert s.ymag < -0.15 and s.zmag > 0.3
    # truth: at the origin, at rest, facing east (NED yaw 90 deg)
    st = fl[-1].state
    assert st.time_usec == s.time_usec
    assert abs(st.lat - 473977420) <= 1 and abs(st.lon - 85455940) <= 1
    assert abs(st.alt - 488000) <= 1
    assert (st.vx, st.vy, st.vz) == (0, 0, 0)
    np.testing.assert_allclose(st.attitude_quaternion, [math.sqrt(0.5), 0, 0, math.sqrt(0.5)],
                               atol=1e-6)
    # mocap: 100 Hz of sim time, sample times on the 10 ms grid, each with a PAYLOAD vector
    mocap = [f for f in fl if f.mocap is not None]
    assert 99 <= len(mocap) <= 101
    t_moc = np.array([f.mocap.time_usec for f in mocap])
    assert set(np.diff(t_moc)) == {10000}
    assert all(f.mocap.time_usec <= f.time_usec - 5000 for f in mocap)  # 5 ms latency
    for f in mocap:
        assert f.debug is not None and f.debug.name == "PAYLOAD"
        assert f.debug.time_usec == f.mocap.time_usec
        np.testing.assert_allclose(f.mocap.q, st.attitude_quaternion, atol=0.01)
        assert abs(f.mocap.x) < 0.01 and abs(f.mocap.z) < 0.01
    assert all(f.debug is None for f in fl if f.mocap is None)


def test_no_answer_means_resend_and_no_advance_and_duplicates_do_not_double_step(
        start_sitl, autopilots):
    sitl = start_sitl("--speed", "max")
    ap = autopilots(sitl.hil_port)
    ap.connect()
    ap.fly(10)
    t = ap.current.time_usec
    # When the autopilot stops answering, Then the SITL re-sends the same frame (same
    # time_usec, every 20 ms) and does not advance (three re-sends, each waited for: the
    # SITL may be descheduled on a loaded machine)
    waiting = [ap.next_frame(timeout=2.0) for _ in range(3)]
    assert None not in waiting, "the SITL stopped re-sending"
    assert {f.time_usec for f in waiting} == {t}
    # When an answer arrives twice (a duplicate), Then it steps exactly once (re-sends of the
    # frame answered may still be on their way: they are not steps)
    buf = ap.answer(t)
    ap.send_raw(buf)
    nxt = ap.next_frame(timeout=2.0, after_us=t)
    assert nxt is not None, "no frame after the answer"
    after = [nxt] + ap.frames_without_answer(0.1)
    assert {f.time_usec for f in after} - {t} == {t + HIL_STEP_US}
    # When a stale answer (an old time_usec) arrives, Then it does not step either
    ap.answer(t)
    ap.answer(t - HIL_STEP_US)
    resent = ap.next_frame(timeout=2.0)
    assert resent is not None, "the SITL stopped re-sending"
    assert {f.time_usec for f in [resent] + ap.frames_without_answer(0.1)} == {t + HIL_STEP_US}
    ap.current = resent
    ap.fly(5)
    code = sitl.stop()
    assert code == 0
    c = final_counters(sitl, "HIL link")
    assert c["stale"] >= 3 and c["resends"] >= 3


def test_hover_command_holds_the_vehicle_with_the_payload_hanging(start_sitl, autopilots):
    # Given a start at 2 m with the payload hanging below (rope 0.4 m)
    sitl = start_sitl("--speed", "max", config=AIR_START.format(z=2.0))
    ap = autopilots(sitl.hil_port)
    first = ap.connect()
    # the rotors start at zero thrust: the first frame is free fall (specific force ~0)
    assert abs(first.sensor.zacc) < 0.2
    # When the autopilot commands the hover trim (M + m) g / (4 Mt) = 0.557 for 0.5 s
    fl = ap.fly(125, u=(0.557,) * 4)
    st = fl[-1].state
    height_m = (st.alt - 488000) / 1000.0
    # Then it stays in the air: the motor lag costs a few tenths of a metre, no more
    assert 1.5 < height_m < 2.0
    assert abs(st.vz) < 100  # cm/s, down positive
    # and the IMU reads hover: thrust balancing gravity, -9.81 on FRD z
    assert fl[-1].sensor.zacc == pytest.approx(-9.81, abs=0.3)
    # the payload hangs straight below the vehicle: +rope length on NED z (down)
    d = [f.debug for f in fl if f.debug is not None][-1]
    assert d.z == pytest.approx(0.4, abs=0.01)
    assert abs(d.x) < 0.01 and abs(d.y) < 0.01


def test_disarmed_controls_are_ignored(start_sitl, autopilots):
    sitl = start_sitl("--speed", "max", config=AIR_START.format(z=3.0))
    ap = autopilots(sitl.hil_port)
    ap.connect()
    # Given full throttle but no SAFETY_ARMED flag, Then the vehicle falls as if motors off
    fl = ap.fly(50, u=(1.0,) * 4, armed=False)
    assert fl[-1].state.vz > 150  # cm/s downward after 0.2 s of free fall


def test_garbage_is_counted_and_dropped_and_the_link_keeps_working(start_sitl, autopilots, gcs):
    sitl = start_sitl("--speed", "max")
    ap = autopilots(sitl.hil_port)
    ap.connect()
    ap.fly(5)
    t = ap.current.time_usec
    good = ap.mav
    bad_crc = bytearray(mavlink.MAVLink_hil_actuator_controls_message(
        t, [0.5] * 16, ARMED, 1).pack(good))
    bad_crc[-2] ^= 0x55
    unknown = bytearray(mavlink.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 3).pack(good))
    unknown[7:10] = bytes([0xEF, 0xCD, 0xAB])  # message id 0xABCDEF: in no dialect
    garbage = [bytes(random.Random(5).randrange(256) for _ in range(40)), b"\xfd\x09\x00",
               bytes(bad_crc), bytes(unknown), b"hello"]
    for g in garbage:
        ap.send_raw(g)
    # Then a wrong-CRC answer does not step; only re-sends of the same frame arrive
    first = ap.next_frame(timeout=2.0)
    assert first is not None, "the SITL stopped re-sending"
    assert {f.time_usec for f in [first] + ap.frames_without_answer(0.08)} == {t}
    ap.fly(20)
    g = gcs(sitl.sim_port)
    for b in garbage:
        g.sock.sendto(b, g.peer)
    g.heartbeat()
    assert g.param_set("SIM_WIND_SPD", 2.0).param_value == pytest.approx(2.0)
    ap.fly(5)
    code = sitl.stop()
    assert code == 0
    for link in ("HIL link", "sim-control"):
        c = final_counters(sitl, link)
        assert c["bad_crc"] == 1, (link, c)
        assert c["unknown_msgid"] == 1, (link, c)
        assert c["malformed"] >= 3, (link, c)


def test_link_lost_restored_and_a_new_autopilot_continues_the_flight(start_sitl, autopilots):
    sitl = start_sitl("--speed", "max", "--link-timeout", "0.3")
    ap = autopilots(sitl.hil_port)
    ap.connect()
    ap.fly(10)
    t = ap.current.time_usec
    # When the autopilot goes silent, Then the SITL reports the lost link once
    assert {f.time_usec for f in ap.frames_without_answer(0.6)} == {t}
    sitl.wait_log("HIL link lost", 2.0)
    # When it talks again, Then the link is restored and the same frame continues
    ap.heartbeat()
    sitl.wait_log("HIL link restored", 2.0)
    f = ap.next_frame(timeout=2.0)
    assert f is not None and f.time_usec == t
    ap.fly(10)
    t = ap.current.time_usec
    # When a new autopilot (another address) starts while the old one is silent
    time.sleep(0.1)
    ap2 = autopilots(sitl.hil_port)
    f2 = ap2.connect(timeout=5.0)
    # Then it takes over only once the old one is reported lost (a HEARTBEAT from anyone must
    # not hijack a live link), and receives the same flight where it stopped. (The frame can
    # reach ap2 before the SITL's log line reaches this process: wait for the line.)
    sitl.wait_log("HIL link restored: new autopilot", 2.0)
    assert sitl.log.count("HIL link lost") == 2
    assert sitl.log.index("HIL link restored: new autopilot") > sitl.log.rindex("HIL link lost")
    assert f2.time_usec == t
    ap2.fly(10)
    assert ap2.current.time_usec == t + 10 * HIL_STEP_US
    assert sitl.stop() == 0


def test_a_new_autopilot_deciding_over_an_airborne_vehicle_does_not_end_the_flight(
        start_sitl, autopilots):
    """Given a flight in the air (``--hold-on-disarm``) whose autopilot goes silent, When a new
    autopilot takes over the HIL link and answers its first frames disarmed (it has not seen
    the vehicle yet: a restarted qball-autopilot answers so until it decides to take over in
    flight), Then the flight clock goes on: no disarm, no hold, no second arming; and when a
    new autopilot stays disarmed, the vehicle comes down and its disarm counts at the ground
    (the clock holds there, not in mid-air)."""
    sitl = start_sitl("--speed", "max", "--link-timeout", "0.3", "--hold-on-disarm")
    ap = autopilots(sitl.hil_port)
    f0 = ap.connect()
    ground_mm = f0.state.alt
    ap.fly(300, u=(0.7,) * 4)  # climb
    ap.fly(50, u=(0.56,) * 4)
    assert (ap.current.state.alt - ground_mm) * 1e-3 > 0.5
    ap.frames_without_answer(0.6)
    sitl.wait_log("HIL link lost", 2.0)
    ap2 = autopilots(sitl.hil_port)
    ap2.connect(timeout=5.0)
    sitl.wait_log("HIL link restored: new autopilot", 2.0)
    ap2.fly(3, armed=False)  # undecided
    ap2.fly(50, u=(0.6,) * 4)  # it took over in flight
    assert "disarmed after" not in sitl.log and "clock held" not in sitl.log, sitl.log[-2000:]
    assert sitl.log.count("armed (flight time 0)") == 1

    ap2.frames_without_answer(0.6)
    deadline = time.monotonic() + 2.0
    while sitl.log.count("HIL link lost") < 2 and time.monotonic() < deadline:
        time.sleep(0.02)
    ap3 = autopilots(sitl.hil_port)
    ap3.connect(timeout=5.0)
    alts = []
    for _ in range(2000):  # disarmed answers until the clock holds (the vehicle falls)
        t = ap3.current.time_usec
        ap3.answer(t, armed=False)
        f = ap3.next_frame(timeout=1.0, after_us=t)
        if f is None:
            break
        ap3.current = f
        alts.append((f.state.alt - ground_mm) * 1e-3)
    sitl.wait_log("clock held", 2.0)
    print(f"fell from {alts[0]:.2f} m in {len(alts)} steps; last {alts[-1]:.3f} m")
    assert alts[0] > 0.3 and len(alts) > 25 and alts[-1] < 0.05
    assert sitl.log.count("disarmed after") == 1
    assert sitl.stop() == 0


def test_a_heartbeat_from_elsewhere_does_not_take_over_a_live_link(start_sitl, autopilots):
    sitl = start_sitl("--speed", "max", "--link-timeout", "0.5")
    ap = autopilots(sitl.hil_port)
    ap.connect()
    ap.fly(5)
    intruder = autopilots(sitl.hil_port)
    intruder.heartbeat()
    # the real autopilot answers a little slower than the re-send timeout: still its link
    for _ in range(5):
        time.sleep(0.03)
        intruder.heartbeat()
        ap.fly(1)
    ap.fly(20)
    sitl.wait_log("ignoring a second autopilot", 2.0)  # (its line may still be on its way)
    assert sitl.stop() == 0  # (after which all its output is read)
    assert "new autopilot" not in sitl.log and "HIL link lost" not in sitl.log


def test_state_rate_option_sends_truth_less_often(start_sitl, autopilots):
    sitl = start_sitl("--speed", "max", "--state-rate", "50")
    ap = autopilots(sitl.hil_port)
    ap.connect()
    fl = ap.fly(50)
    # Then HIL_STATE_QUATERNION comes every 5th frame, HIL_SENSOR every frame
    assert sum(f.state is not None for f in fl) == 10


@pytest.mark.parametrize("args, budget_us", [
    (("--speed", "max"), 200),  # the default of an unpaced lockstep
    (("--speed", "max", "--spin-us", "350"), 350),
    (("--speed", "max", "--spin-us", "0"), None),  # off
    (("--speed", "20"), None),  # paced: off by default
])
def test_the_answer_spin_is_on_unpaced_and_counts_its_waits(start_sitl, autopilots, args,
                                                             budget_us):
    """The SITL's busy-poll for the answer (qball_common.spinwait): every step is still
    exactly one answered frame, and the exit log says how many spun waits got their answer
    within the budget (how many do depends on the machine's load; their sum does not)."""
    sitl = start_sitl(*args)
    ap = autopilots(sitl.hil_port)
    ap.connect()
    ap.fly(100)  # asserts 4000 us per answer: no step lost or doubled
    assert sitl.stop() == 0
    assert "stopped after 100 HIL steps" in sitl.log
    lines = [ln for ln in sitl.lines if "HIL answer spin:" in ln]
    if budget_us is None:
        assert lines == []
        return
    m = re.search(r"HIL answer spin: (\d+) us budget, (\d+) of (\d+) spun waits answered "
                  r"within it", lines[0])
    assert m, lines
    assert int(m.group(1)) == budget_us
    hits, spun = int(m.group(2)), int(m.group(3))
    assert 0 <= hits <= spun <= 100
    assert spun >= 1  # the first wait always spins


def test_speed_1_is_paced_to_the_wall_clock(start_sitl, autopilots):
    """Paced: 1 s of sim time takes at least 1 s of wall time, less the 0.2 s the pacer may
    catch up after falling behind (and 50 ms of slack). Only this lower bound is machine
    independent: a loaded machine makes the flight slower, never faster. How closely it keeps
    pace is a benchmark figure (benchmarks/bench_lockstep.py), not a test."""
    sitl = start_sitl("--speed", "1")
    ap = autopilots(sitl.hil_port)
    ap.connect()
    ap.fly(5)
    t0 = time.monotonic()
    ap.fly(250)  # 1 s of sim time; an unpaced SITL flies it in about 30 ms
    wall = time.monotonic() - t0
    assert wall > 1.0 - 0.2 - 0.05, wall


def test_a_paced_run_that_falls_behind_the_wall_clock_says_so(start_sitl, autopilots):
    """Given --speed 20 (a 0.2 ms share of wall time per frame) and an autopilot that takes
    over 2 ms per answer, Then the simulator warns, naming the speed reached and asked (a slow
    controller slowed a paced flight without a word: found by review); a run that keeps pace
    (the test above) does not."""
    from sitl.bridge import BEHIND_WINDOW_S

    sitl = start_sitl("--speed", "20")
    ap = autopilots(sitl.hil_port)
    ap.connect()
    end = time.monotonic() + BEHIND_WINDOW_S + 1.5
    steps = 0
    while time.monotonic() < end and steps < 5000:
        ap.fly(1)
        time.sleep(0.002)
        steps += 1
    assert sitl.stop() == 0
    warned = [ln for ln in sitl.lines if "behind the wall clock" in ln]
    assert warned, sitl.log[-2000:]
    m = re.search(r"behind the wall clock: x([0-9.e+-]+) real time .* not the x20 asked "
                  r"\(a frame took ([0-9.]+) ms to be answered on average, its share is "
                  r"0.2 ms\)", warned[0])
    assert m, warned[0]
    assert float(m.group(1)) < 18.0 and float(m.group(2)) > 0.0


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_the_sitl_with_exit_code_0(start_sitl, autopilots, sig):
    sitl = start_sitl("--speed", "1")
    ap = autopilots(sitl.hil_port)
    ap.connect()
    ap.fly(20)
    # (paced and waiting for the next frame's time: the signal must end that wait)
    assert sitl.stop(sig) == 0
    assert "stopped after 20 HIL steps" in sitl.log


def test_sigterm_before_any_autopilot(start_sitl):
    sitl = start_sitl()
    sitl.wait_log("waiting for the autopilot", STARTUP_S)
    assert sitl.stop() == 0


# ================================================================================================
# sim-control endpoint
# ================================================================================================

def test_heartbeat_and_parameter_protocol(start_sitl, gcs):
    sitl = start_sitl("--instance", "2")  # system id 3; ports overridden by the harness
    g = gcs(sitl.sim_port)
    sitl.wait_log("waiting for the autopilot", STARTUP_S)
    g.heartbeat()
    hb = g.recv("HEARTBEAT", timeout=3.0)
    assert hb is not None
    assert hb.get_srcSystem() == 3 and hb.get_srcComponent() == mavlink.MAV_COMP_ID_USER1
    # (MAV_AUTOPILOT_GENERIC, not INVALID: MAVProxy would not talk to it; test_mavproxy.py)
    assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_GENERIC, mavlink.MAV_AUTOPILOT_GENERIC)
    # PARAM_REQUEST_LIST returns every SIM_* parameter once, with count and index
    g.send(mavlink.MAVLink_param_request_list_message(3, 0))
    seen = {}
    for _ in range(50):
        m = g.recv("PARAM_VALUE", timeout=1.0)
        if m is None:
            break
        seen[m.param_id] = m
        if len(seen) == len(SIM_PARAM_NAMES):
            break
    assert set(seen) == SIM_PARAM_NAMES
    assert {m.param_count for m in seen.values()} == {len(SIM_PARAM_NAMES)}
    assert sorted(m.param_index for m in seen.values()) == list(range(len(SIM_PARAM_NAMES)))
    assert all(m.param_type == mavlink.MAV_PARAM_TYPE_REAL32 for m in seen.values())
    # defaults: no mean wind; the config's direction_to 30 deg (ENU) comes from compass 240
    assert seen["SIM_WIND_SPD"].param_value == 0.0
    assert seen["SIM_WIND_DIR"].param_value == pytest.approx(240.0)
    assert seen["SIM_GUST_NOW"].param_value == 0.0
    # PARAM_SET echoes the new value; NaN, inf and out-of-range are refused with the old one
    spd = pytest.approx(6.7, abs=1e-6)  # float32 on the wire
    assert g.param_set("SIM_WIND_SPD", 6.7, sysid=3).param_value == spd
    assert g.param_set("SIM_WIND_SPD", float("nan"), sysid=3).param_value == spd
    assert g.param_set("SIM_WIND_SPD", float("inf"), sysid=3).param_value == spd
    assert g.param_set("SIM_WIND_SPD", 100.0, sysid=3).param_value == spd
    assert g.param_set("SIM_WIND_DIR", -5.0, sysid=3).param_value == pytest.approx(240.0)
    # read back by name and by index
    g.send(mavlink.MAVLink_param_request_read_message(3, 0, b"SIM_WIND_SPD", -1))
    assert g.recv("PARAM_VALUE").param_value == pytest.approx(6.7, abs=1e-6)
    g.send(mavlink.MAVLink_param_request_read_message(3, 0, b"", seen["SIM_WIND_TURB"].param_index))
    assert g.recv("PARAM_VALUE").param_id == "SIM_WIND_TURB"
    # a request for another system is not for this endpoint
    g.send(mavlink.MAVLink_param_request_read_message(9, 0, b"SIM_WIND_SPD", -1))
    assert g.recv("PARAM_VALUE", timeout=0.3) is None
    # every command gets an ACK: unknown ones UNSUPPORTED
    ack = g.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, sysid=3)
    assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED
    # MAVLink FTP (MAVProxy tries it for parameters) gets a NAK at once
    req = bytearray(251)
    req[0:2] = (7).to_bytes(2, "little")
    req[3] = 4  # OpenFileRO
    g.send(mavlink.MAVLink_file_transfer_protocol_message(0, 3, 0, list(req)))
    nak = g.recv("FILE_TRANSFER_PROTOCOL")
    assert nak is not None
    assert (nak.payload[0], nak.payload[3], nak.payload[5]) == (8, 129, 4)
    # refusals are answered as the autopilot answers them (found by review): a value out of
    # range gets PARAM_ERROR, then the old value, then the reason; one of another param_type
    # (its bytes would be another number) too, with TYPE_MISMATCH (7), or TYPE_UNSUPPORTED (6)
    # for a type no parameter is stored in
    kinds = lambda got: [m.get_type() for m in got]  # noqa: E731
    for value, ptype, error, reason in (
            (100.0, mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE,
             "SIM_WIND_SPD must be in [0, "),
            (5.0, mavlink.MAV_PARAM_TYPE_INT32, 7,
             "param SIM_WIND_SPD: param_type INT32 does not match its type REAL32"),
            (5.0, mavlink.MAV_PARAM_TYPE_REAL64, 6,
             "param SIM_WIND_SPD: param_type REAL64 does not match its type REAL32")):
        got = g.exchange(mavlink.MAVLink_param_set_message(3, 0, b"SIM_WIND_SPD", value, ptype))
        if error is not None:
            assert kinds(got)[0] == "PARAM_ERROR", kinds(got)
            assert (got[0].param_id, got[0].param_index, got[0].error) == (
                "SIM_WIND_SPD", seen["SIM_WIND_SPD"].param_index, error)
            got = got[1:]
        assert kinds(got)[0] == "PARAM_VALUE", kinds(got)
        assert got[0].param_value == spd
        assert "STATUSTEXT" in kinds(got)
        text = "".join(m.text for m in got if m.get_type() == "STATUSTEXT")
        assert reason in text and got[-1].severity == mavlink.MAV_SEVERITY_WARNING, text
    # an unknown name, set or read, and a read of an index out of range: DOES_NOT_EXIST
    for msg, index in ((mavlink.MAVLink_param_set_message(3, 0, b"SIM_NOPE", 1.0,
                                                          mavlink.MAV_PARAM_TYPE_REAL32), -1),
                       (mavlink.MAVLink_param_request_read_message(3, 0, b"SIM_NOPE", -1), -1),
                       (mavlink.MAVLink_param_request_read_message(3, 0, b"", 99), 99),
                       (mavlink.MAVLink_param_request_read_message(3, 0, b"SIM_WIND_SPD", -2),
                        -2)):
        got = g.exchange(msg)
        errors = [m for m in got if m.get_type() == "PARAM_ERROR"]
        assert [(m.param_index, m.error) for m in errors] == [
            (index, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST)], kinds(got)
        assert "PARAM_VALUE" not in kinds(got)
    # heartbeats keep coming (1 Hz) to a peer that has talked: two more, each within a
    # generous 10 s (the bound only tells "keeps coming" from "stopped"; no rate on the wall
    # clock of a loaded machine is asserted)
    for _ in range(2):
        assert g.recv("HEARTBEAT", timeout=10.0) is not None


def test_wind_set_by_parameter_starts_at_the_onset_and_blows_from_north(start_sitl, autopilots,
                                                                        gcs):
    # Given the vehicle hovering open-loop at 5 m, payload hanging
    sitl = start_sitl("--speed", "max", config=AIR_START.format(z=5.0))
    ap = autopilots(sitl.hil_port)
    ap.connect()
    g = gcs(sitl.sim_port)
    # When the GCS sets a 6.7 m/s wind from the north (compass 0), no turbulence, from 0.4 s on
    for name, value in (("SIM_WIND_TURB", 0.0), ("SIM_WIND_DIR", 0.0), ("SIM_WIND_T0", 0.4),
                        ("SIM_WIND_SPD", 6.7)):
        assert g.param_set(name, value).param_value == pytest.approx(value, abs=1e-6)
    hover = (0.557,) * 4
    before = ap.fly(75, u=hover)  # to t = 0.3 s
    # Then before the onset the airspeed is only the vehicle's own sinking speed
    assert max(airspeed_m_s(f) for f in before) < 1.0
    after = ap.fly(225, u=hover)  # to t = 1.2 s: onset at 0.4 s + 0.5 s ramp
    assert airspeed_m_s(after[-1]) == pytest.approx(6.7, abs=1.0)
    # and the wind from the north pushes the vehicle south: negative NED north velocity
    st = after[-1].state
    assert st.vx < -10  # cm/s
    assert abs(st.vy) < abs(st.vx) / 5


def test_gust_command_and_gust_now_parameter(start_sitl, autopilots, gcs):
    # Given the default ground start without mean wind (no turbulence either: W20 = 0)
    sitl = start_sitl("--speed", "max")
    ap = autopilots(sitl.hil_port)
    ap.connect()
    g = gcs(sitl.sim_port)
    assert max(airspeed_m_s(f) for f in ap.fly(25)) < 0.01
    # invalid gusts are DENIED, other commands UNSUPPORTED
    user1 = mavlink.MAV_CMD_USER_1
    assert g.command(user1, float("nan"), 0.0, 0.2, 0.3, 0.0).result == mavlink.MAV_RESULT_DENIED
    assert g.command(user1, 5.0, 0.0, -0.2, 0.3, 0.0).result == mavlink.MAV_RESULT_DENIED
    assert g.command(user1, 5.0, 0.0, 0.2, 0.3, -1.0).result == mavlink.MAV_RESULT_DENIED
    assert g.command(31011, 5.0).result == mavlink.MAV_RESULT_UNSUPPORTED
    # the rise and hold take the SIM_GUST_RISE / SIM_GUST_HOLD ranges, at their float32 limits
    # too (0.01 arrives as 0.0099999998; found by review)
    for rise_s, hold_s, result in ((61.0, 0.3, mavlink.MAV_RESULT_DENIED),
                                   (0.005, 0.3, mavlink.MAV_RESULT_DENIED),
                                   (0.2, 601.0, mavlink.MAV_RESULT_DENIED),
                                   (0.01, 600.0, mavlink.MAV_RESULT_ACCEPTED)):
        # (peak 0: the accepted one does not blow)
        assert g.command(user1, 0.0, 0.0, rise_s, hold_s, 0.0).result == result, rise_s
        if result == mavlink.MAV_RESULT_DENIED:  # the reason, as a STATUSTEXT (found by review)
            said = g.recv("STATUSTEXT", where=lambda m: "gust denied" in m.text)
            assert said is not None and ("rise_s" in said.text or "hold_s" in said.text), said
    assert g.param_set("SIM_GUST_RISE", 0.01).param_value == pytest.approx(0.01)
    assert g.param_set("SIM_GUST_RISE", 0.5).param_value == pytest.approx(0.5)
    assert max(airspeed_m_s(f) for f in ap.fly(25)) < 0.01
    # When a 5 m/s gust from the east is commanded now (rise 0.2 s, hold 0.3 s, no delay)
    ack = g.command(user1, 5.0, 90.0, 0.2, 0.3, 0.0)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    fl = ap.fly(250)
    speeds = np.array([airspeed_m_s(f) for f in fl])
    # Then the wind rises to the peak, holds, and falls back (the vehicle stays on the ground)
    assert speeds.max() == pytest.approx(5.0, abs=0.1)
    assert speeds[-1] < 0.05
    # When SIM_GUST_NOW is set to 1 with SIM_GUST_PEAK 3, Then it reads back 1 while that
    # gust blows (a client re-sending the set, as MAVProxy does until the echo matches, starts
    # no second gust), the wind gusts to 3 m/s, and it reads 0 again afterwards
    assert g.param_set("SIM_GUST_PEAK", 3.0).param_value == pytest.approx(3.0)
    assert g.param_set("SIM_GUST_NOW", 1.0).param_value == 1.0
    assert g.param_set("SIM_GUST_NOW", 1.0).param_value == 1.0
    speeds = np.array([airspeed_m_s(f) for f in ap.fly(400)])
    assert speeds.max() == pytest.approx(3.0, abs=0.1)
    assert g.param_set("SIM_GUST_NOW", 0.0).param_value == 0.0
