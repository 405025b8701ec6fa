"""Interop tests: third-party MAVLink clients (MAVProxy, MAVSDK) against the real processes.

Each test starts ``python -m sitl.cli`` and ``python -m autopilot.cli`` as subprocesses on free
loopback UDP ports, with the autopilot's ``--out`` pointing at the client's port, and drives the
client the way a person or a script would. This package holds the shared harness (the test
modules import it): the process stack, a MAVProxy driven through its stdin, a reader for the
autopilot's ``.tlog`` and bounded waits. Every wait has a wall-clock bound; every process is
killed by the fixtures' finalizers, also when a test fails half-way.

The SITL runs paced at :data:`SPEED` x real time (not unpaced): the clients' own timeouts,
heartbeats and retries run on the wall clock, as they do against a real vehicle.

Frames and units follow README "Conventions" (truth log: world ENU, z up, SI units).
"""
from __future__ import annotations

from qball_common.net import free_udp_ports  # noqa: E402
import importlib.util
import os
import re
import shutil
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable, TypeVar

import pytest

from qball_common.proctree import ChildProcess

REPO = Path(__file__).resolve().parents[2]
MISSIONS = REPO / "missions"
SPEED = 3.0  # sim time = wall time x SPEED
STARTUP_S = 60.0  # wall-clock bound for both processes to be up and in lockstep
STOP_S = 5.0  # wall-clock bound for a process to exit after SIGTERM (then SIGKILL)
PHYSICS_DT_S = 1e-3  # the SITL's default physics step (to turn the truth step counter into time)
ORIGIN = (47.397742, 8.545594, 488.0)  # default world origin of both processes (lat, lon, alt)
SYSID = 1

T = TypeVar("T")


def wait_until(fn: Callable[[], T], timeout_s: float, what: str, interval_s: float = 0.1,
               diagnostics: Callable[[], str] | None = None) -> T:
    """Poll ``fn`` until it returns something truthy (returned); AssertionError after
    ``timeout_s`` of wall time, naming ``what`` and the last value seen."""
    deadline = time.monotonic() + timeout_s
    last = None
    while True:
        last = fn()
        if last:
            return last
        if time.monotonic() > deadline:
            extra = f"\n{diagnostics()}" if diagnostics is not None else ""
            raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what} "
                                 f"(last: {last!r}){extra}")
        time.sleep(interval_s)


def _tail(path: Path, n_chars: int = 3000) -> str:
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return "<no log>"
    return text[-n_chars:]


class Proc:
    """A child (:class:`qball_common.proctree.ChildProcess`) with its output in a log file;
    :meth:`stop` never waits forever (SIGTERM, SIGKILL after STOP_S)."""

    def __init__(self, name: str, argv: list[str], log_path: Path, cwd: Path = REPO,
                 env: dict | None = None):
        self.name = name
        self.log_path = log_path
        self.child = ChildProcess(name, argv, log_path, cwd=cwd, env=env,
                                  new_session=False).start()
        self.proc = self.child.proc

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def tail(self, n_chars: int = 3000) -> str:
        head = f"--- {self.name} (exit code {self.proc.poll()}) ---"
        return f"{head}\n{_tail(self.log_path, n_chars)}"

    def alive(self) -> bool:
        return self.child.alive()

    def stop(self) -> None:
        self.child.stop(STOP_S)


class Stack:
    """qball-sitl + qball-autopilot on free loopback ports.

    ``client_port``: where the autopilot sends its telemetry (``--out``); the client listens
    there (MAVProxy ``--master=udpin:127.0.0.1:PORT``, MAVSDK ``udpin://127.0.0.1:PORT``).
    The SITL writes a truth log; the autopilot writes a ``.tlog`` of everything it sent and
    received.
    """

    def __init__(self, workdir: Path, client_port: int | None = None, speed: float = SPEED,
                 signing_key: Path | None = None, identity: str | None = None):
        self.workdir = workdir
        self.signing_args = ["--signing-key", str(signing_key)] if signing_key else []
        # None: the autopilot's default identity (px4)
        self.identity_args = ["--identity", identity] if identity else []
        self.hil_port, self.sim_port, self.gcs_port, spare = free_udp_ports(4)
        self.client_port = client_port if client_port is not None else spare
        self.speed = speed
        self.truth_path = workdir / "truth.bin"
        self.tlog_path = workdir / "autopilot.tlog"
        self.sitl: Proc | None = None
        self.autopilot: Proc | None = None

    def start(self) -> "Stack":
        py = sys.executable
        self.sitl = Proc("qball-sitl", [
            py, "-m", "sitl.cli", "--hil-port", str(self.hil_port),
            "--sim-port", str(self.sim_port), "--speed", f"{self.speed:g}",
            "--truth-log", str(self.truth_path), *self.signing_args], self.workdir / "sitl.log")
        self.autopilot = Proc("qball-autopilot", [
            py, "-m", "autopilot.cli", "--sitl", f"127.0.0.1:{self.hil_port}",
            "--gcs-port", str(self.gcs_port), "--out", f"127.0.0.1:{self.client_port}",
            "--speed", f"{self.speed:g}", "--tlog", str(self.tlog_path), *self.signing_args,
            *self.identity_args], self.workdir / "autopilot.log")

        def up():
            for p in (self.sitl, self.autopilot):
                if not p.alive():
                    raise AssertionError(f"{p.name} exited during start-up\n{self.diagnostics()}")
            return "starting the HIL stream" in self.sitl.log()

        wait_until(up, STARTUP_S, "the SITL and the autopilot in lockstep",
                   diagnostics=self.diagnostics)
        return self

    def diagnostics(self) -> str:
        return "\n".join(p.tail() for p in (self.sitl, self.autopilot) if p is not None)

    def truth(self):
        """The SITL's truth log so far (rows still in its write buffer are not there yet)."""
        from qball_common.truthlog import read_truth_log
        return read_truth_log(self.truth_path, dt_s=PHYSICS_DT_S)

    def stop_sitl(self) -> None:
        """Stop the SITL (flushes and closes the truth log)."""
        if self.sitl is not None:
            self.sitl.stop()

    def close(self) -> None:
        for p in (self.autopilot, self.sitl):
            if p is not None:
                p.stop()


