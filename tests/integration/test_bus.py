"""The zenoh bus with real sessions on 127.0.0.1: truth, wind, commands, controller internals.

Routers are real ``qball-router`` processes (``python -m gcs_tools.router``) on free TCP ports;
publishers and subscribers live in separate processes or separate sessions. Every wait is
bounded in wall time, every session is closed and every process is killed in a finalizer.
Frames and units: README "Conventions" (world ENU, z up; wind ``direction_to_deg`` = the
direction the air moves toward, from +x toward +y).
"""
from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from autopilot.bus import CTRL_WIDTH, AutopilotBus, AutopilotBusSettings, decode_ctrl
from autopilot.control import layout as cl
from autopilot.control.params import variant_gains
from autopilot.core import FlightCore
from autopilot.trajectory import paper_reference
from gcs_tools.bus_common import BusClient, decode_sample, open_session
from qball_flights.inprocess import paper_config
from sitl.bus import (TRUTH_WIDTH, SimBus, SimBusSettings, decode_truth, encode_batch,
                      parse_command, SCHEMA_TRUTH)
from sitl.simulation import Simulator

REPO = Path(__file__).resolve().parents[2]
STARTUP_S = 60.0  # wall: a first start on a fresh checkout may compile the numba kernels
HANG_S = 5.0  # wall: bounds what takes milliseconds (a hang bound, not a speed goal)
FROZEN_STEPS = 30_000  # 250 Hz control steps flown while the router is frozen: 120 s of sim
FROZEN_FLIGHT_LIMIT_S = 120.0  # wall: ~2 s on 2 loaded cores; only a held-up flight exceeds it


# ================================================================================================
# harness
# ================================================================================================

from net_harness import PopenProcs, free_tcp_port, start_router, wait_for, wait_tcp  # noqa: E402


@pytest.fixture
def procs(tmp_path):
    ps = PopenProcs(tmp_path)
    yield ps
    ps.kill_all()


@pytest.fixture
def router(procs):
    """A qball-router on a free port; its endpoint."""
    return start_router(procs)


@pytest.fixture
def session(router):
    s = open_session("client", [router])
    yield s
    s.close()


def calm_sim(**wind) -> Simulator:
    """The paper's vehicle on the ground, no turbulence, no mean wind (unless given)."""
    w = {"mean_speed_m_s": 0.0, "turbulence": False, "onset_s": 0.0}
    w.update(wind)
    return Simulator(paper_config("none", 0).replace(wind=w))


# ================================================================================================
# payloads (no network)
# ================================================================================================

def test_truth_batch_round_trip_matches_sim_truth():
    """Given a simulator that has flown a little, when its raw state goes through the
    qball.truth/1 encoding, then every field decodes to what Simulator.truth() reports."""
    sim = Simulator(paper_config("strong", 3))
    sim.step(np.full(4, 0.7), 300)
    from sitl.bus import truth_records
    rec = truth_records(sim.X[None, :], sim.aux[None, :], sim.dt_s, True)
    assert rec.shape == (1, TRUTH_WIDTH) == (1, 38)
    (d,) = decode_truth(encode_batch(SCHEMA_TRUTH, rec))
    tr = sim.truth()
    assert d["t_s"] == pytest.approx(tr.t_s, abs=1e-12)
    for name in ("pos_enu_m", "vel_enu_m_s", "accel_enu_m_s2", "quat_wxyz", "omega_flu_rad_s",
                 "thrust_n", "payload_pos_enu_m", "payload_vel_enu_m_s", "wind_enu_m_s",
                 "mean_wind_enu_m_s"):
        np.testing.assert_allclose(d[name], getattr(tr, name), atol=1e-12, err_msg=name)
    for name in ("alpha_rad", "beta_rad", "swing_rad", "rope_tension_n"):
        assert d[name] == pytest.approx(getattr(tr, name), abs=1e-9), name
    assert bool(d["flags"] & 1) == tr.rope_taut
    assert bool(d["flags"] & 2) == tr.on_ground


