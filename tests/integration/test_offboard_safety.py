"""Offboard setpoints are obeyed only in OFFBOARD and only inside the geofence.

Two levels, both over real UDP with a raw pymavlink client:

* the GCS link with a real Commander, ParamStore and FlightCore (test_gcs_link's bench: sim
  time advances by the control period per step, the wall clock handed to the link is synthetic,
  so the rate limit of the STATUSTEXT is exact and no test sleeps); the vehicle is put "in the
  air" by feeding the commander an estimate at the wanted height;
* the real processes (qball-sitl + qball-autopilot, test_stack's harness): a setpoint stream 3 m
  away moves neither a holding vehicle nor a landing's touchdown, and moves it in OFFBOARD.

Frames: README "Conventions" (ENU inside, NED on the wire: north, east, down).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from autopilot.commander import RESULT_ACCEPTED, RESULT_DENIED, LandedState, Mode
from autopilot.control import layout as cl
from autopilot.gcs.offboard import SP_TEXT_INTERVAL_S
from test_gcs_link import ORIGIN, Bench, of_type, texts
from test_stack import (  # noqa: F401  (start, stack, ground_station: fixtures used here)
    ARMED, GroundStation, ground_station, px4_mode, stack, start, take_off)

NAN = math.nan
POS_YAW = 0b1001_1111_1000  # type_mask: position + yaw used; velocity, acceleration not
VEL_ONLY = 0b1101_1100_0111  # velocity used, position / acceleration / yaw not
M = mavlink


def local_sp(bench_or_mav, north: float, east: float, down: float, mask: int = POS_YAW,
             vel=(0.0, 0.0, 0.0), yaw: float = 0.0, target: int = 1):
    mav = bench_or_mav.client.mav if isinstance(bench_or_mav, Bench) else bench_or_mav
    return mav.set_position_target_local_ned_encode(
        0, target, 1, M.MAV_FRAME_LOCAL_NED, mask, north, east, down, *vel, 0, 0, 0, yaw, 0)


class Airborne(Bench):
    """The bench with the vehicle armed and hovering at ``alt_m`` above the origin (the
    estimate says so; there is no simulator)."""

    def __init__(self, alt_m: float = 1.0, **kw):
        super().__init__(**kw)
        assert self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)[0] == RESULT_ACCEPTED
        self.E[cl.E_POS + 2] = alt_m
        self.step(5)
        assert self.commander.landed == LandedState.IN_AIR
        assert self.commander.request_mode(Mode.HOLD)[0] == RESULT_ACCEPTED
        self.step(2)

    def stream(self, msg, n: int = 10, steps_between: int = 5) -> list:
        """Send ``msg`` ``n`` times, ``steps_between`` control steps apart (a 50 Hz stream)."""
        got = []
        for _ in range(n):
            self.send(msg)
            got += self.step(steps_between)
        return got


@pytest.fixture
def air():
    b = Airborne()
    yield b
    b.close()


# --------------------------------------------------------------- modes other than OFFBOARD
@pytest.mark.parametrize("mode", [Mode.HOLD, Mode.POSITION, Mode.LAND, Mode.RTL,
                                  Mode.TAKEOFF])
def test_a_setpoint_stream_in_another_mode_changes_nothing(air, mode):
    # Given the vehicle in the air in a mode other than OFFBOARD
    if mode == Mode.TAKEOFF:
        assert air.commander.request_takeoff(2.0)[0] == RESULT_ACCEPTED
    else:
        assert air.commander.request_mode(mode)[0] == RESULT_ACCEPTED
    air.step(2)
    target_before = air.commander.target.copy()
    R_before = air.commander.R[cl.R_POS:cl.R_POS + 2].copy()
    # When a valid setpoint 3 m away streams at 50 Hz for 0.2 s
    air.stream(local_sp(air, 3.0, 0.0, -1.0))
    # Then neither the target's horizontal position nor the reference moved, and the mode
    # stayed (LAND's target only descends)
    assert air.commander.mode == mode or (mode == Mode.RTL and air.commander.mode == Mode.LAND)
    assert air.commander.target[0:2] == pytest.approx(target_before[0:2], abs=1e-9)
    assert air.commander.R[cl.R_POS:cl.R_POS + 2] == pytest.approx(R_before, abs=1e-3)
    assert air.link.stats["sp_held"] == 10 and air.link.stats["sp_applied"] == 0


def test_an_experiment_trajectory_is_not_deflected_by_setpoints(air):
    # an experiment (OFFBOARD with a trajectory function, e.g. the paper's helix) is not an
    # offboard stream: setpoints are remembered, never followed
    calls = []
    air.commander.start_trajectory(lambda t, R: (calls.append(t), R.fill(0.0),
                                                 R.__setitem__(cl.R_POS + 2, 1.0)))
    air.step(2)
    air.stream(local_sp(air, 3.0, 0.0, -1.0))
    assert air.link.stats["sp_held"] == 10 and air.link.stats["sp_applied"] == 0
    assert air.commander.R[cl.R_POS:cl.R_POS + 3] == pytest.approx([0.0, 0.0, 1.0])
    assert calls  # the trajectory kept flying


# ------------------------------------------------------------------------------- OFFBOARD
def test_offboard_needs_a_stream_first_then_obeys_it(air):
    # OFFBOARD is refused without a stream (PX4's rule)
    result, got = air.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    assert result == RESULT_DENIED
    assert any("no SET_POSITION_TARGET setpoint stream" in t for t in texts(got))
    # attitude setpoints are not flown: each refused and said (they were silently ignored),
    # and they are no stream for OFFBOARD
    att = M.MAVLink_set_attitude_target_message(0, 1, 1, 0b0000_0111, [1.0, 0.0, 0.0, 0.0],
                                                0.0, 0.0, 0.0, 0.5)
    refused = air.link.stats["sp_refused"]
    got = air.stream(att, n=3)
    assert air.link.stats["sp_refused"] == refused + 3
    assert any("SET_ATTITUDE_TARGET unsupported" in t for t in texts(got)), texts(got)
    result, got = air.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    assert result == RESULT_DENIED
    assert any("no SET_POSITION_TARGET setpoint stream" in t for t in texts(got)), texts(got)
    # Given a stream (held, nothing moves), When OFFBOARD is selected
    air.stream(local_sp(air, 2.0, 1.0, -1.5), n=3)
    assert air.commander.mode == Mode.HOLD
    result, _ = air.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    assert result == RESULT_ACCEPTED
    # Then the remembered setpoint is the target at once (north 2, east 1, down -1.5 -> ENU)
    assert air.commander.mode == Mode.OFFBOARD
    assert air.commander.target == pytest.approx([1.0, 2.0, 1.5])
    # and new setpoints move it
    air.stream(local_sp(air, -1.0, 0.5, -2.0), n=3)
    assert air.commander.target == pytest.approx([0.5, -1.0, 2.0])
    assert air.link.stats["sp_applied"] == 3
    # When the stream stops for more than 1 s of sim time, Then HOLD
    air.step(260)
    assert air.commander.mode == Mode.HOLD
    assert any("offboard setpoints lost" in t for t in texts(air.received))


def _ref(air) -> tuple[np.ndarray, np.ndarray]:
    """The commander's reference: position and velocity, ENU."""
    R = air.commander.R
    return R[cl.R_POS:cl.R_POS + 3].copy(), R[cl.R_VEL:cl.R_VEL + 3].copy()


