"""Conformance of the GCS link to the MAVLink spec and to PX4, through the real processes.

Three deviations a review with real MAVLink clients found against the stack (default px4
identity), each checked here as such a client sees it: ``qball-sitl`` + ``qball-autopilot`` as
subprocesses on free loopback ports and test_stack's raw pymavlink ground station (GCS
HEARTBEAT every wall second, sim clock from ``time_boot_ms``) exchanging MAVLink over UDP on
127.0.0.1:

1. every MISSION_ACK of a transfer carries the transfer's ``mission_type`` (a GCS matches the
   ACK to its upload by it), also the one that refuses an item of another type;
2. GET_MESSAGE_INTERVAL reports the interval a stream is sent at (the spec's "interval between
   two messages"), not the one asked for: never shorter than the control period;
3. EXTENDED_SYS_STATE reports MAV_LANDED_STATE_TAKEOFF while the vehicle climbs to a takeoff
   setpoint (a mission's NAV_TAKEOFF, the climb to MIS_TAKEOFF_ALT before a mission started on
   the ground, the TAKEOFF mode), as PX4 does and as it reports LANDING while landing.

Every wait is bounded in wall time and in the number of messages read; every process is
killed at teardown (test_stack's fixtures).
"""
from __future__ import annotations

import math

import pytest

from autopilot.gcs.missions import MAX_ITEMS
from test_stack import (  # noqa: F401  (start, stack, ground_station: fixtures used here)
    ACCEPTED, ARMED, GCS_COMPID, GCS_SYSID, MAX_MSGS, GroundStation, ground_station,
    mavlink, stack, start)

M = mavlink
NAN = math.nan
REL_INT = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
MISSION, FENCE, ALL = (M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_FENCE,
                       M.MAV_MISSION_TYPE_ALL)
ON_GROUND, IN_AIR, TAKEOFF, LANDING = (M.MAV_LANDED_STATE_ON_GROUND, M.MAV_LANDED_STATE_IN_AIR,
                                       M.MAV_LANDED_STATE_TAKEOFF, M.MAV_LANDED_STATE_LANDING)
LOCAL_POSITION_NED = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED
EXTENDED_SYS_STATE = M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
M_PER_DEG_LAT = 111_320.0  # near enough for metre offsets inside the geofence


def start_pair(stack, ground_station, *sitl_args: str, autopilot_args=()) -> GroundStation:
    stack.start_sitl(*sitl_args)
    stack.start_autopilot(*autopilot_args)
    gcs = ground_station(stack)
    gcs.wait_sim_running()
    return gcs


def mission_ack(gcs: GroundStation, timeout: float = 5.0):
    """The next MISSION_ACK addressed to this ground station."""
    return gcs.wait_type("MISSION_ACK", timeout,
                         lambda m: (m.target_system, m.target_component) == (GCS_SYSID,
                                                                             GCS_COMPID))


