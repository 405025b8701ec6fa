"""One table of mission limits (qball_common.mission_limits) for the ground station and the
vehicle: a mission at each limit is valid on both sides, one just beyond it is refused by both;
the STATUSTEXT reassembly of the ground station; the range checks before packing."""
from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink

from autopilot.mission import items as vehicle
from gcs_tools import mavclient as mc
from gcs_tools import mission_client
from qball_common.geodesy import GeoOrigin, enu_to_geodetic
from gcs_tools.missionfile import Mission, MissionItem, validate_mission
from qball_common import mission_limits as limits

HOME = GeoOrigin(47.397742, 8.545594, 488.0)
REL_INT = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
WAYPOINT = mavlink.MAV_CMD_NAV_WAYPOINT


def waypoint_at(east_m: float, north_m: float, up_m: float) -> MissionItem:
    lat, lon, _ = enu_to_geodetic((east_m, north_m, 0.0), HOME)
    return MissionItem(WAYPOINT, REL_INT, 0.0, 0.1, 0.0, math.nan, lat, lon, up_m)


def vehicle_verdict(item: MissionItem, seq: int = 0, count: int = 1) -> int:
    """The vehicle's MAV_MISSION_RESULT for the item as it arrives in MISSION_ITEM_INT."""
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    msg = mission_client.item_to_message(mav, item, seq, 1, 1)
    stored = vehicle.StoredItem.from_msg(msg)
    result, _ = vehicle.validate_item(stored, seq, count, HOME.alt_m,
                                      (HOME.lat_deg, HOME.lon_deg))
    return result


def test_the_vehicle_uses_the_shared_table():
    assert vehicle.MAX_ITEMS == limits.MAX_ITEMS
    assert vehicle.ALT_MAX_M == limits.ALT_MAX_M
    assert vehicle.ALT_MIN_M == limits.ALT_MIN_M
    assert vehicle.MAX_DISTANCE_M == limits.MAX_DISTANCE_M
    assert limits.MAX_ITEMS < limits.MAX_SEQ


@pytest.mark.parametrize(("east_m", "north_m", "up_m", "ok"), [
    (0.0, 0.0, limits.ALT_MAX_M - 0.01, True),
    (0.0, 0.0, limits.ALT_MAX_M + 0.5, False),
    (0.0, 0.0, -0.5, False),
    (limits.MAX_DISTANCE_M - 1.0, 0.0, 2.0, True),
    (0.0, -(limits.MAX_DISTANCE_M - 1.0), 2.0, True),
    (limits.MAX_DISTANCE_M + 1.0, 0.0, 2.0, False),
    (0.0, limits.MAX_DISTANCE_M + 1.0, 2.0, False),
    (75.0, 75.0, 2.0, False),  # 106 m diagonally
])
def test_ground_and_vehicle_agree_at_the_limits(east_m, north_m, up_m, ok):
    item = waypoint_at(east_m, north_m, up_m)
    ground_ok = validate_mission(Mission([item], HOME)) == []
    vehicle_ok = vehicle_verdict(item) == mavlink.MAV_MISSION_ACCEPTED
    assert ground_ok == vehicle_ok == ok


def test_ground_and_vehicle_take_the_same_commands():
    assert vehicle.SUPPORTED_COMMANDS == limits.SUPPORTED_COMMANDS
    from gcs_tools import missionfile
    assert missionfile.SUPPORTED_COMMANDS == limits.SUPPORTED_COMMANDS