def test_velocity_setpoints_fly_at_that_velocity_and_stop_when_it_is_zero(air):
    """PX4's velocity control in OFFBOARD (type_mask: position ignored, velocity used): the
    reference moves at the setpoint velocity, axis by axis, and brakes to a stop at zero."""
    air.stream(local_sp(air, 0.0, 0.0, -1.0), n=2)
    assert air.commander.request_mode(Mode.OFFBOARD)[0] == RESULT_ACCEPTED
    air.stream(local_sp(air, 0.0, 0.0, -1.0), n=50)  # settled at 1 m
    p0, _ = _ref(air)
    # 0.5 m/s north (NED vx), 0.2 m/s up (NED vz = -0.2), for 3 s of sim time (50 Hz stream)
    air.stream(local_sp(air, NAN, NAN, NAN, mask=VEL_ONLY, vel=(0.5, 0.0, -0.2)), n=150)
    p1, v1 = _ref(air)
    assert v1 == pytest.approx([0.0, 0.5, 0.2], abs=0.01)  # ENU: north = y, up = z
    assert p1[1] - p0[1] == pytest.approx(0.5 * 3.0, abs=0.35)  # less the time to speed up
    assert p1[2] - p0[2] == pytest.approx(0.2 * 3.0, abs=0.15)
    assert abs(p1[0] - p0[0]) < 1e-6
    assert air.link.stats["sp_applied"] >= 150
    # velocity zero: it brakes to a stop (no return to an old target)
    air.stream(local_sp(air, NAN, NAN, NAN, mask=VEL_ONLY, vel=(0.0, 0.0, 0.0)), n=100)
    p2, v2 = _ref(air)
    assert np.abs(v2).max() < 0.01
    assert 0.0 < p2[1] - p1[1] < 0.5  # the braking distance, forward
    # a position again takes over
    air.stream(local_sp(air, 0.0, 0.0, -1.0), n=400)
    p3, _ = _ref(air)
    assert p3 == pytest.approx([0.0, 0.0, 1.0], abs=0.02)


