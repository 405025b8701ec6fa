"""The ground station's user-facing errors and the exit codes they map to, for every console
script built on it (``qball-gcs``, ``qball-paper-flight``): 0 done, 1 a failure the user did
not cause (:class:`GcsError`: no answer, a refusal, a file that cannot be written), 2 bad
usage or an input that cannot be used (:class:`InputError` and the command's own usage
errors), 130 interrupted (SIGINT, Ctrl-C, or SIGTERM: a CI job's timeout, a service manager).
Each error prints one line, ``PROG: error: ...``."""
from __future__ import annotations

import contextlib
import signal
import sys
import threading
from typing import Callable, Iterator

__all__ = ["GcsError", "InputError", "print_error", "run_command", "sigterm_interrupts",
           "check_output_dir"]


class GcsError(Exception):
    """A user-facing failure with a one-line message (the CLI prints it, exit code 1)."""


class InputError(GcsError):
    """An input file or value cannot be used (the CLI exits with code 2, as for bad usage)."""


def check_output_dir(path, option: str = "--out") -> None:
    """InputError (bad input, exit 2) unless ``path`` is a directory that can be written, made
    now if it is missing (with its parents), before anything is computed or flown."""
    import os
    from pathlib import Path

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"{option} {path} exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{option} {path}: cannot make the directory: "
                         f"{exc.strerror or exc}") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise InputError(f"{option} {path}: the directory is not writable")


def print_error(prog: str, msg: str) -> None:
    print(f"{prog}: error: {msg}", file=sys.stderr)


@contextlib.contextmanager
def sigterm_interrupts() -> Iterator[None]:
    """Within: SIGTERM raises KeyboardInterrupt, as SIGINT does (main thread only; elsewhere
    nothing changes); the old handler is put back at the end."""
    def _raise(signum, frame):
        raise KeyboardInterrupt()

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def run_command(prog: str, body: Callable[[], int],
                usage_errors: tuple[type[BaseException], ...] = ()) -> int:
    """``body()``'s exit code, or the exit code of the error it raised (the module doc), its
    message printed as one line. ``usage_errors``: the command's own bad-usage exceptions.
    SIGTERM interrupts ``body`` as SIGINT does (what it cleans up on an interrupt, it cleans up
    then; exit code 130)."""
    with sigterm_interrupts():
        return _run(prog, body, usage_errors)


def _run(prog: str, body: Callable[[], int], usage_errors) -> int:
    try:
        return body()
    except (InputError, *usage_errors) as exc:
        print_error(prog, str(exc))
        return 2
    except GcsError as exc:
        print_error(prog, str(exc))
        return 1
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. piped into head
        return 0
    except OSError as exc:  # an output file or directory that cannot be written
        print_error(prog, f"{getattr(exc, 'filename', None) or ''}: "
                          f"{exc.strerror or exc}".lstrip(": "))
        return 1
