"""Campaign throughput on Dask, memory over a long campaign, and the cost of the zenoh bus.

Sections (all by default; or name them):

``ceiling``   bare ``fly_paper`` loops, in 1 and in 2 processes at once, no Dask: the most
              flights/minute this machine can fly (the yardstick for the campaign numbers).
``campaign``  ``qball-campaign run --grid paper --seeds N`` on its embedded local cluster with
              ``--workers 1`` and ``2`` (fresh database each): flights/minute steady (from 10 %
              to 90 % of the flights) and end to end (command start to finish,
              cluster and flight-process start-up included), and the steady figure as a
              fraction of the ceiling (when ``ceiling`` ran first); the CPU time of the whole
              process tree per flight, over the whole command and steady (10-90 %), against
              the bare flights' (the load-proof form of the same ratio).
``paper``     the paper's comparison, 600 flights (100 seeds per cell), local cluster of 2
              workers: wall time of the whole command.
``memory``    a long campaign (``--memory-jobs``, default 10,000) on a local cluster of 2
              workers: resident memory of the client (with the in-process scheduler and
              workers) and of each flight process, sampled every 2 s, printed at 0-100 %
              progress (flat = results stream to SQLite, few tasks queued).
``lockstep``  the real lockstep: ``sitl.bridge.SitlBridge`` and ``autopilot.app.Autopilot`` as
              two processes over the MAVLink HIL link (unpaced, the paper's 35 s flight),
              without and with both buses attached (truth and controller internals at 100 Hz
              of sim time, a router and a subscriber): real-time factor and its change.
``bus``       the in-process loop of one vehicle (estimator + cascade + 4 physics steps per
              250 Hz step, unpaced, in-process: the fastest loop there is, so the worst case)
              without a bus, with SimBus + AutopilotBus publishing truth and controller
              internals at 100 Hz of sim time to a router with a subscriber process, and with
              the router absent: real-time factor and overhead (of ``--repeat``
              alternating trials; the least disturbed run of each).

    python benchmarks/bench_campaign.py [ceiling|campaign|paper|memory|bus|lockstep ...]
           [--seeds 50] [--memory-jobs 10000] [--memory-duration 35] [--repeat 7]

This machine class is noisy (2 cores, shared): each section prints the load average next to
its figures.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import socket
import sqlite3
import statistics
import shutil
import sys
import tempfile
import textwrap
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from qball_common import cliargs as ca  # noqa: E402
from qball_common.proctree import ChildProcess, children  # noqa: E402


def _load() -> str:
    try:
        return "load %.2f %.2f %.2f" % os.getloadavg()
    except OSError:
        return "load ?"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --- ceiling ------------------------------------------------------------------------------------

def _bare_loop(n: int, offset: int, out) -> None:
    from qball_flights.inprocess import fly_paper

    fly_paper("rbf", "weak", 0, duration_s=0.2)
    t0, c0 = time.perf_counter(), time.process_time()
    for k in range(n):
        fly_paper(("bks", "adp", "rbf")[k % 3], ("weak", "strong")[k % 2], offset + k)
    out.put((time.perf_counter() - t0, time.process_time() - c0))


def bench_ceiling(n: int) -> dict:
    ctx = mp.get_context("spawn")
    res = {}
    for procs in (1, 2):
        q = ctx.Queue()
        ps = [ctx.Process(target=_bare_loop, args=(n, 1000 * i, q)) for i in range(procs)]
        for p in ps:
            p.start()
        got = [q.get(timeout=1800) for _ in ps]
        for p in ps:
            p.join(60)
        walls = [w for w, _ in got]
        fpm = 60.0 * n * procs / max(walls)
        res[procs] = fpm
        res[f"cpu_s_per_flight_{procs}"] = sum(c for _, c in got) / (n * procs)
        print(f"ceiling: {procs} process(es) x {n} bare fly_paper flights: "
              f"{fpm:7.0f} flights/min ({max(walls) / n:.3f} s per flight per process; "
              f"{res[f'cpu_s_per_flight_{procs}']:.3f} CPU s per flight); {_load()}")
    return res


# --- campaigns ----------------------------------------------------------------------------------

def run_campaign(tmp: Path, tag: str, workers: int, *args: str, timeout_s: float = 3600.0,
                 sampler=None) -> dict:
    """``qball-campaign run`` on its embedded local cluster with ``workers`` workers (fresh
    database); its summary's ``run`` entry plus the wall time of the whole command."""
    db, out = tmp / f"{tag}.sqlite", tmp / f"out-{tag}"
    argv = [sys.executable, "-m", "qball_experiments.campaign", "run", "--db", str(db),
            "--out", str(out), "--workers", str(workers), "--quiet", "--no-plots", "--name", tag,
            *args]
    t0 = time.monotonic()
    cpu: dict[int, float] = {}
    p = _child(tag, argv, tmp / f"{tag}.log")
    try:
        if sampler is not None:
            sampler(p, db, cpu)
        else:
            while p.alive() and time.monotonic() - t0 < timeout_s:
                _sample_cpu(p.pid, cpu)
                time.sleep(0.25)
        rc = p.wait(timeout_s)
    finally:
        p.kill()
    wall = time.monotonic() - t0
    if rc != 0:
        tail = (tmp / f"{tag}.log").read_text()[-2000:]
        raise RuntimeError(f"campaign {tag} failed ({rc}): {tail}")
    run = json.loads((out / "summary.json").read_text())["run"]
    run["command_wall_s"] = wall
    run["cpu_s_tree"] = sum(cpu.values())
    return run