def test_type_mask_is_read_per_axis(air):
    """Altitude alone (x and y ignored) changes the altitude and holds the horizontal target;
    a velocity on one axis with positions on the others mixes both."""
    air.stream(local_sp(air, 1.0, 2.0, -1.0), n=2)
    assert air.commander.request_mode(Mode.OFFBOARD)[0] == RESULT_ACCEPTED
    air.stream(local_sp(air, 1.0, 2.0, -1.0), n=100)
    z_only = 0b1101_1111_1011  # x, y ignored; z used; velocity, acceleration, yaw ignored
    air.stream(local_sp(air, 0.0, 0.0, -2.0, mask=z_only), n=5)
    assert air.commander.target == pytest.approx([2.0, 1.0, 2.0])  # ENU: east 2, north 1
    # north by velocity, east and down by position
    mixed = 0b1101_1111_0001  # x (north) position ignored, y and z used; vx used, vy, vz not
    air.stream(local_sp(air, NAN, 2.0, -2.0, mask=mixed, vel=(0.4, 0.0, 0.0)), n=100)
    p, v = _ref(air)
    assert v[1] == pytest.approx(0.4, abs=0.02)  # north at 0.4 m/s
    assert air.commander.target[0] == pytest.approx(2.0) and air.commander.target[2] == \
        pytest.approx(2.0)


def test_a_velocity_stops_at_the_fence_and_above_home(air):
    air.stream(local_sp(air, 0.0, 0.0, -1.0), n=2)
    assert air.commander.request_mode(Mode.OFFBOARD)[0] == RESULT_ACCEPTED
    # 2 m/s east for 10 s would be 20 m: the target stops at GF_MAX_HOR_DIST (6 m)
    air.stream(local_sp(air, NAN, NAN, NAN, mask=VEL_ONLY, vel=(0.0, 2.0, 0.0)), n=500)
    assert math.hypot(*air.commander.target[0:2]) <= 6.0 + 1e-9
    assert _ref(air)[0][0] == pytest.approx(6.0, abs=0.05)
    # along the fence: a velocity across it (north, from 6 m east) stops where its own line
    # meets the fence, not sliding round the circle
    air.stream(local_sp(air, 0.0, 5.5, -1.0), n=400)
    assert _ref(air)[0][0:2] == pytest.approx([5.5, 0.0], abs=0.02)
    air.stream(local_sp(air, NAN, NAN, NAN, mask=VEL_ONLY, vel=(1.0, 0.0, 0.0)), n=500)
    p, _ = _ref(air)
    assert p[0] == pytest.approx(5.5, abs=0.05)  # east unchanged
    assert p[1] == pytest.approx(math.sqrt(36.0 - 5.5 ** 2), abs=0.05)  # north to the fence
    # down at 1 m/s: the target stops at home's height
    air.stream(local_sp(air, NAN, NAN, NAN, mask=VEL_ONLY, vel=(0.0, 0.0, 1.0)), n=250)
    assert air.commander.target[2] >= 0.0
    assert _ref(air)[0][2] == pytest.approx(0.0, abs=0.02)


