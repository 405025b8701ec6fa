"""Bring your own controller: the Python interface a controller of the user's own implements,
next to the compiled built-ins Bks / Adp / Rbf.

A controller is any object with a ``name``, a ``reset`` and a ``step`` (:class:`Controller`);
it is named ``module:Name`` (an importable module) or ``path/to/file.py:Name`` (a module file)
wherever a built-in name is taken: ``qball-autopilot --controller``, the in-process flights
(``fly_paper``), ``qball-experiment --controllers`` and campaign grids. ``Name`` is called
without arguments (a class, or a factory) and the result is checked against the interface.
The flight core around it is the built-ins' (same sensors, estimator, reference, seeds): only
the position / swing cascade is replaced.

Units and frames (README "Conventions"): SI; world frame ENU (z up); body frame FLU; Euler
angles Z-Y-X (roll, pitch, yaw) of body FLU -> world ENU; quaternion [w, x, y, z] of the same
rotation; swing angles (alpha, beta) as in MODEL.md (rope direction
n = (sin b, sin a cos b, -cos a cos b)).

Per control step (``dt_s``, sim time) the controller gets an :class:`Estimate` and a
:class:`Reference`: read-only views over the flight core's estimate and reference arrays (no
copy per step; copy what you keep) and returns a command, one of

* :class:`MotorCommands`: u1..u4 in [0, 1] (normalised rotor thrusts, clipped to [0, 1]), or
* :class:`ThrustAttitude`: collective thrust (N, along body z) and a roll / pitch / yaw
  setpoint (rad), which the built-in attitude loop and mixer
  (:mod:`autopilot.control.attitude`) turn into motor commands.

``reset(params)`` is called before the first armed step and again after every disarm, with the
controller parameters (name -> value, :mod:`autopilot.control.params`: masses, rope length,
gravity, inertia, motor constants, ...).
"""
from __future__ import annotations

import hashlib
import importlib
import importlib.util
import math
import os
import sys
from dataclasses import dataclass
from typing import Mapping, Protocol, Union, runtime_checkable

import numpy as np

from qball_common.controllers import check_controller_spec, is_external  # noqa: F401

from . import layout as cl

__all__ = ["Command", "Controller", "Estimate", "MotorCommands", "Reference", "ThrustAttitude",
           "controller_file", "controller_source", "is_external", "load_controller",
           "load_problem"]


class Estimate:
    """Read-only view of the estimate array E (:mod:`autopilot.control.layout`)."""

    __slots__ = ("_e",)

    def __init__(self, E: np.ndarray):
        self._e = E

    def _v(self, i: int, n: int) -> np.ndarray:
        v = self._e[i:i + n]
        v.flags.writeable = False
        return v

    @property
    def pos_enu_m(self) -> np.ndarray:
        """Position, world ENU, m (3)."""
        return self._v(cl.E_POS, 3)

    @property
    def vel_enu_m_s(self) -> np.ndarray:
        """Velocity, world ENU, m/s (3)."""
        return self._v(cl.E_VEL, 3)

    @property
    def euler_rpy_rad(self) -> np.ndarray:
        """Roll, pitch, yaw (Z-Y-X) of body FLU -> world ENU, rad (3)."""
        return self._v(cl.E_EUL, 3)

    @property
    def quat_wxyz(self) -> np.ndarray:
        """Attitude quaternion [w, x, y, z] of body FLU -> world ENU (computed: a new array)."""
        r, p, y = (float(a) / 2.0 for a in self._e[cl.E_EUL:cl.E_EUL + 3])
        cr, sr, cp, sp, cy, sy = (math.cos(r), math.sin(r), math.cos(p), math.sin(p),
                                  math.cos(y), math.sin(y))
        return np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                         cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])

    @property
    def omega_flu_rad_s(self) -> np.ndarray:
        """Body rates p, q, r, body FLU, rad/s (3)."""
        return self._v(cl.E_OMEGA, 3)

    @property
    def acc_enu_m_s2(self) -> np.ndarray:
        """Measured acceleration, world ENU, m/s^2 (IMU specific force, gravity removed) (3)."""
        return self._v(cl.E_ACC, 3)

    @property
    def alpha_rad(self) -> float:
        """Swing angle alpha, rad."""
        return float(self._e[cl.E_ALPHA])

    @property
    def beta_rad(self) -> float:
        """Swing angle beta, rad."""
        return float(self._e[cl.E_BETA])

    @property
    def alpha_rate_rad_s(self) -> float:
        return float(self._e[cl.E_ALPHA_D])

    @property
    def beta_rate_rad_s(self) -> float:
        return float(self._e[cl.E_BETA_D])

    @property
    def rope_taut(self) -> bool:
        """True while the rope carries the payload (the swing angles mean something)."""
        return bool(self._e[cl.E_TAUT] > 0.5)


