"""The whole stack as real processes: ``qball-sitl`` + ``qball-autopilot`` over loopback UDP.

Every test starts ``python -m sitl.cli`` and ``python -m autopilot.cli`` (or ``qball-stack``)
as subprocesses on free loopback ports (bound to port 0 first, then handed over with
``--hil-port``/``--sim-port``/``--sitl``/``--gcs-port``/``--out``), with their output in files
under the test's ``tmp_path``. A raw pymavlink ground station (``dialects.v20.common`` over a UDP
socket bound to the autopilot's ``--out`` port) plays QGC: it sends a GCS HEARTBEAT every wall
second and reads the sim clock from the messages' ``time_boot_ms``. Every process is killed in
a fixture finalizer; every wait is bounded in wall time and in the number of messages read.

Frames are those of README "Conventions": the wire is NED (z down), so 1 m up is
``LOCAL_POSITION_NED.z = -1``; the truth log is ENU (z up).
"""
from __future__ import annotations

import json
import math
import os
import re
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from qball_common.mavwire import mavlink  # noqa: E402

from autopilot.trajectory import paper_reference_array  # noqa: E402
from qball_flights.inprocess import fly_paper, flight_metrics  # noqa: E402
from qball_common.truthlog import read_truth_log  # noqa: E402
from net_harness import Proc  # noqa: E402
from qball_common.net import free_udp_ports  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
PAPER_CONFIG = REPO / "configs" / "paper_strong.toml"
STARTUP_S = 60.0  # wall: a first start on a fresh checkout compiles the numba kernels
MAX_MSGS = 2_000_000  # no receive loop reads more than this many messages
STOP_WAIT_S = 30.0  # wall: SIGTERM -> every process gone (a hang bound, not a speed goal)
GCS_SYSID, GCS_COMPID = 255, 190
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
ON_GROUND = mavlink.MAV_LANDED_STATE_ON_GROUND

#: PX4 custom_mode = main << 16 | sub << 24 (px4_custom_mode.h); sub modes only for AUTO (4)
PX4_MAIN = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
            7: "STABILIZED", 8: "RATTITUDE"}
PX4_AUTO_SUB = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND",
                8: "FOLLOW_TARGET", 9: "PRECLAND"}

#: message -> default rate (Hz of sim time) documented in autopilot.gcs.telemetry
TELEMETRY_HZ = {"ATTITUDE": 50.0, "LOCAL_POSITION_NED": 30.0, "GLOBAL_POSITION_INT": 10.0,
                "SYS_STATUS": 1.0, "EXTENDED_SYS_STATE": 2.0, "SERVO_OUTPUT_RAW": 10.0,
                "HEARTBEAT": 1.0}


def px4_mode(custom_mode: int) -> str:
    """Decode a PX4 custom_mode; AssertionError if it is not one."""
    assert custom_mode & 0xFFFF == 0, f"custom_mode {custom_mode:#x}: low 16 bits must be 0"
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    assert main in PX4_MAIN, f"custom_mode {custom_mode:#x}: main mode {main} is not PX4's"
    if main == 4:
        assert sub in PX4_AUTO_SUB, f"custom_mode {custom_mode:#x}: AUTO sub mode {sub}?"
        return f"AUTO.{PX4_AUTO_SUB[sub]}"
    if main == 3 and sub == 1:  # PX4_CUSTOM_SUB_MODE_POSCTL_ORBIT
        return "POSCTL.ORBIT"
    assert sub == 0, f"custom_mode {custom_mode:#x}: sub mode {sub} outside AUTO, ORBIT"
    return PX4_MAIN[main]


# ================================================================================================
# harness
# ================================================================================================

class Stack:
    """One SITL + autopilot pair on free ports; ``gcs`` is the ground station's port."""

    def __init__(self, start, tmp_path: Path):
        self._start = start
        self.tmp = tmp_path
        self.hil_port, self.sim_port, self.gcs_port, self.out_port = free_udp_ports(4)
        self.sitl: Proc | None = None
        self.autopilot: Proc | None = None
        self.n_sitl = 0
        self.n_autopilot = 0

    def start_sitl(self, *args: str) -> Proc:
        self.n_sitl += 1
        self.sitl = self._start(
            f"qball-sitl#{self.n_sitl}",
            [sys.executable, "-m", "sitl.cli", "--hil-port", str(self.hil_port),
             "--sim-port", str(self.sim_port), *args])
        return self.sitl

    def start_autopilot(self, *args: str) -> Proc:
        self.n_autopilot += 1
        self.autopilot = self._start(
            f"qball-autopilot#{self.n_autopilot}",
            [sys.executable, "-m", "autopilot.cli", "--sitl", f"127.0.0.1:{self.hil_port}",
             "--gcs-port", str(self.gcs_port), "--out", f"127.0.0.1:{self.out_port}", *args])
        return self.autopilot


@pytest.fixture
def start(tmp_path):
    """Factory ``start(name, argv) -> Proc``; every process is SIGKILLed at teardown and its
    output printed (pytest shows it when the test failed)."""
    procs: list[Proc] = []

    def _start(name: str, argv: list[str]) -> Proc:
        safe = re.sub(r"[^A-Za-z0-9_.-]", "_", name)
        p = Proc(name, argv, tmp_path / f"{len(procs):02d}-{safe}.log")
        procs.append(p)
        return p

    yield _start
    for p in procs:
        p.kill()
    for p in procs:
        print(f"--- {p.name}: exit {p.proc.returncode} ---\n{p.text()[-6000:]}")


