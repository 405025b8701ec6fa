"""The fuzz campaign (:func:`run_campaign`, :class:`CampaignOptions`): the paper flight through
``qball-sitl`` and ``qball-autopilot`` in lockstep while every endpoint is fuzzed
(:data:`STREAMS`), the processes' exit counters, exit codes and tracebacks collected, and the
flight compared with the same flight flown in-process.
"""
from __future__ import annotations

import math
import re
import socket
import struct
import sys
import time
from dataclasses import dataclass, field
from typing import Iterable

import numpy as np

from qball_common import shipped
from qball_common.controllers import DEFAULT_CONTROLLER
from qball_common.net import free_udp_ports
from qball_common.proctree import ChildProcess
from qball_faults.fuzz.corpora import EndpointProfile, endpoint_profile
from qball_faults.fuzz.generator import FuzzSet, generate
from qball_faults.fuzz.senders import Blaster, HilTap, kernel_udp_stats
from qball_faults.fuzz.frames import _SIGNED, _V2

__all__ = ["STREAMS", "CampaignOptions", "CampaignResult", "format_result", "run_campaign",
           "stream_profile"]


# --- the campaign: every endpoint fuzzed during the paper flight ---------------------------------

#: the streams of a campaign (what is sent where):
#:
#: * ``sitl-hil``: to the SITL's HIL port from other addresses than its autopilot's
#: * ``sitl-hil-peer``: to the SITL's HIL port from its autopilot's address (through the tap)
#: * ``sitl-sim``: to the SITL's sim-control port
#: * ``autopilot-gcs``: to the autopilot's GCS link
#: * ``autopilot-hil``: to the autopilot's HIL client from its SITL's address (through the tap)
#: * ``autopilot-hil-foreign``: to the autopilot's HIL client port from other addresses
STREAMS = ("sitl-hil", "sitl-hil-peer", "sitl-sim", "autopilot-gcs", "autopilot-hil",
           "autopilot-hil-foreign")
#: stream -> (endpoint profile, from_peer, keep_all). The foreign stream to the autopilot's
#: HIL client keeps everything, CRC-valid sensor frames included: the client must receive
#: nothing from addresses other than its SITL's (its socket is connected to the SITL).
_STREAM_PROFILE = {"sitl-hil": ("sitl-hil", False, False),
                   "sitl-hil-peer": ("sitl-hil", True, False),
                   "sitl-sim": ("sitl-sim", False, False),
                   "autopilot-gcs": ("autopilot-gcs", False, False),
                   "autopilot-hil": ("autopilot-hil", False, False),
                   "autopilot-hil-foreign": ("autopilot-hil", False, True)}


def stream_profile(stream: str, signed: bool = False, avoid: Iterable[str] = ()) -> EndpointProfile:
    """The profile a campaign generates ``stream``'s datagrams with."""
    ep, peer, keep = _STREAM_PROFILE[stream]
    return endpoint_profile(ep, 1, signed=signed, from_peer=peer, avoid=avoid, keep_all=keep)
_REPO_ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]


@dataclass
class CampaignOptions:
    """One fuzz campaign: the paper flight (``--experiment paper``, strong wind, lockstep at
    ``speed``) with ``count`` datagrams into each stream, spread over sim time
    [``fuzz_from_s``, ``fuzz_until_s``] of the flight."""
    workdir: object  # a directory for logs, the truth log, the key
    count: int = 100_000
    seed: int = 0
    flight_seed: int = 0
    speed: float = 1.0
    signed: bool = False  # MAVLink 2 signing on the GCS link and the sim-control endpoint
    controller: str = DEFAULT_CONTROLLER
    stop_at_s: float = 35.0
    fuzz_from_s: float = 0.5
    fuzz_until_s: float = 30.0
    max_rate_hz: float = 20_000.0  # per stream
    counts: dict = field(default_factory=dict)  # stream -> datagrams, instead of ``count``
    sources: int = 2  # source sockets per directly sent stream (each one a telemetry peer)
    #: backpressure (Linux): a stream sends only what fits in this much of its receiver's kernel
    #: queue (the autopilot's HIL client has the default 208 KB receive buffer; a 64 KB
    #: datagram takes 128 KB of it)
    queue_limit_bytes: int = 160_000
    streams: tuple = STREAMS
    avoid: dict = field(default_factory=dict)  # stream -> message names kept out of it
    startup_timeout_s: float = 90.0  # wall; a first start compiles the numba kernels
    flight_timeout_s: float | None = None  # wall; default 4 x the paced flight + 60 s
    reference: bool = True  # fly the same flight in-process and compare
    workers: int = 2  # processes generating the sets (while the SITL starts)
    repo: object = _REPO_ROOT
    python: str = sys.executable


