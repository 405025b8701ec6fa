"""qball_common.mavwire: the dialect, the checksum against pymavlink on real messages, float32."""
from __future__ import annotations

import os
import random

import numpy as np
import pytest

from qball_common import mavwire
from qball_common.mavwire import (X25_INIT, f32, frame_crc, mavlink, x25_accumulate, x25crc,
                                  x25crc_portable)


def _frames():
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    msgs = [mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3),
            mavlink.MAVLink_hil_actuator_controls_message(123456, [0.25] * 16, 1, 7),
            mavlink.MAVLink_param_set_message(1, 1, b"SIM_WIND_SPD", 6.7, 9),
            mavlink.MAVLink_command_long_message(1, 1, 31010, 0, 3.0, 90.0, 0.5, 1.0, 0, 0, 0)]
    return [(m, m.pack(mav)) for m in msgs]


def test_the_dialect_is_mavlink_2_and_the_switch_is_set():
    assert os.environ.get("MAVLINK20") == "1"
    assert mavlink.WIRE_PROTOCOL_VERSION == "2.0"


def test_the_checksum_is_pymavlink_x25crc_on_real_frames():
    for msg, frame in _frames():
        body = frame[1:-2]
        want = int.from_bytes(frame[-2:], "little")
        assert frame_crc(body, msg.crc_extra) == want
        ref = mavlink.x25crc(body + bytes([msg.crc_extra])).crc
        assert x25crc(body + bytes([msg.crc_extra])) == ref
        assert x25crc_portable(bytearray(body + bytes([msg.crc_extra]))) == ref
        crc = X25_INIT
        for b in body + bytes([msg.crc_extra]):
            crc = x25_accumulate(crc, b)
        assert crc == want


def test_the_checksum_variants_agree_on_random_data():
    rnd = random.Random(7)
    for n in (0, 1, 2, 17, 255, 300):
        data = bytes(rnd.getrandbits(8) for _ in range(n))
        assert x25crc(data) == x25crc_portable(data) == mavlink.x25crc(data).crc


def test_the_compiled_accumulator_equals_the_python_one():
    jit = mavwire.x25_accumulate_jit
    assert mavwire.x25_accumulate_jit is jit
    for crc, b in ((0xFFFF, 0), (0x1234, 0xAB), (0, 0xFF), (0xFFFF, 0x5A)):
        assert jit(np.int64(crc), np.int64(b)) == x25_accumulate(crc, b)


def test_f32_is_what_a_float_field_carries():
    assert f32(0.1) == float(np.float32(0.1))
    assert f32(1.0) == 1.0
    assert f32(3) == 3.0
    with pytest.raises(OverflowError):  # beyond float32: refused, as struct refuses it
        f32(1e39)