def test_decoders_refuse_other_schemas_and_bad_commands():
    rec = np.zeros((2, TRUTH_WIDTH))
    with pytest.raises(ValueError, match="schema"):
        decode_ctrl(encode_batch(SCHEMA_TRUTH, rec))
    with pytest.raises(ValueError, match="bytes"):
        decode_truth(encode_batch(SCHEMA_TRUTH, rec)[:-3])
    with pytest.raises(ValueError, match="schema must be"):
        parse_command("gust", b'{"peak_m_s": 3, "direction_to_deg": 90}')
    with pytest.raises(ValueError, match="unknown field 'speed'"):
        parse_command("wind", b'{"schema": "qball.cmd.wind/1", "speed": 3}')
    with pytest.raises(ValueError, match="direction_to_deg is required"):
        parse_command("gust", b'{"schema": "qball.cmd.gust/1", "peak_m_s": 3}')
    with pytest.raises(ValueError, match="finite"):
        parse_command("wind", b'{"schema": "qball.cmd.wind/1", "mean_speed_m_s": NaN}')
    cmd = parse_command("gust", b'{"schema": "qball.cmd.gust/1", "id": "g", "peak_m_s": 3, '
                                b'"direction_to_deg": 90}')
    assert cmd["args"] == {"peak_m_s": 3.0, "direction_to_deg": 90.0, "rise_s": 0.5, "hold_s": 1.0}


@pytest.mark.parametrize("physics_per_call", [4, 1, 10, 7])
def test_truth_sampling_follows_sim_time(physics_per_call):
    """Given a bus (no router needed) sampling at 100 Hz of sim time, when the owner calls it
    after steps of 1, 4 (the 250 Hz HIL step), 7 or 10 physics steps, then it takes 100 samples
    per sim second; after the simulator is reset (sim time back to 0) it keeps sampling."""
    bus = SimBus(1, SimBusSettings(connect=(f"tcp/127.0.0.1:{free_tcp_port()}",), retry_s=60))
    try:
        sim = calm_sim()
        u = np.zeros(4)
        while sim.t_s < 10.0 - 1e-9:
            sim.step(u, physics_per_call)
            bus.after_step(sim)
        assert bus.stats.truth_samples == pytest.approx(1000, abs=2)
        sim.reset()
        while sim.t_s < 2.0 - 1e-9:
            sim.step(u, physics_per_call)
            bus.after_step(sim)
        assert bus.stats.truth_samples == pytest.approx(1200, abs=4)
    finally:
        bus.close()


# ================================================================================================
# between processes
# ================================================================================================

SITL_SCRIPT = textwrap.dedent("""
    import sys, time
    import numpy as np
    from qball_flights.inprocess import paper_config
    from sitl.bus import SimBus, SimBusSettings
    from sitl.simulation import Simulator
    ep, sysid, wall_s = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
    sim = Simulator(paper_config("none", 0).replace(
        wind={"mean_speed_m_s": 0.0, "turbulence": False, "onset_s": 0.0}))
    bus = SimBus(sysid, SimBusSettings(connect=(ep,), retry_s=0.2))
    u = np.zeros(4)
    t_end = time.monotonic() + wall_s
    print("stepping", flush=True)
    while time.monotonic() < t_end:          # 10x real time: 250 Hz HIL steps of 4 ms
        for _ in range(25):
            sim.step_and_read(u, 4)
            bus.after_step(sim)
        time.sleep(0.01)
    bus.close()
    print("done", bus.stats, flush=True)
""")


