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


def _option_help(parser, *path: str) -> dict[str, str]:
    """The help text of every option of the (sub)parser at ``path``."""
    import argparse
    for name in path:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[name]
    return {opt: a.help for a in parser._actions for opt in a.option_strings}


def test_every_command_line_describes_a_wind_setting_with_the_tables_text():
    from gcs_tools.bus_common import _build_parser as bus_parser
    from gcs_tools.cli import build_parser as gcs_parser
    from qball_common.wind import setting_help
    from qball_flights.paper_flight import build_parser as paper_parser

    # Given the help of qball-gcs wind set/gust, the bus commands and qball-paper-flight
    wind_set = _option_help(gcs_parser(), "wind", "set")
    gust = _option_help(gcs_parser(), "wind", "gust")
    bus_wind, bus_gust = _option_help(bus_parser(), "wind"), _option_help(bus_parser(), "gust")
    paper = _option_help(paper_parser())
    # Then each speed names the table's limit, and the same setting reads the same everywhere
    limit = f"0 to {MEAN_SPEED_MAX_M_S:g}"
    for text in (wind_set["--speed"], gust["--peak"], bus_wind["--speed"], bus_gust["--peak"],
                 paper["--gust-peak"]):
        assert limit in text and "m/s" in text
    assert wind_set["--speed"].startswith(setting_help("wind", "mean_speed_m_s"))
    assert bus_wind["--speed"] == setting_help("wind", "mean_speed_m_s")
    for a, b in ((gust["--rise"], paper["--gust-rise"]), (gust["--hold"], paper["--gust-hold"]),
                 (wind_set["--onset"], paper["--wind-onset"])):
        assert a.split("] (")[0] == b.split("] (")[0] and "] (" in a
    assert bus_gust["--dir"].startswith(GUST_SETTINGS["direction_from_deg"].doc)
    with pytest.raises(ValueError, match="unknown wind setting"):
        setting_help("wind", "speed")
