"""``qball-gcs`` as users run it: ``python -m gcs_tools.cli`` in a subprocess.

Sections:

* the command line itself: ``--help`` of every command, usage errors (exit 2, one line, no
  traceback), unreachable endpoints (exit 1 within the timeout);
* mission files: the spiral generator reproduces the shipped missions, ``show`` and
  ``validate`` on the shipped and on malformed files;
* the mission protocol and ``fly`` against :class:`FakeVehicle`, a vehicle written here from the
  MAVLink spec (mission server with injectable losses and rejections, command ACKs, telemetry
  in sim time, a scripted flight), so the client is tested independently of the autopilot;
* wind against a real ``qball-sitl`` (param echo, ACK, and the wind it then simulates, seen
  in HIL_STATE_QUATERNION.true_airspeed by a test autopilot on the HIL link);
* the real stack (``qball-sitl`` + ``qball-autopilot``): a gust triggered by ``qball-gcs wind
  gust --at 20`` raises the truth-log tracking error of a hover and the controller recovers;
  ``monitor --once``; ``report`` on the recorded tlog + truth log; missions and ``fly`` on the
  real autopilot and the end-to-end ``qball-paper-flight`` (skipped, with the reason, while the
  autopilot does not accept missions).

Every process runs on free loopback ports and is killed in a fixture finalizer; every loop is
bounded in count and wall time.
"""
from __future__ import annotations

from qball_common.net import free_udp_ports  # noqa: E402
import contextlib
import json
import math
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from gcs_tools import mavclient as mc
from gcs_tools import mission_client
from qball_common.proctree import ChildProcess
from gcs_tools.fly import Console, FlyOptions, arm, takeoff, wait_until
from gcs_tools.missionfile import load_mission
from qball_common.geodesy import DEFAULT_ORIGIN, geodetic_to_enu

REPO = Path(__file__).resolve().parents[2]
MISSIONS = REPO / "missions"
STARTUP_S = 90.0  # wall: a first start compiles the numba kernels
CLI_TIMEOUT_S = 60.0
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
PX4_MODES = {"POSCTL": (3, 0), "AUTO.TAKEOFF": (4, 2), "AUTO.LOITER": (4, 3),
             "AUTO.MISSION": (4, 4), "AUTO.LAND": (4, 6)}


# ================================================================================================
# harness
# ================================================================================================

