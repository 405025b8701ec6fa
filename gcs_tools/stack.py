"""``qball-stack``: start N simulator + autopilot pairs and stop them together.

Instance i: SITL HIL port 4560+i, sim-control port 14560+i, autopilot GCS output 14550+i,
GCS link port 18570+i, MAVLink system id 1+i. Every child gets the same lifetime: Ctrl-C or
SIGTERM stops all of them; a child that dies is reported (and restarted with ``--restart``).
"""
from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import time
from dataclasses import dataclass


@dataclass
class Child:
    name: str
    argv: list[str]
    proc: subprocess.Popen | None = None
    restarts: int = 0

    def start(self) -> None:
        self.proc = subprocess.Popen(self.argv)

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="qball-stack",
                                description="Run qball-sitl + qball-autopilot pairs together.")
    p.add_argument("--count", type=int, default=1, help="number of vehicles (default 1)")
    p.add_argument("--speed", default="1", help="sim speed: factor of real time or 'max' (default 1)")
    p.add_argument("--config", default=None, help="simulator TOML config for every instance")
    p.add_argument("--controller", choices=("bks", "adp", "rbf"), default="rbf")
    p.add_argument("--experiment", choices=("paper", "paper-smooth"), default=None)
    p.add_argument("--seed", type=int, default=0, help="base seed (instance i uses seed + i)")
    p.add_argument("--tlog-dir", default=None, help="write one .tlog per autopilot here")
    p.add_argument("--out", action="append", default=None,
                   help="extra GCS output HOST:PORT for every autopilot (e.g. 127.0.0.1:14540)")
    p.add_argument("--restart", action="store_true", help="restart a child that dies")
    p.add_argument("--duration", type=float, default=None,
                   help="stop everything after this many wall-clock seconds")
    p.add_argument("--zenoh", nargs="?", const="tcp/127.0.0.1:7447", default=None,
                   metavar="ENDPOINT", help="one zenoh router for the whole fleet (started here)")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing key for every autopilot's GCS link and every "
                        "simulator's sim-control endpoint (qball-gcs signing keygen FILE)")
    p.add_argument("--realtime", action="store_true",
                   help="pass --realtime to every simulator and autopilot")
    p.add_argument("--log-level", default="INFO")
    return p


def children_for(args, i: int) -> list[Child]:
    py = sys.executable
    sitl = [py, "-m", "sitl.cli", "--instance", str(i), "--speed", str(args.speed),
            "--seed", str(args.seed + i), "--log-level", args.log_level]
    if args.config:
        sitl += ["--config", args.config]
    ap = [py, "-m", "autopilot.cli", "--instance", str(i), "--controller", args.controller,
          "--speed", str(args.speed), "--log-level", args.log_level]
    if args.experiment:
        ap += ["--experiment", args.experiment]
    if args.tlog_dir:
        from pathlib import Path
        Path(args.tlog_dir).mkdir(parents=True, exist_ok=True)
        ap += ["--tlog", str(Path(args.tlog_dir) / f"vehicle{i + 1}.tlog")]
    if args.out:
        ap += ["--out", f"127.0.0.1:{14550 + i}"]
        for o in args.out:
            host, _, port = o.rpartition(":")
            ap += ["--out", f"{host or '127.0.0.1'}:{int(port) + i}"]
    if args.zenoh:
        sitl += ["--zenoh", args.zenoh]
        ap += ["--zenoh", args.zenoh]
    if args.realtime:
        sitl.append("--realtime")
        ap.append("--realtime")
    if args.signing_key:
        sitl += ["--signing-key", args.signing_key]
        ap += ["--signing-key", args.signing_key]
    return [Child(f"sitl[{i}]", sitl), Child(f"autopilot[{i}]", ap)]


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.count < 1 or args.count > 100:
        print("qball-stack: --count must be in [1, 100]", file=sys.stderr)
        return 2
    if args.signing_key:
        from qball_common.signing import SigningKeyError, load_key
        try:
            load_key(args.signing_key)  # fail here, once, rather than in every child
        except SigningKeyError as exc:
            print(f"qball-stack: {exc}", file=sys.stderr)
            return 2
    kids: list[Child] = []
    if args.zenoh:
        kids.append(Child("router", [sys.executable, "-m", "gcs_tools.router", "--listen",
                                     args.zenoh, "--log-level", args.log_level]))
    for i in range(args.count):
        kids += children_for(args, i)
    stopping = False

    def _stop(signum, frame):
        nonlocal stopping
        stopping = True

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    for k in kids:
        k.start()
    print(f"qball-stack: {args.count} vehicle(s) up; GCS on udp 127.0.0.1:14550"
          f"{'..' + str(14550 + args.count - 1) if args.count > 1 else ''}; Ctrl-C stops",
          file=sys.stderr)
    t0 = time.monotonic()
    code = 0
    try:
        while not stopping:
            if args.duration is not None and time.monotonic() - t0 > args.duration:
                break
            for k in kids:
                if not k.alive():
                    rc = k.proc.returncode if k.proc else None
                    print(f"qball-stack: {k.name} exited with code {rc}", file=sys.stderr)
                    if args.restart and k.restarts < 10:
                        k.restarts += 1
                        k.start()
                    else:
                        code = 1
                        stopping = True
            time.sleep(0.1)
    finally:
        for k in kids:
            if k.alive():
                k.proc.terminate()
        deadline = time.monotonic() + 5.0
        for k in kids:
            if k.proc is None:
                continue
            try:
                k.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                k.proc.kill()
                k.proc.wait()
    return code


if __name__ == "__main__":
    sys.exit(main())
