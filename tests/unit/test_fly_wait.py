"""qball-gcs fly's waits count sim time (gcs_tools.fly.wait_until), over a real UDP link.

A vehicle whose first messages carry no sim time (a HEARTBEAT has no ``time_boot_ms``) and whose
telemetry then tells one: the wait falls back to the wall clock only until the first sim time
is heard, and from there counts sim time. Before, the start taken from the wall clock
(monotonic, thousands of seconds) was compared with sim times (tens of seconds): the difference
stayed negative and a mission timeout never came (seen in CI: a 5 s mission timeout still
waiting at sim time 104 s)."""
from __future__ import annotations

import socket
import threading
import time

import pytest

from gcs_tools import mavclient as mc
from gcs_tools.fly import FlyOptions, wait_until
from qball_common.mavwire import mavlink

SIM_RATE = 10.0  # sim seconds per wall second of the stand-in vehicle
SIM_T0_S = 50.0  # the sim time of its first telemetry
UNTIMED_WALL_S = 0.3  # how long it sends HEARTBEATs only
RUN_WALL_S = 8.0  # the vehicle's whole life (bounds the test)


def _vehicle(gcs_port: int, stop: threading.Event) -> None:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    t0 = time.monotonic()
    try:
        while not stop.is_set() and time.monotonic() - t0 < RUN_WALL_S:
            wall = time.monotonic() - t0
            msgs = [mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR,
                                         mavlink.MAV_AUTOPILOT_PX4, 0, 0,
                                         mavlink.MAV_STATE_STANDBY)]
            if wall >= UNTIMED_WALL_S:
                t_ms = int(1000 * (SIM_T0_S + SIM_RATE * (wall - UNTIMED_WALL_S)))
                msgs.append(mav.attitude_encode(t_ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
            for m in msgs:
                sock.sendto(m.pack(mav), ("127.0.0.1", gcs_port))
            time.sleep(0.02)
    finally:
        sock.close()


@pytest.fixture()
def untimed_then_timed_vehicle():
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    conn = mc.Connection(mc.parse_endpoint(f"udpin:127.0.0.1:{port}"))
    stop = threading.Event()
    thread = threading.Thread(target=_vehicle, args=(port, stop), daemon=True)
    thread.start()
    try:
        yield conn
    finally:
        stop.set()
        thread.join(RUN_WALL_S + 1.0)
        conn.close()


def test_a_sim_time_heard_after_the_wait_began_starts_the_count(untimed_then_timed_vehicle):
    """Given the wait begun before any sim time was heard (the first HEARTBEAT only),
    when the vehicle's telemetry then tells sim times from 50 s on (10x wall),
    then the wait times out after its 2 s of sim time, counted from the first sim time heard,
    not when the vehicle goes silent."""
    conn = untimed_then_timed_vehicle
    first = conn.wait(lambda m: m.get_msgId() == mavlink.MAVLINK_MSG_ID_HEARTBEAT, 5.0)
    assert first is not None and conn.state.sim_time_s is None
    with pytest.raises(mc.LinkTimeout) as err:
        wait_until(conn, lambda: False, 2.0, "the test's condition",
                   FlyOptions(silent_wall_s=2.0, stall_wall_s=2.0))
    assert "timed out after 2 s of sim time" in str(err.value), err.value
    t_s = conn.state.sim_time_s
    assert t_s is not None and SIM_T0_S + 2.0 <= t_s < SIM_T0_S + 2.0 + 3 * SIM_RATE, t_s