@pytest.mark.parametrize("mask, why", [
    (0b1100_0011_1111, "acceleration only"),  # position, velocity, yaw ignored: accel. only
    (0xFFFF, "no field used"),
])
def test_setpoints_that_steer_nothing_are_refused(air, mask, why):
    air.stream(local_sp(air, 0.0, 0.0, -1.0), n=2)
    assert air.commander.request_mode(Mode.OFFBOARD)[0] == RESULT_ACCEPTED
    refused0 = air.link.stats["sp_refused"]
    air.send(local_sp(air, 0.0, 0.0, -1.0, mask=mask))
    got = air.step(2)
    assert air.link.stats["sp_refused"] == refused0 + 1
    assert any(why in t for t in texts(got)), texts(got)
    # and they do not keep OFFBOARD alive: without valid setpoints it falls back to HOLD
    for _ in range(70):
        air.send(local_sp(air, 0.0, 0.0, -1.0, mask=mask))
        air.step(5)
    assert air.commander.mode == Mode.HOLD


@pytest.mark.parametrize("north, east, down, vel, yaw, why", [
    (1e30, 1e30, -1.0, (0, 0, 0), 0.0, "1.41e+30 m > GF_MAX_HOR_DIST 6 m"),  # finite, absurd
    (NAN, 0.0, -1.0, (0, 0, 0), 0.0, "not finite"),
    (math.inf, 0.0, -1.0, (0, 0, 0), 0.0, "not finite"),
    (7.0, 0.0, -1.0, (0, 0, 0), 0.0, "GF_MAX_HOR_DIST"),  # 7 m from home, fence 6 m
    (4.0, 4.5, -1.0, (0, 0, 0), 0.0, "GF_MAX_HOR_DIST"),  # 6.02 m
    (0.0, 0.0, -6.5, (0, 0, 0), 0.0, "GF_MAX_VER_DIST"),  # 6.5 m above home, fence 6 m
    (0.0, 0.0, 0.5, (0, 0, 0), 0.0, "below home"),
    (0.0, 0.0, -1.0, (0, 0, 0), 1e30, "yaw"),
])
def test_absurd_and_out_of_fence_setpoints_are_refused_counted_and_reported(
        air, north, east, down, vel, yaw, why):
    # Given the vehicle in OFFBOARD following a valid setpoint
    air.stream(local_sp(air, 1.0, 1.0, -1.0), n=2)
    assert air.commander.request_mode(Mode.OFFBOARD)[0] == RESULT_ACCEPTED
    good = air.commander.target.copy()
    refused0 = air.link.stats["sp_refused"]
    # When a bad setpoint arrives
    air.send(local_sp(air, north, east, down, vel=vel, yaw=yaw))
    got = air.step(2)
    # Then it is refused, counted, reported, and the target is the last good one
    assert air.link.stats["sp_refused"] == refused0 + 1
    assert air.commander.target == pytest.approx(good)
    msgs = [t for t in texts(got) if "offboard refused" in t]
    assert len(msgs) == 1 and why in msgs[0], texts(got)
    assert len(msgs[0]) <= 50  # one STATUSTEXT, not chunks
    assert air.commander.mode == Mode.OFFBOARD


def test_absurd_velocity_and_acceleration_are_refused(air):
    air.stream(local_sp(air, 1.0, 1.0, -1.0), n=2)
    assert air.commander.request_mode(Mode.OFFBOARD)[0] == RESULT_ACCEPTED
    air.send(local_sp(air, 1.0, 1.0, -1.0, mask=0b1001_1100_0000, vel=(1e30, 0.0, 0.0)))
    got = air.step(2)
    assert air.link.stats["sp_refused"] == 1
    assert any("velocity beyond" in t for t in texts(got))


