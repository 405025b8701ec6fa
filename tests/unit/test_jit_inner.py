"""qball_common.jit_inner: kernel helpers compiled without the entry points Python needs."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from numba import float64, njit

from qball_common import jit_inner
from qball_common.jit_inner import InnerDispatcher, inner_njit

ROOT = Path(__file__).resolve().parents[2]


@inner_njit
def _scaled_sum(a, k):
    s = 0.0
    for i in range(a.shape[0]):
        s += k * a[i]
    return s


@njit
def _kernel(a):
    return _scaled_sum(a, 2.0) + 1.0


@inner_njit(float64(float64, float64))
def _declared(x, y):
    return x * y - 1.0


@njit
def _calls_declared(x):
    # a literal argument: converted to the declared float64, not a new specialisation
    return _declared(x, 2) + _declared(1.0, x)


def test_a_kernel_calls_a_helper_and_the_helper_has_no_python_entry_point():
    a = np.arange(5.0)
    assert _kernel(a) == 21.0
    assert isinstance(_scaled_sum, InnerDispatcher)
    (sig,) = _scaled_sum.signatures
    cres = _scaled_sum.overloads[sig]
    ir = cres.library.get_llvm_str()
    # its native function is there, the CPython and C wrappers are not
    assert cres.fndesc.llvm_func_name in ir
    assert cres.fndesc.llvm_cpython_wrapper_name not in ir
    assert cres.fndesc.llvm_cfunc_wrapper_name not in ir
    # the caller is an ordinary kernel: it has its wrapper
    kres = _kernel.overloads[_kernel.signatures[0]]
    assert kres.fndesc.llvm_cpython_wrapper_name in kres.library.get_llvm_str()


def test_a_call_from_python_runs_the_twin_and_is_counted():
    a = np.arange(4.0)
    before = jit_inner.python_calls["_scaled_sum"]
    assert _scaled_sum(a, 3.0) == 18.0
    assert _scaled_sum(a, k=0.5) == 3.0
    assert jit_inner.python_calls["_scaled_sum"] == before + 2
    assert "_scaled_sum x" in jit_inner.describe_python_calls()
    # a helper with a signature given: the same from Python (its twin) and from a kernel
    assert _declared(3.0, 2.0) == 5.0


def test_a_declared_signature_is_compiled_when_a_kernel_first_calls_it_and_only_it():
    # not at import: a helper is not cached, so compiling at import would cost every start
    fresh = inner_njit(float64(float64, float64))(lambda x, y: x * y - 1.0)
    assert fresh.signatures == []
    assert _calls_declared(3.0) == 5.0 + 2.0
    assert _declared.signatures == [(float64, float64)]


def test_a_helper_has_no_machine_code_and_no_cache_its_callers_carry_it():
    a = np.arange(3.0)
    assert _kernel(a) == 7.0
    lib = _scaled_sum.overloads[_scaled_sum.signatures[0]].library
    assert isinstance(lib, jit_inner.KernelOnlyLibrary)
    # nothing of the helper is in the JIT engine: it was never code-generated on its own
    name = _scaled_sum.overloads[_scaled_sum.signatures[0]].fndesc.llvm_func_name
    assert not lib._codegen._engine.is_symbol_defined(name)
    assert lib.get_pointer_to_function(name) == 0
    # ... while the kernel that calls it has its own copy linked in
    kres = _kernel.overloads[_kernel.signatures[0]]
    assert name in kres.library.get_llvm_str()
    assert _scaled_sum._cache.__class__.__name__ == "NullCache"
    with pytest.raises(TypeError, match="not cached"):
        inner_njit(cache=True)


def test_options_it_sets_itself_are_refused():
    with pytest.raises(TypeError, match="no_cpython_wrapper"):
        inner_njit(no_cpython_wrapper=False)
    with pytest.raises(TypeError, match="already jitted"):
        inner_njit()(_kernel)


_HOT_PATHS = r"""
import numpy as np
from qball_common import jit_inner
from autopilot.control import layout as cl
from autopilot.core import FlightCore
from autopilot.estimator import I_MOC_QUAT, N_INPUT
from sitl.params import SimConfig
from sitl.simulation import Simulator
from autopilot import warmup as ap_warmup
from sitl import warmup as sitl_warmup

