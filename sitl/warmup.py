"""Compile (or load from the cache) every kernel the simulator process runs, before it serves.

Two independent parts, so that a first run can compile them in two processes at once
(:mod:`qball_flights.precompile`): the physics (:func:`physics`: the RK4 step with the sensor
read, the state derivative) and the HIL frame encoder (:func:`frame`). ``qball-sitl`` calls
:func:`compile_all` on a first run, the bridge's own warm-up then finds them compiled.
"""
from __future__ import annotations

import numpy as np
from numba import float64, int64, uint8

__all__ = ["physics", "frame", "compile_all", "ENCODE_FRAME_SIG"]

_F8 = float64[::1]
#: the argument types the bridge calls :func:`sitl.hilframe.encode_frame` with
ENCODE_FRAME_SIG = (_F8, _F8, _F8, _F8, int64[::1], uint8[::1])


def physics(cfg=None) -> None:
    """The physics kernels, by one HIL step of a default simulator (the bridge's warm-up)."""
    from .params import SimConfig
    from .simulation import Simulator

    Simulator(cfg if cfg is not None else SimConfig()).step_and_read(np.zeros(4), 4)


def frame() -> None:
    """The HIL frame encoder, for the argument types the bridge passes (nothing is run)."""
    from .hilframe import encode_frame

    encode_frame.compile(ENCODE_FRAME_SIG)


def compile_all(cfg=None) -> None:
    physics(cfg)
    frame()
