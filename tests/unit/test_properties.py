"""Round-trip properties, checked by hypothesis on generated inputs.

* The SITL's HIL frame encoder (:mod:`sitl.hilframe`, behind ``HilFrameBuilder.build``)
  against pymavlink: for any packable simulator state the datagram is the Python reference
  encoder's, byte for byte, pymavlink decodes it to the intended field values and packs those
  messages back to the very same bytes.
* The autopilot's HIL decoder (:mod:`autopilot.hilframe` behind ``HilClient._on_datagram``)
  against pymavlink's parsing: for any frames pymavlink packs (float fields anywhere in
  float32, NaN and infinities included; one datagram per frame or one per message), the
  sensor input, the frame time, the truth and the counters are those of a client that parses
  every datagram with pymavlink.
* Mission files (:mod:`gcs_tools.missionfile`): any mission with supported items saved as
  ``.plan`` or ``.waypoints`` loads back equal (float64 exactly, NaN as NaN, DO_JUMP targets).
* Simulator configuration (:mod:`sitl.params`): any valid value of any bounded field, written
  as TOML, loads back exactly; any value outside its range, non-finite or of the wrong type is
  refused with a :class:`~sitl.params.ConfigError` whose message names the field.

The hypothesis profile (tests/conftest.py) is derandomized, so every run checks the same
examples; ``max_examples`` is kept moderate so that this file runs in seconds.
"""
from __future__ import annotations

import dataclasses
import math
import tempfile
from pathlib import Path
from typing import get_type_hints

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from qball_common.mavwire import mavlink  # noqa: E402

from autopilot import hil  # noqa: E402
from autopilot.hil import HilClient  # noqa: E402
from qball_common.geodesy import GeoOrigin  # noqa: E402
from gcs_tools.missionfile import (NON_POSITIONAL_FRAMES, POSITIONAL_COMMANDS,  # noqa: E402
                                   SUPPORTED_COMMANDS, SUPPORTED_FRAMES, Mission, MissionItem,
                                   load_mission, save_mission)
from sitl import hilframe  # noqa: E402
from sitl import layout as ly  # noqa: E402
from sitl.bridge import BridgeConfig, SitlBridge  # noqa: E402
from sitl.params import (ConfigError, GustParams, SimConfig, from_dict, to_dict,  # noqa: E402
                         tomllib)
from sitl.simulation import Simulator  # noqa: E402
from test_hil_codec import _pack, _reference_client, _wire_values  # noqa: E402
from test_sitl_frame_codec import _check_decoded, _encode_both  # noqa: E402

# ============================================================================ SITL encoder


@pytest.fixture(scope="module")
def bridge():
    """One bridge for every example (its frame state, sequence number and last mocap sample,
    carries on from example to example, as in a flight)."""
    b = SitlBridge(Simulator(SimConfig()), BridgeConfig(hil_port=0, sim_port=0))
    yield b
    b.close()


def _finite(lim: float):
    return st.floats(-lim, lim, allow_nan=False, allow_infinity=False)


def _vec(n: int, lim: float):
    return st.lists(_finite(lim), min_size=n, max_size=n)


SIM_STATE = st.fixed_dictionaries({
    "pos": _vec(3, 5e4), "vel": _vec(3, 600.0),  # beyond +-327.67 m/s: int16 saturation
    "quat": _vec(4, 1.0), "omega": _vec(3, 20.0), "wind": _vec(3, 800.0),  # airspeed > 655 m/s
    "accel": _vec(3, 3000.0), "acc": _vec(3, 200.0), "gyro": _vec(3, 40.0), "mag": _vec(3, 2.0),
    "press": st.floats(0.0, 1200.0), "temp": _finite(80.0), "baro_alt": _finite(1e4),
    "t": st.floats(0.0, 1e5), "mocap_t": st.one_of(st.just(-1.0), st.floats(0.0, 1e5)),
    "mocap_pos": _vec(3, 5e4), "mocap_quat": _vec(4, 1.0), "payload_pos": _vec(3, 5e4),
})


