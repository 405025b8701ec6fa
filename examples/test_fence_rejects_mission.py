"""A user's SITL test: the vehicle refuses a mission with an item outside its mission limits.

qball-autopilot checks every item of an upload against the mission limits (a positional item
at most 100 m from home and at most 50 m above it; ``qball_common.mission_limits``) and
cancels the whole upload with the MAV_MISSION_RESULT of the first item that breaks one:
MAV_MISSION_INVALID_PARAM5_X for the distance (param5 is the latitude / x),
MAV_MISSION_INVALID_PARAM7 for the altitude. The mission it had stays.

Run with ``pytest`` once the package is installed: the ``qball_stack`` fixture comes with it.
"""
import pytest
from pymavlink.dialects.v20 import common as mavlink

from gcs_tools.mission_client import MissionRejected, same_on_wire
from gcs_tools.missionfile import item_at_enu_m
from qball_common.geodesy import DEFAULT_ORIGIN
from gcs_tools.spiral import hover_mission


def _with_waypoint(mission, pos_enu_m):
    """``mission`` with a NAV_WAYPOINT at ``pos_enu_m`` (ENU m about home) before its
    landing."""
    wp = item_at_enu_m(mavlink.MAV_CMD_NAV_WAYPOINT, pos_enu_m, DEFAULT_ORIGIN)
    items = list(mission.items)
    return items[:-1] + [wp] + items[-1:]


def test_items_beyond_the_mission_limits_are_rejected_and_the_old_mission_stays(qball_stack):
    good = hover_mission(alt_m=1.0, hold_s=2.0)
    qball_stack.gcs.upload_mission(good)

    far = _with_waypoint(good, (0.0, 150.0, 1.0))  # 150 m north of home: beyond 100 m
    with pytest.raises(MissionRejected) as rejected:
        qball_stack.gcs.upload_mission(far)
    assert rejected.value.result == mavlink.MAV_MISSION_INVALID_PARAM5_X
    assert rejected.value.result_name == "MAV_MISSION_INVALID_PARAM5_X"
    assert "item 2 (NAV_WAYPOINT): 150 m from home" in str(rejected.value)  # its STATUSTEXT

    high = _with_waypoint(good, (0.0, 1.0, 60.0))  # 60 m above home: beyond 50 m
    with pytest.raises(MissionRejected) as rejected:
        qball_stack.gcs.upload_mission(high)
    assert rejected.value.result_name == "MAV_MISSION_INVALID_PARAM7"

    assert same_on_wire(qball_stack.gcs.download_mission(), good.items)  # the accepted one is kept