def truth_z_window(log, seconds: float) -> tuple[float, float] | None:
    """(min, max) of the vehicle's true height over the last ``seconds`` of sim time, or None
    when the log is shorter than that."""
    if len(log.t_s) == 0 or log.t_s[-1] - log.t_s[0] < seconds:
        return None
    z = log.pos_enu_m[log.t_s >= log.t_s[-1] - seconds, 2]
    return float(z.min()), float(z.max())


def wait_hover(stack: Stack, alt_m: float, tol_m: float, hold_sim_s: float = 1.0,
               timeout_s: float = 20.0) -> tuple[float, float]:
    """Wait until the true height has stayed within ``alt_m`` +- ``tol_m`` for the last
    ``hold_sim_s`` of sim time; returns that (min, max)."""
    def ok():
        w = truth_z_window(stack.truth(), hold_sim_s)
        return w if w is not None and abs(w[0] - alt_m) <= tol_m and abs(w[1] - alt_m) <= tol_m \
            else None
    def window() -> str:
        return f"true height (min, max): {truth_z_window(stack.truth(), hold_sim_s)}"
    return wait_until(ok, timeout_s, f"the true height to hold {alt_m} +- {tol_m} m for "
                      f"{hold_sim_s} s of sim time", interval_s=0.25, diagnostics=window)


def check_landed_flight(stack: Stack, alt_m: float) -> None:
    """After the vehicle disarmed: stop the SITL and check the whole truth log: it climbed to
    ``alt_m`` without a large overshoot and ends at rest on the ground."""
    stack.stop_sitl()
    log = stack.truth()
    z = log.pos_enu_m[:, 2]
    assert alt_m - 0.1 <= z.max() <= alt_m + 0.15, f"peak true height {z.max():.3f} m"
    assert z[-1] < 0.05, f"final true height {z[-1]:.3f} m: not on the ground"
    assert abs(log.vel_enu_m_s[-1, 2]) < 0.05, f"final vertical speed {log.vel_enu_m_s[-1, 2]}"


# --------------------------------------------------------------------------- autopilot .tlog
def read_tlog(path: Path) -> list[tuple[float, object]]:
    """(wall time s, message) for every message of a ``.tlog`` (8-byte big-endian µs stamp +
    one MAVLink frame per record); a truncated last record is ignored. Uses the generated
    MAVLink 2 module directly (no mavutil, whose dialect depends on process-wide switches)."""
    from pymavlink.dialects.v20 import common as mavlink
    data = path.read_bytes()
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    out = []
    i = 0
    while i + 9 < len(data):
        (stamp_us,) = struct.unpack_from(">Q", data, i)
        i += 8
        magic = data[i]
        if magic == 0xFD:
            n = 12 + data[i + 1] + (13 if data[i + 2] & 0x01 else 0)
        elif magic == 0xFE:
            n = 8 + data[i + 1]
        else:
            raise ValueError(f"{path}: no MAVLink frame at byte {i}")
        frame = data[i:i + n]
        i += n
        if len(frame) < n:
            break
        for m in mav.parse_buffer(frame) or []:
            if not isinstance(m, mavlink.MAVLink_bad_data):
                out.append((stamp_us * 1e-6, m))
    return out


# ----------------------------------------------------------------------------------- MAVProxy
def mavproxy_command() -> list[str] | None:
    """How to run MAVProxy with this interpreter, or None when it is not installed."""
    if importlib.util.find_spec("MAVProxy") is None:
        return None
    script = Path(sys.executable).parent / "mavproxy.py"
    if script.is_file():
        return [sys.executable, str(script)]
    found = shutil.which("mavproxy.py")
    return [found] if found else None


