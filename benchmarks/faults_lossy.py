"""Lossy links: the acceptance runs (issue "Reliability and security"), through qball-netem.

(a) GCS link. A 200-item spiral mission (``qball-gcs mission spiral --turns 2
    --points-per-turn 98``: takeoff, speed, 197 helix waypoints, land) is uploaded to a real
    qball-autopilot (its vehicle on the ground in a qball-sitl at --speed 1) through
    :class:`qball_faults.netem.UdpProxy` at ``--loss`` (30 %) each way, plus ``--dup`` and
    ``--reorder`` (5 %), downloaded through it again and compared item by item on the wire,
    ``--trials`` times (100). Client timeouts for loopback (``--count-timeout-ms`` 50,
    ``--item-timeout-ms`` 10, ``--patience-s`` 3: give up only after that long without
    progress); the vehicle keeps its defaults (re-request after 250 ms, cancel after 20
    re-requests without progress). Printed: trials passed, upload / download time per trial
    (median, p90, max), client re-sends per upload, the proxy's counters.
    ``--qgc-trials N`` (default 1) adds N trials with the QGC / MAVSDK timeouts (1500 / 250 ms)
    and ``--qgc-patience-s`` (10) -- the realistic timing, where the vehicle's own re-requests
    take part.
(b) HIL link. The paper's lockstep flight (``qball-sitl --config configs/paper_strong.toml
    --speed max --stop-at 35 --seed 0`` + ``qball-autopilot --experiment paper --controller
    rbf``) once without the proxy and once with it on the HIL link: ``--hil-loss`` (10 %) each
    way, ``--hil-dup`` (2 %) each way, ``--hil-reorder`` (2 %) of the actuator answers, and
    ``--hil-sensor-reorder`` (2 %) of the sensor frames; the SITL re-sends after
    ``--resend-ms`` (5) ms. Printed: the tracking table (mean
    |error| over [5, 35] s per axis) of both flights against the in-process flight
    ``fly_paper('rbf', 'strong', 0)`` and the issue's bounds, max |position difference| to the
    in-process flight, HIL steps and whether each step is exactly one HIL period, wall time,
    the SITL's re-sent frames and ignored answers, and whether the autopilot reset itself
    (``sim time went back``: what a late copy of an old sensor frame did before the autopilot
    kept ``time_usec`` monotonic; with ``--hil-sensor-reorder`` > 0 it must stay at 0).

    python benchmarks/faults_lossy.py [--trials 100] [--qgc-trials 1] [--skip-upload]
                                      [--skip-flight] [--hil-sensor-reorder 0.02] [--workdir DIR]
"""
from __future__ import annotations

import re
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from qball_common import cliargs as ca  # noqa: E402
from qball_common.mavwire import mavlink  # noqa: E402 (the MAVLink 2 dialect, set up once)

from gcs_tools import mavclient as mc  # noqa: E402
from gcs_tools import mission_client  # noqa: E402
from qball_faults.netem import Impairment, UdpProxy  # noqa: E402
from qball_common.net import free_udp_ports  # noqa: E402
from qball_common.proctree import ChildProcess  # noqa: E402

STARTUP_S = 120.0  # a first start may compile the kernels
PAPER_CONFIG = REPO / "configs" / "paper_strong.toml"
BOUNDS_M = {"x": 0.045, "y": 0.030, "z": 0.003}  # rbf, strong wind, [5, 35] s
HIL_STEPS = 35 * 250


class _Procs:
    """The benchmark's children, each with its output in ``workdir/NN-name.log``."""

    def __init__(self, workdir: Path):
        self.workdir = workdir
        self.procs: list[ChildProcess] = []

    def start(self, name: str, argv: list[str]) -> tuple[ChildProcess, Path]:
        log = self.workdir / f"{len(self.procs):02d}-{name}.log"
        p = ChildProcess(name, argv, log, cwd=REPO, env={"PYTHONUNBUFFERED": "1"},
                         new_session=False).start()
        self.procs.append(p)
        return p, log

    def close(self) -> None:
        for p in self.procs:
            p.kill()


RESEND_MS = [5.0]  # qball-sitl --resend-ms of the flights (set from the command line)

def _wait_log(log: Path, pattern: str, timeout_s: float) -> None:
    rx = re.compile(pattern)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if rx.search(log.read_text(errors="replace")):
            return
        time.sleep(0.05)
    raise SystemExit(f"no {pattern!r} in {log} within {timeout_s} s")