sitl_warmup.compile_all()
ap_warmup.core()
ap_warmup.codec()
sim = Simulator(SimConfig())
u = np.full(4, 0.5)
for _ in range(3):
    sim.step_and_read(u, 4)
sim.step(u, 4)
sim.read_sensor_array()
sim.reset()
sensors = np.zeros(N_INPUT)
sensors[I_MOC_QUAT] = 1.0
core = FlightCore()
for armed in (False, True, True):
    core.step(sensors, np.zeros(cl.N_REF), armed)
print("CALLS", jit_inner.describe_python_calls())
"""


def test_the_processes_hot_paths_call_no_helper_from_python():
    # the warm-ups of both processes, the simulator's steps and the flight core's steps: a helper
    # called from Python there would compile once more, uncached, on every start (on the test
    # session's cache, which its start compiled)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-c", _HOT_PATHS], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "CALLS None" in r.stdout, r.stdout


_MODULE = r"""
from numba import njit
from qball_common.jit_inner import inner_njit


@inner_njit
def h_print(x):
    print("printed", x)  # the Python API: reads the helper's execution environment
    return x + 1.0


@njit(cache=True)
def k_print(x):
    return h_print(x)


@inner_njit
def is_even(n):
    if n == 0:
        return 1
    return is_odd(n - 1)


@inner_njit
def is_odd(n):
    if n == 0:
        return 0
    return is_even(n - 1)


@njit  # (not cached: numba itself cannot load mutually recursive code from its cache)
def k_parity(n):
    return is_even(n) * 10 + is_odd(n)
"""


def test_helpers_that_need_their_environment_or_recurse_mutually_run_compiled_and_cached(
        tmp_path):
    """A helper that uses the Python API (print) needs its execution environment, which numba
    sets through the JIT engine: through a cached kernel, in a fresh process, on an empty cache
    and then on the cache it left. Helpers that call each other are resolved through the
    engine too (found by review: 'missing Environment' and 'unresolved symbol', both on a
    first run only). Both runs are in one test: the second needs the first's cache, and test
    workers do not share their temporary folders."""
    (tmp_path / "helpers_env_mod.py").write_text(_MODULE)
    env = dict(os.environ, PYTHONPATH=f"{tmp_path}{os.pathsep}{ROOT}",
               NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    code = ("import helpers_env_mod as m; print(m.k_print(1.5)); print(m.k_parity(5), "
            "m.k_parity(6)); print('compiled', sum(m.k_print.stats.cache_misses.values()))")
    for run, compiled in (("empty cache", 1), ("warm cache", 0)):
        r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, run + ": " + r.stdout + r.stderr
        lines = r.stdout.splitlines()
        assert lines[:3] == ["printed 1.5", "2.5", "1 10"], run + ": " + r.stdout
        assert lines[3] == f"compiled {compiled}", run + ": " + r.stdout


def test_declared_signatures_compiled_from_two_threads_at_once():
    """A thread that asks for the declared signatures while another compiles a kernel that
    calls the helper (holding numba's compiler lock) waits for it and finds them compiled
    (found by review: it raised 'compilation disabled')."""
    import threading
    import time

    from numba.core.compiler_lock import global_compiler_lock

    helper = inner_njit(float64(float64))(lambda x: x + 1.0)
    kernel = njit(lambda x: helper(x))
    errors = []

    def other():
        try:
            helper.compile_declared()
        except Exception as exc:  # noqa: BLE001 - the test reports whatever it was
            errors.append(repr(exc))

    with global_compiler_lock:  # this thread is in a compile, as a kernel being typed is
        t = threading.Thread(target=other)
        t.start()
        time.sleep(0.3)  # the other thread is now waiting for the lock
        assert kernel(1.0) == 2.0
    t.join(timeout=60)
    assert not t.is_alive() and errors == []
    assert helper.signatures == [(float64,)]
