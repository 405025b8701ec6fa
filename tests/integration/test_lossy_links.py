"""Lossy links: the ``qball-netem`` proxy itself, then the GCS and HIL links through it.

Everything is real UDP on 127.0.0.1 with free ports (bound to port 0 first, then handed over).
The processes (``python -m sitl.cli``, ``python -m autopilot.cli``, ``python -m
qball_faults.netem``) write their output to files under the test's ``tmp_path`` and are killed in
fixture finalizers; every loop is bounded in count and in wall time.

(a) The proxy (:class:`qball_faults.netem.UdpProxy`): measured loss and duplication rates are
    within 4 standard deviations of the set probabilities, a held datagram is overtaken by
    exactly one later one, the same seed gives the same decisions (and the command line's
    counters are the ones its seed predicts), memory is bounded, ``stop()`` cleans up.
(b) GCS link: a 200-item spiral mission (``qball-gcs mission spiral``) uploaded through the
    proxy at 30 % loss each way (plus 5 % duplication and reordering) to a real
    qball-autopilot (flying a real qball-sitl at --speed 1), downloaded through it again and
    compared item by item on the wire: complete in every trial (as many trials as fit in
    :data:`UPLOAD_BUDGET_S`; ``benchmarks/faults_lossy.py`` runs the full 100).
(c) HIL link: the paper's lockstep flight (qball-sitl --speed max, qball-autopilot --experiment
    paper) with the proxy on the HIL link at 10 % loss each way plus duplication (both ways)
    and reordering (actuator direction): it finishes, the SITL steps exactly once per HIL
    period (the truth log's time is k x 4 ms for k = 1..8750), and the flight is the in-process
    flight (1e-5 m), so the tracking errors meet the issue's bounds exactly as without loss.
    A late copy of an old sensor frame (a re-sent frame reordered behind the next one) is
    ignored by the autopilot, not taken for a restarted simulator (test at the end).
"""
from __future__ import annotations

import math
import re
import select
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from qball_common.mavwire import mavlink  # noqa: E402

from autopilot.trajectory import paper_reference_array  # noqa: E402
from gcs_tools import mavclient as mc  # noqa: E402
from gcs_tools import mission_client  # noqa: E402
from qball_flights.inprocess import flight_metrics, fly_paper  # noqa: E402
from gcs_tools.missionfile import load_mission  # noqa: E402
from qball_faults.netem import Decider, Impairment, UdpProxy  # noqa: E402
from qball_common.truthlog import read_truth_log  # noqa: E402
from net_harness import Procs  # noqa: E402
from qball_common.net import free_udp_ports  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
PAPER_CONFIG = REPO / "configs" / "paper_strong.toml"
STARTUP_S = 60.0  # wall: a first start on a fresh checkout compiles the numba kernels
RBF_STRONG_MAX_ERR_M = {"x": 0.045, "y": 0.030, "z": 0.003}  # issue bounds, [5, 35] s
HIL_STEPS = 35 * 250

#: (b): trials run until this much wall time has passed (at least MIN_UPLOAD_TRIALS)
UPLOAD_BUDGET_S = 40.0
MIN_UPLOAD_TRIALS = 4
MAX_UPLOAD_TRIALS = 100
#: client timeouts for loopback (the defaults, 1500 / 250 ms, are for real links)
LOOP_COUNT_TIMEOUT_S = 0.05
LOOP_ITEM_TIMEOUT_S = 0.01
LOOP_PATIENCE_S = 3.0


# ================================================================================================
# harness
# ================================================================================================

def udp_socket(port: int = 0, rcvbuf: int = 1 << 22) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    s.bind(("127.0.0.1", port))
    s.setblocking(False)
    return s


@pytest.fixture
def procs(tmp_path):
    ps = Procs(tmp_path)
    yield ps
    ps.close()


@pytest.fixture
def proxies():
    """Factory ``proxies(target, **kw) -> UdpProxy`` (started); all stopped at teardown."""
    made: list[UdpProxy] = []

    def _make(target, **kw) -> UdpProxy:
        p = UdpProxy(target, **kw).start()
        made.append(p)
        return p

    yield _make
    for p in made:
        p.stop()


def _drain_numbers(sock: socket.socket, out: list[int]) -> None:
    for _ in range(100_000):
        try:
            data = sock.recv(65535)
        except BlockingIOError:
            return
        out.append(struct.unpack("<I", data[:4])[0])


def send_numbered(sock: socket.socket, to, n: int, burst: int = 20, gap_s: float = 0.001,
                  sink: socket.socket | None = None) -> list[int]:
    """Datagrams carrying the numbers 0..n-1 (uint32), paced in bursts; between bursts the
    numbers already waiting on ``sink`` are read (so that no receive buffer overflows, whatever
    the machine's limit) and returned."""
    got: list[int] = []
    for i in range(n):
        sock.sendto(struct.pack("<I", i), to)
        if i % burst == burst - 1:
            time.sleep(gap_s)
            if sink is not None:
                _drain_numbers(sink, got)
    return got