def run_cli(*args: str, timeout: float = CLI_TIMEOUT_S) -> subprocess.CompletedProcess:
    """``python -m gcs_tools.cli ARGS``; asserts that no traceback was printed."""
    r = subprocess.run([sys.executable, "-m", "gcs_tools.cli", *map(str, args)], cwd=REPO,
                       stdin=subprocess.DEVNULL, capture_output=True, text=True,
                       timeout=timeout, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    assert "Traceback" not in r.stderr, r.stderr
    assert "Traceback" not in r.stdout, r.stdout
    return r


def run_paper_flight(*args: str, timeout: float) -> subprocess.CompletedProcess:
    """``python -m qball_flights.paper_flight ARGS`` (the main job, ``qball-paper-flight``);
    asserts that no traceback was printed."""
    r = subprocess.run([sys.executable, "-m", "qball_flights.paper_flight", *map(str, args)],
                       cwd=REPO, stdin=subprocess.DEVNULL, capture_output=True, text=True,
                       timeout=timeout, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    assert "Traceback" not in r.stderr + r.stdout, r.stderr
    return r


def error_line(r: subprocess.CompletedProcess) -> str:
    """The one 'qball-gcs...: error: ...' line of stderr."""
    lines = [ln for ln in r.stderr.splitlines() if ": error:" in ln]
    assert len(lines) == 1, f"expected one error line, got:\n{r.stderr}"
    return lines[0]


class Proc:
    """A child (:class:`qball_common.proctree.ChildProcess`) with its output in a file; killed
    by the ``procs`` fixture."""

    def __init__(self, name: str, argv: list[str], log_path: Path):
        self.name = name
        self.log_path = log_path
        self.child = ChildProcess(name, argv, log_path, cwd=REPO,
                                  env={"PYTHONUNBUFFERED": "1"}, new_session=False).start()
        self.proc = self.child.proc

    def stop(self, timeout: float = 5.0) -> int | None:
        return self.child.stop(timeout)

    def text(self) -> str:
        return self.log_path.read_text(encoding="utf-8", errors="replace")


@pytest.fixture
def procs(tmp_path):
    """Factory ``procs(name, argv)`` -> Proc; every process is stopped (then killed) at the
    end and its output shown when the test fails."""
    made: list[Proc] = []

    def _start(name: str, argv: list[str]) -> Proc:
        p = Proc(name, argv, tmp_path / f"{name}.log")
        made.append(p)
        return p

    yield _start
    for p in reversed(made):
        p.stop()
        print(f"--- {p.name} ---\n{p.text()[-3000:]}")


class Stack:
    """qball-sitl + qball-autopilot on free ports; ``gcs_port`` is where the telemetry goes."""

    def __init__(self, procs, tmp_path: Path, *, speed: str = "max", config: str | None = None,
                 truth: bool = True, tlog: bool = True):
        self.hil, self.sim, self.link, self.gcs_port = free_udp_ports(4)
        self.truth = tmp_path / "truth.bin" if truth else None
        self.tlog = tmp_path / "flight.tlog" if tlog else None
        sitl = [sys.executable, "-m", "sitl.cli", "--hil-port", str(self.hil), "--sim-port",
                str(self.sim), "--speed", speed, "--log-level", "WARNING"]
        if config is not None:
            sitl += ["--config", config]
        if self.truth:
            sitl += ["--truth-log", str(self.truth)]
        ap = [sys.executable, "-m", "autopilot.cli", "--sitl", f"127.0.0.1:{self.hil}",
              "--gcs-port", str(self.link), "--out", f"127.0.0.1:{self.gcs_port}",
              "--speed", speed, "--log-level", "WARNING"]
        if self.tlog:
            ap += ["--tlog", str(self.tlog)]
        self.sitl_proc = procs("qball-sitl", sitl)
        self.ap_proc = procs("qball-autopilot", ap)

    @property
    def vehicle(self) -> str:  # what the telemetry is sent to
        return f"udpin:127.0.0.1:{self.gcs_port}"

    @property
    def vehicle_link(self) -> str:  # the autopilot's own port
        return f"udpout:127.0.0.1:{self.link}"

    @property
    def sim_endpoint(self) -> str:
        return f"udpout:127.0.0.1:{self.sim}"

    def stop(self) -> None:
        self.ap_proc.stop()
        self.sitl_proc.stop()


def wait_stack_up(stack: Stack) -> None:
    """Until the autopilot answers on its own port (the processes may still be compiling)."""
    with mc.Connection(mc.parse_endpoint(stack.vehicle_link)) as conn:
        deadline = time.monotonic() + STARTUP_S
        while time.monotonic() < deadline:
            try:
                conn.connect(1.0)
                conn.wait(lambda m: hasattr(m, "time_boot_ms"), 5.0)
                return
            except mc.LinkTimeout:
                for p in (stack.sitl_proc, stack.ap_proc):
                    assert p.proc.poll() is None, f"{p.name} died:\n{p.text()}"
    raise AssertionError("the stack did not come up")


@contextlib.contextmanager
def hovering_at_1_m(stack: Stack):
    """The stack up and a ground station of its own connected, the vehicle armed and hovering
    at 1 m: yields (the connection, the fly options, the arming's sim time)."""
    wait_stack_up(stack)
    console, opts = Console(quiet=True), FlyOptions()
    with mc.Connection(mc.parse_endpoint(stack.vehicle)) as conn:
        conn.connect(10.0)
        t_arm = arm(conn, opts, console)
        takeoff(conn, 1.0, opts, console)
        yield conn, opts, t_arm


class HilAutopilot:
    """Plays the autopilot on the SITL's HIL link: answers each frame with zero motors,
    keeps the last HIL_STATE_QUATERNION (truth)."""

    def __init__(self, hil_port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.25)
        self.peer = ("127.0.0.1", hil_port)
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.mav.robust_parsing = True
        self.sensor_usec: int | None = None

    def close(self) -> None:
        self.sock.close()

    def _send(self, msg) -> None:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        self.sock.sendto(buf, self.peer)

    def _frame(self, timeout_s: float = 0.25) -> tuple[int, object] | None:
        """(HIL_SENSOR time_usec, last HIL_STATE_QUATERNION) of the next frame (None: nothing
        for ``timeout_s``)."""
        state = None
        self.sock.settimeout(timeout_s)
        for _ in range(100):
            try:
                data, _ = self.sock.recvfrom(65535)
            except socket.timeout:
                return None
            for m in self.mav.parse_buffer(data) or []:
                if m.get_type() == "HIL_STATE_QUATERNION":
                    state = m
                elif m.get_type() == "HIL_SENSOR":
                    return m.time_usec, state
        return None

    def connect(self) -> None:
        deadline = time.monotonic() + STARTUP_S
        while time.monotonic() < deadline:
            self._send(mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC, 0, 0, 3, 3))
            f = self._frame()
            if f is not None:
                self.sensor_usec = f[0]
                return
        raise AssertionError("the SITL sent no HIL frame")

    def fly(self, n: int, armed: bool = False) -> list[float]:
        """Answer n frames (motors off; ``armed``: with the armed flag, as an armed vehicle on
        the ground); returns the true airspeed (m/s) of each new frame."""
        speeds = []
        mode = mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
        for _ in range(n):
            self._send(mavlink.MAVLink_hil_actuator_controls_message(
                self.sensor_usec, [0.0] * 16, mode, 1))
            for _ in range(20):  # re-sent frames have the same time_usec
                f = self._frame(5.0)  # (a loaded machine may pause the SITL for a while)
                assert f is not None, "the SITL stopped sending frames"
                if f[0] > self.sensor_usec:
                    break
            self.sensor_usec = f[0]
            speeds.append(f[1].true_airspeed / 100.0)
        return speeds


# ------------------------------------------------------------------------------- fake vehicle
#: the fake vehicle's parameters: name -> (value, lowest, highest)
FAKE_PARAMS = {"MPC_XY_VEL_MAX": (1.0, 0.05, 10.0), "MPC_Z_VEL_MAX_UP": (0.5, 0.05, 5.0)}


class FakeVehicle:
    """A MAVLink vehicle in a thread, written from the spec (not from the client).

    Mission server (mission_type 0): upload answered with MISSION_REQUEST_INT and a final
    MISSION_ACK (NO_SPACE above ``max_items`` items, UNSUPPORTED_FRAME for local frames),
    download, clear, DO_SET_MISSION_CURRENT. ``faults``: "ignore_first_count",
    "ignore_first_item3", "ignore_first_request1" (download), "silent_missions" (never answer).
    Commands: arm (DENIED with a STATUSTEXT the first ``deny_arm`` times), takeoff, land,
    MISSION_START / DO_SET_MODE AUTO.MISSION, SET_MESSAGE_INTERVAL, else UNSUPPORTED.
    Parameters (:data:`FAKE_PARAMS`, REAL32, case-sensitive ids): listed, read by name and set
    (each set recorded in ``param_sets``), PARAM_ERROR DOES_NOT_EXIST for a name it lacks, and
    VALUE_OUT_OF_RANGE with the echo of the kept value for one outside its range.
    Flight: sim time runs at ``rate`` x wall time; in AUTO.MISSION one item is reached every
    ``item_s`` sim seconds (MISSION_ITEM_REACHED + MISSION_CURRENT); after a last NAV_LAND it
    disarms, otherwise it holds. ``interrupt_at``: switch to ``interrupt_mode`` (POSCTL) when
    that item starts;
    ``pause_at``: hold (AUTO.LOITER, as another ground station's "Pause") for 10 sim seconds
    (1 s of wall time) when that item starts, then switch to ``after_pause`` (fly the mission
    on: AUTO.MISSION).
    Telemetry goes to 127.0.0.1:``gcs_port`` and to every peer that talked to it; the landed
    state (EXTENDED_SYS_STATE) from ``landed_from_s`` of sim time on (a real vehicle sends it
    at its own rate, not with its first HEARTBEAT).
    """

    def __init__(self, gcs_port: int, *, sysid: int = 1, max_items: int = 100,
                 faults: tuple[str, ...] = (), deny_arm: int = 1, item_s: float = 0.5,
                 rate: float = 10.0, interrupt_at: int | None = None,
                 interrupt_mode: str = "POSCTL", pause_at: int | None = None,
                 after_pause: str = "AUTO.MISSION", landed_from_s: float = 0.0):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.dests = [("127.0.0.1", gcs_port)]
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.mav.robust_parsing = True
        self.sysid = sysid
        self.max_items, self.faults, self.deny_arm = max_items, set(faults), deny_arm
        self.item_s, self.rate, self.interrupt_at = item_s, rate, interrupt_at
        self.pause_at, self._resume_t, self.after_pause = pause_at, None, after_pause
        self.interrupt_mode = interrupt_mode
        self.landed_from_s = landed_from_s
        self.items: list = []  # the stored mission (MISSION_ITEM_INT messages)
        self.counts_received = 0
        self.list_requests = 0  # MISSION_REQUEST_LIST received: downloads begun
        self.params = {name: v for name, (v, _, _) in FAKE_PARAMS.items()}
        self.param_sets: list[tuple[str, float]] = []  # PARAM_SETs taken, in order
        self.items_received: list[int] = []
        self.commands: list[int] = []
        self.t = 0.0
        self.armed = False
        self.mode = "POSCTL"
        self.current = 0
        self.alt = 0.0
        self._rx: list | None = None
        self._next = {"hb": 0.0, "fast": 0.0, "mc": 0.0}
        self._event_t = math.inf
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> "FakeVehicle":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.sock.close()

    @property
    def link(self) -> str:
        return f"udpout:127.0.0.1:{self.port}"

    def send(self, msg) -> None:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        for d in self.dests:
            try:
                self.sock.sendto(buf, d)
            except OSError:
                pass

    # --- loop ---------------------------------------------------------------------------
    def _run(self) -> None:
        wall = time.monotonic()
        for _ in range(10_000_000):
            if self._stop.wait(0.005):
                return
            now = time.monotonic()
            self.t += (now - wall) * self.rate
            wall = now
            for _ in range(1000):
                try:
                    data, addr = self.sock.recvfrom(65535)
                except (BlockingIOError, OSError):
                    break
                if addr not in self.dests:
                    self.dests.append(addr)
                for m in self.mav.parse_buffer(data) or []:
                    if m.get_type() != "BAD_DATA":
                        self._handle(m)
            self._fly()
            self._telemetry()

    def _telemetry(self) -> None:
        ms = int(self.t * 1000)
        main, sub = PX4_MODES[self.mode]
        if self.t >= self._next["hb"]:
            self._next["hb"] = self.t + 1.0
            base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (ARMED if self.armed else 0)
            self.send(self.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR,
                                                mavlink.MAV_AUTOPILOT_GENERIC, base,
                                                (main << 16) | (sub << 24), 4))
        if self.t >= self._next["fast"]:
            self._next["fast"] = self.t + 0.1
            self.send(self.mav.attitude_encode(ms, 0, 0, 0, 0, 0, 0))
            self.send(self.mav.local_position_ned_encode(ms, 0, 0, -self.alt, 0, 0, 0))
            self.send(self.mav.global_position_int_encode(ms, 0, 0, 0, int(self.alt * 1000),
                                                          0, 0, 0, 0))
            landed = 2 if self.armed and self.alt > 0 else 1
            if self.t >= self.landed_from_s:
                self.send(self.mav.extended_sys_state_encode(0, landed))
            for name, value in (("ERR_X", 0.012), ("ERR_Y", -0.034), ("ERR_Z", 0.001),
                                ("SWG_ALPHA", 0.05), ("SWG_BETA", 0.0), ("DHAT_X", 0.25),
                                ("DHAT_Y", -0.5), ("DHAT_Z", 0.0), ("WNORM_X", 1.5),
                                ("SAT", 0.0)):
                self.send(self.mav.named_value_float_encode(ms, name.encode(), value))
            pwm = 1557 if self.armed else 1000
            self.send(self.mav.servo_output_raw_encode(ms * 1000 & 0xFFFFFFFF, 0, *[pwm] * 4,
                                                       0, 0, 0, 0))
        if self.t >= self._next["mc"]:
            self._next["mc"] = self.t + 1.0
            self._mission_current()
            vision = mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION
            self.send(self.mav.sys_status_encode(vision, vision, vision, 0, 0, -1, -1, 0, 0, 0,
                                                 0, 0, 0))

    def _mission_current(self) -> None:
        state = (mavlink.MISSION_STATE_ACTIVE if self.mode == "AUTO.MISSION" else
                 mavlink.MISSION_STATE_NOT_STARTED if self.items else
                 mavlink.MISSION_STATE_NO_MISSION)
        self.send(self.mav.mission_current_encode(self.current, len(self.items), state))

    def _fly(self) -> None:
        if self.mode == "AUTO.TAKEOFF" and self.t >= self._event_t:
            self.alt, self.mode = self._takeoff_alt, "AUTO.LOITER"
        if self.mode == "AUTO.LAND" and self.t >= self._event_t:
            self.alt, self.armed, self.mode = 0.0, False, "POSCTL"
        if self._resume_t is not None and self.t >= self._resume_t:
            self._resume_t, self.mode = None, self.after_pause
            self._event_t = self.t + (30.0 if self.mode == "AUTO.LAND" else self.item_s)
            self._mission_current()
        if self.mode != "AUTO.MISSION" or self.t < self._event_t:
            return
        self.send(self.mav.mission_item_reached_encode(self.current))
        if self.current == len(self.items) - 1:
            if self.items[-1].command == mavlink.MAV_CMD_NAV_LAND:
                self.alt, self.armed, self.mode = 0.0, False, "POSCTL"
            else:
                self.mode = "AUTO.LOITER"
            self._mission_current()
            return
        self.current += 1
        self.alt = max(self.alt, 1.0)
        self._event_t = self.t + self.item_s
        if self.interrupt_at is not None and self.current == self.interrupt_at:
            self.mode = self.interrupt_mode
            if self.mode == "AUTO.LAND":  # a landing that lasts (30 sim s, 3 s of wall time)
                self._event_t = self.t + 30.0
        if self.pause_at is not None and self.current == self.pause_at:
            self.pause_at, self.mode, self._resume_t = None, "AUTO.LOITER", self.t + 10.0
        self._mission_current()

    # --- messages -----------------------------------------------------------------------
    def _ack(self, m, result: int) -> None:
        self.send(self.mav.mission_ack_encode(m.get_srcSystem(), m.get_srcComponent(), result))

    def _first(self, fault: str) -> bool:
        if fault in self.faults:
            self.faults.discard(fault)
            return True
        return False

    def _handle(self, m) -> None:
        kind = m.get_type()
        if getattr(m, "target_system", self.sysid) not in (0, self.sysid):
            return
        if kind == "MISSION_COUNT":
            self.counts_received += 1
        if kind.startswith("MISSION_") and "silent_missions" in self.faults:
            return
        if kind == "MISSION_COUNT":
            if self._first("ignore_first_count"):
                return
            if m.count > self.max_items:
                self._ack(m, mavlink.MAV_MISSION_NO_SPACE)
                return
            self._rx = [None] * m.count
            if m.count == 0:
                self.items = []
                self._ack(m, mavlink.MAV_MISSION_ACCEPTED)
                return
            self.send(self.mav.mission_request_int_encode(m.get_srcSystem(),
                                                          m.get_srcComponent(), 0))
        elif kind == "MISSION_ITEM_INT" and self._rx is not None:
            self.items_received.append(m.seq)
            if m.seq == 3 and self._first("ignore_first_item3"):
                return
            expected = next(i for i, v in enumerate(self._rx) if v is None)
            if m.seq != expected:
                self.send(self.mav.mission_request_int_encode(m.get_srcSystem(),
                                                              m.get_srcComponent(), expected))
                return
            if m.frame not in (0, 2, 3, 5, 6):
                self._rx = None
                self._ack(m, mavlink.MAV_MISSION_UNSUPPORTED_FRAME)
                return
            self._rx[m.seq] = m
            if m.seq == len(self._rx) - 1:
                self.items, self._rx, self.current = list(self._rx), None, 0
                self._ack(m, mavlink.MAV_MISSION_ACCEPTED)
            else:
                self.send(self.mav.mission_request_int_encode(m.get_srcSystem(),
                                                              m.get_srcComponent(), m.seq + 1))
        elif kind == "MISSION_REQUEST_LIST":
            self.list_requests += 1
            self.send(self.mav.mission_count_encode(m.get_srcSystem(), m.get_srcComponent(),
                                                    len(self.items)))
        elif kind == "MISSION_REQUEST_INT":
            if m.seq == 1 and self._first("ignore_first_request1"):
                return
            if 0 <= m.seq < len(self.items):
                it = self.items[m.seq]
                self.send(self.mav.mission_item_int_encode(
                    m.get_srcSystem(), m.get_srcComponent(), it.seq, it.frame, it.command,
                    0, it.autocontinue, it.param1, it.param2, it.param3, it.param4, it.x, it.y,
                    it.z))
        elif kind == "MISSION_CLEAR_ALL":
            self.items, self.current = [], 0
            self._ack(m, mavlink.MAV_MISSION_ACCEPTED)
        elif kind in ("PARAM_REQUEST_READ", "PARAM_SET"):
            self._param(m)
        elif kind == "PARAM_REQUEST_LIST":
            for index, (name, value) in enumerate(self.params.items()):
                self.send(self.mav.param_value_encode(name.encode(), value,
                                                      mavlink.MAV_PARAM_TYPE_REAL32,
                                                      len(self.params), index))
        elif kind == "COMMAND_LONG":
            self.commands.append(m.command)
            result = self._command(m)
            self.send(self.mav.command_ack_encode(m.command, result, 0, 0, m.get_srcSystem(),
                                                  m.get_srcComponent()))

    def _param(self, m) -> None:
        name = m.param_id
        to = (m.get_srcSystem(), m.get_srcComponent())
        if name not in self.params:
            self.send(self.mav.param_error_encode(*to, name.encode(), -1,
                                                  mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST))
            return
        if m.get_type() == "PARAM_SET":
            _, lo, hi = FAKE_PARAMS[name]
            if lo <= m.param_value <= hi:
                self.params[name] = m.param_value
                self.param_sets.append((name, m.param_value))
            else:
                self.send(self.mav.param_error_encode(
                    *to, name.encode(), -1, mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE))
        index = list(self.params).index(name)
        self.send(self.mav.param_value_encode(name.encode(), self.params[name],
                                              mavlink.MAV_PARAM_TYPE_REAL32, len(self.params),
                                              index))

    def _command(self, m) -> int:
        c = m.command
        ok, denied = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED
        if c == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if m.param1 == 1 and self.deny_arm > 0:
                self.deny_arm -= 1
                self.send(self.mav.statustext_encode(4, b"preflight: no position estimate"))
                return denied
            self.armed = m.param1 == 1
            return ok
        if c == mavlink.MAV_CMD_NAV_TAKEOFF:
            if not self.armed:
                return denied
            self._takeoff_alt = m.param7
            self.mode, self._event_t = "AUTO.TAKEOFF", self.t + 1.0
            return ok
        if c == mavlink.MAV_CMD_NAV_LAND:
            self.mode, self._event_t = "AUTO.LAND", self.t + 1.0
            return ok
        if c in (mavlink.MAV_CMD_MISSION_START, mavlink.MAV_CMD_DO_SET_MODE):
            if c == mavlink.MAV_CMD_DO_SET_MODE and (m.param2, m.param3) != (4, 4):
                return mavlink.MAV_RESULT_UNSUPPORTED
            if not self.items or not self.armed:
                return denied
            self.mode, self.current, self._event_t = "AUTO.MISSION", 0, self.t + self.item_s
            return ok
        if c == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
            if not 0 <= m.param1 < len(self.items):
                return denied
            self.current = int(m.param1)
            self._mission_current()
            return ok
        if c == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            return ok
        return mavlink.MAV_RESULT_UNSUPPORTED