@pytest.fixture
def stack(start, tmp_path) -> Stack:
    return Stack(start, tmp_path)


class GroundStation:
    """A raw pymavlink GCS bound to the autopilot's ``--out`` port.

    ``t_s`` is the sim time of the newest ``time_boot_ms`` received; every received message is
    stamped with it (``msg.sim_t``), so that messages without a time field can be placed on
    the sim clock too."""

    def __init__(self, port: int, autopilot_port: int, heartbeat: bool = True):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setblocking(False)
        self.autopilot = ("127.0.0.1", autopilot_port)
        self.mav = mavlink.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
        self.mav.robust_parsing = True
        self.heartbeat = heartbeat
        self.t_s: float | None = None
        self.last: dict[str, object] = {}
        self.texts: list[str] = []
        self.n_rx = 0
        self._hb_wall = -math.inf

    def close(self) -> None:
        self.sock.close()

    def send(self, msg) -> None:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        try:
            self.sock.sendto(buf, self.autopilot)
        except OSError:  # the autopilot is not there (killed): UDP, keep going
            pass

    def _tick(self) -> None:
        now = time.monotonic()
        if self.heartbeat and now - self._hb_wall >= 1.0:
            self._hb_wall = now
            self.send(mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                mavlink.MAV_STATE_ACTIVE, 3))

    def recv(self, timeout: float) -> list:
        """Messages received within ``timeout`` wall s (returns early once some arrived)."""
        self._tick()
        r, _, _ = select.select([self.sock], [], [], timeout)
        out = []
        if not r:
            return out
        for _ in range(10_000):
            try:
                data = self.sock.recv(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                continue
            for m in self.mav.parse_buffer(data) or []:
                if m.get_type() == "BAD_DATA":
                    continue
                t = getattr(m, "time_boot_ms", None)
                if t is not None:
                    self.t_s = t * 1e-3
                m.sim_t = self.t_s
                self.last[m.get_type()] = m
                if m.get_type() == "STATUSTEXT":
                    self.texts.append(m.text)
                out.append(m)
        self.n_rx += len(out)
        return out

    def messages(self, wall_s: float, max_msgs: int = MAX_MSGS):
        """Yield every message for ``wall_s`` wall seconds (bounded by ``max_msgs``)."""
        deadline = time.monotonic() + wall_s
        n = 0
        while n < max_msgs:
            left = deadline - time.monotonic()
            if left <= 0:
                return
            for m in self.recv(min(left, 0.05)):
                n += 1
                yield m

    def wait(self, pred, timeout: float, what: str):
        """The first message with ``pred(msg)`` within ``timeout`` wall s."""
        for m in self.messages(timeout):
            if pred(m):
                return m
        raise AssertionError(f"GCS: no {what} within {timeout} s (sim t = {self.t_s}); "
                             f"last: {sorted(self.last)}; texts: {self.texts[-10:]}")

    def wait_type(self, kind: str, timeout: float, pred=lambda m: True):
        return self.wait(lambda m: m.get_type() == kind and pred(m), timeout, kind)

    def run_for_sim(self, sim_s: float, wall_timeout: float):
        """Yield messages until the sim clock advanced by ``sim_s`` (bounded in wall time)."""
        t0 = self.t_s
        for m in self.messages(wall_timeout):
            yield m
            if t0 is None:
                t0 = self.t_s
            elif self.t_s is not None and self.t_s - t0 >= sim_s:
                return
        raise AssertionError(f"GCS: sim time did not advance by {sim_s} s within "
                             f"{wall_timeout} s wall (from {t0} to {self.t_s})")

    def wait_sim_running(self, timeout: float = STARTUP_S, t_min_s: float = 0.5) -> None:
        """Wait until the sim clock has passed ``t_min_s`` (before the SITL steps, the
        autopilot still sends telemetry stamped t = 0)."""
        self.wait(lambda m: self.t_s is not None and self.t_s >= t_min_s, timeout,
                  f"sim time >= {t_min_s} s")

    def command(self, command: int, *params: float, timeout: float = 5.0) -> int:
        """COMMAND_LONG to the autopilot; returns the COMMAND_ACK result."""
        p = list(params) + [0.0] * (7 - len(params))
        self.send(mavlink.MAVLink_command_long_message(1, 1, command, 0, *p))
        ack = self.wait_type("COMMAND_ACK", timeout, lambda m: m.command == command)
        assert ack.target_system == GCS_SYSID and ack.target_component == GCS_COMPID
        return ack.result

    def arm(self, timeout: float = 20.0) -> None:
        """Arm, retrying while the preflight checks deny it (estimate still converging)."""
        deadline = time.monotonic() + timeout
        result = None
        for _ in range(200):
            result = self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
            if result == ACCEPTED or time.monotonic() > deadline:
                break
            list(self.messages(0.1))
        assert result == ACCEPTED, f"arming: result {result}; texts {self.texts[-5:]}"

    def wait_hover(self, z_ned: float, timeout: float, tol: float = 0.05,
                   steady_s: float = 1.0):
        """Wait until LOCAL_POSITION_NED z is within ``tol`` of ``z_ned`` with |vz| < tol for
        ``steady_s`` of sim time; returns the last message."""
        since = None
        for m in self.messages(timeout):
            if m.get_type() != "LOCAL_POSITION_NED":
                continue
            if abs(m.z - z_ned) < tol and abs(m.vz) < tol:
                since = m.time_boot_ms if since is None else since
                if m.time_boot_ms - since >= steady_s * 1000:
                    return m
            else:
                since = None
        raise AssertionError(f"no steady hover at z = {z_ned} m within {timeout} s: last "
                             f"{self.last.get('LOCAL_POSITION_NED')}")


@pytest.fixture
def ground_station():
    """Factory ``ground_station(stack)`` -> GroundStation; closed at teardown."""
    made: list[GroundStation] = []

    def _make(st: Stack, heartbeat: bool = True) -> GroundStation:
        g = GroundStation(st.out_port, st.gcs_port, heartbeat)
        made.append(g)
        return g

    yield _make
    for g in made:
        g.close()


def take_off(gcs: GroundStation, alt_m: float = 1.0, timeout: float = 30.0):
    """Arm, NAV_TAKEOFF to ``alt_m``, wait for a steady hover; returns the hover message."""
    gcs.arm()
    assert gcs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                       alt_m) == ACCEPTED
    return gcs.wait_hover(-alt_m, timeout)


