"""argparse argument types and the one-line-error parser shared by every console script.

Every console script (qball-sitl, qball-autopilot, qball-gcs, qball-stack, ...) parses its
command line with these, so that the same kind of value is checked the same way everywhere
and a bad value is refused while parsing, before anything starts: argparse then prints ONE
line naming the argument (``qball-autopilot: error: argument --instance: expected an
instance in 0..253, got '70000' (see --help)``) and exits with code 2 -- never a traceback
from deep inside (an ``OverflowError`` of a port beyond 65535, a ``ZeroDivisionError`` of a
rate of 0).

Instances: instance ``I`` uses the ports ``base + I`` of every process and MAVLink system
id ``1 + I``; system ids are 1..255 and 255 is the ground station's, so ``I`` is at most
:data:`MAX_INSTANCE` (253) -- which also keeps every ``base + I`` port below 65536.
"""
from __future__ import annotations

import argparse
import contextlib
import logging
import math
import os
import signal
import socket
import sys
import threading
import time
from typing import Callable, Iterator, NoReturn

__all__ = [
    "MAX_INSTANCE", "LOG_LEVELS", "MAX_RATE_HZ", "OneLineParser",
    "port", "listen_port", "instance", "finite_float", "positive_float", "nonneg_float",
    "positive_int", "nonneg_int", "int_in", "float_in", "seed", "rate_hz", "log_level",
    "probability", "speed_factor", "host_port", "listen_host_port", "float_list",
    "local_address", "zenoh_endpoint", "controller", "parse_or_code", "stderr_logging",
    "wind_setting",
]

#: the highest instance: system id 1 + I must stay below the ground station's 255
MAX_INSTANCE = 253
#: logging levels a ``--log-level`` takes (any case)
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")
#: an upper bound for rates in Hz (control / HIL / telemetry): above it a "rate" is a typo
MAX_RATE_HZ = 100_000.0
#: seeds are used by numpy's SeedSequence / Generator: any non-negative integer below 2**63
SEED_MAX = 2 ** 63 - 1