def no_mission_traffic(gcs: GroundStation, wall_s: float) -> list:
    """The MISSION_REQUEST_INT / MISSION_ACK that arrive in ``wall_s`` (wall time: the
    vehicle's mission protocol timers are wall clock; its re-request comes after 0.25 s)."""
    return [m for m in gcs.messages(wall_s)
            if m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK")]


def item(seq: int, command: int, lat_lon_alt: tuple[float, float, float],
         params=(0.0, 0.0, 0.0, NAN), mission_type: int = MISSION, frame: int = REL_INT):
    lat, lon, alt = lat_lon_alt
    return M.MAVLink_mission_item_int_message(1, 1, seq, frame, command, 0, 1, *params,
                                              int(round(lat * 1e7)), int(round(lon * 1e7)),
                                              alt, mission_type)


def upload(gcs: GroundStation, items: list, timeout: float = 10.0):
    """MISSION_COUNT, then every requested item, until the MISSION_ACK (returned)."""
    gcs.send(M.MAVLink_mission_count_message(1, 1, len(items), MISSION))
    for m in gcs.messages(timeout):
        if m.get_type() == "MISSION_REQUEST_INT":
            assert m.mission_type == MISSION
            gcs.send(items[m.seq])
        elif m.get_type() == "MISSION_ACK" and m.target_system == GCS_SYSID:
            return m
    raise AssertionError(f"upload of {len(items)} items: no MISSION_ACK in {timeout} s")


def here(gcs: GroundStation) -> tuple[float, float]:
    """The vehicle's (lat, lon) in degrees (on the ground at home)."""
    g = gcs.wait_type("GLOBAL_POSITION_INT", 10.0)
    return g.lat * 1e-7, g.lon * 1e-7


# ================================================================================================
# 1. MISSION_ACK carries the transfer's mission_type
# ================================================================================================

def two_item_upload_started(stack, ground_station):
    """A vehicle on the ground at home and the MISSION upload of two waypoints begun (its item
    0 requested): (ground station, home lat, home lon, the two items)."""
    gcs = start_pair(stack, ground_station, "--speed", "2")
    lat, lon = here(gcs)
    wp = [item(k, M.MAV_CMD_NAV_WAYPOINT, (lat, lon + k * 1e-5, 1.0)) for k in range(2)]
    gcs.send(M.MAVLink_mission_count_message(1, 1, 2, MISSION))
    req = gcs.wait_type("MISSION_REQUEST_INT", 5.0)
    assert (req.seq, req.mission_type) == (0, MISSION)
    return gcs, lat, lon, wp


def test_every_mission_ack_of_a_transfer_carries_the_transfers_mission_type(stack,
                                                                            ground_station):
    """Given an upload of a MISSION (MISSION_COUNT count 2, mission_type 0) whose item 0 is
    requested (MISSION_REQUEST_INT seq 0, mission_type 0)
    When the client answers with MISSION_ITEM_INT seq 0 of mission_type 1 (FENCE)
    Then the vehicle refuses it with MISSION_ACK MAV_MISSION_UNSUPPORTED of mission_type 0, the
    upload's (it was 1, the item's, which no GCS matches to its MISSION upload), and the upload
    is over (no more requests);
    And every other MISSION_ACK of an upload, a download or a clear carries the mission_type of
    its transfer: ACCEPTED, a rejected item, NO_SPACE, the repeat of a lost final ACK, a
    download's INVALID_SEQUENCE, a clear of MISSION and of ALL, and the refusal of a FENCE
    upload (FENCE: that transfer's own type)."""
    gcs, lat, lon, wp = two_item_upload_started(stack, ground_station)
    # the review's exchange
    gcs.send(item(0, M.MAV_CMD_NAV_WAYPOINT, (lat, lon, 1.0), mission_type=FENCE))
    ack = mission_ack(gcs)
    assert (ack.type, ack.mission_type) == (M.MAV_MISSION_UNSUPPORTED, MISSION), ack
    assert not no_mission_traffic(gcs, 1.0), "the refused upload went on"

    # an accepted upload; the repeat of its last item (our final ACK lost) gets the same ACK
    ack = upload(gcs, wp)
    assert (ack.type, ack.mission_type) == (M.MAV_MISSION_ACCEPTED, MISSION), ack
    gcs.send(wp[1])
    ack = mission_ack(gcs)
    assert (ack.type, ack.mission_type) == (M.MAV_MISSION_ACCEPTED, MISSION), ack
    # an invalid item (an unknown command) ends the upload with its exact result
    ack = upload(gcs, [wp[0], item(1, 31000, (lat, lon, 1.0))])
    assert (ack.type, ack.mission_type) == (M.MAV_MISSION_UNSUPPORTED, MISSION), ack
    # too many items
    gcs.send(M.MAVLink_mission_count_message(1, 1, MAX_ITEMS + 1, MISSION))
    ack = mission_ack(gcs)
    assert (ack.type, ack.mission_type) == (M.MAV_MISSION_NO_SPACE, MISSION), ack
    # a download beyond the end of the mission
    gcs.send(M.MAVLink_mission_request_int_message(1, 1, 5, MISSION))
    ack = mission_ack(gcs)
    assert (ack.type, ack.mission_type) == (M.MAV_MISSION_INVALID_SEQUENCE, MISSION), ack
    # clears: MISSION and ALL, each acknowledged with its own type
    for mt in (MISSION, ALL):
        gcs.send(M.MAVLink_mission_clear_all_message(1, 1, mt))
        ack = mission_ack(gcs)
        assert (ack.type, ack.mission_type) == (M.MAV_MISSION_ACCEPTED, mt), ack
    # a FENCE upload is another transfer: refused with its own type
    gcs.send(M.MAVLink_mission_count_message(1, 1, 2, FENCE))
    ack = mission_ack(gcs)
    assert (ack.type, ack.mission_type) == (M.MAV_MISSION_UNSUPPORTED, FENCE), ack


def test_a_fence_or_rally_request_during_a_mission_upload_is_refused_and_the_upload_goes_on(
        stack, ground_station):
    """Given an upload of a MISSION of 2 items whose item 0 is requested
    When the same client sends a FENCE MISSION_COUNT and a RALLY MISSION_CLEAR_ALL (other
    transfers, of types the vehicle does not store)
    Then the upload is refused with MISSION_ACK MAV_MISSION_UNSUPPORTED and the clear accepted
    (nothing stored), each with its own type, and the MISSION upload goes on: its items are
    requested and it ends with ACCEPTED of type MISSION
    (before, the FENCE refusal also ended the MISSION upload, whose client then waited for an
    ACK of its own type that never came)."""
    gcs, lat, lon, wp = two_item_upload_started(stack, ground_station)
    gcs.send(M.MAVLink_mission_count_message(1, 1, 3, FENCE))
    ack = mission_ack(gcs)
    assert (ack.type, ack.mission_type) == (M.MAV_MISSION_UNSUPPORTED, FENCE), ack
    gcs.send(M.MAVLink_mission_clear_all_message(1, 1, M.MAV_MISSION_TYPE_RALLY))
    ack = mission_ack(gcs)
    assert (ack.type, ack.mission_type) == (M.MAV_MISSION_ACCEPTED,
                                            M.MAV_MISSION_TYPE_RALLY), ack
    final = None
    for m in gcs.messages(10.0):
        if m.get_type() == "MISSION_REQUEST_INT":
            assert m.mission_type == MISSION
            gcs.send(wp[m.seq])
        elif m.get_type() == "MISSION_ACK" and m.target_system == GCS_SYSID:
            final = m
            break
    assert final is not None, "the MISSION upload ended with no ACK"
    assert (final.type, final.mission_type) == (M.MAV_MISSION_ACCEPTED, MISSION), final
    gcs.send(M.MAVLink_mission_request_list_message(1, 1, MISSION))
    count = gcs.wait_type("MISSION_COUNT", 5.0, lambda m: m.mission_type == MISSION)
    assert count.count == 2


# ================================================================================================
# 2. GET_MESSAGE_INTERVAL reports the interval flown
# ================================================================================================

def message_interval_us(gcs: GroundStation, msg_id: int) -> int:
    """GET_MESSAGE_INTERVAL (510): ACCEPTED, and the MESSAGE_INTERVAL's interval_us."""
    gcs.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_GET_MESSAGE_INTERVAL, 0, msg_id,
                                            0, 0, 0, 0, 0, 0))
    ack = got = None
    for m in gcs.messages(5.0):
        if m.get_type() == "COMMAND_ACK" and m.command == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            ack = m.result
        elif m.get_type() == "MESSAGE_INTERVAL" and m.message_id == msg_id:
            got = m.interval_us
        if ack is not None and got is not None:
            assert ack == ACCEPTED
            return got
    raise AssertionError(f"GET_MESSAGE_INTERVAL {msg_id}: ack {ack}, interval {got}")


