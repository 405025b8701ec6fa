"""Mission files (QGC WPL 110, QGC .plan), validation and the geodetic helpers."""

from __future__ import annotations

import json
import math

import pytest
from pymavlink.dialects.v20 import common as mavlink

from qball_common.geodesy import DEFAULT_ORIGIN, GeoOrigin, enu_to_geodetic, geodetic_to_enu
from gcs_tools.missionfile import (
    Mission,
    MissionFileError,
    MissionItem,
    item_at_enu_m,
    item_position_enu_m,
    load_mission,
    read_plan,
    read_waypoints,
    save_mission,
    validate_mission,
    write_plan,
    write_waypoints,
)

REL = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT
REL_INT = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
AMSL = mavlink.MAV_FRAME_GLOBAL
MISSION_FRAME = mavlink.MAV_FRAME_MISSION
WAYPOINT = mavlink.MAV_CMD_NAV_WAYPOINT
TAKEOFF = mavlink.MAV_CMD_NAV_TAKEOFF
LAND = mavlink.MAV_CMD_NAV_LAND
JUMP = mavlink.MAV_CMD_DO_JUMP
SPEED = mavlink.MAV_CMD_DO_CHANGE_SPEED

HOME = GeoOrigin(47.397742, 8.545594, 488.0)


def wp(lat_deg: float, lon_deg: float, alt_m: float, frame: int = REL_INT,
       command: int = WAYPOINT, **kw) -> MissionItem:
    params = dict(param1=0.0, param2=0.1, param3=0.0, param4=math.nan)
    params.update(kw)
    autocontinue = params.pop("autocontinue", True)
    return MissionItem(command, frame, params["param1"], params["param2"], params["param3"],
                       params["param4"], lat_deg, lon_deg, alt_m, autocontinue)


def awkward_mission() -> Mission:
    """Values that a lossy writer would corrupt: 17 significant digits, -0.0, tiny, NaN."""
    return Mission(
        items=[
            wp(47.397742123456789, 8.5455941234567891, 0.5, command=TAKEOFF),
            MissionItem(SPEED, MISSION_FRAME, 1.0, 0.6362265131567328, -1.0, 0.0,
                        0.0, 0.0, 0.0),
            wp(47.39775998768676, 8.545607245819424, 1.0000000000000002),
            wp(-33.8688197, 151.2092955, 3.5e-9, frame=REL, param3=-0.0),
            wp(47.3977, 8.5456, 490.25, frame=AMSL, autocontinue=False),
            MissionItem(JUMP, MISSION_FRAME, 2.0, 3.0, 0.0, 0.0, 0.0, 0.0, 0.0),
            wp(47.39777797537217, 8.545593999999998, 1e-300, command=LAND),
        ],
        home=GeoOrigin(47.397742000000001, 8.545594, 488.123456789),
    )


def bits(mission: Mission) -> list:
    """Every float as its exact hex form (NaN normalised): equality to the bit."""
    def h(x: float) -> str:
        return "nan" if math.isnan(x) else float(x).hex()
    rows = [(h(mission.home.lat_deg), h(mission.home.lon_deg), h(mission.home.alt_m))]
    for it in mission.items:
        rows.append((it.command, it.frame, it.autocontinue) + tuple(h(v) for v in it.params7))
    return rows


def write_text(tmp_path, name: str, text: str):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


HOME_ROW = "0\t1\t0\t16\t0\t0\t0\t0\t47.397742\t8.545594\t488.0\t1"
GOOD_ROW = "1\t0\t3\t16\t0\t0.1\t0\t0\t47.3977\t8.5456\t1.5\t1"


# --------------------------------------------------------------------- round trips


def test_waypoints_round_trip_is_exact_to_the_bit(tmp_path):
    """Given a mission with awkward floats
    When it is written as .waypoints and read back
    Then every value is bit-identical and the items compare equal."""
    mission = awkward_mission()
    path = tmp_path / "m.waypoints"
    write_waypoints(mission, path)
    back = read_waypoints(path)
    assert bits(back) == bits(mission)
    assert back == mission
    assert math.copysign(1.0, back.items[3].param3) == -1.0


def test_plan_round_trip_is_exact_to_the_bit(tmp_path):
    """Given a mission with awkward floats
    When it is written as .plan and read back
    Then every value is bit-identical and the items compare equal."""
    mission = awkward_mission()
    path = tmp_path / "m.plan"
    write_plan(mission, path)
    back = read_plan(path)
    assert bits(back) == bits(mission)
    assert back == mission