def test_truth_and_commands_between_processes(procs, router, session):
    """Given a simulator process on the bus, when a ground session subscribes to its truth and
    sends a wind command and a gust command, then truth arrives in sim-time order at the
    documented 100 Hz, each command is acknowledged, and the published wind follows them."""
    procs.start("sitl", [sys.executable, "-c", SITL_SCRIPT, router, "7", "40"])
    truth, winds = [], []
    lock = threading.Lock()

    def on(sample):
        kind, value = decode_sample(str(sample.key_expr), sample.payload.to_bytes())
        with lock:
            (truth.extend if kind == "truth" else winds.append)(value)

    subs = [session.declare_subscriber("qball/7/sim/truth", on),
            session.declare_subscriber("qball/7/sim/wind", on)]
    try:
        wait_for(lambda: len(truth) >= 200, STARTUP_S, "200 truth records")
        with lock:
            t = np.array([r["t_s"] for r in truth])
        assert np.all(np.diff(t) > 0), "truth must arrive in sim-time order"
        rate = (len(t) - 1) / (t[-1] - t[0])
        assert rate == pytest.approx(100.0, rel=0.05)
        assert truth[-1]["pos_enu_m"][2] == pytest.approx(0.0, abs=1e-6)  # at rest on the ground

        with BusClient(session=session) as client:
            ack = client.wind(7, mean_speed_m_s=5.0, direction_to_deg=0.0, timeout_s=10.0)
            assert ack is not None and ack["ok"], ack
            assert ack["wind"]["mean_speed_m_s"] == 5.0
            bad = client.wind(7, mean_speed_m_s=99.0, timeout_s=10.0)
            assert bad is not None and not bad["ok"] and "mean_speed_m_s" in bad["error"]
            t_cmd = ack["t_s"]

            # the mean wind ramps up over 0.5 s of sim time, toward +x (direction_to 0 deg), with
            # the slow speed / direction variation of the wind model (MODEL.md defaults)
            def blown():
                with lock:
                    return [r for r in truth if r["t_s"] > t_cmd + 1.0]
            late = wait_for(blown, 20.0, "truth 1 s after the wind command")
            mw = late[-1]["mean_wind_enu_m_s"]
            assert math.hypot(mw[0], mw[1]) == pytest.approx(5.0, rel=0.15)  # +-10 % variation
            assert abs(math.degrees(math.atan2(mw[1], mw[0]))) < 25.0  # +-20 deg variation
            wait_for(lambda: any(w["settings"]["mean_speed_m_s"] == 5.0 for w in winds), 10.0,
                     "a qball.wind/1 message with the new setting")

            acks = []
            ack_sub = session.declare_subscriber(
                "qball/7/sim/ack", lambda smp: acks.append(json.loads(smp.payload.to_bytes())))
            subs.append(ack_sub)
            session.put("qball/7/sim/cmd/wind", json.dumps(
                {"schema": "qball.cmd.wind/1", "id": "x" * 100_000, "mean_speed_m_s": 5.0}))
            huge = wait_for(lambda: [a for a in acks if "at most 64 characters" in
                                     a.get("error", "")], 10.0, "the ack of a huge id")[0]
            assert huge["id"] is None and not huge["ok"], huge  # refused, and not echoed
            far = client.gust(7, peak_m_s=4.0, direction_to_deg=90.0, start_s=1e9,
                              timeout_s=10.0)  # a gust that would never come: refused
            assert far is not None and not far["ok"] and "start_s must be at most 1e+06 s" \
                in far["error"], far
            g = client.gust(7, peak_m_s=4.0, direction_to_deg=90.0, rise_s=0.2, hold_s=2.0,
                            timeout_s=10.0)
            assert g is not None and g["ok"], g
            t_peak = g["start_s"] + 0.2 + 1.0  # in the hold phase

            def gusty():
                with lock:
                    return [r for r in truth if r["t_s"] >= t_peak]
            at_peak = wait_for(gusty, 20.0, "truth in the gust's hold phase")[0]
            # no turbulence: the wind is the mean wind plus the gust, 4 m/s toward +y
            gust = at_peak["wind_enu_m_s"] - at_peak["mean_wind_enu_m_s"]
            np.testing.assert_allclose(gust, [0.0, 4.0, 0.0], atol=1e-6)
    finally:
        for s in subs:
            s.undeclare()