def _wire(item) -> tuple:
    m = mission_client.item_to_message(mavlink.MAVLink(None), item, 0, 1, 1)
    return (m.command, m.frame, m.autocontinue, m.x, m.y,
            struct.pack("<5f", m.param1, m.param2, m.param3, m.param4, m.z))


def _pct(values: list[float], q: float) -> float:
    v = sorted(values)
    return v[min(len(v) - 1, int(round(q * (len(v) - 1))))]


# --- (a) missions -------------------------------------------------------------------------------

def _trials(conn, mission, n: int, kw: dict, label: str) -> list[tuple]:
    want = [_wire(it) for it in mission.items]
    out = []
    for trial in range(n):
        t0 = time.monotonic()
        try:
            resends = mission_client.upload_mission(conn, mission.items, **kw)
            t1 = time.monotonic()
            got = [_wire(it) for it in mission_client.download_mission(conn, **kw)]
            error = None if got == want else f"{sum(a != b for a, b in zip(got, want))} " \
                                              f"items differ of {len(got)}"
        except mc.GcsError as exc:
            t1, resends, error = time.monotonic(), -1, f"{type(exc).__name__}: {exc}"
        t2 = time.monotonic()
        out.append((t1 - t0, t2 - t1, resends, error))
        print(f"  {label} trial {trial + 1}/{n}: upload {t1 - t0:.2f} s ({resends} re-sent), "
              f"download {t2 - t1:.2f} s{': FAILED ' + error if error else ''}", flush=True)
    return out


def _summary(label: str, results: list[tuple]) -> None:
    ok = [r for r in results if r[3] is None]
    print(f"{label}: {len(ok)} of {len(results)} trials complete and equal item by item")
    if ok:
        up = [r[0] for r in ok]
        down = [r[1] for r in ok]
        res = [r[2] for r in ok]
        print(f"  upload   s: median {statistics.median(up):.2f}  p90 {_pct(up, 0.9):.2f}  "
              f"max {max(up):.2f}")
        print(f"  download s: median {statistics.median(down):.2f}  p90 {_pct(down, 0.9):.2f}  "
              f"max {max(down):.2f}")
        print(f"  client re-sends per upload: median {statistics.median(res):.0f}  "
              f"min {min(res)}  max {max(res)}")
    for r in results:
        if r[3] is not None:
            print(f"  failure: {r[3]}")


def run_uploads(args, workdir: Path) -> bool:
    from gcs_tools.cli import main as gcs_main
    from gcs_tools.missionfile import load_mission
    plan = workdir / "spiral200.plan"
    if gcs_main(["mission", "spiral", "-o", str(plan), "--turns", "2",
                 "--points-per-turn", "98"]) != 0:
        raise SystemExit("qball-gcs mission spiral failed")
    mission = load_mission(plan)
    assert len(mission.items) == 200, len(mission.items)
    procs = _Procs(workdir)
    hil, sim, gcs, out = free_udp_ports(4)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", out))
    imp = Impairment(loss=args.loss, dup=args.dup, reorder=args.reorder)
    all_ok = True
    try:
        procs.start("qball-sitl", [sys.executable, "-m", "sitl.cli", "--hil-port", str(hil),
                                   "--sim-port", str(sim), "--speed", "1"])
        _, ap_log = procs.start("qball-autopilot", [
            sys.executable, "-m", "autopilot.cli", "--sitl", f"127.0.0.1:{hil}",
            "--gcs-port", str(gcs), "--out", f"127.0.0.1:{out}"])
        _wait_log(ap_log, r"GCS link on", STARTUP_S)
        print(f"(a) 200-item spiral through UdpProxy: loss {args.loss:g} dup {args.dup:g} "
              f"reorder {args.reorder:g} each way, seed {args.seed}", flush=True)
        with UdpProxy(("127.0.0.1", gcs), up=imp, down=imp, seed=args.seed) as proxy:
            conn = mc.Connection(mc.parse_endpoint(f"udpout:127.0.0.1:{proxy.listen_address[1]}"))
            with conn:
                conn.connect(STARTUP_S)
                t0 = time.monotonic()
                loop = _trials(conn, mission, args.trials, dict(
                    count_timeout_s=args.count_timeout_ms / 1000.0,
                    item_timeout_s=args.item_timeout_ms / 1000.0,
                    patience_s=args.patience_s), "loopback timeouts")
                loop_wall = time.monotonic() - t0
                c_loop = proxy.counters
                qgc = _trials(conn, mission, args.qgc_trials, dict(
                    patience_s=args.qgc_patience_s), "QGC timeouts") if args.qgc_trials else []
            c_all = proxy.counters
        print()
        _summary(f"loopback timeouts ({args.count_timeout_ms:g} / {args.item_timeout_ms:g} ms, "
                 f"patience {args.patience_s:g} s), {loop_wall:.0f} s wall", loop)
        print(f"  proxy (these trials): {c_loop}")
        if qgc:
            _summary(f"QGC timeouts (1500 / 250 ms, patience {args.qgc_patience_s:g} s)", qgc)
            print(f"  proxy (all): {c_all}")
        all_ok = all(r[3] is None for r in loop + qgc)
    finally:
        sink.close()
        procs.close()
    return all_ok


