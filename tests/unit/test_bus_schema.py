"""qball_common.bus_schema: the payload layouts and the command validation, without zenoh."""
from __future__ import annotations

import json

import numpy as np
import pytest

from qball_common.bus import encode_batch
from qball_common.bus_schema import (CTRL_FIELDS, CTRL_WIDTH, SCHEMA_CTRL, SCHEMA_TRUTH,
                                     TRUTH_FIELDS, TRUTH_WIDTH, decode_ctrl, decode_truth,
                                     parse_command)


def test_record_widths():
    assert TRUTH_WIDTH == sum(n for _, n in TRUTH_FIELDS) == 38
    assert CTRL_WIDTH == sum(n for _, n in CTRL_FIELDS) == 56  # the numbers docs/ZENOH.md states


def test_the_ctrl_record_is_the_flight_core_s_arrays():
    """t, D, u, E and the flags: the record follows the control layout, so a new estimate or
    diagnostic entry cannot be left off the bus unnoticed."""
    from autopilot.control import layout as cl

    assert CTRL_WIDTH == 1 + cl.N_DIAG + 4 + cl.N_EST + 1


def test_truth_and_ctrl_round_trip():
    rec = np.arange(2 * TRUTH_WIDTH, dtype=float).reshape(2, TRUTH_WIDTH)
    out = decode_truth(encode_batch(SCHEMA_TRUTH, rec))
    assert out[1]["t_s"] == TRUTH_WIDTH
    np.testing.assert_array_equal(out[0]["pos_enu_m"], [1.0, 2.0, 3.0])
    assert isinstance(out[0]["flags"], int)
    rec = np.zeros((1, CTRL_WIDTH))
    rec[0, 0] = 2.5
    assert decode_ctrl(encode_batch(SCHEMA_CTRL, rec))[0]["t_s"] == 2.5
    with pytest.raises(ValueError, match="expected 'qball.truth/1'"):
        decode_truth(encode_batch(SCHEMA_CTRL, rec))


def test_commands_are_validated_naming_the_field():
    ok = parse_command("wind", json.dumps({"schema": "qball.cmd.wind/1", "id": "w",
                                           "mean_speed_m_s": 6.7}).encode())
    assert ok == {"kind": "wind", "id": "w", "args": {"mean_speed_m_s": 6.7}}
    g = parse_command("gust", json.dumps({"schema": "qball.cmd.gust/1", "peak_m_s": 3,
                                          "direction_to_deg": 90}).encode())
    assert g["args"] == {"peak_m_s": 3.0, "direction_to_deg": 90.0, "rise_s": 0.5, "hold_s": 1.0}
    with pytest.raises(ValueError, match="unknown field 'speed'"):
        parse_command("wind", json.dumps({"schema": "qball.cmd.wind/1", "speed": 1}).encode())
    with pytest.raises(ValueError, match="direction_to_deg is required"):
        parse_command("gust", json.dumps({"schema": "qball.cmd.gust/1", "peak_m_s": 3}).encode())
    for when in ("delay_s", "flight_time_s"):
        with pytest.raises(ValueError, match=rf"{when} must be in \[0, 1e\+06\] s, got 2000000"):
            parse_command("gust", json.dumps({"schema": "qball.cmd.gust/1", "peak_m_s": 3,
                                              "direction_to_deg": 0, when: 2e6}).encode())
        ok = parse_command("gust", json.dumps({"schema": "qball.cmd.gust/1", "peak_m_s": 3,
                                               "direction_to_deg": 0, when: 1e6}).encode())
        assert ok["args"][when] == 1e6
    with pytest.raises(ValueError, match="command is not JSON: nested too deeply"):
        parse_command("gust", b"[" * 100_000 + b"]" * 100_000)
    with pytest.raises(ValueError, match="at most 64 characters"):
        parse_command("wind", json.dumps({"schema": "qball.cmd.wind/1", "id": "x" * 65,
                                          "mean_speed_m_s": 1}).encode())
