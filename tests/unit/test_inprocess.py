"""The in-process flight: the compiled loop is the Python closed loop, bit for bit."""
import numpy as np
import pytest

from qball_flights.inprocess import fly_paper


@pytest.mark.parametrize("estimator", ["observer", "truth"])
def test_compiled_flight_equals_python_loop(estimator):
    """Given the paper's scenario in strong wind (turbulence, sensors, estimator),
    when flown by the compiled loop and by sitl.runner.run_closed_loop with the flight core,
    then every logged state, auxiliary output, motor command and diagnostic is identical."""
    a = fly_paper("rbf", "strong", 3, estimator=estimator, duration_s=20.0, compiled=True)
    b = fly_paper("rbf", "strong", 3, estimator=estimator, duration_s=20.0, compiled=False)
    assert a.log.state.shape == b.log.state.shape == (5000, a.log.state.shape[1])
    assert np.array_equal(a.log.t_s, b.log.t_s)
    assert np.array_equal(a.log.state, b.log.state)
    assert np.array_equal(a.log.aux, b.log.aux)
    assert np.array_equal(a.log.u, b.log.u)
    assert np.array_equal(a.diag, b.diag)
    assert a.metrics == b.metrics


def test_seeds_differ_and_repeat():
    """Given two flights with the same seed and one with another seed,
    then the same seed repeats exactly and another seed flies differently (turbulence)."""
    a = fly_paper("adp", "weak", 1, duration_s=20.0)
    b = fly_paper("adp", "weak", 1, duration_s=20.0)
    c = fly_paper("adp", "weak", 2, duration_s=20.0)
    assert np.array_equal(a.log.state, b.log.state)
    assert not np.array_equal(a.log.state, c.log.state)