# ================================================================================================
# 1. the paper flight through the processes is the in-process flight
# ================================================================================================

@pytest.mark.slow
def test_paper_flight_through_the_processes_matches_the_in_process_flight(stack, tmp_path):
    """Given the paper's strong-wind scenario (seed 0, rbf) flown unpaced through qball-sitl
    and qball-autopilot --experiment paper until --stop-at 35
    Then the SITL's truth log has as many HIL steps as the in-process ``fly_paper`` flight, at
    the same sim times, and the vehicle positions agree to 1e-5 m, and every metric that the
    truth log determines agrees to 1e-6 relative (lengths: or 1e-7 m).

    Tolerance: the two flights are the same computation except that the HIL wire carries
    sensor values and motor commands as float32 (relative rounding 6e-8); the closed loop
    keeps that rounding from growing (measured 9e-8 m over the 35 s). 1e-5 m is two orders of
    magnitude above that and three below the flight's own errors (cm), so a real divergence
    (a dropped, repeated or reordered step, a different noise stream) fails it. The controller
    diagnostics (saturation fraction, RBF weight norm) are not on the wire, so those two
    metrics are not compared."""
    truth = tmp_path / "paper.truth"
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the autopilot's GCS output
    sink.bind(("127.0.0.1", stack.out_port))
    try:
        sitl = stack.start_sitl("--config", str(PAPER_CONFIG), "--speed", "max",
                                "--stop-at", "35", "--truth-log", str(truth), "--seed", "0")
        stack.start_autopilot("--experiment", "paper", "--controller", "rbf")
        code = sitl.wait(STARTUP_S + 60.0)
    finally:
        sink.close()
    assert code == 0, sitl.text()[-2000:]
    sitl.wait_log(r"reached --stop-at", 1.0)
    assert stack.autopilot.alive(), "the autopilot must outlive its simulator"
    stack.autopilot.signal(signal.SIGTERM)
    assert stack.autopilot.wait(10.0) == 0
    # neither process ran a kernel helper from Python in the whole flight (each such helper
    # is compiled again, uncached, at every start: qball_common.jit_inner; logged at exit)
    for proc in (sitl, stack.autopilot):
        assert "stopped after" in proc.text(), proc.text()[-2000:]
        assert "kernel helpers called from Python" not in proc.text(), proc.text()[-2000:]

    wire = read_truth_log(truth)
    ref = fly_paper("rbf", "strong", 0)
    assert len(wire.t_s) == len(ref.log.t_s) == 35 * 250
    np.testing.assert_array_equal(wire.t_s, ref.log.t_s)
    dpos = float(np.max(np.abs(wire.pos_enu_m - ref.log.pos_enu_m)))
    print(f"max |position difference| wire vs in-process: {dpos:.3g} m")
    assert dpos < 1e-6
    assert np.all(wire.payload_pos_enu_m[:, 2] >= 0.0)

    m_wire = flight_metrics(wire, paper_reference_array(wire.t_s, 0.0))
    compared = [k for k in ref.metrics if k in m_wire]
    assert set(ref.metrics) - set(compared) == {"saturated_fraction", "max_rbf_weight_norm"}
    assert len(compared) > 10
    worst = 0.0
    for k in compared:
        a, b = ref.metrics[k], m_wire[k]
        if isinstance(a, bool):
            assert a == b, k
            continue
        rel = abs(a - b) / abs(a) if a else abs(b)  # e.g. swing_excluded_fraction = 0
        worst = max(worst, rel)
        # lengths also to 1e-7 m absolute: a maximum of |error| follows the float32 rounding of
        # one sample, ~1e-8 m on a 1 cm maximum, more than 1e-6 of it
        ok = rel <= 1e-6 or (k.endswith("_m") and abs(a - b) <= 1e-7)
        assert ok, f"{k}: in-process {a!r}, through the processes {b!r}"
    print(f"worst relative metric difference: {worst:.3g}")
    assert ref.metrics["diverged"] is False


# ================================================================================================
# 2. a raw pymavlink client on the GCS link
# ================================================================================================