def test_waypoints_to_plan_to_waypoints_keeps_items_and_text(tmp_path):
    """Given a .waypoints file
    When it is converted to .plan and back to .waypoints
    Then the items and even the file text are the same."""
    first = tmp_path / "a.waypoints"
    write_waypoints(awkward_mission(), first)
    plan = tmp_path / "b.plan"
    save_mission(load_mission(first), plan)
    second = tmp_path / "c.waypoints"
    save_mission(load_mission(plan), second)
    assert load_mission(second) == load_mission(first)
    assert second.read_text() == first.read_text()


def test_waypoints_writer_emits_home_row_and_numbers_items_from_one(tmp_path):
    """Given a mission with a DO_JUMP to item index 2
    When it is written as .waypoints
    Then row 0 is home (current 1, frame 0, NAV_WAYPOINT, AMSL), items start at INDEX 1
    and the DO_JUMP names file row 3."""
    path = tmp_path / "m.waypoints"
    write_waypoints(awkward_mission(), path)
    lines = path.read_text().splitlines()
    assert lines[0] == "QGC WPL 110"
    home = lines[1].split("\t")
    assert home[:4] == ["0", "1", "0", "16"]
    assert float(home[8]) == 47.397742000000001 and float(home[10]) == 488.123456789
    rows = [line.split("\t") for line in lines[2:]]
    assert [int(r[0]) for r in rows] == list(range(1, 8))
    assert all(r[1] == "0" for r in rows)
    assert all(len(r) == 12 for r in rows)
    jump = rows[5]
    assert int(jump[3]) == JUMP and float(jump[4]) == 3.0
    lat_text = rows[0][8]
    assert len(lat_text.split(".")[1]) >= 8


def test_plan_writer_follows_qgc_layout(tmp_path):
    """Given a mission
    When it is written as .plan
    Then the JSON has QGC's top-level keys, a SimpleItem per item with sequential
    doJumpIds, NaN params as null, and DO_JUMP pointing at its target's doJumpId."""
    path = tmp_path / "m.plan"
    write_plan(awkward_mission(), path)
    doc = json.loads(path.read_text())
    assert doc["fileType"] == "Plan" and doc["version"] == 1
    assert doc["groundStation"] == "QGroundControl"
    assert set(doc) >= {"geoFence", "rallyPoints", "mission"}
    mission = doc["mission"]
    assert mission["version"] == 2 and mission["vehicleType"] == mavlink.MAV_TYPE_QUADROTOR
    assert mission["plannedHomePosition"] == [47.397742000000001, 8.545594, 488.123456789]
    assert mission["hoverSpeed"] == 0.6362265131567328
    items = mission["items"]
    assert [it["doJumpId"] for it in items] == list(range(1, 8))
    assert all(it["type"] == "SimpleItem" and len(it["params"]) == 7 for it in items)
    assert items[0]["params"][3] is None
    assert items[5]["command"] == JUMP and items[5]["params"][0] == 3
    assert items[2]["AltitudeMode"] == 1 and items[4]["AltitudeMode"] == 2


def test_reads_a_plan_as_qgc_writes_it(tmp_path):
    """Given a .plan in QGC's own style (frame 3, null yaw, DO_CHANGE_SPEED in frame 2,
    Altitude* keys, DO_JUMP by doJumpId, an empty geofence)
    When it is read
    Then the items come out in mission order with the DO_JUMP as an item index."""
    doc = {
        "fileType": "Plan", "groundStation": "QGroundControl", "version": 1,
        "geoFence": {"circles": [], "polygons": [], "version": 2},
        "rallyPoints": {"points": [], "version": 2},
        "mission": {
            "cruiseSpeed": 15, "firmwareType": 12, "hoverSpeed": 5, "vehicleType": 2,
            "version": 2, "globalPlanAltitudeMode": 1,
            "plannedHomePosition": [47.3977419, 8.5455938, 487.9],
            "items": [
                {"AMSLAltAboveTerrain": None, "Altitude": 2, "AltitudeMode": 1,
                 "autoContinue": True, "command": 22, "doJumpId": 1, "frame": 3,
                 "params": [0, 0, 0, None, 47.3977419, 8.5455938, 2], "type": "SimpleItem"},
                {"autoContinue": True, "command": 178, "doJumpId": 2, "frame": 2,
                 "params": [1, 0.7, -1, 0, 0, 0, 0], "type": "SimpleItem"},
                {"AMSLAltAboveTerrain": None, "Altitude": 2, "AltitudeMode": 1,
                 "autoContinue": True, "command": 16, "doJumpId": 3, "frame": 3,
                 "params": [0, 0, 0, None, 47.3978, 8.5457, 2], "type": "SimpleItem"},
                {"autoContinue": True, "command": 177, "doJumpId": 4, "frame": 2,
                 "params": [3, 2, 0, 0, 0, 0, 0], "type": "SimpleItem"},
                {"autoContinue": True, "command": 20, "doJumpId": 5, "frame": 2,
                 "params": [0, 0, 0, 0, 0, 0, 0], "type": "SimpleItem"},
            ],
        },
    }
    path = write_text(tmp_path, "qgc.plan", json.dumps(doc, indent=4))
    mission = load_mission(path)
    assert mission.home == GeoOrigin(47.3977419, 8.5455938, 487.9)
    assert [it.command for it in mission.items] == [22, 178, 16, 177, 20]
    assert math.isnan(mission.items[0].param4)
    assert mission.items[2].lat_deg == 47.3978 and mission.items[2].frame == REL
    assert mission.items[3].param1 == 2.0  # doJumpId 3 is items[2]
    assert validate_mission(mission) == []


