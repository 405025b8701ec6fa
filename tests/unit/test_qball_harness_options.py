"""qball_flights without processes: the options a stack refuses, the shipped configurations,
the failure message of a wait, log-folder names."""
from __future__ import annotations

import math

import pytest

from qball_flights.harness import StackOptions, _speed, safe_name, shipped_config
from qball_flights.waits import NotAchieved, Seen, swing_deg


@pytest.mark.parametrize("bad", [dict(controller="pid"), dict(identity="ardupilot"),
                                 dict(seed=-1), dict(seed=1.5), dict(speed=0),
                                 dict(speed="fast"), dict(hold_at_s=-1.0),
                                 dict(hold_at_s=math.nan), dict(log_level="LOUD"),
                                 dict(log_level=3), dict(params="/no/such/file.params"),
                                 dict(spin_us=-1.0), dict(spin_us=math.inf),
                                 dict(spin_us="fast"), dict(spin_us=True)])
def test_options_refused_before_anything_starts(bad):
    with pytest.raises(ValueError):
        StackOptions(**bad)


def test_log_levels_in_any_case_are_taken():
    assert StackOptions(log_level="warning").log_level == "warning"


def test_speed_text_and_factor():
    assert _speed("max") == ("max", math.inf)
    assert _speed(math.inf) == ("max", math.inf)
    assert _speed(5) == ("5", 5.0)
    assert _speed("0.5") == ("0.5", 0.5)


def test_shipped_configs_are_found_by_name():
    for name in ("paper_strong", "paper_weak", "paper_strong.toml"):
        assert shipped_config(name).read_text().startswith("# The paper's")
    with pytest.raises(FileNotFoundError, match="paper_strong, paper_weak"):
        shipped_config("paper_calm")


def test_not_achieved_says_what_was_expected_and_seen():
    seen = Seen(sim_time_s=12.5, mode="AUTO.MISSION", armed=True, landed="IN_AIR",
                pos_enu_m=(0.1, 2.0, 1.5), relative_alt_m=1.5, swing_deg=3.25, mission_seq=4,
                reached=(0, 1, 2, 3), clock_held=False)
    exc = NotAchieved("mode AUTO.LOITER", "not within 5 s of sim time, from t = 7.50 s", seen,
                      ["[t=3.00] INFO: mode MISSION"])
    assert isinstance(exc, AssertionError)
    assert str(exc) == (
        "not achieved: mode AUTO.LOITER (not within 5 s of sim time, from t = 7.50 s); last "
        "seen at t = 12.50 s: mode AUTO.MISSION, armed, landed state IN_AIR, position ENU "
        "(0.10, 2.00, 1.50) m, altitude 1.50 m above home, swing 3.2 deg, mission item 4, "
        "items reached [0, 1, 2, 3]; recent STATUSTEXT: [t=3.00] INFO: mode MISSION")
    assert exc.seen is seen and exc.expected == "mode AUTO.LOITER"


def test_swing_is_the_total_rope_angle():
    assert swing_deg(0.0, 0.0) == 0.0
    assert swing_deg(math.radians(30.0), 0.0) == pytest.approx(30.0)
    assert swing_deg(0.0, math.radians(-20.0)) == pytest.approx(20.0)
    assert swing_deg(math.radians(30.0), math.radians(40.0)) == pytest.approx(
        math.degrees(math.acos(math.cos(math.radians(30.0)) * math.cos(math.radians(40.0)))))


def test_test_ids_become_one_folder_name():
    assert safe_name("examples/test_x.py::test_a[seed=1-adp]") == \
        "examples_test_x.py_test_a_seed_1-adp"
    assert "/" not in safe_name("../../etc") and safe_name("::") == "test"