# --- (b) the lockstep flight --------------------------------------------------------------------

def _fly(workdir: Path, name: str, proxy_kw: dict | None, seed: int) -> dict:
    import numpy as np
    from autopilot.trajectory import paper_reference_array
    from qball_flights.inprocess import flight_metrics
    from qball_common.truthlog import read_truth_log
    procs = _Procs(workdir)
    hil, sim, gcs, out = free_udp_ports(4)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", out))
    truth = workdir / f"{name}.truth"
    proxy = None
    try:
        ap_target = hil
        if proxy_kw is not None:
            proxy = UdpProxy(("127.0.0.1", hil), seed=seed, name="hil-netem", **proxy_kw).start()
            ap_target = proxy.listen_address[1]
        t0 = time.monotonic()
        sitl, sitl_log = procs.start(f"{name}-sitl", [
            sys.executable, "-m", "sitl.cli", "--hil-port", str(hil), "--sim-port", str(sim),
            "--config", str(PAPER_CONFIG), "--speed", "max", "--stop-at", "35",
            "--truth-log", str(truth), "--seed", "0", "--resend-ms", f"{RESEND_MS[0]:g}"])
        _, ap_log = procs.start(f"{name}-autopilot", [
            sys.executable, "-m", "autopilot.cli", "--sitl", f"127.0.0.1:{ap_target}",
            "--gcs-port", str(gcs), "--out", f"127.0.0.1:{out}", "--experiment", "paper",
            "--controller", "rbf"])
        try:
            code = sitl.wait(STARTUP_S + 600.0)
        except subprocess.TimeoutExpired:
            code = None  # a deadlock
        wall = time.monotonic() - t0
        counters = proxy.counters if proxy is not None else None
    finally:
        if proxy is not None:
            proxy.stop()
        sink.close()
        procs.close()
    text_sitl = sitl_log.read_text(errors="replace")
    text_ap = ap_log.read_text(errors="replace")

    def counter(key: str) -> int | None:
        m = re.search(r"stopped after \d+ HIL steps.*?HIL link [^;]*\b" + key + r"=(\d+)",
                      text_sitl)
        return int(m.group(1)) if m else None
    m = re.search(r"HIL stream: \d+ steps, [\d.]+ s of sim time in ([\d.]+) s of wall", text_sitl)
    res = {"name": name, "exit": code, "wall_s": wall,
           "stream_wall_s": float(m.group(1)) if m else float("nan"),
           "resends": counter("resends"), "stale": counter("stale"), "proxy": counters,
           "resets": len(re.findall(r"sim time went back", text_ap))}
    if code == 0 and truth.exists():
        log = read_truth_log(truth)
        res["log"] = log
        res["steps"] = len(log.t_s)
        k = np.arange(1, len(log.t_s) + 1)
        res["one_period_per_step"] = bool(np.array_equal(np.round(log.t_s / 0.004), k))
        res["metrics"] = flight_metrics(log, paper_reference_array(log.t_s, 0.0))
    return res