class OneLineParser(argparse.ArgumentParser):
    """argparse with a one-line error (exit code 2) naming the program and the argument,
    instead of the usage block followed by the error."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def parse_or_code(parser: argparse.ArgumentParser,
                  argv: list[str] | None) -> argparse.Namespace | int:
    """The parsed arguments, or the exit code argparse chose (0 after --help, 2 for a usage
    error, its one line already printed): a ``main(argv)`` returns that code instead of
    raising SystemExit, so that it can be called from Python as well as from the shell."""
    try:
        return parser.parse_args(argv)
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 2


#: wall seconds a command's remaining non-daemon threads get to end at its exit
STRAY_THREAD_GRACE_S = 2.0


def exit_console(prog: str, code: int | None) -> NoReturn:
    """End a console command with ``code`` (None: 0), as ``sys.exit`` does, but without
    waiting for threads it did not start and nobody stops: a controller of the user's own
    that started a (non-daemon) thread would keep the interpreter from exiting after the
    command's work is done (and a process told to stop from stopping). Such threads are
    named on stderr, and the process then exits at once (stdout and stderr flushed, logging
    shut down; no atexit handlers: the command has released what it holds). Threads that end
    within :data:`STRAY_THREAD_GRACE_S` are waited for, as the interpreter would."""
    code = 0 if code is None else code
    deadline = time.monotonic() + STRAY_THREAD_GRACE_S
    strays = []
    for t in threading.enumerate():  # a thread that is ending gets a moment to end
        if t is not threading.main_thread() and not t.daemon:
            t.join(max(0.0, deadline - time.monotonic()))
            if t.is_alive():
                strays.append(t)
    if not strays:
        sys.exit(code)
    names = ", ".join(repr(t.name) for t in strays[:5]) + (", ..." if len(strays) > 5 else "")
    print(f"{prog}: exiting without waiting for {len(strays)} thread(s) still running, not "
          f"started by {prog} (a controller of your own?): {names}", file=sys.stderr)
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(code if isinstance(code, int) else 1)


class StartupSignals:
    """SIGINT and SIGTERM of a long-running process, from its start to its end.

    While it starts (its imports, compiling or loading its kernels, binding its sockets), from
    construction until :meth:`on_stop` or :meth:`stop_event`: each raises KeyboardInterrupt,
    which the caller catches to stop with one line and exit 0 (:meth:`said`), as after a stop
    in flight; and each is remembered (:attr:`pending`): a signal whose KeyboardInterrupt
    landed in a callback of the JIT's C code, where Python drops it, still stops the process
    once it has started (:meth:`on_stop`), or the error its unfinished compile raises is taken
    for the signal (:meth:`cut_short`); the dropped KeyboardInterrupt is not printed as an
    "Exception ignored" traceback. From :meth:`on_stop` on they stop the running process and
    raise no more, up to its last line: a signal during the shutdown is one more stop, not a
    start cut short.
    Used as a context manager, the handlers and the hook that were there before are put back
    at the end. Outside the main thread (a process embedded in another) nothing is
    installed."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._saved: dict = {}
        self._saved_hook = None
        self._hook = None
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._saved[sig] = signal.signal(sig, self._on_signal)
            previous_hook = self._saved_hook = sys.unraisablehook

            def _quiet_interrupts(unraisable) -> None:
                if not isinstance(unraisable.exc_value, KeyboardInterrupt):
                    previous_hook(unraisable)
            sys.unraisablehook = self._hook = _quiet_interrupts

    def __enter__(self) -> "StartupSignals":
        return self

    def __exit__(self, *_exc) -> bool:
        self.restore()
        return False

    def restore(self) -> None:
        """Put back the handlers and the unraisable hook that were there before (the second
        call does nothing)."""
        for sig, handler in self._saved.items():
            signal.signal(sig, handler)
        self._saved = {}
        if self._hook is not None and sys.unraisablehook is self._hook:
            sys.unraisablehook = self._saved_hook
        self._hook = None

    def _on_signal(self, signum, _frame) -> None:
        self.signum = signum
        raise KeyboardInterrupt

    @property
    def pending(self) -> bool:
        """A signal arrived while starting."""
        return self.signum is not None

    def on_stop(self, stop: Callable[[int], None]) -> None:
        """The started process's stop: from now on SIGINT and SIGTERM call ``stop(signum)``
        (and raise no more). KeyboardInterrupt instead when a signal came while starting that
        the JIT's C code swallowed: the start is cut short now, as it would have been then."""
        if self.pending:
            raise KeyboardInterrupt
        if self._saved:  # (in the main thread)
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda signum, _frame: stop(signum))

    def stop_event(self) -> threading.Event:
        """:meth:`on_stop` that sets the event returned."""
        stop = threading.Event()
        self.on_stop(lambda _signum: stop.set())
        return stop

    def cut_short(self, exc: BaseException) -> bool:
        """Is ``exc`` the start cut short by a signal? A KeyboardInterrupt, or any error while
        a signal is pending: the JIT's C code that swallowed its KeyboardInterrupt has left a
        compile unfinished, and numba then fails with an error of its own (seen: RuntimeError
        "no compiled object yet" when it saves the kernel to its cache)."""
        return isinstance(exc, KeyboardInterrupt) or (self.pending and isinstance(exc, Exception))

    def call(self, prog: str, start_and_run: Callable[..., int], *args) -> int:
        """``start_and_run(*args)``'s exit code, or :meth:`said`'s when a signal cut the start
        short (:meth:`cut_short`)."""
        try:
            return start_and_run(*args)
        except BaseException as exc:
            if self.cut_short(exc):
                return self.said(prog)
            raise

    def said(self, prog: str) -> NoReturn:
        """The line for a start cut by a signal (on stderr), then the process ends with exit
        code 0 at once, its streams flushed: the interpreter's own finalization is skipped,
        because the signal may have stopped the JIT in the middle of a compile, and tearing
        down what it left crashed the process after the line (SIGSEGV, once in 20 starts
        signalled while compiling). Its caller has closed what it opened."""
        name = signal.Signals(self.signum).name if self.signum else "SIGINT"
        print(f"{prog}: {name} while starting: stopped", file=sys.stderr, flush=True)
        logging.shutdown()
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(0)