@pytest.mark.parametrize("speed", [1.0, 5.0])
def test_heartbeat_and_telemetry_rates_in_sim_time(stack, ground_station, speed):
    """Given the stack at --speed 1 and at --speed 5 (vehicle on the ground) and a raw client on
    the autopilot's --out port
    Then HEARTBEAT comes at ~1 Hz of sim time from a QUADROTOR / PX4 autopilot whose
    custom_mode decodes to a PX4 mode (POSCTL while disarmed), and each telemetry stream
    comes at its documented rate per second of *sim* time (time_boot_ms; messages without a
    time field are placed on the sim clock of the newest timed one), whatever the speed."""
    window_s = 3.0 * speed  # sim seconds measured (3 s of wall time)
    stack.start_sitl("--speed", f"{speed:g}")
    stack.start_autopilot()
    gcs = ground_station(stack)
    hb = gcs.wait_type("HEARTBEAT", STARTUP_S)
    gcs.wait_sim_running()
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.type == mavlink.MAV_TYPE_QUADROTOR
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4  # the default --identity px4
    assert hb.mavlink_version == 3
    assert px4_mode(hb.custom_mode) == "POSCTL"
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & ARMED

    stamps: dict[str, list[float]] = {k: [] for k in TELEMETRY_HZ}
    t_start, wall0 = gcs.t_s, time.monotonic()
    t_end = t_start
    for m in gcs.run_for_sim(window_s, wall_timeout=3.0 + 20.0):
        # (the window ends at the last message counted: the GCS's clock is that of the newest
        # message of the batch it read, whose rest is not yielded)
        t_end = m.sim_t if m.sim_t is not None else t_end
        kind = m.get_type()
        if kind == "HEARTBEAT":
            assert m.type == mavlink.MAV_TYPE_QUADROTOR
            px4_mode(m.custom_mode)
        if kind in stamps:
            if kind == "SERVO_OUTPUT_RAW":
                stamps[kind].append(m.time_usec * 1e-6)
            else:
                stamps[kind].append(m.time_boot_ms * 1e-3 if hasattr(m, "time_boot_ms")
                                    else m.sim_t)
    wall = time.monotonic() - wall0
    span = t_end - t_start
    factor = span / wall
    print(f"--speed {speed:g}: {span:.2f} s of sim time in {wall:.2f} s wall "
          f"(x{factor:.2f}); rates (Hz of sim time):")
    # (the factor is printed, not asserted: on a loaded machine the pair falls behind its
    # pace and this reader lags behind the socket; that the SITL never runs ahead of its pace
    # is test_sitl_bridge's machine-independent check, and the rates below are in sim time)
    for kind, hz in TELEMETRY_HZ.items():
        ts = np.array(stamps[kind])
        expected = hz * span
        assert abs(len(ts) - expected) <= max(1.5, 0.03 * expected), \
            f"{kind}: {len(ts)} in {span:.2f} s of sim time, expected {hz:g} Hz"
        if hz >= 10.0:  # enough samples for intervals: the rate and the largest gap
            rate = (len(ts) - 1) / (ts[-1] - ts[0])
            gap = float(np.max(np.diff(ts)))
            print(f"  {kind}: {rate:.2f} (max gap {gap * 1e3:.0f} ms)")
            assert rate == pytest.approx(hz, rel=0.03), kind
            assert gap <= 1.0 / hz + 0.0045, f"{kind}: a gap of {gap * 1e3:.0f} ms"
        else:
            print(f"  {kind}: {len(ts) / span:.2f}")


def test_parameters_and_command_acks(stack, ground_station):
    """Given the stack at --speed 5
    When a raw client sends PARAM_REQUEST_LIST
    Then it receives param_count PARAM_VALUEs with unique names and indices 0..count-1;
    And COMPONENT_ARM_DISARM, NAV_TAKEOFF and NAV_LAND are ACCEPTED, an unknown command is
    UNSUPPORTED, each acknowledged to the sender; the vehicle, still on the ground when LAND
    comes, disarms itself."""
    stack.start_sitl("--speed", "5")
    stack.start_autopilot()
    gcs = ground_station(stack)
    gcs.wait_sim_running()

    gcs.send(mavlink.MAVLink_param_request_list_message(1, 1))
    seen: dict[int, str] = {}
    count = None
    for m in gcs.messages(15.0):
        if m.get_type() != "PARAM_VALUE":
            continue
        name = m.param_id
        assert 0 < len(name) <= 16 and name.isprintable(), name
        assert m.param_count == (count if count is not None else m.param_count)
        count = m.param_count
        assert 0 <= m.param_index < count
        assert seen.setdefault(m.param_index, name) == name, "one index, two names"
        assert math.isfinite(m.param_value), name
        if len(seen) == count:
            break
    assert count is not None and count > 10, count
    assert sorted(seen) == list(range(count)), f"missing indices {set(range(count)) - set(seen)}"
    assert len(set(seen.values())) == count, "duplicate parameter names"
    print(f"{count} parameters")

    unknown = 65000
    assert unknown not in mavlink.enums["MAV_CMD"]
    assert gcs.command(unknown) == mavlink.MAV_RESULT_UNSUPPORTED
    gcs.arm()
    assert gcs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                       1.0) == ACCEPTED
    assert gcs.command(mavlink.MAV_CMD_NAV_LAND) == ACCEPTED
    # still on the ground: LAND touches down at once and disarms after COM_DISARM_LAND
    gcs.wait_type("HEARTBEAT", 10.0, lambda m: not m.base_mode & ARMED)


# ================================================================================================
# 3. a GCS flight: arm, take off, hold, land
# ================================================================================================