def run_flights(args, workdir: Path) -> bool:
    import numpy as np
    from qball_flights.inprocess import fly_paper
    ref = fly_paper("rbf", "strong", 0)
    up = Impairment(loss=args.hil_loss, dup=args.hil_dup, reorder=args.hil_reorder,
                    max_hold_s=0.05)
    down = Impairment(loss=args.hil_loss, dup=args.hil_dup, reorder=args.hil_sensor_reorder,
                      max_hold_s=0.05)
    print(f"(b) the paper's lockstep flight; lossy HIL link: loss {args.hil_loss:g} each way, "
          f"dup {args.hil_dup:g} each way, reorder {args.hil_reorder:g} (answers) / "
          f"{args.hil_sensor_reorder:g} (sensor frames), seed {args.seed}", flush=True)
    flights = [_fly(workdir, "clean", None, args.seed),
               _fly(workdir, "lossy", dict(up=up, down=down), args.seed)]
    print()
    print("| flight | exit | HIL steps | 1 period/step | wall s | x m | y m | z m | "
          "max dpos vs in-process m | re-sent | ignored answers | resets |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    e = {ax: ref.metrics[f"mean_abs_err_{ax}_5_35_m"] for ax in "xyz"}
    print(f"| in-process | - | {len(ref.log.t_s)} | - | - | {e['x']:.5f} | {e['y']:.5f} | "
          f"{e['z']:.5f} | 0 | - | - | - |")
    ok = True
    for f in flights:
        if "metrics" not in f:
            print(f"| {f['name']} | {f['exit']} | - | - | {f['wall_s']:.1f} | - | - | - | - | "
                  f"{f['resends']} | {f['stale']} | {f['resets']} |")
            ok = False
            continue
        m = f["metrics"]
        same_len = len(f["log"].t_s) == len(ref.log.t_s)
        dpos = float(np.max(np.abs(f["log"].pos_enu_m - ref.log.pos_enu_m))) if same_len \
            else float("nan")
        print(f"| {f['name']} | {f['exit']} | {f['steps']} | {f['one_period_per_step']} | "
              f"{f['wall_s']:.1f} | {m['mean_abs_err_x_5_35_m']:.5f} | "
              f"{m['mean_abs_err_y_5_35_m']:.5f} | {m['mean_abs_err_z_5_35_m']:.5f} | "
              f"{dpos:.3g} | {f['resends']} | {f['stale']} | {f['resets']} |")
        within = all(m[f"mean_abs_err_{ax}_5_35_m"] <= BOUNDS_M[ax] for ax in "xyz")
        ok = ok and within and f["steps"] == HIL_STEPS and f["one_period_per_step"] \
            and dpos < 1e-5 and f["resets"] == 0
    print(f"| bound | | {HIL_STEPS} | True | | {BOUNDS_M['x']} | {BOUNDS_M['y']} | "
          f"{BOUNDS_M['z']} | 1e-05 | | | 0 |")
    lossy = flights[1]
    if lossy["proxy"] is not None:
        print(f"\nHIL proxy counters: {lossy['proxy']}")
        print(f"HIL stream wall time (SITL, first frame to last step): clean "
              f"{flights[0]['stream_wall_s']:.2f} s, lossy {lossy['stream_wall_s']:.2f} s")
    return ok


def main(argv: list[str] | None = None) -> int:
    p = ca.OneLineParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--trials", type=ca.positive_int, default=100)
    p.add_argument("--loss", type=ca.probability, default=0.3)
    p.add_argument("--dup", type=ca.probability, default=0.05)
    p.add_argument("--reorder", type=ca.probability, default=0.05)
    p.add_argument("--count-timeout-ms", type=ca.positive_float, default=50.0)
    p.add_argument("--item-timeout-ms", type=ca.positive_float, default=10.0)
    p.add_argument("--patience-s", type=ca.positive_float, default=3.0)
    p.add_argument("--qgc-trials", type=ca.nonneg_int, default=1)
    p.add_argument("--qgc-patience-s", type=ca.positive_float, default=10.0)
    p.add_argument("--hil-loss", type=ca.probability, default=0.1)
    p.add_argument("--hil-dup", type=ca.probability, default=0.02)
    p.add_argument("--hil-reorder", type=ca.probability, default=0.02)
    p.add_argument("--hil-sensor-reorder", type=ca.probability, default=0.02)
    p.add_argument("--resend-ms", type=ca.positive_float, default=5.0,
                   help="qball-sitl --resend-ms of the flights (default 5: loopback)")
    p.add_argument("--seed", type=ca.seed, default=1)
    p.add_argument("--skip-upload", action="store_true")
    p.add_argument("--skip-flight", action="store_true")
    p.add_argument("--workdir", type=Path, default=None,
                   help="keep logs and truth logs here (default: a temporary directory)")
    args = p.parse_args(argv)
    RESEND_MS[0] = args.resend_ms
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="faults_lossy_") as tmp:
        workdir = args.workdir or Path(tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        ok = True
        if not args.skip_upload:
            ok = run_uploads(args, workdir) and ok
            print()
        if not args.skip_flight:
            ok = run_flights(args, workdir) and ok
    print(f"\ntotal wall time {time.monotonic() - t0:.0f} s; "
          f"{'all acceptance checks met' if ok else 'SOME ACCEPTANCE CHECKS FAILED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