@pytest.fixture
def gcs_port() -> int:
    return free_udp_ports(1)[0]


# ================================================================================================
# the command line
# ================================================================================================

COMMANDS = [(), ("mission",), ("mission", "spiral"), ("mission", "show"),
            ("mission", "validate"), ("mission", "upload"), ("mission", "download"),
            ("mission", "clear"), ("mission", "set-current"), ("fly",), ("wind",),
            ("wind", "set"), ("wind", "gust"), ("wind", "show"), ("monitor",), ("report",),
            ("arm",), ("disarm",), ("takeoff",), ("land",), ("rtl",),
            ("hold",), ("mode",)]


def test_every_command_has_help_that_exits_0():
    from gcs_tools.cli import main
    import contextlib
    import io
    for cmd in COMMANDS:
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            assert main([*cmd, "--help"]) == 0, cmd
        assert "usage: qball-gcs" in buf.getvalue(), cmd


def test_unknown_subcommand_and_bad_usage_exit_2_with_one_line():
    # Given a subcommand that does not exist, When run, Then exit 2 and a one-line error
    r = run_cli("frobnicate")
    assert r.returncode == 2
    assert "invalid choice: 'frobnicate'" in error_line(r)
    r = run_cli("mission", "frobnicate")
    assert r.returncode == 2 and "invalid choice" in error_line(r)
    for args, needle in ((("mission",), "action is required"), ((), "command is required"),
                         (("wind", "set", "--speed", "fast"), "expected a number"),
                         (("wind", "set"), "at least one of"),
                         (("mission", "download", "--connect", "tcp:1.2.3.4:5"), "udpin"),
                         (("report", "x.tlog", "--windows", "35:5"), "END > START")):
        r = run_cli(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert needle in error_line(r), (args, r.stderr)


def test_unreachable_endpoints_fail_with_exit_1_within_the_timeout():
    # The error names the timeout that was applied (1 s, not a default) or the refusal that
    # ended the wait at once; how long the whole command took is not asserted: on a loaded
    # machine starting Python alone can take seconds (run_cli's CLI_TIMEOUT_S bounds a hang).
    port = free_udp_ports(1)[0]
    for args in (("mission", "download", "--connect", f"udpin:127.0.0.1:{port}",
                  "--timeout", "1"),
                 ("fly", str(MISSIONS / "hover_test.plan"), "--connect",
                  f"udpin:127.0.0.1:{port}", "--timeout", "1"),
                 ("monitor", "--once", "--connect", f"udpout:127.0.0.1:{port}", "--timeout",
                  "1", "--no-sim")):
        r = run_cli(*args)
        assert r.returncode == 1, (args, r.stderr)
        line = error_line(r)
        # udpin waits for a HEARTBEAT (the 1 s given); udpout hears "refused" from the OS
        assert "no HEARTBEAT" in line and ("within 1 s" in line or "connection refused" in line)
    # a vehicle on ports of its own without --sim: the monitor says whose wind it would show
    r = run_cli("monitor", "--once", "--connect", f"udpout:127.0.0.1:{port}", "--timeout", "1")
    assert r.returncode == 1
    assert "note: the wind comes from the simulator at udpout:127.0.0.1:14560 (the default " \
        "of instance 0); give --sim" in r.stderr
    # a sim endpoint where nothing listens: the OS says so (at once: no timeout was waited for)
    r = run_cli("wind", "set", "--speed", "3", "--sim", f"udpout:127.0.0.1:{port}")
    assert r.returncode == 1
    assert "connection refused" in error_line(r) and "within" not in error_line(r), r.stderr


# ================================================================================================
# mission files
# ================================================================================================

def test_spiral_defaults_reproduce_the_shipped_paper_missions(tmp_path):
    for ext in ("plan", "waypoints"):
        out = tmp_path / f"spiral.{ext}"
        r = run_cli("mission", "spiral", "-o", out)
        assert r.returncode == 0, r.stderr
        assert "40 items" in r.stdout
        assert out.read_bytes() == (MISSIONS / f"paper_spiral.{ext}").read_bytes()


def test_spiral_options_make_a_valid_mission_of_the_asked_shape(tmp_path):
    out = tmp_path / "s.waypoints"
    r = run_cli("mission", "spiral", "-o", out, "--center", "1,1", "--radius", "1.5",
                "--turns", "2", "--points-per-turn", "8", "--climb-per-turn", "0.5",
                "--start-alt", "1", "--speed", "0.4", "--spline",
                "--origin=-35.363261,149.165230,584")
    assert r.returncode == 0, r.stderr
    m = load_mission(out)
    # takeoff, speed, 2 * 8 + 1 spline waypoints, land
    assert [it.command for it in m.items].count(mavlink.MAV_CMD_NAV_SPLINE_WAYPOINT) == 17
    assert len(m.items) == 20 and m.home.lat_deg == pytest.approx(-35.363261)
    assert m.items[1].param2 == pytest.approx(0.4)
    r = run_cli("mission", "validate", out)
    assert r.returncode == 0 and "valid" in r.stdout
    # bad option values are usage errors
    r = run_cli("mission", "spiral", "-o", out, "--radius", "-1")
    assert r.returncode == 2 and "--radius" in error_line(r)
    r = run_cli("mission", "spiral", "-o", tmp_path / "s.kml")
    assert r.returncode == 2 and "unknown mission file extension" in error_line(r)


def test_show_and_validate_the_shipped_missions():
    for path in sorted(MISSIONS.iterdir()):
        r = run_cli("mission", "show", path)
        assert r.returncode == 0, r.stderr
        n = len(load_mission(path).items)
        assert f"{n} items" in r.stdout and r.stdout.rstrip().endswith("valid")
        assert len([ln for ln in r.stdout.splitlines() if ln.strip()[:1].isdigit()]) == n
        r = run_cli("mission", "validate", path)
        assert r.returncode == 0, r.stderr


MALFORMED = {
    "bad.plan": '{"fileType": "Plan", "version": 1',
    "notplan.plan": '{"fileType": "Mission", "version": 1}',
    "noitems.plan": '{"fileType": "Plan", "version": 1, "mission": {"version": 2, '
                    '"plannedHomePosition": [47, 8, 488]}}',
    "header.waypoints": "QGC WPL 100\n0\t1\t0\t16\t0\t0\t0\t0\t47\t8\t488\t1\n",
    "columns.waypoints": "QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t47\t8\t488\t1\n1\t0\t3\t16\n",
    "number.waypoints": "QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t47\t8\t488\t1\n"
                        "1\t0\t3\t16\t0\t0\t0\t0\tfoo\t8\t2\t1\n",
    "empty.waypoints": "",
    "mission.kml": "<kml/>",
}


@pytest.mark.parametrize("name", sorted(MALFORMED))
def test_malformed_files_exit_2_with_a_one_line_error_naming_the_file(tmp_path, name):
    path = tmp_path / name
    path.write_text(MALFORMED[name])
    for action in ("show", "validate", "upload"):
        args = ["mission", action, path]
        if action == "upload":
            args += ["--connect", f"udpin:127.0.0.1:{free_udp_ports(1)[0]}", "--timeout", "1"]
        r = run_cli(*args)
        assert r.returncode == 2, (action, r.stderr)
        assert name in error_line(r)


def test_binary_and_missing_files_are_usage_errors(tmp_path):
    path = tmp_path / "blob.plan"
    path.write_bytes(bytes(range(256)) * 4)
    r = run_cli("mission", "show", path)
    assert r.returncode == 2 and "blob.plan" in error_line(r)
    r = run_cli("mission", "validate", tmp_path / "nope.waypoints")
    assert r.returncode == 2 and "no such file" in error_line(r)


def test_validate_lists_the_problems_and_exits_1(tmp_path):
    src = (MISSIONS / "hover_test.waypoints").read_text().splitlines()
    cols = src[2].split("\t")
    cols[3] = "183"  # DO_SET_SERVO: not supported
    src[2] = "\t".join(cols)
    cols = src[3].split("\t")
    cols[10] = "250.0"  # the loiter 250 m above home
    src[3] = "\t".join(cols)
    path = tmp_path / "bad.waypoints"
    path.write_text("\n".join(src) + "\n")
    r = run_cli("mission", "validate", path)
    assert r.returncode == 1
    assert f"{path}: 2 problems:" in r.stderr
    assert "command 183 is not supported" in r.stderr and "outside [0, 50] m" in r.stderr
    one = tmp_path / "one.waypoints"  # the loiter back at its altitude: one problem
    one.write_text("\n".join(src[:3] + (MISSIONS / "hover_test.waypoints").read_text()
                             .splitlines()[3:]) + "\n")
    r = run_cli("mission", "validate", one)
    assert r.returncode == 1 and f"{one}: 1 problem:" in r.stderr, r.stderr
    # upload refuses it before talking to anything (exit 2: the input is unusable)
    r = run_cli("mission", "upload", path, "--connect", "udpin:127.0.0.1:9", "--timeout", "1")
    assert r.returncode == 2 and "--force" in error_line(r)


# ================================================================================================
# the mission protocol and fly, against a vehicle written from the spec
# ================================================================================================

def _same_items(got, want) -> None:
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert (g.command, g.frame, g.autocontinue) == (w.command, w.frame, w.autocontinue)
        for a, b in zip(g.params7[:4], w.params7[:4]):
            assert (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, rel=1e-6)
        assert g.lat_deg == pytest.approx(w.lat_deg, abs=1e-7)
        assert g.lon_deg == pytest.approx(w.lon_deg, abs=1e-7)
        assert g.alt_m == pytest.approx(w.alt_m, abs=1e-5)


def test_upload_download_clear_set_current_round_trip(tmp_path, gcs_port):
    want = load_mission(MISSIONS / "paper_spiral.plan")
    with FakeVehicle(gcs_port) as v:
        link = ("--connect", f"udpin:127.0.0.1:{gcs_port}")
        r = run_cli("mission", "upload", MISSIONS / "paper_spiral.plan", *link)
        assert r.returncode == 0, r.stderr
        assert "uploaded 40 items to system 1" in r.stdout
        # each item in order (a re-send only if the vehicle stalled past the client's item
        # timeout, which a loaded machine can make happen)
        assert list(dict.fromkeys(v.items_received)) == list(range(40))
        # the vehicle stored what the file says (degE7 on the wire)
        stored = [mission_client.item_from_message(m) for m in v.items]
        _same_items(stored, want.items)
        out = tmp_path / "down.waypoints"
        r = run_cli("mission", "download", "-o", out, *link)
        assert r.returncode == 0, r.stderr
        _same_items(load_mission(out).items, want.items)
        r = run_cli("mission", "set-current", "5", *link)
        assert r.returncode == 0 and v.current == 5
        r = run_cli("mission", "set-current", "99", *link)
        assert r.returncode == 1 and "DENIED" in error_line(r)
        r = run_cli("mission", "clear", *link)
        assert r.returncode == 0 and v.items == []
        r = run_cli("mission", "download", *link)
        assert r.returncode == 0 and "0 items" in r.stdout


def test_download_checks_its_output_file_before_connecting(tmp_path, gcs_port):
    """Given ``mission download -o`` a directory, a file in a missing directory or a file with
    no mission extension, Then it exits 2 with one line naming it (as ``param save``) and
    nothing is downloaded: the vehicle gets no MISSION_REQUEST_LIST."""
    with FakeVehicle(gcs_port) as v:
        link = ("--connect", f"udpin:127.0.0.1:{gcs_port}")
        for out, said in ((tmp_path, f"{tmp_path}: is a directory"),
                          (tmp_path / "no_such" / "back.plan",
                           f"{tmp_path / 'no_such'}: no such directory"),
                          (tmp_path / "back.kml",
                           f"{tmp_path / 'back.kml'}: unknown mission file extension '.kml'")):
            r = run_cli("mission", "download", "-o", out, *link)
            lines = r.stderr.splitlines()
            assert r.returncode == 2 and len(lines) == 1, r.stderr
            assert lines[0].startswith(f"qball-gcs: error: {said}"), lines
        assert v.list_requests == 0
        r = run_cli("mission", "download", "-o", tmp_path / "back.plan", *link)
        assert r.returncode == 0 and v.list_requests == 1, r.stderr


def test_param_names_the_vehicle_lacks_are_bad_input_and_get_a_spelling_hint(gcs_port):
    """Given a vehicle with MPC_XY_VEL_MAX and MPC_Z_VEL_MAX_UP (ids are case-sensitive)
    When ``param get`` or ``param set`` names a parameter it lacks
    Then the command exits 2 with one error line, never changes the name, and suggests the
    vehicle's spelling when only the case differs; ``set`` reads every name first, so nothing
    is set when one of several is unknown."""
    with FakeVehicle(gcs_port) as v:
        link = ("--connect", f"udpin:127.0.0.1:{gcs_port}")
        r = run_cli("param", "get", "mpc_xy_vel_max", *link)
        assert r.returncode == 2 and r.stdout == "", r.stdout + r.stderr
        assert r.stderr.splitlines() == [
            "qball-gcs: error: param get: vehicle has no parameter mpc_xy_vel_max "
            "(DOES_NOT_EXIST): did you mean MPC_XY_VEL_MAX?"], r.stderr
        r = run_cli("param", "set", "MPC_XY_VEL_MAX", "2", "NOPE", "3", *link)
        assert r.returncode == 2 and r.stdout == "", r.stdout + r.stderr
        assert r.stderr.splitlines() == [
            "qball-gcs: error: param set: vehicle has no parameter NOPE (DOES_NOT_EXIST), "
            "nothing was set"], r.stderr
        r = run_cli("param", "set", "MPC_XY_VEL_MAX", "2", "mpc_z_vel_max_up", "3", *link)
        assert r.returncode == 2 and r.stdout == "", r.stdout + r.stderr
        assert r.stderr.count("\n") == 1 and error_line(r).endswith(
            "nothing was set: did you mean MPC_Z_VEL_MAX_UP?"), r.stderr
        assert v.param_sets == [] and v.params["MPC_XY_VEL_MAX"] == 1.0
        r = run_cli("param", "get", "MPC_XY_VEL_MAX", *link)
        assert r.returncode == 0 and r.stdout.split() == ["MPC_XY_VEL_MAX", "1"], r.stderr


def test_param_load_suggests_the_vehicles_names_for_a_file_name_it_lacks(tmp_path, gcs_port):
    """Given a parameter file with a name the vehicle lacks (a typo, a name in lower case),
    Then ``param load`` sets nothing (exit 2) and, with the vehicle's list at hand, suggests
    the closest of its names for each."""
    typo = tmp_path / "typo.parm"
    typo.write_text("MPC_XY_VEL_MAX 3\nMPC_XY_VEL_MAXX 3\nmpc_z_vel_max_up 1\nCOMPLETELY_ELSE 1\n")
    with FakeVehicle(gcs_port) as v:
        r = run_cli("param", "load", typo, "--connect", f"udpin:127.0.0.1:{gcs_port}")
        assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
        assert error_line(r) == (
            f"qball-gcs: error: {typo}: no such parameter on system 1: {typo}:2: MPC_XY_VEL_MAXX "
            f"(did you mean MPC_XY_VEL_MAX?); {typo}:3: mpc_z_vel_max_up (did you mean "
            f"MPC_Z_VEL_MAX_UP?); {typo}:4: COMPLETELY_ELSE (nothing was set)")
        assert v.param_sets == []


def test_param_refusals_are_counted_in_words(gcs_port):
    """Given values the vehicle refuses (out of range), Then ``param set`` exits 1 and its
    error line counts them in words: "1 of 1 parameter refused", "1 of 2 parameters"."""
    with FakeVehicle(gcs_port) as v:
        link = ("--connect", f"udpin:127.0.0.1:{gcs_port}")
        r = run_cli("param", "set", "MPC_XY_VEL_MAX", "99", *link)
        assert r.returncode == 1 and "VALUE_OUT_OF_RANGE" in r.stdout, r.stdout + r.stderr
        assert error_line(r) == "qball-gcs: error: 1 of 1 parameter refused; none set"
        r = run_cli("param", "set", "MPC_XY_VEL_MAX", "2", "MPC_Z_VEL_MAX_UP", "9", *link)
        assert r.returncode == 1 and error_line(r) == \
            "qball-gcs: error: 1 of 2 parameters refused; the other 1 set", r.stderr
        assert v.param_sets == [("MPC_XY_VEL_MAX", 2.0)]


def test_lost_messages_are_retried_with_the_standard_timeouts(gcs_port):
    # Given a vehicle that loses the first MISSION_COUNT and the first item 3 of the upload,
    # and the first request of item 1 of the download
    faults = ("ignore_first_count", "ignore_first_item3", "ignore_first_request1")
    want = load_mission(MISSIONS / "square.plan")
    with FakeVehicle(gcs_port, faults=faults) as v, \
            mc.Connection(mc.parse_endpoint(f"udpin:127.0.0.1:{gcs_port}")) as conn:
        conn.connect(5.0)
        t0 = time.monotonic()
        resends = mission_client.upload_mission(conn, want.items)
        took = time.monotonic() - t0
        # Then the count is re-sent after 1.5 s and item 3 after 0.25 s, and all arrives.
        # The lower bounds are exact (the client waits that long however fast the machine);
        # above them only a generous bound tells a retry from a stall (the default 5 s
        # timeouts, or none), since a loaded machine can delay every wake-up
        assert v.counts_received == 2 and resends == 2
        assert v.items_received.count(3) == 2
        assert 1.5 + 0.25 <= took < 1.5 + 0.25 + 3.0, took
        _same_items([mission_client.item_from_message(m) for m in v.items], want.items)
        t0 = time.monotonic()
        _same_items(mission_client.download_mission(conn), want.items)
        took = time.monotonic() - t0
        assert 0.25 <= took < 0.25 + 3.0, took


def test_a_silent_vehicle_times_out_after_5_retries(gcs_port):
    with FakeVehicle(gcs_port, faults=("silent_missions",)) as v, \
            mc.Connection(mc.parse_endpoint(f"udpin:127.0.0.1:{gcs_port}")) as conn:
        conn.connect(5.0)
        with pytest.raises(mc.LinkTimeout, match=r"no MISSION_REQUEST_INT 0 after 6 tries"):
            mission_client.upload_mission(conn, load_mission(MISSIONS / "hover_test.plan").items,
                              count_timeout_s=0.1)
        # the first + 5 retries (the vehicle's thread may still be reading the last one)
        deadline = time.monotonic() + 5.0
        while v.counts_received < 6 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert v.counts_received == 6
        with pytest.raises(mc.LinkTimeout, match="no MISSION_COUNT"):
            mission_client.download_mission(conn, count_timeout_s=0.1)
        with pytest.raises(mc.LinkTimeout, match="no MISSION_ACK"):
            mission_client.clear_mission(conn, timeout_s=0.1)


def test_rejections_name_the_mav_mission_result(tmp_path, gcs_port):
    link = ("--connect", f"udpin:127.0.0.1:{gcs_port}")
    with FakeVehicle(gcs_port, max_items=10):
        r = run_cli("mission", "upload", MISSIONS / "paper_spiral.plan", *link)
        assert r.returncode == 1
        assert "MAV_MISSION_NO_SPACE" in error_line(r)
        # a local-frame item (validation would refuse it: --force sends it anyway)
        plan = json.loads((MISSIONS / "hover_test.plan").read_text())
        plan["mission"]["items"][1]["frame"] = mavlink.MAV_FRAME_LOCAL_NED
        path = tmp_path / "local.plan"
        path.write_text(json.dumps(plan))
        r = run_cli("mission", "upload", path, "--force", *link)
        assert r.returncode == 1
        assert "MAV_MISSION_UNSUPPORTED_FRAME" in error_line(r)


def test_fly_arms_through_refusals_follows_the_mission_and_lands(gcs_port):
    with FakeVehicle(gcs_port, deny_arm=2) as v:
        r = run_cli("fly", MISSIONS / "hover_test.plan", "--connect",
                    f"udpin:127.0.0.1:{gcs_port}")
        assert r.returncode == 0, r.stdout + r.stderr
        out = r.stdout
        assert "arming refused (DENIED: preflight: no position estimate); retrying" in out
        assert out.count("arming refused") == 1  # the same reason is said once
        for k, name in enumerate(("NAV_TAKEOFF", "NAV_LOITER_TIME", "NAV_LAND"), start=1):
            assert f"item {k}/3 {name} reached" in out
        assert "mission complete" in out and "disarmed at" in out
        # the mission has a take-off: no NAV_TAKEOFF command; the vehicle landed by itself
        assert mavlink.MAV_CMD_NAV_TAKEOFF not in v.commands
        assert mavlink.MAV_CMD_MISSION_START in v.commands
        assert not v.armed


def test_fly_takes_off_first_when_the_mission_has_no_takeoff_and_lands_after(tmp_path,
                                                                            gcs_port):
    m = load_mission(MISSIONS / "square.plan")
    m.items = [it for it in m.items if it.command not in (mavlink.MAV_CMD_NAV_TAKEOFF,
                                                          mavlink.MAV_CMD_NAV_LAND)]
    from gcs_tools.missionfile import save_mission
    path = tmp_path / "square_no_takeoff.plan"
    save_mission(m, path)
    with FakeVehicle(gcs_port, deny_arm=0) as v:
        r = run_cli("fly", path, "--connect", f"udpin:127.0.0.1:{gcs_port}")
        assert r.returncode == 0, r.stdout + r.stderr
        assert "taking off to 1 m" in r.stdout and "landing at" in r.stdout
        assert v.commands.index(mavlink.MAV_CMD_NAV_TAKEOFF) < \
            v.commands.index(mavlink.MAV_CMD_MISSION_START) < \
            v.commands.index(mavlink.MAV_CMD_NAV_LAND)
        assert not v.armed


def test_fly_on_an_armed_vehicle_refuses_before_sending_its_mission(gcs_port):
    # its landed state comes 2 sim seconds (0.2 s of wall time) after its first HEARTBEAT:
    # the refusal still says where the vehicle is
    with FakeVehicle(gcs_port, deny_arm=0, landed_from_s=2.0) as v:
        v.armed = True  # e.g. armed by another ground station, on the ground
        r = run_cli("fly", MISSIONS / "square.plan", "--connect", v.link)
        assert r.returncode == 1
        assert "the vehicle is already armed (POSCTL, on the ground)" in error_line(r)
        assert "uploaded" not in r.stdout
        assert v.counts_received == 0 and v.items == []  # its mission was left alone
        assert v.armed


def test_fly_waits_through_a_pause_by_another_ground_station(gcs_port):
    # Given a vehicle that another ground station pauses (HOLD) at item 3 for 10 s of sim time
    with FakeVehicle(gcs_port, deny_arm=0, pause_at=2) as v:
        r = run_cli("fly", MISSIONS / "square.plan", "--connect", v.link)
        # Then fly says so, waits, and follows the mission to its end after the resume
        assert r.returncode == 0, r.stdout + r.stderr
        assert "mission paused (AUTO.LOITER) at sim t = " in r.stdout
        assert "at item 3/7, by another ground station" in r.stdout
        assert "mission resumed at sim t = " in r.stdout
        assert r.stdout.index("mission paused") < r.stdout.index("mission resumed") \
            < r.stdout.index("mission complete")
        assert "item 7/7 NAV_LAND reached" in r.stdout


def test_fly_reports_a_mode_another_ground_station_selects_after_its_pause(gcs_port):
    # Given a vehicle that another ground station pauses at item 3, then sends to LAND (found
    # by review: the pause was taken as the mode the mission was left for, so the landing went
    # unreported until the mission timeout)
    with FakeVehicle(gcs_port, deny_arm=0, pause_at=2, after_pause="AUTO.LAND") as v:
        r = run_cli("fly", MISSIONS / "square.plan", "--connect", v.link,
                    "--mission-timeout", "60")
        # Then fly says the mission was left for the landing, at once
        assert r.returncode == 1, r.stdout + r.stderr
        assert "mission paused (AUTO.LOITER)" in r.stdout
        assert "mission interrupted: the vehicle switched to AUTO.LAND at item 3/7" in \
            error_line(r), error_line(r)
        assert "is landing there; it disarms after touchdown" in error_line(r)
        assert "timed out" not in error_line(r)


def test_fly_reports_an_interrupted_mission_and_a_timeout(gcs_port):
    with FakeVehicle(gcs_port, deny_arm=0, interrupt_at=2) as v:
        r = run_cli("fly", MISSIONS / "square.plan", "--connect", v.link)
        assert r.returncode == 1
        assert "mission interrupted: the vehicle switched to POSCTL at item 3/7" in \
            error_line(r)
        # and the error says where the vehicle is and what comes next
        assert "in the air, armed: 'qball-gcs land' lands it" in error_line(r)
        assert "GCS-loss action" in error_line(r)
    # another ground station's LAND in the middle of the mission is an interruption too, not
    # the mission's end
    with FakeVehicle(gcs_port, deny_arm=0, interrupt_at=2, interrupt_mode="AUTO.LAND") as v:
        r = run_cli("fly", MISSIONS / "square.plan", "--connect", v.link)
        assert r.returncode == 1, r.stdout + r.stderr
        assert "mission interrupted: the vehicle switched to AUTO.LAND at item 3/7" in \
            error_line(r)
        assert "is landing there; it disarms after touchdown" in error_line(r)
        assert "mission complete" not in r.stdout
    with FakeVehicle(gcs_port, deny_arm=0, item_s=100.0) as v:
        r = run_cli("fly", MISSIONS / "square.plan", "--connect", v.link,
                    "--mission-timeout", "5")
        assert r.returncode == 1
        assert "timed out after 5 s of sim time waiting for the mission" in error_line(r)
        # and the vehicle is not left armed in the mission unattended (found by review): this
        # fake one reports itself on the ground, so it is disarmed
        assert error_line(r).endswith("; the vehicle was armed on the ground and is now "
                                      "disarming"), error_line(r)


def test_monitor_once_and_live(gcs_port):
    with FakeVehicle(gcs_port, deny_arm=0) as v:
        # --once waits until every part of the screen has been heard (the telemetry arrives
        # spread over a second: SYS_STATUS and MISSION_CURRENT at 1 Hz), so what it shows does
        # not depend on arrival order; the timeout only bounds a vehicle that never sends it
        r = run_cli("monitor", "--once", "--connect", v.link, "--no-sim", "--timeout", "20")
        assert r.returncode == 0, r.stderr
        screen = r.stdout
        assert f"system 1 on {v.link}" in screen
        assert "mode POSCTL" in screen and "disarmed" in screen
        assert "estimate ok" in screen and "mission none" in screen
        assert "tracking error m  x   0.012  y  -0.034  z   0.001   |e|   0.036" in screen
        assert "swing deg         alpha   2.86  beta   0.00  total   2.86" in screen
        assert "RBF estimate m/s2 x   0.250  y  -0.500  z   0.000   |W|  1.500  saturated no" \
            in screen
        assert "motors u1..u4     0.000 0.000 0.000 0.000" in screen
        assert "wind (sim)        not read (--no-sim)" in screen
        # live, not on a terminal: one screen after another, for the given duration (the first
        # at once, then every 0.2 s until 1 s: 2 to 6 screens however slow the machine is)
        r = run_cli("monitor", "--connect", v.link, "--no-sim", "--duration", "1",
                    "--rate", "5")
        assert r.returncode == 0, r.stderr
        assert 2 <= r.stdout.count("qball monitor:") <= 6
        assert "\x1b[" not in r.stdout  # no terminal escapes into a pipe


def test_monitor_once_names_the_telemetry_that_never_came(gcs_port):
    """A vehicle that sends only HEARTBEATs (time_boot_ms-less, no position, no controller
    values): after the timeout, the partial screen and one error line naming what is missing,
    exit code 1; and with a sim endpoint that never answers, the wind is named too."""
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sim = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    sim.bind(("127.0.0.1", 0))  # bound, so no "connection refused": it just never answers
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    stop = threading.Event()

    def heartbeats() -> None:
        peers = {("127.0.0.1", gcs_port)}
        vehicle.settimeout(0.1)
        for _ in range(3000):  # 0.1 s each: at most 300 s
            if stop.is_set():
                return
            try:
                peers.add(vehicle.recvfrom(65535)[1])
            except (TimeoutError, OSError):
                pass
            buf = mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC,
                                       mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3 << 16,
                                       3).pack(mav)
            for p in peers:
                try:
                    vehicle.sendto(buf, p)
                except OSError:
                    pass

    thread = threading.Thread(target=heartbeats, daemon=True)
    thread.start()
    try:
        link = f"udpout:127.0.0.1:{vehicle.getsockname()[1]}"
        r = run_cli("monitor", "--once", "--connect", link, "--no-sim", "--timeout", "1.5")
        assert r.returncode == 1, r.stdout + r.stderr
        assert "mode POSCTL" in r.stdout  # what is there is shown
        err = error_line(r)
        assert f"incomplete snapshot of {link}: still missing after 1.5 s" in err
        for what in ("LOCAL_POSITION_NED", "ATTITUDE", "SERVO_OUTPUT_RAW", "SYS_STATUS",
                     "MISSION_CURRENT", "NAMED_VALUE_FLOAT ERR_X/ERR_Y/ERR_Z/SWG_ALPHA"):
            assert what in err, err
        assert "HEARTBEAT" not in err.split("still missing")[1] and "wind" not in err
        sim_ep = f"udpout:127.0.0.1:{sim.getsockname()[1]}"
        r = run_cli("monitor", "--once", "--connect", link, "--sim", sim_ep, "--timeout", "1.5")
        assert r.returncode == 1 and f"the wind (SIM_WIND_* from {sim_ep})" in error_line(r)
    finally:
        stop.set()
        thread.join(5.0)
        vehicle.close()
        sim.close()


