"""Lockstep HIL through the real processes: throughput, latency and memory.

(a) Ping-pong ceiling, two processes on UDP loopback, raw sockets and pymavlink ``MAVLink``
    objects, one lockstep round trip at a time:

    * ``frame``: the same messages and sizes as the HIL link. The pinger packs a HIL frame as
      qball-sitl sends it (HIL_STATE_QUATERNION, ATT_POS_MOCAP + DEBUG_VECT "PAYLOAD" on 2 of
      5 steps = 100 Hz of 250 Hz, HIL_SENSOR; one datagram), the ponger parses it
      (``parse_buffer``) and answers the HIL_SENSOR with a HIL_ACTUATOR_CONTROLS echoing its
      time_usec, which the pinger decodes. This is the reference of the acceptance ratio.
    * ``1 msg``: one HIL_SENSOR -> one HIL_ACTUATOR_CONTROLS (as bench_hil_pingpong.py (a)).

    * ``bare UDP echo``: no MAVLink at all. A child process (:class:`ChildProcess`, this
      script with ``--udp-echo PORT``) answers every datagram with one fixed datagram of the
      HIL_ACTUATOR_CONTROLS size, the pinger sends datagrams of exactly the HIL frame's sizes
      (with and without the mocap messages, in the 250 Hz / 100 Hz pattern), prepacked, one
      blocking ``recv_into`` / ``sendto`` each way: the sockets' own cost of one HIL step, the
      floor of any lockstep. It is measured before every flight of (b) and once after the
      last, and each flight is divided by the mean of the two echoes around it ("lockstep =
      R x of the bare UDP echo"), so that the machine's drift cancels.

(b) The paper's flight through the processes: ``python -m sitl.cli --config
    configs/paper_strong.toml --speed max --stop-at 35 --truth-log ...`` and ``python -m
    autopilot.cli --experiment paper`` (telemetry to a bound UDP sink), 250 Hz HIL, 1 kHz
    physics. HIL steps/s and real-time factor over the stream (the SITL logs its wall time from
    the first frame to the last step), the ratio to (a) measured in the same repeat, and the
    truth log checked against the in-process ``qball_flights.inprocess.fly_paper('rbf', 'strong',
    0)`` (max |position difference| must stay < 1e-5 m).

(c) The same flight at ``--speed 1``: sensor-to-actuator latency as the SITL measures it (wall
    time from sending a HIL frame to receiving the HIL_ACTUATOR_CONTROLS that answers it; the
    percentiles it logs at exit).

(d) Memory: peak RSS of each process (``ru_maxrss`` of the reaped child, i.e. VmHWM) in every
    flight, and VmRSS sampled over a real-time (``--speed 1``) flight of ``--memory-s``
    seconds (default 600 = 10 minutes; the paper scenario continues its helix past 35 s).
    A shorter flight is extrapolated to 10 minutes from its slope, and says so.

(b) and (a) are repeated ``--repeat`` times, interleaved, and reported as medians; this machine
class is noisy (2 cores, shared), so the ratio is taken per repeat.

    python benchmarks/bench_lockstep.py [--repeat 3] [--pings 10000] [--echoes 10000]
                                        [--latency-s 35] [--memory-s 600] [--workdir DIR]
                                        [--repo DIR]
"""
from __future__ import annotations

from qball_common import cliargs as ca  # noqa: E402
from qball_common.net import free_udp_ports  # noqa: E402
import math
import multiprocessing as mp
import os
import re
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from qball_common.mavwire import mavlink  # noqa: E402 (the MAVLink 2 dialect, set up once)
from qball_common.proctree import ChildProcess  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
HIL_HZ = 250.0
PAPER_S = 35.0
STARTUP_S = 120.0  # a first start may compile the kernels
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
TEN_MINUTES_S = 600.0
EXTRA_ARGS: list[str] = []  # given to both processes (--realtime)


# --- (a) ping-pong ------------------------------------------------------------------------------

