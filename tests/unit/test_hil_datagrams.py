"""The HIL link's datagrams and waits, both ends, over real loopback sockets in-process.

* the SITL (:mod:`sitl.mavwire`, :class:`sitl.bridge.SitlBridge`) takes every MAVLink frame of
  a datagram from the autopilot: a HEARTBEAT and the answer in one datagram step once and count
  two messages; a frame with a bad checksum, an unknown message id or a truncated tail is
  counted and dropped, and the other frames of that datagram are still taken;
* the answer is awaited on the HIL socket alone (one blocking receive with a kernel timeout)
  or, on the steps that also serve the sim-control endpoint, on both sockets: either way the
  same answer steps the same way, and a socket that blocks for the answer never blocks where
  the bridge only looks (:meth:`SitlBridge._poll`);
* the autopilot's :meth:`autopilot.hil.HilClient.wait` returns the frame that arrives, takes
  a frame split over two datagrams, returns False after its timeout, and leaves
  :meth:`~autopilot.hil.HilClient.poll` non-blocking.
"""
from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from autopilot.estimator import I_MOC_POS
from autopilot.hil import HilClient
from qball_common.mavwire import mavlink
from sitl.bridge import BridgeConfig, SitlBridge
from sitl.linkstats import LinkCounters
from sitl.mavwire import decode_datagram
from sitl.params import SimConfig
from sitl.simulation import Simulator

ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
#: a bound for "did not block": far below the timeouts set here, far above a loaded machine's
#: scheduling delays (only a blocking call can reach it)
NOT_BLOCKED_S = 20.0


def _pack(mav, msg) -> bytes:
    buf = msg.pack(mav)
    mav.seq = (mav.seq + 1) & 0xFF
    return buf


def _answer(mav, t_us: int, u: float = 0.5) -> bytes:
    return _pack(mav, mavlink.MAVLink_hil_actuator_controls_message(
        t_us, [u] * 4 + [0.0] * 12, ARMED, 1))


def _heartbeat(mav) -> bytes:
    return _pack(mav, mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC, 0, 0,
        mavlink.MAV_STATE_ACTIVE, 3))


def _bad_crc(frame: bytes) -> bytes:
    b = bytearray(frame)
    b[-1] ^= 0x55
    return bytes(b)


def _unknown_id(frame: bytes) -> bytes:
    b = bytearray(frame)
    b[7:10] = bytes([0xEF, 0xCD, 0xAB])  # message id 0xABCDEF: in no dialect
    return bytes(b)


# --- the SITL's decoding of a datagram ---------------------------------------------------------

def test_every_frame_of_a_datagram_is_decoded_and_the_bad_ones_counted():
    tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    rx = mavlink.MAVLink(None, srcSystem=1, srcComponent=25)
    rx.robust_parsing = True
    hb, a1, a2 = _heartbeat(tx), _answer(tx, 4000), _answer(tx, 8000, 0.25)
    c = LinkCounters()
    msgs = decode_datagram(rx, hb + a1 + a2, c)
    assert [m.get_type() for m in msgs] == ["HEARTBEAT", "HIL_ACTUATOR_CONTROLS",
                                            "HIL_ACTUATOR_CONTROLS"]
    assert [m.time_usec for m in msgs[1:]] == [4000, 8000]
    assert c.messages == 3 and c.dropped == 0
    # a bad checksum and an unknown id between good frames: counted, the others kept
    c = LinkCounters()
    msgs = decode_datagram(rx, a1 + _bad_crc(hb) + _unknown_id(_heartbeat(tx)) + a2, c)
    assert [m.time_usec for m in msgs] == [4000, 8000]
    assert (c.messages, c.bad_crc, c.unknown_msgid, c.malformed) == (2, 1, 1, 0)
    # a truncated tail: the complete frames before it are kept, the tail is malformed
    c = LinkCounters()
    msgs = decode_datagram(rx, hb + a1 + a2[:-7], c)
    assert [m.get_type() for m in msgs] == ["HEARTBEAT", "HIL_ACTUATOR_CONTROLS"]
    assert (c.messages, c.malformed) == (2, 1)


# --- the SITL's wait for the answer -------------------------------------------------------------

@pytest.fixture
def linked():
    """A bridge whose HIL link has adopted a raw-socket autopilot, and that autopilot."""
    bridge = SitlBridge(Simulator(SimConfig()), BridgeConfig(hil_port=0, sim_port=0))
    ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ap.bind(("127.0.0.1", 0))
    ap.settimeout(5.0)
    ap.connect(bridge.hil_address)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    try:
        ap.send(_heartbeat(mav))
        for _ in range(100):  # bounded: the HEARTBEAT is there within one wait
            bridge._poll(0.05)
            if bridge._peer is not None:
                break
        assert bridge._peer == ap.getsockname()
        bridge.frame_builder.build(bridge.sim.read_sensor_array().tolist())
        yield bridge, ap, mav
    finally:
        ap.close()
        bridge.close()


def _send_frame_and_read(bridge, ap) -> int:
    """The bridge sends its current frame; the autopilot receives it. Its time_usec."""
    bridge.send_frame()
    data = ap.recv(65535)
    assert data == bridge.frame_builder.frame
    return bridge.frame_builder.t_us