@settings(max_examples=80)
@given(state=SIM_STATE)
def test_sitl_frames_are_what_pymavlink_packs(bridge, state):
    sim = bridge.sim
    X, aux, s = sim.X, sim.aux, sim.sensor_array
    X[:] = 0.0
    aux[:] = 0.0
    s[:] = 0.0
    X[ly.X_POS:ly.X_POS + 3] = state["pos"]
    X[ly.X_VEL:ly.X_VEL + 3] = state["vel"]
    X[ly.X_QUAT:ly.X_QUAT + 4] = state["quat"]
    X[ly.X_OMEGA:ly.X_OMEGA + 3] = state["omega"]
    aux[ly.A_WIND:ly.A_WIND + 3] = state["wind"]
    aux[ly.A_ACCEL:ly.A_ACCEL + 3] = state["accel"]
    s[ly.S_T] = state["t"]
    s[ly.S_ACC:ly.S_ACC + 3] = state["acc"]
    s[ly.S_GYRO:ly.S_GYRO + 3] = state["gyro"]
    s[ly.S_MAG:ly.S_MAG + 3] = state["mag"]
    s[ly.S_PRESS], s[ly.S_TEMP], s[ly.S_BARO_ALT] = (state["press"], state["temp"],
                                                     state["baro_alt"])
    s[ly.S_MOC_T] = state["mocap_t"]
    s[ly.S_MOC_POS:ly.S_MOC_POS + 3] = state["mocap_pos"]
    s[ly.S_MOC_QUAT:ly.S_MOC_QUAT + 4] = state["mocap_quat"]
    s[ly.S_PAY_POS:ly.S_PAY_POS + 3] = state["payload_pos"]
    seq0 = int(bridge.frame_builder.frame_i[hilframe.FI_SEQ])
    # the compiled kernel and the bridge's Python encoder: the same bytes and frame state ...
    data, t_us, ref, ref_us = _encode_both(bridge, s)
    assert data == ref and t_us == ref_us
    # ... which pymavlink decodes to the intended values and packs back to the same bytes
    _check_decoded(bridge, data, s, seq0)


# ========================================================================= autopilot decoder
F32 = st.floats(width=32)  # any float32: NaN and infinities too
F32_FINITE = st.floats(width=32, allow_nan=False, allow_infinity=False)
INT16 = st.integers(-32768, 32767)
INT32 = st.integers(-2 ** 31, 2 ** 31 - 1)
UINT16 = st.integers(0, 65535)


@st.composite
def hil_frames(draw):
    """1 to 4 consecutive HIL frames as qball-sitl sends them (the state at some steps, a mocap
    sample + payload marker at others, HIL_SENSOR last), with times that increase."""
    frames = []
    t_us = draw(st.integers(1, 10 ** 12))
    for _ in range(draw(st.integers(1, 4))):
        t_us += draw(st.integers(1, 10 ** 6))
        msgs = []
        if draw(st.booleans()):
            msgs.append(mavlink.MAVLink_hil_state_quaternion_message(
                t_us, draw(st.lists(F32, min_size=4, max_size=4)), draw(F32), draw(F32),
                draw(F32), draw(INT32), draw(INT32), draw(INT32), draw(INT16), draw(INT16),
                draw(INT16), draw(UINT16), draw(UINT16), draw(INT16), draw(INT16),
                draw(INT16)))
        if draw(st.booleans()):
            t_mocap = max(0, t_us - draw(st.integers(0, 10_000)))
            msgs.append(mavlink.MAVLink_att_pos_mocap_message(
                t_mocap, draw(st.lists(F32, min_size=4, max_size=4)), draw(F32), draw(F32),
                draw(F32), [0.0] * 20 + [draw(F32_FINITE)]))
            msgs.append(mavlink.MAVLink_debug_vect_message(
                draw(st.sampled_from([b"PAYLOAD", b"OTHER"])), t_mocap, draw(F32), draw(F32),
                draw(F32)))
        msgs.append(mavlink.MAVLink_hil_sensor_message(
            t_us, *[draw(F32) for _ in range(13)], draw(st.integers(0, 2 ** 32 - 1)),
            draw(st.integers(0, 255))))
        frames.append(msgs)
    return frames, draw(st.booleans())


def _truth(c: HilClient):
    """The client's last HIL_STATE_QUATERNION as field values (NaN comparable)."""
    t = c.truth
    return None if t is None else ["NaN" if v != v else v for v in _wire_values(t)]