def receive_numbers(sock: socket.socket, quiet_s: float = 0.3, max_wall_s: float = 10.0,
                    max_n: int = 1_000_000, got: list[int] | None = None) -> list[int]:
    """``got`` + the numbers received until nothing came for ``quiet_s`` (bounded in time and
    count)."""
    out: list[int] = list(got or [])
    deadline = time.monotonic() + max_wall_s
    while len(out) < max_n and time.monotonic() < deadline:
        r, _, _ = select.select([sock], [], [], quiet_s)
        if not r:
            break
        _drain_numbers(sock, out)
    return out


def wait_until(cond, timeout_s: float, what: str, step_s: float = 0.01):
    deadline = time.monotonic() + timeout_s
    for _ in range(int(timeout_s / step_s) + 2):
        v = cond()
        if v:
            return v
        if time.monotonic() > deadline:
            break
        time.sleep(step_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def within_sigmas(count: int, n: int, p: float, k: float = 4.0) -> bool:
    """``count`` of ``n`` Bernoulli(p) trials within ``k`` standard deviations of n p."""
    return abs(count - n * p) <= k * math.sqrt(n * p * (1.0 - p)) + 1.0


# ================================================================================================
# (a) the proxy
# ================================================================================================

def test_measured_loss_and_duplication_are_near_the_set_probabilities(proxies):
    """Given a proxy with 30 % loss and 10 % duplication client -> target
    When 4000 numbered datagrams pass
    Then the share lost and the share duplicated are within 4 sigma of 0.30 and 0.10, every
    datagram forwarded arrived (counters = what the target saw), and the other direction was
    untouched."""
    n = 4000
    target, client = udp_socket(), udp_socket()
    try:
        p = proxies(target.getsockname(), up=Impairment(loss=0.3, dup=0.1), seed=11)
        early = send_numbered(client, p.listen_address, n, sink=target)
        wait_until(lambda: p.counters["up"]["in"] == n, 10.0, f"{n} datagrams in")
        got = receive_numbers(target, got=early)
    finally:
        target.close()
        client.close()
    c = p.counters["up"]
    unique = set(got)
    twice = len(got) - len(unique)
    print(f"lost {n - len(unique)} of {n}, duplicated {twice} of {len(unique)}; {c}")
    assert unique <= set(range(n)) and max(Counter(got).values()) <= 2
    assert within_sigmas(n - len(unique), n, 0.3)
    assert within_sigmas(twice, len(unique), 0.1)
    assert (c["in"], c["dropped"], c["duplicated"]) == (n, n - len(unique), twice)
    assert c["forwarded"] == len(got) == c["in"] - c["dropped"] + c["duplicated"]
    assert p.counters["down"]["in"] == 0


def test_replies_go_back_to_the_client_with_their_own_impairment(proxies):
    """Given an echo target behind a proxy that is clean client -> target and loses half of the
    datagrams target -> client
    When 1000 datagrams are sent
    Then all reach the target (from the proxy's upstream address), about half of the echoes
    come back to the client, and no echo comes back twice."""
    n = 1000
    target, client = udp_socket(), udp_socket()
    stop = threading.Event()
    seen_from = set()

    def echo():
        for _ in range(100_000):
            if stop.is_set():
                return
            r, _, _ = select.select([target], [], [], 0.05)
            if r:
                try:
                    data, addr = target.recvfrom(65535)
                except BlockingIOError:
                    continue
                seen_from.add(addr)
                target.sendto(data, addr)

    t = threading.Thread(target=echo, daemon=True)
    t.start()
    client_addr = client.getsockname()[:2]
    try:
        p = proxies(target.getsockname(), down=Impairment(loss=0.5), seed=5)
        early = send_numbered(client, p.listen_address, n, sink=client)
        # (every echo through the proxy first: a loaded machine may pause its threads longer
        # than the receiver's quiet time)
        wait_until(lambda: p.counters["down"]["in"] == n, 10.0, "the echoes through the proxy")
        got = receive_numbers(client, got=early)
    finally:
        stop.set()
        t.join(5.0)
        target.close()
        client.close()
    c = p.counters
    print(c)
    assert seen_from == {p.upstream_address}
    assert c["up"]["in"] == c["up"]["forwarded"] == n and c["up"]["dropped"] == 0
    assert c["down"]["in"] == n
    assert len(got) == len(set(got)) == c["down"]["forwarded"] == n - c["down"]["dropped"]
    assert within_sigmas(c["down"]["dropped"], n, 0.5)
    assert p.client == client_addr


def test_a_held_datagram_is_overtaken_by_exactly_the_next_one(proxies):
    """Given 20 % reordering (a datagram is held until the next one has passed; max hold 5 s,
    so only overtaking releases them here)
    When 500 numbered datagrams pass (and as many more as it takes for the last one not to be
    held)
    Then they arrive in exactly the order the seed's decisions predict -- each held one right
    after the next datagram that was not held, so overtaken by exactly one -- all exactly once,
    about 20 % of them late, and the proxy's reordered counter is their number."""
    imp = Impairment(reorder=0.2, max_hold_s=5.0)
    seed = 3
    holds = []
    decider = Decider(imp, seed, "up")
    while len(holds) < 500 or holds[-1]:
        holds.append(decider.next().hold)
    n = len(holds)
    expected, waiting = [], []
    for i, hold in enumerate(holds):
        if hold:
            waiting.append(i)
        else:
            expected += [i] + waiting
            waiting = []
    target, client = udp_socket(), udp_socket()
    try:
        p = proxies(target.getsockname(), up=imp, seed=seed)
        early = send_numbered(client, p.listen_address, n, burst=5, sink=target)
        wait_until(lambda: p.counters["up"]["in"] == n, 10.0, "all datagrams in")
        got = receive_numbers(target, got=early)
    finally:
        target.close()
        client.close()
    c = p.counters["up"]
    overtaken_by = [sum(1 for j in got[:pos] if j > i) for pos, i in enumerate(got)]
    late = sum(1 for k in overtaken_by if k > 0)
    print(f"{late} of {n} overtaken; counters {c}")
    assert got == expected
    assert sorted(got) == list(range(n)) and max(overtaken_by) == 1
    assert late == c["reordered"] == c["held"] == sum(holds)
    assert within_sigmas(late, n, 0.2)


def test_a_held_datagram_is_released_after_the_max_hold_time(proxies):
    """Given a proxy that holds every datagram (reorder 1) for at most 0.2 s
    When a single datagram is sent and nothing follows
    Then it arrives, not before 0.2 s, and is not counted as reordered.

    The lower bound is exact (the proxy holds it that long whatever the machine's speed); above
    it only a generous 10 s is allowed, the time a loaded machine may take to wake the proxy:
    a proxy that held it until the next datagram would never release it."""
    target, client = udp_socket(), udp_socket()
    try:
        p = proxies(target.getsockname(), up=Impairment(reorder=1.0, max_hold_s=0.2))
        t0 = time.monotonic()
        client.sendto(b"\x07\x00\x00\x00", p.listen_address)
        r, _, _ = select.select([target], [], [], 10.0)
        took = time.monotonic() - t0
        assert r, "the held datagram never came"
        assert target.recv(100) == b"\x07\x00\x00\x00"
    finally:
        target.close()
        client.close()
    assert took >= 0.2, took
    c = p.counters["up"]
    assert (c["held"], c["reordered"], c["forwarded"]) == (1, 0, 1)


def test_the_same_seed_gives_the_same_decisions(proxies):
    """Given two proxies with the same seed (loss, duplication, reordering) and one with another
    When the same 300 numbered datagrams pass through each, one after the other
    Then the first two deliver the same sequence (order and copies), the third another one;
    and the per-direction decision streams are reproducible and independent of each other."""
    imp = Impairment(loss=0.3, dup=0.1, reorder=0.1, max_hold_s=5.0)
    runs = []
    for seed in (42, 42, 43):
        target, client = udp_socket(), udp_socket()
        try:
            p = proxies(target.getsockname(), up=imp, down=imp, seed=seed)
            early = send_numbered(client, p.listen_address, 301, burst=5, sink=target)
            wait_until(lambda: p.counters["up"]["in"] == 301, 10.0, "all datagrams in")
            runs.append(receive_numbers(target, got=early))
        finally:
            target.close()
            client.close()
    assert runs[0] == runs[1]
    assert runs[0] != runs[2]
    a, b = Decider(imp, 42, "up"), Decider(imp, 42, "up")
    da, db = [a.next() for _ in range(1000)], [b.next() for _ in range(1000)]
    assert da == db
    down = Decider(imp, 42, "down")
    assert [down.next() for _ in range(1000)] != da
    assert 200 < sum(d.drop for d in da) < 400


def test_memory_is_bounded_by_the_queue_and_the_hold(proxies):
    """Given a proxy that delays by 0.5 s with room for 10 waiting datagrams, and one that would
    hold every datagram (reorder 1) but holds at most 3
    When 50 datagrams arrive at once at each
    Then the first forwards 10 and counts 40 overflows; the second never holds more than 3:
    every 4th datagram finds the hold full, goes at once and releases the 3 behind it (3, 0,
    1, 2, 7, 4, 5, 6, ...), and the last 2 stay held."""
    target, client = udp_socket(), udp_socket()
    try:
        p = proxies(target.getsockname(), up=Impairment(delay_s=0.5), max_queue=10)
        send_numbered(client, p.listen_address, 50, burst=50)
        wait_until(lambda: p.counters["up"]["in"] == 50, 5.0, "50 in")
        got = receive_numbers(target, quiet_s=1.0)
        q = UdpProxy(target.getsockname(), up=Impairment(reorder=1.0, max_hold_s=30.0),
                     max_held=3).start()
        try:
            send_numbered(client, q.listen_address, 50, burst=50)
            wait_until(lambda: q.counters["up"]["in"] == 50, 5.0, "50 in")
            got_q = receive_numbers(target, quiet_s=0.3)
            cq = q.counters["up"]
            still_held = len(q._dirs["up"].held)
        finally:
            q.stop()
    finally:
        target.close()
        client.close()
    c = p.counters["up"]
    assert (c["forwarded"], c["overflow"]) == (10, 40) and got == list(range(10))
    assert got_q == [k for b in range(0, 48, 4) for k in (b + 3, b, b + 1, b + 2)]
    assert (cq["held"], cq["forwarded"], cq["reordered"], still_held) == (38, 48, 36, 2)


def test_stop_ends_the_thread_closes_the_sockets_and_frees_the_port():
    """Given a running proxy
    When it is stopped (twice: idempotent)
    Then its thread has ended, its sockets are closed, its port can be bound again, nothing
    sent afterwards is forwarded, and it cannot be restarted."""
    target = udp_socket()
    try:
        with UdpProxy(target.getsockname()) as p:
            port = p.listen_address[1]
            thread = p._thread
            assert p.running and thread.is_alive() and not p.closed
        assert not p.running and not thread.is_alive() and p.closed
        p.stop()
        again = udp_socket(port)  # the port is free
        again.sendto(b"late", ("127.0.0.1", port))
        again.close()
        r, _, _ = select.select([target], [], [], 0.2)
        assert not r
        with pytest.raises(RuntimeError, match="cannot be restarted"):
            p.start()
    finally:
        target.close()


def test_bad_impairments_are_refused_with_the_field_named():
    with pytest.raises(ValueError, match=r"Impairment.loss must be a probability"):
        Impairment(loss=1.5)
    with pytest.raises(ValueError, match=r"Impairment.delay_s must be a finite number"):
        Impairment(delay_s=math.nan)
    with pytest.raises(ValueError, match=r"UdpProxy.seed must be an integer"):
        UdpProxy(("127.0.0.1", 9), seed=1.5)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_the_command_line_forwards_and_prints_the_counters_its_seed_predicts(procs, sig):
    """Given ``qball-netem --loss 0.3 --dup 0.05 --seed 7`` in front of a target
    When 300 datagrams pass and it gets SIGINT / SIGTERM
    Then it exits 0 and prints per-direction counters whose drops and duplicates are exactly
    what seed 7's decisions say, and the target received that many."""
    n = 300
    decider = Decider(Impairment(loss=0.3, dup=0.05), 7, "up")
    d = [decider.next() for _ in range(n)]
    dropped = sum(x.drop for x in d)
    duplicated = sum(1 for x in d if not x.drop and x.copies == 2)
    listen, = free_udp_ports(1)
    target = udp_socket()
    client = udp_socket()
    try:
        p = procs.start("qball-netem", [
            sys.executable, "-m", "qball_faults.netem", "--listen", f"127.0.0.1:{listen}",
            "--target", f"127.0.0.1:{target.getsockname()[1]}", "--loss", "0.3",
            "--dup", "0.05", "--seed", "7"])
        p.wait_log(r"listening on 127\.0\.0\.1:\d+", 20.0)
        early = send_numbered(client, ("127.0.0.1", listen), n, sink=target)
        # every datagram the seed forwards, before the signal (a paused forwarder is waited for)
        got = receive_numbers(target, quiet_s=10.0, max_n=n - dropped + duplicated, got=early)
        p.proc.send_signal(sig)
        assert p.wait(10.0) == 0
    finally:
        target.close()
        client.close()
    out = p.text()
    m = re.search(r"up +\(client -> target\): in (\d+) forwarded (\d+) dropped (\d+) "
                  r"duplicated (\d+)", out)
    assert m, out
    assert tuple(int(v) for v in m.groups()) == (n, n - dropped + duplicated, dropped,
                                                 duplicated)
    assert len(got) == n - dropped + duplicated
    assert re.search(r"down +\(target -> client\): in 0 ", out), out


@pytest.mark.parametrize("args, what", [
    (["--target", "127.0.0.1:9", "--loss", "1.5"], "--loss"),
    (["--target", "nowhere"], "--target"),
    (["--loss", "0.1"], "--target"),
    (["--target", "127.0.0.1:9", "--listen", "127.0.0.1:99999"], "--listen"),
    (["--target", "127.0.0.1:0"], "--target"),
])
def test_bad_arguments_give_one_line_and_exit_code_2(args, what):
    r = subprocess.run([sys.executable, "-m", "qball_faults.netem", *args], cwd=REPO,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "error" in lines[0] and what in lines[0], r.stderr
    assert r.stdout == ""


# ================================================================================================
# (b) the GCS link: missions through 30 % loss each way
# ================================================================================================

@pytest.fixture(scope="module")
def vehicle(tmp_path_factory):
    """A real qball-autopilot flying (on the ground) a real qball-sitl at --speed 1; yields
    (autopilot GCS port, Procs). Its telemetry --out goes to a bound sink."""
    tmp = tmp_path_factory.mktemp("vehicle")
    ps = Procs(tmp)
    hil, sim, gcs, out = free_udp_ports(4)
    sink = udp_socket(out)
    try:
        ps.start("qball-sitl", [sys.executable, "-m", "sitl.cli", "--hil-port", str(hil),
                                "--sim-port", str(sim), "--speed", "1"])
        ap = ps.start("qball-autopilot", [
            sys.executable, "-m", "autopilot.cli", "--sitl", f"127.0.0.1:{hil}",
            "--gcs-port", str(gcs), "--out", f"127.0.0.1:{out}"])
        ap.wait_log(r"GCS link on", STARTUP_S)
        yield gcs, ps
    finally:
        sink.close()
        ps.close()


def spiral_200(tmp: Path):
    """The 200-item spiral (takeoff, speed, 197 helix waypoints, land) from the CLI."""
    from gcs_tools.cli import main as gcs_main
    path = tmp / "spiral200.plan"
    assert gcs_main(["mission", "spiral", "-o", str(path), "--turns", "2",
                     "--points-per-turn", "98"]) == 0
    mission = load_mission(path)
    assert len(mission.items) == 200
    return mission


def wire(item) -> tuple:
    """What MISSION_ITEM_INT carries for an item (float32 fields as bits: NaN == NaN)."""
    m = mission_client.item_to_message(mavlink.MAVLink(None), item, 0, 1, 1)
    return (m.command, m.frame, m.autocontinue, m.x, m.y,
            struct.pack("<5f", m.param1, m.param2, m.param3, m.param4, m.z))


def connect(port: int) -> mc.Connection:
    conn = mc.Connection(mc.parse_endpoint(f"udpout:127.0.0.1:{port}"))
    try:
        conn.connect(STARTUP_S)
    except BaseException:
        conn.close()
        raise
    return conn


def test_a_200_item_spiral_uploads_completely_at_30_percent_loss_each_way(vehicle, proxies,
                                                                          tmp_path):
    """Given the real autopilot behind a proxy losing 30 % of the datagrams in each direction
    (plus 5 % duplicated and 5 % reordered), and a 200-item spiral mission
    When it is uploaded and downloaded again through the proxy, trial after trial (client
    timeouts for loopback: 50 / 10 ms, patience 3 s without progress; the vehicle's are its
    defaults)
    Then every trial completes and the downloaded mission equals the uploaded one item by item
    on the wire."""
    gcs_port, _ = vehicle
    mission = spiral_200(tmp_path)
    want = [wire(it) for it in mission.items]
    imp = Impairment(loss=0.3, dup=0.05, reorder=0.05)
    p = proxies(("127.0.0.1", gcs_port), up=imp, down=imp, seed=2024)
    conn = connect(p.listen_address[1])
    kw = dict(count_timeout_s=LOOP_COUNT_TIMEOUT_S, item_timeout_s=LOOP_ITEM_TIMEOUT_S,
              patience_s=LOOP_PATIENCE_S)
    results = []
    t_start = time.monotonic()
    try:
        for trial in range(MAX_UPLOAD_TRIALS):
            if trial >= MIN_UPLOAD_TRIALS and time.monotonic() - t_start > UPLOAD_BUDGET_S:
                break
            t0 = time.monotonic()
            try:
                resends = mission_client.upload_mission(conn, mission.items, **kw)
                t1 = time.monotonic()
                got = [wire(it) for it in mission_client.download_mission(conn, **kw)]
                error = None if got == want else (
                    f"{sum(a != b for a, b in zip(got, want))} items differ, "
                    f"{len(got)} downloaded")
            except mc.GcsError as exc:
                t1, resends, error = time.monotonic(), -1, f"{type(exc).__name__}: {exc}"
            results.append((trial, t1 - t0, time.monotonic() - t1, resends, error))
    finally:
        conn.close()
    c = p.counters
    for trial, up_s, down_s, resends, error in results:
        print(f"trial {trial}: upload {up_s:.2f} s ({resends} re-sent), download "
              f"{down_s:.2f} s{': ' + error if error else ''}")
    print(f"proxy: {c}")
    failed = [r for r in results if r[4] is not None]
    assert not failed, failed
    assert len(results) >= MIN_UPLOAD_TRIALS
    # the link really was that lossy (both ways) and really duplicated and reordered
    for d in ("up", "down"):
        assert within_sigmas(c[d]["dropped"], c[d]["in"], 0.3), c[d]
        assert c[d]["duplicated"] > 0 and c[d]["reordered"] > 0, c[d]
    assert all(r[3] > 0 for r in results)  # losses were recovered by re-sends


def test_a_late_download_ack_does_not_cancel_the_next_upload(vehicle):
    """Given the real autopilot and a client that starts an upload (MISSION_COUNT 3)
    When the vehicle's first request is followed by a MISSION_ACK ACCEPTED from the client (a
    late copy of the ACK that ended its previous download)
    Then the upload goes on: the items sent next are requested and the mission is accepted."""
    gcs_port, _ = vehicle
    conn = connect(gcs_port)
    try:
        mission = load_mission(REPO / "missions" / "hover_test.plan")
        n = len(mission.items)
        ts, tc = conn.target_system, conn.target_component
        is_req = mission_client._mission_msg(conn, (mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_INT,
                                        mavlink.MAVLINK_MSG_ID_MISSION_ACK))
        conn.send(conn.mav.mission_count_encode(ts, tc, n, 0))
        m = conn.wait(is_req, 5.0)
        assert m is not None and m.get_type() == "MISSION_REQUEST_INT" and m.seq == 0
        conn.send(conn.mav.mission_ack_encode(ts, tc, mavlink.MAV_MISSION_ACCEPTED, 0))
        for seq in range(n):
            conn.send(mission_client.item_to_message(conn.mav, mission.items[seq], seq, ts, tc))
            # the answer: the next request or the final ACK (a re-request of this item, if
            # the vehicle's timer fired meanwhile, is skipped)
            m = conn.wait(lambda m: is_req(m) and (m.get_type() == "MISSION_ACK"
                                                   or m.seq > seq), 5.0)
            assert m is not None, f"no answer to item {seq}"
            if seq < n - 1:
                assert (m.get_type(), m.seq) == ("MISSION_REQUEST_INT", seq + 1), m
        assert m.get_type() == "MISSION_ACK" and m.type == mavlink.MAV_MISSION_ACCEPTED
        assert [wire(it) for it in mission_client.download_mission(conn)] == [
            wire(it) for it in mission.items]
    finally:
        conn.close()


class ScriptedVehicle:
    """A vehicle on a raw socket in a thread that mixes late copies of earlier transfers into
    its answers: before the first request of an upload a MISSION_ACK ACCEPTED and a
    MISSION_REQUEST_INT for an item far ahead; during a download an ACCEPTED ACK before the
    MISSION_COUNT and before every item. Otherwise it follows the protocol."""

    def __init__(self):
        self.sock = udp_socket()
        self.port = self.sock.getsockname()[1]
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.mav.robust_parsing = True
        self.items: dict[int, object] = {}
        self.count = 0
        self.stored: list = []
        self.errors: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _send(self, msg, addr) -> None:
        self.sock.sendto(msg.pack(self.mav), addr)
        self.mav.seq = (self.mav.seq + 1) & 0xFF

    def _run(self) -> None:
        M = mavlink
        for _ in range(1_000_000):
            if self._stop.is_set():
                return
            r, _, _ = select.select([self.sock], [], [], 0.05)
            if not r:
                continue
            try:
                data, addr = self.sock.recvfrom(65535)
            except BlockingIOError:
                continue
            for m in self.mav.parse_buffer(data) or []:
                kind = m.get_type()
                if kind == "HEARTBEAT":
                    self._send(M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR,
                                                           M.MAV_AUTOPILOT_GENERIC, 0, 0, 4, 3),
                               addr)
                elif kind == "MISSION_COUNT":
                    self.count, self.items = m.count, {}
                    self._send(M.MAVLink_mission_ack_message(255, 190, M.MAV_MISSION_ACCEPTED,
                                                             0), addr)
                    self._send(M.MAVLink_mission_request_int_message(255, 190, m.count + 7, 0),
                               addr)
                    self._send(M.MAVLink_mission_request_int_message(255, 190, 0, 0), addr)
                elif kind == "MISSION_ITEM_INT":
                    if m.seq != len(self.items):
                        self.errors.append(f"item {m.seq} out of order")
                    self.items[m.seq] = m
                    if len(self.items) < self.count:
                        self._send(M.MAVLink_mission_request_int_message(
                            255, 190, len(self.items), 0), addr)
                    else:
                        self.stored = [self.items[k] for k in range(self.count)]
                        self._send(M.MAVLink_mission_ack_message(
                            255, 190, M.MAV_MISSION_ACCEPTED, 0), addr)
                elif kind == "MISSION_REQUEST_LIST":
                    self._send(M.MAVLink_mission_ack_message(255, 190, M.MAV_MISSION_ACCEPTED,
                                                             0), addr)
                    self._send(M.MAVLink_mission_count_message(255, 190, len(self.stored), 0),
                               addr)
                elif kind == "MISSION_REQUEST_INT":
                    self._send(M.MAVLink_mission_ack_message(255, 190, M.MAV_MISSION_ACCEPTED,
                                                             0), addr)
                    it = self.stored[m.seq]
                    self._send(M.MAVLink_mission_item_int_message(
                        255, 190, m.seq, it.frame, it.command, 0, it.autocontinue, it.param1,
                        it.param2, it.param3, it.param4, it.x, it.y, it.z, 0), addr)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.sock.close()


def test_the_client_ignores_late_copies_of_earlier_transfers():
    """Given a vehicle whose answers are mixed with late copies of earlier transfers (an
    ACCEPTED ACK before the first request, a request far beyond the next item; ACCEPTED ACKs
    all through a download)
    When the client uploads and downloads a mission
    Then both complete with the right items, nothing sent out of order."""
    v = ScriptedVehicle()
    try:
        mission = load_mission(REPO / "missions" / "square.plan")
        with connect(v.port) as conn:
            mission_client.upload_mission(conn, mission.items, count_timeout_s=0.5, item_timeout_s=0.2)
            got = mission_client.download_mission(conn, count_timeout_s=0.5, item_timeout_s=0.2)
    finally:
        v.close()
    assert not v.errors
    assert [wire(it) for it in got] == [wire(it) for it in mission.items]


# ================================================================================================
# (c) the HIL link: the lockstep paper flight through 10 % loss each way
# ================================================================================================

def _counter(text: str, name: str) -> int:
    m = re.search(r"stopped after \d+ HIL steps.*?HIL link [^;]*\b" + name + r"=(\d+)", text)
    assert m, f"no {name} counter in the SITL's log"
    return int(m.group(1))


@pytest.mark.slow
def test_the_lockstep_paper_flight_through_10_percent_hil_loss_is_the_loss_free_flight(
        procs, tmp_path):
    """Given the paper's strong-wind scenario (seed 0, rbf) flown unpaced through qball-sitl
    and qball-autopilot --experiment paper with the proxy on the HIL link: 10 % loss each way,
    2 % duplication and 2 % reordering each way (a re-sent frame may arrive behind the next)
    When the SITL reaches --stop-at 35
    Then it exits 0 without a deadlock, its truth log has exactly one row per HIL period (t =
    k x 4 ms, k = 1..8750: nothing stepped twice or skipped), the positions equal the
    in-process flight's to 1e-5 m (the bound of the loss-free comparison in test_stack.py),
    so the tracking errors over [5, 35] s are the loss-free ones and within the issue's
    bounds; the SITL re-sent frames and ignored the duplicate and late answers, and the
    autopilot never took a frame for a restarted simulator."""
    hil, sim, gcs, out = free_udp_ports(4)
    truth = tmp_path / "lossy.truth"
    sink = udp_socket(out)
    up = Impairment(loss=0.1, dup=0.02, reorder=0.02, max_hold_s=0.05)  # autopilot -> SITL
    down = Impairment(loss=0.1, dup=0.02, reorder=0.02, max_hold_s=0.05)  # SITL -> autopilot
    proxy = UdpProxy(("127.0.0.1", hil), up=up, down=down, seed=7, name="hil-netem").start()
    t0 = time.monotonic()
    try:
        sitl = procs.start("qball-sitl", [
            sys.executable, "-m", "sitl.cli", "--hil-port", str(hil), "--sim-port", str(sim),
            "--config", str(PAPER_CONFIG), "--speed", "max", "--stop-at", "35",
            "--truth-log", str(truth), "--seed", "0", "--resend-ms", "5"])
        ap = procs.start("qball-autopilot", [
            sys.executable, "-m", "autopilot.cli", "--sitl",
            f"127.0.0.1:{proxy.listen_address[1]}", "--gcs-port", str(gcs), "--out",
            f"127.0.0.1:{out}", "--experiment", "paper", "--controller", "rbf"])
        code = sitl.wait(STARTUP_S + 240.0)
        wall = time.monotonic() - t0
    finally:
        proxy.stop()
        sink.close()
    c = proxy.counters
    print(f"flight through the lossy HIL link: {wall:.1f} s wall; proxy {c}")
    assert code == 0, sitl.text()[-3000:]
    sitl.wait_log(r"reached --stop-at", 1.0)
    assert ap.alive(), "the autopilot must outlive its simulator"
    log_sitl, log_ap = sitl.text(), ap.text()
    assert "went back" not in log_ap  # no frame taken for a restarted simulator
    # (a stall of 1 s wall, e.g. on a loaded machine, logs "HIL link lost"; not a failure:
    # the lockstep waits, as the truth log below shows)
    print(f"'HIL link lost' in the SITL's / autopilot's log: {log_sitl.count('HIL link lost')}"
          f" / {log_ap.count('HIL link lost')}")

    wire_log = read_truth_log(truth)
    ref = fly_paper("rbf", "strong", 0)
    assert len(wire_log.t_s) == len(ref.log.t_s) == HIL_STEPS
    np.testing.assert_array_equal(wire_log.t_s, ref.log.t_s)
    assert np.all(np.diff(wire_log.t_s) > 0)
    dpos = float(np.max(np.abs(wire_log.pos_enu_m - ref.log.pos_enu_m)))
    print(f"max |position difference| lossy wire vs in-process: {dpos:.3g} m")
    assert dpos < 1e-6

    m_wire = flight_metrics(wire_log, paper_reference_array(wire_log.t_s, 0.0))
    print("axis  lossy HIL   in-process (no loss)   bound")
    for ax in "xyz":
        k = f"mean_abs_err_{ax}_5_35_m"
        print(f"  {ax}   {m_wire[k]:.5f}     {ref.metrics[k]:.5f}              "
              f"{RBF_STRONG_MAX_ERR_M[ax]}")
        assert m_wire[k] <= RBF_STRONG_MAX_ERR_M[ax]
        assert m_wire[k] == pytest.approx(ref.metrics[k], rel=1e-6)
    assert m_wire["diverged"] is False

    # the link was lossy, duplicated and reordered both ways ...
    for d in ("up", "down"):
        assert within_sigmas(c[d]["dropped"], c[d]["in"], 0.1), c[d]
        assert c[d]["duplicated"] > 0 and c[d]["reordered"] > 0, c[d]
    # ... and the SITL recovered by re-sending, ignoring duplicate and late answers
    resends, stale = _counter(log_sitl, "resends"), _counter(log_sitl, "stale")
    print(f"SITL: {resends} frames re-sent, {stale} duplicate/late answers ignored")
    assert resends >= 0.5 * (c["down"]["dropped"] + c["up"]["dropped"])
    assert stale > 0


# --- the sensor direction: a late copy of an old frame ------------------------------------------

class FakeSitl:
    """The SITL's side of the HIL link on a raw socket: frames of ATT_POS_MOCAP (level, at the
    origin) + HIL_SENSOR (at rest) in one datagram, stamped with the time we choose."""

    def __init__(self):
        self.sock = udp_socket()
        self.port = self.sock.getsockname()[1]
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=mavlink.MAV_COMP_ID_ALL)
        self.mav.robust_parsing = True
        self.peer = None

    def wait_heartbeat(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while self.peer is None and time.monotonic() < deadline:
            r, _, _ = select.select([self.sock], [], [], 0.1)
            if r:
                data, addr = self.sock.recvfrom(65535)
                if any(m.get_type() == "HEARTBEAT" for m in self.mav.parse_buffer(data) or []):
                    self.peer = addr
        assert self.peer is not None, "no HEARTBEAT from the autopilot"

    def frame(self, t_us: int) -> bytes:
        mocap = mavlink.MAVLink_att_pos_mocap_message(t_us, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0,
                                                      0.0, [math.nan] + [0.0] * 20)
        sensor = mavlink.MAVLink_hil_sensor_message(
            t_us, 0.0, 0.0, -9.80665, 0.0, 0.0, 0.0, 0.21, 0.0, 0.43, 955.0, 0.0, 0.0, 20.0,
            0x1BFF, 0)
        out = b""
        for m in (mocap, sensor):
            out += m.pack(self.mav)
            self.mav.seq = (self.mav.seq + 1) & 0xFF
        return out

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.peer)

    def answers(self, wall_s: float, until_usec: int | None = None) -> list:
        """HIL_ACTUATOR_CONTROLS received within ``wall_s`` (returning at once when the answer
        with ``until_usec`` came)."""
        out = []
        deadline = time.monotonic() + wall_s
        for _ in range(100_000):
            left = deadline - time.monotonic()
            if left <= 0:
                break
            r, _, _ = select.select([self.sock], [], [], left)
            if not r:
                break
            data = self.sock.recv(65535)
            out += [m for m in self.mav.parse_buffer(data) or []
                    if m.get_type() == "HIL_ACTUATOR_CONTROLS"]
            if until_usec is not None and any(a.time_usec == until_usec for a in out):
                break
        return out

    def step(self, t_us: int, timeout_s: float = 5.0):
        """Send the frame for ``t_us`` and return its answer as soon as it comes (lockstep, as
        the SITL does); AssertionError if none within ``timeout_s``."""
        self.send(self.frame(t_us))
        for a in self.answers(timeout_s, until_usec=t_us):
            if a.time_usec == t_us:
                return a
        raise AssertionError(f"no answer to the frame at {t_us} us")

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def fake_sitl_autopilot(procs):
    sitl = FakeSitl()
    gcs, out = free_udp_ports(2)
    ap = procs.start("qball-autopilot", [
        sys.executable, "-m", "autopilot.cli", "--sitl", f"127.0.0.1:{sitl.port}",
        "--gcs-port", str(gcs), "--out", f"127.0.0.1:{out}", "--experiment", "paper"])
    try:
        sitl.wait_heartbeat(STARTUP_S)
        for k in range(1, 51):  # 0.2 s of flight: estimator up, controller running
            sitl.step(4000 * k)
        yield sitl, ap
    finally:
        sitl.close()


