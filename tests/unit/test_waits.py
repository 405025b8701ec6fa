"""What a wait of the harness returns (:func:`qball_flights.waits.wait_for`): the vehicle's sim
time at the message after which its condition held, also when more messages are queued behind
that one (a loaded machine reads them in one go), over real UDP on 127.0.0.1 from a scripted
vehicle (pymavlink frames) to the ground station's real connection."""
from __future__ import annotations

import socket
import threading
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from gcs_tools.mavclient import Connection, Endpoint
from qball_flights.harness import SitlStack, _Resources
from qball_flights.waits import Seen, wait_for


class _Gcs:
    """The two things a wait uses of the harness's ground station: its link and its lock."""

    def __init__(self, conn: Connection):
        self.conn = conn
        self.state = conn.state
        self.lock = threading.RLock()


class _Stack:
    """A stack whose processes are the scripted vehicle of the test (alive, clock running)."""

    speed_factor = float("inf")
    clock_held = False
    wait_mission_item_reached = SitlStack.wait_mission_item_reached

    def __init__(self, conn: Connection):
        self.gcs = _Gcs(conn)
        self._res = _Resources()  # running: the stack's waits check that it is

    def poll_sim(self) -> None:
        pass

    def dead_process(self):
        return None

    def seen(self) -> Seen:
        st = self.gcs.state
        return Seen(st.sim_time_s, "", False, "", (0.0, 0.0, 0.0), 0.0, 0.0, None,
                    tuple(st.reached), False)

    def recent_statustexts(self, n: int = 8) -> list[str]:
        return []


@pytest.fixture
def link():
    """A ground-station connection (udpin on a free loopback port) and a vehicle socket that
    has introduced itself with a HEARTBEAT (system 1)."""
    conn = Connection(Endpoint("udpin", "127.0.0.1", 0), heartbeat_period_s=None)
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    to = conn.sock.getsockname()

    def send(*msgs):
        for m in msgs:
            vehicle.sendto(m.pack(mav), to)

    send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR,
                                           mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0, 3))
    conn.connect(5.0)
    try:
        yield conn, send
    finally:
        vehicle.close()
        conn.close()


