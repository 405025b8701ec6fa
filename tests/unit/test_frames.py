"""qball_common.frames: vectors, attitudes (one hemisphere convention), Euler angles and the
two wind-direction conventions."""
from __future__ import annotations

import math

import numpy as np
import pytest

from qball_common import frames

R_NED_FROM_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
R_FLU_FROM_FRD = np.diag([1.0, -1.0, -1.0])


def _rng_quat(rng):
    q = rng.standard_normal(4)
    return q / np.linalg.norm(q)


def _R(q):
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def test_vector_conversions_are_exact_permutations():
    rng = np.random.default_rng(1)
    for v in rng.standard_normal((200, 3)):
        assert frames.ned_to_enu(frames.enu_to_ned(v)) == tuple(v)
        assert frames.frd_to_flu(frames.flu_to_frd(v)) == tuple(v)
        np.testing.assert_array_equal(frames.enu_to_ned(v), R_NED_FROM_ENU @ v)
        np.testing.assert_array_equal(frames.flu_to_frd(v), R_FLU_FROM_FRD @ v)
    assert frames.enu_to_ned((0.0, 2.0, 3.0)) == (2.0, 0.0, -3.0)
    assert frames.flu_to_frd((0.0, 1.0, 9.81)) == (0.0, -1.0, -9.81)


def test_quaternion_conversion_matches_the_rotation_matrices():
    rng = np.random.default_rng(2)
    for _ in range(500):
        q = _rng_quat(rng)
        q_ned = np.array(frames.quat_enu_flu_to_ned_frd(q))
        assert abs(np.linalg.norm(q_ned) - 1.0) < 1e-15
        np.testing.assert_allclose(_R(q_ned), R_NED_FROM_ENU @ _R(q) @ R_FLU_FROM_FRD, atol=1e-15)
        v_flu = rng.standard_normal(3)
        v_enu = _R(q) @ v_flu
        np.testing.assert_allclose(_R(q_ned) @ frames.flu_to_frd(v_flu), frames.enu_to_ned(v_enu),
                                   atol=1e-14)
        np.testing.assert_allclose(frames.rotate_world_to_body(q, v_enu), v_flu, atol=1e-14)


def test_a_quaternion_from_mavlink_has_a_non_negative_scalar_part():
    # Given random attitudes in both hemispheres
    rng = np.random.default_rng(5)
    for _ in range(500):
        q = _rng_quat(rng)
        back = np.array(frames.quat_ned_frd_to_enu_flu(frames.quat_enu_flu_to_ned_frd(q)))
        # Then the way back is the same attitude, in the hemisphere w >= 0
        assert back[0] >= 0.0
        sign = 1.0 if q[0] >= 0.0 else -1.0
        np.testing.assert_allclose(back, sign * q, rtol=0, atol=5e-16)
        np.testing.assert_allclose(_R(back), _R(q), atol=1e-15)
    # a MAVLink attitude with w < 0 is flipped; the way out keeps the sign it is given
    q_ned = (-0.5, 0.5, 0.5, -0.5)
    w, x, y, z = frames.quat_ned_frd_to_enu_flu(q_ned)
    assert w > 0.0
    assert frames.quat_enu_flu_to_ned_frd((-1.0, 0.0, 0.0, 0.0))[0] < 0.0


def test_identity_attitude_faces_east_which_is_ned_yaw_90_deg():
    q = frames.quat_enu_flu_to_ned_frd((1.0, 0.0, 0.0, 0.0))
    yaw = math.atan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))
    assert yaw == pytest.approx(math.pi / 2, abs=1e-15)
    c = math.cos(math.pi / 4)
    np.testing.assert_allclose(frames.quat_enu_flu_to_ned_frd((c, 0.0, 0.0, c)),
                               (1.0, 0.0, 0.0, 0.0), atol=1e-15)


def test_euler_angles_enu_flu_to_ned_frd():
    assert frames.euler_enu_flu_to_ned_frd(0.1, 0.2, 0.0) == pytest.approx((0.1, -0.2, math.pi / 2))
    assert frames.euler_enu_flu_to_ned_frd(0.0, 0.0, math.pi / 2)[2] == pytest.approx(0.0)
    # yaw wraps to [-pi, pi]
    assert frames.euler_enu_flu_to_ned_frd(0.0, 0.0, -math.pi)[2] == pytest.approx(-math.pi / 2)


def test_wind_direction_conventions():
    # Given compass directions the wind comes FROM, Then the ENU direction it blows TOWARD
    cases = {0.0: -90.0, 90.0: -180.0, 180.0: 90.0, 270.0: 0.0, 225.0: 45.0}
    for compass_from, to_enu in cases.items():
        assert frames.direction_to_deg_from_compass_from(compass_from) == pytest.approx(to_enu)
        assert frames.compass_from_deg_from_direction_to(to_enu) == pytest.approx(compass_from % 360)
        assert frames.direction_to_rad_from_compass_from(compass_from) == pytest.approx(
            math.radians(to_enu))
    for d in np.linspace(0.0, 359.9, 1000):
        back = frames.compass_from_deg_from_direction_to(frames.direction_to_deg_from_compass_from(d))
        assert abs((back - d + 180) % 360 - 180) < 1e-12
