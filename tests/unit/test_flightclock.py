"""The simulator's flight clock (sitl.flightclock, through sitl.simcontrol.SimControl): arming,
flight time, the wind onset and gusts placed in flight time or from now, and the clock hold."""
from __future__ import annotations

import math

import numpy as np
import pytest

from sitl import layout as ly
from sitl.simcontrol import GUST_FLIGHT_TIME, GUST_FROM_NOW, SimControl
from sitl.flightclock import CALM_UNTIL_S
from sitl.simulation import Simulator


def _sim(onset_s: float = 1.0) -> Simulator:
    return Simulator(Simulator().cfg.replace(wind={"mean_speed_m_s": 5.0, "onset_s": onset_s,
                                                    "turbulence": False, "ramp_s": 0.1}))


def _run(ctl: SimControl, seconds: float, armed: bool) -> None:
    """Step like the bridge: the armed flag of each answer, then one 4 ms HIL step."""
    sim = ctl.sim
    for _ in range(int(round(seconds / 0.004))):
        ctl.clock.set_armed(armed, sim.t_s)
        sim.step(np.zeros(4), 4)


def _airspeed(sim: Simulator) -> float:
    return float(np.linalg.norm(sim.aux[ly.A_WIND:ly.A_WIND + 3]))


def test_the_mean_wind_waits_for_the_arming_and_starts_at_its_flight_time():
    # Given the configured onset 1 s, a vehicle that waits 3 s on the ground disarmed
    ctl = SimControl(_sim(onset_s=1.0))
    assert ctl.get("SIM_WIND_T0") == 1.0
    _run(ctl, 3.0, armed=False)
    # Then the air is calm however long it waits, and the onset is not placed yet
    assert _airspeed(ctl.sim) == 0.0
    assert ctl.clock.wind_onset_sim_s() is None
    assert ctl.sim.wind_settings["onset_s"] == CALM_UNTIL_S
    # When it arms at t = 3 s, the wind starts at flight time 1 s = sim time 4 s
    _run(ctl, 0.996, armed=True)
    assert ctl.clock.t_arm_s == pytest.approx(3.0)
    assert ctl.clock.wind_onset_sim_s() == pytest.approx(4.0)
    assert _airspeed(ctl.sim) == 0.0
    _run(ctl, 0.3, armed=True)  # past the 0.1 s ramp
    assert _airspeed(ctl.sim) == pytest.approx(5.0, rel=0.15)
    assert ctl.clock.flight_time_s() == pytest.approx(1.296, abs=1e-9)


def test_an_onset_set_while_armed_counts_from_that_flight_s_arming():
    ctl = SimControl(_sim(onset_s=100.0))
    _run(ctl, 0.5, armed=False)
    _run(ctl, 1.0, armed=True)  # armed at 0.5 s, now flight time 1 s
    ok, why = ctl.set("SIM_WIND_T0", 2.0)
    assert ok, why
    assert ctl.clock.wind_onset_sim_s() == pytest.approx(2.5)
    # set while disarmed again: it waits for the next arming
    _run(ctl, 0.1, armed=False)
    assert ctl.set("SIM_WIND_T0", 0.5)[0]
    assert ctl.clock.wind_onset_sim_s() is None
    t_rearm = ctl.sim.t_s
    _run(ctl, 0.1, armed=True)
    assert ctl.clock.wind_onset_sim_s() == pytest.approx(t_rearm + 0.5)
    assert ctl.clock.flights == 2


def test_a_gust_at_a_flight_time_waits_for_the_arming_and_one_in_the_past_is_refused():
    ctl = SimControl(_sim(onset_s=100.0))
    # a gust at flight time 0.4 s, given before the arming, is pending
    assert ctl.gust(3.0, 90.0, 0.1, 0.1, 0.4, GUST_FLIGHT_TIME) is None
    assert len(ctl.clock.pending_gusts) == 1
    _run(ctl, 1.0, armed=False)
    assert _airspeed(ctl.sim) == 0.0
    _run(ctl, 0.2, armed=True)  # armed at t = 1.0: the gust starts at 1.4 s
    assert not ctl.clock.pending_gusts
    _run(ctl, 0.3, armed=True)  # t = 1.5: the 1-cos has risen for 0.1 s to its peak
    assert _airspeed(ctl.sim) == pytest.approx(3.0, abs=0.05)
    # a flight time the flight has passed is refused, with the reason
    with pytest.raises(ValueError, match="in the past"):
        ctl.gust(3.0, 90.0, 0.1, 0.1, 0.1, GUST_FLIGHT_TIME)
    # from now: placed at once in sim time
    start = ctl.gust(2.0, 0.0, 0.1, 0.0, 0.25, GUST_FROM_NOW)
    assert start == pytest.approx(ctl.sim.t_s + 0.25)
    with pytest.raises(ValueError, match="time reference"):
        ctl.gust(2.0, 0.0, 0.1, 0.0, 0.25, 7)
    with pytest.raises(ValueError, match="finite"):
        ctl.gust(2.0, 0.0, 0.1, 0.0, math.nan, GUST_FLIGHT_TIME)