def test_the_fence_follows_its_parameters(air):
    # GF_MAX_HOR_DIST / GF_MAX_VER_DIST are MAVLink parameters with units and ranges
    spec = air.params.spec("GF_MAX_HOR_DIST")
    assert (spec.unit, spec.min, spec.default) == ("m", 0.5, 6.0)
    assert air.params.spec("GF_MAX_VER_DIST").unit == "m"
    assert not air.params.set("GF_MAX_HOR_DIST", 0.0)[0]  # below its range
    air.stream(local_sp(air, 1.0, 1.0, -1.0), n=2)
    assert air.commander.request_mode(Mode.OFFBOARD)[0] == RESULT_ACCEPTED
    # 9 m away: refused with the default, obeyed with a 10 m fence
    air.send(local_sp(air, 9.0, 0.0, -1.0))
    air.step(2)
    assert air.commander.target[1] == pytest.approx(1.0)
    assert air.params.set("GF_MAX_HOR_DIST", 10.0)[0]
    air.send(local_sp(air, 9.0, 0.0, -1.0))
    air.step(2)
    assert air.commander.target[1] == pytest.approx(9.0)


def test_refusals_are_reported_at_most_once_per_second_and_all_counted(air):
    # When a bad setpoint streams at 250 Hz for 2.4 s of (synthetic) wall time
    bad = local_sp(air, 1e30, 0.0, -1.0)
    got = []
    n = 600
    for _ in range(n):
        air.send(bad)
        got += air.step()
    # Then every one is counted, and one STATUSTEXT per SP_TEXT_INTERVAL_S goes out, the later
    # ones saying how many were refused in between
    assert air.link.stats["sp_refused"] == n
    msgs = [t for t in texts(got) if "offboard refused" in t]
    wall_s = n * 0.004
    assert len(msgs) == math.floor(wall_s / SP_TEXT_INTERVAL_S) + 1, msgs


def test_a_refused_stream_does_not_make_offboard_selectable(air):
    air.stream(local_sp(air, 50.0, 0.0, -1.0), n=5)
    assert air.link.stats["sp_refused"] == 5
    assert air.commander.request_mode(Mode.OFFBOARD)[0] == RESULT_DENIED


def test_setpoints_in_other_frames_or_for_other_systems_are_not_obeyed(air):
    air.stream(local_sp(air, 1.0, 1.0, -1.0), n=2)
    assert air.commander.request_mode(Mode.OFFBOARD)[0] == RESULT_ACCEPTED
    good = air.commander.target.copy()
    other = air.client.mav.set_position_target_local_ned_encode(
        0, 1, 1, M.MAV_FRAME_LOCAL_ENU, POS_YAW, 2.0, 0.0, -1.0, 0, 0, 0, 0, 0, 0, 0.0, 0)
    air.send(other)
    air.send(local_sp(air, 2.0, 2.0, -1.0, target=2))
    got = air.step(2)
    assert air.commander.target == pytest.approx(good)
    assert air.link.stats["sp_refused"] == 1 and air.link.stats["rx_ignored"] >= 1
    assert any("frame" in t for t in texts(got))


def _sp(air, frame, mask, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), yaw=0.0, yaw_rate=0.0):
    return air.client.mav.set_position_target_local_ned_encode(
        0, 1, 1, frame, mask, *pos, *vel, 0, 0, 0, yaw, yaw_rate)


VEL_YAW_RATE = 0b0101_1100_0111  # velocity and yaw rate used (MAVSDK's set_velocity_body)


