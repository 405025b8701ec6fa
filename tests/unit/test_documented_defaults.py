"""The defaults and limits the README states, read from the code that applies them (a change
of one of them must change the README with it).

README "MAVLink SITL" and "Reliability" (link timeouts, failsafe parameters, offboard limits,
the truth log), "Monte Carlo campaigns" (flight timeout, batch size)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.app import hil_timeout_for
from autopilot.commander import SP_HELD, SP_REFUSED, Commander
from autopilot.control import layout as cl
from autopilot.params import ParamStore
from qball_common import truthlog
from sitl.cli import build_parser as sitl_parser
from sitl.cli import link_timeout_for


@pytest.mark.parametrize("timeout_for", [link_timeout_for, hil_timeout_for])
def test_link_timeouts_are_half_a_second_over_the_speed_at_least_0_2_s(timeout_for):
    # "0.5 s / speed, at least 0.2 s: within 1 s of sim time up to --speed 5"
    for speed, wall_s in ((1.0, 0.5), (2.5, 0.2), (2.0, 0.25), (5.0, 0.2), (10.0, 0.2),
                          (math.inf, 0.2), (0.5, 1.0)):
        assert timeout_for(speed) == pytest.approx(wall_s), speed
    for speed in (1.0, 2.0, 5.0):
        assert timeout_for(speed) * speed <= 1.0 + 1e-12  # <= 1 s of sim time
    assert timeout_for(10.0) * 10.0 > 1.0  # beyond 5x the floor is more (as the README says)


def test_failsafe_parameter_defaults():
    store = ParamStore()
    for name, value in (("COM_GCS_TIMEOUT", 5.0), ("COM_POS_LOSS_T", 0.5),
                        ("COM_POS_CUT_T", 5.0), ("NAV_GCS_ACT", 3), ("COM_DISARM_LAND", 1.0),
                        ("COM_DISARM_PRFLT", 0.0), ("FD_FAIL_R", 60), ("FD_FAIL_P", 60),
                        ("FD_FAIL_R_TTRI", 0.3), ("FD_FAIL_P_TTRI", 0.3),
                        ("MPC_LAND_SPEED", 0.3)):
        assert store.get(name) == pytest.approx(value), name
    # the attitude limits are PX4's range, 60 to 180 deg: never a limit a normal flight passes
    for name in ("FD_FAIL_R", "FD_FAIL_P"):
        for value, taken in ((10, False), (59, False), (60, True), (180, True), (181, False),
                             (0, False)):
            ok, why = store.set(name, value)
            assert ok == taken, (name, value, why)
        store.set(name, 60)


def _offboard_commander() -> Commander:
    c = Commander()
    c.params.fence_radius_m = c.params.fence_alt_m = 1000.0  # only the magnitude limits here
    c.update(0.0, 0.004, np.zeros(cl.N_EST), True)
    return c


@pytest.mark.parametrize("field, limit", [("vel_enu_m_s", 20.0), ("acc_enu_m_s2", 50.0)])
def test_offboard_magnitude_limits_at_their_boundary(field, limit):
    # "velocity <= 20 m/s, acceleration <= 50 m/s^2": just inside is taken, just outside not
    for value, taken in ((0.99 * limit, True), (1.01 * limit, False)):
        c = _offboard_commander()
        kwargs = {field: (value, 0.0, 0.0)}
        if field == "acc_enu_m_s2":  # an acceleration alone is no setpoint
            kwargs["vel_enu_m_s"] = (0.0, 0.0, 0.0)
        outcome, why = c.offboard_setpoint(**kwargs)
        assert (outcome == SP_HELD) == taken and (outcome == SP_REFUSED) == (not taken), \
            (value, outcome, why)


def test_offboard_yaw_limit_at_its_boundary():
    for yaw, taken in ((3.99 * math.pi, True), (4.01 * math.pi, False)):
        c = _offboard_commander()
        outcome, why = c.offboard_setpoint(pos_enu_m=(0.0, 0.0, 1.0), yaw_rad=yaw)
        assert (outcome == SP_HELD) == taken, (yaw, outcome, why)


def test_truth_log_rate_and_default_limit():
    # "grows by 84 kB per second of sim time (250 Hz); --truth-log-max-mb (default 512,
    # about 1.7 h of sim time)"
    per_s = truthlog.ROW_BYTES * 250
    assert per_s == pytest.approx(84_000, rel=0.01)
    assert sitl_parser().get_default("truth_log_max_mb") == truthlog.DEFAULT_MAX_MB == 512.0
    assert 512e6 / per_s / 3600 == pytest.approx(1.7, abs=0.05)


def test_campaign_flight_timeout_and_batch_defaults():
    from qball_experiments.campaign.cli import build_parser

    args = build_parser().parse_args(["run"])
    assert args.flight_timeout == 120.0 and args.batch == 0
