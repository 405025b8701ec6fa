"""The flight clock through a real qball-sitl: the clock held at a sim time and on disarm,
released by SIM_HOLD over MAVLink; while held, no frame, and the autopilot's side of the HIL
link is told the link is alive (HEARTBEAT, MAV_STATE_STANDBY); a gust at a flight time counted
from the arming the simulator saw in the answers."""
from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as mavlink

from test_sitl_bridge import (  # noqa: F401  (fixtures used here)
    HIL_STEP_US, STARTUP_S, autopilots, gcs, start_sitl)


def _heartbeats_without_frames(ap, wall_s: float, after_us: int) -> tuple[int, int, set]:
    """(HEARTBEATs, HIL_SENSORs of a step after ``after_us``, system_status values) that arrive
    in ``wall_s`` (a re-send of the frame just answered, already on its way, is not a step)."""
    import time
    hbs = sensors = 0
    states = set()
    deadline = time.monotonic() + wall_s
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            return hbs, sensors, states
        m = ap.recv_msg(timeout=left)
        if m is None:
            return hbs, sensors, states
        if m.get_type() == "HEARTBEAT":
            hbs += 1
            states.add(m.system_status)
        elif m.get_type() == "HIL_SENSOR" and m.time_usec > after_us:
            sensors += 1


def test_the_clock_holds_at_the_given_sim_time_until_released(start_sitl, autopilots, gcs):
    # Given qball-sitl --hold-at 0.1 and an autopilot answering in lockstep
    sitl = start_sitl("--speed", "max", "--hold-at", "0.1")
    ap = autopilots(sitl.hil_port)
    f = ap.connect()
    assert f.time_usec == 0
    frames = ap.fly(24, armed=False)  # to t = 0.096 s: the frame of 0.1 s is held back
    assert frames[-1].time_usec == 96_000
    ap.answer(frames[-1].time_usec, armed=False)
    # Then no frame comes while the clock is held; the HIL link gets HEARTBEATs (STANDBY)
    hbs, sensors, states = _heartbeats_without_frames(ap, 1.0, frames[-1].time_usec)
    assert sensors == 0
    # (10 expected at one per 0.1 s; 2 leaves room for a loaded machine)
    assert hbs >= 2 and states == {mavlink.MAV_STATE_STANDBY}
    g = gcs(sitl.sim_port)
    assert g.param_set("SIM_HOLD", 1.0).param_value == 1.0  # (already held)
    hb = None
    for _ in range(3):
        g.heartbeat()
        hb = g.recv("HEARTBEAT", timeout=1.5)
        if hb is not None:
            break
    assert hb is not None and hb.system_status == mavlink.MAV_STATE_STANDBY
    # When SIM_HOLD is set to 0, the next frame is the next step: nothing was skipped
    assert g.param_set("SIM_HOLD", 0.0).param_value == 0.0
    nxt = ap.next_frame(timeout=5.0, after_us=96_000)
    assert nxt is not None and nxt.time_usec == 96_000 + HIL_STEP_US
    sitl.wait_log("clock released", 5.0)
    # (up to the release: the frame after it is not answered here, so the link is lost later)
    log = sitl.log
    held = log[:log.index("clock released")]
    assert "clock held (hold at 0.100 s)" in held and "HIL link lost" not in held


def test_the_clock_holds_when_the_vehicle_disarms_after_a_flight(start_sitl, autopilots, gcs):
    sitl = start_sitl("--speed", "max", "--hold-on-disarm")
    ap = autopilots(sitl.hil_port)
    ap.connect()
    ap.fly(10, armed=False)  # disarmed on the ground: no hold
    ap.fly(50, armed=True)  # a flight of 0.2 s
    t = ap.current.time_usec
    ap.answer(t, armed=False)  # the disarm
    # the step with the disarm answer is taken, then the clock stands still: the frame of
    # that step is held back
    hbs, sensors, _ = _heartbeats_without_frames(ap, 0.8, t)
    assert sensors == 0 and hbs >= 2  # (8 expected in 0.8 s; room for a loaded machine)
    sitl.wait_log("clock held \\(hold on disarm\\)", 2.0)
    g = gcs(sitl.sim_port)
    assert g.param_set("SIM_HOLD_DISARM", 0.0).param_value == 0.0
    assert g.param_set("SIM_HOLD", 0.0).param_value == 0.0
    f = ap.next_frame(timeout=5.0, after_us=t)
    assert f is not None and f.time_usec == t + HIL_STEP_US


def test_a_gust_at_a_flight_time_is_counted_from_the_arming_seen_in_the_answers(
        start_sitl, autopilots, gcs):
    sitl = start_sitl("--speed", "max")
    ap = autopilots(sitl.hil_port)
    ap.connect()
    g = gcs(sitl.sim_port)
    # a gust 3 m/s from the east at flight time 0.2 s (param6 = 1), while disarmed
    ack = g.command(mavlink.MAV_CMD_USER_1, 3.0, 90.0, 0.05, 0.5, 0.2, 1.0)
    assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
    calm = ap.fly(100, armed=False)  # 0.4 s on the ground: nothing
    assert max(f.state.true_airspeed for f in calm) == 0
    t_arm_us = ap.current.time_usec
    armed = ap.fly(100, armed=True)
    speed = {f.time_usec - t_arm_us: f.state.true_airspeed / 100.0 for f in armed}
    assert max(v for dt, v in speed.items() if dt < 200_000) == 0.0
    assert max(v for dt, v in speed.items() if 260_000 <= dt <= 390_000) == \
        pytest.approx(3.0, abs=0.1)
    sitl.wait_log("flight time|at t =", 2.0)  # (the SITL's line may still be on its way)
    # a bad time reference is DENIED
    ack = g.command(mavlink.MAV_CMD_USER_1, 3.0, 90.0, 0.05, 0.5, 0.2, 2.0)
    assert ack is not None and ack.result == mavlink.MAV_RESULT_DENIED