def _cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of one process so far (``/proc/PID/stat``)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def _sample_cpu(root: int, cpu: dict[int, float]) -> None:
    """The latest CPU time of ``root`` and each of its descendants (a process's last quarter
    second before it exits is missed: a small undercount)."""
    for pid in [root, *_descendants(root)]:
        c = _cpu_s(pid)
        if c is not None:
            cpu[pid] = max(c, cpu.get(pid, 0.0))


def _done_flights(db: Path) -> int:
    """Result rows in the campaign database so far (0 before it exists)."""
    try:
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5.0)
        try:
            return int(con.execute("SELECT COUNT(*) FROM results").fetchone()[0] or 0)
        finally:
            con.close()
    except sqlite3.Error:
        return 0


def _steady_cpu_s_per_flight(samples: list[tuple[int, float]], total: int) -> float | None:
    """CPU seconds of the whole process tree per flight from 10 % to 90 % of the flights
    (``samples``: (flights done, tree CPU s) over time): the campaign's cost per flight without
    its start-up and report, on a shared machine a steadier figure than flights per minute
    (the CPU a flight takes does not count the waits for a core)."""
    lo = next(((d, c) for d, c in samples if d >= 0.1 * total), None)
    hi = next(((d, c) for d, c in reversed(samples) if d <= 0.9 * total), None)
    if lo is None or hi is None or hi[0] <= lo[0]:
        return None
    return (hi[1] - lo[1]) / (hi[0] - lo[0])


def bench_campaign(tmp: Path, seeds: int, ceiling: dict) -> dict:
    res = {}
    for workers in (1, 2):
        samples: list[tuple[int, float]] = []

        def sampler(p: ChildProcess, db: Path, cpu: dict) -> None:
            while p.alive():
                _sample_cpu(p.pid, cpu)
                samples.append((_done_flights(db), sum(cpu.values())))
                time.sleep(0.25)

        run = run_campaign(tmp, f"w{workers}", workers, "--grid", "paper", "--seeds", str(seeds),
                           sampler=sampler)
        n = run["flights_new"]
        res[workers] = run
        steady = run["flights_per_min_steady"] or 0.0
        ratio = (f"; {steady / ceiling[workers]:.2f} of the ceiling"
                 if ceiling.get(workers) else "")
        cpu_pf = run["cpu_s_tree"] / max(1, n)
        bare = ceiling.get(f"cpu_s_per_flight_{workers}")
        cpu_ratio = f", bare/campaign {bare / cpu_pf:.2f}" if bare else ""
        cpu_steady = _steady_cpu_s_per_flight(samples, n)
        run["cpu_s_per_flight_steady"] = cpu_steady
        steady_cpu = ("" if cpu_steady is None else
                      f"; steady (10-90 % of the flights) {cpu_steady:.3f} s per flight"
                      + (f", bare/campaign {bare / cpu_steady:.2f}" if bare else ""))
        print(f"campaign: {n} flights, local cluster of {workers} worker(s), {run['batch']} "
              f"flights per task: {steady:7.0f} flights/min steady, "
              f"{60.0 * n / run['command_wall_s']:7.0f} end to end "
              f"({run['command_wall_s']:.1f} s for the whole command){ratio}; CPU of the "
              f"whole process tree {cpu_pf:.3f} s per flight (start-up and report included"
              f"{cpu_ratio}){steady_cpu}; {_load()}")
    return res


