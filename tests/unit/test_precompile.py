"""The first-run compile (:mod:`qball_flights.precompile`): how the parts are shared out over
the workers, and a worker that compiles two parts in one interpreter into an empty cache."""
from __future__ import annotations

import itertools
import os
import subprocess
import sys
from pathlib import Path

import pytest

from qball_flights import precompile as pc

ROOT = Path(__file__).resolve().parents[2]
NAMES = [name for name, _, _ in pc.PARTS]
COST = {name: cost for name, _, cost in pc.PARTS}


def _loads(workers):
    return [pc.WORKER_START_S + sum(COST[p] for p in w) for w in workers]


def test_two_workers_pair_the_largest_part_with_the_smallest():
    # physics and the flight core are the two largest: one core each, then the frame encoder
    # to the core's worker and the codec to the physics', each worker's largest part first
    assert pc.schedule(NAMES, 2) == [["sitl-physics", "autopilot-codec"],
                                     ["autopilot-core", "sitl-frame"]]


@pytest.mark.parametrize("jobs", [1, 2, 3, 4, 7])
def test_every_part_once_and_no_empty_worker(jobs):
    workers = pc.schedule(NAMES, jobs)
    assert len(workers) == min(jobs, len(NAMES))
    assert all(workers)
    assert sorted(p for w in workers for p in w) == sorted(NAMES)
    for w in workers:  # each worker compiles its largest part first
        assert [COST[p] for p in w] == sorted((COST[p] for p in w), reverse=True)


@pytest.mark.parametrize("jobs", [2, 3])
def test_the_longest_worker_is_within_the_rule_bound_of_the_best_split(jobs):
    # the best split over all assignments, by brute force (4 parts: at most 3**4 of them)
    best = min(max(_loads([[p for p, k in zip(NAMES, assign) if k == j]
                           for j in range(jobs)]))
               for assign in itertools.product(range(jobs), repeat=len(NAMES)))
    got = max(_loads(pc.schedule(NAMES, jobs)))
    assert got <= best * (4 / 3 - 1 / (3 * jobs)) + 1e-9  # Graham's bound for the rule
    if jobs == 2:
        assert got == pytest.approx(best)  # and for these four parts it is the best split


def test_a_subset_of_the_parts():
    assert pc.schedule(["sitl-frame", "sitl-physics"], 2) == [["sitl-physics"], ["sitl-frame"]]
    assert pc.schedule(["autopilot-codec"], 2) == [["autopilot-codec"]]


def test_bad_arguments_are_rejected():
    with pytest.raises(ValueError, match="at least 1"):
        pc.schedule(NAMES, 0)
    with pytest.raises(ValueError, match="unknown part.*'sitl-everything'"):
        pc.schedule(["sitl-physics", "sitl-everything"], 2)


def _run(args, env=None):
    return subprocess.run([sys.executable, "-m", "qball_flights.precompile", *args],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)


def test_cli_rejects_bad_jobs_and_parts():
    r = _run(["--jobs", "0"])
    assert r.returncode == 2 and "--jobs must be at least 1, not 0" in r.stderr
    r = _run(["--part", "sitl-everything"])
    assert r.returncode == 2 and "invalid choice: 'sitl-everything'" in r.stderr


def test_one_worker_compiles_two_parts_into_an_empty_cache(tmp_path):
    # the two smallest parts (the HIL codecs of both sides), in one interpreter, as a worker of
    # precompile() runs them: both packages' kernels land in the one cache directory
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path), PYTHONPATH=str(ROOT))
    env.pop("NUMBA_CACHE_DIR", None)
    r = _run(["--part", "sitl-frame", "--part", "autopilot-codec"], env)
    assert r.returncode == 0, r.stdout + r.stderr
    index = {p.name.split("-")[0] for p in tmp_path.rglob("*.nbi")}
    assert {"hilframe.encode_frame", "hilframe.decode_frames",
            "hilframe.encode_actuators"} <= index
    # nothing of the parts not asked for
    assert not any(name.startswith(("dynamics.", "laws.")) for name in index)


_FLY_STEPS = r"""
import numpy as np
from autopilot.control import layout as cl
from autopilot.core import FlightCore
from autopilot.estimator import I_MOC_QUAT, N_INPUT
sensors = np.zeros(N_INPUT)
sensors[I_MOC_QUAT] = 1.0
core = FlightCore()
for armed in (False, True, True):
    core.step(sensors, np.zeros(cl.N_REF), armed)
    assert core.outputs_finite()
"""