class Reference:
    """Read-only view of the reference array R (:mod:`autopilot.control.layout`)."""

    __slots__ = ("_r",)

    def __init__(self, R: np.ndarray):
        self._r = R

    def _v(self, i: int) -> np.ndarray:
        v = self._r[i:i + 3]
        v.flags.writeable = False
        return v

    @property
    def pos_enu_m(self) -> np.ndarray:
        return self._v(cl.R_POS)

    @property
    def vel_enu_m_s(self) -> np.ndarray:
        return self._v(cl.R_VEL)

    @property
    def acc_enu_m_s2(self) -> np.ndarray:
        return self._v(cl.R_ACC)

    @property
    def yaw_rad(self) -> float:
        return float(self._r[cl.R_YAW])


@dataclass(frozen=True)
class MotorCommands:
    """Normalised motor commands u1..u4, each in [0, 1] (clipped; rotor order of the mixer)."""
    u1: float
    u2: float
    u3: float
    u4: float


@dataclass(frozen=True)
class ThrustAttitude:
    """Collective thrust (N, along body z; below 0 flown as 0) and an attitude setpoint (rad,
    Z-Y-X Euler angles of body FLU -> world ENU; roll and pitch clamped to ATT_TILT_MAX)."""
    thrust_n: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float


#: what :meth:`Controller.step` returns
Command = Union[MotorCommands, ThrustAttitude]


@runtime_checkable
class Controller(Protocol):
    """A position / swing controller of the user's own (see the module docstring)."""

    name: str

    def reset(self, params: Mapping[str, float]) -> None:
        """Forget every state; ``params``: the controller parameters, name -> value."""

    def step(self, t_s: float, est: Estimate, ref: Reference, dt_s: float) -> Command:
        """One control step at sim time ``t_s`` (s), ``dt_s`` after the previous one."""


def _import(module: str):
    if module.endswith(".py") or os.sep in module or "/" in module:
        path = os.path.abspath(module)
        if not os.path.isfile(path):
            raise ValueError(f"no controller module file {module!r}")
        # one module per file and process, as an import is: the module's state carries over
        # from one flight to the next as a module:Name's does (it ran again for every flight)
        name = "qball_user_controller_" + "".join(
            c if c.isalnum() else "_" for c in os.path.splitext(os.path.basename(path))[0]) \
            + "_" + hashlib.sha1(path.encode("utf-8", "surrogatepass")).hexdigest()[:8]
        loaded = sys.modules.get(name)
        if loaded is not None and getattr(loaded, "__file__", None) == path:
            return loaded
        spec = importlib.util.spec_from_file_location(name, path)
        if spec is None or spec.loader is None:
            raise ValueError(f"controller module file {module!r} is not a Python file (.py)")
        # its folder on sys.path, as ``python file.py`` puts it: a helper module beside it
        # imports (it did only in a script run from that folder)
        folder = os.path.dirname(path)
        if folder not in sys.path:
            sys.path.insert(0, folder)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        try:
            spec.loader.exec_module(mod)
        except BaseException:
            sys.modules.pop(name, None)
            raise
        return mod
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        # as ``python -m`` would: a module under the working directory
        if exc.name is None or not module.startswith(exc.name) or os.getcwd() in sys.path:
            raise
        sys.path.insert(0, os.getcwd())
        return importlib.import_module(module)


def controller_file(spec: str) -> str | None:
    """The absolute path of the module file of the controller ``spec`` names
    (``path/to/file.py:Name``: that file; ``module:Name``: the file its import would load,
    found without importing it, the working directory on the path as :func:`_import` puts
    it), or None when there is none to be found from here."""
    module = spec.rpartition(":")[0]
    if module.endswith(".py") or os.sep in module or "/" in module:
        return os.path.abspath(module)
    try:
        found = importlib.util.find_spec(module)
        if found is None and os.getcwd() not in sys.path:  # as _import: the working dir
            sys.path.insert(0, os.getcwd())
            try:
                found = importlib.util.find_spec(module)
            finally:
                sys.path.remove(os.getcwd())
    except (ImportError, ValueError):
        return None
    origin = getattr(found, "origin", None)
    return os.path.abspath(origin) if isinstance(origin, str) and os.path.isfile(origin) \
        else None