def test_reads_a_waypoints_file_as_mavproxy_writes_it(tmp_path):
    """Given a MAVProxy-style file (%f numbers, home current 0, a comment, CRLF ends)
    When it is read
    Then home and items are parsed and DO_JUMP row 2 becomes item index 1."""
    text = ("QGC WPL 110\r\n"
            "0\t0\t0\t16\t0.000000\t0.000000\t0.000000\t0.000000\t-35.363262\t149.165237"
            "\t584.090027\t1\r\n"
            "# takeoff\r\n"
            "1\t0\t3\t22\t0.000000\t0.000000\t0.000000\t0.000000\t0.000000\t0.000000"
            "\t10.000000\t1\r\n"
            "\r\n"
            "2 0 3 16 0.000000 0.000000 0.000000 0.000000 -35.36 149.16 10.000000 1\r\n"
            "3\t0\t3\t177\t2.000000\t1.000000\t0.000000\t0.000000\t0.000000\t0.000000"
            "\t0.000000\t1\r\n")
    mission = read_waypoints(write_text(tmp_path, "mp.txt", text))
    assert mission.home == GeoOrigin(-35.363262, 149.165237, 584.090027)
    assert [it.command for it in mission.items] == [TAKEOFF, WAYPOINT, JUMP]
    assert mission.items[1].lat_deg == -35.36
    assert mission.items[2].param1 == 1.0


# --------------------------------------------------------------------- malformed files


@pytest.mark.parametrize(
    ("text", "line", "expected"),
    [
        ("", 1, "empty header"),
        ("QGC WPL 120\n" + HOME_ROW + "\n", 1, "header 'QGC WPL 120'"),
        ("QGC WPL 110\n", None, "no home row"),
        ("QGC WPL 110\n" + HOME_ROW + "\n1\t0\t3\t16\t0\t0\t0\t0\t47.3\t8.5\t1\n", 3,
         "expected 12 tab-separated columns"),
        ("QGC WPL 110\n" + HOME_ROW + "\n1\t0\t3\t16\t0\t0\t0\t0\tabc\t8.5\t1\t1\n", 3,
         "column LAT: 'abc' is not a number"),
        ("QGC WPL 110\n" + HOME_ROW + "\n1\t0\t3\t16\t0\t0\t0\t0\tnan\t8.5\t1\t1\n", 3,
         "column LAT: nan is not finite"),
        ("QGC WPL 110\n" + HOME_ROW + "\n1\t0\t3\t16\t0\t0\t0\t0\t47.3\t8.5\tinf\t1\n", 3,
         "column ALT: inf is not finite"),
        ("QGC WPL 110\n" + HOME_ROW + "\n1\t0\t3\t16.5\t0\t0\t0\t0\t47.3\t8.5\t1\t1\n", 3,
         "column COMMAND: '16.5' is not an integer"),
        ("QGC WPL 110\n" + HOME_ROW + "\n1\t0\t3\t16\tx\t0\t0\t0\t47.3\t8.5\t1\t1\n", 3,
         "column PARAM1: 'x' is not a number"),
        ("QGC WPL 110\n" + HOME_ROW + "\n" + GOOD_ROW + "\n5\t0\t3\t16\t0\t0\t0\t0\t47.3"
         "\t8.5\t1\t1\n", 4, "column INDEX: expected 2, got 5"),
        ("QGC WPL 110\n" + HOME_ROW + "\n1\t0\t3\t16\t0\t0\t0\t0\t47.3\t8.5\t1\t2\n", 3,
         "column AUTOCONTINUE: must be 0 or 1"),
        ("QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t95.0\t8.5\t488\t1\n", 2,
         "home row: GeoOrigin.lat_deg must be in [-90, 90]"),
        # MAVProxy's 'wp load' sends the home row as item 0: it must be a NAV_WAYPOINT
        ("QGC WPL 110\n0\t1\t0\t9999\t0\t0\t0\t0\t47.3\t8.5\t488\t1\n", 2,
         "home row: column COMMAND: expected 16 (NAV_WAYPOINT), got 9999"),
    ],
    ids=["empty", "header", "no-home", "columns", "lat-text", "lat-nan", "alt-inf",
         "command-float", "param-text", "index", "autocontinue", "home-lat", "home-command"],
)
def test_malformed_waypoints_name_file_line_and_field(tmp_path, text, line, expected):
    """Given a malformed .waypoints file
    When it is read
    Then MissionFileError says which file, which line and what is wrong, on one line."""
    path = write_text(tmp_path, "bad.waypoints", text)
    with pytest.raises(MissionFileError) as info:
        read_waypoints(path)
    message = str(info.value)
    prefix = f"bad.waypoints:{line}: " if line is not None else "bad.waypoints: "
    assert prefix in message
    assert expected in message
    assert "\n" not in message
    assert info.value.line == line


