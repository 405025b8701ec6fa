"""The ground station's connection, over real UDP on 127.0.0.1 from a scripted vehicle
(pymavlink frames): what it says when the vehicle it was told to take (``--sysid``) is not the
one that answers."""
from __future__ import annotations

import socket

import pytest
from pymavlink.dialects.v20 import common as mavlink

from gcs_tools.mavclient import Connection, Endpoint, LinkTimeout


def _heartbeat():
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR,
                                             mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0, 3)


@pytest.mark.parametrize("systems", [(1,), (3, 1)])
def test_a_sysid_no_vehicle_has_names_the_systems_that_answered(systems):
    conn = Connection(Endpoint("udpin", "127.0.0.1", 0), want_sysid=2, heartbeat_period_s=None)
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        to = conn.sock.getsockname()
        for sysid in systems:  # queued at the receiver when sendto returns (loopback)
            vehicle.sendto(_heartbeat().pack(mavlink.MAVLink(None, srcSystem=sysid,
                                                             srcComponent=1)), to)
        with pytest.raises(LinkTimeout) as exc:
            conn.connect(0.5)
        msg = str(exc.value)
        assert msg.startswith("no HEARTBEAT from system 2 at ")
        listed = ", ".join(map(str, sorted(systems)))
        noun = "system" if len(systems) == 1 else "systems"
        assert f"but {noun} {listed} sent one there: pass --sysid {min(systems)}" in msg, msg
        assert conn.state.sysid is None  # the other vehicle was not taken
    finally:
        vehicle.close()
        conn.close()


def test_the_wanted_system_is_taken_among_others():
    conn = Connection(Endpoint("udpin", "127.0.0.1", 0), want_sysid=2, heartbeat_period_s=None)
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        to = conn.sock.getsockname()
        for sysid in (1, 2):
            vehicle.sendto(_heartbeat().pack(mavlink.MAVLink(None, srcSystem=sysid,
                                                             srcComponent=1)), to)
        assert conn.connect(5.0).sysid == 2
    finally:
        vehicle.close()
        conn.close()


def test_the_landed_state_is_awaited_and_said_in_words():
    conn = Connection(Endpoint("udpin", "127.0.0.1", 0), heartbeat_period_s=None)
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    try:
        to = conn.sock.getsockname()
        vehicle.sendto(_heartbeat().pack(mav), to)
        st = conn.connect(5.0)
        # no EXTENDED_SYS_STATE yet (e.g. a frozen simulation): the wait is bounded
        assert conn.await_landed_state(0.2) is False
        assert st.landed_words == "landed state not reported yet"
        vehicle.sendto(mavlink.MAVLink_extended_sys_state_message(
            0, mavlink.MAV_LANDED_STATE_ON_GROUND).pack(mav), to)
        assert conn.await_landed_state(5.0) is True
        assert st.landed_words == "on the ground" and st.landed == "ON_GROUND"
        vehicle.sendto(mavlink.MAVLink_extended_sys_state_message(
            0, mavlink.MAV_LANDED_STATE_UNDEFINED).pack(mav), to)
        conn.drain(0.2)
        assert st.landed_words == "landed state undefined"  # what the vehicle said
    finally:
        vehicle.close()
        conn.close()
