"""Simulator configuration (sitl.params): Table 1 defaults, TOML loading, validation that names
the offending field, and a file round trip."""
from __future__ import annotations

import dataclasses
import math

import pytest

from sitl.params import ConfigError, SimConfig, from_dict, load_config, to_dict
from sitl.simulation import Simulator


def _write(tmp_path, text: str):
    path = tmp_path / "sim.toml"
    path.write_text(text, encoding="utf-8")
    return path


# --- defaults -------------------------------------------------------------------------------


def test_defaults_are_table_1():
    """Given no configuration, when the defaults are read, then they are the paper's Table 1:
    M 1.8 kg, m 0.2 kg, L 0.4 m, l 0.2 m, Ix = Iy 0.03 and Iz 0.04 kg m^2, Mt 8.8 N,
    My 0.4 N m, w 15 rad/s."""
    cfg = SimConfig()
    v, p = cfg.vehicle, cfg.payload
    assert v.mass_kg == 1.8
    assert p.mass_kg == 0.2
    assert p.rope_length_m == 0.4
    assert v.arm_length_m == 0.2
    assert v.inertia_xx_kg_m2 == 0.03
    assert v.inertia_yy_kg_m2 == 0.03
    assert v.inertia_zz_kg_m2 == 0.04
    assert v.max_thrust_n == 8.8
    assert v.max_yaw_torque_n_m == 0.4
    assert v.motor_bandwidth_rad_s == 15.0
    assert p.attached is True
    assert load_config(None) == cfg


def test_empty_file_gives_defaults(tmp_path):
    """Given an empty TOML file, when it is loaded, then every value is the default."""
    assert load_config(_write(tmp_path, "")) == SimConfig()


# --- bad files: the message names the field ---------------------------------------------------


@pytest.mark.parametrize("text, field, what", [
    ("[payload]\nrope_length_m = -1.0\n", "payload.rope_length_m", "> 0"),
    ("[payload]\nrope_length_m = 0.0\n", "payload.rope_length_m", "> 0"),
    ("[payload]\nrope_length_m = nan\n", "payload.rope_length_m", "finite"),
    ("[vehicle]\nmass_kg = inf\n", "vehicle.mass_kg", "finite"),
    ("[vehicle]\nmass = 1.8\n", "vehicle.mass", "unknown key"),
    ("[vehicel]\nmass_kg = 1.8\n", "vehicel", "unknown key"),
    ("[vehicle]\nmass_kg = \"heavy\"\n", "vehicle.mass_kg", "number"),
    ("[vehicle]\nmass_kg = true\n", "vehicle.mass_kg", "number"),
    ("[payload]\nattached = 1\n", "payload.attached", "true or false"),
    ("[sim]\nseed = 1.5\n", "sim.seed", "integer"),
    ("[sim]\nseed = -3\n", "sim.seed", ">= 0"),
    ("[sim]\nphysics_rate_hz = 10.0\n", "sim.physics_rate_hz", ">= 50"),
    ("[initial]\nposition_enu_m = [0.0, 0.0]\n", "initial.position_enu_m", "3 entries"),
    ("[initial]\nposition_enu_m = [0.0, \"a\", 1.0]\n", "initial.position_enu_m[1]", "number"),
    ("[initial]\npayload = \"dangling\"\n", "initial.payload", "'ground' or 'hanging'"),
    ("vehicle = 3\n", "vehicle", "table"),
    ("[[wind.gusts]]\nstart_s = 5.0\nrise_s = 0.0\n", "wind.gusts[0].rise_s", ">= 0.01"),
    ("[[wind.gusts]]\nstart_s = 5.0\n[[wind.gusts]]\npeak = 3.0\n", "wind.gusts[1].peak",
     "unknown key"),
    ("[wind]\nmean_speed_m_s = 50.0\n", "wind.mean_speed_m_s", "<= 40"),
    # as --seed refuses it (a seed above int64 was taken, found by review)
    ("[sim]\nseed = 99999999999999999999\n", "sim.seed", "<= 9223372036854775807"),
    # the compass form of a direction is among the keys the message lists
    ("[[wind.gusts]]\nstart_s = 5.0\nbogus = 1\n", "wind.gusts[0].bogus",
     "direction_to_deg, direction_from_deg, rise_s"),
])
def test_bad_file_raises_config_error_naming_the_field(tmp_path, text, field, what):
    """Given a TOML file with one bad value (negative or zero rope length, NaN / inf, unknown
    key or section, wrong type, a bool for a number, a float for an integer, out of range,
    wrong array length, a bad gust),
    when it is loaded,
    then ConfigError is raised and its message names the file, the field and the problem."""
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    msg = str(exc.value)
    assert field in msg
    assert what in msg
    assert str(path) in msg