# ================================================================================================
# wind against a real qball-sitl
# ================================================================================================

@pytest.fixture
def sitl(procs):
    """qball-sitl unpaced on free ports (default config: on the ground, no wind) with a test
    autopilot on its HIL link."""
    hil, sim = free_udp_ports(2)
    procs("qball-sitl", [sys.executable, "-m", "sitl.cli", "--hil-port", str(hil),
                         "--sim-port", str(sim), "--speed", "max", "--log-level", "WARNING"])
    ap = HilAutopilot(hil)
    try:
        ap.connect()
        yield ap, f"udpout:127.0.0.1:{sim}"
    finally:
        ap.close()


def test_monitor_says_when_the_simulator_it_reads_is_another_vehicles(sitl, gcs_port):
    _, sim = sitl  # qball-sitl instance 0: system 1
    for sysid, other in ((2, True), (1, False)):
        with FakeVehicle(gcs_port, deny_arm=0, sysid=sysid) as v:
            r = run_cli("monitor", "--once", "--connect", v.link, "--sim", sim,
                        "--timeout", "20")
            assert r.returncode == 0, r.stderr
            wind = [ln for ln in r.stdout.splitlines() if ln.startswith("wind (sim)")]
            assert len(wind) == 1 and "no answer" not in wind[0], r.stdout
            note = (f"NOT this vehicle's: the simulator at {sim} is system 1's, this vehicle "
                    f"is system 2 (give --sim for its own)")
            assert (note in wind[0]) == other, wind[0]


