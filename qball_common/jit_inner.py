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

**No machine code of its own.** numba finalizes every compiled function's code library on its
own: it links in the IR of the functions it calls, optimises the whole module, and has LLVM
generate its machine code (and keeps that object code for the cache). A kernel that calls a
helper links the helper's optimised IR into its own module, which is optimised and
code-generated again, so the helper's own machine code is never run: nothing calls it (it has
no entry point), and a kernel runs its linked copy. A helper's library
(:class:`KernelOnlyLibrary`) is therefore finalized without machine code: it is linked and
optimised as numba does, then handed to its callers as IR (only its execution environments,
one pointer each, go into the JIT engine, where numba sets them). Its IR is what it was before,
so its callers' code is the same. Without object code there is nothing to cache, so helpers are
not cached: a kernel loaded from the cache carries its helpers' code in its own, and a helper
is compiled (typed, lowered, optimised: no machine code) only when a kernel that calls it is.
"""
from __future__ import annotations

import inspect
import threading
from collections import Counter

import llvmlite.binding as ll
from llvmlite import ir as llvmir
from numba import config, njit
from numba.core import cgutils, compiler, extending, typeinfer
from numba.core.codegen import JITCodeLibrary, RuntimeLinker
from numba.core.compiler_lock import global_compiler_lock
from numba.core.registry import CPUDispatcher

__all__ = ["inner_njit", "InnerDispatcher", "KernelOnlyLibrary", "KernelOnlyCompiler",
           "python_calls", "describe_python_calls", "ERROR_MODEL"]

#: options of a helper beside its own: no CPython and no C entry point
NO_ENTRY_POINTS = {"no_cpython_wrapper": True, "no_cfunc_wrapper": True}
#: numba's error model of every kernel and helper of the project: a float division by zero
#: gives inf or NaN, as in Python's numpy arithmetic and in the kernels' pure-Python twins,
#: and the kernels' own checks stop the flight at the first non-finite state or command
#: ("the state became non-finite"); numba's default ("python") raises ZeroDivisionError
#: from inside a kernel instead, which ended the simulator or the autopilot process on
#: extreme inputs (a 1e-9 m rope, a 1000 m/s^2 accelerometer noise). Flights that divide by
#: no zero are the same either way (and compile a little less code: no check per division).
ERROR_MODEL = "numpy"
#: calls from Python of each helper in this process, by qualified name (each went to its twin)
python_calls: Counter[str] = Counter()
_twin_lock = threading.Lock()
#: the name prefix of numba's execution-environment globals (``NumbaEnv`` mangled)
_ENV_PREFIX = "_ZN08NumbaEnv"


class KernelOnlyLibrary(JITCodeLibrary):
    """The code library of an :func:`inner_njit` helper: finalized as numba does (the callees'
    IR linked in, the module optimised and verified), but only its execution environments go
    into the JIT engine, so LLVM generates no machine code for its functions; its callers link
    its IR (see the module's notes).

    The environments: a function that uses the Python API (``print``, an object-mode block)
    reads its environment pointer, which numba sets through the engine's symbol of it, and a
    kernel's linked copy of the helper resolves to that symbol. So each helper's environment
    globals (a pointer each) are defined in the engine by a module of their own. A helper whose
    module still has unresolved symbols (mutual recursion, which numba resolves through the
    engine) is finalized as numba does, machine code and all."""

    def _finalize_final_module(self):
        module = self._final_module
        if any(gv.name.startswith(RuntimeLinker.PREFIX) for gv in module.global_variables):
            return super()._finalize_final_module()
        self._finalize_dynamic_globals()
        self._verify_declare_only_symbols()
        engine = self._codegen._engine
        envs = [gv.name for gv in module.global_variables
                if gv.name.startswith(_ENV_PREFIX) and not gv.is_declaration
                and not engine.is_symbol_defined(gv.name)]
        if envs:
            env_module = self._codegen._create_empty_module(f"{self.name}.environments")
            for name in envs:
                gv = llvmir.GlobalVariable(env_module, cgutils.voidptr_t, name=name)
                gv.linkage = "common"
                gv.initializer = cgutils.get_null_value(gv.type.pointee)
            self._codegen._add_module(ll.parse_assembly(str(env_module)))
            engine.finalize_object()
        self._finalized = True


class KernelOnlyCompiler(compiler.Compiler):
    """numba's compiler pipeline, with a :class:`KernelOnlyLibrary` for the function (unless the
    caller gave it a library: a function compiled into another's library is the caller's)."""

    def compile_extra(self, func):
        if self.state.library is None:
            codegen = self.state.targetctx.codegen()
            self.state.library = KernelOnlyLibrary(codegen, func.__qualname__)
            self.state.library.enable_object_caching()
        return super().compile_extra(func)


class InnerDispatcher(CPUDispatcher):
    """The dispatcher of an :func:`inner_njit` helper: kernels type and call it as any numba
    function; a call from Python goes to its twin (see the module's notes)."""

    _qball_twin = None
    #: the signatures given to :func:`inner_njit`, compiled when a kernel first types a call of
    #: the helper (not at import: a helper is not cached, and its callers may all be)
    _qball_sigs = ()

    def __init__(self, *args, declared_sigs=(), **kwargs):
        super().__init__(*args, **kwargs)
        self._qball_sigs = tuple(declared_sigs)

    def compile_declared(self) -> None:
        """Compile the signatures given to :func:`inner_njit` now, and no other afterwards
        (what the first kernel that calls the helper does; nothing without signatures)."""
        if self._qball_sigs:
            with global_compiler_lock, typeinfer.register_dispatcher(self):
                sigs = self._qball_sigs  # (again under the lock: another thread may have)
                for sig in sigs:
                    self.compile(sig)
                if sigs:
                    self._qball_sigs = ()
                    self.disable_compile()

    def get_call_template(self, args, kws):
        self.compile_declared()
        return super().get_call_template(args, kws)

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


def inner_njit(*sigs, **options):
    """``@inner_njit`` or ``@inner_njit(SIG)``: ``numba.njit`` for a helper that only kernels
    call (the same options but ``cache``: a helper is not cached, its callers' code carries it;
    see the module's notes)."""
    if len(sigs) == 1 and inspect.isfunction(sigs[0]) and not options:
        return inner_njit()(sigs[0])  # bare @inner_njit
    if any(key in options for key in NO_ENTRY_POINTS):
        raise TypeError("inner_njit sets no_cpython_wrapper and no_cfunc_wrapper itself")
    if "cache" in options:
        raise TypeError("inner_njit helpers are not cached (their callers' cached code carries "
                        "them): no cache option")

    def wrap(func):
        if config.DISABLE_JIT:
            return func
        if extending.is_jitted(func):
            raise TypeError(f"inner_njit on an already jitted function {func}")
        targetoptions = {"nopython": True, "boundscheck": None, "error_model": ERROR_MODEL,
                         **options, **NO_ENTRY_POINTS}
        # with signatures: one compile each for these only (a literal argument makes no new
        # specialisation), done when a kernel first calls the helper
        return InnerDispatcher(py_func=func, locals={}, targetoptions=targetoptions,
                               pipeline_class=KernelOnlyCompiler, declared_sigs=sigs)

    return wrap


def describe_python_calls() -> str | None:
    """One line naming the helpers this process called from Python and how often (None: none
    did), for the end-of-run log of a process whose hot path should call none of them."""
    if not python_calls:
        return None
    calls = ", ".join(f"{name} x{n}" for name, n in sorted(python_calls.items()))
    return (f"kernel helpers called from Python (each compiled once more, uncached, in this "
            f"process): {calls}")