@dataclass
class CampaignResult:
    options: CampaignOptions
    sets: dict = field(default_factory=dict)  # stream -> FuzzSet.summary()
    fuzz_sets: dict = field(default_factory=dict, repr=False)  # stream -> FuzzSet
    sent: dict = field(default_factory=dict)
    send_errors: dict = field(default_factory=dict)
    rates_hz: dict = field(default_factory=dict)
    kernel: dict = field(default_factory=dict)  # stream -> target socket's rx_queue/drops
    sitl_counters: dict | None = None  # {"hil": {...}, "sim": {...}} from its exit log line
    sitl_signing: dict | None = None
    sitl_steps: int | None = None
    autopilot_counters: dict | None = None  # {"gcs": {...}, "hil": {...}}
    autopilot_signing: dict | None = None
    autopilot_steps: int | None = None
    sys_status_errors_comm_max: int = -1
    sitl_exit: int | None = None
    autopilot_exit: int | None = None
    autopilot_alive_after_flight: bool = False
    tracebacks: dict = field(default_factory=dict)  # process -> count
    error_lines: dict = field(default_factory=dict)  # process -> [lines]
    hil_link_lost: int = 0  # "HIL link lost" warnings of the SITL
    hil_link_restored: int = 0  # and its "HIL link restored" notes
    hil_latency: str = ""  # the SITL's latency percentiles (frame sent -> answer received)
    hil_latency_max_s: float = math.nan
    autopilot_addr_logged: tuple | None = None  # from the SITL's "starting the HIL stream"
    tap: dict = field(default_factory=dict)
    replies: int = 0
    reply_bytes: int = 0
    fuzz_done_sim_s: float | None = None
    held: int = 0  # stream-rounds held back by backpressure
    flight_finished: bool = False
    timed_out: str = ""  # a wait ran out (start-up, the flight)
    aborted: str = ""  # a process exited during the flight
    truth_rows: int = 0
    metrics: dict = field(default_factory=dict)
    ref_metrics: dict = field(default_factory=dict)
    max_pos_diff_m: float = math.nan
    worst_metric_rel: float = math.nan  # relative; lengths relative to at least 0.1 m
    wall_s: dict = field(default_factory=dict)
    cpu_s: dict = field(default_factory=dict)  # this process; its children (generator
    # workers, qball-sitl, qball-autopilot), user + system
    logs: dict = field(default_factory=dict)  # process -> path
    log_bytes: dict = field(default_factory=dict)

    @property
    def crashed(self) -> list:
        """The processes that left a traceback or exited with a code other than 0."""
        exits = {"sitl": self.sitl_exit, "autopilot": self.autopilot_exit}
        return [k for k in ("sitl", "autopilot")
                if self.tracebacks.get(k, 0) or exits[k] not in (0,)]

    @property
    def received(self) -> dict:
        """Datagrams of each stream that the kernel delivered to the endpoint's socket (sent
        minus the socket's receive-buffer drops; the foreign stream to the autopilot's HIL
        client is never delivered)."""
        out = {}
        for k, n in self.sent.items():
            if k == "autopilot-hil-foreign":
                out[k] = 0
                continue
            out[k] = n - self.kernel.get(k, {}).get("drops", 0)
        return out


def _kv(text: str) -> dict:
    return {k: int(v) for k, v in re.findall(r"(\w+)=(-?\d+)\b", text)}