@pytest.mark.slow
def test_arm_takeoff_hold_land_lifts_and_sets_down_the_payload(stack, ground_station,
                                                               tmp_path):
    """Given the stack at --speed 4 (paced, so the GCS heartbeats keep the vehicle connected)
    When the client arms, commands NAV_TAKEOFF to 1 m, waits for a steady hover, holds 5 s of
    sim time and commands NAV_LAND
    Then the hover stays within 5 cm of 1 m (LOCAL_POSITION_NED z = -1.0; horizontally within
    10 cm of where it became steady: the lift-off of the payload excites a swing that decays
    during the hold, measured 3-5 cm), the vehicle lands
    (EXTENDED_SYS_STATE ON_GROUND) and disarms itself (HEARTBEAT without SAFETY_ARMED);
    And the truth log shows the payload lifted off the ground (z > 0.05 m) during the hover
    and set down on it (z == 0) at the end."""
    truth = tmp_path / "gcs_flight.truth"
    sitl = stack.start_sitl("--speed", "4", "--truth-log", str(truth))
    stack.start_autopilot()
    gcs = ground_station(stack)
    gcs.wait_sim_running()

    hover = take_off(gcs, 1.0, timeout=20.0)
    x0, y0 = hover.x, hover.y
    hb = gcs.wait_type("HEARTBEAT", 5.0)
    assert hb.base_mode & ARMED and px4_mode(hb.custom_mode) == "AUTO.LOITER"
    t_hold0 = gcs.t_s
    worst_z = worst_xy = 0.0
    for m in gcs.run_for_sim(5.0, wall_timeout=15.0):
        if m.get_type() == "LOCAL_POSITION_NED":
            worst_z = max(worst_z, abs(m.z + 1.0))
            worst_xy = max(worst_xy, math.hypot(m.x - x0, m.y - y0))
        elif m.get_type() == "HEARTBEAT":
            assert m.base_mode & ARMED
    t_hold1 = gcs.t_s
    print(f"hold {t_hold0:.2f}..{t_hold1:.2f} s: max |z error| {worst_z * 100:.2f} cm, "
          f"max xy drift {worst_xy * 100:.2f} cm")
    assert worst_z < 0.05
    assert worst_xy < 0.10  # the swing excited when the payload leaves the ground decays here

    assert gcs.command(mavlink.MAV_CMD_NAV_LAND) == ACCEPTED
    gcs.wait_type("EXTENDED_SYS_STATE", 20.0, lambda m: m.landed_state == ON_GROUND)
    t_landed = gcs.t_s
    gcs.wait_type("HEARTBEAT", 10.0, lambda m: not m.base_mode & ARMED)
    t_disarmed = gcs.t_s
    print(f"landed at t = {t_landed:.2f} s, disarmed by t = {t_disarmed:.2f} s")
    list(gcs.run_for_sim(0.5, wall_timeout=10.0))  # a little time on the ground
    sitl.signal(signal.SIGTERM)
    assert sitl.wait(5.0) == 0

    log = read_truth_log(truth)
    hold = (log.t_s >= t_hold0) & (log.t_s <= t_hold1)
    assert hold.sum() > 4 * 250
    pz = log.payload_pos_enu_m[:, 2]
    vz = log.pos_enu_m[:, 2]
    print(f"truth in the hold: vehicle z {vz[hold].min():.4f}..{vz[hold].max():.4f} m, "
          f"payload z {pz[hold].min():.4f}..{pz[hold].max():.4f} m; at the end vehicle z "
          f"{vz[-1]:.4g} m, payload z {pz[-1]:.4g} m")
    assert np.all(pz[hold] > 0.05), "the payload was not lifted during the hover"
    assert np.all(np.abs(vz[hold] - 1.0) < 0.05)
    assert pz[-1] == 0.0, "the payload is not resting on the ground at the end"
    assert np.all(log.u[-50:] == 0.0), "motors still commanded after the disarm"


# ================================================================================================
# 4. killing either process mid-flight
# ================================================================================================

@pytest.mark.slow
def test_killed_autopilot_freezes_the_sim_and_a_restarted_one_holds_the_vehicle(
        stack, ground_station, tmp_path):
    """Given a hover at 1 m (--speed 4)
    When the autopilot is SIGKILLed
    Then the SITL keeps running, logs "HIL link lost" and freezes sim time;
    When a new autopilot starts on the same ports
    Then the SITL logs "HIL link restored" and continues at the frozen time, and the new
    autopilot finds itself in the air and holds (armed, AUTO.LOITER): the vehicle stays within
    0.3 m of where it was when the old one died (truth log)."""
    truth = tmp_path / "autopilot_restart.truth"
    sitl = stack.start_sitl("--speed", "4", "--truth-log", str(truth))
    ap1 = stack.start_autopilot()
    gcs = ground_station(stack)
    gcs.wait_sim_running()
    take_off(gcs, 1.0, timeout=20.0)
    list(gcs.run_for_sim(1.0, wall_timeout=10.0))

    mark = len(sitl.text())
    ap1.proc.send_signal(signal.SIGKILL)
    ap1.wait(5.0)
    lost = sitl.wait_log(r"HIL link lost.*sim time frozen at ([0-9.]+) s", 5.0, mark)
    t_frozen = float(lost.group(1))
    time.sleep(1.0)  # frozen: the lockstep SITL has nobody to step with
    assert sitl.alive()
    assert "HIL link restored" not in sitl.text()[mark:]

    ap2 = stack.start_autopilot()
    restored = sitl.wait_log(r"HIL link restored.*at t = ([0-9.]+) s", STARTUP_S, mark)
    t_resumed = float(restored.group(1))
    print(f"autopilot killed: sim frozen at {t_frozen:.3f} s, resumed at {t_resumed:.3f} s")
    assert t_resumed == t_frozen
    hb = gcs.wait_type("HEARTBEAT", STARTUP_S,
                       lambda m: m.base_mode & ARMED and m.sim_t is not None
                       and m.sim_t > t_frozen + 0.1)
    assert px4_mode(hb.custom_mode) == "AUTO.LOITER"
    assert any("started in flight" in t for t in gcs.texts), gcs.texts
    list(gcs.run_for_sim(3.0, wall_timeout=15.0))
    assert ap2.alive()
    sitl.signal(signal.SIGTERM)
    assert sitl.wait(5.0) == 0

    log = read_truth_log(truth)
    k0 = int(np.searchsorted(log.t_s, t_frozen - 1e-9))
    assert abs(log.t_s[k0] - t_frozen) < 1e-9
    p0 = log.pos_enu_m[k0]
    after = log.pos_enu_m[k0:]
    dev = np.linalg.norm(after - p0, axis=1)
    np.testing.assert_allclose(np.diff(log.t_s), 0.004, atol=1e-9,
                               err_msg="a HIL step was repeated or lost over the restart")
    print(f"at the kill: vehicle at {np.round(p0, 3)} m; over the next "
          f"{log.t_s[-1] - t_frozen:.2f} s: max deviation {dev.max() * 100:.1f} cm, "
          f"lowest z {after[:, 2].min():.3f} m")
    assert p0[2] > 0.9
    k = int(np.argmax(dev))
    assert dev.max() < 0.3, (f"the restarted autopilot did not hold: at t = "
                             f"{log.t_s[k0 + k]:.3f} s the vehicle was at "
                             f"{np.round(after[k], 3)} m, {dev.max():.2f} m from "
                             f"{np.round(p0, 3)} m; it ended at {np.round(after[-1], 3)} m")