def test_waypoints_error_message_matches_the_documented_form(tmp_path):
    """Given a non-numeric latitude on line 5
    When the file is read from its directory
    Then the message is exactly "<file>:5: column LAT: 'abc' is not a number"."""
    text = ("QGC WPL 110\n" + HOME_ROW + "\n" + GOOD_ROW + "\n"
            + GOOD_ROW.replace("1\t", "2\t", 1) + "\n"
            + "3\t0\t3\t16\t0\t0\t0\t0\tabc\t8.5\t1\t1\n")
    path = write_text(tmp_path, "paper.waypoints", text)
    with pytest.raises(MissionFileError) as info:
        read_waypoints(path)
    assert str(info.value) == f"{path}:5: column LAT: 'abc' is not a number"
    assert (info.value.line, info.value.field) == (5, "LAT")


def plan_doc(items=None, **mission_overrides):
    mission = {
        "cruiseSpeed": 15, "firmwareType": 0, "hoverSpeed": 5, "vehicleType": 2,
        "version": 2, "plannedHomePosition": [47.397742, 8.545594, 488.0],
        "items": items if items is not None else [
            {"autoContinue": True, "command": 22, "doJumpId": 1, "frame": 3,
             "params": [0, 0, 0, None, 47.397742, 8.545594, 1.0], "type": "SimpleItem"},
            {"autoContinue": True, "command": 16, "doJumpId": 2, "frame": 3,
             "params": [0, 0, 0, None, 47.3978, 8.5456, 1.0], "type": "SimpleItem"},
        ],
    }
    mission.update(mission_overrides)
    return {"fileType": "Plan", "groundStation": "QGroundControl", "version": 1,
            "geoFence": {"circles": [], "polygons": [], "version": 2},
            "rallyPoints": {"points": [], "version": 2}, "mission": mission}


def broken_item(**changes):
    doc = plan_doc()
    item = doc["mission"]["items"][1]
    for key, value in changes.items():
        if value is KeyError:
            del item[key]
        else:
            item[key] = value
    return json.dumps(doc)