@pytest.mark.parametrize("path", ["hil socket alone", "both sockets"])
def test_an_answer_among_other_frames_of_its_datagram_steps_once(linked, path):
    bridge, ap, mav = linked
    c = bridge.hil_counters
    steps = []
    for k, extra in enumerate((_heartbeat(mav), _bad_crc(_heartbeat(mav)),
                               _unknown_id(_heartbeat(mav)))):
        t = _send_frame_and_read(bridge, ap)
        before = (c.messages, c.bad_crc, c.unknown_msgid, c.stale)
        ap.send(extra + _answer(mav, t, 0.25 + 0.1 * k) + _answer(mav, t, 0.9))  # + a duplicate
        # far future: the answer on the HIL socket alone; 0: this step also serves sim-control
        bridge._next_service = 1e300 if path == "hil socket alone" else 0.0
        assert bridge._await_answer()
        assert bridge._u.tolist() == [np.float32(0.25 + 0.1 * k).item()] * 4
        after = (c.messages, c.bad_crc, c.unknown_msgid, c.stale)
        good_extra = 1 if k == 0 else 0
        assert after[0] - before[0] == 2 + good_extra  # the answer and its duplicate (+ HB)
        assert after[1] - before[1] == (1 if k == 1 else 0)
        assert after[2] - before[2] == (1 if k == 2 else 0)
        assert after[3] - before[3] == 1  # the duplicate: stale, it does not step again
        bridge.step()
        steps.append(bridge.steps)
    assert steps == [1, 2, 3]
    assert bridge.frame_builder.t_us == 3 * 4000


def test_the_blocking_hil_socket_never_blocks_where_the_bridge_only_looks(linked):
    bridge, ap, mav = linked
    assert bridge._hil.gettimeout() is None  # blocking, with a kernel receive timeout
    done = threading.Event()

    def look() -> None:
        for _ in range(200):
            bridge._poll(0.0)
        done.set()

    th = threading.Thread(target=look, daemon=True)
    th.start()
    th.join(NOT_BLOCKED_S)
    assert done.is_set()
    # an answer that comes late: the wait on the HIL socket alone times out and goes on on
    # both sockets, where the answer is taken
    t = _send_frame_and_read(bridge, ap)
    bridge._next_service = 1e300
    answered = threading.Event()
    th = threading.Thread(target=lambda: bridge._await_answer() and answered.set(), daemon=True)
    th.start()
    time.sleep(0.1)  # (not asserted: only makes the late path the likely one)
    assert not answered.is_set()
    ap.send(_answer(mav, t))
    th.join(NOT_BLOCKED_S)
    assert answered.is_set() and bridge._outstanding_us is None


# --- the autopilot's wait for a frame ---------------------------------------------------------

def _sensor(tx, t_us: int) -> bytes:
    return _pack(tx, mavlink.MAVLink_hil_sensor_message(
        t_us, 0.1, -0.2, -9.81, 0.01, -0.02, 0.03, 0.2, 0.01, 0.43, 955.9, 0.0, 488.0, 15.0,
        0x1BFF, 0))


def _mocap(tx, t_us: int) -> bytes:
    return _pack(tx, mavlink.MAVLink_att_pos_mocap_message(
        t_us, [1.0, 0.0, 0.0, 0.0], 1.25, -0.75, -0.5, [0.0] * 21))


@pytest.fixture
def client_pair():
    sitl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sitl.bind(("127.0.0.1", 0))
    sitl.settimeout(5.0)
    client = HilClient(sitl.getsockname())
    try:
        client.send_heartbeat()
        _, addr = sitl.recvfrom(1000)
        yield client, sitl, addr
    finally:
        client.close()
        sitl.close()


def test_wait_returns_the_frame_that_arrives_whole_or_in_two_datagrams(client_pair):
    client, sitl, addr = client_pair
    tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=25)
    client.set_wait_timeout(5.0)
    assert client.sock.gettimeout() is None and client.wait_timeout_s == 5.0
    sitl.sendto(_mocap(tx, 2000) + _sensor(tx, 4000), addr)
    assert client.wait() and client.frame_time_usec == 4000
    sitl.sendto(_mocap(tx, 6000), addr)  # the frame's messages in two datagrams
    sitl.sendto(_sensor(tx, 8000), addr)
    got = client.wait()
    for _ in range(10):  # bounded: the second datagram is there within one wait
        if got:
            break
        got = client.wait()
    assert got and client.frame_time_usec == 8000
    assert client.stats["frames"] == 2
    assert client.S[I_MOC_POS] == pytest.approx(-0.75)  # the second frame's sample: east = y
    # answers go out while the socket blocks for frames
    client.send_actuators(np.full(4, 0.5), True)
    ans = mavlink.MAVLink(None).decode(bytearray(sitl.recvfrom(1000)[0]))
    assert ans.get_type() == "HIL_ACTUATOR_CONTROLS" and ans.time_usec == 8000


def test_wait_times_out_and_poll_never_blocks(client_pair):
    client, sitl, addr = client_pair
    client.set_wait_timeout(0.01)
    assert not client.wait()  # nothing came within the timeout
    client.set_wait_timeout(60.0)
    done = threading.Event()
    th = threading.Thread(target=lambda: (client.poll(), done.set()), daemon=True)
    th.start()
    th.join(NOT_BLOCKED_S)
    assert done.is_set()  # poll only looks, however long wait() would block
    client.set_wait_timeout(0.0)  # wait() is poll() again: a non-blocking socket
    assert client.sock.gettimeout() == 0.0 and not client.wait()
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            client.set_wait_timeout(bad)
