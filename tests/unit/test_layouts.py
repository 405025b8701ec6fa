"""The flat-array layouts of every kernel: generated from one table each, without overlaps or
undeclared gaps, with exact sizes, distinct prefixes, and arrays allocated at those sizes."""
import numpy as np
import pytest

from qball_common import layouts
from qball_common.layouts import Field, Layout, LayoutError, reserved

# importing the owners builds (and registers) every table
import qball_common.truth_layout as tl
import sitl.layout as sl
import autopilot.layout as al
import autopilot.control.layout as cl
from autopilot.control.params import GAINS, Gains

OWNERS = {tl: ("STATE", "AUX"),
          sl: ("PARAMS", "NOISE", "MOCAP_ROW", "GUST", "WIND", "TURB", "SENSORS",
               "SENSOR_PARAMS", "SENSOR_STATE", "SENSOR_NOISE", "FRAME_FLOATS", "FRAME_INTS"),
          al: ("INPUT", "HIST_ROW", "ESTATE", "QGAINS", "LINK_INTS", "LINK_FLOATS"),
          cl: ("ESTIMATE", "REFERENCE", "DIAG", "CSTATE")}
ALL = [getattr(m, n) for m, names in OWNERS.items() for n in names] + [GAINS]


def test_every_kernel_layout_is_registered_once():
    registered = [t for t in layouts.REGISTRY if t.register]
    for t in ALL:
        assert sum(r is t for r in registered) == 1, t.array
    assert len({id(t) for t in registered}) == len(ALL)


@pytest.mark.parametrize("table", ALL, ids=lambda t: t.array)
def test_fields_tile_the_array_exactly(table):
    covered = np.zeros(table.size, dtype=int)
    for start, end, _ in table.spans():
        covered[start:end] += 1
    assert covered.tolist() == [1] * table.size  # no overlap, no gap (declared gaps count)
    assert table.size == sum(f.size for f in table.fields)


@pytest.mark.parametrize("owner", list(OWNERS), ids=lambda m: m.__name__)
def test_generated_names_are_plain_module_ints(owner):
    for name in OWNERS[owner]:
        table = getattr(owner, name)
        for const, value in table.constants().items():
            assert type(getattr(owner, const)) is int and getattr(owner, const) == value
        assert getattr(owner, table.size_name) == table.size
        assert table.prefix in table.summary() or not table.offsets


def test_prefixes_and_size_names_are_distinct_across_layouts():
    prefixes = [t.prefix for t in ALL]
    assert len(set(prefixes)) == len(prefixes), sorted(prefixes)
    for a in prefixes:  # no prefix is the start of another one's names either
        for t in ALL:
            if t.prefix != a:
                assert not any(n.startswith(a) and n[len(a):] in
                               {f.name for f in t.fields} for n in t.offsets), (a, t.array)
    sizes = [t.size_name for t in ALL]
    assert len(set(sizes)) == len(sizes)


def test_the_known_sizes():
    assert (tl.N_STATE, tl.N_DYN, tl.N_AUX) == (24, 23, 14)
    assert (sl.N_PARAM, sl.N_NOISE, sl.MB_WIDTH, sl.N_WIND, sl.N_TURB, sl.N_SENS) == (
        27, 14, 11, 10 + 5 * 16, 70, 26)
    assert (sl.N_SPARAM, sl.N_SSTATE, sl.N_SNOISE, sl.N_FF, sl.N_FI) == (14, 7, 19, 42, 24)
    assert (al.N_INPUT, al.HIST_W, al.N_ESTATE, al.N_QGAIN, al.N_K, al.N_F) == (
        26, 10, 36 + 64 * 10, 7, 31, 7)  # ES_ROPE, ES_PID_*: payload identification
    assert (cl.N_EST, cl.N_REF, cl.N_DIAG, cl.N_CSTATE) == (23, 10, 27, 99)  # E_ACC, C_DOB: z observer;
    # E_ROPE, E_PAY_*, D_PAY: payload identification; C_HO*: reference hand-off; C_SWG_FADE:
    # swing fade


def test_sensor_input_mirrors_the_sensor_frame():
    assert [(f.name, f.size) for f in al.INPUT.fields] == [
        (f.name, f.size) for f in sl.SENSORS.fields]