def test_body_and_offset_frames_as_px4_reads_them(air):
    """BODY_NED velocities are forward / right / down of the vehicle's heading (MAVSDK's
    set_velocity_body, with its yaw rate); LOCAL_OFFSET_NED and BODY_OFFSET_NED positions are
    offsets from where the vehicle is."""
    air.stream(local_sp(air, 0.0, 0.0, -1.0), n=2)
    assert air.commander.request_mode(Mode.OFFBOARD)[0] == RESULT_ACCEPTED
    air.E[cl.E_EUL + 2] = 0.0  # facing east (ENU yaw 0): forward = east, right = south
    air.stream(_sp(air, M.MAV_FRAME_BODY_NED, VEL_ONLY, vel=(0.4, 0.2, 0.0)), n=100)
    _, v = _ref(air)
    assert v == pytest.approx([0.4, -0.2, 0.0], abs=0.02)  # ENU: 0.4 east, 0.2 south
    air.E[cl.E_EUL + 2] = math.pi / 2  # facing north: forward = north, right = east
    air.stream(_sp(air, M.MAV_FRAME_BODY_NED, VEL_ONLY, vel=(0.4, 0.0, 0.0)), n=100)
    _, v = _ref(air)
    assert v == pytest.approx([0.0, 0.4, 0.0], abs=0.02)
    # a yaw rate (NED: clockwise positive) turns the yaw setpoint at that rate
    yaw0 = air.commander.yaw_sp_rad
    air.stream(_sp(air, M.MAV_FRAME_BODY_NED, VEL_YAW_RATE, yaw_rate=0.5), n=50)  # 1 s
    turned = math.remainder(air.commander.yaw_sp_rad - yaw0, 2 * math.pi)
    assert turned == pytest.approx(-0.5, abs=0.03)  # ENU: counter-clockwise positive
    # offsets from where the vehicle is (the estimate: at the origin, 1 m up)
    air.E[cl.E_POS:cl.E_POS + 3] = (1.0, 2.0, 1.0)
    air.step(1)
    air.stream(_sp(air, M.MAV_FRAME_LOCAL_OFFSET_NED, POS_YAW, pos=(0.5, 0.0, -0.5)), n=2)
    assert air.commander.target == pytest.approx([1.0, 2.5, 1.5])  # 0.5 north, 0.5 up
    air.stream(_sp(air, M.MAV_FRAME_BODY_OFFSET_NED, POS_YAW, pos=(1.0, 0.0, 0.0)), n=2)
    assert air.commander.target == pytest.approx([1.0, 3.0, 1.0])  # 1 m forward = north


def test_global_setpoints_are_converted_and_fenced(air):
    # SET_POSITION_TARGET_GLOBAL_INT at the origin's latitude, 1e-5 deg of longitude east
    # (0.75 m at 47.4 deg), 1.5 m above home
    lat, lon = int(round(ORIGIN[0] * 1e7)), int(round(ORIGIN[1] * 1e7)) + 100

    def gsp(lat_int, lon_int, alt_m):
        return air.client.mav.set_position_target_global_int_encode(
            0, 1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, POS_YAW, lat_int, lon_int, alt_m,
            0, 0, 0, 0, 0, 0, 0.0, 0)

    air.stream(gsp(lat, lon, 1.5), n=2)
    assert air.commander.request_mode(Mode.OFFBOARD)[0] == RESULT_ACCEPTED
    east_m = math.radians(1e-5) * 6378137.0 * math.cos(math.radians(ORIGIN[0])) / \
        math.sqrt(1 - 0.00669438 * math.sin(math.radians(ORIGIN[0])) ** 2)
    assert air.commander.target == pytest.approx([east_m, 0.0, 1.5], abs=1e-3)
    # 1e-3 deg north (111 m): outside the fence; latitude 200 deg: not on Earth
    air.send(gsp(lat + 10_000, lon, 1.5))
    air.send(gsp(2_000_000_000, lon, 1.5))
    got = air.step(2)
    assert air.link.stats["sp_refused"] == 2
    assert air.commander.target == pytest.approx([east_m, 0.0, 1.5], abs=1e-3)
    assert any("GF_MAX_HOR_DIST" in t for t in texts(got))