@pytest.mark.slow
def test_an_autopilot_that_never_had_a_simulator_says_so_at_exit(stack):
    """Given qball-autopilot started without a simulator on its HIL link, When it is stopped
    (SIGTERM) Then its exit log says it stopped before the first control step, with no
    simulator connected, instead of a count of 0 steps at a sim time of -1 s."""
    ap = stack.start_autopilot("--log-level", "INFO")
    ap.wait_log(r"HIL client on", STARTUP_S)
    ap.signal(signal.SIGTERM)
    assert ap.wait(STOP_WAIT_S) == 0, ap.text()[-2000:]
    line = ap.wait_log(r"stopped \w+ .*", 1.0).group(0)
    assert line.startswith("stopped before the first control step (no simulator connected); "
                           "GCS link "), line
    assert "control steps" not in ap.text(), ap.text()[-2000:]


def test_killed_sitl_is_reported_and_a_restarted_one_is_flown_again(stack, ground_station):
    """Given a hover at 1 m (--speed 4)
    When the SITL is SIGKILLed
    Then the autopilot keeps running and reports the loss (STATUSTEXT "simulator link lost",
    log "HIL link lost") while its HEARTBEAT goes on;
    When a new SITL starts on the same ports (a new flight from t = 0)
    Then the same autopilot detects the restart, is disarmed on the ground, and arm + takeoff
    to 1 m work again."""
    sitl1 = stack.start_sitl("--speed", "4")
    ap = stack.start_autopilot()
    gcs = ground_station(stack)
    gcs.wait_sim_running()
    take_off(gcs, 1.0, timeout=20.0)
    t_kill = gcs.t_s

    mark = len(ap.text())
    sitl1.proc.send_signal(signal.SIGKILL)
    sitl1.wait(5.0)
    gcs.wait_type("STATUSTEXT", 5.0, lambda m: "simulator link lost" in m.text)
    ap.wait_log(r"HIL link lost", 2.0, mark)
    n_hb = sum(m.get_type() == "HEARTBEAT" for m in gcs.messages(1.5))
    assert n_hb >= 1, "no HEARTBEAT while the simulator is gone"
    assert ap.alive()

    stack.start_sitl("--speed", "4")
    ap.wait_log(r"sim time went back \(SITL restarted\)", STARTUP_S, mark)
    gcs.wait_type("STATUSTEXT", 10.0, lambda m: "simulator link restored" in m.text)
    hb = gcs.wait_type("HEARTBEAT", 10.0, lambda m: m.sim_t is not None and m.sim_t < t_kill)
    assert not hb.base_mode & ARMED
    hover = take_off(gcs, 1.0, timeout=20.0)
    print(f"SITL killed at t = {t_kill:.2f} s; after its restart the vehicle hovers at "
          f"z = {-hover.z:.3f} m by t = {gcs.t_s:.2f} s")
    assert gcs.t_s < t_kill + 30.0
    assert ap.alive()


# ================================================================================================
# 5. qball-stack on its default ports
# ================================================================================================

def _module_of(pid: int) -> bytes | None:
    """The module a ``python -m MODULE`` process runs (None: not that yet, e.g. a child
    between its fork and its exec, whose command line is its parent's or empty)."""
    try:
        argv = Path("/proc", str(pid), "cmdline").read_bytes().split(b"\0")
    except OSError:
        return None
    return argv[2] if len(argv) > 2 and argv[1] == b"-m" else None


