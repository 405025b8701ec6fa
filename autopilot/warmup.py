"""Compile (or load from the cache) every kernel the autopilot process runs, before it flies.

The HIL codec (:mod:`autopilot.hilframe`, compiled on import: explicit signatures), the flight
core (estimator, control cascade, mixer) and the reference trajectory, on scratch state as
:meth:`autopilot.app.Autopilot.run` warms them. ``qball-autopilot`` calls :func:`compile_all`
on a first run; a first run of the main job runs it beside the simulator's
(:mod:`qball_flights.precompile`).
"""
from __future__ import annotations

import numpy as np

__all__ = ["compile_all"]


def compile_all() -> None:
    from . import hilframe

    assert hilframe.decode_frames.signatures  # compiled on import (explicit signatures)
    from .control import layout as cl
    from .core import FlightCore
    from .estimator import I_MOC_QUAT, N_INPUT
    from .trajectory import paper_reference

    scratch = np.zeros(N_INPUT)
    scratch[I_MOC_QUAT] = 1.0  # a valid (level) motion-capture attitude at t = 0
    reference = np.zeros(cl.N_REF)
    FlightCore().step(scratch, reference, False)
    paper_reference(0.0, 0.0, 0.0, reference)
