"""Parameter values on the wire (:mod:`qball_common.mavparam`): integers bytewise (PX4's
way) and C-cast (ArduPilot's), both ways, against their bytes."""
from __future__ import annotations

import struct

import pytest

from qball_common.mavparam import INT_FORMATS, decode_int, encode_int, encode_int_bytewise


@pytest.mark.parametrize("ptype, value", [(6, 3), (6, -1), (6, 2**31 - 1), (2, -128), (1, 255),
                                          (4, -300), (3, 65535), (5, 2**32 - 1), (6, 0)])
def test_bytewise_is_the_integers_bytes_and_reads_back(ptype, value):
    f = encode_int(value, ptype, bytewise=True)
    raw = struct.pack("<f", f)
    size = struct.calcsize(INT_FORMATS[ptype])
    assert raw[:size] == struct.pack(INT_FORMATS[ptype], value) and raw[size:] == bytes(4 - size)
    assert decode_int(f, ptype) == value
    if ptype == 6:  # (bytes compared: -1 and 2**31 - 1 are NaN patterns)
        assert struct.pack("<f", encode_int_bytewise(value)) == raw


@pytest.mark.parametrize("ptype, value", [(6, 3), (2, -5), (1, 200)])
def test_c_cast_is_the_number(ptype, value):
    assert encode_int(value, ptype, bytewise=False) == float(value)
    assert decode_int(float(value), ptype) == value


@pytest.mark.parametrize("ptype, value", [(1, 256), (1, -1), (2, 128), (6, 2**31)])
def test_a_value_the_type_cannot_hold_is_refused(ptype, value):
    with pytest.raises(ValueError, match="does not fit"):
        encode_int(value, ptype, bytewise=True)


@pytest.mark.parametrize("value", [-5_000_000, -8_388_607, -4_194_305, 2_139_095_041,
                                   2_143_289_343])
def test_an_integer_whose_bytes_are_a_signalling_nan_is_not_sent_bytewise(value):
    # a float may quiet the NaN on the way (-5000000 arrived as -805696; found by review)
    with pytest.raises(ValueError, match="signalling NaN"):
        encode_int(value, 6, bytewise=True)
    assert encode_int(value, 6, bytewise=False) == float(value)  # C-cast carries it


@pytest.mark.parametrize("value", [-8_388_608, -4_194_304, 2_139_095_040, 2_143_289_344, -1])
def test_infinities_and_quiet_nans_travel_bytewise(value):
    # the neighbours of those ranges: -inf, a quiet NaN, +inf, a quiet NaN, all ones
    f = encode_int(value, 6, bytewise=True)
    assert decode_int(f, 6) == value


def test_a_wrong_param_type_gets_the_common_xml_code_and_clients_name_it():
    """TYPE_MISMATCH (7) for a type parameters are stored in, TYPE_UNSUPPORTED (6) for any
    other; the ground station names both, also with a pymavlink whose enum stops before them
    (it calls 6 ENUM_END)."""
    from gcs_tools.mavclient import _param_error_name
    from qball_common.mavparam import type_error_code

    assert [type_error_code(t) for t in (1, 6, 8, 9)] == [7, 7, 7, 7]
    assert [type_error_code(t) for t in (0, 10, 11, 255)] == [6, 6, 6, 6]
    assert [_param_error_name(c) for c in (1, 2, 6, 7, 99)] == [
        "DOES_NOT_EXIST", "VALUE_OUT_OF_RANGE", "TYPE_UNSUPPORTED", "TYPE_MISMATCH", "99"]
