"""Kernel-internal numba functions: compiled without the entry points Python would need.

numba compiles every ``@njit`` function with two entry points besides its native code: a CPython
wrapper (unboxes the Python arguments, boxes the result: what a call from Python runs) and a C
wrapper (for ``cfunc``-style calls). It lowers them in Python, then LLVM optimises and
generates machine code for them, for every signature, although a helper that only other
kernels call never runs them: a kernel calls a helper's native function directly. The
simulator's and the flight stack's kernels are built from dozens of such helpers (the contact
solver, the wind, the estimator's history, the control laws), so a first run spent a large
share of its compile on wrappers nothing calls.

:func:`inner_njit` is ``njit`` for such a helper: the same code, compiled (and cached) without
the two wrappers. Calling it from Python still works and gives the same result: the first call
compiles an uncached twin of it with the wrappers (the plain ``njit`` of the same function, in
this process only), and every Python call goes to that twin. That is meant for tests and
interactive use; :data:`python_calls` counts those calls by function, so that a test can check
that a process's hot path calls no helper from Python (each twin is a compile on every start).

The twin is not cached because numba's cache index keys an overload by its signature only, not
by these options: a cached twin and a cached helper of the same function would overwrite each
other's entry, and a helper loaded for a Python call would have no entry point to call.
"""
from __future__ import annotations

import inspect
import threading
from collections import Counter

from numba import config, njit
from numba.core import extending, typeinfer
from numba.core.registry import CPUDispatcher

__all__ = ["inner_njit", "InnerDispatcher", "python_calls", "describe_python_calls"]

#: options of a helper beside its own: no CPython and no C entry point
NO_ENTRY_POINTS = {"no_cpython_wrapper": True, "no_cfunc_wrapper": True}
#: calls from Python of each helper in this process, by qualified name (each went to its twin)
python_calls: Counter[str] = Counter()
_twin_lock = threading.Lock()


class InnerDispatcher(CPUDispatcher):
    """The dispatcher of an :func:`inner_njit` helper: kernels type and call it as any numba
    function; a call from Python goes to its twin (see the module's notes)."""

    _qball_twin = None

    def __call__(self, *args, **kwargs):
        twin = self._qball_twin
        if twin is None:
            with _twin_lock:
                twin = self._qball_twin
                if twin is None:
                    options = {k: v for k, v in self.targetoptions.items()
                               if k not in NO_ENTRY_POINTS and k != "nopython"}
                    twin = njit(**options)(self.py_func)
                    self._qball_twin = twin
        python_calls[self.py_func.__qualname__] += 1
        return twin(*args, **kwargs)


def inner_njit(*sigs, cache: bool = False, **options):
    """``@inner_njit(cache=True)`` or ``@inner_njit(SIG, cache=True)``: ``numba.njit`` for a
    helper that only kernels call (the same options; see the module's notes)."""
    if len(sigs) == 1 and inspect.isfunction(sigs[0]) and not options and not cache:
        return inner_njit()(sigs[0])  # bare @inner_njit
    if any(key in options for key in NO_ENTRY_POINTS):
        raise TypeError("inner_njit sets no_cpython_wrapper and no_cfunc_wrapper itself")

    def wrap(func):
        if config.DISABLE_JIT:
            return func
        if extending.is_jitted(func):
            raise TypeError(f"inner_njit on an already jitted function {func}")
        targetoptions = {"nopython": True, "boundscheck": None, **options, **NO_ENTRY_POINTS}
        disp = InnerDispatcher(py_func=func, locals={}, targetoptions=targetoptions)
        if cache:
            disp.enable_caching()
        if sigs:
            with typeinfer.register_dispatcher(disp):
                for sig in sigs:
                    disp.compile(sig)
                disp.disable_compile()
        return disp

    return wrap


def describe_python_calls() -> str | None:
    """One line naming the helpers this process called from Python and how often (None: none
    did), for the end-of-run log of a process whose hot path should call none of them."""
    if not python_calls:
        return None
    calls = ", ".join(f"{name} x{n}" for name, n in sorted(python_calls.items()))
    return (f"kernel helpers called from Python (each compiled once more, uncached, in this "
            f"process): {calls}")