def without(key):
    doc = plan_doc()
    del doc["mission"][key]
    return json.dumps(doc)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ('{"fileType": "Plan",\n "version": 1,,}', "bad.plan:2: not valid JSON"),
        ("[" * 100_000 + "]" * 100_000, "bad.plan: not valid JSON: nested too deeply"),
        (json.dumps({**plan_doc(), "fileType": "GeoFence"}), "fileType: expected 'Plan'"),
        (json.dumps({k: v for k, v in plan_doc().items() if k != "mission"}),
         "mission: missing key"),
        (without("items"), "mission.items: missing key"),
        (without("plannedHomePosition"), "mission.plannedHomePosition: missing key"),
        (json.dumps(plan_doc(plannedHomePosition=[47.3, 8.5])),
         "mission.plannedHomePosition: expected [lat, lon, alt]"),
        (json.dumps(plan_doc(version=1)), "mission.version: only version 2"),
        (broken_item(command=KeyError), "mission.items[1].command: missing key"),
        (broken_item(autoContinue=1), "mission.items[1].autoContinue: expected bool"),
        (broken_item(params=[0, 0, 0, 0, 47.3, 8.5]),
         "mission.items[1].params: expected 7 values, got 6"),
        (broken_item(params=[0, "fast", 0, 0, 47.3, 8.5, 1]),
         "mission.items[1].params[1]: param2: 'fast' is not a number"),
        (broken_item(params=[0, 0, 0, 0, None, 8.5, 1]),
         "mission.items[1].params[4]: latitude: null is not finite"),
        (broken_item(type="ComplexItem", complexItemType="survey"),
         "mission.items[1].type: ComplexItem 'survey' is not supported"),
        (broken_item(type="Waypoint"), "mission.items[1].type: unknown item type 'Waypoint'"),
        (broken_item(command=177, params=[9, 1, 0, 0, 0, 0, 0]),
         "mission.items[1].params[0]: DO_JUMP target doJumpId 9.0 matches no item"),
        (broken_item(frame=3.5), "mission.items[1].frame: expected an integer"),
    ],
    ids=["json", "json-deep", "filetype", "no-mission", "no-items", "no-home", "home-short",
         "mission-version", "no-command", "autocontinue", "params-6", "param-text",
         "lat-null", "complex", "unknown-type", "jump-id", "frame-float"],
)
def test_malformed_plans_name_file_item_and_field(tmp_path, text, expected):
    """Given a malformed .plan file
    When it is read
    Then MissionFileError names the file, the item index and the field, on one line."""
    path = write_text(tmp_path, "bad.plan", text)
    with pytest.raises(MissionFileError) as info:
        read_plan(path)
    message = str(info.value)
    assert str(path) in message
    assert expected in message
    assert "\n" not in message


def test_plan_item_errors_carry_the_item_index(tmp_path):
    """Given a .plan whose second item has a non-numeric param
    When it is read
    Then the error's item_index is 1 and its field is params[1]."""
    path = write_text(tmp_path, "bad.plan", broken_item(params=[0, "x", 0, 0, 47.3, 8.5, 1]))
    with pytest.raises(MissionFileError) as info:
        read_plan(path)
    assert (info.value.item_index, info.value.field) == (1, "params[1]")


@pytest.mark.parametrize("name", ["mission.kml", "mission.json", "mission"])
def test_unknown_extension_is_refused_both_ways(tmp_path, name):
    """Given a path whose extension is not .waypoints/.txt/.plan
    When it is loaded or saved
    Then MissionFileError names the file and the extensions that work."""
    path = tmp_path / name
    with pytest.raises(MissionFileError, match=r"unknown mission file extension.*\.plan"):
        load_mission(path)
    with pytest.raises(MissionFileError, match=name):
        save_mission(awkward_mission(), path)
    assert not path.exists()


def test_writers_refuse_values_they_cannot_store(tmp_path):
    """Given a mission with a NaN latitude, and one with an infinite param
    When written
    Then both formats refuse the NaN coordinate and .plan refuses the infinity."""
    bad_lat = Mission([wp(math.nan, 8.5, 1.0)], HOME)
    for name in ("x.waypoints", "x.plan"):
        with pytest.raises(MissionFileError, match=r"item 0: lat_deg is nan"):
            save_mission(bad_lat, tmp_path / name)
    bad_param = Mission([wp(47.3, 8.5, 1.0, param1=math.inf)], HOME)
    with pytest.raises(MissionFileError, match=r"mission.items\[0\].params\[0\]"):
        write_plan(bad_param, tmp_path / "y.plan")


# --------------------------------------------------------------------- validation


def good_mission() -> Mission:
    return Mission(
        items=[
            wp(47.397742, 8.545594, 1.0, command=TAKEOFF),
            MissionItem(SPEED, MISSION_FRAME, 1.0, 0.5, -1.0, 0.0, 0.0, 0.0, 0.0),
            wp(47.3978, 8.5456, 2.0),
            wp(47.3978, 8.5456, 490.0, frame=AMSL),
            MissionItem(JUMP, MISSION_FRAME, 2.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0),
            MissionItem(mavlink.MAV_CMD_NAV_LOITER_TIME, REL, 5.0, 0, 0, 0,
                        47.3978, 8.5456, 2.0),
            wp(47.3978, 8.5456, 0.0, command=LAND),
            MissionItem(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, MISSION_FRAME, 0, 0, 0, 0,
                        0, 0, 0),
        ],
        home=HOME,
    )