@settings(max_examples=80)
@given(case=hil_frames())
def test_the_autopilot_decodes_hil_frames_as_pymavlink_parses_them(case):
    assert hil.COMPILED  # the compiled decoder is the one under test
    frames, whole = case
    tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=25)
    fast, ref = HilClient(("127.0.0.1", 9)), _reference_client()
    try:
        for k, msgs in enumerate(frames):
            bufs = [_pack(m, tx) for m in msgs]
            for d in ([b"".join(bufs)] if whole else bufs):  # qball-sitl: one per frame
                assert fast._on_datagram(d) == ref._on_datagram(d), k
            assert fast.S.tobytes() == ref.S.tobytes(), k  # bit for bit, NaN included
            assert fast.frame_time_usec == ref.frame_time_usec, k
            assert _truth(fast) == _truth(ref), k
        assert fast.stats == ref.stats
    finally:
        fast.close()
        ref.close()


# ============================================================================ mission files
COORD = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
PARAM = st.floats(allow_infinity=False)  # NaN is "unset"; JSON cannot hold infinities


@st.composite
def missions(draw):
    n = draw(st.integers(0, 12))
    items = []
    for _ in range(n):
        command = draw(st.sampled_from(sorted(SUPPORTED_COMMANDS)))
        positional = command in POSITIONAL_COMMANDS
        frame = draw(st.sampled_from(sorted(SUPPORTED_FRAMES if positional
                                            else NON_POSITIONAL_FRAMES)))
        p1 = (float(draw(st.integers(0, n - 1))) if command == mavlink.MAV_CMD_DO_JUMP
              else draw(PARAM))  # a DO_JUMP's param1 is the index of its target
        items.append(MissionItem(
            command, frame, p1, draw(PARAM), draw(PARAM), draw(PARAM),
            draw(st.floats(-90.0, 90.0)), draw(st.floats(-180.0, 180.0)), draw(COORD),
            draw(st.booleans())))
    home = GeoOrigin(draw(st.floats(-90.0, 90.0)), draw(st.floats(-180.0, 180.0)), draw(COORD))
    return Mission(items=items, home=home)


@pytest.fixture(scope="module")
def scratch():
    with tempfile.TemporaryDirectory(prefix="qball-props-") as d:
        yield Path(d)


@settings(max_examples=60)
@given(mission=missions(), suffix=st.sampled_from([".plan", ".waypoints"]))
def test_a_saved_mission_loads_back_equal(scratch, mission, suffix):
    path = scratch / f"m{suffix}"
    save_mission(mission, path)
    back = load_mission(path)
    assert back.home == mission.home
    assert back.items == mission.items  # float64 exactly; NaN meets NaN
    save_mission(back, path.with_name(f"again{suffix}"))  # and the text is a fixed point
    assert path.with_name(f"again{suffix}").read_bytes() == path.read_bytes()


# ======================================================================= configuration
def _numeric_fields() -> list[tuple[str, str, dataclasses.Field, type]]:
    """(TOML path of the section, field name, field, type) of every numeric field."""
    out = []
    sections = list(get_type_hints(SimConfig).items()) + [("wind.gusts[0]", GustParams)]
    for sec, cls in sections:
        hints = get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if hints[f.name] in (float, int):
                out.append((sec, f.name, f, hints[f.name]))
    return out


FIELDS = _numeric_fields()
BOUNDED = [x for x in FIELDS if any(x[2].metadata.get(k) is not None
                                    for k in ("gt", "ge", "lt", "le"))]


#: fields with a rule across fields: the companion value that keeps the rule for ``value``
#: (kinetic friction <= static friction, sitl.params), so that only the field itself is tested
_COMPANIONS = {
    ("environment", "ground_friction_static"):
        lambda v: ("ground_friction_kinetic", min(v, 0.4) if isinstance(v, float) else 0.0),
    ("environment", "ground_friction_kinetic"):
        lambda v: ("ground_friction_static", max(v, 0.5) if isinstance(v, float) else 2.0),
}


def _toml(sec: str, name: str, value) -> str:
    text = f"{name} = {value!r}\n" if not isinstance(value, str) else f"{name} = {value}\n"
    companion = _COMPANIONS.get((sec, name))
    if companion is not None:
        other, v = companion(value)
        if isinstance(v, float) and math.isfinite(v):
            text += f"{other} = {v!r}\n"
    if sec == "wind.gusts[0]":
        return f"[[wind.gusts]]\n{text}"
    return f"[{sec}]\n{text}"


def _get(cfg: SimConfig, sec: str, name: str):
    obj = cfg.wind.gusts[0] if sec == "wind.gusts[0]" else getattr(cfg, sec)
    return getattr(obj, name)


