"""Which UDP ports are bound (qball_common.net.udp_ports_bound / wait_udp_bound): the
launchers start an autopilot only once its simulator bound the free ports planned for it."""
from __future__ import annotations

import socket
import sys
import threading

import pytest

from qball_common.net import free_udp_ports, udp_ports_bound, wait_udp_bound

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="reads /proc/net/udp")


def test_a_bound_socket_is_seen_and_a_closed_one_is_not():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    try:
        assert port in udp_ports_bound()
    finally:
        s.close()
    assert port not in udp_ports_bound()


def test_wait_returns_once_a_late_process_binds_the_ports():
    ports = free_udp_ports(2)
    socks = []

    def bind_late():
        for p in ports:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", p))
            socks.append(s)

    t = threading.Timer(0.2, bind_late)
    t.start()
    try:
        assert wait_udp_bound(ports, lambda: True, 10.0) is None
        assert len(socks) == 2
    finally:
        t.join()
        for s in socks:
            s.close()


def test_wait_names_the_ports_nobody_bound_when_the_server_died_or_time_ran_out():
    ports = free_udp_ports(2)
    assert wait_udp_bound(ports, lambda: False, 10.0) == sorted(ports)  # the server is gone
    assert wait_udp_bound(ports, lambda: True, 0.05) == sorted(ports)  # not within 50 ms


def test_free_ports_are_distinct_free_and_below_the_ephemeral_range():
    from qball_common import net

    low, high = net._pick_range()
    eph = net._ephemeral_low()
    assert eph is None or high <= eph
    for _ in range(20):
        ports = free_udp_ports(6)
        assert len(set(ports)) == 6 and all(low <= p < high for p in ports), ports
        socks = []
        try:
            for p in ports:  # each free now: it binds
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.bind(("127.0.0.1", p))
                socks.append(s)
        finally:
            for s in socks:
                s.close()
    t = net.free_tcp_port()
    assert low <= t < high
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", t))


def test_a_taken_port_is_not_returned(monkeypatch):
    from qball_common import net

    # a range of two ports below the ephemeral range (no other program is given them), the
    # first taken here: only the second is ever returned, and two are not to be had
    for _ in range(100):
        busy = free_udp_ports(1)[0]
        taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            taken.bind(("127.0.0.1", busy))
            other.bind(("127.0.0.1", busy + 1))
            break
        except OSError:
            taken.close()
        finally:
            other.close()
    else:
        pytest.fail("no two adjacent free ports")
    try:
        monkeypatch.setattr(net, "_pick_range", lambda: (busy, busy + 2))
        for _ in range(10):
            assert free_udp_ports(1) == [busy + 1]
        monkeypatch.setattr(net, "_PICK_ATTEMPTS", 50)
        with pytest.raises(OSError, match="no 2 free ports"):
            free_udp_ports(2)
    finally:
        taken.close()


def test_a_port_handed_out_lately_is_not_handed_out_again_while_others_are_free(
        monkeypatch, tmp_path):
    # a simulator port whose simulator exited may still be someone's (an autopilot that
    # still sends there): a later pick, in any process of this machine, takes another one
    # (seen once in CI: a test's simulator got another test's autopilot)
    from qball_common import net

    monkeypatch.setattr(net, "_RECENT_FILE", tmp_path / "recent")
    for _ in range(100):
        low = free_udp_ports(1)[0]
        socks = []
        try:
            for p in range(low, low + 3):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", p))
            break
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    else:
        pytest.fail("no three adjacent free ports")
    monkeypatch.setattr(net, "_pick_range", lambda: (low, low + 3))
    (tmp_path / "recent").unlink()  # (the search above handed out ``low``)
    picks = [free_udp_ports(1)[0] for _ in range(3)]
    assert sorted(picks) == [low, low + 1, low + 2]  # each once, though drawn at random
    assert free_udp_ports(1)[0] in picks  # all recent: one of them again rather than none
    kept = (tmp_path / "recent").read_text().split()
    assert sorted(int(p) for p in kept[0::2]) == sorted(picks)
    # older than RECENT_S: free to hand out again (the file is kept small)
    monkeypatch.setattr(net, "RECENT_S", 0.0)
    free_udp_ports(1)
    assert len((tmp_path / "recent").read_text().split()) == 2