def test_reposition_holds_at_the_new_position_inside_the_fence_only(air):
    # QGC's PX4 "Pause": DO_REPOSITION with NaN position -> HOLD where the reference is
    result, _ = air.command(M.MAV_CMD_DO_REPOSITION, -1, 1, 0, NAN, NAN, NAN, NAN)
    assert result == RESULT_ACCEPTED and air.commander.mode == Mode.HOLD
    # "Change altitude": NaN lat/lon, AMSL altitude
    result, _ = air.command(M.MAV_CMD_DO_REPOSITION, -1, 1, 0, NAN, NAN, NAN, ORIGIN[2] + 2.0)
    assert result == RESULT_ACCEPTED
    assert air.commander.target[2] == pytest.approx(2.0, abs=1e-3)
    # "Go to location" 111 m north: outside the fence
    result, got = air.command(M.MAV_CMD_DO_REPOSITION, -1, 1, 0, NAN, ORIGIN[0] + 1e-3,
                              ORIGIN[1], ORIGIN[2] + 1.0)
    assert result == RESULT_DENIED and any("GF_MAX_HOR_DIST" in t for t in texts(got))
    # the yaw (param4, from north, clockwise; radians under the px4 identity, as PX4 and
    # MAVSDK's goto_location) and ground speed (param1) are flown: they were ignored (found by
    # review); NaN keeps the heading, -1 the speed
    yaw_before = air.commander.yaw_sp_rad
    result, _ = air.command(M.MAV_CMD_DO_REPOSITION, -1, 1, 0, NAN, NAN, NAN, ORIGIN[2] + 1.0)
    assert result == RESULT_ACCEPTED and air.commander.yaw_sp_rad == yaw_before
    assert air.commander.speed_cmd == {}
    result, _ = air.command(M.MAV_CMD_DO_REPOSITION, 0.3, 1, 0, math.radians(30.0), NAN, NAN,
                            ORIGIN[2] + 1.0)
    assert result == RESULT_ACCEPTED
    assert air.commander.yaw_sp_rad == pytest.approx(math.radians(60.0))  # ENU: 60 deg from east
    assert air.commander.speed_limits()[0] == pytest.approx(0.3)
    air.step(2)
    assert air.commander.R[cl.R_YAW] != yaw_before
    result, _ = air.command(M.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.inf, NAN, NAN, NAN)
    assert result == RESULT_DENIED


def test_reposition_yaw_is_in_degrees_under_the_generic_identity():
    """The MAVLink spec's unit for DO_REPOSITION's param4 (degrees) under the generic identity;
    the px4 identity reads radians, as PX4 (above)."""
    b = Airborne(identity="generic")
    try:
        result, _ = b.command(M.MAV_CMD_DO_REPOSITION, -1, 1, 0, 30.0, NAN, NAN, ORIGIN[2] + 1.0)
        assert result == RESULT_ACCEPTED
        assert b.commander.yaw_sp_rad == pytest.approx(math.radians(60.0))
    finally:
        b.close()


# --------------------------------------------------------------------- the real processes
def _pos_ned(gcs: GroundStation):
    m = gcs.wait_type("LOCAL_POSITION_NED", 5.0)
    return np.array([m.x, m.y, m.z])


def _stream_for(gcs: GroundStation, msg, sim_s: float, wall_timeout: float) -> None:
    """Send ``msg`` with every batch of telemetry received (about 50 Hz) for ``sim_s``."""
    n = 0
    for m in gcs.run_for_sim(sim_s, wall_timeout):
        if m.get_type() == "ATTITUDE":
            n += 1
            gcs.send(msg)
    assert n > 10


