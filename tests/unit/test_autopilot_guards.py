"""The autopilot never lets hostile or broken HIL input reach its estimator or the motors.

Real pymavlink frames, real UDP sockets on 127.0.0.1 (the HIL client is connected to the
simulator's address, so a third party's datagrams never arrive), the real flight core.
"""
from __future__ import annotations

import math
import select
import socket

import numpy as np
import pytest

from qball_common.mavwire import mavlink  # noqa: E402

from autopilot.app import Autopilot, AutopilotOptions  # noqa: E402
from autopilot.commander import LandedState, Mode  # noqa: E402
from autopilot.estimator import I_ACC, I_MOC_POS, I_MOC_T, I_PAY_POS, I_T  # noqa: E402
from autopilot.hil import HilClient  # noqa: E402

TX = mavlink.MAVLink(None, srcSystem=1, srcComponent=25)


def _pack(msg) -> bytes:
    buf = msg.pack(TX)
    TX.seq = (TX.seq + 1) & 0xFF
    return buf


def _sensor(t_us: int, acc=(0.0, 0.0, -9.81), gyro=(0.0, 0.0, 0.0)):
    return mavlink.MAVLink_hil_sensor_message(t_us, *acc, *gyro, 0.2, 0.01, 0.43, 955.9, 0.0,
                                              488.0, 15.0, 0x1BFF, 0)


def _mocap(t_us: int, q=(1.0, 0.0, 0.0, 0.0), pos=(1.0, 2.0, -0.5)):
    return mavlink.MAVLink_att_pos_mocap_message(t_us, list(q), *pos, [0.0] * 21)


def _debug(t_us: int, vec=(0.0, 0.0, 0.4)):
    return mavlink.MAVLink_debug_vect_message(b"PAYLOAD", t_us, *vec)


@pytest.fixture
def client():
    c = HilClient(("127.0.0.1", 9))
    yield c
    c.close()


def test_non_finite_or_impossible_sensor_frames_are_dropouts(client):
    assert client._on_datagram(_pack(_mocap(3000)) + _pack(_debug(3000)) + _pack(_sensor(4000)))
    good = client.S.copy()
    assert good[I_ACC + 2] == pytest.approx(9.81)  # FRD -> FLU
    bad_frames = [
        _sensor(8000, acc=(math.nan, 0.0, -9.81)),
        _sensor(12000, gyro=(0.0, math.inf, 0.0)),
        _sensor(16000, acc=(1e6, 0.0, 0.0)),  # beyond any IMU
        _sensor(20000, gyro=(50.0, 50.0, 50.0)),
    ]
    for k, m in enumerate(bad_frames):
        # the frame completes (the SITL is answered, lockstep goes on) ...
        assert client._on_datagram(_pack(m))
        assert client.frame_time_usec == m.time_usec and client.S[I_T] == m.time_usec * 1e-6
        # ... but the readings are the last good ones
        np.testing.assert_array_equal(client.S[I_T + 1:I_MOC_T], good[I_T + 1:I_MOC_T])
        assert client.stats["nonfinite"] == k + 1
    assert client.stats["frames"] == 5
    assert np.isfinite(client.S).all()


def test_non_finite_or_impossible_mocap_and_payload_samples_are_dropped(client):
    client._on_datagram(_pack(_mocap(3000)) + _pack(_debug(3000)) + _pack(_sensor(4000)))
    good = client.S.copy()
    for m in (_mocap(7000, pos=(math.nan, 0.0, 0.0)), _mocap(7000, q=(0.1, 0.0, 0.0, 0.0)),
              _mocap(7000, q=(math.inf, 0.0, 0.0, 0.0)), _mocap(7000, pos=(1e9, 0.0, 0.0)),
              _debug(7000, vec=(math.nan, 0.0, 0.4)), _debug(7000, vec=(0.0, 0.0, 1e5))):
        client._on_datagram(_pack(m) + _pack(_sensor(8000)))
    np.testing.assert_array_equal(client.S[I_MOC_T:], good[I_MOC_T:])
    assert client.stats["nonfinite"] == 6
    client._on_datagram(_pack(_mocap(11000, pos=(3.0, 2.0, -1.0))) + _pack(_sensor(12000)))
    assert client.S[I_MOC_T] == pytest.approx(0.011)  # a good sample after them is taken
    assert client.S[I_MOC_POS:I_MOC_POS + 3] == pytest.approx([2.0, 3.0, 1.0])  # NED -> ENU
    assert client.S[I_PAY_POS + 2] == pytest.approx(0.5 - 0.4)  # from the last good pair


