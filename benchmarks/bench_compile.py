"""A newcomer's first flight: how long the kernels take to compile on an empty cache.

For each source tree (``--tree NAME=DIR``, default: this repository) and each of ``--repeat``
rounds, interleaved (this machine class is shared and its speed drifts; a ratio is only fair
between figures of the same round):

* ``qball-sitl`` alone, empty cache: wall time from the start of the process until it answers
  on its sim-control endpoint (the HEARTBEAT the main job waits for: its kernels are compiled
  and it serves), then the same start again on the cache it left (warm).
* ``qball-autopilot`` alone, empty cache: wall time until its first HEARTBEAT on the GCS link
  (it flies from then on), then warm.
* the main job ``qball-paper-flight --free-ports --no-plots -q`` with an empty cache, then warm
  on the cache it left; the truth log's sha256 of both is printed (a flight is the same flight
  whatever the cache).

An empty cache is a fresh ``XDG_CACHE_HOME`` (the kernels' home, :mod:`qball_common.jit_cache`).
Printed: median and spread (min-max) per figure, the machine load (``os.getloadavg()``) before
and after, the ratio of each tree to the first one by median, and with ``--baseline FILE`` (a
``--json`` of an earlier run) the ratio to that file's first tree.

    python benchmarks/bench_compile.py [--repeat 3] [--tree before=DIR --tree after=.]
                                       [--main-only] [--json OUT.json] [--baseline BEFORE.json]
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from gcs_tools.mavclient import Connection, Endpoint, LinkTimeout  # noqa: E402
from qball_common.net import free_udp_ports  # noqa: E402
from qball_common.wording import exited  # noqa: E402

TIMEOUT_S = 300.0  # wall: a generous bound for a first compile on a loaded machine
MAIN_JOB_FIGURES = ("main job empty", "main job warm")
FIGURES = ("sitl empty", "sitl warm", "autopilot empty", "autopilot warm") + MAIN_JOB_FIGURES


def _env(tree: Path, cache: Path) -> dict:
    env = dict(os.environ, XDG_CACHE_HOME=str(cache), PYTHONPATH=str(tree))
    env.pop("NUMBA_CACHE_DIR", None)
    return env


def _wait_heartbeat(conn: Connection, proc: subprocess.Popen, what: str) -> None:
    deadline = time.monotonic() + TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"{what} {exited(proc.returncode)}")
        conn.refused = False
        try:
            conn.connect(1.0)
            return
        except LinkTimeout:
            pass
    raise RuntimeError(f"{what}: no HEARTBEAT within {TIMEOUT_S:g} s")


def _stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def time_sitl(tree: Path, cache: Path, log: Path) -> float:
    """Wall time from the start of qball-sitl until it answers on sim-control."""
    hil, sim = free_udp_ports(2)
    conn = Connection(Endpoint("udpout", "127.0.0.1", sim), name="qball-sitl")
    t0 = time.perf_counter()
    with open(log, "wb") as f:
        proc = subprocess.Popen([sys.executable, "-m", "sitl.cli", "--hil-port", str(hil),
                                 "--sim-port", str(sim), "--speed", "max"], cwd=tree,
                                env=_env(tree, cache), stdout=f, stderr=subprocess.STDOUT)
    try:
        _wait_heartbeat(conn, proc, "qball-sitl")
        return time.perf_counter() - t0
    finally:
        _stop(proc)
        conn.close()


def time_autopilot(tree: Path, cache: Path, log: Path) -> float:
    """Wall time from the start of qball-autopilot until its first HEARTBEAT to the GCS."""
    conn = Connection(Endpoint("udpin", "127.0.0.1", 0), name="qball-autopilot")
    gcs_out = conn.sock.getsockname()[1]
    sitl, link = free_udp_ports(2)
    t0 = time.perf_counter()
    with open(log, "wb") as f:
        proc = subprocess.Popen([sys.executable, "-m", "autopilot.cli", "--sitl",
                                 f"127.0.0.1:{sitl}", "--gcs-port", str(link), "--out",
                                 f"127.0.0.1:{gcs_out}"], cwd=tree, env=_env(tree, cache),
                                stdout=f, stderr=subprocess.STDOUT)
    try:
        _wait_heartbeat(conn, proc, "qball-autopilot")
        return time.perf_counter() - t0
    finally:
        _stop(proc)
        conn.close()


def time_main_job(tree: Path, cache: Path, out: Path) -> tuple[float, str]:
    """Wall time of the whole main job and the sha256 of its truth log."""
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "qball_flights.paper_flight", "--free-ports",
                        "--no-plots", "-q", "--out", str(out)], cwd=tree,
                       env=_env(tree, cache), stdout=subprocess.DEVNULL,
                       stderr=subprocess.PIPE, timeout=2 * TIMEOUT_S)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise RuntimeError(f"main job failed ({r.returncode}): {r.stderr.decode()[-400:]}")
    return wall, hashlib.sha256((out / "truth.bin").read_bytes()).hexdigest()


def one_round(tree: Path, work: Path, main_only: bool = False) -> dict:
    fig: dict = {}
    for name, fn in () if main_only else (("sitl", time_sitl), ("autopilot", time_autopilot)):
        cache = Path(tempfile.mkdtemp(prefix="cache-", dir=work))
        fig[f"{name} empty"] = fn(tree, cache, work / f"{name}-empty.log")
        fig[f"{name} warm"] = fn(tree, cache, work / f"{name}-warm.log")
        shutil.rmtree(cache, ignore_errors=True)
    cache = Path(tempfile.mkdtemp(prefix="cache-", dir=work))
    fig["main job empty"], sha_empty = time_main_job(tree, cache, work / "empty")
    fig["main job warm"], sha_warm = time_main_job(tree, cache, work / "warm")
    shutil.rmtree(cache, ignore_errors=True)
    fig["sha256"] = sorted({sha_empty, sha_warm})
    return fig


def _summary(values: list[float]) -> str:
    return (f"median {statistics.median(values):6.1f} s  "
            f"(spread {min(values):.1f}-{max(values):.1f}, n={len(values)})")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--tree", action="append", default=None, metavar="NAME=DIR",
                   help="a source tree to measure (repeatable; default: this repository)")
    p.add_argument("--json", type=Path, default=None, help="write the figures here")
    p.add_argument("--baseline", type=Path, default=None,
                   help="a --json of an earlier run: print the ratio to its first tree")
    p.add_argument("--workdir", type=Path, default=None)
    p.add_argument("--main-only", action="store_true",
                   help="only the main job's figures (not the two processes alone)")
    args = p.parse_args(argv)
    figures = MAIN_JOB_FIGURES if args.main_only else FIGURES
    trees = [(t.split("=", 1)[0], Path(t.split("=", 1)[1]).resolve()) for t in args.tree] \
        if args.tree else [("this", REPO)]
    if args.workdir is not None:
        args.workdir.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="bench-compile-", dir=args.workdir))
    load0 = os.getloadavg()
    print(f"load before: {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f} on {os.cpu_count()} cores",
          flush=True)
    results: dict = {name: {f: [] for f in figures} | {"sha256": []} for name, _ in trees}
    for r in range(args.repeat):
        for name, tree in trees:  # interleaved: each round measures every tree
            d = work / f"{name}-{r}"
            d.mkdir()
            fig = one_round(tree, d, args.main_only)
            for f in figures:
                results[name][f].append(fig[f])
            results[name]["sha256"] = sorted(set(results[name]["sha256"]) | set(fig["sha256"]))
            print(f"round {r + 1} {name}: " + ", ".join(f"{f} {fig[f]:.1f} s" for f in figures)
                  + f"; load {os.getloadavg()[0]:.2f}", flush=True)
    load1 = os.getloadavg()
    print(f"load after: {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")
    for name, _ in trees:
        print(f"\n{name}:")
        for f in figures:
            print(f"  {f:16s} {_summary(results[name][f])}")
        res = results[name]
        compile_s = [e - w for e, w in zip(res["main job empty"], res["main job warm"])]
        res["main job compile"] = compile_s
        print(f"  {'main job compile':16s} {_summary(compile_s)}  (empty - warm, per round)")
        print(f"  truth log sha256: {', '.join(res['sha256'])}")
    refs = [(trees[0][0], results[trees[0][0]])] if len(trees) > 1 else []
    if args.baseline is not None:
        saved = json.loads(args.baseline.read_text(encoding="utf-8"))
        refs.append((f"{args.baseline.name}:{saved['trees'][0]}",
                     saved["results"][saved["trees"][0]]))
    for ref_name, ref in refs:
        for name, _ in trees:
            if results[name] is ref:
                continue
            print(f"\n{name} / {ref_name} (ratio of medians):")
            for f in figures + ("main job compile",):
                a, b = statistics.median(results[name][f]), statistics.median(ref[f])
                print(f"  {f:16s} {a / b:5.2f}")
    if args.json is not None:
        args.json.write_text(json.dumps({"trees": [n for n, _ in trees], "results": results,
                                         "load_before": load0, "load_after": load1,
                                         "repeat": args.repeat}, indent=1) + "\n",
                             encoding="utf-8")
    shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