def bench_paper(tmp: Path) -> dict:
    run = run_campaign(tmp, "paper600", 2, "--grid", "paper", "--seeds", "100")
    print(f"paper comparison: {run['flights_new']} flights (6 cells x 100 seeds), local "
          f"cluster of 2 workers, in {run['command_wall_s']:.1f} s (whole command; "
          f"{run['flights_per_min_steady'] or 0:.0f} flights/min steady; CPU of the whole "
          f"process tree {run['cpu_s_tree']:.1f} s, "
          f"{run['cpu_s_tree'] / max(1, run['flights_new']):.3f} s per flight); {_load()}")
    return run


# --- memory -------------------------------------------------------------------------------------

def _rss_kib(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def _descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    for _ in range(10_000):  # bounded walk of the process tree
        if not todo:
            break
        kids = children(todo.pop())
        out += kids
        todo += kids
    return out


def bench_memory(tmp: Path, jobs: int, duration_s: float) -> list[tuple]:
    seeds = max(1, -(-jobs // 6))
    total = 6 * seeds
    samples: list[tuple] = []

    def sampler(p: ChildProcess, db: Path, cpu: dict) -> None:
        while p.alive():
            time.sleep(2.0)
            _sample_cpu(p.pid, cpu)
            done = 0
            try:
                con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5.0)
                done = int(con.execute("SELECT COUNT(*) FROM results").fetchone()[0] or 0)
                con.close()
            except sqlite3.Error:
                pass
            kids = {c: _rss_kib(c) for c in _descendants(p.pid)}
            samples.append((time.monotonic(), done, total, _rss_kib(p.pid), kids))

    run = run_campaign(tmp, "memory", 2, "--grid", "paper", "--seeds", str(seeds),
                       "--duration", str(duration_s), timeout_s=6 * 3600, sampler=sampler)
    print(f"memory: {run['flights_new']} flights ({duration_s:g} s), local cluster of 2 "
          f"workers, {run['command_wall_s']:.0f} s; resident memory (MiB):")
    # the local cluster's workers and scheduler run in the client process; its children are
    # the flight processes (one per worker thread)
    print("   progress  client (scheduler, workers)  flight processes")
    marks = [0.02, 0.1, 0.25, 0.5, 0.75, 0.9, 1.0]
    shown = set()
    for _, done, total_, c_rss, kids in samples:
        if not total_ or c_rss is None:
            continue
        frac = done / total_
        for m in marks:
            if frac >= m and m not in shown:
                shown.add(m)
                fs = " ".join(f"{r / 1024:6.1f}" for r in kids.values() if r)
                print(f"   {100 * frac:6.1f} %  {c_rss / 1024:9.1f}                    {fs}")
    return samples


def _child(name: str, argv: list[str], log: Path | None = None) -> ChildProcess:
    """A child of the benchmark, started from the repository in this process's group, its
    output in ``log`` (None: this process's output)."""
    return ChildProcess(name, argv, log, cwd=REPO, new_session=False).start()


def _last_json(p: ChildProcess, timeout_s: float):
    """The last JSON line ``p`` printed, once it exited (TimeoutExpired after ``timeout_s``)."""
    p.wait(timeout_s)
    p.kill()  # closes its log
    lines = p.log_path.read_text(errors="replace").splitlines()
    return json.loads(next(line for line in reversed(lines) if line.startswith("{")))


def _start_router(port: int) -> ChildProcess:
    """A qball-router on 127.0.0.1:port, once it accepts connections (bounded: 20 s)."""
    p = _child("router", [sys.executable, "-m", "gcs_tools.router", "--listen",
                          f"tcp/127.0.0.1:{port}", "--log-level", "WARNING"])
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return p
        time.sleep(0.05)
    p.kill()
    raise RuntimeError(f"the router on port {port} did not come up")


# --- bus overhead -------------------------------------------------------------------------------

SUBSCRIBER = textwrap.dedent("""
    import sys, time
    from gcs_tools.bus_common import open_session
    s = open_session("client", [sys.argv[1]])
    n = [0]
    subs = [s.declare_subscriber("qball/**", lambda x: n.__setitem__(0, n[0] + 1))]
    time.sleep(float(sys.argv[2]))
    print(n[0], flush=True)
    s.close()
""")


def _lockstep(n_steps: int, buses=()) -> float:
    from autopilot.control.params import variant_gains
    from autopilot.core import FlightCore
    from autopilot.trajectory import paper_reference
    from qball_flights.inprocess import paper_config
    from sitl.simulation import Simulator

    sim = Simulator(paper_config("strong", 0))
    core = FlightCore(variant_gains("rbf"), 250.0)
    R = core.R
    s = sim.read_sensor_array()
    sb = ab = None
    if buses:
        sb, ab = buses
    t0 = time.perf_counter()
    for _ in range(n_steps):
        t = sim.t_s
        paper_reference(t, 0.0, 0.0, R)
        ok = core.step(s, R, True)
        if ab is not None:
            ab.publish_step(t, core, armed=True, est_ok=ok)
        s = sim.step_and_read(core.u, 4)
        if sb is not None:
            sb.after_step(sim)
    return time.perf_counter() - t0


def bench_bus(repeat: int) -> dict:
    from autopilot.bus import AutopilotBus, AutopilotBusSettings
    from sitl.bus import SimBus, SimBusSettings

    n = 8750  # the paper's 35 s flight at 250 Hz
    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = _start_router(port)
    sub = None
    res = {}
    try:
        sub = _child("subscriber", [sys.executable, "-c", SUBSCRIBER, ep, "600"],
                     Path(os.devnull))
        time.sleep(1.5)
        _lockstep(500)
        for label, connect in (("router + subscriber", ep),
                               ("router absent", f"tcp/127.0.0.1:{_free_port()}")):
            sb = SimBus(1, SimBusSettings(connect=(connect,)))
            ab = AutopilotBus(1, AutopilotBusSettings(connect=(connect,)))
            if connect == ep:
                sb.wait_connected(10)
                ab.wait_connected(10)
            base, with_bus, cpu_b, cpu_w = [], [], [], []
            for _ in range(repeat):
                c0 = time.process_time()
                base.append(_lockstep(n))
                c1 = time.process_time()
                with_bus.append(_lockstep(n, (sb, ab)))
                c2 = time.process_time()
                cpu_b.append(c1 - c0)
                cpu_w.append(c2 - c1)
            b, w = min(base), min(with_bus)  # the least disturbed runs
            cb, cw = min(cpu_b), min(cpu_w)
            time.sleep(0.3)
            st = sb.stats
            sb.close()
            ab.close()
            res[label] = (35.0 / b, 35.0 / w, 100.0 * (w - b) / b)
            print(f"bus ({label}): lockstep RTF {35.0 / b:6.1f} without, {35.0 / w:6.1f} with "
                  f"truth + controller internals at 100 Hz -> overhead "
                  f"{100.0 * (w - b) / b:+5.1f} %"
                  f"; CPU time {100.0 * (cw - cb) / cb:+5.1f} %"
                  f" (truth samples {st.truth_samples}, published {st.truth_published}, "
                  f"dropped {st.truth_dropped}); {_load()}")
    finally:
        for p in (sub, router):
            if p is not None:
                p.kill()
    return res


LOCKSTEP_SITL = textwrap.dedent("""
    import json, math, sys, time
    from qball_flights.inprocess import paper_config
    from sitl.bridge import BridgeConfig, SitlBridge
    from sitl.bus import SimBus, SimBusSettings
    from sitl.simulation import Simulator
    hil_port, sim_port, ep = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
    sim = Simulator(paper_config("strong", 0))
    bus = None if ep == "none" else SimBus(1, SimBusSettings(connect=(ep,)))
    if bus is not None:
        bus.wait_connected(10.0)
    t_first = []

    class Bridge(SitlBridge):          # the attach point proposed for sitl/bridge.py
        def step(self):
            super().step()
            if bus is not None:
                bus.after_step(self.sim)
            if not t_first:
                t_first.append(time.perf_counter())

    b = Bridge(sim, BridgeConfig(hil_port=hil_port, sim_port=sim_port, speed=math.inf,
                                 stop_at_s=35.0))
    cpu0 = time.process_time()
    b.run()
    wall = time.perf_counter() - t_first[0]
    cpu = time.process_time() - cpu0  # every thread of this process (zenoh's too)
    b.close()
    stats = None if bus is None else dict(vars(bus.stats))
    if bus is not None:
        bus.close()
    print(json.dumps({"rtf": (sim.t_s - 0.004) / wall, "wall_s": wall, "cpu_s": cpu,
                      "bus": stats}), flush=True)
""")

LOCKSTEP_AUTOPILOT = textwrap.dedent("""
    import json, math, sys, threading, time
    from autopilot.app import Autopilot, AutopilotOptions
    from autopilot.bus import AutopilotBus, AutopilotBusSettings
    hil_port, gcs_port, out_port = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
    ep = sys.argv[4]
    bus = None if ep == "none" else AutopilotBus(1, AutopilotBusSettings(connect=(ep,)))

    class App(Autopilot):              # the attach point proposed for autopilot/app.py
        def control_step(self):
            super().control_step()
            if bus is not None:
                bus.publish_step(self.last_t_s, self.core, armed=self.commander.armed,
                                 est_ok=self.est_ok)

    ap = App(AutopilotOptions(sitl_port=hil_port, gcs_port=gcs_port,
                              gcs_outputs=[("127.0.0.1", out_port)], experiment="paper",
                              speed_factor=math.inf))
    stop = threading.Event()
    timer = threading.Timer(float(sys.argv[5]), stop.set)
    timer.daemon = True
    timer.start()
    cpu0 = time.process_time()
    try:
        ap.run(stop, max_steps=8750)  # the 35 s flight
    finally:
        cpu = time.process_time() - cpu0
        if bus is not None:
            bus.close()
    print(json.dumps({"cpu_s": cpu}), flush=True)
""")


def _udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bench_lockstep(repeat: int) -> dict:
    """qball-sitl's bridge + the autopilot app over the MAVLink HIL link in lockstep (unpaced),
    35 s of the paper's flight, without and with both buses (truth + internals at 100 Hz)."""
    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = _start_router(port)
    sub = _child("subscriber", [sys.executable, "-c", SUBSCRIBER, ep, "3600"], Path(os.devnull))
    logs = Path(tempfile.mkdtemp(prefix="bench_campaign_"))
    rtf: dict[str, list[float]] = {"none": [], "bus": []}
    cpu: dict[str, list[float]] = {"none": [], "bus": []}
    cpu_sitl: dict[str, list[float]] = {"none": [], "bus": []}
    last = None
    try:
        time.sleep(1.5)
        for _ in range(repeat):
            for mode in ("none", "bus"):
                hil, simp, gcs, out = _udp_port(), _udp_port(), _udp_port(), _udp_port()
                target = "none" if mode == "none" else ep
                sitl = _child("sitl", [sys.executable, "-c", LOCKSTEP_SITL, str(hil), str(simp),
                                       target], logs / f"sitl-{mode}.log")
                time.sleep(1.0)
                ap = _child("autopilot", [sys.executable, "-c", LOCKSTEP_AUTOPILOT, str(hil),
                                          str(gcs), str(out), target, "120"],
                            logs / f"autopilot-{mode}.log")
                try:
                    res = _last_json(sitl, 180)
                    ap_res = _last_json(ap, 60)
                finally:
                    for p in (sitl, ap):
                        p.kill()
                rtf[mode].append(res["rtf"])
                cpu[mode].append(res["cpu_s"] + ap_res["cpu_s"])
                cpu_sitl[mode].append(res["cpu_s"])
                if mode == "bus":
                    last = res["bus"]
    finally:
        for p in (sub, router):
            p.kill()
        shutil.rmtree(logs, ignore_errors=True)
    a, b = statistics.median(rtf["none"]), statistics.median(rtf["bus"])
    ca, cb = statistics.median(cpu["none"]), statistics.median(cpu["bus"])
    best_a, best_b = max(rtf["none"]), max(rtf["bus"])
    print(f"lockstep, least disturbed runs: RTF {best_a:.1f} without, {best_b:.1f} with the bus "
          f"({100.0 * (best_a - best_b) / best_a:+.1f} %); CPU per flight {min(cpu['none']):.2f} s"
          f" -> {min(cpu['bus']):.2f} s "
          f"({100.0 * (min(cpu['bus']) - min(cpu['none'])) / min(cpu['none']):+.1f} %)")
    print(f"lockstep (bridge + autopilot over MAVLink HIL, unpaced, 35 s): RTF {a:.1f} without "
          f"the bus, {b:.1f} with truth + controller internals at 100 Hz on the bus "
          f"({100.0 * (a - b) / a:+.1f} %; runs {[round(x, 1) for x in rtf['none']]} / "
          f"{[round(x, 1) for x in rtf['bus']]}); CPU time of both processes per flight "
          f"{ca:.2f} s -> {cb:.2f} s ({100.0 * (cb - ca) / ca:+.1f} %; the SITL's "
          f"{statistics.median(cpu_sitl['none']):.2f} s -> "
          f"{statistics.median(cpu_sitl['bus']):.2f} s); truth published "
          f"{last and last['truth_published']}, dropped {last and last['truth_dropped']}; "
          f"{_load()}")
    return {"none": a, "bus": b}


def main(argv: list[str] | None = None) -> int:
    ap = ca.OneLineParser(description=__doc__.split("\n\n")[0])
    names = ["ceiling", "campaign", "paper", "memory", "bus", "lockstep"]
    ap.add_argument("sections", nargs="*", default=names, choices=names)
    ap.add_argument("--seeds", type=ca.positive_int, default=50,
                    help="seeds per cell for 'campaign' (x6 flights)")
    ap.add_argument("--ceiling-flights", type=ca.positive_int, default=40)
    ap.add_argument("--memory-jobs", type=ca.positive_int, default=10_000)
    ap.add_argument("--memory-duration", type=ca.positive_float, default=35.0, metavar="S",
                    help="flight length of the memory campaign, sim s (default 35)")
    ap.add_argument("--repeat", type=ca.positive_int, default=7)
    args = ap.parse_args(argv)
    os.environ.setdefault("PYTHONPATH", str(REPO))
    ceiling: dict = {}
    with tempfile.TemporaryDirectory(prefix="bench-campaign-") as d:
        tmp = Path(d)
        for section in args.sections:
            if section == "ceiling":
                ceiling = bench_ceiling(args.ceiling_flights)
            elif section == "campaign":
                bench_campaign(tmp, args.seeds, ceiling)
            elif section == "paper":
                bench_paper(tmp)
            elif section == "memory":
                bench_memory(tmp, args.memory_jobs, args.memory_duration)
            elif section == "bus":
                bench_bus(args.repeat)
            elif section == "lockstep":
                bench_lockstep(max(1, args.repeat // 2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