def test_not_toml_and_missing_file(tmp_path):
    """Given a file that is not TOML, or no file at all, when it is loaded, then ConfigError
    names the file."""
    bad = _write(tmp_path, "[payload\nrope_length_m = 1\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")


def test_not_utf8_and_too_deep_are_config_errors_naming_the_file(tmp_path):
    """Given a file that is not UTF-8 text, or TOML nested beyond the parser's recursion, when
    it is loaded as a config or as a parameter file, then the error names the file and the
    problem (no UnicodeDecodeError or RecursionError escapes)."""
    from qball_common.paramfile import read_param_file

    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe[wind]\nmean_speed_m_s = 1\n")
    deep = tmp_path / "deep.toml"
    deep.write_text("a = " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(ConfigError, match=r"binary.toml: not valid TOML: not UTF-8 text"):
        load_config(binary)
    with pytest.raises(ConfigError, match=r"deep.toml: not valid TOML: nested too deeply"):
        load_config(deep)
    with pytest.raises(ValueError, match=r"binary.toml: invalid TOML: not UTF-8 text"):
        read_param_file(binary)
    with pytest.raises(ValueError, match=r"deep.toml: invalid TOML: nested too deeply"):
        read_param_file(deep)


@pytest.mark.parametrize("section, values, field", [
    ("payload", {"rope_length_m": float("nan")}, "payload.rope_length_m"),
    ("payload", {"rope_length_m": -0.4}, "payload.rope_length_m"),
    ("vehicle", {"mass_kg": True}, "vehicle.mass_kg"),
    ("vehicle", {"mass_kg": None}, "vehicle.mass_kg"),
    ("environment", {"gravity_m_s2": float("-inf")}, "environment.gravity_m_s2"),
    ("sensors", {"mocap_latency_s": 0.5}, "sensors.mocap_latency_s"),
    ("wind", {"gusts": [{"peak_m_s": float("nan")}]}, "wind.gusts[0].peak_m_s"),
])
def test_bad_value_through_replace_and_dict(section, values, field):
    """Given a bad value passed as a Python dict (NaN, which TOML can also spell, -inf, a bool
    or None for a number, out of range),
    when it goes through cfg.replace(...) and from_dict(...),
    then ConfigError names the field."""
    with pytest.raises(ConfigError, match=field.replace("[", r"\[").replace("]", r"\]")):
        SimConfig().replace(**{section: values})
    data = to_dict(SimConfig())
    data[section].update(values)
    with pytest.raises(ConfigError, match=field.replace("[", r"\[").replace("]", r"\]")):
        from_dict(data)


def test_replace_rejects_unknown_section():
    """Given an unknown section name, when cfg.replace is called, then ConfigError names it."""
    with pytest.raises(ConfigError, match="payloads"):
        SimConfig().replace(payloads={"mass_kg": 0.3})


def test_hanging_payload_below_ground_is_rejected():
    """Given a hanging payload start with the vehicle lower than the rope length (the payload
    would be underground), when the simulator is built, then ConfigError names the fields."""
    cfg = SimConfig().replace(initial={"position_enu_m": [0.0, 0.0, 0.2], "payload": "hanging"})
    with pytest.raises(ConfigError, match="initial.position_enu_m"):
        Simulator(cfg)


# --- round trip -----------------------------------------------------------------------------


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        assert math.isfinite(v)
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(type(v))


def _to_toml(data: dict) -> str:
    """Minimal TOML writer for the two-level config tree (tables, arrays of tables)."""
    lines = []
    for section, table in data.items():
        lines.append(f"[{section}]")
        nested = []
        for key, value in table.items():
            if isinstance(value, list) and value and isinstance(value[0], dict):
                nested.append((key, value))
            else:
                lines.append(f"{key} = {_toml_value(value)}")
        for key, rows in nested:
            for row in rows:
                lines.append(f"[[{section}.{key}]]")
                lines.extend(f"{k} = {_toml_value(v)}" for k, v in row.items())
        lines.append("")
    return "\n".join(lines)


def test_toml_round_trip(tmp_path):
    """Given a valid file that changes values in every section (including two gusts),
    when it is loaded, written back as TOML from the loaded config and loaded again,
    then both loads are equal, the changed values are there and the rest keeps its defaults."""
    text = """
[vehicle]
mass_kg = 1.75
motor_bandwidth_rad_s = 12.5

[payload]
rope_length_m = 0.55
attached = true

[environment]
ground = false
air_density_kg_m3 = 1.1

[wind]
mean_speed_m_s = 6.7
direction_to_deg = -45.0
turbulence = false

[[wind.gusts]]
start_s = 3.0
peak_m_s = 2.0

[[wind.gusts]]
start_s = 8.0
peak_m_s = 1.5
direction_to_deg = 180.0
rise_s = 0.25
hold_s = 0.0

[sensors]
mocap_latency_s = 0.012

[sim]
seed = 42
physics_rate_hz = 500.0

[initial]
position_enu_m = [1.0, -2.0, 3]
yaw_rad = 0.5
payload = "hanging"
"""
    cfg = load_config(_write(tmp_path, text))
    assert cfg.vehicle.mass_kg == 1.75
    assert cfg.payload.rope_length_m == 0.55
    assert cfg.environment.ground is False
    assert cfg.wind.gusts[1].direction_to_deg == 180.0
    assert cfg.wind.gusts[0].rise_s == 0.5  # default inside a gust table
    assert cfg.sim.seed == 42 and isinstance(cfg.sim.seed, int)
    assert cfg.initial.position_enu_m == (1.0, -2.0, 3.0)
    assert isinstance(cfg.initial.position_enu_m[2], float)
    assert cfg.vehicle.arm_length_m == SimConfig().vehicle.arm_length_m
    assert cfg.dt_s == pytest.approx(0.002)

    out = tmp_path / "again.toml"
    out.write_text(_to_toml(to_dict(cfg)), encoding="utf-8")
    again = load_config(out)
    assert again == cfg
    for f in dataclasses.fields(SimConfig):
        assert getattr(again, f.name) == getattr(cfg, f.name)
    # and the loaded file builds a simulator that uses it
    sim = Simulator(again)
    assert sim.dt_s == pytest.approx(0.002)
    assert sim.X[2] == 3.0 and sim.X[19] == pytest.approx(3.0 - 0.55)


def test_replace_takes_the_compass_direction_the_wind_comes_from():
    # as a TOML file takes it (before: refused as "not both", the copy's direction_to_deg
    # counted as given; found by review): from the east is toward the west (ENU 180 deg)
    for from_deg, to_deg in ((90.0, -180.0), (0.0, -90.0), (270.0, 0.0)):
        cfg = SimConfig().replace(wind={"direction_from_deg": from_deg})
        assert cfg.wind.direction_to_deg == pytest.approx(to_deg)
        assert cfg.wind.mean_speed_m_s == SimConfig().wind.mean_speed_m_s
    with pytest.raises(ConfigError, match="not both"):
        SimConfig().replace(wind={"direction_from_deg": 0.0, "direction_to_deg": 10.0})
    from qball_flights.inprocess import paper_config
    assert paper_config("strong", 0, wind={"direction_from_deg": 90.0}).wind.direction_to_deg \
        == pytest.approx(-180.0)


@pytest.mark.parametrize("pos", [[1e7, 0, 0], [0, -20_000, 0], [0, 0, 1e9], [0, 0, -5],
                                 [1e300, 0, 0]])
def test_a_start_position_outside_the_world_names_the_field(tmp_path, pos):
    """Given [initial] position_enu_m far outside the world the HIL frames can describe, or
    below the ground, when the config is loaded, then ConfigError names the field and its
    bounds (the simulator crashed encoding the first frame before)."""
    path = _write(tmp_path, f"[initial]\nposition_enu_m = {pos!r}\n".replace("'", ""))
    with pytest.raises(ConfigError, match=r"initial.position_enu_m must have \|x\|, \|y\| <= "
                                          r"10000 m and 0 <= z <= 1000 m"):
        load_config(path)
    assert load_config(_write(tmp_path, "[initial]\nposition_enu_m = [9999.0, -9999.0, "
                                        "1000.0]\n")).initial.position_enu_m == (
        9999.0, -9999.0, 1000.0)