def controller_source(spec: str) -> bytes | None:
    """The source of the module file of the controller ``spec`` names
    (:func:`controller_file`), or None when there is none to read (the flight then fails to
    load it)."""
    path = controller_file(spec)
    if path is None:
        return None
    try:
        with open(path, "rb") as f:
            return f.read()
    except OSError:
        return None


def load_problem(spec: str) -> str | None:
    """Why ``spec`` cannot fly (one line), or None: a built-in name, or a controller of the
    user's own that loads (:func:`load_controller`). For launchers, to refuse it at once
    (exit code 2) rather than through a child process that exits."""
    if not is_external(spec):
        return None
    try:
        load_controller(spec)
    except ValueError as exc:
        return str(exc)
    return None


#: wall seconds :func:`load_problem_elsewhere` lets a controller's module take to load
LOAD_CHECK_TIMEOUT_S = 120.0

_LOAD_CHECK_MARK = "\x00qball-load-check:"
_LOAD_CHECK = f"""
import os, sys
from autopilot.control.external import load_problem
why = load_problem(sys.argv[1])
sys.stdout.write({_LOAD_CHECK_MARK!r} + ("" if why is None else why))
sys.stdout.flush()
os._exit(0)  # (threads the instance started: not waited for)
"""


def load_problem_elsewhere(spec: str, timeout_s: float = LOAD_CHECK_TIMEOUT_S) -> str | None:
    """:func:`load_problem` in a Python process of its own (this one's ``sys.path`` and
    working directory), for launchers that fly the controller in another process: the
    instance the check makes (its ``__init__``, a thread it starts, what its module does at
    import) stays out of the launcher."""
    import subprocess

    if not is_external(spec):
        return None
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    try:
        r = subprocess.run([sys.executable, "-c", _LOAD_CHECK, spec], capture_output=True,
                           text=True, errors="replace", timeout=timeout_s, env=env,
                           stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        return f"controller {spec!r}: loading it took more than {timeout_s:g} s"
    if r.returncode == 0 and _LOAD_CHECK_MARK in r.stdout:
        # (after whatever the user's module printed)
        return r.stdout.rsplit(_LOAD_CHECK_MARK, 1)[1] or None
    tail = (r.stderr.strip().splitlines() or ["no output"])[-1]
    return f"controller {spec!r}: its check ended with exit code {r.returncode}: {tail}"


def load_controller(spec: str) -> Controller:
    """Import ``module:Name`` (or ``path/to/file.py:Name``), call ``Name()`` and check the
    result implements :class:`Controller`. ValueError with a one-line reason otherwise."""
    check_controller_spec(spec)
    module, _, attr = spec.rpartition(":")
    if not is_external(spec):
        raise ValueError(f"controller {spec!r} is a built-in: it has no Python interface")
    try:
        mod = _import(module)
    except ValueError:
        raise
    except (Exception, SystemExit) as exc:  # noqa: BLE001 - any failure of the user's module
        raise ValueError(f"controller {spec!r}: cannot import {module!r}: "
                         f"{type(exc).__name__}: {_first_line(exc)}") from None
    factory = getattr(mod, attr, None)
    if factory is None:
        raise ValueError(f"controller {spec!r}: module {module!r} has no {attr!r}")
    if not callable(factory):
        raise ValueError(f"controller {spec!r}: {attr!r} is not a class or a factory")
    try:
        ctrl = factory()
    except (Exception, SystemExit) as exc:  # noqa: BLE001
        raise ValueError(f"controller {spec!r}: {attr}() failed: {type(exc).__name__}: "
                         f"{_first_line(exc)}") from None
    missing = [m for m in ("reset", "step") if not callable(getattr(ctrl, m, None))]
    if not isinstance(getattr(ctrl, "name", None), str):
        missing.insert(0, "name (str)")
    if missing:
        raise ValueError(f"controller {spec!r}: {attr} does not implement the controller "
                         f"interface: missing {', '.join(missing)}")
    return ctrl


def _first_line(exc: BaseException) -> str:
    text = str(exc)
    return text.splitlines()[0] if text else ""