def test_the_simulator_and_flight_core_allocate_exactly_the_layout_sizes():
    from autopilot.core import FlightCore
    from sitl.simulation import Simulator
    sim = Simulator()
    assert sim.X.shape == (tl.N_STATE,) and sim.aux.shape == (tl.N_AUX,)
    assert sim.P.shape == (sl.N_PARAM,) and sim.W.shape == (sl.N_WIND,)
    assert sim.TD.shape == (sl.N_TURB,) and sim.S.shape == (sl.N_SPARAM,)
    assert sim.SS.shape == (sl.N_SSTATE,) and sim.sensor_array.shape == (sl.N_SENS,)
    assert sim.MB.shape == (sl.MB_ROWS, sl.MB_WIDTH)
    arrays, _ = sim.begin_compiled_run(physics_steps=10, sensor_reads=3)
    assert arrays.noise.shape[1] == sl.N_NOISE and arrays.snoise.shape[1] == sl.N_SNOISE
    sim.end_compiled_run(0, 0)
    core = FlightCore()
    assert core.ES.shape == (al.N_ESTATE,) and core.Q.shape == (al.N_QGAIN,)
    assert core.C.shape == (cl.N_CSTATE,) and core.E.shape == (cl.N_EST,)
    assert core.D.shape == (cl.N_DIAG,) and core.R.shape == (cl.N_REF,)
    assert Gains().array.shape == (GAINS.size,)


def test_an_overlapping_table_is_refused():
    with pytest.raises(LayoutError, match="index 2 is in both A and B"):
        Layout("Z", "Z_", "N_Z", "synthetic", (Field("A", 3), Field("B", 2, at=2)),
               register=False)


def test_an_undeclared_gap_is_refused_and_a_declared_one_is_not():
    with pytest.raises(LayoutError, match=r"indices \[3\] belong to no field"):
        Layout("Z", "Z_", "N_Z", "synthetic", (Field("A", 3), Field("B", 2, at=4)),
               register=False)
    t = Layout("Z", "Z_", "N_Z", "synthetic", (Field("A", 3), reserved(1), Field("B", 2)),
               register=False)
    assert t.constants() == {"Z_A": 0, "Z_B": 4, "N_Z": 6}
    assert t not in layouts.REGISTRY


def test_a_duplicate_name_and_a_conflicting_export_are_refused():
    with pytest.raises(LayoutError, match="defined twice"):
        Layout("Z", "Z_", "N_Z", "synthetic", (Field("A"), Field("A")), register=False)
    t = Layout("Z", "Z_", "N_Z", "synthetic", (Field("A", 2), Field("B")), register=False)
    with pytest.raises(LayoutError, match="already"):
        t.export({"Z_B": 1})
    ns = {}
    t.export(ns)
    assert ns == {"Z_A": 0, "Z_B": 2, "N_Z": 3}
    assert t.slice("A") == slice(0, 2)


def test_a_kernel_argument_group_passed_for_another_does_not_compile():
    from numba.core.errors import TypingError

    from autopilot.core import FlightCore, core_step
    from qball_flights.inprocess import FlightLogArrays, FlightRun, _fly_kernel
    from sitl.simulation import Simulator
    sim = Simulator()
    arrays, sidx = sim.begin_compiled_run(physics_steps=4, sensor_reads=2)
    core = FlightCore()
    before = core.u.copy(), core.E.copy()
    with pytest.raises(TypingError):  # the simulator's group where the core's is expected
        core_step(arrays, sim.sensor_array, 0.004, True, True)
    logs = FlightLogArrays(np.empty(1), np.empty((1, tl.N_STATE)), np.empty((1, tl.N_AUX)),
                           np.empty((1, 4)), np.zeros((1, cl.N_DIAG)))
    run = FlightRun(1, 4, 0.004, 0.0, False, 0.4, sidx)
    with pytest.raises(TypingError):  # sim and core swapped
        _fly_kernel(core.arrays, arrays, logs, run)
    with pytest.raises(TypingError):  # logs and run swapped
        _fly_kernel(arrays, core.arrays, run, logs)
    sim.end_compiled_run(0, sidx)
    assert np.array_equal(core.u, before[0]) and np.array_equal(core.E, before[1])
    assert sim.step_count == 0
