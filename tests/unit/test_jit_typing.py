"""The remembered typing of the compile (qball_common.jit_typing) gives the same code as numba
alone, and changes nothing of numba's errors."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numba
import pytest

from qball_common import jit_typing

ROOT = Path(__file__).resolve().parents[2]

#: in a fresh interpreter with an empty cache: compile kernels of both processes that have an
#: explicit signature (the simulator's state derivative with its ground contact, the
#: autopilot's HIL decoder) and print their LLVM IR
_DUMP = r"""
import json, sys
import sitl.dynamics as d
import autopilot.hilframe as h
from qball_common import jit_typing
out = {"installed": jit_typing.installed()}
d.rhs_step.compile_declared()  # a helper: compiled when a kernel first calls it
for name, disp in (("rhs_step", d.rhs_step), ("decode_frames", h.decode_frames)):
    ir = disp.inspect_llvm()
    out[name] = [ir[sig] for sig in sorted(ir, key=str)]
json.dump(out, sys.stdout)
"""


def _compile_in_fresh_process(tmp_path: Path, memo: bool) -> subprocess.Popen:
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / ("memo" if memo else "plain")),
               PYTHONPATH=str(ROOT))
    env[jit_typing.ENV] = "1" if memo else "0"
    return subprocess.Popen([sys.executable, "-c", _DUMP], env=env, cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def test_same_llvm_ir_with_and_without_the_remembered_typing(tmp_path):
    procs = {memo: _compile_in_fresh_process(tmp_path, memo) for memo in (True, False)}
    out = {}
    for memo, proc in procs.items():
        try:
            stdout, stderr = proc.communicate(timeout=240)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        assert proc.returncode == 0, stderr.decode(errors="replace")[-3000:]
        out[memo] = json.loads(stdout)
    assert out[True]["installed"] is True
    assert out[False]["installed"] is False
    for name in ("rhs_step", "decode_frames"):
        with_memo, without = out[True][name], out[False][name]
        assert len(with_memo) == len(without) >= 1
        assert sum(len(ir) for ir in without) > 10_000      # a real kernel, not a stub
        assert with_memo == without, f"{name}: the LLVM IR differs"


def test_installed_in_a_process_that_compiles_kernels():
    import sitl  # noqa: F401  (configures the cache and the typing)

    if os.environ.get(jit_typing.ENV, "1").strip() == "0":
        pytest.skip(f"{jit_typing.ENV}=0 in this environment")
    assert jit_typing.installed()
    from numba.core.types.functions import BaseFunction

    assert BaseFunction.get_call_type.__wrapped__ is not None


def test_typing_errors_still_raise_with_numbas_message():
    jit_typing.install()

    @numba.njit
    def adds_text(x):
        return x + "m"

    for _ in range(2):          # the failure is not remembered: it raises every time
        with pytest.raises(numba.core.errors.TypingError, match="add"):
            adds_text(1.0)

    @numba.njit
    def mixed(x, n):
        return x * 2 + n * 3 - (n > 1)

    assert mixed(1.5, 2) == 1.5 * 2 + 2 * 3 - 1
    assert mixed(2, 0) == 4


def test_flags_key_is_hashable_and_tells_flags_apart():
    """The memory keys the compiler flags by the options set on them: hashable also with
    fastmath options (a set inside), equal for equal flags, different for different ones (an
    unhashable key would send every look-up back to numba's resolution)."""
    from numba.core.compiler import Flags
    from numba.core.cpu import FastMathOptions

    def flags(fastmath=None, error_model=None):
        f = Flags()
        f.nrt = True
        if fastmath is not None:
            f.fastmath = FastMathOptions(fastmath)
        if error_model is not None:
            f.error_model = error_model
        return f

    keys = {name: jit_typing._flags_key(f) for name, f in (
        ("plain", flags()), ("plain again", flags()), ("fast", flags(True)),
        ("fast again", flags(True)), ("contract", flags({"contract"})),
        ("numpy errors", flags(error_model="numpy")))}
    for key in keys.values():
        hash(key)
    assert keys["plain"] == keys["plain again"]
    assert keys["fast"] == keys["fast again"]
    assert len({keys[n] for n in ("plain", "fast", "contract", "numpy errors")}) == 4
    assert jit_typing._flags_key(None) is None