def test_wind_set_is_confirmed_and_the_simulator_then_blows_it(sitl):
    ap, sim = sitl
    assert max(ap.fly(25)) < 0.01  # calm
    # When the wind is set to 5 m/s from the west, no turbulence, from flight time 0.2 s
    r = run_cli("wind", "set", "--speed", "5", "--dir", "270", "--turbulence", "0",
                "--onset", "0.2", "--sim", sim)
    assert r.returncode == 0, r.stderr
    for line in ("SIM_WIND_SPD = 5 (confirmed", "SIM_WIND_DIR = 270 (confirmed",
                 "SIM_WIND_TURB = 0 (confirmed", "SIM_WIND_T0 = 0.2 (confirmed"):
        assert line in r.stdout
    # Then the air stays calm while the vehicle is disarmed, however long it waits
    assert max(ap.fly(250)) < 0.01
    # and once it arms, calm for 0.2 s of flight time, then after the 0.5 s ramp the vehicle at
    # rest sees that airspeed (+-10 % slow variation)
    assert max(ap.fly(50, armed=True)) < 0.01
    speeds = ap.fly(250, armed=True)
    assert speeds[-1] == pytest.approx(5.0, rel=0.15)
    r = run_cli("wind", "show", "--sim", sim)
    assert r.returncode == 0 and ["SIM_WIND_SPD", "5"] in [ln.split() for ln in
                                                            r.stdout.splitlines()]
    # a value beyond the setting's range is refused while parsing (exit 2), nothing sent
    r = run_cli("wind", "set", "--speed", "55", "--sim", sim)
    assert r.returncode == 2 and "[0, 40] m/s (mean wind speed), got '55'" in r.stderr
    # a value the simulator refuses (SIM_WIND_T0 beyond its 1e6 s): exit 1, the echo shows
    # the value it kept, and the simulator's reason (its PARAM_ERROR and STATUSTEXT)
    r = run_cli("wind", "set", "--onset", "2e6", "--sim", sim)
    assert r.returncode == 1 and ("refused SIM_WIND_T0 = 2e+06 (VALUE_OUT_OF_RANGE: "
                                  "SIM_WIND_T0 must be in [0, 1e+06] s, got 2000000.0): it "
                                  "kept") in error_line(r), error_line(r)
    r = run_cli("wind", "show", "--sim", sim)
    assert ["SIM_WIND_SPD", "5"] in [ln.split() for ln in r.stdout.splitlines()]
    # a direction outside [0, 360) is sent wrapped into it, and the line says so
    r = run_cli("wind", "set", "--dir", "720", "--sim", sim)
    assert r.returncode == 0 and r.stdout.splitlines() == [
        "SIM_WIND_DIR = 0 (720 deg is 0 deg, from the north; confirmed by the simulator)"], \
        r.stdout + r.stderr
    r = run_cli("wind", "set", "--dir", "-90", "--sim", sim)
    assert r.returncode == 0 and r.stdout.splitlines() == [
        "SIM_WIND_DIR = 270 (-90 deg is 270 deg, from the west; confirmed by the simulator)"], \
        r.stdout + r.stderr


