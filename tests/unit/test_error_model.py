"""Every kernel and helper of the project divides by zero as numpy does (inf / NaN, then the
flight's own non-finite checks stop it), not as numba's default, which raises
ZeroDivisionError from inside a kernel and ended the simulator or the autopilot process on
extreme but valid-looking inputs (found by review: a 1e-9 m rope, a 1000 m/s^2 accelerometer
noise)."""
from __future__ import annotations

import importlib
import pkgutil

import pytest
from numba.core.registry import CPUDispatcher

from qball_common.jit_inner import ERROR_MODEL

PACKAGES = ("sitl", "autopilot", "qball_common", "qball_flights")


def _dispatchers():
    found = {}
    for pkg_name in PACKAGES:
        pkg = importlib.import_module(pkg_name)
        for info in pkgutil.walk_packages(pkg.__path__, pkg_name + "."):
            if info.name.endswith(("__main__", ".cli")):
                continue
            mod = importlib.import_module(info.name)
            for name, obj in vars(mod).items():
                if isinstance(obj, CPUDispatcher) and obj.py_func.__module__ == info.name:
                    found[f"{info.name}.{name}"] = obj
    return found


def test_every_kernel_and_helper_uses_the_numpy_error_model():
    found = _dispatchers()
    assert len(found) >= 40, sorted(found)  # the kernels and the helpers, not a stub
    wrong = {k: d.targetoptions.get("error_model") for k, d in found.items()
             if d.targetoptions.get("error_model") != ERROR_MODEL}
    assert ERROR_MODEL == "numpy" and not wrong, wrong


@pytest.mark.parametrize("overrides, when", [
    ({"payload": {"rope_length_m": 1e-9}}, "the state became non-finite"),
    ({"sensors": {"accel_noise_m_s2": 1e3}}, "non-finite motor command"),
])
def test_a_flight_that_divides_by_zero_diverges_instead_of_raising(overrides, when):
    from qball_flights.inprocess import fly_paper

    flight = fly_paper("rbf", "weak", 0, duration_s=3.0, sim_overrides=overrides)
    assert flight.metrics["diverged"] is True or flight.metrics["diverged"] == 1
    assert flight.log.error is not None and when in flight.log.error, flight.log.error