def test_a_sitl_publishes_its_wind_onset_as_a_flight_time(procs, router, session):
    """Given ``qball-sitl --zenoh`` with the paper's strong-wind config (onset at flight time
    15 s), not armed (its sim time stands still), When a ground session sends a wind command,
    Then the ack's settings give the onset as that flight time with no sim time yet (the
    simulator holds the mean wind off until the arming; it published 1e9 s of sim time), and
    after a new onset of 20 s the settings say 20 s."""
    from qball_common.net import free_udp_ports

    hil, sim_port = free_udp_ports(2)
    procs.start("qball-sitl", [sys.executable, "-m", "sitl.cli", "--hil-port", str(hil),
                               "--sim-port", str(sim_port), "--zenoh", router, "--config",
                               "paper_strong"])
    with BusClient(session=session) as client:
        ack = client.wind(1, turbulence_scale=1.0, timeout_s=STARTUP_S)
        assert ack is not None and ack["ok"], ack
        assert ack["wind"]["onset_s"] == 15.0 and ack["wind"]["onset_sim_s"] is None, ack
        ack = client.wind(1, onset_s=20.0, timeout_s=10.0)
        assert ack is not None and ack["ok"], ack
        assert ack["wind"]["onset_s"] == 20.0 and ack["wind"]["onset_sim_s"] is None, ack


def test_gust_command_from_another_process_changes_the_sitl_wind(procs, router):
    """Given a simulator stepped in this process with a SimBus attached (commands applied
    between steps), when another process publishes a gust command toward +y, then the
    simulator's wind follows the 1-cos gust: 0 before, the peak toward +y in the hold. The
    command line takes the compass direction the gust comes FROM (180: from the south), as
    qball-gcs wind does."""
    sim = calm_sim()
    bus = SimBus(1, SimBusSettings(connect=(router,), retry_s=0.2))
    try:
        assert bus.wait_connected(20.0), "the bus did not connect to the router"
        u = np.zeros(4)
        sender = procs.start("gust", [
            sys.executable, "-m", "gcs_tools.bus_common", "gust", "--connect", router,
            "--sysid", "1", "--peak", "3.5", "--dir", "180", "--rise", "0.25",
            "--hold", "1.0", "--timeout", "30"])
        deadline = time.monotonic() + STARTUP_S
        applied_at = None
        while time.monotonic() < deadline and applied_at is None:  # about real time
            sim.step_and_read(u, 4)
            before = bus.stats.commands_applied
            bus.after_step(sim)
            if bus.stats.commands_applied > before:
                applied_at = sim.t_s
            time.sleep(0.002)
        assert applied_at is not None, "no gust command arrived: " + procs.log(sender)
        assert np.allclose(sim.truth().wind_enu_m_s, 0.0, atol=1e-9), "no wind before the gust"
        while sim.t_s < applied_at + 0.25 + 0.5:  # into the hold phase
            sim.step_and_read(u, 4)
            bus.after_step(sim)
        w = sim.truth().wind_enu_m_s
        assert w[1] == pytest.approx(3.5, abs=1e-6)  # toward +y (north)
        assert abs(w[0]) < 1e-6
        assert sender.wait(timeout=30) == 0, procs.log(sender)
        ack = json.loads(procs.log(sender).strip().splitlines()[-1])
        assert ack["ok"] and ack["command"] == "gust"
        assert ack["start_s"] == pytest.approx(applied_at, abs=1e-9)
    finally:
        bus.close()


# ================================================================================================
# a bus that is down or absent never stops or slows a flight
# ================================================================================================

def _lockstep_wall_s(sim: Simulator, core: FlightCore, n: int, bus=None) -> float:
    """Wall time of ``n`` 250 Hz control steps (estimator + cascade + 4 physics steps)."""
    R = core.R
    s = sim.read_sensor_array()
    t0 = time.perf_counter()
    for _ in range(n):
        paper_reference(sim.t_s, 0.0, 0.0, R)
        core.step(s, R, True)
        s = sim.step_and_read(core.u, 4)
        if bus is not None:
            bus.after_step(sim)
    return time.perf_counter() - t0