def test_wind_gust_is_acknowledged_and_blows(sitl):
    ap, sim = sitl
    r = run_cli("wind", "gust", "--peak", "4", "--dir", "90", "--rise", "0.2", "--hold", "0.3",
                "--sim", sim)
    assert r.returncode == 0, r.stderr
    assert "accepted by the simulator" in r.stdout
    speeds = ap.fly(250)  # 1 s: rise 0.2 + hold 0.3 + fall 0.2
    assert max(speeds) == pytest.approx(4.0, abs=0.1)
    assert speeds[-1] < 0.05
    # a delayed gust starts later
    r = run_cli("wind", "gust", "--peak", "2", "--dir", "0", "--rise", "0.2", "--hold", "0",
                "--delay", "0.5", "--sim", sim)
    assert r.returncode == 0
    speeds = ap.fly(250)
    assert max(speeds[:100]) < 0.05 and max(speeds[125:]) == pytest.approx(2.0, abs=0.1)
    # a peak beyond the simulator's range is refused while parsing, before anything is sent
    r = run_cli("wind", "gust", "--peak", "50", "--dir", "0", "--sim", sim)
    assert r.returncode == 2 and "[0, 40] m/s (peak speed of the gust), got '50'" in r.stderr, r.stderr
    assert max(ap.fly(250)) < 0.05
    # a direction outside [0, 360) is sent wrapped, and said so (a calm gust: nothing blows)
    r = run_cli("wind", "gust", "--peak", "0", "--dir", "450", "--sim", sim)
    assert r.returncode == 0 and r.stdout.splitlines() == [
        "gust 0 m/s from 90 deg now (450 deg is 90 deg, from the east; rise 0.5 s, hold 1 s) "
        "accepted by the simulator"], r.stdout + r.stderr


def test_the_gust_time_is_bounded_as_the_simulator_bounds_its_times():
    """``wind gust --at`` / ``--delay`` take at most the latest time the simulator's
    sim-control endpoint takes (SIM_WIND_T0, SIM_HOLD_AT); a direction is wrapped into
    [0, 360) and a wrapped one named."""
    from sitl.simparams import SIM_PARAMS

    from gcs_tools.wind import GUST_TIME_MAX_S, direction_note, parse_when
    bounds = {p.name: p.max for p in SIM_PARAMS}
    assert GUST_TIME_MAX_S == bounds["SIM_WIND_T0"] == bounds["SIM_HOLD_AT"]
    assert parse_when(f"{GUST_TIME_MAX_S:g}").t_s == GUST_TIME_MAX_S
    assert parse_when(f"+{GUST_TIME_MAX_S:g}").from_now
    for text in ("1e12", "+1e12", "1000000.5", "-1", "nan"):
        with pytest.raises(ValueError):
            parse_when(text)
    assert [direction_note(d) for d in (0, 359.5, 360, 765, -90, 400)] == [
        "", "", "360 deg is 0 deg, from the north", "765 deg is 45 deg, from the north-east",
        "-90 deg is 270 deg, from the west", "400 deg is 40 deg"]
    # a tiny negative direction wraps to 0 (in floats -1e-20 % 360 is 360.0)
    assert direction_note(-1e-20) == "-1e-20 deg is 0 deg, from the north"


def test_a_gust_at_a_flight_time_waits_for_the_arming(sitl):
    ap, sim = sitl
    # Given a gust at flight time 0.5 s, sent while the vehicle is disarmed
    r = run_cli("wind", "gust", "--peak", "3", "--dir", "90", "--rise", "0.2", "--hold", "0.2",
                "--at", "0.5", "--sim", sim)
    assert r.returncode == 0, r.stderr
    assert "flight time 0.5 s" in r.stdout
    # Then nothing blows while it waits on the ground, disarmed
    assert max(ap.fly(250)) < 0.01
    # and after the arming it arrives 0.5 s later (the first armed answer is flight time 0)
    speeds = ap.fly(250, armed=True)
    assert max(speeds[:125]) < 0.01
    assert max(speeds[125:]) == pytest.approx(3.0, abs=0.1)
    # a flight time the flight has passed is refused, and says why
    r = run_cli("wind", "gust", "--peak", "3", "--dir", "90", "--at", "0.2", "--sim", sim)
    assert r.returncode == 1 and "DENIED" in error_line(r)


# ================================================================================================
# the real stack
# ================================================================================================