@pytest.mark.parametrize(("command", "params", "ok"), [
    (mavlink.MAV_CMD_NAV_DELAY, (2.0, -1.0, -1.0, -1.0), True),  # MAVSDK's loiter_time_s
    (mavlink.MAV_CMD_NAV_DELAY, (-1.0, 12.0, 0.0, 0.0), False),  # a time of day
    (mavlink.MAV_CMD_NAV_DELAY, (limits.HOLD_MAX_S, -1.0, -1.0, -1.0), True),
    (mavlink.MAV_CMD_NAV_DELAY, (limits.HOLD_MAX_S + 0.5, -1.0, -1.0, -1.0), False),
    (mavlink.MAV_CMD_DO_MOUNT_CONTROL, (-30.0, 0.0, 0.0, 0.0), True),  # stored, skipped
    (mavlink.MAV_CMD_IMAGE_START_CAPTURE, (0.0, 0.0, 1.0, 0.0), True),
    (mavlink.MAV_CMD_DO_SET_ROI_LOCATION, (0.0, 0.0, 0.0, 0.0), False),  # not supported
])
def test_non_navigation_items_the_vehicle_takes_or_refuses(command, params, ok):
    item = MissionItem(command, mavlink.MAV_FRAME_MISSION, *params, 0.0, 0.0, 0.0)
    before = waypoint_at(1.0, 0.0, 1.0)
    ground_ok = validate_mission(Mission([before, item], HOME)) == []
    result = vehicle_verdict(item, seq=1, count=2)
    assert (result == mavlink.MAV_MISSION_ACCEPTED) == ok
    assert ground_ok == ok  # a NAV_DELAY's time included (the ground took any, found by review)


@pytest.mark.parametrize("command", [mavlink.MAV_CMD_NAV_WAYPOINT,
                                     mavlink.MAV_CMD_NAV_SPLINE_WAYPOINT,
                                     mavlink.MAV_CMD_NAV_LOITER_TIME])
@pytest.mark.parametrize(("time_s", "ok"), [(0.0, True), (limits.HOLD_MAX_S, True),
                                            (limits.HOLD_MAX_S + 0.5, False), (-0.5, False),
                                            (1e30, False)])
def test_ground_and_vehicle_agree_on_the_hold_time(command, time_s, ok):
    item = waypoint_at(1.0, 0.0, 1.0)
    item = MissionItem(command, item.frame, time_s, 0.0, 0.0, math.nan,
                       item.lat_deg, item.lon_deg, item.alt_m)
    ground_ok = validate_mission(Mission([item], HOME)) == []
    vehicle_ok = vehicle_verdict(item) == mavlink.MAV_MISSION_ACCEPTED
    assert ground_ok == vehicle_ok == ok


def test_item_count_limit_is_the_same():
    item = waypoint_at(1.0, 1.0, 2.0)
    assert validate_mission(Mission([item] * limits.MAX_ITEMS, HOME)) == []
    assert validate_mission(Mission([item] * (limits.MAX_ITEMS + 1), HOME)) != []


def test_horizontal_distance_matches_the_enu_conversion():
    for east_m, north_m in ((30.0, 40.0), (-99.0, 5.0), (0.0, -100.0)):
        lat, lon, _ = enu_to_geodetic((east_m, north_m, 0.0), HOME)
        d = limits.horizontal_distance_m(HOME.lat_deg, HOME.lon_deg, lat, lon)
        assert d == pytest.approx(math.hypot(east_m, north_m), rel=1e-4)
    assert limits.horizontal_distance_m(0.0, 0.0, math.nan, 0.0) == math.inf


# ---------------------------------------------------------------------- statustext chunks
def _chunks(text: str, ident: int) -> list:
    """The STATUSTEXT messages the autopilot sends for ``text`` (its own chunking)."""
    raw = text.encode()
    parts = [raw[i:i + 50] for i in range(0, len(raw), 50)]
    if len(parts[-1]) == 50:
        parts.append(b"")
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    out = []
    for seq, part in enumerate(parts):
        buf = mav.statustext_encode(4, part, ident, seq).pack(mav)
        out.append(mavlink.MAVLink(None).decode(bytearray(buf)))
    return out


@pytest.mark.parametrize("length", [51, 100, 149, 150])
def test_long_texts_are_reassembled(length):
    text = ("MAV_MISSION_INVALID_PARAM7 item 3 (NAV_WAYPOINT): altitude 60 m above home "
            "outside [0, 50] m " * 3)[:length]
    asm = mc.StatustextAssembler()
    msgs = _chunks(text, 7)
    got = [asm.add(m) for m in msgs]
    assert got[:-1] == [None] * (len(msgs) - 1)
    assert got[-1] == text


