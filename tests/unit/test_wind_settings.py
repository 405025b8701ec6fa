"""qball_common.wind: the one table of wind and gust settings and their limits."""
from __future__ import annotations

import math

import pytest

from qball_common.wind import (GUST_PEAK_MAX_M_S, GUST_SETTINGS, MEAN_SPEED_MAX_M_S,
                               WIND_SETTINGS, check_setting)


def test_the_limits():
    assert MEAN_SPEED_MAX_M_S == 40.0 and GUST_PEAK_MAX_M_S == 40.0
    assert WIND_SETTINGS["mean_speed_m_s"].hi == MEAN_SPEED_MAX_M_S
    assert GUST_SETTINGS["peak_m_s"].hi == GUST_PEAK_MAX_M_S
    assert "TOWARD" in WIND_SETTINGS["direction_to_deg"].doc
    assert "FROM" in WIND_SETTINGS["direction_from_deg"].doc


@pytest.mark.parametrize("kind,name,value", [
    ("wind", "mean_speed_m_s", 40.5), ("wind", "mean_speed_m_s", -0.1),
    ("wind", "direction_to_deg", 361.0), ("wind", "turbulence_scale", 11.0),
    ("wind", "onset_s", math.nan), ("gust", "peak_m_s", 41.0), ("gust", "rise_s", 0.0),
    ("gust", "hold_s", -1.0), ("gust", "peak_m_s", True)])
def test_a_value_out_of_range_is_refused_naming_the_field(kind, name, value):
    with pytest.raises(ValueError, match=f"wind.{name}"):
        check_setting(kind, name, value, where="wind.")


def test_values_in_range_pass_as_floats():
    assert check_setting("wind", "mean_speed_m_s", 40) == 40.0
    assert check_setting("gust", "rise_s", 0.01) == 0.01
    with pytest.raises(ValueError, match="unknown gust setting"):
        check_setting("gust", "speed", 1.0)


def test_the_bus_commands_take_the_compass_direction_as_qball_gcs_wind_does():
    from gcs_tools.bus_common import _build_parser, _direction_to

    # Given the wind FROM the south (compass 180), Then the payload blows TOWARD +y (90 deg)
    assert _direction_to({"direction_from_deg": 180.0, "peak_m_s": 3.0}) == {
        "direction_to_deg": 90.0, "peak_m_s": 3.0}
    assert _direction_to({"direction_to_deg": 30.0}) == {"direction_to_deg": 30.0}
    with pytest.raises(ValueError, match="not both"):
        _direction_to({"direction_from_deg": 0.0, "direction_to_deg": 0.0})
    args = _build_parser().parse_args(["wind", "--speed", "6.7", "--dir", "240"])
    assert args.dir == 240.0 and args.direction_to is None