@contextlib.contextmanager
def stderr_logging(level: str, fmt: str,
                   log_filter: logging.Filter | None = None) -> Iterator[logging.Handler]:
    """Log records of ``level`` and above to stderr in ``fmt`` (through ``log_filter``, which
    may add fields such as the sim time) while the block runs; the root logger's handlers and
    level are as before afterwards (a ``main()`` called twice in one process logs once)."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(fmt))
    if log_filter is not None:
        handler.addFilter(log_filter)
    root = logging.getLogger()
    old_level = root.level
    root.setLevel(level)
    root.addHandler(handler)
    try:
        yield handler
    finally:
        root.removeHandler(handler)
        root.setLevel(old_level)


def _fail(what: str, text: str):
    return argparse.ArgumentTypeError(f"expected {what}, got {text!r}")


def _int(text: str, what: str) -> int:
    try:
        return int(str(text).strip(), 10)
    except ValueError:
        raise _fail(what, text) from None


def _float(text: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise _fail(what, text) from None
    if not math.isfinite(v):
        raise _fail(what, text)
    return v


# ------------------------------------------------------------------------------ integers
def int_in(lo: int, hi: int | None = None, what: str | None = None) -> Callable[[str], int]:
    """An integer in [lo, hi] (no upper bound when ``hi`` is None)."""
    what = what or (f"an integer in {lo}..{hi}" if hi is not None else f"an integer >= {lo}")

    def parse(text: str) -> int:
        v = _int(text, what)
        if v < lo or (hi is not None and v > hi):
            raise _fail(what, text)
        return v
    parse.__name__ = "integer"  # argparse names the type in its own messages
    return parse


positive_int = int_in(1)
nonneg_int = int_in(0)
port = int_in(1, 65535, "a UDP port in 1..65535")
#: a port to listen on: 0 = any free port
listen_port = int_in(0, 65535, "a UDP port in 0..65535 (0: any free port)")
instance = int_in(0, MAX_INSTANCE, f"an instance in 0..{MAX_INSTANCE} (system id 1 + I)")
seed = int_in(0, SEED_MAX, "a seed: an integer >= 0")


# -------------------------------------------------------------------------------- floats
def float_in(lo: float = -math.inf, hi: float = math.inf, *, lo_open: bool = False,
             hi_open: bool = False, what: str | None = None) -> Callable[[str], float]:
    """A finite number in [lo, hi] (open ends with ``lo_open`` / ``hi_open``)."""
    if what is None:
        lo_txt = "" if lo == -math.inf else f"{'>' if lo_open else '>='} {lo:g}"
        hi_txt = "" if hi == math.inf else f"{'<' if hi_open else '<='} {hi:g}"
        what = "a number" + (" " + " and ".join(t for t in (lo_txt, hi_txt) if t)
                             if lo_txt or hi_txt else "")

    def parse(text: str) -> float:
        v = _float(text, what)
        if v < lo or v > hi or (lo_open and v == lo) or (hi_open and v == hi):
            raise _fail(what, text)
        return v
    parse.__name__ = "number"
    return parse


finite_float = float_in(what="a finite number")
positive_float = float_in(0.0, lo_open=True)
nonneg_float = float_in(0.0)
probability = float_in(0.0, 1.0, what="a probability in [0, 1]")
rate_hz = float_in(0.0, MAX_RATE_HZ, lo_open=True,
                   what=f"a rate in Hz, > 0 and <= {MAX_RATE_HZ:g}")


def wind_setting(kind: str, name: str) -> Callable[[str], float]:
    """The argparse type of a wind or gust setting (``kind`` "wind" or "gust"): a finite number
    in its range (the table of :mod:`qball_common.wind`, which the simulator's SIM_* parameters
    also use), checked while parsing (exit 2) instead of refused later by the simulator."""
    from .wind import GUST_SETTINGS, WIND_SETTINGS
    st = (WIND_SETTINGS if kind == "wind" else GUST_SETTINGS)[name]
    unit = f" {st.unit}" if st.unit else ""
    return float_in(st.lo, st.hi, lo_open=st.lo_open,
                    what=f"a number in {'(' if st.lo_open else '['}{st.lo:g}, {st.hi:g}]"
                         f"{unit} ({st.doc.split(',')[0]})")


def speed_factor(text: str) -> float:
    """A sim speed factor: a number > 0 (1 = real time) or 'max' (unpaced: inf)."""
    if str(text).strip().lower() in ("max", "inf", "unpaced"):
        return math.inf
    v = float_in(0.0, lo_open=True, what="a number > 0 or 'max'")(text)
    return v


def float_list(n_min: int, n_max: int, what: str) -> Callable[[str], tuple[float, ...]]:
    """``n_min`` .. ``n_max`` comma-separated finite numbers."""
    def parse(text: str) -> tuple[float, ...]:
        try:
            parts = tuple(float(p) for p in str(text).split(","))
        except ValueError:
            parts = ()
        if not n_min <= len(parts) <= n_max or not all(math.isfinite(p) for p in parts):
            raise _fail(what, text)
        return parts
    parse.__name__ = "list"
    return parse


# -------------------------------------------------------------------------------- others
def controller(text: str) -> str:
    """A controller: bks, adp, rbf, or one of the user's own as ``module:Name`` /
    ``path/to/file.py:Name`` (the form only: it is imported where the flight core is built)."""
    from .controllers import CONTROLLERS, check_controller_spec
    try:
        return check_controller_spec(str(text).strip())
    except ValueError:
        raise _fail(f"{', '.join(CONTROLLERS)} or module:Name", text) from None


def log_level(text: str) -> str:
    """A logging level name, any case -> the upper-case name logging takes."""
    name = str(text).strip().upper()
    if name not in LOG_LEVELS or not isinstance(logging.getLevelName(name), int):
        raise _fail(f"a log level ({', '.join(LOG_LEVELS)})", text)
    return name


def _host_port(text: str, lo_port: int) -> tuple[str, int]:
    what = f"HOST:PORT with a port in {lo_port}..65535"
    host, sep, port_text = str(text).strip().rpartition(":")
    if not sep or not port_text.isdigit() or not lo_port <= int(port_text) <= 65535:
        raise _fail(what, text)
    if any(c.isspace() for c in host):
        raise _fail(what, text)
    return host or "127.0.0.1", int(port_text)


def host_port(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (an empty HOST is 127.0.0.1) with a port in 1..65535, an address to send
    to: a host name is resolved here, once, to its IPv4 address (a name that does not resolve
    is bad input, and a sender never looks a name up again in its loop: each lookup of a name
    that fails took the autopilot's loop tens of milliseconds)."""
    from .net import ipv4_of
    host, port = _host_port(text, 1)
    address = ipv4_of(host, port)
    if address is None:
        raise argparse.ArgumentTypeError(
            f"cannot resolve host {host!r} of {text!r} (an IPv4 address or a host name that "
            f"resolves)")
    return address, port


def listen_host_port(text: str) -> tuple[str, int]:
    """``HOST:PORT`` to listen on; port 0 = any free port."""
    return _host_port(text, 0)


def local_address(text: str) -> str:
    """An IPv4 address (or host name) of this machine to bind to: tried with a throw-away UDP
    socket on port 0, so that a typo or another machine's address is refused here, with a
    message that says so, and a later bind error can only mean a port in use."""
    host = str(text).strip()
    what = "an IPv4 address of this machine (e.g. 127.0.0.1, 0.0.0.0)"
    if not host:
        raise _fail(what, text)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((host, 0))
    except (OSError, UnicodeError) as exc:
        why = getattr(exc, "strerror", None) or str(exc)
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r} ({why})") from None
    finally:
        sock.close()
    return host


def zenoh_endpoint(text: str) -> str:
    """A zenoh endpoint such as ``tcp/127.0.0.1:7447`` (:func:`qball_common.bus.parse_endpoint`)."""
    from qball_common.bus import parse_endpoint

    try:
        return parse_endpoint(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
