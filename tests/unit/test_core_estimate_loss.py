"""The flight core without a valid estimate (``autopilot.core``, ``autopilot.external_core``).

Before the first motion-capture sample, or disarmed, the motors are off. An estimate lost in
flight (no sample for 0.5 s) is dead-reckoned on the IMU and the cascade flies on it, so the
commander's motion-capture-loss failsafe can land (README "Reliability: lossy links, hostile
input, crashes", its "Failsafes"); the core still says the estimate is not valid.
"""
from __future__ import annotations

import numpy as np
import pytest

from autopilot.control import layout as cl
from autopilot.control.params import Gains
from autopilot.estimator import I_ACC, I_MOC_POS, I_MOC_QUAT, I_MOC_T, I_T, N_INPUT
from autopilot.external_core import make_flight_core

DT_S = 0.004
G_M_S2 = 9.81


def _frame(t_s: float, mocap_t_s: float, z_m: float = 1.0) -> np.ndarray:
    """A sensor frame of a vehicle hovering level at ``z_m`` (specific force g up); its newest
    motion-capture sample is from ``mocap_t_s`` (negative: none yet)."""
    S = np.zeros(N_INPUT)
    S[I_T] = t_s
    S[I_ACC + 2] = G_M_S2
    S[I_MOC_T] = mocap_t_s
    S[I_MOC_POS + 2] = z_m
    S[I_MOC_QUAT] = 1.0
    return S


def _hover_reference(z_m: float = 1.0) -> np.ndarray:
    R = np.zeros(cl.N_REF)
    R[cl.R_POS + 2] = z_m
    return R


@pytest.mark.parametrize("controller", ["rbf", "bks", "examples.controllers.pd_hover:PD"])
def test_a_lost_estimate_in_flight_is_flown_on_dead_reckoning_and_never_before_the_first(
        controller):
    core = make_flight_core(controller, Gains(), 250.0)
    R = _hover_reference()
    # no sample yet: off, armed or not
    for armed in (False, True):
        assert not core.step(_frame(0.0, -1.0), R, armed)
        assert np.all(core.u == 0.0)
    # samples: valid, the motors near hover
    t = 0.0
    for k in range(250):
        t = k * DT_S
        assert core.step(_frame(t, t), R, True)
    assert np.all(core.u > 0.2)
    # the samples stop: 0.5 s later the estimate is not valid, and the motors still run
    last = t
    states = []
    for k in range(1, 400):
        t = last + k * DT_S
        states.append((core.step(_frame(t, last), R, True), core.u.copy()))
    lost = [u for ok, u in states if not ok]
    assert lost and all(ok for ok, _ in states[:100])  # valid for 0.5 s (125 steps)
    assert all(np.all(u > 0.2) and np.all(np.isfinite(u)) for u in lost)
    # disarmed, the motors are off
    assert not core.step(_frame(t + DT_S, last), R, False)
    assert np.all(core.u == 0.0)


def test_the_estimator_starts_again_only_from_a_recent_sample():
    """After a reset (a numerical fault) during a motion-capture loss the newest sample is
    stale: the estimator does not start from it (it would call the estimate valid for 0.5 s
    more and postpone the loss failsafe's motor cut); a fresh sample starts it."""
    core = make_flight_core("rbf", Gains(), 250.0)
    R = _hover_reference()
    assert core.step(_frame(10.0, 9.4), R, True) is False  # 0.6 s old
    assert np.all(core.u == 0.0)
    assert core.step(_frame(10.004, 9.999), R, True) is True
