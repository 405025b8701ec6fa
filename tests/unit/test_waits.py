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
from qball_flights.harness import SitlStack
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
    # then three more samples the same drain reads (1.040 ... 1.080 s)
    send(_attitude(1000), _attitude(1020), mavlink.MAVLink_mission_item_reached_message(0),
         _attitude(1040), _attitude(1060), _attitude(1080))
    # (a sendto on the loopback has queued its datagram at the receiver when it returns)
    t = wait_for(stack, lambda: 0 in st.reached, 5.0, "mission item 0 reached")
    assert t == pytest.approx(1.020)
    assert st.sim_time_s == pytest.approx(1.080)  # the queue was read to its end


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
