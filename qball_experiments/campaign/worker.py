"""One flight of a campaign, headless and in-process, in a child process of the Dask worker
thread (:class:`FlightProcess`): bounded by a wall-time limit, a flight that raises or dies
becomes a failure row, never an exception of the worker.
"""
from __future__ import annotations

import contextlib
import io
import logging
import os
import signal
import socket
import sys
import threading
import time

from gcs_tools.verdict import CONTROLLER_FAULT
from qball_common.controllers import is_external
from qball_common.proctree import ChildProcess
from qball_experiments.campaign.grid import _sim_overrides

log = logging.getLogger(__name__)

__all__ = ["FLIGHT_PROCESS_START_S", "flight_process_main", "FlightProcess", "FlightProcessDied",
           "died_result",
           "FlightTimeout", "fly_batch", "fly_job", "stop_flights",
           "allow_flights"]

#: Bound on starting a flight process (interpreter, imports, loading the compiled kernels;
#: compiling them on a cold cache takes about a minute on a loaded core).
FLIGHT_PROCESS_START_S = 600.0


def _plain_number(v):
    """numpy scalars -> Python (NaN kept: the CSV shows it as the experiment's does)."""
    if hasattr(v, "item") and not isinstance(v, (list, dict)):
        return v.item()
    return v


def fly_job(spec: dict, keep_log: bool = False) -> dict:
    """Fly one flight headless and in-process; returns ``{"status", "error", "metrics",
    "wall_s", "arrays"}``: status ok / diverged / fault (the user's controller failed) / error
    (an exception becomes a failure row,
    never an exception of the caller). ``metrics`` are :func:`flight_metrics`'s, in its order,
    ``diverged`` included; ``arrays`` (``keep_log``) the compressed time series of the
    experiment's figures."""
    from qball_flights.inprocess_api import fly_paper, plot_arrays

    t0 = time.perf_counter()
    try:
        flight = fly_paper(spec["controller"], spec["wind"], int(spec["seed"]),
                           onset_s=float(spec.get("onset_s", 0.0)),
                           swing_control=bool(spec.get("swing_control", True)),
                           estimator=spec.get("estimator", "observer"),
                           duration_s=float(spec.get("duration_s", 35.0)),
                           sim_overrides=_sim_overrides(spec) or None,
                           gain_overrides=dict(spec.get("gains", {})) or None)
        metrics = {k: _plain_number(v) for k, v in flight.metrics.items()}
        out = {"status": ("diverged" if metrics.get("diverged") else
                          "fault" if metrics.get("controller_fault") else "ok"),
               "error": flight.log.error or "", "metrics": metrics, "arrays": None}
        if keep_log:
            import numpy as np

            buf = io.BytesIO()
            np.savez_compressed(buf, **plot_arrays(flight))
            out["arrays"] = buf.getvalue()
        del flight
    except Exception as exc:  # noqa: BLE001 - a bad flight must not stop the others
        out = {"status": "error", "error": f"{type(exc).__name__}: {exc}", "metrics": {},
               "arrays": None}
    out["wall_s"] = time.perf_counter() - t0
    return out


def flight_process_main(rx_fd: int, tx_fd: int) -> None:
    """Body of a :class:`FlightProcess` child: load the flight kernels, say ready, then fly
    every (spec, keep_log) received and send back its result, until the parent's end of the
    pipe closes (the worker finished, or died: the child never outlives it by more than the
    flight it is flying)."""
    from multiprocessing.connection import Connection

    # Ctrl-C reaches the whole process group: the parent handles it and ends this process
    # (each flight process printed a KeyboardInterrupt traceback before)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    rx = Connection(rx_fd, writable=False)
    tx = Connection(tx_fd, readable=False)
    from qball_flights.inprocess_api import fly_paper

    fly_paper("rbf", "weak", 0, duration_s=0.2)  # load (or compile) the kernels
    tx.send(("ready", os.getpid()))
    while True:
        try:
            spec, keep_log = rx.recv()
        except (EOFError, OSError):
            return
        try:
            tx.send(fly_job(spec, keep_log))
        except (BrokenPipeError, OSError):
            return


class FlightTimeout(Exception):
    """A flight ran longer than the per-flight timeout."""


class FlightProcessDied(Exception):
    """The flight process exited (crashed, was killed) while flying. ``code``: its exit code
    (negative: the signal), None when unknown."""

    def __init__(self, message: str, code: int | None = None):
        super().__init__(message)
        self.code = code

    @property
    def by_its_code(self) -> bool:
        """It ended itself (an exit of its own, ``os._exit``; a crash: SIGSEGV, SIGABRT, SIGBUS,
        SIGFPE, SIGILL), as the code it flew does the same way again: not killed from outside
        (SIGKILL, SIGTERM: the OOM killer, a stop), which another try may not meet."""
        crashes = {signal.SIGSEGV, signal.SIGABRT, signal.SIGBUS, signal.SIGFPE, signal.SIGILL}
        return self.code is not None and (self.code >= 0 or -self.code in crashes)


