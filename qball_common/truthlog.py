"""Binary truth log of a SITL flight: one row per HIL step, written as it flies.

File layout: an 16-byte header ``b"QBTRUTH1"`` + uint32 row width + uint32 flags, then rows
of float64 ``[state X (N_STATE), aux (N_AUX), u (4)]`` (layouts in :mod:`qball_common.truth_layout`). Rows are
appended with one ``write`` each (no growth in memory, however long the flight).
:func:`read_truth_log` returns a :class:`qball_common.flightlog.FlightLog`, the same type an in-process
flight produces, so the two can be compared directly.

Size limit. The file would otherwise grow without bound (336 bytes per HIL step: 84 kB per
second of sim time at 250 Hz, 302 MB per hour). A writer with ``max_bytes`` stops at that size:
the row that would pass it and every later one are dropped, one warning says so (the flight
goes on), and the header's flags get :data:`FLAG_SIZE_LIMIT`, which the reader reports. A
write that fails (a full disk, an I/O error) ends the log the same way, with one warning
naming the error: the flight goes on, and the reader reads the rows that were written. It
stops rather than rotating to numbered files so that a log is always one file holding the
start of the flight (take-off, the mission), readable as it is by the reader and by
``qball-gcs report``. ``qball-sitl --truth-log-max-mb`` sets the limit (default
:data:`DEFAULT_MAX_MB`: 1.7 hours of sim time at 250 Hz, 20 minutes of wall time at
``--speed 5``).
"""
from __future__ import annotations

import logging
import struct
from pathlib import Path

import numpy as np

from . import truth_layout as ly
from .flightlog import FlightLog

log = logging.getLogger(__name__)

MAGIC = b"QBTRUTH1"
ROW = ly.N_STATE + ly.N_AUX + 4
HEADER_BYTES = 16
ROW_BYTES = 8 * ROW
FLAG_SIZE_LIMIT = 1  # header flags: the writer stopped at its size limit (later rows dropped)
DEFAULT_MAX_MB = 512.0  # qball-sitl --truth-log-max-mb default; 1 MB = 10^6 bytes


class TruthLogWriter:
    """Appends truth rows to ``path``. ``max_bytes`` (None: no limit) bounds the file: it ends
    at the last whole row that fits, see the module docstring."""

    def __init__(self, path: str | Path, max_bytes: int | None = None):
        if max_bytes is not None and max_bytes <= 0:
            raise ValueError(f"truth log size limit must be > 0 bytes, got {max_bytes!r}")
        self.path = Path(path)
        self._max_rows = (None if max_bytes is None
                          else max(0, (int(max_bytes) - HEADER_BYTES) // ROW_BYTES))
        self._max_bytes = max_bytes
        self._fh = open(path, "wb")
        self._fh.write(MAGIC + struct.pack("<II", ROW, 0))
        self._row = np.empty(ROW)
        self.rows = 0  # rows written
        self.stopped = False  # the size limit was reached (or a write failed): nothing more
        self.error: OSError | None = None  # the write that failed, if one did

    def write(self, X: np.ndarray, aux: np.ndarray, u: np.ndarray) -> bool:
        """Append one row; False (and nothing written) once the size limit is reached."""
        if self.stopped:
            return False
        if self._max_rows is not None and self.rows >= self._max_rows:
            self._stop()
            return False
        r = self._row
        r[0:ly.N_STATE] = X
        r[ly.N_STATE:ly.N_STATE + ly.N_AUX] = aux
        r[ly.N_STATE + ly.N_AUX:] = u
        try:
            self._fh.write(r.tobytes())
        except OSError as exc:  # a full disk, an I/O error: the log ends, the flight goes on
            self._fail(exc)
            return False
        self.rows += 1
        return True

    def _fail(self, exc: OSError) -> None:
        self.stopped = True
        self.error = exc
        log.warning("truth log %s: %s after %d rows: no more rows are written, the flight "
                    "goes on (the file ends at its last whole row)", self.path, exc, self.rows)

    def _stop(self) -> None:
        self.stopped = True
        try:
            self._fh.seek(12)
            self._fh.write(struct.pack("<I", FLAG_SIZE_LIMIT))
            self._fh.seek(0, 2)
            self._fh.flush()
        except OSError as exc:
            self._fail(exc)
            return
        log.warning("truth log %s reached its size limit of %.6g MB after %d rows: no more "
                    "rows are written, the flight goes on (raise --truth-log-max-mb to keep "
                    "more)", self.path, self._max_bytes / 1e6, self.rows)

    def close(self) -> None:
        try:
            self._fh.close()
        except OSError as exc:  # the last buffered rows could not be written
            if self.error is None:
                self._fail(exc)


def read_truth_log(path: str | Path, dt_s: float = 1e-3) -> FlightLog:
    """Read a truth log (``dt_s``: the physics step, to turn the step counter into time). A
    log that stopped at its size limit is read up to its last row, with a warning."""
    data = Path(path).read_bytes()
    if len(data) < 16 or data[:8] != MAGIC:
        raise ValueError(f"{path}: not a qball truth log")
    (width, flags) = struct.unpack("<II", data[8:16])
    if width != ROW:
        raise ValueError(f"{path}: row width {width}, this version reads {ROW}")
    body = data[16:]
    n = len(body) // (8 * ROW)
    if flags & FLAG_SIZE_LIMIT:
        t_end = float(np.frombuffer(body[(n - 1) * 8 * ROW:n * 8 * ROW], np.float64)[ly.X_STEP]
                      * dt_s) if n else 0.0
        log.warning("%s: the truth log stopped at its size limit after %d rows (t = %.3f s); "
                    "the rest of the flight is not in it", path, n, t_end)
    rows = np.frombuffer(body[:n * 8 * ROW], dtype=np.float64).reshape(n, ROW)
    state = rows[:, 0:ly.N_STATE].copy()
    aux = rows[:, ly.N_STATE:ly.N_STATE + ly.N_AUX].copy()
    u = rows[:, ly.N_STATE + ly.N_AUX:].copy()
    return FlightLog(t_s=state[:, ly.X_STEP] * dt_s, state=state, aux=aux, u=u)