def test_the_flight_core_part_leaves_nothing_to_compile_in_flight(tmp_path):
    # what qball-autopilot runs every control step after a first run's precompile finds every
    # kernel in the cache: a compile in flight stalls the first steps (the numerical-fault
    # check was compiled on the first step)
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path), PYTHONPATH=str(ROOT))
    env.pop("NUMBA_CACHE_DIR", None)
    r = _run(["--part", "autopilot-core"], env)
    assert r.returncode == 0, r.stdout + r.stderr
    compiled = sorted(p.name for p in tmp_path.rglob("*.nbi"))
    assert any(name.startswith("core._core_step") for name in compiled)
    r = subprocess.run([sys.executable, "-c", _FLY_STEPS], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert sorted(p.name for p in tmp_path.rglob("*.nbi")) == compiled


def _python(code: str, env=None):
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=300)


def _empty_cache_env(tmp_path):
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path), PYTHONPATH=str(ROOT))
    env.pop("NUMBA_CACHE_DIR", None)
    env.pop("QBALL_PRECOMPILE_FORK", None)
    return env


def test_a_forked_worker_compiles_its_parts_into_the_cache(tmp_path):
    # as the main job starts its workers: from a process that imported numba and the simulator
    # package, with no other thread, forked (not a fresh interpreter)
    r = _python("import qball_flights.paper_flight\n"
                "from qball_flights import precompile as pc\n"
                "import os\n"
                "assert pc._fork_ok()\n"
                "fork, forks = os.fork, []\n"
                "def counted():\n"
                "    pid = fork()\n"
                "    forks.append(pid)\n"
                "    return pid\n"
                "os.fork = counted\n"
                "w = pc._Worker(['sitl-frame', 'autopilot-codec'], fork=True)\n"
                "w.wait()\n"
                "w.stop()\n"
                "print('forked', len(forks))\n", _empty_cache_env(tmp_path))
    assert r.returncode == 0 and "forked 1" in r.stdout, r.stdout + r.stderr
    index = {p.name.split("-")[0] for p in tmp_path.rglob("*.nbi")}
    assert {"hilframe.encode_frame", "hilframe.decode_frames",
            "hilframe.encode_actuators"} <= index
    assert not any(name.startswith(("dynamics.", "laws.")) for name in index)


def test_a_forked_worker_that_fails_says_why(tmp_path):
    # (the caller's sys.stderr is not descriptor 2 here, as in a redirect_stderr or a test's
    # capture: the worker's traceback still reaches the message)
    r = _python("import io, sys\n"
                "from qball_flights import precompile as pc\n"
                "sys.stderr = io.StringIO()\n"
                "w = pc._Worker(['sitl-everything'], fork=True)\n"
                "try:\n"
                "    w.wait()\n"
                "except RuntimeError as exc:\n"
                "    print('raised:', exc)\n"
                "w.stop()\n", _empty_cache_env(tmp_path))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "raised: compiling sitl-everything failed (exit code 1)" in r.stdout, r.stdout
    assert "ValueError: unknown part 'sitl-everything'" in r.stdout, r.stdout


def test_an_interrupted_precompile_leaves_no_worker_behind(tmp_path):
    # stop() of a worker still compiling (the caller was interrupted, or another worker
    # failed) kills and reaps it: no child process is left, forked or spawned
    for fork in (True, False):
        r = _python("import os, time\n"
                    "import qball_flights.paper_flight\n"
                    "from qball_flights import precompile as pc\n"
                    f"w = pc._Worker(['sitl-physics'], fork={fork})\n"
                    "time.sleep(0.5)\n"
                    "w.stop()\n"
                    "try:\n"
                    "    os.waitpid(-1, os.WNOHANG)\n"
                    "    print('a child is left')\n"
                    "except ChildProcessError:\n"
                    "    print('no child left')\n", _empty_cache_env(tmp_path / str(fork)))
        assert r.returncode == 0 and "no child left" in r.stdout, r.stdout + r.stderr


def test_no_fork_beside_another_thread_or_when_turned_off():
    import threading

    release = threading.Event()
    t = threading.Thread(target=release.wait, daemon=True)
    t.start()
    try:
        assert not pc._fork_ok()  # the other thread's locks would stay held in the child
    finally:
        release.set()
        t.join(timeout=10)
    r = _python("from qball_flights import precompile as pc; print(pc._fork_ok())",
                dict(os.environ, PYTHONPATH=str(ROOT), QBALL_PRECOMPILE_FORK="0"))
    assert r.stdout.strip() == "False", r.stdout + r.stderr
    r = _python("from qball_flights import precompile as pc; print(pc._fork_ok())",
                dict(os.environ, PYTHONPATH=str(ROOT), QBALL_PRECOMPILE_FORK="1"))
    assert r.stdout.strip() == "True", r.stdout + r.stderr