def test_the_clock_holds_at_a_sim_time_and_on_disarm_and_is_released_by_parameter():
    ctl = SimControl(_sim())
    clock = ctl.clock
    assert ctl.get("SIM_HOLD") == 0.0 and ctl.get("SIM_HOLD_AT") == -1.0
    assert ctl.set("SIM_HOLD_AT", 0.2)[0]
    assert not clock.hold_due(0.196)
    assert clock.hold_due(0.2) and ctl.get("SIM_HOLD") == 1.0
    assert ctl.get("SIM_HOLD_AT") == -1.0  # consumed: a release does not hold again
    assert ctl.set("SIM_HOLD", 0.0)[0]
    assert not clock.hold_due(0.3)
    # hold on disarm: only after a flight
    assert ctl.set("SIM_HOLD_DISARM", 1.0)[0]
    clock.set_armed(False, 0.3)
    assert not clock.held
    clock.set_armed(True, 0.4)
    clock.set_armed(False, 5.0)
    assert clock.held and ctl.get("SIM_HOLD") == 1.0
    # bad values are refused with a reason, nothing changes
    for name, value in (("SIM_HOLD", 0.5), ("SIM_HOLD_AT", -0.5), ("SIM_HOLD_DISARM", 2.0),
                        ("SIM_WIND_T0", -1.0), ("SIM_HOLD_AT", math.inf)):
        ok, why = ctl.set(name, value)
        assert not ok and name in why
    assert clock.held


def test_a_gust_later_than_the_latest_time_is_refused():
    # the bound the ground station checks too (qball-gcs wind gust --at, GUST_TIME_MAX_S)
    from qball_common.wind import GUST_TIME_MAX_S

    ctl = SimControl(_sim())
    for reference in (GUST_FROM_NOW, GUST_FLIGHT_TIME):
        with pytest.raises(ValueError, match=r"gust time must be a finite number in \[0, 1e\+06\] s"):
            ctl.gust(3.0, 90.0, 0.5, 1.0, GUST_TIME_MAX_S * 1.000001, reference)
        ctl.gust(3.0, 90.0, 0.5, 1.0, GUST_TIME_MAX_S, reference)  # the latest is taken


@pytest.mark.parametrize(("rise_s", "hold_s", "ok"), [
    (0.01, 0.0, True), (60.0, 600.0, True),  # the SIM_GUST_RISE / SIM_GUST_HOLD limits
    (0.005, 1.0, False), (60.5, 1.0, False), (0.5, 600.5, False), (0.5, -0.1, False),
    (1e9, 1.0, False)])
def test_every_way_to_place_a_gust_takes_the_sim_gust_parameter_ranges(rise_s, hold_s, ok):
    """The gust command (now and at a flight time, also while it waits for the arming), the
    simulator's API and the configuration take a gust's rise and hold in the ranges of the
    SIM_GUST_RISE / SIM_GUST_HOLD parameters (they took any positive rise and hold: found by
    review)."""
    from sitl.params import ConfigError, build_section, GustParams
    from sitl.simparams import SIM_PARAMS
    bounds = {p.name: (p.min, p.max) for p in SIM_PARAMS}
    assert ok == (bounds["SIM_GUST_RISE"][0] <= rise_s <= bounds["SIM_GUST_RISE"][1]
                  and bounds["SIM_GUST_HOLD"][0] <= hold_s <= bounds["SIM_GUST_HOLD"][1])
    sim = _sim()
    ctl = SimControl(sim)
    shape = dict(peak_m_s=3.0, direction_to_deg=90.0, rise_s=rise_s, hold_s=hold_s)
    ways = [lambda: ctl.gust(3.0, 90.0, rise_s, hold_s, 1.0, GUST_FROM_NOW),
            lambda: ctl.gust(3.0, 90.0, rise_s, hold_s, 5.0, GUST_FLIGHT_TIME),  # disarmed
            lambda: ctl.clock.gust_at_flight_time(5.0, **shape),
            lambda: sim.trigger_gust(**shape, start_s=1.0),
            lambda: build_section(GustParams, dict(shape, start_s=1.0), "gusts[0].")]
    for place in ways:
        if ok:
            place()
        else:
            with pytest.raises((ValueError, ConfigError), match="rise_s|hold_s"):
                place()