def _fresh():
    return Simulator(paper_config("strong", 0)), FlightCore(variant_gains("rbf"), 250.0)


def test_absent_router_costs_the_flight_nothing():
    """Given no router at the endpoint, when a flight runs with a SimBus and an AutopilotBus
    attached, then the constructors return at once, the flight is as fast as without (within
    CI noise; the benchmark measures < 5 %), nothing is published and close() is prompt.

    Wall-clock bounds here are hang bounds or a ratio of two timings of this machine, not
    speed goals: the constructors and close() take milliseconds (bounded by 5 s, for the
    scheduling of a loaded machine: one that waited for the absent router would retry every
    0.1 s forever); the flight with the bus is compared with the flight without it, run after
    run interleaved, by the median ratio of the pairs (the overhead goal is
    bench_campaign.py's)."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"  # nobody listens here
    _lockstep_wall_s(*_fresh(), 200)  # warm the kernels
    t0 = time.perf_counter()
    bus = SimBus(1, SimBusSettings(connect=(ep,), retry_s=0.1))
    ap = AutopilotBus(1, AutopilotBusSettings(connect=(ep,), retry_s=0.1))
    assert time.perf_counter() - t0 < HANG_S
    try:
        base, with_bus = [], []
        for _ in range(5):  # interleaved pairs
            base.append(_lockstep_wall_s(*_fresh(), 3000))
            with_bus.append(_lockstep_wall_s(*_fresh(), 3000, bus))
        # each pair ran back to back; the median of their ratios is robust to one run that
        # the machine sped up or slowed down (a lone lucky run once made the minimum 0.65 of
        # the others)
        ratios = sorted(b / a for a, b in zip(base, with_bus))
        assert ratios[len(ratios) // 2] < 1.3, (base, with_bus)
        assert not bus.connected and not ap.connected
        assert bus.stats.truth_samples > 0 and bus.stats.truth_published == 0
    finally:
        t0 = time.perf_counter()
        bus.close()
        ap.close()
        assert time.perf_counter() - t0 < HANG_S


def test_frozen_router_never_stops_the_flight(procs, router):
    """Given a bus connected to a router with a subscriber, when the router process freezes
    (SIGSTOP) mid-flight, then stepping goes on at full speed; the bus drops the oldest samples
    instead of blocking, and delivers again once the router runs again."""
    port = int(router.rsplit(":", 1)[1])
    rproc = next(p for p, path in procs.items if path.name == "router.log")
    got = []
    obs = open_session("client", [router])
    sub = obs.declare_subscriber("qball/3/sim/truth",
                                 lambda s: got.extend(decode_truth(s.payload.to_bytes())))
    bus = SimBus(3, SimBusSettings(connect=(router,), ring_samples=256))
    try:
        assert bus.wait_connected(20.0)
        sim, core = _fresh()
        _lockstep_wall_s(sim, core, 500, bus)
        wait_for(lambda: len(got) > 50, 10.0, "truth before the freeze")
        os.kill(rproc.pid, signal.SIGSTOP)
        # 120 s of sim time flown while the router is frozen, in a thread, so that a flight
        # held up by the bus is seen (and the router thawed) instead of hanging the test: a
        # publisher that blocked the flight would hold it until the thaw. The bound is
        # generous (the flight takes ~2 s on 2 loaded cores); its speed is not asserted.
        flight = threading.Thread(target=_lockstep_wall_s, args=(sim, core, FROZEN_STEPS, bus),
                                  daemon=True)
        try:
            flight.start()
            flight.join(FROZEN_FLIGHT_LIMIT_S)
            held_up = flight.is_alive()
            dropped = bus.stats.truth_dropped
        finally:
            os.kill(rproc.pid, signal.SIGCONT)
            flight.join(FROZEN_FLIGHT_LIMIT_S)
        assert not held_up, f"the frozen router held the flight up for {FROZEN_FLIGHT_LIMIT_S} s"
        # ... while the publisher thread sat blocked and its ring overflowed
        assert dropped > 0, bus.stats
        n_before = len(got)
        _lockstep_wall_s(sim, core, 500, bus)
        wait_for(lambda: len(got) > n_before, 20.0, "truth after the router thawed")
        assert port  # the same router
    finally:
        bus.close()
        sub.undeclare()
        obs.close()


def test_bus_connects_when_the_router_comes_up_later(procs):
    """Given a SimBus started before any router exists, when a router comes up on its
    endpoint, then the bus connects by itself and truth flows."""
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    bus = SimBus(4, SimBusSettings(connect=(ep,), retry_s=0.2))
    sim = calm_sim()
    try:
        for _ in range(100):
            sim.step_and_read(np.zeros(4), 4)
            bus.after_step(sim)
        assert not bus.connected
        procs.start("router-late", [sys.executable, "-m", "gcs_tools.router", "--listen", ep,
                                    "--log-level", "WARNING"])
        wait_tcp(port, 20.0)
        assert bus.wait_connected(20.0)
        got = []
        with open_session("client", [ep]) as obs:
            sub = obs.declare_subscriber("qball/4/sim/truth",
                                         lambda s: got.extend(decode_truth(s.payload.to_bytes())))
            deadline = time.monotonic() + 20.0
            while not got and time.monotonic() < deadline:
                for _ in range(25):
                    sim.step_and_read(np.zeros(4), 4)
                    bus.after_step(sim)
                time.sleep(0.01)
            sub.undeclare()
        assert got and got[-1]["t_s"] > 0.4
    finally:
        bus.close()


def test_a_router_says_when_the_router_it_joins_answers_and_when_it_leaves(procs):
    """Given a qball-router told to join another that is not up yet, then it says it is
    joining (not that it joined); when the other comes up it logs that router's arrival, and
    when the other stops, its departure."""
    port_a, port_b = free_tcp_port(), free_tcp_port()
    ep_a, ep_b = f"tcp/127.0.0.1:{port_a}", f"tcp/127.0.0.1:{port_b}"
    a = procs.start("router-a", [sys.executable, "-m", "gcs_tools.router", "--listen", ep_a,
                                 "--connect", ep_b])
    wait_tcp(port_a, 20.0)
    wait_for(lambda: "listening on" in procs.log(a), 20.0, "router a's first line")
    assert f"joining {ep_b} (retried until it answers)" in procs.log(a), procs.log(a)
    assert "joined" not in procs.log(a).replace("joining", ""), procs.log(a)
    b = procs.start("router-b", [sys.executable, "-m", "gcs_tools.router", "--listen", ep_b])
    wait_tcp(port_b, 20.0)
    # zenoh retries the connect with a back-off of a few seconds
    wait_for(lambda: " joined" in procs.log(a), 30.0, "router a to log router b's arrival")
    b.send_signal(signal.SIGINT)
    assert b.wait(timeout=20.0) == 0, procs.log(b)
    wait_for(lambda: " left" in procs.log(a), 20.0, "router a to log router b's departure")
    zid_b = procs.log(b).split("zenoh router ", 1)[1].split()[0]
    assert f"router {zid_b} joined" in procs.log(a) and f"router {zid_b} left" in procs.log(a)


def test_a_zenoh_error_is_shown_without_the_library_source_location(procs):
    """Given a listen address that cannot be resolved, qball-router exits 1 with zenoh's
    reason, without the Rust source path zenoh appends to it."""
    r = subprocess.run([sys.executable, "-m", "gcs_tools.router", "--listen",
                        "tcp/256.1.1.1:7447"], cwd=REPO, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 1, r.stderr
    assert r.stderr.startswith("qball-router: error: cannot listen on tcp/256.1.1.1:7447: ")
    assert ".rs:" not in r.stderr and "cargo" not in r.stderr, r.stderr


# ================================================================================================
# autopilot internals and the fleet monitor
# ================================================================================================

def test_autopilot_internals_and_monitor_show_two_vehicles(procs, router):
    """Given two vehicles (simulator + flight core in this process) publishing truth and
    controller internals, when a monitor process and a subscriber watch the bus, then the
    internals decode to the flight core's own diagnostics (errors, RBF disturbance estimates,
    weight norms) and the monitor lists both vehicles alive."""
    got: dict[int, list] = {1: [], 2: []}
    obs = open_session("client", [router])
    sub = obs.declare_subscriber(
        "qball/*/autopilot/ctrl",
        lambda s: got[int(str(s.key_expr).split("/")[1])].extend(decode_ctrl(s.payload.to_bytes())))
    fleet = []
    for sysid in (1, 2):
        sim, core = _fresh()
        sim.read_sensor_array()
        fleet.append((sim, core, SimBus(sysid, SimBusSettings(connect=(router,))),
                      AutopilotBus(sysid, AutopilotBusSettings(connect=(router,)))))
    try:
        for *_, sb, ab in fleet:
            assert sb.wait_connected(20.0) and ab.wait_connected(20.0)
        mon = procs.start("monitor", [sys.executable, "-m", "gcs_tools.bus_common", "monitor",
                                      "--connect", router, "--once", "--duration", "4"])
        # publish until the monitor has listened its 4 s and exited (its start may be slow on a
        # loaded machine: a status published before it subscribed is not seen)
        deadline = time.monotonic() + 60.0
        last_D = {}
        while mon.poll() is None and time.monotonic() < deadline:  # about 8x real time
            for sim, core, sb, ab in fleet:
                R = core.R
                for _ in range(20):
                    paper_reference(sim.t_s, 0.0, 0.0, R)
                    ok = core.step(sim.sensor_array, R, True)
                    ab.publish_step(sim.t_s, core, armed=True, est_ok=ok)
                    sim.step_and_read(core.u, 4)
                    sb.after_step(sim)
                ab.publish_status(sim.t_s, mode="MISSION", armed=True, controller="rbf")
                last_D[sb.sysid] = (sim.t_s, core.D.copy())
            time.sleep(0.01)
        assert mon.wait(timeout=30) == 0
        text = procs.log(mon)
        lines = {ln.split()[0]: ln for ln in text.splitlines() if ln.strip()[:1].isdigit()}
        assert set(lines) == {"1", "2"}, text
        for sysid in ("1", "2"):
            assert " SA " in lines[sysid] and "MISSION" in lines[sysid], text
        wait_for(lambda: all(len(v) > 100 for v in got.values()), 10.0, "controller internals")
        for sysid, recs in got.items():
            t = np.array([r["t_s"] for r in recs])
            assert np.all(np.diff(t) > 0)
            assert (len(t) - 1) / (t[-1] - t[0]) == pytest.approx(100.0, rel=0.05)
            r = recs[-1]
            assert r["flags"] & 1  # armed
            assert len(r["rbf_weight_norm"]) == 6 and len(r["dhat_pos_m_s2"]) == 3
            assert np.all(np.isfinite(r["pos_err_enu_m"]))
        # the record layout is the flight core's D, u, E in order
        sim, core, *_ = fleet[0]
        rec = np.zeros((1, CTRL_WIDTH))
        from autopilot.bus import SCHEMA_CTRL, encode_batch as enc
        rec[0, 1:1 + cl.N_DIAG] = core.D
        (d,) = decode_ctrl(enc(SCHEMA_CTRL, rec))
        np.testing.assert_array_equal(d["dhat_pos_m_s2"], core.D[cl.D_DHAT:cl.D_DHAT + 3])
        np.testing.assert_array_equal(d["rbf_weight_norm"], core.D[cl.D_WNORM:cl.D_WNORM + 6])
        assert d["saturated"] == core.D[cl.D_SAT]
    finally:
        for *_, sb, ab in fleet:
            sb.close()
            ab.close()
        sub.undeclare()
        obs.close()