def test_gust_from_qball_gcs_raises_the_tracking_error_and_the_controller_recovers(
        procs, tmp_path):
    # Given the stack at 3x real time (so a CLI started now acts well before t = 20 s: about
    # 5 s of wall time for its start, even on a loaded machine), the vehicle hovering at 1 m in
    # calm air
    stack = Stack(procs, tmp_path, speed="3")
    with hovering_at_1_m(stack) as (conn, opts, t_arm):
        # the payload's lift-off swing has settled ~10 s after the climb
        assert conn.state.sim_time_s - t_arm < 6.0, "started too late for a gust at 20 s"
        # When qball-gcs triggers a 4 m/s gust from the east at flight time 20 s (the
        # simulator counts it from the arming it saw)
        r = run_cli("wind", "gust", "--peak", "4", "--dir", "90", "--rise", "0.5", "--hold",
                    "1", "--at", "20", "--sim", stack.sim_endpoint)
        assert r.returncode == 0, r.stderr
        assert "flight time 20 s" in r.stdout
        # and the monitor shows the flight (on the autopilot's own port too)
        r = run_cli("monitor", "--once", "--connect", stack.vehicle_link, "--sim",
                    stack.sim_endpoint)
        assert r.returncode == 0, r.stderr
        assert "mode AUTO.LOITER" in r.stdout and "ARMED" in r.stdout
        assert "tracking error m" in r.stdout and "RBF estimate" in r.stdout
        assert "0.00 m/s from" in r.stdout  # the wind setting, read from the simulator
        wait_until(conn, lambda: conn.state.sim_time_s - t_arm >= 31.0, 60.0,
                   "flight time 31 s", opts)
    stack.stop()
    # Then the truth-log error is small before, large during, and small again after the gust
    # (flight time: the report counts from the arming, as the simulator does)
    out = tmp_path / "report"
    r = run_cli("report", stack.tlog, "--truth", stack.truth, "--windows",
                "16:19.9,20:24,27:31", "--out", out)
    assert r.returncode == 0, r.stderr
    assert "truth vs reference | [20, 24] s" in r.stdout
    rep = json.loads((out / "table.json").read_text())
    truth = rep["sources"]["truth"]
    before, during, after = (truth[f"max_err_norm_{k}_m"] for k in ("16_19.9", "20_24",
                                                                     "27_31"))
    assert during > 0.03 and during > 4 * before, (before, during, after)
    assert after < 0.3 * during, (before, during, after)
    # the gust from the east pushes west: the error is along X (east)
    assert truth["mean_abs_err_x_20_24_m"] > 5 * truth["mean_abs_err_y_20_24_m"]
    # the controller's own ERR agrees with the truth
    ctrl = rep["sources"]["controller"]
    assert ctrl["max_err_norm_20_24_m"] == pytest.approx(during, rel=0.2)
    for name in ("table.md", "error_xyz.png", "position_xyz.png", "trajectory_top.png",
                 "trajectory_3d.png", "swing.png", "rbf_wind.png"):
        assert (out / name).stat().st_size > 0, name


def _missions_supported(stack: Stack) -> str | None:
    """None when the autopilot takes a mission upload, else why not."""
    r = run_cli("mission", "upload", MISSIONS / "hover_test.plan", "--connect", stack.vehicle)
    if r.returncode == 0:
        return None
    return error_line(r)