def _frame_messages():
    """pymavlink messages of a HIL frame with flight-like (non-zero) values."""
    M = mavlink
    state = M.MAVLink_hil_state_quaternion_message(
        0, [0.7071, 0.01, -0.02, 0.7071], 0.01, -0.02, 0.03, 473977420, 85455940, 488500,
        -12, 35, 4, 65, 70, 3, -5, -2)
    cov = [0.0] * 21
    for k in (0, 6, 11, 15, 18, 20):
        cov[k] = 1e-6
    mocap = M.MAVLink_att_pos_mocap_message(0, [0.7071, 0.01, -0.02, 0.7071], 1.25, -0.75,
                                            -0.5, cov)
    debug = M.MAVLink_debug_vect_message(b"PAYLOAD", 0, 0.01, -0.02, 0.48)
    sensor = M.MAVLink_hil_sensor_message(0, 0.1, -0.2, -9.81, 0.01, -0.02, 0.03, 0.2, 0.01,
                                          0.43, 955.9, 0.0, 488.0, 15.0, 0x1BFF, 0)
    return state, mocap, debug, sensor


def _ponger(port: int, ready, n: int) -> None:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    sock.settimeout(5.0)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.robust_parsing = True
    act = mavlink.MAVLink_hil_actuator_controls_message(0, [0.557] * 4 + [0.0] * 12, ARMED, 1)
    ready.set()
    try:
        answered = 0
        while answered < n:
            data, addr = sock.recvfrom(65535)
            for msg in mav.parse_buffer(data) or []:
                if msg.get_msgId() == mavlink.MAVLINK_MSG_ID_HIL_SENSOR:
                    act.time_usec = msg.time_usec
                    sock.sendto(act.pack(mav), addr)
                    mav.seq = (mav.seq + 1) & 0xFF
                    answered += 1
    except socket.timeout:
        pass
    finally:
        sock.close()


def bench_pingpong(n: int, full_frame: bool) -> float:
    """Round trips/s of a pymavlink lockstep ping-pong (see the module doc)."""
    port = free_udp_ports(1)[0]
    ready = mp.Event()
    proc = mp.Process(target=_ponger, args=(port, ready, n), daemon=True)
    proc.start()
    if not ready.wait(30.0):
        raise RuntimeError("ping-pong partner did not start")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(2.0)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=25)
    state, mocap, debug, sensor = _frame_messages()
    peer = ("127.0.0.1", port)

    def pack(msg) -> bytes:
        buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) & 0xFF
        return buf

    t0 = time.perf_counter()
    try:
        for i in range(n):
            t_us = 4000 * (i + 1)
            sensor.time_usec = t_us
            if full_frame:
                state.time_usec = t_us
                parts = [pack(state)]
                if i % 5 in (0, 2):  # a new mocap sample at 100 Hz
                    mocap.time_usec = debug.time_usec = t_us - 2000
                    parts += [pack(mocap), pack(debug)]
                parts.append(pack(sensor))
                sock.sendto(b"".join(parts), peer)
            else:
                sock.sendto(pack(sensor), peer)
            data, _ = sock.recvfrom(65535)
            ans = mav.decode(bytearray(data))
            if ans.time_usec != t_us:
                raise RuntimeError("ping-pong answer out of step")
        dt = time.perf_counter() - t0
    finally:
        sock.close()
        proc.join(10.0)
    return n / dt


# --- (a) the bare UDP echo: the sockets' own floor -------------------------------------------

def hil_datagram_sizes() -> tuple[list[int], int]:
    """The datagram sizes of five HIL steps (250 Hz HIL, a new mocap sample on 2 of 5 = 100 Hz)
    from the SITL to the autopilot, and the size of the autopilot's answer, in bytes, of
    frames packed as qball-sitl and qball-autopilot pack them (the same trimming of trailing
    zero bytes as pymavlink)."""
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=25)
    state, mocap, debug, sensor = _frame_messages()
    plain = len(state.pack(mav)) + len(sensor.pack(mav))
    with_mocap = plain + len(mocap.pack(mav)) + len(debug.pack(mav))
    act = mavlink.MAVLink_hil_actuator_controls_message(0, [0.557] * 4 + [0.0] * 12, ARMED, 1)
    return [with_mocap if i in (0, 2) else plain for i in range(5)], len(act.pack(mav))


