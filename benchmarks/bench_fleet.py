"""Fleets at real time: how CPU, memory and HIL latency grow with the number of vehicles.

For each N and each process mode, ``qball-stack --count N --processes MODE --free-ports
--speed 1 --experiment paper`` runs until every vehicle is up (heartbeats and advancing sim
time heard), then for ``--window-s`` wall seconds (default 20 s: 20 s of the paper
experiment at real time); then SIGTERM. Per run it prints:

* real-time factor: each vehicle's simulator logs the sim time and wall time of its HIL stream
  at exit ("HIL stream: ... (xR real time)"); the median and the lowest over the vehicles;
* HIL reply latency: each simulator's own histogram (:class:`sitl.linkstats.LatencyRecord`,
  the wall time from sending a frame to the arrival of its answer, logged at exit as "HIL
  latency ..."); the median over the vehicles of their p50 and of their p99, and the worst p99;
* CPU seconds per sim second of each process kind (utime + stime from ``/proc/PID/stat``
  over the window, divided by the window's sim seconds = wall seconds x the median real-time
  factor), in total and per vehicle;
* total RSS: VmRSS summed over the stack and all its descendants (``/proc/PID/status``) at the
  end of the window;
* the machine: its load average (1 min) at the start and end of the run, the cores, and how
  much of them the stack's processes got (their CPU seconds per wall second over the window:
  on a busy machine, below what real time needs, the real-time factor and the latency then
  show the machine's load rather than the stack's cost).

Modes: ``shared`` (per group of vehicles one simulator process serving them and one autopilot
process running their flight stacks: :mod:`sitl.fleet`, :mod:`autopilot.fleet`; ``--groups
G,G,..`` the groupings to run, default ``auto`` = qball-stack's own choice, one group per 16
vehicles at most one per core) for N = 1, 8, 32, 64 and
``pairs`` (one ``qball-sitl`` + ``qball-autopilot`` per vehicle, the default of qball-stack) as
the anchor for N = 1, 8 (and 32 with ``--pairs 1,8,32`` when the memory allows: about 0.37 GB
per vehicle). Runs of one N follow each other directly (pairs, then shared), so that the
machine's load drifts as little as possible between the two modes. ``--repeat R`` runs each
configuration R times and prints the median and the range of every figure.

    python benchmarks/bench_fleet.py [--shared 1,8,32,64] [--pairs 1,8] [--groups auto]
                                     [--window-s 20] [--repeat 1] [--workdir DIR]
"""
from __future__ import annotations

import argparse
import math
import os
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
STARTUP_S = 300.0  # wall: 64 vehicles on a busy 2-core machine, maybe a first compile
TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")
KINDS = {b"sitl.fleet": "sitl-fleet", b"autopilot.fleet": "autopilot-fleet",
         b"sitl.cli": "sitl", b"autopilot.cli": "autopilot", b"qball_flights.stack": "qball-stack"}


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()] if text else []


def _tree(pid: int) -> list[int]:
    """``pid`` and all its descendants (from /proc/PID/stat's ppid field)."""
    parent: dict[int, int] = {}
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                stat = (p / "stat").read_text()
            except OSError:
                continue
            parent[int(p.name)] = int(stat[stat.rindex(")") + 2:].split()[1])
    out, todo = [], [pid]
    while todo:
        q = todo.pop()
        out.append(q)
        todo += [c for c, pp in parent.items() if pp == q]
    return out


def _kind(pid: int) -> str:
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return "?"
    for a in argv:
        if a in KINDS:
            return KINDS[a]
    return "other"


def _cpu_s(pid: int) -> float:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return 0.0
    f = stat[stat.rindex(")") + 2:].split()
    return (int(f[11]) + int(f[12])) * TICK_S  # utime, stime


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def _sample(root: int) -> dict[int, tuple[str, float, float]]:
    return {p: (_kind(p), _cpu_s(p), _rss_mb(p)) for p in _tree(root)}


_LAT = re.compile(r"sitl\.bridge(?:\[\d+\])?: HIL latency .*? p50=(>?\d+)us .*?p99=(>?\d+)us")
_RT = re.compile(r"sitl\.bridge(?:\[\d+\])?: HIL stream: .*\(x([0-9.]+) real time\)")