def with_item(index: int, item: MissionItem) -> Mission:
    mission = good_mission()
    mission.items[index] = item
    return mission


def test_a_good_mission_has_no_problems():
    """Given a mission using every supported command and frame
    When validated
    Then there are no problems."""
    assert validate_mission(good_mission()) == []


@pytest.mark.parametrize(
    ("mission", "expected"),
    [
        (with_item(2, wp(47.3978, 8.5456, 2.0, command=mavlink.MAV_CMD_NAV_LOITER_TURNS)),
         "item 2 (NAV_LOITER_TURNS): command 18 is not supported"),
        (with_item(2, wp(47.3978, 8.5456, 2.0, frame=mavlink.MAV_FRAME_LOCAL_NED)),
         "item 2 (NAV_WAYPOINT): frame 1 (MAV_FRAME_LOCAL_NED) is not supported"),
        (with_item(2, wp(47.3978, 8.5456, 2.0, frame=MISSION_FRAME)),
         "item 2 (NAV_WAYPOINT): frame 2 (MAV_FRAME_MISSION) is not supported"),
        (with_item(2, wp(math.nan, 8.5456, 2.0)), "item 2 (NAV_WAYPOINT): lat_deg is nan"),
        (with_item(2, wp(47.3978, math.inf, 2.0)), "item 2 (NAV_WAYPOINT): lon_deg is inf"),
        (with_item(2, wp(47.3978, 8.5456, 2.0, param1=-math.inf)),
         "item 2 (NAV_WAYPOINT): param1 is -inf"),
        (with_item(2, wp(91.0, 8.5456, 2.0)), "lat_deg 91.0 is outside [-90, 90]"),
        (with_item(2, wp(47.3978, 8.5456, 100.5)),
         "item 2 (NAV_WAYPOINT): altitude 100.5 m above home is outside [0, 50] m"),
        (with_item(2, wp(47.3978, 8.5456, -2.0)),
         "altitude -2 m above home is outside [0, 50] m"),
        (with_item(3, wp(47.3978, 8.5456, 600.0, frame=AMSL)),
         "item 3 (NAV_WAYPOINT): altitude 112 m above home is outside"),
        (with_item(4, MissionItem(JUMP, MISSION_FRAME, 8.0, 1.0, 0, 0, 0, 0, 0)),
         "item 4 (DO_JUMP): jump target 8.0 is not an item index in [0, 7]"),
        (with_item(4, MissionItem(JUMP, MISSION_FRAME, -1.0, 1.0, 0, 0, 0, 0, 0)),
         "item 4 (DO_JUMP): jump target -1.0 is not an item index"),
        (with_item(4, MissionItem(JUMP, MISSION_FRAME, 4.0, 1.0, 0, 0, 0, 0, 0)),
         "item 4 (DO_JUMP): jumps to itself"),
        (with_item(4, MissionItem(JUMP, MISSION_FRAME, 2.0, -3.0, 0, 0, 0, 0, 0)),
         "item 4 (DO_JUMP): repeat count -3.0 must be an integer >= -1"),
        (with_item(1, MissionItem(SPEED, MISSION_FRAME, 1.0, 0.0, -1.0, 0, 0, 0, 0)),
         "item 1 (DO_CHANGE_SPEED): speed 0.0 m/s must be in (0, 10]"),
        (with_item(5, MissionItem(mavlink.MAV_CMD_NAV_LOITER_TIME, REL, -5.0, 0, 0, 0,
                                  47.3978, 8.5456, 2.0)),
         "item 5 (NAV_LOITER_TIME): loiter time -5.0 s must be in [0, 3600] s"),
        # what the vehicle refuses, the ground refuses too (found by review)
        (with_item(2, wp(47.3978, 8.5456, 2.0, param1=1e30)),
         "item 2 (NAV_WAYPOINT): hold time 1e+30 s must be in [0, 3600] s"),
        (with_item(2, wp(47.3978, 8.5456, 2.0, param1=-1.0)),
         "item 2 (NAV_WAYPOINT): hold time -1.0 s must be in [0, 3600] s"),
        (with_item(2, wp(47.3978, 8.5456, 2.0, param2=-0.5)),
         "item 2 (NAV_WAYPOINT): acceptance radius -0.5 m must be >= 0"),
        (with_item(1, MissionItem(mavlink.MAV_CMD_NAV_DELAY, MISSION_FRAME, math.nan, -1, -1,
                                  -1, 0, 0, 0)),
         "item 1 (NAV_DELAY): delay nan s must be in [0, 3600] s"),
    ],
    ids=["command", "frame-local", "frame-mission", "lat-nan", "lon-inf", "param-inf",
         "lat-range", "alt-high", "alt-low", "alt-amsl", "jump-high", "jump-negative",
         "jump-self", "jump-repeat", "speed", "loiter-time", "hold-huge", "hold-negative",
         "radius-negative", "delay-nan"],
)
def test_validation_reports_each_problem(mission, expected):
    """Given a mission with one problem
    When validated
    Then exactly that problem is reported, naming the item and the value."""
    problems = validate_mission(mission)
    assert len(problems) == 1, problems
    assert expected in problems[0]