def test_a_short_text_is_complete_and_interleaved_ids_do_not_mix():
    asm = mc.StatustextAssembler()
    a, b = _chunks("a" * 60, 1), _chunks("b" * 70, 2)
    mav = mavlink.MAVLink(None)
    short = mavlink.MAVLink(None).decode(bytearray(mav.statustext_encode(6, b"armed").pack(mav)))
    assert asm.add(a[0]) is None
    assert asm.add(b[0]) is None
    assert asm.add(short) == "armed"
    assert asm.add(b[1]) == "b" * 70
    assert asm.add(a[1]) == "a" * 60


def test_a_lost_middle_chunk_is_marked_and_pending_texts_are_bounded():
    asm = mc.StatustextAssembler()
    msgs = _chunks("x" * 120, 3)
    asm.add(msgs[0])
    assert asm.add(msgs[2]) == "x" * 50 + "..." + "x" * 20
    for ident in range(10, 100):  # texts whose end never comes
        asm.add(_chunks("y" * 60, ident)[0])
    assert len(asm._pending) <= asm.MAX_PENDING + 1


def test_the_autopilot_terminates_a_multiple_of_50_with_an_empty_chunk():
    """autopilot.gcs.link.GcsLink.statustext: same id, chunk_seq 0, 1, ..., a short last."""
    from autopilot.gcs.link import GcsLink
    sent = []
    link = GcsLink.__new__(GcsLink)  # only the STATUSTEXT path: a sender and a tx encoder
    link._tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    link._statustext_id = 0
    link._send = sent.append
    link.statustext(4, "z" * 100)
    assert [(m.id, m.chunk_seq) for m in sent] == [(1, 0), (1, 1), (1, 2)]
    assert sent[-1].text in (b"", "")
    link.statustext(4, "w" * 75)
    assert [(m.id, m.chunk_seq) for m in sent[3:]] == [(2, 0), (2, 1)]
    asm = mc.StatustextAssembler()
    decoded = [mavlink.MAVLink(None).decode(bytearray(m.pack(link._tx))) for m in sent[:3]]
    assert [asm.add(m) for m in decoded] == [None, None, "z" * 100]


# ---------------------------------------------------------------------- before packing
@pytest.mark.parametrize(("item", "field"), [
    (MissionItem(WAYPOINT, REL_INT, 0, 0, 0, 0, 1e30, 8.5, 2.0), "lat_deg"),
    (MissionItem(WAYPOINT, REL_INT, 0, 0, 0, 0, 47.0, -1e300, 2.0), "lon_deg"),
    (MissionItem(WAYPOINT, REL_INT, 0, 0, 0, 0, math.nan, 8.5, 2.0), "lat_deg"),
    (MissionItem(WAYPOINT, REL_INT, 1e39, 0, 0, 0, 47.0, 8.5, 2.0), "param1"),
    (MissionItem(WAYPOINT, REL_INT, 0, 0, 0, 0, 47.0, 8.5, math.inf), "alt_m"),
    (MissionItem(70000, REL_INT, 0, 0, 0, 0, 47.0, 8.5, 2.0), "command"),
    (MissionItem(WAYPOINT, 300, 0, 0, 0, 0, 47.0, 8.5, 2.0), "frame"),
])
def test_unpackable_items_are_refused_naming_item_and_field(item, field):
    with pytest.raises(mc.InputError, match=rf"^item 4: {field} "):
        mission_client.check_items([waypoint_at(0, 0, 1)] * 4 + [item])


def test_more_items_than_a_uint16_count_are_refused_before_sending():
    with pytest.raises(mc.InputError, match="MISSION_COUNT holds at most 65535"):
        mission_client.check_items([waypoint_at(0, 0, 1)] * (mission_client.MAX_SEQ + 1))