def stamps_ms(gcs: GroundStation, kind: str, sim_s: float) -> list[int]:
    """The time_boot_ms of every ``kind`` over the next ``sim_s`` of sim time."""
    return [m.time_boot_ms for m in gcs.run_for_sim(sim_s, wall_timeout=sim_s + 20.0)
            if m.get_type() == kind]


def set_interval(gcs: GroundStation, msg_id: int, us: float) -> None:
    assert gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, us) == ACCEPTED
    list(gcs.run_for_sim(0.1, wall_timeout=10.0))  # the messages sent before it was applied


@pytest.mark.parametrize("hil_rate_hz", [250, 125])
def test_get_message_interval_reports_the_interval_the_stream_is_sent_at(
        stack, ground_station, hil_rate_hz):
    """Given the stack at a control (HIL) rate of 250 Hz and of 125 Hz
    When LOCAL_POSITION_NED is asked for every 100 us (SET_MESSAGE_INTERVAL: ACCEPTED, as PX4
    accepts it)
    Then it streams once per control step (4000 / 8000 us apart in sim time) and
    GET_MESSAGE_INTERVAL says so: interval_us 4000 / 8000, not the 100 asked for (it was);
    And an interval longer than the control period is reported as asked and flown so on average
    (10 ms: at 250 Hz 8 and 12 ms apart, at 125 Hz 8 and 16 ms), -1 (off) stays -1, 0 (the
    default) reports the default 30 Hz, and a message the vehicle never streams 0."""
    gcs = start_pair(stack, ground_station, "--speed", "1", "--hil-rate", str(hil_rate_hz),
                     autopilot_args=("--hil-rate", str(hil_rate_hz)))
    period_us = round(1e6 / hil_rate_hz)

    set_interval(gcs, LOCAL_POSITION_NED, 100)
    t = stamps_ms(gcs, "LOCAL_POSITION_NED", 0.5)
    gaps = {b - a for a, b in zip(t, t[1:])}
    assert len(t) >= 0.4 * hil_rate_hz and gaps == {period_us // 1000}, (len(t), gaps)
    assert message_interval_us(gcs, LOCAL_POSITION_NED) == period_us

    set_interval(gcs, LOCAL_POSITION_NED, 10_000)
    t = stamps_ms(gcs, "LOCAL_POSITION_NED", 2.0)
    mean_ms = (t[-1] - t[0]) / (len(t) - 1)
    assert len(t) >= 150 and abs(mean_ms - 10.0) < 0.1, (len(t), mean_ms)
    assert message_interval_us(gcs, LOCAL_POSITION_NED) == 10_000

    set_interval(gcs, LOCAL_POSITION_NED, -1)
    assert not stamps_ms(gcs, "LOCAL_POSITION_NED", 0.5)
    assert message_interval_us(gcs, LOCAL_POSITION_NED) == -1
    set_interval(gcs, LOCAL_POSITION_NED, 0)
    assert message_interval_us(gcs, LOCAL_POSITION_NED) == 33_333  # 30 Hz
    assert message_interval_us(gcs, M.MAVLINK_MSG_ID_DISTANCE_SENSOR) == 0


# ================================================================================================
# 3. EXTENDED_SYS_STATE reports TAKEOFF
# ================================================================================================

def collapse(states: list[int]) -> list[int]:
    return [s for k, s in enumerate(states) if k == 0 or s != states[k - 1]]


class Flight:
    """What a flight's telemetry said, in the order it came: every EXTENDED_SYS_STATE with the
    height then (LOCAL_POSITION_NED -z) and the MISSION_ITEM_REACHED seqs seen before it; the
    COMMAND_ACK results; whether the vehicle is armed (HEARTBEAT)."""

    def __init__(self):
        self.samples: list[tuple[int, float, tuple[int, ...]]] = []  # (state, height, reached)
        self.reached: list[int] = []
        self.acks: dict[int, int] = {}
        self.armed = False
        self.airborne = False  # a landed state other than ON_GROUND was reported
        self.height = 0.0

    def states(self) -> list[int]:
        return collapse([s for s, _, _ in self.samples])

    def heights(self, state: int) -> list[float]:
        return [h for s, h, _ in self.samples if s == state]

    def reached_before(self, state: int) -> list[tuple[int, ...]]:
        return [r for s, _, r in self.samples if s == state]

    def landed_and_disarmed(self) -> bool:
        return (self.airborne and not self.armed and bool(self.samples)
                and self.samples[-1][0] == ON_GROUND)

    def read(self, m) -> None:
        kind = m.get_type()
        if kind == "LOCAL_POSITION_NED":
            self.height = -m.z
        elif kind == "MISSION_ITEM_REACHED":
            self.reached.append(m.seq)
        elif kind == "EXTENDED_SYS_STATE":
            self.samples.append((m.landed_state, self.height, tuple(self.reached)))
            self.airborne = self.airborne or m.landed_state != ON_GROUND
        elif kind == "HEARTBEAT" and m.get_srcComponent() == 1:
            self.armed = bool(m.base_mode & ARMED)
        elif kind == "COMMAND_ACK" and m.target_system == GCS_SYSID:
            self.acks[m.command] = m.result


def record(gcs: GroundStation, flight: Flight, until, what: str, timeout: float = 60.0):
    """Read the telemetry into ``flight`` until ``until(flight)`` (bounded in wall time and in
    messages)."""
    for m in gcs.messages(timeout, max_msgs=MAX_MSGS):
        flight.read(m)
        if until(flight):
            return flight
    raise AssertionError(f"not {what} within {timeout} s: landed states {flight.states()}, "
                         f"acks {flight.acks}; texts {gcs.texts[-8:]}")


def command(gcs: GroundStation, flight: Flight, cmd: int, *params: float) -> None:
    """COMMAND_LONG, its ACCEPTED awaited while ``flight`` records (nothing is missed)."""
    p = list(params) + [0.0] * (7 - len(params))
    flight.acks.pop(cmd, None)
    gcs.send(M.MAVLink_command_long_message(1, 1, cmd, 0, *p))
    record(gcs, flight, lambda f: cmd in f.acks, f"COMMAND_ACK {cmd}", 10.0)
    assert flight.acks[cmd] == ACCEPTED, (cmd, flight.acks[cmd], gcs.texts[-5:])


def fly_mission(gcs: GroundStation, items: list) -> Flight:
    """Upload ``items``, select AUTO.MISSION on the ground, arm (the mission starts), record
    the flight until the disarm after its NAV_LAND."""
    ack = upload(gcs, items)
    assert ack.type == M.MAV_MISSION_ACCEPTED, (ack, gcs.texts[-5:])
    flight = Flight()
    command(gcs, flight, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 4)
    command(gcs, flight, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    return record(gcs, flight, Flight.landed_and_disarmed, "landed and disarmed")


def test_extended_sys_state_reports_takeoff_while_climbing_to_a_takeoff_setpoint(
        stack, ground_station):
    """Given the stack (px4 identity) with EXTENDED_SYS_STATE streamed at 50 Hz
    When it flies (a) a mission NAV_TAKEOFF 1 m, NAV_WAYPOINT, NAV_LAND; (b) a mission without a
    NAV_TAKEOFF (NAV_WAYPOINT 1.5 m, NAV_LAND), started on the ground, which climbs to
    MIS_TAKEOFF_ALT (1 m) first; (c) NAV_TAKEOFF 1 m (the TAKEOFF mode), a hover, NAV_LAND
    Then each flight's landed states are ON_GROUND, TAKEOFF, IN_AIR, LANDING, ON_GROUND, as
    PX4 reports them (the missions' were ON_GROUND, IN_AIR, LANDING, ON_GROUND: no TAKEOFF);
    TAKEOFF lasts from the lift-off until the takeoff is done: in (a) until its NAV_TAKEOFF is
    reached (every TAKEOFF sample before MISSION_ITEM_REACHED 0, every IN_AIR one after it),
    in (b) until the vehicle is up at MIS_TAKEOFF_ALT, before the first item, in (c) until
    it is at the takeoff altitude (the mode then HOLD)."""
    gcs = start_pair(stack, ground_station, "--speed", "5")
    set_interval(gcs, EXTENDED_SYS_STATE, 20_000)  # 50 Hz: the phases well resolved
    lat, lon = here(gcs)
    north = (lat + 1.0 / M_PER_DEG_LAT, lon)
    expected = [ON_GROUND, TAKEOFF, IN_AIR, LANDING, ON_GROUND]
    gcs.wait_type("SYS_STATUS", 30.0,  # the preflight checks pass (the estimate converged)
                  lambda m: m.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK)

    # (a) a mission with its NAV_TAKEOFF
    a = fly_mission(gcs, [item(0, M.MAV_CMD_NAV_TAKEOFF, (lat, lon, 1.0)),
                          item(1, M.MAV_CMD_NAV_WAYPOINT, (*north, 1.0)),
                          item(2, M.MAV_CMD_NAV_LAND, (*north, 0.0))])
    print(f"(a) landed states {a.states()}, items reached {a.reached}")
    assert a.states() == expected, a.states()
    assert all(0 not in r for r in a.reached_before(TAKEOFF))
    assert all(0 in r for r in a.reached_before(IN_AIR))
    assert len(a.heights(TAKEOFF)) >= 10 and max(a.heights(TAKEOFF)) < 1.05
    assert a.reached == [0, 1, 2]

    # (b) a mission started on the ground without a NAV_TAKEOFF: the climb to MIS_TAKEOFF_ALT
    b = fly_mission(gcs, [item(0, M.MAV_CMD_NAV_WAYPOINT, (*north, 1.5)),
                          item(1, M.MAV_CMD_NAV_LAND, (*north, 0.0))])
    print(f"(b) landed states {b.states()}, items reached {b.reached}")
    assert b.states() == expected, b.states()
    print(f"(b) heights while TAKEOFF {min(b.heights(TAKEOFF)):.3f}.."
          f"{max(b.heights(TAKEOFF)):.3f} m, at the first IN_AIR {b.heights(IN_AIR)[0]:.3f} m")
    assert len(b.heights(TAKEOFF)) >= 10 and max(b.heights(TAKEOFF)) < 1.05
    assert b.heights(IN_AIR)[0] > 0.9  # up at MIS_TAKEOFF_ALT when the climb ended
    assert all(not r for r in b.reached_before(TAKEOFF))  # before the first item
    assert b.reached == [0, 1]

    # (c) the TAKEOFF mode: NAV_TAKEOFF before the arm (QGC's order), a hover, NAV_LAND
    c = Flight()
    command(gcs, c, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, 1.0)
    command(gcs, c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    record(gcs, c, lambda f: len(f.heights(IN_AIR)) >= 50, "hovering")  # 1 s of IN_AIR
    command(gcs, c, M.MAV_CMD_NAV_LAND)
    record(gcs, c, Flight.landed_and_disarmed, "landed and disarmed")
    print(f"(c) landed states {c.states()}")
    assert c.states() == expected, c.states()
    assert len(c.heights(TAKEOFF)) >= 10 and c.heights(IN_AIR)[0] > 0.9