def test_only_the_simulator_address_is_heard():
    sitl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    intruder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sitl.bind(("127.0.0.1", 0))
    intruder.bind(("127.0.0.1", 0))
    client = HilClient(sitl.getsockname())
    try:
        client.send_heartbeat()
        _, addr = sitl.recvfrom(1000)  # the autopilot's HIL port, as the SITL learns it
        frame = _pack(_mocap(3000)) + _pack(_sensor(4000))
        for _ in range(50):
            intruder.sendto(frame, addr)
        sitl.sendto(_pack(_sensor(8000)), addr)
        got = False
        for _ in range(50):  # bounded: the SITL's datagram is there within one wait
            select.select([client.sock], [], [], 0.1)
            got = client.poll()
            if got:
                break
        assert got and client.frame_time_usec == 8000 and client.stats["frames"] == 1
        assert not client.poll()  # nothing from the intruder is queued behind it
    finally:
        client.close()
        sitl.close()
        intruder.close()


@pytest.fixture
def autopilot_and_sitl():
    """An Autopilot (no processes) whose HIL peer is a plain socket on loopback, and that
    socket; both closed afterwards."""
    sitl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sitl.bind(("127.0.0.1", 0))
    sitl.settimeout(5.0)
    ap = Autopilot(AutopilotOptions(sitl_port=sitl.getsockname()[1], gcs_port=0,
                                    gcs_outputs=[("127.0.0.1", 9)]))
    try:
        yield ap, sitl
    finally:
        ap.gcs.close()
        ap.hil.close()
        sitl.close()


def test_a_non_finite_core_output_resets_it_and_enters_the_failsafe(autopilot_and_sitl):
    ap, sitl = autopilot_and_sitl
    c = ap.commander
    # Given a vehicle in flight (armed, HOLD, in the air) ...
    c.armed, c.mode, c.landed = True, Mode.HOLD, LandedState.IN_AIR
    ap.hil.frame_time_usec, ap.hil.S[I_T] = 4000, 0.004
    # ... whose estimator state got corrupted
    ap.core.ES[:] = np.nan
    ap.control_step()
    # Then nothing non-finite is kept or sent, and the failsafe lands
    assert ap.numerical_faults == 1
    assert np.isfinite(ap.core.u).all() and np.isfinite(ap.core.E).all()
    assert np.isfinite(ap.core.ES).all() and np.isfinite(ap.core.C).all()
    assert c.failsafe == "numerical fault" and c.mode == Mode.LAND
    assert any("non-finite" in text for _, text in c.messages)
    data = sitl.recv(1000)
    m = mavlink.MAVLink(None, 1, 1).parse_buffer(data)[0]
    assert m.get_type() == "HIL_ACTUATOR_CONTROLS" and m.time_usec == 4000
    assert all(math.isfinite(x) for x in m.controls)
    # a failsafe that cannot be armed through; it ends with the disarm
    assert not c.preflight_ok()[0]
    c._disarm("test")
    assert c.failsafe == ""