def test_validation_reports_too_many_items_and_honours_limits():
    """Given a mission one item above the vehicle's limit, and a mission at 2 m with
    alt_max_m = 1.5
    When validated
    Then the item count and the altitude are reported."""
    from qball_common.mission_limits import MAX_ITEMS
    many = Mission([wp(47.3978, 8.5456, 2.0)] * (MAX_ITEMS + 1), HOME)
    assert validate_mission(many) == [f"mission has {MAX_ITEMS + 1} items, more than "
                                      f"max_items={MAX_ITEMS}"]
    assert validate_mission(many, max_items=MAX_ITEMS + 1) == []
    low_ceiling = validate_mission(good_mission(), alt_max_m=1.5)
    assert len(low_ceiling) == 3 and all("outside [0, 1.5] m" in p for p in low_ceiling)


# --------------------------------------------------------------------- model and geo


def test_items_with_nan_params_compare_equal_and_hash_alike():
    """Given two items that differ only in NaN objects, and one that differs in a bit
    When compared
    Then NaN equals NaN, the hash agrees, and a 1-ulp change is not equal."""
    a = wp(47.3, 8.5, 1.0, param4=float("nan"))
    b = wp(47.3, 8.5, 1.0, param4=float("nan"))
    assert a == b and hash(a) == hash(b)
    assert a != wp(math.nextafter(47.3, 90.0), 8.5, 1.0)
    assert a != wp(47.3, 8.5, 1.0, param4=0.0)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ((math.nan, 8.0, 488.0), "GeoOrigin.lat_deg must be finite"),
        ((90.5, 8.0, 488.0), "GeoOrigin.lat_deg must be in [-90, 90], got 90.5"),
        ((47.0, -180.5, 488.0), "GeoOrigin.lon_deg must be in [-180, 180], got -180.5"),
        ((47.0, 8.0, math.inf), "GeoOrigin.alt_m must be finite"),
        ((47.0, "8", 488.0), "GeoOrigin.lon_deg must be a number"),
    ],
)
def test_origin_is_validated(args, message):
    """Given an invalid origin
    When it is constructed
    Then ValueError names the field and the value."""
    with pytest.raises(ValueError) as info:
        GeoOrigin(*args)
    assert message in str(info.value)


def test_enu_geodetic_round_trip_and_directions():
    """Given points east, north and up of the default origin
    When converted to geodetic and back
    Then they round-trip to 1e-8 m, north raises latitude by ~1 m / 111 km,
    east raises longitude, up raises altitude."""
    assert DEFAULT_ORIGIN == GeoOrigin(47.397742, 8.545594, 488.0)
    for pos in [(0.0, 0.0, 0.0), (2.0, 0.0, 0.0), (0.0, 4.0, 3.5), (-150.0, 80.0, -1.0)]:
        back = geodetic_to_enu(*enu_to_geodetic(pos))
        assert max(abs(a - b) for a, b in zip(back, pos)) < 1e-8
    lat_n, lon_n, _ = enu_to_geodetic((0.0, 1.0, 0.0))
    assert lat_n - DEFAULT_ORIGIN.lat_deg == pytest.approx(1.0 / 111_195.0, rel=0.01)
    assert lon_n == pytest.approx(DEFAULT_ORIGIN.lon_deg, abs=1e-12)
    _, lon_e, _ = enu_to_geodetic((1.0, 0.0, 0.0))
    assert lon_e > DEFAULT_ORIGIN.lon_deg
    assert enu_to_geodetic((0.0, 0.0, 2.0))[2] == pytest.approx(490.0, abs=1e-9)