def test_processes_a_stray_stream_moves_neither_a_hold_nor_a_landing_but_offboard_follows(
        stack, ground_station):
    """Given the real stack hovering at 1 m in HOLD (--speed 2)
    When a setpoint 3 m north streams for 3 s of sim time, Then the vehicle stays within 0.15 m;
    When OFFBOARD is selected, Then it flies there;
    When it lands (LAND) under the same stream 3 m away, Then it touches down within 0.2 m of
    where the landing began."""
    stack.start_sitl("--speed", "2")
    stack.start_autopilot()
    gcs = ground_station(stack)
    gcs.wait_sim_running()
    take_off(gcs, 1.0, timeout=40.0)
    gcs.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_MODE, 0,
                                            M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3, 0, 0,
                                            0, 0))
    gcs.wait_type("HEARTBEAT", 10.0, lambda m: px4_mode(m.custom_mode) == "AUTO.LOITER")
    start = _pos_ned(gcs)
    sp = M.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, M.MAV_FRAME_LOCAL_NED, POS_YAW, start[0] + 3.0, start[1], -1.0,
        0, 0, 0, 0, 0, 0, 0.0, 0)
    _stream_for(gcs, sp, 3.0, 30.0)
    held = _pos_ned(gcs)
    assert np.linalg.norm(held[0:2] - start[0:2]) < 0.15, (start, held)

    # OFFBOARD while the stream goes on: it flies 3 m north
    gcs.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_MODE, 0,
                                            M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0, 0, 0,
                                            0, 0))
    _stream_for(gcs, sp, 6.0, 40.0)
    there = _pos_ned(gcs)
    assert abs(there[0] - (start[0] + 3.0)) < 0.3, (start, there)

    # LAND under a stream 3 m back south: the touchdown stays where the landing began
    back = M.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, M.MAV_FRAME_LOCAL_NED, POS_YAW, start[0], start[1], -1.0,
        0, 0, 0, 0, 0, 0, 0.0, 0)
    gcs.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0))
    land_start = _pos_ned(gcs)
    for m in gcs.messages(60.0):
        if m.get_type() == "ATTITUDE":
            gcs.send(back)
        if m.get_type() == "HEARTBEAT" and not m.base_mode & ARMED:
            break
    else:
        raise AssertionError("no touchdown and disarm within 60 s")
    down = _pos_ned(gcs)
    assert np.linalg.norm(down[0:2] - land_start[0:2]) < 0.2, (land_start, down)
    assert down[2] > -0.05  # on the ground
    assert "Traceback" not in stack.autopilot.text() + stack.sitl.text()


def test_processes_offboard_velocity_setpoints_fly_the_vehicle(stack, ground_station):
    """Given the real stack hovering at 1 m in OFFBOARD (--speed 2)
    When 0.5 m/s north streams for 4 s of sim time (position ignored: MAVSDK's
    set_velocity_ned), Then the vehicle moves north at about that speed, holding its
    altitude; When the velocity is zero, Then it stops."""
    stack.start_sitl("--speed", "2")
    stack.start_autopilot()
    gcs = ground_station(stack)
    gcs.wait_sim_running()
    take_off(gcs, 1.0, timeout=40.0)
    start = _pos_ned(gcs)
    hold = M.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, M.MAV_FRAME_LOCAL_NED, POS_YAW, start[0], start[1], -1.0,
        0, 0, 0, 0, 0, 0, 0.0, 0)
    _stream_for(gcs, hold, 0.5, 20.0)
    gcs.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_MODE, 0,
                                            M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0, 0, 0,
                                            0, 0))
    _stream_for(gcs, hold, 1.0, 20.0)
    p0 = _pos_ned(gcs)
    fly = M.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, M.MAV_FRAME_LOCAL_NED, VEL_ONLY, 0, 0, 0, 0.5, 0.0, 0.0, 0, 0, 0, 0.0, 0)
    _stream_for(gcs, fly, 4.0, 40.0)
    p1 = _pos_ned(gcs)
    v1 = gcs.wait_type("LOCAL_POSITION_NED", 5.0)
    assert 1.2 < p1[0] - p0[0] < 2.2, (p0, p1)  # 0.5 m/s for 4 s, less speeding up
    assert abs(p1[1] - p0[1]) < 0.15 and abs(p1[2] - p0[2]) < 0.1, (p0, p1)
    assert v1.vx == pytest.approx(0.5, abs=0.15)
    stop = M.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, M.MAV_FRAME_LOCAL_NED, VEL_ONLY, 0, 0, 0, 0.0, 0.0, 0.0, 0, 0, 0, 0.0, 0)
    _stream_for(gcs, stop, 3.0, 30.0)
    p2 = _pos_ned(gcs)
    v2 = gcs.wait_type("LOCAL_POSITION_NED", 5.0)
    assert abs(v2.vx) < 0.1 and 0.0 < p2[0] - p1[0] < 0.8, (p1, p2)
    assert "Traceback" not in stack.autopilot.text() + stack.sitl.text()