def _children_of(pid: int) -> list[int]:
    """Direct children of ``pid`` (Linux /proc)."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path("/proc", entry, "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        if int(fields[1]) == pid and fields[0] != "Z":
            out.append(int(entry))
    return out


def _running(pid: int) -> bool:
    try:
        stat = Path("/proc", str(pid), "stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2:].split()[0] != "Z"


@pytest.fixture
def stack_process(tmp_path):
    """Runs ``qball-stack``; at teardown SIGTERM, then SIGKILL of it and of each child it
    started (by pid)."""
    holder: dict = {"proc": None, "children": set()}

    def _run(*args: str) -> Proc:
        p = Proc("qball-stack", [sys.executable, "-m", "qball_flights.stack", *args],
                 tmp_path / "qball-stack.log")
        holder["proc"] = p
        return p

    yield _run, holder
    p = holder["proc"]
    if p is None:
        return
    if p.alive():
        holder["children"].update(_children_of(p.pid))
        p.signal(signal.SIGTERM)
        try:
            p.wait(6.0)
        except subprocess.TimeoutExpired:
            pass
    for pid in holder["children"]:
        if _running(pid):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
    p.kill()
    print(f"--- qball-stack: exit {p.proc.returncode} ---\n{p.text()[-6000:]}")


def _bind_or_skip(port: int, keep: list) -> None:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", port))
    except OSError as exc:
        s.close()
        for k in keep:
            k.close()
        pytest.skip(f"qball-stack uses the default port udp 127.0.0.1:{port}, which is in use "
                    f"({exc.strerror}); this test needs the default ports free")
    keep.append(s)


def _cmdline(pid: int) -> str:
    try:
        return Path("/proc", str(pid), "cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc for child pids")
def test_a_router_that_dies_stops_no_flight_and_a_killed_stack_leaves_no_child(stack_process):
    """Given ``qball-stack --free-ports --zenoh`` up (router, simulator, autopilot), when its
    router is SIGKILLed, then the stack says the bus is down and goes on, its simulator and
    autopilot still running 3 s later (before: the stack stopped every flight and exited 1;
    docs/ZENOH.md: the bus never stops a flight); when the stack itself is SIGKILLed, then
    its children exit too (before: they flew on for ever as orphans; found by review)."""
    from qball_common.net import free_tcp_port

    run, holder = stack_process
    proc = run("--free-ports", "--zenoh", f"tcp/127.0.0.1:{free_tcp_port()}", "--log-level",
               "WARNING")
    proc.wait_log(r"1 vehicle up after", STARTUP_S)
    kids = _children_of(proc.pid)
    holder["children"].update(kids)
    routers = [k for k in kids if "gcs_tools.router" in _cmdline(k)]
    flyers = [k for k in kids if k not in routers]
    assert len(routers) == 1 and len(flyers) == 2, [_cmdline(k) for k in kids]
    os.kill(routers[0], signal.SIGKILL)
    proc.wait_log(r"router was killed by SIGKILL \(exit code -9\) .*the zenoh bus is down, "
                  r"the flights go on without it", 30.0)
    time.sleep(3.0)  # (a lower bound: they must still be running after it)
    assert proc.alive() and all(_running(k) for k in flyers), proc.text()
    os.kill(proc.pid, signal.SIGKILL)
    deadline = time.monotonic() + 20.0  # (a hang bound: SIGTERM, then their clean exit)
    while time.monotonic() < deadline and any(_running(k) for k in flyers):
        time.sleep(0.05)
    left = [_cmdline(k) for k in flyers if _running(k)]
    assert not left, f"still running after the stack was killed: {left}"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc for child pids")
def test_qball_stack_two_vehicles_distinct_ids_and_sigterm_stops_all(stack_process):
    """Given the default ports of instances 0 and 1 free (HIL 4560/4561, sim-control
    14560/14561, GCS link 18570/18571, GCS outputs 14550/14551)
    When ``qball-stack --count 2 --speed max`` runs
    Then it starts 4 processes, HEARTBEATs of system 1 arrive on 14550 and of system 2 on
    14551 (and no other system on either);
    When it gets SIGTERM
    Then it and all 4 children are gone within 5 s."""
    socks: list[socket.socket] = []
    for port in (4560, 4561, 14560, 14561, 18570, 18571, 14550, 14551):
        _bind_or_skip(port, socks)
    listeners = socks[-2:]
    for s in socks[:-2]:  # the stack's own ports: free them for it
        s.close()
    run, holder = stack_process
    try:
        proc = run("--count", "2", "--speed", "max", "--log-level", "WARNING")
        deadline = time.monotonic() + STARTUP_S
        kids: list[int] = []
        for _ in range(int(STARTUP_S / 0.05)):
            kids = _children_of(proc.pid)
            holder["children"].update(kids)
            if len(kids) >= 4 or time.monotonic() > deadline or not proc.alive():
                break
            time.sleep(0.05)
        assert len(kids) == 4, f"children {kids}\n{proc.text()}"
        cmdlines: list = []
        for _ in range(int(STARTUP_S / 0.05)):  # (a child just forked has not exec'd yet)
            cmdlines = sorted((_module_of(k) or b"") for k in kids)
            if all(cmdlines) or time.monotonic() > deadline:
                break
            time.sleep(0.05)
        assert cmdlines == [b"autopilot.cli"] * 2 + [b"sitl.cli"] * 2, cmdlines

        systems: dict[int, set[int]] = {14550: set(), 14551: set()}
        parsers = {p: mavlink.MAVLink(None) for p in systems}
        for p in parsers.values():
            p.robust_parsing = True
        deadline = time.monotonic() + STARTUP_S
        for _ in range(MAX_MSGS):
            if all(systems.values()) or time.monotonic() > deadline:
                break
            r, _, _ = select.select(listeners, [], [], 0.05)
            for s in r:
                port = s.getsockname()[1]
                data = s.recv(65535)
                for m in parsers[port].parse_buffer(data) or []:
                    if m.get_type() == "HEARTBEAT":
                        systems[port].add(m.get_srcSystem())
        # a few more heartbeats: nobody else shows up
        for _ in range(200):
            r, _, _ = select.select(listeners, [], [], 0.01)
            for s in r:
                for m in parsers[s.getsockname()[1]].parse_buffer(s.recv(65535)) or []:
                    if m.get_type() == "HEARTBEAT":
                        systems[s.getsockname()[1]].add(m.get_srcSystem())
        assert systems == {14550: {1}, 14551: {2}}, systems
        assert proc.alive() and all(_running(k) for k in kids)

        # They stop within a second or two; the generous bound only tells "stopped" from
        # "hangs" (Python's exit of 5 processes on a loaded shared machine can take seconds).
        t0 = time.monotonic()
        proc.signal(signal.SIGTERM)
        for _ in range(1200):
            if not proc.alive() and not any(_running(k) for k in kids):
                break
            if time.monotonic() - t0 > STOP_WAIT_S:
                break
            time.sleep(0.025)
        took = time.monotonic() - t0
        print(f"qball-stack and its 4 children stopped {took:.2f} s after SIGTERM")
        assert not proc.alive(), f"qball-stack still running {STOP_WAIT_S:g} s after SIGTERM"
        assert not [k for k in kids if _running(k)], \
            f"children still running {STOP_WAIT_S:g} s after SIGTERM"
        assert proc.proc.returncode == 0, proc.text()
    finally:
        for s in listeners:
            s.close()


def test_qball_stack_flies_a_controller_of_ones_own(stack_process):
    """``qball-stack --controller path/to/file.py:Name`` hands the user's controller to every
    autopilot (as qball-autopilot, the main job and the experiments take it): the vehicle
    comes up, flies the paper mission with it until ``--duration``, and the stack exits 0; a
    controller that does not import stops the stack with exit code 1, naming it."""
    spec = f"{REPO / 'examples' / 'controllers' / 'pd_hover.py'}:PD"
    run, _holder = stack_process
    proc = run("--free-ports", "--count", "1", "--speed", "max", "--experiment", "paper",
               "--controller", spec, "--duration", "6", "--log-level", "INFO")
    proc.wait(STARTUP_S + 30.0)
    text = proc.text()
    assert proc.proc.returncode == 0, text[-3000:]
    assert "qball-stack: 1 vehicle up after" in text
    assert f"controller {spec}" in text  # the autopilot's own start-up line
    steps = re.search(r"autopilot\.app INFO: stopped after (\d+) control steps", text)
    assert steps and int(steps.group(1)) > 1000, text[-3000:]  # it flew, not just started

    bad = run("--free-ports", "--count", "1", "--speed", "max", "--experiment", "paper",
              "--controller", "no_such_module_q:Ctl", "--duration", "6")
    bad.wait(STARTUP_S + 30.0)
    assert bad.proc.returncode == 2  # refused before any child starts, in one line
    lines = [ln for ln in bad.text().splitlines() if ln.strip()]
    assert lines == ["qball-stack: error: controller 'no_such_module_q:Ctl': cannot import "
                     "'no_such_module_q': ModuleNotFoundError: No module named "
                     "'no_such_module_q'"], lines


_TAKEN_PORT_STACK = """
import json, sys
sys.path.insert(0, sys.argv[1])
from net_harness import TakenLinkPorts
from qball_flights import stack
pick = TakenLinkPorts(int(sys.argv[2]))
stack.free_udp_ports = pick  # the stack's choice of free ports, its first choice with a taken one
code = stack.main(sys.argv[3:])
print("CHOSEN " + json.dumps({"busy": pick.busy, "chosen": pick.chosen}), flush=True)
sys.exit(code)
"""


@pytest.mark.parametrize("index, processes, taker", [
    (0, "pairs", "sitl[0]"), (3, "pairs", "autopilot[0]"), (7, "shared", "autopilot")],
    ids=["pairs-hil-port", "pairs-gcs-link-port", "shared-gcs-link-port"])
def test_qball_stack_starts_again_when_a_chosen_free_port_was_taken(stack_process, tmp_path,
                                                                     index, processes, taker):
    """Given ``qball-stack --free-ports --count 2`` whose first choice of ports has one that
    another program holds (as if taken between the choice and the process meant for it: the
    first simulator's HIL port, the first autopilot's GCS link, the second vehicle's GCS link
    in the shared processes), Then the process that cannot bind it exits, the stack says so,
    stops the others and starts them all again on newly chosen ports; both vehicles come up on
    those, and it exits 0 after ``--duration``."""
    run, holder = stack_process
    proc = Proc("qball-stack", [sys.executable, "-c", _TAKEN_PORT_STACK,
                                str(Path(__file__).parent), str(index), "--free-ports",
                                "--count", "2", "--processes", processes, "--speed", "max",
                                "--duration", "1", "--log-level", "WARNING"],
                tmp_path / "qball-stack-taken.log")
    holder["proc"] = proc
    proc.wait(STARTUP_S + 30.0)
    text = proc.text()
    assert proc.proc.returncode == 0, text[-3000:]
    notes = [ln for ln in text.splitlines() if "starting again on other free ports" in ln]
    assert len(notes) == 1 and taker in notes[0], text[-3000:]
    assert "qball-stack: 2 vehicles up after" in text and "qball-stack: error:" not in text, \
        text[-3000:]
    got = json.loads(text[text.rindex("CHOSEN ") + 7:].splitlines()[0])
    assert len(got["chosen"]) == 2 and got["chosen"][0][index] == got["busy"]
    assert got["busy"] not in got["chosen"][1]
    for v in range(2):  # the vehicles came up on the second choice's ports
        assert f"HIL {got['chosen'][1][4 * v]}" in text
