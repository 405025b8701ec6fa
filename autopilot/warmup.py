"""Compile (or load from the cache) every kernel the autopilot process runs, before it flies.

Two independent parts, so that a first run can compile them in two processes at once: the HIL
codec (:func:`codec`: :mod:`autopilot.hilframe`, compiled on import, explicit signatures) and
the flight core (:func:`core`: estimator, control cascade, mixer, and the reference
trajectory, on scratch state as :meth:`autopilot.app.Autopilot.run` warms them).
``qball-autopilot`` calls :func:`compile_all` on a first run; a first run of the main job runs
the parts beside the simulator's (:mod:`qball_flights.precompile`).
"""
from __future__ import annotations

import numpy as np

__all__ = ["codec", "core", "compile_all"]


def codec() -> None:
    """The HIL codec (compiled on import: explicit signatures)."""
    from . import hilframe

    assert hilframe.decode_frames.signatures and hilframe.encode_actuators.signatures


def core() -> None:
    """The flight core and the reference trajectory, by one step on scratch state."""
    from .control import layout as cl
    from .core import FlightCore
    from .estimator import I_MOC_QUAT, N_INPUT
    from .trajectory import paper_reference

    scratch = np.zeros(N_INPUT)
    scratch[I_MOC_QUAT] = 1.0  # a valid (level) motion-capture attitude at t = 0
    reference = np.zeros(cl.N_REF)
    core = FlightCore()
    core.step(scratch, reference, False)
    core.outputs_finite()       # the numerical-fault check after every step
    paper_reference(0.0, 0.0, 0.0, reference)


def compile_all() -> None:
    codec()
    core()