def _attitude(t_ms: int):
    return mavlink.MAVLink_attitude_message(t_ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def test_the_sim_time_returned_is_that_of_the_awaited_message_not_of_the_queue(link):
    conn, send = link
    stack = _Stack(conn)
    st = conn.state
    # a burst the wait finds queued: telemetry at 1.000 and 1.020 s, the awaited message,
    # then three more samples (1.040 ... 1.080 s)
    send(_attitude(1000), _attitude(1020), mavlink.MAVLink_mission_item_reached_message(0),
         _attitude(1040), _attitude(1060), _attitude(1080))
    # (a sendto on the loopback has queued its datagram at the receiver when it returns)
    t = wait_for(stack, lambda: 0 in st.reached, 5.0, "mission item 0 reached")
    assert t == pytest.approx(1.020)
    # the wait stopped at the message that decided it: the state is that moment's, and the
    # samples behind it are the next call's (docs/TESTING.md "Waits")
    assert st.sim_time_s == pytest.approx(1.020)
    assert wait_for(stack, lambda: st.sim_time_s >= 1.06, 5.0, "t 1.06") == pytest.approx(1.060)
    conn.drain(0.0)
    assert st.sim_time_s == pytest.approx(1.080)


def test_a_condition_that_holds_at_once_returns_when_it_came_to_hold(link):
    conn, send = link
    stack = _Stack(conn)
    st = conn.state
    send(_attitude(2000), mavlink.MAVLink_mission_item_reached_message(3), _attitude(2020),
         _attitude(2040))
    deadline = time.monotonic() + 5.0
    while st.sim_time_s != pytest.approx(2.040) and time.monotonic() < deadline:
        conn.drain(0.05)  # as the harness's background thread reads between waits
    assert st.sim_time_s == pytest.approx(2.040)
    # the item arrived after the sample at 2.000 s: the wait begun later says so
    assert stack.wait_mission_item_reached(3, timeout_s=1.0) == pytest.approx(2.000)
    # a wait without an arrival time of its own gives the sim time now
    assert wait_for(stack, lambda: 3 in st.reached, 1.0, "item 3") == pytest.approx(2.040)


def test_an_item_reached_twice_gives_its_last_arrival(link):
    conn, send = link
    stack = _Stack(conn)
    st = conn.state
    reached = mavlink.MAVLink_mission_item_reached_message
    send(_attitude(1000), reached(0), _attitude(1500), reached(1), _attitude(3000), reached(0),
         _attitude(3100))
    deadline = time.monotonic() + 5.0
    while st.sim_time_s != pytest.approx(3.100) and time.monotonic() < deadline:
        conn.drain(0.05)
    assert st.reached == [0, 1, 0]
    assert stack.wait_mission_item_reached(0, timeout_s=1.0) == pytest.approx(3.000)
    assert stack.wait_mission_item_reached(1, timeout_s=1.0) == pytest.approx(1.500)


def _await_wait_begun(conn: Connection, timeout_s: float = 30.0) -> None:
    """Until the wait of the main thread has put its listener on ``conn`` (a hang bound)."""
    deadline = time.monotonic() + timeout_s
    while not conn.listeners and time.monotonic() < deadline:
        time.sleep(0.01)


def test_a_held_clock_nobody_releases_fails_the_wait_after_the_grace(link, monkeypatch):
    """Given the simulator holds its clock and nobody releases it, Then a wait fails once no
    new sim time came for HELD_GRACE_WALL_S of wall time (here 0.3 s; the wall guard, 20 s
    here, 10 + 20 s per sim second of the timeout, is not what ends it), with the fix."""
    from qball_flights import waits

    monkeypatch.setattr(waits, "HELD_GRACE_WALL_S", 0.3)
    monkeypatch.setattr(waits, "WALL_BASE_S", 10.0)
    conn, send = link
    stack = _Stack(conn)
    stack.clock_held = True
    send(_attitude(1000))
    wall0 = time.monotonic()
    with pytest.raises(waits.NotAchieved, match=r"the simulator holds its clock at t = 1\.00 s: "
                       r"no new sim time for 0\.3 s of wall time; release it with "
                       r"stack\.release_hold\(\)"):
        wait_for(stack, lambda: False, 0.5, "never")
    assert time.monotonic() - wall0 >= 0.3  # not before the grace


def test_a_release_from_another_thread_during_the_wait_lets_it_pass(link, monkeypatch):
    """Given the clock is held as a wait begins, When another thread takes the ground
    station's lock (as SitlStack.release_hold does) during the wait and the clock runs again,
    Then the wait passes: it does not keep the lock while it waits for datagrams. (With the
    lock kept, the release would come only after the wait failed, at its wall guard.)"""
    from qball_flights import waits

    monkeypatch.setattr(waits, "HELD_GRACE_WALL_S", 20.0)  # beyond any delay
    monkeypatch.setattr(waits, "WALL_BASE_S", 5.0)
    conn, send = link
    stack = _Stack(conn)
    stack.clock_held = True
    st = conn.state
    send(_attitude(1000))

    def release():
        _await_wait_begun(conn)
        with stack.gcs.lock:
            stack.clock_held = False
            send(_attitude(1020), mavlink.MAVLink_mission_item_reached_message(0),
                 _attitude(1040))

    releaser = threading.Thread(target=release, daemon=True)
    releaser.start()
    try:
        assert wait_for(stack, lambda: 0 in st.reached, 0.5, "item 0") == pytest.approx(1.020)
    finally:
        releaser.join(30.0)


def test_a_clock_that_is_not_held_is_not_failed_by_the_grace(link, monkeypatch):
    """A clock that stands still without being held (a slow or loaded machine) keeps the
    stall guard of 60 s: the wait passes when the message comes after the grace."""
    from qball_flights import waits

    monkeypatch.setattr(waits, "HELD_GRACE_WALL_S", 0.1)
    conn, send = link
    stack = _Stack(conn)
    st = conn.state
    send(_attitude(1000))

    def late():
        _await_wait_begun(conn)
        time.sleep(0.5)  # five graces of no new sim time
        send(mavlink.MAVLink_mission_item_reached_message(0), _attitude(1020))

    sender = threading.Thread(target=late, daemon=True)
    sender.start()
    try:
        assert wait_for(stack, lambda: 0 in st.reached, 0.5, "item 0") == pytest.approx(1.000)
    finally:
        sender.join(30.0)