def run_one(mode: str, n: int, window_s: float, workdir: Path, groups: str = "auto") -> dict:
    tag = f"-g{groups}" if mode == "shared" else ""
    log_path = workdir / f"stack-{mode}{tag}-{n}.log"
    argv = [sys.executable, "-m", "qball_flights.stack", "--count", str(n), "--processes", mode,
            "--free-ports", "--speed", "1", "--experiment", "paper",
            "--startup-timeout", str(STARTUP_S)]
    if mode == "shared":
        argv += ["--groups", groups]
    load0 = os.getloadavg()[0]
    with open(log_path, "w") as out:
        proc = subprocess.Popen(argv, cwd=REPO, stdout=out, stderr=subprocess.STDOUT,
                                env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        deadline = time.monotonic() + STARTUP_S + 30.0
        while not re.search(r"\b\d+ vehicles? up\b", log_path.read_text(errors="replace")):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"{mode} N={n}: not up:\n"
                                   f"{log_path.read_text(errors='replace')[-3000:]}")
            time.sleep(0.2)
        s0 = _sample(proc.pid)
        w0 = time.monotonic()
        time.sleep(window_s)
        s1 = _sample(proc.pid)
        wall = time.monotonic() - w0
        load1 = os.getloadavg()[0]
        proc.send_signal(signal.SIGTERM)
        proc.wait(120.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    text = log_path.read_text(errors="replace")
    lat = _LAT.findall(text)
    # a percentile beyond the histogram's 20 ms is logged as ">20000us": kept as inf
    p50 = [math.inf if a.startswith(">") else int(a) for a, _ in lat]
    p99 = [math.inf if b.startswith(">") else int(b) for _, b in lat]
    rts = [float(x) for x in _RT.findall(text)]
    if len(rts) != n or len(lat) != n:
        raise RuntimeError(f"{mode} N={n}: {len(rts)} stream and {len(lat)} latency lines for "
                           f"{n} vehicles (see {log_path})")
    rt = statistics.median(rts)
    sim_s = wall * rt
    cpu: dict[str, float] = {}
    busiest = 0.0  # the CPU seconds of the busiest single process over the window
    n_procs: dict[str, int] = {}
    for pid, (kind, c1, _) in s1.items():
        c0 = s0.get(pid, (kind, c1, 0.0))[1] if pid in s0 else 0.0
        cpu[kind] = cpu.get(kind, 0.0) + (c1 - c0)
        n_procs[kind] = n_procs.get(kind, 0) + 1
        busiest = max(busiest, c1 - c0)
    rss = sum(r for _, _, r in s1.values())
    return {"mode": mode, "groups": groups if mode == "shared" else "", "procs": n_procs,
            "busiest_core": busiest / wall, "n": n, "rt_median": rt, "rt_min": min(rts),
            "p50_us": statistics.median(p50), "p99_us": statistics.median(p99),
            "p99_worst_us": max(p99), "cpu_per_sim_s": {k: v / sim_s for k, v in cpu.items()},
            "cpu_total_per_sim_s": sum(cpu.values()) / sim_s, "rss_mb": rss,
            "cores_used": sum(cpu.values()) / wall,
            "load": (load0, load1), "wall_s": wall}


def _fmt(vals: list[float], spec: str) -> str:
    def f(x: float) -> str:
        return ">20000" if math.isinf(x) else format(x, spec)  # beyond the 20 ms histogram
    m = statistics.median(vals)
    if len(vals) == 1:
        return f(m)
    return f"{f(m)} [{f(min(vals))}..{f(max(vals))}]"


def report(runs: list[dict]) -> None:
    r0 = runs[0]
    kinds = sorted({k for r in runs for k in r["cpu_per_sim_s"]})
    procs = ", ".join(f"{v} {k}" for k, v in sorted(r0["procs"].items()))
    grouping = f" --groups {r0['groups']}" if r0["groups"] else ""
    print(f"\n{r0['mode']}{grouping} N={r0['n']} ({len(runs)} run(s), {r0['wall_s']:.0f} s window "
          f"each; processes: {procs})")
    print(f"  real time factor   median x{_fmt([r['rt_median'] for r in runs], '.3f')}, "
          f"lowest vehicle x{_fmt([r['rt_min'] for r in runs], '.3f')}")
    print(f"  HIL reply latency  p50 {_fmt([r['p50_us'] for r in runs], '.0f')} us, "
          f"p99 {_fmt([r['p99_us'] for r in runs], '.0f')} us (median over vehicles), "
          f"worst vehicle's p99 {_fmt([r['p99_worst_us'] for r in runs], '.0f')} us")
    for k in kinds:
        v = [r["cpu_per_sim_s"].get(k, 0.0) for r in runs]
        print(f"  CPU {k:<16} {_fmt(v, '.3f')} s per sim s "
              f"({_fmt([x / r0['n'] for x in v], '.4f')} per vehicle)")
    print(f"  CPU total          {_fmt([r['cpu_total_per_sim_s'] for r in runs], '.3f')} s per "
          f"sim s ({_fmt([r['cpu_total_per_sim_s'] / r0['n'] for r in runs], '.4f')} per vehicle)")
    print(f"  total RSS          {_fmt([r['rss_mb'] for r in runs], '.0f')} MB "
          f"({_fmt([r['rss_mb'] / r0['n'] for r in runs], '.1f')} MB per vehicle)")
    print(f"  cores the stack got {_fmt([r['cores_used'] for r in runs], '.2f')} (CPU s per wall s "
          f"over the window), the busiest process "
          f"{_fmt([r['busiest_core'] for r in runs], '.2f')}")
    loads = ", ".join(f"{a:.2f} -> {b:.2f}" for a, b in (r["load"] for r in runs))
    print(f"  machine            load (1 min) {loads} on {os.cpu_count()} cores")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shared", type=_ints, default=[1, 8, 32, 64], metavar="N,N,..")
    ap.add_argument("--pairs", type=_ints, default=[1, 8], metavar="N,N,..")
    ap.add_argument("--groups", default="auto", metavar="G,G,..",
                    help="the --groups of every shared run (default auto), e.g. 1,2")
    ap.add_argument("--window-s", type=float, default=20.0)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--workdir", default=None)
    args = ap.parse_args(argv)
    workdir = Path(args.workdir or tempfile.mkdtemp(prefix="bench-fleet-"))
    workdir.mkdir(parents=True, exist_ok=True)
    print(f"qball-stack --count N --processes MODE --free-ports --speed 1 --experiment paper; "
          f"{args.window_s:g} s window after all vehicles are up; {os.cpu_count()} cores; "
          f"load {os.getloadavg()[0]:.2f}; logs in {workdir}", flush=True)
    for n in sorted(set(args.shared) | set(args.pairs)):
        for mode in ("pairs", "shared"):
            if n not in (args.pairs if mode == "pairs" else args.shared):
                continue
            for groups in (args.groups.split(",") if mode == "shared" else [""]):
                runs = [run_one(mode, n, args.window_s, workdir, groups.strip())
                        for _ in range(args.repeat)]
                report(runs)
                sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