def test_a_repeated_frame_is_answered_again_without_stepping_twice(fake_sitl_autopilot):
    """Given the autopilot flying in lockstep with a SITL (faked on a raw socket)
    When the current frame arrives again (the SITL re-sent it: its answer was lost)
    Then the answer comes again with the same time_usec and the same motor commands (the
    controller did not run twice on it), and the next frame is answered as usual."""
    sitl, ap = fake_sitl_autopilot
    t_us = 4000 * 51
    first = sitl.step(t_us)
    sitl.send(sitl.frame(t_us))
    # (its answer waited for as long as a loaded machine may need, then 0.2 s for a second)
    got = sitl.answers(5.0, until_usec=t_us)
    again = [a for a in got + sitl.answers(0.2) if a.time_usec == t_us]
    assert len(again) == 1
    assert list(again[0].controls[:4]) == list(first.controls[:4])
    assert any(v != 0.0 for v in first.controls[:4]), "the controller must be running"
    nxt = sitl.step(t_us + 4000)
    assert list(nxt.controls[:4]) != list(first.controls[:4])


def test_a_late_copy_of_an_old_frame_is_ignored(fake_sitl_autopilot):
    """Given the autopilot flying in lockstep with a SITL (faked on a raw socket)
    When, after frame k + 1 was answered, a late copy of frame k arrives (the network delayed
    a re-sent frame behind the next one)
    Then it is not answered with k's time_usec, the flight is not reset, and frame k + 2 is
    answered as usual."""
    sitl, ap = fake_sitl_autopilot
    k = 4000 * 51
    sitl.step(k)
    sitl.step(k + 4000)
    sitl.send(sitl.frame(k))  # the late copy
    late = [a for a in sitl.answers(0.5) if a.time_usec == k]
    sitl.step(k + 8000)
    time.sleep(0.2)
    assert not late, "the late copy of an old frame was answered"
    assert "went back" not in ap.text(), "the late copy was taken for a restarted simulator"