@st.composite
def valid_values(draw):
    sec, name, f, tp = draw(st.sampled_from(FIELDS))
    m = f.metadata
    lo = m.get("gt") if m.get("gt") is not None else m.get("ge")
    hi = m.get("lt") if m.get("lt") is not None else m.get("le")
    if tp is int:
        value = draw(st.integers(int(lo) + (m.get("gt") is not None) if lo is not None
                                 else -2 ** 62, 2 ** 62))
    else:
        value = draw(st.floats(lo, hi, exclude_min=m.get("gt") is not None,
                               exclude_max=m.get("lt") is not None, allow_nan=False,
                               allow_infinity=False))
    return sec, name, value


@settings(max_examples=120)
@given(case=valid_values())
def test_a_valid_config_value_loads_back_exactly(case):
    sec, name, value = case
    cfg = from_dict(tomllib.loads(_toml(sec, name, value)))
    got = _get(cfg, sec, name)
    assert got == value and type(got) is type(value)
    assert from_dict(to_dict(cfg)) == cfg  # and the whole config rebuilds to itself


@st.composite
def invalid_values(draw):
    sec, name, f, tp = draw(st.sampled_from(BOUNDED))
    m = f.metadata
    bad = []
    if m.get("gt") is not None:
        bad.append(st.floats(max_value=m["gt"], allow_nan=False, allow_infinity=False))
    if m.get("ge") is not None:
        bad.append(st.floats(max_value=m["ge"], exclude_max=True, allow_nan=False,
                             allow_infinity=False))
    if m.get("lt") is not None:
        bad.append(st.floats(min_value=m["lt"], allow_nan=False, allow_infinity=False))
    if m.get("le") is not None:
        bad.append(st.floats(min_value=m["le"], exclude_min=True, allow_nan=False,
                             allow_infinity=False))
    kind = draw(st.sampled_from(["range", "non-finite", "type"]))
    if kind == "range" and tp is int:  # (the one integer field, sim.seed, has ge = 0)
        value = draw(st.integers(max_value=int(m["ge"]) - 1, min_value=-2 ** 62))
    elif kind == "range":
        value = draw(st.one_of(*bad))
    elif kind == "non-finite":
        value = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
    else:
        value = draw(st.sampled_from(['"3"', "true", "[1.0]"]))  # TOML text of the value
    return sec, name, value


@settings(max_examples=120)
@given(case=invalid_values())
def test_an_invalid_config_value_is_refused_naming_the_field(case):
    sec, name, value = case
    if isinstance(value, float) and not math.isfinite(value):
        text = _toml(sec, name, "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf"))
    else:
        text = _toml(sec, name, value)
    with pytest.raises(ConfigError) as exc:
        from_dict(tomllib.loads(text))
    assert f"{sec}.{name} " in str(exc.value) and "\n" not in str(exc.value), str(exc.value)


def test_every_bounded_field_is_covered():
    """The config property tests draw from every numeric field (so a new field is covered
    without touching them); the sections that have bounds are all there."""
    assert {sec for sec, *_ in BOUNDED} >= {"vehicle", "payload", "environment", "wind",
                                           "sensors", "sim", "wind.gusts[0]"}
    assert len(FIELDS) > 40 and np.all([f[3] in (float, int) for f in FIELDS])


@settings(max_examples=200)
@given(physics_hz=st.one_of(st.integers(1, 10_000).map(float),
                            st.floats(1.0, 10_000.0, allow_nan=False, allow_infinity=False)))
@example(physics_hz=1.999999999998181)  # (its 6-digit "2" is above it: found in CI)
def test_every_hil_rate_a_refusal_suggests_is_taken(physics_hz):
    """A HIL rate that does not divide the physics rate is refused with rates that do, each
    taken as written (found by review: 1000 Hz suggested 333.333, which it refused)."""
    hil_hz = physics_hz / 2.5  # never a whole divisor
    with pytest.raises(ValueError, match="must divide") as err:
        BridgeConfig(hil_rate_hz=hil_hz).validate(physics_hz)
    suggested = str(err.value).split("e.g. ")[1].split(", ")
    assert len(suggested) >= 2, str(err.value)
    for rate in suggested:
        BridgeConfig(hil_rate_hz=float(rate)).validate(physics_hz)


def test_a_hil_rate_too_small_to_divide_anything_is_refused_not_a_crash():
    """(found by review: 1e-320 Hz made the step ratio inf, and round(inf) an OverflowError)"""
    with pytest.raises(ValueError, match="must divide"):
        BridgeConfig(hil_rate_hz=1e-320).validate(1000.0)