def _recv_spinning(recv, buf, deadline_s: float):
    """``recv(buf, 0, MSG_DONTWAIT)`` until a datagram comes (its size, or its (size, address)),
    polling without blocking; socket.timeout after ``deadline_s`` of wall time."""
    dontwait = socket.MSG_DONTWAIT
    end = time.perf_counter() + deadline_s
    while True:
        try:
            return recv(buf, 0, dontwait)
        except BlockingIOError:
            if time.perf_counter() > end:
                raise socket.timeout("no datagram") from None


def _udp_echo_child(port: int, answer_bytes: int, spin: bool) -> int:
    """The echo partner (``--udp-echo``): answer every datagram with ``answer_bytes`` bytes,
    until a datagram of 1 byte (or 10 s of silence); ``spin``: poll without blocking."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    # spinning: non-blocking (a socket with a timeout would wait in poll() before each recv)
    sock.setblocking(False) if spin else sock.settimeout(10.0)
    buf = bytearray(65535)
    answer = bytes(answer_bytes)
    recv_into, sendto = sock.recvfrom_into, sock.sendto
    print("ready", flush=True)
    try:
        while True:
            n, addr = _recv_spinning(recv_into, buf, 10.0) if spin else recv_into(buf)
            if n == 1:
                return 0
            sendto(answer, addr)
    except socket.timeout:
        return 1
    finally:
        sock.close()


def bench_udp_echo(n: int, workdir: Path, spin: bool = False) -> float:
    """Round trips/s of a bare two-process UDP echo with the HIL step's datagram sizes (see
    the module doc); ``spin``: both ends poll their socket without blocking (the spinning
    echo, the floor of a lockstep that spins as ``--spin-us`` does)."""
    sizes, answer_bytes = hil_datagram_sizes()
    port = free_udp_ports(1)[0]
    log_path = workdir / f"udp_echo{'_spin' if spin else ''}.log"
    child = ChildProcess("udp-echo", [sys.executable, str(Path(__file__).resolve()),
                                      "--udp-echo", str(port), str(answer_bytes),
                                      str(int(spin))], log_path)
    child.start()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        deadline = time.monotonic() + 30.0
        while "ready" not in (log_path.read_text() if log_path.exists() else ""):
            if time.monotonic() > deadline or not child.alive():
                raise RuntimeError(f"the UDP echo partner did not start; see {log_path}")
            time.sleep(0.01)
        sock.bind(("127.0.0.1", 0))
        sock.setblocking(False) if spin else sock.settimeout(2.0)
        sock.connect(("127.0.0.1", port))
        out = [bytes(k) for k in sizes]
        buf = bytearray(65535)
        send, recv_into = sock.send, sock.recv_into

        def recv():
            return _recv_spinning(recv_into, buf, 2.0) if spin else recv_into(buf)

        for i in range(min(n, 200)):  # warm up both ends
            send(out[i % 5])
            recv()
        t0 = time.perf_counter()
        for i in range(n):
            send(out[i % 5])
            if recv() != answer_bytes:
                raise RuntimeError("UDP echo answer of the wrong size")
        dt = time.perf_counter() - t0
        send(b"\x00")
    finally:
        sock.close()
        try:
            child.wait(5.0)  # it exits on the 1-byte datagram
        except subprocess.TimeoutExpired:
            pass
        child.stop()  # reaps it (or stops it) and closes its log
    return n / dt


def _load() -> str:
    """The machine's load averages (1, 5, 15 min) as /proc/loadavg has them."""
    try:
        with open("/proc/loadavg") as fh:
            return " ".join(fh.read().split()[:3])
    except OSError:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())


# --- (b)-(d) the processes --------------------------------------------------------------------

def _status_kb(pid: int, field: str) -> int | None:
    """A memory field of /proc/<pid>/status in kB (VmRSS: now, VmHWM: peak), None if gone.
    (Not the reaped child's ru_maxrss: that also counts the parent's memory at the fork.)"""
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


_TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int) -> tuple[float, float] | None:
    """(user, system) CPU time of ``pid`` so far, s (/proc/<pid>/stat), None if gone."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return int(fields[11]) * _TICK_S, int(fields[12]) * _TICK_S  # utime, stime (fields 14, 15)


def _reap(child: ChildProcess) -> int:
    """Wait for ``child`` (started, not reaped yet) and keep its exit code where Popen does."""
    _, status = os.waitpid(child.pid, 0)
    child.proc.returncode = os.waitstatus_to_exitcode(status)
    return child.proc.returncode


class Flight:
    """One paper flight through qball-sitl and qball-autopilot (see the module doc)."""

    def __init__(self, repo: Path, speed: str, stop_at_s: float, workdir: Path, tag: str,
                 sample_every_s: float = 0.0, extra: tuple[str, ...] = ()):
        self.repo, self.speed, self.stop_at_s = repo, speed, stop_at_s
        self.extra = list(extra)  # given to both processes
        self.truth = workdir / f"{tag}.truth"
        self.sitl_log = workdir / f"{tag}.sitl.log"
        self.ap_log = workdir / f"{tag}.autopilot.log"
        self.sample_every_s = sample_every_s
        self.samples: list[tuple[float, int | None, int | None]] = []  # (wall s, sitl kB, ap kB)

    def run(self) -> "Flight":
        hil, sim, gcs, out = free_udp_ports(4)
        sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the GCS output: a listener
        sink.bind(("127.0.0.1", out))
        py = sys.executable
        config = self.repo / "configs" / "paper_strong.toml"
        sitl_cmd = [py, "-m", "sitl.cli", "--config", str(config), "--speed", self.speed,
                    "--stop-at", f"{self.stop_at_s:g}",
                    "--truth-log", str(self.truth), "--hil-port", str(hil), "--sim-port", str(sim),
                    "--log-level", "INFO", *EXTRA_ARGS, *self.extra]
        ap_cmd = [py, "-m", "autopilot.cli", "--experiment", "paper", "--controller", "rbf",
                  "--sitl", f"127.0.0.1:{hil}", "--gcs-port", str(gcs), "--out",
                  f"127.0.0.1:{out}", "--speed", self.speed, "--log-level", "WARNING",
                  *EXTRA_ARGS, *self.extra]
        # each with its output in its log, in this process's group (reaped here: os.wait4
        # gives the SITL's CPU time)
        sitl = ChildProcess("sitl", sitl_cmd, self.sitl_log, cwd=self.repo, new_session=False)
        ap = ChildProcess("autopilot", ap_cmd, self.ap_log, cwd=self.repo, new_session=False)
        sitl.start()
        ap.start()
        try:
            paced_s = self.stop_at_s if self.speed == "1" else 0.0
            limit = time.monotonic() + STARTUP_S + 2.0 * paced_s + 0.5 * self.stop_at_s
            t0 = time.monotonic()
            next_sample = t0
            self.sitl_peak_kb = self.ap_peak_kb = None
            cpu0 = None  # CPU times of both when the stream started
            while True:  # the SITL stops itself at --stop-at
                pid, status, usage = os.wait4(sitl.pid, os.WNOHANG)
                if pid:
                    sitl.proc.returncode = os.waitstatus_to_exitcode(status)
                    sitl_cpu = (usage.ru_utime, usage.ru_stime)
                    break
                now = time.monotonic()
                if now > limit:
                    raise RuntimeError(f"the flight did not end; see {self.sitl_log}")
                if cpu0 is None and "starting the HIL stream" in self.sitl_log.read_text():
                    cpu0 = (_cpu_s(sitl.pid), _cpu_s(ap.pid))
                # VmHWM only grows: the last reading before the exit is the peak
                self.sitl_peak_kb = _status_kb(sitl.pid, "VmHWM") or self.sitl_peak_kb
                if self.sample_every_s and now >= next_sample:
                    self.samples.append((now - t0, _status_kb(sitl.pid, "VmRSS"),
                                         _status_kb(ap.pid, "VmRSS")))
                    next_sample += self.sample_every_s
                time.sleep(0.005 if cpu0 is None else 0.05)
            self.sitl_code = sitl.proc.returncode
            self.ap_alive = ap.alive()
            self.ap_peak_kb = _status_kb(ap.pid, "VmHWM")
            ap_cpu = _cpu_s(ap.pid)
            # CPU seconds of each process from the first frame to the end (the SITL's
            # includes its last < 50 ms and its exit; both exclude start-up)
            # (and the system part of it: the sockets, the scheduler)
            if cpu0 is None or None in cpu0 or ap_cpu is None:
                self.cpu_s = self.sys_s = None
            else:
                self.cpu_s = (sum(sitl_cpu) - sum(cpu0[0]), sum(ap_cpu) - sum(cpu0[1]))
                self.sys_s = (sitl_cpu[1] - cpu0[0][1], ap_cpu[1] - cpu0[1][1])
            if self.ap_alive:
                ap.signal(signal.SIGTERM)
            self.ap_code = _reap(ap) if ap.proc.returncode is None else ap.proc.returncode
        finally:
            for p in (sitl, ap):
                p.kill()  # what is still running (the exit codes above stay)
            sink.close()
        if self.sitl_code != 0:
            raise RuntimeError(f"qball-sitl exited {self.sitl_code}; see {self.sitl_log}")
        self._parse_log()
        return self

    def _parse_log(self) -> None:
        text = self.sitl_log.read_text()
        m = re.search(r"HIL stream: (\d+) steps, ([0-9.]+) s of sim time in ([0-9.]+) s of wall",
                      text)
        if m:
            self.steps, self.sim_s, self.wall_s = int(m.group(1)), float(m.group(2)), \
                float(m.group(3))
        else:  # a revision without that line: the log's millisecond timestamps
            stamps = {}
            for line in text.splitlines():
                t = re.match(r"(\d+-\d+-\d+ \d+:\d+:\d+),(\d+)", line)
                if t is None:
                    continue
                wall = time.mktime(time.strptime(t.group(1), "%Y-%m-%d %H:%M:%S")) + \
                    int(t.group(2)) / 1000.0
                if "starting the HIL stream" in line:
                    stamps.setdefault("start", wall)
                if "reached --stop-at" in line:
                    stamps["stop"] = wall
            self.wall_s = stamps["stop"] - stamps["start"]
            self.sim_s = self.stop_at_s
            self.steps = int(round(self.stop_at_s * HIL_HZ))
        self.resends = int(re.search(r"resends=(\d+)", text).group(1))
        m = re.search(r"HIL latency [^:]*: (.*)$", text, re.MULTILINE)
        self.latency = dict(re.findall(r"(\S+)=(>?[0-9.]+|inf|nan)", m.group(1))) if m else {}

    def cpu_us_per_step(self) -> tuple[float, float] | None:
        if self.cpu_s is None:
            return None
        return self.cpu_s[0] / self.steps * 1e6, self.cpu_s[1] / self.steps * 1e6

    def sys_us_per_step(self) -> tuple[float, float] | None:
        """The system (kernel) part of :meth:`cpu_us_per_step`."""
        if self.sys_s is None:
            return None
        return self.sys_s[0] / self.steps * 1e6, self.sys_s[1] / self.steps * 1e6

    def cpu_text(self) -> str:
        c, k = self.cpu_us_per_step(), self.sys_us_per_step()
        return ("-" if c is None else f"sitl {c[0]:.0f} us (system {k[0]:.0f}) + autopilot "
                                      f"{c[1]:.0f} us (system {k[1]:.0f})")

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.wall_s

    def check_truth(self) -> float:
        """max |position difference| of the truth log vs the in-process flight, m."""
        sys.path.insert(0, str(self.repo))
        import numpy as np
        from qball_flights.inprocess import fly_paper
        from qball_common.truthlog import read_truth_log
        wire = read_truth_log(self.truth)
        ref = fly_paper("rbf", "strong", 0)
        n = min(len(wire.t_s), len(ref.log.t_s))
        if len(wire.t_s) != len(ref.log.t_s) or not np.array_equal(wire.t_s[:n],
                                                                    ref.log.t_s[:n]):
            return math.inf
        return float(np.max(np.abs(wire.pos_enu_m - ref.log.pos_enu_m)))


def _mb(kb: int | None) -> str:
    return "-" if kb is None else f"{kb / 1024:.0f} MB"


def _lat(d: dict, key: str) -> str:
    v = d.get(key)
    if v is None:
        return "-"
    return v if v.startswith(">") else f"{float(v):.0f}"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--udp-echo"]:  # the echo partner of bench_udp_echo, a child
        return _udp_echo_child(int(argv[1]), int(argv[2]), argv[3:4] == ["1"])
    ap = ca.OneLineParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=ca.nonneg_int, default=3,
                    help="repeats of (a) and (b) (default 3; 0 skips them)")
    ap.add_argument("--pings", type=ca.positive_int, default=10000, help="round trips per ping-pong")
    ap.add_argument("--echoes", type=ca.positive_int, default=10000,
                    help="round trips per bare UDP echo")
    ap.add_argument("--latency-s", type=ca.nonneg_float, default=PAPER_S,
                    help="sim seconds of the --speed 1 flight of (c) (default 35; 0 skips)")
    ap.add_argument("--memory-s", type=ca.nonneg_float, default=TEN_MINUTES_S,
                    help="seconds of the --speed 1 memory flight of (d) (default 600; 0 skips; "
                         "shorter flights are extrapolated to 10 minutes and say so)")
    ap.add_argument("--workdir", type=Path, default=None,
                    help="keep the processes' logs and truth logs here (default: a temporary "
                         "directory, removed)")
    ap.add_argument("--no-spin-off", dest="spin_off", action="store_false",
                    help="do not also fly each repeat with --spin-us 0 (e.g. for a revision "
                         "without that option)")
    ap.add_argument("--realtime", action="store_true",
                    help="run both processes with --realtime (SCHED_FIFO when permitted)")
    ap.add_argument("--repo", type=Path, default=REPO,
                    help="run the processes from this checkout (to measure another revision)")
    args = ap.parse_args(argv)
    repo = args.repo.resolve()
    if args.realtime:
        EXTRA_ARGS.append("--realtime")
    print(f"{os.cpu_count()} CPUs, load average (1, 5, 15 min) {_load()}; processes from {repo}")

    with tempfile.TemporaryDirectory(prefix="bench_lockstep_") as tmp:
        work = Path(tmp) if args.workdir is None else args.workdir
        work.mkdir(parents=True, exist_ok=True)
        if args.repeat > 0:
            rows = []
            echoes = [bench_udp_echo(args.echoes, work)]
            spin_echoes = []
            for r in range(args.repeat):
                pp1 = bench_pingpong(args.pings, full_frame=False)
                ppf = bench_pingpong(args.pings, full_frame=True)
                fl = Flight(repo, "max", PAPER_S, work, f"max{r}").run()
                echoes.append(bench_udp_echo(args.echoes, work))
                echo = 0.5 * (echoes[-2] + echoes[-1])  # the two echoes around this flight
                fl0 = echo0 = None
                if args.spin_off:
                    fl0 = Flight(repo, "max", PAPER_S, work, f"max{r}_nospin",
                                 extra=("--spin-us", "0")).run()
                    echoes.append(bench_udp_echo(args.echoes, work))
                    echo0 = 0.5 * (echoes[-2] + echoes[-1])
                spin_echoes.append(bench_udp_echo(args.echoes, work, spin=True))
                rows.append((pp1, ppf, fl, echo, fl0, echo0, spin_echoes[-1]))
                off = ("" if fl0 is None else
                       f"; with --spin-us 0: {fl0.steps_per_s:,.0f} steps/s, "
                       f"{fl0.steps_per_s / echo0:.2f} of the bare UDP echo, CPU per step "
                       f"{fl0.cpu_text()}")
                print(f"  repeat {r + 1} (load {_load()}): bare UDP echo {echo:,.0f} round trips/s "
                      f"(mean of {echoes[-2 - (fl0 is not None)]:,.0f} before, "
                      f"{echoes[-1 - (fl0 is not None)]:,.0f} after), spinning UDP echo "
                      f"{spin_echoes[-1]:,.0f}; ping-pong "
                      f"{pp1:,.0f} (1 msg) / {ppf:,.0f} (frame) round trips/s; lockstep "
                      f"{fl.steps_per_s:,.0f} steps/s = {fl.wall_s:.3f} s wall "
                      f"(x{fl.sim_s / fl.wall_s:.1f}), {fl.steps_per_s / echo:.2f} of the bare "
                      f"UDP echo, {fl.steps_per_s / spin_echoes[-1]:.2f} of the spinning one, "
                      f"{fl.steps_per_s / ppf:.2f} of frame, "
                      f"{fl.steps_per_s / pp1:.2f} of 1 msg; resends {fl.resends}; CPU per step "
                      f"{fl.cpu_text()}; peak RSS sitl {_mb(fl.sitl_peak_kb)}, autopilot "
                      f"{_mb(fl.ap_peak_kb)}{off}")
            med = statistics.median
            pp1 = med(x[0] for x in rows)
            ppf = med(x[1] for x in rows)
            fls = [x[2] for x in rows]
            sps = med(f.steps_per_s for f in fls)
            wall = med(f.wall_s for f in fls)
            ratio_f = med(x[2].steps_per_s / x[1] for x in rows)
            ratio_1 = med(x[2].steps_per_s / x[0] for x in rows)
            ratios_e = [x[2].steps_per_s / x[3] for x in rows]
            ratios_s = [x[2].steps_per_s / x[6] for x in rows]
            print(f"(a) bare two-process UDP echo with the HIL step's datagram sizes "
                  f"({'/'.join(str(k) for k in hil_datagram_sizes()[0])} bytes out, "
                  f"{hil_datagram_sizes()[1]} back): {med(echoes):,.0f} round trips/s "
                  f"(median of {len(echoes)}, {min(echoes):,.0f} to {max(echoes):,.0f}); "
                  f"spinning (both ends poll without blocking): {med(spin_echoes):,.0f} "
                  f"({min(spin_echoes):,.0f} to {max(spin_echoes):,.0f})")
            print(f"    pymavlink UDP ping-pong, raw socket + MAVLink object: {ppf:,.0f} round "
                  f"trips/s with the HIL frame's messages and sizes, {pp1:,.0f} with one "
                  f"HIL_SENSOR (medians of {args.repeat})")
            print(f"(b) paper flight through the processes, --speed max, 250 Hz HIL / 1 kHz "
                  f"physics: {sps:,.0f} HIL steps/s ({min(f.steps_per_s for f in fls):,.0f} to "
                  f"{max(f.steps_per_s for f in fls):,.0f}), {wall:.3f} s wall for {PAPER_S:g} s "
                  f"= x{PAPER_S / wall:.1f} real time; {ratio_f:.2f} of the frame ping-pong "
                  f"({ratio_1:.2f} of the 1-msg one) (medians of the per-repeat values)")
            print(f"    lockstep = {med(ratios_e):.2f} x of the bare UDP echo (median of "
                  f"{len(ratios_e)} repeats, {min(ratios_e):.2f} to {max(ratios_e):.2f}; load "
                  f"at the end {_load()}); {med(ratios_s):.2f} x of the spinning UDP echo "
                  f"({min(ratios_s):.2f} to {max(ratios_s):.2f})")
            offs = [x for x in rows if x[4] is not None]
            if offs:
                r0 = [x[4].steps_per_s / x[5] for x in offs]
                gain = [x[2].steps_per_s / x[4].steps_per_s for x in offs]
                print(f"    with --spin-us 0 (both processes block in recv, no busy-poll): "
                      f"{med(x[4].steps_per_s for x in offs):,.0f} HIL steps/s, "
                      f"{med(r0):.2f} x of the bare UDP echo ({min(r0):.2f} to {max(r0):.2f}); "
                      f"the spin makes the lockstep {med(gain):.2f} x faster ({min(gain):.2f} "
                      f"to {max(gain):.2f})")
            dpos = fls[0].check_truth()
            print(f"    determinism: truth log vs in-process fly_paper('rbf', 'strong', 0): max "
                  f"|position difference| {dpos:.3g} m ({'ok' if dpos < 1e-5 else 'FAIL'} < 1e-5)")
            cpus = [f.cpu_us_per_step() for f in fls if f.cpu_us_per_step() is not None]
            syss = [f.sys_us_per_step() for f in fls if f.sys_us_per_step() is not None]
            if cpus:
                print(f"    CPU time per HIL step (medians; the load-independent figure): "
                      f"qball-sitl {med(c[0] for c in cpus):.0f} us (system "
                      f"{med(c[0] for c in syss):.0f}), qball-autopilot "
                      f"{med(c[1] for c in cpus):.0f} us (system {med(c[1] for c in syss):.0f}); "
                      f"both together {med(c[0] + c[1] for c in cpus):.0f} us against "
                      f"{1e6 / sps:.0f} us of wall time per step (a ping-pong: each waits "
                      f"while the other computes)")
            print(f"    peak RSS (max over repeats): qball-sitl "
                  f"{_mb(max(f.sitl_peak_kb or 0 for f in fls))}, qball-autopilot "
                  f"{_mb(max(f.ap_peak_kb or 0 for f in fls))}")

        if args.latency_s > 0:
            fl = Flight(repo, "1", args.latency_s, work, "speed1").run()
            d = fl.latency
            print(f"(c) --speed 1, {fl.sim_s:g} s (x{fl.sim_s / fl.wall_s:.3f} real time): "
                  f"sensor-to-actuator latency (HIL_SENSOR sent -> its HIL_ACTUATOR_CONTROLS "
                  f"received, in the SITL) n={d.get('n', '-')}: p50 {_lat(d, 'p50')} us, "
                  f"p90 {_lat(d, 'p90')} us, p99 {_lat(d, 'p99')} us, p99.9 "
                  f"{_lat(d, 'p99.9')} us, max {_lat(d, 'max')} us; resends {fl.resends}; "
                  f"peak RSS sitl {_mb(fl.sitl_peak_kb)}, autopilot {_mb(fl.ap_peak_kb)}")

        if args.memory_s > 0:
            every = max(1.0, min(10.0, args.memory_s / 30.0))
            fl = Flight(repo, "1", args.memory_s, work, "memory", sample_every_s=every).run()
            s = [x for x in fl.samples if x[1] is not None and x[2] is not None]
            print(f"(d) memory over a --speed 1 flight of {args.memory_s:g} s "
                  f"(VmRSS every {every:g} s, {len(s)} samples):")
            step = max(1, len(s) // 10)
            for t, a, b in s[::step] + ([s[-1]] if s and (len(s) - 1) % step else []):
                print(f"    t = {t:6.0f} s   qball-sitl {_mb(a)}   qball-autopilot {_mb(b)}")
            settle = min(60.0, 0.25 * args.memory_s)
            late = [x for x in s if x[0] >= settle]
            if len(late) >= 2:
                span_min = (late[-1][0] - late[0][0]) / 60.0
                for name, k, peak in (("qball-sitl", 1, fl.sitl_peak_kb),
                                      ("qball-autopilot", 2, fl.ap_peak_kb)):
                    growth = (late[-1][k] - late[0][k]) / 1024.0
                    slope = growth / span_min if span_min > 0 else 0.0
                    line = (f"    {name}: peak RSS {_mb(peak)}; {growth:+.1f} MB from "
                            f"t = {late[0][0]:.0f} s to {late[-1][0]:.0f} s "
                            f"({slope:+.2f} MB/min)")
                    if args.memory_s < TEN_MINUTES_S:
                        line += (f"; extrapolated to 10 minutes: "
                                 f"{growth + slope * (TEN_MINUTES_S - args.memory_s) / 60.0:+.1f}"
                                 f" MB (a {args.memory_s:g} s flight, not 10 minutes)")
                    print(line)
            d = fl.latency
            print(f"    latency over that flight n={d.get('n', '-')}: p50 {_lat(d, 'p50')} us, "
                  f"p99 {_lat(d, 'p99')} us, p99.9 {_lat(d, 'p99.9')} us, max "
                  f"{_lat(d, 'max')} us; resends {fl.resends}; the autopilot "
                  f"{'was still running' if fl.ap_alive else 'had exited'} at the end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