def test_missions_and_fly_on_the_real_autopilot(procs, tmp_path):
    stack = Stack(procs, tmp_path, truth=False)
    wait_stack_up(stack)
    why = _missions_supported(stack)
    assert why is None, f"qball-autopilot did not accept the mission: {why}"
    link = ("--connect", stack.vehicle)
    out = tmp_path / "down.plan"
    r = run_cli("mission", "download", "-o", out, *link)
    assert r.returncode == 0, r.stderr
    _same_items(load_mission(out).items, load_mission(MISSIONS / "hover_test.plan").items)
    r = run_cli("mission", "clear", *link)
    assert r.returncode == 0, r.stderr
    r = run_cli("mission", "download", *link)
    assert r.returncode == 0 and "0 items" in r.stdout
    r = run_cli("fly", MISSIONS / "hover_test.plan", *link, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "mission complete" in r.stdout and "disarmed at" in r.stdout


def _monitor_once(stack: Stack) -> str:
    r = run_cli("monitor", "--once", "--connect", stack.vehicle, "--no-sim")
    assert r.returncode == 0, r.stderr
    return r.stdout


def _wait_monitor(stack: Stack, pred, wall_s: float, what: str) -> str:
    deadline = time.monotonic() + wall_s
    for _ in range(100):  # bounded by the deadline too
        out = _monitor_once(stack)
        if pred(out) or time.monotonic() > deadline:
            break
    assert pred(out), f"{what}: monitor says\n{out}"
    return out


def test_fly_refusals_keep_the_mission_and_leave_the_vehicle_disarmed(procs, tmp_path):
    """Given the real stack with a mission stored, When ``qball-gcs fly`` gets an empty mission
    file (only ArduPilot's home row), Then it refuses before sending anything: the vehicle keeps
    its mission. When the mission lies outside the geofence (a 5 m spiral: 6.04 m > the 6 m of
    GF_MAX_HOR_DIST), Then the vehicle arms, refuses the start with that reason, and fly does
    not leave it armed on the ground: exit 1, the reason (not the arming's own "armed"
    message) and the disarm in the one error line, and the vehicle disarmed."""
    stack = Stack(procs, tmp_path, truth=False)
    wait_stack_up(stack)
    link = ("--connect", stack.vehicle)
    assert run_cli("mission", "upload", MISSIONS / "square.plan", *link).returncode == 0
    n = len(load_mission(MISSIONS / "square.plan").items)
    home_only = tmp_path / "home_only.waypoints"
    home_only.write_text("QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t47.397742\t8.545594\t488.0\t1\n")
    r = run_cli("fly", home_only, *link)
    assert r.returncode == 1 and "empty" in error_line(r), r.stdout + r.stderr
    assert "uploaded" not in r.stdout
    r = run_cli("mission", "download", *link)
    assert r.returncode == 0 and f"{n} items" in r.stdout, r.stdout

    far = tmp_path / "far.plan"
    assert run_cli("mission", "spiral", "--radius", "5", "-o", far).returncode == 0
    r = run_cli("fly", far, *link, timeout=120)
    line = error_line(r)
    assert r.returncode == 1 and "armed at" in r.stdout, r.stdout + r.stderr
    assert "GF_MAX_HOR_DIST" in line and "DENIED: armed" not in line, line
    assert "disarming" in line, line
    _wait_monitor(stack, lambda out: "ARMED" not in out, 20.0, "the disarm after the refusal")


def test_wind_on_an_autopilot_endpoint_is_refused_naming_what_answered(procs, tmp_path):
    """``qball-gcs wind show/gust --sim`` pointed at an autopilot's GCS link (not a simulator's
    sim-control endpoint) stops with exit 1 saying what answered, instead of showing the
    autopilot's parameters as the wind or a misleading refusal."""
    stack = Stack(procs, tmp_path, truth=False)
    wait_stack_up(stack)
    for args in (("wind", "show"), ("wind", "gust", "--peak", "2", "--dir", "90")):
        r = run_cli(*args, "--sim", stack.vehicle_link)
        line = error_line(r)
        assert r.returncode == 1 and "is not a qball-sitl sim-control endpoint" in line, line
        assert "component 1" in line, line
    r = run_cli("wind", "show", "--sim", stack.sim_endpoint)
    assert r.returncode == 0, r.stderr


def _param_lines(stdout: str) -> dict[str, str]:
    out = {}
    for line in stdout.splitlines():
        name, value = line.split()
        out[name] = value
    return out


def test_param_list_get_set_save_load_on_the_real_autopilot(procs, tmp_path):
    """qball-gcs param against qball-autopilot (PX4 identity: integers INT32 bytewise): what
    it prints, what the vehicle takes and refuses, files in and out."""
    stack = Stack(procs, tmp_path, speed="1", truth=False, tlog=False)
    wait_stack_up(stack)
    link = ("--connect", stack.vehicle)
    r = run_cli("param", "list", *link)
    assert r.returncode == 0, r.stderr
    table = _param_lines(r.stdout)
    assert len(table) >= 70
    assert table["SWG_ENABLE"] == "1" and table["CTL_VARIANT"] == "2"  # integers, as numbers
    assert table["MPC_XY_VEL_MAX"] == "1" and table["VEH_MASS"] == "1.8"
    # a selection: shell patterns in any case; one that matches nothing fails after the rest
    r = run_cli("param", "list", "mpc_*", *link)
    assert r.returncode == 0 and set(_param_lines(r.stdout)) == {
        k for k in table if k.startswith("MPC_")}
    r = run_cli("param", "list", "MPC_XY*", "NO_SUCH*", *link)
    assert r.returncode == 1 and "NO_SUCH*" in error_line(r)
    assert set(_param_lines(r.stdout)) == {"MPC_XY_VEL_MAX"}
    # get and set, the vehicle's echo confirming each value
    r = run_cli("param", "set", "MPC_XY_VEL_MAX", "1.25", "SWG_ENABLE", "0", *link)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split("\n")[:2] == ["MPC_XY_VEL_MAX = 1.25", "SWG_ENABLE = 0"]
    r = run_cli("param", "get", "MPC_XY_VEL_MAX", "SWG_ENABLE", *link)
    assert _param_lines(r.stdout) == {"MPC_XY_VEL_MAX": "1.25", "SWG_ENABLE": "0"}
    # refusals: the vehicle's reason and the value it kept; unknown names; bad input (exit 2)
    r = run_cli("param", "set", "MPC_XY_VEL_MAX", "1e6", *link)
    assert r.returncode == 1
    assert "VALUE_OUT_OF_RANGE" in r.stdout and "[0.05, 10]" in r.stdout
    assert "kept 1.25" in r.stdout and "1 of 1 parameter refused; none set" in error_line(r)
    r = run_cli("param", "set", "SWG_ENABLE", "0.5", *link)
    assert r.returncode == 1 and "integer" in r.stdout
    # a name the vehicle lacks is bad input (exit 2): ids are case-sensitive, never changed,
    # but the vehicle's spelling is suggested
    r = run_cli("param", "get", "NO_SUCH_PARAM", *link)
    assert r.returncode == 2 and "no parameter NO_SUCH_PARAM" in error_line(r)
    assert "did you mean" not in error_line(r)
    r = run_cli("param", "get", "mpc_xy_vel_max", *link)
    assert r.returncode == 2 and r.stdout == "" and error_line(r).endswith(
        "no parameter mpc_xy_vel_max (DOES_NOT_EXIST): did you mean MPC_XY_VEL_MAX?")
    r = run_cli("param", "set", "MPC_XY_VEL_MAX", "2.5", "NO_SUCH_PARAM", "1", *link)
    assert r.returncode == 2 and "no parameter NO_SUCH_PARAM" in error_line(r)
    assert "nothing was set" in error_line(r)
    assert "MPC_XY_VEL_MAX" not in r.stdout  # nothing was set: the names are read first
    for bad in (("MPC_XY_VEL_MAX",), ("MPC_XY_VEL_MAX", "fast"), ("MPC_XY_VEL_MAX", "inf")):
        r = run_cli("param", "set", *bad, *link)
        assert r.returncode == 2 and "param set" in error_line(r), bad
    # save, change, load back: only what differs is sent
    saved = tmp_path / "vehicle.params.toml"
    r = run_cli("param", "save", saved, *link)
    assert r.returncode == 0 and saved.exists()
    from qball_common.paramfile import read_param_file
    assert {name for _, name, _ in read_param_file(saved)} == set(table)
    r = run_cli("param", "set", "MPC_XY_VEL_MAX", "2", "SWG_ENABLE", "1", *link)
    assert r.returncode == 0
    r = run_cli("param", "load", saved, *link)
    assert r.returncode == 0, r.stderr
    assert "MPC_XY_VEL_MAX: 2 -> 1.25" in r.stdout and "SWG_ENABLE: 1 -> 0" in r.stdout
    assert f"{len(table)} parameters, 2 changed, {len(table) - 2} already so" in r.stdout
    r = run_cli("param", "get", "MPC_XY_VEL_MAX", "SWG_ENABLE", *link)
    assert _param_lines(r.stdout) == {"MPC_XY_VEL_MAX": "1.25", "SWG_ENABLE": "0"}
    # a file with a name the vehicle lacks changes nothing (exit 2); refused values are listed
    twice = tmp_path / "twice.parm"
    twice.write_text("MPC_XY_VEL_MAX 1.1\nMPC_XY_VEL_MAX 1.2\n")
    r = run_cli("param", "load", twice, *link)
    assert r.returncode == 2 and "twice.parm:2: MPC_XY_VEL_MAX is given twice" in error_line(r)
    typo = tmp_path / "typo.parm"
    typo.write_text("MPC_XY_VEL_MAX 3\nMPC_XY_VEL_MAXX 3\n")
    r = run_cli("param", "load", typo, *link)
    assert r.returncode == 2 and "typo.parm:2: MPC_XY_VEL_MAXX (did you mean MPC_XY_VEL_MAX?)" \
        in error_line(r)
    assert "nothing was set" in error_line(r)
    mixed = tmp_path / "mixed.parm"
    mixed.write_text("# MAVProxy style\nMPC_XY_VEL_MAX 3\nMPC_Z_VEL_MAX_UP 99\n")
    r = run_cli("param", "load", mixed, *link)
    assert r.returncode == 1 and "MPC_Z_VEL_MAX_UP" in r.stdout and "the other 1 set" in \
        error_line(r)
    r = run_cli("param", "get", "MPC_XY_VEL_MAX", "MPC_Z_VEL_MAX_UP", *link)
    assert _param_lines(r.stdout) == {"MPC_XY_VEL_MAX": "3", "MPC_Z_VEL_MAX_UP": "0.5"}


def _readme_sitl_figures() -> dict[str, float]:
    """The figures the README states for the main job (its "Results" section)."""
    import re
    readme = REPO / "README.md"
    text = readme.read_text(encoding="utf-8")
    m = re.search(r"qball-paper-flight` \(seed 0\).*?X\s+([0-9.]+),\s+Y\s+([0-9.]+),\s+"
                  r"Z\s+([0-9.]+)\s+m\s+over\s+\[5, 35\] s", text, re.S)
    assert m, "the README states no main-job figures"
    return dict(zip("xyz", (float(v) for v in m.groups())))


@pytest.mark.slow
def test_paper_flight_is_reproducible_and_equals_its_in_process_twin(tmp_path):
    """The main job, three times (speed max twice, speed 4): the same truth log byte for byte
    and the same table.json; the flight equals its in-process twin to 1e-6 m, the table's
    figures too, and they are the README's."""
    import numpy as np

    from qball_flights.inprocess_mission import fly_mission_inprocess, twin_truth_metrics
    from sitl.params import load_config
    from qball_common.truthlog import read_truth_log

    outs = []
    for i, speed in enumerate(("max", "max", "4")):
        out = tmp_path / f"run{i}"
        extra = () if i == 0 else ("--no-plots",)
        r = run_paper_flight("--free-ports", "--out", out, "--speed", speed, *extra,
                             timeout=240)
        # a refused mission, arming or start is a failure here, never a skip
        assert r.returncode == 0, r.stdout + r.stderr
        outs.append(out)
    first = outs[0]
    for other in outs[1:]:
        assert (other / "truth.bin").read_bytes() == (first / "truth.bin").read_bytes()
        assert (other / "table.json").read_bytes() == (first / "table.json").read_bytes()
    rep = json.loads((first / "table.json").read_text())
    assert rep["flight"]["items_reached"] == rep["flight"]["nav_items"] == 39
    assert rep["flight"]["arm_sim_s"] == 2.0
    assert not rep["verdict"]["failed"], rep["verdict"]["reasons"]
    for name in ("table.md", "flight.tlog", "truth.bin", "run.json", "error_xyz.png",
                 "fig04_trajectory_3d_strong.png", "fig07_x_error_strong.png"):
        assert (first / name).stat().st_size > 0, name

    # the in-process twin: the same mission, scenario and seed, no sockets
    cfg = load_config(REPO / "configs" / "paper_strong.toml").replace(sim={"seed": 0})
    twin = fly_mission_inprocess(load_mission(MISSIONS / "paper_spiral.plan"), cfg)
    lg = read_truth_log(first / "truth.bin")
    assert len(lg.t_s) == len(twin.log.t_s)  # the same steps, to the disarm
    assert np.abs(lg.pos_enu_m - twin.log.pos_enu_m).max() <= 1e-6
    assert np.abs(lg.payload_pos_enu_m - twin.log.payload_pos_enu_m).max() <= 1e-6
    windows = [tuple(w) for w in rep["windows_s"]]
    tw = twin_truth_metrics(twin, windows)
    truth = rep["sources"]["truth"]
    assert set(truth) == set(tw)
    for key, value in truth.items():
        if key.endswith("_m"):
            assert value == pytest.approx(tw[key], abs=1e-6), key
        elif key.endswith("_deg"):  # swing: the same rows, angles to float32 rounding
            assert value == pytest.approx(tw[key], abs=1e-4), key
        else:  # sample counts, fractions excluded
            assert value == pytest.approx(tw[key], abs=1e-9), key
    # and these are the figures the README gives (to its 4 decimals)
    for ax, value in _readme_sitl_figures().items():
        assert round(truth[f"mean_abs_err_{ax}_5_35_m"], 4) == value, ax


@pytest.mark.parametrize("index, taker", [(0, "qball-sitl"), (2, "qball-autopilot")],
                         ids=["hil-port", "gcs-link-port"])
def test_paper_flight_starts_again_when_a_chosen_free_port_was_taken(tmp_path, monkeypatch,
                                                                      index, taker):
    """Given ``qball-paper-flight --free-ports`` whose first choice of ports has one that another
    program holds (the simulator's HIL port, or the autopilot's GCS link: as if it was taken
    between the choice and the process meant for it), Then the process that cannot bind it
    exits, the main job says so and starts both again on newly chosen ports, and the flight is
    flown and reported (exit code 0) on the second choice."""
    import io

    sys.path.insert(0, str(Path(__file__).parent))
    from net_harness import TakenLinkPorts
    from qball_flights import paper_flight as pf

    pick = TakenLinkPorts(index)
    monkeypatch.setattr(pf, "free_udp_ports", pick)
    out, err = io.StringIO(), io.StringIO()
    opts = pf.PaperFlightOptions(out_dir=tmp_path, free_ports=True, wind="none", gust_at_s=None,
                                 mission=MISSIONS / "hover_test.plan", plots=False)
    try:
        code = pf.run_paper_flight(opts, out=out, err=err)
    finally:
        pick.close()
    log = err.getvalue()
    assert code == 0, log
    assert len(pick.chosen) == 2 and pick.busy not in pick.chosen[1], pick.chosen
    notes = [ln for ln in log.splitlines() if "starting again on other free ports" in ln]
    assert len(notes) == 1 and taker in notes[0], log
    rep = json.loads((tmp_path / "table.json").read_text())
    assert rep["flight"]["items_reached"] == rep["flight"]["nav_items"] > 0
    assert not rep["verdict"]["failed"], rep["verdict"]["reasons"]


def test_qball_gcs_orbit_flies_a_circle_about_a_point_beside_the_vehicle(procs, tmp_path):
    """``qball-gcs orbit 1 --speed 0.5 --around 0 1``: DO_ORBIT (COMMAND_INT, GLOBAL frame)
    about a point 1 m north of home (where the vehicle armed); it answers ACCEPTED, waits for
    POSCTL.ORBIT, and the vehicle then flies the circle clockwise at the radius. A radius the
    vehicle refuses exits 1 with its reason."""
    stack = Stack(procs, tmp_path, speed="2")
    with hovering_at_1_m(stack) as (conn, opts, _):
        r = run_cli("orbit", "1", "--speed", "0.5", "--around", "0", "1", "--connect",
                    stack.vehicle_link)
        assert r.returncode == 0, r.stdout + r.stderr
        assert "orbit 1 m clockwise at 0.5 m/s: ACCEPTED" in r.stdout, r.stdout
        assert "mode POSCTL.ORBIT at sim t = " in r.stdout, r.stdout
        # the centre the vehicle flies about (ORBIT_EXECUTION_STATUS): 1 m north of home, the
        # origin here, at the height it had
        st = conn.wait(lambda m: m.get_type() == "ORBIT_EXECUTION_STATUS", 5.0)
        assert st is not None and st.radius == 1.0
        ce, cn, cu = geodetic_to_enu(st.x * 1e-7, st.y * 1e-7, st.z, DEFAULT_ORIGIN)
        assert (ce, cn) == pytest.approx((0.0, 1.0), abs=1e-3)
        assert cu == pytest.approx(1.0, abs=0.1)
        t0 = conn.state.sim_time_s
        wait_until(conn, lambda: conn.state.sim_time_s - t0 >= 12.0, 60.0, "12 s more", opts)
        radius, turn = [], []
        t1 = conn.state.sim_time_s
        while conn.state.sim_time_s - t1 < 6.0:
            conn.drain(0.1)
            (e, n, z), (ve, vn, _) = conn.state.pos_enu_m, conn.state.vel_enu_m_s
            radius.append(math.hypot(e - ce, n - cn))
            turn.append((e - ce) * vn - (n - cn) * ve)
        assert conn.state.mode == "POSCTL.ORBIT"
        assert max(abs(v - 1.0) for v in radius) < 0.08, radius
        assert all(v < 0.0 for v in turn)  # clockwise seen from above
        r = run_cli("orbit", "0.2", "--connect", stack.vehicle_link)
        assert r.returncode == 1
        assert "DENIED: orbit: radius 0.2 m, not within 0.5-100 m" in r.stderr, r.stderr
        # the other way round, 1.5 m above home, about the same centre (none given)
        r = run_cli("orbit", "-1", "--alt", "1.5", "--connect", stack.vehicle_link)
        assert r.returncode == 0, r.stdout + r.stderr
        st = conn.wait(lambda m: m.get_type() == "ORBIT_EXECUTION_STATUS" and m.radius < 0,
                       5.0)
        assert st is not None and st.radius == -1.0
        assert geodetic_to_enu(st.x * 1e-7, st.y * 1e-7, st.z, DEFAULT_ORIGIN) == \
            pytest.approx((0.0, 1.0, 1.5), abs=1e-3)
    stack.stop()
