"""HIL link throughput: bare pymavlink ping-pong vs. the SITL in lockstep.

(a) Two processes, one UDP loopback socket each, raw sockets and pymavlink ``MAVLink``
    objects: the pinger packs a HIL_SENSOR and sends it, the ponger decodes it and answers
    with a HIL_ACTUATOR_CONTROLS that echoes its time_usec, the pinger decodes the answer.
    This is the ceiling for any pure-Python lockstep over pymavlink.
(b) ``qball-sitl --speed max`` as a subprocess, with a minimal raw-pymavlink autopilot that
    answers every HIL_SENSOR as fast as it can (it decodes HIL_SENSOR and skips the other
    messages of the frame by their message id): 35 s of sim time at 250 Hz HIL (8750 steps).

Prints round trips/s for (a); HIL steps/s, real-time factor and the ratio to (a) for (b);
each the median of ``--repeat`` runs (this machine class is noisy).

    python benchmarks/bench_hil_pingpong.py [--sim-s 35] [--pings 20000] [--repeat 3]
"""
from __future__ import annotations

import multiprocessing as mp
import os
import socket
import statistics
import sys
import tempfile
import time

from qball_common import cliargs as ca  # noqa: E402
from qball_common.mavwire import mavlink  # the MAVLink 2 dialect, set up once
from qball_common.proctree import ChildProcess

HIL_SENSOR_ID = mavlink.MAVLINK_MSG_ID_HIL_SENSOR
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --- (a) bare ping-pong ----------------------------------------------------------------------

def _ponger(port: int, ready, n: int) -> None:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    sock.settimeout(5.0)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    act = mavlink.MAVLink_hil_actuator_controls_message(0, [0.557] * 4 + [0.0] * 12, ARMED, 1)
    ready.set()
    try:
        for _ in range(n):
            data, addr = sock.recvfrom(65535)
            msg = mav.decode(bytearray(data))
            act.time_usec = msg.time_usec
            sock.sendto(act.pack(mav), addr)
            mav.seq = (mav.seq + 1) & 0xFF
    except socket.timeout:
        pass
    finally:
        sock.close()


def bench_pingpong(n: int) -> float:
    port = _free_port()
    ready = mp.Event()
    proc = mp.Process(target=_ponger, args=(port, ready, n), daemon=True)
    proc.start()
    if not ready.wait(10.0):
        raise RuntimeError("ping-pong partner did not start")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(2.0)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=25)
    sensor = mavlink.MAVLink_hil_sensor_message(0, 0.1, -0.2, -9.81, 0.01, -0.02, 0.03, 0.2,
                                                0.01, 0.43, 955.9, 0.0, 488.0, 15.0, 0x1BFF, 0)
    peer = ("127.0.0.1", port)
    t0 = time.perf_counter()
    done = 0
    try:
        for i in range(n):
            sensor.time_usec = 4000 * i
            sock.sendto(sensor.pack(mav), peer)
            mav.seq = (mav.seq + 1) & 0xFF
            data, _ = sock.recvfrom(65535)
            ans = mav.decode(bytearray(data))
            if ans.time_usec != sensor.time_usec:
                raise RuntimeError("ping-pong answer out of step")
            done += 1
    finally:
        dt = time.perf_counter() - t0
        sock.close()
        proc.join(5.0)
    return done / dt


# --- (b) SITL lockstep -------------------------------------------------------------------------

def bench_sitl(sim_s: float, hil_rate_hz: float = 250.0) -> tuple[float, float, int]:
    hil_port, sim_port = _free_port(), _free_port()
    cmd = [sys.executable, "-m", "sitl.cli", "--speed", "max", "--hil-port", str(hil_port),
           "--sim-port", str(sim_port), "--hil-rate", str(hil_rate_hz), "--log-level", "WARNING"]
    fd, log = tempfile.mkstemp(prefix="bench_hil_pingpong_", suffix=".log")
    os.close(fd)
    proc = ChildProcess("qball-sitl", cmd, log, new_session=False).start()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    peer = ("127.0.0.1", hil_port)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    act = mavlink.MAVLink_hil_actuator_controls_message(0, [0.0] * 16, ARMED, 1)
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR,
                                           mavlink.MAV_AUTOPILOT_GENERIC, 0, 0, 4, 3).pack(mav)
    n_steps = int(round(sim_s * hil_rate_hz))
    try:
        sock.settimeout(0.2)
        deadline = time.monotonic() + 60.0
        first = None
        while first is None:
            if time.monotonic() > deadline or not proc.alive():
                err = proc.tail(20) if not proc.alive() else ""
                raise RuntimeError(f"qball-sitl did not start: {err}")
            sock.sendto(hb, peer)
            try:
                first, _ = sock.recvfrom(65535)
            except socket.timeout:
                pass
        sock.settimeout(5.0)
        data = first
        answered = 0
        t0 = None
        last_us = -1
        mav.robust_parsing = True
        while answered < n_steps:
            # a frame may arrive as one datagram holding several messages: answer each new
            # HIL_SENSOR (HIL_SENSOR ends the frame), skip the rest and re-sends
            for msg in mav.parse_buffer(data) or []:
                if msg.get_msgId() != HIL_SENSOR_ID or msg.time_usec == last_us:
                    continue
                last_us = msg.time_usec
                if t0 is None:
                    t0 = time.perf_counter()
                act.time_usec = msg.time_usec
                sock.sendto(act.pack(mav), peer)
                mav.seq = (mav.seq + 1) & 0xFF
                answered += 1
            data, _ = sock.recvfrom(65535)
        dt = time.perf_counter() - t0
    finally:
        sock.close()
        proc.stop(5.0)
        os.unlink(log)
    steps_s = n_steps / dt
    return steps_s, steps_s / hil_rate_hz, n_steps


def main(argv: list[str] | None = None) -> int:
    ap = ca.OneLineParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sim-s", type=ca.positive_float, default=35.0, help="sim time to fly in (b), s")
    ap.add_argument("--pings", type=ca.positive_int, default=20000, help="round trips in (a)")
    ap.add_argument("--repeat", type=ca.positive_int, default=3,
                    help="runs of each measurement; the median is reported (default 3)")
    args = ap.parse_args(argv)
    rtts = sorted(bench_pingpong(args.pings) for _ in range(args.repeat))
    rtt = statistics.median(rtts)
    print(f"(a) bare pymavlink UDP ping-pong (HIL_SENSOR -> HIL_ACTUATOR_CONTROLS): "
          f"{rtt:,.0f} round trips/s (median of {args.repeat}; {rtts[0]:,.0f} .. {rtts[-1]:,.0f})")
    runs = sorted(bench_sitl(args.sim_s)[0] for _ in range(args.repeat))
    steps_s = statistics.median(runs)
    n = int(round(args.sim_s * 250.0))
    print(f"(b) qball-sitl --speed max, {n} HIL steps ({args.sim_s:g} s sim at 250 Hz): "
          f"{steps_s:,.0f} HIL steps/s (median of {args.repeat}; {runs[0]:,.0f} .. "
          f"{runs[-1]:,.0f}), real-time factor {steps_s / 250.0:.1f}x, "
          f"{steps_s / rtt:.2f} of (a)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
