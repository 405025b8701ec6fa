"""The lockstep's bounded busy-wait (qball_common.spinwait): the back-off policy, the defaults,
and the autopilot's HIL wait over real UDP sockets on 127.0.0.1 with a budget."""
from __future__ import annotations

import math
import socket
import threading
import time

import pytest

from autopilot.hil import HilClient
from qball_common.spinwait import DEFAULT_SPIN_US, MAX_SKIP, SpinBudget, spin_budget_s


# --- the policy --------------------------------------------------------------------------------

def test_budget_zero_never_spins():
    b = SpinBudget(0.0)
    assert not any(b.take() for _ in range(10))
    assert b.describe() == "off"


def test_every_wait_spins_while_the_answers_come_in_time():
    b = SpinBudget(1e-4)
    for _ in range(100):
        assert b.take()
        b.hit()
    assert (b.hits, b.misses) == (100, 0)
    assert b.describe() == "100 us budget, 100 of 100 spun waits answered within it"


def spun_pattern(b: SpinBudget, n: int) -> str:
    """'s' for a wait that spins (and misses), '.' for one that blocks at once."""
    out = []
    for _ in range(n):
        if b.take():
            b.miss()
            out.append("s")
        else:
            out.append(".")
    return "".join(out)


def test_misses_back_off_1_3_7_waits_and_so_on():
    b = SpinBudget(1e-4)
    # spin, miss (skip 0), spin, miss (skip 1), spin, skip 3, spin, skip 7 ...
    expected = "s" + "s" + "." + "s" + "." * 3 + "s" + "." * 7 + "s" + "." * 15 + "s"
    assert spun_pattern(b, len(expected)) == expected


def test_the_back_off_is_capped():
    b = SpinBudget(1e-4)
    spun_pattern(b, 20_000)
    spins = spun_pattern(b, 5 * (MAX_SKIP + 1))
    assert spins.count("s") == 5  # one spin per MAX_SKIP + 1 waits, no longer gaps
    assert "." * (MAX_SKIP + 1) not in spins


def test_hits_halve_the_back_off():
    b = SpinBudget(1e-4)
    spun_pattern(b, 1 + 1 + 2 + 4)  # backoff is now 15
    while not b.take():
        pass
    b.hit()  # backoff 7
    assert b.take()
    b.miss()  # skips 7
    assert spun_pattern(b, 8) == "." * 7 + "s"


@pytest.mark.parametrize("bad", [-1e-6, math.nan, math.inf])
def test_a_bad_budget_is_refused(bad):
    with pytest.raises(ValueError, match="spin budget"):
        SpinBudget(bad)


def test_defaults_spin_only_unpaced():
    assert spin_budget_s(None, math.inf) == pytest.approx(DEFAULT_SPIN_US * 1e-6)
    assert spin_budget_s(None, 1.0) == 0.0
    assert spin_budget_s(None, 100.0) == 0.0
    assert spin_budget_s(0.0, math.inf) == 0.0
    assert spin_budget_s(5e-5, 1.0) == 5e-5


# --- the autopilot's wait for a frame, over real UDP ---------------------------------------

@pytest.fixture
def link():
    """(HilClient, the 'SITL' socket it is connected to)."""
    sitl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sitl.bind(("127.0.0.1", 0))
    sitl.settimeout(2.0)
    client = HilClient(sitl.getsockname(), bind=("127.0.0.1", 0))
    client.send_heartbeat()  # tells the 'SITL' where the client is
    _, addr = sitl.recvfrom(65535)
    yield client, sitl, addr
    client.close()
    sitl.close()


def test_a_datagram_already_there_is_taken_by_the_spin(link):
    client, sitl, addr = link
    client.set_wait_timeout(0.5)
    client.spin = SpinBudget(0.05)
    sitl.sendto(b"\x00" * 20, addr)  # not MAVLink: counted as bad, but it was received
    time.sleep(0.05)
    assert client.wait() is False  # no frame completed
    assert (client.spin.hits, client.spin.misses) == (1, 0)


def test_after_a_miss_the_wait_blocks_and_still_gets_the_datagram(link):
    client, sitl, addr = link
    client.set_wait_timeout(2.0)
    client.spin = SpinBudget(0.001)  # 1 ms: the datagram comes 200 ms later
    t = threading.Timer(0.2, lambda: sitl.sendto(b"\x00" * 20, addr))
    t.start()
    try:
        before = client.stats["bad"]
        t0 = time.monotonic()
        client.wait()
        waited = time.monotonic() - t0
    finally:
        t.join()
    assert (client.spin.hits, client.spin.misses) == (0, 1)
    assert client.stats["bad"] == before + 1  # the datagram was received by the blocking part
    assert waited >= 0.19  # it waited for it (a lower bound: the timer cannot fire earlier)


def test_a_silent_link_times_out_as_without_the_spin(link):
    client, _, _ = link
    client.set_wait_timeout(0.02)
    client.spin = SpinBudget(0.001)
    assert client.wait() is False
    assert client.spin.misses == 1
    assert client.wait() is False  # spins again (the first miss skips none) and times out
    assert client.spin.misses == 2
    assert client.wait() is False  # the back-off: blocks at once, and times out
    assert client.spin.misses == 2


@pytest.mark.parametrize("speed, spin_s, budget_s", [
    (math.inf, None, DEFAULT_SPIN_US * 1e-6),  # qball-autopilot --speed max
    (1.0, None, 0.0),  # paced: off
    (math.inf, 0.0, 0.0),  # --spin-us 0
    (4.0, 3e-4, 3e-4),  # --spin-us 300
])
def test_the_autopilot_takes_its_budget_from_speed_and_option(speed, spin_s, budget_s):
    from autopilot.app import Autopilot, AutopilotOptions
    ap = Autopilot(AutopilotOptions(gcs_port=0, gcs_outputs=[], speed_factor=speed,
                                    spin_wait_s=spin_s))
    try:
        assert ap.hil.spin.budget_s == pytest.approx(budget_s)
    finally:
        ap.finish()


def test_a_bad_autopilot_budget_is_refused_before_any_socket_opens():
    import os
    from autopilot.app import Autopilot, AutopilotOptions
    fds = len(os.listdir("/proc/self/fd"))
    with pytest.raises(ValueError, match="spin budget"):
        Autopilot(AutopilotOptions(gcs_port=0, gcs_outputs=[], spin_wait_s=-1.0))
    assert len(os.listdir("/proc/self/fd")) == fds  # no socket left open


@pytest.mark.parametrize("argv, expected", [
    (["--speed", "max"], None),  # one pair: each process's own default (on at --speed max)
    (["--speed", "max", "--count", "3"], "0"),  # pairs that share the cores: off
    (["--speed", "max", "--count", "3", "--spin-us", "150"], "150"),
    (["--spin-us", "0"], "0"),
])
def test_qball_stack_gives_its_pairs_the_spin_budget(argv, expected):
    from qball_flights import stack
    args = stack.build_parser().parse_args(argv)
    vehicles = stack.plan_vehicles(args, [0] * args.count)
    for v in vehicles:
        for child in stack.children_for(args, v):
            cmd = list(child.argv)
            if expected is None:
                assert "--spin-us" not in cmd
            else:
                assert cmd[cmd.index("--spin-us") + 1] == expected
