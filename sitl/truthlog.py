"""Binary truth log of a SITL flight: one row per HIL step, written as it flies.

File layout: an 16-byte header ``b"QBTRUTH1"`` + uint32 row width + uint32 reserved, then rows
of float64 ``[state X (N_STATE), aux (N_AUX), u (4)]`` (layouts in :mod:`sitl.layout`). Rows are
appended with one ``write`` each (no growth in memory, however long the flight).
:func:`read_truth_log` returns a :class:`sitl.runner.FlightLog`, the same type an in-process
flight produces, so the two can be compared directly.
"""
from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from . import layout as ly
from .runner import FlightLog

MAGIC = b"QBTRUTH1"
ROW = ly.N_STATE + ly.N_AUX + 4


class TruthLogWriter:
    def __init__(self, path: str | Path):
        self._fh = open(path, "wb")
        self._fh.write(MAGIC + struct.pack("<II", ROW, 0))
        self._row = np.empty(ROW)

    def write(self, X: np.ndarray, aux: np.ndarray, u: np.ndarray) -> None:
        r = self._row
        r[0:ly.N_STATE] = X
        r[ly.N_STATE:ly.N_STATE + ly.N_AUX] = aux
        r[ly.N_STATE + ly.N_AUX:] = u
        self._fh.write(r.tobytes())

    def close(self) -> None:
        self._fh.close()


def read_truth_log(path: str | Path, dt_s: float = 1e-3) -> FlightLog:
    """Read a truth log (``dt_s``: the physics step, to turn the step counter into time)."""
    data = Path(path).read_bytes()
    if len(data) < 16 or data[:8] != MAGIC:
        raise ValueError(f"{path}: not a qball truth log")
    (width, _) = struct.unpack("<II", data[8:16])
    if width != ROW:
        raise ValueError(f"{path}: row width {width}, this version reads {ROW}")
    body = data[16:]
    n = len(body) // (8 * ROW)
    rows = np.frombuffer(body[:n * 8 * ROW], dtype=np.float64).reshape(n, ROW)
    state = rows[:, 0:ly.N_STATE].copy()
    aux = rows[:, ly.N_STATE:ly.N_STATE + ly.N_AUX].copy()
    u = rows[:, ly.N_STATE + ly.N_AUX:].copy()
    return FlightLog(t_s=state[:, ly.X_STEP] * dt_s, state=state, aux=aux, u=u)