class MavProxy:
    """MAVProxy as a person uses it: commands on stdin, answers read from stdout.

    It runs interactively (``--non-interactive`` and ``--daemon`` do not read stdin) with its
    default modules, none of which needs a display; HOME points at the test's directory so that
    no user ``.mavproxyrc`` / ``mavinit.scr`` takes part, and nothing is logged (``--no-state``).
    Output lines are kept with their wall-clock arrival time; :meth:`expect` waits for a regex
    in the lines that arrived after a mark (``send`` returns one).
    """

    def __init__(self, master: str, workdir: Path):
        cmd = mavproxy_command()
        if cmd is None:
            pytest.skip("MAVProxy is not installed")
        workdir.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ, HOME=str(workdir), PYTHONUNBUFFERED="1")
        env.pop("DISPLAY", None)
        self.log_path = workdir / "mavproxy.out"
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(
            cmd + [f"--master={master}", "--nodtr", "--no-state"],
            cwd=workdir, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, text=True, bufsize=1, errors="replace")
        self.lines: list[tuple[float, str]] = []
        self._cond = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            line = line.rstrip("\r\n")
            with self._cond:
                self.lines.append((time.monotonic(), line))
                self._log.write(line + "\n")
                self._log.flush()
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def mark(self) -> int:
        with self._cond:
            return len(self.lines)

    def send(self, command: str) -> int:
        """Type ``command``; returns the mark of the output that follows it."""
        mark = self.mark()
        try:
            self.proc.stdin.write(command + "\n")
            self.proc.stdin.flush()
        except (BrokenPipeError, ValueError):
            raise AssertionError(f"MAVProxy is gone (typing {command!r})\n{self.tail()}") from None
        return mark

    def expect(self, pattern: str, timeout_s: float, since: int = 0) -> tuple[re.Match, float]:
        """First match of ``pattern`` in a line at index >= ``since``: (match, arrival time)."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        i = since
        with self._cond:
            while True:
                while i < len(self.lines):
                    t, line = self.lines[i]
                    m = rx.search(line)
                    if m:
                        return m, t
                    i += 1
                left = deadline - time.monotonic()
                if left <= 0 or (self.proc.poll() is not None and not self._reader.is_alive()):
                    raise AssertionError(f"MAVProxy: no output matching {pattern!r} within "
                                         f"{timeout_s:.0f} s\n{self.tail()}")
                self._cond.wait(min(left, 0.2))

    def command(self, command: str, pattern: str, timeout_s: float = 10.0) -> re.Match:
        """Type ``command`` and wait for its answer."""
        return self.expect(pattern, timeout_s, self.send(command))[0]

    def output(self, since: int = 0) -> str:
        with self._cond:
            return "\n".join(line for _, line in self.lines[since:])

    def tail(self, n_lines: int = 60) -> str:
        with self._cond:
            text = "\n".join(line for _, line in self.lines[-n_lines:])
        return f"--- MAVProxy (exit code {self.proc.poll()}) ---\n{text}"

    def close(self) -> None:
        """End of input makes MAVProxy exit; kill it if it does not."""
        try:
            self.proc.stdin.close()
        except (BrokenPipeError, OSError):
            pass
        try:
            self.proc.wait(STOP_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(STOP_S)
        self._reader.join(STOP_S)
        self._log.close()


# ----------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="session")
def warm_kernels():
    """Compile (or load from the on-disk cache) the simulator's and the flight stack's numba
    kernels once in this process, so that the subprocesses find them cached and start in
    about a second instead of compiling for a minute inside a test's time budget."""
    import numpy as np

    from autopilot.commander import Commander
    from autopilot.core import FlightCore
    from autopilot.estimator import I_MOC_QUAT, N_INPUT
    from autopilot.trajectory import paper_reference
    from sitl.simulation import Simulator

    sim = Simulator()
    sim.step(np.zeros(4), n_steps=1)
    sim.step_and_read(np.zeros(4), 4)
    scratch = np.zeros(N_INPUT)
    scratch[I_MOC_QUAT] = 1.0
    R = np.zeros_like(Commander().R)
    FlightCore().step(scratch, R, False)
    paper_reference(0.0, 0.0, 0.0, np.zeros_like(R))


@pytest.fixture
def stack_factory(tmp_path, warm_kernels):
    """``make(client_port=None)`` -> a started :class:`Stack`; all are stopped afterwards."""
    stacks: list[Stack] = []

    def make(client_port: int | None = None, speed: float = SPEED,
             signing_key: Path | None = None, identity: str | None = None) -> Stack:
        s = Stack(tmp_path, client_port=client_port, speed=speed, signing_key=signing_key,
                  identity=identity)
        stacks.append(s)
        return s.start()

    yield make
    for s in stacks:
        s.close()


@pytest.fixture
def mavproxy_factory(tmp_path):
    """``make(master)`` -> a running :class:`MavProxy`; all are closed afterwards."""
    clients: list[MavProxy] = []

    def make(master: str) -> MavProxy:
        c = MavProxy(master, tmp_path / f"mavproxy{len(clients)}")
        clients.append(c)
        return c

    yield make
    for c in clients:
        c.close()


def float32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]
