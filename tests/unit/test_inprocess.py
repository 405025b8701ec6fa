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


@pytest.mark.parametrize("physics_steps", [9000, 8188 + 4 * 8192])
@pytest.mark.parametrize("with_buffers", [False, True])
def test_a_compiled_run_continues_the_simulators_random_streams(physics_steps, with_buffers):
    """Given two simulators of the same seed, one stepped through begin/end_compiled_run with
    the simulator's kernels (in reused stream buffers or not; a run that crosses noise blocks,
    and one that uses every row it drew), the other by step_and_read alone,
    when both then fly on by step_and_read (after the buffers are overwritten),
    then every state and sensor frame is identical: the run took the streams where the
    Python path would have, and the simulator keeps nothing of the buffers."""
    from sitl.dynamics import advance_and_sense
    from sitl.simulation import Simulator, StreamBuffers, hover_command
    from qball_flights.inprocess import paper_config

    cfg = paper_config("strong", 5, initial={"position_enu_m": [0.0, 0.0, 1.0],
                                             "payload": "hanging"})
    a, b = Simulator(cfg), Simulator(cfg)
    u = np.full(4, hover_command(cfg))
    a.step(u, 4)  # start the run inside a block (8188 rows left in it)
    b.step(u, 4)
    buffers = StreamBuffers() if with_buffers else None
    n_reads = physics_steps // 4
    arrays, sidx = a.begin_compiled_run(physics_steps, n_reads, buffers)
    nidx = 0
    for _ in range(n_reads):
        nidx, sidx, status = advance_and_sense(
            arrays.X, arrays.P, arrays.W, arrays.TD, arrays.noise, nidx, u, 4, arrays.aux,
            arrays.MB, arrays.scratch, arrays.S, arrays.SS, arrays.snoise, sidx, arrays.sens)
        assert status == 0
        sens_b = b.step_and_read(u, 4)
        assert np.array_equal(arrays.sens, sens_b)
    a.end_compiled_run(nidx, sidx)
    if with_buffers:  # the arrays of the run are the buffers
        arrays.noise[:] = np.nan
        arrays.snoise[:] = np.nan
    for _ in range(2500):
        assert np.array_equal(a.step_and_read(u, 4), b.step_and_read(u, 4))
    assert np.array_equal(a.X, b.X)
