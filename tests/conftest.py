"""Shared fixtures of the simulator tests.

The physics tests run in a "lab": no ground, no air, no wind, the vehicle at (0, 0, 5) m with
the payload hanging below it, so that only the terms a test is about act. Quantities follow
the README "Conventions" (world ENU z up, body FLU, SI units).
"""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import settings

from qball_common import jit_cache
from qball_flights.precompile import precompile
from sitl import layout as ly
from sitl.params import SimConfig
from sitl.simulation import Simulator

LAB_HEIGHT_M = 5.0


def pytest_sessionstart(session):
    """On an empty or stale kernel cache, compile the simulator's and the flight stack's kernels
    once, in parallel, before the first test (and, with ``-n``, before the workers start):
    otherwise the first stack of every worker compiles the same kernels side by side. Nothing
    to do on a warm cache."""
    if not hasattr(session.config, "workerinput"):  # the main pytest process, not a worker
        if jit_cache.announce(("sitl", "autopilot"), "tests"):  # one line on stderr, if any
            precompile()


def _shares_a_module_fixture(item) -> bool:
    """Whether the test uses a module- or class-scoped fixture of the project's tests (what
    is built once for the tests of a module: a running vehicle, a campaign's flights, every
    bad-input case run once), not one of pytest's or a plugin's (those have no base id)."""
    info = getattr(item, "_fixtureinfo", None)
    if info is None:
        return False
    for name in item.fixturenames:
        for fixturedef in info.name2fixturedefs.get(name, ()):
            if fixturedef.baseid and fixturedef.scope in ("module", "class"):
                return True
    return False


def pytest_collection_modifyitems(config, items):
    """With ``-n`` (pytest-xdist, ``--dist loadgroup``): the tests of a module that share a
    module- or class-scoped fixture run on one worker, so the fixture is built once, as in a
    run without ``-n``, instead of once on each worker; every other test goes to whichever
    worker is free. A test already in an ``xdist_group`` keeps its group."""
    for item in items:
        if item.get_closest_marker("xdist_group") is None and _shares_a_module_fixture(item):
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::", 1)[0]))


@pytest.fixture
def lab_config() -> SimConfig:
    """Ground off, air density 0 (no drag), no wind, vehicle at 5 m, payload hanging."""
    return SimConfig().replace(
        environment={"ground": False, "air_density_kg_m3": 0.0},
        wind={"mean_speed_m_s": 0.0},
        initial={"position_enu_m": [0.0, 0.0, LAB_HEIGHT_M], "payload": "hanging"},
    )


@pytest.fixture
def make_sim():
    """Factory: ``make_sim(cfg, **sections)`` -> Simulator for ``cfg.replace(**sections)``."""
    def _make(cfg: SimConfig | None = None, **sections) -> Simulator:
        cfg = SimConfig() if cfg is None else cfg
        if sections:
            cfg = cfg.replace(**sections)
        return Simulator(cfg)
    return _make


def _masses(sim: Simulator) -> tuple[float, float, float]:
    return (sim.cfg.vehicle.mass_kg, sim.cfg.payload.mass_kg, sim.cfg.environment.gravity_m_s2)


@pytest.fixture
def mechanical_energy():
    """Function ``(sim) -> J``: kinetic energy of both bodies + gravitational potential energy
    (the rotor and attitude energy are not included: the tests that use it keep the attitude
    still). A fixed vehicle contributes nothing (it is held by the test stand)."""
    def _energy(sim: Simulator) -> float:
        M, m, g = _masses(sim)
        X = sim.X
        e = 0.5 * m * float(X[ly.X_PVEL:ly.X_PVEL + 3] @ X[ly.X_PVEL:ly.X_PVEL + 3]) \
            + m * g * float(X[ly.X_PPOS + 2])
        if not sim.cfg.sim.vehicle_fixed:
            e += 0.5 * M * float(X[ly.X_VEL:ly.X_VEL + 3] @ X[ly.X_VEL:ly.X_VEL + 3]) \
                + M * g * float(X[ly.X_POS + 2])
        return e
    return _energy


@pytest.fixture
def linear_momentum():
    """Function ``(sim) -> (3,) kg m/s``: total linear momentum of vehicle + payload."""
    def _momentum(sim: Simulator) -> np.ndarray:
        M, m, _ = _masses(sim)
        X = sim.X
        return M * X[ly.X_VEL:ly.X_VEL + 3] + m * X[ly.X_PVEL:ly.X_PVEL + 3]
    return _momentum


# Property tests (hypothesis): derandomized, so every run (and CI) checks the same examples and
# a failure reproduces; no example database; no per-example deadline (a wall-clock limit that
# a loaded machine would break). Test functions set a moderate ``max_examples`` of their own.
settings.register_profile("qball", derandomize=True, database=None, deadline=None,
                          print_blob=True)
settings.load_profile("qball")