def test_a_numerical_fault_in_the_air_lands_from_where_the_vehicle_was(autopilot_and_sitl):
    # the reset estimate must not read as "on the ground": the landing disarmed at once, in
    # the air, and the vehicle fell (found by review, with a controller's NaN motor command)
    from autopilot.control import layout as cl

    ap, sitl = autopilot_and_sitl
    c = ap.commander
    E = np.zeros(cl.N_EST)
    E[cl.E_POS:cl.E_POS + 3] = (0.5, -0.2, 3.0)  # hovering 3 m up
    c.update(0.0, 0.004, E, True)
    c.take_over_in_flight(E)
    assert c.armed and c.landed != LandedState.ON_GROUND
    ap.core.E[:] = E
    ap.core.ES[:] = np.nan  # the estimator's state corrupted
    for k in range(1, 11):  # the fault, then frames without a motion-capture sample
        ap.hil.frame_time_usec, ap.hil.S[I_T] = 4000 * k, 0.004 * k
        ap.control_step()
        sitl.recv(1000)
    assert ap.numerical_faults == 1
    assert c.failsafe == "numerical fault" and c.mode == Mode.LAND
    assert c.armed and c.landed != LandedState.ON_GROUND
    assert list(c.last_pose()[0]) == [0.5, -0.2, 3.0]
    assert not any("disarmed" in text for _, text in c.messages)


@pytest.mark.parametrize("bad_index", [math.nan, math.inf, -3.0, 1e18])
def test_a_corrupted_history_index_never_indexes_out_of_bounds(bad_index):
    """The estimator's delay-history row comes from a float of its state; from a corrupted
    state it must still be a valid row (numba does not check bounds: an int(NaN) row wrote
    outside the array and crashed the process later)."""
    from autopilot.control import layout as cl
    from autopilot.estimator import (DEFAULT_GAINS, ES_HIDX, ES_INIT, ES_Q, HIST_ROWS, N_ESTATE,
                                     N_INPUT, estimator_step)

    ES = np.zeros(N_ESTATE + 64)  # a guard band after the state
    ES[ES_INIT], ES[ES_Q] = 1.0, 1.0  # an initialised estimate, level
    ES[ES_HIDX] = bad_index
    S = np.zeros(N_INPUT)
    S[I_T], S[I_MOC_T] = 0.004, -1.0
    estimator_step(ES[:N_ESTATE], DEFAULT_GAINS.copy(), S, 0.004, np.zeros(cl.N_EST))
    assert ES[ES_HIDX] == 1.0 % HIST_ROWS  # row 0 was used, the next is row 1
    assert not ES[N_ESTATE:].any()  # nothing written past the state


_WARM_THEN_FLY = r"""
import socket, gc
import numpy as np
from numba.core.dispatcher import Dispatcher
from autopilot.app import Autopilot, AutopilotOptions
from autopilot.commander import LandedState, Mode
from autopilot.estimator import I_MOC_QUAT, I_MOC_T, I_T

def loads():
    # kernels loaded from the cache or compiled so far, over every dispatcher of the process
    return sum(len(d.overloads) for d in gc.get_objects() if isinstance(d, Dispatcher))

sitl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
sitl.bind(("127.0.0.1", 0))
ap = Autopilot(AutopilotOptions(sitl_port=sitl.getsockname()[1], gcs_port=0,
                                gcs_outputs=[("127.0.0.1", 9)], experiment="paper"))
ap.warm_up()
before = loads()
c = ap.commander
c.armed, c.mode, c.landed = True, Mode.HOLD, LandedState.IN_AIR
for k in range(1, 60):
    ap.hil.frame_time_usec, ap.hil.S[I_T] = 4000 * k, 0.004 * k
    ap.hil.S[I_MOC_QUAT] = 1.0
    ap.hil.S[I_MOC_T] = 0.004 * k
    ap.control_step()
print("NEW", loads() - before)
ap.gcs.close(); ap.hil.close(); sitl.close()
"""


def test_after_the_warm_up_a_control_step_loads_no_kernel():
    """Every kernel of a control step (the flight core, the fault check, the experiment's
    reference) is loaded by the warm-up, before the SITL streams: one loaded on the first
    frame held the lockstep up for tens of milliseconds (the fault check, found by a profile).
    In a fresh process, so that no other test has loaded them."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    r = subprocess.run([sys.executable, "-c", _WARM_THEN_FLY], cwd=root, capture_output=True,
                       text=True, timeout=300, env=dict(os.environ, PYTHONPATH=str(root)))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "NEW 0" in r.stdout, r.stdout + r.stderr[-2000:]