class _Child(ChildProcess):
    """A stack process of a fuzz campaign (started at once, unbuffered output in its log)."""

    def __init__(self, name: str, argv: list, log_path, cwd):
        super().__init__(name, argv, log_path, env={"PYTHONUNBUFFERED": "1"}, cwd=cwd)
        self.start()

    def text(self) -> str:
        try:
            return open(self.log_path, encoding="utf-8", errors="replace").read()
        except OSError:
            return ""

    def wait_log(self, pattern: str, timeout_s: float, tick=None):
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        for _ in range(int(timeout_s / 0.01) + 2):
            m = rx.search(self.text())
            if m:
                return m
            if not self.alive() or time.monotonic() > deadline:
                return None
            if tick is not None:
                tick()
            else:
                time.sleep(0.01)
        return None

    def stop(self, timeout_s: float = 10.0) -> int | None:
        return super().stop(timeout_s)


class _Telemetry:
    """The ground station's port: drains the autopilot's telemetry, keeps SYS_STATUS.errors_comm
    (the GCS link's count of bad datagrams, saturating at 65535)."""

    def __init__(self, port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setblocking(False)
        self.errors_comm_max = -1
        self.n = 0

    def drain(self, max_datagrams: int = 500) -> None:
        for _ in range(max_datagrams):
            try:
                data = self.sock.recv(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue
            self.n += 1
            i, n = 0, len(data)
            for _k in range(64):  # SYS_STATUS (id 1) by its layout; no decoding of the rest
                if n - i < 12 or data[i] != _V2:
                    break
                ln = data[i + 1]
                if data[i + 7] == 1 and data[i + 8] == 0 and data[i + 9] == 0:
                    p = data[i + 10:i + 10 + ln].ljust(31, b"\x00")
                    errors_comm = struct.unpack_from("<H", p, 20)[0]
                    self.errors_comm_max = max(self.errors_comm_max, errors_comm)
                i += 12 + ln + (13 if data[i + 2] & _SIGNED else 0)

    def close(self) -> None:
        self.sock.close()


def _generate_one(args) -> FuzzSet:
    name, signed, avoid, count, seed = args
    return generate(count, seed, stream_profile(name, signed, avoid))


def _generate_sets(opts: CampaignOptions, cache: dict | None) -> dict:
    """Every stream's set (from ``cache`` when it has it), in ``opts.workers`` processes."""
    jobs, out = {}, {}
    for k, name in enumerate(STREAMS):
        if name not in opts.streams:
            continue
        avoid = tuple(sorted(opts.avoid.get(name, ())))
        signed = stream_profile(name, opts.signed, avoid).signed
        count = opts.counts.get(name, opts.count)
        key = (name, count, opts.seed, signed, avoid)
        if cache is not None and key in cache:
            out[name] = cache[key]
        else:
            jobs[name] = (key, (name, signed, avoid, count, opts.seed * 101 + k))
    if jobs:
        import multiprocessing as mp
        workers = min(opts.workers, len(jobs))
        if workers > 1 and "fork" in mp.get_all_start_methods():
            with mp.get_context("fork").Pool(workers) as pool:
                made = pool.map(_generate_one, [a for _k, a in jobs.values()], chunksize=1)
        else:
            made = [_generate_one(a) for _k, a in jobs.values()]
        for (name, (key, _a)), fs in zip(jobs.items(), made):
            out[name] = fs
            if cache is not None:
                cache[key] = fs
    return out


class _Stop(Exception):
    """The campaign cannot go on (the reason is in the result)."""


def _cpu_s() -> dict:
    """User + system CPU seconds of this process and of its reaped children (POSIX)."""
    try:
        import resource
    except ImportError:  # pragma: no cover - not POSIX
        return {}
    out = {}
    for k, who in (("campaign", resource.RUSAGE_SELF), ("children", resource.RUSAGE_CHILDREN)):
        ru = resource.getrusage(who)
        out[k] = ru.ru_utime + ru.ru_stime
    return out


def run_campaign(opts: CampaignOptions, progress=None, cache: dict | None = None
                 ) -> CampaignResult:
    """Fly the paper scenario through qball-sitl and qball-autopilot (``--experiment paper``,
    ``--stop-at``) while fuzzing every stream of ``opts.streams``; stop both processes and
    collect what they counted (their exit log lines), the kernel's drops, exit codes,
    tracebacks, and the flight's errors against the same flight flown in-process. Every wait
    is bounded; both processes are killed on the way out whatever happens. ``cache``: a dict
    that keeps generated sets for later campaigns with the same streams, count and seed."""
    from pathlib import Path
    say = progress or (lambda text: None)
    res = CampaignResult(opts)
    t_start = time.monotonic()
    cpu0 = _cpu_s()
    work = Path(opts.workdir)
    work.mkdir(parents=True, exist_ok=True)
    repo = Path(opts.repo)
    unknown = set(opts.streams) - set(STREAMS)
    if unknown:
        raise ValueError(f"unknown streams {sorted(unknown)}; known: {', '.join(STREAMS)}")
    speed_arg = "max" if math.isinf(opts.speed) else f"{opts.speed:g}"
    flight_wall = (opts.stop_at_s / opts.speed) if math.isfinite(opts.speed) else opts.stop_at_s
    flight_timeout = opts.flight_timeout_s or 4.0 * flight_wall + 60.0
    hil_port, sim_port, gcs_port, out_port = free_udp_ports(4)
    truth = work / "truth.bin"
    if truth.exists():
        truth.unlink()
    key_args: list[str] = []
    if opts.signed:
        from qball_common.signing import write_key_file
        key = work / "signing.key"
        if key.exists():
            key.unlink()
        write_key_file(key)
        key_args = ["--signing-key", str(key)]
    sitl_argv = [opts.python, "-m", "sitl.cli", "--config",
                 str(shipped.find("configs", "paper_strong")), "--speed", speed_arg,
                 "--stop-at", f"{opts.stop_at_s:g}", "--truth-log", str(truth),
                 "--seed", str(opts.flight_seed), "--hil-port", str(hil_port),
                 "--sim-port", str(sim_port), *key_args]
    tele = _Telemetry(out_port)
    tap = HilTap(("127.0.0.1", hil_port))
    children: list[_Child] = []
    blaster: Blaster | None = None
    snapshots: dict[int, dict] = {}
    try:
        sitl = _Child("qball-sitl", sitl_argv, work / "sitl.log", repo)
        children.append(sitl)
        res.logs["sitl"] = str(sitl.log_path)
        # the datagrams, while the simulator starts (it waits for its autopilot)
        t0 = time.monotonic()
        sets = _generate_sets(opts, cache)
        for name in opts.streams:
            res.sets[name] = sets[name].summary()
            say(f"generated {name}: {res.sets[name]}")
        res.fuzz_sets = sets
        res.wall_s["generate"] = time.monotonic() - t0
        if sitl.wait_log(r"HIL link on ", opts.startup_timeout_s) is None:
            res.timed_out = "the SITL did not start"
            raise _Stop
        ap_argv = [opts.python, "-m", "autopilot.cli", "--experiment", "paper", "--controller",
                   opts.controller, "--speed", speed_arg,
                   "--sitl", "%s:%d" % tap.listen_address, "--gcs-port", str(gcs_port),
                   "--out", f"127.0.0.1:{out_port}", *key_args]
        ap = _Child("qball-autopilot", ap_argv, work / "autopilot.log", repo)
        children.append(ap)
        res.logs["autopilot"] = str(ap.log_path)
        t0 = time.monotonic()
        deadline = t0 + opts.startup_timeout_s
        for _ in range(10_000_000):
            tap.service(0.005)
            tele.drain()
            if tap.client is not None and tap.sim_time_s > 0.0:
                break
            if not (ap.alive() and sitl.alive()) or time.monotonic() > deadline:
                res.timed_out = "the HIL stream did not start"
                raise _Stop
        res.wall_s["startup"] = time.monotonic() - t0 + res.wall_s["generate"]
        m = sitl.wait_log(r"autopilot \(system \d+\) at ([\d.]+):(\d+): starting the HIL stream",
                          5.0, tick=lambda: tap.service(0.005))
        if m:
            res.autopilot_addr_logged = (m.group(1), int(m.group(2)))
        client = tap.client
        targets = {"sitl-hil": (("127.0.0.1", hil_port),),
                   "sitl-hil-peer": (("127.0.0.1", hil_port), [tap.sitl_side]),
                   "sitl-sim": (("127.0.0.1", sim_port),),
                   "autopilot-gcs": (("127.0.0.1", gcs_port),),
                   "autopilot-hil": (client, [tap.autopilot_side]),
                   "autopilot-hil-foreign": (client,)}
        target_port = {"sitl-hil": hil_port, "sitl-hil-peer": hil_port, "sitl-sim": sim_port,
                       "autopilot-gcs": gcs_port, "autopilot-hil": client[1],
                       "autopilot-hil-foreign": client[1]}
        blaster = Blaster({n: (sets[n].datagrams, *targets[n]) for n in opts.streams},
                          max_rate_hz=opts.max_rate_hz, sources=opts.sources)
        say(f"flying; fuzzing {', '.join(opts.streams)} from sim t = {opts.fuzz_from_s:g} s "
            f"to {opts.fuzz_until_s:g} s")
        t0 = time.monotonic()
        deadline = t0 + flight_timeout
        next_snap = next_q = 0.0
        room: dict = {}
        ports = sorted(set(target_port.values()))
        queued = {n: target_port[n] for n in opts.streams if n != "autopilot-hil-foreign"}
        sharing = {port: sum(1 for p in queued.values() if p == port) for port in ports}
        span = max(1e-9, opts.fuzz_until_s - opts.fuzz_from_s)
        last_say = 0.0
        for _ in range(100_000_000):
            now = time.monotonic()
            if not sitl.alive():
                break
            if not ap.alive():
                res.aborted = (f"qball-autopilot exited (code {ap.proc.returncode}) during "
                               f"the flight at sim t = {tap.sim_time_s:.2f} s")
                break
            if now > deadline:
                res.timed_out = (f"the flight did not finish within {flight_timeout:.0f} s "
                                 f"(sim t = {tap.sim_time_s:.2f} s)")
                break
            tap.service(0.001)
            frac = (tap.sim_time_s - opts.fuzz_from_s) / span
            if frac > 0.0 and not blaster.done:
                # backpressure: never overrun a receiver's socket buffer (its free room split
                # among the streams that share it, looked up every 5 ms and used up by the
                # bursts in between)
                if now >= next_q:
                    next_q = now + 0.005
                    q = kernel_udp_stats(queued.values())
                    room = {n: (opts.queue_limit_bytes - q.get(port, {}).get("rx_queue", 0))
                            // sharing[port] for n, port in queued.items()}
                    res.held += sum(1 for v in room.values() if v <= 0)
                blaster.pump(frac, budget_s=0.002, room=room)
                tap.service(0.0)
                if blaster.done:
                    res.fuzz_done_sim_s = tap.sim_time_s
            blaster.drain(200)
            tele.drain()
            if now >= next_snap:
                next_snap = now + 0.25
                for port, st in kernel_udp_stats(ports).items():
                    snapshots[port] = st
            if now - last_say > 5.0:
                last_say = now
                say(f"sim t = {tap.sim_time_s:6.2f} s, sent {sum(blaster.sent().values())}")
        res.wall_s["flight"] = time.monotonic() - t0
        # the flight's end: the simulator stopped at --stop-at; the autopilot must outlive it
        if not (res.timed_out or res.aborted):
            try:
                res.sitl_exit = sitl.proc.wait(10.0)
            except Exception:  # noqa: BLE001 - subprocess.TimeoutExpired
                res.sitl_exit = None
        for _ in range(20):
            tap.service(0.005)
            tele.drain()
            for port, st in kernel_udp_stats(ports).items():
                snapshots[port] = st
        res.autopilot_alive_after_flight = ap.alive()
        res.autopilot_exit = ap.stop(10.0)
        if res.sitl_exit is None:
            res.sitl_exit = sitl.stop(10.0)
        res.flight_finished = res.sitl_exit == 0 and not (res.timed_out or res.aborted)
        res.sent = blaster.sent()
        res.send_errors = blaster.errors()
        res.rates_hz = {k: round(v, 1) for k, v in blaster.rates().items()}
        res.replies, res.reply_bytes = blaster.replies, blaster.reply_bytes
        res.kernel = {n: snapshots.get(target_port[n], {}) for n in opts.streams
                      if n != "autopilot-hil-foreign"}
        res.tap = dict(tap.counters)
        res.sys_status_errors_comm_max = tele.errors_comm_max
    except _Stop:
        pass
    finally:
        if blaster is not None:
            blaster.close()
        for c in reversed(children):
            c.kill()
        tap.close()
        tele.close()
    _collect_logs(res, children)
    cpu1 = _cpu_s()
    res.cpu_s = {k: round(cpu1[k] - cpu0[k], 1) for k in cpu0}
    res.wall_s["processes"] = time.monotonic() - t_start
    if truth.exists() and opts.reference:
        t0 = time.monotonic()
        _compare_flight(res, truth)
        res.wall_s["reference"] = time.monotonic() - t0
    res.wall_s["total"] = time.monotonic() - t_start
    return res


def _collect_logs(res: CampaignResult, children) -> None:
    for c in children:
        who = "sitl" if c.name == "qball-sitl" else "autopilot"
        text = c.text()
        res.log_bytes[who] = len(text.encode("utf-8", errors="replace"))
        res.tracebacks[who] = text.count("Traceback (most recent call last)")
        res.error_lines[who] = [ln for ln in text.splitlines()
                                if re.search(r"\b(ERROR|CRITICAL)\b", ln)][:20]
        if who == "sitl":
            m = re.search(r"stopped after (\d+) HIL steps \(t = [\d.]+ s\); HIL link (.*?); "
                          r"sim-control (.*)$", text, re.M)
            if m:
                res.sitl_steps = int(m.group(1))
                res.sitl_counters = {"hil": _kv(m.group(2)), "sim": _kv(m.group(3))}
            m = re.search(r"sim-control signing: (.*)$", text, re.M)
            res.sitl_signing = _kv(m.group(1)) if m else None
            res.hil_link_lost = text.count("HIL link lost")
            res.hil_link_restored = text.count("HIL link restored")
            m = re.search(r"HIL latency \(.*?\): (.*)$", text, re.M)
            res.hil_latency = m.group(1) if m else ""
            m = re.search(r"\bmax=(\d+)us", res.hil_latency)
            res.hil_latency_max_s = int(m.group(1)) * 1e-6 if m else math.nan
        else:
            m = re.search(r"stopped (?:after (\d+) control steps \(t = [-\d.]+ s\)|before the "
                          r"first control step \([^)]*\)); GCS link (.*?); HIL link (.*)$",
                          text, re.M)
            if m:
                res.autopilot_steps = int(m.group(1)) if m.group(1) is not None else 0
                res.autopilot_counters = {"gcs": _kv(m.group(2)), "hil": _kv(m.group(3))}
            m = re.search(r"GCS link signing: (.*)$", text, re.M)
            res.autopilot_signing = _kv(m.group(1)) if m else None


def _compare_flight(res: CampaignResult, truth) -> None:
    from qball_common.truthlog import read_truth_log
    from qball_flights.inprocess_api import flight_metrics, fly_paper, paper_reference_array
    wire = read_truth_log(truth)
    res.truth_rows = len(wire.t_s)
    res.metrics = flight_metrics(wire, paper_reference_array(wire.t_s, 0.0))
    ref = fly_paper(res.options.controller, "strong", res.options.flight_seed,
                    duration_s=res.options.stop_at_s)
    res.ref_metrics = ref.metrics
    if len(ref.log.t_s) == len(wire.t_s) and np.array_equal(ref.log.t_s, wire.t_s):
        res.max_pos_diff_m = float(np.max(np.abs(wire.pos_enu_m - ref.log.pos_enu_m)))
    worst = 0.0
    for k, a in ref.metrics.items():
        b = res.metrics.get(k)
        if b is None or isinstance(a, bool) or not a:
            continue
        # a length relative to at least 0.1 m: a maximum of |error| follows the wire's float32
        # rounding of one sample (~1e-8 m), a large share of a 1 cm maximum
        scale = max(abs(a), 0.1) if k.endswith("_m") else abs(a)
        worst = max(worst, abs(a - b) / scale)
    res.worst_metric_rel = worst


def format_result(res: CampaignResult) -> str:
    """The campaign's figures as text lines."""
    o = res.options
    lines = [f"campaign: {o.count} datagrams per stream ({o.counts or 'all'}), seed {o.seed}, "
             f"flight seed "
             f"{o.flight_seed}, speed {o.speed:g}, signing {'on' if o.signed else 'off'}",
             "wall s: " + ", ".join(f"{k} {v:.1f}" for k, v in res.wall_s.items())
             + "; cpu s: " + ", ".join(f"{k} {v:.1f}" for k, v in res.cpu_s.items())]
    rec = res.received
    for n in o.streams:
        s = res.sets.get(n, {})
        lines.append(f"  {n:22s} sent {res.sent.get(n, 0):7d} (errors {res.send_errors.get(n, 0)}) "
                     f"at {res.rates_hz.get(n, 0):7.0f}/s, kernel drops "
                     f"{res.kernel.get(n, {}).get('drops', '-')}, delivered {rec.get(n, 0)}; "
                     f"set: {s.get('bytes', 0)} bytes, oversized {s.get('oversized', 0)}, "
                     f"bad start {s.get('bad_start', 0)}, repaired {s.get('repaired', 0)}")
    lines.append(f"fuzz finished at sim t = {res.fuzz_done_sim_s}; held back {res.held} stream-"
                 f"rounds for full receive queues; tap {res.tap}; replies "
                 f"to the fuzzer {res.replies} datagrams / {res.reply_bytes} bytes")
    lines.append(f"qball-sitl: exit {res.sitl_exit}, {res.sitl_steps} HIL steps, tracebacks "
                 f"{res.tracebacks.get('sitl')}, error lines {len(res.error_lines.get('sitl', []))}"
                 f", 'HIL link lost' {res.hil_link_lost} / restored {res.hil_link_restored}, log "
                 f"{res.log_bytes.get('sitl')} bytes")
    if res.sitl_counters:
        for k, v in res.sitl_counters.items():
            lines.append(f"  {k}: " + " ".join(f"{a}={b}" for a, b in v.items()))
    if res.sitl_signing:
        lines.append("  sim-control signing: " + " ".join(f"{a}={b}" for a, b in
                                                       res.sitl_signing.items()))
    lines.append(f"  HIL latency: {res.hil_latency}")
    lines.append(f"qball-autopilot: exit {res.autopilot_exit} (alive after the flight: "
                 f"{res.autopilot_alive_after_flight}), {res.autopilot_steps} control steps, "
                 f"tracebacks {res.tracebacks.get('autopilot')}, error lines "
                 f"{len(res.error_lines.get('autopilot', []))}, log "
                 f"{res.log_bytes.get('autopilot')} bytes, SYS_STATUS.errors_comm max "
                 f"{res.sys_status_errors_comm_max}")
    if res.autopilot_counters:
        for k, v in res.autopilot_counters.items():
            lines.append(f"  {k}: " + " ".join(f"{a}={b}" for a, b in v.items()))
    if res.autopilot_signing:
        lines.append("  GCS link signing: " + " ".join(f"{a}={b}" for a, b in
                                                     res.autopilot_signing.items()))
    for who, errs in res.error_lines.items():
        for ln in errs[:5]:
            lines.append(f"  {who} ERROR: {ln[:200]}")
    if res.timed_out:
        lines.append(f"TIMEOUT: {res.timed_out}")
    if res.aborted:
        lines.append(f"ABORTED: {res.aborted}")
    if res.metrics:
        keys = [k for k in res.ref_metrics if k.startswith("mean_abs_err_") and "5_35" in k]
        lines.append(f"flight: {res.truth_rows} truth rows, max |position - reference| "
                     f"{res.max_pos_diff_m:.3g} m, worst relative metric difference "
                     f"{res.worst_metric_rel:.3g}")
        for k in keys:
            a, b = res.ref_metrics[k], res.metrics.get(k, math.nan)
            lines.append(f"  {k}: fuzzed {b:.6f} m, reference {a:.6f} m "
                         f"({(b - a) / a * 100:+.4f} %)")
    return "\n".join(lines)