class FlightProcess:
    """One child process that flies flights for one worker thread.

    Why a child: a flight is one compiled loop that cannot be interrupted from Python, so the
    only way to bound it is to kill the process flying it. The child is started once (about
    1-3 s: interpreter, imports, cached kernels) and reused; after a timeout or a crash the
    next flight starts a new one. It talks over two pipes (``multiprocessing.connection``
    framing) and exits when the parent's end closes.
    """

    def __init__(self, start_timeout_s: float = FLIGHT_PROCESS_START_S):
        self.start_timeout_s = start_timeout_s
        self.proc: ChildProcess | None = None
        self._rx = self._tx = None

    def _start(self) -> None:
        from multiprocessing.connection import Connection

        p2c_r, p2c_w = os.pipe()
        c2p_r, c2p_w = os.pipe()
        code = (f"from qball_experiments.campaign.worker import flight_process_main; "
                f"flight_process_main({p2c_r}, {c2p_w})")
        try:
            # its output is the worker's; it stays in the worker's process group
            self.proc = ChildProcess("flight process", [sys.executable, "-c", code],
                                     pass_fds=(p2c_r, c2p_w), new_session=False).start()
        finally:
            os.close(p2c_r)
            os.close(c2p_w)
        self._tx = Connection(p2c_w, readable=False)
        self._rx = Connection(c2p_r, writable=False)
        try:
            if not self._rx.poll(self.start_timeout_s):
                raise FlightProcessDied(f"the flight process did not start within "
                                        f"{self.start_timeout_s:g} s")
            self._rx.recv()
        except (EOFError, OSError):
            code_ = self._reap()
            raise FlightProcessDied(f"the flight process exited while starting (exit code "
                                    f"{code_})") from None
        except FlightProcessDied:
            self._reap()
            raise

    def _reap(self) -> int | None:
        for c in (self._rx, self._tx):
            if c is not None:
                with contextlib.suppress(OSError):
                    c.close()
        self._rx = self._tx = None
        code = None
        if self.proc is not None:
            code = self.proc.kill()
            self.proc = None
        return code

    def fly(self, spec: dict, keep_log: bool, timeout_s: float) -> dict:
        """The result of one flight (fly_job's dict); raises FlightTimeout (the child is
        killed) or FlightProcessDied."""
        if self.proc is None or not self.proc.alive():
            self._reap()
            self._start()
        try:
            self._tx.send((spec, keep_log))
            if not self._rx.poll(timeout_s):
                self._reap()
                raise FlightTimeout(f"no result after {timeout_s:g} s (flight process killed)")
            return self._rx.recv()
        except (EOFError, OSError, BrokenPipeError):
            code = self._reap()
            raise FlightProcessDied(f"the flight process died while flying (exit code "
                                    f"{code})", code) from None

    def close(self) -> None:
        self._reap()


_local = threading.local()
_all_flight_processes: list[FlightProcess] = []
_fp_lock = threading.Lock()
#: set by :func:`stop_flights`: the batches of this process fly no more flights
_stopping = threading.Event()


def allow_flights() -> None:
    """Let the batches of this process fly again (a new run after :func:`stop_flights`)."""
    _stopping.clear()


def stop_flights() -> int:
    """End the flights of this process's workers now (a stopped campaign: ``--timeout``,
    Ctrl-C, with the embedded cluster's workers in this process): every batch flies no further
    flight and every flight process is killed, so that the worker threads return at once
    instead of finishing their batch (their results are no longer wanted: the flights are not
    stored, and the next run flies them). Returns how many flight processes were flying."""
    _stopping.set()
    with _fp_lock:
        fps = list(_all_flight_processes)
    flying = 0
    for fp in fps:
        if fp.proc is not None:
            flying += 1
        fp.close()
    return flying


def _flight_process() -> FlightProcess:
    fp = getattr(_local, "fp", None)
    if fp is None:
        fp = _local.fp = FlightProcess()
        with _fp_lock:
            if not _all_flight_processes:
                import atexit

                atexit.register(lambda: [f.close() for f in list(_all_flight_processes)])
            _all_flight_processes.append(fp)
    return fp


def _worker_id() -> str:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return f"{socket.gethostname()}:{os.getpid()}"


def died_result(exc: FlightProcessDied, controller: str) -> dict:
    """The result of a flight whose process died (fly_job's dict, no ``wall_s``): a
    controller of one's own that ended the process itself (:attr:`FlightProcessDied.
    by_its_code`) does so again on every try, so the flight is a controller fault, final (it
    was an error, flown again on every run of a campaign); otherwise an error, flown again."""
    if exc.by_its_code and is_external(controller):
        return {"status": "fault", "error": f"{CONTROLLER_FAULT}: FlightProcessDied: {exc}",
                "metrics": {"diverged": False, "controller_fault": True}, "arrays": None}
    return {"status": "error", "error": f"FlightProcessDied: {exc}", "metrics": {},
            "arrays": None}


def fly_batch(items: list[tuple[str, dict, bool]], timeout_s: float) -> list[dict]:
    """The Dask task: fly ``items`` (flight id, spec, keep_log) one after the other in this
    thread's :class:`FlightProcess`. Never raises for a flight: each one's result or failure
    row (id, status, error, worker) is in the returned list."""
    worker = _worker_id()
    fp = _flight_process()
    out = []
    for fid, spec, keep_log in items:
        if _stopping.is_set():  # the campaign stopped (stop_flights): nothing more to fly
            break
        t0 = time.perf_counter()
        try:
            r = fp.fly(spec, keep_log, timeout_s)
        except FlightTimeout as exc:
            r = {"status": "timeout", "error": f"FlightTimeout: {exc}", "metrics": {},
                 "arrays": None, "wall_s": time.perf_counter() - t0}
        except FlightProcessDied as exc:
            r = died_result(exc, spec["controller"])
            r["wall_s"] = time.perf_counter() - t0
        r["id"] = fid
        r["worker"] = worker
        out.append(r)
    return out