def test_item_helpers_convert_relative_and_amsl_frames():
    """Given a point 3 m north and 2 m up
    When made into items in relative-alt and AMSL frames and converted back
    Then both give the point; the relative item's alt is ~2 m, the AMSL one ~home+2."""
    for frame, alt_expected in [(REL_INT, 2.0), (AMSL, 490.0)]:
        item = item_at_enu_m(WAYPOINT, (0.0, 3.0, 2.0), HOME, frame=frame)
        assert item.alt_m == pytest.approx(alt_expected, abs=1e-5)
        back = item_position_enu_m(item, HOME)
        assert max(abs(a - b) for a, b in zip(back, (0.0, 3.0, 2.0))) < 1e-8
    with pytest.raises(ValueError, match="frame must be one of"):
        item_at_enu_m(WAYPOINT, (0.0, 0.0, 1.0), HOME, frame=MISSION_FRAME)


def test_a_downloaded_mission_matches_its_upload_on_the_wire_not_bit_for_bit():
    """Items off home do not survive MISSION_ITEM_INT's float32 / degE7 round trip exactly:
    same_on_wire compares what the wire carries, and still tells different missions apart."""
    from gcs_tools.mission_client import as_sent, same_on_wire
    from gcs_tools.spiral import square_mission
    m = square_mission(side_m=1.0, alt_m=1.0)
    down = [as_sent(it) for it in m.items]  # what a vehicle sends back
    assert down != m.items  # bit for bit they differ (float32 param2, degE7 lon)
    assert same_on_wire(down, m.items) and same_on_wire(m.items, down)
    moved = list(down)
    moved[2] = as_sent(type(down[2])(**{**down[2].__dict__, "lat_deg": down[2].lat_deg + 1e-6}))
    assert not same_on_wire(moved, m.items)
    assert not same_on_wire(down[:-1], m.items)


@pytest.mark.parametrize("suffix", [".waypoints", ".plan"])
def test_items_without_a_position_write_their_nan_coordinates_as_0(tmp_path, suffix):
    """MAVSDK sends NaN in x, y, z of its DO_ items; a file holds 0 there, as QGC writes."""
    from gcs_tools.missionfile import Mission, MissionItem, load_mission, save_mission
    from qball_common.geodesy import DEFAULT_ORIGIN
    nan = float("nan")
    items = [MissionItem(WAYPOINT, REL_INT, 0.0, 0.1, 0.0, nan, 47.3977, 8.5456, 1.0),
             MissionItem(SPEED, MISSION_FRAME, 1.0, 0.5, -1.0, 0.0, nan, nan, nan),
             MissionItem(mavlink.MAV_CMD_IMAGE_START_CAPTURE, MISSION_FRAME, 0.0, 0.0, 1.0,
                         0.0, nan, nan, nan)]
    path = tmp_path / f"m{suffix}"
    save_mission(Mission(items, DEFAULT_ORIGIN), path)
    back = load_mission(path).items
    assert [(it.lat_deg, it.lon_deg, it.alt_m) for it in back[1:]] == [(0.0, 0.0, 0.0)] * 2
    assert back[1].params7[:4] == items[1].params7[:4]
    # a waypoint without a position still cannot be written
    bad = [MissionItem(WAYPOINT, REL_INT, 0.0, 0.1, 0.0, nan, nan, 8.5456, 1.0)]
    with pytest.raises(Exception, match="non-finite coordinate"):
        save_mission(Mission(bad, DEFAULT_ORIGIN), path)


def test_the_flight_time_estimate_counts_every_hold():
    """``qball-gcs fly``'s default timeout and ``mission validate``'s estimate count a
    waypoint's hold, LOITER_TIME and NAV_DELAY (only LOITER_TIME before: a 100 s hold timed
    out a valid mission; found by review)."""
    from gcs_tools.fly import estimate_duration_s
    base = estimate_duration_s(good_mission())
    for command, frame in ((WAYPOINT, REL_INT), (mavlink.MAV_CMD_NAV_SPLINE_WAYPOINT, REL_INT),
                           (mavlink.MAV_CMD_NAV_LOITER_TIME, REL_INT)):
        held = with_item(2, wp(47.3978, 8.5456, 2.0, command=command, frame=frame,
                               param1=100.0))
        plain = with_item(2, wp(47.3978, 8.5456, 2.0, command=command, frame=frame))
        assert estimate_duration_s(held) == pytest.approx(estimate_duration_s(plain) + 100.0)
    delay = with_item(1, MissionItem(mavlink.MAV_CMD_NAV_DELAY, MISSION_FRAME, 100.0, -1, -1,
                                     -1, 0, 0, 0))
    assert estimate_duration_s(delay) >= base + 100.0 - 1e-9
