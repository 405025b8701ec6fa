"""Make numba's compile of the kernels faster by remembering how it typed each operation.

Where a first run's compile goes (the kernels of this project: scalar code, a few thousand
arithmetic operations, array reads and writes, comparisons): numba types every operation by
trying the templates registered for it one after the other (for ``float64 * float64``: the
NumPy ufunc rules, then the scalar ones, each failure building its error message), and it does
that again for every occurrence of the same operation, then again while it lowers the
function (it re-resolves each operation to find its implementation). About a quarter of the
compile work was this repeated resolution.

:func:`install` remembers the result: the signature a function type resolved to, for the same
function type, typing context, argument types (literal or not), keyword types, compiler flags
and target. The resolution itself is numba's (:meth:`numba.core.types.functions.BaseFunction.
get_call_type`), only not repeated; a resolution that fails is not remembered (it raises again,
with numba's own message). numba's resolution also records which implementation the signature
selects (the function type's ``_impl_keys``), and the lowering reads that record right after
resolving, so a remembered resolution writes it again, as the first one did: the lowered code
is the same, instruction for instruction (``tests/unit/test_jit_typing.py`` compiles the same
kernels with and without it in fresh processes and compares their LLVM IR).

It is installed by :func:`qball_common.jit_cache.configure`, before any kernel is compiled,
for the numba versions whose resolution it was checked against (:data:`CHECKED`: the method
must be the one it wraps, with the record written as above); elsewhere it does nothing.
``QBALL_JIT_TYPING_MEMO=0`` in the environment turns it off.
"""
from __future__ import annotations

import os

__all__ = ["install", "installed", "ENV", "CHECKED"]

#: the environment variable that turns it off ("0")
ENV = "QBALL_JIT_TYPING_MEMO"
#: the names numba's resolution must use for the wrapper to stand in for it: the templates it
#: tries, the implementation record it writes, and the failures it raises
CHECKED = ("_impl_keys", "get_impl_key", "order_by_target_specificity", "raise_error")
_installed = False


def _flags_key(flags):
    """The compiler flags as a key: the options set on them (a flag left unset has its class's
    default). numba's own ``Flags.__hash__`` and ``__eq__`` build the dict of all of its ~40
    options, through a property each, at every look-up, which cost more than the resolutions
    it saved. Equal keys mean equal flags (an option whose value is not hashable, such as the
    fastmath options, is keyed by its type and attributes); flags equal by value but with an
    option set to its default only make a second entry. Anything else: the flags themselves."""
    values = getattr(flags, "_values", None)
    if not isinstance(values, dict):
        return flags
    items = []
    for name, value in sorted(values.items()):
        try:
            hash(value)
        except TypeError:
            attrs = getattr(value, "__dict__", None)
            if not isinstance(attrs, dict):
                return flags
            value = (type(value), tuple(sorted(
                (k, frozenset(v) if isinstance(v, (set, frozenset)) else v)
                for k, v in attrs.items())))
            try:
                hash(value)
            except TypeError:
                return flags
        items.append((name, value))
    return (type(flags), tuple(items))


def installed() -> bool:
    """Whether the remembered resolution is in use in this process."""
    return _installed


def install() -> bool:
    """Wrap numba's function-type resolution with a memory of its results (once per process).
    Returns whether it is in use (False when turned off, or numba's resolution is not the one
    it was checked against)."""
    global _installed
    if _installed:
        return True
    if os.environ.get(ENV, "1").strip() == "0":
        return False
    try:
        from numba.core import targetconfig
        from numba.core.target_extension import get_local_target
        from numba.core.types.functions import BaseFunction
    except ImportError:
        return False
    resolve = BaseFunction.get_call_type
    code = getattr(resolve, "__code__", None)
    if code is None or not all(name in code.co_names for name in CHECKED):
        return False
    memory: dict = {}

    def get_call_type(self, context, args, kws):
        try:
            key = (self, context, tuple(args), tuple(sorted(kws.items())),
                   _flags_key(targetconfig.ConfigStack.top_or_none()), get_local_target(context))
            hit = memory.get(key)
        except TypeError:       # an unhashable argument type: numba's own path
            return resolve(self, context, args, kws)
        if hit is not None:
            sig, impl_key = hit
            self._impl_keys[sig.args] = impl_key
            return sig
        sig = resolve(self, context, args, kws)
        if sig is not None:
            memory[key] = (sig, self._impl_keys[sig.args])
        return sig

    get_call_type.__wrapped__ = resolve
    get_call_type.__doc__ = resolve.__doc__
    BaseFunction.get_call_type = get_call_type
    _installed = True
    return True
